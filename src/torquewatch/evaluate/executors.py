"""Where evaluation tasks run: in this process, on local processes, or on a Ray cluster (DESIGN §8).

Every runner maps a module-level function over argument tuples and returns the results in submission
order, so the results depend only on the tasks' seeds, never on the runner or the number of workers.
Every task runs with one BLAS/OpenMP thread (:func:`run_task`): a multi-threaded BLAS sums in another
order, and its last bits moved the metrics of the same seeds between local processes and Ray workers
(which Ray starts with one thread); one thread per task is also what parallel workers want.
On Ctrl-C (KeyboardInterrupt) a runner cancels what has not finished and raises :class:`Interrupted`
carrying the results that did finish (in submission order, with their indices).
"""

from __future__ import annotations

import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Sequence

from ..samples import InputError

__all__ = ["Interrupted", "TaskFailed", "Runner", "make_runner", "run_task", "EXECUTORS"]

EXECUTORS = ("local", "ray")


def run_task(function: Callable, *args) -> Any:
    """``function(*args)`` with the BLAS and OpenMP thread pools limited to one thread (module-level, so
    that worker processes and Ray can run it)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return function(*args)


class Interrupted(Exception):
    """A map was interrupted; ``finished`` is the list of (index, result) of the tasks that completed."""

    def __init__(self, finished: list[tuple[int, Any]]) -> None:
        super().__init__(f"interrupted after {len(finished)} finished task(s)")
        self.finished = finished


class TaskFailed(Exception):
    """A task failed (an exception in it, or its worker process died: out of memory, a segfault); ``index`` is
    the task's, ``cause`` says what happened in words, ``finished`` the (index, result) of the completed ones."""

    def __init__(self, index: int, cause: str, finished: list[tuple[int, Any]]) -> None:
        super().__init__(f"task {index} failed: {cause}")
        self.index, self.cause, self.finished = index, cause, finished


def _exception_cause(err: BaseException) -> str:
    text = str(err).strip().splitlines()[0] if str(err).strip() else ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _exit_cause(exitcode: int | None) -> str:
    """A dead worker's exit code in words."""
    if exitcode is None:
        return "its worker process ended abruptly"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = {"SIGKILL": " (out of memory?)", "SIGSEGV": " (a segmentation fault)", "SIGABRT": " (aborted)",
                "SIGBUS": " (a bus error)"}.get(name, "")
        return f"its worker process was killed by {name}{hint}"
    return f"its worker process exited with code {exitcode}"


class Runner:
    """Serial runner (jobs = 1): the reference the others must reproduce."""

    name = "serial"

    def __enter__(self) -> "Runner":
        return self

    def __exit__(self, *exc) -> bool:
        return False

    def map(self, function: Callable, arguments: Sequence[tuple], on_done: Callable[[], None] | None = None) -> list:
        results = []
        try:
            for args in arguments:
                try:
                    results.append(run_task(function, *args))
                except (KeyboardInterrupt, InputError):
                    raise
                except Exception as err:
                    raise TaskFailed(len(results), _exception_cause(err), list(enumerate(results))) from err
                if on_done:
                    on_done()
        except KeyboardInterrupt:
            raise Interrupted(list(enumerate(results))) from None
        return results


