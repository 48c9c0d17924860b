"""Contours nobody tuned for: the benchmark's fixed sample of ten, and trials on a Dask cluster."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.cli import main
from services.tools import cluster
from services.tools.generalization import Job, aggregate, contour_set, run_jobs
from services.tools.run import run_trials
from tests.helpers import load_benchmark

SAMPLE_SEED = 2026  # benchmarks/generalization.py's seed: its first ten contours
SAMPLE = 10


def test_vbt_mpc_follows_the_fixed_sample_of_generated_contours(tmp_path: Path) -> None:
    """Feature level, 0.5 cm/s, the shipped gains: every contour of the sample (all four kinds,
    corners of 30-150 degrees both ways, starts at a corner and mid-edge) completes, with the path
    error RMS within 1 mm."""
    contours = contour_set(SAMPLE_SEED, SAMPLE, tmp_path / "contours")
    assert {c["kind"] for c in contours} == {"polygon", "polyline", "smooth-closed", "smooth-open"}
    assert {c["start"] for c in contours} >= {"corner", "mid-edge"}
    assert not any(c["beyond_bound"] for c in contours)
    jobs = [Job(c["csv"], c["name"], "vbt-mpc", 0.005, "feature") for c in contours]
    results = run_jobs(jobs, workers=2)
    assert [r["name"] for r in results] == [c["name"] for c in contours]  # in the jobs' order
    summary = aggregate(contours, results, tmp_path / "failures")
    (run,) = summary["runs"]
    failed = [(f["name"], f["end_reason"], f["completion"]) for f in run["failures"]]
    assert run["completed"] == SAMPLE, failed
    assert run["path_error_rms_mm"] <= 1.0


def test_a_failure_is_saved_for_replay(tmp_path: Path) -> None:
    contours = contour_set(SAMPLE_SEED, 2, tmp_path / "contours")
    fake = [
        {
            "name": contours[0]["name"],
            "controller": "ibvs",
            "vmax": 0.01,
            "level": "feature",
            "end_reason": "contact lost",
            "completed": False,
            "completion": 0.4,
            "path_error_rms_m": 0.002,
            "rmse": {"r": 1e-3, "beta": 0.1, "alpha": 0.0, "delta": 0.0},
        },
        {
            "name": contours[1]["name"],
            "controller": "ibvs",
            "vmax": 0.01,
            "level": "feature",
            "end_reason": "completed",
            "completed": True,
            "completion": 1.0,
            "path_error_rms_m": 3e-4,
            "rmse": {"r": 1e-4, "beta": 0.01, "alpha": 0.0, "delta": 0.0},
        },
    ]
    summary = aggregate(contours, fake, tmp_path / "failures")
    (run,) = summary["runs"]
    assert run["completed"] == 1 and run["completion_rate"] == 0.5
    assert run["path_error_rms_mm"] == pytest.approx(0.3)
    (failure,) = run["failures"]
    saved = Path(failure["saved"])
    assert saved.read_text() == Path(contours[0]["csv"]).read_text()  # `vbt run SAVED.csv` replays it
    assert json.loads(saved.with_suffix(".json").read_text())["end_reason"] == "contact lost"


def test_the_benchmark_prints_one_json_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_benchmark("generalization")
    assert (
        bench.main(
            ["--count", "1", "--image-count", "0", "--speeds", "0.01", "--jobs", "1", "--out", str(tmp_path)]
        )
        == 0
    )
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["benchmark"] == "generalization" and line["contours"] == 1
    assert line["machine"]["cores"] >= 1 and line["runs"][0]["contours"] == 1
    with pytest.raises(SystemExit):
        bench.main(["--corners", "0:10"])


def test_trials_on_a_dask_cluster_are_the_local_run(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
    ) as cluster:
        remote = run_trials(
            "straight-edge", "vbt-mpc", 2, 0.02, 5, progress=False, cluster=cluster.scheduler_address
        )
    local = run_trials("straight-edge", "vbt-mpc", 2, 0.02, 5, progress=False, jobs=1)
    assert [r.trial for r in remote] == [1, 2]
    for a, b in zip(local, remote, strict=True):
        assert a.end_reason == b.end_reason and a.metrics.rmse == b.metrics.rmse
        for key in ("t", "xi_true", "twist"):
            np.testing.assert_array_equal(a.series[key], b.series[key])


def test_no_scheduler_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("distributed")
    # Nothing listens on port 9: the refusal is immediate, and Dask retries it until its timeout.
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    code = main(
        ["run", "straight-edge", "--trials", "2", "--cluster", "tcp://127.0.0.1:9", "--out", str(tmp_path)]
    )
    assert code == 2
    assert "no Dask scheduler answers" in capsys.readouterr().err
