"""Live recolour: numpy path, native GN path for the scene camera, watcher, handlers, GPU mode."""

import os

import bpy
import numpy as np
import pytest

from pvrt.addon import compat, live, recolour, sh
from pvrt.addon.models import SHModel
from pvrt.operators import live as ops_live
from pvrt.shaders import display


@pytest.fixture(autouse=True, scope="module")
def registered():
    """Register the live module unless the extension already does (before the lead adds it)."""
    mine = not ops_live.PVRT_OT_live_toggle.is_registered
    if mine:
        ops_live.register()
    yield
    if mine:
        ops_live.unregister()


def _surface(subdivisions=2, location=(0.3, -0.2, 0.1), scale=(1.0, 1.5, 1.0)):
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=subdivisions, radius=1.0)
    obj = bpy.context.object
    obj.location, obj.scale = location, scale
    obj["pvrt_role"] = "surface"
    bpy.context.view_layer.update()
    return obj


def _sh_model(v, K, seed=0):
    rng = np.random.default_rng(seed)
    coeffs = rng.standard_normal((v, 4, K)).astype(np.float32) * 0.3
    coeffs[:, :, 0] += 1.0
    return SHModel(coeffs)


def _camera(ortho=False, location=(4.0, -5.0, 3.0), rotation=(1.1, 0.0, 0.6)):
    data = bpy.data.cameras.new("cam")
    data.type = "ORTHO" if ortho else "PERSP"
    cam = bpy.data.objects.new("cam", data)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    cam.location, cam.rotation_euler = location, rotation
    bpy.context.view_layer.update()
    return cam


def _world_positions(obj):
    co = np.array([v.co for v in obj.data.vertices], np.float64)
    m = np.array(obj.matrix_world)
    return co @ m[:3, :3].T + m[:3, 3]


def test_recolour_for_a_direction_equals_the_model():
    obj = _surface()
    model = _sh_model(len(obj.data.vertices), 49)
    live.attach_model(obj, model)
    assert live.set_model(obj, "sh49")
    d = recolour.normalize([0.2, -0.7, 0.4])
    live.recolour_direction(obj, d)
    got = live.read_colours(obj)
    want = model.evaluate(d)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert obj.data.attributes[live.ATTR].domain == "POINT"
    assert obj.data.attributes[live.ATTR].data_type == "FLOAT_COLOR"
    assert obj.data.materials[0].name.startswith(display.DISPLAY_MATERIAL)


def test_small_recolours_run_blas_on_one_thread(monkeypatch):
    from threadpoolctl import threadpool_info

    def blas_threads():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    obj = _surface()
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 49))
    assert live.set_model(obj, "sh49")
    seen = []
    colours = recolour.Recolourer.colours
    monkeypatch.setattr(recolour.Recolourer, "colours",
                        lambda self, d, *a: seen.append(blas_threads()) or colours(self, d, *a))
    before = blas_threads()
    live.recolour_direction(obj, recolour.normalize([0.2, -0.7, 0.4]))
    assert seen[-1] and all(n == 1 for n in seen[-1])
    assert blas_threads() == before                      # restored afterwards
    monkeypatch.setattr(live, "ONE_THREAD_WORK", 0)      # large models keep every thread
    live.recolour_direction(obj, recolour.normalize([0.2, -0.7, 0.4]))
    assert seen[-1] == before


def test_perspective_gives_per_vertex_directions():
    obj = _surface()
    model = _sh_model(len(obj.data.vertices), 16, seed=1)
    live.attach_model(obj, model)
    live.set_model(obj, "sh16")
    cam = _camera(ortho=False)
    live.recolour_camera(obj, cam)
    persp = live.read_colours(obj)
    pos = _world_positions(obj)
    eye = np.array(cam.matrix_world.translation)
    dirs = (eye - pos) / np.linalg.norm(eye - pos, axis=1, keepdims=True)
    np.testing.assert_allclose(persp, model.evaluate(dirs), rtol=1e-5, atol=1e-5)
    cam.data.type = "ORTHO"
    live.recolour_camera(obj, cam)
    ortho = live.read_colours(obj)
    back = np.array(cam.matrix_world)[:3, 2]
    np.testing.assert_allclose(ortho, model.evaluate(back / np.linalg.norm(back)),
                               rtol=1e-5, atol=1e-5)
    assert np.abs(persp - ortho).max() > 1e-2


def test_view_matrix_directions():
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    cam = np.eye(4)
    cam[:3, 3] = (0.0, 0.0, 5.0)
    vm = np.linalg.inv(cam)
    np.testing.assert_allclose(recolour.view_directions(vm, None, False), [0, 0, 1])
    d = recolour.view_directions(vm, pos, True)
    np.testing.assert_allclose(d[1], np.array([-1.0, 0, 5]) / np.sqrt(26))


@pytest.mark.parametrize("case", ["default", "small steps", "too large"])
def test_fast_paths_match_model_evaluate(monkeypatch, case):
    if case == "small steps":       # gathers and cache products a few vertices at a time
        monkeypatch.setattr(recolour, "GATHER_BYTES", 1024)
        monkeypatch.setattr(recolour, "CACHE_PRODUCT_BYTES", 16 * 1024)
    if case == "too large":         # models too large for a transposed or rebuilt copy
        monkeypatch.setattr(recolour, "TRANSPOSED_COPY_LIMIT", 0)
        monkeypatch.setattr(recolour, "PCA_CACHE_LIMIT", 0)
    from pvrt.addon.interp import InterpModel
    from pvrt.addon.pca import PCAModel
    from pvrt.addon.directions import fibonacci_sphere
    rng = np.random.default_rng(3)
    v, K = 300, 25
    dirs = recolour.normalize(rng.standard_normal((v, 3)))
    one = dirs[0]
    shm = _sh_model(v, K)
    pca = PCAModel(rng.standard_normal((v, 4)), rng.integers(0, 5, v),
                   rng.standard_normal((5, 4, K)), rng.standard_normal((5, 4, 4, K)))
    interp = InterpModel(rng.random((v, 64, 4)), fibonacci_sphere(64))
    for model in (shm, pca, interp):
        r = recolour.Recolourer(model)
        np.testing.assert_allclose(r.colours(one), model.evaluate(one), rtol=2e-4, atol=2e-4)
        np.testing.assert_allclose(r.colours(dirs), model.evaluate(dirs), rtol=2e-4, atol=2e-4)
        assert r.colours(one).dtype == np.float32 and r.colours(one).shape == (v, 4)


# an octahedron wound counter-clockwise seen from outside
_OCTA_POINTS = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                        np.float64)
_OCTA = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4],
                  [1, 0, 5], [2, 1, 5], [3, 2, 5], [0, 3, 5]])


def test_open_edge_share_finds_holes_and_flipped_faces():
    assert recolour.open_edge_share(_OCTA) == 0.0
    assert recolour.open_edge_share(_OCTA[1:]) == pytest.approx(3 / 21)   # one face missing
    flipped = _OCTA.copy()
    flipped[0] = flipped[0][::-1]
    assert recolour.open_edge_share(flipped) == pytest.approx(6 / 24)     # it and 3 neighbours
    assert recolour.open_edge_share(np.zeros((0, 3), int)) == 1.0


def test_facing_vertices_are_those_of_the_triangles_facing_the_eye():
    normals, corners = recolour.triangle_planes(_OCTA, _OCTA_POINTS)
    np.testing.assert_allclose(np.sign(np.einsum("ti,ti->t", normals, corners)), 1.0)  # outward
    above = recolour.facing_vertices(_OCTA, normals, corners, [0.1, 0.2, 10.0], 6)
    assert above.tolist() == [True] * 5 + [False]          # all but the bottom vertex
    # just outside one face, only its plane has the eye in front
    near = recolour.facing_vertices(_OCTA, normals, corners, [0.4, 0.4, 0.4], 6)
    assert near.tolist() == [True, True, False, False, True, False]
    mirrored = recolour.facing_vertices(_OCTA, *recolour.triangle_planes(
        _OCTA, _OCTA_POINTS, mirrored=True), [0.1, 0.2, 10.0], 6)
    assert mirrored.tolist() == [True] * 4 + [False, True]


def test_sh_dot_rows_equals_the_basis_product():
    rng = np.random.default_rng(5)
    for L in (0, 1, 3, 12, 39):
        v, K = 37, (L + 1) ** 2
        d = recolour.normalize(rng.standard_normal((v, 3)))
        standard = rng.standard_normal((K, 3, v)).astype(np.float32)
        want = np.einsum("kcv,kv->cv", standard, recolour.sh_basis_rows(d, L))
        coeffs = np.zeros((K, 3, 2 * v), np.float32)[:, :, ::2]            # a view
        coeffs[...] = recolour.to_scaled_layout(standard, L)
        out = np.full((3, 2 * v), 7.0, np.float32)
        got = recolour.sh_dot_rows(coeffs, d, L, out=out[:, 1::2])
        # two float32 sums of K terms of unit size: their rounding grows as sqrt(K)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=4e-6 * K ** 0.5)
        assert np.all(out[:, ::2] == 7.0)                          # only its view written


def test_pca_per_vertex_above_the_scaled_layouts_order_evaluates_the_model():
    from pvrt.addon.pca import PCAModel
    L = recolour.SCALED_MAX_ORDER + 1                  # its scales would leave float32
    with pytest.raises(ValueError, match="above the scaled layout"):
        recolour.scaled_layout(L)
    rng = np.random.default_rng(9)
    v, K = 6, (L + 1) ** 2
    model = PCAModel(rng.standard_normal((v, 2)), rng.integers(0, 2, v),
                     rng.standard_normal((2, 4, K)), rng.standard_normal((2, 2, 4, K)))
    dirs = recolour.normalize(rng.standard_normal((v, 3)))
    r = recolour.Recolourer(model)
    np.testing.assert_allclose(r.colours(dirs), model.evaluate(dirs), rtol=1e-5, atol=1e-4)
    assert r._pca_cache() is None


def _front_vertices(obj, eye):
    """Vertices of the polygons Blender itself finds facing ``eye`` (its own normals)."""
    mesh = obj.data
    m = np.array(obj.matrix_world)
    seen = np.zeros(len(mesh.vertices), bool)
    for p in mesh.polygons:
        centre = m[:3, :3] @ np.array(p.center) + m[:3, 3]
        normal = np.linalg.inv(m[:3, :3]).T @ np.array(p.normal)
        if normal @ (eye - centre) > 0:
            seen[list(p.vertices)] = True
    return seen


