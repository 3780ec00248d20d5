"""The interpolated mode on the refined Neghip mesh: per-vertex and image PSNR.

``./pvrt run … --refine 2 --modes …,interp`` runs out of 24 GB on this mesh (69k vertices x
4,000 directions: the dense samples plus the 16- and 8-bit copies its measurement makes), so
this fits the mode alone, in float32, and measures it as the main job does: held-out PSNR over
faced directions, and image PSNR of two 512x512 held-out views against Cycles (32 spp).

    .venv/bin/python benchmarks/refined_interp.py   (after the README's refined Table 1 run)
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import load_pvrt  # noqa: E402

load_pvrt.load()

from pvrt.addon import (bake_cache, cli, directions, fit, interp, live, metrics,  # noqa: E402
                        pipeline, render_compare, scene)

BLEND = ROOT / "bench-out" / "neghip_fine" / "neghip.blend"


def main():
    if not BLEND.exists():
        raise SystemExit(f"{BLEND} is missing: run the README's refined Table 1 command first")
    cli._open(str(BLEND))
    surface, volume = scene.find_object("surface"), scene.find_object("volume")
    bake = bake_cache.load_result(pipeline.bake_dir(BLEND))
    started = time.perf_counter()
    fill = fit.fit_sh(bake.values, bake.mask, bake.directions, interp.DEFAULT_FILL_ORDER)
    model = interp.fit_interpolated(bake.values, bake.mask, bake.directions, fill=fill)
    fit_s = time.perf_counter() - started
    held = bake.heldout
    psnr_vertex = metrics.psnr(model.evaluate_set(held.directions), held.values, held.mask)
    del bake, fill
    live.attach_model(surface, model, name="interp", write=False)
    images = []
    for i, d in enumerate(directions.heldout_directions(2, seed=99)):
        render = render_compare.render_volume(volume, d, samples=32, resolution=512, seed=i)
        images.append(render_compare.compare_view(surface, volume, d, mode="interp",
                                                  volume_render=render)["psnr"])
    print(json.dumps({"benchmark": "refined_interp", "vertices": len(surface.data.vertices),
                      "fit_s": round(fit_s, 2), "psnr_vertex": psnr_vertex,
                      "psnr_image_views": images, "psnr_image": float(np.mean(images))}))


if __name__ == "__main__":
    main()
