"""Many independent jobs at once: in this process, on local worker processes, or on a
dask.distributed cluster (docs/fleet.md).

``run_many(fn, items, workers, scheduler=None, progress=None)`` calls ``fn(item)`` for
every item and returns one ``Outcome`` per item, in the order of ``items``, whatever
the number of workers and whichever finished first.  An exception raised by ``fn`` is
caught where it was raised and becomes that item's ``Outcome.error``; the other items
go on.  ``fn`` must be importable by the workers (a module-level function, or a
``functools.partial`` of one): the local workers are fresh interpreters, a cluster's
workers other machines.

* ``workers == 1`` and no scheduler: one by one in this process (no dask needed);
* ``workers > 1``: a ``distributed.LocalCluster`` of that many worker processes on
  127.0.0.1, one thread each, never more than the CPUs this process may run on;
* ``scheduler="tcp://HOST:8786"``: the workers of that cluster (``workers`` unused).

Dask is an optional extra (``pip install 'mavguard[fleet]'``); without it the last two
raise ``FleetError`` saying what to install.

Each worker runs its BLAS single-threaded: a dask nanny starts its worker with
OPENBLAS_NUM_THREADS=1 (``distributed.nanny.pre-spawn-environ``), mavguard sets it at
import, and before the first job a worker process sets every OpenBLAS it has loaded to
that count (a worker started without a nanny may have loaded numpy's first).
"""

from __future__ import annotations

import functools
import logging
import os
import sys
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Optional, Sequence

__all__ = ["INSTALL", "FleetError", "Outcome", "Progress", "run_many", "usable_cpus", "have_dask",
           "blas_threads", "worker_info"]

#: what to install for ``workers > 1`` or a scheduler
INSTALL = "pip install 'mavguard[fleet]'"

#: seconds to reach a scheduler, and to wait for its first worker
CONNECT_TIMEOUT = 10.0


class FleetError(Exception):
    """The pool could not be had (dask missing, the scheduler unreachable): one line."""


@dataclass(frozen=True)
class Outcome:
    """What one item gave: ``value`` (``fn``'s return), or ``error`` (one line,
    ``"TypeName: message"``) with the worker's ``traceback``."""

    index: int
    value: Any = None
    error: Optional[str] = None
    traceback: Optional[str] = None

    @property
    def ok(self) -> bool:
        return self.error is None


def have_dask() -> bool:
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# --- in the worker ------------------------------------------------------------------------

def _openblas_libs() -> list:
    """The OpenBLAS libraries loaded in this process (numpy's and scipy's bundle one each)."""
    import ctypes

    paths = []
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                p = line.rsplit(None, 1)[-1]
                if "openblas" in os.path.basename(p).lower() and p not in paths:
                    paths.append(p)
    except OSError:  # not Linux: nothing to check this way
        return []
    libs = []
    for p in paths:
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        for pre in ("scipy_openblas_", "openblas_"):
            for suf in ("64_", ""):
                get = getattr(lib, f"{pre}get_num_threads{suf}", None)
                put = getattr(lib, f"{pre}set_num_threads{suf}", None)
                if get is not None and put is not None:
                    get.restype = ctypes.c_int
                    put.argtypes = [ctypes.c_int]
                    libs.append((os.path.basename(p), get, put))
                    break
            else:
                continue
            break
    return libs


def blas_threads() -> dict:
    """The thread count of every OpenBLAS loaded in this process: {library file: threads}."""
    return {name: int(get()) for name, get, _ in _openblas_libs()}


@functools.lru_cache(maxsize=1)
def _worker_setup() -> None:
    """Once per worker process: BLAS at OPENBLAS_NUM_THREADS (1 unless the user chose)."""
    want = os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        n = max(1, int(want))
    except ValueError:
        n = 1
    for _, get, put in _openblas_libs():
        if get() != n:
            put(n)


def worker_info(_item=None) -> dict:
    """Where a job runs and with how many BLAS threads (a job for checking a cluster)."""
    _worker_setup()
    threads = None
    try:
        from distributed import get_worker

        threads = get_worker().state.nthreads
    except (ImportError, ValueError, AttributeError):
        pass
    return {"pid": os.getpid(), "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
            "blas_threads": blas_threads(), "worker_threads": threads}


def _call(fn: Callable, index: int, item: Any, setup: bool = True) -> Outcome:
    """One item, its exception caught where it was raised (also for a cluster's
    workers, whose exceptions need not unpickle on the client)."""
    if setup:
        _worker_setup()
    try:
        return Outcome(index, fn(item))
    except (Exception, SystemExit) as exc:
        msg = " ".join(str(exc).split()) or "(no message)"
        return Outcome(index, None, f"{type(exc).__name__}: {msg}", traceback.format_exc())


# --- progress -----------------------------------------------------------------------------

