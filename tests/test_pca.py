import numpy as np
import pytest

from pvrt.addon import bake_cache, cores, directions, fit, metrics, models, modes, pca, sh

DIRS = directions.fibonacci_sphere(900)
HELD = directions.heldout_directions(300)


def low_rank_sharp(n_vertices, dirs, seed=0):
    """Radiance (V, D, 4) that is rank 3 across the vertices of each of two groups but sharp
    across directions (lobes ~8 degrees wide). Vertex v belongs to group v % 2."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(2, 3, 4, 3))
    centres /= np.linalg.norm(centres, axis=-1, keepdims=True)
    patterns = np.exp(60.0 * (np.einsum("gpjx,dx->gpdj", centres, dirs) - 1)).sum(-1)
    colour = rng.random((2, 3, 4))
    colour[..., 3] = 0.2
    mix = np.random.default_rng(seed + 1).random((n_vertices, 3))
    group = np.arange(n_vertices) % 2
    return np.einsum("vp,vpd,vpc->vdc", mix, patterns[group], colour[group])


def test_kmeans_finds_separated_blobs_deterministically():
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 3, size=300)
    x = np.array([[0, 0], [10, 0], [0, 10]])[truth] + rng.normal(scale=0.5, size=(300, 2))
    labels = pca.kmeans(x, 3, seed=5)
    assert len({(a, b) for a, b in zip(truth, labels)}) == 3
    np.testing.assert_array_equal(labels, pca.kmeans(x, 3, seed=5))
    with pytest.raises(ValueError):
        pca.kmeans(x[:2], 3)


def test_kmeans_never_leaves_a_cluster_empty():
    x = np.repeat(np.eye(2), 10, axis=0)
    labels = pca.kmeans(x, 4, seed=1)
    assert set(labels) == {0, 1, 2, 3}
    # duplicate rows, clusters up to the rows: refilling an empty cluster must not take the
    # only point of another (a review found 7 of these 1,860 with an empty one)
    for n_distinct in range(1, 6):
        for reps in (1, 2, 3, 5):
            for k in range(2, min(8, n_distinct * reps) + 1):
                for seed in range(20):
                    rng = np.random.default_rng(seed)
                    x = np.repeat(rng.normal(size=(n_distinct, 3)), reps, axis=0)
                    labels = pca.kmeans(x[rng.permutation(len(x))], k, seed)
                    assert np.all(np.bincount(labels, minlength=k) > 0), (n_distinct, reps, k)


def test_randomised_components_span_the_exact_subspace():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(200, 4)) @ rng.normal(size=(4, 120))
    x -= x.mean(axis=0)
    fast = pca.principal_components(x, 4)
    exact = np.linalg.svd(x, full_matrices=False)[2][:4]
    np.testing.assert_allclose(fast @ fast.T, np.eye(4), atol=1e-10)
    np.testing.assert_allclose(np.abs(fast @ exact.T).sum(axis=0), 1.0, atol=1e-8)
    # up to GRAM_MAX_RATIO times m + 10 rows (a cluster of a few hundred vertices), exact
    wide = rng.normal(size=(pca.GRAM_MAX_RATIO * 18, 8)) @ rng.normal(size=(8, 300)) \
        + 1e-3 * rng.normal(size=(pca.GRAM_MAX_RATIO * 18, 300))
    wide -= wide.mean(axis=0)
    top = pca.principal_components(wide, 8)
    np.testing.assert_allclose(np.abs(top @ np.linalg.svd(wide, full_matrices=False)[2][:8].T),
                               np.eye(8), atol=1e-6)
    # a spectrum over ten orders of magnitude (in the Gram matrix): still orthonormal, exact
    steep = (rng.normal(size=(60, 60)) * np.logspace(0, -5, 60)) @ rng.normal(size=(60, 400))
    steep -= steep.mean(axis=0)
    top = pca.principal_components(steep, 40)
    np.testing.assert_allclose(top @ top.T, np.eye(40), atol=1e-12)
    np.testing.assert_allclose(np.abs(top @ np.linalg.svd(steep, full_matrices=False)[2][:40].T),
                               np.eye(40), atol=1e-6)
    three = x[:3] - x[:3].mean(axis=0)
    padded = pca.principal_components(three, 5)
    assert not padded[3:].any()
    np.testing.assert_allclose(three @ padded.T @ padded, three, atol=1e-10)


def test_float32_components_match_float64_and_keep_only_the_rank():
    rng = np.random.default_rng(3)
    x = (rng.normal(size=(150, 30)) * np.logspace(0, -2, 30)) @ rng.normal(size=(30, 400))
    x -= x.mean(axis=0)
    exact = pca.principal_components(x, 20)
    single = pca.principal_components(x.astype(np.float32), 20)
    np.testing.assert_allclose(single @ single.T, np.eye(20), atol=1e-5)
    np.testing.assert_allclose(np.abs(single @ exact.T), np.eye(20), atol=1e-3)
    # rank 3 in a cluster of 12 rows and 8 components: the float32 Gram's rounding (here its
    # zero eigenvalues come out up to 9e-8 of the largest) gives no spurious components
    three = rng.normal(size=(12, 3)) @ rng.normal(size=(3, 400))
    three -= three.mean(axis=0)
    padded = pca.principal_components(three.astype(np.float32), 8)
    assert np.count_nonzero(np.abs(padded).sum(axis=1)) == 3
    np.testing.assert_allclose(three @ padded.T @ padded, three, atol=1e-4 * np.abs(three).max())
    means, bases = pca.cluster_pca(three, np.zeros(12, int), 1, 8, dtype=np.float32)
    np.testing.assert_allclose(bases[0], padded, atol=1e-6)
    assert means.dtype == bases.dtype == np.float64


def test_float32_components_from_the_range_finder_match_float64():
    # more rows and columns than GRAM_MAX_RATIO * (m + 10): the randomised range finder,
    # which runs in the rows' own precision
    rng = np.random.default_rng(5)
    x = (rng.normal(size=(600, 30)) * np.logspace(0, -2, 30)) @ rng.normal(size=(30, 400))
    x -= x.mean(axis=0)
    assert min(x.shape) > pca.GRAM_MAX_RATIO * (20 + 10)
    exact = pca.principal_components(x, 20)
    single = pca.principal_components(x.astype(np.float32), 20)
    np.testing.assert_allclose(single @ single.T, np.eye(20), atol=1e-5)
    np.testing.assert_allclose(np.abs(single @ exact.T), np.eye(20), atol=1e-3)


def test_rows_too_near_dependent_for_float32_fall_back_to_float64(monkeypatch):
    rng = np.random.default_rng(4)
    y = rng.normal(size=(3, 50))
    near = np.vstack([y, y[0] + 1e-4 * rng.normal(size=50)])        # condition about 1e5
    with pytest.raises(np.linalg.LinAlgError):
        pca._orthonormal_rows(near.astype(np.float32))
    rows = pca._orthonormal_rows(near)                               # float64 resolves them
    np.testing.assert_allclose(rows @ rows.T, np.eye(4), atol=1e-10)
    # a cluster whose float32 components do not come out orthonormal is computed in float64
    calls = []
    real = pca.principal_components

    def unresolved(x, m, seed=0):
        calls.append(x.dtype)
        if x.dtype == np.float32:
            raise np.linalg.LinAlgError("too near dependent")
        return real(x, m, seed)

    x = rng.normal(size=(20, 30))
    monkeypatch.setattr(pca, "principal_components", unresolved)
    _, bases = pca.cluster_pca(x, np.zeros(20, int), 1, 4, dtype=np.float32)
    assert calls == [np.float32, np.float64]
    np.testing.assert_allclose(bases[0], real(x - x.mean(axis=0), 4), atol=1e-12)


def test_pca_of_a_low_rank_signal_reproduces_its_sh_fit():
    values = low_rank_sharp(60, DIRS)
    mask = np.ones(values.shape[:2], bool)
    high = fit.fit_sh(values, mask, DIRS, 12)
    model = pca.fit_pca(values, mask, DIRS, 3, 2, sh_model=high)
    assert model.name == "pca3"
    assert len(set(model.labels[::2])) == 1 and len(set(model.labels[1::2])) == 1
    ref = high.evaluate_set(HELD)
    assert metrics.psnr(model.evaluate_set(HELD), ref) > 80


def test_evaluate_single_and_per_vertex_match_direct_numpy():
    values = low_rank_sharp(40, DIRS, seed=3)
    model = pca.fit_pca(values, np.ones(values.shape[:2], bool), DIRS, 2, 3, L=6)
    coeffs = model.means[model.labels] + np.einsum("vm,vmck->vck", model.weights,
                                                   model.bases[model.labels])
    d = HELD[:40]
    direct = np.einsum("vck,vk->vc", coeffs.astype(np.float64), sh.sh_basis(d, 6))
    np.testing.assert_allclose(model.evaluate(d), direct, rtol=1e-4, atol=1e-5)
    shared = np.einsum("vck,k->vc", coeffs.astype(np.float64), sh.sh_basis(d[5], 6))
    np.testing.assert_allclose(model.evaluate(d[5]), shared, rtol=1e-4, atol=1e-5)
    assert model.evaluate(d[5]).dtype == np.float32


def test_cpca_beats_sh_at_an_equal_byte_budget():
    n = 400
    values = low_rank_sharp(n, DIRS)
    truth = low_rank_sharp(n, HELD)
    mask = np.ones(values.shape[:2], bool)
    cpca = pca.fit_pca(values, mask, DIRS, 3, 2)
    budget = cpca.bytes_per_vertex()
    k = max(k for k in (1, 4, 9, 16, 25) if k * 4 * 4 <= budget + 1e-9) + 0
    sh_model = fit.fit_sh(values, mask, DIRS, sh.sh_order(k))
    assert sh_model.bytes_per_vertex() <= budget
    assert metrics.psnr(cpca.evaluate_set(HELD), truth) > \
        metrics.psnr(sh_model.evaluate_set(HELD), truth) + 10


def test_bytes_round_trip_and_quantisation():
    values = low_rank_sharp(50, DIRS, seed=4)
    model = pca.fit_pca(values, np.ones(values.shape[:2], bool), DIRS, 4, 2, L=6)
    shared = 2 * (1 + 4) * 4 * 49 * 4 / 50
    assert model.bytes_per_vertex() == pytest.approx(4 * 4 + 2 + shared)
    q = model.quantized(16)
    # means and bases as entropy-coded streams within SHARED_MEAN_BITS a number, with a
    # float32 step per row (2 clusters x (1 + 4) vectors x 4 channels), and the tables' shapes
    stored = q.to_arrays()
    rows = 2 * (1 + 4) * 4
    for f, n_rows in (("means", 2 * 4), ("bases", 2 * 4 * 4)):
        # one step a row, or one for all where the rows weigh alike (the means: 25 vertices
        # in each cluster)
        assert stored[f + "_step"].shape == ((1,) if f == "means" else (n_rows,))
        assert stored[f + "_step"].dtype == np.float32
        assert stored[f].dtype == np.uint8 and stored[f].ndim == 1
        assert stored[f].size <= models.SHARED_MEAN_BITS * n_rows * 49 / 8
    shared_q = sum(a.nbytes for k, a in stored.items() if k.startswith(("means", "bases")))
    for f in ("means", "bases"):                    # quantised in their principal channels
        rotation = stored[f + "_rotation"]
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(4), atol=1e-5)
        assert int(stored[f + "_axis"]) == model.channel_axes[f]
    assert shared_q <= (rows * (49 * models.SHARED_MEAN_BITS / 8 + 4) + 2 * (8 + 8 * 4)
                        + 2 * (4 * 4 * 4 + 8))
    assert q.bytes_per_vertex() == pytest.approx(4 * 2 + 2 + shared_q / 50 + 4 * 8 / 50)
    assert q.bytes_per_vertex() <= modes.bytes_per_vertex("pca4x2sh49", 8, 50)
    assert q.bases.dtype == np.float32  # evaluated dequantised
    again = modes.load_model(q.to_arrays())
    assert again.to_arrays()["bases"].dtype == np.uint8
    np.testing.assert_allclose(again.evaluate_set(HELD), q.evaluate_set(HELD), atol=1e-6)
    ref = model.evaluate_set(HELD)
    # at most 3 bits a number, where a table of 392 numbers (the means) pays the coder's
    # learning of their distribution: about 36 dB
    assert metrics.psnr(q.evaluate_set(HELD), ref) > 33
    np.testing.assert_array_equal(q.labels, model.labels)
    with pytest.raises(ValueError, match="clusters"):
        pca.fit_pca(None, None, None, 4, 70000, sh_model=models.SHModel(np.zeros((5, 1, 4))))
    back = modes.load_model(model.to_arrays())
    assert isinstance(back, pca.PCAModel)
    np.testing.assert_array_equal(back.evaluate(HELD[0]), model.evaluate(HELD[0]))


def test_reconstruction_errors_match_direct_projection():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(30, 12))
    labels = np.arange(30) % 3
    means, bases = pca.cluster_pca(x, labels, 3, 2)
    err = pca.reconstruction_errors(x, means, bases)
    for q in range(3):
        r = x - means[q]
        direct = ((r - r @ bases[q].T @ bases[q]) ** 2).sum(axis=1)
        np.testing.assert_allclose(err[:, q], direct, atol=1e-10)


def test_cluster_pca_on_every_core_equals_one_cluster_at_a_time(monkeypatch):
    """The clusters' PCAs, computed a cluster a core with the BLAS on one thread each, are
    those computed one after the other; the BLAS's threads are restored after."""
    from threadpoolctl import threadpool_info

    def blas_threads():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    rng = np.random.default_rng(12)
    x = rng.normal(size=(90, 40)) * np.linspace(3.0, 0.1, 40)
    labels = np.arange(90) % 5
    seen, components = [], pca._components_in

    def spy(*args):
        seen.append(blas_threads())
        return components(*args)

    monkeypatch.setattr(pca, "_components_in", spy)
    before = blas_threads()
    together = pca.cluster_pca(x, labels, 5, 6)
    assert blas_threads() == before
    if (cores.os.cpu_count() or 1) > 1:
        assert len(seen) == 5 and all(n == 1 for threads in seen for n in threads)
    monkeypatch.setattr(cores.os, "cpu_count", lambda: 1)
    apart = pca.cluster_pca(x, labels, 5, 6)
    np.testing.assert_array_equal(together[0], apart[0])
    # the same subspaces (rows' signs and rounding aside)
    for a, b in zip(together[1], apart[1]):
        np.testing.assert_allclose(np.abs(a @ b.T), np.eye(6), atol=1e-8)
    # each row's weights and reconstruction, a cluster a core, are its own cluster's
    monkeypatch.setattr(cores.os, "cpu_count", lambda: 2)
    means, bases = together
    centred = x - means[labels]
    weights = np.einsum("vf,vmf->vm", centred, bases[labels])
    np.testing.assert_allclose(pca._weights(x, labels, means, bases), weights, atol=1e-12)
    np.testing.assert_allclose(pca._reconstruct(x, labels, means, bases),
                               means[labels] + np.einsum("vm,vmf->vf", weights, bases[labels]),
                               atol=1e-12)


