"""Domain randomization over model fields, mujoco_playground style: ``(model_v, in_axes)`` for vmap.

Usage::

    keys = jax.random.split(jax.random.key(0), 16)
    model_v, in_axes = domain_randomize(make_model(), keys)
    trajs = rollout.rollout_randomized(model_v, in_axes, scenarios, keys)
    # or: jax.vmap(rollout.rollout, in_axes=(in_axes, 0, 0))(model_v, scenarios, keys)

Per sample it draws:
  * the trailer type (``TRAILER_TYPES``): every model field that differs between the types
    (axle and camera body positions, box geom sizes, masses, leveled spring rest positions, the
    rig's trailer mounts, the dimensions) is taken from that type's compiled model;
  * the payload (trailer body mass and inertia scaled; the springs stay leveled for the nominal
    payload, so a heavier trailer sits lower: the load effect on the inter-rig pose). MuJoCo's
    derived constants (invweight, subtree mass) keep their nominal values: they only scale the
    constraint regularization;
  * small camera-mount errors (position and rotation) applied to every camera mount, in both the rig
    (the ground truth used by the rollout) and the MJX cameras.

``model_v.cfg`` and ``model_v.mj_model`` stay those of the input model; per-sample dimensions are
in ``model_v.dims`` and per-sample geometry in ``model_v.mjx_model``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from articulated_sim import types
from articulated_sim.truck import TRAILER_TYPE_NAMES, TRAILER_TYPES, TruckModel, make_model
from dcap_jax.stt4at import geometry


@dataclasses.dataclass(frozen=True)
class RandomizeConfig:
    """Ranges of the randomization. Rotation noise in degrees about random axes."""

    trailer_types: tuple[str, ...] = TRAILER_TYPE_NAMES
    payload_range: tuple[float, float] = (0.0, 20000.0)  # kg
    mount_pos_std: float = 0.02  # m per axis
    mount_rot_std_deg: float = 0.5

    def validate(self) -> None:
        unknown = [t for t in self.trailer_types if t not in TRAILER_TYPES]
        if not self.trailer_types or unknown:
            raise ValueError(f"trailer_types must be a non-empty subset of {TRAILER_TYPE_NAMES}, "
                             f"got {self.trailer_types}")
        lo, hi = self.payload_range
        if not 0.0 <= lo <= hi:
            raise ValueError(f"payload_range must satisfy 0 <= lo <= hi, got {self.payload_range}")
        if self.mount_pos_std < 0 or self.mount_rot_std_deg < 0:
            raise ValueError("mount noise standard deviations must be non-negative")


@functools.partial(jax.jit, static_argnames=("n_types", "n_cams"))
def _draws(keys: jax.Array, n_types: int, payload_lo: float, payload_hi: float, pos_std: float, rot_std: float,
           n_cams: int = 6) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per key: trailer type index (), payload (), and one mount perturbation per camera (S, 4, 4).

    The perturbation is applied on the camera side, ``T_vehicle_cam @ dT``. One compiled call,
    so that randomizing a batch costs no eager op-by-op compilation.
    """

    def one(key):
        kt, kl, kp, kr = jax.random.split(key, 4)
        rot = jax.random.normal(kr, (n_cams, 3)) * rot_std
        dT = geometry.se3(geometry.quat_to_mat(geometry.axis_angle_to_quat(rot)),
                          jax.random.normal(kp, (n_cams, 3)) * pos_std)
        return (jax.random.randint(kt, (), 0, n_types),
                jax.random.uniform(kl, (), minval=payload_lo, maxval=payload_hi), dT)

    return jax.vmap(one)(keys)


def _mj_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) with MuJoCo's own conversion (host side)."""
    flat = R.reshape(-1, 9).astype(np.float64)
    q = np.zeros((flat.shape[0], 4))
    for i in range(flat.shape[0]):
        mujoco.mju_mat2Quat(q[i], flat[i])
    return q.reshape(R.shape[:-2] + (4,))


