"""Clustered PCA of per-vertex radiance (after Sloan et al. 2003), in SH coefficient space.

All numpy. The radiance is first fitted with high-order SH (``fit.fit_sh``, default L = 19,
400 coefficients), so directions a vertex never saw are already filled in by the ridge fit
and every vertex is one vector ``x_v`` of ``C * K`` numbers. The vertices are clustered by
k-means on ``x_v`` (k-means++ seeding, deterministic ``seed``; distances measured in the
span of the first ``KMEANS_FEATURES`` global principal components, for speed), refined by
Sloan's reassignment rounds; each cluster ``q`` keeps its mean ``mu_q`` and an orthonormal
basis of ``M`` principal components ``U_q`` (rows), and each vertex keeps ``M`` weights
``w_v = U_q (x_v - mu_q)``, shared by all its channels (RGBA is one vector, so correlated
channels cost nothing extra).

To evaluate towards ``d``: the SH basis ``Y(d)`` is computed once, every cluster's mean and
basis are projected onto it (``Q x M x C`` numbers), then each vertex is ``M`` weights dotted
with its cluster's projected basis.
"""

from __future__ import annotations

import numpy as np

from . import cores, fit, sh
from .models import Model, check_dirs

DEFAULT_SH_ORDER = 19
#: ``lam`` of the smoothness penalty of the SH fit a clustered PCA works on (``fit.fit_sh``
#: with ``smooth=True``), and of its EM rounds' completion. Its extension past a vertex's
#: faced directions goes on smoothly instead of falling to zero, an edge that the clusters
#: and components otherwise spend themselves on. On the Neghip bake, against the ridge 1e-3
#: of the SH modes (float32 / 8-bit held-out dB): pca96x28sh900 34.10 / 33.76 -> 34.73 /
#: 34.51, pca256x26sh1600 38.49 / 37.94 -> 39.18 / 38.90; at pca96x28sh900 3e-6 gave 34.49,
#: 3e-5 34.72 (FIGURES.md, 2026-12-20). With alpha 1 in every direction, tests/test_pca.py's
#: hard case, pca4x2sh100 went from 24.8 to 36.4 dB (37.1 and 37.9 without it).
BASE_RIDGE = 1e-5
KMEANS_ITERATIONS = 50
#: k-means runs on the projection of the centred vectors onto this many global principal
#: components (exact distances when the vectors span no more dimensions).
KMEANS_FEATURES = 64
#: Rounds of CPCA reassignment after k-means (Sloan et al. 2003). None by default: on the
#: Neghip bake three rounds bought 0.02 dB at pca256x32 for three times the fit time.
REFINEMENTS = 0
#: Over-relaxation of the EM rounds of :func:`fit_pca`: each round moves the completed
#: coefficients this many times the plain EM step. Plain EM (1.0) converges slowly here
#: (half of a vertex's directions are never baked); on the Neghip bake 1.5-1.8 reached in 5
#: rounds about what plain EM reached in 8, 1.8 in 5 rounds what 1.5 did in 6
#: (``modes.PCA_EM_ROUNDS``), and 2.2 diverged, so a round whose step outgrows the one
#: before falls back to plain EM for the rest.
EM_RELAXATION = 1.8
#: Precision of :func:`fit_pca`'s cluster PCAs (the model keeps float32 tables). On the
#: Neghip bake's 1.2 KB mode, ``pca256x26sh1600`` (7 cluster PCAs of 26 clusters), float32
#: fitted in 73.8 and 76.8 s against 84.7 s in float64, its held-out PSNR the same to 5e-7 dB.
COMPONENT_DTYPE = np.float32
#: Eigenvalues of a Gram matrix below this fraction of the largest count as zero (rank),
#: by the precision the Gram is computed in (:func:`_gram_components` also drops those
#: its rounding made). A centred cluster's zero eigenvalue came out at 1e-10 to 6e-10 of
#: the largest in float32 on the Neghip bake (SH 1,600), its smallest non-zero ones at
#: 1e-6.
RANK_TOLERANCES = {np.dtype(np.float64): 1e-12, np.dtype(np.float32): 1e-8}
#: Largest entry of ``R - I`` in the second pass of :func:`_orthonormal_rows`: beyond it the
#: first pass did not orthonormalise the rows (they were too near dependent for their
#: precision).
ORTHONORMAL_SLACK = 1e-3


