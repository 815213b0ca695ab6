"""Streaming dCAP inference: one frame in, ``T_front_rear`` out, the CTA queue cached in between.

Per frame only the current images go through the backbone and CCA; the rear tokens of the
previous ``queue_len - 1`` frames and their ego motions are kept in a :class:`CalibratorState`
(the paper's cached global token). The result equals the batched model on the same window::

    calib = DynamicCalibrator(cfg, params)
    for images_t, ego_t in stream:                        # (S, H, W, 3) in [0, 1], (3,)
        T_front_rear = calib.step(images_t, ego_t)        # (4, 4)

With ``pose_head="hitch"`` or ``kinematic_prior`` the calibrator needs the truck's
:class:`~dcap_jax.baselines.hitch.HitchGeometry` (measured once, e.g.
``dcap_jax.baselines.runner.workshop_geometry``); with ``kinematic_prior`` it also carries the
off-axle-hitch articulation integrated from every ego motion since the stream started, the state
that the training data precomputes with :func:`dcap_jax.baselines.hitch.kinematic_prior` (same step,
same result). A run trained with ``data.kinematic_start="trailer_vo"`` (``make train``'s default of
sessions 10-13) starts its prior where the trailer's own cameras put it: the calibrator then takes
a :class:`~dcap_jax.baselines.trailer_vo.TrailerYawCue` and, each frame, the trailer cameras'
grayscale images at the export's resolution and the tractor's wheel odometry and gyro::

    cue = runner.trailer_yaw_cue("data/default", trailer_type)   # fitted on the training split
    calib = load_calibrator("runs/default", geometry=geom, trailer_cue=cue)
    T_front_rear = calib.step(images_t, ego_t, trailer_images_t=gray3, odometry_t=(speed, yaw_rate))

The prior's articulation is then the cue's, its sensitivity still the ego motion's, as in the
training data (:func:`dcap_jax.truck_inputs.truck_inputs`). A run trained with
``data.kinematic_start="lead_in"`` (``make train``'s default since session 14) takes an
:class:`~dcap_jax.baselines.hitch.OdometryCue` instead, fed the odometry since the truck set off
(the CAN bus before the first frame), then each frame's::

    cue = runner.lead_in_cue("data/default_colours", trailer_type)
    calib = load_calibrator("runs/default", geometry=geom, trailer_cue=cue)
    for speed, yaw_rate in can_bus_before_first_frame:
        cue.feed(speed, yaw_rate)
    T_front_rear = calib.step(images_t, ego_t, odometry_t=(speed, yaw_rate))

With ``cold_start="prior"`` the first step of a stream (no history yet) returns the straight truck
through the lever arms, the workshop calibration, instead of the network's pose.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dcap_jax.baselines import hitch
from dcap_jax.baselines.trailer_vo import TrailerYawCue
from dcap_jax.models.dcap import DCAP, DCAPConfig, apply_inference_rules, needs_arms
from dcap_jax.stt4at import geometry

Cue = TrailerYawCue | hitch.OdometryCue
"""What feeds the prior's articulation: the trailer cameras' cue, or the odometry's alone."""


@struct.dataclass
class CalibratorState:
    """The temporal cache: the ``H = queue_len - 1`` frames before the current one, oldest first."""

    rear_tokens: jax.Array  # (H, C) rear-camera tokens after CCA
    ego_motion: jax.Array  # (H, 3) each frame's ego motion from its predecessor
    valid: jax.Array  # (H,) bool, False until the stream has that much history
    kin: jax.Array  # (2,) kinematic prior (beta_kin, sensitivity) of the last frame seen
    started: jax.Array  # () bool, whether a frame has been seen since the last reset


def initial_state(cfg: DCAPConfig) -> CalibratorState:
    """An empty cache (no history: CTA falls back to the current token)."""
    h = cfg.queue_len - 1
    return CalibratorState(
        rear_tokens=jnp.zeros((h, cfg.token_dim), jnp.float32),
        ego_motion=jnp.zeros((h, 3), jnp.float32),
        valid=jnp.zeros((h,), bool),
        kin=jnp.array([0.0, 1.0], jnp.float32),
        started=jnp.zeros((), bool),
    )


