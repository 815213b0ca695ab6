"""dCAP: backbone camera tokens -> CCA -> CTA -> AdaLN refinement -> rear-camera pose.

Shapes: B batch, Q temporal queue (index Q-1 is the current frame t), S cameras (order of
``dcap_jax.stt4at.rig.CAMERA_NAMES``), H x W images, C token width. The output pose is
``T_front_rear`` (CAM_BACK in the CAM_FRONT frame) as ``[tx, ty, tz, qw, qx, qy, qz]``.

Typical use::

    cfg = get_config("tiny")
    model = DCAP(cfg)
    params = model.init(key, images, ego_motion, history_valid)
    out = model.apply(params, images, ego_motion, history_valid)   # out["pose_enc"] (B, 3, 7)

Choices the paper leaves open (each documented where it is made):

* CTA's queue holds the Q-1 previous rear tokens *and* the current one; older frames are aligned
  with the ego motion composed up to frame t; padded slots become the current token (cta.py).
* CCA and CTA layer-normalise their inputs before attention; attention has no key bias (it
  cannot receive a gradient) (layers.py, cca.py).
* The refinement trunk attends over the fused rear token plus the current six camera tokens
  (``refine_context``), otherwise its attention has one key and its q/k weights never train.
* The refinement starts from a learned pose initialised to ``pose_prior`` (refine.py).
* The output quaternion is unit norm with a free sign; the loss is sign-invariant (head.py).
* Extensions beyond the paper (off by default): ``pose_head="hitch"`` derives the pose from a
  predicted hitch rotation and the truck's two rigid lever arms ``arms (B, 2, 4, 4)``
  (``dcap_jax.baselines.hitch.lever_arms``); ``kinematic_prior`` starts the refinement from the
  off-axle-hitch articulation integrated from ego motion, ``kin (B, 2)`` (refine.py);
  ``uncertainty`` adds per-component Laplace scales of the pose error (head.ScaleHead).

``validate_inputs`` is called by ``DCAP.__call__``: shape errors are raised while tracing (before
anything compiles), value errors (NaN/Inf, images outside [0, 1], no current frame, no camera) on
concrete arrays; call it yourself on a batch before handing it to a jitted step.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dcap_jax.models.cca import CameraCrossAttention
from dcap_jax.models.config import DCAPConfig, get_config
from dcap_jax.models.cta import CameraTemporalAttention
from dcap_jax.models.encoder import Encoder
from dcap_jax.models.head import hitch_pose
from dcap_jax.models.refine import PoseRefiner
from dcap_jax.stt4at import geometry

__all__ = ["DCAP", "DCAPConfig", "get_config", "validate_inputs", "trainable_mask", "param_counts", "example_inputs",
           "example_hitch_inputs", "needs_arms", "apply_inference_rules", "with_prior_yaw"]


class DCAP(nn.Module):
    """The dCAP network. Top-level parameter keys: ``encoder``, ``cca``, ``cta``, ``refine``
    (``encoder`` absent with ``token_input`` or ``use_images=False``, ``cca``/``cta`` absent when
    switched off)."""

    cfg: DCAPConfig

    def setup(self):
        cfg = self.cfg
        if not cfg.token_input and cfg.use_images:
            self.encoder = Encoder(cfg)
        if cfg.use_cca:
            self.cca = CameraCrossAttention(cfg)
        if cfg.use_cta:
            self.cta = CameraTemporalAttention(cfg)
        self.refine = PoseRefiner(cfg)

    def encode(self, images: jax.Array, camera_mask: jax.Array | None = None) -> jax.Array:
        """Backbone camera tokens. ``images (B, Q, S, H, W, 3)``, ``camera_mask (B, S)`` -> ``(B, Q, S, C)``.

        With ``frozen_encoder`` the tokens carry no gradient, so training may precompute them once.
        """
        if self.cfg.token_input:
            raise ValueError("this config has token_input=True and no encoder; pass tokens instead")
        b, q = images.shape[:2]
        mask = None if camera_mask is None else jnp.repeat(camera_mask, q, axis=0)
        tokens = self.encoder(images.reshape((b * q,) + images.shape[2:]), mask)
        tokens = tokens.reshape((b, q) + tokens.shape[1:])
        return jax.lax.stop_gradient(tokens) if self.cfg.frozen_encoder else tokens

    def rear_tokens(self, tokens: jax.Array, camera_mask: jax.Array | None = None) -> jax.Array:
        """Per-frame rear-camera token (CCA output, or the raw CAM_BACK token without CCA).

        ``tokens (B, Q, S, C)`` -> ``(B, Q, C)``. Frames are independent, which is what lets the
        streaming calibrator cache them.
        """
        b, q, s, c = tokens.shape
        if not self.cfg.use_cca:
            rear = tokens[:, :, self.cfg.rear_cam]
            if camera_mask is not None:
                rear = jnp.where(camera_mask[:, None, self.cfg.rear_cam, None], rear, 0.0)
            return rear
        mask = None if camera_mask is None else jnp.repeat(camera_mask, q, axis=0)
        return self.cca(tokens.reshape(b * q, s, c), mask).reshape(b, q, c)

    def decode(
        self,
        rear_tokens: jax.Array,
        ego_motion: jax.Array,
        history_valid: jax.Array,
        context: jax.Array | None = None,
        camera_mask: jax.Array | None = None,
        arms: jax.Array | None = None,
        kin: jax.Array | None = None,
    ) -> dict:
        """CTA over the queue, then refinement -> ``{"pose_enc": (B, I, 7)}`` (plus ``"log_scale" (B, 6)``
        with ``cfg.uncertainty``).

        ``rear_tokens (B, Q, C)``, ``ego_motion (B, Q, 3)``, ``history_valid (B, Q)``;
        ``context (B, S, C)`` the current frame's camera tokens (needed with ``refine_context``);
        ``arms (B, 2, 4, 4)``, ``kin (B, 2)`` as in :meth:`__call__`.
        """
        if self.cfg.use_cta:
            g = self.cta(rear_tokens, ego_motion.astype(jnp.float32), history_valid)
        else:
            g = rear_tokens[:, -1]
        arms = None if arms is None else arms.astype(jnp.float32)
        kin = None if kin is None else kin.astype(jnp.float32)
        out = self.refine(g, context, camera_mask, arms, kin)
        poses = out[0] if self.cfg.uncertainty else out
        if self.cfg.cold_start == "prior":
            cold = ~jnp.any(history_valid[:, :-1], axis=1)  # (B,) no earlier frame in the queue
            straight = hitch_pose(jnp.zeros((poses.shape[0], 3), jnp.float32), arms)  # (B, 7)
            poses = jnp.where(cold[:, None, None], straight[:, None].astype(poses.dtype), poses)
        if self.cfg.uncertainty:
            return {"pose_enc": poses, "log_scale": out[1]}
        return {"pose_enc": poses}

    def __call__(
        self,
        images: jax.Array | None,
        ego_motion: jax.Array,
        history_valid: jax.Array,
        camera_mask: jax.Array | None = None,
        *,
        tokens: jax.Array | None = None,
        arms: jax.Array | None = None,
        kin: jax.Array | None = None,
    ) -> dict:
        """``images (B, Q, S, H, W, 3)`` float in [0, 1] (or ``tokens (B, Q, S, C)``),
        ``ego_motion (B, Q, 3)``, ``history_valid (B, Q)`` bool, ``camera_mask (B, S)`` bool or None;
        ``arms (B, 2, 4, 4)`` = ``[T_front_kingpin, T_kingpin_rear]`` of each sample's truck (needed
        with ``pose_head="hitch"`` or ``kinematic_prior``), ``kin (B, 2)`` = (articulation
        integrated from the ego motion since the clip start, its sensitivity to the start value)
        of the current frame (needed with ``kinematic_prior``)
        -> ``{"pose_enc": (B, iterations, 7)}``, the last iteration being the final pose; with
        ``cfg.uncertainty`` also ``"log_scale" (B, 6)``, the log Laplace scales of the final pose's
        error (:func:`dcap_jax.losses.pose_error6`'s order)."""
        cfg = self.cfg
        validate_inputs(cfg, images, ego_motion, history_valid, camera_mask, tokens=tokens, arms=arms, kin=kin)
        if tokens is None and not cfg.use_images:
            tokens = jnp.zeros(images.shape[:3] + (cfg.token_dim,), jnp.float32)
        if tokens is None:
            # Without CTA only the current frame matters: do not encode the history.
            frames = images if cfg.use_cta else images[:, -1:]
            tokens = self.encode(frames, camera_mask)
        elif not cfg.use_cta:
            tokens = tokens[:, -1:]
        tokens = tokens.astype(jnp.float32)
        rear = self.rear_tokens(tokens, camera_mask)
        if not cfg.use_cta:
            ego_motion, history_valid = ego_motion[:, -1:], history_valid[:, -1:]
        return self.decode(rear, ego_motion, history_valid, tokens[:, -1], camera_mask, arms, kin)


def _host_value(x) -> np.ndarray | None:
    """The array's value on the host, or None while it is being traced (inside jit/grad)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _check_shape(name: str, x, expected: tuple) -> None:
    """``expected`` holds ints or None (any size)."""
    shape = tuple(np.shape(x))
    ok = len(shape) == len(expected) and all(e is None or e == s for e, s in zip(expected, shape))
    if not ok:
        pretty = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name} must have shape {pretty}, got {shape}")


def validate_inputs(
    cfg: DCAPConfig,
    images,
    ego_motion,
    history_valid,
    camera_mask=None,
    *,
    tokens=None,
    arms=None,
    kin=None,
) -> None:
    """Raise ValueError naming the problem for bad model inputs (see the module docstring).

    Shapes are always checked; values only for concrete (non-traced) arrays.
    """
    if tokens is None:
        if cfg.token_input:
            raise ValueError("config has token_input=True: pass tokens=(B, Q, S, C), not images")
        if images is None:
            raise ValueError("images are required (or tokens=...)")
        if images.ndim == 6 and images.shape[2] != cfg.num_cams:
            raise ValueError(f"images have {images.shape[2]} cameras, the config expects num_cams={cfg.num_cams}")
        h, w = cfg.image_size
        _check_shape("images", images, (None, cfg.queue_len, cfg.num_cams, h, w, 3))
        if not jnp.issubdtype(images.dtype, jnp.floating):
            raise ValueError(f"images must be floating point in [0, 1], got dtype {images.dtype}")
        data, data_name = images, "images"
    else:
        if tokens.ndim == 4 and tokens.shape[2] != cfg.num_cams:
            raise ValueError(f"tokens have {tokens.shape[2]} cameras, the config expects num_cams={cfg.num_cams}")
        _check_shape("tokens", tokens, (None, cfg.queue_len, cfg.num_cams, cfg.token_dim))
        data, data_name = tokens, "tokens"
    b = data.shape[0]
    _check_shape("ego_motion", ego_motion, (b, cfg.queue_len, 3))
    _check_shape("history_valid", history_valid, (b, cfg.queue_len))
    if history_valid.dtype != jnp.bool_:
        raise ValueError(f"history_valid must be bool, got dtype {history_valid.dtype}")
    if camera_mask is not None:
        _check_shape("camera_mask", camera_mask, (b, cfg.num_cams))
        if camera_mask.dtype != jnp.bool_:
            raise ValueError(f"camera_mask must be bool, got dtype {camera_mask.dtype}")

    if needs_arms(cfg):
        if arms is None:
            raise ValueError(f"pose_head={cfg.pose_head!r} / kinematic_prior={cfg.kinematic_prior} need "
                             "arms=(B, 2, 4, 4), the lever arms of dcap_jax.baselines.hitch.lever_arms")
        _check_shape("arms", arms, (b, 2, 4, 4))
    if cfg.kinematic_prior:
        if kin is None:
            raise ValueError("kinematic_prior=True needs kin=(B, 2): (beta_kin, sensitivity)")
        _check_shape("kin", kin, (b, 2))
    for name, extra in (("arms", arms), ("kin", kin)):
        v = None if extra is None else _host_value(extra)
        if v is not None and not np.all(np.isfinite(v)):
            raise ValueError(f"{name} contains NaN or Inf")

    values = _host_value(data)
    if values is not None:
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{data_name} contain NaN or Inf")
        if tokens is None and (values.min() < -1e-3 or values.max() > 1 + 1e-3):
            raise ValueError(
                f"images must lie in [0, 1] (got [{values.min():.3g}, {values.max():.3g}]); uint8 images need / 255"
            )
    ego = _host_value(ego_motion)
    if ego is not None and not np.all(np.isfinite(ego)):
        raise ValueError("ego_motion contains NaN or Inf")
    valid = _host_value(history_valid)
    if valid is not None and not np.all(valid[:, -1]):
        raise ValueError("history_valid[:, -1] must be True: the last queue entry is the current frame")
    mask = None if camera_mask is None else _host_value(camera_mask)
    if mask is not None and not np.all(mask.any(axis=1)):
        raise ValueError("camera_mask has a sample with no camera at all")


def apply_inference_rules(cfg: DCAPConfig, pose_enc: jax.Array, kin: jax.Array | None,
                          arms: jax.Array | None) -> jax.Array:
    """The inference rules, ``pose_enc (B, I, 7)`` -> ``(B, I, 7)``, unchanged when both are off:

    * ``cfg.prior_yaw``: every iteration's pose keeps the network's hitch pitch and roll and takes
      the kinematic prior's articulation (yaw ``-kin[:, 0]``) through the lever arms ``arms (B, 2,
      4, 4)``, its translation following from that rotation (:func:`hitch_pose`);
    * ``cfg.straight_prior``: then, on the samples whose ``|kin[:, 0]|`` is below it, the prior's
      own pose (that yaw, no pitch or roll).
    """
    if cfg.prior_yaw:
        pose_enc = with_prior_yaw(pose_enc, kin, arms)
    if cfg.straight_prior <= 0:
        return pose_enc
    beta = kin[:, 0].astype(jnp.float32)
    zero = jnp.zeros_like(beta)
    prior = hitch_pose(jnp.stack([zero, zero, -beta], -1), arms.astype(jnp.float32))  # (B, 7)
    near = jnp.abs(beta) < cfg.straight_prior
    return jnp.where(near[:, None, None], prior[:, None].astype(pose_enc.dtype), pose_enc)


def with_prior_yaw(pose_enc: jax.Array, kin: jax.Array, arms: jax.Array) -> jax.Array:
    """``pose_enc (B, I, 7)`` with its hitch rotation's yaw replaced by the prior's ``-kin[:, 0]``:
    the hitch rotation ``R_front_kingpin^T R R_kingpin_rear^T`` of each pose, split into roll,
    pitch and yaw (``Rz Ry Rx``, :func:`geometry.mat_to_rpy`), put back together through the lever
    arms ``arms (B, 2, 4, 4)`` with the prior's yaw. A free 7-D head's translation is discarded."""
    arms = arms.astype(jnp.float32)
    q_front = geometry.mat_to_quat(arms[:, 0, :3, :3])[:, None]  # (B, 1, 4)
    q_rear = geometry.mat_to_quat(arms[:, 1, :3, :3])[:, None]
    q = pose_enc[..., 3:7].astype(jnp.float32)
    q_hitch = geometry.quat_mul(geometry.quat_mul(geometry.quat_conj(q_front), q), geometry.quat_conj(q_rear))
    rpy = geometry.mat_to_rpy(geometry.quat_to_mat(q_hitch))  # (B, I, 3)
    rpy = rpy.at[..., 2].set(jnp.broadcast_to(-kin[:, :1].astype(jnp.float32), rpy.shape[:-1]))
    out = hitch_pose(rpy, jnp.broadcast_to(arms[:, None], rpy.shape[:-1] + arms.shape[1:]))
    return out.astype(pose_enc.dtype)


def trainable_mask(params, cfg: DCAPConfig):
    """Pytree of bools like ``params``: False for the encoder when ``cfg.frozen_encoder``.

    Accepts the variables dict returned by ``init`` (``{"params": {...}}``) or its inner dict.
    """

    def leaf(path, _):
        keys = [getattr(k, "key", None) for k in path]
        if keys and keys[0] == "params":
            keys = keys[1:]
        return not (cfg.frozen_encoder and keys and keys[0] == "encoder")

    return jax.tree_util.tree_map_with_path(leaf, params)


def example_inputs(cfg: DCAPConfig, batch: int = 1, abstract: bool = False):
    """Inputs of the right shapes for ``init``: ``(images or None, ego, valid, tokens or None)``.

    ``abstract=True`` returns ``jax.ShapeDtypeStruct`` s for ``jax.eval_shape``.
    """
    h, w = cfg.image_size
    shapes = dict(
        images=((batch, cfg.queue_len, cfg.num_cams, h, w, 3), jnp.float32),
        ego=((batch, cfg.queue_len, 3), jnp.float32),
        valid=((batch, cfg.queue_len), jnp.bool_),
        tokens=((batch, cfg.queue_len, cfg.num_cams, cfg.token_dim), jnp.float32),
    )
    if abstract:
        arrays = {k: jax.ShapeDtypeStruct(shape, dtype) for k, (shape, dtype) in shapes.items()}
    else:
        # Mid-grey images, no motion, full history: valid inputs that pass validate_inputs.
        arrays = {k: jnp.full(shape, 0.5 if dtype == jnp.float32 else True, dtype)
                  for k, (shape, dtype) in shapes.items()}
        arrays["ego"] = jnp.zeros_like(arrays["ego"])
    if cfg.token_input:
        return None, arrays["ego"], arrays["valid"], arrays["tokens"]
    return arrays["images"], arrays["ego"], arrays["valid"], None


def needs_arms(cfg: DCAPConfig) -> bool:
    """Whether the model takes the truck's lever arms (``arms``) as input."""
    return cfg.pose_head == "hitch" or cfg.kinematic_prior


