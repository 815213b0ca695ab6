"""Static calibration: one extrinsic measured at zero articulation, held fixed for every frame.

This is the paper's lower bound (Table 2, "Static Calibration"): the trailer rear camera is
calibrated once against the tractor front camera while the truck drives straight, and that
``T_front_rear`` is used for every later frame, ignoring articulation.
"""

from __future__ import annotations

import numpy as np


def static_calibration(T_front_rear: np.ndarray, articulation: np.ndarray) -> np.ndarray:
    """Single-shot calibration from the straightest frame of a calibration drive.

    Args:
      T_front_rear: (N, 4, 4) measured CAM_BACK-in-CAM_FRONT transforms.
      articulation: (N,) rad, tractor yaw minus trailer yaw at those frames.

    Returns:
      (4, 4) the transform of the frame with the smallest ``|articulation|`` (straight driving).
    """
    T_front_rear = np.asarray(T_front_rear, dtype=np.float64)
    articulation = np.asarray(articulation, dtype=np.float64)
    if T_front_rear.ndim != 3 or T_front_rear.shape[1:] != (4, 4):
        raise ValueError(f"T_front_rear must be (N, 4, 4), got {T_front_rear.shape}")
    if articulation.shape != T_front_rear.shape[:1]:
        raise ValueError(
            f"articulation must be (N,) = {T_front_rear.shape[:1]} to match T_front_rear, got {articulation.shape}"
        )
    if len(articulation) == 0:
        raise ValueError("static_calibration needs at least one frame")
    finite = np.isfinite(articulation) & np.all(np.isfinite(T_front_rear), axis=(1, 2))
    if not finite.any():
        raise ValueError("static_calibration got no frame with finite articulation and pose")
    idx = int(np.argmin(np.where(finite, np.abs(articulation), np.inf)))
    return T_front_rear[idx].copy()


def predict(T_static: np.ndarray, num_frames: int) -> np.ndarray:
    """The static baseline's prediction for ``num_frames`` frames: ``(4, 4) -> (num_frames, 4, 4)``."""
    T_static = np.asarray(T_static)
    if T_static.shape != (4, 4):
        raise ValueError(f"T_static must be (4, 4), got {T_static.shape}")
    return np.broadcast_to(T_static, (num_frames, 4, 4)).copy()


def static_calibration_from_export(root: str, split: str = "train", trailer_types=()) -> np.ndarray:
    """:func:`static_calibration` over the frames of ``split`` of an exported benchmark (only its
    scenes of ``trailer_types`` when given). ``-> (4, 4)``."""
    from dcap_jax import data
    from dcap_jax.baselines import runner
    from dcap_jax.stt4at import reader

    index = reader.load_frame_index(root, check=False)
    scenes = data.split_scenes(root, split)
    if trailer_types:
        type_of = runner.scene_trailer_types(root)
        scenes = [n for n in scenes if type_of[n] in trailer_types]
    rows = index.frames_of(scenes)
    if rows.size == 0:
        raise ValueError(f"{root}: split {split!r} has no frames to calibrate on")
    return static_calibration(index.T_front_rear[rows], index.articulation[rows])
