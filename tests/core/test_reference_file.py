"""optcar_core.reference_file: a reference from a CSV or YAML of x, y and an optional speed; errors name
the file, the row and the field."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from optcar_core.reference_file import ReferenceFileError, load_reference_file


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_csv_with_speeds_is_an_open_path_through_its_points(tmp_path):
    path = write(tmp_path, "line.csv", "# a straight line\nx,y,speed\n0,0,2\n5,0,3\n10,0,4\n")
    ref = load_reference_file(path)
    assert not ref.closed and ref.length == pytest.approx(10.0)
    assert_allclose(ref.xy, [[0, 0], [5, 0], [10, 0]])
    # linear in s between the vertices: s = 2.5 is halfway from 2 to 3 m/s; s = 7.5 halfway from 3 to 4
    assert_allclose(ref.speed_at(np.array([0.0, 2.5, 7.5, 10.0])), [2.0, 2.5, 3.5, 4.0])


def test_a_csv_without_speeds_has_none_and_columns_may_come_in_any_order(tmp_path):
    ref = load_reference_file(write(tmp_path, "a.csv", "y, x\n1, 0\n1, 4\n"))
    assert ref.speed is None and ref.speed_at(1.0) is None
    assert_allclose(ref.xy, [[0, 1], [4, 1]])


def test_ends_within_the_tolerance_close_the_path_and_yaml_may_say_so(tmp_path):
    # a square whose last point is 0.2 m from the first: closed within 0.5 m, open within 0.1 m
    square = "x,y\n0,0\n4,0\n4,4\n0,4\n0,0.2\n"
    assert load_reference_file(write(tmp_path, "sq.csv", square)).closed
    assert not load_reference_file(write(tmp_path, "sq2.csv", square), closed_tolerance=0.1).closed
    text = "frame_id: odom\nclosed: false\npoints:\n" + "".join(
        f"  - {{x: {x}, y: {y}, speed: 1.5}}\n" for x, y in ((0, 0), (4, 0), (4, 4), (0, 4), (0, 0.2)))
    ref = load_reference_file(write(tmp_path, "sq.yaml", text), frame_id="odom")
    assert not ref.closed and np.all(ref.speed == 1.5)


@pytest.mark.parametrize("name, text, expected", [
    ("bad.csv", "x,y\n0,0\n1,abc\n", "bad.csv: line 3: field 'y' must be a number, got 'abc'"),
    ("bad.csv", "x,y,speed\n0,0,1\n1,0,25\n", "bad.csv: line 3: field 'speed' must be in [0, 20.0] m/s, got 25.0"),
    ("bad.csv", "x,y,speed\n0,0,1\n1,0,\n", "bad.csv: line 3: field 'speed' is missing, but the first point has one"),
    ("bad.csv", "x,y\n0,0\n1\n", "bad.csv: line 3: 1 fields, the header names 2 (x,y)"),
    ("bad.csv", "x,z\n0,0\n", "bad.csv: line 1: the header must name the columns x, y and optionally speed"),
    ("bad.csv", "x,y\n0,nan\n1,1\n", "bad.csv: line 2: field 'y' must be finite"),
    ("bad.csv", "x,y\n0,0\n", "bad.csv: a reference needs at least 2 points, got 1"),
    ("bad.yaml", "points:\n  - {x: 0, y: 0}\n  - {x: 1}\n", "bad.yaml: points[1]: field 'y' is missing"),
    ("bad.yaml", "points:\n  - {x: 0, y: 0, sped: 1}\n", "bad.yaml: points[0]: unknown field(s) sped"),
    ("bad.yaml", "points:\n  - {x: 0, y: true}\n", "bad.yaml: points[0]: field 'y' must be a number, got True"),
    ("bad.yaml", "pts: []\n", "bad.yaml: expected a mapping with 'points'"),
    ("bad.yaml", "frame_id: map\npoints: []\n", "reference file"),
    ("bad.txt", "x,y\n", "bad.txt: a reference file must be .csv, .yaml or .yml"),
])
def test_errors_name_the_file_the_row_and_the_field(tmp_path, name, text, expected):
    with pytest.raises(ReferenceFileError) as info:
        load_reference_file(write(tmp_path, name, text), frame_id="odom")
    assert expected in str(info.value) and str(tmp_path) in str(info.value), str(info.value)


def test_a_yaml_in_another_frame_names_both_frames_and_a_missing_file_is_named(tmp_path):
    with pytest.raises(ReferenceFileError, match=r"is in frame 'map', but the stack's odom frame is 'odom'"):
        load_reference_file(write(tmp_path, "m.yaml", "frame_id: map\npoints: [{x: 0, y: 0}, {x: 1, y: 0}]\n"),
                            frame_id="odom")
    with pytest.raises(ReferenceFileError, match=r"nosuch\.csv: cannot read the reference file"):
        load_reference_file(tmp_path / "nosuch.csv")