def kmeans(x: np.ndarray, k: int, seed: int = 0, iterations: int = KMEANS_ITERATIONS):
    """Lloyd's k-means with k-means++ seeding.

    Parameters
    ----------
    x : (N, F) float array
    k : int, number of clusters (at most N)
    seed : int, seeds the k-means++ draws
    iterations : int, at most this many Lloyd steps (stops when labels stop changing)

    Returns
    -------
    (N,) int64 labels in ``0..k-1``; every cluster non-empty.
    """
    x = np.asarray(x, dtype=np.float64)
    if not 1 <= k <= len(x):
        raise ValueError(f"need 1 <= clusters <= {len(x)} vertices, got {k}")
    centres = _kmeans_pp(x, k, np.random.default_rng(seed))
    labels = np.full(len(x), -1)
    for _ in range(iterations):
        dist = _sq_distances(x, centres)
        new = dist.argmin(axis=1)
        new = _refill_empty(new, dist, k)
        if np.array_equal(new, labels):
            break
        labels = new
        centres = np.stack([x[labels == j].mean(axis=0) for j in range(k)])
    return labels


def _sq_distances(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Squared distances (N, k) between rows of ``x`` and ``centres``."""
    d = (x * x).sum(1)[:, None] - 2.0 * x @ centres.T + (centres * centres).sum(1)[None]
    return np.maximum(d, 0.0)


def _kmeans_pp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each new centre drawn with probability ~ squared distance."""
    centres = [x[rng.integers(len(x))]]
    closest = _sq_distances(x, centres[0][None])[:, 0]
    for _ in range(1, k):
        total = closest.sum()
        i = rng.choice(len(x), p=closest / total) if total > 0 else rng.integers(len(x))
        centres.append(x[i])
        closest = np.minimum(closest, _sq_distances(x, x[i][None])[:, 0])
    return np.stack(centres)


def _refill_empty(labels: np.ndarray, dist: np.ndarray, k: int) -> np.ndarray:
    """Give every empty cluster the point farthest from its current centre among those of
    clusters with more than one (with duplicate rows many are at distance 0: taking any
    could empty another cluster)."""
    labels = labels.copy()
    counts = np.bincount(labels, minlength=k)
    own = dist[np.arange(len(labels)), labels].astype(np.float64)
    for j in np.flatnonzero(counts == 0):
        far = int(np.where(counts[labels] > 1, own, -np.inf).argmax())
        counts[labels[far]] -= 1
        labels[far], counts[j] = j, 1
        own[far] = -np.inf
    return labels


#: Largest ``min(N, F) / (m + 10)`` for which :func:`principal_components` is exact. The
#: Gram matrix costs about ``min(N, F)^2 max(N, F)``, the range finder about six products of
#: ``N F (m + 10)``. On a 1,476-vertex cluster of the Neghip bake at SH 1,600 and 256
#: components (ratio 5.5) the exact one took 3.7 against 8.5 s and left 0.192 of the
#: cluster's norm unexplained against the range finder's 0.195 (FIGURES.md, 2026-12-19).
GRAM_MAX_RATIO = 6


def principal_components(x: np.ndarray, m: int, seed: int = 0) -> np.ndarray:
    """Top ``m`` right singular vectors of a centred matrix.

    Exact (the eigenvectors of the smaller Gram matrix, ``x x^T`` or ``x^T x``: several times
    cheaper than an SVD) when ``min(N, F)`` is at most ``GRAM_MAX_RATIO`` times ``m + 10``,
    else a randomised range finder (Halko et al. 2011, ten extra columns, two power
    iterations). Rows beyond ``min(N, F)`` (or beyond the rank) are zero.

    Parameters
    ----------
    x : (N, F) float32 or float64, centred (computed in its precision)
    m : int

    Returns
    -------
    (m, F) float64 with orthonormal non-zero rows (to ``x``'s precision)
    """
    p = m + 10
    if min(x.shape) <= GRAM_MAX_RATIO * p:
        vt = _gram_components(x, m)
    else:
        y = x @ np.random.default_rng(seed).normal(size=(x.shape[1], p)).astype(x.dtype)
        for _ in range(2):
            y = x @ (x.T @ np.linalg.qr(y)[0])
        vt = _gram_components(np.linalg.qr(y)[0].T @ x, m)
    out = np.zeros((m, x.shape[1]))
    out[:min(m, len(vt))] = vt[:m]
    return out


def _gram_components(x: np.ndarray, m: int) -> np.ndarray:
    """Leading right singular vectors of ``x`` (at most ``m``, the rank's only) by ``eigh``
    of the smaller Gram matrix, computed in ``x``'s precision, its eigen problem in float64
    (all its eigenpairs: at 256 of 640 LAPACK's ``evd`` for all took half the time of
    ``evr`` for the 256, here).

    Raises LinAlgError when ``x``'s precision does not resolve the components it finds
    (:func:`_orthonormal_rows`)."""
    small = x.shape[0] < x.shape[1]
    ev, vecs = np.linalg.eigh((x @ x.T if small else x.T @ x).astype(np.float64, copy=False))
    top = np.argsort(ev)[::-1][:m]
    top = top[ev[top] > max(ev.max(initial=0.0), 0.0) * RANK_TOLERANCES[x.dtype]]
    if not small:
        return vecs[:, top].T
    y = vecs[:, top].T.astype(x.dtype) @ x
    y /= np.sqrt(ev[top]).astype(x.dtype)[:, None]      # unit rows, in exact arithmetic
    # a row far from unit length came from an eigenvalue of the Gram's rounding, not of x
    # (in float32 those reach 1e-7 of the largest)
    resolved = np.abs(np.einsum("ij,ij->i", y, y) - 1.0) < 0.5
    return _orthonormal_rows(y[resolved])


def _orthonormal_rows(y: np.ndarray) -> np.ndarray:
    """The rows of ``y`` (m, F) orthonormalised in order (Gram-Schmidt's result, each row
    keeping its sign) by Cholesky QR twice: the Gram squares errors, which the second pass
    removes while the rows' condition is below about 1e8 in float64 (1e3 in float32; the
    rows :func:`_gram_components` passes are near orthonormal already). Matrix products
    only: half the time of LAPACK's QR at (256, 6,400) here.

    Raises LinAlgError when the rows are too near dependent for their precision: the Gram
    is not positive definite, or the second pass's factor is more than
    ``ORTHONORMAL_SLACK`` from the identity."""
    for second in (False, True):
        r = np.linalg.cholesky(y @ y.T)
        if second and np.abs(r - np.eye(len(r), dtype=r.dtype)).max(initial=0.0) > \
                ORTHONORMAL_SLACK:
            raise np.linalg.LinAlgError("rows too near dependent to orthonormalise")
        y = np.linalg.inv(r) @ y
    return y


class PCAModel(Model):
    """Clustered PCA over SH coefficients.

    Parameters
    ----------
    weights : (V, M) float32, per-vertex weights
    labels : (V,) uint16, cluster of each vertex
    means : (Q, C, K) float32, cluster means (SH coefficients)
    bases : (Q, M, C, K) float32, cluster principal components (SH coefficients)
    """

    kind = "pca"
    per_vertex = ("weights",)
    indices = ("labels",)
    shared = ("means", "bases")
    channel_axes = {"means": 1, "bases": 2}
    codes_per_vertex = True          # weights of each cluster's orthonormal basis

    def __init__(self, weights, labels, means, bases):
        self.weights = np.ascontiguousarray(weights, dtype=np.float32)
        self.labels = np.asarray(labels, dtype=np.uint16)
        self.means = np.ascontiguousarray(means, dtype=np.float32)
        self.bases = np.ascontiguousarray(bases, dtype=np.float32)
        self.order = sh.sh_order(self.means.shape[2])
        self.members = np.split(np.argsort(self.labels, kind="stable"),
                                np.cumsum(np.bincount(self.labels,
                                                      minlength=len(self.means)))[:-1])

    @property
    def name(self) -> str:
        return f"pca{self.weights.shape[1]}"

    def shared_row_weights(self, field: str) -> np.ndarray:
        """A mean's rows weigh its cluster's vertex count, a basis vector's rows the summed
        squares of its weights over the cluster: what an error in the row adds to the
        reconstructed coefficients' squared error."""
        channels = self.means.shape[1]
        if field == "means":
            return np.repeat(np.bincount(self.labels, minlength=len(self.means)), channels)
        energy = np.stack([np.square(self.weights[idx], dtype=np.float64).sum(axis=0)
                           for idx in self.members])
        return np.repeat(energy.reshape(-1), channels)

    def evaluate(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance towards ``dirs`` (3,) or (V, 3); returns (V, C) float32."""
        d = check_dirs(dirs, self.n_vertices)
        if d.ndim == 1:
            return self.evaluate_set(d[None])[:, 0]
        basis = sh.sh_basis(d, self.order).astype(np.float32)
        out = np.empty((self.n_vertices, self.means.shape[1]), dtype=np.float32)
        for q, idx in enumerate(self.members):
            b = basis[idx]
            bases = np.einsum("nk,mck->nmc", b, self.bases[q], optimize=True)
            out[idx] = b @ self.means[q].T + np.einsum("nm,nmc->nc", self.weights[idx], bases)
        return out

    def evaluate_set(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance of every vertex towards each of ``dirs`` (H, 3); returns (V, H, C).

        The tables on ``SET_DIRECTIONS`` directions at a time in one matrix product, then
        each cluster's weights on them in another (the held-out PSNR of the Neghip 1.2 KB
        mode: 64 directions in 0.15 s, against 1.6 s one at a time)."""
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        q_count, m, c, k = self.bases.shape
        out = np.empty((self.n_vertices, len(d), c), np.float32)
        for a in range(0, len(d), SET_DIRECTIONS):
            basis = sh.sh_basis(d[a:a + SET_DIRECTIONS], self.order).astype(np.float32).T
            h = basis.shape[1]
            means = (self.means.reshape(-1, k) @ basis).reshape(q_count, c * h)
            bases = (self.bases.reshape(-1, k) @ basis).reshape(q_count, m, c * h)
            for q, idx in enumerate(self.members):
                values = self.weights[idx] @ bases[q]
                values += means[q]
                out[idx, a:a + h] = values.reshape(-1, c, h).transpose(0, 2, 1)
        return out


#: Directions :meth:`PCAModel.evaluate_set` evaluates the tables on at a time (at SH 1,600
#: and 26 x 256 components a 27 MB product).
SET_DIRECTIONS = 256


def cluster_pca(x: np.ndarray, labels: np.ndarray, n_clusters: int, m: int, seed: int = 0,
                dtype=np.float64):
    """Mean and ``m`` principal components of each cluster.

    Parameters
    ----------
    x : (V, F) float32 or float64; labels : (V,) int in ``0..n_clusters-1``, every cluster
        non-empty
    dtype : float64 or float32, the precision the components are computed in (float32:
        where it resolves them, else float64 for that cluster; see :func:`_gram_components`)

    Returns
    -------
    means : (Q, F) float64; bases : (Q, m, F) float64, orthonormal rows (or zero) to
    ``dtype``'s precision
    """
    means = np.empty((n_clusters, x.shape[1]))
    bases = np.empty((n_clusters, m, x.shape[1]))

    def one(q):
        rows = x[labels == q]                # a copy, centred in place
        means[q] = rows.mean(axis=0, dtype=np.float64)
        rows -= means[q]
        bases[q] = _components_in(rows, m, seed, np.dtype(dtype))

    _by_cluster(one, n_clusters)
    return means, bases


def _components_in(rows: np.ndarray, m: int, seed: int, dtype: np.dtype) -> np.ndarray:
    """:func:`principal_components` of ``rows`` computed in ``dtype``, or in float64 where
    ``dtype`` does not resolve them."""
    if dtype != np.float64:
        try:
            return principal_components(rows.astype(dtype, copy=False), m, seed)
        except np.linalg.LinAlgError:
            pass
    return principal_components(rows.astype(np.float64, copy=False), m, seed)


def reconstruction_errors(x: np.ndarray, means: np.ndarray, bases: np.ndarray) -> np.ndarray:
    """Squared error of reconstructing every row of ``x`` in every cluster, (V, Q).

    ``|x - mu_q|^2 - |U_q (x - mu_q)|^2`` for orthonormal ``U_q`` (rows of ``bases[q]``).
    """
    q, m, f = bases.shape
    proj = (x @ bases.reshape(q * m, f).T).reshape(len(x), q, m)
    proj -= np.einsum("qmf,qf->qm", bases, means)
    return _sq_distances(x, means) - (proj ** 2).sum(axis=2)


def fit_pca(values, mask, dirs, n_components: int, n_clusters: int,
            L: int = DEFAULT_SH_ORDER, ridge: float = BASE_RIDGE, seed: int = 0,
            sh_model=None, refinements: int = REFINEMENTS, shared: dict | None = None,
            complete=None, em_rounds: int = 0, relaxation: float = EM_RELAXATION) -> PCAModel:
    """Clustered PCA of baked radiance with budget ``pca(n_components, n_clusters)``.

    k-means gives the clusters; then, as in Sloan et al. 2003, each of up to
    ``refinements`` rounds moves every vertex to the cluster whose mean and basis
    reconstruct it best and recomputes the clusters' PCA.

    Parameters
    ----------
    values, mask, dirs : as :func:`fit.fit_sh`
    n_components : int, ``M`` weights per vertex
    n_clusters : int, ``Q`` clusters (at most 65535)
    L, ridge : the high-order SH fit the PCA works on (with the smoothness penalty)
    seed : int, k-means++ seed
    sh_model : optional SHModel already fitted to these values (then ``L``, ``ridge``,
        ``values``, ``mask`` and ``dirs`` are not used)
    refinements : int, reassignment rounds after k-means
    shared : optional dict the caller keeps across fits of the same ``sh_model``: the
        coefficient matrix, the k-means features and the k-means labels of each cluster
        count are computed once and reused (ValueError if it belongs to another model)
    complete, em_rounds : ``fit.completion`` of the bake the SH model was fitted to, and
        how many rounds of re-fitting the clusters' PCA to the coefficients it completes
        (so that the error counted is on the baked directions only; 0: none)
    relaxation : over-relaxation of those rounds (1: plain EM; see ``EM_RELAXATION``)

    Returns
    -------
    PCAModel
    """
    if not 1 <= n_clusters <= np.iinfo(np.uint16).max:
        raise ValueError(f"clusters must be in 1..65535, got {n_clusters}")
    if sh_model is None:
        sh_model = fit.fit_sh(values, mask, dirs, L, ridge=ridge, smooth=True)
    shared = _shared_for(sh_model, {} if shared is None else shared, seed)
    x = shared["x"]
    v, c, k = sh_model.coeffs.shape
    if ("labels", n_clusters, seed) not in shared:
        shared["labels", n_clusters, seed] = kmeans(shared["features"], n_clusters, seed)
    labels = shared["labels", n_clusters, seed]
    means, bases = cluster_pca(x, labels, n_clusters, n_components, seed, COMPONENT_DTYPE)
    rounds = em_rounds if complete is not None else 0
    target, last_step = (x.copy() if rounds else x), np.inf
    # what the completion takes, once (the coefficients themselves in a float32 fit)
    x32 = x.astype(np.float32, copy=False) if rounds else None
    for _ in range(rounds):
        step = np.empty(x.shape, np.float32)
        # the E step in float32, as the completion computes: half the time of float64
        means32, bases32 = means.astype(np.float32), bases.astype(np.float32)
        for rows in _vertex_blocks(v, c * k):    # in blocks: its temporaries are small
            t = target[rows]
            recon = _reconstruct(t.astype(np.float32, copy=False), labels[rows], means32,
                                 bases32).reshape(-1, c, k)
            step[rows] = complete(x32[rows].reshape(-1, c, k), recon, rows).reshape(-1, c * k) - t
        size = float(np.linalg.norm(step))
        if size > last_step:
            relaxation = 1.0      # diverging: plain EM (monotone where the directions
            #                       determine the order, see modes.pca_em_rounds)
        for rows in _vertex_blocks(v, c * k):
            target[rows] += relaxation * step[rows]
        last_step = size
        del step
        means, bases = cluster_pca(target, labels, n_clusters, n_components, seed,
                                   COMPONENT_DTYPE)
    del x32
    x = target
    for _ in range(refinements):
        err = reconstruction_errors(x, means, bases)
        new = _refill_empty(err.argmin(axis=1), err, n_clusters)
        if np.array_equal(new, labels):
            break
        labels = new
        means, bases = cluster_pca(x, labels, n_clusters, n_components, seed, COMPONENT_DTYPE)
    return PCAModel(_weights(x, labels, means, bases), labels, means.reshape(n_clusters, c, k),
                    bases.reshape(n_clusters, n_components, c, k))


#: Values (vertices x C*K coefficients) per block of an EM round's E step (:func:`fit_pca`):
#: 16,384 vertices at SH 900. On the refined Neghip mesh (70k vertices at SH 900) the
#: whole-array E step's temporaries took about 10 GB.
EM_BLOCK_VALUES = 16384 * 4 * 900


def _vertex_blocks(n: int, width: int):
    step = max(1, EM_BLOCK_VALUES // max(width, 1))
    return (slice(i, i + step) for i in range(0, n, step))


def _weights(x, labels, means, bases):
    """Every row of ``x`` on its cluster's basis: (V, M) weights, computed in ``x``'s dtype."""
    means, bases = means.astype(x.dtype, copy=False), bases.astype(x.dtype, copy=False)
    out = np.zeros((len(x), bases.shape[1]), x.dtype)

    def one(q):
        idx = np.flatnonzero(labels == q)
        out[idx] = (x[idx] - means[q]) @ bases[q].T

    _by_cluster(one, len(means))
    return out


def _reconstruct(x, labels, means, bases):
    """Every row of ``x`` projected on its cluster's mean and basis, in ``x``'s dtype."""
    means, bases = means.astype(x.dtype, copy=False), bases.astype(x.dtype, copy=False)
    out = np.empty(x.shape, x.dtype)

    def one(q):
        idx = np.flatnonzero(labels == q)
        out[idx] = ((x[idx] - means[q]) @ bases[q].T) @ bases[q] + means[q]

    _by_cluster(one, len(means))
    return out


def _by_cluster(fn, n_clusters: int) -> None:
    """``fn(q)`` for every cluster, a cluster a core with the BLAS on one thread each:
    ``eigh`` does not scale with the BLAS's threads, and gathering and scattering a
    cluster's rows takes one thread. Neghip's ``pca256x26sh1600``, one after the other
    against a cluster a core: its 26 clusters' components 4.5-5.5 against 3.2-4.0 s, an E
    step's reconstruction of 9,216 vertices 0.96-1.05 against 0.65-0.76 s."""
    cores.map_on_cores(fn, range(n_clusters), one_blas=True)


def _shared_for(sh_model, shared: dict, seed: int) -> dict:
    """Fill ``shared`` with the (V, C*K) coefficients of ``sh_model`` (a read-only view, in
    their own precision) and their k-means features (projection on the leading global
    principal components)."""
    if shared.setdefault("model", sh_model) is not sh_model:
        raise ValueError("the shared dict belongs to another SH model")
    if "x" not in shared:
        v, c, k = sh_model.coeffs.shape
        x = sh_model.coeffs.reshape(v, c * k)
        x.flags.writeable = False
        centred = x - x.mean(axis=0, dtype=np.float64).astype(x.dtype)
        comps = _components_in(centred, min(KMEANS_FEATURES, c * k), seed, x.dtype)
        shared.update(x=x, features=centred @ comps.T.astype(x.dtype))
    return shared
