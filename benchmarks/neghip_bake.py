"""The full Neghip bake that bench_fit and FIGURES.md's Table 1 share (cached in bench-out/).

Neghip (../shared/data) at its lowest visible value (preset electron_density), 4,000 Fibonacci
directions, 64 held-out directions at a higher sample count. Run again, it resumes from the
cache and costs nothing.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import load_pvrt  # noqa: E402

load_pvrt.load()

from pvrt.addon import bake_cache, cli, pipeline  # noqa: E402

NEGHIP = ROOT.parent / "shared" / "data" / "neghip_64x64x64_uint8.raw"
OUT = ROOT / "bench-out" / "neghip" / "neghip.blend"


def neghip_blend(out: Path = OUT) -> Path:
    if not NEGHIP.exists():
        raise SystemExit(f"{NEGHIP} is missing: the benchmark needs ../shared/data")
    if not out.exists():
        if cli.main(["import", str(NEGHIP), "-o", str(out), "--preset", "electron_density"]):
            raise SystemExit("import failed")
    return out


def neghip_bake(directions: int = 4000, samples: int = 1, heldout: int = 64,
                heldout_samples: int = 64, out: Path = OUT):
    """(blend path, bake figures, BakeResult) of the full Neghip bake, resumed if cached."""
    path = neghip_blend(out)
    cli._open(str(path))
    figures = pipeline.bake_blend(path, directions=directions, samples=samples, heldout=heldout,
                                  heldout_samples=heldout_samples, resume=True)
    return path, figures, bake_cache.load_result(pipeline.bake_dir(path))


if __name__ == "__main__":
    _, figures, _ = neghip_bake()
    print(json.dumps(figures))
