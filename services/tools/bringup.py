"""The bring-up commands of `vbt`, for a real GelSight Mini on a real Gen3 (the maths: shared/calibration.py).

- ``vbt calibrate-sensor --ball-radius-mm R``: the colour-to-gradient model (depth from RGB) from
  presses of a ball of known radius, by hand, on the sensor of the graph (or ``--source``), with a
  guide printed step by step; or from saved presses (``--frames DIR``: ``background.png`` and the
  press images). Writes ``OUT/colour_model.npz`` (what ``[sensor] colour_model`` points at), the
  background, every accepted press and ``OUT/calibration.json``. Never moves the arm.
- ``vbt identify-contact-band``: presses the sensor slowly along its optical axis onto an edge
  under it, through the graph's arm (``bridge.arm``: the Gen3 through Kortex, or the simulator),
  records the measured delta against the travel and suggests ``[controller.safety]
  contact_band_m`` (and VBT-MPC's ``delta_band``); ``--write`` puts them in the graph file. The arm
  stops on Ctrl-C, on any error, at ``--max-press-mm`` and at ``--time-limit-s``, then goes back
  to where it started.
- ``vbt calibrate-mount --edge X,Y,Z,DX,DY,DZ``: ``[bridge.kortex] sensor_in_tool`` (T_TC) from
  touches of an edge whose line in the base frame is known; the user jogs the arm to each touch
  (the command only reads the joint states: it never moves the arm); ``--touches-file`` refits
  saved touches; ``--write`` puts the result in the graph file.

Bad input (a file, an argument, a camera or arm that cannot be reached): one line, exit 2.
Ctrl-C: the arm is stopped, what was recorded so far is kept, exit 130.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.bridge import ARMS
from services.commands import add_command
from services.graph import load_graph
from services.segmenter import SegmenterConfig, build_segmenter
from services.sensor import build_sensor, command_line_source, load_colour_model
from services.tools.perception_cli import read_rgb
from shared.calibration import (
    BallPress,
    ContactBand,
    EdgeTouch,
    MountFit,
    analyse_press,
    back_project,
    find_ball_press,
    fit_ball_presses,
    solve_mount,
)
from shared.kinematics import Gen3Kinematics, Gen3Parameters, rotation_vector
from shared.messages import Header, JointState
from shared.perception.depth_from_rgb import depth_from_rgb
from shared.perception.extractors import normalise_depth
from shared.perception.lines import line_to_features
from shared.safety import CONTACT_BAND_M
from shared.tactile_model import SensorIntrinsics, TactileModel

REAL_ROBOT_GRAPH = "real-robot.toml"
DEFAULT_OUT = Path("runs/bringup")
FRAME_TIMEOUT_S = 3.0  # no frame from the camera for this long: it is not delivering
PLACES = (
    "the middle",
    "the top left",
    "the top right",
    "the bottom right",
    "the bottom left",
    "the left, half way down",
    "the right, half way down",
    "the top, half way across",
    "the bottom, half way across",
)


class BringupError(ValueError):
    """A problem the command reports in one line (exit 2)."""


# --- clocks, prompts, devices --------------------------------------------------------------------


class WallClock:
    """The wall clock [s] and a real sleep."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(seconds, 0.0))


Prompt = Callable[[str], None]


def console_prompt(text: str) -> None:
    """Show a step and wait for Enter."""
    print(text, flush=True)
    try:
        input("  press Enter when ready (Ctrl-C to stop) ")
    except EOFError:
        raise BringupError(
            "no terminal to answer the prompts: use --yes (or --frames / --touches-file)"
        ) from None


def no_prompt(text: str) -> None:
    print(text, flush=True)


def _graph(args: argparse.Namespace) -> Any:
    from vbt_config import CONFIG_DIR

    path = args.config or CONFIG_DIR / REAL_ROBOT_GRAPH
    graph = load_graph(path)
    if getattr(args, "source", None):
        graph = graph.with_changes(source=command_line_source(args.source))
    return graph


def make_camera(graph: Any) -> Any:
    """The graph's tactile camera (``[sensor] source``), not connected."""
    sim = graph.simulation
    trial, seed = (sim.trial, sim.seed) if sim is not None else (1, 0)
    return build_sensor(graph.sensor, graph.scenario(), seed, trial).camera


