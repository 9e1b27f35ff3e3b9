"""itrs_ros.core.perception: depth maps, pick point and EHCPBU from a voxel grid alone."""

import time

from itrs_ros.core import perception as P
import numpy as np
import pytest

RES = 0.05
SX, SY, SZ = 50, 80, 54          # 2.5 m x 4.0 m x 2.7 m


def scene(boxes):
    """Hand-built sensor grid: boxes as voxel index ranges ((x0, x1), (y0, y1), (z0, z1))."""
    solid = np.zeros((SX, SY, SZ), dtype=bool)
    for (x0, x1), (y0, y1), (z0, z1) in boxes:
        solid[x0:x1, y0:y1, z0:z1] = True
    occ = np.full((SX, SY, SZ), P.FREE, dtype=np.uint8)
    hit = solid.any(axis=1)
    first = np.argmax(solid, axis=1)
    for ix, iz in zip(*np.nonzero(hit)):
        occ[ix, first[ix, iz], iz] = P.OCCUPIED
        occ[ix, first[ix, iz] + 1:, iz] = P.UNKNOWN
    return occ


def test_depth_map_of_single_box_matches_expected_cells():
    # Box over x voxels 20..29 (1.0-1.5 m), y from voxel 40 (2.0 m), z voxels 0..9 (0-0.5 m).
    occ = scene([((20, 30), (40, 48), (0, 10))])
    f = P.features_from_grid(occ, RES, (0.0, 0.0, 0.0))
    assert f.depth_full.shape == (54, 54) and f.depth.shape == (8, 8)
    expected = np.ones((54, 54), dtype=np.float32)
    for r in range(54):
        z = 2.7 - (r + 0.5) * 2.7 / 54          # row 0 = top
        for c in range(54):
            x = (c + 0.5) * 2.5 / 54
            if 1.0 <= x < 1.5 and 0.0 <= z < 0.5:
                expected[r, c] = 40 / 80          # 2.0 m of 4.0 m depth
    np.testing.assert_array_equal(f.depth_full, expected)
    assert np.count_nonzero(f.depth_full < 1) == 10 * 10
    # 8x8: only the bottom row's middle blocks see the box; the top rows see nothing.
    assert np.all(f.depth[:6] == 1.0)
    assert f.depth[7].min() < 1.0 and f.depth[7, 0] == 1.0 and f.depth[7, 7] == 1.0


def test_pick_point_and_ehcpbu_on_single_box():
    occ = scene([((20, 30), (40, 48), (0, 10))])
    f = P.features_from_grid(occ, RES, (0.0, 0.0, 0.0))
    assert f.pick_valid
    # Plunger top edge on the box top (0.5 m), centred on the box (1.25 m), on its face.
    np.testing.assert_allclose(f.pick_point, [1.25, 2.0, 0.5 - P.PLUNGER_HEIGHT / 2])
    # Prism: the box's 10 x-cells (the plunger's others see FREE rays), the z-cells of
    # the plunger that hold the box, GRAB_DEPTH deep: all non-free.
    nz = round(min(P.PLUNGER_HEIGHT, 0.5) / RES)
    ny = round(P.GRAB_DEPTH / RES)
    assert f.ehcpbu == pytest.approx(10 * nz * ny * RES ** 3 / P.BOX_VOLUME)
    half = P.features_from_grid(scene([((20, 30), (40, 48), (0, 10)),
                                       ((30, 50), (48, 56), (0, 10))]),
                                RES, (0.0, 0.0, 0.0))
    assert half.pick_point[1] == pytest.approx(2.0)     # the nearer box is the front
    assert half.ehcpbu == pytest.approx(f.ehcpbu)       # the recessed box is not counted


def test_pick_prefers_the_highest_front_box_over_floor_boxes():
    wall = ((0, 50), (40, 48), (0, 30))           # front wall, 1.5 m high
    fallen = ((5, 13), (25, 33), (0, 5))          # a fallen box 0.75 m in front of it
    occ = scene([wall, fallen])
    f = P.features_from_grid(occ, RES, (0.0, 0.0, 0.0))
    assert f.pick_point[1] == pytest.approx(2.0)
    assert f.pick_point[2] == pytest.approx(1.5 - P.PLUNGER_HEIGHT / 2)
    low = P.pick_location(occ, RES, (0, 0, 0), target_z=0.4)
    assert low.valid and low.point[2] == pytest.approx(0.4) and low.point[1] == pytest.approx(2.0)


