"""Trailer-pose metrics exactly as the paper reports them, and the appendix's scale alignment.

For predicted and ground-truth ``T_front_rear`` (N frames):

* ΔT: mean Euclidean translation error ``mean ‖t̂ - t‖`` (m);
* Δx, Δy, Δz: mean absolute error per axis (m), axes of the CAM_FRONT (OpenCV) frame;
* RRA: mean geodesic angle ``arccos((tr(R̂ᵀR) - 1) / 2)``. The paper prints
  ``arccos(½ tr(R̂ᵀR) - 1)``, a misplaced parenthesis (that expression is undefined for any
  rotation error under 120 degrees). Evaluated as ``atan2(sin, cos)`` of the relative rotation
  in float64, which stays accurate near 0 where arccos loses all precision. Reported in radians
  (the paper's tables) and degrees.

Metrics run on the host in float64 numpy: evaluation is not a hot path, and float32 would blur
the sub-millimetre / sub-milliradian errors that good calibrations reach.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

METRIC_KEYS = ("dT", "dx", "dy", "dz", "rra_rad")
TABLE_COLUMNS = (("dT", "ΔT"), ("dx", "Δx"), ("dy", "Δy"), ("dz", "Δz"), ("rra_rad", "RRA"))
AXES_NOTE = ("Axes: CAM_FRONT's OpenCV frame, so Δx is lateral (right), Δy vertical (down) and Δz "
             "longitudinal (forward); the paper's labels are kept (its Δy reads as lateral, ours is vertical).")
"""The caption every pose table carries (:func:`format_pose_table`)."""


def pose_errors(T_pred, T_gt) -> dict[str, np.ndarray]:
    """Per-frame errors. ``T_pred (N, 4, 4)``, ``T_gt (N, 4, 4)`` -> dict of ``(N,)`` float64 arrays."""
    T_pred = np.asarray(T_pred, np.float64)
    T_gt = np.asarray(T_gt, np.float64)
    if T_pred.shape != T_gt.shape or T_pred.shape[-2:] != (4, 4) or T_pred.ndim != 3:
        raise ValueError(f"T_pred and T_gt must both be (N, 4, 4), got {T_pred.shape} and {T_gt.shape}")
    if not (np.all(np.isfinite(T_pred)) and np.all(np.isfinite(T_gt))):
        raise ValueError("pose_errors got NaN or Inf poses")
    diff = T_pred[:, :3, 3] - T_gt[:, :3, 3]
    R_rel = np.swapaxes(T_pred[:, :3, :3], -1, -2) @ T_gt[:, :3, :3]
    return {
        "dT": np.linalg.norm(diff, axis=-1),
        "dx": np.abs(diff[:, 0]),
        "dy": np.abs(diff[:, 1]),
        "dz": np.abs(diff[:, 2]),
        "rra_rad": _geodesic_angle_np(R_rel),
    }


def _geodesic_angle_np(R: np.ndarray) -> np.ndarray:
    """Angle of rotations ``(N, 3, 3)`` via ``atan2(‖axis·sin‖, cos)``, accurate at 0 and pi."""
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    skew = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    sin = 0.5 * np.linalg.norm(skew, axis=-1)
    return np.arctan2(sin, cos)


def _means(errors: dict[str, np.ndarray], sel: np.ndarray) -> dict[str, float]:
    out = {k: float(np.mean(errors[k][sel])) if sel.any() else float("nan") for k in METRIC_KEYS}
    out["rra_deg"] = float(np.degrees(out["rra_rad"]))
    out["n"] = int(sel.sum())
    return out


def summarize(errors: dict[str, np.ndarray], groups: Sequence | np.ndarray | None = None, valid=None) -> dict:
    """Means over frames: ``{"dT", "dx", "dy", "dz", "rra_rad", "rra_deg", "n"}``.

    ``groups (N,)``: a label per frame (e.g. the scenario name); adds ``"groups": {label: means}``
    in first-appearance order. ``valid (N,)`` bool drops frames (e.g. those :func:`scale_align`
    discards) from every mean.
    """
    n = len(errors["dT"])
    sel = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    if sel.shape != (n,):
        raise ValueError(f"valid must be ({n},), got {sel.shape}")
    out = _means(errors, sel)
    if groups is not None:
        labels = np.asarray(groups)
        if labels.shape != (n,):
            raise ValueError(f"groups must have one label per frame ({n},), got {labels.shape}")
        order = list(dict.fromkeys(labels.tolist()))
        out["groups"] = {str(g): _means(errors, sel & (labels == g)) for g in order}
    return out


def clip_bootstrap_diff(err_a, err_b, clip, num: int = 2000, level: float = 0.9, seed: int = 0) -> dict:
    """How sure a split is that method A's mean error differs from method B's, over its clips.

    ``err_a``, ``err_b (N,)``: per-frame errors of two methods on the same frames (e.g.
    ``pose_errors(...)["dT"]``), ``clip (N,)`` the clip (scene) of each frame. Frames of one clip
    are not independent (one bad start spoils them all), so the paired bootstrap resamples whole
    clips with replacement, ``num`` times, and recomputes the frame-mean difference A - B.
    Returns ``{"diff", "lo", "hi", "clips"}``: the split's difference, the central ``level``
    interval of the resampled ones, the number of clips. An interval that holds 0 means the split
    cannot rank the two.
    """
    a, b = np.asarray(err_a, np.float64), np.asarray(err_b, np.float64)
    labels = np.asarray(clip)
    if not (a.shape == b.shape == labels.shape) or a.ndim != 1:
        raise ValueError(f"err_a, err_b and clip must all be (N,), got {a.shape}, {b.shape} and {labels.shape}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    names, inv = np.unique(labels, return_inverse=True)
    # Per clip: the summed difference and the frame count, so a resample's mean is two dot products.
    d_sum = np.bincount(inv, weights=a - b, minlength=len(names))
    count = np.bincount(inv, minlength=len(names)).astype(np.float64)
    draws = np.random.default_rng(seed).integers(0, len(names), (num, len(names)))
    picks = np.stack([np.bincount(row, minlength=len(names)) for row in draws]).astype(np.float64)
    boot = (picks @ d_sum) / (picks @ count)
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return {"diff": float(d_sum.sum() / count.sum()), "lo": float(lo), "hi": float(hi), "clips": int(len(names))}


CLIP_TIME_EDGES = (0, 1, 3, 6, 12)
"""Frame indices where the buckets of :func:`clip_time_groups` start (10 Hz: 0, 0.1, 0.3, 0.6, 1.2 s)."""


def clip_time_groups(frame_index, edges: Sequence[int] = CLIP_TIME_EDGES) -> np.ndarray:
    """A label per frame for its time since the clip's first frame, ``frame_index (N,)`` ->
    ``(N,)`` str: ``"frame 0"``, ``"frames 1-2"``, ..., ``"frames 12+"`` for the default edges.

    Why: an online calibrator starts every clip cold (no history, the kinematic prior from zero),
    and in clips of a few seconds the first frames can weigh more than everything after them.
    """
    edges = list(edges)
    return np.asarray(clip_time_labels(edges))[np.searchsorted(edges, np.asarray(frame_index), side="right") - 1]


def clip_time_labels(edges: Sequence[int] = CLIP_TIME_EDGES) -> list[str]:
    """The bucket labels of :func:`clip_time_groups`, earliest first."""
    edges = list(edges)
    if not edges or edges[0] != 0 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"edges must start at 0 and increase, got {edges}")
    names = [f"frame {a}" if b - a == 1 else f"frames {a}-{b - 1}" for a, b in zip(edges, edges[1:])]
    return names + [f"frames {edges[-1]}+"]


def format_pose_table(rows: dict[str, dict], digits: int = 3, rra_unit: str = "rad", axes_note: bool = True) -> str:
    """Markdown table in the paper's column order (ΔT, Δx, Δy, Δz, RRA) from ``{name: summary}``,
    followed (``axes_note``) by :data:`AXES_NOTE`, which says which axis is lateral, vertical and
    longitudinal."""
    if rra_unit not in ("rad", "deg"):
        raise ValueError(f"rra_unit must be 'rad' or 'deg', got {rra_unit!r}")
    cols = [(key, f"{label} (m)") for key, label in TABLE_COLUMNS[:-1]] + [(f"rra_{rra_unit}", f"RRA ({rra_unit})")]
    head = ["Method"] + [label for _, label in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * len(cols)) + "|"]
    for name, summary in rows.items():
        missing = [k for k, _ in cols if k not in summary]
        if missing:
            raise ValueError(f"row {name!r} lacks {missing}")
        lines.append("| " + " | ".join([name] + [f"{summary[k]:.{digits}f}" for k, _ in cols]) + " |")
    if axes_note:
        lines += ["", AXES_NOTE]
    return "\n".join(lines)


def scale_align(T_pred_front_cams, T_gt_front_rear, rear_index: int = 0, min_norm_sq: float = 1e-6):
    """Metric-scale alignment of a normalized-scale method (the paper's appendix), per frame.

    ``T_pred_front_cams (N, K, 4, 4)``: predicted poses of the K trailer cameras in the CAM_FRONT
    frame (row ``rear_index`` is CAM_BACK), up to an unknown scale; ``T_gt_front_rear (N, 4, 4)``.

    The appendix fits ``s = t*ᵀt̂ / t̂ᵀt̂`` on the translation of ``T_F→B = T_B⁻¹ T_F`` (in this
    project's notation ``T_rear_front``, the inverse of ``T_front_rear``); the fit is done on that
    direction here. Rotations are kept; every trailer camera's translation is multiplied by s
    (scaling a rigid transform's translation commutes with inverting it, so the scaled
    ``T_front_j`` equal the appendix's scaled ``T_F→j`` inverted). Frames whose ``‖t̂‖²`` is below
    ``min_norm_sq`` are flagged invalid (the appendix discards them) and keep s = 1.

    Returns ``(T_aligned (N, K, 4, 4), s (N,), valid (N,) bool)``. To get world poses as in the
    appendix, left-multiply by the ground-truth ``T_world_front``.
    """
    T_pred = np.asarray(T_pred_front_cams, np.float64)
    T_gt = np.asarray(T_gt_front_rear, np.float64)
    if T_pred.ndim != 4 or T_pred.shape[-2:] != (4, 4) or T_gt.shape != (T_pred.shape[0], 4, 4):
        raise ValueError(f"expected (N, K, 4, 4) and (N, 4, 4), got {T_pred.shape} and {T_gt.shape}")
    if not 0 <= rear_index < T_pred.shape[1]:
        raise ValueError(f"rear_index {rear_index} outside [0, {T_pred.shape[1]})")
    t_hat = _inv_translation(T_pred[:, rear_index])
    t_star = _inv_translation(T_gt)
    norm_sq = np.sum(t_hat * t_hat, axis=-1)
    valid = norm_sq >= min_norm_sq
    s = np.where(valid, np.sum(t_star * t_hat, axis=-1) / np.where(valid, norm_sq, 1.0), 1.0)
    T_aligned = T_pred.copy()
    T_aligned[..., :3, 3] *= s[:, None, None]
    return T_aligned, s, valid


def _inv_translation(T: np.ndarray) -> np.ndarray:
    """Translation of ``inv(T)`` for rigid ``(N, 4, 4)``: ``-Rᵀ t``."""
    return -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])


# ------------------------------------------------------------------------------------------------
# Predicted uncertainty: the 6-D pose error, Laplace regions and their coverage

ERROR6_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz")
"""Components of :func:`pose_error6` (translation in CAM_FRONT axes, rotation vector in CAM_BACK axes)."""


def pose_error6(T_pred, T_gt) -> np.ndarray:
    """``[t_pred - t_gt, log(R_gt^T R_pred)]`` ``(N, 6)`` float64 of ``(N, 4, 4)`` poses: the error whose
    per-component Laplace scales dCAP's uncertainty head predicts: :func:`geometry.pose_error` in
    float64 (the fusion's dCAP residual; :func:`dcap_jax.losses.pose_error6` on pose encodings)."""
    import jax
    import jax.numpy as jnp

    from dcap_jax.stt4at import geometry

    T_pred, T_gt = np.asarray(T_pred, np.float64), np.asarray(T_gt, np.float64)
    if T_pred.shape != T_gt.shape or T_pred.ndim != 3 or T_pred.shape[-2:] != (4, 4):
        raise ValueError(f"T_pred and T_gt must both be (N, 4, 4), got {T_pred.shape} and {T_gt.shape}")
    with jax.enable_x64(True):
        return np.asarray(geometry.pose_error(jnp.asarray(T_pred), jnp.asarray(T_gt)))


def laplace_radius(scale, level: float) -> np.ndarray:
    """Half-width of the central ``level`` interval of a Laplace(0, ``scale``): ``-scale log(1 - level)``."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    return -np.asarray(scale, np.float64) * np.log1p(-level)


def laplace_norm_radius(scale, level, samples: int = 4096, seed: int = 0) -> np.ndarray:
    """Radius ``r (N,)`` with ``P(‖e‖ <= r) = level`` for ``e`` of independent Laplace components of
    scales ``scale (N, k)``; ``level`` a float, or a sequence of L levels for ``(L, N)``. No closed
    form: Monte Carlo with one fixed set of standard Laplace draws for every frame (the radius is
    then a smooth, monotone function of the scales)."""
    scale = np.asarray(scale, np.float64)
    u = np.random.default_rng(seed).laplace(size=(samples, scale.shape[-1]))
    norms = np.linalg.norm(scale[:, None, :] * u[None], axis=-1)  # (N, samples)
    return np.quantile(norms, level, axis=-1)


def fit_temperature(error, scale) -> float:
    """The one factor ``tau`` on every predicted scale that minimises the Laplace NLL of ``error``:
    ``tau = mean(|e| / b)`` (closed form). ``error`` and ``scale`` of equal shape. Fit it on
    validation frames only."""
    error, scale = np.asarray(error, np.float64), np.asarray(scale, np.float64)
    if error.shape != scale.shape:
        raise ValueError(f"error and scale must have one shape, got {error.shape} and {scale.shape}")
    return float(np.mean(np.abs(error) / scale))


def _region_scores(error: np.ndarray, scale: np.ndarray, level: float) -> dict[str, np.ndarray]:
    """Per frame, how far out each region of :func:`laplace_coverage` at ``level`` would have to be
    grown to hold its error: ``|e_i| / radius_i`` per component, ``‖e‖ / radius`` for the norms."""
    out = {name: np.abs(error[:, i]) / laplace_radius(scale[:, i], level) for i, name in enumerate(ERROR6_NAMES)}
    for name, sl in (("t_norm", slice(0, 3)), ("r_norm", slice(3, 6))):
        out[name] = np.linalg.norm(error[:, sl], axis=-1) / laplace_norm_radius(scale[:, sl], level)
    return out


def level_temperatures(error, scale, levels: Sequence[float] = (0.68, 0.95)) -> dict[str, dict[float, float]]:
    """``{region name: {level: tau}}``: per region of :func:`laplace_coverage` and per level, the
    factor on its radius that holds ``level`` of these frames' errors (split conformal: the
    ``ceil((n + 1) level) / n`` quantile of :func:`_region_scores`, so exchangeable new frames fall
    inside at least ``level`` of the time). One temperature (:func:`fit_temperature`) matches the
    Laplace scale; a network's errors have heavier tails than its Laplace, so its 95 % region
    needs more than its 68 % one. Fit on validation frames only. ``error``, ``scale`` ``(N, 6)``."""
    error, scale = np.asarray(error, np.float64), np.asarray(scale, np.float64)
    if error.ndim != 2 or error.shape[1] != 6 or scale.shape != error.shape or len(error) == 0:
        raise ValueError(f"error and scale must both be (N, 6) with N > 0, got {error.shape} and {scale.shape}")
    n = len(error)
    out: dict[str, dict[float, float]] = {}
    for p in levels:
        k = min(int(np.ceil((n + 1) * p)), n)
        for name, sc in _region_scores(error, scale, p).items():
            out.setdefault(name, {})[p] = float(np.sort(sc)[k - 1])
    return out


def laplace_coverage(error, scale, levels: Sequence[float] = (0.68, 0.95),
                     temperatures: dict[str, dict[float, float]] | None = None) -> dict[str, dict[str, float]]:
    """Share of frames inside the predicted regions, per component and for the translation and
    rotation norms. ``error (N, 6)`` (:func:`pose_error6`), ``scale (N, 6)`` Laplace scales.

    Component ``i``: ``|e_i| <= laplace_radius(b_i, p)`` (the central interval). ``t_norm`` /
    ``r_norm``: ``‖e_t‖ <= laplace_norm_radius(b_t, p)``, the ball holding ``p`` of the predicted
    3-D distribution. Returns ``{name: {"in68": share, "in95": share, "mean_scale": mean b}}``
    (norms: mean radius of the first level). ``temperatures`` (:func:`level_temperatures`) grows
    each region's radius by its own factor per level.
    """
    error, scale = np.asarray(error, np.float64), np.asarray(scale, np.float64)
    if error.ndim != 2 or error.shape[1] != 6 or scale.shape != error.shape:
        raise ValueError(f"error and scale must both be (N, 6), got {error.shape} and {scale.shape}")
    def tau(name, p):
        return 1.0 if temperatures is None else temperatures[name][p]

    out = {}
    for i, name in enumerate(ERROR6_NAMES):
        out[name] = {f"in{round(100 * p)}": float(np.mean(np.abs(error[:, i])
                                                          <= tau(name, p) * laplace_radius(scale[:, i], p)))
                     for p in levels}
        out[name]["mean_scale"] = float(np.mean(scale[:, i]))
    for name, sl in (("t_norm", slice(0, 3)), ("r_norm", slice(3, 6))):
        norm = np.linalg.norm(error[:, sl], axis=-1)
        radii = dict(zip(levels, laplace_norm_radius(scale[:, sl], list(levels))))
        out[name] = {f"in{round(100 * p)}": float(np.mean(norm <= tau(name, p) * radii[p])) for p in levels}
        out[name]["mean_scale"] = float(np.mean(tau(name, levels[0]) * radii[levels[0]]))
    return out