def make_arm(graph: Any) -> Any:
    """The graph's arm (``[bridge] arm``), not connected."""
    return ARMS[graph.bridge.arm](graph)


def tool_kinematics(graph: Any) -> Any:
    """The Gen3 ending at the tool frame T (the robot's tool configuration T_FT)."""
    T_FT = graph.bridge.kortex.T_FT
    return Gen3Kinematics(Gen3Parameters(flange_to_sensor=tuple(map(tuple, T_FT.tolist()))))


def sensor_kinematics(graph: Any) -> Any:
    """The Gen3 ending at the sensor frame C, as the graph's arm has it."""
    return graph.bridge.kortex.kinematics() if graph.bridge.arm == "kortex" else Gen3Kinematics()


def next_frame(camera: Any, clock: Any, timeout_s: float = FRAME_TIMEOUT_S) -> np.ndarray:
    """The camera's next RGB frame; BringupError when none comes within ``timeout_s``."""
    start = clock.now()
    while True:
        frame = camera.read(int(clock.now() * 1e9))
        if frame is not None:
            return np.asarray(frame.rgb)
        if clock.now() - start > timeout_s:
            problem = camera.problem() or "no frame"
            raise BringupError(f"the camera gave no frame for {timeout_s:g} s: {problem}")
        clock.sleep(1.0 / 60.0)


def capture_background(camera: Any, clock: Any, n: int = 10) -> np.ndarray:
    """The no-contact image: the camera's own (a folder's background.png, the GelSight's
    captured one) if it has one, else the mean of ``n`` frames."""
    own = getattr(camera, "background", None)
    if own is not None:
        return np.asarray(own)
    acc = np.zeros((*next_frame(camera, clock).shape,), np.float64)
    for _ in range(n):
        acc += next_frame(camera, clock)
    return np.clip(acc / n + 0.5, 0, 255).astype(np.uint8)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise BringupError(f"cannot write {path}")


def _read_png(path: Path) -> np.ndarray:
    try:
        return read_rgb(path)
    except ValueError as error:
        raise BringupError(f"{path}: {error}") from None


# --- vbt calibrate-sensor --------------------------------------------------------------------------


def _describe_press(press: BallPress) -> str:
    if not press.ok:
        return "; ".join(press.problems)
    u, v = press.centre_px
    return (
        f"contact at ({u:.0f}, {v:.0f}) px, {press.contact_radius_px:.0f} px radius "
        f"(press about {press.press_m * 1e3:.2f} mm), peak change {press.peak_levels:.0f} levels"
    )


def calibrate_sensor(
    images: Iterator[np.ndarray] | list[np.ndarray],
    background: np.ndarray,
    ball_radius_m: float,
    n_presses: int,
    prompt: Prompt,
    out: Path,
    max_tries: int | None = None,
) -> tuple[Any, list[BallPress]]:
    """Take presses from ``images`` (each after a prompt) until ``n_presses`` usable ones, fit the
    model and write everything to ``out``; returns (the fit, the usable presses)."""
    k = SensorIntrinsics()
    out.mkdir(parents=True, exist_ok=True)
    _write_png(out / "background.png", background)
    accepted: list[np.ndarray] = []
    presses: list[BallPress] = []
    source = iter(images)
    tries = 0
    while len(presses) < n_presses:
        step = len(presses) + 1
        prompt(
            f"Step {step + 1} of {n_presses + 2}: press the ball (radius {ball_radius_m * 1e3:.2f} mm) "
            f"straight into the gel near {PLACES[(step - 1) % len(PLACES)]}, 0.5 to 1 mm deep; hold it still"
        )
        img = next(source, None)
        if img is None:
            break
        tries += 1
        press = find_ball_press(img, background, ball_radius_m, k)
        if press.ok:
            presses.append(press)
            accepted.append(img)
            _write_png(out / f"press_{len(presses):02d}.png", img)
            print(f"  press {len(presses)}: ok, {_describe_press(press)}")
        else:
            print(f"  not usable, take it again: {_describe_press(press)}")
        if max_tries is not None and tries >= max_tries:
            break
    if len(presses) < 2:
        raise BringupError(f"only {len(presses)} usable presses (at least 2 are needed, {n_presses} asked)")
    if len(presses) < n_presses:
        print(f"warning: {len(presses)} usable presses of the {n_presses} asked; fitting on those")
    print(f"Step {n_presses + 2} of {n_presses + 2}: the fit")
    fit = fit_ball_presses(accepted, background, presses, ball_radius_m, k)
    fit.model.save(out / "colour_model.npz")
    report = {
        "ball_radius_m": ball_radius_m,
        "presses": [
            {
                "file": f"press_{i + 1:02d}.png",
                "centre_px": list(p.centre_px),
                "contact_radius_px": p.contact_radius_px,
                "press_m": p.press_m,
            }
            for i, p in enumerate(presses)
        ],
        "gradient_rms": fit.gradient_rms,
        "gradient_relative": fit.gradient_relative,
        "depth_rms_m": [c.rms_m for c in fit.checks],
        "holdout_depth_rms_m": [c.rms_m for c in fit.holdout],
        "threshold_levels": fit.model.threshold,
    }
    (out / "calibration.json").write_text(json.dumps(report, indent=1) + "\n")
    return fit, presses


