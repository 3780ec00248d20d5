import numpy as np
import pytest
from scipy import ndimage

from pvrt.addon import isosurface, transfer, volume


def _sample(vol, points):
    inv = np.linalg.inv(vol.world_matrix())
    idx = (points @ inv[:3, :3].T + inv[:3, 3]).T
    return ndimage.map_coordinates(vol.data, idx, order=1)


def _sphere(n=32, radius=0.6, spacing=(1, 1, 1), affine=None):
    t = np.linspace(-1, 1, n)
    x, y, z = np.meshgrid(t, t, t, indexing="ij")
    data = 100.0 * np.clip(1 - np.sqrt(x * x + y * y + z * z) / (2 * radius), 0, 1)
    aff = volume.axis_affine(spacing) if affine is None else affine
    return volume.Volume(data, spacing, aff)


@pytest.mark.parametrize("affine", [None, np.diag([-1.0, 1.0, 2.0, 1.0]),
                                    np.array([[0, 1.0, 0, 0], [1.0, 0, 0, 0], [0, 0, 1.0, 0],
                                              [0, 0, 0, 1]])])
def test_normals_point_out_of_the_visible_region(affine):
    vol = _sphere(affine=affine)
    surf = isosurface.extract_isosurface(vol, 50.0)
    eps = 0.3 * vol.scene_scale
    outside = _sample(vol, surf.vertices + eps * surf.normals)
    inside = _sample(vol, surf.vertices - eps * surf.normals)
    assert np.mean(outside < inside) > 0.99
    np.testing.assert_allclose(np.linalg.norm(surf.normals, axis=1), 1, atol=1e-5)


def test_vertices_lie_on_the_iso_level():
    vol = _sphere()
    surf = isosurface.extract_isosurface(vol, 50.0)
    assert np.abs(_sample(vol, surf.vertices) - 50.0).mean() < 1.0


def test_anisotropic_spacing_gives_proportioned_mesh():
    vol = _sphere(spacing=(1.0, 1.0, 3.0))
    surf = isosurface.extract_isosurface(vol, 50.0)
    extent = np.ptp(surf.vertices, axis=0)
    assert extent[2] / extent[0] == pytest.approx(3.0, rel=0.05)
    assert extent.max() <= volume.SCENE_SIZE + 1e-6


def test_enclosed_cavity_and_specks_are_dropped():
    vol = _sphere(n=40)
    data = vol.data.copy()
    data[18:22, 18:22, 18:22] = 0.0  # a cavity inside the visible region
    data[2, 2, 2] = 100.0  # a one-voxel speck outside
    holed = volume.Volume(data, vol.spacing, vol.affine)
    clean = isosurface.extract_isosurface(vol, 50.0)
    surf = isosurface.extract_isosurface(holed, 50.0, min_component_voxels=8)
    assert surf.stats["specks_removed"] == 1
    assert surf.stats["cavity_voxels_filled"] == 64
    assert surf.stats["vertices"] == clean.stats["vertices"]
    kept = isosurface.extract_isosurface(holed, 50.0, min_component_voxels=1)
    assert kept.stats["vertices"] > clean.stats["vertices"]


def test_a_small_dense_component_is_kept_and_a_faint_one_dropped():
    vol = _sphere(n=40)
    data = vol.data.copy()
    data[2:4, 2:4, 2:4] = 60.0  # eight faint voxels: a speck
    data[34:36, 34:36, 34:36] = 100.0  # eight dense voxels: a feature
    specks = volume.Volume(data, vol.spacing, vol.affine)
    clean = isosurface.extract_isosurface(vol, 50.0)
    by_size = isosurface.extract_isosurface(specks, 50.0, min_component_voxels=27)
    assert by_size.stats["specks_removed"] == 2
    assert by_size.stats["vertices"] == clean.stats["vertices"]
    at_iso = isosurface.extract_isosurface(specks, 50.0, min_component_voxels=27, keep_level=50.0)
    assert at_iso.stats["specks_removed"] == 2  # a level at iso keeps nothing by density
    dense = isosurface.extract_isosurface(specks, 50.0, min_component_voxels=27, keep_level=90.0)
    assert dense.stats["specks_removed"] == 1
    kept = dense.vertices[dense.vertices[:, 0] > clean.vertices[:, 0].max()]
    assert len(kept) == dense.stats["vertices"] - clean.stats["vertices"] > 0


def test_opaque_value_is_where_the_ramp_reaches_the_fraction_of_its_peak():
    tf = transfer.TransferFunction("t", ((0.0, (1, 1, 1, 0.0)), (0.5, (1, 1, 1, 0.2)),
                                         (1.0, (1, 1, 1, 0.8))), domain=(0.0, 100.0))
    assert tf.opaque_value(0.5) == pytest.approx(50 + 50 * (0.4 - 0.2) / 0.6)
    assert tf.opaque_value(0.25) == pytest.approx(50.0)


