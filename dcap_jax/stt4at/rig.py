"""The sensor rig and the benchmark's names: camera order, channels, frame rate, split keys.

Every ``(..., S, ...)`` camera axis in the project follows a rig's ``cameras``; the paper's
six-camera rig (``PAPER_RIG``, ``CAMERA_NAMES``) is the default: indices 0-2 sit on the cab, 3-5
on the trailer rear. Other layouts (``RIGS``) keep those six first and append their own cameras,
so CAM_FRONT is index 0 and CAM_BACK index 3 in every rig. The dCAP target is CAM_BACK
(``REAR_CAM``) in the CAM_FRONT (``FRONT_CAM``) frame.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
FRONT_CAM = 0
REAR_CAM = 3
TRACTOR_CAMS = (0, 1, 2)
TRAILER_CAMS = (3, 4, 5)

LIDAR_CHANNEL = "LIDAR_TOP"
CHANNELS: tuple[str, ...] = CAMERA_NAMES + (LIDAR_CHANNEL,)
"""The seven channels every sample of the paper's rig has, in sample_data order."""
TRAILER_CHANNELS: tuple[str, ...] = tuple(CAMERA_NAMES[i] for i in TRAILER_CAMS)

FRAME_RATE_HZ = 10.0

SPLIT_KEYS = {"train": "stt4at_train", "val": "stt4at_val", "test": "stt4at_test"}
"""Short split names -> the keys of an export's splits.json."""


@dataclasses.dataclass(frozen=True)
class Rig:
    """A camera layout: the camera names in camera-axis order and which ride on which vehicle.

    ``tractor_cams`` are fixed in the tractor frame (one calibrated_sensor per scene),
    ``trailer_cams`` in the trailer frame (their extrinsics in the tractor frame change per frame).
    """

    name: str
    cameras: tuple[str, ...]
    tractor_cams: tuple[int, ...]
    trailer_cams: tuple[int, ...]

    @property
    def num_cams(self) -> int:
        return len(self.cameras)

    @property
    def channels(self) -> tuple[str, ...]:
        """Every sample's channels in sample_data order: the cameras, then LIDAR_TOP."""
        return self.cameras + (LIDAR_CHANNEL,)

    @property
    def trailer_channels(self) -> tuple[str, ...]:
        return tuple(self.cameras[i] for i in self.trailer_cams)


PAPER_RIG = Rig("paper", CAMERA_NAMES, TRACTOR_CAMS, TRAILER_CAMS)
"""The paper's six cameras: three on the cab (front, front-left, front-right), three on the trailer rear."""

MIRROR_RIG = Rig("mirror", CAMERA_NAMES + ("CAM_MIRROR_LEFT", "CAM_MIRROR_RIGHT"), TRACTOR_CAMS + (6, 7),
                 TRAILER_CAMS)
"""The paper's six plus two cab-mounted mirror-replacement cameras (camera-monitor systems such as
MAN OptiView or Mercedes-Benz MirrorCam) high on the cab's front corners, looking back along the
trailer's flanks."""

RIGS: dict[str, Rig] = {r.name: r for r in (PAPER_RIG, MIRROR_RIG)}


def get_rig(name: str) -> Rig:
    """The rig preset called ``name`` (a ValueError lists the known ones)."""
    if name not in RIGS:
        raise ValueError(f"unknown rig {name!r}; choose from {sorted(RIGS)}")
    return RIGS[name]


def rig_of_cameras(cameras: Iterable[str]) -> Rig:
    """The rig preset whose cameras are exactly ``cameras`` (any order), e.g. an export's camera channels."""
    have = set(cameras)
    for r in RIGS.values():
        if set(r.cameras) == have:
            return r
    raise ValueError(f"camera channels {sorted(have)} match no rig preset; known: "
                     + "; ".join(f"{r.name}: {', '.join(r.cameras)}" for r in RIGS.values()))
