"""Editable transfer-function colours (issue 14): per-element bake, fit, live recolour, CLI."""

import json

import bpy
import numpy as np
import pytest

from pvrt.addon import (bake, bake_cache, cli, directions, element_colours, interp, isosurface,
                        live, live_colours, modes, pca, pipeline, recolour, scene, transfer,
                        volume)
from pvrt.addon.bake import BakeError
from pvrt.addon.models import SHModel
from pvrt.shaders import volume_material
from test_live import _FakeLayout


@pytest.fixture(autouse=True)
def _release():
    yield
    bake.release_renderer()


# ----------------------------------------------------------------------------- numpy


@pytest.mark.parametrize("n, passes", [(1, 1), (2, 1), (4, 1), (5, 2), (6, 2), (7, 2), (8, 3)])
def test_a_ramp_of_e_elements_bakes_e_minus_one_channels(n, passes):
    assert element_colours.n_passes(n) == passes
    cover = sum(element_colours.pass_colours(n, p) for p in range(passes))
    # every baked element is white in exactly one channel of one pass, the last in none
    np.testing.assert_array_equal(cover.sum(axis=1), [1.0] * (n - 1) + [0.0])
    assert all(np.count_nonzero(element_colours.pass_colours(n, p), axis=0).max() <= 1
               for p in range(passes))


def _element_radiance(n_rays, n, ratio, seed=0):
    """Element channels obeying sum_i R_i = ratio * A (what the volume material gives)."""
    rng = np.random.default_rng(seed)
    alpha = rng.uniform(0.05, 1.0, n_rays)
    share = rng.dirichlet(np.ones(n), n_rays)
    return np.concatenate([share * (ratio * alpha)[:, None], alpha[:, None]], axis=1)


@pytest.mark.parametrize("n", [1, 4, 6])
def test_assembled_channels_recover_every_element_and_mix_exactly(n):
    ratio = 1.7
    truth = _element_radiance(50, n, ratio).astype(np.float32)
    passes = []
    for p in range(element_colours.n_passes(n)):
        rgba = np.empty((50, 4), np.float32)
        rgba[:, :3] = truth[:, :n] @ element_colours.pass_colours(n, p)
        rgba[:, 3] = truth[:, n]
        passes.append(rgba)
    got = element_colours.assemble_channels(passes, n, ratio)
    np.testing.assert_allclose(got, truth, atol=2e-6)
    colours = np.random.default_rng(1).uniform(0, 1, (n, 3))
    want = np.concatenate([truth[:, :n] @ colours, truth[:, n:]], axis=1)
    np.testing.assert_allclose(element_colours.mix(got, colours), want, atol=2e-6)
    with pytest.raises(ValueError, match="passes"):
        element_colours.assemble_channels(passes + passes, n, ratio)


def _models(v=40, c=5, seed=0):
    rng = np.random.default_rng(seed)
    dirs = directions.fibonacci_sphere(60)
    shm = SHModel(rng.standard_normal((v, c, 16)).astype(np.float32))
    pcam = pca.PCAModel(rng.standard_normal((v, 3)), rng.integers(0, 2, v),
                        rng.standard_normal((2, c, 16)), rng.standard_normal((2, 3, c, 16)))
    interpm = interp.InterpModel(rng.standard_normal((v, 60, c)).astype(np.float32), dirs)
    return [shm, pcam, interpm]


@pytest.mark.parametrize("index", [0, 1, 2], ids=["sh", "pca", "interp"])
def test_every_mode_mixes_its_channels_like_its_values(index):
    model = _models()[index]
    matrix = element_colours.mix_matrix(np.random.default_rng(2).uniform(0, 1, (4, 3)))
    mixed = model.mix_channels(matrix)
    assert type(mixed) is type(model)
    d_one = recolour.normalize([0.3, -0.5, 0.8])
    d_per = recolour.normalize(np.random.default_rng(3).normal(size=(model.n_vertices, 3)))
    for d in (d_one, d_per):
        np.testing.assert_allclose(mixed.evaluate(d), model.evaluate(d) @ matrix, rtol=1e-4,
                                   atol=1e-4)
    # the quantised model (what the fit folder stores) mixes as its dequantised values
    q = model.quantized(16)
    np.testing.assert_allclose(q.mix_channels(matrix).evaluate(d_one),
                               q.evaluate(d_one) @ matrix, rtol=1e-4, atol=1e-4)


