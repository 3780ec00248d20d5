import numpy as np
import pytest

from pvrt.addon import directions


def test_fibonacci_sphere_is_unit_and_uniform():
    d = directions.fibonacci_sphere(1000)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.abs(d.mean(axis=0)).max() < 2e-3
    spacing = directions.nearest_direction_spacing(d)
    assert 0.8 * np.sqrt(4 * np.pi / 1000) < spacing < 1.2 * np.sqrt(4 * np.pi / 1000)


@pytest.mark.parametrize("n_baked", [64, 1000, 4000])
def test_no_heldout_or_image_view_lies_on_a_baked_direction(n_baked):
    """The held-out set (per-vertex PSNR) and the image views (image PSNR) the pipeline
    measures with fall anywhere relative to the baked directions, but never on one."""
    from pvrt.addon import main_job

    train = directions.fibonacci_sphere(n_baked)
    spacing = directions.nearest_direction_spacing(train)
    for name, probe in (("held-out", directions.heldout_directions(64)),
                        ("image view", main_job.image_views())):
        angles = directions.nearest_angles(probe, train)
        assert angles.min() > 0.02 * spacing, (name, np.degrees(angles.min()))
    assert np.allclose(directions.heldout_directions(64), directions.heldout_directions(64))
    assert len(main_job.image_views()) >= 8


def test_nearest_angles():
    ref = np.eye(3)
    d = np.array([[1.0, 0, 0], [np.cos(0.1), np.sin(0.1), 0]])
    np.testing.assert_allclose(directions.nearest_angles(d, ref), [0.0, 0.1], atol=1e-7)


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
