"""Grid numbering, move model, map files (MovingAI and .npy) and GridSpec geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion.grid import (
    GridSpec,
    MapFormatError,
    cell_number,
    format_movingai,
    load_map,
    number_to_xy,
    parse_movingai,
    path_length,
    random_grid,
    step_allowed,
    xy_to_cell,
)

SEEDED = settings(derandomize=True, deadline=None)

# --------------------------------------------------------------------------
# The paper's numbering: R counts left to right, top to bottom; x = R % N + 1, y = R / N + 1
# --------------------------------------------------------------------------


def test_paper_numbering_hand_cases():
    # 30 x 30: cell (0, 0) is R = 0 at (x, y) = (1, 1); the last cell is R = 899 at (30, 30)
    assert cell_number((0, 0), 30) == 0
    assert number_to_xy(0, 30) == (1, 1)
    assert cell_number((29, 29), 30) == 899
    assert number_to_xy(899, 30) == (30, 30)
    # the second row starts at R = N
    assert cell_number((1, 0), 30) == 30
    assert number_to_xy(30, 30) == (1, 2)
    assert xy_to_cell(1, 2) == (1, 0)


@SEEDED
@given(rows=st.integers(1, 200), cols=st.integers(1, 200), data=st.data())
def test_paper_numbering_round_trip(rows, cols, data):
    r = data.draw(st.integers(0, rows - 1))
    c = data.draw(st.integers(0, cols - 1))
    number = cell_number((r, c), cols)
    assert 0 <= number < rows * cols
    x, y = number_to_xy(number, cols)
    assert (1 <= x <= cols) and (1 <= y <= rows)
    assert xy_to_cell(x, y) == (r, c)


# --------------------------------------------------------------------------
# Move model
# --------------------------------------------------------------------------


def test_step_allowed_forbids_corner_cutting_and_non_neighbours():
    g = np.zeros((3, 3), bool)
    g[0, 1] = True
    assert not step_allowed(g, (0, 0), (1, 1))  # would cut past (0, 1)
    assert not step_allowed(g, (1, 1), (0, 0))  # same corner, other direction
    assert step_allowed(g, (1, 0), (2, 1))  # both orthogonal neighbours free
    assert not step_allowed(g, (0, 0), (0, 1))  # into a blocked cell
    assert not step_allowed(g, (0, 0), (0, 2))  # not adjacent
    assert not step_allowed(g, (0, 0), (0, 0))  # not a move
    assert not step_allowed(g, (0, 0), (-1, 0))  # off the grid


def test_path_length_counts_steps_and_waits():
    assert path_length([]) == 0.0
    assert path_length([(3, 3)]) == 0.0
    assert path_length([(0, 0), (0, 1), (0, 1), (1, 2)]) == pytest.approx(1 + math.sqrt(2))


def test_random_grid_is_seeded():
    a = random_grid(20, 30, 0.3, np.random.default_rng(5))
    b = random_grid(20, 30, 0.3, np.random.default_rng(5))
    assert a.shape == (20, 30) and a.dtype == bool
    assert np.array_equal(a, b)
    assert 0.15 < a.mean() < 0.45


# --------------------------------------------------------------------------
# MovingAI .map
# --------------------------------------------------------------------------


def test_parse_movingai_terrain():
    text = "type octile\nheight 2\nwidth 4\nmap\n.GS@\nOTW.\n"
    assert parse_movingai(text).astype(int).tolist() == [[0, 0, 0, 1], [1, 1, 1, 0]]


@SEEDED
@given(arrays(bool, st.tuples(st.integers(1, 12), st.integers(1, 12))))
def test_movingai_round_trip(grid):
    back = parse_movingai(format_movingai(grid))
    assert back.dtype == bool
    assert np.array_equal(back, grid)


@pytest.mark.parametrize(
    "text, words",
    [
        ("type octile\nheight 2\nwidth 2\n", ["no 'map' line"]),
        ("type octile\nheight 2\nwidth 2\n..\n..\n", [":4:", "bad header line '..'"]),
        ("type octile\nwidth 2\nmap\n..\n..\n", ["no 'height'"]),
        ("type octile\nheight two\nwidth 2\nmap\n..\n..\n", ["height", "'two'", "not an integer"]),
        ("type octile\nheight 0\nwidth 2\nmap\n", ["height must be positive", "0"]),
        ("type octile\nheight 3\nwidth 2\nmap\n..\n..\n", ["height 3", "found 2 rows"]),
        ("type octile\nheight 2\nwidth 2\nmap\n..\n...\n", [":6:", "row 1 has 3 cells", "width 2"]),
        ("type octile\nheight 2\nwidth 2\nmap\n..\n.x\n", [":6:", "unknown terrain 'x'", "column 1"]),
        ("type octile extra\nheight 2\nwidth 2\nmap\n..\n..\n", [":1:", "bad header line"]),
    ],
)
def test_parse_movingai_errors_name_the_problem(text, words):
    with pytest.raises(MapFormatError) as err:
        parse_movingai(text, "bad.map")
    message = str(err.value)
    assert message.startswith("bad.map")
    for w in words:
        assert w in message


def test_map_format_error_is_a_value_error():
    assert issubclass(MapFormatError, ValueError)


def test_load_map_reads_movingai_file(tmp_path):
    path = tmp_path / "m.map"
    path.write_text("type octile\nheight 2\nwidth 3\nmap\n.@.\n...\n")
    assert load_map(path).astype(int).tolist() == [[0, 1, 0], [0, 0, 0]]


def test_load_map_missing_file_names_it(tmp_path):
    with pytest.raises(MapFormatError, match="nothere.map: no such map file"):
        load_map(tmp_path / "nothere.map")


def test_shipped_example_maps_load():
    from pathlib import Path

    maps = sorted((Path(__file__).parent.parent / "config" / "maps").glob("*.map"))
    assert maps
    for path in maps:
        grid = load_map(path)
        assert grid.ndim == 2 and grid.dtype == bool


# --------------------------------------------------------------------------
# .npy
# --------------------------------------------------------------------------


def test_load_npy_bool_and_01(tmp_path):
    g = np.array([[True, False], [False, False]])
    np.save(tmp_path / "b.npy", g)
    np.save(tmp_path / "i.npy", g.astype(np.uint8))
    for name in ("b.npy", "i.npy"):
        loaded = load_map(tmp_path / name)
        assert loaded.dtype == bool
        assert np.array_equal(loaded, g)


@pytest.mark.parametrize(
    "array, words",
    [
        (np.zeros((2, 2, 2), bool), ["expected a 2-D array", "(2, 2, 2)"]),
        (np.zeros((0, 3), bool), ["expected a 2-D array", "(0, 3)"]),
        (np.array([[0, 2], [1, 0]]), ["boolean or 0/1", "int"]),
    ],
)
def test_load_npy_rejects_bad_arrays(tmp_path, array, words):
    path = tmp_path / "bad.npy"
    np.save(path, array)
    with pytest.raises(MapFormatError) as err:
        load_map(path)
    assert "bad.npy" in str(err.value)
    for w in words:
        assert w in str(err.value)


def test_load_npy_rejects_garbage(tmp_path):
    path = tmp_path / "junk.npy"
    path.write_bytes(b"not numpy at all")
    with pytest.raises(MapFormatError, match="junk.npy: not a readable .npy array"):
        load_map(path)


# --------------------------------------------------------------------------
# GridSpec: cell <-> local metres <-> lat/lon
# --------------------------------------------------------------------------

specs = st.builds(
    GridSpec,
    rows=st.integers(2, 500),
    cols=st.integers(2, 500),
    cell_m=st.floats(0.1, 50.0),
    origin_lat=st.floats(-80.0, 80.0),
    origin_lon=st.floats(-179.0, 179.0),
)


def test_gridspec_hand_case():
    g = GridSpec(rows=30, cols=30, cell_m=2.0, origin_lat=0.0, origin_lon=0.0)
    assert g.cell_center_ne((0, 0)) == (-1.0, 1.0)
    assert g.cell_center_ne((2, 3)) == (-5.0, 7.0)
    assert g.ne_to_rc(-5.0, 7.0) == (2.5, 3.5)
    # north of the corner is off the grid (row -1)
    assert g.ne_to_cell(1.0, 1.0) == (-1, 0)
    assert not g.contains((-1, 0)) and g.contains((29, 29)) and not g.contains((30, 0))
    # at the equator one metre north is 1 / R radians of latitude
    lat, lon = g.ne_to_latlon(1.0, 0.0)
    assert lat == pytest.approx(math.degrees(1 / 6_378_137.0)) and lon == 0.0


@settings(SEEDED, max_examples=50)
@given(spec=specs, data=st.data())
def test_gridspec_cell_round_trips(spec, data):
    cell = (data.draw(st.integers(0, spec.rows - 1)), data.draw(st.integers(0, spec.cols - 1)))
    assert spec.contains(cell)
    assert spec.ne_to_cell(*spec.cell_center_ne(cell)) == cell
    assert spec.latlon_to_cell(*spec.cell_latlon(cell)) == cell


@settings(SEEDED, max_examples=50)
@given(spec=specs, north=st.floats(-5000, 5000), east=st.floats(-5000, 5000))
def test_gridspec_metres_latlon_round_trip(spec, north, east):
    n2, e2 = spec.latlon_to_ne(*spec.ne_to_latlon(north, east))
    assert n2 == pytest.approx(north, abs=1e-6)
    assert e2 == pytest.approx(east, abs=1e-6)


@settings(SEEDED, max_examples=30)
@given(spec=specs)
def test_gridspec_agrees_with_itself_and_names_differences(spec):
    assert spec.agrees_with(spec) == []
    other = GridSpec(spec.rows + 1, spec.cols, spec.cell_m * 2, spec.origin_lat + 0.01, spec.origin_lon)
    assert spec.agrees_with(other) == ["rows", "cell_m", "origin"]