def _print_fit(fit: Any, out: Path) -> None:
    print(
        f"  gradient residual on the caps: RMS {fit.gradient_rms:.4f} "
        f"({100 * fit.gradient_relative:.0f} % of the gradients' RMS)"
    )
    for i, c in enumerate(fit.checks):
        held = f", held out {c.rms_m * 1e6:.0f} um" if fit.holdout else ""
        if fit.holdout:
            held = f", held out {fit.holdout[i].rms_m * 1e6:.0f} um"
        print(
            f"  press {i + 1}: depth vs the ball's shape RMS {c.rms_m * 1e6:.0f} um{held} "
            f"(press about {c.press_m * 1e3:.2f} mm, reconstructed peak {c.peak_m * 1e3:.2f} mm)"
        )
    worst = max((c.relative for c in (fit.holdout or fit.checks)), default=0.0)
    if worst > 0.1:
        print(f"warning: a press's depth is off by {100 * worst:.0f} % of its depth: retake the presses")
    model = (out / "colour_model.npz").resolve()
    print(f"saved {model} (and the presses, background.png, calibration.json in {out})")
    print("use it in the graph:\n  [sensor]\n  colour_model = " + json.dumps(str(model)))


def cmd_calibrate_sensor(args: argparse.Namespace) -> int:
    try:
        if not 0.5 <= args.ball_radius_mm <= 20.0:
            raise BringupError(f"--ball-radius-mm must be in [0.5, 20] mm, got {args.ball_radius_mm}")
        if args.presses < 2:
            raise BringupError(f"--presses must be at least 2, got {args.presses}")
        R = args.ball_radius_mm * 1e-3
        out = Path(args.out)
        print(
            "vbt calibrate-sensor: the colour-to-gradient model from presses of a ball of "
            f"{args.ball_radius_mm:g} mm radius. The arm is not moved."
        )
        if args.frames is not None:
            folder = Path(args.frames)
            if not (folder / "background.png").is_file():
                raise BringupError(f"--frames {folder}: no background.png (the untouched gel) there")
            files = sorted(
                p
                for p in folder.iterdir()
                if p.suffix.lower() in (".png", ".jpg", ".jpeg") and p.name.lower() != "background.png"
            )
            if not files:
                raise BringupError(f"--frames {folder}: no press images there")
            background = _read_png(folder / "background.png")
            print(f"Step 1 of {args.presses + 2}: the background: {folder / 'background.png'}")
            fit, _ = calibrate_sensor(
                (_read_png(p) for p in files), background, R, args.presses, no_prompt, out
            )
        else:
            camera = make_camera(_graph(args))
            prompt = no_prompt if args.yes else console_prompt
            clock = WallClock()
            camera.connect()
            try:
                prompt(f"Step 1 of {args.presses + 2}: leave the gel untouched (the background is captured)")
                background = capture_background(camera, clock)
                fit, _ = calibrate_sensor(
                    _frames_after_prompts(camera, clock),
                    background,
                    R,
                    args.presses,
                    prompt,
                    out,
                    max_tries=4 * args.presses if args.yes else None,
                )
            finally:
                camera.disconnect()
        _print_fit(fit, out)
        return 0
    except KeyboardInterrupt:
        print("\ninterrupted: the presses taken so far are in " + str(args.out), file=sys.stderr)
        return 130
    except ValueError as error:  # BringupError and the loaders' and fit's ValueErrors
        print(f"vbt calibrate-sensor: {error}", file=sys.stderr)
        return 2


