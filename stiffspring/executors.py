"""Where the runs execute: local worker processes (default) or a Dask distributed cluster.

Both take ``tasks`` (a list of ``(key, point)``) and call ``on_result(key,
point, result)`` in the coordinating process as each run ends, so that the
result is stored before anything else happens.

Local workers are long-lived processes (``spawn``: a clean interpreter, no
forked FMU state), each given one run at a time through its own pipe, so
the coordinator always knows which point a worker holds: a worker that dies
(a crashing FMU, a kill) has that point recorded as ``crashed`` and is
replaced; one that overruns the per-run timeout (plus a grace period for the
run's own cooperative check) is killed, recorded as ``timeout`` and replaced.

On Dask the FMU's bytes are scattered to every worker once (no shared file
system needed); a worker that dies takes its task to another worker up to
the scheduler's ``allowed-failures``, then the point is recorded as
``crashed`` (KilledWorker). Workers must run one thread each
(``nthreads=1``): the FMUs are not thread-safe within a process (pythonfmu
instances share its interpreter, and the runs' warnings are caught in
process-wide state), so a cluster with a worker of more threads is refused
before any run (:class:`WorkerThreadsError`).
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import time
from collections import Counter
from multiprocessing.connection import wait
from pathlib import Path

from .runner import run_point

#: Seconds a local worker may overrun the per-run timeout before it is killed.
TIMEOUT_GRACE = 5.0


class WorkerStartupError(RuntimeError):
    """Local worker processes die before they can take a run: nothing was run or stored."""


class WorkerThreadsError(ValueError):
    """A Dask worker runs more than one thread: two runs would share one process. Nothing was run."""


def check_one_thread_per_worker(workers: dict) -> None:
    """``workers``: ``Client.scheduler_info()["workers"]`` (address -> info with ``nthreads``)."""
    threaded = {address: info.get("nthreads") for address, info in workers.items() if info.get("nthreads", 1) > 1}
    if threaded:
        address, nthreads = next(iter(threaded.items()))
        raise WorkerThreadsError(
            f"the Dask worker {address} has nthreads = {nthreads} (threads_per_worker = {nthreads}"
            + (f"; {len(threaded)} such workers" if len(threaded) > 1 else "") + "); a study needs one thread per "
            "worker, as the FMUs are not thread-safe within a process. Start the workers with one thread each: "
            "`dask worker ADDRESS --nthreads 1 --nworkers N`, or LocalCluster(n_workers=N, threads_per_worker=1); "
            "nothing was run")


def _die_with_coordinator(coordinator_pid: int) -> None:
    """Have the kernel kill this worker when its coordinator dies, however it dies (Linux).

    A coordinator killed with SIGKILL cannot stop its workers; without this a
    worker was measured still running a point 1.5 s later (and would run on to
    the point's timeout). Elsewhere this does nothing.
    """
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return
    PR_SET_PDEATHSIG = 1
    if prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
        return
    if os.getppid() != coordinator_pid:  # it died before the request was in place
        os._exit(1)


#: What a worker sends back: how far a run got (its fraction of the stop time), or its result.
PROGRESS, RESULT = "progress", "result"


def kernel_threads(workers: int, cores: int | None = None) -> int:
    """The threads each of ``workers`` local workers gives the compiled kernels: the cores shared out, at least one.

    A study is parallel over its runs first; a large scene's threaded kernels (the multigrid's products
    and sweeps) get what is left, so that workers and their kernels' threads never outnumber the cores."""
    return max(1, (cores or os.cpu_count() or 1) // max(1, workers))


def limit_kernel_threads(threads: int) -> None:
    """Give this process's compiled kernels ``threads`` threads (``NUMBA_NUM_THREADS``, which numba reads when it
    is imported: a worker's runs import it later), unless the user chose a count."""
    os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))


