"""The bake (issue 3): OSL ray camera with SVM shading, ortho reference, chunked resumable cache."""

import errno
import json
import os

import bpy
import numpy as np
import pytest
from scipy import ndimage

from pvrt.addon import (bake, bake_cache, compat, directions, isosurface, metrics, scene,
                        transfer, volume)


@pytest.fixture(autouse=True)
def _release():
    yield
    bake.release_renderer()


def _setup(tmp_path, n=24, max_vertices=150, above_visible=1.0):
    vol = volume.phantom(n)
    tf = transfer.preset_for(vol, "electron_density")
    vobj = scene.create_volume_object(vol, tf, tmp_path / "volume.vdb")
    surf = isosurface.extract_isosurface(vol, tf.lowest_visible_value() + above_visible,
                                         max_vertices=max_vertices)
    sobj = scene.create_surface_object(surf)
    return vol, tf, vobj, sobj


def _integrate(vol, tf, origins, dirs, step=0.002, length=4.0):
    """Emission-absorption along rays in numpy (trilinear density, midpoint rule)."""
    inv = np.linalg.inv(vol.world_matrix())
    t = np.arange(0.0, length, step) + step / 2
    pts = origins[:, None, :] + t[None, :, None] * dirs[:, None, :]
    idx = pts @ inv[:3, :3].T + inv[:3, 3]
    val = ndimage.map_coordinates(vol.data, idx.reshape(-1, 3).T, order=1, mode="constant",
                                  cval=float(vol.data.min())).reshape(pts.shape[:2])
    rgba = tf.rgba(val)
    sigma = rgba[..., 3] * tf.density_scale
    emit = rgba[..., :3] * (rgba[..., 3] * tf.emission_scale)[..., None]
    tau = np.cumsum(sigma, axis=1) * step
    trans = np.exp(-(tau - sigma * step / 2))
    rgb = (emit * trans[..., None]).sum(axis=1) * step
    return np.concatenate([rgb, 1.0 - np.exp(-tau[:, -1:])], axis=1)


