"""Where the study's independent runs execute: inline, a local process pool, or a Dask cluster.

Three engines with one interface (``submit(fn, *args) -> future``, ``wait_any(futures)`` -> the
done ones, ``close()``):

* :class:`SerialEngine` (``workers=1``): runs each task at ``submit``, in this process (the
  serial path: monkeypatching, the caller's progress messages and exceptions behave as before).
* :class:`PoolEngine`: ``concurrent.futures.ProcessPoolExecutor`` with the ``spawn`` context
  (a fresh interpreter per worker: no forked Drake or OpenBLAS state).  Tasks get only
  picklable arguments (paths, config values, plan arrays); the Drake diagrams are built in the
  worker.
* :class:`DaskEngine` (``--cluster ADDRESS``): ``dask.distributed.Client(ADDRESS).submit`` on an
  existing scheduler; the workers need this package installed and the scenario and system
  files at the same paths (a shared checkout).  Dask is the optional extra ``cluster``.

No scheduling of our own: the engine decides which worker runs what; the caller assembles
results by key, so the order in which runs finish never changes the tables.

:class:`Progress` is the counter of completed runs on stderr (a tqdm bar on a terminal,
one line per completed run in a log).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import sys

from magman_drake.errors import MagmanError

CLUSTER_HINT = "pip install -e '.[cluster]'"


class EngineError(MagmanError):
    """A bad --workers / --cluster request; one line."""


class SerialEngine:
    workers = 1
    name = "serial"

    def submit(self, fn, *args):
        fut = cf.Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - delivered through the future, as a pool would
            if isinstance(e, (KeyboardInterrupt, SystemExit)):
                raise
            fut.set_exception(e)
        return fut

    def wait_any(self, futures):
        return [f for f in futures if f.done()]

    def close(self):
        pass


def _worker_init():
    # the magman command's setting (magman_drake.cli), for workers started from the API too; spawn
    # imports numpy after this runs only for modules the task itself imports
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    quiet_drake()


def quiet_drake():
    """Drake's INFO lines (each SCP QP that Clarabel gives up on, handled by the SCP) kept out of
    the output: pydrake sets the "drake" logger's level when it is imported, so set it after."""
    import logging

    try:
        import pydrake.common  # noqa: F401
    except ImportError:  # pragma: no cover
        return
    logging.getLogger("drake").setLevel(logging.WARNING)


class PoolEngine:
    name = "process pool"

    def __init__(self, workers: int):
        self.workers = workers
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the spawned workers
        self._pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_worker_init)

    def submit(self, fn, *args):
        return self._pool.submit(fn, *args)

    def wait_any(self, futures):
        return list(cf.wait(futures, return_when=cf.FIRST_COMPLETED).done)

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskEngine:
    name = "dask"

    def __init__(self, address):
        try:
            from distributed import Client
        except ImportError:
            raise EngineError(f"--cluster needs Dask distributed: {CLUSTER_HINT}") from None
        self._own = None
        if isinstance(address, str):
            try:
                self.client = Client(address, timeout="10s")
            except (OSError, TimeoutError, ValueError) as e:
                msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                raise EngineError(f"--cluster {address}: cannot connect: {msg}") from None
            self._own = self.client
        else:  # a Client (tests, notebooks)
            self.client = address
        self.workers = max(len(self.client.scheduler_info().get("workers", {})), 1)

    def submit(self, fn, *args):
        # pure=False: every run is its own task (same-looking arguments are not merged)
        return self.client.submit(fn, *args, pure=False)

    def wait_any(self, futures):
        from distributed import wait

        wait(list(futures), return_when="FIRST_COMPLETED")
        return [f for f in futures if f.done()]

    def close(self):
        if self._own is not None:
            self._own.close()


def make_engine(workers: int | None = None, cluster=None):
    """``cluster`` (an address or a Client) -> DaskEngine; else workers (None: os.cpu_count()) ->
    SerialEngine for 1, PoolEngine otherwise."""
    if cluster is not None:
        return DaskEngine(cluster)
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise EngineError(f"--workers must be an integer >= 1, got {workers!r}")
    return SerialEngine() if workers == 1 else PoolEngine(workers)


class Progress:
    """Completed runs of a known (adjustable) total, on one line of stderr."""

    def __init__(self, total: int, label: str = "runs", enabled: bool = True, stream=None):
        self.total, self.done, self.label, self.enabled = total, 0, label, enabled
        self.stream = stream or sys.stderr
        self._bar = None
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        if enabled and self._tty:  # a bar on a terminal; one plain line per run in a log
            try:
                from tqdm import tqdm
            except ImportError:
                pass
            else:
                self._bar = tqdm(total=total, unit="run", desc=label, file=self.stream, leave=True)

    def drop(self, n: int) -> None:
        """n runs that will not happen (their plan failed)."""
        self.total -= n
        if self._bar is not None:
            self._bar.total = self.total
            self._bar.refresh()

    def step(self) -> None:
        self.done += 1
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(1)
            return
        # a terminal: one line redrawn; a file or pipe: one line per completed run
        end = "" if self._tty and self.done < self.total else "\n"
        print(f"{chr(13) if self._tty else ''}{self.label}: {self.done}/{self.total} done", end=end,
              file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def check_request(workers: int | None, cluster: str | None) -> dict:
    """Check --workers / --cluster before any work (EngineError); the environment variables that
    carry them to a provider (``MAGMAN_WORKERS``, ``MAGMAN_CLUSTER``; empty: nothing given)."""
    env = {}
    if workers is not None:
        if workers < 1:
            raise EngineError(f"--workers must be an integer >= 1, got {workers!r}")
        env["MAGMAN_WORKERS"] = str(workers)
    if cluster:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise EngineError(f"--cluster needs Dask distributed: {CLUSTER_HINT}") from None
        env["MAGMAN_CLUSTER"] = cluster
    return env