def test_perspective_recolour_skips_the_vertices_no_front_face_has(tmp_path):
    obj = _surface(subdivisions=2)
    v = len(obj.data.vertices)
    model = _sh_model(v, recolour.CULL_MIN_COEFFICIENTS, seed=2)
    model.coeffs[:, :, 1:] *= 0.1
    live.attach_model(obj, model)
    assert live.set_model(obj, model.name)
    assert obj.modifiers.get(live.MODIFIER) is None            # renders the Python colours
    assert live.recolourer(obj).culls
    cam = _camera(location=(0.5, -3.5, 0.8), rotation=(1.35, 0.0, 0.05))
    eye = np.array(cam.matrix_world.translation)
    seen = _front_vertices(obj, eye)
    assert 0.3 * v < seen.sum() < 0.8 * v
    live.write_colours(obj, np.tile([1.0, 0.0, 1.0, 1.0], (v, 1)).astype(np.float32))
    live.recolour_camera(obj, cam)
    got = live.read_colours(obj)
    dirs = recolour.normalize(eye - _world_positions(obj))
    np.testing.assert_allclose(got[seen], model.evaluate(dirs)[seen], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(got[~seen], np.tile([1.0, 0.0, 1.0, 1.0], ((~seen).sum(), 1)))
    # the kept colours of the vertices it skipped show nowhere in a render
    culled = _render(tmp_path, "culled")
    live.write_colours(obj, model.evaluate(dirs))
    full = _render(tmp_path, "full")
    assert (full[..., 3] > 0.3).sum() > 100
    np.testing.assert_allclose(culled, full, atol=1e-6)


def test_perspective_culling_follows_flipped_faces_an_eye_inside_and_rgb_models():
    obj = _surface(subdivisions=2)
    v = len(obj.data.vertices)
    magenta = np.tile([1.0, 0.0, 1.0, 1.0], (v, 1)).astype(np.float32)
    rgb = SHModel(_sh_model(v, recolour.CULL_MIN_COEFFICIENTS, seed=5).coeffs[:, :3])
    live.attach_model(obj, rgb)
    assert live.set_model(obj, rgb.name) and live.recolourer(obj).culls
    cam = _camera(location=(0.5, -3.5, 0.8), rotation=(1.35, 0.0, 0.05))
    eye = np.array(cam.matrix_world.translation)

    def recoloured():
        live.write_colours(obj, magenta)
        live.recolour_camera(obj, cam)
        return live.read_colours(obj), recolour.normalize(eye - _world_positions(obj))

    got, dirs = recoloured()                      # three channels merged into RGBA
    seen = _front_vertices(obj, eye)
    assert 0.3 * v < seen.sum() < 0.8 * v
    np.testing.assert_allclose(got[seen], recolour.rgba(rgb.evaluate(dirs)[seen]), atol=1e-5)
    assert np.all(got[~seen] == magenta[~seen])
    bpy.ops.object.mode_set(mode="EDIT")          # same counts, the other winding
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.mesh.flip_normals()
    bpy.ops.object.mode_set(mode="OBJECT")
    got, dirs = recoloured()
    flipped = _front_vertices(obj, eye)
    np.testing.assert_array_equal(live._corner_vertices(obj.data),
                                  [loop.vertex_index for loop in obj.data.loops])
    assert not np.array_equal(flipped, seen)
    np.testing.assert_allclose(got[flipped], recolour.rgba(rgb.evaluate(dirs)[flipped]),
                               atol=1e-5)
    assert np.all(got[~flipped] == magenta[~flipped])
    bpy.ops.object.mode_set(mode="EDIT")          # outward again: from inside none faces
    bpy.ops.mesh.flip_normals()
    bpy.ops.object.mode_set(mode="OBJECT")
    cam.location = np.array(obj.location) + 0.05  # inside: every vertex may show
    bpy.context.view_layer.update()
    eye = np.array(cam.matrix_world.translation)
    got, dirs = recoloured()
    np.testing.assert_allclose(got, recolour.rgba(rgb.evaluate(dirs)), atol=1e-5)


def test_masked_per_vertex_gathers_split_over_blocks_and_steps(monkeypatch):
    monkeypatch.setattr(recolour, "MIN_BLOCK_VERTICES", 64)
    monkeypatch.setattr(recolour.os, "cpu_count", lambda: 3)
    monkeypatch.setattr(recolour, "GATHER_BYTES", 4096)     # 7 vertices a gather at K = 36
    rng = np.random.default_rng(8)
    v = 600
    model = _sh_model(v, 36, seed=8)
    dirs = recolour.normalize(rng.standard_normal((v, 3)))
    seen = rng.random(v) < 0.5
    assert len(recolour.vertex_blocks(int(seen.sum()))) == 3
    got = recolour.Recolourer(model).colours(dirs, seen)
    np.testing.assert_allclose(got[seen], model.evaluate(dirs)[seen], rtol=1e-4, atol=1e-4)
    assert np.all(got[~seen] == 0.0)


def test_perspective_recolour_of_an_open_mesh_colours_every_vertex():
    obj = _surface(subdivisions=2)
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    obj.data.polygons[0].select = True
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.delete(type="ONLY_FACE")
    bpy.ops.object.mode_set(mode="OBJECT")
    v = len(obj.data.vertices)
    model = _sh_model(v, recolour.CULL_MIN_COEFFICIENTS, seed=3)
    live.attach_model(obj, model)
    assert live.set_model(obj, model.name)
    cam = _camera(location=(0.5, -3.5, 0.8), rotation=(1.35, 0.0, 0.05))
    eye = np.array(cam.matrix_world.translation)
    assert live.facing_vertices(obj, eye) is None
    live.recolour_camera(obj, cam)
    dirs = recolour.normalize(eye - _world_positions(obj))
    np.testing.assert_allclose(live.read_colours(obj), model.evaluate(dirs), rtol=1e-5, atol=1e-5)


def test_recolourers_zero_what_is_not_seen_and_key_their_cache_on_it():
    from pvrt.addon.element_colours import mix_matrix
    from pvrt.addon.interp import InterpModel
    from pvrt.addon.directions import fibonacci_sphere
    rng = np.random.default_rng(6)
    v = 50
    dirs = recolour.normalize(rng.standard_normal((v, 3)))
    seen = rng.random(v) < 0.5
    models = [_sh_model(v, 400, seed=4), _sh_model(v, 16, seed=4),
              InterpModel(rng.random((v, 64, 4), dtype=np.float32), fibonacci_sphere(64))]
    for model in models:
        r = recolour.Recolourer(model)
        got = r.colours(dirs, seen)
        np.testing.assert_allclose(got[seen], model.evaluate(dirs)[seen], rtol=1e-4, atol=1e-4)
        assert np.all(got[~seen] == 0.0)
        assert r.culls == (model.kind == "interp" or model.coeffs.shape[2] >= 400)
        np.testing.assert_allclose(r.colours(dirs), model.evaluate(dirs), rtol=1e-4, atol=1e-4)
    mixing = recolour.MixingRecolourer(models[0], [[0.2, 0.4, 0.6], [1.0, 0.5, 0.0], [0, 0, 1]])
    part = mixing.colours(dirs, seen)
    whole = mixing.colours(dirs)
    np.testing.assert_allclose(whole, models[0].evaluate(dirs) @ mix_matrix(
        mixing.colours_now), rtol=1e-4, atol=1e-4)
    assert np.all(part[~seen] == 0.0) and np.abs(whole[~seen]).max() > 0


def test_per_vertex_paths_run_in_blocks_on_threads(monkeypatch):
    import threading
    from pvrt.addon.pca import PCAModel
    monkeypatch.setattr(recolour, "MIN_BLOCK_VERTICES", 64)
    monkeypatch.setattr(recolour.os, "cpu_count", lambda: 3)
    # the PCA cache's products a few vertices at a time, some across two blocks
    monkeypatch.setattr(recolour, "CACHE_PRODUCT_BYTES", 37 * 4 * 36 * 4)
    assert [(s.start, s.stop) for s in recolour.vertex_blocks(300)] == [
        (0, 100), (100, 200), (200, 300)]
    assert recolour.vertex_blocks(100) == [slice(0, 100)]
    rng = np.random.default_rng(4)
    v, K = 300, 36
    dirs = recolour.normalize(rng.standard_normal((v, 3)))
    shm = _sh_model(v, K)
    pca = PCAModel(rng.standard_normal((v, 3)), rng.integers(0, 4, v),
                   rng.standard_normal((4, 4, K)), rng.standard_normal((4, 3, 4, K)))
    threads = []
    bands = recolour._scaled_bands                   # the basis of both per-vertex paths
    monkeypatch.setattr(recolour, "_scaled_bands", lambda d, L: threads.append(
        threading.current_thread().name) or bands(d, L))
    for model in (shm, pca):
        threads.clear()
        got = recolour.Recolourer(model).colours(dirs)
        np.testing.assert_allclose(got, model.evaluate(dirs), rtol=2e-4, atol=2e-4)
        assert len(threads) == 3 and any(t.startswith("pvrt-recolour") for t in threads)
    recolour.stop_threads()                                  # as unregister does
    assert not [t for t in threading.enumerate() if t.name.startswith("pvrt-recolour")]


def _keyframed_camera():
    cam = _camera()
    for frame, loc, rot in ((1, (4, -5, 3), (1.1, 0, 0.6)), (10, (-3, 2, 6), (0.3, 0.2, -2.0))):
        cam.location, cam.rotation_euler = loc, rot
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    return cam


def test_native_path_follows_the_scene_camera_with_scripts_off():
    prefs = bpy.context.preferences.filepaths
    old = prefs.use_scripts_auto_execute
    prefs.use_scripts_auto_execute = False
    try:
        obj = _surface()
        model = _sh_model(len(obj.data.vertices), 16, seed=2)
        live.attach_model(obj, model)
        live.set_model(obj, "sh16")
        mod = obj.modifiers[live.MODIFIER]
        assert mod.show_viewport and mod.show_render      # not live: viewport shows native
        cam = _keyframed_camera()
        scene = bpy.context.scene
        for frame in (1, 4, 10):
            for ctype in ("PERSP", "ORTHO"):
                cam.data.type = ctype
                scene.frame_set(frame)
                _native_matches(obj, model, cam)
    finally:
        prefs.use_scripts_auto_execute = old


def _native_matches(obj, model, cam) -> None:
    """The native colours are the model's for ``cam``, orthographic or perspective."""
    dirs = recolour.camera_directions(np.array(cam.matrix_world), _world_positions(obj),
                                      cam.data.type == "PERSP")
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True), model.evaluate(dirs),
                               rtol=1e-4, atol=1e-4)