def _known_rays():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(40, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origins = rng.uniform(-0.4, 0.4, (40, 3)) + 1.8 * d     # outside, aimed inwards
    origins = np.vstack([[[3.0, 0, 0], [3.0, 5.0, 0], [0.3, -0.3, -3.0]], origins])
    dirs = np.vstack([[[-1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]], -d])
    return origins, dirs


def test_osl_camera_traces_known_rays(tmp_path):
    """Ray-marched volumes (the default): a z sign, row-order, texel or half-voxel error would
    scramble these."""
    vol, tf, vobj, _ = _setup(tmp_path)
    origins, dirs = _known_rays()
    marched = bake.trace_rays(vobj, origins, dirs, samples=4, seed=1)
    assert marched.shape == (43, 4) and marched.dtype == np.float32
    assert marched[1, 3] == 0.0 and np.all(marched[1, :3] == 0.0)    # misses the volume
    assert marched[0, 3] > 0.3                                         # through the centre
    truth = _integrate(vol, tf, origins, dirs)
    for c in range(4):
        assert np.corrcoef(marched[:, c], truth[:, c])[0, 1] > 0.99
    assert np.abs(marched[:, 3] - truth[:, 3]).mean() < 0.01


needs_null_scattering = pytest.mark.skipif(
    not compat.CYCLES_NULL_SCATTERING, reason="Cycles before 5.0 has no null-scattering volumes")


@needs_null_scattering
def test_osl_camera_traces_known_rays_with_null_scattering(tmp_path):
    vol, tf, vobj, _ = _setup(tmp_path)
    origins, dirs = _known_rays()
    got = bake.trace_rays(vobj, origins, dirs, samples=64, seed=1, biased=False)
    assert got[1, 3] == 0.0 and np.all(got[1, :3] == 0.0)          # misses the volume
    truth = _integrate(vol, tf, origins, dirs)
    # noise at 64 spp is a few percent
    for c in range(4):
        assert np.corrcoef(got[:, c], truth[:, c])[0, 1] > 0.9
    assert np.abs(got[:, 3] - truth[:, 3]).mean() < 0.06


def test_null_scattering_before_5_0_is_a_clear_error(tmp_path):
    _, _, vobj, _ = _setup(tmp_path)
    scenes = len(bpy.data.scenes)
    if compat.CYCLES_NULL_SCATTERING:
        bake.trace_rays(vobj, [[3.0, 0, 0]], [[-1.0, 0, 0]], samples=1, biased=False)
    else:
        with pytest.raises(bake.BakeError, match="need Blender 5.0"):
            bake.trace_rays(vobj, [[3.0, 0, 0]], [[-1.0, 0, 0]], samples=1, biased=False)
    assert len(bpy.data.scenes) == scenes


def test_ray_and_ortho_each_match_their_lines_with_ray_marching(tmp_path):
    """Ray-marched volumes (every line) have so little noise that what the two methods
    integrate shows: the ray method the line from just outside the vertex, the ortho method
    the whole line from its camera (visible density in front of a vertex, e.g. past a dropped
    speck, counts there). Each matches a numpy integration of its own lines."""
    vol, tf, vobj, sobj = _setup(tmp_path, above_visible=0.0)
    dirs = directions.fibonacci_sphere(6)
    ray = bake.bake(sobj, vobj, dirs, 4, cache_dir=tmp_path / "ray", keep_renderer=True)
    ortho = bake.bake(sobj, vobj, dirs, 4, method="ortho", ortho_pixel_voxels=0.125,
                      cache_dir=tmp_path / "ortho", persistent=True)
    m = ortho.mask
    assert not np.any(m & ~ray.mask) and m.sum() > 0.6 * ray.mask.sum()
    pos, _ = scene.surface_arrays(sobj)
    v, k = np.nonzero(m)
    eps = bake.EPS_VOXELS * bake.voxel_size(vobj)
    from_vertex = _integrate(vol, tf, pos[v] + eps * dirs[k], -dirs[k])
    whole_line = _integrate(vol, tf, pos[v] + 3.0 * dirs[k], -dirs[k], length=6.0)
    rms = lambda a, b: np.sqrt(np.mean((a - b) ** 2, axis=0))  # noqa: E731
    assert np.all(rms(ray.values[m], from_vertex) < 0.003), rms(ray.values[m], from_vertex)
    assert np.all(rms(ortho.values[m], whole_line) < 0.004), rms(ortho.values[m], whole_line)


@needs_null_scattering
def test_ray_and_ortho_agree_within_noise(tmp_path):
    _, _, vobj, sobj = _setup(tmp_path)
    dirs = directions.fibonacci_sphere(12)
    # null scattering: noise large enough to hide ortho's resampling (checked at that noise)
    kw = dict(biased=False)
    ray0 = bake.bake(sobj, vobj, dirs, 16, cache_dir=tmp_path / "ray0", seed=0,
                     keep_renderer=True, **kw)
    ray1 = bake.bake(sobj, vobj, dirs, 16, cache_dir=tmp_path / "ray1", seed=1,
                     keep_renderer=True, **kw)
    ortho = bake.bake(sobj, vobj, dirs, 16, method="ortho", cache_dir=tmp_path / "ortho",
                      persistent=True, **kw)
    assert ray0.stats["method"] == "ray" and ortho.stats["method"] == "ortho"
    # ortho takes only the front-most vertices, a subset of the faced pairs
    assert not np.any(ortho.mask & ~ray0.mask)
    m = ortho.mask
    assert m.sum() > 0.6 * ray0.mask.sum()
    a, b, c = ray0.values[m], ray1.values[m], ortho.values[m]
    noise = np.sqrt(np.mean((a - b) ** 2, axis=0))            # sqrt(2) x per-bake noise
    diff = np.sqrt(np.mean((a - c) ** 2, axis=0))
    assert np.all(diff < 1.5 * noise), (diff, noise)
    assert np.all(np.abs(a.mean(0) - c.mean(0)) < 0.03)
    # stored and reloaded
    again = bake_cache.load_result(tmp_path / "ray0")
    np.testing.assert_array_equal(again.directions, dirs)
    np.testing.assert_array_equal(again.mask, ray0.mask)
    np.testing.assert_array_equal(again.values, ray0.values)
    _, nrm = scene.surface_arrays(sobj)
    np.testing.assert_array_equal(ray0.mask, directions.faced_mask(nrm, dirs))
    assert np.all(ray0.values[~ray0.mask] == 0)


def _ortho_pixel_rays(centre, d, scale, res, distance):
    """Origins and directions of the pixel-centre rays of ``_Renderer.ortho``'s camera."""
    e1, e2 = bake.ortho_basis(d)
    r, c = np.mgrid[0:res, 0:res]
    x = ((c.ravel() + 0.5) / res - 0.5) * scale
    y = (0.5 - (r.ravel() + 0.5) / res) * scale
    origins = centre + distance * d + x[:, None] * e1 + y[:, None] * e2
    return origins, np.broadcast_to(-d, origins.shape).copy()


def test_baked_rays_match_a_cycles_render_of_the_same_lines(tmp_path):
    """The bake shades like the renders users compare with: with OSL shading these rays
    were 33 dB from the render on Neghip (a grid-sampling difference, not noise)."""
    vol, tf, vobj, _ = _setup(tmp_path)
    d = np.array([0.36, -0.48, 0.8])
    d /= np.linalg.norm(d)
    centre, scale, res = np.zeros(3), 2.2, 48
    renderer = bake._Renderer(vobj, "ortho", "CPU", biased=True, step_rate=1.0)
    try:
        image, _ = renderer.ortho(centre, d, scale, res, 16, 0, 3.0)
    finally:
        renderer.close()
    origins, dirs = _ortho_pixel_rays(centre, d, scale, res, 3.0)
    traced = bake.trace_rays(vobj, origins, dirs, 16, seed=1)
    rendered = image.reshape(-1, 4)
    seen = rendered[:, 3] > 1e-3
    assert seen.sum() > 0.3 * res * res
    assert metrics.psnr(traced[seen][None], rendered[seen][None]) > 42.0  # OSL: 35.6


class _Killed(Exception):
    pass


@pytest.mark.parametrize("biased", [
    pytest.param(True, id="ray-marched"),
    # null scattering pays ~4 s of set-up per render (6 renders here): slow
    pytest.param(False, id="null-scattering", marks=[pytest.mark.slow, needs_null_scattering])])
def test_killed_bake_resumes_identically(tmp_path, biased):
    _, _, vobj, sobj = _setup(tmp_path)
    dirs = directions.fibonacci_sphere(6)
    held = directions.heldout_directions(2)
    kw = dict(seed=7, chunk_rays=300, heldout=held, heldout_samples=4, biased=biased)
    full = bake.bake(sobj, vobj, dirs, 2, cache_dir=tmp_path / "full", keep_renderer=True, **kw)
    assert full.stats["chunks"] >= 3

    def kill_after_first(done, total):
        raise _Killed()

    with pytest.raises(_Killed):
        bake.bake(sobj, vobj, dirs, 2, cache_dir=tmp_path / "killed", progress=kill_after_first,
                  keep_renderer=True, **kw)
    # the resumed bake runs in a fresh Cycles session, as after a real kill
    bake.release_renderer()
    # a chunk that was in flight when the process died leaves only a temporary file
    (tmp_path / "killed" / ".tmp-999-main.00002.npy").write_bytes(b"partial")
    events = []
    resumed = bake.bake(sobj, vobj, dirs, 2, cache_dir=tmp_path / "killed", resume=True,
                        progress=lambda done, total, info: events.append(info), **kw)
    assert resumed.stats["status"] == "resumed"
    assert resumed.stats["chunks_reused"] == 1, resumed.stats
    assert resumed.stats["rays_rendered"] < full.stats["rays_rendered"]
    np.testing.assert_array_equal(resumed.packed, full.packed)
    np.testing.assert_array_equal(resumed.heldout.values, full.heldout.values)
    assert resumed.heldout.samples == 4
    assert not list((tmp_path / "killed").glob(".tmp-*"))
    assert events[-1]["rays_done"] == events[-1]["rays"] == full.stats["rays"]
    assert all(e["rays_per_s"] > 0 and "eta_s" in e for e in events)


def test_changed_input_marks_cache_stale(tmp_path, monkeypatch):
    _, _, vobj, sobj = _setup(tmp_path)
    dirs = directions.fibonacci_sphere(6)
    msgs = []
    first = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", log=msgs.append,
                      keep_renderer=True)
    again = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", resume=True,
                      log=msgs.append)
    assert again.stats["status"] == "resumed" and again.stats["rays_rendered"] == 0
    np.testing.assert_array_equal(again.packed, first.packed)
    more = bake.bake(sobj, vobj, dirs, 2, cache_dir=tmp_path / "c", resume=True, log=msgs.append,
                     keep_renderer=True)
    assert more.stats["status"] == "stale" and "samples 1 -> 2" in msgs[-1]
    assert more.samples == 2 and more.stats["rays_rendered"] == more.stats["rays"]
    ramp = vobj.data.materials[0].node_tree.nodes["Transfer Function"].color_ramp
    ramp.elements[-1].color = (0.0, 1.0, 0.0, 1.0)
    tf_changed = bake.bake(sobj, vobj, dirs, 2, cache_dir=tmp_path / "c", resume=True,
                           log=msgs.append)
    assert tf_changed.stats["status"] == "stale" and "tf changed" in msgs[-1]
    # a bake made by another Blender line is stale here (Cycles' sampling differs between lines)
    real = bake.input_hashes
    monkeypatch.setattr(bake, "input_hashes",
                        lambda *a, **k: {**real(*a, **k), "blender": "9.9.9 (another line)"})
    other = bake.bake(sobj, vobj, dirs, 2, cache_dir=tmp_path / "c", resume=True,
                      log=msgs.append)
    assert other.stats["status"] == "stale" and "blender changed" in msgs[-1], msgs[-1]
    monkeypatch.undo()
    with pytest.raises(bake.BakeCancelled):
        bake.bake(sobj, vobj, dirs, 3, cache_dir=tmp_path / "c", cancel=lambda: True)


