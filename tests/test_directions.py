import numpy as np

from pvrt.addon import directions


def test_fibonacci_sphere_is_unit_and_uniform():
    d = directions.fibonacci_sphere(1000)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.abs(d.mean(axis=0)).max() < 2e-3
    spacing = directions.nearest_direction_spacing(d)
    assert 0.8 * np.sqrt(4 * np.pi / 1000) < spacing < 1.2 * np.sqrt(4 * np.pi / 1000)


def test_heldout_set_falls_between_training_directions():
    train = directions.fibonacci_sphere(500)
    held = directions.heldout_directions(64)
    nearest = (held @ train.T).max(axis=1)
    assert nearest.max() < 1 - 1e-6  # no held-out direction is a training direction
    assert np.allclose(directions.heldout_directions(64), held)  # deterministic


def test_binned_faced_mask_covers_every_faced_pair_and_shares_rows():
    rng = np.random.default_rng(3)
    normals = rng.normal(size=(3000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    dirs = directions.fibonacci_sphere(800)
    binned = directions.faced_mask(normals, dirs)
    exact = directions.faced_mask(normals, dirs, bins=None)
    assert np.all(binned | ~exact)  # nothing faced is left out
    assert binned.mean() < 1.25 * exact.mean()  # and not much more is baked
    rows = np.unique(np.packbits(binned, axis=1), axis=0)
    assert len(rows) <= directions.NORMAL_BINS