def test_mixing_recolourer_follows_colour_changes_without_evaluating_again():
    model = _models()[0]
    colours = np.full((4, 3), 0.5)
    rec = recolour.MixingRecolourer(model, colours)
    d = recolour.normalize([0.1, 0.2, 0.9])
    first = rec.colours(d)
    np.testing.assert_allclose(first, model.evaluate(d) @ element_colours.mix_matrix(colours),
                               rtol=1e-5, atol=1e-5)
    calls = []
    rec.inner.colours = lambda dirs: calls.append(1)     # would break if evaluated again
    new = np.eye(4, 3)
    rec.set_colours(new)
    np.testing.assert_allclose(rec.colours(d), model.evaluate(d) @ element_colours.mix_matrix(new),
                               rtol=1e-5, atol=1e-5)
    assert not calls


def _ramp(**kw):
    base = dict(positions=(0.0, 0.5, 1.0), alphas=(0.0, 0.3, 0.9),
                colours=((0, 0, 0), (1, 0, 0), (1, 1, 1)), emission_scale=4.0,
                density_scale=2.0)
    base.update(kw)
    return element_colours.Ramp(**base)


def test_ramp_layout_ignores_colours_and_names_other_changes():
    ramp = _ramp()
    assert ramp.layout_changes(ramp.with_colours(np.ones((3, 3)))) == []
    assert ramp.layout_changes(_ramp(alphas=(0.0, 0.4, 0.9))) == ["alphas changed"]
    assert ramp.layout_changes(_ramp(positions=(0.0, 0.6, 1.0))) == ["positions changed"]
    assert "elements" in ramp.layout_changes(_ramp(positions=(0, 1), alphas=(0, 1),
                                                   colours=((0, 0, 0), (1, 1, 1))))[0]
    assert element_colours.Ramp.from_json(ramp.to_json()) == ramp
    with pytest.raises(ValueError, match="RGB colour mode"):
        element_colours.check_editable(_ramp(colour_mode="HSV"))


def test_editable_models_save_and_load_with_their_ramp(tmp_path):
    ramp = _ramp()
    model = element_colours.EditableModel(_models(c=4)[0], ramp)
    modes.save(tmp_path, [(model, {"spec": "sh16"})])
    back = modes.load(tmp_path, "sh16")
    assert isinstance(back, element_colours.EditableModel) and back.ramp == ramp
    d = recolour.normalize([0.0, 0.6, 0.8])
    np.testing.assert_allclose(back.mixed().evaluate(d), model.mixed().evaluate(d), atol=2e-3)
    with pytest.raises(ValueError, match="channels"):
        element_colours.EditableModel(_models(c=5)[0], ramp)


# ----------------------------------------------------------------------------- the bake


def _scene(tmp_path, n=20, max_vertices=120, preset="electron_density"):
    vol = volume.phantom(n)
    tf = transfer.preset_for(vol, preset)
    vobj = scene.create_volume_object(vol, tf, tmp_path / "volume.vdb")
    surf = isosurface.extract_isosurface(vol, tf.lowest_visible_value() + 1.0,
                                         max_vertices=max_vertices)
    return vobj, scene.create_surface_object(surf)


def _ramp_node(vobj):
    return volume_material.volume_ramp_node(vobj)


def _keep_elements(vobj, n):
    """Leave the first n - 1 elements and the last one of the volume's ramp."""
    elements = _ramp_node(vobj).color_ramp.elements
    while len(elements) > n:
        elements.remove(elements[-2])