def test_native_path_follows_camera_types_and_cameras_added_after_it():
    """Shown with no scene camera, the native path then follows an orthographic camera added
    later, its type changed without a frame change, and the scene's camera switched."""
    bpy.context.scene.camera = None
    obj = _surface()
    model = _sh_model(len(obj.data.vertices), 16, seed=3)
    live.attach_model(obj, model)
    assert live.set_model(obj, "sh16")
    bpy.context.view_layer.update()
    ortho = _camera(ortho=True)
    _native_matches(obj, model, ortho)
    ortho.data.type = "PERSP"
    bpy.context.view_layer.update()
    _native_matches(obj, model, ortho)
    ortho.data.type = "ORTHO"
    persp = _camera(ortho=False, location=(-3.0, 2.0, 6.0), rotation=(0.3, 0.2, -2.0))
    _native_matches(obj, model, persp)
    bpy.context.scene.camera = ortho
    bpy.context.view_layer.update()
    _native_matches(obj, model, ortho)
    assert live._native_fcurves(obj) == []


def test_older_native_groups_are_rebuilt_for_surfaces_with_and_without_a_frame():
    """Two surfaces on one older native group, one from before the model frame was recorded:
    both get this add-on's group, with no driver left, and show the scene camera's colours."""
    model = None
    surfaces = []
    for location in ((0.0, 0.0, 0.0), (3.0, 0.0, 0.0)):
        obj = _surface(location=location, scale=(1.0, 1.0, 1.0))
        model = model or _sh_model(len(obj.data.vertices), 16, seed=5)
        live.attach_model(obj, model)
        assert live.set_model(obj, "sh16")
        surfaces.append(obj)
    old = surfaces[0].modifiers[live.MODIFIER].node_group
    assert surfaces[1].modifiers[live.MODIFIER].node_group is old
    old["pvrt_version"] = display.NATIVE_VERSION - 1
    for name in display.FRAME_PROPERTIES + live.ANCHOR_PROPERTIES:
        surfaces[0].pop(name, None)                     # saved before the frame was recorded
    assert live.model_frame(surfaces[0]) is None
    for obj in surfaces:
        fc = obj.driver_add(f'modifiers["{live.MODIFIER}"].show_in_editmode')  # a driver left
        fc.data_path = f'modifiers["{live.MODIFIER}"]["Socket_1"]'
    assert sorted(o.name for o in live.renew_native_groups()) == sorted(o.name for o in surfaces)
    cam = _camera(ortho=True)
    for obj in surfaces:
        ng = obj.modifiers[live.MODIFIER].node_group
        assert ng is not old and ng["pvrt_version"] == display.NATIVE_VERSION
        assert live._native_fcurves(obj) == []
        _native_matches(obj, model, cam)
    assert live.renew_native_groups() == []


def _turn():
    """A move, turn and uniform scale (4, 4)."""
    from mathutils import Euler, Matrix

    return np.array(Matrix.Translation((1.0, 2.0, -0.5)) @
                    Euler((0.4, -0.9, 2.1)).to_matrix().to_4x4() @ Matrix.Scale(1.7, 4))


@pytest.mark.parametrize("ortho", [False, True])
def test_colours_turn_with_the_surface_moved_after_the_fit(ortho):
    """Surface and camera moved, turned and scaled together after the fit: the numpy path and
    the native one show the colours they showed before. The surface alone turned and
    stretched: the model's colours for the view direction taken into its frame."""
    from mathutils import Matrix

    obj = _surface()
    model = _sh_model(len(obj.data.vertices), 16, seed=4)
    live.attach_model(obj, model)
    assert live.set_model(obj, "sh16")
    baked = np.array(obj.matrix_world)
    cam = _camera(ortho=ortho)
    live.recolour_camera(obj, cam)
    before = live.read_colours(obj)
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True), before, atol=1e-4)
    for o in (obj, cam):
        o.matrix_world = Matrix((_turn() @ np.array(o.matrix_world)).tolist())
    bpy.context.view_layer.update()
    live.recolour_camera(obj, cam)
    np.testing.assert_allclose(live.read_colours(obj), before, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True), before, atol=1e-4)
    assert np.abs(model.evaluate(recolour.camera_directions(
        np.array(cam.matrix_world), _world_positions(obj), not ortho)) - before).max() > 0.05

    obj.rotation_euler, obj.scale = (0.3, -1.2, 0.5), (2.0, 0.7, 1.3)
    bpy.context.view_layer.update()
    live.recolour_camera(obj, cam)
    now = np.array(obj.matrix_world)
    to_frame = baked[:3, :3] @ np.linalg.inv(now[:3, :3])
    dirs = recolour.camera_directions(np.array(cam.matrix_world), _world_positions(obj),
                                      not ortho) @ to_frame.T
    want = model.evaluate(recolour.normalize(dirs))
    np.testing.assert_allclose(live.read_colours(obj), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True), want, atol=1e-4)


@pytest.mark.parametrize("live_on", [False, True])
def test_colours_stay_through_apply_transform(live_on):
    """Apply Transform moves the object's matrix into its vertices: the frame follows, for
    the native path (not live) and the numpy one (live); an edit of some vertices does not
    move it."""
    obj = _surface()
    model = _sh_model(len(obj.data.vertices), 16, seed=6)
    live.attach_model(obj, model)
    assert live.set_model(obj, "sh16")
    live.set_live(obj, live_on)
    obj.rotation_euler, obj.scale = (0.3, -1.2, 0.5), (2.0, 0.7, 1.3)
    bpy.context.view_layer.update()
    cam = _camera(ortho=True)

    def shown():
        if live_on:
            live.recolour_camera(obj, cam)
            return live.read_colours(obj)
        return live.read_colours(obj, evaluated=True)

    before = shown()
    for o in bpy.context.view_layer.objects:
        o.select_set(o == obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.transform_apply(location=True, rotation=True, scale=True)
    bpy.context.view_layer.update()
    assert np.allclose(np.array(obj.matrix_world), np.eye(4))
    np.testing.assert_allclose(shown(), before, atol=1e-4)
    frame = live.model_frame(obj)
    obj.data.vertices[0].co.x += 0.2                     # an edit: the frame stays
    obj.data.update()
    bpy.context.view_layer.update()
    np.testing.assert_allclose(live.model_frame(obj), frame)
    live.set_live(obj, False)


def _apply_transform(obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(o == obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.transform_apply(location=True, rotation=True, scale=True)
    bpy.context.view_layer.update()


@pytest.mark.parametrize("shape", ["flat", "far"])
def test_apply_transform_of_a_flat_surface_or_one_far_out(shape):
    """A flat surface (its anchors leave the map undetermined) and one a thousand times its
    size from the origin (float32 positions): Apply Transform keeps their colours."""
    if shape == "flat":
        bpy.ops.mesh.primitive_grid_add(x_subdivisions=6, y_subdivisions=6, size=2.0)
        obj = bpy.context.object
    else:
        obj = _surface(location=(1000.0, -800.0, 600.0), scale=(1.0, 1.0, 1.0))
        _apply_transform(obj)                            # its vertices out there
    model = _sh_model(len(obj.data.vertices), 16, seed=8)
    live.attach_model(obj, model)
    assert live.set_model(obj, "sh16")
    obj.rotation_euler, obj.scale = (0.7, 0.2, -0.4), (1.5, 1.0, 0.8)
    bpy.context.view_layer.update()
    cam = _camera(ortho=True)
    live.recolour_camera(obj, cam)
    before, native_before = live.read_colours(obj), live.read_colours(obj, evaluated=True)
    _apply_transform(obj)
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True), native_before, atol=1e-4)
    live.recolour_camera(obj, cam)
    np.testing.assert_allclose(live.read_colours(obj), before, atol=1e-4)


def test_turning_one_shell_of_a_surface_does_not_turn_the_others_colours():
    """Two shells (an isosurface with an inner one): the outer turned alone is an edit, not
    a transform of the mesh, so the inner shell keeps its colours."""
    outer = _surface(subdivisions=3, location=(0, 0, 0), scale=(1, 1, 1))
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1, radius=0.3)
    inner = bpy.context.object
    for o in bpy.context.view_layer.objects:
        o.select_set(o in (outer, inner))
    bpy.context.view_layer.objects.active = outer
    bpy.ops.object.join()
    obj = bpy.context.object
    co = np.array([v.co for v in obj.data.vertices])
    on_outer = np.linalg.norm(co, axis=1) > 0.5
    model = _sh_model(len(co), 16, seed=9)
    live.attach_model(obj, model)
    assert live.set_model(obj, "sh16")
    _camera(ortho=True)
    frame, before = live.model_frame(obj), live.read_colours(obj, evaluated=True)
    from mathutils import Matrix
    turn = np.array(Matrix.Rotation(0.8, 3, "Z"))
    co[on_outer] = co[on_outer] @ turn.T
    obj.data.vertices.foreach_set("co", co.astype(np.float32).ravel())
    obj.data.update()
    bpy.context.view_layer.update()
    np.testing.assert_allclose(live.model_frame(obj), frame)
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True)[~on_outer],
                               before[~on_outer], atol=1e-6)


@pytest.mark.parametrize("shape", ["solid", "flat"])
def test_the_frame_follows_the_whole_mesh_turned_in_place(shape):
    """The whole mesh turned and scaled in object space (as in Edit Mode): the frame turns
    with it, for a flat mesh too (its anchors leave the map off its plane open: the plane's
    normal turns with the plane)."""
    if shape == "flat":
        bpy.ops.mesh.primitive_grid_add(x_subdivisions=6, y_subdivisions=6, size=2.0)
        obj = bpy.context.object
    else:
        obj = _surface()
    model = _sh_model(len(obj.data.vertices), 16, seed=11)
    live.attach_model(obj, model)
    assert live.set_model(obj, "sh16")
    frame = live.model_frame(obj)
    from mathutils import Euler
    a = 1.3 * np.array(Euler((0.4, -0.9, 2.1)).to_matrix())
    co = np.empty(3 * len(obj.data.vertices), np.float32)
    obj.data.vertices.foreach_get("co", co)
    turned = co.reshape(-1, 3).astype(np.float64) @ a.T + np.array([0.2, -0.1, 0.3])
    obj.data.vertices.foreach_set("co", turned.astype(np.float32).ravel())
    obj.data.update()
    bpy.context.view_layer.update()
    np.testing.assert_allclose(live.model_frame(obj), frame @ np.linalg.inv(a), atol=1e-5)
    cam = _camera(ortho=True)
    back = live.model_frame(obj) @ np.linalg.inv(np.array(obj.matrix_world)[:3, :3]) @ \
        np.array(cam.matrix_world)[:3, 2]
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True),
                               model.evaluate(recolour.normalize(back)), atol=1e-4)


