"""Editable colours on Neghip (``make bench-colour-edit``): exact, fast, and what they cost.

1. Neghip (``../shared/data``, preset electron_density: 6 ramp elements) baked once with
   editable colours (4,000 directions at 1 spp, 64 held-out directions at 16 spp), and its
   modes fitted.
2. The ramp's colours changed to another preset's (ct_soft_tissue, also 6 elements): the
   time of that colour edit on the live preview, per mode (the viewport colours, and for SH
   the native path's coefficients too), against the time of a plain rebake with those
   colours (another seed: two bakes, noise apart).
3. The two compared: per-vertex held-out PSNR over faced directions of each editable mode
   (16-bit, mixed with the new colours) against the plain rebake's mode, and of both against
   the rebake's held-out samples; the baked held-out samples against each other (the noise
   floor); the bytes per vertex of both.
4. The bake's cost for a 4- and a 6-element ramp, plain against editable, on every 8th
   vertex (rays and seconds).

Bakes are cached in ``$BENCH_OUT/colour_edit`` (default bench-out/) with the figures of the
run that rendered them, so a second run re-measures everything but the bakes. One JSON line
last on stdout.

    make bench-colour-edit   (first run about 15 minutes on 2 cores)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import load_pvrt  # noqa: E402

load_pvrt.load()

import bpy  # noqa: E402

from pvrt.addon import (bake, bake_cache, cli, directions, element_colours, live,  # noqa: E402
                        live_colours, metrics, modes, pipeline, recolour, scene, transfer)
from pvrt.shaders import volume_material  # noqa: E402

NEGHIP = ROOT.parent / "shared" / "data" / "neghip_64x64x64_uint8.raw"
MODES = ["sh49", "sh100", "sh400", "pca48x16", "interp"]
OTHER_PRESET = "ct_soft_tissue"


def say(*a):
    print(*a, file=sys.stderr, flush=True)


def timed_bake(cache: Path, **kw) -> tuple:
    """(BakeResult, figures of the run that rendered it): baked once, then read back."""
    record = cache / "bench-figures.json"
    if record.exists():
        try:
            return bake_cache.load_result(cache), json.loads(record.read_text())
        except bake_cache.BakeCacheError:
            pass
    result = bake.bake_scene(cache_dir=cache, log=say, **kw)
    figures = {k: result.stats[k] for k in ("rays", "seconds", "rays_per_s", "colour_passes",
                                             "heldout_rays", "vertices")}
    record.write_text(json.dumps(figures))
    return result, figures


def heldout_psnr(pred, truth, mask) -> float:
    return round(metrics.psnr(pred, truth, mask), 2)


def colour_edit_times(surface, node, names, new, old, repeats=7) -> dict:
    """Seconds of a colour edit on the preview, per shown mode (median of ``repeats``)."""
    out = {}
    for name in names:
        live.set_model(surface, name)
        live.recolour_camera(surface)
        times = []
        for i in range(repeats):
            volume_material.set_element_colours(node, new if i % 2 == 0 else old)
            t = time.perf_counter()
            live_colours.apply_colours(surface, force=True)
            times.append(time.perf_counter() - t)
        native = surface.modifiers.get(live.MODIFIER) is not None
        t = time.perf_counter()
        live.recolour_camera(surface)           # the first camera move after the edit
        after = time.perf_counter() - t
        out[name] = {"edit_ms": round(1e3 * float(np.median(times)), 3),
                     "native_coefficients_rewritten": native,
                     "next_camera_move_ms": round(1e3 * after, 3)}
    volume_material.set_element_colours(node, new)
    live_colours.apply_colours(surface)
    return out


def bake_costs(n_dirs: int, every: int) -> dict:
    """Plain against editable bake of every ``every``-th vertex, for 6 and 4 elements."""
    surface, vol_obj = scene.find_object("surface"), scene.find_object("volume")
    node = volume_material.volume_ramp_node(vol_obj)
    idx = np.arange(0, len(surface.data.vertices), every)
    dirs = directions.fibonacci_sphere(n_dirs)
    work = Path(os.environ.get("BENCH_OUT", ROOT / "bench-out")) / "colour_edit" / "cost"
    out = {}
    for n in (6, 4):
        while len(node.color_ramp.elements) > n:      # drop inner elements, keep the ends
            node.color_ramp.elements.remove(node.color_ramp.elements[-2])
        row = {}
        for kind, editable in (("plain", False), ("editable", True)):
            t = time.perf_counter()
            r = bake.bake(surface, vol_obj, dirs, 1, vertices=idx, editable_colours=editable,
                          cache_dir=work / f"{kind}{n}", log=lambda _m: None)
            row[kind] = {"rays": r.stats["rays"], "seconds": round(time.perf_counter() - t, 2)}
        row["rays_ratio"] = round(row["editable"]["rays"] / row["plain"]["rays"], 3)
        row["seconds_ratio"] = round(row["editable"]["seconds"] / row["plain"]["seconds"], 3)
        row["passes"] = element_colours.n_passes(n)
        out[f"{n}_elements"] = row
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--directions", type=int, default=4000)
    ap.add_argument("--heldout-samples", type=int, default=16)
    ap.add_argument("--cost-directions", type=int, default=1000)
    args = ap.parse_args(argv)
    if not NEGHIP.exists():
        raise SystemExit(f"{NEGHIP} is missing: the benchmark needs ../shared/data")
    work = Path(os.environ.get("BENCH_OUT", ROOT / "bench-out")) / "colour_edit"
    blend = work / "neghip.blend"
    if not blend.exists():
        if cli.main(["import", str(NEGHIP), "-o", str(blend), "--preset", "electron_density"]):
            raise SystemExit("import failed")
    cli._open(str(blend))
    surface, vol_obj = scene.find_object("surface"), scene.find_object("volume")
    node = volume_material.volume_ramp_node(vol_obj)
    baked_colours = np.array(volume_material.element_colours(node))
    new = np.array([c[:3] for _, c in transfer.PRESETS[OTHER_PRESET].points])
    bake_kw = dict(directions=directions.fibonacci_sphere(args.directions), samples=1,
                   heldout=directions.heldout_directions(64),
                   heldout_samples=args.heldout_samples)

    say("editable bake ...")
    ed, ed_bake = timed_bake(pipeline.bake_dir(blend), editable_colours=True, **bake_kw)
    t = time.perf_counter()
    ed_fit = modes.fit_all(MODES, ed)
    ed_fit_s = time.perf_counter() - t
    modes.save(pipeline.fit_dir(blend), ed_fit)
    for model, row in ed_fit:
        live.attach_model(surface, model, write=False, name=row["spec"],
                          path=pipeline.fit_dir(blend) / f"{modes.file_stem(row['spec'])}.npz")
    cam = bpy.data.objects.new("Bench Camera", bpy.data.cameras.new("Bench Camera"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    cam.location, cam.rotation_euler = (3.0, -3.5, 2.0), (1.1, 0.0, 0.7)
    bpy.context.view_layer.update()
    edit = colour_edit_times(surface, node, MODES, new, baked_colours)

    say("plain rebake with the other preset's colours ...")
    volume_material.set_element_colours(node, new)
    plain, plain_bake = timed_bake(pipeline.cache_dir_for(blend) / "bake-plain", seed=1,
                                   **bake_kw)
    plain_fit = modes.fit_all(MODES, plain)

    held = plain.heldout
    truth = held.values
    floor = heldout_psnr(element_colours.mix(ed.heldout.values, new), truth, held.mask)
    rows = []
    for (ed_model, ed_row), (pl_model, pl_row) in zip(ed_fit, plain_fit):
        mixed = ed_model.model.quantized(16).mix_channels(element_colours.mix_matrix(new))
        pred_ed = mixed.evaluate_set(held.directions)
        pred_pl = pl_model.quantized(16).evaluate_set(held.directions)
        edit_ms = edit[ed_row["spec"]]["edit_ms"]
        rows.append({
            "mode": ed_row["spec"],
            "psnr_editable_vs_rebake_model": heldout_psnr(pred_ed, pred_pl, held.mask),
            "psnr_editable_vs_rebake_samples": heldout_psnr(pred_ed, truth, held.mask),
            "psnr_rebake_model_vs_its_samples": heldout_psnr(pred_pl, truth, held.mask),
            "bytes_per_vertex_editable": round(ed_row["bytes_per_vertex_16bit"], 1),
            "bytes_per_vertex_plain": round(pl_row["bytes_per_vertex_16bit"], 1),
            "extra_bytes_per_vertex": round(ed_row["bytes_per_vertex_16bit"]
                                            - pl_row["bytes_per_vertex_16bit"], 1),
            "colour_edit_ms": edit_ms,
            "speed_up_vs_rebake": round(plain_bake["seconds"] / (edit_ms / 1e3)),
            "speed_up_vs_rebake_and_fit": round(
                (plain_bake["seconds"] + pl_row["fit_seconds"]) / (edit_ms / 1e3)),
            **{k: v for k, v in edit[ed_row["spec"]].items() if k != "edit_ms"}})
        del pred_ed, pred_pl, mixed

    say("bake cost, 4 and 6 elements ...")
    volume_material.set_element_colours(node, baked_colours)
    costs = bake_costs(args.cost_directions, 8)
    out = {"dataset": "neghip_64x64x64_uint8", "preset": "electron_density",
           "other_colours": OTHER_PRESET, "vertices": ed_bake["vertices"],
           "directions": args.directions, "heldout_samples": args.heldout_samples,
           "editable_bake": ed_bake, "plain_rebake": plain_bake,
           "editable_fit_s": round(ed_fit_s, 2),
           "heldout_samples_editable_vs_rebake_psnr": floor, "modes": rows,
           "bake_cost_every_8th_vertex": costs,
           "blender": bpy.app.version_string, "cpu_count": os.cpu_count()}
    (work.parent / "bench_colour_edit.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
