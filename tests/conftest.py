from pathlib import Path

import pytest
import torch

DATA = Path(__file__).parent / "data"

# The CI machine has 2 cores; keep torch from oversubscribing them.
torch.set_num_threads(2)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA
