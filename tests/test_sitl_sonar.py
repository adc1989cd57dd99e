"""The ray caster and the OBSTACLE_DISTANCE packing (sitl.sonar), on hand-checkable grids."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.grid import GridSpec
from companion.mavlink import mavlink
from sitl.scenario import SonarConfig
from sitl.sonar import SectorGeometry, cast_ray, obstacle_distance_message, scan

EAST, NORTH, SOUTH = math.pi / 2, 0.0, math.pi


def grid_with(*cells, shape=(5, 5)) -> np.ndarray:
    g = np.zeros(shape, bool)
    for c in cells:
        g[c] = True
    return g


def test_axis_aligned_rays_measure_to_the_face_of_the_first_blocked_cell():
    g = grid_with((2, 4), (0, 2))
    assert cast_ray(g, 2.5, 0.5, EAST, 10.0) == 3.5
    assert cast_ray(g, 2.5, 2.5, NORTH, 10.0) == 1.5
    assert cast_ray(g, 2.5, 2.5, SOUTH, 10.0) is None  # the south edge is open water


def test_the_range_limit_is_inclusive():
    g = grid_with((2, 4))
    assert cast_ray(g, 2.5, 0.5, EAST, 3.5) == 3.5
    assert cast_ray(g, 2.5, 0.5, EAST, 3.49) is None


def test_a_ray_from_inside_a_blocked_cell_is_zero():
    assert cast_ray(grid_with((1, 1)), 1.5, 1.5, EAST, 5.0) == 0.0


def test_a_shallow_ray_visits_exactly_the_cells_it_crosses():
    # From (0.5, 0.5) towards (1.5, 2.5): direction (1, 2)/sqrt(5); it crosses col 1 at s = 0.25,
    # row 1 at s = 0.5, col 2 at s = 0.75 (s along (1, 2)), so it visits (0,0), (0,1), (1,1), (1,2).
    bearing = math.atan2(2, -1)  # east component 2, north component -1
    assert cast_ray(grid_with((1, 1)), 0.5, 0.5, bearing, 5.0) == pytest.approx(0.5 * math.sqrt(5))
    assert cast_ray(grid_with((0, 1)), 0.5, 0.5, bearing, 5.0) == pytest.approx(0.25 * math.sqrt(5))
    assert cast_ray(grid_with((0, 2)), 0.5, 0.5, bearing, 5.0) is None  # passes below (0, 2)
    assert cast_ray(grid_with((1, 0)), 0.5, 0.5, bearing, 5.0) is None  # passes right of (1, 0)


def test_a_diagonal_ray_through_a_corner_is_stopped_by_a_blocked_cell_touching_it():
    corner = math.sqrt(2) / 2  # from a cell centre to its corner
    south_east = math.radians(135)
    assert cast_ray(grid_with((1, 1)), 0.5, 0.5, south_east, 5.0) == pytest.approx(corner)  # the diagonal cell
    assert cast_ray(grid_with((0, 1)), 0.5, 0.5, south_east, 5.0) == pytest.approx(corner)  # one side cell
    assert cast_ray(grid_with((2, 1)), 0.5, 0.5, south_east, 5.0) == pytest.approx(3 * corner)  # touches (2, 2)
    assert cast_ray(grid_with((2, 0)), 0.5, 0.5, south_east, 5.0) is None  # touches none of the ray's corners


def test_sector_geometry_is_symmetric_about_the_nose():
    g = SectorGeometry.of(SonarConfig(fov_deg=90.0, sectors=3))
    assert [g.bearing_deg(i) for i in range(3)] == [-30.0, 0.0, 30.0]
    assert SectorGeometry.of(SonarConfig(fov_deg=360.0, sectors=72)).increment_deg == 5.0


def test_a_scan_puts_an_obstacle_in_the_sector_at_its_bearing_relative_to_the_heading():
    # 8 sectors over 360 deg: centres -157.5, -112.5, ..., 157.5 deg from the nose, clockwise.
    spec = GridSpec(rows=5, cols=5, cell_m=2.0, origin_lat=0.0, origin_lon=0.0)
    cfg = SonarConfig(range_m=8.0, fov_deg=360.0, sectors=8, min_m=0.1)
    geom = SectorGeometry.of(cfg)
    assert [geom.bearing_deg(i) for i in range(8)] == [-157.5, -112.5, -67.5, -22.5, 22.5, 67.5, 112.5, 157.5]
    north, east = spec.cell_center_ne((2, 2))
    blocked = grid_with((2, 4))  # due east of the fish, its west face 1.5 cells = 3 m away
    # Heading 67.5: sector 4 (+22.5) looks due east and sees the face at 300 cm; sector 5 looks
    # south-east through corners (3, 3), (4, 4) whose cells are all free; nothing else is there.
    d = scan(blocked, spec, north, east, 67.5, cfg)
    assert d[:8] == [801, 801, 801, 801, 300, 801, 801, 801]
    assert d[8:] == [65535] * 64
    # Heading north: the obstacle is at +90 deg, between sectors 5 (67.5) and 6 (112.5), whose
    # rays leave row 2 after 0.5 / cos(67.5 deg) = 1.31 cells, before they reach col 4: unseen.
    assert scan(blocked, spec, north, east, 0.0, cfg)[:8] == [801] * 8


def test_returns_closer_than_min_distance_are_clamped_to_it():
    spec = GridSpec(rows=3, cols=3, cell_m=1.0, origin_lat=0.0, origin_lon=0.0)
    cfg = SonarConfig(range_m=2.0, fov_deg=10.0, sectors=1, min_m=0.2)
    d = scan(grid_with((1, 1), shape=(3, 3)), spec, -1.5, 0.95, 90.0, cfg)  # 5 cm west of the face of (1, 1)
    assert d[0] == 20


def test_the_message_carries_the_convention_fields():
    cfg = SonarConfig(range_m=5.0, fov_deg=120.0, sectors=24, min_m=0.1)
    msg = obstacle_distance_message([501] * 24 + [65535] * 48, cfg, time_usec=123)
    assert (msg.frame, msg.sensor_type, msg.increment_f, msg.angle_offset, msg.increment) == (
        mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND, 5.0, -57.5, 5)
    assert (msg.min_distance, msg.max_distance, msg.time_usec) == (10, 500, 123)
    msg.pack(mavlink.MAVLink(None, 1, 1))  # it is a valid MAVLink message


def test_distances_round_up_so_the_return_point_is_inside_the_obstacle_cell():
    spec = GridSpec(rows=3, cols=5, cell_m=1.0, origin_lat=0.0, origin_lon=0.0)
    cfg = SonarConfig(range_m=5.0, fov_deg=10.0, sectors=1, min_m=0.1)
    north, east = spec.cell_center_ne((1, 0))
    blocked = grid_with((1, 3), shape=(3, 5))
    assert scan(blocked, spec, north, east, 90.0, cfg)[0] == 250  # exactly on the face: not 251
    d = scan(blocked, spec, north, east, 95.0, cfg)[0]  # 2.5 / cos(5 deg) = 2.50954 m
    assert d == 251
    h = math.radians(95.0)
    assert spec.ne_to_cell(north + d / 100 * math.cos(h), east + d / 100 * math.sin(h)) == (1, 3)


@pytest.mark.parametrize("length", [math.inf, math.nan])
def test_a_ray_of_no_finite_length_is_refused_not_cast(length):
    with pytest.raises(ValueError, match="not finite"):
        cast_ray(np.zeros((3, 3), bool), 0.5, 0.5, 0.0, length)
