"""Procedural towns laid around a maneuver's reference path, and their semantic map layers.

Eight presets after CARLA's Town01-07 and Town10 (:mod:`articulated_sim.town_presets`). A town is
built on the host (numpy, once per scene) and returned as a pytree of fixed-size arrays, so towns
of different presets stack and ``vmap`` in the dataset generator::

    town = build_town("Town05", key, path_xy)          # path_xy (P, 2), e.g. scenarios.reference_path
    town.geoms                                         # types.Geoms (G,), static world geoms
    town.lanes                                         # RoadNetwork (L, K, 2) lanes and sidewalk paths
    smap = rasterize_map(town, resolution=0.2)         # SemanticMap, layers (5, H, W) bool

Guarantees (checked by tests/articulated_sim/test_towns.py):

* The reference path lies on the rightmost forward lane of a road of the town (the "path road");
  the road is extended straight by ``TownConfig.extension`` beyond both ends of the path. Lane
  changes (S-curves between straights, :func:`lane_reference`) stay on a straight road: the path
  crosses from its lane into the neighboring one (a second lane per direction is added if needed).
* Nothing that stands up (buildings, poles, vegetation, median barriers) lies within
  ``TownConfig.clearance`` of the truck's swept area, estimated with the off-axle-hitch kinematic
  model along the path (the trailer cuts corners: its swept area is wider than the lane). Where the
  trailer leaves the road the town paves an apron under it, so drivable area covers the swept area.
* Same ``(name, key, path_xy, config)`` gives the same town, bit for bit.

Geoms follow :class:`articulated_sim.types.Geoms`: boxes (roads, markings, sidewalks, buildings,
barriers), capsules (poles, trunks), ellipsoids (canopies, bushes) and one ground plane; no
cylinders. Unused slots up to ``TownConfig.max_geoms`` are padding: alpha 0, zero size, parked
far below the ground. Textures are :class:`articulated_sim.types.Texture` ids: plain, asphalt,
dashed markings (dashes along the box's local x), facades, grass, paving tiles (sidewalks) and
zebra crosswalks (stripes along local x, which runs across the street).

All leaves are NumPy arrays (host-built; the renderer dispatches on ``geoms.type`` at trace time
and ``render.build_accel`` preprocesses ``town.geoms`` on the host). ``jnp.asarray`` them, or pass
them to jit, where needed.

Heights: the ground plane is z = 0, road tops 0.02 m (the path road 0.024 m so it wins where roads
overlap), markings 0.01 m above their road, sidewalks 0.15 m (a curb).

Semantic raster (:func:`rasterize_map`): layers :data:`MAP_LAYERS` (nuScenes layer names), world
frame, ``resolution`` m/px; pixel ``(row r, col c)`` covers world
``x in origin_x + [c, c+1) * res``, ``y in origin_y + [H - r - 1, H - r) * res``: row 0 is the
north (max y) edge, as in the nuScenes map masks (``MapMask``: ``row = H - y / res``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from articulated_sim.town_presets import PRESETS, TOWN_NAMES, TownPreset
from articulated_sim.types import SEG_ID, Geoms, GeomType, Texture

MAP_LAYERS: tuple[str, ...] = ("drivable_area", "lane_divider", "road_divider", "walkway", "ped_crossing")
"""Raster layers, in the order of ``SemanticMap.layers``. nuScenes names for: drivable area, lane
markings, road dividers, sidewalks, pedestrian crossings."""

LAYER_ID = {name: i for i, name in enumerate(MAP_LAYERS)}

LANE_VEHICLE = 0
LANE_SIDEWALK = 1

_ROAD_TOP = 0.02
_PATH_ROAD_TOP = 0.024
_MARK_THICK = 0.01
_CURB = 0.15
_PAD_Z = -1000.0
_YELLOW = (0.85, 0.70, 0.15)
_WHITE = (0.92, 0.92, 0.90)


@dataclasses.dataclass(frozen=True)
class TruckFootprint:
    """Plan-view boxes of the truck used to keep the world clear of it.

    Tractor box in the tractor frame (rear-axle origin), trailer box in the trailer frame (axle
    origin). Defaults match ``truck.TruckConfig()``: 5 m wheelbase tractor, 53 ft van (AASHTO WB-67).
    """

    tractor_front: float = 6.3  # m ahead of the rear axle (bumper)
    tractor_rear: float = -1.2  # m (behind the axle: negative)
    trailer_front: float = 13.21  # m ahead of the trailer axle (nose: kingpin + setback)
    trailer_rear: float = -2.94
    width: float = 2.6
    hitch_offset: float = -0.3  # M: fifth wheel behind the tractor rear axle (negative: ahead)
    kingpin_to_axle: float = 12.3  # L2

    @classmethod
    def from_truck_config(cls, cfg) -> "TruckFootprint":
        """The footprint of a ``truck.TruckConfig`` (bumper 1.3 m ahead of the front axle)."""
        t = cfg.trailer
        return cls(tractor_front=cfg.wheelbase + 1.3, tractor_rear=-1.2,
                   trailer_front=t.kingpin_to_axle + t.kingpin_setback, trailer_rear=-cfg.trailer_rear_overhang,
                   width=max(cfg.cab_width, cfg.trailer_width), hitch_offset=cfg.hitch_offset,
                   kingpin_to_axle=t.kingpin_to_axle)




@dataclasses.dataclass(frozen=True)
class TownConfig:
    """Sizes of a town's arrays (fixed, so towns batch) and the world-building margins."""

    max_geoms: int = 512
    max_lanes: int = 32
    lane_points: int = 256  # K samples per lane polyline
    extension: float = 80.0  # m of straight road beyond both ends of the path
    clearance: float = 1.5  # m kept free around the truck's swept area
    margin: float = 60.0  # m of town around the path's bounding box
    truck: TruckFootprint = TruckFootprint()


@struct.dataclass
class RoadNetwork:
    """Lanes agents move along. Polylines sampled uniformly in arc length, in travel direction.

    ``lane_xy (L, K, 2)``; ``length (L,)`` m; ``width (L,)`` m; ``kind (L,)`` int32
    (:data:`LANE_VEHICLE` or :data:`LANE_SIDEWALK`); ``on_path (L,)`` bool, lanes of the road the
    truck drives; ``forward (L,)`` bool, lanes running in the truck's direction; ``valid (L,)`` bool.
    """

    lane_xy: jax.Array
    length: jax.Array
    width: jax.Array
    kind: jax.Array
    on_path: jax.Array
    forward: jax.Array
    valid: jax.Array