def test_the_gpu_material_and_an_opened_file_see_the_frame_follow(tmp_path):
    """The frame the depsgraph handler writes reaches the evaluated object (the GPU
    material's object attributes); a file whose mesh was transformed with the add-on off is
    put right when opened."""
    obj = _surface()
    name = obj.name
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 16, seed=10))
    assert live.set_model(obj, "gpu16")
    obj.rotation_euler.z = 0.9
    bpy.context.view_layer.update()
    _apply_transform(obj)
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    for prop in live.FRAME_PROPERTIES:
        np.testing.assert_allclose(list(evaluated[prop]), list(obj[prop]))
    # frame diag(1, 1.5, 1) (the matrix at the attach), then the turn and that scale applied
    np.testing.assert_allclose(live.model_frame(obj)[:2, :2],
                               np.array([[np.cos(0.9), np.sin(0.9)],
                                         [-np.sin(0.9), np.cos(0.9)]]), atol=1e-5)
    frame = live.model_frame(obj)
    live.remove_handlers([("depsgraph_update_post", live.on_depsgraph_update_post)])
    try:
        obj.rotation_euler.z = -0.6
        bpy.context.view_layer.update()
        _apply_transform(obj)
        np.testing.assert_allclose(live.model_frame(obj), frame)      # not seen
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "turned.blend"))
    finally:
        live.install_handlers(live._HANDLERS)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "turned.blend"))
    obj = bpy.data.objects[name]
    turn = np.array([[np.cos(-0.6), -np.sin(-0.6), 0], [np.sin(-0.6), np.cos(-0.6), 0],
                     [0, 0, 1]])
    np.testing.assert_allclose(live.model_frame(obj), frame @ turn.T, atol=1e-5)


def test_the_model_frame_is_the_first_attach_unless_recorded():
    obj = _surface()
    v = len(obj.data.vertices)
    live.attach_model(obj, _sh_model(v, 9))
    np.testing.assert_allclose(live.model_frame(obj), np.array(obj.matrix_world)[:3, :3])
    obj.rotation_euler.z = 0.5
    live.attach_model(obj, _sh_model(v, 16))                 # a second model: the same frame
    np.testing.assert_allclose(live.model_frame(obj), np.diag([1.0, 1.5, 1.0]))
    frame = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    live.set_model(obj, "sh16")
    live.set_model_frame(obj, frame)                         # the bake's (pipeline.fit_surface)
    np.testing.assert_allclose(live.model_frame(obj), frame)
    mod = obj.modifiers[live.MODIFIER]
    got = [compat.modifier_input(mod, live._native_key(mod.node_group, name))
           for name in display.NATIVE_FRAME_INPUTS]
    np.testing.assert_allclose(np.array(got).T, frame)
    cam = _camera(ortho=True)                  # the native colours follow at once
    back = frame @ np.linalg.inv(np.array(obj.matrix_world)[:3, :3]) @ \
        np.array(cam.matrix_world)[:3, 2]
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True),
                               live.get_model(obj, "sh16").evaluate(recolour.normalize(back)),
                               atol=1e-4)
    # a surface of a file from before the frame (no properties): set_model records one, so
    # the GPU material's object attributes read it
    for name in live.FRAME_PROPERTIES:
        del obj[name]
    assert live.set_model(obj, "gpu16")
    np.testing.assert_allclose(live.model_frame(obj), np.array(obj.matrix_world)[:3, :3],
                               atol=1e-6)


def test_groups_and_materials_of_another_version_are_built_once():
    """A file's native group and GPU material of an older version keep their names: they are
    renamed out of the way, not built again under a new name at every model change."""
    old_group = bpy.data.node_groups.new(display.NATIVE_GROUP.format(K=16), "GeometryNodeTree")
    old_group["pvrt_version"] = display.NATIVE_VERSION - 1
    old_mat = bpy.data.materials.new(display.GPU_MATERIAL.format(K=16))
    old_mat["pvrt_role"] = "gpu"
    obj = _surface(subdivisions=1)
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 16))
    for _ in range(3):
        assert live.set_model(obj, "sh16") and live.set_model(obj, "gpu16")
    assert live.set_model(obj, "sh16")
    groups = [g.name for g in bpy.data.node_groups if g.name.startswith("PVRT Native SH16")]
    assert sorted(groups) == ["PVRT Native SH16", "PVRT Native SH16 (old)"]
    assert obj.modifiers[live.MODIFIER].node_group.name == "PVRT Native SH16"
    mats = [m.name for m in bpy.data.materials if m.name.startswith("PVRT GPU SH16")]
    assert sorted(mats) == ["PVRT GPU SH16", "PVRT GPU SH16 (old)"]


def test_non_native_modes_remove_the_modifier_and_say_so():
    obj = _surface(subdivisions=1)
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 16))
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 225))
    live.set_model(obj, "sh16")
    assert live.MODIFIER in obj.modifiers
    live.set_model(obj, "sh225")
    assert live.MODIFIER not in obj.modifiers
    assert "native path only up to" in obj["pvrt_live_status"]


def test_watcher_recolours_only_on_change_and_backs_off():
    obj = _surface(subdivisions=1)
    model = _sh_model(len(obj.data.vertices), 9)
    live.attach_model(obj, model)
    assert live.watch_tick(views=[]) is None          # nothing live: timer stops
    live.set_live(obj, True)
    assert live.watcher_running()
    cam = np.eye(4)
    cam[:3, 3] = (0.0, -6.0, 0.0)
    cam[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]    # looking along +Y
    vm = np.linalg.inv(cam)

    def views(m, persp=False):
        return [((1, 2), (tuple(np.round(m, 7).ravel()), persp), m, persp)]

    n0 = live._watch["recolours"]
    assert live.watch_tick(views(vm)) == live.MIN_INTERVAL
    assert live._watch["recolours"] == n0 + 1
    np.testing.assert_allclose(live.read_colours(obj), model.evaluate(cam[:3, 2]),
                               rtol=1e-5, atol=1e-5)
    intervals = [live.watch_tick(views(vm)) for _ in range(20)]
    assert live._watch["recolours"] == n0 + 1         # nothing moved: no recolour
    assert all(b >= a for a, b in zip(intervals, intervals[1:]))
    assert intervals[-1] == live.MAX_INTERVAL
    cam[:3, 3] = (1.0, -6.0, 0.5)
    assert live.watch_tick(views(np.linalg.inv(cam), True)) == live.MIN_INTERVAL
    assert live._watch["recolours"] == n0 + 2
    # the surface turned, the view still: recoloured for that view
    obj.rotation_euler.z = 0.8
    bpy.context.view_layer.update()
    assert live.watch_tick(views(np.linalg.inv(cam), True)) == live.MIN_INTERVAL
    assert live._watch["recolours"] == n0 + 3
    frame = live.model_frame(obj) @ np.linalg.inv(np.array(obj.matrix_world)[:3, :3])
    dirs = recolour.camera_directions(cam, _world_positions(obj), True) @ frame.T
    np.testing.assert_allclose(live.read_colours(obj), model.evaluate(recolour.normalize(dirs)),
                               rtol=1e-5, atol=1e-5)
    live.watch_tick(views(np.linalg.inv(cam), True))
    assert live._watch["recolours"] == n0 + 3
    # the view that moved last closed: a turn recolours for one still open, and only the
    # surface that turned
    other = _surface(subdivisions=1)
    live.attach_model(other, model)
    live.set_live(other, True)
    front = np.linalg.inv(vm)
    open_view = [((3, 4), (tuple(np.round(vm, 7).ravel()), False), vm, False)]
    live.watch_tick(open_view + views(np.linalg.inv(cam), True))
    cam[:3, 3] = (2.0, -6.0, 0.5)
    live.watch_tick(views(np.linalg.inv(cam), True) + open_view)     # moved last
    assert live._watch["view"] == (1, 2)
    live.watch_tick(open_view)                          # then closed
    kept = live.read_colours(other)
    obj.rotation_euler.z = 1.6
    bpy.context.view_layer.update()
    live.watch_tick(open_view)
    frame = live.model_frame(obj) @ np.linalg.inv(np.array(obj.matrix_world)[:3, :3])
    np.testing.assert_allclose(live.read_colours(obj),
                               model.evaluate(recolour.normalize(frame @ front[:3, 2])),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(live.read_colours(other), kept)
    live.set_live(other, False)
    live.set_live(obj, False)
    assert live._watch["view"] is None and not live._watch["placed"]
    assert not live.watcher_running()


def test_register_unregister_100_times_leaves_nothing_behind():
    lead_registered = ops_live.PVRT_OT_live_toggle.is_registered
    if lead_registered:
        ops_live.unregister()
    for _ in range(100):
        ops_live.register()
        ops_live.unregister()
    assert live.handlers_installed() == []
    assert not live.watcher_running()
    assert not hasattr(bpy.types, "PVRT_OT_live_toggle")
    assert not hasattr(bpy.types.Object, "pvrt_preview")
    for cls in ops_live.CLASSES:
        assert not cls.is_registered
    ops_live.register()
    assert sorted(live.handlers_installed()) == sorted(
        f"{a}:{f.__name__}" for a, f in live._HANDLERS)
    if not lead_registered:
        # leave it as the module fixture expects (it unregisters at the end)
        pass


def test_gpu_mode_reports_the_attribute_limit():
    obj = _surface(subdivisions=1)
    v = len(obj.data.vertices)
    for K in (9, 16, 49):
        live.attach_model(obj, _sh_model(v, K))
    assert not live.set_model(obj, "gpu49")
    assert "cannot fit" in obj["pvrt_live_status"]
    assert not any(m.name.startswith("PVRT GPU SH49") for m in bpy.data.materials)
    for K, n_attr in ((9, 12), (16, 14)):
        assert live.set_model(obj, f"gpu{K}")
        mat = obj.data.materials[0]
        nodes = [n for n in mat.node_tree.nodes if n.type == "ATTRIBUTE"]
        names = {n.attribute_name for n in nodes if n.attribute_type == "GEOMETRY"}
        assert len(names) == n_attr <= recolour.GPU_MAX_ATTRIBUTES
        assert all(n in obj.data.attributes for n in names)
        # the model frame: object properties (uniforms), not mesh attributes
        assert {n.attribute_name for n in nodes if n.attribute_type == "OBJECT"} == \
            set(display.FRAME_PROPERTIES)
    plan = recolour.gpu_plan(16)
    assert plan["alpha_coefficients"] == 8 and "alpha from 8 of 16" in plan["message"]


def test_gpu_reference_uses_the_packed_layout():
    rng = np.random.default_rng(5)
    coeffs = rng.standard_normal((7, 4, 16)).astype(np.float32)
    packed = recolour.pack_coefficients(coeffs)
    np.testing.assert_array_equal(packed[2, 1, 3], coeffs[3, 2, 4:8])
    d = recolour.normalize(rng.standard_normal((7, 3)))
    ref = recolour.gpu_reference(coeffs, d)
    b = sh.sh_basis(d, 3)
    np.testing.assert_allclose(ref[:, :3], np.einsum("vck,vk->vc", coeffs[:, :3], b),
                               rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ref[:, 3], (coeffs[:, 3, :8] * b[:, :8]).sum(1),
                               rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("L", [0, 1, 2, 6, 19, 30])
def test_scalar_basis_of_one_direction_equals_sh_basis(L):
    rng = np.random.default_rng(L)
    dirs = recolour.normalize(rng.standard_normal((40, 3)))
    dirs = np.vstack([dirs, [[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]]])  # poles, equator
    got = np.stack([recolour.sh_basis_one(d, L) for d in dirs])
    assert got.dtype == np.float32 and got.shape == (len(dirs), (L + 1) ** 2)
    np.testing.assert_allclose(got, sh.sh_basis(dirs, L), rtol=0, atol=2e-6)


def test_node_basis_matches_numpy_basis():
    """The unrolled Math-node basis (GN) equals sh.sh_basis, through the native group."""
    obj = _surface(subdivisions=1, location=(0, 0, 0), scale=(1, 1, 1))
    v = len(obj.data.vertices)
    K = 49
    eye = np.zeros((v, 4, K), np.float32)
    for k in range(4):
        eye[:, k, k] = 1.0          # channel c shows basis function c ... and below more
    live.attach_model(obj, SHModel(eye))
    live.set_model(obj, "sh49")
    _camera(ortho=True, location=(0, 0, 0), rotation=(0.4, 0.3, 0.2))
    got = live.read_colours(obj, evaluated=True)
    back = np.array(bpy.context.scene.camera.matrix_world)[:3, 2]
    np.testing.assert_allclose(got, np.tile(sh.sh_basis(back, 6)[:4], (v, 1)), atol=1e-5)
    # all 49 functions: per-vertex directions of a perspective camera at the origin
    rng = np.random.default_rng(0)
    coeffs = rng.standard_normal((v, 4, K)).astype(np.float32)
    live.attach_model(obj, SHModel(coeffs))
    live.set_model(obj, "sh49")
    bpy.context.scene.camera.data.type = "PERSP"
    bpy.context.view_layer.update()
    got = live.read_colours(obj, evaluated=True)
    dirs = recolour.normalize(-_world_positions(obj))
    np.testing.assert_allclose(got, SHModel(coeffs).evaluate(dirs), rtol=1e-4, atol=1e-4)


def test_load_post_resumes_the_watcher(tmp_path):
    obj = _surface(subdivisions=1)
    model = _sh_model(len(obj.data.vertices), 16)
    path = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    live.attach_model(obj, model, path=tmp_path / "scene_pvrt" / "fit" / "sh16.npz")
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 121, seed=4),
                      path=tmp_path / "scene_pvrt" / "fit" / "sh121.npz")
    live.set_model(obj, "sh16")
    live.set_live(obj, True)
    assert not obj.modifiers[live.MODIFIER].show_viewport
    d = recolour.normalize([0.0, -1.0, 0.2])
    live.recolour_direction(obj, d)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    assert not obj.modifiers[live.MODIFIER].show_viewport    # restored after saving
    name = obj.name
    live.stop_watcher()
    bpy.ops.wm.read_homefile(use_empty=True)
    assert not live.watcher_running()
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects[name]
    assert live.watcher_running()
    assert not obj.modifiers[live.MODIFIER].show_viewport
    assert set(live.model_names(obj)) == {"sh16", "sh121"}
    assert live.models_of(obj) == {}                         # loaded lazily, when shown
    live.recolour_direction(obj, d, name="sh121")
    np.testing.assert_allclose(live.read_colours(obj),
                               _sh_model(len(obj.data.vertices), 121, seed=4).evaluate(d),
                               rtol=1e-5, atol=1e-5)
    live.set_live(obj, False)
    assert not live.watcher_running()


