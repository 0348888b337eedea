"""Every command of README.md runs, so the guide cannot rot.

The commands are read from the README's ``bash`` blocks (continued lines joined, comments cut).
Each ``python -m MODULE ...`` must answer ``--help`` and know every ``--option`` the README gives
it, each ``--config NAME`` must name a config that exists, and each ``make TARGET`` must be a
target of the Makefile. The Python example of the two-view API and the commands of the first
three stages (extract, pairs, match) run as written on the photo pair shipped in the package;
the heavier commands (pipelines, Dask, shards) are tested elsewhere on tiny data and here only
with ``--help``.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"


def readme_blocks(lang: str, text: str | None = None) -> list[str]:
    """The bodies of the README's fenced code blocks of language ``lang``."""
    text = README.read_text() if text is None else text
    return re.findall(rf"^```{lang}\n(.*?)^```", text, re.S | re.M)


def readme_commands(text: str | None = None) -> list[list[str]]:
    """Each command of the ``bash`` blocks as its tokens, brackets of optional parts removed."""
    commands = []
    for block in readme_blocks("bash", text):
        for line in block.replace("\\\n", " ").splitlines():
            tokens = shlex.split(line, comments=True)
            tokens = [t for t in (t.strip("[]") for t in tokens if t not in ("|",)) if t]
            if tokens:
                commands.append(tokens)
    return commands


def options_of(tokens: list[str]) -> list[str]:
    """The ``--option`` names in a command (``--k 10`` and ``--k=10`` both give ``--k``)."""
    return [t.split("=", 1)[0] for t in tokens if t.startswith("--")]


_HELP_DRIVER = """
import contextlib, io, json, runpy, sys
out = {}
for mod in sys.argv[1:]:
    buf = io.StringIO()
    code = 0
    sys.argv = [mod, "--help"]
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            runpy.run_module(mod, run_name="__main__", alter_sys=True)
        except SystemExit as e:
            code = e.code or 0
        except BaseException as e:  # an import error or a crash: reported with the module's name
            code, buf = 1, io.StringIO(f"{type(e).__name__}: {e}")
    out[mod] = [code, buf.getvalue()]
print(json.dumps(out))
"""


def help_texts(modules: list[str]) -> dict[str, tuple[int, str]]:
    """``python -m MODULE --help`` of every module, in one interpreter (one torch import)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", _HELP_DRIVER, *modules], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return {m: tuple(v) for m, v in json.loads(proc.stdout.strip().splitlines()[-1]).items()}


def test_commands_are_read_from_the_readme():
    text = "```bash\npython -m a.b --x 1 \\\n    [--y Y]   # a comment\nmake demo\n```\n```python\nx = 1\n```\n"
    assert readme_commands(text) == [["python", "-m", "a.b", "--x", "1", "--y", "Y"], ["make", "demo"]]
    assert options_of(["python", "-m", "m", "--k=10", "--out", "d"]) == ["--k", "--out"]
    assert readme_blocks("python", text) == ["x = 1\n"]


def test_every_readme_command_is_one_the_checks_know():
    commands = readme_commands()
    assert len([c for c in commands if c[:2] == ["python", "-m"]]) >= 10
    for c in commands:
        assert c[0] in ("python", "make"), f"README command not checked by this test: {shlex.join(c)}"


def test_make_targets_of_the_readme_exist():
    targets = set(re.findall(r"^([\w-]+):", (REPO / "Makefile").read_text(), re.M))
    for c in readme_commands():
        if c[0] == "make":
            assert c[1] in targets, f"README: `{shlex.join(c)}`: no target {c[1]!r} in the Makefile"


def test_python_commands_of_the_readme_answer_help_and_know_their_options():
    commands = [c for c in readme_commands() if c[0] == "python"]
    for c in commands:
        assert c[1] == "-m", f"README: `{shlex.join(c)}` should run a module (python -m ...)"
    modules = sorted({c[2] for c in commands})
    helps = help_texts(modules)
    for c in commands:
        code, text = helps[c[2]]
        assert code == 0 and "usage:" in text, f"README: `{shlex.join(c)}`: --help failed ({code}): {text[-500:]}"
        for opt in options_of(c[3:]):
            assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", text), \
                f"README: `{shlex.join(c)}`: {c[2]} has no option {opt}"


def test_configs_named_in_the_readme_exist():
    from gluestick_loc.config import find_config

    for c in readme_commands():
        for i, t in enumerate(c[:-1]):
            if t == "--config":
                try:
                    assert Path(find_config(c[i + 1])).is_file()
                except Exception as err:  # noqa: BLE001 - the message names the command
                    pytest.fail(f"README: `{shlex.join(c)}`: config {c[i + 1]!r} not found ({err})")


def test_the_readme_python_example_runs(tmp_path):
    examples = [b for b in readme_blocks("python") if "from gluestick_loc import Matcher" in b]
    assert len(examples) == 1, "README: one Python example of the two-view API expected"
    code = examples[0]
    assert len(code.strip().splitlines()) <= 12
    # Run where its relative paths resolve (the package's photos) but writes go to a scratch folder.
    (tmp_path / "gluestick_loc").symlink_to(REPO / "gluestick_loc", target_is_directory=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, f"README's Python example failed:\n{proc.stderr[-3000:]}"
    m = re.search(r"(\d+) point and (\d+) line matches", proc.stdout)
    assert m and int(m[1]) > 0 and int(m[2]) > 0, proc.stdout
    import numpy as np

    saved = np.load(tmp_path / "matches.npz")
    assert int((saved["matches0"] >= 0).sum()) == int(m[1])


def test_the_readme_stage_commands_run_on_the_shipped_photo_pair(tmp_path):
    """extract -> pairs -> match exactly as the README gives them, on two 640 px photos."""
    images = tmp_path / "images"
    images.mkdir()
    photos = REPO / "gluestick_loc" / "assets" / "train_images"
    for name in ("gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg"):
        (images / name).write_bytes((photos / name).read_bytes())
    (tmp_path / "queries.txt").write_text("gluestick_pair_img1.jpg\n")
    (tmp_path / "db.txt").write_text("gluestick_pair_img2.jpg\n")
    stages = {}
    for c in readme_commands():
        if c[:2] == ["python", "-m"] and c[2] in ("gluestick_loc.stages.extract", "gluestick_loc.stages.pairs", "gluestick_loc.stages.match"):
            stages.setdefault(c[2], c)  # the first of each: the Stages section, before scale-out
    assert list(stages) == ["gluestick_loc.stages.extract", "gluestick_loc.stages.pairs", "gluestick_loc.stages.match"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    for c in stages.values():
        argv = [sys.executable, *[{"DIR": str(images)}.get(t, t) for t in c[1:]]]
        proc = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"README: `{shlex.join(c)}` failed:\n{proc.stderr[-2000:]}"
    import h5py

    from gluestick_loc.datasets.pairs import parse_pairs

    assert [tuple(p) for p in parse_pairs(tmp_path / "outputs" / "pairs.txt")] == [
        ("gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg")]
    with h5py.File(tmp_path / "outputs" / "features.h5", "r") as f:
        assert sorted(f) == ["gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg"]
    from gluestick_loc.stages.match import read_matches

    with h5py.File(tmp_path / "outputs" / "matches.h5", "r") as f:
        m = read_matches(f, "gluestick_pair_img1.jpg", "gluestick_pair_img2.jpg")
    assert (m["matches0"] >= 0).sum() > 0 and (m["line_matches0"] >= 0).sum() > 0