def _frames_after_prompts(camera: Any, clock: Any) -> Iterator[np.ndarray]:
    """One fresh frame per press (each taken when the generator is asked, after the prompt)."""
    while True:
        yield next_frame(camera, clock)


# --- measurement from a frame (identify-contact-band, calibrate-mount) ---------------------------


@dataclass
class Measurer:
    """The contour's tactile points and features in a frame, as the segmenter finds them (its
    method, depth from RGB against the background unless the frame carries depth)."""

    extractor: Any
    colour_model: Any
    model: TactileModel
    background: np.ndarray | None = None

    def features(
        self, rgb: np.ndarray, depth: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if depth is None:
            if self.background is None:
                raise BringupError("depth from RGB needs the background (the untouched gel)")
            depth = depth_from_rgb(rgb, self.background, self.colour_model, self.model.intrinsics)
        if getattr(self.extractor, "input_kind", "depth") == "rgb":
            return self.extractor.features(rgb, depth, self.model)
        line = self.extractor.extract(normalise_depth(depth, self.model.intrinsics.z_rest))
        return None if line is None else line_to_features(line, depth, self.model)


def make_measurer(graph: Any, method: str | None, model: TactileModel) -> Measurer:
    config = graph.segmenter if method is None else SegmenterConfig(method=method)
    node = build_segmenter(config, model)
    return Measurer(node.extractor, load_colour_model(graph.sensor.colour_model), model)


def read_frame(camera: Any, clock: Any) -> tuple[np.ndarray, np.ndarray | None] | None:
    frame = camera.read(int(clock.now() * 1e9))
    if frame is None:
        return None
    return np.asarray(frame.rgb), (None if frame.depth_m is None else np.asarray(frame.depth_m))


def _joint_state(q: np.ndarray, q_dot: np.ndarray, t: float) -> Any:
    return JointState(header=Header(stamp_ns=int(t * 1e9), frame_id="base"), q=q, q_dot=q_dot)


# --- vbt identify-contact-band -------------------------------------------------------------------


@dataclass(frozen=True)
class PressLimits:
    speed_mps: float = 0.5e-3  # along the optical axis, toward the surface
    max_press_m: float = 0.004  # travel from the start, at most
    time_limit_s: float = 30.0  # the press and the way back, at most
    period_s: float = 1.0 / 15.0  # one frame per step (the sensor's rate)


@dataclass
class PressRecord:
    t: list[float]
    travel_m: list[float]
    delta_m: list[float]
    stopped_by: str = ""


def press_slowly(
    arm: Any, camera: Any, measurer: Measurer, kinematics: Any, limits: PressLimits, clock: Any
) -> PressRecord:
    """Press along the sensor's optical axis at the start (C's z) at ``limits.speed_mps``,
    recording the travel and the measured delta, until the travel reaches ``max_press_m``; then
    back to the start. The arm is stopped on any exception (Ctrl-C included), past the time limit
    and at the end; the connection is closed by the caller."""
    record = PressRecord([], [], [])
    t0 = clock.now()
    q, q_dot = arm.read(t0)
    T0 = kinematics.sensor_pose(q)
    axis, p0 = T0[:3, 2], T0[:3, 3]

    def travel(q: np.ndarray) -> float:
        return float(axis @ (kinematics.sensor_pose(q)[:3, 3] - p0))

    camera.on_joint_state(_joint_state(q, q_dot, t0))
    first = read_frame(camera, clock)
    if first is None:
        first_rgb = next_frame(camera, clock)
        first = (first_rgb, None)
    if measurer.background is None and first[1] is None:
        measurer.background = first[0]
    if measurer.features(*first) is not None:
        raise BringupError(
            "the sensor sees a contour already: jog it 1 to 3 mm clear of the edge, along its optical axis"
        )
    try:
        twist = np.array([0.0, 0.0, limits.speed_mps, 0.0, 0.0, 0.0])
        while True:
            t = clock.now()
            if t - t0 > limits.time_limit_s:
                record.stopped_by = "time limit"
                break
            q, q_dot = arm.read(t)
            s = travel(q)
            if s >= limits.max_press_m:
                record.stopped_by = "deepest press"
                break
            camera.on_joint_state(_joint_state(q, q_dot, t))
            got = read_frame(camera, clock)
            if got is not None:
                found = measurer.features(*got)
                record.t.append(t - t0)
                record.travel_m.append(s)
                record.delta_m.append(math.nan if found is None else float(found[2][3]))
            arm.send_twist(t, twist)
            clock.sleep(limits.period_s)
        arm.stop(clock.now())
        # Back to the start, as slowly, within what is left of the time limit.
        back = -twist
        while True:
            t = clock.now()
            q, _ = arm.read(t)
            if travel(q) <= 0.0:
                break
            if t - t0 > limits.time_limit_s + limits.max_press_m / limits.speed_mps:
                record.stopped_by += "; the way back ran out of time (the arm stopped short of the start)"
                break
            arm.send_twist(t, back)
            clock.sleep(limits.period_s)
    finally:
        with contextlib.suppress(Exception):  # the stop must not hide the error that got here
            arm.stop(clock.now())
    return record


def band_snippet(band: ContactBand, controller: str) -> str:
    lo, hi = band.band_m
    text = f"[controller.safety]\ncontact_band_m = [{lo:.5f}, {hi:.5f}]\n"
    if controller == "vbt-mpc":
        text += (
            f"[controller]\noverrides = {{ delta_band = [{lo:.5f}, {hi:.5f}], "
            f"xi_desired = [0.0, 0.0, 0.0, {band.delta_desired_m:.5f}] }}\n"
        )
    return text


def _set_key(text: str, table: str, key: str, value: str) -> str | None:
    """``text`` with ``key = value`` set in ``[table]`` (replaced, or added after the header, or a
    new table at the end); None if the key sits on several lines there (a multi-line value)."""
    lines = text.splitlines()
    header = re.compile(r"^\s*\[\s*" + re.escape(table) + r"\s*\]\s*(#.*)?$")
    start = next((i for i, line in enumerate(lines) if header.match(line)), None)
    if start is None:
        return text.rstrip("\n") + f"\n\n[{table}]\n{key} = {value}\n"
    end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
    keyline = re.compile(r"^\s*" + re.escape(key) + r"\s*=")
    for i in range(start + 1, end):
        if keyline.match(lines[i]):
            if lines[i].count("[") != lines[i].count("]") or lines[i].count("{") != lines[i].count("}"):
                return None
            lines[i] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
    lines.insert(start + 1, f"{key} = {value}")
    return "\n".join(lines) + "\n"


def write_config(path: Path, changes: list[tuple[str, str, str]]) -> None:
    """Set each (table, key, value) in the graph file, check the result loads, keep the old one
    as FILE.bak; BringupError (the file untouched) otherwise."""
    text = path.read_text(encoding="utf-8")
    new = text
    for table, key, value in changes:
        changed = _set_key(new, table, key, value)
        if changed is None:
            raise BringupError(f"{path}: [{table}] {key} spans several lines: set it by hand")
        new = changed
    trial = path.with_name(path.name + ".new")
    trial.write_text(new, encoding="utf-8")
    try:
        load_graph(trial)
    except ValueError as error:
        trial.unlink()
        raise BringupError(f"{path} not changed: the change would not load: {error}") from None
    path.with_name(path.name + ".bak").write_text(text, encoding="utf-8")
    trial.replace(path)


def cmd_identify_contact_band(args: argparse.Namespace) -> int:
    arm = None
    try:
        limits = PressLimits(
            speed_mps=args.speed_mm_s * 1e-3,
            max_press_m=args.max_press_mm * 1e-3,
            time_limit_s=args.time_limit_s,
        )
        if not 0.05 <= args.speed_mm_s <= 2.0:
            raise BringupError(f"--speed-mm-s must be in [0.05, 2] mm/s, got {args.speed_mm_s}")
        if not 0.5 <= args.max_press_mm <= 6.0:
            raise BringupError(f"--max-press-mm must be in [0.5, 6] mm, got {args.max_press_mm}")
        if not 1.0 <= args.time_limit_s <= 300.0:
            raise BringupError(f"--time-limit-s must be in [1, 300] s, got {args.time_limit_s}")
        graph = _graph(args)
        model = TactileModel()
        measurer = make_measurer(graph, args.method, model)
        camera, arm = make_camera(graph), make_arm(graph)
        prompt = no_prompt if args.yes else console_prompt
        prompt(
            "vbt identify-contact-band: the arm will press the sensor along its optical axis at "
            f"{args.speed_mm_s:g} mm/s for at most {args.max_press_mm:g} mm ({args.time_limit_s:g} s), then "
            "go back. Before: the sensor 1 to 3 mm above a rigid straight edge, the edge across the "
            "image; the e-stop in reach. Ctrl-C stops the arm."
        )
        record, band = identify_contact_band(arm, camera, measurer, sensor_kinematics(graph), limits)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "contact-band.json").write_text(
            json.dumps({"t_s": record.t, "travel_m": record.travel_m, "delta_m": record.delta_m}) + "\n"
        )
        _print_band(band, record, graph.controller.name)
        if args.write:
            path = Path(args.config) if args.config else _default_graph_path()
            lo, hi = band.band_m
            write_config(path, [("controller.safety", "contact_band_m", f"[{lo:.5f}, {hi:.5f}]")])
            print(f"wrote contact_band_m to {path} (the old file: {path.name}.bak)")
        return 0
    except KeyboardInterrupt:
        print("\ninterrupted: the arm was stopped", file=sys.stderr)
        return 130
    except ValueError as error:
        print(f"vbt identify-contact-band: {error}", file=sys.stderr)
        return 2
    except Exception as error:  # an arm or camera failure: the arm was stopped on the way out
        print(f"vbt identify-contact-band: stopped: {type(error).__name__}: {error}", file=sys.stderr)
        return 1


