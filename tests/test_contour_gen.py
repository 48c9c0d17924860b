"""Generated contours: seeded, within their constraints, readable by `vbt run`, and the bounds."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.cli import main
from shared.sim.contour_bound import ContourBounds, check_contour
from shared.sim.contour_gen import KINDS, ContourSpec, corner_turns, generate, write_csv
from shared.sim.scenarios import load_scenario, read_contour_csv

SPEC = ContourSpec()


def test_a_contour_is_its_seed_and_index_whatever_the_count() -> None:
    few = list(generate(5, 3))
    many = list(generate(5, 8))
    for a, b in zip(few, many[:3], strict=True):
        assert a.name == b.name and a.kind == b.kind
        np.testing.assert_array_equal(a.points, b.points)
    other = list(generate(6, 3))
    assert not np.array_equal(other[0].points, few[0].points)
    assert [c.kind for c in many] == [KINDS[i % 4] for i in range(8)]


def _sides(points: np.ndarray, closed: bool) -> np.ndarray:
    P = np.vstack([points, points[:1]]) if closed else points
    return np.linalg.norm(np.diff(P, axis=0), axis=1)


@pytest.mark.parametrize("seed", [0, 1])
def test_every_contour_keeps_its_constraints(seed: int) -> None:
    contours = list(generate(seed, 24))
    starts = {c.start for c in contours if c.kind in ("polygon", "polyline")}
    assert starts == {"corner", "mid-edge"}  # both starts occur
    concave = 0
    for c in contours:
        assert check_contour(c.points, c.closed).followable, c.name
        if c.kind in ("polygon", "polyline"):
            turns = corner_turns(c.points, c.closed)
            assert len(turns) == len(c.corners_rad) >= 1
            np.testing.assert_allclose(turns, c.corners_rad, atol=1e-9)
            assert np.all(np.abs(turns) >= SPEC.corner_rad[0] - 1e-9)
            assert np.all(np.abs(turns) <= SPEC.corner_rad[1] + 1e-9)
            concave += int(np.any(turns < 0))
            sides = _sides(c.points, c.closed)
            if c.start == "mid-edge" and c.closed:  # the start splits one side in two halves
                sides = np.concatenate([[sides[0] + sides[-1]], sides[1:-1]])
            if c.start == "corner" and not c.closed:
                assert sides[0] == pytest.approx(0.01)  # the run starts at the first corner
                sides = sides[1:]
            assert np.all(sides >= SPEC.size_m[0] - 1e-9) and np.all(sides <= SPEC.size_m[1] + 1e-9)
            if c.closed:  # counter-clockwise: the turns add up to one left turn
                assert sum(c.corners_rad) == pytest.approx(2 * math.pi)
        else:
            assert c.corners_rad == () and c.start == "smooth"
            assert len(corner_turns(c.points, c.closed, math.radians(5))) == 0
            assert check_contour(c.points, c.closed).tightest_radius_m >= SPEC.min_radius_m * 0.9
    assert concave >= 2  # concave corners occur


def test_a_written_contour_reads_back_as_a_scenario(tmp_path: Path) -> None:
    for c in generate(2, 4):
        path = write_csv(c, tmp_path)
        points, closed = read_contour_csv(path)
        assert closed == c.closed
        np.testing.assert_allclose(points[:, :2], c.points, atol=1e-6)
        scenario = load_scenario(path)
        assert scenario.name == c.name
        assert scenario.object.contour().length == pytest.approx(c.length_m, rel=1e-4)


def test_a_narrow_range_or_impossible_constraints_are_clear_errors() -> None:
    narrow = ContourSpec(corner_rad=(math.radians(89), math.radians(91)), kinds=("polyline",))
    for c in generate(0, 3, narrow):
        assert np.all(np.abs(np.abs(np.degrees(c.corners_rad)) - 90) <= 1.0 + 1e-9)
    with pytest.raises(ValueError, match="corner turns"):
        ContourSpec(corner_rad=(0.5, 3.2))
    with pytest.raises(ValueError, match="kinds"):
        ContourSpec(kinds=("spiral",))
    # Six corners of at most 31 degrees cannot close a polygon (its turns add up to 360).
    impossible = ContourSpec(corner_rad=(math.radians(30), math.radians(31)), kinds=("polygon",))
    with pytest.raises(ValueError, match="widen the ranges"):
        next(generate(0, 1, impossible))


def test_the_bounds_come_from_the_view_and_the_ridge() -> None:
    b = ContourBounds.for_sensor()
    assert math.degrees(b.max_turn_rad) == pytest.approx(164.76, abs=0.01)  # 2 mm ridge, 7.6 mm half-view
    assert b.min_radius_m == pytest.approx(5.49e-3, abs=0.01e-3)
    wide = ContourBounds.for_sensor(ridge_width_m=0.004)
    assert wide.max_turn_rad < b.max_turn_rad  # a wider ridge merges its edges over longer
    # A hairpin (170 degrees) is beyond it, 150 within.
    for turn_deg, ok in ((150.0, True), (170.0, False)):
        a = math.radians(turn_deg)
        P = np.array([[0, 0], [0.04, 0], [0.04 + 0.04 * math.cos(a), 0.04 * math.sin(a)]])
        result = check_contour(P, False, b)
        assert result.followable is ok, result.reasons
        assert result.sharpest_turn_rad == pytest.approx(a)
    # Two parallel edges 8 mm apart (a narrow U) are seen at once.
    U = np.array([[0, 0], [0.08, 0], [0.08, 0.008], [0.0, 0.008]])
    assert any("inside one view" in r for r in check_contour(U, False, b).reasons)
    # A circle of 4 mm radius bends tighter than the columns span.
    t = np.linspace(0, 2 * math.pi, 200, endpoint=False)
    small = np.column_stack([0.004 * np.cos(t), 0.004 * np.sin(t)])
    assert any("bend of radius" in r for r in check_contour(small, True, b).reasons)


def test_the_cli_writes_contours_and_refuses_bad_ranges(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c"
    assert main(["contours", "generate", "--seed", "4", "--count", "3", "--out", str(out)]) == 0
    files = sorted(out.glob("*.csv"))
    assert len(files) == 3
    assert main(["contours", "check", *map(str, files)]) == 0
    hairpin = tmp_path / "hairpin.csv"
    hairpin.write_text("x,y\n0,0\n0.04,0\n0.0006,0.007\n")
    assert main(["contours", "check", str(hairpin)]) == 1
    assert "beyond the bound" in capsys.readouterr().out
    for bad in (["--corners", "10:190"], ["--size", "0:3"], ["--corners", "a:b"], ["--count", "0"]):
        assert main(["contours", "generate", "--out", str(tmp_path / "bad"), *bad]) == 2
    assert not (tmp_path / "bad").exists()
    assert "--corners" in capsys.readouterr().err