@struct.dataclass
class MapRects:
    """Oriented rectangles of the semantic layers: ``center (M, 2)``, ``half (M, 2)`` (along,
    across), ``yaw (M,)``, ``layer (M,)`` int32 index into :data:`MAP_LAYERS`, ``valid (M,)``."""

    center: jax.Array
    half: jax.Array
    yaw: jax.Array
    layer: jax.Array
    valid: jax.Array


@struct.dataclass
class Town:
    """A built town. ``bounds`` = (x_min, y_min, x_max, y_max) of the modelled area, m."""

    geoms: Geoms
    lanes: RoadNetwork
    map_rects: MapRects
    bounds: jax.Array
    name: str = struct.field(pytree_node=False, default="Town01")


@dataclasses.dataclass(frozen=True)
class SemanticMap:
    """Raster semantic map. ``layers (C, H, W)`` bool in :data:`MAP_LAYERS` order; see the module
    docstring for the pixel <-> world convention."""

    layers: np.ndarray
    origin: tuple[float, float]  # world (x, y) of the lower-left corner of pixel (H - 1, 0)
    resolution: float  # m per pixel
    names: tuple[str, ...] = MAP_LAYERS

    def layer_dict(self) -> dict[str, np.ndarray]:
        """``{layer name: (H, W) bool}``, as ``nuscenes.export.TownMap.layers`` takes them."""
        return {name: self.layers[i] for i, name in enumerate(self.names)}

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """``(..., 2)`` world xy -> ``(..., 2)`` integer (row, col)."""
        h = self.layers.shape[1]
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution)
        row = h - 1 - np.floor((xy[..., 1] - self.origin[1]) / self.resolution)
        return np.stack([row, col], -1).astype(np.int64)


# --------------------------------------------------------------------------------------------
# Polyline helpers (numpy, host side)


