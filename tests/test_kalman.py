"""ErrorStateKalman against filterpy's ExtendedKalmanFilter: the same covariances and corrections
bit for bit on random linearised steps (the filters' inner loop uses the former)."""

import numpy as np
import pytest

filterpy = pytest.importorskip("filterpy.kalman")

from needle_opt.estimation._kalman import ErrorStateKalman

H = np.hstack([np.eye(3), np.zeros((3, 3))])


def _random_step(rng):
    F = np.eye(6) + 0.05 * rng.normal(size=(6, 6))
    A = rng.normal(size=(6, 6)) * 0.1
    Q = A @ A.T + 1e-4 * np.eye(6)
    return F, Q


@pytest.mark.parametrize("seed", range(5))
def test_same_bits_as_filterpy(seed):
    rng = np.random.default_rng(seed)
    ours, theirs = ErrorStateKalman(6), filterpy.ExtendedKalmanFilter(dim_x=6, dim_z=3)
    P0 = np.diag(rng.uniform(0.1, 2.0, size=6))
    R = np.eye(3) * 0.3**2
    ours.P, theirs.P = P0.copy(), P0.copy()
    ours.R, theirs.R = R.copy(), R.copy()
    for _ in range(40):
        F, Q = _random_step(rng)
        ours.F, ours.Q, theirs.F, theirs.Q = F, Q, F, Q
        ours.predict()
        theirs.predict()
        assert np.array_equal(ours.P, theirs.P) and np.array_equal(ours.x, theirs.x)
        nominal = rng.normal(size=3) * 10.0
        z = (nominal + rng.normal(size=3) * 0.3)[:, None]
        ours.update(z, nominal)
        theirs.update(z, lambda x: H, lambda x: nominal[:, None] + x[:3])
        assert np.array_equal(ours.x, theirs.x)
        assert np.array_equal(ours.P, theirs.P)
        # the filters inject the correction and restart from a zero error state
        ours.x = np.zeros((6, 1))
        theirs.x = np.zeros((6, 1))


def test_update_moves_towards_the_measurement():
    k = ErrorStateKalman(6)
    k.R = np.eye(3) * 0.25
    k.update(np.array([[1.0], [0.0], [0.0]]), np.zeros(3))
    # scalar Kalman gain P / (P + R) = 1 / 1.25 on the position
    assert k.x[0, 0] == pytest.approx(0.8, abs=1e-12)
    assert k.P[0, 0] == pytest.approx(0.2, abs=1e-12)
