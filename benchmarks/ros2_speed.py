"""What the ros2 service costs per message: converting a pipeline message to its ROS 2 messages and
serializing them to CDR (shared/ros2/convert.py, rosbags), against the pipeline's own msgpack
encode + decode of the same message, measured in the same run (the ratio is what a loaded
machine moves least), and the share of one core at the pipeline's rates.

    .venv/bin/python benchmarks/ros2_speed.py [--repeats 500] [--distro kilted] [--write docs/ros2.md]

Prints one line of JSON: per stream the median time per message [us], the baseline's, their
ratio, and the core share at the stream's rate, with where it ran (machine_info). ``--write``
puts the table, under its provenance header, in the page's ``ros2-speed`` section.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np

from services.tools.provenance import machine_info, write_section
from shared.messages import (
    FeatureEstimate,
    Header,
    JointState,
    Message,
    TactileFrame,
    TwistCommand,
    decode,
    encode,
)
from shared.ros2.convert import TOPICS, Converter
from shared.ros2.types import ros_types

# The streams' rates in config/ros2.toml [Hz]: frames (the Mini), joint states (the bridge), the
# controller's twists and the estimator's estimates.
RATES_HZ = {"frame": 15.0, "joint_state": 125.0, "twist": 50.0, "estimate": 50.0}


def messages() -> dict[str, Message]:
    rng = np.random.default_rng(0)
    stamp = time.time_ns()
    x = np.array([80.0, 118.0, 0.0205, 240.0, 121.0, 0.0207, 0.0012, 0.05, 0.01, 0.0206])
    return {
        "frame": TactileFrame(
            header=Header(stamp_ns=stamp, frame_id="gelsight"),
            rgb=rng.integers(0, 256, (240, 320, 3), dtype=np.uint8),
            depth_m=rng.uniform(0.018, 0.022, (240, 320)).astype(np.float32),
        ),
        "joint_state": JointState(
            header=Header(stamp_ns=stamp, frame_id="base"),
            q=np.radians([0.0, 20.0, 180.0, -100.0, 0.0, -60.0, 90.0]),
            q_dot=np.zeros(7),
        ),
        "twist": TwistCommand(header=Header(stamp_ns=stamp), twist=np.array([0.01, 0, 0.001, 0, 0.05, 0.2])),
        "estimate": FeatureEstimate(
            header=Header(stamp_ns=stamp), initialized=True, x=x, P=np.eye(10) * 1e-6
        ),
    }


def median_us(run: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=500)
    parser.add_argument("--distro", choices=("kilted", "jazzy"), default="kilted")
    parser.add_argument("--write", metavar="PAGE", default=None, help="put the table in this Markdown page")
    args = parser.parse_args()
    types = ros_types(args.distro)
    converter = Converter(types)  # /tf with every joint state: the most it costs
    out: dict[str, object] = {}
    total = 0.0
    for name, message in messages().items():

        def ros2(m: Message = message) -> None:
            for topic, ros_message in converter.convert(m):
                types.serialize(ros_message, TOPICS[topic].ros_type)

        def baseline(m: Message = message) -> None:
            decode(type(m), encode(m))

        repeats = max(10, args.repeats // 10) if name == "frame" else args.repeats
        t_ros2, t_base = median_us(ros2, repeats), median_us(baseline, repeats)
        share = t_ros2 * 1e-6 * RATES_HZ[name]
        total += share
        out[name] = {
            "ros2_us": round(t_ros2, 1),
            "msgpack_us": round(t_base, 1),
            "ratio": round(t_ros2 / t_base, 2),
            "core_share_at_rate": round(share, 4),
            "rate_hz": RATES_HZ[name],
        }
    info = machine_info()
    line = {
        "benchmark": "ros2_speed",
        "distro": args.distro,
        "streams": out,
        "core_share_total": round(total, 4),
    }
    print(json.dumps({**line, **info}))
    if args.write:
        rows = [
            "| stream | rate [Hz] | ros2 service [us] | msgpack encode + decode [us] | ratio "
            "| share of a core |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for name, r in out.items():
            assert isinstance(r, dict)
            rows.append(
                f"| {name} | {r['rate_hz']:g} | {r['ros2_us']} | {r['msgpack_us']} | {r['ratio']} "
                f"| {100 * r['core_share_at_rate']:.2f} % |"
            )
        rows.append(f"\nAll four at their rates: {100 * total:.2f} % of one core (conversion and CDR only).")
        flags = f"--repeats {args.repeats} --distro {args.distro} --write {args.write}"
        command = f"python benchmarks/ros2_speed.py {flags}"
        write_section(args.write, "ros2-speed", "\n".join(rows), command)


if __name__ == "__main__":
    main()
