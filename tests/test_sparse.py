"""Sparse residual samples over a band-limited base (addon/sparse.py, ``<base>+r<N>``): the
choice of samples, the evaluation paths, storage, bytes per vertex and the hard cases."""

import numpy as np
import pytest

from pvrt.addon import bake_cache, directions, fit, modes, recolour, sh, sparse

DIRS = directions.fibonacci_sphere(400)


def smooth_signal(n_vertices=40, order=2, seed=0, channels=4):
    """(V, D, C) float32 of order ``order``, positive."""
    rng = np.random.default_rng(seed)
    coeffs = 0.05 * rng.normal(size=(n_vertices, channels, (order + 1) ** 2))
    coeffs[:, :, 0] += 1.0
    return np.einsum("vck,dk->vdc", coeffs, sh.sh_basis(DIRS, order)).astype(np.float32)


def capped_bake(n_vertices=60, n_dirs=600, n_held=40, seed=8):
    """A bake of smooth radiance plus a bright cap with a sharp edge around each vertex's
    normal (the same function at the baked and the held-out directions)."""
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n_vertices, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    coeffs = 0.1 * rng.normal(size=(n_vertices, 4, 4))
    coeffs[:, :, 0] += 1.0

    def part(dirs):
        cap = (normals @ dirs.T > 0.85)[..., None] * np.array([0.5, 0.4, 0.3, 0.2])
        values = np.einsum("vck,dk->vdc", coeffs, sh.sh_basis(dirs, 1)) + cap
        mask = directions.faced_mask(normals, dirs)
        return mask, values.astype(np.float32)[mask]

    train, held = directions.fibonacci_sphere(n_dirs), directions.heldout_directions(n_held)
    return bake_cache.BakeResult(train, *part(train), 4, 0, "ray",
                                 bake_cache.HeldOut(held, *part(held), 16))


def fitted(values, mask=None, n=4.0, order=2):
    mask = np.ones(values.shape[:2], bool) if mask is None else mask
    base = fit.fit_sh(values, mask, DIRS, order)
    return sparse.fit_sparse(values, mask, DIRS, base, n, f"sh{(order + 1) ** 2}+r{n:g}"), base


def test_one_bright_direction_is_kept_exactly_where_sh_smears_it():
    values = smooth_signal()
    values[7, 123] += 5.0                                       # one bright spot
    model, base = fitted(values, n=0.5)
    # the spot is the largest residual of all: vertex 7 keeps it, with its exact value
    row = slice(model.indptr[7], model.indptr[8])
    assert 123 in model.dir_index[row]
    np.testing.assert_allclose(model.evaluate(DIRS[123])[7], values[7, 123], atol=1e-4)
    assert abs(base.evaluate(DIRS[123])[7] - values[7, 123]).max() > 1.0
    # as sharp as the direction spacing: nothing at the far side of the sphere
    np.testing.assert_allclose(model.evaluate(-DIRS[123])[7], base.evaluate(-DIRS[123])[7],
                               atol=1e-6)


def test_bytes_follow_the_detail_vertex_by_vertex():
    values = smooth_signal()
    rng = np.random.default_rng(1)
    values[:5] += rng.random((5, len(DIRS), 4), dtype=np.float32)   # five detailed vertices
    model, _ = fitted(values, n=10.0)
    counts = model.counts
    assert counts[:5].min() > 5 * max(counts[5:].max(), 1)
    assert len(model.values) == 10 * len(values)                 # the average is the target
    each = model.bytes_each()
    assert each.mean() == pytest.approx(model.bytes_per_vertex())
    assert each[:5].min() > each[5:].max()
    split = model.bytes_split()
    assert sum(split.values()) == pytest.approx(model.bytes_per_vertex())


def test_all_zero_radiance_keeps_nothing_and_evaluates_to_zero():
    values = np.zeros((12, len(DIRS), 4), np.float32)
    model, _ = fitted(values)
    assert len(model.values) == 0 and np.all(model.counts == 0)
    for d in (DIRS[5], np.tile(DIRS[9], (12, 1))):
        out = model.evaluate(d)
        assert out.shape == (12, 4) and np.all(out == 0)
    q = model.quantized(16)
    assert np.all(q.evaluate(DIRS[5]) == 0) and np.isfinite(q.bytes_per_vertex())