def _resample(poly: np.ndarray, step: float) -> np.ndarray:
    """Uniform arc-length resampling, keeping both ends. ``(P, 2) -> (M, 2)``."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(math.ceil(s[-1] / step)), 1) + 1
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])], -1)


def _tangents(poly: np.ndarray) -> np.ndarray:
    d = np.gradient(poly, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def _left(t: np.ndarray) -> np.ndarray:
    return np.stack([-t[:, 1], t[:, 0]], -1)


def _offset(poly: np.ndarray, d: float) -> np.ndarray:
    """Offset curve, ``d`` > 0 to the left of travel."""
    return poly + d * _left(_tangents(poly))


def _curvature(poly: np.ndarray) -> np.ndarray:
    t = _tangents(poly)
    yaw = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
    ds = np.maximum(np.linalg.norm(np.gradient(poly, axis=0), axis=1), 1e-9)
    return np.gradient(yaw) / ds


def _breakpoints(poly: np.ndarray, tol: float, max_len: float = 60.0) -> np.ndarray:
    """Indices splitting a polyline into chords within ``tol`` of the curve (greedy)."""
    idx = [0]
    i, n = 0, len(poly)
    while i < n - 1:
        j = i + 1
        while j + 1 < n:
            a, b = poly[i], poly[j + 1]
            ab = b - a
            L = np.linalg.norm(ab)
            if L > max_len:
                break
            rel = poly[i : j + 2] - a
            dev = np.abs(rel[:, 0] * ab[1] - rel[:, 1] * ab[0]) / max(L, 1e-9)
            if dev.max() > tol:
                break
            j += 1
        idx.append(j)
        i = j
    return np.asarray(idx)


def _chain_rects(poly: np.ndarray, bp: np.ndarray, half_width: float) -> np.ndarray:
    """Rectangles ``(n, 5) = [cx, cy, half_along, half_across, yaw]`` along the chords of ``poly``.

    Each rectangle is lengthened by ``half_width * tan(turn / 2)`` at both ends so consecutive
    chords leave no gap on the outside of a bend.
    """
    pts = poly[bp]
    d = np.diff(pts, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    L = np.linalg.norm(d, axis=1)
    turn = np.abs(np.angle(np.exp(1j * np.diff(yaw))))
    ext = np.zeros(len(L))
    if len(turn):
        t = np.concatenate([[0.0], turn, [0.0]])
        ext = half_width * np.tan(np.minimum(np.maximum(t[:-1], t[1:]), 1.2) / 2)
    c = 0.5 * (pts[1:] + pts[:-1])
    return np.stack([c[:, 0], c[:, 1], 0.5 * L + ext, np.full(len(L), half_width), yaw], -1)


def _points_in_rects(p: np.ndarray, rects: np.ndarray, inflate: float = 0.0) -> np.ndarray:
    """Whether each point lies in any rectangle (inflated). ``(N, 2), (R, 5) -> (N,)``."""
    if len(rects) == 0 or len(p) == 0:
        return np.zeros(len(p), bool)
    out = np.zeros(len(p), bool)
    for start in range(0, len(rects), 256):
        r = rects[start : start + 256]
        rel = p[:, None, :] - r[None, :, :2]
        c, s = np.cos(r[:, 4]), np.sin(r[:, 4])
        u = rel[..., 0] * c + rel[..., 1] * s
        v = -rel[..., 0] * s + rel[..., 1] * c
        out |= np.any((np.abs(u) <= r[:, 2] + inflate) & (np.abs(v) <= r[:, 3] + inflate), axis=1)
    return out


def _rect_corners(r: np.ndarray) -> np.ndarray:
    """``(n, 5) -> (n, 4, 2)``."""
    c, s = np.cos(r[:, 4]), np.sin(r[:, 4])
    ax = np.stack([c, s], -1) * r[:, 2:3]
    ay = np.stack([-s, c], -1) * r[:, 3:4]
    ctr = r[:, :2]
    return np.stack([ctr + ax + ay, ctr - ax + ay, ctr - ax - ay, ctr + ax - ay], 1)


def _rects_overlap(a: np.ndarray, rects: np.ndarray, inflate: float = 0.0) -> np.ndarray:
    """Separating-axis test of one rectangle against many. ``(5,), (R, 5) -> (R,)``."""
    if len(rects) == 0:
        return np.zeros(0, bool)
    a = a.copy()
    a[2:4] += inflate
    ca = _rect_corners(a[None])[0]  # (4, 2)
    cb = _rect_corners(rects)  # (R, 4, 2)
    axes = [np.array([np.cos(a[4]), np.sin(a[4])]), np.array([-np.sin(a[4]), np.cos(a[4])])]
    sep = np.zeros(len(rects), bool)
    for ax in axes:
        pa = ca @ ax
        pb = cb @ ax
        sep |= (pb.max(1) < pa.min()) | (pb.min(1) > pa.max())
    for k in (0, 1):
        ax = np.stack([np.cos(rects[:, 4] + k * np.pi / 2), np.sin(rects[:, 4] + k * np.pi / 2)], -1)
        pa = np.einsum("cd,rd->rc", ca, ax)
        pb = np.einsum("rcd,rd->rc", cb, ax)
        sep |= (pb.max(1) < pa.min(1)) | (pb.min(1) > pa.max(1))
    return ~sep


def _runs(mask: np.ndarray, min_len: int = 2) -> list[tuple[int, int]]:
    """Maximal runs of True as (start, stop) index pairs (stop exclusive)."""
    runs, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        elif not m and start is not None:
            if i - start >= min_len:
                runs.append((start, i))
            start = None
    if start is not None and len(mask) - start >= min_len:
        runs.append((start, len(mask)))
    return runs


def swept_points(path_xy: np.ndarray, truck: TruckFootprint = TruckFootprint(), step: float = 1.0) -> np.ndarray:
    """Points covering the truck's plan-view footprint all along a path. ``(P, 2) -> (N, 2)``.

    The tractor's rear axle follows the path; the trailer follows the off-axle-hitch kinematic
    model (``dpsi_tr/ds = sin(beta)/L2 - (M/L2) kappa cos(beta)``), which is what makes it cut
    corners. Points are spaced <= ``step`` along and across both bodies.
    """
    p = _resample(np.asarray(path_xy, np.float64), step)
    t = _tangents(p)
    psi = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
    ds = np.linalg.norm(np.diff(p, axis=0), axis=1)
    L2, M = truck.kingpin_to_axle, truck.hitch_offset
    psi_tr = np.empty_like(psi)
    psi_tr[0] = psi[0]
    for i in range(len(p) - 1):
        beta = psi[i] - psi_tr[i]
        kappa = (psi[i + 1] - psi[i]) / max(ds[i], 1e-9)
        psi_tr[i + 1] = psi_tr[i] + ds[i] * (np.sin(beta) / L2 - (M / L2) * kappa * np.cos(beta))
    hitch = p - M * np.stack([np.cos(psi), np.sin(psi)], -1)
    tr_dir = np.stack([np.cos(psi_tr), np.sin(psi_tr)], -1)
    axle = hitch - L2 * tr_dir
    hw = 0.5 * truck.width
    across = np.linspace(-hw, hw, max(int(math.ceil(truck.width / step)), 1) + 1)

    def body(origin, fwd, front, rear):
        along = np.linspace(rear, front, max(int(math.ceil((front - rear) / step)), 1) + 1)
        lat = _left(fwd)
        pts = (origin[:, None, None, :] + along[None, :, None, None] * fwd[:, None, None, :]
               + across[None, None, :, None] * lat[:, None, None, :])
        return pts.reshape(-1, 2)

    return np.concatenate([body(p, t, truck.tractor_front, truck.tractor_rear),
                           body(axle, tr_dir, truck.trailer_front, truck.trailer_rear)])


def lane_reference(path_xy: np.ndarray, max_len: float = 120.0, max_heading: float = math.radians(15.0),
                   min_shift: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """The line of the path's start lane: the path with its lane-change S-curves straightened.

    A lane change is a stretch (<= ``max_len`` m) between straight stretches where the heading
    leaves its value by at most ``max_heading`` and returns to it, shifting the path sideways by
    >= ``min_shift`` m. Over such
    a stretch the line runs straight on; after it, the line runs parallel to the path, shifted
    back. Returns ``(line (M, 2), lateral (M,))`` resampled every 1 m, ``lateral`` being the
    path's offset to the left of the line (all zeros without lane changes).
    """
    p = _resample(np.asarray(path_xy, np.float64), 1.0)
    t = _tangents(p)
    psi = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
    normal = _left(t)
    lateral = np.zeros(len(p))
    tol = math.radians(0.3)
    i, n = 0, len(p)
    while i < n - 1:
        if abs(psi[i + 1] - psi[i]) < 1e-5:
            i += 1
            continue
        base, j, back = psi[i], i + 1, False
        while j < n and j - i <= max_len and abs(psi[j] - base) <= max_heading:
            if abs(psi[j] - base) < tol and j - i > 5:
                back = True
                break
            j += 1
        # Only between straight stretches (10 m of steady heading on both sides): a heading
        # extremum inside a turn also leaves and regains a heading, but is no lane change.
        steady = abs(psi[i] - psi[max(i - 10, 0)]) < tol and abs(psi[min(j + 10, n - 1)] - psi[min(j, n - 1)]) < tol
        back = back and steady
        nb = np.array([-math.sin(base), math.cos(base)])
        shift = float((p[j] - p[i]) @ nb) if back else 0.0
        if back and abs(shift) >= min_shift:
            lateral[i:j] += (p[i:j] - p[i]) @ nb
            normal[i:j] = nb
            lateral[j:] += shift
            i = j
        else:
            i += 1
    return p - lateral[:, None] * normal, lateral


# --------------------------------------------------------------------------------------------
# Town assembly


class _Builder:
    """Accumulates geoms, map rectangles and lanes while a town is laid out."""

    def __init__(self):
        self.g: dict[str, list] = {k: [] for k in ("type", "size", "pos", "mat", "rgba", "seg", "texture")}
        self.rects: list[np.ndarray] = []
        self.rect_layer: list[int] = []
        self.lanes: list[tuple[np.ndarray, float, int, bool, bool]] = []
        self.essential = 0  # geoms that must fit (ground and roads); the rest is optional

    def geom(self, type_, size, pos, yaw, rgb, seg, texture, alpha=1.0):
        c, s = math.cos(yaw), math.sin(yaw)
        self.g["type"].append(type_)
        self.g["size"].append(np.asarray(size, np.float64))
        self.g["pos"].append(np.asarray(pos, np.float64))
        self.g["mat"].append(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
        self.g["rgba"].append(np.array([*rgb, alpha]))
        self.g["seg"].append(SEG_ID[seg])
        self.g["texture"].append(texture)

    def flat(self, rects, z_top, thick, rgb, seg, texture, layer=None):
        for r in rects:
            self.geom(GeomType.BOX, (r[2], r[3], 0.5 * thick), (r[0], r[1], z_top - 0.5 * thick), r[4], rgb, seg,
                      texture)
            if layer is not None:
                self.rects.append(np.asarray(r, np.float64))
                self.rect_layer.append(LAYER_ID[layer])

    def lane(self, poly, width, kind, on_path, forward):
        if len(poly) >= 2 and np.linalg.norm(np.diff(poly, axis=0), axis=1).sum() > 5.0:
            self.lanes.append((poly, width, kind, on_path, forward))

    def n(self) -> int:
        return len(self.g["type"])


def _seed_of(key: jax.Array) -> np.ndarray:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.asarray(key, np.uint32).ravel()


def _check_inputs(name: str, path_xy, config: TownConfig) -> np.ndarray:
    if name not in PRESETS:
        raise ValueError(f"unknown town {name!r}; choose one of {', '.join(TOWN_NAMES)}")
    path = np.asarray(path_xy, np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] < 2:
        raise ValueError(f"path_xy must have shape (P, 2) with P >= 2, got {path.shape}")
    if not np.all(np.isfinite(path)):
        raise ValueError("path_xy contains NaN or infinite values")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6])
    path = path[keep]
    if len(path) < 2 or np.linalg.norm(np.diff(path, axis=0), axis=1).sum() < 1.0:
        raise ValueError("path_xy must be at least 1 m long")
    if config.max_geoms < 64 or config.max_lanes < 4 or config.lane_points < 8:
        raise ValueError(f"TownConfig too small (max_geoms >= 64, max_lanes >= 4, lane_points >= 8): {config}")
    return path


def _extend(path: np.ndarray, length: float, step: float = 1.0) -> np.ndarray:
    p = _resample(path, step)
    t0 = p[1] - p[0]
    t0 /= np.linalg.norm(t0)
    t1 = p[-1] - p[-2]
    t1 /= np.linalg.norm(t1)
    k = np.arange(1, int(length / step) + 1)[:, None] * step
    return np.concatenate([p[0] - k[::-1] * t0, p, p[-1] + k * t1])


def _jitter(rng, rgb, amount=0.06):
    return tuple(np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0.0, 1.0))


@dataclasses.dataclass
class _Layout:
    """What the phases of :func:`build_town` share: the path, the town's extent and its roads so far."""

    path: np.ndarray  # (P, 2) the checked reference path
    center: np.ndarray  # (M, 2) the path's start lane, lane changes straightened, extended at both ends
    lo: np.ndarray  # (2,) min corner of the modelled area
    hi: np.ndarray  # (2,) max corner
    swept: np.ndarray  # (N, 2) points of the truck's swept area
    road_c: np.ndarray  # (M, 2) centerline of the path road
    road_rects: np.ndarray  # (R, 5) the path road's rectangles
    drivable: list[np.ndarray]  # rectangles of every paved surface laid so far
    roads: list[tuple[np.ndarray, float]]  # (centerline, half width) of every road, the path road first