def test_cpca_refinement_never_increases_the_coefficient_error():
    rng = np.random.default_rng(7)
    coeffs = rng.normal(size=(300, 2, 16)) * np.repeat(rng.random((3, 1, 16)), 100, axis=0)
    high = models.SHModel(coeffs + rng.normal(scale=0.05, size=coeffs.shape))

    def total_error(model):
        rebuilt = model.means[model.labels] + np.einsum("vm,vmck->vck", model.weights,
                                                        model.bases[model.labels])
        return ((rebuilt - high.coeffs) ** 2).sum()

    plain = pca.fit_pca(None, None, None, 2, 4, sh_model=high, refinements=0)
    refined = pca.fit_pca(None, None, None, 2, 4, sh_model=high, refinements=3)
    assert total_error(refined) < total_error(plain)
    assert not np.array_equal(refined.labels, plain.labels)


def test_shared_preparation_is_reused_and_tied_to_its_model():
    values = low_rank_sharp(40, DIRS)
    high = fit.fit_sh(values, np.ones(values.shape[:2], bool), DIRS, 6)
    shared = {}
    first = pca.fit_pca(None, None, None, 2, 3, sh_model=high, shared=shared)
    x = shared["x"]
    again = pca.fit_pca(None, None, None, 2, 3, sh_model=high, shared=shared)
    assert shared["x"] is x
    np.testing.assert_array_equal(first.labels, again.labels)
    np.testing.assert_allclose(again.weights, pca.fit_pca(None, None, None, 2, 3,
                                                          sh_model=high).weights)
    with pytest.raises(ValueError, match="another SH model"):
        pca.fit_pca(None, None, None, 2, 3, sh_model=models.SHModel(high.coeffs), shared=shared)


