from pathlib import Path

import pytest
import torch

DATA = Path(__file__).parent / "data"
SLOW_LIST = Path(__file__).parent / "slow.txt"

# The CI machine has 2 cores; keep torch from oversubscribing them.
torch.set_num_threads(2)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


def slow_tests(path: Path = SLOW_LIST) -> set[str]:
    """The entries of ``tests/slow.txt``: ``file::test``, ``file::test[id]`` or ``file::@fixture``
    (comments and blank lines skipped)."""
    lines = (line.split("#", 1)[0].strip() for line in path.read_text().splitlines())
    return {line for line in lines if line}


def pytest_collection_modifyitems(config, items):
    """Mark ``slow`` the tests ``tests/slow.txt`` names, and every test of a file that requests a
    fixture it names (``file::@fixture``: an expensive module fixture, such as a built scene), so
    that ``pytest -m "not slow"`` (``make test-fast``) leaves them out."""
    slow = slow_tests()
    for item in items:
        where = f"{item.path.name}::"
        names = {item.name, getattr(item, "originalname", item.name)}
        names |= {"@" + f for f in getattr(item, "fixturenames", ())}
        if any(where + n in slow for n in names):
            item.add_marker(pytest.mark.slow)