def _default_graph_path() -> Path:
    from vbt_config import CONFIG_DIR

    return CONFIG_DIR / REAL_ROBOT_GRAPH


def identify_contact_band(
    arm: Any, camera: Any, measurer: Measurer, kinematics: Any, limits: PressLimits, clock: Any = None
) -> tuple[PressRecord, ContactBand]:
    """Connect, press (:func:`press_slowly`), disconnect (the arm stopped whatever happens), analyse."""
    clock = clock or WallClock()
    arm.connect()
    begin = getattr(arm, "begin", None)
    if begin is not None:  # the simulated arm holds still until its run begins
        begin(clock.now())
    try:
        camera.connect()
        try:
            record = press_slowly(arm, camera, measurer, kinematics, limits, clock)
        finally:
            camera.disconnect()
    finally:
        arm.disconnect()
    if record.stopped_by.startswith("time limit"):
        raise BringupError(
            f"the time limit ({limits.time_limit_s:g} s) ended the press before "
            f"{limits.max_press_m * 1e3:g} mm: "
            "nothing concluded (the arm was stopped and taken back)"
        )
    return record, analyse_press(record.travel_m, record.delta_m)


def _print_band(band: ContactBand, record: PressRecord, controller: str) -> None:
    lo, hi = band.band_m
    print(
        f"{len(record.travel_m)} frames; first contact at {band.first_contact_travel_m * 1e3:.2f} mm "
        f"of travel (delta {band.delta_at_contact_m * 1e3:.3f} mm); usable to "
        f"{band.deepest_usable_travel_m * 1e3:.2f} mm "
        f"({band.end}); delta follows the press at {-band.slope:.2f} mm per mm, residual "
        f"{band.residual_rms_m * 1e6:.0f} um RMS"
    )
    paper_lo, paper_hi = CONTACT_BAND_M
    print(
        f"measured band: {lo * 1e3:.3f} <= delta <= {hi * 1e3:.3f} mm "
        f"(the paper's: {paper_lo * 1e3:.1f} to {paper_hi * 1e3:.1f} mm)"
    )
    for w in band.warnings:
        print(f"warning: {w}")
    print("suggested keys for the graph:\n" + band_snippet(band, controller), end="")