@partial(jax.jit, static_argnums=0)
def calibrator_step(
    cfg: DCAPConfig,
    params,
    state: CalibratorState,
    frame: jax.Array,
    ego_motion: jax.Array,
    camera_mask: jax.Array,
    truck: jax.Array | None = None,
    cue_beta: jax.Array | None = None,
) -> tuple[CalibratorState, jax.Array]:
    """One streaming step. ``frame`` is ``(S, H, W, 3)`` images, or ``(S, C)`` tokens with
    ``cfg.token_input``; ``ego_motion (3,)``; ``camera_mask (S,)`` bool; ``truck`` the lever arms
    ``(2, 4, 4)`` and ``(M, L2)`` as ``(arms, ml)`` where the config needs them; ``cue_beta ()``
    the trailer cameras' articulation (NaN or None: none), which replaces the prior's from zero in
    what the network sees (the state keeps the prior from zero, whose sensitivity the network still
    reads).
    -> ``(state, pose_enc (I, 7))``."""
    model = DCAP(cfg)
    ego_motion = ego_motion.astype(jnp.float32)
    arms = kin = None
    new_kin = state.kin
    if truck is not None:
        arms, ml = truck
        # The clip's first frame has no motion: the prior starts at (0, 1), as in the data loader.
        stepped = hitch.kinematic_prior_step(state.kin, ego_motion, ml[0], ml[1])
        new_kin = jnp.where(state.started, stepped, jnp.array([0.0, 1.0], jnp.float32))
        arms = arms[None]
        # NaN: no cue (the calibrator passes one always, so both kinds of stream share one program).
        cue = jnp.nan if cue_beta is None else jnp.asarray(cue_beta, jnp.float32)
        seen = new_kin.at[0].set(jnp.where(jnp.isnan(cue), new_kin[0], cue))
        kin = seen[None] if cfg.kinematic_prior else None
    mask = camera_mask[None]
    if cfg.token_input:
        tokens = frame[None, None].astype(jnp.float32)
    elif not cfg.use_images:
        tokens = jnp.zeros((1, 1, cfg.num_cams, cfg.token_dim), jnp.float32)
    else:
        tokens = model.apply(params, frame[None, None], mask, method=DCAP.encode)
    rear = model.apply(params, tokens, mask, method=DCAP.rear_tokens)[0]  # (1, C)
    window_rear = jnp.concatenate([state.rear_tokens, rear])
    window_ego = jnp.concatenate([state.ego_motion, ego_motion[None]])
    window_valid = jnp.concatenate([state.valid, jnp.ones((1,), bool)])
    out = model.apply(
        params, window_rear[None], window_ego[None], window_valid[None], tokens[:, -1], mask, arms, kin,
        method=DCAP.decode,
    )
    new_state = CalibratorState(window_rear[1:], window_ego[1:], window_valid[1:], new_kin, jnp.ones((), bool))
    return new_state, apply_inference_rules(cfg, out["pose_enc"], kin, arms)[0]


