"""The trailer's yaw seen by its own cameras, and the start articulation it implies.

A vision-only calibrator lacks one number per clip, the articulation at its first frame: from the
true start, the GNSS-free hitch kinematics are at 0.036 m on the test towns, from the best guess
the odometry alone allows 0.324 m (``docs/results.md``, table ``kinematic_start_default``). The
trailer's cameras measure it. Between two frames a camera on the trailer turns with the trailer,
by the tractor's yaw change minus the articulation change; the articulation change over a clip
depends on its start through the hitch model, since the trailer forgets its start only over about
``L2`` of travel (:func:`dcap_jax.baselines.hitch.kinematic_prior_step`'s sensitivity). So a clip's
trailer yaw increments pin down its start (:func:`dcap_jax.baselines.hitch.start_from_trailer_yaw`).

Here the increments come from two-view geometry of consecutive frames of each trailer camera:
SIFT matches (OpenCV, the field's tool for them), then the yaw under the trailer's wheel
constraint (:func:`nonholonomic_yaw`, the default): the trailer axle follows a circular arc, so
the camera's translation follows from the yaw, its travel and the camera's mount (measured on
training scenes), and one degree of freedom is searched. The essential matrix (OpenCV's USAC and
``recoverPose``, ``method="usac_accurate"``) leaves the translation free, and behind a trailer,
looking along the motion at a near-planar, distant scene, it trades sideways translation for
rotation: on turns it found 0.84 (train) and 0.93 (val) of the trailer's yaw, 0.58 in the open
test towns, with an RMS increment error of 2.05 mrad on val against 0.97 mrad under the wheel
constraint (``docs/results.md``, table ``trailer_vo_variants_default_val``). A whole-image shift
(phase correlation) separates neither: behind a moving trailer the receding scene shifts one-sided
content by pixels per frame, more than the rotation of a gentle curve.

Per frame the median over the trailer's cameras is kept: one camera staring at a blank wall or
misled by the trailer's own shadow is outvoted by the other two.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from dcap_jax.baselines import hitch

try:
    import cv2
except ImportError:  # pragma: no cover - opencv-python-headless is a dependency of the package
    cv2 = None


_METHODS = {"ransac": "RANSAC", "usac_accurate": "USAC_ACCURATE", "planar": None, "nonholonomic": None}
METHODS = tuple(_METHODS)
"""The two-view estimators :class:`VOConfig` takes (OpenCV's flag per essential-matrix method)."""


@dataclasses.dataclass(frozen=True)
class VOConfig:
    """Two-view settings. Images are upsampled before SIFT: at 224 x 128 too few keypoints survive."""

    upsample: int = 2
    max_features: int = 2000
    contrast_threshold: float = 0.01
    ratio: float = 0.8  # Lowe's ratio test
    min_matches: int = 12
    ransac_px: float = 0.5  # RANSAC threshold on the essential matrix, pixels of the original image
    ransac_prob: float = 0.999
    # OpenCV's robust estimator of the essential matrix: "usac_accurate" (graph-cut RANSAC with
    # local optimization) or "ransac" (the classic 5-point RANSAC, no refinement on the inliers);
    # or "planar" (:func:`planar_yaw`: yaw and heading of a planar motion, 2 degrees of freedom), or
    # "nonholonomic" (:func:`nonholonomic_yaw`: the yaw alone, the translation following from it and the
    # trailer axle's travel, 1 degree of freedom).
    method: str = "nonholonomic"
    planar_max_yaw: float = 0.15  # rad per frame searched by "planar"
    planar_max_heading: float = 0.3  # rad: the translation's direction off the body's x axis
    # Keep only matches this many pixels above the principal point's row in both views (None: all):
    # the level rear cameras' ground, lane lines included, lies below it.
    above_horizon_px: float | None = None

    def validate(self) -> None:
        if self.upsample < 1 or self.max_features < 8 or self.min_matches < 5:
            raise ValueError(f"VOConfig: upsample >= 1, max_features >= 8 and min_matches >= 5 required, got {self}")
        if self.method not in _METHODS:
            raise ValueError(f"VOConfig.method must be one of {sorted(_METHODS)}, got {self.method!r}")
        if not 0.0 < self.ratio < 1.0 or self.ransac_px <= 0.0 or not 0.0 < self.ransac_prob < 1.0:
            raise ValueError(f"VOConfig: ratio and ransac_prob in (0, 1) and ransac_px > 0 required, got {self}")


def _require_cv2() -> None:
    if cv2 is None:
        raise ImportError("trailer_vo needs OpenCV: pip install opencv-python-headless (a dependency of dcap-jax)")


def keypoints(image: np.ndarray, cfg: VOConfig = VOConfig()) -> tuple[np.ndarray, np.ndarray | None]:
    """SIFT keypoints of one grayscale ``(H, W)`` uint8 image: ``(K, 2)`` pixel positions in the
    original image and ``(K, 128)`` descriptors (None when there are none)."""
    _require_cv2()
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"keypoints expects a grayscale (H, W) uint8 image, got {image.shape} {image.dtype}")
    up = cv2.resize(image, None, fx=cfg.upsample, fy=cfg.upsample, interpolation=cv2.INTER_CUBIC) \
        if cfg.upsample > 1 else image
    sift = cv2.SIFT_create(nfeatures=cfg.max_features, contrastThreshold=cfg.contrast_threshold)
    kp, desc = sift.detectAndCompute(up, None)
    return np.float64([k.pt for k in kp]).reshape(-1, 2) / cfg.upsample, desc


