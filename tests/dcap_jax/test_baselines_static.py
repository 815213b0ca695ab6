"""Static calibration: the straightest frame's extrinsic, held for every frame."""

import numpy as np
import pytest

from dcap_jax.baselines import static


def _T(yaw: float, x: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[0, 3] = x
    return T


def test_picks_the_frame_closest_to_zero_articulation():
    art = np.array([0.4, -0.2, 0.03, -0.01, 0.5])
    Ts = np.stack([_T(a, 10 * a) for a in art])
    T = static.static_calibration(Ts, art)
    np.testing.assert_array_equal(T, Ts[3])
    pred = static.predict(T, 7)
    assert pred.shape == (7, 4, 4) and np.all(pred == Ts[3])


def test_skips_non_finite_frames():
    art = np.array([np.nan, 0.3, 0.1])
    Ts = np.stack([_T(0.0, 0.0), _T(0.3, 1.0), _T(0.1, 2.0)])
    np.testing.assert_array_equal(static.static_calibration(Ts, art), Ts[2])


@pytest.mark.parametrize(
    "Ts, art, match",
    [
        (np.zeros((3, 3, 3)), np.zeros(3), "T_front_rear must be"),
        (np.zeros((3, 4, 4)), np.zeros(2), "articulation must be"),
        (np.zeros((0, 4, 4)), np.zeros(0), "at least one frame"),
        (np.full((1, 4, 4), np.nan), np.zeros(1), "no frame with finite"),
    ],
)
def test_bad_input_raises(Ts, art, match):
    with pytest.raises(ValueError, match=match):
        static.static_calibration(Ts, art)