def domain_randomize(model: TruckModel, keys: jax.Array, rcfg: RandomizeConfig = RandomizeConfig()
                     ) -> tuple[TruckModel, TruckModel]:
    """Per-sample truck models for keys ``(N,)``: returns ``(model_v, in_axes)`` for ``jax.vmap``.

    Leaves that vary carry a leading N and in_axes 0; the rest are the input model's own leaves
    (in_axes None), so :func:`rollout.rollout_randomized` reuses its compiled code across draws.
    """
    rcfg.validate()
    if keys.ndim != 1:
        raise ValueError(f"keys must be a 1-D batch of typed keys (N,), got shape {keys.shape}")
    n = keys.shape[0]
    variants = [make_model(dataclasses.replace(model.cfg, trailer_type=t)) for t in rcfg.trailer_types]
    lo, hi = rcfg.payload_range
    layout = types.get_rig(model.rig.layout)
    type_idx, payload, noise = jax.device_get(_draws(keys, len(variants), lo, hi, rcfg.mount_pos_std,
                                                     float(np.radians(rcfg.mount_rot_std_deg)), layout.num_cams))
    leaves, treedef = jax.tree.flatten(model)
    variant_leaves = [jax.tree.leaves(v) for v in variants]

    # Fields that differ between trailer types are gathered from the type's own compiled model.
    new_leaves, axes = [], []
    for i, leaf in enumerate(leaves):
        stack = np.stack([np.asarray(vl[i]) for vl in variant_leaves])
        if all(np.array_equal(np.asarray(leaf), other) for other in stack):
            new_leaves.append(leaf)  # the input's own leaf: its identity keys the compile cache
            axes.append(None)
        else:
            new_leaves.append(stack[type_idx])
            axes.append(0)
    model_v = jax.tree.unflatten(treedef, new_leaves)
    in_axes = jax.tree.unflatten(treedef, axes)
    m, ax, ix = model_v.mjx_model, in_axes.mjx_model, model.index

    def batch(x, axis):
        x = np.asarray(x)
        return x.copy() if axis == 0 else np.broadcast_to(x, (n,) + x.shape).copy()

    new_mass = np.array([TRAILER_TYPES[t].empty_mass for t in rcfg.trailer_types])[type_idx] + payload
    body_mass = batch(m.body_mass, ax.body_mass)
    body_inertia = batch(m.body_inertia, ax.body_inertia)
    body_inertia[:, ix.trailer_body] *= (new_mass / body_mass[:, ix.trailer_body])[:, None]
    body_mass[:, ix.trailer_body] = new_mass

    rig, rax = model_v.rig, in_axes.rig
    cab, rear = list(layout.tractor_cams), list(layout.trailer_cams)
    T_tc = batch(rig.T_tractor_cam, rax.T_tractor_cam)
    T_rc = batch(rig.T_trailer_cam, rax.T_trailer_cam)
    T_tc[:, cab] = T_tc[:, cab] @ noise[:, cab]
    T_rc[:, rear] = T_rc[:, rear] @ noise[:, rear]
    # MJX cameras (MuJoCo orders them by body: the cab's, then the trailer's): cab cameras live in the
    # tractor body (= tractor frame); the rear ones in the trailer body, whose frame sits at the
    # kingpin, L2 ahead of and h5 above the trailer frame.
    L2 = batch(model_v.dims.kingpin_to_axle, in_axes.dims.kingpin_to_axle)
    T_cam = np.concatenate([T_tc[:, cab], T_rc[:, rear]], axis=1)
    cam_pos = T_cam[..., :3, 3].copy()
    cam_pos[:, len(cab):, 0] -= L2[:, None]
    cam_pos[:, len(cab):, 2] -= float(model_v.dims.fifth_wheel_height)
    cam_quat = _mj_quat(T_cam[..., :3, :3] @ np.diag([1.0, -1.0, -1.0]))

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    model_v = model_v.replace(
        mjx_model=m.replace(body_mass=f32(body_mass), body_inertia=f32(body_inertia), cam_pos=f32(cam_pos),
                            cam_quat=f32(cam_quat)),
        rig=rig.replace(T_tractor_cam=f32(T_tc), T_trailer_cam=f32(T_rc)),
        dims=model_v.dims.replace(trailer_mass=f32(new_mass)),
    )
    model_v = jax.tree.map(lambda x, a: x if a is None else jnp.asarray(x), model_v, in_axes,
                           is_leaf=lambda x: x is None)
    in_axes = in_axes.replace(
        mjx_model=ax.replace(body_mass=0, body_inertia=0, cam_pos=0, cam_quat=0),
        rig=rax.replace(T_tractor_cam=0, T_trailer_cam=0),
        dims=in_axes.dims.replace(trailer_mass=0),
    )
    return model_v, in_axes


def take(model_v: TruckModel, in_axes: TruckModel, i: int) -> TruckModel:
    """The i-th truck of a randomized batch as a plain (unbatched) TruckModel."""
    return jax.tree.map(lambda x, a: x if a is None else x[i], model_v, in_axes, is_leaf=lambda x: x is None)