def _matches(feats_a, feats_b, cfg: VOConfig, K: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Ratio-tested SIFT matches ``(M, 2)`` pixels in a and b (with ``cfg.above_horizon_px``, only
    those above ``K``'s principal row), or None when too few."""
    (pa, da), (pb, db) = feats_a, feats_b
    if da is None or db is None or len(pa) < cfg.min_matches or len(pb) < cfg.min_matches:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < cfg.ratio * n.distance]
    A, B = pa[[m.queryIdx for m in good]].reshape(-1, 2), pb[[m.trainIdx for m in good]].reshape(-1, 2)
    if cfg.above_horizon_px is not None:
        keep = (A[:, 1] < K[1, 2] - cfg.above_horizon_px) & (B[:, 1] < K[1, 2] - cfg.above_horizon_px)
        A, B = A[keep], B[keep]
    if len(A) < cfg.min_matches:
        return None
    return A, B


def relative_rotation(feats_a, feats_b, K: np.ndarray, cfg: VOConfig = VOConfig(method="usac_accurate")
                      ) -> tuple[np.ndarray, int]:
    """Rotation of the camera from view a to view b, as a rotation vector ``(3,)`` in camera a's
    frame (OpenCV axes), and the number of inlier matches; NaNs and 0 when the two views do not
    match well enough. ``feats_*``: :func:`keypoints` of each view; ``K (3, 3)``.

    Its weakness behind a trailer: on turns the median of the three cameras finds only 0.84 of the
    trailer's true yaw per frame on training clips, 0.58 in the open test towns (2026-12-24). The
    five free degrees of freedom trade the yaw for a sideways translation where the scene is
    near-planar and distant; matches above the horizon only (``VOConfig.above_horizon_px``) give
    CAM_BACK 0.96 of the test yaw but are sparse and noisy. :func:`nonholonomic_yaw` ties the
    translation to the yaw and is the default (``docs/results.md``, table
    ``trailer_vo_variants_default_val``).
    """
    _require_cv2()
    if cfg.method in ("planar", "nonholonomic"):
        raise ValueError(f"relative_rotation estimates the essential matrix; method {cfg.method!r} is "
                         f"{cfg.method}_yaw")
    fail = np.full(3, np.nan), 0
    m = _matches(feats_a, feats_b, cfg, K)
    if m is None:
        return fail
    A, B = m
    try:
        E, inliers = cv2.findEssentialMat(A, B, K, method=getattr(cv2, _METHODS[cfg.method]), prob=cfg.ransac_prob,
                                          threshold=cfg.ransac_px)
        if E is None:
            return fail
        n, R, _, _ = cv2.recoverPose(E[:3], A, B, K, mask=inliers)
    except cv2.error:  # degenerate sets (e.g. all matches on a plane through the centre) raise
        return fail
    if n < cfg.min_matches:
        return fail
    # x_b = R x_a: camera b's orientation in camera a's frame is R^T.
    return cv2.Rodrigues(R.T)[0][:, 0], int(n)


def _rz(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(theta), np.ones_like(theta)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _normals(fa: np.ndarray, fb: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``f_a x R_z(theta) f_b`` ``(K, N, 3)`` for unit bearings ``(N, 3)`` and yaws ``theta (K,)``: the
    normal of each match's epipolar plane, which the translation must lie in."""
    return np.cross(fa[None], np.einsum("kij,nj->kni", _rz(theta), fb))


def _planar_cost(fa: np.ndarray, fb: np.ndarray, theta: np.ndarray, alpha: np.ndarray, thr: float) -> np.ndarray:
    """MSAC cost ``(len(theta), len(alpha))`` of the planar motions: yaw ``theta``, translation
    ``(cos alpha, sin alpha, 0)``. Coplanarity of ``f_a``, ``R f_b`` and ``t``: the residual is
    ``t . (f_a x R f_b)`` (unit bearings: about the epipolar angle), truncated at ``thr``."""
    n = _normals(fa, fb, theta)
    r = n[..., 0, None] * np.cos(alpha) + n[..., 1, None] * np.sin(alpha)  # (K, N, A)
    return np.minimum(r**2, thr**2).sum(1)


def _bearings(px: np.ndarray, K: np.ndarray, R_body_cam: np.ndarray) -> np.ndarray:
    """Unit bearings ``(N, 3)`` in the body frame of pixels ``(N, 2)``."""
    f = np.c_[px, np.ones(len(px))] @ np.linalg.inv(np.asarray(K, np.float64)).T @ np.asarray(R_body_cam, np.float64).T
    return f / np.linalg.norm(f, axis=1, keepdims=True)


def _grid_yaw(cost, max_yaw: float) -> float:
    """The yaw minimizing ``cost(theta (K,)) -> (K,)``: a coarse grid over ``+-max_yaw``, a fine one
    around its best, refined by a parabola through the fine grid's best three costs."""
    coarse = np.arange(-max_yaw, max_yaw + 1e-9, 0.005)
    best = coarse[np.argmin(cost(coarse))]
    fine = best + np.arange(-0.006, 0.006 + 1e-9, 0.00025)
    c = cost(fine)
    k = int(np.clip(np.argmin(c), 1, len(fine) - 2))
    c0, c1, c2 = c[k - 1 : k + 2]
    denom = c0 - 2.0 * c1 + c2
    return float(fine[k] + (0.5 * (fine[1] - fine[0]) * (c0 - c2) / denom if denom > 0 else 0.0))


def planar_yaw(feats_a, feats_b, K: np.ndarray, R_body_cam: np.ndarray, cfg: VOConfig = VOConfig()
               ) -> tuple[float, int]:
    """Yaw of the body from view a to view b under planar motion, and the number of inlier matches
    (NaN and 0 when the views do not match). ``feats_*``: :func:`keypoints`; ``K (3, 3)``;
    ``R_body_cam (3, 3)`` the mount (body z up).

    The body turns about its z axis by ``theta`` and moves in its xy plane along ``alpha``: two
    degrees of freedom, where the essential matrix has five, and a pure rotation (standing still)
    stays determined. Searched on a grid (:func:`_grid_yaw`) with the MSAC cost of
    :func:`_planar_cost` at ``ransac_px``, the heading within ``planar_max_heading`` of the body's
    x axis either way.

    Tried against the shortfall of the essential matrix on turns (``python -m
    experiments.trailer_vo_gain --method planar``, 2026-12-22): the median of the three cameras
    saw 0.85 of the true yaw on val's turning frames against USAC's 0.94 (train 0.90 against
    0.87), so it is not the default; the test towns' shortfall stays (0.53 against 0.58), hence
    not a rotation-translation trade of the five-point estimate alone: the free heading still
    absorbs part of the rotation (:func:`nonholonomic_yaw` ties it to the yaw).
    """
    fail = float("nan"), 0
    m = _matches(feats_a, feats_b, cfg, K)
    if m is None:
        return fail
    fa, fb = _bearings(m[0], K, R_body_cam), _bearings(m[1], K, R_body_cam)
    thr = cfg.ransac_px / float(K[0, 0])
    h = cfg.planar_max_heading
    alpha = np.concatenate([np.linspace(-h, h, 31), np.pi + np.linspace(-h, h, 31)])
    theta = _grid_yaw(lambda th: _planar_cost(fa, fb, th, alpha, thr).min(1), cfg.planar_max_yaw)
    a_best = alpha[np.argmin(_planar_cost(fa, fb, np.array([theta]), alpha, thr)[0])]
    n = _normals(fa, fb, np.array([theta]))[0]
    n_in = int(np.sum(np.abs(n[:, 0] * np.cos(a_best) + n[:, 1] * np.sin(a_best)) < thr))
    return (theta, n_in) if n_in >= cfg.min_matches else fail


def arc_displacement(theta: np.ndarray, travel: float, cam_in_body: np.ndarray) -> np.ndarray:
    """Displacement ``(K, 3)`` m, in the body frame of the first view, of a camera at ``cam_in_body
    (3,)`` when its body turns by ``theta (K,)`` while its non-holonomic point (the origin, an axle's
    centre) travels ``travel`` m along a circular arc: the chord ``travel (cos theta/2, sin theta/2,
    0)`` plus the camera's lever arm swung by the turn, ``(R_z(theta) - I) o``."""
    theta = np.asarray(theta, np.float64)
    o = np.asarray(cam_in_body, np.float64)
    c, s_ = np.cos(theta), np.sin(theta)
    return np.stack([travel * np.cos(theta / 2) + (c - 1.0) * o[0] - s_ * o[1],
                     travel * np.sin(theta / 2) + s_ * o[0] + (c - 1.0) * o[1], np.zeros_like(theta)], -1)


def _arc_residuals(fa, fb, theta: np.ndarray, travel: float, o: np.ndarray) -> np.ndarray:
    """Epipolar residuals ``(K, N)`` (about the angle, rad) of the arc motions
    :func:`arc_displacement`: ``t . (f_a x R f_b)`` as in :func:`_planar_cost`; where the camera does
    not move (standing still) the epipolar plane is undefined and the residual is the pure
    rotation's ``|f_a x R f_b|``."""
    d = arc_displacement(theta, travel, o)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    n = _normals(fa, fb, theta)
    moving = norm > 1e-6
    return np.where(moving, np.abs(np.einsum("kni,ki->kn", n, d / np.where(moving, norm, 1.0))),
                    np.linalg.norm(n, axis=-1))


def nonholonomic_yaw(feats_a, feats_b, K: np.ndarray, T_body_cam: np.ndarray, travel: float,
                     cfg: VOConfig = VOConfig()) -> tuple[float, int]:
    """Yaw of a wheeled body from view a to view b, its translation tied to the yaw by the wheels,
    and the number of inlier matches (NaN and 0 when the views do not match). ``feats_*``:
    :func:`keypoints`; ``K (3, 3)``; ``T_body_cam (4, 4)`` the camera's mount in a body frame whose
    origin is the non-holonomic point (the trailer frame: the trailer axle's centre on the ground, z
    up); ``travel`` the distance that point covers between the views (m; negative reversing).

    The trailer's axle cannot slip sideways, so between two frames it follows a circular arc and
    the camera's translation is fixed by the yaw (:func:`arc_displacement`): one degree of freedom,
    Scaramuzza's 1-point constraint for on-road vehicles (ICRA 2009) with the camera off the axle.
    Behind a trailer the cameras look along the motion at a near-planar, distant scene, where a
    free translation trades sideways motion for rotation: the essential matrix (5 degrees of
    freedom) and the free heading of :func:`planar_yaw` give up part of the yaw there. The travel
    is the trailer axle's (:func:`dcap_jax.baselines.runner.trailer_axle_travel`: on a U-turn about
    half the tractor's); a 10 % error in it tilts the translation by under 0.02 rad for a camera
    3 m behind the axle. The yaw is searched on :func:`_grid_yaw` with the MSAC cost of
    :func:`_arc_residuals` at ``ransac_px``.
    """
    fail = float("nan"), 0
    terms = _arc_terms(feats_a, feats_b, K, T_body_cam, cfg)
    if terms is None:
        return fail
    fa, fb, o, thr = terms
    theta = _grid_yaw(lambda th: np.minimum(_arc_residuals(fa, fb, th, travel, o) ** 2, thr**2).sum(1),
                      cfg.planar_max_yaw)
    n_in = int(np.sum(_arc_residuals(fa, fb, np.array([theta]), travel, o)[0] < thr))
    return (theta, n_in) if n_in >= cfg.min_matches else fail


def _arc_terms(feats_a, feats_b, K: np.ndarray, T_body_cam: np.ndarray, cfg: VOConfig):
    """One camera's matches for the wheel constraint: unit bearings ``(N, 3)`` of view a and b in
    the body frame, the camera's position ``(3,)`` in it and the MSAC threshold (rad); None when
    the views do not match."""
    m = _matches(feats_a, feats_b, cfg, K)
    if m is None:
        return None
    T_body_cam = np.asarray(T_body_cam, np.float64)
    R = T_body_cam[:3, :3]
    return _bearings(m[0], K, R), _bearings(m[1], K, R), T_body_cam[:3, 3], cfg.ransac_px / float(K[0, 0])


def rig_nonholonomic_yaw(feats_a, feats_b, K: np.ndarray, T_body_cam: np.ndarray, travel: float,
                         cfg: VOConfig = VOConfig()) -> tuple[float, int]:
    """The yaw of :func:`nonholonomic_yaw` from every camera's matches at once: one body carries
    the cameras rigidly, so one yaw (and the arc it fixes) must explain all of them. ``feats_*``:
    per camera the :func:`keypoints` of view a and b (None where a camera has none); ``K (C, 3,
    3)``, ``T_body_cam (C, 4, 4)``. The MSAC costs are summed with each camera's residuals in units
    of its own threshold: a camera with few or noisy matches counts by its matches, not as one vote
    of three as in the median of per-camera yaws. Returns the yaw and the inlier count
    over all cameras (NaN and 0 when no camera matched).

    Tried against the median of :func:`nonholonomic_yaw` per camera (``python -m
    experiments.trailer_vo_pooled``, 2026-12-25): the increments' RMS error falls on three of the
    four val splits, yet the cue's ΔT moves by 1 % or less: its error is in the start, not in the
    increments. Not the default.
    """
    K, T_body_cam = np.asarray(K, np.float64), np.asarray(T_body_cam, np.float64)
    terms = [t for c in range(len(K)) if feats_a[c] is not None and feats_b[c] is not None
             for t in (_arc_terms(feats_a[c], feats_b[c], K[c], T_body_cam[c], cfg),) if t is not None]
    if not terms:
        return float("nan"), 0

    def cost(theta):
        return sum(np.minimum((_arc_residuals(fa, fb, theta, travel, o) / thr) ** 2, 1.0).sum(1)
                   for fa, fb, o, thr in terms)

    theta = _grid_yaw(cost, cfg.planar_max_yaw)
    n_in = sum(int(np.sum(_arc_residuals(fa, fb, np.array([theta]), travel, o)[0] < thr)) for fa, fb, o, thr in terms)
    return (theta, n_in) if n_in >= cfg.min_matches else (float("nan"), 0)


def camera_yaw_increments(images: list[np.ndarray] | tuple, K: np.ndarray, T_body_cam: np.ndarray,
                          cfg: VOConfig = VOConfig(), travel: np.ndarray | None = None) -> np.ndarray:
    """Yaw of the body carrying a camera from each frame to the next: ``(T - 1,)`` rad, NaN where
    the two frames did not match. ``images``: T grayscale uint8 frames of one camera; ``K (3, 3)``;
    ``T_body_cam (4, 4)`` the camera's rigid mount in a body frame whose z axis is up (for
    "nonholonomic", whose origin is the axle's centre); ``travel (T - 1,)`` m the body's axle
    covers between frames (needed by "nonholonomic" alone)."""
    K, T_body_cam = np.asarray(K, np.float64), np.asarray(T_body_cam, np.float64)
    if K.shape != (3, 3) or T_body_cam.shape != (4, 4):
        raise ValueError(f"camera_yaw_increments: K must be (3, 3) and T_body_cam (4, 4), got {K.shape} and "
                         f"{T_body_cam.shape}")
    n = max(len(images) - 1, 0)
    if cfg.method == "nonholonomic" and (travel is None or np.shape(travel) != (n,)):
        raise ValueError(f"camera_yaw_increments: method 'nonholonomic' needs travel ({n},) m between frames, got "
                         f"{None if travel is None else np.shape(travel)}")
    feats = [keypoints(im, cfg) for im in images]
    return np.array([_body_yaw(feats[i], feats[i + 1], K, T_body_cam, cfg, None if travel is None else float(travel[i]))
                     for i in range(n)], np.float64).reshape(n)


def _body_yaw(feats_a, feats_b, K: np.ndarray, T_body_cam: np.ndarray, cfg: VOConfig, travel: float | None) -> float:
    """The body's yaw from view a to view b by ``cfg.method`` (NaN: the views did not match)."""
    if cfg.method == "planar":
        return planar_yaw(feats_a, feats_b, K, T_body_cam[:3, :3], cfg)[0]
    if cfg.method == "nonholonomic":
        return nonholonomic_yaw(feats_a, feats_b, K, T_body_cam, travel, cfg)[0]
    rv, _ = relative_rotation(feats_a, feats_b, K, cfg)
    return float((T_body_cam[:3, :3] @ rv)[2])


def trailer_yaw_increments(per_camera: np.ndarray) -> np.ndarray:
    """The trailer's yaw increments from its cameras' ``(C, T - 1)``: the median over cameras that
    measured each step (NaN where none did). ``-> (T - 1,)``."""
    per_camera = np.asarray(per_camera, np.float64)
    if per_camera.ndim != 2:
        raise ValueError(f"trailer_yaw_increments expects (C, T - 1), got {per_camera.shape}")
    out = np.full(per_camera.shape[1], np.nan)
    have = np.isfinite(per_camera).any(0)
    out[have] = np.nanmedian(per_camera[:, have], axis=0)
    return out


def read_gray(path: str) -> np.ndarray:
    """One exported JPEG as a grayscale ``(H, W)`` uint8 array."""
    _require_cv2()
    image = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"cannot read image {path}")
    return image


def scene_camera_increments(image_paths: np.ndarray, K: np.ndarray, T_body_cam: np.ndarray,
                            cfg: VOConfig = VOConfig(), workers: int | None = None,
                            travel: np.ndarray | None = None) -> np.ndarray:
    """:func:`camera_yaw_increments` of each camera of one scene, in threads (OpenCV releases the GIL).

    ``image_paths (T, C)`` JPEG paths, ``K (C, 3, 3)``, ``T_body_cam (C, 4, 4)``, ``travel (T - 1,)``
    (for "nonholonomic") -> ``(C, T - 1)``.
    """
    cfg.validate()
    image_paths = np.asarray(image_paths, dtype=object)
    C = image_paths.shape[-1]
    if image_paths.ndim != 2 or np.shape(K)[0] != C or np.shape(T_body_cam) != (C, 4, 4):
        raise ValueError(f"scene_camera_increments: image_paths (T, C), K (C, 3, 3) and T_body_cam (C, 4, 4) must "
                         f"agree, got {image_paths.shape}, {np.shape(K)} and {np.shape(T_body_cam)}")

    def one(c):
        return camera_yaw_increments([read_gray(p) for p in image_paths[:, c]], K[c], T_body_cam[c], cfg, travel)

    with concurrent.futures.ThreadPoolExecutor(max_workers=workers or min(C, os.cpu_count() or 1)) as pool:
        return np.stack(list(pool.map(one, range(C))))


# ------------------------------------------------------------------------------------------------
# What the training clips fit, and the cue online


@dataclasses.dataclass(frozen=True)
class TrailerVOFit:
    """What :func:`dcap_jax.baselines.runner.fit_trailer_vo` fits on the training clips for the
    start fit: the start prior (``shrink`` times the steady state, with the spread of the true
    starts around it) and the spread of the measured yaw increments around those the hitch model
    gives from the true start."""

    shrink: float
    prior_std: float  # rad
    meas_std: float  # rad per frame: one robust spread for every increment (the fused filter's)
    # The per-frame spread :func:`increment_std` gives the start fit: sqrt(floor^2 + (gain x the
    # three cameras' range)^2); gain 0 keeps meas_std for every frame.
    spread_floor: float = 0.0  # rad per frame
    spread_gain: float = 0.0


def camera_range(per_camera: np.ndarray) -> np.ndarray:
    """``(T - 1,)``: the range (max - min) of the cameras' increments ``(C, T - 1)`` at each step, 0
    where fewer than two measured."""
    per_camera = np.asarray(per_camera, np.float64)
    two = np.isfinite(per_camera).sum(0) >= 2
    # Steps with fewer than two cameras are zeroed first: no all-NaN column reaches nanmax.
    p = np.where(two, per_camera, 0.0)
    return np.where(two, np.nanmax(p, 0) - np.nanmin(p, 0), 0.0)


def increment_std(per_camera: np.ndarray, fit: TrailerVOFit) -> np.ndarray:
    """``(T - 1,)`` rad: the std the start fit gives each measured increment. Where the three cameras
    disagree the median is less sure (on the training clips the RMS error grows from 0.66 mrad
    where they agree within 1.5 mrad to 3.2 mrad where they differ by over 6)."""
    if fit.spread_gain <= 0.0:
        return np.full(np.shape(per_camera)[-1], fit.meas_std)
    return np.sqrt(fit.spread_floor**2 + (fit.spread_gain * camera_range(per_camera)) ** 2)


_start_fit_init = jax.jit(lambda mean, std: hitch.start_fit_init(mean, std))
_start_fit_step = jax.jit(hitch.start_fit_step, static_argnames=("dt", "huber"))
_axle_step = jax.jit(hitch.hitch_kinematics_step, static_argnames="dt")


class TrailerYawCue:
    """The trailer cameras' articulation online: each frame the trailer's camera images and the
    tractor's odometry in, the articulation out. The streaming form of
    :func:`dcap_jax.baselines.runner.trailer_vo_articulation` (the row "Hitch kinematics +
    trailer-camera yaw"), step for step the same computation: the trailer axle's travel from the
    GNSS-free kinematics (:func:`dcap_jax.baselines.runner.trailer_axle_travel`), each camera's yaw
    from the previous frame (:func:`camera_yaw_increments`), their median and its std
    (:func:`increment_std`), and one step of the start fit (:func:`hitch.start_fit_step`).

    ``K (C, 3, 3)`` and ``T_trailer_cam (C, 4, 4)``: the trailer cameras' intrinsics and mounts
    (:func:`dcap_jax.baselines.runner.trailer_camera_mounts`); ``geometry`` the truck's
    :class:`~dcap_jax.baselines.hitch.HitchGeometry`; ``fit`` the training clips'
    :class:`TrailerVOFit`; ``dt`` the frame interval (s). Build one from an export with
    :func:`dcap_jax.baselines.runner.trailer_yaw_cue`. OpenCV runs the cameras in threads. It
    measures once, with the travel along the GNSS-free kinematics (``measure_trailer_vo``'s
    ``travel="kinematics"``); the second measurement of ``travel="cue"`` is batch only.
    """

    needs_images = True

    def __init__(self, K, T_trailer_cam, geometry: hitch.HitchGeometry, fit: TrailerVOFit,
                 cfg: VOConfig = VOConfig(), dt: float = 0.1):
        cfg.validate()
        self.K = np.asarray(K, np.float64)
        self.T_trailer_cam = np.asarray(T_trailer_cam, np.float64)
        C = self.K.shape[0] if self.K.ndim == 3 else -1
        if self.K.shape != (C, 3, 3) or self.T_trailer_cam.shape != (C, 4, 4):
            raise ValueError(f"TrailerYawCue: K (C, 3, 3) and T_trailer_cam (C, 4, 4) must agree, got {self.K.shape} "
                             f"and {self.T_trailer_cam.shape}")
        self.geometry, self.fit, self.cfg, self.dt = geometry, fit, cfg, float(dt)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=min(C, os.cpu_count() or 1))
        self.reset()

    @property
    def num_cams(self) -> int:
        return self.K.shape[0]

    def reset(self) -> None:
        """Forget the clip (a new sequence, or the trailer was re-hitched)."""
        self._prev = None
        self.start: float | None = None  # rad, the start the fit holds after the last step
        self.increments = np.full(self.num_cams, np.nan)  # rad, each camera's yaw over the last step

    def step(self, images, speed: float, yaw_rate: float) -> float:
        """``images``: the trailer cameras' grayscale ``(H, W)`` uint8 frames in ``K``'s order (None
        for a camera that gave none); ``speed`` (m/s) and ``yaw_rate`` (rad/s) the tractor's wheel
        odometry and gyro at this frame -> the articulation (rad)."""
        if len(images) != self.num_cams:
            raise ValueError(f"TrailerYawCue.step: {len(images)} images for {self.num_cams} trailer cameras")
        if not (np.isfinite(speed) and np.isfinite(yaw_rate)):
            raise ValueError(f"TrailerYawCue.step: speed and yaw_rate must be finite, got {speed!r} and {yaw_rate!r}")
        v, w = jnp.float32(speed), jnp.float32(yaw_rate)
        feats = list(self._pool.map(lambda im: None if im is None else keypoints(im, self.cfg), images))
        g = self.geometry
        if self._prev is None:
            # The GNSS-free kinematics of the axle's travel and the start fit's prior share a start.
            axle = hitch.steady_state_start(v, w, g, jnp.float32(self.fit.shrink))
            state, beta = _start_fit_init(axle, jnp.float32(self.fit.prior_std))
            self.increments = np.full(self.num_cams, np.nan)
            self.start = float(beta)  # frame 0: each candidate is still its own start
        else:
            p = self._prev
            axle = _axle_step(p["axle"], p["v"], p["w"], v, w, g, dt=self.dt)
            travel = self._travel(p["axle"], p["v"], p["w"], axle, v, w)
            self.increments = np.array(list(self._pool.map(
                lambda c: np.nan if feats[c] is None or p["feats"][c] is None else
                _body_yaw(p["feats"][c], feats[c], self.K[c], self.T_trailer_cam[c], self.cfg, travel),
                range(self.num_cams))), np.float64)
            per_camera = self.increments[:, None]
            dyaw = jnp.float32(trailer_yaw_increments(per_camera)[0])
            std = jnp.float32(increment_std(per_camera, self.fit)[0])
            odometry = jnp.stack([p["v"], p["w"], v, w])
            state, beta, start = _start_fit_step(p["state"], odometry, dyaw, std, g, dt=self.dt)
            self.start = float(start)
        self._prev = {"feats": feats, "v": v, "w": w, "axle": axle, "state": state}
        return float(beta)

    def _travel(self, axle0, v0, w0, axle1, v1, w1) -> float:
        """The trailer axle's travel over the step, trapezoidal (as ``runner.trailer_axle_travel``)."""
        s0 = float(hitch.trailer_axle_speed(axle0, v0, w0, self.geometry))
        s1 = float(hitch.trailer_axle_speed(axle1, v1, w1, self.geometry))
        return 0.5 * (s0 + s1) * self.dt
