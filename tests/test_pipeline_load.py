"""benchmarks/pipeline_latency.py's ``--load N``: its busy processes run beside the pipeline, are
stopped at the end, and never outlive the benchmark, even one killed outright."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import load_benchmark, wait_until

ROOT = Path(__file__).resolve().parents[1]


def gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"  # a zombie has stopped: only its parent's wait is left


def test_the_busy_processes_start_and_stop() -> None:
    bench = load_benchmark("pipeline_latency")
    hogs = bench.start_load(2)
    try:
        assert len(hogs) == 2 and all(h.poll() is None for h in hogs)
        assert all(os.getpgid(h.pid) == h.pid for h in hogs)  # each its own group: killed as one
    finally:
        bench.stop_load(hogs)
    assert all(h.poll() is not None for h in hogs)
    assert bench.start_load(0) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_busy_process_ends_when_the_benchmark_is_killed() -> None:
    code = (
        "import sys; sys.path.insert(0, 'benchmarks'); import pipeline_latency as b; "
        "hogs = b.start_load(1); print(hogs[0].pid, flush=True); import time; time.sleep(60)"
    )
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        hog = int(parent.stdout.readline())
        assert not gone(hog)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        assert wait_until(lambda: gone(hog), timeout_s=30.0), f"busy process {hog} outlived the benchmark"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(timeout=30)
    bench = load_benchmark("pipeline_latency")
    with pytest.raises(SystemExit):
        bench.main(["--load", "-1"])
    with pytest.raises(SystemExit):
        bench.main(["--port", "70000"])
