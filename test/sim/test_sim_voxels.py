"""sim_bridge.voxels: the sensor model's grid of boxes (occlusion along +y)."""

import math

from itrs_ros.core import perception as P
import numpy as np
import pytest
from sim_bridge.voxels import voxelize

IDENT = [0.0, 0.0, 0.0, 1.0]


def yaw(a):
    return [0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]


def test_single_box_occupies_its_front_voxels_and_hides_its_body():
    # 0.5 x 0.4 x 0.5 m box at x 1.0-1.5, y 2.0-2.4, z 0-0.5.
    occ, res, org = voxelize([[0.5, 0.4, 0.5]], [[1.25, 2.2, 0.25]], [IDENT], 2.5, 4.0, 2.7, 0.05)
    assert occ.shape == (50, 80, 54) and occ.dtype == np.uint8 and res == 0.05
    np.testing.assert_array_equal(org, [0, 0, 0])
    assert np.all(occ[20:30, 40, 0:10] == P.OCCUPIED)
    assert np.count_nonzero(occ == P.OCCUPIED) == 100
    assert np.all(occ[20:30, :40, 0:10] == P.FREE)
    assert np.all(occ[20:30, 41:, 0:10] == P.UNKNOWN)
    rays = np.ones((50, 54), bool)
    rays[20:30, 0:10] = False
    assert np.all(occ.transpose(0, 2, 1)[rays] == P.FREE)      # unblocked rays see nothing


def test_nearer_box_occludes_a_farther_one():
    sizes = [[0.5, 0.4, 0.5], [0.3, 0.3, 0.3]]
    pos = [[1.25, 1.2, 0.25], [1.25, 3.0, 0.15]]
    occ, _, _ = voxelize(sizes, pos, [IDENT, IDENT], 2.5, 4.0, 2.7, 0.05)
    assert np.all(occ[22:28, 57:63, 0:6] == P.UNKNOWN)
    assert np.count_nonzero(occ == P.OCCUPIED) == 100


def test_rotated_box_surface_follows_its_corner():
    # Yawed 45 deg: the nearest point of its footprint is the corner on the centre line.
    occ, _, _ = voxelize([[0.4, 0.4, 0.4]], [[1.25, 2.0, 0.2]], [yaw(math.pi / 4)],
                         2.5, 4.0, 2.7, 0.05)
    first = P.first_surface(occ)
    half_diag = 0.2 * math.sqrt(2)
    ray = int(1.25 / 0.05)          # x centre 1.275 m: 0.025 m off the corner
    assert first[ray, 0] == math.floor((2.0 - half_diag + 0.025) / 0.05)
    assert first[ray - 4, 0] > first[ray, 0]     # the face recedes away from the corner


def test_empty_trailer_is_all_free():
    occ, _, _ = voxelize(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), 2.5, 3.0, 2.7, 0.1)
    assert occ.shape == (25, 30, 27) and np.all(occ == P.FREE)


def test_rejects_bad_resolution():
    with pytest.raises(ValueError, match='resolution'):
        voxelize([[0.5, 0.4, 0.5]], [[1.25, 2.2, 0.25]], [IDENT], 2.5, 4.0, 2.7, float('nan'))