# --- vbt calibrate-mount -----------------------------------------------------------------------------


def take_touch(arm: Any, camera: Any, measurer: Measurer, kinematics: Any, clock: Any) -> EdgeTouch | None:
    """The tool pose and the edge's points in C now (None: no contour in the frame)."""
    t = clock.now()
    q, q_dot = arm.read(t)
    camera.on_joint_state(_joint_state(q, q_dot, t))
    got = read_frame(camera, clock)
    if got is None:
        got = (next_frame(camera, clock), None)
    found = measurer.features(*got)
    if found is None:
        return None
    s1, s2, _ = found
    k = measurer.model.intrinsics
    points = np.stack([back_project(s1, k), back_project(s2, k)])
    return EdgeTouch(kinematics.sensor_pose(q), points)


def collect_touches(
    arm: Any,
    camera: Any,
    measurer: Measurer,
    kinematics: Any,
    n: int,
    prompt: Prompt,
    clock: Any,
    max_tries: int | None = None,
) -> list[EdgeTouch]:
    """``n`` touches, each after a prompt (the user jogs the arm there); a frame without a contour
    is retaken. The arm is only read, never commanded."""
    touches: list[EdgeTouch] = []
    tries = 0
    while len(touches) < n:
        prompt(
            f"Touch {len(touches) + 1} of {n}: jog the arm so that the gel presses the edge about 2 mm, "
            "turned and tilted differently from the last touch (20 to 40 deg about the tool's z, 5 to "
            "10 deg of tilt), at another place along it; hold still"
        )
        touch = take_touch(arm, camera, measurer, kinematics, clock)
        tries += 1
        if touch is None:
            print("  no contour in the frame: press the edge and take it again")
        else:
            touches.append(touch)
            print(f"  touch {len(touches)}: edge points (C) {np.round(touch.points_C * 1e3, 2).tolist()} mm")
        if max_tries is not None and tries >= max_tries:
            break
    return touches