def test_vertex_budget_keeps_the_silhouette():
    vol = _sphere(n=48)
    full = isosurface.extract_isosurface(vol, 50.0)
    small = isosurface.extract_isosurface(vol, 50.0, max_vertices=full.stats["vertices"] // 5)
    assert small.stats["vertices"] <= full.stats["vertices"] // 5
    assert small.stats["vertices"] > full.stats["vertices"] // 20
    np.testing.assert_allclose(np.ptp(small.vertices, 0), np.ptp(full.vertices, 0), rtol=0.05)


def test_refine_follows_the_trilinear_field_with_more_vertices():
    vol = _sphere(n=24)
    coarse = isosurface.extract_isosurface(vol, 50.0)
    fine = isosurface.extract_isosurface(vol, 50.0, refine=2.0)
    assert 3.0 < fine.stats["vertices"] / coarse.stats["vertices"] < 5.0
    # the fine vertices sit on the iso level of the field Cycles samples (trilinear)
    assert np.abs(_sample(vol, fine.vertices) - 50.0).mean() < 0.5
    np.testing.assert_allclose(np.ptp(fine.vertices, 0), np.ptp(coarse.vertices, 0), rtol=0.05)
    budget = isosurface.extract_isosurface(vol, 50.0, refine=2.0,
                                           max_vertices=coarse.stats["vertices"])
    assert budget.stats["vertices"] <= coarse.stats["vertices"]
    with pytest.raises(isosurface.SurfaceError, match="refine"):
        isosurface.extract_isosurface(vol, 50.0, refine=0.5)


def test_a_vertex_budget_never_marches_the_refined_grid_it_would_cut_back(monkeypatch):
    vol = _sphere(n=24)
    coarse = isosurface.extract_isosurface(vol, 50.0).stats["vertices"]
    fine = isosurface.extract_isosurface(vol, 50.0, refine=3.0).stats["vertices"]
    factors = []
    resample = isosurface._march_resampled
    monkeypatch.setattr(isosurface, "_march_resampled", lambda work, iso, spacing, factor:
                        factors.append(factor) or resample(work, iso, spacing, factor))
    budget = 2 * coarse
    cut = isosurface.extract_isosurface(vol, 50.0, refine=3.0, max_vertices=budget)
    assert factors and max(factors) < 2.0               # never the refined grid (3.0)
    assert 0.7 * budget < cut.stats["vertices"] <= budget
    assert cut.stats["vertices_full"] == pytest.approx(fine, rel=0.2)
    assert cut.stats["vertices_full_estimated"]
    factors.clear()                                      # a budget it fits: marched as asked
    kept = isosurface.extract_isosurface(vol, 50.0, refine=3.0, max_vertices=2 * fine)
    assert factors == [3.0] and kept.stats["vertices"] == kept.stats["vertices_full"] == fine
    assert not kept.stats["vertices_full_estimated"]


def test_a_refine_that_would_exhaust_memory_is_refused_before_resampling(monkeypatch):
    vol = _sphere(n=24)                                  # 13,824 voxels
    monkeypatch.setattr(isosurface, "MAX_REFINED_VOXELS", 13_824 * 27)
    isosurface.extract_isosurface(vol, 50.0, refine=3.0)      # exactly at the limit
    with pytest.raises(isosurface.SurfaceError, match="use a refine of at most"):
        isosurface.extract_isosurface(vol, 50.0, refine=3.5)
    monkeypatch.setattr(isosurface, "MAX_REFINED_VOXELS", 13_824 - 1)
    isosurface.extract_isosurface(vol, 50.0)         # refine 1 resamples nothing


@pytest.mark.parametrize("shape", [(12, 10, 9), (1, 7, 7), (6, 1, 5), (2, 2, 2), (9, 9)])
def test_fill_cavities_is_binary_fill_holes(shape):
    rng = np.random.default_rng(sum(shape))
    for density in (0.3, 0.55, 0.8):
        mask = rng.random(shape) < density
        np.testing.assert_array_equal(isosurface.fill_cavities(mask),
                                      ndimage.binary_fill_holes(mask))
    shell = np.zeros((7, 7, 7), bool)
    shell[1:6, 1:6, 1:6] = True
    shell[2:5, 2:5, 2:5] = False                 # a closed cavity: filled
    filled = isosurface.fill_cavities(shell)
    assert filled[3, 3, 3] and not filled[0, 0, 0]


def test_iso_outside_range_is_refused():
    vol = _sphere()
    with pytest.raises(isosurface.SurfaceError, match="outside the volume's range"):
        isosurface.extract_isosurface(vol, 500.0)


def test_lowest_visible_value_of_presets():
    vol = volume.phantom(16)
    tf = transfer.preset_for(vol, "electron_density")
    lo, hi = vol.value_range
    assert tf.lowest_visible_value() == pytest.approx(lo + 40 / 255 * (hi - lo))
    assert tf.rgba([lo])[0, 3] == 0
    assert tf.rgba([tf.lowest_visible_value() + 1.0])[0, 3] > 0
    ct = transfer.PRESETS["ct_bone"]
    assert ct.lowest_visible_value() == pytest.approx(150, abs=1e-6)


def test_hu_preset_on_non_ct_is_refused():
    with pytest.raises(ValueError, match="Hounsfield"):
        transfer.preset_for(volume.phantom(16), "ct_bone")


def test_neghip_isosurface_vertex_count(shared_data):
    raw = np.fromfile(shared_data / "neghip_64x64x64_uint8.raw", np.uint8)
    vol = volume.Volume(raw.reshape(64, 64, 64).transpose(2, 1, 0), (1, 1, 1),
                        volume.axis_affine((1, 1, 1)))
    tf = transfer.preset_for(vol, "electron_density")
    surf = isosurface.extract_isosurface(vol, tf.lowest_visible_value())
    print("Neghip vertices at the lowest visible value:", surf.stats)
    # the paper reports 35,435 vertices; same order of magnitude
    assert 10_000 < surf.stats["vertices"] < 60_000