def test_a_fit_keeps_no_copy_of_its_coefficients_in_another_precision():
    """The PCA works on the SH model's float32 coefficients themselves (a read-only view):
    a float64 copy of them, and of the EM rounds' target, cost 852 MB each on Neghip at SH
    1,600. Traced peak over the coefficients' bytes, with no EM round / with two: 1.72 /
    7.43 here, 4.69 / 11.75 with those copies."""
    import tracemalloc

    rng = np.random.default_rng(0)
    L, dirs = 6, directions.fibonacci_sphere(200)
    degrees = sh.sh_degrees(L)
    high = models.SHModel((rng.normal(size=(4000, 4, 49)) / (1.0 + degrees)).astype(np.float32))
    mask = np.ones((4000, len(dirs)), bool)
    mask[:, ::3] = False
    complete = fit.completion(mask, dirs, L, smooth=True)
    for rounds, bound in ((0, 2.5), (2, 9.0)):
        shared = {}
        tracemalloc.start()
        try:
            pca.fit_pca(None, None, None, 8, 3, sh_model=high, shared=shared,
                        complete=complete, em_rounds=rounds)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < bound * high.coeffs.nbytes, (rounds, peak / high.coeffs.nbytes)
        assert np.shares_memory(shared["x"], high.coeffs) and not shared["x"].flags.writeable


