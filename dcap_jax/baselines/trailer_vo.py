"""The trailer's yaw seen by its own cameras, and the start articulation it implies.

A vision-only calibrator lacks one number per clip, the articulation at its first frame: from the
true start, the GNSS-free hitch kinematics are at 0.036 m on the test towns, from the best guess
the odometry alone allows 0.324 m (``docs/results.md``, table ``kinematic_start_default``). The
trailer's cameras measure it. Between two frames a camera on the trailer turns with the trailer,
by the tractor's yaw change minus the articulation change; the articulation change over a clip
depends on its start through the hitch model, since the trailer forgets its start only over about
``L2`` of travel (:func:`dcap_jax.baselines.hitch.kinematic_prior_step`'s sensitivity). So a clip's
trailer yaw increments pin down its start (:func:`dcap_jax.baselines.hitch.start_from_trailer_yaw`).

Here the increments come from two-view geometry of consecutive frames of each trailer camera,
with OpenCV (the field's tool for it): SIFT matches, the essential matrix by USAC (RANSAC with
local optimization: on exact synthetic correspondences it finds the yaw to 0.3 mrad, where the
classic 5-point RANSAC without refinement is off by 2 mrad) and ``recoverPose``. The camera's
rotation is brought into the trailer frame through the camera's rigid mount (measured on training
scenes), and its vertical component is the trailer's yaw increment. The essential matrix
separates rotation from translation; a whole-image shift (phase correlation) does not, and behind
a moving trailer the receding scene shifts one-sided content by pixels per frame, more than the
rotation of a gentle curve.

Per frame the median over the trailer's cameras is kept: one camera staring at a blank wall or
misled by the trailer's own shadow is outvoted by the other two.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os

import numpy as np

try:
    import cv2
except ImportError:  # pragma: no cover - opencv-python-headless is a dependency of the package
    cv2 = None


_METHODS = {"ransac": "RANSAC", "usac_accurate": "USAC_ACCURATE"}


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
    # local optimization) or "ransac" (the classic 5-point RANSAC, no refinement on the inliers).
    method: str = "usac_accurate"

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


def _matches(feats_a, feats_b, cfg: VOConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """Ratio-tested SIFT matches ``(M, 2)`` pixels in a and b, or None when too few."""
    (pa, da), (pb, db) = feats_a, feats_b
    if da is None or db is None or len(pa) < cfg.min_matches or len(pb) < cfg.min_matches:
        return None
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < cfg.ratio * n.distance]
    if len(good) < cfg.min_matches:
        return None
    return pa[[m.queryIdx for m in good]], pb[[m.trainIdx for m in good]]


def relative_rotation(feats_a, feats_b, K: np.ndarray, cfg: VOConfig = VOConfig()) -> tuple[np.ndarray, int]:
    """Rotation of the camera from view a to view b, as a rotation vector ``(3,)`` in camera a's
    frame (OpenCV axes), and the number of inlier matches; NaNs and 0 when the two views do not
    match well enough. ``feats_*``: :func:`keypoints` of each view; ``K (3, 3)``.

    Its known weakness: on slow, sharp turns (under about 6 m/s, a U-turn or a single turn) the
    median of the three cameras finds only 0.7-0.8 of the trailer's true yaw per frame (training
    clips, 2026-12-22), and the start fit inherits the shortfall. The cause was not found: it is
    not the refinement (USAC against the classic RANSAC: both short), not matches that stay still
    in the image (the trailer's own shadow; dropping those under 1 px of flow changed nothing), and
    a rotation-only model for the camera looking back along the motion recovered those clips but
    locked onto the shadow on others (0.159 m against 0.129 m on validation, with RANSAC).
    """
    _require_cv2()
    fail = np.full(3, np.nan), 0
    m = _matches(feats_a, feats_b, cfg)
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


def camera_yaw_increments(images: list[np.ndarray] | tuple, K: np.ndarray, R_body_cam: np.ndarray,
                          cfg: VOConfig = VOConfig()) -> np.ndarray:
    """Yaw of the body carrying a camera from each frame to the next: ``(T - 1,)`` rad, NaN where
    the two frames did not match. ``images``: T grayscale uint8 frames of one camera; ``K (3, 3)``;
    ``R_body_cam (3, 3)`` the camera's rigid mount rotation in a body frame whose z axis is up."""
    K, R_body_cam = np.asarray(K, np.float64), np.asarray(R_body_cam, np.float64)
    if K.shape != (3, 3) or R_body_cam.shape != (3, 3):
        raise ValueError(f"camera_yaw_increments: K and R_body_cam must be (3, 3), got {K.shape} and "
                         f"{R_body_cam.shape}")
    feats = [keypoints(im, cfg) for im in images]
    out = np.full(max(len(images) - 1, 0), np.nan)
    for i in range(len(out)):
        rv, _ = relative_rotation(feats[i], feats[i + 1], K, cfg)
        out[i] = (R_body_cam @ rv)[2]
    return out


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


def scene_camera_increments(image_paths: np.ndarray, K: np.ndarray, R_body_cam: np.ndarray,
                            cfg: VOConfig = VOConfig(), workers: int | None = None) -> np.ndarray:
    """:func:`camera_yaw_increments` of each camera of one scene, in threads (OpenCV releases the GIL).

    ``image_paths (T, C)`` JPEG paths, ``K (C, 3, 3)``, ``R_body_cam (C, 3, 3)`` -> ``(C, T - 1)``.
    """
    cfg.validate()
    image_paths = np.asarray(image_paths, dtype=object)
    C = image_paths.shape[-1]
    if image_paths.ndim != 2 or np.shape(K)[0] != C or np.shape(R_body_cam)[0] != C:
        raise ValueError(f"scene_camera_increments: image_paths (T, C), K (C, 3, 3) and R_body_cam (C, 3, 3) must "
                         f"agree, got {image_paths.shape}, {np.shape(K)} and {np.shape(R_body_cam)}")

    def one(c):
        return camera_yaw_increments([read_gray(p) for p in image_paths[:, c]], K[c], R_body_cam[c], cfg)

    with concurrent.futures.ThreadPoolExecutor(max_workers=workers or min(C, os.cpu_count() or 1)) as pool:
        return np.stack(list(pool.map(one, range(C))))
