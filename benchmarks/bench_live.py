"""Live recolour speed on the Neghip isosurface, beside one Cycles volume render of the same view.

Prints one JSON line (last line of stdout). Each recolour = directions for the view (per-vertex
ones included) + model evaluation + ``foreach_set`` into ``pvrt_color`` + ``mesh.update()``.
Models are random but shaped like fitted ones (speed does not depend on the values):
SH 49 / 400 / 1,600 coefficients, clustered PCA ``pca49x16`` over 400 SH coefficients (the
``modes.py`` default), ``pca96x28sh900`` and ``pca256x26sh1600`` (what ``./pvrt fit --bytes
300,1200`` chooses on Neghip; their tables fall off by band as fitted ones do, for the error
of the tabulated one-direction path of SH orders from 35 to be representative),
interpolated over 4096 directions (the bake's count). Per-vertex (perspective) recolours go
through ``live.recolour_eye`` as the preview does: only the vertices that face the camera where
the model's path saves work on the others (``seen_share``). Also the native
Geometry Nodes path: seconds per re-evaluation after the scene camera moved, per SH order.

    make bench-live          (or: .venv/bin/python benchmarks/bench_live.py [--quick])
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import load_pvrt  # noqa: E402

load_pvrt.load()

import bpy  # noqa: E402

from pvrt.addon import isosurface, live, recolour, scene, sh, transfer  # noqa: E402
from pvrt.addon.directions import fibonacci_sphere  # noqa: E402
from pvrt.addon.interp import InterpModel  # noqa: E402
from pvrt.addon.models import SHModel  # noqa: E402
from pvrt.addon.pca import PCAModel  # noqa: E402
from pvrt.addon.volume import Volume  # noqa: E402

NEGHIP = ROOT.parent / "shared" / "data" / "neghip_64x64x64_uint8.raw"


def neghip() -> Volume:
    raw = np.fromfile(NEGHIP, dtype=np.uint8).reshape(64, 64, 64).transpose(2, 1, 0)
    return Volume(raw.astype(np.float32), np.ones(3), np.eye(4), modality="density",
                  source="neghip")


def timed(fn, seconds: float, min_runs: int = 5) -> tuple[float, int]:
    """Median seconds per call of ``fn`` over about ``seconds`` of calls (after one warm-up)."""
    fn()
    runs = []
    start = time.perf_counter()
    while len(runs) < min_runs or time.perf_counter() - start < seconds:
        t = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t)
    return float(np.median(runs)), len(runs)


def camera_setup(surface_obj, direction, distance_factor=3.0):
    """A perspective scene camera looking at the surface from ``direction``."""
    pos, _ = scene.surface_arrays(surface_obj)
    centre = 0.5 * (pos.min(0) + pos.max(0))
    radius = float(np.linalg.norm(pos.max(0) - pos.min(0))) / 2
    data = bpy.data.cameras.new("Bench Camera")
    data.lens_unit = "FOV"
    data.angle = np.radians(40.0)
    cam = bpy.data.objects.new("Bench Camera", data)
    bpy.context.scene.collection.objects.link(cam)
    d = recolour.normalize(direction)
    cam.location = centre + d * radius * distance_factor
    from mathutils import Vector
    cam.rotation_euler = (Vector(centre) - cam.location).to_track_quat("-Z", "Y").to_euler()
    bpy.context.scene.camera = cam
    bpy.context.view_layer.update()
    return cam


def bench_recolours(obj, cam, seconds, rng, V):
    out = {}
    m = np.array(cam.matrix_world)
    one = recolour.normalize(m[:3, 2])
    pos = live.world_positions(obj)

    eye = m[:3, 3]
    dirs = recolour.camera_directions(m, pos, True)

    def run(name, model, per_vertex=False):
        live.attach_model(obj, model, store_attributes=False)
        r = live.recolourer(obj, model.name)
        # evaluate, write and update; for a perspective view as the live preview does it:
        # directions, the vertices that face the eye (where that saves work) and the merge
        step = (lambda: live.recolour_eye(obj, eye, model.name)) if per_vertex else \
            (lambda: live.write_colours(obj, r.colours(one)))
        sec, n = timed(step, seconds)
        seen = live.facing_vertices(obj, eye) if per_vertex and r.culls else None
        ev, _ = timed(lambda: r.colours(dirs, seen) if per_vertex else r.colours(one),
                      seconds / 2)
        out[name] = {"recolours_per_s": round(1.0 / sec, 1), "ms": round(1e3 * sec, 3),
                     "evaluate_ms": round(1e3 * ev, 3), "runs": n}
        if per_vertex:
            out[name]["seen_share"] = 1.0 if seen is None else round(float(seen.mean()), 3)
        # the fast path equals the model's own evaluate (on the vertices it recolours)
        d = dirs if per_vertex else one
        keep = slice(None) if seen is None else seen
        want = model.evaluate(d)[keep]
        diff = r.colours(d, seen)[keep] - want
        out[name]["max_abs_diff_vs_evaluate"] = float(np.abs(diff).max())
        out[name]["rms_diff_vs_evaluate_relative"] = float(
            np.sqrt(np.mean(np.square(diff)) / np.mean(np.square(want))))
        live._recolourers.clear()
        del live.models_of(obj)[model.name]

    sh49 = SHModel(rng.standard_normal((V, 4, 49), dtype=np.float32))
    run("sh49_one_direction", sh49)
    run("sh49_per_vertex", sh49, per_vertex=True)
    sh400 = SHModel(rng.standard_normal((V, 4, 400), dtype=np.float32))
    run("sh400_one_direction", sh400)
    run("sh400_per_vertex", sh400, per_vertex=True)
    del sh400
    sh1600 = SHModel(rng.standard_normal((V, 4, 1600), dtype=np.float32))
    run("sh1600_per_vertex", sh1600, per_vertex=True)
    del sh1600
    # the modes.py default, then the ones `./pvrt fit --bytes 300,1200` chooses on Neghip
    for M, Q, K in ((49, 16, 400), (96, 28, 900), (256, 26, 1600)):
        # tables falling off by band as fitted ones do: from SH order 35 the one-direction
        # path interpolates them over the polar angle (addon/polar.py), whose error grows
        # with the top bands' share
        fall = ((1.0 + sh.sh_degrees(sh.sh_order(K))) ** -1.5).astype(np.float32)
        pca = PCAModel(rng.standard_normal((V, M), dtype=np.float32), rng.integers(0, Q, V),
                       rng.standard_normal((Q, 4, K), dtype=np.float32) * fall,
                       rng.standard_normal((Q, M, 4, K), dtype=np.float32) * fall)
        name = f"pca{M}x{Q}" + ("" if K == 400 else f"sh{K}")
        run(f"{name}_one_direction", pca)
        run(f"{name}_per_vertex", pca, per_vertex=True)
        del pca
    D = 4096
    interp = InterpModel(rng.random((V, D, 4), dtype=np.float32), fibonacci_sphere(D))
    run("interp4096_one_direction", interp)
    run("interp4096_per_vertex", interp, per_vertex=True)
    del interp
    # write + update alone
    colours = np.zeros((V, 4), np.float32)
    sec, _ = timed(lambda: live.write_colours(obj, colours), seconds / 2)
    out["write_and_update_ms"] = round(1e3 * sec, 3)
    sec, _ = timed(lambda: live.write_colours(obj, colours, update="tag"), seconds / 2)
    out["write_and_update_tag_ms"] = round(1e3 * sec, 3)
    # what the bench does not count: the depsgraph re-evaluating the mesh before a redraw
    dg = bpy.context.evaluated_depsgraph_get()

    def write_eval():
        live.write_colours(obj, colours)
        dg.update()
    sec, _ = timed(write_eval, seconds / 2)
    out["write_update_and_depsgraph_ms"] = round(1e3 * sec, 3)
    return out


def bench_native(obj, cam, orders, rng, V):
    """Seconds per GN re-evaluation (camera moved, depsgraph update) per SH order."""
    out = {}
    for K in orders:
        model = SHModel(rng.standard_normal((V, 4, K), dtype=np.float32))
        live.attach_model(obj, model, store_attributes=True)
        t = time.perf_counter()
        live._set_native(obj, K)     # forced, also above live.NATIVE_MAX_K
        build = time.perf_counter() - t
        mod = obj.modifiers[live.MODIFIER]
        mod.show_viewport = True
        dg = bpy.context.evaluated_depsgraph_get()
        dg.update()
        step = [0]

        def move():
            step[0] += 1
            cam.location.x += 0.001 * (1 if step[0] % 2 else -1)
            dg.update()
            obj.evaluated_get(dg)
        sec, n = timed(move, 2.0, min_runs=3)
        got = live.read_colours(obj, evaluated=True, depsgraph=dg)
        pos = live.world_positions(obj)
        want = model.evaluate(recolour.camera_directions(np.array(cam.matrix_world), pos, True))
        out[f"sh{K}"] = {"ms": round(1e3 * sec, 2), "per_s": round(1.0 / sec, 1), "runs": n,
                         "nodes": int(mod.node_group.get("pvrt_nodes", 0)), "build_s": round(build, 2),
                         "max_abs_diff_vs_numpy": float(np.abs(got - want).max())}
        live._set_native(obj, None)
        live.remove_packed_coefficients(obj)
        del live.models_of(obj)[model.name]
    return out


def bench_cycles(vol, tf, samples, size):
    """Seconds of one Cycles render of the volume object from the scene camera."""
    sc = bpy.context.scene
    tmp = Path(tempfile.mkdtemp(prefix="pvrt-bench-"))
    vobj = scene.create_volume_object(vol, tf, tmp / "neghip.vdb")
    for o in sc.objects:
        if o.get("pvrt_role") == "surface":
            o.hide_render = True
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = samples
    sc.cycles.use_denoising = False
    sc.render.resolution_x = sc.render.resolution_y = size
    sc.render.resolution_percentage = 100
    sc.render.film_transparent = True
    sc.render.image_settings.file_format = "OPEN_EXR"
    sc.render.filepath = str(tmp / "render.exr")
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    seconds = time.perf_counter() - t
    vobj.hide_render = True
    return round(seconds, 2)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter timings, no 196 native")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--no-cycles", action="store_true")
    args = ap.parse_args(argv)
    seconds = args.seconds or (0.5 if args.quick else 2.0)
    bpy.ops.wm.read_homefile(use_empty=True)
    rng = np.random.default_rng(0)
    if NEGHIP.exists():
        vol, dataset = neghip(), "neghip"
    else:
        from pvrt.addon.volume import phantom
        vol, dataset = phantom(64), "phantom"
    tf = transfer.preset_for(vol, "electron_density")
    surf = isosurface.extract_visible(vol, tf)
    obj = scene.create_surface_object(surf)
    V = len(obj.data.vertices)
    cam = camera_setup(obj, (0.4, -0.8, 0.45))
    result = {"bench": "live", "dataset": dataset, "vertices": V,
              "faces": len(obj.data.polygons), "threads": os.cpu_count()}
    result["recolour"] = bench_recolours(obj, cam, seconds, rng, V)
    orders = (9, 16, 49, 100) if args.quick else (9, 16, 49, 100, 196, 400)
    result["native_gn"] = bench_native(obj, cam, orders, rng, V)
    if not args.no_cycles:
        result["cycles_volume_render_s"] = bench_cycles(vol, tf, args.samples, args.size)
        result["cycles_settings"] = {"samples": args.samples, "size": args.size, "device": "CPU"}
        rc = result["recolour"]
        result["speedup_vs_cycles"] = {
            k: round(result["cycles_volume_render_s"] * v["recolours_per_s"], 1)
            for k, v in rc.items() if isinstance(v, dict)}
    rc = result["recolour"]
    result["goals"] = {
        "sh49_one_direction>=200/s": rc["sh49_one_direction"]["recolours_per_s"] >= 200,
        "sh400_one_direction>=60/s": rc["sh400_one_direction"]["recolours_per_s"] >= 60,
        "sh49_per_vertex>=30/s": rc["sh49_per_vertex"]["recolours_per_s"] >= 30,
        # issue 15: the modes `./pvrt fit --bytes 300,1200` chooses on Neghip
        **{f"{name}_{path}>={goal}/s": rc[f"{name}_{path}"]["recolours_per_s"] >= goal
           for name in ("pca96x28sh900", "pca256x26sh1600")
           for path, goal in (("one_direction", 200), ("per_vertex", 30))}}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
