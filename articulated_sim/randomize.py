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
  * small camera-mount errors (position and rotation) applied to all six mounts, in both the rig
    (the ground truth used by the rollout) and the MJX cameras.

``model_v.cfg`` and ``model_v.mj_model`` stay those of the input model; per-sample dimensions are
in ``model_v.dims`` and per-sample geometry in ``model_v.mjx_model``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from articulated_sim import types
from articulated_sim.truck import TRAILER_TYPE_NAMES, TRAILER_TYPES, TruckModel, make_model
from dcap_jax import geometry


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
            raise ValueError(f"trailer_types must be a non-empty subset of {TRAILER_TYPE_NAMES}, got {self.trailer_types}")
        lo, hi = self.payload_range
        if not 0.0 <= lo <= hi:
            raise ValueError(f"payload_range must satisfy 0 <= lo <= hi, got {self.payload_range}")
        if self.mount_pos_std < 0 or self.mount_rot_std_deg < 0:
            raise ValueError("mount noise standard deviations must be non-negative")


def _mount_noise(key: jax.Array, n: int, pos_std: float, rot_std: float) -> jax.Array:
    """(n, 4, 4) small rigid perturbations, applied on the camera side: T_v_cam @ dT."""
    kp, kr = jax.random.split(key)
    rot = jax.random.normal(kr, (n, 3)) * rot_std
    return geometry.se3(geometry.quat_to_mat(geometry.axis_angle_to_quat(rot)), jax.random.normal(kp, (n, 3)) * pos_std)


def _cam_fields(rig: types.CameraRig, T_body_trailer: jax.Array) -> tuple[jax.Array, jax.Array]:
    """MJX ``cam_pos (6, 3)`` and ``cam_quat (6, 4)`` of a rig (MuJoCo camera = OpenCV @ diag(1,-1,-1))."""
    cab = rig.T_tractor_cam[jnp.array(types.TRACTOR_CAMS)]
    rear = T_body_trailer @ rig.T_trailer_cam[jnp.array(types.TRAILER_CAMS)]
    T = jnp.concatenate([cab, rear])
    R_mj = T[:, :3, :3] @ geometry.MJ_TO_CV
    return T[:, :3, 3], geometry.mat_to_quat(R_mj)


def _batch(x: jax.Array, axis: int | None, n: int) -> jax.Array:
    """x with a leading batch axis of n (broadcast when it is shared)."""
    return x if axis == 0 else jnp.broadcast_to(x, (n,) + jnp.shape(x))


def domain_randomize(model: TruckModel, keys: jax.Array, rcfg: RandomizeConfig = RandomizeConfig()
                     ) -> tuple[TruckModel, TruckModel]:
    """Per-sample truck models for keys ``(N,)``: returns ``(model_v, in_axes)`` for ``jax.vmap``.

    Leaves that vary carry a leading N and in_axes 0; the rest are shared (in_axes None).
    """
    rcfg.validate()
    if keys.ndim != 1:
        raise ValueError(f"keys must be a 1-D batch of typed keys (N,), got shape {keys.shape}")
    n = keys.shape[0]
    variants = [make_model(dataclasses.replace(model.cfg, trailer_type=t)) for t in rcfg.trailer_types]
    leaves, treedef = jax.tree.flatten(model)
    variant_leaves = [jax.tree.leaves(v) for v in variants]
    sub = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
    type_idx = jax.vmap(lambda k: jax.random.randint(k, (), 0, len(variants)))(sub[:, 0])

    # Fields that differ between trailer types are gathered from the type's own compiled model.
    new_leaves, axes = [], []
    for i in range(len(leaves)):
        stack = np.stack([np.asarray(vl[i]) for vl in variant_leaves])
        if all(np.array_equal(np.asarray(leaves[i]), other) for other in stack):
            new_leaves.append(leaves[i])  # the input's own leaf: its identity keys the compile cache
            axes.append(None)
        else:
            new_leaves.append(jnp.asarray(stack)[type_idx])
            axes.append(0)
    model_v = jax.tree.unflatten(treedef, new_leaves)
    in_axes = jax.tree.unflatten(treedef, axes)
    m, ax, ix = model_v.mjx_model, in_axes.mjx_model, model.index

    lo, hi = rcfg.payload_range
    payload = jax.vmap(lambda k: jax.random.uniform(k, (), minval=lo, maxval=hi))(sub[:, 1])
    new_mass = jnp.asarray([TRAILER_TYPES[t].empty_mass for t in rcfg.trailer_types])[type_idx] + payload
    mass0 = _batch(m.body_mass, ax.body_mass, n)
    ratio = new_mass / mass0[:, ix.trailer_body]
    body_mass = mass0.at[:, ix.trailer_body].set(new_mass)
    body_inertia = _batch(m.body_inertia, ax.body_inertia, n).at[:, ix.trailer_body].multiply(ratio[:, None])

    rig, rax = model_v.rig, in_axes.rig
    noise = jax.vmap(lambda k: _mount_noise(k, 6, rcfg.mount_pos_std, np.radians(rcfg.mount_rot_std_deg)))(sub[:, 2])
    cab = jnp.zeros((6, 1, 1), bool).at[jnp.array(types.TRACTOR_CAMS)].set(True)
    T_tc = _batch(rig.T_tractor_cam, rax.T_tractor_cam, n)
    T_rc = _batch(rig.T_trailer_cam, rax.T_trailer_cam, n)
    rig_v = rig.replace(
        T_tractor_cam=jnp.where(cab, T_tc @ noise, T_tc),
        T_trailer_cam=jnp.where(cab, T_rc, T_rc @ noise),
    )
    L2 = _batch(model_v.dims.kingpin_to_axle, in_axes.dims.kingpin_to_axle, n)
    h5 = model_v.dims.fifth_wheel_height
    T_body_trailer = jax.vmap(lambda l: geometry.se3(jnp.eye(3), jnp.stack([-l, 0.0, -h5])))(L2)
    cam_pos, cam_quat = jax.vmap(_cam_fields, in_axes=(types.CameraRig(K=None, T_tractor_cam=0, T_trailer_cam=0,
                                                                        width=rig.width, height=rig.height), 0))(
        rig_v, T_body_trailer)
    model_v = model_v.replace(
        mjx_model=m.replace(body_mass=body_mass, body_inertia=body_inertia, cam_pos=cam_pos, cam_quat=cam_quat),
        rig=rig_v,
        dims=model_v.dims.replace(trailer_mass=new_mass),
    )
    in_axes = in_axes.replace(
        mjx_model=ax.replace(body_mass=0, body_inertia=0, cam_pos=0, cam_quat=0),
        rig=rax.replace(T_tractor_cam=0, T_trailer_cam=0),
        dims=in_axes.dims.replace(trailer_mass=0),
    )
    return model_v, in_axes
