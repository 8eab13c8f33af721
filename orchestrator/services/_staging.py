"""Atomic output folders: staged beside the target, moved in only when everything succeeded."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["staged_output"]


@contextmanager
def staged_output(out_dir: Path) -> Iterator[Path]:
    """Yield a staging folder; on success move its files into `out_dir`, else delete it.

    The staging folder sits beside `out_dir` (same file system, so the moves are renames).
    `out_dir` itself is created only when the staged work succeeded; entries already in it
    with the same names are replaced, others are left alone.
    """
    out_dir = out_dir.absolute()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        yield stage
        out_dir.mkdir(exist_ok=True)
        for item in stage.iterdir():
            target = out_dir / item.name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)  # a rerun replaces a folder it wrote before, whole
            os.replace(item, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