def example_hitch_inputs(cfg: DCAPConfig, batch: int = 1, abstract: bool = False) -> dict:
    """``{"arms": ..., "kin": ...}`` of the right shapes where ``cfg`` needs them (else absent).

    Concrete values: a straight truck with CAM_BACK 15 m behind CAM_FRONT, no articulation.
    """
    out = {}
    if needs_arms(cfg):
        if abstract:
            out["arms"] = jax.ShapeDtypeStruct((batch, 2, 4, 4), jnp.float32)
        else:
            arms = jnp.tile(jnp.eye(4, dtype=jnp.float32), (batch, 2, 1, 1))
            out["arms"] = arms.at[:, 0, 2, 3].set(-5.0).at[:, 1, 2, 3].set(-10.0)
    if cfg.kinematic_prior:
        out["kin"] = (jax.ShapeDtypeStruct((batch, 2), jnp.float32) if abstract
                      else jnp.tile(jnp.array([[0.0, 1.0]], jnp.float32), (batch, 1)))
    return out


def param_counts(cfg: DCAPConfig) -> dict[str, int]:
    """Parameters per top-level module (``encoder``, ``cca``, ``cta``, ``refine``) and ``trainable``.

    Uses ``jax.eval_shape``: nothing is allocated, so this is cheap even for the full model.
    """
    images, ego, valid, tokens = example_inputs(cfg, abstract=True)
    extra = example_hitch_inputs(cfg, abstract=True)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    shapes = jax.eval_shape(
        lambda k, im, e, v, t, x: DCAP(cfg).init(k, im, e, v, tokens=t, **x), key, images, ego, valid, tokens, extra
    )["params"]
    counts = {name: sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(sub)) for name, sub in shapes.items()}
    mask = trainable_mask(shapes, cfg)
    counts["trainable"] = sum(
        math.prod(x.shape) for x, m in zip(jax.tree_util.tree_leaves(shapes), jax.tree_util.tree_leaves(mask)) if m
    )
    return counts