def _path_road(b: _Builder, pre: TownPreset, rng: np.random.Generator, path: np.ndarray,
               config: TownConfig) -> _Layout:
    """The road the truck drives (and its apron, and paving where the trailer leaves it), marked, with lanes."""
    # Lane changes are S-curves of the path on a straight road: the road follows the path with
    # them straightened out, and the path crosses from its start lane into the neighboring one.
    lane_line, lateral = lane_reference(path)
    lw = pre.lane_width
    span = int(round((lateral.max() - lateral.min()) / lw))
    # The reference is the rightmost lane the path visits.
    lane_line = _offset(lane_line, float(lateral.min())) if lateral.min() < -0.5 else lane_line
    center = _extend(lane_line, config.extension)
    swept = swept_points(path, config.truck)

    # Multi-lane roads cannot follow a tight turn: the inner lanes' offset curves would fold.
    min_radius = 1.0 / max(np.abs(_curvature(_resample(path, 1.0))).max(), 1e-6)
    n_lanes = max(pre.lanes_per_direction, span + 1)
    while n_lanes > span + 1 and 2 * n_lanes * lw > 0.8 * min_radius:
        n_lanes -= 1
    half_road = n_lanes * lw
    # The path runs on the rightmost forward lane: the road's center is n - 1/2 lanes to its left.
    road_c = _offset(center, (n_lanes - 0.5) * lw)
    bp = _breakpoints(road_c, tol=0.25)
    road_rects = _chain_rects(road_c, bp, half_road)

    b.geom(GeomType.PLANE, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 0.0, pre.ground_rgb, "ground", pre.ground_texture)
    b.flat(road_rects, _PATH_ROAD_TOP, 0.1, pre.road_rgb, "road", pre.road_texture, "drivable_area")
    drivable = [road_rects]

    if pre.apron > 0:
        apron_c = _offset(center, (n_lanes - 0.5) * lw)
        apron = _chain_rects(apron_c, _breakpoints(apron_c, tol=1.0), pre.apron)
        b.flat(apron, _ROAD_TOP, 0.1, _jitter(rng, pre.road_rgb, 0.03), "road", pre.road_texture, "drivable_area")
        drivable.append(apron)

    # Pave under the trailer where it leaves the road (tight turns).
    off_road = ~_points_in_rects(swept, np.concatenate(drivable), inflate=-0.2)
    if off_road.any():
        pts = swept[off_road]
        cells = np.unique(np.floor(pts / 4.0).astype(np.int64), axis=0)
        patches = np.concatenate([cells * 4.0 + 2.0, np.full((len(cells), 2), 2.05), np.zeros((len(cells), 1))], 1)
        b.flat(patches, _ROAD_TOP, 0.1, pre.road_rgb, "road", pre.road_texture, "drivable_area")
        drivable.append(patches)

    # Markings: the divider between directions and dashed lines between lanes.
    mark_top = _PATH_ROAD_TOP + _MARK_THICK
    if pre.median_barrier:
        # Short barrier pieces, with a crossover gap wherever the trailer cuts across the median.
        barrier = _chain_rects(road_c, _breakpoints(road_c, tol=0.25, max_len=10.0), 0.3)
        # Trucks pass barriers closely: only a 0.3 m margin here, not the full clearance.
        barrier = barrier[[not _points_in_rects(swept, r[None], inflate=0.3).any() for r in barrier]]
        b.flat(barrier, _PATH_ROAD_TOP + 0.8, 0.8, (0.70, 0.70, 0.68), "road_divider", Texture.PLAIN, "road_divider")
    else:
        b.flat(_chain_rects(road_c, bp, 0.15), mark_top, 2 * _MARK_THICK, _YELLOW, "road_divider", Texture.PLAIN,
               "road_divider")
    for k in range(1, n_lanes):
        for side in (-1, 1):
            line = _offset(road_c, side * k * lw)
            b.flat(_chain_rects(line, bp, 0.08), mark_top, 2 * _MARK_THICK, _WHITE, "lane_marking",
                   Texture.DASHED_MARKING, "lane_divider")
    if pre.sidewalk_width == 0:
        for side in (-1, 1):
            line = _offset(road_c, side * (half_road - 0.3))
            b.flat(_chain_rects(line, bp, 0.08), mark_top, 2 * _MARK_THICK, _WHITE, "lane_marking", Texture.PLAIN,
                   "lane_divider")

    for k in range(n_lanes):
        fwd = _offset(road_c, -(n_lanes - 0.5 - k) * lw)
        b.lane(fwd, lw, LANE_VEHICLE, True, True)
        back = _offset(road_c, (n_lanes - 0.5 - k) * lw)[::-1]
        b.lane(back, lw, LANE_VEHICLE, True, False)
    return _Layout(path=path, center=center, lo=center.min(0) - config.margin, hi=center.max(0) + config.margin,
                   swept=swept, road_c=road_c, road_rects=road_rects, drivable=drivable, roads=[(road_c, half_road)])