def test_placed_alike_within_the_tolerance_only():
    here = np.array([1.0, -2.0, 0.5])
    assert bake_cache.placed_alike(None, None, 0.0)
    assert not bake_cache.placed_alike(None, here, 1.0)       # an index from before placement
    assert not bake_cache.placed_alike(here.tolist(), None, 1.0)
    assert bake_cache.placed_alike((here + [0.0, 0.9e-3, -0.9e-3]).tolist(), here, 1e-3)
    assert not bake_cache.placed_alike((here + [0.0, 0.0, 1.1e-3]).tolist(), here, 1e-3)
    assert not bake_cache.placed_alike([1.0, 2.0], here, 1.0)
    assert not bake_cache.placed_alike("moved", here, 1.0)


def test_moving_surface_and_volume_together_keeps_the_cache(tmp_path):
    _, _, vobj, sobj = _setup(tmp_path)
    dirs = directions.fibonacci_sphere(6)
    msgs = []
    first = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", log=msgs.append)
    frame = bake_cache.surface_matrix(tmp_path / "c")
    shift = np.array([0.37, -1.21, 2.5])
    for obj in (sobj, vobj):
        obj.location = tuple(np.array(obj.location) + shift)
    moved = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", resume=True,
                      log=msgs.append)
    assert moved.stats["status"] == "resumed" and moved.stats["rays_rendered"] == 0, msgs[-1]
    np.testing.assert_array_equal(moved.packed, first.packed)
    np.testing.assert_array_equal(bake_cache.surface_matrix(tmp_path / "c"), frame)
    # what the cache holds is what the moved pair renders (the same rays and seeds)
    again = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "again")
    np.testing.assert_allclose(again.packed, first.packed, atol=2e-4)
    # the surface alone moved by a tenth of a voxel, or the pair turned: stale
    sobj.location = tuple(np.array(sobj.location) + [0.1 * bake.voxel_size(vobj), 0.0, 0.0])
    alone = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", resume=True,
                      log=msgs.append)
    assert alone.stats["status"] == "stale", msgs[-1]
    assert "the surface moved against the volume" in msgs[-1], msgs[-1]
    for obj in (sobj, vobj):
        obj.rotation_euler = (0.0, 0.0, 0.3)
    turned = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", resume=True,
                       log=msgs.append)
    assert turned.stats["status"] == "stale", msgs[-1]
    assert "mesh changed" in msgs[-1] and "volume changed" in msgs[-1], msgs[-1]


