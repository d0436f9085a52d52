"""Spread independent runs over processes (joblib) or a Ray cluster (joblib's Ray backend).

Runs share nothing and are seeded by their index, so the order in which they finish does
not change any number: results are yielded as they come, so that the caller can write each
one at once (an interrupted experiment keeps every finished run).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

from joblib import Parallel, delayed, effective_n_jobs, parallel_config

#: ``--backend`` choices
BACKENDS = ("loky", "ray")


class WorkerDied(RuntimeError):
    """A worker process ended before returning its task (killed, out of memory); the finished tasks stay saved."""


def _worker_deaths() -> tuple[type[BaseException], ...]:
    """The exceptions by which loky and Ray report a worker that died."""
    from joblib.externals.loky.process_executor import TerminatedWorkerError

    deaths: list[type[BaseException]] = [TerminatedWorkerError]
    try:
        from ray.exceptions import RayActorError, WorkerCrashedError
    except ImportError:
        pass
    else:
        deaths += [RayActorError, WorkerCrashedError]
    return tuple(deaths)


def _ray_backend() -> None:
    """Register joblib's Ray backend (connecting to Ray first if needed), or say how to install it."""
    try:
        import ray
        from ray.util.joblib import register_ray
    except ImportError as err:
        raise RuntimeError(
            f"--backend ray needs Ray: pip install 'sb3-incrl[ray]' (or 'ray[default]'); importing it failed: {err}"
        ) from err
    if not ray.is_initialized():
        ray.init()  # the cluster of RAY_ADDRESS if set, else a local instance
    register_ray()


def run_tasks(
    fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], jobs: int, backend: str = "loky"
) -> Iterator[Any]:
    """``fn(*task)`` for every task, yielded in completion order.

    ``jobs`` = 1 with the default backend runs in this process (no start-up cost, easy to
    debug); otherwise joblib starts ``jobs`` workers (-1: one per core). With ``"ray"`` the
    work goes to the Ray instance ``ray.init`` connected to (a local one is started if none).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is unknown; allowed: {list(BACKENDS)}")
    if not tasks:
        return iter(())
    if jobs == 1 and backend == "loky":
        return (fn(*task) for task in tasks)
    if backend == "ray":
        _ray_backend()
    return _parallel(fn, tasks, jobs, backend)


def _parallel(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], jobs: int, backend: str) -> Iterator[Any]:
    try:
        yield from _results(fn, tasks, jobs, backend)
    except _worker_deaths() as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise WorkerDied(
            f"a {backend} worker died before finishing its task ({type(err).__name__}: {first_line})"
        ) from err


def _results(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], jobs: int, backend: str) -> Iterator[Any]:
    with parallel_config(backend=backend, n_jobs=jobs):
        if backend == "loky":
            yield from Parallel(return_as="generator_unordered")(delayed(fn)(*task) for task in tasks)
            return
        # joblib's Ray backend returns lists only: chunks of a few tasks per worker keep the
        # cluster busy and still hand back (and let the caller save) finished runs as they come.
        chunk = 4 * effective_n_jobs()
        parallel = Parallel()
        for begin in range(0, len(tasks), chunk):
            yield from parallel(delayed(fn)(*task) for task in tasks[begin : begin + chunk])
