"""Scenario library: path geometry of each maneuver, speed profiles, sampler shares, bad input."""

import math

import jax
import numpy as np
import pytest

from articulated_sim import scenarios
from articulated_sim.truck import TruckConfig


def _heading_change(sc) -> float:
    """Net heading change of the maneuver in degrees."""
    p = np.asarray(sc.path)
    return math.degrees(p[-1, 2] - p[0, 2])


def test_maneuver_order():
    assert scenarios.MANEUVERS == ("straight", "long_curve", "single_turn", "turn_sequence", "u_turn",
                                   "lane_change", "roundabout", "multi_turn")


@pytest.mark.parametrize("name", scenarios.MANEUVERS)
def test_defaults_build_and_are_consistent(name):
    sc = scenarios.make_scenario(name)
    speed, radius, _, duration, _ = scenarios.DEFAULTS[name]
    assert sc.num_frames == round(duration * 10)
    p = np.asarray(sc.path, np.float64)
    # Heading is the integral of curvature, xy the integral of heading (the path is self-consistent).
    np.testing.assert_allclose(np.diff(p[:, 2]), 0.5 * (p[1:, 3] + p[:-1, 3]) * scenarios.PATH_DS, atol=1e-4)
    step = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(step, scenarios.PATH_DS, rtol=1e-3)
    # Frame arclengths integrate the frame speeds; the path covers the distance driven.
    s, v, a = (np.asarray(x, np.float64) for x in (sc.frame_s, sc.frame_v, sc.frame_a))
    np.testing.assert_allclose(np.diff(s), v[:-1] * 0.1 + 0.5 * a[:-1] * 0.01, atol=1e-3)
    assert s[-1] + v[-1] * 0.1 < (p.shape[0] - 1) * scenarios.PATH_DS
    assert np.abs(v - speed).max() <= speed * 0.41
    if radius is not None:
        np.testing.assert_allclose(np.abs(p[:, 3]).max(), 1.0 / radius, rtol=5e-3)
    xy = scenarios.reference_path(sc)
    assert xy.shape == (p.shape[0], 2)
    np.testing.assert_allclose(xy[0], [0.0, 0.0])


@pytest.mark.parametrize(
    "name,kwargs,expected",
    [
        ("straight", {}, 0.0),
        ("single_turn", dict(direction=-1), -90.0),
        ("u_turn", {}, 180.0),
        ("long_curve", dict(angle=45.0), 45.0),
        ("turn_sequence", {}, 0.0),
        ("roundabout", dict(angle=90.0), 90.0),
        ("roundabout", dict(angle=0.0, direction=-1), 0.0),
        ("multi_turn", {}, 0.0),
        ("lane_change", {}, 0.0),
    ],
)
def test_heading_change(name, kwargs, expected):
    assert _heading_change(scenarios.make_scenario(name, **kwargs)) == pytest.approx(expected, abs=0.05)


def test_lane_change_offsets_one_lane():
    for direction in (1, -1):
        p = np.asarray(scenarios.make_scenario("lane_change", direction=direction).path)
        assert p[-1, 1] == pytest.approx(direction * scenarios.LANE_WIDTH, abs=0.02)


def test_roundabout_circulates():
    """Straight through a roundabout still turns the truck by more than 90 deg on the ring."""
    p = np.asarray(scenarios.make_scenario("roundabout", angle=0.0).path)
    assert math.degrees(p[:, 2].max() - p[:, 2].min()) > 90.0


def test_braking_profile():
    sc = scenarios.make_scenario("straight", speed=20.0, brake=0.5, duration=20.0)
    v = np.asarray(sc.frame_v)
    assert v.min() == pytest.approx(10.0, abs=0.05)
    assert v[0] == pytest.approx(20.0)
    assert np.asarray(sc.frame_a).min() < -2.0