class DynamicCalibrator:
    """Online trailer calibration: ``step`` one synchronized frame at a time.

    ``model_cfg`` and ``params`` (the variables returned by ``DCAP(model_cfg).init`` or a trained
    checkpoint); ``geometry`` the truck's :class:`~dcap_jax.baselines.hitch.HitchGeometry`
    (required with ``pose_head="hitch"`` or ``kinematic_prior``); ``trailer_cue`` the trailer
    cameras' :class:`~dcap_jax.baselines.trailer_vo.TrailerYawCue` for a run trained with
    ``data.kinematic_start="trailer_vo"`` (it needs ``kinematic_prior``). Inputs are validated on
    the host before the jitted step runs.
    """

    def __init__(self, model_cfg: DCAPConfig, params, geometry: hitch.HitchGeometry | None = None,
                 trailer_cue: Cue | None = None):
        model_cfg.validate()
        if needs_arms(model_cfg) and geometry is None:
            raise ValueError(f"pose_head={model_cfg.pose_head!r} / kinematic_prior={model_cfg.kinematic_prior} "
                             "need the truck's HitchGeometry (dcap_jax.baselines.runner.workshop_geometry)")
        if trailer_cue is not None and not model_cfg.kinematic_prior:
            raise ValueError("trailer_cue feeds the kinematic prior, and this model has kinematic_prior=False")
        self.trailer_cue = trailer_cue
        self.cfg = model_cfg
        self.params = params
        self.truck = None
        if geometry is not None and needs_arms(model_cfg):
            self.truck = (hitch.lever_arms(geometry).astype(jnp.float32),
                          jnp.stack([geometry.hitch_offset, geometry.trailer_wheelbase]).astype(jnp.float32))
        self.reset()  # a cue that saw another stream must not carry its start fit over

    def reset(self) -> None:
        """Forget the history (a new sequence, or a trailer was re-hitched)."""
        self.state = initial_state(self.cfg)
        self.last_pose_enc: np.ndarray | None = None  # (I, 7) of the latest step, all iterations
        if self.trailer_cue is not None:
            self.trailer_cue.reset()

    def step(self, images_t, ego_motion_t, camera_mask=None, trailer_images_t=None, odometry_t=None) -> np.ndarray:
        """``images_t (S, H, W, 3)`` in [0, 1] (``(S, C)`` tokens with ``token_input``),
        ``ego_motion_t (3,)`` = (dx, dy, dyaw) from the previous frame in its tractor frame
        (ignored on the first frame), ``camera_mask (S,)`` bool or None -> ``T_front_rear (4, 4)``.
        With a ``trailer_cue``: ``trailer_images_t`` the trailer cameras' grayscale ``(H, W)`` uint8
        frames at the export's resolution (None for a missing one) and ``odometry_t`` = (wheel
        speed m/s, gyro yaw rate rad/s) of this frame."""
        frame = np.asarray(images_t)
        ego = np.asarray(ego_motion_t)
        cfg = self.cfg
        if cfg.token_input:
            expected, what = (cfg.num_cams, cfg.token_dim), "tokens_t"
        else:
            expected, what = (cfg.num_cams, *cfg.image_size, 3), "images_t"
        if frame.ndim >= 1 and frame.shape[0] != cfg.num_cams:
            raise ValueError(f"{what} has {frame.shape[0]} cameras, the config expects num_cams={cfg.num_cams}")
        if frame.shape != expected:
            raise ValueError(f"{what} must have shape {expected}, got {frame.shape}")
        if not np.issubdtype(frame.dtype, np.floating):
            raise ValueError(f"{what} must be floating point, got dtype {frame.dtype}")
        if not np.all(np.isfinite(frame)):
            raise ValueError(f"{what} contains NaN or Inf")
        if not cfg.token_input and (frame.min() < -1e-3 or frame.max() > 1 + 1e-3):
            raise ValueError("images_t must lie in [0, 1]; uint8 images need / 255")
        if ego.shape != (3,) or not np.all(np.isfinite(ego)):
            raise ValueError(f"ego_motion_t must be 3 finite values (dx, dy, dyaw), got {ego!r}")
        if camera_mask is None:
            mask = np.ones(cfg.num_cams, bool)
        else:
            mask = np.asarray(camera_mask)
            if mask.shape != (cfg.num_cams,) or mask.dtype != np.bool_:
                raise ValueError(f"camera_mask must be ({cfg.num_cams},) bool, got {mask.shape} {mask.dtype}")
            if not mask.any():
                raise ValueError("camera_mask marks every camera missing")
        cue_beta = np.float32(np.nan)
        if self.trailer_cue is not None:
            if self.trailer_cue.needs_images and trailer_images_t is None:
                raise ValueError("this calibrator's prior starts from its trailer cameras: step needs trailer_images_t "
                                 "(the trailer cameras' grayscale frames) and odometry_t = (speed, yaw_rate)")
            if odometry_t is None or np.shape(odometry_t) != (2,):
                raise ValueError("this calibrator's prior follows the tractor's odometry: step needs odometry_t = "
                                 "(speed, yaw_rate)")
            cue_beta = np.float32(self.trailer_cue.step(trailer_images_t, *odometry_t))
        self.state, pose_enc = calibrator_step(cfg, self.params, self.state, frame, ego, mask, self.truck, cue_beta)
        self.last_pose_enc = np.asarray(pose_enc)
        return np.asarray(geometry.encoding_to_pose(pose_enc[-1]))


def load_calibrator(run_dir: str, step: int | str = "best", geometry: hitch.HitchGeometry | None = None,
                    trailer_cue: Cue | None = None) -> DynamicCalibrator:
    """The streaming calibrator of a training run's checkpoint (``"best"``, ``"latest"`` or a step).

    The network is rebuilt from the config stored inside the checkpoint, so this needs only the
    run folder, not the config file that trained it (and ``geometry`` where the config needs it,
    ``trailer_cue`` where it was trained with ``data.kinematic_start="trailer_vo"``).
    """
    from dcap_jax.checkpoint import load_params

    params, model_cfg, cfg, _ = load_params(run_dir, step)
    start = cfg.data.kinematic_start
    if start == "trailer_vo_cue":
        raise ValueError(f"{run_dir} was trained with data.kinematic_start='trailer_vo_cue' (the cue's travel along "
                         "its own articulation), which the streaming cue does not measure yet; evaluate it with "
                         "experiments.eval")
    if start == "lead_in" and not isinstance(trailer_cue, hitch.OdometryCue):
        raise ValueError(f"{run_dir} was trained with data.kinematic_start='lead_in' (the kinematics over the CAN bus "
                         "lead-in): pass trailer_cue=dcap_jax.baselines.runner.lead_in_cue(<export>, <trailer type>) "
                         "and feed it the odometry before the first frame")
    if start == "trailer_vo" and trailer_cue is None:
        raise ValueError(f"{run_dir} was trained with data.kinematic_start='trailer_vo': pass trailer_cue="
                         "dcap_jax.baselines.runner.trailer_yaw_cue(<export>, <trailer type>)")
    if start == "zero" and trailer_cue is not None:
        raise ValueError(f"{run_dir} was trained with data.kinematic_start='zero' (the prior from zero): it takes no "
                         "trailer_cue")
    return DynamicCalibrator(model_cfg, params, geometry, trailer_cue)
