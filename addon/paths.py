"""Where a .blend's PVRT data lives: one rule for every module that reads or writes it."""

from __future__ import annotations

from pathlib import Path


def cache_dir_for(blend_path: str | Path) -> Path:
    """The folder next to a .blend that holds its volume, bake and fit data:
    ``<folder>/<blend stem>_pvrt``."""
    blend_path = Path(blend_path)
    return blend_path.with_name(blend_path.stem + "_pvrt")