def _side_streets(b: _Builder, pre: TownPreset, rng: np.random.Generator, lay: _Layout, config: TownConfig) -> None:
    """A grid of two-lane streets aligned with the path's start heading (at most 11 of them).

    Streets may cross the truck's path (they are flat) but not run along its swept area.
    """
    if pre.grid_spacing <= 0:
        return
    lo, hi, center = lay.lo, lay.hi, lay.center
    i0 = int(config.extension)  # index of the path's first point in the extended centerline
    h0 = center[i0 + 1] - center[i0]
    a0 = math.atan2(h0[1], h0[0])
    u = np.array([math.cos(a0), math.sin(a0)])
    v = np.array([-u[1], u[0]])
    corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
    cu, cv = corners @ u, corners @ v
    ghalf = pre.lane_width
    origin = center[i0]
    phase = rng.uniform(0.3, 0.7) * pre.grid_spacing
    for axis, (cmin, cmax), (omin, omax) in ((u, (cu.min(), cu.max()), (cv.min(), cv.max())),
                                              (v, (cv.min(), cv.max()), (cu.min(), cu.max()))):
        other = v if axis is u else u
        o0 = origin @ other
        spacing = pre.grid_spacing
        ks = np.arange(math.floor((omin - o0 - phase) / spacing), math.ceil((omax - o0) / spacing) + 1)
        for kk in ks:
            off = o0 + phase + kk * spacing
            if not omin + 10.0 < off < omax - 10.0:
                continue
            line = np.stack([np.linspace(cmin, cmax, 2) * axis[0] + off * other[0],
                             np.linspace(cmin, cmax, 2) * axis[1] + off * other[1]], -1)
            line = _resample(line, 1.0)
            if len(lay.roads) >= 12:
                break
            # A street that runs alongside the truck's path would put it under the grid's
            # buildings' setbacks; keep only streets that cross it (or stay clear of it).
            along_swept = _points_in_rects(line, np.concatenate(lay.drivable), inflate=1.0).mean()
            if along_swept > 0.25:
                continue
            gr = _chain_rects(line, np.array([0, len(line) - 1]), ghalf)
            b.flat(gr, _ROAD_TOP, 0.1, _jitter(rng, pre.road_rgb, 0.02), "road", pre.road_texture, "drivable_area")
            outside = ~_points_in_rects(line, np.concatenate(lay.drivable), inflate=2.0)
            for s0, s1 in _runs(outside, 4):
                seg = line[s0:s1]
                b.flat(_chain_rects(seg, np.array([0, len(seg) - 1]), 0.12), _ROAD_TOP + _MARK_THICK,
                       2 * _MARK_THICK, _YELLOW, "road_divider", Texture.DASHED_MARKING, "road_divider")
            lay.drivable.append(gr)
            lay.roads.append((line, ghalf))
            b.lane(_offset(line, -0.5 * ghalf), ghalf, LANE_VEHICLE, False, True)
            b.lane(_offset(line, 0.5 * ghalf)[::-1], ghalf, LANE_VEHICLE, False, False)


def _sidewalks(b: _Builder, pre: TownPreset, lay: _Layout, drivable: np.ndarray, limit: int) -> np.ndarray:
    """Sidewalks along every road, interrupted where they would lie on another road. Returns their rects.

    A long path with many side streets can have more sidewalk pieces than geom slots: runs that would
    take the town past ``limit`` geoms are dropped (the path road's come first).
    """
    walk_rects = []
    if pre.sidewalk_width > 0:
        sw = pre.sidewalk_width
        for line, hw in lay.roads:
            for side in (-1, 1):
                edge = _offset(line, side * (hw + 0.5 * sw))
                free = ~_points_in_rects(edge, drivable, inflate=0.45 * sw)
                for s0, s1 in _runs(free, 4):
                    seg = edge[s0:s1]
                    r = _chain_rects(seg, _breakpoints(seg, tol=0.3), 0.5 * sw)
                    if b.n() + len(r) > limit:
                        continue
                    walk_rects.append(r)
                    b.flat(r, _CURB, _CURB, (0.62, 0.61, 0.58), "sidewalk", Texture.TILES, "walkway")
                    walk = seg if side > 0 else seg[::-1]
                    b.lane(walk, sw, LANE_SIDEWALK, line is lay.road_c, side < 0)
    return np.concatenate(walk_rects) if walk_rects else np.zeros((0, 5))


