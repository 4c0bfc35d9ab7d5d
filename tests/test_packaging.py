"""Packaging and layering: one ``sinusim`` namespace on install, and imports that point down the layers."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
PACKAGE_DIR: dict[str, str] = PYPROJECT["tool"]["setuptools"]["package-dir"]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _source_packages() -> set[str]:
    """Every package folder of the mapped source trees, as its installed dotted name."""
    names = set()
    for package, folder in PACKAGE_DIR.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder)
            names.add(".".join([package, *rel.parts]))
    return names


def test_every_package_folder_is_listed_in_pyproject() -> None:
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    assert listed == _source_packages()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(REPO)],
                   check=True, capture_output=True, text=True, timeout=600)
    (path,) = out.glob("sinusim-*.whl")
    yield path


def test_wheel_installs_only_the_sinusim_namespace(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
    tops = {n.split("/", 1)[0] for n in names}
    (dist_info,) = [t for t in tops if t.endswith(".dist-info")]
    assert tops == {"sinusim", dist_info}
    # Everything of the source trees went in: each module, the profiles, the page, the firmware.
    for package, folder in PACKAGE_DIR.items():
        prefix = package.replace(".", "/")
        for py in (REPO / folder).rglob("*.py"):
            assert f"{prefix}/{py.relative_to(REPO / folder).as_posix()}" in names
    for data in ("sinusim/controller/simulation/data/fast.csv", "sinusim/web/static/index.html",
                 "sinusim/devices/firmware/loadcell_ascii/loadcell_ascii.ino"):
        assert data in names
    entry_points = zipfile.ZipFile(wheel).read(f"{dist_info}/entry_points.txt").decode()
    assert "sinusim = sinusim.cli.main:main" in entry_points


@pytest.mark.slow
def test_wheel_runs_from_a_fresh_venv_away_from_the_repository(wheel: Path, tmp_path: Path) -> None:
    """The wheel alone, installed in a new venv, runs a simulation from another folder.

    Its dependencies are this environment's, made visible by a path file (which does not run this environment's
    own path files, so the editable install's finder stays out): installing them again was ~45 s of copying on a
    slow host and tests nothing of ours. ``pip check`` proves that the wheel's declared requirements are met by
    what the new venv sees (without the path file it names every one as missing).
    """
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (site,) = (venv / "lib").glob("python3*/site-packages")
    (site / "_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    python = str(venv / "bin" / "python")
    pip = [sys.executable, "-m", "pip", "--python", python]
    subprocess.run([*pip, "install", "-q", "--no-deps", "--no-compile", str(wheel)], check=True, env=env,
                   capture_output=True, text=True, timeout=600, cwd=tmp_path)
    check = subprocess.run([*pip, "check"], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    sinusim = str(venv / "bin" / "sinusim")
    help_ = subprocess.run([sinusim, "--help"], capture_output=True, text=True, env=env, cwd=elsewhere, timeout=120)
    assert help_.returncode == 0, help_.stderr
    assert "simulate" in help_.stdout and "serve" in help_.stdout
    run = subprocess.run([sinusim, "simulate", "--profile", "fast", "--controller", "pd", "--json"],
                         capture_output=True, text=True, env=env, cwd=elsewhere, timeout=600)
    assert run.returncode == 0, run.stderr
    metrics = json.loads(run.stdout)
    assert metrics["controller"] == "pd" and metrics["rmsd_percent"] > 0
    # It ran the installed copy, not the repository's sources.
    where = subprocess.run([python, "-c", "import sinusim.controller as c; print(c.__file__)"],
                           capture_output=True, text=True, env=env, cwd=elsewhere, timeout=60)
    assert str(venv) in where.stdout and str(REPO) not in where.stdout


def _lint_imports(*, cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=300)


def test_import_contracts_hold() -> None:
    result = _lint_imports(cwd=REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_an_upward_import_breaks_the_contracts(tmp_path: Path) -> None:
    # A copy of the sources in which the numerics import the server, found before the editable install.
    for package, folder in PACKAGE_DIR.items():
        shutil.copytree(REPO / folder, tmp_path / Path(*package.split(".")),
                        ignore=shutil.ignore_patterns("__pycache__", "*.csv", "static"))
    paper = tmp_path / "sinusim" / "controller" / "paper.py"
    paper.write_text(paper.read_text() + "\nimport sinusim.server.storage  # noqa: E402,F401\n")
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    result = _lint_imports(cwd=tmp_path, pythonpath=tmp_path)
    assert result.returncode != 0
    assert "sinusim.controller.paper -> sinusim.server.storage" in result.stdout