def test_cache_keyed_before_the_placement_resumes(tmp_path):
    """An index written before the placement entered the key (world positions hashed) opens
    as the same bake, is rewritten with today's key, and a moved surface still makes it
    stale."""
    _, _, vobj, sobj = _setup(tmp_path)
    dirs = directions.fibonacci_sphere(6)
    msgs = []
    first = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", log=msgs.append)
    path = tmp_path / "c" / bake_cache.INDEX
    today = json.loads(path.read_text())
    grids = vobj.data.grids
    world = np.array(vobj.matrix_world, np.float64) @ np.array(grids[0].matrix_object)
    pos, nrm = scene.surface_arrays(sobj)
    vdb = bake.volume_data_hash(bpy.path.abspath(vobj.data.filepath))

    def write_old_index():
        old = {k: v for k, v in today.items() if k != "placement"}
        old["inputs"] = {**today["inputs"], "volume": bake_cache.array_hash(vdb, world),
                         "mesh": bake_cache.array_hash(pos, nrm)}
        path.write_text(json.dumps(old))

    write_old_index()
    again = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", resume=True,
                      log=msgs.append)
    assert again.stats["status"] == "resumed" and again.stats["rays_rendered"] == 0, msgs[-1]
    np.testing.assert_array_equal(again.packed, first.packed)
    rewritten = json.loads(path.read_text())
    assert rewritten["inputs"] == today["inputs"] and rewritten["placement"] == today["placement"]
    write_old_index()
    sobj.location = (0.5 * bake.voxel_size(vobj), 0.0, 0.0)
    moved = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "c", resume=True,
                      log=msgs.append)
    assert moved.stats["status"] == "stale" and "mesh changed" in msgs[-1], msgs[-1]


