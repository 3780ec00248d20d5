import numpy as np
import pytest

from pvrt.addon import bake_cache, directions, fit, interp, metrics, modes, sh

DIRS = directions.fibonacci_sphere(400)


def smooth(dirs, n_vertices=6):
    """Smooth radiance (V, D, 4): a broad lobe per vertex, alpha 1."""
    axis = directions.heldout_directions(n_vertices, seed=9)
    rgb = np.exp(3.0 * (axis @ dirs.T - 1))[..., None] * [1.0, 0.5, 0.25]
    return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,))], axis=2)


def brute_force(grid, d):
    """Weights of every triangle (N, T, 3) and the best-containing triangle (N,)."""
    w = np.einsum("tij,nj->nti", grid.corner_inverse, d)
    return w, w.min(axis=2).argmax(axis=1)


@pytest.mark.parametrize("n", [12, 400, 2000])
def test_grid_lookup_finds_the_containing_triangle(n):
    grid = interp.DirectionGrid(directions.fibonacci_sphere(n))
    q = np.concatenate([directions.heldout_directions(3000, seed=n),
                        [[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [-1.0, 0, 0]]])
    tri, weights = grid.locate(q)
    w, best = brute_force(grid, q)
    rows = np.arange(len(q))
    assert np.all(w[rows, tri].min(axis=1) >= -1e-12)
    assert np.mean(tri == best) > 0.999
    np.testing.assert_allclose(weights, w[rows, best] / w[rows, best].sum(1, keepdims=True),
                               atol=1e-9)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    assert grid.candidates.shape[1] <= 16


def test_grid_refuses_directions_that_do_not_surround_the_origin():
    with pytest.raises(ValueError, match="surround the origin"):
        interp.DirectionGrid(DIRS[DIRS[:, 2] > 0.1])


def test_interpolation_is_exact_at_the_sample_directions():
    values = smooth(DIRS)
    model = interp.fit_interpolated(values, np.ones(values.shape[:2], bool), DIRS)
    for j in (0, 17, 199, 399):
        np.testing.assert_allclose(model.evaluate(DIRS[j]), values[:, j], rtol=1e-6)
    picks = np.array([5, 77, 123, 250, 301, 399])
    np.testing.assert_allclose(model.evaluate(DIRS[picks]), values[np.arange(6), picks],
                               rtol=1e-6)


def test_single_and_per_vertex_match_direct_numpy():
    values = smooth(DIRS)
    model = interp.fit_interpolated(values, np.ones(values.shape[:2], bool), DIRS)
    d = directions.heldout_directions(6, seed=3)
    w, best = brute_force(model.grid, d)
    w = w[np.arange(6), best]
    w /= w.sum(axis=1, keepdims=True)
    ids = model.grid.triangles[best]
    direct = np.einsum("vjc,vj->vc", values[np.arange(6)[:, None], ids], w)
    np.testing.assert_allclose(model.evaluate(d), direct, rtol=1e-5)
    shared = np.einsum("vjc,j->vc", values[:, ids[2]], w[2])
    np.testing.assert_allclose(model.evaluate(d[2]), shared, rtol=1e-5)


def test_smooth_signal_interpolates_well_between_samples():
    values = smooth(DIRS)
    held = directions.heldout_directions(500)
    model = interp.fit_interpolated(values, np.ones(values.shape[:2], bool), DIRS)
    assert metrics.psnr(model.evaluate_set(held), smooth(held)) > 35


def test_unbaked_entries_are_filled_from_the_sh_fit():
    values = smooth(DIRS)
    mask = directions.faced_mask(directions.heldout_directions(6, seed=9), DIRS)
    holes = values.copy()
    holes[~mask] = np.nan
    # 400 directions: SH 196 (order 13), not the default order 19's 400 coefficients
    assert interp.default_fill_order(len(DIRS)) == 13
    sh_fill = fit.fit_sh(holes, mask, DIRS, 13)
    model = interp.fit_interpolated(holes, mask, DIRS, fill=sh_fill)
    np.testing.assert_array_equal(model.samples[mask], values[mask].astype(np.float32))
    np.testing.assert_allclose(model.samples[~mask], sh_fill.evaluate_set(DIRS)[~mask],
                               rtol=1e-5, atol=1e-6)
    default = interp.fit_interpolated(holes, mask, DIRS)
    np.testing.assert_allclose(default.samples, model.samples, rtol=1e-6)


def test_nan_in_a_baked_entry_is_refused():
    values = smooth(DIRS)
    values[2, 10] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        interp.fit_interpolated(values, np.ones(values.shape[:2], bool), DIRS)


def test_bytes_round_trip_and_quantisation():
    values = smooth(DIRS)
    model = interp.fit_interpolated(values, np.ones(values.shape[:2], bool), DIRS)
    assert model.name == "interp"
    assert model.bytes_per_vertex() == pytest.approx(400 * 4 * 4 + 400 * 3 * 4 / 6)
    back = modes.load_model(model.to_arrays())
    np.testing.assert_array_equal(back.evaluate(DIRS[3]), model.evaluate(DIRS[3]))
    q = model.quantized(16)
    held = directions.heldout_directions(100)
    assert metrics.psnr(q.evaluate_set(held), model.evaluate_set(held)) > 80


def test_the_fill_of_a_bake_of_few_directions_is_not_underdetermined():
    """The fill's order follows the directions: at 200, SH 400 for about 110 baked
    directions a vertex extrapolated wildly at the edge of the faced ones, which the samples
    there interpolate."""
    assert interp.default_fill_order(4000) == interp.DEFAULT_FILL_ORDER
    assert interp.default_fill_order(200) == 9 and (9 + 1) ** 2 <= 200 // 2
    assert interp.default_fill_order(4) == 1
    dirs = directions.fibonacci_sphere(200)
    held = directions.heldout_directions(40)
    rng = np.random.default_rng(3)
    normals = rng.normal(size=(30, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    coeffs = 0.1 * rng.normal(size=(30, 4, 16))
    coeffs[:, :, 0] += 1.0

    def part(d):
        mask = directions.faced_mask(normals, d)
        values = np.einsum("vck,dk->vdc", coeffs, sh.sh_basis(d, 3)).astype(np.float32)
        return mask, values[mask]

    bake = bake_cache.BakeResult(dirs, *part(dirs), 4, 0, "ray",
                                 bake_cache.HeldOut(held, *part(held), 16))
    assert modes.sh_fits_needed(["interp"], 200) == {9}
    psnr = modes.measure(modes.fit_mode("interp", bake), bake)["psnr"]
    old = interp.fit_interpolated(bake.values, bake.mask, dirs,
                                  fill_order=interp.DEFAULT_FILL_ORDER)
    assert psnr > modes.measure(old, bake)["psnr"] + 5.0