def _crosswalks(b: _Builder, pre: TownPreset, lay: _Layout, limit: int) -> None:
    """Crosswalks where side streets meet the path road: across the side street, beyond the sidewalk."""
    if not pre.crosswalks:
        return
    for line, hw in lay.roads[1:]:
        inside = _points_in_rects(line, lay.road_rects, inflate=pre.sidewalk_width + 0.5)
        for s0, s1 in _runs(inside, 1):
            for idx, sgn in ((s0, -1), (s1 - 1, 1)):
                j = int(np.clip(idx + sgn * 3, 0, len(line) - 1))
                d = line[min(j + 1, len(line) - 1)] - line[max(j - 1, 0)]
                yaw = math.atan2(d[1], d[0]) + 0.5 * math.pi
                r = np.array([[line[j, 0], line[j, 1], hw, 1.5, yaw]])
                if b.n() >= limit:
                    continue
                b.flat(r, _ROAD_TOP + _MARK_THICK, 2 * _MARK_THICK, _WHITE, "crosswalk", Texture.ZEBRA, "ped_crossing")


@dataclasses.dataclass
class _Standing:
    """Candidate standing objects, each with its distance to the path first (the order of acceptance)."""

    buildings: list[tuple[float, np.ndarray, float, tuple]]  # (dist, rect (5,), height, rgb)
    poles: list[tuple[float, np.ndarray]]  # (dist, xy (2,))
    trees: list[tuple[float, np.ndarray, float, float, float, tuple]]  # (dist, xy, trunk height, crown, yaw, rgb)


def _standing_candidates(pre: TownPreset, rng: np.random.Generator, lay: _Layout) -> _Standing:
    """Buildings in rows along every road, poles and street trees along the sidewalks, scattered trees."""
    near = _resample(lay.path, 2.0)

    def dist_to_path(xy: np.ndarray) -> float:
        return float(np.min(np.linalg.norm(near - xy, axis=1)))

    out = _Standing([], [], [])
    for line, hw in lay.roads:
        on_path_road = line is lay.road_c
        front = max(hw + pre.sidewalk_width + pre.setback, pre.apron + 1.0 if on_path_road else 0.0)
        L = np.linalg.norm(np.diff(line, axis=0), axis=1).sum()
        tang = _tangents(line)
        for side, row in ((sd, rw) for sd in (-1, 1) for rw in range(pre.rows)):
            s = rng.uniform(0, pre.building_gap[1])
            row_front = front + row * (pre.building_depth[1] + 4.0)
            while s < L:
                w = rng.uniform(*pre.building_width)
                d = rng.uniform(*pre.building_depth)
                h = rng.uniform(*pre.building_height)
                i = int(np.clip(s + 0.5 * w, 0, len(line) - 1))
                n_ = np.array([-tang[i, 1], tang[i, 0]]) * side
                c = line[i] + n_ * (row_front + 0.5 * d)
                r = np.array([c[0], c[1], 0.5 * w, 0.5 * d, math.atan2(tang[i, 1], tang[i, 0])])
                rgb = _jitter(rng, pre.facade_palette[rng.integers(len(pre.facade_palette))])
                if (lay.lo <= c).all() and (c <= lay.hi).all():
                    out.buildings.append((dist_to_path(c), r, h, rgb))
                s += w + rng.uniform(*pre.building_gap)
        if pre.pole_spacing > 0:
            for side in (-1, 1):
                # Poles and street trees stand on the sidewalk's outer part, clear of pedestrians
                # walking its middle.
                pole_off = max(hw + max(pre.sidewalk_width - 0.3, 0.8), pre.apron + 0.5 if on_path_road else 0.0)
                edge = _offset(line, side * pole_off)
                for i in range(int(rng.uniform(0, pre.pole_spacing)), len(edge), int(pre.pole_spacing)):
                    out.poles.append((dist_to_path(edge[i]), edge[i]))
        if pre.tree_spacing > 0:
            for side in (-1, 1):
                edge = _offset(line, side * (hw + (pre.sidewalk_width - 0.4 if pre.sidewalk_width > 0 else 1.5)))
                for i in range(int(rng.uniform(0, pre.tree_spacing)), len(edge), int(pre.tree_spacing)):
                    p = edge[i]
                    out.trees.append((dist_to_path(p), p, rng.uniform(2.0, 3.5), rng.uniform(1.5, 2.5),
                                      rng.uniform(0, np.pi), _jitter(rng, (0.22, 0.42, 0.18), 0.08)))
    for _ in range(3 * pre.scatter_trees):
        p = rng.uniform(lay.lo, lay.hi)
        out.trees.append((dist_to_path(p), p, rng.uniform(1.5, 4.0), rng.uniform(1.2, 3.5), rng.uniform(0, np.pi),
                          _jitter(rng, (0.22, 0.42, 0.18), 0.08)))
    return out


@dataclasses.dataclass
class _Placer:
    """The one placement test of standing objects: off the ground they may not stand on, apart from
    the objects already placed, and ``clearance`` away from the truck's swept area."""

    swept: np.ndarray  # (N, 2)
    clearance: float
    solid: list[np.ndarray] = dataclasses.field(default_factory=list)  # footprints (5,) placed so far

    def place(self, r: np.ndarray, ground: np.ndarray, ground_margin: float, spacing: float,
              center_only: bool = False) -> bool:
        """Claim footprint ``r (5,)`` if it is free; ``center_only``: only its center must be off ``ground``.

        ``ground (R, 5)`` is kept ``ground_margin`` away, the objects already placed ``spacing``.
        """
        if center_only:
            on_ground = _points_in_rects(r[None, :2], ground, inflate=ground_margin)[0]
        else:
            on_ground = _rects_overlap(r, ground, ground_margin).any()
        if on_ground or (self.solid and _rects_overlap(r, np.stack(self.solid), spacing).any()):
            return False
        if _points_in_rects(self.swept, r[None], inflate=self.clearance).any():
            return False
        self.solid.append(r)
        return True


