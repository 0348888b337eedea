"""Packaging: declared dependency bounds, the constraints file and the package data agree with reality."""

import fnmatch
import importlib
import importlib.metadata
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
IMPORT_NAMES = {"opencv-python-headless": "cv2", "pyyaml": "yaml", "pytest": "pytest"}

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    tomllib = pytest.importorskip("tomli")


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _requirements() -> list[Requirement]:
    project = _pyproject()["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in project["optional-dependencies"].values():
        reqs += [Requirement(r) for r in extra]
    return reqs


def _constraints() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, version = line.split("==")
            pins[name.strip().lower().replace("_", "-")] = Version(version.strip())
    return pins


def _norm(name: str) -> str:
    return name.lower().replace("_", "-")


@pytest.mark.parametrize("req", _requirements(), ids=str)
def test_declared_bound_holds_for_the_installed_and_the_pinned_version(req):
    name = _norm(req.name)
    installed = Version(importlib.metadata.version(req.name).split("+")[0])
    assert installed in req.specifier, f"installed {req.name} {installed} is outside the declared {req}"
    pins = _constraints()
    assert name in pins, f"{req.name} is declared in pyproject.toml but not pinned in constraints.txt"
    assert pins[name] in req.specifier, f"constraints.txt pins {req.name}=={pins[name]}, outside {req}"
    importlib.import_module(IMPORT_NAMES.get(name, name.replace("-", "_")))
    for extra in req.extras:  # e.g. dask[distributed]
        for dep in importlib.metadata.requires(req.name) or []:
            dreq = Requirement(dep)
            if dreq.marker is not None and dreq.marker.evaluate({"extra": extra}) and \
                    not dreq.marker.evaluate({"extra": ""}):
                assert _norm(dreq.name) in pins, f"{dreq.name} (of {req}) is not pinned in constraints.txt"


def test_installed_versions_are_the_pinned_ones():
    """The README's figures were measured with constraints.txt; `make` installs exactly these."""
    pins = _constraints()
    differ = {}
    for req in _requirements():
        got = Version(importlib.metadata.version(req.name).split("+")[0])
        if got != pins[_norm(req.name)]:
            differ[req.name] = (str(got), str(pins[_norm(req.name)]))
    assert not differ, f"installed vs constraints.txt: {differ}"


def test_package_data_ships_every_config_and_asset():
    globs = _pyproject()["tool"]["setuptools"]["package-data"]["gluestick_loc"]
    pkg = ROOT / "gluestick_loc"
    files = [p.relative_to(pkg).as_posix() for d in ("configs", "assets") for p in (pkg / d).rglob("*") if p.is_file()]
    assert any(f.endswith(".yaml") for f in files)
    # setuptools globs: '*' does not cross '/'
    missing = [f for f in files if not any(fnmatch.fnmatch(f, g) and f.count("/") == g.count("/") for g in globs)]
    assert not missing, f"not matched by [tool.setuptools.package-data]: {missing}"


def test_configs_live_in_the_package_only():
    assert not (ROOT / "configs").exists(), "configs belong in gluestick_loc/configs/ (package data)"


def test_a_failed_build_of_the_ransac_extension_leaves_a_working_install(tmp_path):
    # No usable C++ compiler: setup.py's build warns and goes on (optional=True), no half-built
    # module is left, and the package then runs the Python loop (tests/test_compiled_loop.py).
    import os
    import subprocess

    env = {**os.environ, "CC": "false", "CXX": "false"}
    run = subprocess.run(
        [sys.executable, "setup.py", "-q", "build_ext", "--build-lib", str(tmp_path / "lib"),
         "--build-temp", str(tmp_path / "tmp")],
        cwd=ROOT, env=env, capture_output=True, text=True,
    )
    assert run.returncode == 0, run.stderr
    assert 'building extension "gluestick_loc.localization._ransac_core" failed' in run.stdout + run.stderr
    assert not list(tmp_path.rglob("*.so")) and not list(tmp_path.rglob("*.pyd"))


def test_the_distribution_has_one_top_level_package():
    # What [tool.setuptools.packages.find] puts in the wheel: gluestick_loc and its subpackages,
    # the dataset pipelines among them, and not the checkout's top-level pipelines/ folder.
    from setuptools import find_packages

    include = _pyproject()["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = find_packages(where=str(ROOT), include=include)
    assert {p.split(".")[0] for p in packages} == {"gluestick_loc"}, packages
    assert "gluestick_loc.pipelines" in packages


def test_every_checkout_pipeline_command_runs_the_packaged_module():
    # `python -m pipelines.NAME` in a checkout is the module gluestick_loc/pipelines/NAME.py.
    import subprocess

    pkg = ROOT / "gluestick_loc" / "pipelines"
    names = sorted(p.stem for p in pkg.glob("*.py") if p.stem not in ("__init__", "common"))
    assert {"sevenscenes", "inloc", "run", "demo", "hloc_7scenes"} <= set(names)
    assert not [p.name for p in (ROOT / "pipelines").glob("*.py") if p.name != "__init__.py"], \
        "the pipelines' code belongs in gluestick_loc/pipelines/"
    code = ("import importlib, sys; from importlib.util import find_spec; "
            "print('\\n'.join(find_spec('pipelines.' + n).origin for n in sys.argv[1:]))")
    run = subprocess.run([sys.executable, "-c", code, *names], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert [Path(o) for o in run.stdout.split()] == [pkg / f"{n}.py" for n in names]
    help_run = subprocess.run([sys.executable, "-m", "pipelines.sevenscenes", "--help"], cwd=ROOT,
                              capture_output=True, text=True)
    assert help_run.returncode == 0 and "--dataset" in help_run.stdout, help_run.stderr