def _half_faced_fit():
    """Sharp radiance on 80 vertices that each face about half of ``DIRS``: values, mask,
    its order-8 SH fit and that fit's completion."""
    values = low_rank_sharp(80, DIRS, seed=3)
    normals = np.random.default_rng(4).normal(size=(80, 3))
    mask = directions.faced_mask(normals / np.linalg.norm(normals, axis=1, keepdims=True), DIRS)
    return values, mask, fit.fit_sh(values, mask, DIRS, 8), fit.completion(mask, DIRS, 8)


def test_em_rounds_fit_the_baked_directions_better():
    values, mask, high, complete = _half_faced_fit()

    def baked_error(model):
        return ((model.evaluate_set(DIRS) - values)[mask] ** 2).sum()

    def fitted(rounds, relaxation):
        return pca.fit_pca(None, None, None, 2, 2, sh_model=high, complete=complete,
                           em_rounds=rounds, relaxation=relaxation)

    plain = pca.fit_pca(None, None, None, 2, 2, sh_model=high)
    em = fitted(3, 1.0)
    assert baked_error(em) < 0.9 * baked_error(plain)
    # over-relaxed rounds get further in as many rounds
    assert baked_error(fitted(3, pca.EM_RELAXATION)) < baked_error(em)
    # far too much relaxation would diverge: the rounds fall back to plain EM and still
    # end below the fit without rounds, and finite
    wild = baked_error(fitted(8, 3.0))
    assert np.isfinite(wild) and wild < baked_error(plain)


def test_em_rounds_in_vertex_blocks_fit_as_in_one(monkeypatch):
    """The E step runs in blocks of vertices (to bound its memory on large meshes); blocks
    that split mask groups and clusters give the fit of one block."""
    _, _, high, complete = _half_faced_fit()

    def fitted():
        return pca.fit_pca(None, None, None, 2, 3, sh_model=high, complete=complete,
                           em_rounds=4)

    whole = fitted()
    _, c, k = high.coeffs.shape
    monkeypatch.setattr(pca, "EM_BLOCK_VALUES", 7 * c * k)             # 7 vertices a block
    assert [s.start for s in pca._vertex_blocks(20, c * k)] == [0, 7, 14]
    blocks = fitted()
    np.testing.assert_array_equal(blocks.labels, whole.labels)
    d = np.array([0.0, 0.6, 0.8])
    np.testing.assert_allclose(blocks.evaluate(d), whole.evaluate(d), rtol=1e-4, atol=1e-5)
    # and the completion of a block is that block of the whole completion
    x, x_hat = high.coeffs, 0.5 * high.coeffs
    np.testing.assert_allclose(complete(x[10:33], x_hat[10:33], slice(10, 33)),
                               complete(x, x_hat)[10:33], rtol=1e-5, atol=1e-6)


