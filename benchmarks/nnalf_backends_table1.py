"""Table I's NNaLF row through each inference backend on one dataset: torch fp32 (the reference),
ONNX Runtime fp32 and int8, the same frames and line fit (``vbt eval-extractors --backend B
--precision P`` for each, one thread). Prints one JSON line (each backend's overall and
multi-contact figures, their change against the shipped default's torch fp32, machine info);
``--weights NAME ...`` runs the rows of more checkpoints (a shipped one's name or a
file) after the default's. ``--write`` also writes the table into docs/perception.md
("nnalf-backends-table1" section). Run: ``nice .venv/bin/python
benchmarks/nnalf_backends_table1.py --dataset DIR [--weights NAME ...] [--out DIR] [--write]``,
DIR from ``vbt dataset make --split test --seed S`` (a seed other than the published table's 1).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from services.tools.dataset_io import DatasetReader
from services.tools.perception_cli import evaluate_extractors
from services.tools.provenance import machine_info, write_section

DOC = Path(__file__).resolve().parents[1] / "docs" / "perception.md"
BACKENDS = (("torch", "fp32"), ("onnxruntime", "fp32"), ("onnxruntime", "int8"))
KEYS = ("position_rmse_px", "orientation_rmse_rad", "discrepancy_pct")


def run(dataset: Path, out: Path, weights: list[str] | None = None) -> dict[str, Any]:
    report: dict[str, Any] = {}
    for checkpoint in [None, *(weights or [])]:
        for backend, precision in BACKENDS:
            name = f"{backend}-{precision}" if checkpoint is None else f"{checkpoint}: {backend}-{precision}"
            table, reasons = evaluate_extractors(
                dataset,
                out / name.replace(": ", "-").replace("/", "_"),
                ["nnalf"],
                progress=False,
                threads=1,
                backend=backend,
                precision=precision,
                weights=checkpoint,
            )
            if reasons:
                print(f"nnalf_backends_table1: {name}: {reasons['nnalf']}", file=sys.stderr)
                continue
            report[name] = {subset: table[subset]["nnalf"] for subset in ("all", "multi_contact")}
    base = report.get("torch-fp32")
    if base is not None:
        for r in report.values():
            r["change_pct"] = {
                k: round(100.0 * (r["all"][k] / base["all"][k] - 1.0), 1) if base["all"][k] else None
                for k in KEYS
            }
    return report


def markdown(report: dict[str, Any], dataset: Path) -> str:
    reader = DatasetReader(dataset)
    rows = [
        f"Dataset `{dataset.name}`: {len(reader)} frames. NNaLF, one thread.",
        "",
        "| backend | position RMSE [px] | orientation RMSE [rad] | discrepancy [%] "
        "| multi-contact position [px] / orientation [rad] "
        "| change against the default's torch fp32 (position, orientation, discrepancy) |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in report.items():
        a, m, c = r["all"], r["multi_contact"], r.get("change_pct", {})
        change = ", ".join(f"{c.get(k, 0.0):+.1f} %" for k in KEYS)
        rows.append(
            f"| {name} | {a['position_rmse_px']:.2f} | {a['orientation_rmse_rad']:.4f} "
            f"| {a['discrepancy_pct']:.2f} "
            f"| {m['position_rmse_px']:.2f} / {m['orientation_rmse_rad']:.4f} | {change} |"
        )
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True, help="a `vbt dataset make` folder")
    parser.add_argument("--out", default=None, help="where each backend's eval-extractors output goes")
    parser.add_argument(
        "--weights", nargs="*", default=[], help="more checkpoints (a shipped one's name or a file)"
    )
    parser.add_argument("--write", action="store_true", help=f"write the table into {DOC}")
    args = parser.parse_args()
    dataset = Path(args.dataset)
    with tempfile.TemporaryDirectory() as tmp:
        report = run(dataset, Path(args.out) if args.out else Path(tmp), args.weights)
    print(json.dumps({"backends": report, "dataset": str(dataset), "machine": machine_info()}))
    if args.write:
        command = " ".join(["python", f"benchmarks/{Path(__file__).name}", *sys.argv[1:]])
        write_section(DOC, "nnalf-backends-table1", markdown(report, dataset), command)


if __name__ == "__main__":
    main()
