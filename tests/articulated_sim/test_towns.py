"""Towns: the path lies on a road, nothing stands in the truck's way, layers and rasters agree."""

import jax
import numpy as np
import pytest
from world_helpers import kinematic_trajectory, lane_change_path, right_turn_path, uturn_path

from articulated_sim import towns
from articulated_sim.types import SEG_ID, GeomType, Texture

STANDING = (SEG_ID["building"], SEG_ID["pole"], SEG_ID["vegetation"])


@pytest.fixture(scope="module")
def built():
    """Every preset on a U-turn, plus two urban towns on a right turn."""
    out = {}
    for name in towns.TOWN_NAMES:
        out[(name, "uturn")] = towns.build_town(name, jax.random.key(3), uturn_path())
    for name in ("Town03", "Town05"):
        out[(name, "right")] = towns.build_town(name, jax.random.key(4), right_turn_path())
    return out


def _paths():
    return {"uturn": uturn_path(), "right": right_turn_path()}


def test_fixed_shapes_and_padding(built):
    cfg = towns.TownConfig()
    for town in built.values():
        g = town.geoms
        assert g.type.shape == (cfg.max_geoms,) and g.mat.shape == (cfg.max_geoms, 3, 3)
        assert town.lanes.lane_xy.shape == (cfg.max_lanes, cfg.lane_points, 2)
        n = towns.num_geoms(town)
        assert 30 < n <= cfg.max_geoms
        alpha = np.asarray(g.rgba)[:, 3]
        # Padding sits after the real geoms, invisible and far below the ground.
        assert np.all(alpha[:n] > 0) and np.all(alpha[n:] == 0)
        assert np.all(np.asarray(g.pos)[n:, 2] < -100)
        assert set(np.unique(np.asarray(g.type)[:n])) <= set(GeomType) - {GeomType.CYLINDER}
        assert np.all(np.isfinite(np.asarray(g.pos))) and np.all(np.asarray(g.size) >= 0)


def test_deterministic_and_seeded():
    p = uturn_path()
    a = towns.build_town("Town01", jax.random.key(7), p)
    b = towns.build_town("Town01", jax.random.key(7), p)
    c = towns.build_town("Town01", jax.random.key(8), p)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.geoms.pos), np.asarray(c.geoms.pos))


def test_path_lies_on_a_lane_of_the_town(built):
    for (name, pname), town in built.items():
        path = _paths()[pname]
        lanes = town.lanes
        sel = np.asarray(lanes.valid & lanes.on_path & lanes.forward)
        assert sel.any(), name
        d = np.min([_dist_to_polyline(path, poly) for poly in np.asarray(lanes.lane_xy)[sel]], axis=0)
        assert d.max() < 0.5, (name, pname, d.max())
        smap = towns.rasterize_map(town, resolution=0.25)
        rc = smap.world_to_pixel(path)
        assert smap.layers[towns.LAYER_ID["drivable_area"], rc[:, 0], rc[:, 1]].all(), name