def _standing_objects(b: _Builder, pre: TownPreset, lay: _Layout, cand: _Standing, drivable: np.ndarray,
                      walks: np.ndarray, config: TownConfig) -> None:
    """Accept candidates nearest-to-the-path first under per-category shares of the remaining geom
    budget, so the objects the cameras see survive a tight budget; leftover slots go to more buildings.

    Buildings keep off roads and sidewalks, poles and trees off roads only (they stand on sidewalks).
    """
    placer = _Placer(lay.swept, config.clearance)
    blocked = np.concatenate([drivable, walks])
    buildings = sorted(cand.buildings, key=lambda c: c[0])

    def building(r, h, rgb):
        b.geom(GeomType.BOX, (r[2], r[3], 0.5 * h), (r[0], r[1], 0.5 * h), r[4], rgb, "building", Texture.FACADE)

    remaining = config.max_geoms - b.n()
    share = {"building": int(0.5 * remaining), "pole": int(0.15 * remaining)}
    used = 0
    for _, r, h, rgb in buildings:
        if used >= share["building"]:
            break
        if placer.place(r, blocked, 0.3, 0.3):
            building(r, h, rgb)
            used += 1
    height = 12.0 if pre.apron > 0 else 7.0
    used = 0
    for _, p in sorted(cand.poles, key=lambda c: c[0]):
        if used >= share["pole"]:
            break
        if placer.place(np.array([p[0], p[1], 0.15, 0.15, 0.0]), drivable, 0.2, 0.2, center_only=True):
            b.geom(GeomType.CAPSULE, (0.12, 0.5 * height, 0.0), (p[0], p[1], 0.5 * height), 0.0,
                   (0.35, 0.36, 0.38), "pole", Texture.PLAIN)
            used += 1
    for _, p, trunk_h, crown, yaw, green in sorted(cand.trees, key=lambda c: c[0]):
        if config.max_geoms - b.n() < 2:
            break
        if placer.place(np.array([p[0], p[1], crown, crown, 0.0]), drivable, 0.1, 0.2):
            b.geom(GeomType.CAPSULE, (0.18, 0.5 * trunk_h, 0.0), (p[0], p[1], 0.5 * trunk_h), 0.0,
                   (0.36, 0.26, 0.16), "vegetation", Texture.PLAIN)
            b.geom(GeomType.ELLIPSOID, (crown, crown, 0.8 * crown), (p[0], p[1], trunk_h + 0.6 * crown), yaw,
                   green, "vegetation", Texture.GRASS)
    for _, r, h, rgb in buildings:  # placed ones overlap themselves: only new buildings get in
        if b.n() >= config.max_geoms:
            break
        if placer.place(r, blocked, 0.3, 0.3):
            building(r, h, rgb)


def build_town(name: str, key: jax.Array, path_xy, config: TownConfig = TownConfig()) -> Town:
    """Lay out town ``name`` so that the reference path ``path_xy (P, 2)`` lies on its road network.

    Args:
      name: one of :data:`TOWN_NAMES`.
      key: a JAX PRNG key; the town is a deterministic function of it.
      path_xy: ``(P, 2)`` world positions of the tractor rear axle along the maneuver (numpy or JAX).
      config: array sizes and margins.

    Returns:
      A :class:`Town` whose arrays have fixed shapes given by ``config`` (G = max_geoms,
      L = max_lanes, K = lane_points).

    Raises:
      ValueError: unknown town, malformed path, or a road network that does not fit ``max_geoms``.
    """
    path = _check_inputs(name, path_xy, config)
    pre = PRESETS[name]
    rng = np.random.default_rng(_seed_of(key))
    b = _Builder()
    lay = _path_road(b, pre, rng, path, config)
    _side_streets(b, pre, rng, lay, config)
    drivable = np.concatenate(lay.drivable)
    b.essential = b.n()
    if b.essential > config.max_geoms:
        raise ValueError(f"{name}: the road network needs {b.essential} geoms, more than max_geoms="
                         f"{config.max_geoms}; raise TownConfig.max_geoms or shorten the path")
    # Sidewalks and crosswalks leave an eighth of the geom slots to the standing objects.
    limit = config.max_geoms - config.max_geoms // 8
    walks = _sidewalks(b, pre, lay, drivable, limit)
    _crosswalks(b, pre, lay, limit)
    _standing_objects(b, pre, lay, _standing_candidates(pre, rng, lay), drivable, walks, config)
    return _finish(b, config, name, np.concatenate([lay.lo, lay.hi]))


def _finish(b: _Builder, config: TownConfig, name: str, bounds: np.ndarray) -> Town:
    G, L, K = config.max_geoms, config.max_lanes, config.lane_points
    n = b.n()
    pad = G - n

    def padded(key, fill):
        arr = np.asarray(b.g[key])
        return np.concatenate([arr, np.broadcast_to(fill, (pad,) + arr.shape[1:])]) if pad else arr

    geoms = Geoms(
        type=np.asarray(padded("type", GeomType.BOX), np.int32),
        size=np.asarray(padded("size", np.zeros(3)), np.float32),
        pos=np.asarray(padded("pos", np.array([0.0, 0.0, _PAD_Z])), np.float32),
        mat=np.asarray(padded("mat", np.eye(3)), np.float32),
        rgba=np.asarray(padded("rgba", np.zeros(4)), np.float32),
        seg=np.asarray(padded("seg", SEG_ID["void"]), np.int32),
        instance=np.full((G,), -1, np.int32),
        texture=np.asarray(padded("texture", Texture.PLAIN), np.int32),
    )
    # Vehicle lanes of the path road first, then side streets, then sidewalks; extra lanes are dropped.
    order = sorted(range(len(b.lanes)), key=lambda i: (b.lanes[i][2], not b.lanes[i][3]))[:L]
    xy = np.zeros((L, K, 2))
    length = np.zeros(L)
    width = np.zeros(L)
    kind = np.zeros(L, np.int32)
    on_path = np.zeros(L, bool)
    forward = np.zeros(L, bool)
    valid = np.zeros(L, bool)
    for j, i in enumerate(order):
        poly, w, k, op, fw = b.lanes[i]
        seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        t = np.linspace(0.0, s[-1], K)
        xy[j] = np.stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])], -1)
        length[j], width[j], kind[j], on_path[j], forward[j], valid[j] = s[-1], w, k, op, fw, True
    lanes = RoadNetwork(
        lane_xy=np.asarray(xy, np.float32), length=np.asarray(length, np.float32),
        width=np.asarray(width, np.float32), kind=np.asarray(kind), on_path=np.asarray(on_path),
        forward=np.asarray(forward), valid=np.asarray(valid),
    )
    rects = np.asarray(b.rects).reshape(-1, 5)
    rects_m = MapRects(
        center=np.asarray(rects[:, :2], np.float32), half=np.asarray(rects[:, 2:4], np.float32),
        yaw=np.asarray(rects[:, 4], np.float32), layer=np.asarray(np.asarray(b.rect_layer, np.int32)),
        valid=np.ones(len(rects), bool),
    )
    return Town(geoms=geoms, lanes=lanes, map_rects=rects_m, bounds=np.asarray(bounds, np.float32), name=name)


