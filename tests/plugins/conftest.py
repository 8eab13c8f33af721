"""Throwaway plugin distributions, installed for real: a `.dist-info` folder on `sys.path`."""

from __future__ import annotations

import importlib
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest


class PluginSite:
    """Writes distributions into folders prepended to `sys.path`, one folder per distribution.

    `importlib.metadata` finds them exactly as it finds a pip-installed package, so
    `load_registry()` reads their `[clutterscope]` entry points for real. Each distribution
    gets its own folder, prepended to `sys.path`, so the distribution installed last is found
    (and registered) first.
    """

    def __init__(self, root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        self.root = root
        self._monkeypatch = monkeypatch
        self._modules: set[str] = set()

    def install(
        self,
        distribution: str,
        *,
        entry_points: dict[str, str],
        modules: dict[str, str],
        version: str = "1.0.0",
    ) -> Path:
        """Install `distribution` with `entry_points` (name -> "module[:attr]") and `modules`.

        `modules` maps a module name to its source (dedented); the modules are imported only
        when `load_registry()` loads the entry points.
        """
        folder = self.root / f"{len(list(self.root.iterdir())):02d}-{distribution}"
        folder.mkdir()
        dist_info = folder / f"{distribution.replace('-', '_')}-{version}.dist-info"
        dist_info.mkdir()
        (dist_info / "METADATA").write_text(
            f"Metadata-Version: 2.1\nName: {distribution}\nVersion: {version}\n"
        )
        lines = [f"{name} = {target}" for name, target in entry_points.items()]
        (dist_info / "entry_points.txt").write_text("[clutterscope]\n" + "\n".join(lines) + "\n")
        for module, source in modules.items():
            (folder / f"{module}.py").write_text(textwrap.dedent(source))
            self._modules.add(module)
        self._monkeypatch.syspath_prepend(str(folder))
        importlib.invalidate_caches()
        return folder

    def forget_modules(self) -> None:
        """Drop the plugin modules from `sys.modules`, so the next test imports its own."""
        for module in self._modules:
            sys.modules.pop(module, None)


@pytest.fixture
def plugin_site(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[PluginSite]:
    root = tmp_path / "site"
    root.mkdir()
    site = PluginSite(root, monkeypatch)
    yield site
    site.forget_modules()
    importlib.invalidate_caches()
