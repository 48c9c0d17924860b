"""The graph in one process at image level: rendered frames through NNaLF in the closed loop."""

import numpy as np

from services.graph import DEFAULT_GRAPH, GraphConfig, load_graph
from services.tools.run import SimTrial, run_trial, trial_graph
from shared.messages import ContourMeasurement, Message

BAND = (0.0182, 0.022)


def image_graph(scenario: str, vmax: float | None = None) -> GraphConfig:
    g = trial_graph(load_graph(DEFAULT_GRAPH), scenario, "vbt-mpc", trial=1, seed=0, vmax=vmax)
    data = g.model_dump(mode="json")
    data["nodes"] = [n for n in data["nodes"] if n != "logger"]  # the recording has its own tests
    return GraphConfig.model_validate(data)


def test_straight_edge_to_its_end_through_the_segmenter() -> None:
    result = run_trial(image_graph("straight-edge", vmax=0.01))
    m = result.metrics
    assert result.end_reason == "completed", result.end_reason
    assert m.completed and not m.contact_lost
    assert BAND[0] <= m.delta_range_m[0] and m.delta_range_m[1] <= BAND[1]
    assert m.rmse["r"] < 0.5e-3 and m.rmse["beta"] < 0.05
    assert m.mean_forward_speed is not None and m.mean_forward_speed > 0.8 * 0.01
    # No safety stop on the way: every control period after the first contact was running.
    modes = result.series["safety"]
    assert "stopped" not in set(modes[np.flatnonzero(modes == "running")[0] :])


def test_s_shape_for_a_while_without_losing_contact() -> None:
    trial = SimTrial(image_graph("s-shape"))
    measurements: list[Message] = []
    trial.executor.tap(
        lambda stream, m, t: measurements.append(m) if stream == "segmenter/measurement" else None
    )
    trial.run(until_s=6.0)
    trial.close()
    assert not trial.referee.done, trial.referee.end_reason
    series = trial.result().series
    assert np.all(np.isfinite(series["xi_true"][10:]))  # the gel stayed on the contour
    assert trial.referee.progress > 0.03  # and moved along it (1 cm/s, after settling)
    # The measurements came from NNaLF on rendered frames, at about 15 Hz (5 % of frames dropped).
    assert all(isinstance(m, ContourMeasurement) and m.method == "nnalf" for m in measurements)
    assert 0.8 * 15 * 6 <= len(measurements) <= 15 * 6 + 1
    assert sum(m.contact for m in measurements) >= 0.95 * len(measurements)
