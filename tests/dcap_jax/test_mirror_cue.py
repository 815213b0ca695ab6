"""The mirror-view articulation cue (experiments/mirror_cue.py): its pure steps."""

from __future__ import annotations

import numpy as np
import pytest

from experiments import mirror_cue as mc


def test_causal_start_recovers_the_start_from_a_noise_free_cue_and_uses_no_future_frame():
    rng = np.random.default_rng(0)
    scene = np.repeat([0, 1], 6)
    frame = np.tile(np.arange(6), 2)
    kin = np.stack([rng.normal(0, 0.05, 12), np.linspace(1.0, 0.4, 12)], axis=1)
    start = np.where(scene == 0, 0.1, -0.2)
    truth = kin[:, 0] + kin[:, 1] * start
    np.testing.assert_allclose(mc.causal_start(truth, kin, scene, frame), truth, atol=1e-9)
    # A wrong image estimate at a scene's last frame changes that frame only.
    bad = truth.copy()
    bad[5] += 1.0
    est = mc.causal_start(bad, kin, scene, frame)
    np.testing.assert_allclose(est[:5], truth[:5], atol=1e-9)
    assert abs(est[5] - truth[5]) > 0.1 and np.allclose(est[6:], truth[6:])


def test_confidence_weighted_start_discounts_an_uncertain_frame():
    rng = np.random.default_rng(1)
    scene, frame = np.zeros(8, np.int64), np.arange(8)
    kin = np.stack([rng.normal(0, 0.05, 8), np.linspace(1.0, 0.5, 8)], axis=1)
    truth = kin[:, 0] + kin[:, 1] * 0.1
    bad = truth.copy()
    bad[0] += 0.5  # the clip's first frame is misread
    conf = np.full((8, 3, 2, 2), 0.99)
    conf[0, 1:] = 0.4  # ... and its mirror views (1, 2) are uncertain; view 0 is not read
    w = mc.confidence_weight(conf, (1, 2), 8.0)
    assert w.shape == (8,) and w[0] < 0.01 * w[1]
    np.testing.assert_array_equal(mc.causal_start(bad, kin, scene, frame, np.ones(8)),
                                  mc.causal_start(bad, kin, scene, frame))
    plain = np.abs(mc.causal_start(bad, kin, scene, frame) - truth)[1:]
    robust = np.abs(mc.causal_start(bad, kin, scene, frame, w) - truth)[1:]
    assert robust.max() < 0.05 * plain.min()
    with pytest.raises(ValueError, match="weight"):
        mc.causal_start(bad, kin, scene, frame, -np.ones(8))


def test_profile_reads_where_the_trailer_is_in_the_chosen_views():
    seg = np.zeros((2, 3, 4, 5), np.int64)
    seg[0, 2, :, :2] = 7  # frame 0: the trailer fills the two left columns of view 2
    seg[1, 2, :, 3:] = 7
    seg[:, 0] = 7  # view 0 is not read
    x = mc.profile(seg, (1, 2), 7)
    assert x.shape == (2, 2 * 2 * (4 + 5))
    assert not np.array_equal(x[0], x[1]) and x[:, :4].sum() == 0  # view 1 has no trailer


def test_front_rear_is_the_lever_arms_at_zero_articulation_and_turns_the_rear_about_the_kingpin():
    arms = np.tile(np.eye(4), (2, 2, 1, 1))
    arms[:, 0, 0, 3] = 1.0  # kingpin 1 m along the front camera's x
    arms[:, 1, 0, 3] = 10.0  # rear camera 10 m further along x
    T = mc.front_rear(np.array([0.0, 0.1]), arms)
    np.testing.assert_allclose(T[0], arms[0, 0] @ arms[0, 1], atol=1e-6)
    # The rear stays 10 m from the kingpin and moves off the axis when the trailer turns.
    assert np.linalg.norm(T[1, :3, 3] - [1.0, 0.0, 0.0]) == pytest.approx(10.0, abs=1e-5)
    assert abs(T[1, 1, 3]) > 0.5