@pytest.mark.parametrize("n_elements, method", [(6, "ray"), (4, "ray"), (6, "ortho")])
def test_editable_bake_mixes_to_the_plain_bake_of_any_colours(tmp_path, n_elements, method):
    """Same seed, same paths: the mixed element channels are the plain bake's numbers."""
    vobj, sobj = _scene(tmp_path)
    _keep_elements(vobj, n_elements)
    node = _ramp_node(vobj)
    dirs = directions.fibonacci_sphere(12)
    kw = dict(seed=5, heldout=directions.heldout_directions(2), heldout_samples=2,
              method=method, log=lambda m: None)
    before = volume_material.element_colours(node)
    ed = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "ed", editable_colours=True, **kw)
    assert volume_material.element_colours(node) == before      # the user's colours are back
    assert ed.ramp.n_elements == n_elements and ed.packed.shape[1] == n_elements + 1
    assert ed.stats["colour_passes"] == element_colours.n_passes(n_elements)
    other = np.random.default_rng(4).uniform(0.0, 1.0, (n_elements, 3))
    volume_material.set_element_colours(node, other)
    plain = bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "plain", **kw)
    assert ed.stats["rays"] == plain.stats["rays"] * ed.stats["colour_passes"]
    np.testing.assert_allclose(element_colours.mix(ed.packed, other), plain.packed, atol=2e-5)
    np.testing.assert_allclose(element_colours.mix(ed.heldout.packed, other),
                               plain.heldout.packed, atol=2e-5)
    assert np.abs(plain.packed[:, :3]).max() > 0.05           # not an all-black comparison


def test_editable_cache_survives_colour_edits_not_alpha_edits(tmp_path):
    vobj, sobj = _scene(tmp_path)
    dirs = directions.fibonacci_sphere(8)
    kw = dict(seed=1, cache_dir=tmp_path / "ed", editable_colours=True, log=lambda m: None)
    first = bake.bake(sobj, vobj, dirs, 1, **kw)
    node = _ramp_node(vobj)
    volume_material.set_element_colours(node, np.ones((len(node.color_ramp.elements), 3)))
    again = bake.bake(sobj, vobj, dirs, 1, resume=True, **kw)
    assert again.stats["status"] == "resumed" and again.stats["rays_rendered"] == 0
    np.testing.assert_array_equal(again.packed, first.packed)
    node.color_ramp.elements[2].alpha = 0.5
    changed = bake.bake(sobj, vobj, dirs, 1, resume=True, **kw)
    assert changed.stats["status"] == "stale" and changed.stats["rays_rendered"] > 0
    assert changed.ramp.alphas[2] == pytest.approx(0.5)


def test_editable_bake_refuses_a_non_linear_ramp_and_a_foreign_material(tmp_path):
    vobj, sobj = _scene(tmp_path)
    dirs = directions.fibonacci_sphere(4)
    _ramp_node(vobj).color_ramp.color_mode = "HSV"
    with pytest.raises(BakeError, match="RGB colour mode"):
        bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "a", editable_colours=True)
    vobj.data.materials[0] = bpy.data.materials.new("mine")
    with pytest.raises(BakeError, match="Transfer Function"):
        bake.bake(sobj, vobj, dirs, 1, cache_dir=tmp_path / "b", editable_colours=True)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


# ----------------------------------------------------------------------------- fit and live


def _fitted(tmp_path, specs="sh16,interp"):
    blend = tmp_path / "edit.blend"
    vobj, sobj = _scene(tmp_path)
    pipeline.save_blend(blend)
    bake.bake(sobj, vobj, directions.fibonacci_sphere(40), 1, seed=2,
              cache_dir=pipeline.bake_dir(blend), heldout=directions.heldout_directions(4),
              heldout_samples=2, editable_colours=True, log=lambda m: None)
    rows = pipeline.fit_surface(sobj, blend, specs.split(","))
    return blend, vobj, sobj, rows


def test_editable_fit_measures_as_the_plain_fit_of_the_same_colours(tmp_path):
    blend, vobj, sobj, rows = _fitted(tmp_path, "sh16,pca4x2,interp")
    plain = bake.bake(sobj, vobj, directions.fibonacci_sphere(40), 1, seed=2,
                      cache_dir=tmp_path / "plain", heldout=directions.heldout_directions(4),
                      heldout_samples=2, log=lambda m: None)
    for row, (_, want) in zip(rows, modes.fit_all(["sh16", "pca4x2", "interp"], plain)):
        # SH and interpolation fit every channel alone: exact. The clustered PCA learns its
        # clusters and bases from E + 1 channels instead of 4: close, not equal.
        exact = row["spec"] != "pca4x2"
        assert row["psnr"] == pytest.approx(want["psnr"], abs=1e-3 if exact else 0.5)
        assert row["alpha_rmse"] == pytest.approx(want["alpha_rmse"],
                                                  abs=1e-6 if exact else 0.01)
        # E + 1 = 7 channels instead of RGBA's 4 (shared tables, amortised here over 78
        # vertices only, aside: the directions, the PCA's bases)
        ratio = row["bytes_per_vertex"] / want["bytes_per_vertex"]
        assert ratio == pytest.approx(7 / 4, rel=1e-6 if row["spec"] == "sh16" else 0.05)