class Progress:
    """``label: done/total unit, rate unit/s, ETA`` on stderr: redrawn on a terminal, a
    line every ``every`` seconds (and the last) elsewhere.  Call it as ``progress(done, total)``."""

    def __init__(self, label: str, unit: str = "items", enabled: bool = True, every: float = 5.0,
                 stream=None):
        self.label, self.unit, self.enabled, self.every = label, unit, enabled, every
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.perf_counter()
        self.next_line = self.t0 + every
        self.width = 0

    def start(self) -> None:
        """Restart the clock (after the pool is up: its start is not the jobs' rate)."""
        self.t0 = time.perf_counter()
        self.next_line = self.t0 + self.every

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        el = now - self.t0
        rate = done / el if el > 0 else 0.0
        eta = f"ETA {(total - done) / rate:.0f} s" if rate > 0 and done < total else (
            f"{el:.1f} s" if done >= total else "ETA ?")
        text = f"{self.label}: {done}/{total} {self.unit}, {rate:.2f} {self.unit}/s, {eta}"
        if self.tty:
            pad = max(0, self.width - len(text))
            self.width = len(text)
            print("\r" + text + " " * pad, end="\n" if done >= total else "", file=self.stream, flush=True)
        elif now >= self.next_line or done >= total:
            self.next_line = now + self.every
            print(text, file=self.stream, flush=True)


# --- the map --------------------------------------------------------------------------------

def run_many(fn: Callable[[Any], Any], items: Iterable, workers: int = 1, scheduler: Optional[str] = None,
             progress: Optional[Callable[[int, int], None]] = None) -> list[Outcome]:
    """``fn(item)`` for every item: one ``Outcome`` per item, in input order (module doc)."""
    items = list(items)
    n = len(items)
    if workers < 1:
        raise ValueError("workers must be at least 1")
    if scheduler is None and (workers == 1 or n <= 1):
        out = []
        if progress is not None:
            progress(0, n)
        for i, item in enumerate(items):
            out.append(_call(fn, i, item, setup=False))
            if progress is not None:
                progress(i + 1, n)
        return out
    if not have_dask():
        raise FleetError(f"{'--scheduler' if scheduler else 'more than one worker'} needs dask.distributed: "
                         f"{INSTALL}")
    with _pool(scheduler, min(workers, usable_cpus(), max(1, n))) as client:
        if hasattr(progress, "start"):
            progress.start()
        return _map(client, fn, items, progress)


#: the local workers' dask configuration (a nanny hands its configuration to its worker):
#: no statistical profiler, which samples the running job's stack every 10 ms for a
#: dashboard nobody opens here (distributed.yaml, distributed.worker.profile)
_WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


class _pool:
    """A distributed Client: on a LocalCluster of ``workers`` processes, or on ``scheduler``."""

    def __init__(self, scheduler: Optional[str], workers: int):
        self.scheduler, self.workers = scheduler, workers
        self.cluster = self.client = None

    def __enter__(self):
        from distributed import Client, LocalCluster

        if self.scheduler is None:
            # processes (the guard pass is pure Python: threads would share one GIL), one
            # thread each; no dashboard (no port 8787, no bokeh), only the loopback interface
            import dask

            with dask.config.set(_WORKER_CONFIG):
                self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                            host="127.0.0.1", dashboard_address=None,
                                            silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
            return self.client
        try:
            self.client = Client(self.scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, ValueError, TypeError) as exc:
            raise FleetError(f"cannot reach the dask scheduler at {self.scheduler}: "
                             f"{' '.join(str(exc).split())}") from None
        try:
            self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
        except (TimeoutError, OSError) as exc:
            self.client.close()
            raise FleetError(f"the dask scheduler at {self.scheduler} has no workers "
                             f"(waited {CONNECT_TIMEOUT:.0f} s): start some with "
                             f"`dask worker {self.scheduler} --nthreads 1`") from exc
        return self.client

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        return False


def _map(client, fn: Callable, items: Sequence, progress) -> list[Outcome]:
    from distributed import as_completed

    n = len(items)
    # pure=False: two equal items are two jobs (a task's key is not its arguments' hash)
    futures = client.map(functools.partial(_call, fn), range(n), items, pure=False)
    pending = {f.key: (i, f) for i, f in enumerate(futures)}
    del futures  # a finished job's result is dropped from the cluster once it is read
    out: list = [None] * n
    done = 0
    if progress is not None:
        progress(0, n)
    try:
        for fut in as_completed([f for _, f in pending.values()]):
            i, _ = pending.pop(fut.key)
            if fut.status == "finished":
                out[i] = fut.result()
            else:  # the task itself failed: a worker died under it (KilledWorker), or unpickling
                exc = fut.exception()
                out[i] = Outcome(i, None, f"{type(exc).__name__}: {' '.join(str(exc).split())}",
                                 "".join(traceback.format_exception(exc)))
            del fut
            done += 1
            if progress is not None:
                progress(done, n)
    finally:
        if pending:  # interrupted: what has not run is not left running on a shared cluster
            client.cancel([f for _, f in pending.values()])
    return out