def test_every_table_number_comes_back_within_its_row_s_step():
    """A basis row whose first coefficients are 1,000 times its last (the low bands of a
    radiance basis against its high ones), a constant row and a row of weight 0: every number
    comes back within ``1 - SHARED_ROUNDING`` of its row's step, the high bands to the same
    step as the low ones (not to 1e3 / 255 of one scale), the unweighted row as zeros."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(2, 3, 4, 49)) * np.where(np.arange(49) < 4, 1e3, 1.0)
    a[1, 2, 0] = 7.0
    weights = np.ones(24)
    weights[5] = 0.0
    parts = models.quantize_shared(a, weights, mean_bits=8)
    assert parts[""].dtype == np.uint8 and parts["_step"].shape == (24,)
    assert parts[""].size <= 8 * a.size / 8
    back = models.dequantize_shared(parts)
    assert back.shape == a.shape and back.dtype == np.float32
    step = parts["_step"].reshape(2, 3, 4, 1)
    error = np.abs(back - a)
    slack = 1e-4 * np.abs(a).max(axis=-1, keepdims=True) * 1e-2      # float32 rounding
    kept = np.ones(24, bool)
    kept[5] = False
    assert np.all((error <= (1 - models.SHARED_ROUNDING) * step + slack).reshape(24, 49)[kept])
    np.testing.assert_array_equal(back.reshape(24, 49)[5], 0.0)
    assert parts["_step"][5] == 0
    assert parts["_step"][kept].max() < 1.0        # one 8-bit scale over a row: 6e3 / 255
    np.testing.assert_allclose(back[1, 2, 0], 7.0, atol=(1 - models.SHARED_ROUNDING)
                               * parts["_step"][np.ravel_multi_index((1, 2, 0), (2, 3, 4))])
    np.testing.assert_array_equal(models.shared_groups(49), [0, 4, 16, 49])
    np.testing.assert_array_equal(models.shared_groups(900), [0, 4, 16, 64, 256, 900])
    np.testing.assert_array_equal(models.shared_groups(1), [0, 1])


def test_hard_tables_round_trip():
    """All zeros (no bytes but the coder's), one bright number among zeros, and numbers of
    ten orders of magnitude, each within the budget and back within its step."""
    zeros = np.zeros((4, 2, 49), np.float32)
    parts = models.quantize_shared(zeros)
    np.testing.assert_array_equal(models.dequantize_shared(parts), zeros)
    assert parts[""].size <= 3 * zeros.size / 8
    spot = zeros.copy()
    spot[2, 1, 7] = 1e4
    parts = models.quantize_shared(spot, mean_bits=3)
    back = models.dequantize_shared(parts)
    assert parts[""].size <= 3 * spot.size / 8
    assert abs(back[2, 1, 7] - 1e4) <= max((1 - models.SHARED_ROUNDING) * parts["_step"].max(),
                                           1e4 * 2.0 ** -20)
    assert np.abs(back).sum() - abs(back[2, 1, 7]) == 0
    wide = np.random.default_rng(2).normal(size=(6, 2, 49)) * 10.0 ** np.arange(-5, 5)[:, None, None][:6]
    parts = models.quantize_shared(wide, mean_bits=4)
    assert parts[""].size <= 4 * wide.size / 8
    assert parts["_step"].shape == (1,)                  # equal weights: one step
    step = parts["_step"][0]
    assert np.all(np.abs(models.dequantize_shared(parts) - wide) <= 0.6 * step * (1 + 1e-5))


def test_a_table_smaller_than_the_coder_s_own_bytes_is_not_coded_as_zeros():
    """36 numbers at 3 bits are a 13.5-byte budget, and the coder's bytes for zeros alone
    are more: the table goes a byte or two over it, rather than losing every number (a
    ``pca4x1sh9``'s cluster means came back all zero)."""
    means = (np.array([1.0, 0.98, 1.01, 0.97])[:, None] * np.eye(1, 9)
             + 0.01 * np.random.default_rng(4).normal(size=(4, 9))).astype(np.float32)
    parts = models.quantize_shared(means[None], mean_bits=3)
    back = models.dequantize_shared(parts)[0]
    assert parts[""].size <= 2 * 3 * means.size / 8
    assert np.abs(back - means).max() <= 0.6 * parts["_step"].max() < 0.5


def _pack(values: np.ndarray, bits: int) -> np.ndarray:
    """``values`` (n,) of at most ``bits`` bits each as a little-endian bit stream (uint8): how
    models saved with fixed-rate tables stored them."""
    planes = (values[:, None].astype(np.uint8) >> np.arange(bits, dtype=np.uint8)) & 1
    return np.packbits(planes.reshape(-1), bitorder="little")


def _zigzag_table(seed: int = 5) -> np.ndarray:
    """Zigzag integers (rows, K) as a coded table holds them: mostly small, a few past one
    byte, one near the steps' least (2^21)."""
    rng = np.random.default_rng(seed)
    z = rng.geometric(0.2, size=(60, 49)).astype(np.int64) - 1
    z[rng.random(z.shape) < 0.01] += 300
    z[3, 7], z[59, 48] = 255, (1 << 21) + 1
    return z


def test_coded_tables_round_trip_in_pieces_with_escapes(monkeypatch):
    """Integers of a byte and more (``ESCAPE``) come back exactly, from a stream cut into
    pieces coded apart (several, and one), and the stream's bytes do not depend on how
    many cores coded it."""
    z = _zigzag_table()
    step = np.linspace(0.5, 2.0, len(z)).astype(np.float32)
    magnitude = ((z + 1) >> 1).astype(np.float32)
    expected = np.where(z & 1, -magnitude, magnitude) * step[:, None]
    one_piece = models._code(z)
    monkeypatch.setattr(models, "CODING_PIECE_BYTES", 512)
    coded, pieces = models._code(z)
    assert len(pieces) == -(-(z.size + 4 * np.count_nonzero(z >= models.ESCAPE)) // 512)
    assert len(one_piece[1]) == 1 and pieces.sum() == coded.size
    for stream, lengths in (one_piece, (coded, pieces)):
        parts = {"": stream, "_step": step, "_pieces": lengths,
                 "_shape": np.array(z.shape, np.int64)}
        np.testing.assert_array_equal(models.dequantize_shared(parts), expected)
    monkeypatch.setattr(cores.os, "cpu_count", lambda: 1)
    np.testing.assert_array_equal(models._code(z)[0], coded)


def test_a_table_coded_as_byte_planes_still_loads():
    """Tables saved before the pieces (one coded stream of the integers' byte planes, least
    significant first, ``_planes`` their count) decode to the same numbers."""
    z = _zigzag_table(6)
    step = np.float32([0.25])
    planes = 3
    data = b"".join(((z >> (8 * p)) & 255).astype(np.uint8).tobytes() for p in range(planes))
    old = {"": np.frombuffer(models._compress(data), np.uint8), "_step": step,
           "_planes": np.array(planes, np.int64), "_shape": np.array(z.shape, np.int64)}
    coded, pieces = models._code(z)
    new = {"": coded, "_step": step, "_pieces": pieces, "_shape": np.array(z.shape, np.int64)}
    np.testing.assert_array_equal(models.dequantize_shared(old), models.dequantize_shared(new))


@pytest.mark.parametrize("bits", range(1, 9))
def test_bit_streams_round_trip(bits):
    values = np.random.default_rng(bits).integers(0, 1 << bits, size=37).astype(np.uint8)
    stream = _pack(values, bits)
    assert stream.nbytes == (37 * bits + 7) // 8
    np.testing.assert_array_equal(models._unpack(stream, bits, 37), values)


def test_weighted_rows_get_finer_steps_and_less_error_than_equal_weights():
    """A table whose first rows carry 1,000 times the weight (a cluster's mean and leading
    basis vectors against its last): weighting by it gives them steps about sqrt(1000)
    finer and lowers the weighted error against equal weights, in the same mean bits."""
    rng = np.random.default_rng(8)
    a = rng.normal(size=(8, 2, 49)).astype(np.float32)
    weights = np.repeat(np.where(np.arange(8) < 2, 1000.0, 1.0), 2)
    parts = models.quantize_shared(a, weights, mean_bits=5)
    unweighted = models.quantize_shared(a, None, mean_bits=5)
    for p in (parts, unweighted):
        assert p[""].size <= 5 * a.size / 8
    np.testing.assert_allclose(parts["_step"][4:] / parts["_step"][:4].max(), np.sqrt(1000),
                               rtol=1e-3)

    def weighted_error(p):
        return (weights[:, None] * ((models.dequantize_shared(p) - a).reshape(16, 49)) ** 2).sum()

    assert weighted_error(parts) < 0.5 * weighted_error(unweighted)


def test_a_table_of_correlated_channels_is_quantised_in_its_principal_ones():
    """Channels that are one colour times a shared value plus a little noise (a radiance
    table's R, G, B and alpha): in its principal channels the bits go to the one that holds
    the energy, for less error at the same mean bits."""
    rng = np.random.default_rng(11)
    colour = np.array([1.0, 0.8, 0.5, 0.9])
    a = (rng.normal(size=(3, 4, 1, 49)) * colour[:, None]
         + 0.01 * rng.normal(size=(3, 4, 4, 49))).astype(np.float32)
    weights = np.repeat(rng.uniform(1, 10, size=12), 4)      # channels share their row's
    rotated = models.quantize_shared(a, weights, mean_bits=3, channel_axis=2)
    plain = models.quantize_shared(a, weights, mean_bits=3)
    rotation = rotated["_rotation"]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(4), atol=1e-5)
    assert abs(rotation[0] @ colour) / np.linalg.norm(colour) > 0.999
    assert int(rotated["_axis"]) == 2 and tuple(rotated["_shape"]) == a.shape

    def weighted_error(p):
        back = models.dequantize_shared(p)
        assert back.shape == a.shape and back.dtype == np.float32
        return (weights[:, None] * ((back - a).reshape(48, 49)) ** 2).sum()

    assert rotated[""].size <= 3 * 48 * 49 / 8
    assert weighted_error(rotated) < 0.5 * weighted_error(plain)
    for axis in (0, 3, -1):                      # blocks run along the first axis
        with pytest.raises(ValueError, match="channel_axis"):
            models.quantize_shared(a, weights, mean_bits=3, channel_axis=axis)


def test_a_model_saved_with_fixed_rate_tables_still_loads():
    """Models saved with each band group of each row in its own bits, scale and offset
    (before the tables were entropy coded) load to their dequantised tables."""
    values = low_rank_sharp(50, DIRS, seed=4)
    model = pca.fit_pca(values, np.ones(values.shape[:2], bool), DIRS, 4, 2, L=6)
    arrays = model.quantized_arrays(8)
    for f in ("means", "bases"):
        rows = getattr(model, f).reshape(-1, 49)
        bits = np.tile(np.array([8, 6, 5], np.uint8), (len(rows), 1))
        scale, offset = np.empty(bits.shape, np.float32), np.empty(bits.shape, np.float32)
        streams = {}
        for g, (lo, hi) in enumerate([(0, 4), (4, 16), (16, 49)]):
            low, span = rows[:, lo:hi].min(1), np.ptp(rows[:, lo:hi], axis=1)
            scale[:, g] = np.where(span > 0, span / (2 ** int(bits[0, g]) - 1), 1)
            offset[:, g] = low
            streams[g] = np.rint((rows[:, lo:hi] - low[:, None]) / scale[:, g:g + 1])
        packed = [_pack(streams[g].reshape(-1), int(bits[0, g])) for g in (2, 1, 0)]  # bits 5, 6, 8
        for suffix in ("_step", "_pieces", "_rotation", "_axis"):
            del arrays[f + suffix]
        arrays.update({f: np.concatenate(packed), f + "_bits": bits, f + "_scale": scale,
                       f + "_offset": offset})
    old = modes.load_model(arrays)
    assert old.bases.shape == model.bases.shape and old.bases.dtype == np.float32
    assert metrics.psnr(old.evaluate_set(HELD), model.evaluate_set(HELD)) > 45


def test_a_model_saved_with_8bit_tables_still_loads():
    """Models saved before the tables' bits were allocated (every group in 8 bits, one
    integer per number) load to their dequantised tables."""
    values = low_rank_sharp(50, DIRS, seed=4)
    model = pca.fit_pca(values, np.ones(values.shape[:2], bool), DIRS, 4, 2, L=6)
    arrays = model.quantized_arrays(8)
    for f in ("means", "bases"):                   # as the old quantize_shared stored them
        rows = getattr(model, f).reshape(-1, 49)
        q = np.empty(rows.shape, np.uint8)
        scale, offset = np.empty((len(rows), 3), np.float32), np.empty((len(rows), 3), np.float32)
        for g, (lo, hi) in enumerate([(0, 4), (4, 16), (16, 49)]):
            low, span = rows[:, lo:hi].min(1), np.ptp(rows[:, lo:hi], axis=1)
            scale[:, g] = np.where(span > 0, span / 255, 1)
            offset[:, g] = low
            q[:, lo:hi] = np.rint((rows[:, lo:hi] - low[:, None]) / scale[:, g:g + 1])
        for suffix in ("_step", "_pieces", "_shape", "_rotation", "_axis"):
            del arrays[f + suffix]
        arrays.update({f: q.reshape(getattr(model, f).shape), f + "_scale": scale,
                       f + "_offset": offset})
    old = modes.load_model(arrays)
    assert old.to_arrays()["bases"].shape == model.bases.shape
    assert metrics.psnr(old.evaluate_set(HELD), model.evaluate_set(HELD)) > 60


def test_weights_coded_in_fewer_bits_round_trip_within_their_mean():
    """Clustered PCA weights entropy coded in ``CODED_BITS`` bits a weight on average: one
    step for all, the stream within the mean, the bytes counted, saved and loaded alike;
    other modes refuse bits below 8."""
    values = low_rank_sharp(400, DIRS, seed=4)
    model = pca.fit_pca(values, np.ones(values.shape[:2], bool), DIRS, 8, 2, L=6)
    bits = models.CODED_BITS
    q = model.quantized(bits)
    assert q.bits == bits
    stored = q.to_arrays()
    assert stored["weights"].dtype == np.uint8 and stored["weights_step"].shape == (1,)
    assert stored["weights"].size <= bits * model.weights.size / 8
    tables = model.quantized(8).bytes_per_vertex() - 8 - 8 * 8 / 400
    assert q.bytes_per_vertex() == pytest.approx(
        tables + sum(a.nbytes for k, a in stored.items() if k.startswith("weights")) / 400)
    assert q.bytes_per_vertex() < model.quantized(8).bytes_per_vertex()
    step = float(stored["weights_step"][0])
    assert np.abs(q.weights - model.weights).max() <= (1 - models.SHARED_ROUNDING) * step * 1.001
    again = modes.load_model(stored)
    assert again.bits == bits and again.bytes_per_vertex() == pytest.approx(q.bytes_per_vertex())
    np.testing.assert_allclose(again.evaluate_set(HELD), q.evaluate_set(HELD), atol=1e-6)
    assert metrics.psnr(q.evaluate_set(HELD), model.evaluate_set(HELD)) > 30
    with pytest.raises(ValueError, match="8 or 16"):
        models.SHModel(np.zeros((3, 4, 9), np.float32)).quantized(bits)


def test_variants_of_a_model_share_its_codings_and_decoded_tables():
    """The weights coded once for every table bits (a budget's fill re-codes the tables
    only), and a variant given another's decoded tables evaluates as if it decoded them."""
    values = low_rank_sharp(400, DIRS, seed=4)
    model = pca.fit_pca(values, np.ones(values.shape[:2], bool), DIRS, 8, 2, L=6)
    bits = models.CODED_BITS
    first, filled = model.quantized_arrays(bits), model.with_table_bits(4.5).quantized_arrays(bits)
    assert filled["weights"] is first["weights"]
    assert filled["bases"].size > first["bases"].size
    q16 = model.quantized(16)
    for b in (8, bits):
        shared = model.quantized(b, q16)
        assert shared.bases is q16.bases and shared.means is q16.means
        np.testing.assert_array_equal(shared.evaluate_set(HELD),
                                      model.quantized(b).evaluate_set(HELD))


def test_evaluate_set_is_evaluate_at_each_direction(monkeypatch):
    """The tables' product over several directions at a time (in blocks of
    ``SET_DIRECTIONS``, the last shorter) equals one direction at a time, an empty cluster
    included."""
    values = low_rank_sharp(120, DIRS, seed=7)
    model = pca.fit_pca(values, np.ones(values.shape[:2], bool), DIRS, 5, 3, L=6)
    model = pca.PCAModel(model.weights, np.minimum(model.labels, 1), model.means, model.bases)
    assert len(model.members[2]) == 0
    monkeypatch.setattr(pca, "SET_DIRECTIONS", 3)
    dirs = HELD[:7]
    one_at_a_time = np.stack([model.evaluate(d) for d in dirs], axis=1)
    np.testing.assert_allclose(model.evaluate_set(dirs), one_at_a_time, rtol=1e-5, atol=1e-6)


def test_evaluate_set_is_the_per_vertex_path_at_one_shared_direction():
    """One direction for every vertex through the per-vertex path (its own products, not
    the tables') gives what the direction set does."""
    values = low_rank_sharp(120, DIRS, seed=8)
    model = pca.fit_pca(values, np.ones(values.shape[:2], bool), DIRS, 5, 3, L=6)
    per_vertex = np.stack([model.evaluate(np.tile(d, (120, 1))) for d in HELD[:5]], axis=1)
    np.testing.assert_allclose(model.evaluate_set(HELD[:5]), per_vertex, rtol=1e-5, atol=1e-6)


# --- hard cases, through the path a bake takes (modes.fit_all: smooth base, EM, storage) ---

HARD_SPEC = "pca4x2sh100"
HARD_TRAIN = directions.fibonacci_sphere(900)
HARD_HELD = directions.heldout_directions(60)


def _hard_bake(alpha_one=False, spot=0.0, few=False, zero=False, dtype=np.float32):
    """80 vertices of :func:`low_rank_sharp`-like lobes (wider, about 18 degrees), each
    facing half the sphere: optionally alpha 1 everywhere, ``spot`` added to vertex 7's
    most frontal baked direction, vertex 0 baked in 3 directions only, or all zero."""
    rng = np.random.default_rng(3)
    normals = rng.normal(size=(80, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    centres = rng.normal(size=(2, 3, 4, 3))
    centres /= np.linalg.norm(centres, axis=-1, keepdims=True)
    colour = rng.random((2, 3, 4))
    colour[..., 3] = 0.2
    mix, group = rng.random((80, 3)), np.arange(80) % 2

    def part(dirs, baked):
        patterns = np.exp(20.0 * (np.einsum("gpjx,dx->gpdj", centres, dirs) - 1)).sum(-1)
        values = np.einsum("vp,vpd,vpc->vdc", mix, patterns[group], colour[group])
        values[..., 3] = 1.0 if alpha_one else values[..., 3]
        values *= 0.0 if zero else 1.0
        mask = directions.faced_mask(normals, dirs)
        if few:
            mask[0] = False
            mask[0, np.argsort(-(dirs @ normals[0]))[:3]] = baked
        if spot and baked:
            values[7, np.argmax(dirs @ normals[7]), :3] += spot
        return mask, values.astype(dtype)[mask]

    bake = bake_cache.BakeResult(HARD_TRAIN, *part(HARD_TRAIN, True), 4, 0, "ray",
                                 bake_cache.HeldOut(HARD_HELD, *part(HARD_HELD, False), 16))
    return bake, normals


def _hard_fit(bake):
    (model, row), = modes.fit_all([HARD_SPEC], bake)
    return model, row


def _psnr_of(model, bake, exclude=()):
    h = bake.heldout
    mask = h.mask.copy()
    mask[list(exclude)] = False
    return metrics.psnr(model.evaluate_set(h.directions), h.values, mask)


def test_clustered_pca_of_all_zero_radiance_is_zero_in_every_storage():
    bake, _ = _hard_bake(zero=True)
    model, row = _hard_fit(bake)
    assert row["psnr"] == np.inf and row["psnr_stored"] == np.inf
    for bits in (16, 8, models.CODED_BITS):
        q = model.quantized(bits)
        assert np.isfinite(q.bytes_per_vertex())
        assert np.all(q.evaluate_set(HARD_HELD) == 0.0)


def test_clustered_pca_keeps_alpha_one_where_faced_without_costing_the_colours():
    plain, _ = _hard_bake()
    opaque, _ = _hard_bake(alpha_one=True)
    model, row = _hard_fit(opaque)
    h = opaque.heldout
    alpha = model.quantized(row["stored_bits"]).evaluate_set(h.directions)[..., 3][h.mask]
    # with the ridge base, its edge at each vertex's faced half took the components:
    # alpha 0.50-1.18 and 12 dB less in colour (2026-12-20)
    assert np.abs(alpha - 1.0).max() < 0.06
    assert row["psnr"] > _hard_fit(plain)[1]["psnr"] - 3.0


def test_one_bright_spot_costs_the_other_vertices_little():
    plain, _ = _hard_bake()
    spotted, _ = _hard_bake(spot=1.0)        # the top of premultiplied radiance, in one sample
    before, after = (_psnr_of(_hard_fit(b)[0], b, exclude=[7]) for b in (plain, spotted))
    assert after > before - 1.0
    model, _ = _hard_fit(spotted)
    assert np.isfinite(model.evaluate_set(HARD_TRAIN)[7]).all()


def test_few_baked_directions_and_the_edge_of_the_faced_region_stay_bounded():
    plain, _ = _hard_bake()
    sparse_vertex, normals = _hard_bake(few=True)
    model, row = _hard_fit(sparse_vertex)
    top = float(sparse_vertex.values.max())
    # vertex 0 has 3 baked directions: bounded everywhere it faces
    faced = directions.faced_mask(normals, HARD_TRAIN)
    got = model.evaluate_set(HARD_TRAIN)
    assert np.isfinite(got).all()
    assert np.abs(got[0][faced[0]]).max() < 2.0 * top
    # just past every vertex's faced directions (never baked): no blow-up
    dots = normals @ HARD_TRAIN.T
    lowest = np.where(faced, dots, np.inf).min(axis=1, keepdims=True)
    edge = ~faced & (dots > lowest - 0.15)
    assert edge.sum() > 80 and np.abs(got[edge]).max() < 2.0 * top
    # and the other vertices are fitted as well as without it
    assert _psnr_of(model, sparse_vertex, exclude=[0]) > \
        _psnr_of(_hard_fit(plain)[0], plain, exclude=[0]) - 0.5


def test_hard_cases_lose_little_at_the_budgets_bit_depth_and_in_float32():
    for kwargs in ({}, {"alpha_one": True}, {"spot": 1.0}, {"few": True}):
        bake, _ = _hard_bake(**kwargs)
        _, row = _hard_fit(bake)
        assert row[f"psnr_{models.CODED_BITS}bit"] > row["psnr_16bit"] - 0.5, kwargs
    _, single = _hard_fit(_hard_bake(dtype=np.float32)[0])
    _, double = _hard_fit(_hard_bake(dtype=np.float64)[0])
    assert single["psnr"] == pytest.approx(double["psnr"], abs=0.01)
