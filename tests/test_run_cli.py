"""`vbt run`: simulated trials through the graph in one process, and what it says about bad input."""

import json
from pathlib import Path

import numpy as np
import pytest

from services.cli import main
from services.graph import FEATURE_GRAPH, load_graph
from services.tools.run import run_trial, trial_graph

BAND = (0.0182, 0.022)


@pytest.mark.parametrize("measurement_model", ["white", "measured"])
def test_decoupled_follows_the_straight_edge(measurement_model: str) -> None:
    g = trial_graph(load_graph(FEATURE_GRAPH), "straight-edge", "decoupled", trial=1, seed=0, vmax=None)
    g = g.model_validate({**g.model_dump(mode="json"), "features": {"measurement_model": measurement_model}})
    result = run_trial(g)
    m = result.metrics
    assert result.end_reason == "completed" and m.completed and not m.contact_lost
    assert BAND[0] <= m.delta_range_m[0] and m.delta_range_m[1] <= BAND[1]
    assert m.settling_time_s is not None
    if measurement_model == "white":
        assert m.settling_time_s < 5.0
    # With NNaLF's measured errors a held jump of the line's angle (0.06 rad typical, several
    # frames) passes the gate now and then and briefly turns the sensor: "settled", staying within
    # tolerance to the end, comes late, but beta stays within the paper's RMSE.
    assert m.rmse["beta"] < 0.046
    assert m.mean_forward_speed > 0.8 * 0.005
    assert m.rmse["r"] < 1e-3


def test_a_trial_is_reproducible_and_the_wire_changes_nothing() -> None:
    g = trial_graph(load_graph(FEATURE_GRAPH), "straight-edge", "vbt-mpc", trial=1, seed=3, vmax=0.02)
    a, b = run_trial(g), run_trial(g, wire=True)
    np.testing.assert_array_equal(a.series["xi_true"], b.series["xi_true"])
    np.testing.assert_array_equal(a.series["twist"], b.series["twist"])


def test_a_contour_csv_runs_with_vbt_mpc(tmp_path: Path) -> None:
    s = np.linspace(0, 0.06, 61)
    points = np.column_stack([s, 0.004 * np.sin(2 * np.pi * s / 0.06)])
    csv = tmp_path / "wave.csv"
    csv.write_text("x,y\n" + "\n".join(f"{x:.6f},{y:.6f}" for x, y in points) + "\n")
    out = tmp_path / "out"
    assert main(["run", str(csv), "--controller", "vbt-mpc", "--vmax", "0.01", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "vbt-mpc" and summary["vmax"] == 0.01
    trial = summary["trials"][0]
    for key in (
        "completed",
        "completion",
        "contact_lost",
        "settling_time_s",
        "mean_forward_speed",
        "rmse",
        "path_error_rms_m",
        "solve_time_ms",
    ):
        assert key in trial
    assert set(trial["rmse"]) == {"r", "beta", "alpha", "delta"}
    assert set(trial["solve_time_ms"]) == {"median", "p99"}
    assert trial["completed"], trial
    for figure in ("path.png", "errors.png", "twist.png"):
        assert (out / figure).stat().st_size > 10_000


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--trials", "0"], "--trials must be at least 1"),
        (["--vmax", "0"], "--vmax must be a positive speed"),
        (["--vmax", "-0.01"], "--vmax must be a positive speed"),
        (["--level", "image", "--config", "config/sim.toml"], "not both"),
        (["--config", "/nonexistent/graph.toml"], "no such graph file"),
    ],
)
def test_bad_arguments_are_clear_errors_and_write_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    out = tmp_path / "out"
    assert main(["run", "straight-edge", "--out", str(out), *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_malformed_csv_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "bad.csv"
    csv.write_text("x,y\n0.0,0.0\n0.01,abc\n")
    assert main(["run", str(csv), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "line 3" in err
    assert not (tmp_path / "out").exists()


def test_losing_contact_stops_the_arm() -> None:
    """The paper's literal depth target (v_zd = delta_d - delta) retreats from the contour; the
    safety monitor must then stop the arm, not keep sending the twist."""
    g = trial_graph(
        load_graph(FEATURE_GRAPH),
        "straight-edge",
        "decoupled",
        trial=1,
        seed=0,
        vmax=None,
        controller_overrides={"paper_depth_sign": True},
    )
    result = run_trial(g)
    assert not result.metrics.completed and result.metrics.contact_lost
    assert result.end_reason.startswith("safety stop") or result.end_reason == "contact lost"
    # From the first stop on, the arm got zero twists only.
    stopped = np.flatnonzero(result.series["safety"] == "stopped")
    assert stopped.size
    np.testing.assert_array_equal(result.series["twist"][stopped[0] + 1 :], 0.0)
    assert result.metrics.duration_s < 10.0


def _recorded_trials(folder: Path) -> list[tuple[str, int]]:
    """Each recording's file name and the trial its metadata name."""
    from mcap.reader import make_reader

    out = []
    for path in sorted(folder.glob("*.mcap")):
        with path.open("rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        out.append((path.name, json.loads(meta["graph"]["value"])["simulation"]["trial"]))
    return out


def test_trials_in_worker_processes_are_the_serial_run(tmp_path: Path) -> None:
    """--jobs: the same trials (seeded by their number), in trial order, each recording under the
    name a serial run gives it (sim-0.mcap is trial 1's, whichever worker finished first)."""
    from services.tools.run import run_trials

    def trials(jobs: int, out: Path) -> list:
        return run_trials(
            "straight-edge", "vbt-mpc", 3, 0.02, 5, progress=False, out_dir=str(out), record=True, jobs=jobs
        )

    serial, parallel = trials(1, tmp_path / "serial"), trials(2, tmp_path / "parallel")
    assert [r.trial for r in parallel] == [1, 2, 3]
    for a, b in zip(serial, parallel, strict=True):
        assert a.end_reason == b.end_reason
        assert a.metrics.rmse == b.metrics.rmse  # the solve times alone are the wall clock's
        for key in ("t", "xi_true", "xi_estimate", "twist", "arc_progress"):
            np.testing.assert_array_equal(a.series[key], b.series[key])
    expected = [("sim-0.mcap", 1), ("sim-1.mcap", 2), ("sim-2.mcap", 3)]
    assert _recorded_trials(tmp_path / "serial") == expected
    assert _recorded_trials(tmp_path / "parallel") == expected
    assert not list((tmp_path / "parallel").glob(".trial-*"))  # the staging folders are gone


def test_a_trial_failing_in_a_worker_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    # A controller field that does not exist passes the graph's check and fails when the worker
    # builds the controller.
    graph = trial_graph(load_graph(FEATURE_GRAPH), "straight-edge", "vbt-mpc", 1, 0, 0.02)
    data = graph.model_dump(mode="json")
    data["controller"]["overrides"] = {"no_such_gain": 1.0}
    config = tmp_path / "graph.json"
    config.write_text(json.dumps(data))
    assert (
        main(
            [
                "run",
                "straight-edge",
                "--trials",
                "2",
                "--jobs",
                "2",
                "--config",
                str(config),
                "--out",
                str(out),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "no_such_gain" in err and "in trial" in err and "worker process" in err