def test_ehcpbu_is_zero_on_empty_trailer():
    occ = np.zeros((SX, SY, SZ), dtype=np.uint8)
    f = P.features_from_grid(occ, RES, (0.0, 0.0, 0.0))
    assert f.ehcpbu == 0.0 and not f.pick_valid
    assert np.all(f.depth == 1.0) and f.occupied_fraction == 0.0


def test_occlusion_hides_a_box_behind_another():
    front = ((10, 40), (20, 28), (0, 20))
    behind = ((15, 25), (50, 58), (0, 10))        # fully hidden by the front box
    occ = scene([front, behind])
    assert np.all(occ[15:25, 50:58, 0:10] == P.UNKNOWN)
    assert np.all(occ[10:40, 20, 0:20] == P.OCCUPIED)
    assert np.all(occ[10:40, 21:, 0:20] == P.UNKNOWN)
    assert np.all(occ[10:40, :20, 0:20] == P.FREE)
    f = P.features_from_grid(occ, RES, (0.0, 0.0, 0.0))
    g = P.features_from_grid(scene([front]), RES, (0.0, 0.0, 0.0))
    np.testing.assert_array_equal(f.depth_full, g.depth_full)   # the hidden box is unseen


def test_feature_vector_is_depth_then_ehcpbu():
    occ = scene([((20, 30), (40, 48), (0, 10))])
    f = P.features_from_grid(occ, RES, (0.0, 0.0, 0.0))
    x = P.feature_vector(f)
    assert P.FEATURE_DIM == 65 and x.shape == (65,) and x.dtype == np.float32
    np.testing.assert_array_equal(x[:64], f.depth.reshape(-1))
    assert x[64] == np.float32(f.ehcpbu)


def test_accepts_flat_message_data_with_shape():
    occ = scene([((20, 30), (40, 48), (0, 10))])
    a = P.features_from_grid(occ, RES, (0.0, 0.0, 0.0))
    b = P.features_from_grid(occ.tobytes(), RES, (0.0, 0.0, 0.0), shape=occ.shape)
    c = P.features_from_grid(list(occ.reshape(-1)), RES, [0, 0, 0], shape=occ.shape)
    for other in (b, c):
        np.testing.assert_array_equal(a.depth_full, other.depth_full)
        assert a.ehcpbu == other.ehcpbu


@pytest.mark.parametrize('kwargs, match', [
    ({'occupancy': np.zeros(100, np.uint8), 'shape': (5, 5, 5)}, 'shape'),
    ({'occupancy': np.zeros((4, 4)), }, 'dtype|3-D'),
    ({'occupancy': np.zeros((4, 4), np.uint8)}, '3-D'),
    ({'occupancy': np.full((4, 4, 4), 3, np.uint8)}, 'found 3'),
    ({'occupancy': np.zeros((4, 4, 4), np.float32)}, 'dtype'),
    ({'resolution': 0.0}, 'resolution'),
    ({'resolution': -0.05}, 'resolution'),
    ({'resolution': float('nan')}, 'resolution'),
    ({'origin': (0.0, float('nan'), 0.0)}, 'origin'),
    ({'origin': (0.0, 0.0)}, 'origin'),
    ({'shape': (4, 4)}, 'shape'),
])
def test_rejects_invalid_grids(kwargs, match):
    args = {'occupancy': np.zeros((4, 4, 4), np.uint8), 'resolution': RES, 'origin': (0, 0, 0)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        P.features_from_grid(args.pop('occupancy'), args.pop('resolution'), args.pop('origin'),
                             **args)


def test_features_of_a_large_grid_are_fast():
    rng = np.random.default_rng(0)
    boxes = [((int(x), int(x) + 8), (int(y), int(y) + 8), (int(z), int(z) + 6))
             for x, y, z in zip(rng.integers(0, 42, 80), rng.integers(10, 70, 80),
                                rng.integers(0, 48, 80))]
    occ = np.zeros((SX, 300, SZ), np.uint8)        # a 15 m trailer
    occ[:, :SY] = scene(boxes)
    P.features_from_grid(occ, RES, (0, 0, 0))
    t0 = time.perf_counter()
    for _ in range(5):
        P.features_from_grid(occ, RES, (0, 0, 0))
    per = (time.perf_counter() - t0) / 5
    assert per < 0.2, f'{per * 1e3:.1f} ms per observation'   # target 50 ms, loaded machine
