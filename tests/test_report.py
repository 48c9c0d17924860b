"""`vbt report`: the figures, summary.json and a self-contained index.html from recordings.

The recordings are made once per module in one process on simulated time: two feature-level
trials of a short edge (trial 1 pushed and ended by the time limit, so the referee reports;
trial 2 with the paper's depth sign, which retreats, so the controller stops), an image-level
run cut short (no referee report) whose logger rotates its files every second, and a copy of
trial 1 without the referee's channels (a real robot's recording has no truth).
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from services.cli import main
from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, GraphConfig, load_graph
from services.supervisor import Supervisor
from services.tools.report import write_report
from services.tools.report_figures import FIGURES
from services.tools.report_load import load_runs
from services.tools.run import SimTrial, trial_graph
from shared.recording import RecordingReader

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# The keys of a trial in `vbt run`'s summary.json (README, "summary.json").
TRIAL_KEYS = {
    "trial",
    "end_reason",
    "completed",
    "completion",
    "contact_lost",
    "settling_time_s",
    "mean_forward_speed",
    "rmse",
    "max_abs_error",
    "delta_range_m",
    "path_error_rms_m",
    "solve_time_ms",
    "duration_s",
}
AGGREGATE_KEYS = {
    "completed",
    "trials",
    "rmse_mean",
    "settling_time_s_mean",
    "mean_forward_speed_mean",
    "solve_time_ms_p99_max",
    "realtime_factor",
}
PUSH_AT_S, PUSH_FOR_S, TIME_LIMIT_S = 1.0, 0.25, 3.0

SCENARIO = f"""name = "short-edge"
vmax_mps = 0.01
max_duration_s = {TIME_LIMIT_S}
trials = 2

[object]
kind = "straight"
length_m = 0.06

[start]
r_m = [0.001, 0.001]
beta_rad = [0.1, 0.1]
alpha_rad = [0.02, 0.02]
delta_m = [0.0003, 0.0003]
arc_m = [0.01, 0.01]