def test_saved_file_shows_native_colours_without_the_addon(tmp_path):
    """The file as saved: native modifier visible in the viewport, last colours in the mesh."""
    obj = _surface(subdivisions=1)
    model = _sh_model(len(obj.data.vertices), 16)
    live.attach_model(obj, model)
    live.set_model(obj, "sh16")
    live.set_live(obj, True)
    cam = _camera()
    path = tmp_path / "native.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    name, cam_name = obj.name, cam.name
    live.stop_watcher()
    bpy.ops.wm.read_homefile(use_empty=True)
    # what a Blender without the add-on loads (no load_post of ours)
    bpy.app.handlers.load_post.remove(live.on_load_post)
    try:
        bpy.ops.wm.open_mainfile(filepath=str(path))
    finally:
        bpy.app.handlers.load_post.append(live.on_load_post)
    obj = bpy.data.objects[name]
    assert obj.modifiers[live.MODIFIER].show_viewport
    _native_matches(obj, model, bpy.data.objects[cam_name])             # a perspective one
    assert np.abs(live.read_colours(obj)).max() > 0           # last colours, not black


def _render(tmp_path, name, size=24):
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = 1
    sc.cycles.use_denoising = False
    sc.cycles.seed = 0
    sc.render.resolution_x = sc.render.resolution_y = size
    sc.render.resolution_percentage = 100
    sc.render.film_transparent = True
    sc.view_settings.view_transform = "Standard"
    sc.render.image_settings.file_format = "OPEN_EXR"
    sc.render.image_settings.color_depth = "32"
    sc.render.filepath = str(tmp_path / f"{name}.exr")
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(tmp_path / f"{name}.exr"))
    px = np.array(img.pixels[:], np.float32).reshape(size, size, 4)
    bpy.data.images.remove(img)
    return px


def test_display_and_gpu_materials_render_the_colour_in_cycles(tmp_path):
    """Premultiplied colour over the background, no double counting of the far side; the
    per-pixel SH material equals the per-vertex colours for an orthographic view."""
    obj = _surface(subdivisions=3, location=(0, 0, 0), scale=(1, 1, 1))
    v = len(obj.data.vertices)
    y00 = sh.sh_basis(np.array([0.0, 0.0, 1.0]), 0)[0]
    coeffs = np.zeros((v, 4, 16), np.float32)
    coeffs[:, :, 0] = np.array([0.3, 0.2, 0.1, 0.6]) / y00      # constant over directions
    model = SHModel(coeffs)
    live.attach_model(obj, model)
    live.set_model(obj, "sh16")
    obj.modifiers[live.MODIFIER].show_render = False            # the Python colours
    cam = _camera(ortho=True, location=(0.0, -5.0, 0.0), rotation=(np.pi / 2, 0, 0))
    cam.data.ortho_scale = 2.5
    live.recolour_camera(obj, cam)
    px = _render(tmp_path, "display")
    centre = px[9:15, 9:15].reshape(-1, 4)
    np.testing.assert_allclose(centre, np.tile([0.3, 0.2, 0.1, 0.6], (len(centre), 1)),
                               atol=2e-3)
    assert np.abs(px[0, 0]).max() < 1e-6                         # background stays clear
    # a view-dependent model: GPU material (per pixel) vs display material (per vertex)
    rng = np.random.default_rng(7)
    coeffs[:, :, 1:] = 0.05 * rng.standard_normal((v, 4, 15))
    coeffs[:, 3, 8:] = 0.0             # the GPU material reads alpha from 8 coefficients
    live.attach_model(obj, SHModel(coeffs))
    live.set_model(obj, "sh16")
    obj.modifiers[live.MODIFIER].show_render = False
    live.recolour_camera(obj, cam)
    per_vertex = _render(tmp_path, "vertex")
    assert live.set_model(obj, "gpu16")
    per_pixel = _render(tmp_path, "pixel")
    inside = per_vertex[..., 3] > 0.3
    assert inside.sum() > 100
    np.testing.assert_allclose(per_pixel[inside], per_vertex[inside], atol=2e-3)
    # surface and camera turned together after the fit: the same pictures (each path takes
    # the view direction into the model frame)
    from mathutils import Matrix

    turn = Matrix.Rotation(1.2, 4, "Z") @ Matrix.Rotation(-0.5, 4, "X")
    obj.matrix_world = turn @ obj.matrix_world
    cam.matrix_world = turn @ cam.matrix_world
    bpy.context.view_layer.update()
    np.testing.assert_allclose(_render(tmp_path, "turned_pixel")[inside], per_pixel[inside],
                               atol=2e-3)
    assert live.set_model(obj, "sh16")
    obj.modifiers[live.MODIFIER].show_render = False
    live.recolour_camera(obj, cam)
    np.testing.assert_allclose(_render(tmp_path, "turned_vertex")[inside], per_vertex[inside],
                               atol=2e-3)


def _assert_follows_the_scene_camera(obj, model, live_on=True):
    """Live on (or off: the tests run Blender in the background, as ``blender -b -a``
    does), a keyframed camera: at each frame the colours are the model's for it."""
    live.set_live(obj, live_on)
    cam = _keyframed_camera()
    for frame in (1, 7):
        bpy.context.scene.frame_set(frame)
        dirs = recolour.camera_directions(np.array(cam.matrix_world), _world_positions(obj),
                                          True)
        np.testing.assert_allclose(live.read_colours(obj), model.evaluate(dirs),
                                   rtol=1e-5, atol=1e-5)
    live.set_live(obj, False)


def test_frame_change_recolours_non_native_modes_for_the_scene_camera():
    obj = _surface(subdivisions=1)
    model = _sh_model(len(obj.data.vertices), 225, seed=9)
    live.attach_model(obj, model)
    live.set_model(obj, "sh225")
    assert live.MODIFIER not in obj.modifiers
    _assert_follows_the_scene_camera(obj, model)
    # Blender in the background renders: its frames follow the camera with the preview off
    _assert_follows_the_scene_camera(obj, model, live_on=False)
    assert bpy.app.background and live.scene_camera_surfaces(bpy.context.scene) == [obj]