def num_geoms(town: Town) -> int:
    """Number of real (non-padding) geoms of a town."""
    return int(np.sum(np.asarray(town.geoms.rgba)[:, 3] > 0))


def rasterize_map(town: Town, resolution: float = 0.2) -> SemanticMap:
    """Rasterize the town's semantic layers over ``town.bounds`` at ``resolution`` m/px.

    Returns a :class:`SemanticMap` with ``layers (5, H, W)`` bool (see the module docstring for
    the pixel frame). 0.2 m/px over a 500 m x 500 m town is 2500 x 2500 px per layer; the binary
    PNGs compress to a few hundred kB.
    """
    if not (0.01 <= resolution <= 10.0):
        raise ValueError(f"resolution must be within [0.01, 10] m/px, got {resolution}")
    x0, y0, x1, y1 = (float(v) for v in np.asarray(town.bounds))
    W = int(math.ceil((x1 - x0) / resolution))
    H = int(math.ceil((y1 - y0) / resolution))
    if W * H * len(MAP_LAYERS) > 2e9:
        raise ValueError(f"map of {H}x{W} px per layer is too large; use a coarser resolution")
    layers = np.zeros((len(MAP_LAYERS), H, W), bool)
    R = np.asarray(town.map_rects.center)
    half = np.asarray(town.map_rects.half)
    yaw = np.asarray(town.map_rects.yaw)
    lay = np.asarray(town.map_rects.layer)
    valid = np.asarray(town.map_rects.valid)
    for i in np.nonzero(valid)[0]:
        # Lines thinner than a pixel would rasterize as dots: widen them to ~0.71 px half-width.
        hx, hy = np.maximum(half[i], 0.71 * resolution)
        rect = np.array([R[i, 0], R[i, 1], hx, hy, yaw[i]])
        corners = _rect_corners(rect[None])[0]
        cmin = np.floor((corners.min(0) - [x0, y0]) / resolution).astype(int)
        cmax = np.ceil((corners.max(0) - [x0, y0]) / resolution).astype(int)
        c0, r0 = np.maximum(cmin, 0)
        c1, r1 = np.minimum(cmax, [W, H])
        if c1 <= c0 or r1 <= r0:
            continue
        xs = x0 + (np.arange(c0, c1) + 0.5) * resolution
        ys = y0 + (np.arange(r0, r1) + 0.5) * resolution  # r here counts from the south edge
        gx, gy = np.meshgrid(xs, ys)
        inside = _points_in_rects(np.stack([gx.ravel(), gy.ravel()], -1), rect[None]).reshape(gx.shape)
        layers[lay[i], H - r1 : H - r0, c0:c1] |= inside[::-1]
    return SemanticMap(layers=layers, origin=(x0, y0), resolution=float(resolution))


# Appearance randomization: what a town's surfaces look like, drawn per scene (domain randomization)

APPEARANCE_SEGS: tuple[str, ...] = ("ground", "road", "sidewalk", "building")
"""The surfaces :func:`randomize_appearance` repaints; markings, poles, vegetation and agents keep
their look."""

# Per surface: the textures drawn from (uniformly) and the HSV ranges of the base colour. Wide,
# generic ranges over what the renderer offers, not any preset's values: the test towns' looks are
# not copied into training, only the variety that makes a town's palette and texture no label.
_APPEARANCE = {
    "ground": ((Texture.PLAIN, Texture.GRASS, Texture.ASPHALT), (0.0, 1.0), (0.0, 0.5), (0.25, 0.7)),
    "road": ((Texture.PLAIN, Texture.ASPHALT), (0.0, 1.0), (0.0, 0.08), (0.2, 0.6)),
    "sidewalk": ((Texture.PLAIN, Texture.TILES), (0.0, 1.0), (0.0, 0.15), (0.4, 0.8)),
    "building": ((Texture.FACADE,), (0.0, 1.0), (0.0, 0.6), (0.2, 0.9)),
}


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(N,)`` hue, saturation, value in [0, 1] -> ``(N, 3)`` RGB in [0, 1]."""
    k = np.mod(np.stack([5.0 + 6.0 * h, 3.0 + 6.0 * h, 1.0 + 6.0 * h], -1), 6.0)
    return v[:, None] - (v * s)[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def randomize_appearance(town: Town, key: jax.Array, textures: bool = True) -> Town:
    """``town`` with the look of its ground, roads, sidewalks and building facades drawn afresh.

    Per surface class of :data:`APPEARANCE_SEGS`, one texture (plain, or the class's procedural
    ones; with ``textures=False`` each surface keeps its own) and one base colour for the whole
    town; each building its own colour. Geometry, classes,
    instances and everything else are unchanged, so the scene's layout, agents, LiDAR and labels
    are those of the town as built; only its camera images change. Padding slots stay padding.
    Deterministic in ``key``. NumPy leaves, as :func:`build_town` returns.
    """
    rng = np.random.default_rng(_seed_of(key))
    g = town.geoms
    seg = np.asarray(g.seg)
    rgba = np.array(g.rgba, np.float32)
    texture = np.array(g.texture, np.int32)
    live = rgba[:, 3] > 0
    for name in APPEARANCE_SEGS:
        kinds, *ranges = _APPEARANCE[name]
        sel = live & (seg == SEG_ID[name])
        # One draw per class, then per geom for buildings: a town's blocks differ, its roads do not.
        n = int(sel.sum()) if name == "building" else 1
        h, s, v = (rng.uniform(lo, hi, n) for lo, hi in ranges)
        rgb = _hsv_to_rgb(h, s, v)
        # Drawn either way, so a town gets the same colours with or without its textures kept.
        kind = int(kinds[rng.integers(len(kinds))])
        if textures:
            texture[sel] = kind
        rgba[sel, :3] = rgb if name == "building" else rgb[0]
    return town.replace(geoms=g.replace(rgba=rgba, texture=texture))