def save_touches(path: Path, touches: list[EdgeTouch]) -> None:
    data = [{"T_BT": t.T_BT.tolist(), "points_C": t.points_C.tolist()} for t in touches]
    path.write_text(json.dumps({"touches": data}, indent=1) + "\n")


def load_touches(path: Path) -> list[EdgeTouch]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return [
            EdgeTouch(np.asarray(t["T_BT"], float), np.asarray(t["points_C"], float)) for t in data["touches"]
        ]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise BringupError(f"--touches-file {path}: not a touches file: {error}") from None


def _parse_edge(text: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise BringupError(f"--edge: expected six numbers X,Y,Z,DX,DY,DZ, got {text!r}") from None
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise BringupError(f"--edge: expected six finite numbers X,Y,Z,DX,DY,DZ, got {text!r}")
    d = np.asarray(values[3:])
    if np.linalg.norm(d) < 1e-9:
        raise BringupError("--edge: the direction DX,DY,DZ is zero")
    return np.asarray(values[:3]), d / np.linalg.norm(d)


def _matrix_toml(T: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{x:.6f}" for x in row) + "]" for row in T) + "]"


def describe_mount(fit: MountFit, T_guess: np.ndarray) -> str:
    dp = (fit.T_TC[:3, 3] - T_guess[:3, 3]) * 1e3
    dw = np.degrees(rotation_vector(T_guess[:3, :3].T @ fit.T_TC[:3, :3]))
    se = fit.std_error
    lines = [
        f"fitted in {fit.iterations} iterations: residual {fit.residual_rms_m * 1e3:.3f} mm RMS "
        "(the points' distance from the edge)",
        f"change from the config: translation {np.round(dp, 2).tolist()} mm, "
        f"rotation {np.round(dw, 2).tolist()} deg",
        f"standard errors: translation {np.round(se[:3] * 1e3, 3).tolist()} mm, "
        f"rotation {np.round(np.degrees(se[3:]), 3).tolist()} deg",
    ]
    lines += [f"warning: {w}" for w in fit.warnings]
    lines.append("[bridge.kortex]\nsensor_in_tool = " + _matrix_toml(fit.T_TC))
    return "\n".join(lines)


def cmd_calibrate_mount(args: argparse.Namespace) -> int:
    arm = None
    try:
        e0, d = _parse_edge(args.edge)
        if args.touches < 3:
            raise BringupError(f"--touches must be at least 3, got {args.touches}")
        graph = _graph(args)
        T_guess = graph.bridge.kortex.T_TC
        out = Path(args.out)
        if args.touches_file is not None:
            touches = load_touches(Path(args.touches_file))
        else:
            model = TactileModel()
            measurer = make_measurer(graph, args.method, model)
            camera, arm = make_camera(graph), make_arm(graph)
            prompt = no_prompt if args.yes else console_prompt
            clock = WallClock()
            print(
                "vbt calibrate-mount: T_TC from touches of a known edge. The arm is only read, never moved."
            )
            arm.connect()
            camera.connect()
            try:
                prompt("First: the gel clear of everything (the background is captured)")
                measurer.background = capture_background(camera, clock)
                touches = collect_touches(
                    arm,
                    camera,
                    measurer,
                    tool_kinematics(graph),
                    args.touches,
                    prompt,
                    clock,
                    max_tries=4 * args.touches if args.yes else None,
                )
            finally:
                camera.disconnect()
                arm.disconnect()
            out.mkdir(parents=True, exist_ok=True)
            save_touches(out / "touches.json", touches)
            print(f"touches saved to {out / 'touches.json'} (refit: --touches-file)")
        fit = solve_mount(touches, e0, d, T_guess)
        print(describe_mount(fit, T_guess))
        if args.write:
            path = Path(args.config) if args.config else _default_graph_path()
            write_config(path, [("bridge.kortex", "sensor_in_tool", _matrix_toml(fit.T_TC))])
            print(f"wrote sensor_in_tool to {path} (the old file: {path.name}.bak)")
        return 0
    except KeyboardInterrupt:
        print("\ninterrupted (the arm was not moved by this command)", file=sys.stderr)
        return 130
    except ValueError as error:
        print(f"vbt calibrate-mount: {error}", file=sys.stderr)
        return 2


