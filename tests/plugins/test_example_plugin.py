"""The example plugin package of docs/plugins.md: installed for real, listed, run, documented."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clutterscope.detectors.testing import check_detector, make_planted_scene

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "clutterscope-example-detector"
GUIDE = REPO / "docs" / "plugins.md"
CLUTTERSCOPE = Path(sys.executable).parent / "clutterscope"
DISTRIBUTION = "clutterscope-example-detector"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The example installed with pip into a folder of its own; returns (folder, source copy)."""
    root = tmp_path_factory.mktemp("example")
    # Installed from a copy, so setuptools' build/ and *.egg-info stay out of the repository.
    source = root / "source"
    shutil.copytree(
        EXAMPLE,
        source,
        ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", ".*_cache"),
    )
    target = root / "site-packages"
    command = [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation"]
    command += ["--disable-pip-version-check", "--target", str(target), str(source)]
    result = subprocess.run(command, cwd=root, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"pip install failed:\n{result.stdout}\n{result.stderr}"
    return target, source


def run(command, *, site: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(site)}
    result = subprocess.run(
        [str(c) for c in command], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, (
        f"{' '.join(map(str, command))} exited {result.returncode}:\n"
        f"{result.stdout}\n{result.stderr}"
    )
    return result


@pytest.mark.slow
def test_installed_example_is_listed_by_clutterscope_plugins(installed, tmp_path):
    site, _ = installed

    listing = json.loads(run([CLUTTERSCOPE, "plugins", "--json"], site=site, cwd=tmp_path).stdout)

    [entry] = [p for p in listing["plugins"] if p["name"] == "spectral-angle"]
    assert entry == {
        "kind": "detector",
        "name": "spectral-angle",
        "device": None,
        "distribution": DISTRIBUTION,
        "version": "0.1.0",
        "plugin": "example",
        "class": "clutterscope_example_detector.detector.SpectralAngleDetector",
    }
    assert [b for b in listing["broken"] if b["distribution"] == DISTRIBUTION] == []
    assert "rx" in {p["name"] for p in listing["plugins"]}
    assert listing["conflicts"] == []


@pytest.mark.slow
def test_installed_example_detects_planted_anomalies_through_the_cli(installed, tmp_path):
    site, _ = installed
    scene, truth = make_planted_scene()
    np.save(tmp_path / "planted.npy", scene.cube)
    np.save(tmp_path / "truth.npy", truth)

    command = [CLUTTERSCOPE, "detect", tmp_path / "planted.npy", "--detector", "spectral-angle"]
    command += ["--truth", tmp_path / "truth.npy", "--out", tmp_path / "out", "--json"]
    report = json.loads(run(command, site=site, cwd=tmp_path).stdout)

    assert report["detector"] == "spectral-angle"
    assert list(report["shape"])[:2] == [48, 40]
    assert report["seconds"] >= 0
    assert report["auc_roc"] >= 0.9
    assert 0 < report["auc_pr"] <= 1
    assert Path(report["scores"]).exists()
    # The plugin gets the same superpixel priorities and push targets as the built-ins.
    assert 1 <= len(report["targets"]) <= 3
    first = report["targets"][0]
    assert first["priority"] > 0 and len(first["centroid_px"]) == 2
    assert Path(report["figures"]["priorities"]).is_file()


@pytest.mark.slow
def test_installed_example_takes_parameters_and_reports_no_metrics_without_truth(
    installed, tmp_path
):
    site, _ = installed
    scene, _ = make_planted_scene()
    np.save(tmp_path / "planted.npy", scene.cube)

    command = [CLUTTERSCOPE, "detect", tmp_path / "planted.npy", "--detector", "spectral-angle"]
    command += ["--param", "reference=median", "--out", tmp_path / "out", "--json"]
    report = json.loads(run(command, site=site, cwd=tmp_path).stdout)

    assert report["detector"] == "spectral-angle"
    assert report["auc_roc"] is None and report["auc_pr"] is None
    assert Path(report["scores"]).exists()


@pytest.mark.slow
def test_example_packages_own_tests_pass_against_the_installed_package(installed):
    site, source = installed

    result = run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", source / "tests"],
        site=site,
        cwd=source,
    )

    assert re.search(r"\b\d+ passed\b", result.stdout), result.stdout


def test_example_detector_keeps_the_contract_without_installing(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE / "src"))
    saved = _pop_modules("clutterscope_example_detector")
    try:
        from clutterscope_example_detector import SpectralAngleDetector

        for reference in ("mean", "median"):
            check_detector(SpectralAngleDetector, {"reference": reference})
    finally:
        _pop_modules("clutterscope_example_detector")
        sys.modules.update(saved)


def _pop_modules(package: str) -> dict[str, object]:
    names = [m for m in sys.modules if m == package or m.startswith(package + ".")]
    return {name: sys.modules.pop(name) for name in names}


# -- the guide shows the example's files verbatim ----------------------------------------------

# A file is quoted in the guide as a link to it followed by a fenced block of its whole text:
#   [`examples/.../plugin.py`](../examples/.../plugin.py):
#   ```python
#   ...
#   ```
QUOTE = re.compile(r"\[`(?P<path>[^`]+)`\]\([^)]+\):\n+```[a-z]*\n(?P<body>.*?)^```$", re.M | re.S)


def quoted_files() -> list[tuple[str, str]]:
    return [(m["path"], m["body"]) for m in QUOTE.finditer(GUIDE.read_text())]


def test_guide_quotes_every_file_of_the_example_package():
    quoted = {path for path, _ in quoted_files()}
    expected = {
        str(p.relative_to(REPO))
        for p in EXAMPLE.rglob("*")
        if p.is_file() and p.suffix in (".py", ".toml") and "__pycache__" not in p.parts
    }
    assert expected <= quoted, f"docs/plugins.md does not show {sorted(expected - quoted)}"


@pytest.mark.parametrize(
    ("path", "body"), [pytest.param(path, body, id=path) for path, body in quoted_files()]
)
def test_guide_shows_the_example_code_exactly(path, body):
    assert (REPO / path).read_text() == body, f"docs/plugins.md is out of date for {path}"