def _expected(sobj, name, colours, d):
    editable = live.editable_model(sobj, name)
    return editable.model.evaluate(d) @ element_colours.mix_matrix(colours)


def _ortho_camera():
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    cam.data.type = "ORTHO"
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    cam.rotation_euler = (1.0, 0.2, 0.4)
    bpy.context.view_layer.update()
    return cam


def test_colour_edit_recolours_the_viewport_and_the_native_path_at_once(tmp_path):
    blend, vobj, sobj, rows = _fitted(tmp_path)
    assert [r["editable_colours"] for r in rows] == [6, 6]
    cam = _ortho_camera()
    node = _ramp_node(vobj)
    d = recolour.normalize([0.3, -0.8, 0.5])
    live.recolour_direction(sobj, d)
    new = np.random.default_rng(7).uniform(0.0, 1.0, (6, 3))
    volume_material.set_element_colours(node, new)
    bpy.context.view_layer.update()               # the depsgraph handler sees the edit
    np.testing.assert_allclose(live.read_colours(sobj), _expected(sobj, "sh16", new, d),
                               rtol=1e-4, atol=1e-5)
    # renders: the native modifier reads the mixed coefficients for the scene camera
    back = np.array(cam.matrix_world)[:3, 2]
    np.testing.assert_allclose(live.read_colours(sobj, evaluated=True),
                               _expected(sobj, "sh16", new, back), rtol=1e-3, atol=1e-4)
    # another mode shows the same colours, and camera moves keep them
    assert live.set_model(sobj, "interp")
    live.recolour_direction(sobj, d)
    np.testing.assert_allclose(live.read_colours(sobj), _expected(sobj, "interp", new, d),
                               rtol=1e-4, atol=1e-5)


def test_alpha_edit_marks_the_preview_stale_and_keeps_the_last_matching_colours(tmp_path):
    blend, vobj, sobj, _ = _fitted(tmp_path, "sh16")
    node = _ramp_node(vobj)
    d = recolour.normalize([0.0, -1.0, 0.2])
    live.recolour_direction(sobj, d)
    shown = live.read_colours(sobj).copy()
    node.color_ramp.elements[3].alpha = 0.9
    volume_material.set_element_colours(node, np.ones((6, 3)))
    bpy.context.view_layer.update()
    assert "alphas changed" in sobj["pvrt_colours_stale"]
    np.testing.assert_allclose(live.read_colours(sobj), shown, atol=1e-6)
    node.color_ramp.elements[3].alpha = live.editable_model(sobj, "sh16").ramp.alphas[3]
    bpy.context.view_layer.update()
    assert sobj["pvrt_colours_stale"] == ""
    np.testing.assert_allclose(live.read_colours(sobj), _expected(sobj, "sh16", np.ones((6, 3)), d),
                               rtol=1e-4, atol=1e-5)


def test_the_last_matching_colours_survive_saving_and_reopening_a_stale_file(tmp_path):
    blend, vobj, sobj, _ = _fitted(tmp_path, "sh16")
    node = _ramp_node(vobj)
    d = recolour.normalize([0.0, -1.0, 0.2])
    red = np.tile([1.0, 0.1, 0.1], (6, 1))
    volume_material.set_element_colours(node, red)
    bpy.context.view_layer.update()                  # as a colour dragged in the ramp is
    live.recolour_direction(sobj, d)
    node.color_ramp.elements[3].alpha = 0.9          # the bake no longer matches the ramp
    bpy.context.view_layer.update()
    assert "alphas changed" in sobj["pvrt_colours_stale"]
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    sobj = scene.find_object("surface")
    live.recolour_direction(sobj, d)
    np.testing.assert_allclose(live.read_colours(sobj), _expected(sobj, "sh16", red, d),
                               rtol=1e-4, atol=1e-5)