# --- registration ---------------------------------------------------------------------------------


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register the bring-up subcommands on the `vbt` parser."""
    graph_help = "the graph (default: config/real-robot.toml)"
    p = add_command(sub, "calibrate-sensor")
    p.add_argument("--ball-radius-mm", type=float, required=True, help="the calibration ball's radius [mm]")
    p.add_argument("--presses", type=int, default=8, help="usable presses to take (default 8)")
    p.add_argument("--config", default=None, help=graph_help)
    p.add_argument(
        "--source",
        default=None,
        help="the camera instead of the graph's: gelsight[:NAME], folder:DIR, video:FILE",
    )
    p.add_argument(
        "--frames",
        default=None,
        help="saved presses instead of a camera: DIR with background.png and the press images",
    )
    p.add_argument("--yes", action="store_true", help="no prompts: each frame the camera gives is a press")
    p.add_argument(
        "--out", default=str(DEFAULT_OUT / "sensor"), help="output folder (default runs/bringup/sensor)"
    )
    p.set_defaults(func=cmd_calibrate_sensor)

    p = add_command(sub, "identify-contact-band")
    p.add_argument("--config", default=None, help=graph_help)
    p.add_argument("--source", default=None, help="the camera instead of the graph's")
    p.add_argument(
        "--method",
        default=None,
        choices=("nnalf", "ealf", "eaef", "caef"),
        help="the extractor (default: the graph's segmenter)",
    )
    p.add_argument("--speed-mm-s", type=float, default=0.5, help="press speed [mm/s] (default 0.5)")
    p.add_argument(
        "--max-press-mm", type=float, default=4.0, help="the deepest travel from the start [mm] (default 4)"
    )
    p.add_argument("--time-limit-s", type=float, default=30.0, help="the press's time limit [s] (default 30)")
    p.add_argument(
        "--write", action="store_true", help="write contact_band_m into the graph file (FILE.bak kept)"
    )
    p.add_argument("--yes", action="store_true", help="no confirmation prompt")
    p.add_argument(
        "--out", default=str(DEFAULT_OUT), help="where contact-band.json goes (default runs/bringup)"
    )
    p.set_defaults(func=cmd_identify_contact_band)

    p = add_command(sub, "calibrate-mount")
    p.add_argument("--edge", required=True, help="the edge's line in the base frame: X,Y,Z,DX,DY,DZ [m]")
    p.add_argument("--touches", type=int, default=6, help="touches to take (default 6, at least 3)")
    p.add_argument("--config", default=None, help=graph_help)
    p.add_argument("--source", default=None, help="the camera instead of the graph's")
    p.add_argument(
        "--method",
        default=None,
        choices=("nnalf", "ealf", "eaef", "caef"),
        help="the extractor (default: the graph's segmenter)",
    )
    p.add_argument(
        "--touches-file", default=None, help="refit saved touches (touches.json) instead of touching"
    )
    p.add_argument(
        "--write", action="store_true", help="write sensor_in_tool into the graph file (FILE.bak kept)"
    )
    p.add_argument("--yes", action="store_true", help="no prompts (each touch taken at once)")
    p.add_argument(
        "--out",
        default=str(DEFAULT_OUT / "mount"),
        help="where touches.json goes (default runs/bringup/mount)",
    )
    p.set_defaults(func=cmd_calibrate_mount)