def test_sidebar_properties_and_toggle_operator():
    obj = _surface(subdivisions=1)
    v = len(obj.data.vertices)
    live.attach_model(obj, _sh_model(v, 9))
    live.attach_model(obj, _sh_model(v, 49))
    bpy.context.view_layer.objects.active = obj
    props = obj.pvrt_preview
    assert (props.mode, props.order) == ("SH", "sh9")     # what Start would show first
    props.mode = "SH"                                     # and picking its mode shows it
    assert props.order == "sh9" and obj["pvrt_live_model"] == "sh9"
    props.order = "sh49"
    assert obj["pvrt_live_model"] == "sh49"
    props.order = "sh9"
    assert obj["pvrt_live_model"] == "sh9"
    props.mode = "GPU"
    assert obj["pvrt_live_model"] == "gpu9"
    props.order = "gpu49"
    assert obj["pvrt_live_model"] == "gpu9" and "cannot fit" in obj["pvrt_live_status"]
    props.mode = "PCA"
    assert "no fitted model" in obj["pvrt_live_status"]
    assert bpy.ops.pvrt.live_toggle() == {"FINISHED"}
    assert live.is_live(obj) and live.watcher_running()
    assert bpy.ops.pvrt.live_toggle() == {"FINISHED"}
    assert not live.is_live(obj) and not live.watcher_running()


def test_sidebar_mode_and_order_name_the_shown_model_after_a_refit():
    """Mode and order are read from the shown model: a refit that shows another model (or a
    mode with nothing fitted) cannot leave them naming the one shown before."""
    from pvrt.addon.pca import PCAModel

    obj = _surface(subdivisions=1)
    v = len(obj.data.vertices)
    for K in (9, 16, 49):
        live.attach_model(obj, _sh_model(v, K))
    props = obj.pvrt_preview
    props.mode = "SH"
    props.order = "sh16"
    assert (props.mode, props.order, obj["pvrt_live_model"]) == ("SH", "sh16", "sh16")
    props.mode = "SH"                                     # the same mode again: same order
    assert obj["pvrt_live_model"] == "sh16"
    rng = np.random.default_rng(3)
    pca = PCAModel(rng.standard_normal((v, 2)), rng.integers(0, 3, v),
                   rng.standard_normal((3, 4, 16)), rng.standard_normal((3, 2, 4, 16)))
    live.attach_model(obj, pca, name="pca2x3sh16")        # as pipeline.fit_modes does
    live.set_model(obj, "pca2x3sh16")
    assert (props.mode, props.order) == ("PCA", "pca2x3sh16")
    live.attach_model(obj, _sh_model(v, 4))               # sh4 sorts first among SH
    live.set_model(obj, "sh49")
    assert (props.mode, props.order) == ("SH", "sh49")
    props.mode = "INTERP"                                 # nothing fitted: said, not shown
    assert (props.mode, props.order) == ("INTERP", "NONE")
    assert obj["pvrt_live_model"] == "sh49" and "no fitted model" in obj["pvrt_live_status"]
    live.set_model(obj, "sh16")                           # a refit shows another model:
    assert (props.mode, props.order) == ("SH", "sh16")    # the pick is over
    props.mode = "INTERP"
    assert props.mode == "INTERP"
    live.set_model(obj, "sh49")
    props.mode = "PCA"
    assert (props.mode, props.order, obj["pvrt_live_model"]) == ("PCA",) + ("pca2x3sh16",) * 2
    props.mode = "SH"                                     # its largest, as before
    assert (props.mode, props.order, obj["pvrt_live_model"]) == ("SH",) + ("sh49",) * 2


def test_each_model_is_listed_under_the_mode_that_shows_it(monkeypatch):
    from pvrt.operators import live as live_ui

    names = ["sh9", "sh100", "shc49", "pca48x16", "pca8x4sh400", "sh9+r10", "pca8x4+r200",
             "interp", "auto"]
    monkeypatch.setattr(live, "model_names", lambda _obj: names)
    listed = {m: [n for n, _ in live_ui._names_for(None, m)] for m, *_ in live_ui.MODES}
    assert listed == {"SH": ["sh9", "sh100"], "SHC": ["shc49"],
                      "PCA": ["pca48x16", "pca8x4sh400"], "INTERP": ["interp"],
                      "SPARSE": ["sh9+r10", "pca8x4+r200"], "GPU": ["gpu9", "gpu100"]}
    for n in names:
        mode = live_ui.mode_of(n)
        assert [m for m, shown in listed.items() if n in shown] == ([mode] if mode else [])
    assert live_ui.mode_of("gpu16") == "GPU" and live_ui.mode_of("") is None


def _sparse_model(v, seed=12):
    """sh9 plus a few random residual samples per vertex at 200 baked directions."""
    from pvrt.addon import directions as pvrt_directions, sparse

    rng = np.random.default_rng(seed)
    dirs = pvrt_directions.fibonacci_sphere(200)
    rows = [np.sort(rng.choice(200, size=rng.integers(0, 6), replace=False)) for _ in range(v)]
    indptr = np.concatenate([[0], np.cumsum([len(r) for r in rows])])
    values = 0.5 * rng.random((indptr[-1], 4)).astype(np.float32)
    return sparse.SparseResidualModel(_sh_model(v, 9, seed), indptr, np.concatenate(rows),
                                      values, dirs, "sh9+r3")


def test_sparse_mode_is_shown_from_the_sidebar_and_follows_the_scene_camera():
    obj = _surface(subdivisions=1)
    model = _sparse_model(len(obj.data.vertices))
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 9))
    live.attach_model(obj, model)
    bpy.context.view_layer.objects.active = obj
    props = obj.pvrt_preview
    props.mode = "SPARSE"
    assert props.order == "sh9+r3" and obj["pvrt_live_model"] == "sh9+r3"
    assert live.MODIFIER not in obj.modifiers             # numpy only: no native path
    _assert_follows_the_scene_camera(obj, model)
    props.mode = "PCA"                                    # the sparse mode is not a PCA one
    assert "no fitted model" in obj["pvrt_live_status"]


@pytest.mark.parametrize("L", [0, 1, 2, 3, 6, 12, 19, 29, 39, recolour.SCALED_MAX_ORDER,
                               recolour.SCALED_MAX_ORDER + 1])
def test_float32_basis_rows_match_sh_basis(L):
    rng = np.random.default_rng(L)
    d = recolour.normalize(rng.standard_normal((200, 3)))
    d[0] = (0.0, 0.0, 1.0)
    d[1] = (0.0, 0.0, -1.0)
    # float32 rounding grows with the order: 3e-5 up to L = 39, 6e-5 at 100
    atol = 3e-5 if L <= 39 else 1e-4
    np.testing.assert_allclose(recolour.sh_basis_rows(d, L).T, sh.sh_basis(d, L), atol=atol)


def test_animation_render_follows_the_camera_natively(tmp_path):
    """``render(animation=True)`` with scripts off: every frame shows the native colour for
    that frame's camera (model constant over vertices, orthographic: one colour inside)."""
    prefs = bpy.context.preferences.filepaths
    old = prefs.use_scripts_auto_execute
    prefs.use_scripts_auto_execute = False
    try:
        obj = _surface(subdivisions=3, location=(0, 0, 0), scale=(1, 1, 1))
        v = len(obj.data.vertices)
        rng = np.random.default_rng(11)
        one = 0.08 * rng.standard_normal((4, 9)).astype(np.float32)
        one[:, 0] = np.array([0.3, 0.25, 0.2, 0.6]) / sh.sh_basis(np.zeros(3) + [0, 0, 1], 0)[0]
        model = SHModel(np.tile(one, (v, 1, 1)))
        live.attach_model(obj, model)
        live.set_model(obj, "sh9")
        live.write_colours(obj, np.zeros((v, 4), np.float32))   # stale colours: black
        cam = _camera(ortho=True)
        cam.data.ortho_scale = 2.5
        sc = bpy.context.scene
        for frame, rot in ((1, (np.pi / 2, 0, 0)), (2, (np.pi / 2, 0, 2.0))):
            cam.rotation_euler = rot
            from mathutils import Euler, Vector
            cam.location = Euler(rot).to_matrix() @ Vector((0, 0, 5))
            cam.keyframe_insert("location", frame=frame)
            cam.keyframe_insert("rotation_euler", frame=frame)
        sc.frame_start, sc.frame_end = 1, 2
        _render(tmp_path, "setup")           # sets the render settings
        sc.render.filepath = str(tmp_path / "anim_")
        bpy.ops.render.render(animation=True)
        seen = []
        for frame in (1, 2):
            sc.frame_set(frame)
            back = np.array(cam.matrix_world)[:3, 2]
            want = model.evaluate(back)[0]
            img = bpy.data.images.load(str(tmp_path / f"anim_{frame:04d}.exr"))
            px = np.array(img.pixels[:], np.float32).reshape(24, 24, 4)
            np.testing.assert_allclose(px[9:15, 9:15].reshape(-1, 4),
                                       np.tile(want, (36, 1)), atol=3e-3)
            seen.append(want)
        assert np.abs(seen[0] - seen[1]).max() > 0.02      # the colour did change
    finally:
        prefs.use_scripts_auto_execute = old


@pytest.mark.slow
def test_eevee_renders_display_and_gpu16_materials(tmp_path):
    """EEVEE (software EGL here, ~30 s of shader compilation): both materials render the
    premultiplied colour; the GPU material's 14 attributes are within EEVEE's limit."""
    obj = _surface(subdivisions=3, location=(0, 0, 0), scale=(1, 1, 1))
    v = len(obj.data.vertices)
    y00 = sh.sh_basis(np.array([0.0, 0.0, 1.0]), 0)[0]
    coeffs = np.zeros((v, 4, 16), np.float32)
    coeffs[:, :, 0] = np.array([0.3, 0.2, 0.1, 0.6]) / y00
    live.attach_model(obj, SHModel(coeffs))
    live.set_model(obj, "sh16")
    obj.modifiers[live.MODIFIER].show_render = False
    cam = _camera(ortho=True, location=(0.0, -5.0, 0.0), rotation=(np.pi / 2, 0, 0))
    cam.data.ortho_scale = 2.5
    live.recolour_camera(obj, cam)
    for mode in ("display", "gpu16"):
        if mode == "gpu16":
            assert live.set_model(obj, "gpu16")
        _render(tmp_path, "setup")
        bpy.context.scene.render.engine = compat.EEVEE_ENGINE
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(bpy.context.scene.render.filepath)
        px = np.array(img.pixels[:], np.float32).reshape(24, 24, 4)
        np.testing.assert_allclose(px[10:14, 10:14].reshape(-1, 4),
                                   np.tile([0.3, 0.2, 0.1, 0.6], (16, 1)), atol=3e-3)


def test_native_path_without_a_scene_camera_keeps_the_last_colours():
    obj = _surface(subdivisions=1)
    v = len(obj.data.vertices)
    live.attach_model(obj, _sh_model(v, 9))
    live.set_model(obj, "sh9")
    last = np.random.default_rng(1).random((v, 4)).astype(np.float32)
    live.write_colours(obj, last)
    assert bpy.context.scene.camera is None
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True), last)


