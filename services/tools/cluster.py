"""Where sweeps run their trials: worker processes on this machine, or a Dask distributed cluster.

Every sweep (``vbt run``, ``vbt tune``, ``vbt experiments``, ``benchmarks/speed_sweep.py``,
``benchmarks/generalization.py``) asks :func:`trial_executor` for a
:class:`concurrent.futures.Executor` and submits its trials to it. Each trial is a pure function of
its arguments (its graph, its seed), so a cluster gives the results a local run gives for the same
seeds, in the same order (callers keep the submission order). A cluster is optional: ``--cluster
ADDRESS`` (a scheduler such as ``tcp://10.0.0.5:8786``, started with ``dask scheduler`` and
``dask worker ADDRESS`` on each machine, each with this project installed) needs the ``cluster``
extra (``pip install -e '.[cluster]'``). Files a trial writes (recordings) land on the worker's disk
under the same path: on several machines, give the sweep an output folder they share.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.context
import signal
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor

__all__ = ["ClusterError", "add_cluster_argument", "stop_executor", "trial_executor"]

CONNECT_TIMEOUT_S = 10.0


class ClusterError(RuntimeError):
    """The cluster cannot be used (the extra is missing, or no scheduler answers)."""


def _worker_init() -> None:
    # Ctrl-C reaches the whole process group: the parent alone handles it (it stops the workers).
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _pool_context(preload: tuple[str, ...]) -> multiprocessing.context.BaseContext:
    """forkserver where there is one (the server imports the simulator once, each worker is a cheap
    fork of it and never of this process's threads), else spawn."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(preload))
        return ctx
    return multiprocessing.get_context("spawn")


@contextlib.contextmanager
def trial_executor(
    jobs: int, cluster: str | None = None, preload: tuple[str, ...] = ()
) -> Iterator[Executor]:
    """An executor for trials: ``jobs`` worker processes here, or the Dask cluster whose scheduler
    is at ``cluster`` (then ``jobs`` is the cluster's business). ``preload``: modules the local
    workers' server imports once."""
    if cluster is None:
        if jobs < 1:
            raise ValueError(f"jobs must be at least 1, got {jobs}")
        pool = ProcessPoolExecutor(
            max_workers=jobs, mp_context=_pool_context(preload), initializer=_worker_init
        )
        try:
            yield pool
        except BaseException:
            stop_executor(pool)
            raise
        finally:
            pool.shutdown(wait=True)
        return
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError(
            "--cluster needs Dask's distributed package: pip install -e '.[cluster]'"
        ) from None
    try:
        client = Client(cluster, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as error:
        raise ClusterError(f"no Dask scheduler answers at {cluster!r}: {error}") from None
    try:
        # pure=False: two trials with equal arguments are still two runs (no result caching).
        with client.get_executor(pure=False) as pool:
            yield pool
    finally:
        client.close()


def stop_executor(pool: Executor) -> None:
    """Stop a failing or interrupted sweep now: pending trials cancelled, local workers terminated
    (the executor has no terminate before Python 3.14; its processes are a stable private attribute);
    a cluster's running tasks are cancelled with their futures."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()


def add_cluster_argument(parser) -> None:
    parser.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run the trials on the Dask distributed cluster whose scheduler is at ADDRESS "
        "(tcp://HOST:8786; needs the 'cluster' extra); default: worker processes on this machine",
    )
