"""`pip install .` and `pip install -e .` work from elsewhere and put nothing generic on sys.path.

Each top-level folder of the repository is a sub-package of `clutterscope` (pyproject.toml,
`[tool.setuptools] package-dir`), so an install must add exactly one import root.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUBPACKAGES = (
    "orchestrator", "plugins", "drivers", "perception", "detectors", "planners", "sim", "core",
)  # fmt: skip
# Left out of the copy that the wheel is built from: local state, not sources.
_LOCAL_STATE = shutil.ignore_patterns(
    ".git", ".venv", ".typecheck", "build", "dist", "*.egg-info", "__pycache__", ".*_cache",
    ".hypothesis",
)  # fmt: skip


def NOT_SOURCES(directory: str, names: list[str]) -> set[str]:  # noqa: N802 -- used as a constant
    """`copytree`'s ignore: local state anywhere, and the run folders at the top only.

    `runs/` at the top is where `make demo` writes; `orchestrator/runs/` is a package.
    """
    ignored = set(_LOCAL_STATE(directory, names))
    if Path(directory).resolve() == REPO:
        ignored |= {name for name in names if name in ("runs", "out")}
    return ignored


pytestmark = pytest.mark.slow


def pip_install(*args: str | os.PathLike[str], cwd: Path) -> None:
    command = [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation"]
    command += ["--disable-pip-version-check", "--no-input", *map(str, args)]
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"{' '.join(command)} failed:\n{result.stdout}\n{result.stderr}"


def run_python(python: str | Path, code: str, *, cwd: Path, pythonpath: Path | None = None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    result = subprocess.run(
        [str(python), "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, f"python -c failed:\n{result.stdout}\n{result.stderr}"
    return result.stdout


def test_wheel_install_puts_only_clutterscope_at_the_top_of_site_packages(tmp_path):
    # Built from a clean copy: setuptools builds in the source tree (build/, *.egg-info), and a
    # stale build/lib there could smuggle deleted modules into the wheel.
    source = tmp_path / "source"
    shutil.copytree(REPO, source, ignore=NOT_SOURCES, symlinks=True)
    target = tmp_path / "site-packages"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    pip_install("--target", target, source, cwd=elsewhere)

    top = sorted(p.name for p in target.iterdir())
    dist_infos = [name for name in top if name.endswith(".dist-info")]
    assert [name.split("-")[0] for name in dist_infos] == ["clutterscope"]
    assert sorted(set(top) - set(dist_infos)) == ["bin", "clutterscope"]
    assert (target / "bin" / "clutterscope").is_file()
    assert sorted(p.name for p in (target / "clutterscope").iterdir()) == sorted(SUBPACKAGES)
    assert not (target / "clutterscope" / "__init__.py").exists()  # a namespace package
    assert all((target / "clutterscope" / sub / "py.typed").is_file() for sub in SUBPACKAGES)

    modules = ("clutterscope.detectors", "clutterscope.plugins", "clutterscope.orchestrator")
    code = f"import {', '.join(modules)}, sys\n" + "".join(
        f"print(sys.modules[{name!r}].__file__)\n" for name in modules
    )
    files = run_python(sys.executable, code, cwd=elsewhere, pythonpath=target).split()
    # The main venv's editable install is on sys.path too; the copy in `target` must win.
    assert [Path(f).parent.name for f in files] == ["detectors", "plugins", "orchestrator"]
    assert all(Path(f).is_relative_to(target) for f in files), files


def test_editable_install_maps_the_repository_folders_under_clutterscope(tmp_path):
    # A bare venv, filled by this venv's pip (with its setuptools, so no index is needed);
    # --ignore-installed keeps pip from uninstalling the main venv's own editable install.
    editable_state = _editable_state()
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    pip_install("--ignore-installed", "--prefix", venv, "-e", REPO, cwd=elsewhere)

    code = (
        "import importlib.util as u\n"
        "print(u.find_spec('clutterscope.detectors').origin)\n"
        "print(u.find_spec('clutterscope.plugins').origin)\n"
        "print(u.find_spec('detectors'), u.find_spec('plugins'))\n"
    )
    lines = run_python(venv / "bin" / "python", code, cwd=elsewhere).splitlines()
    assert lines[:2] == [
        str(REPO / "detectors" / "__init__.py"),
        str(REPO / "plugins" / "__init__.py"),
    ]
    assert lines[2] == "None None"  # nothing generic is importable
    assert _editable_state() == editable_state


def _editable_state() -> dict[str, bytes]:
    """The main venv's editable-install files of clutterscope, which the test must not touch."""
    site = Path(sys.prefix)
    found = sorted(site.glob("lib/python*/site-packages/__editable__*clutterscope*"))
    found += sorted(site.glob("lib/python*/site-packages/clutterscope-*.dist-info/*"))
    return {str(p): p.read_bytes() for p in found if p.is_file()}