[push]
trial = 1
time_s = {PUSH_AT_S}
duration_s = {PUSH_FOR_S}
velocity_mps = [0.0, 0.012, 0.0]
"""


def record(graph: GraphConfig, until_s: float | None = None) -> SimTrial:
    trial = SimTrial(graph)
    try:
        trial.run(until_s=until_s)
    finally:
        trial.close()
    return trial


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scenario") / "short-edge.toml"
    path.write_text(SCENARIO)
    return path


@pytest.fixture(scope="module")
def features(tmp_path_factory: pytest.TempPathFactory, scenario: Path) -> tuple[Path, list[SimTrial]]:
    """Two feature-level trials, each its own file in one folder, as `vbt run` records them."""
    out = tmp_path_factory.mktemp("features")
    base = load_graph(FEATURE_GRAPH)
    pushed = trial_graph(base, str(scenario), "vbt-mpc", 1, 0, None, out_dir=str(out), record=True)
    retreats = trial_graph(
        base,
        str(scenario),
        "decoupled",
        2,
        0,
        None,
        controller_overrides={"paper_depth_sign": True},
        out_dir=str(out),
        record=True,
    )
    return out, [record(pushed), record(retreats)]


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory, scenario: Path) -> tuple[Path, SimTrial]:
    """Frames rendered and segmented (EaLF: no torch to load), cut short, in files of 1 s."""
    out = tmp_path_factory.mktemp("image")
    base = load_graph(DEFAULT_GRAPH)
    graph = trial_graph(base, str(scenario), "vbt-mpc", 2, 0, None, out_dir=str(out), record=True)
    data = graph.model_dump(mode="json")
    data["segmenter"]["method"] = "ealf"
    data["logger"]["max_file_s"] = 1.0
    data["logger"]["frames_hz"] = None  # every frame: the test counts them against the published
    return out, record(GraphConfig.model_validate(data), until_s=2.5)


def without_referee(source: Path, target: Path) -> Path:
    """A copy of a recording with the referee's channels left out (what a real robot records)."""
    reader = RecordingReader(source)
    with target.open("wb") as f:
        writer = Writer(f, compression=CompressionType.LZ4)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for r in reader.records():
            if isinstance(r, Schema):
                schemas[r.id] = writer.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel) and "/referee/" not in r.topic:
                schema = schemas.get(r.schema_id, 0)
                channels[r.id] = writer.register_channel(r.topic, r.message_encoding, schema)
            elif isinstance(r, Message) and r.channel_id in channels:
                writer.add_message(channels[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
            elif isinstance(r, Metadata):
                writer.add_metadata(r.name, r.metadata)
        writer.finish()
    return target


def check_figures(out: Path) -> None:
    """Every figure is there and is a real picture: a PNG of some size with something drawn."""
    import matplotlib.image

    for name in FIGURES:
        path = out / f"{name}.png"
        data = path.read_bytes()
        assert data.startswith(PNG_MAGIC), name
        assert len(data) > 10_000, f"{name}: {len(data)} bytes"
        pixels = matplotlib.image.imread(path)[..., :3]
        assert pixels.shape[0] >= 200 and pixels.shape[1] >= 600, (name, pixels.shape)
        # Lines and text in several colours, not a blank or a single-colour canvas.
        rgb = (pixels.reshape(-1, 3) * 255).astype(np.uint32)
        colours = np.unique(rgb[:, 0] << 16 | rgb[:, 1] << 8 | rgb[:, 2])
        assert len(colours) > 50, (name, len(colours))
        assert (pixels < 0.5).mean() > 0.002, f"{name}: nearly nothing dark drawn"


def check_page(out: Path) -> str:
    """index.html stands alone: no reference to anything outside it, every figure embedded."""
    page = (out / "index.html").read_text(encoding="utf-8")
    assert not re.search(r"https?://", page), "a reference to the web"
    assert not re.search(r"<link\b|<iframe\b|@import|url\(", page, re.IGNORECASE)
    sources = re.findall(r"""\bsrc\s*=\s*["']([^"']*)["']""", page)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources), [s[:40] for s in sources]
    embedded = {base64.b64decode(s.split(",", 1)[1]) for s in sources}
    for name in FIGURES:
        assert f"{name}.png" in page, f"the page does not name {name}.png"
        assert (out / f"{name}.png").read_bytes() in embedded, f"{name}.png is not the embedded picture"
    assert len(sources) == len(FIGURES)
    return page


def test_a_feature_level_report_of_two_trials(features: tuple[Path, list[SimTrial]], tmp_path: Path) -> None:
    folder, trials = features
    out = tmp_path / "report"
    assert main(["report", str(folder), "--out", str(out)]) == 0
    check_figures(out)
    page = check_page(out)
    summary = json.loads((out / "summary.json").read_text())

    assert summary["scenario"] == "short-edge" and summary["controller"] == "vbt-mpc"
    assert summary["vmax"] == 0.01 and summary["seed"] == 0 and summary["level"] == "feature"
    assert [t["trial"] for t in summary["trials"]] == [1, 2]
    for entry, trial in zip(summary["trials"], trials, strict=True):
        assert set(entry) >= TRIAL_KEYS, TRIAL_KEYS - set(entry)
        # The referee's report, as recorded, is what `vbt run` reports of the same trial.
        expected = trial.result()
        assert entry["end_reason"] == expected.end_reason
        assert entry["rmse"] == pytest.approx(expected.metrics.rmse)
        assert entry["completion"] == pytest.approx(expected.metrics.completion)
    assert summary["trials"][0]["end_reason"] == "time limit"
    assert set(summary["aggregate"]) >= AGGREGATE_KEYS
    assert summary["truth"] == ["referee report"]

    pushed, retreated = summary["runs"]
    assert pushed["pushes"] == [{"t": PUSH_AT_S, "duration_s": PUSH_FOR_S, "velocity_mps": [0.0, 0.012, 0.0]}]
    assert retreated["pushes"] == []
    # The retreat ends in a safety stop; the referee saw it at the same instant.
    stops = retreated["safety_stops"]
    referee_stops = trials[1].referee.stops
    assert stops and referee_stops
    assert stops[0]["reason"] == referee_stops[0]["reason"]
    assert stops[0]["t"] == pytest.approx(referee_stops[0]["t"], abs=1e-3)
    assert any(s["run"] == "trial 2" for s in summary["safety_stops"])
    for run in (pushed, retreated):
        assert run["sequence_gaps"] == {} and run["rejected"] == 0
        # Rates over the run's span: a short run's first tick (at 0) weighs a little.
        assert run["rates_hz"]["bridge/joint_state"] == pytest.approx(125.0, rel=0.03)
        assert run["rates_hz"]["controller/twist"] == pytest.approx(50.0, rel=0.03)
        assert run["streams"]["features/measurement"]["messages"] > 0
        latency = run["latency_ms"]["capture_to_twist"]
        # The simulated features arrive 40 to 70 ms after capture, then wait for a control tick.
        assert 40.0 <= latency["median"] <= 100.0, latency
    assert "trial 1" in page and "trial 2" in page and "time limit" in page
    assert summary["git_commit"] in page and summary["version"] in page


def test_an_image_level_report_from_rotated_files(image: tuple[Path, SimTrial], tmp_path: Path) -> None:
    folder, trial = image
    files = sorted(folder.glob("*.mcap"))
    assert len(files) >= 3  # 2.5 s in files of 1 s
    report = write_report(files, tmp_path / "report")
    check_figures(report.out)
    check_page(report.out)
    summary = report.summary
    assert summary["level"] == "image"
    assert len(summary["runs"]) == 1, "the rotated files of one run make one run"
    (run,) = summary["runs"]
    assert [f["path"] for f in run["files"]] == [str(f) for f in files]
    # Every message of the pipeline's own channels (the views beside them are Foxglove's copies).
    raw = [m for f in files for m in RecordingReader(f).messages() if m.topic.startswith("vbt/")]
    assert run["messages"] == len(raw)
    # A rotation loses nothing: the only gaps are the frames the simulated link dropped.
    stats = trial.executor.stats
    frames = run["streams"]["sensor/frame"]["messages"]
    assert frames > 0 and frames + stats.dropped["sensor/frame"] == stats.published["sensor/frame"]
    assert set(run["sequence_gaps"]) <= {"sensor/frame"}
    assert run["sequence_gaps"].get("sensor/frame", 0) <= stats.dropped["sensor/frame"]
    assert 12.0 <= run["rates_hz"]["segmenter/measurement"] <= 16.0  # 15 Hz, some frames dropped
    # Cut short: no report from the referee, so the metrics come from its status.
    assert run["truth"] == "referee status"
    (trial,) = summary["trials"]
    assert set(trial) >= TRIAL_KEYS
    assert trial["end_reason"].startswith("not finished")
    assert all(np.isfinite(v) and v > 0 for v in trial["rmse"].values())
    assert 0.0 < trial["completion"] < 1.0


def test_a_recording_without_a_referee_reports_the_estimates(
    features: tuple[Path, list[SimTrial]], tmp_path: Path
) -> None:
    folder, _ = features
    full = sorted(folder.glob("*.mcap"))[0]
    bare = without_referee(full, tmp_path / "bare.mcap")
    out = tmp_path / "report"
    assert main(["report", str(bare), "--out", str(out)]) == 0
    check_figures(out)
    check_page(out)
    summary = json.loads((out / "summary.json").read_text())
    (run,) = summary["runs"]
    assert run["truth"] == "none" and "no ground truth" in run["errors"]
    assert not any(name.startswith("referee/") for name in run["streams"])
    (trial,) = summary["trials"]
    assert set(trial) >= TRIAL_KEYS
    assert trial["completed"] is None and trial["path_error_rms_m"] is None
    assert run["estimate_rmse_vs_desired"] == pytest.approx(trial["rmse"])
    # The contour still comes from the scenario in the metadata; the push from the trial.
    assert run["contour"] == "from the scenario" and len(run["pushes"]) == 1

    # The sensor's path from the joint states lies where the referee put the contact point.
    (with_truth,) = load_runs([full])
    (without,) = load_runs([bare])
    status = with_truth.series["status"]
    path = without.series["sensor_path"]
    assert len(path["t"]) > 100
    i = np.clip(np.searchsorted(path["t"], status["t"]), 0, len(path["t"]) - 1)
    near = np.abs(path["t"][i] - status["t"]) < 0.01
    gap = np.linalg.norm(path["point"][i][near, :2] - status["contact_point"][near, :2], axis=1)
    assert near.sum() > 100 and np.median(gap) < 2e-4, np.median(gap)
    assert without.t0_ns == pytest.approx(with_truth.t0_ns, abs=20_000_000)  # the same start of motion


def test_a_recording_cut_short_still_gives_a_report(
    features: tuple[Path, list[SimTrial]], tmp_path: Path
) -> None:
    # A logger killed outright leaves no summary or footer and perhaps a torn chunk: what is
    # whole is reported, and the file is said to be cut short.
    folder, _ = features
    full = sorted(folder.glob("*.mcap"))[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full[: len(full) * 2 // 3])
    report = write_report([cut], tmp_path / "report")
    check_figures(report.out)
    (run,) = report.summary["runs"]
    (file,) = run["files"]
    assert not file["clean"] and "cut short" in file["ending"]
    whole = sum(1 for m in RecordingReader(folder / "sim-0.mcap").messages() if m.topic.startswith("vbt/"))
    assert 0 < run["messages"] < whole


def test_bad_input_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    empty = tmp_path / "empty.mcap"
    with empty.open("wb") as f:
        writer = Writer(f)
        writer.start()
        writer.finish()
    (tmp_path / "nothing").mkdir()
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    cases = [
        ([str(tmp_path / "missing.mcap")], "no such file"),
        ([str(text)], "not an MCAP file"),
        ([str(empty)], "no messages"),
        ([str(tmp_path / "nothing")], "no .mcap file"),
    ]
    for files, message in cases:
        out = tmp_path / "out"
        assert main(["report", *files, "--out", str(out)]) == 2, files
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
        assert not out.exists()
    assert main(["report", str(empty), "--out", str(a_file)]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_vbt_run_writes_the_report_of_its_recordings(scenario: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["run", str(scenario), "--trials", "1", "--out", str(out)]) == 0
    ran = json.loads((out / "summary.json").read_text())
    for name in ("path.png", "errors.png", "twist.png"):  # vbt run's own figures, as before
        assert (out / name).stat().st_size > 10_000
    (recording,) = sorted((out / "recording").glob("*.mcap"))
    check_figures(out / "report")
    check_page(out / "report")
    reported = json.loads((out / "report" / "summary.json").read_text())
    assert reported["recording"] == [str(recording)]
    assert reported["trials"][0]["rmse"] == pytest.approx(ran["trials"][0]["rmse"])
    assert reported["trials"][0]["end_reason"] == ran["trials"][0]["end_reason"]


def test_vbt_up_ends_with_the_report_and_a_failed_report_keeps_the_summary(
    features: tuple[Path, list[SimTrial]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, _ = features
    graph = load_graph(DEFAULT_GRAPH)
    supervisor = Supervisor(graph, tmp_path, ["router", *graph.nodes])
    supervisor._write_report(sorted(folder.glob("*.mcap")))
    check_figures(tmp_path / "report")
    assert "[supervisor] report in" in capsys.readouterr().out

    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "summary.json").write_text("{}")
    torn = broken / "sim-0.mcap"
    torn.write_bytes(b"garbage")
    Supervisor(graph, broken, ["router", *graph.nodes])._write_report([torn])
    said = capsys.readouterr().out
    assert "the report failed" in said and "not an MCAP file" in said
    assert (broken / "summary.json").read_text() == "{}"


CHECK = REPO / "tools" / "check_report.sh"


@pytest.mark.skipif(
    shutil.which("chromium") is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
def test_the_page_renders_in_headless_chromium(features: tuple[Path, list[SimTrial]], tmp_path: Path) -> None:
    folder, _ = features
    report = write_report(sorted(folder.glob("*.mcap")), tmp_path / "report")
    result = subprocess.run(
        ["bash", str(CHECK), str(report.index), str(tmp_path / "page.png")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"{len(FIGURES)}/{len(FIGURES)} images loaded" in result.stdout
    assert (tmp_path / "page.png").read_bytes().startswith(PNG_MAGIC)

    # The check can fail: a page whose figure does not decode.
    page = report.index.read_text(encoding="utf-8")
    broken = tmp_path / "broken.html"
    broken.write_text(re.sub(r"base64,[A-Za-z0-9+/=]{100}", "base64,AAAA", page, count=1), encoding="utf-8")
    result = subprocess.run(["bash", str(CHECK), str(broken)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stdout + result.stderr
    assert f"{len(FIGURES) - 1}/{len(FIGURES)} images loaded" in result.stdout
