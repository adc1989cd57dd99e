"""Charts from GeoJSON and QGroundControl plans, rasterised cell by cell on a grid a reader can check by hand.

The grid: 10 x 10 cells of 1 m. Areas are drawn through grid points given as
(row, col) and converted with the grid's own lat/lon conversion, so each
expected cell follows from the rule (an exclusion area blocks a cell it covers
with positive area; with inclusion areas, a cell not wholly inside is blocked;
the 1 cm edge tolerance of `companion.areas` changes none of the cells below):

* the triangle (1, 1), (1, 7), (7, 1): its legs run along row line 1 and column
  line 1 (touching the cells of row 0 and column 0 only on a line: free), its
  hypotenuse along row + col = 8, so it covers the cells with r >= 1, c >= 1
  and r + c <= 7 (a cell with r + c = 8 meets it at a corner only): 21 cells;
* the circle round the centre of cell (7, 7), (7.5, 7.5), radius 1.6 m: it covers
  a cell when the cell's nearest point is closer than 1.6: the 3 x 3 block
  round (7, 7) (0, 0.5 or 0.71 away) and the three middle cells two away on
  each side (1.5 and 1.58 away; the corners of the 5 x 5 block are 2.12 away): 21 cells.
"""

import json

import numpy as np
import pytest

from companion import plan_cmd
from companion.areas import Area, rasterise
from companion.charts import ChartError, load_chart
from companion.config import ConfigError, load_fleet
from companion.grid import GridSpec

SPEC = GridSpec(rows=10, cols=10, cell_m=1.0, origin_lat=33.8103, origin_lon=-118.3939)
TRIANGLE = [(1, 1), (1, 7), (7, 1)]
CIRCLE_CENTRE, CIRCLE_RADIUS_M = (7.5, 7.5), 1.6

# the triangle (T) and the circle (C), drawn by hand from the rules in the module docstring
EXPECTED = """
..........
.TTTTTT...
.TTTTT....
.TTTT.....
.TTT......
.TT...CCC.
.T...CCCCC
.....CCCCC
.....CCCCC
......CCC.
"""


def grid_of(picture: str) -> np.ndarray:
    return np.array([[ch != "." for ch in line] for line in picture.split()])


def latlon(rc):
    """The lat/lon of a grid point (row, col) (fractional: cell centres at .5)."""
    return SPEC.ne_to_latlon(-rc[0] * SPEC.cell_m, rc[1] * SPEC.cell_m)


def lonlat(rc):
    lat, lon = latlon(rc)
    return [lon, lat]


def geojson(features) -> str:
    return json.dumps({"type": "FeatureCollection", "features": features})


def feature(geometry, **props):
    return {"type": "Feature", "properties": props, "geometry": geometry}


def triangle_feature(**props):
    return feature({"type": "Polygon", "coordinates": [[lonlat(p) for p in TRIANGLE + TRIANGLE[:1]]]}, **props)


def circle_feature(**props):
    return feature({"type": "Point", "coordinates": lonlat(CIRCLE_CENTRE)}, **{"radius_m": CIRCLE_RADIUS_M, **props})


def qgc_plan(polygons=(), circles=()) -> str:
    return json.dumps({"fileType": "Plan", "version": 1, "groundStation": "QGroundControl", "mission": {},
                       "geoFence": {"version": 2, "polygons": list(polygons), "circles": list(circles)},
                       "rallyPoints": {"version": 2, "points": []}})


def test_the_expected_picture_follows_the_rules():
    rows, cols = np.mgrid[0:10, 0:10]
    triangle = (rows >= 1) & (cols >= 1) & (rows + cols <= 7)
    near = np.hypot(np.clip(CIRCLE_CENTRE[0], rows, rows + 1) - CIRCLE_CENTRE[0],
                    np.clip(CIRCLE_CENTRE[1], cols, cols + 1) - CIRCLE_CENTRE[1])
    assert (grid_of(EXPECTED) == (triangle | (near < CIRCLE_RADIUS_M))).all()
    assert triangle.sum() == 21 and (near < CIRCLE_RADIUS_M).sum() == 21