def _worker_main(connection, coordinator_pid: int, threads: int = 1) -> None:
    """A local worker: say it is ready, then run what arrives on ``connection`` until told to stop (None)."""
    limit_kernel_threads(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the coordinator's to handle
    _die_with_coordinator(coordinator_pid)
    connection.send("ready")
    while True:
        try:
            task = connection.recv()
        except EOFError:
            return
        if task is None:
            return
        key, digest, fmu_path, point, config = task
        result = run_point(digest, point, config, fmu_path=fmu_path,
                           progress=lambda fraction, key=key: connection.send((PROGRESS, key, fraction)))
        connection.send((RESULT, key, result))


def _exit_reason(exitcode) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exited with code {exitcode}"


class _Worker:
    def __init__(self, context, threads: int = 1):
        self.connection, child = context.Pipe()
        self.process = context.Process(target=_worker_main, args=(child, os.getpid(), threads), daemon=True)
        self.process.start()
        child.close()
        self.task = None      # (key, point) being run
        self.started = 0.0

    def wait_ready(self, timeout: float = 300.0) -> "_Worker":
        """Block until the worker has started; a worker that dies first is a start-up failure, not a crash
        of any run (typically a script that calls run_study without the ``__main__`` guard)."""
        if self.connection.poll(timeout):
            try:
                if self.connection.recv() == "ready":
                    return self
            except (EOFError, OSError):
                pass
        self.process.join(timeout=5)
        reason = _exit_reason(self.process.exitcode) if self.process.exitcode is not None else "did not start in time"
        self.stop(kill=True)
        raise WorkerStartupError(
            f"a local worker process {reason} before taking a run; nothing was run. If a script calls run_study, "
            "guard its entry with `if __name__ == \"__main__\":` (workers are spawned processes that import it)")

    def stop(self, *, kill: bool = False):
        if kill:
            self.process.kill()
        else:
            try:
                self.connection.send(None)
            except (BrokenPipeError, OSError):
                pass
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.connection.close()


def run_local(tasks, digest, fmu_path, config, on_result, *, workers: int | None = None, on_progress=None) -> None:
    """Run ``tasks`` on ``workers`` local processes (default: one per core); ``on_progress(key, fraction)``
    hears how far each running run got (see :func:`stiffspring.runner.run_point`)."""
    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks)))
    if not tasks:
        return
    context = multiprocessing.get_context("spawn")
    pending = list(reversed(tasks))
    threads = kernel_threads(workers)
    pool = [_Worker(context, threads) for _ in range(workers)]  # started together, then waited for
    try:
        for worker in pool:
            worker.wait_ready()
    except WorkerStartupError:
        for worker in pool:
            worker.stop(kill=True)
        raise
    limit = config["timeout"] + TIMEOUT_GRACE
    try:
        while pending or any(w.task for w in pool):
            for index, worker in enumerate(pool):
                if worker.task is None and pending:
                    key, point = pending.pop()
                    try:
                        worker.connection.send((key, digest, fmu_path, point, config))
                    except (BrokenPipeError, OSError):  # it died while idle: nothing lost, replace it
                        pending.append((key, point))
                        worker.stop(kill=True)
                        pool[index] = _Worker(context, threads).wait_ready()
                        continue
                    worker.task, worker.started = (key, point), time.perf_counter()
            busy = [w for w in pool if w.task]
            ready = wait([w.connection for w in busy] + [w.process.sentinel for w in busy], timeout=0.5)
            for index, worker in enumerate(pool):
                if worker.task is None:
                    continue
                key, point = worker.task
                if worker.connection in ready:
                    result = _received(worker, key, on_progress)
                    if result is not None:
                        worker.task = None
                        on_result(key, point, result)
                        continue
                elapsed = time.perf_counter() - worker.started
                if worker.process.sentinel in ready or not worker.process.is_alive():
                    worker.process.join(timeout=1)
                    result = {"status": "crashed", "run_time": elapsed, "summaries": {},
                              "message": f"the worker process running this point {_exit_reason(worker.process.exitcode)}"}
                elif elapsed > limit:
                    result = {"status": "timeout", "run_time": elapsed, "summaries": {},
                              "message": f"killed after {elapsed:.1f} s (timeout {config['timeout']:g} s per run: "
                                         "`timeout` in the spec or --timeout)"}
                else:
                    continue
                worker.stop(kill=True)
                worker.task = None
                on_result(key, point, result)
                pool[index] = _Worker(context, threads).wait_ready()
    finally:
        for worker in pool:
            worker.stop(kill=worker.task is not None)