def _worker_signals() -> None:
    """In a worker process: Ctrl-C is the parent's to handle (it stops the workers), and SIGTERM ends the
    worker (not the parent's handler, inherited through fork, that would only abort the current task)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _tracked_task(folder: str, index: int, function: Callable, *args) -> Any:
    """:func:`run_task`, leaving the task's index in ``folder``/<pid> while it runs: if the worker dies, the
    parent knows which task it was running."""
    marker = os.path.join(folder, str(os.getpid()))
    with open(marker, "w") as handle:
        handle.write(str(index))
    result = run_task(function, *args)
    os.unlink(marker)
    return result


class _ProcessRunner(Runner):
    name = "local"

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs

    def __enter__(self) -> "_ProcessRunner":
        import tempfile

        self._pool = ProcessPoolExecutor(max_workers=self.jobs, initializer=_worker_signals)
        self._interrupted = False
        self._markers = tempfile.TemporaryDirectory(prefix="torquewatch-tasks-")
        return self

    def __exit__(self, *exc) -> bool:
        self._pool.shutdown(wait=not self._interrupted, cancel_futures=self._interrupted)
        self._markers.cleanup()
        return False

    def _running_task(self, pid: int | None) -> int | None:
        try:
            with open(os.path.join(self._markers.name, str(pid))) as handle:
                return int(handle.read())
        except (OSError, ValueError):
            return None

    def _stop(self) -> None:
        """Cancel what has not started and end the workers now with SIGTERM (they ignore SIGINT): the tasks
        they run are abandoned (waiting for them could take minutes). The pool's own list of its processes
        (``_processes``; Python 3.14's ``terminate_workers`` reads the same) is taken before ``shutdown``
        forgets it."""
        self._interrupted = True
        workers = list((getattr(self._pool, "_processes", None) or {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for process in workers:
            process.terminate()
        # the pool's manager thread joins the ended workers and closes its wake-up pipe: waited for here, so that it
        # cannot close the pipe while the interpreter's exit hook writes to it (a race in CPython 3.11's
        # concurrent.futures, which then prints "OSError: [Errno 9] Bad file descriptor" at exit)
        manager = getattr(self._pool, "_executor_manager_thread", None)
        if manager is not None:
            manager.join(timeout=5.0)

    def map(self, function, arguments, on_done=None):
        futures = [self._pool.submit(_tracked_task, self._markers.name, i, function, *args)
                   for i, args in enumerate(arguments)]
        workers = list((getattr(self._pool, "_processes", None) or {}).values())

        def finished():
            return [(i, f.result()) for i, f in enumerate(futures)
                    if f.done() and not f.cancelled() and f.exception() is None]

        results = []
        try:
            try:
                for future in futures:  # in submission order
                    results.append(future.result())
                    if on_done:
                        on_done()
            except BrokenProcessPool:  # a worker died: a crash, or SIGTERM to the whole process group
                time.sleep(0.5)  # a signal to the group reaches this process too, as KeyboardInterrupt
                workers += list((getattr(self._pool, "_processes", None) or {}).values())
                # the pool ends the other workers with SIGTERM once one has died: the one that died first is not them
                dead = sorted((w for w in workers if w.exitcode not in (None, 0)),
                              key=lambda w: w.exitcode == -signal.SIGTERM)
                done = finished()
                index = next((task for task in (self._running_task(w.pid) for w in dead) if task is not None),
                             None)
                if index is None:  # not known: the first task that did not finish
                    index = next((i for i, f in enumerate(futures) if i not in dict(done)), len(results))
                self._stop()
                raise TaskFailed(index, _exit_cause(dead[0].exitcode if dead else None), done) from None
            except (InputError, TaskFailed):
                raise
            except Exception as err:  # the task raised
                done = finished()
                self._stop()
                raise TaskFailed(len(results), _exception_cause(err), done) from err
        except KeyboardInterrupt:  # Ctrl-C, or SIGTERM (the CLI turns it into KeyboardInterrupt)
            done = finished()
            self._stop()
            raise Interrupted(done) from None
        return results


class _RayRunner(Runner):
    """Tasks on a Ray cluster (``address``), or on a local Ray instance started for the run with ``jobs`` CPUs.
    A cluster's workers must be able to import torquewatch (install it there, or pass a runtime_env)."""

    name = "ray"

    def __init__(self, jobs: int, address: str | None) -> None:
        try:
            import ray
        except ImportError as err:
            raise InputError("executor: ray is not installed (pip install 'torquewatch[ray]', pinned ray==2.60.0)") \
                from err
        self._ray = ray
        self.jobs = jobs
        self.address = address

    def __enter__(self) -> "_RayRunner":
        ray = self._ray
        self._started = not ray.is_initialized()
        if self._started:
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            options = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
            try:
                if self.address:
                    ray.init(address=self.address, **options)
                else:
                    ray.init(num_cpus=self.jobs, **options)
            except (ConnectionError, RuntimeError, ValueError) as err:
                where = self.address or "a local instance"
                raise InputError(f"address: cannot start or reach Ray at {where}: {err}") from err
        return self

    def __exit__(self, *exc) -> bool:
        if self._started:
            self._ray.shutdown()
        return False

    def map(self, function, arguments, on_done=None):
        ray = self._ray
        remote = ray.remote(run_task)
        refs = [remote.remote(function, *args) for args in arguments]
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                if on_done:
                    for _ in ready:
                        on_done()
            results, failure = [], None
            for i, ref in enumerate(refs):  # in submission order
                try:
                    results.append(ray.get(ref))
                except Exception as err:  # the task raised, or its worker died (RayTaskError, WorkerCrashedError)
                    failure = failure or (i, err)
                    results.append(None)
            if failure is not None:
                i, err = failure
                raise TaskFailed(i, _exception_cause(getattr(err, "cause", None) or err),
                                 [(k, r) for k, r in enumerate(results) if k != i and r is not None])
            return results
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            done = set(ray.wait(refs, num_returns=len(refs), timeout=0)[0])
            finished = []
            for i, ref in enumerate(refs):
                if ref in done:
                    try:
                        finished.append((i, ray.get(ref, timeout=0)))
                    except Exception:  # cancelled or failed: not finished
                        pass
            raise Interrupted(finished) from None


def make_runner(executor: str = "local", *, jobs: int = 1, address: str | None = None) -> Runner:
    """A runner for ``executor`` (``local``: this process when ``jobs`` is 1, else local processes; ``ray``:
    the cluster at ``address``, or a local Ray instance with ``jobs`` CPUs)."""
    if executor not in EXECUTORS:
        raise InputError(f"executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    if address is not None and executor != "ray":
        raise InputError("address: only with --executor ray")
    if executor == "ray":
        return _RayRunner(max(1, jobs), address)
    return Runner() if jobs <= 1 else _ProcessRunner(jobs)
