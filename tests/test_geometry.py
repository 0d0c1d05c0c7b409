import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rt_estimator.core.geometry import PouchGeometry, height, heights, volume, volume_per_mm


def flat_pouch(side: float = 20.0) -> np.ndarray:
    """Markers in the paper's order: 1, 0, 3, 4 clockwise from above (z up), 2 at the centre."""
    h = side / 2
    m = np.zeros((5, 3))
    m[1] = (-h, h, 0)
    m[0] = (h, h, 0)
    m[3] = (h, -h, 0)
    m[4] = (-h, -h, 0)
    return m


def rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q if np.linalg.det(q) > 0 else -q


def test_flat_pouch_has_zero_height():
    assert height(flat_pouch()) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("d", [0.1, 1.0, 3.5, -0.4])
def test_raising_only_the_centre_by_d_gives_d(d):
    m = flat_pouch()
    m[2, 2] += d
    assert height(m) == pytest.approx(d, abs=1e-12)


def test_rest_value_is_subtracted():
    m = flat_pouch()
    m[2, 2] = 1.25
    assert height(m, 1.25) == pytest.approx(0.0, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    d=st.floats(-3, 5),
    shift=st.tuples(*[st.floats(-2000, 2000)] * 3),
)
def test_rigid_motion_leaves_height_unchanged(seed, d, shift):
    m = flat_pouch()
    m[2, 2] = d
    moved = m @ rotation(seed).T + np.array(shift)
    assert height(moved) == pytest.approx(d, abs=1e-8)


def test_least_squares_plane_matches_svd_oracle():
    # Non-coplanar corners: the height is measured from the total-least-squares plane,
    # whose normal is the smallest right singular vector of the centred corners.
    rng = np.random.default_rng(3)
    for _ in range(20):
        m = flat_pouch() + rng.normal(0, 0.3, (5, 3))
        corners = m[[1, 0, 3, 4]]
        c = corners.mean(axis=0)
        n = np.linalg.svd(corners - c)[2][-1]
        n = n if n[2] > 0 else -n
        assert height(m) == pytest.approx(float((m[2] - c) @ n), abs=1e-10)


def test_heights_vectorised_matches_per_frame():
    rng = np.random.default_rng(1)
    frames = np.stack([flat_pouch() + rng.normal(0, 0.2, (5, 3)) for _ in range(50)])
    one = np.array([height(f, 0.1) for f in frames])
    assert np.array_equal(heights(frames, 0.1), one)
    assert heights(frames.reshape(5, 10, 15)).shape == (5, 10)


def test_degenerate_corners_give_nan_not_an_exception():
    assert math.isnan(height(np.zeros((5, 3))))


def test_eq8_constant():
    assert volume_per_mm() == pytest.approx((2690 + 24 * math.pi) / 3, rel=1e-15)
    assert volume(1.0) == pytest.approx(921.7994, abs=1e-4)


def test_eq7_with_other_dimensions():
    g = PouchGeometry(b_mm=10.0, t_mm=8.0, r_mm=1.0)
    by_hand = (2 / 3) * (100 + 80 + 64 + 60 + 48 + 3 * math.pi)
    assert volume(2.0, g) == pytest.approx(2 * by_hand)
    np.testing.assert_allclose(volume(np.array([0.0, 1.0]), g), [0.0, by_hand])


def test_pouch_frame_undoes_any_rigid_pose():
    from rt_estimator.core.geometry import pouch_frame, to_global, to_local

    m = flat_pouch()
    m[2, 2] = 1.0
    for seed in range(10):
        rot = rotation(seed)
        moved = m @ rot.T + np.array([300.0, -20.0, 55.0])
        r, o = pouch_frame(moved)
        local = to_local(moved, r, o)
        # corner centroid at the origin, corners in z = 0, centre on the +z axis, x left → right
        np.testing.assert_allclose(local, m, atol=1e-9)
        np.testing.assert_allclose(to_global(local, r, o), moved, atol=1e-9)


def test_pouch_frame_refuses_degenerate_corners():
    from rt_estimator.core.geometry import pouch_frame

    with pytest.raises(ValueError, match="degenerate"):
        pouch_frame(np.zeros((5, 3)))