def _failing_open(err):
    real_open = open

    def fake(path, mode="r", *args, **kwargs):
        if any(ch in mode for ch in "wax+"):
            raise OSError(err, os.strerror(err), str(path))
        return real_open(path, mode, *args, **kwargs)
    return fake


def test_read_only_or_full_cache_gives_clear_error_and_keeps_cache(tmp_path, monkeypatch):
    _, _, vobj, sobj = _setup(tmp_path)
    dirs = directions.fibonacci_sphere(6)
    cache = tmp_path / "c"
    first = bake.bake(sobj, vobj, dirs, 1, cache_dir=cache, keep_renderer=True)
    before = {p.name: p.read_bytes() for p in cache.iterdir()}
    if os.geteuid() == 0:          # root ignores permissions: fail the writes instead
        monkeypatch.setattr(bake_cache, "open", _failing_open(errno.EROFS), raising=False)
    else:
        os.chmod(cache, 0o555)
    try:
        with pytest.raises(bake_cache.BakeCacheError) as info:
            bake.bake(sobj, vobj, dirs, 2, cache_dir=cache)      # stale: would start over
    finally:
        os.chmod(cache, 0o755)
        monkeypatch.undo()
    msg = str(info.value)
    assert "\n" not in msg and "read-only" in msg and str(cache) in msg
    assert {p.name: p.read_bytes() for p in cache.iterdir()} == before
    np.testing.assert_array_equal(bake_cache.load_result(cache).packed, first.packed)

    # disk full while writing the second chunk: the first stays, resume finishes
    calls = {"n": 0}
    real_save = bake_cache.BakeCache.write_chunk

    def full_after_one(self, part, i, values):
        calls["n"] += 1
        if calls["n"] == 2:
            monkeypatch.setattr(bake_cache, "open", _failing_open(errno.ENOSPC), raising=False)
        return real_save(self, part, i, values)

    monkeypatch.setattr(bake_cache.BakeCache, "write_chunk", full_after_one)
    with pytest.raises(bake_cache.BakeCacheError, match="disk is full"):
        bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "d", chunk_rays=300,
                  keep_renderer=True)
    monkeypatch.undo()
    left = sorted(p.name for p in (tmp_path / "d").glob("main.0*.npy"))
    assert left == ["main.00000.npy"]
    done = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "d", chunk_rays=300, resume=True)
    assert done.stats["chunks_reused"] == 1 and done.mask.sum() == done.stats["rays"]