@pytest.mark.parametrize(
    "args,kwargs,match",
    [
        (("parallel_park",), {}, "unknown maneuver"),
        (("straight",), dict(speed=-1.0), "speed must be positive"),
        (("u_turn",), dict(radius=4.0), "turning limit"),
        (("single_turn",), dict(speed=15.0), "lateral"),
        (("multi_turn",), dict(duration=5.0), "does not fit"),
        (("single_turn",), dict(direction=0), "direction"),
        (("straight",), dict(duration=0.2), "duration"),
        (("straight",), dict(brake=1.5), "brake"),
    ],
)
def test_bad_input_raises(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        scenarios.make_scenario(*args, **kwargs)


def test_turning_limit_follows_truck():
    cfg = TruckConfig(wheelbase=6.5)
    assert cfg.min_turn_radius > TruckConfig().min_turn_radius
    r = 0.5 * (cfg.min_turn_radius + TruckConfig().min_turn_radius)
    scenarios.make_scenario("u_turn", speed=3.0, radius=r, duration=30.0)
    with pytest.raises(ValueError, match="turning limit"):
        scenarios.make_scenario("u_turn", speed=3.0, radius=r, duration=30.0, cfg=cfg)


def test_frame_shares_match_paper():
    shares = scenarios.FRAME_SHARES
    assert sum(shares.values()) == pytest.approx(1.0)
    assert 1.0 - shares["straight"] == pytest.approx(0.379)
    turning = 1.0 - shares["straight"]
    assert shares["long_curve"] / turning == pytest.approx(0.324, abs=1e-3)
    assert shares["u_turn"] / turning == pytest.approx(0.096, abs=1e-3)
    assert (shares["turn_sequence"] + shares["multi_turn"]) / turning == pytest.approx(0.190, abs=1e-3)
    counts = scenarios.frame_counts(1000)
    assert sum(counts.values()) == 1000
    for k, c in counts.items():
        assert abs(c - 1000 * shares[k]) < 1.0


def test_sample_scenarios_mix_and_determinism():
    n = 24
    batch = scenarios.sample_scenarios(jax.random.key(3), n, duration=20.0)
    assert batch.frame_s.shape == (n, 200)
    assert batch.path.ndim == 3 and batch.path.shape[0] == n
    got = np.bincount(np.asarray(batch.maneuver), minlength=len(scenarios.MANEUVERS))
    want = scenarios.frame_counts(n)
    assert {k: int(got[i]) for i, k in enumerate(scenarios.MANEUVERS)} == want
    again = scenarios.sample_scenarios(jax.random.key(3), n, duration=20.0)
    np.testing.assert_array_equal(np.asarray(batch.path), np.asarray(again.path))
    other = scenarios.sample_scenarios(jax.random.key(4), n, duration=20.0)
    assert not np.array_equal(np.asarray(batch.speed), np.asarray(other.speed))
    # Every sampled maneuver respects the truck's limits.
    cfg = TruckConfig()
    finite = np.isfinite(np.asarray(batch.radius))
    assert np.all(np.asarray(batch.radius)[finite] >= cfg.min_turn_radius)
    assert np.all((np.asarray(batch.speed) ** 2 / np.asarray(batch.radius))[finite] <= cfg.max_lateral_accel)


def test_stack_requires_equal_duration():
    a = scenarios.make_scenario("straight", duration=10.0)
    b = scenarios.make_scenario("u_turn", duration=20.0)
    with pytest.raises(ValueError, match="same duration"):
        scenarios.stack_scenarios([a, b])
    c = scenarios.make_scenario("single_turn", duration=10.0, speed=6.0, radius=12.0)
    s = scenarios.stack_scenarios([a, c])
    assert s.path.shape[0] == 2
    # Padding continues the shorter path straight along its final heading.
    short = np.asarray(c.path)
    padded = np.asarray(s.path[1])
    np.testing.assert_array_equal(padded[: short.shape[0]], short)
    tail = padded[short.shape[0]:]
    if tail.size:
        np.testing.assert_allclose(tail[:, 2], short[-1, 2])