def _dist_to_polyline(p, poly):
    """Distance of points (N, 2) to a polyline (K, 2), over its segments."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", p[:, None] - a[None], ab) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - closest, axis=-1).min(1)


def _truck_footprint_points(traj, truck=towns.TruckFootprint()):
    """Points on the outline and inside of the tractor and trailer boxes at every frame (N, 2)."""
    out = []
    traj = jax.tree.map(lambda x: x[::2], traj)
    for T, front, rear in ((traj.T_world_tractor, truck.tractor_front, truck.tractor_rear),
                           (traj.T_world_trailer, truck.trailer_front, truck.trailer_rear)):
        T = np.asarray(T)
        u, v = np.meshgrid(np.linspace(rear, front, 17), np.linspace(-truck.width / 2, truck.width / 2, 3))
        local = np.stack([u.ravel(), v.ravel()], -1)
        R = T[:, :2, :2]
        out.append((np.einsum("tij,nj->tni", R, local) + T[:, None, :2, 3]).reshape(-1, 2))
    return np.concatenate(out)


def test_nothing_standing_in_the_truck_swept_area(built):
    footprints = {}
    for pname, path in _paths().items():
        traj = kinematic_trajectory(path, speed=5.0, frames=int(len(path) / 5.0 / 0.1 * 0.95))
        footprints[pname] = _truck_footprint_points(traj).astype(np.float32)
    for (name, pname), town in built.items():
        pts = footprints[pname]
        g = town.geoms
        seg, typ = np.asarray(g.seg), np.asarray(g.type)
        pos, size, mat = np.asarray(g.pos), np.asarray(g.size), np.asarray(g.mat)
        alpha = np.asarray(g.rgba)[:, 3]
        # The median barrier of a divided highway stands up too: the truck must not cross it.
        tall_divider = (seg == SEG_ID["road_divider"]) & (pos[:, 2] + size[:, 2] > 0.3)
        idx = np.nonzero((alpha > 0) & (np.isin(seg, STANDING) | tall_divider))[0]
        assert len(idx) > 0
        rel = pts[:, None, :] - pos[None, idx, :2]  # (N, g, 2)
        m = mat[idx, :2, :2]
        lx = rel[..., 0] * m[:, 0, 0] + rel[..., 1] * m[:, 1, 0]
        ly = rel[..., 0] * m[:, 0, 1] + rel[..., 1] * m[:, 1, 1]
        margin = 0.3
        in_box = (np.abs(lx) < size[idx, 0] + margin) & (np.abs(ly) < size[idx, 1] + margin)
        in_disc = np.linalg.norm(rel, axis=-1) < size[idx, 0] + margin
        hit = np.where(typ[idx] == 6, in_box, in_disc)
        assert not hit.any(), (name, pname, seg[idx[hit.any(0)]])


def test_raster_frame_and_layers(built):
    town = built[("Town05", "right")]
    res = 0.25
    smap = towns.rasterize_map(town, resolution=res)
    C, H, W = smap.layers.shape
    assert C == len(towns.MAP_LAYERS) and smap.names == towns.MAP_LAYERS
    x0, y0, x1, y1 = np.asarray(town.bounds)
    assert W == int(np.ceil((x1 - x0) / res)) and H == int(np.ceil((y1 - y0) / res))
    # Row 0 is the north edge; column 0 the west edge.
    np.testing.assert_array_equal(smap.world_to_pixel(np.array([x0 + 0.01, y0 + H * res - 0.01])), [0, 0])
    np.testing.assert_array_equal(smap.world_to_pixel(np.array([x0 + 0.01, y0 + 0.01])), [H - 1, 0])
    for layer in ("drivable_area", "walkway", "road_divider", "ped_crossing"):
        assert smap.layers[towns.LAYER_ID[layer]].any(), layer
    np.testing.assert_array_equal(smap.layer_dict()["walkway"], smap.layers[towns.LAYER_ID["walkway"]])
    # Sidewalks are cut where roads run; building centers are never drivable.
    drive = smap.layers[towns.LAYER_ID["drivable_area"]]
    walk = smap.layers[towns.LAYER_ID["walkway"]]
    assert (drive & walk).sum() < 0.05 * walk.sum()
    g = town.geoms
    bld = (np.asarray(g.seg) == SEG_ID["building"]) & (np.asarray(g.rgba)[:, 3] > 0)
    rc = smap.world_to_pixel(np.asarray(g.pos)[bld, :2])
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < H) & (rc[:, 1] >= 0) & (rc[:, 1] < W)
    assert not drive[rc[inside, 0], rc[inside, 1]].any()
    # A coarser raster covers the same area with proportionally fewer pixels.
    coarse = towns.rasterize_map(town, resolution=2 * res)
    frac = lambda m: m.layers[0].mean()  # noqa: E731
    assert abs(frac(coarse) - frac(smap)) < 0.02


def test_presets_differ_as_described(built):
    def textured_fraction(town):
        n = towns.num_geoms(town)
        return np.mean(np.asarray(town.geoms.texture)[:n] != Texture.PLAIN)

    hw, dt = built[("Town04", "uturn")], built[("Town10", "uturn")]
    road = np.asarray(hw.geoms.seg) == SEG_ID["road"]
    assert np.all(np.asarray(hw.geoms.texture)[road] == Texture.PLAIN)  # the texture-poor highway
    assert textured_fraction(hw) < textured_fraction(dt)

    def tallest(t):
        return float(np.max(2 * np.asarray(t.geoms.size)[:, 2] * (np.asarray(t.geoms.seg) == SEG_ID["building"])))

    assert tallest(dt) > 2 * tallest(built[("Town07", "uturn")])  # downtown towers vs rural houses
    for town in built.values():
        seg = set(np.unique(np.asarray(town.geoms.seg)[: towns.num_geoms(town)]).tolist())
        assert {SEG_ID["ground"], SEG_ID["road"], SEG_ID["building"]} <= seg, town.name


def test_lane_change_crosses_lanes_of_a_straight_road():
    path = lane_change_path(shift=3.5)
    line, lateral = towns.lane_reference(path)
    np.testing.assert_allclose(line[:, 1], 0.0, atol=0.01)  # the S-curve is straightened out
    assert abs(lateral[-1] - 3.5) < 0.05 and abs(lateral[0]) < 1e-9
    # Turns are no lane changes: the reference is the path itself.
    _, lat_turn = towns.lane_reference(uturn_path())
    assert np.abs(lat_turn).max() < 1e-6
    for name in ("Town01", "Town04"):  # one lane per direction grows a second one; the highway has two
        town = towns.build_town(name, jax.random.key(0), path)
        lanes = town.lanes
        sel = np.asarray(lanes.valid & lanes.on_path & lanes.forward) & (np.asarray(lanes.kind) == towns.LANE_VEHICLE)
        xy = np.asarray(lanes.lane_xy)[sel]
        assert len(xy) >= 2
        # The path starts on one forward lane and ends on another, both straight.
        start = np.min([_dist_to_polyline(path[:1], poly)[0] for poly in xy])
        end_d = [_dist_to_polyline(path[-1:], poly)[0] for poly in xy]
        assert start < 0.1 and min(end_d) < 0.3
        assert np.argmin(end_d) != np.argmin([_dist_to_polyline(path[:1], poly)[0] for poly in xy])
        assert np.all(np.ptp(xy[..., 1], axis=1) < 0.01)


@pytest.mark.parametrize(
    "name, path, match",
    [
        ("Town99", uturn_path(), "unknown town"),
        ("Town01", np.zeros((5, 3)), "shape"),
        ("Town01", np.full((5, 2), np.nan), "NaN"),
        ("Town01", np.zeros((5, 2)), "1 m"),
    ],
)
def test_bad_input_raises(name, path, match):
    with pytest.raises(ValueError, match=match):
        towns.build_town(name, jax.random.key(0), path)


def test_too_small_geom_budget_raises():
    with pytest.raises(ValueError, match="max_geoms"):
        towns.build_town("Town05", jax.random.key(0), right_turn_path(), towns.TownConfig(max_geoms=64))


def test_sidewalks_that_overflow_the_geom_budget_are_dropped():
    # Regression: sidewalks and crosswalks were laid out after the budget check, so a long path with
    # many side streets overflowed max_geoms and _finish crashed ("broadcast shape must be non-negative").
    cfg = towns.TownConfig(max_geoms=128)
    town = towns.build_town("Town05", jax.random.key(4), right_turn_path(), cfg)
    full = towns.build_town("Town05", jax.random.key(4), right_turn_path())
    seg = np.asarray(town.geoms.seg)[: towns.num_geoms(town)]
    assert town.geoms.type.shape == (cfg.max_geoms,) and towns.num_geoms(town) <= cfg.max_geoms
    n_walk = int(np.sum(seg == SEG_ID["sidewalk"]))
    assert 0 < n_walk < int(np.sum(np.asarray(full.geoms.seg) == SEG_ID["sidewalk"]))
    assert np.isin(seg, STANDING).any()  # the reserve keeps room for buildings, poles, trees
    lanes = town.lanes
    # The path road's sidewalks come first, so pedestrians still walk beside the truck.
    assert np.any(np.asarray(lanes.valid & lanes.on_path) & (np.asarray(lanes.kind) == towns.LANE_SIDEWALK))


def test_randomize_appearance_repaints_surfaces_and_keeps_the_layout(built):
    town = built[("Town02", "uturn")]
    a = towns.randomize_appearance(town, jax.random.key(1))
    b = towns.randomize_appearance(town, jax.random.key(1))
    c = towns.randomize_appearance(town, jax.random.key(2))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    g0, g1, g2 = town.geoms, a.geoms, c.geoms
    for field in ("type", "size", "pos", "mat", "seg", "instance"):
        np.testing.assert_array_equal(np.asarray(getattr(g1, field)), np.asarray(getattr(g0, field)), err_msg=field)
    np.testing.assert_array_equal(np.asarray(g1.rgba)[:, 3], np.asarray(g0.rgba)[:, 3])  # padding stays padding
    seg, live = np.asarray(g0.seg), np.asarray(g0.rgba)[:, 3] > 0
    painted = live & np.isin(seg, [SEG_ID[s] for s in towns.APPEARANCE_SEGS])
    # Everything else keeps its look; the surfaces get new colours, in range, and a texture their class offers.
    np.testing.assert_array_equal(np.asarray(g1.rgba)[~painted], np.asarray(g0.rgba)[~painted])
    np.testing.assert_array_equal(np.asarray(g1.texture)[~painted], np.asarray(g0.texture)[~painted])
    rgb1, rgb2 = np.asarray(g1.rgba)[painted, :3], np.asarray(g2.rgba)[painted, :3]
    assert np.all((rgb1 >= 0) & (rgb1 <= 1)) and not np.allclose(rgb1, np.asarray(g0.rgba)[painted, :3])
    assert not np.allclose(rgb1, rgb2)
    for name in ("ground", "road", "building"):
        sel = live & (seg == SEG_ID[name])
        assert sel.any(), name
        assert set(np.asarray(g1.texture)[sel].tolist()) <= {int(t) for t in towns._APPEARANCE[name][0]}, name
    road = live & (seg == SEG_ID["road"])
    assert len(np.unique(np.asarray(g1.rgba)[road, :3], axis=0)) == 1  # one road colour per town
    buildings = live & (seg == SEG_ID["building"])
    assert len(np.unique(np.asarray(g1.rgba)[buildings, :3], axis=0)) == buildings.sum()  # each block its own
    # Over keys the road texture takes both of its kinds: the plain (texture-poor) one is in training.
    kinds = {int(np.asarray(towns.randomize_appearance(town, jax.random.key(k)).geoms.texture)[road][0])
             for k in range(12)}
    assert kinds == {int(Texture.PLAIN), int(Texture.ASPHALT)}


def test_randomize_appearance_can_keep_the_textures(built):
    town = built[("Town01", "uturn")]
    full = towns.randomize_appearance(town, jax.random.key(5))
    colours = towns.randomize_appearance(town, jax.random.key(5), textures=False)
    np.testing.assert_array_equal(np.asarray(colours.geoms.texture), np.asarray(town.geoms.texture))
    # The same colours as with the textures drawn: one draw order either way.
    np.testing.assert_array_equal(np.asarray(colours.geoms.rgba), np.asarray(full.geoms.rgba))
    assert not np.array_equal(np.asarray(colours.geoms.rgba), np.asarray(town.geoms.rgba))