def test_cache_layouts_numpy_only(tmp_path):
    rng = np.random.default_rng(0)
    v, d = 40, 25
    mask = rng.random((v, d)) < 0.5
    dirs = directions.fibonacci_sphere(d)
    truth = np.zeros((v, d, 4), np.float32)
    truth[mask] = rng.random((int(mask.sum()), 4))
    for kind, bounds in (("rays", bake_cache.ray_bounds(int(mask.sum()), 77)),
                         ("directions", bake_cache.direction_bounds(d, 6))):
        part = bake_cache.Part("main", dirs, mask, 4, 0, kind, bounds)
        cache = bake_cache.BakeCache(tmp_path / kind, {"x": "1"}, [part])
        assert cache.open() == "new"
        for i in range(part.n_chunks):
            vv, dd = part.chunk_pairs(i)
            cache.write_chunk("main", i, truth[vv, dd])
        res = bake_cache.load_result(tmp_path / kind)
        np.testing.assert_array_equal(res.packed, truth[mask])
        np.testing.assert_array_equal(res.values, truth)
        np.testing.assert_array_equal(res.packed, truth[mask])  # rebuilt from the dense copy
        assert len({part.chunk_seed(i) for i in range(part.n_chunks)}) == part.n_chunks


def test_gpu_without_osl_falls_back_to_ortho(monkeypatch):
    prefs = bpy.context.preferences.addons["cycles"].preferences
    scene_ = bpy.context.scene
    scene_.render.engine = "CYCLES"
    scene_.cycles.device = "GPU"
    try:
        prefs.compute_device_type = "CUDA"
    except TypeError:
        pytest.skip("this Cycles build has no CUDA back-end to select")
    try:
        assert prefs.compute_device_type == "CUDA"
        method, device, note = bake.choose_method("ray", scene_)
        assert method == "ortho" and "ortho" in note and "CUDA" in note
        prefs.compute_device_type = "OPTIX"
        assert bake.choose_method("ray", scene_)[0] == "ray"
    finally:
        prefs.compute_device_type = "NONE"
    assert bake.choose_method("ray", scene_) == ("ray", "CPU", "")


CHILD = r"""
import sys, time
sys.path.insert(0, {tools!r})
import load_pvrt
load_pvrt.load()
import bpy
from pathlib import Path
from pvrt.addon import bake, directions, isosurface, scene, transfer, volume
bpy.ops.wm.read_homefile(use_empty=True)
tmp = Path({tmp!r})
vol = volume.phantom(24)
tf = transfer.preset_for(vol, "electron_density")
vobj = scene.create_volume_object(vol, tf, tmp / "child.vdb")
surf = isosurface.extract_isosurface(vol, tf.lowest_visible_value() + 1.0, max_vertices=150)
sobj = scene.create_surface_object(surf)
def slow(done, total):
    time.sleep(0.3)
bake.bake(sobj, vobj, directions.fibonacci_sphere(8), 2, cache_dir=tmp / "killed", seed=3,
          chunk_rays=100, progress=slow)
print("FINISHED")
"""


def test_sigkilled_bake_process_resumes_identically(tmp_path):
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    tools = str(Path(__file__).resolve().parent.parent / "tools")
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(tools=tools, tmp=str(tmp_path))],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    killed = tmp_path / "killed"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(killed.glob("main.0*.npy"))) < 2:
        if child.poll() is not None:
            break
        time.sleep(0.02)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert b"FINISHED" not in child.stdout.read()
    finished = len(list(killed.glob("main.0*.npy")))
    assert finished >= 1

    _, _, vobj, sobj = _setup(tmp_path)          # the same volume, TF and mesh, rebuilt here
    dirs = directions.fibonacci_sphere(8)
    kw = dict(seed=3, chunk_rays=100)
    resumed = bake.bake(sobj, vobj, dirs, 2, cache_dir=killed, resume=True, **kw)
    assert resumed.stats["status"] == "resumed"
    assert resumed.stats["chunks_reused"] >= 1
    assert resumed.stats["chunks_reused"] < resumed.stats["chunks"]
    full = bake.bake(sobj, vobj, dirs, 2, cache_dir=tmp_path / "full", **kw)
    np.testing.assert_array_equal(resumed.packed, full.packed)