def test_alpha_identically_one_stays_one():
    values = smooth_signal()
    values[..., 3] = 1.0
    values[3, 50, :3] += 2.0
    model, base = fitted(values, n=2.0)
    for d in DIRS[::37]:
        # the ridge of the SH base biases a constant by 0.1%; the samples never add to it
        err, base_err = (np.abs(m.evaluate(d)[:, 3] - 1.0) for m in (model, base))
        assert np.all(err <= base_err + 1e-6) and err.max() < 2e-3


def test_unbaked_entries_are_never_kept_or_read_and_few_baked_directions_work():
    values = smooth_signal(n_vertices=20)
    rng = np.random.default_rng(2)
    values += 0.3 * rng.random(values.shape, dtype=np.float32)
    normals = rng.normal(size=(20, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    mask = directions.faced_mask(normals, DIRS)
    mask[0] = False
    mask[0, [10, 11, 12]] = True                              # a vertex with three directions
    values[~mask] = np.nan                                    # unbaked: never read
    model, _ = fitted(values, mask, n=30.0, order=1)
    vertex = np.repeat(np.arange(20), model.counts)
    assert mask[vertex, model.dir_index].all()
    assert set(model.dir_index[model.indptr[0]:model.indptr[1]]) <= {10, 11, 12}
    top = float(np.nanmax(values))
    for d in (DIRS[10], rng.normal(size=(20, 3))):
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        got = model.evaluate(d)
        assert np.isfinite(got).all() and np.abs(got).max() < 2.0 * top
    # every vertex at the unbaked directions next to its baked ones: bounded, no ringing up
    edge = ~mask & (normals @ DIRS.T > -0.2)
    got = model.evaluate_set(DIRS)
    assert edge.sum() > 20 and np.abs(got[edge]).max() < 2.0 * top
    # at a baked, kept direction of the three-direction vertex its sample makes it exact
    assert model.counts[0] > 0
    i = model.dir_index[model.indptr[0]]
    np.testing.assert_allclose(model.evaluate(DIRS[i])[0], values[0, i], atol=1e-4)


def test_per_vertex_one_direction_and_recolourer_agree():
    values = smooth_signal(n_vertices=25)
    values += 0.2 * np.random.default_rng(3).random(values.shape, dtype=np.float32)
    model, _ = fitted(values, n=20.0)
    rng = np.random.default_rng(4)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    one = model.evaluate(d)
    np.testing.assert_allclose(model.evaluate(np.tile(d, (25, 1))), one, atol=1e-6)
    np.testing.assert_allclose(model.evaluate_set(d[None])[:, 0], one, atol=1e-6)
    per = rng.normal(size=(25, 3))
    per /= np.linalg.norm(per, axis=1, keepdims=True)
    r = recolour.Recolourer(model)
    np.testing.assert_allclose(r.colours(d), one, atol=1e-6)
    np.testing.assert_allclose(r.colours(per), model.evaluate(per), atol=1e-6)
    # direct numpy: base plus each vertex's samples at its triangle's corners
    tri, w = model.grid.locate(per)
    want = model.base.evaluate(per).astype(np.float64)
    for v in range(25):
        row = slice(model.indptr[v], model.indptr[v + 1])
        for corner, wc in zip(model.grid.triangles[tri[v]], w[v]):
            hit = model.dir_index[row] == corner
            want[v] += wc * model.values[row][hit].sum(0)
    np.testing.assert_allclose(model.evaluate(per), want, atol=1e-5)


def test_storage_round_trip_quantisation_and_channel_mixing(tmp_path):
    values = smooth_signal(n_vertices=30)
    values += 0.2 * np.random.default_rng(5).random(values.shape, dtype=np.float32)
    model, _ = fitted(values, n=15.0)
    d = DIRS[17] * 0.6 + DIRS[18] * 0.4
    d /= np.linalg.norm(d)
    again = type(model).from_arrays(model.to_arrays())
    np.testing.assert_array_equal(again.evaluate(d), model.evaluate(d))
    assert again.name == model.name == "sh9+r15"
    for bits, tol in ((16, 3e-3), (8, 3e-2)):     # samples at SAMPLE_BITS = 8 in both
        q = model.quantized(bits)
        assert q.bits == bits
        np.testing.assert_allclose(q.evaluate(d), model.evaluate(d), atol=tol)
        reloaded = type(model).from_arrays(q.to_arrays())
        np.testing.assert_array_equal(reloaded.evaluate(d), q.evaluate(d))
        assert reloaded.bytes_per_vertex() == pytest.approx(q.bytes_per_vertex())
    # a 16-bit model: the base in 16 bits; a sample 1 byte a channel, 2 for its direction
    q = model.quantized(16)
    assert q._packed["values"][0].dtype == np.uint8
    assert q.bytes_split()["samples"] == pytest.approx(15 * (4 + 2) + sparse.INDPTR_BYTES)
    assert q.bytes_split()["base"] == pytest.approx(model.base.quantized(16).bytes_per_vertex())
    matrix = np.random.default_rng(6).random((4, 3)).astype(np.float32)
    np.testing.assert_allclose(model.mix_channels(matrix).evaluate(d),
                               model.evaluate(d) @ matrix, atol=1e-5)


def test_float32_and_float64_values_give_the_same_model():
    values = smooth_signal(n_vertices=20)
    values += 0.2 * np.random.default_rng(7).random(values.shape, dtype=np.float32)
    a, _ = fitted(values, n=8.0)
    b, _ = fitted(values.astype(np.float64), n=8.0)
    d = DIRS[40]
    np.testing.assert_allclose(a.evaluate(d), b.evaluate(d), atol=1e-5)
    assert len(a.values) == len(b.values)


def test_specs_bytes_and_fit_all(tmp_path):
    assert modes.parse_modes("pca8x4+r10, sh49+r5,shc100+r2") == \
        ["pca8x4+r10", "sh49+r5", "shc100+r2"]
    for bad in ("interp+r5", "sh49+r0", "auto+r3", "sh50+r3"):
        with pytest.raises(ValueError):
            modes.parse_modes(bad)
    assert modes.sh_orders_needed(["pca8x4sh100+r10"]) == {9}
    bake = capped_bake()
    fitted_modes = modes.fit_all(["sh16", "sh16+r40"], bake)
    rows = {row["spec"]: row for _, row in fitted_modes}
    row = rows["sh16+r40"]
    assert row["psnr_16bit"] > rows["sh16"]["psnr_16bit"] + 1   # at held-out directions
    assert row["bytes_per_vertex_16bit"] == pytest.approx(
        modes.bytes_per_vertex("sh16+r40", 600, 60))
    spread = row["bytes_per_vertex_percentiles"]
    assert spread["p0"] <= spread["p50"] <= spread["p100"]
    assert sum(row["bytes_histogram"]["counts"]) == 60
    modes.save(tmp_path, fitted_modes)
    loaded = modes.load(tmp_path, "sh16+r40")
    assert loaded.kind == "sparse" and loaded.bits == row["stored_bits"]
    assert loaded.bytes_per_vertex() == pytest.approx(row["bytes_per_vertex_stored"])
    np.testing.assert_allclose(
        loaded.evaluate(DIRS[3]),
        fitted_modes[1][0].quantized(row["stored_bits"]).evaluate(DIRS[3]), atol=1e-6)


def test_one_huge_sample_leaves_the_other_vertices_samples_in_8_bits():
    """The samples share one 8-bit scale a channel: a bright spot of 1e4 makes its step
    about 40, so every other vertex's residuals round to 0, and 0 is a level: they keep
    their stored base's accuracy (before: each moved by up to half a step)."""
    values = smooth_signal()
    values[7, 123] += 1e4
    values[3, 50] -= 30.0                 # and a dark one: samples of both signs
    model, base = fitted(values, n=20.0, order=1)      # every vertex keeps samples
    others = ~np.isin(np.arange(len(values)), (3, 7))
    stored = model.quantized(8)

    def error(m):
        return np.abs(m.evaluate_set(DIRS)[others] - values[others]).max()

    assert error(stored) <= error(base.quantized(8)) + 1e-4
    np.testing.assert_allclose(stored.evaluate(DIRS[123])[7], values[7, 123], rtol=1e-2)


def test_quantize_keeps_an_exact_zero_and_the_range():
    from pvrt.addon.models import dequantize, quantize

    a = np.array([[-3.7, 0.2, 5.0], [0.0, 0.0, 1.0], [10.1, 0.7, 0.0], [0.01, 0.5, 2.0]],
                 np.float32)
    q, scale, offset = quantize(a, 8, keep_zero=True)
    back = dequantize(q, scale, offset)
    assert back[1, 0] == 0.0                    # both signs: 0 exactly
    assert np.all(np.abs(back - a) <= scale / 2 + 1e-6)
    np.testing.assert_array_equal(quantize(a, 8)[0][:, 1:], q[:, 1:])   # one sign: as before