_FRESH_BLENDER = r"""
import json, sys
import bpy
bpy.context.preferences.filepaths.use_scripts_auto_execute = False
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
assert not [a for a in bpy.context.preferences.addons.keys() if "pvrt" in a]
sc = bpy.context.scene
sc.render.filepath = sys.argv[2]
bpy.ops.render.render(animation=True)
cams = {}
for f in range(sc.frame_start, sc.frame_end + 1):
    sc.frame_set(f)
    cams[f] = [list(r) for r in sc.camera.matrix_world]
print("RESULT " + json.dumps(cams))
"""


def test_saved_file_renders_the_animation_in_a_blender_without_the_addon(tmp_path):
    """The `blender -b file.blend -a` case: a fresh process, extension not installed, Auto
    Run Python Scripts off: every frame shows the native colours for that frame's camera."""
    import subprocess
    import sys
    obj = _surface(subdivisions=3, location=(0, 0, 0), scale=(1, 1, 1))
    v = len(obj.data.vertices)
    one = 0.08 * np.random.default_rng(12).standard_normal((4, 9)).astype(np.float32)
    one[:, 0] = np.array([0.3, 0.25, 0.2, 0.6]) / sh.sh_basis(np.array([0.0, 0, 1]), 0)[0]
    model = SHModel(np.tile(one, (v, 1, 1)))
    live.attach_model(obj, model)
    live.set_model(obj, "sh9")
    live.set_live(obj, True)
    cam = _camera(ortho=True)
    cam.data.ortho_scale = 2.5
    from mathutils import Euler, Vector
    for frame, rot in ((1, (np.pi / 2, 0, 0)), (2, (np.pi / 2, 0, 2.0)), (3, (0.3, 0, 1.0))):
        cam.rotation_euler = rot
        cam.location = Euler(rot).to_matrix() @ Vector((0, 0, 5))
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    sc = bpy.context.scene
    sc.frame_start, sc.frame_end = 1, 3
    _render(tmp_path, "setup")
    live.write_colours(obj, np.zeros((v, 4), np.float32))     # stale colours: black
    path = tmp_path / "anim.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    live.set_live(obj, False)
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-c", _FRESH_BLENDER, str(path),
                           str(tmp_path / "fresh_")], capture_output=True, text=True,
                          timeout=600, env=env, cwd=str(tmp_path))
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    import json
    cams = json.loads(lines[-1][7:])
    colours = []
    for frame, m in cams.items():
        want = model.evaluate(recolour.normalize(np.array(m)[:3, 2]))[0]
        img = bpy.data.images.load(str(tmp_path / f"fresh_{int(frame):04d}.exr"))
        px = np.array(img.pixels[:], np.float32).reshape(24, 24, 4)
        np.testing.assert_allclose(px[10:14, 10:14].reshape(-1, 4), np.tile(want, (16, 1)),
                                   atol=3e-3)
        colours.append(want)
    assert np.abs(colours[0] - colours[1]).max() > 0.02


class _FakeLayout:
    """Records what ``draw_live`` draws (UILayout cannot be made in background mode)."""

    def __init__(self, log):
        self.log = log

    def box(self, **kw):
        return self

    column = row = box

    def label(self, text="", icon="NONE"):
        self.log.append(("label", text))

    def prop(self, data, name, **kw):
        assert hasattr(data, name), name
        self.log.append(("prop", name))

    def operator(self, idname, **kw):
        mod, _, op = idname.partition(".")
        assert hasattr(getattr(bpy.ops, mod), op), idname
        self.log.append(("operator", kw.get("text", idname)))
        return self


def test_draw_live_shows_mode_order_toggle_and_rate():
    import types
    ctx = types.SimpleNamespace(object=None, scene=bpy.context.scene)
    log = []
    ops_live.draw_live(_FakeLayout(log), ctx)
    assert ("label", "No PVRT surface in the scene") in log
    obj = _surface(subdivisions=1)
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 9))
    obj.pvrt_preview.mode = "SH"
    live.recolour_direction(obj, np.array([0.0, 0.0, 1.0]))
    ctx.object = obj
    log.clear()
    ops_live.draw_live(_FakeLayout(log), ctx)
    kinds = [k for k, _ in log]
    assert kinds.count("prop") == 2 and ("operator", "Start") in log
    assert any(k == "label" and "ms" in t and "/s" in t for k, t in log)
    assert any(k == "label" and "native SH9" in t for k, t in log)
    assert not any("share" in t for _, t in log)
    twin = obj.copy()                                   # Alt+D: a linked duplicate
    bpy.context.scene.collection.objects.link(twin)
    # not live, native: each object's modifier colours its own evaluated mesh
    assert live.colour_sharers(obj) == []
    live.set_live(obj, True)                            # the viewport's colours in the mesh
    assert live.colour_sharers(obj) == []               # the twin shows its native colours
    twin.modifiers.remove(twin.modifiers[live.MODIFIER])
    assert live.colour_sharers(obj) == [twin.name]
    log.clear()
    ops_live.draw_live(_FakeLayout(log), ctx)
    assert any(f"{twin.name} shares this mesh" in t for _, t in log)
    assert live.set_model(obj, "gpu9") and live.colour_sharers(obj) == []
    live.set_live(obj, False)


def test_animation_render_of_a_non_native_mode_uses_the_frame_handler(tmp_path):
    """With the add-on, modes beyond the native path are recoloured per frame by Python."""
    obj = _surface(subdivisions=3, location=(0, 0, 0), scale=(1, 1, 1))
    v = len(obj.data.vertices)
    one = 0.02 * np.random.default_rng(13).standard_normal((4, 225)).astype(np.float32)
    one[:, 0] = np.array([0.3, 0.25, 0.2, 0.6]) / sh.sh_basis(np.array([0.0, 0, 1]), 0)[0]
    model = SHModel(np.tile(one, (v, 1, 1)))
    live.attach_model(obj, model)
    live.set_model(obj, "sh225")
    live.set_live(obj, True)
    assert live.MODIFIER not in obj.modifiers
    cam = _camera(ortho=True)
    cam.data.ortho_scale = 2.5
    from mathutils import Euler, Vector
    for frame, rot in ((1, (np.pi / 2, 0, 0)), (2, (np.pi / 2, 0, 2.0))):
        cam.rotation_euler = rot
        cam.location = Euler(rot).to_matrix() @ Vector((0, 0, 5))
        cam.keyframe_insert("location", frame=frame)
        cam.keyframe_insert("rotation_euler", frame=frame)
    sc = bpy.context.scene
    sc.frame_start, sc.frame_end = 1, 2
    _render(tmp_path, "setup")
    sc.render.filepath = str(tmp_path / "py_")
    bpy.ops.render.render(animation=True)
    seen = []
    for frame in (1, 2):
        sc.frame_set(frame)
        want = model.evaluate(recolour.normalize(np.array(cam.matrix_world)[:3, 2]))[0]
        img = bpy.data.images.load(str(tmp_path / f"py_{frame:04d}.exr"))
        px = np.array(img.pixels[:], np.float32).reshape(24, 24, 4)
        np.testing.assert_allclose(px[10:14, 10:14].reshape(-1, 4), np.tile(want, (16, 1)),
                                   atol=3e-3)
        seen.append(want)
    assert np.abs(seen[0] - seen[1]).max() > 0.02
    live.set_live(obj, False)


def test_a_model_file_that_cannot_be_read_is_a_message_not_a_broken_panel(tmp_path):
    import types
    obj = _surface(subdivisions=1)
    path = tmp_path / "sh9.npz"
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 9), path=path)
    obj.pvrt_preview.mode = "SH"
    path.write_bytes(b"PK\x03\x04 not a whole zip")           # damaged on disk
    live.forget_models()                                      # as after reopening the file
    with pytest.raises(KeyError, match="sh9.npz is unreadable"):
        live.load(obj, "sh9")
    log = []
    ops_live.draw_live(_FakeLayout(log), types.SimpleNamespace(object=obj,
                                                                scene=bpy.context.scene))
    assert ("operator", "Start") in log


def _view(obj_distance=6.0):
    cam = np.eye(4)
    cam[:3, 3] = (0.0, -obj_distance, 0.0)
    cam[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]    # looking along +Y
    vm = np.linalg.inv(cam)
    return cam, [((1, 2), (tuple(np.round(vm, 7).ravel()), False), vm, False)]


def test_undo_that_brings_a_live_surface_back_resumes_the_watcher():
    obj = _surface(subdivisions=1)
    name = obj.name
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 9))
    live.set_live(obj, True)
    bpy.ops.ed.undo_push(message="live on")
    live.set_live(obj, False)
    assert not live.watcher_running()
    bpy.ops.ed.undo_push(message="live off")
    bpy.ops.ed.undo()                                   # back to "live on"
    assert live.is_live(bpy.data.objects[name]) and live.watcher_running()
    bpy.ops.ed.redo()
    assert not live.live_surfaces() and not live.watcher_running()


def test_a_frame_change_leaves_the_viewport_colours_for_the_watcher_to_redo():
    obj = _surface(subdivisions=1)
    model = _sh_model(len(obj.data.vertices), 9)
    live.attach_model(obj, model)
    obj.pvrt_preview.mode = "SH"
    live._set_native(obj, None)             # recoloured by the frame handler, as PCA is
    live.set_live(obj, True)
    cam, views = _view()
    live.watch_tick(views)
    camera = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(camera)
    camera.location = (4.0, 0.0, 0.0)
    camera.rotation_euler = (np.pi / 2, 0.0, np.pi / 2)   # looking along -X
    bpy.context.scene.camera = camera
    bpy.context.scene.frame_set(2)                       # colours for the scene camera now
    assert live.watch_tick(views) == live.MIN_INTERVAL    # the same view: coloured again
    np.testing.assert_allclose(live.read_colours(obj), model.evaluate(cam[:3, 2]),
                               rtol=1e-5, atol=1e-5)


def test_what_the_session_keeps_for_a_deleted_surface_is_dropped():
    obj = _surface(subdivisions=1)
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 9))
    live.set_live(obj, True)
    other = _surface(subdivisions=1)
    live.attach_model(other, _sh_model(len(other.data.vertices), 9))
    live.set_live(other, True)
    _, views = _view()
    live.watch_tick(views)
    uid = other.session_uid
    assert uid in live._models and (uid, "sh9") in live._recolourers
    bpy.data.objects.remove(other)
    live.watch_tick(_view(5.0)[1])                       # the view moved: a recolour
    assert uid not in live._models and not any(k[0] == uid for k in live._recolourers)
    assert obj.session_uid in live._models