def test_a_geojson_triangle_and_circle_block_exactly_the_cells_drawn(tmp_path):
    path = tmp_path / "nogo.geojson"
    path.write_text(geojson([triangle_feature(), circle_feature(name="rock")]))
    assert load_chart(path, SPEC).tolist() == grid_of(EXPECTED).tolist()


def test_a_qgc_plan_with_polygon_and_circle_inclusion_and_exclusion(tmp_path):
    # the operating area: an inclusion rectangle from column line 0 to 9.5, so column 9 is partly outside
    area = [latlon(p) for p in [(0, 0), (0, 9.5), (10, 9.5), (10, 0)]]
    path = tmp_path / "survey.plan"
    path.write_text(qgc_plan(
        polygons=[{"inclusion": False, "polygon": [latlon(p) for p in TRIANGLE], "version": 1},
                  {"inclusion": True, "polygon": area, "version": 1}],
        circles=[{"inclusion": False, "circle": {"center": latlon(CIRCLE_CENTRE), "radius": CIRCLE_RADIUS_M},
                  "version": 1}]))
    expected = grid_of(EXPECTED)
    expected[:, 9] = True
    assert load_chart(path, SPEC).tolist() == expected.tolist()


def test_an_inclusion_circle_leaves_free_only_the_cells_wholly_inside(tmp_path):
    # centre on the grid point (5, 5), radius 2 m: the four cells round it reach 1.41 m, the next ones 2.24 m
    path = tmp_path / "pen.plan"
    path.write_text(qgc_plan(circles=[{"inclusion": True, "circle": {"center": latlon((5, 5)), "radius": 2.0}}]))
    free = ~load_chart(path, SPEC)
    assert sorted(zip(*map(list, np.nonzero(free)))) == [(4, 4), (4, 5), (5, 4), (5, 5)]


def test_a_geojson_operating_area_with_a_hole_and_multipolygons(tmp_path):
    outer = [(0, 0), (0, 10), (10, 10), (10, 0), (0, 0)]
    hole = [(4, 4), (4, 6), (6, 6), (6, 4), (4, 4)]
    squares = [[[lonlat(p) for p in [(0, 0), (0, 1), (1, 1), (1, 0), (0, 0)]]],
               [[lonlat(p) for p in [(9, 9), (9, 10), (10, 10), (10, 9), (9, 9)]]]]
    path = tmp_path / "area.geojson"
    path.write_text(geojson([
        feature({"type": "Polygon", "coordinates": [[lonlat(p) for p in outer], [lonlat(p) for p in hole]]},
                inclusion=True),
        feature({"type": "MultiPolygon", "coordinates": squares})]))
    blocked = load_chart(path, SPEC)
    assert sorted(zip(*map(list, np.nonzero(blocked)))) == [(0, 0), (4, 4), (4, 5), (5, 4), (5, 5), (9, 9)]


def test_the_lat_lon_round_trip_does_not_make_edges_on_grid_lines_block_neighbours():
    square = Area.polygon([latlon(p) for p in [(2, 2), (2, 5), (5, 5), (5, 2)]], inclusion=False)
    blocked = rasterise([square], SPEC)
    assert blocked.sum() == 9 and blocked[2:5, 2:5].all()


