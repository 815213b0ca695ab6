"""Per-frame truck inputs of dCAP's hitch head and kinematic prior, read from an exported benchmark.

* ``arms (N, 2, 4, 4)``: ``[T_front_kingpin, T_kingpin_rear]`` of each frame's truck
  (:func:`dcap_jax.baselines.hitch.lever_arms`), from the geometry of its trailer type measured
  once on the *training* scenes (:func:`dcap_jax.baselines.runner.workshop_geometry`), as a
  workshop measures a truck once; val and test scenes contribute nothing to it.
* ``kin (N, 2)``: (beta_kin, sensitivity) of :func:`dcap_jax.baselines.hitch.kinematic_prior`
  over the ego motion from the clip's first frame, starting at zero articulation (the clip's true
  start is unknown to a vision-only calibrator). The streaming calibrator computes the same state
  online with the same step.

Ego-motion source: the export's ``ego_pose`` differences (``FrameIndex.prev_ego_motion``), the
motion dCAP's CTA receives; both must come from the same source.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dcap_jax.baselines import hitch

KINEMATIC_STARTS = ("zero", "trailer_vo", "trailer_vo_cue", "lead_in")
"""``"trailer_vo_cue"``: the trailer cameras' cue with the axle's travel along its own articulation
(:func:`dcap_jax.baselines.runner.measure_trailer_vo` ``travel="cue"``); batch only for now: the
streaming cue measures with the kinematics' travel. ``"lead_in"``: the GNSS-free hitch kinematics
started before the clip, over the export's CAN bus lead-in
(:func:`dcap_jax.baselines.runner.lead_in_articulation`; no image, no GNSS)."""


_kinematic_prior_jit = jax.jit(hitch.kinematic_prior)
"""Compiled once per clip length: eager, its scan compiled on every call (168 calls, 22 s on 2
cores, for make train's two sources)."""


def cue_travel(kinematic_start: str) -> str | None:
    """The ``travel`` of :func:`dcap_jax.baselines.runner.measure_trailer_vo` a kinematic start
    reads the trailer cameras with, or None where it reads none (``"zero"``)."""
    return {"trailer_vo": "kinematics", "trailer_vo_cue": "cue"}.get(kinematic_start)


def truck_inputs(root: str, index, geometry_split: str = "train", known_types=(),
                 kinematic_start: str = "zero") -> dict[str, np.ndarray]:
    """``{"arms": (N, 2, 4, 4), "kin": (N, 2)}`` float32 for every frame of ``index`` (a FrameIndex).

    ``known_types`` (empty: all): measure only these trailer types; a scene of another type (one
    held out of training) gets the geometry of the known type nearest in nominal length
    (:func:`dcap_jax.baselines.runner.nearest_trailer_type`). Without it, raises ValueError naming a
    trailer type that no scene of ``geometry_split`` has.

    ``kinematic_start="trailer_vo"``: ``kin``'s articulation is the trailer cameras' online
    estimate instead (:func:`dcap_jax.baselines.runner.trailer_vo_articulation`, the hitch model
    from the odometry and the start the cameras' yaw implies); the sensitivity stays that of the
    ego motion. ``"lead_in"``: the hitch model from the odometry, started before the clip
    (:func:`dcap_jax.baselines.runner.lead_in_articulation`), the sensitivity again the ego
    motion's.
    """
    if kinematic_start not in KINEMATIC_STARTS:
        raise ValueError(f"kinematic_start must be one of {KINEMATIC_STARTS}, got {kinematic_start!r}")
    # Small per-scene arrays: on an accelerator every eager op and compile costs more than on the
    # host (the GPU runs' untraced start-up of several minutes, session 14).
    with jax.default_device(jax.devices("cpu")[0]):
        return _truck_inputs(root, index, geometry_split, known_types, kinematic_start)


def _truck_inputs(root, index, geometry_split, known_types, kinematic_start) -> dict[str, np.ndarray]:
    from dcap_jax.baselines import runner

    geoms = runner.workshop_geometry(root, geometry_split)
    types = runner.scene_trailer_types(root)
    if known_types:
        geoms = {t: g for t, g in geoms.items() if t in known_types}
        types = {n: runner.nearest_trailer_type(t, geoms) for n, t in types.items()}
    travel = cue_travel(kinematic_start)
    beta_vo = runner.trailer_vo_articulation(root, travel=travel) if travel else None
    if kinematic_start == "lead_in":
        beta_vo = runner.lead_in_articulation(root)
    n = len(index)
    arms = np.zeros((n, 2, 4, 4), np.float32)
    kin = np.zeros((n, 2), np.float32)
    for si, name in enumerate(index.scene_names):
        rows = np.flatnonzero(index.scene_index == si)
        if rows.size == 0:
            continue
        tt = types[name]
        if tt not in geoms:
            raise ValueError(f"{root}: scene {name} has trailer type {tt!r}, which no '{geometry_split}' scene has; "
                             f"its lever arms cannot be measured (measured: {sorted(geoms)})")
        g = geoms[tt]
        order = rows[np.argsort(index.frame_index[rows])]
        arms[order] = np.asarray(hitch.lever_arms(g))
        ego = jnp.asarray(index.prev_ego_motion[order], jnp.float32)
        kin[order] = np.asarray(_kinematic_prior_jit(ego, g.hitch_offset, g.trailer_wheelbase))
        if beta_vo is not None:
            kin[order, 0] = beta_vo[name]
    return {"arms": arms, "kin": kin}