def test_a_model_fitted_to_another_mesh_is_refused_with_a_message():
    obj = _surface(subdivisions=1)
    live.attach_model(obj, _sh_model(len(obj.data.vertices) + 5, 9))
    assert not live.set_model(obj, "sh9")
    assert "fitted to" in obj["pvrt_live_status"] and "bake and fit it again" in \
        obj["pvrt_live_status"]


def _live_sh9_surface(native=True):
    """``(obj, model)``: a live surface showing an sh9 model; without ``native`` recoloured
    by numpy alone, as modes beyond the native path are."""
    obj = _surface(subdivisions=1)
    model = _sh_model(len(obj.data.vertices), 9)
    live.attach_model(obj, model)
    live.set_model(obj, "sh9")
    if not native:
        live._set_native(obj, None)
    live.set_live(obj, True)
    return obj, model


def test_perspective_recolour_follows_an_edit_of_the_mesh():
    """The cached world positions follow the vertices, not only the object's matrix."""
    obj = _surface(subdivisions=1)
    model = _sh_model(len(obj.data.vertices), 16)
    live.attach_model(obj, model)
    eye = np.array([0.5, -6.0, 2.0])
    live.recolour_eye(obj, eye)
    co = np.empty(3 * len(obj.data.vertices), np.float32)
    obj.data.vertices.foreach_get("co", co)
    obj.data.vertices.foreach_set("co", 2.0 * co)           # the mesh scaled in place
    obj.data.update()
    got = live.recolour_eye(obj, eye)
    want = model.evaluate(recolour.normalize(eye[None, :] - _world_positions(obj)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_the_watcher_skips_a_surface_in_edit_mode_and_recolours_it_after():
    """In Edit Mode the colour attribute cannot be written: the timer must not raise (Blender
    drops a timer that raises), and the surface is recoloured for the view it comes back to."""
    obj, model = _live_sh9_surface(native=False)
    live.watch_tick(_view()[1])
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    side = np.eye(4)
    side[:3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]           # looking along -X
    side[:3, 3] = (6.0, 0.0, 0.0)
    vm = np.linalg.inv(side)
    views = [((1, 2), (tuple(np.round(vm, 7).ravel()), False), vm, False)]
    try:
        assert live.watch_tick(views) == live.MIN_INTERVAL
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    assert live.watch_tick(views) == live.MIN_INTERVAL        # the same view, coloured now
    np.testing.assert_allclose(live.read_colours(obj), model.evaluate(side[:3, 2]),
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("perspective", [False, True])
def test_a_vertex_count_changed_after_the_fit_is_a_status_not_a_dead_watcher(perspective):
    import bmesh

    obj, _ = _live_sh9_surface(native=False)
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bm.verts.ensure_lookup_table()
    bm.verts.remove(bm.verts[0])
    bm.to_mesh(obj.data)
    bm.free()
    n = len(obj.data.vertices)
    cam, views = _view()
    views = [(k, (sig[0], perspective), vm, perspective) for k, sig, vm, _ in views]
    assert live.watch_tick(views) == live.MIN_INTERVAL
    assert f"fitted to {n + 1} vertices, the mesh has {n}" in obj["pvrt_live_status"]


def test_a_failed_save_hides_the_native_modifier_of_a_live_surface_again(tmp_path):
    obj, _ = _live_sh9_surface()
    assert not obj.modifiers[live.MODIFIER].show_viewport
    blocked = tmp_path / "file"
    blocked.write_text("")                                  # a file where a folder must be
    with pytest.raises(RuntimeError):
        bpy.ops.wm.save_as_mainfile(filepath=str(blocked / "x.blend"), copy=True)
    assert not obj.modifiers[live.MODIFIER].show_viewport


def test_the_live_toggle_is_an_undo_step_of_its_own():
    """Undoing what came after the toggle keeps the preview on."""
    obj = _surface(subdivisions=1)
    name = obj.name
    live.attach_model(obj, _sh_model(len(obj.data.vertices), 9))
    bpy.context.view_layer.objects.active = obj
    bpy.ops.ed.undo_push(message="attached")
    # as the sidebar's button calls it: Python's calls push no undo step unless asked to
    assert bpy.ops.pvrt.live_toggle("EXEC_DEFAULT", True) == {"FINISHED"}
    assert live.is_live(obj)
    obj.location.x += 1.0
    bpy.ops.ed.undo_push(message="moved")
    bpy.ops.ed.undo()                                        # back to just after the toggle
    assert live.is_live(bpy.data.objects[name]) and live.watcher_running()
    bpy.ops.ed.undo()                                        # and before it
    assert not live.is_live(bpy.data.objects[name]) and not live.watcher_running()


def test_save_as_to_another_folder_keeps_the_model_files_found(tmp_path):
    """Model files recorded relative to the .blend are recorded relative to where it goes;
    a copy saved elsewhere, and a failed save, leave the open file's records as they were."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    obj = _surface(subdivisions=1)
    name = obj.name
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "a" / "x.blend"))
    obj = bpy.data.objects[name]
    model = _sh_model(len(obj.data.vertices), 256)
    live.attach_model(obj, model, path=str(tmp_path / "a" / "x_pvrt" / "sh256.npz"))
    assert dict(obj["pvrt_live_models"]) == {"sh256": "//x_pvrt/sh256.npz"}
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "b" / "copy.blend"), copy=True)
    assert dict(bpy.data.objects[name]["pvrt_live_models"]) == {"sh256": "//x_pvrt/sh256.npz"}
    with pytest.raises(RuntimeError):
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "a" / "x.blend" / "no.blend"))
    assert dict(bpy.data.objects[name]["pvrt_live_models"]) == {"sh256": "//x_pvrt/sh256.npz"}
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "b" / "y.blend"))
    for path in (tmp_path / "b" / "copy.blend", tmp_path / "b" / "y.blend"):
        bpy.ops.wm.open_mainfile(filepath=str(path))
        obj = bpy.data.objects[name]
        assert dict(obj["pvrt_live_models"]) == {"sh256": "//../a/x_pvrt/sh256.npz"}
        np.testing.assert_array_equal(live.get_model(obj, "sh256").coeffs, model.coeffs)


def test_a_model_path_recorded_on_windows_is_found(tmp_path):
    """Blender on Windows spells a relative path with backslashes (``//x_pvrt\\sh256.npz``):
    read on Linux and macOS too (and written with forward slashes from now on)."""
    obj = _surface(subdivisions=1)
    name = obj.name
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "x.blend"))
    obj = bpy.data.objects[name]
    model = _sh_model(len(obj.data.vertices), 256)
    live.attach_model(obj, model, path=str(tmp_path / "x_pvrt" / "sh256.npz"))
    obj["pvrt_live_models"] = {"sh256": "//x_pvrt\\sh256.npz"}
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "x.blend"))
    obj = bpy.data.objects[name]
    np.testing.assert_array_equal(live.get_model(obj, "sh256").coeffs, model.coeffs)


def test_an_animation_render_recolours_a_moving_surface_where_it_is(tmp_path):
    """A render's own depsgraph moves the surface, not its original object: the frame
    handler takes the evaluated object's matrix for the per-vertex directions."""
    obj = _surface(subdivisions=1, location=(0, 0, 0), scale=(1, 1, 1))
    model = _sh_model(len(obj.data.vertices), 225, seed=3)
    live.attach_model(obj, model)
    live.set_model(obj, "sh225")
    assert live.MODIFIER not in obj.modifiers
    cam = _camera(location=(0.0, -6.0, 0.0), rotation=(np.pi / 2, 0.0, 0.0))
    for frame, z in ((1, 0.0), (2, 1.5)):
        obj.location.z = z
        obj.keyframe_insert("location", frame=frame)
    sc = bpy.context.scene
    sc.frame_set(1)
    sc.render.engine = "CYCLES"
    sc.cycles.samples = 1
    sc.render.resolution_x = sc.render.resolution_y = 8
    sc.frame_start = sc.frame_end = 2
    sc.render.filepath = str(tmp_path / "moving_")
    written = {}

    def after_live(scene, *_args):         # runs after the add-on's handler, before the frame
        written[scene.frame_current] = live.read_colours(obj).copy()

    bpy.app.handlers.frame_change_post.append(after_live)
    try:
        bpy.ops.render.render(animation=True)
    finally:
        bpy.app.handlers.frame_change_post.remove(after_live)
    sc.frame_set(2)
    eye = np.array(cam.matrix_world)[:3, 3]
    want = model.evaluate(recolour.normalize(eye[None, :] - _world_positions(obj)))
    np.testing.assert_allclose(written[2], recolour.rgba(want), rtol=1e-5, atol=1e-5)


def test_disabling_the_addon_shows_the_native_path_and_enabling_hides_it_again():
    obj, _ = _live_sh9_surface()
    mod = obj.modifiers[live.MODIFIER]
    assert not mod.show_viewport
    live.unregister()
    try:
        assert mod.show_viewport and not live.watcher_running()
    finally:
        live.register()
    assert not mod.show_viewport and live.watcher_running()
    live.set_live(obj, False)


def test_the_watcher_leaves_the_meshes_to_a_running_render(monkeypatch):
    obj, _ = _live_sh9_surface(native=False)
    before = live.read_colours(obj).copy()
    monkeypatch.setattr(live, "render_running", lambda: True)
    assert live.watch_tick(_view()[1]) == live.MAX_INTERVAL
    np.testing.assert_array_equal(live.read_colours(obj), before)
    monkeypatch.undo()
    assert live.watch_tick(_view()[1]) == live.MIN_INTERVAL      # the same view, after it
    live.set_live(obj, False)


def test_enabling_the_addon_with_its_data_restricted_resumes_the_file_after():
    """Blender runs an add-on's register() with bpy.data restricted (RestrictBlend, at
    startup and when it is enabled in the Preferences): reading the file's surfaces there
    raised, and the add-on failed to enable. The pip module does not restrict, so the
    restriction is put in place by hand here."""
    try:
        import _bpy_restrict_state as restrict
    except ImportError:                     # its name before Blender 5.0
        import bpy_restrict_state as restrict

    obj, _ = _live_sh9_surface()
    live.unregister()
    real = bpy.data
    bpy.data = restrict._data_restrict
    try:
        live.register()
    finally:
        bpy.data = real
    assert bpy.app.timers.is_registered(live._resume_after_register)
    assert obj.modifiers[live.MODIFIER].show_viewport and not live.watcher_running()
    bpy.app.timers.unregister(live._resume_after_register)
    live._resume_after_register()                     # what the timer does once data is back
    assert not obj.modifiers[live.MODIFIER].show_viewport and live.watcher_running()
    live.set_live(obj, False)