BAD_GEOJSON = [
    ("not json {", "not JSON"),
    (json.dumps({"type": "Topology"}), "not a GeoJSON FeatureCollection"),
    (geojson([triangle_feature(), feature({"type": "LineString", "coordinates": [[0, 0], [1, 1]]})]),
     "feature 1: geometry type 'LineString' is not supported"),
    (geojson([feature({"type": "Point", "coordinates": [-118.39, 33.81]})]), "feature 0: a Point needs a \"radius_m\""),
    (geojson([feature({"type": "Point", "coordinates": [-118.39, 33.81]}, radius_m=-2)]),
     "feature 0: circle radius -2.0 m is not a positive number"),
    (geojson([feature({"type": "Polygon", "coordinates": [[[-118.39, 33.81], [-118.38, 33.81], [-118.39, 33.81]]]})]),
     "feature 0: polygon has 2 distinct vertices; at least 3 are needed"),
    (geojson([feature({"type": "Polygon", "coordinates": [[[-118.39, 93.0], [-118.38, 33.81], [-118.38, 33.8]]]})]),
     "feature 0: latitude 93.0 is not in [-90, 90]"),
    (geojson([triangle_feature(inclusion="yes")]), "feature 0: property \"inclusion\" is 'yes'"),
]


@pytest.mark.parametrize("text, message", BAD_GEOJSON)
def test_bad_geojson_charts_exit_2_with_one_line_naming_file_and_feature(tmp_path, capsys, text, message):
    path = tmp_path / "bad.geojson"
    path.write_text(text)
    fleet = write_fleet(tmp_path, chart=None)
    code = plan_cmd.main(["--config", str(fleet), "--map", str(path), "--start", "0,0", "--goal", "9,9"])
    err = capsys.readouterr().err.strip()
    assert code == plan_cmd.EXIT_BAD_INPUT and len(err.splitlines()) == 1
    assert str(path) in err and message in err, err


def test_bad_qgc_plans_name_the_fence_entry(tmp_path):
    path = tmp_path / "bad.plan"
    path.write_text(qgc_plan(circles=[{"inclusion": True, "circle": {"center": latlon((5, 5)), "radius": 2.0}},
                                      {"inclusion": False, "circle": {"center": [33.8, float("nan")], "radius": 1}}]))
    with pytest.raises(ChartError, match=r"bad.plan: geoFence.circles\[1\]: longitude nan is not in"):
        load_chart(path, SPEC)
    path.write_text(json.dumps({"fileType": "Mission"}))
    with pytest.raises(ChartError, match="not a QGroundControl plan"):
        load_chart(path, SPEC)


def write_fleet(tmp_path, chart) -> object:
    text = (f'fleet = "t"\n[grid]\nrows = 10\ncols = 10\ncell_m = 1.0\norigin = [{SPEC.origin_lat}, {SPEC.origin_lon}]\n'
            + (f'chart = "{chart}"\n' if chart else "")
            + '[[fish]]\nid = 1\nconnection = "tcp:127.0.0.1:1"\ngoal = [9, 0]\n')
    path = tmp_path / "fleet.toml"
    path.write_text(text)
    return path


def test_a_fleet_config_takes_a_geojson_chart_and_names_a_bad_one(tmp_path):
    (tmp_path / "nogo.geojson").write_text(geojson([triangle_feature(), circle_feature()]))
    cfg = load_fleet(write_fleet(tmp_path, "nogo.geojson"))
    assert cfg.chart_grid().tolist() == grid_of(EXPECTED).tolist()
    (tmp_path / "nogo.geojson").write_text(geojson([circle_feature(radius_m=0)]))
    with pytest.raises(ConfigError, match=r"fleet.toml: grid.chart: .*nogo.geojson: feature 0: circle radius 0.0 m"):
        load_fleet(write_fleet(tmp_path, "nogo.geojson"))


def test_shoal_plan_routes_round_a_geojson_chart_of_a_fleet_config(tmp_path, capsys):
    (tmp_path / "nogo.geojson").write_text(geojson([triangle_feature(), circle_feature()]))
    fleet = write_fleet(tmp_path, "nogo.geojson")
    code = plan_cmd.main(["--config", str(fleet), "--fish", "1", "--start", "0,9", "--algorithm", "astar", "--json"])
    out = json.loads(capsys.readouterr().out)
    blocked = grid_of(EXPECTED)
    assert code == 0 and out["cells"][0] == [0, 9] and out["cells"][-1] == [9, 0]
    assert not any(blocked[r, c] for r, c in out["cells"])