def _received(worker, key, on_progress):
    """Read what ``worker`` sent: its progress reports (passed on), then its result, or None for none yet
    (a broken connection is None too: the process's end is then seen as a crash)."""
    try:
        while worker.connection.poll():
            kind, _, value = worker.connection.recv()
            if kind == RESULT:
                return value
            if on_progress is not None:
                on_progress(key, value)
    except (EOFError, OSError):
        return None
    return None


def workers_per_host(workers: dict) -> dict:
    """``Client.scheduler_info()["workers"]`` (address -> info) counted by host: how many workers share its cores."""
    from distributed.comm import get_address_host

    return dict(Counter(get_address_host(address) for address in workers))


def limit_dask_kernel_threads(per_host: dict) -> None:
    """In a Dask task: give the compiled kernels of this worker its share of its host's cores, as a local worker's
    (:func:`kernel_threads`, ``per_host`` from :func:`workers_per_host`), unless ``NUMBA_NUM_THREADS`` is set (the
    user's count, or this one's from an earlier task).

    Before numba is imported the count goes to ``NUMBA_NUM_THREADS``, which it reads then; after, to
    :func:`integrator.compiled.limit_threads`, which holds for the calling thread, the one that steps the FMU.
    """
    if "NUMBA_NUM_THREADS" in os.environ:
        return
    from distributed import get_worker
    from distributed.comm import get_address_host

    threads = kernel_threads(per_host.get(get_address_host(get_worker().address), 1))
    if "numba" not in sys.modules:
        limit_kernel_threads(threads)
    else:
        from integrator.compiled import limit_threads

        limit_threads(threads)


def _dask_run(fmu_bytes, digest, point, config, per_host=None):
    """The Dask task: runs on a worker, the FMU unzipped there once per process, its kernels on the worker's share
    of the host's cores (``per_host``: :func:`workers_per_host` of the cluster when the study was submitted)."""
    from stiffspring.runner import run_point as run

    limit_dask_kernel_threads(per_host or {})
    return run(digest, point, config, fmu_bytes=fmu_bytes)


def run_dask(tasks, digest, fmu_path, config, on_result, *, scheduler: str) -> None:
    """Run ``tasks`` on the Dask distributed cluster at ``scheduler`` (an address, e.g. tcp://host:8786)."""
    from distributed import Client, as_completed
    from distributed.client import FutureCancelledError
    from distributed.scheduler import KilledWorker

    if not tasks:
        return
    with Client(scheduler, timeout=30) as client:
        # the workers there now; one that joins later with more threads is not seen (the scheduler's
        # `dask worker --nthreads` is the place to fix that)
        workers = client.scheduler_info()["workers"]
        check_one_thread_per_worker(workers)
        per_host = workers_per_host(workers)
        fmu_bytes = client.scatter(Path(fmu_path).read_bytes(), broadcast=True)
        futures = {}
        for key, point in tasks:
            future = client.submit(_dask_run, fmu_bytes, digest, point, config, per_host, pure=False,
                                   key=f"stiffspring-run-{digest[:12]}-{len(futures)}-{time.monotonic_ns()}")
            futures[future] = (key, point)
        try:
            for future in as_completed(futures):
                key, point = futures[future]
                try:
                    result = future.result()
                except KilledWorker as error:
                    result = {"status": "crashed", "summaries": {},
                              "message": f"the Dask workers running this point died ({error})"}
                except FutureCancelledError:
                    continue
                except Exception as error:  # a task error is that run's result
                    result = {"status": "error", "summaries": {}, "message": f"{type(error).__name__}: {error}"}
                on_result(key, point, result)
        finally:
            client.cancel([f for f in futures if not f.done()])