def test_colours_command_recolours_the_saved_file(tmp_path, capsys):
    blend, vobj, sobj, _ = _fitted(tmp_path, "sh16")
    pipeline.save_blend(blend)
    code = cli.main(["colours", str(blend), "--element", "5", "--colour", "0.2,0.9,0.1",
                     "--element", "0", "--colour", "1,0,0"])
    assert code == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["colours"][5] == [0.2, 0.9, 0.1] and out["stale"] == "" and out["seconds"] < 5
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    node = _ramp_node(scene.find_object("volume"))
    assert volume_material.element_colours(node)[5] == pytest.approx((0.2, 0.9, 0.1))
    surface = scene.find_object("surface")
    cam_dir = recolour.normalize([0.0, -1.0, 0.0])      # no scene camera: the front view
    np.testing.assert_allclose(
        live.read_colours(surface),
        live_colours.shown_editable(surface)[1].mixed(volume_material.element_colours(node))
        .evaluate(cam_dir), rtol=1e-3, atol=1e-4)
    assert cli.main(["colours", str(blend), "--element", "9", "--colour", "1,1,1"]) == 2
    assert "elements 0 to 5" in capsys.readouterr().err


def test_colours_command_refuses_a_plain_bake(tmp_path, capsys):
    blend = tmp_path / "plain.blend"
    vobj, sobj = _scene(tmp_path)
    pipeline.save_blend(blend)
    bake.bake(sobj, vobj, directions.fibonacci_sphere(12), 1, cache_dir=pipeline.bake_dir(blend),
              heldout=directions.heldout_directions(2), heldout_samples=2, log=lambda m: None)
    pipeline.fit_surface(sobj, blend, ["sh9"])
    pipeline.save_blend(blend)
    assert cli.main(["colours", str(blend), "--element", "1", "--colour", "1,1,1"]) == 2
    assert "--editable-colours" in capsys.readouterr().err


class _RampLayout(_FakeLayout):
    alert = False

    def template_color_ramp(self, data, name, **kw):
        assert data.bl_idname == "ShaderNodeValToRGB" and name == "color_ramp"
        self.log.append(("ramp", data.name))


def test_live_box_shows_the_ramp_and_offers_a_rebake_when_stale(tmp_path):
    import types

    from pvrt.operators import live as ops_live

    blend, vobj, sobj, _ = _fitted(tmp_path, "sh16")
    ctx = types.SimpleNamespace(object=sobj, scene=bpy.context.scene)
    log = []
    ops_live.draw_live(_RampLayout(log), ctx)
    assert ("ramp", volume_material.RAMP_NODE) in log
    assert ("operator", "Bake Again") not in log
    _ramp_node(vobj).color_ramp.elements[1].position = 0.2
    bpy.context.view_layer.update()
    log.clear()
    ops_live.draw_live(_RampLayout(log), ctx)
    assert ("operator", "Bake Again") in log
    assert any(k == "label" and "positions changed" in t for k, t in log)


def test_a_colour_edit_made_in_edit_mode_is_applied_on_leaving_it(tmp_path):
    """The surface's colour attribute cannot be written in Edit Mode: the edit is not marked
    applied there (before, it was, and never came), but on the next update after it."""
    blend, vobj, sobj, rows = _fitted(tmp_path, "sh16")
    d = recolour.normalize([0.3, -0.8, 0.5])
    live.recolour_direction(sobj, d)
    bpy.context.view_layer.objects.active = sobj
    bpy.ops.object.mode_set(mode="EDIT")
    new = np.random.default_rng(8).uniform(0.0, 1.0, (6, 3))
    try:
        volume_material.set_element_colours(_ramp_node(vobj), new)
        bpy.context.view_layer.update()
        assert live_colours.apply_all() == 0
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.update()
    np.testing.assert_allclose(live.read_colours(sobj), _expected(sobj, "sh16", new, d),
                               rtol=1e-4, atol=1e-5)
