"""Worker processes that each build one env and run whole episodes or trials on it.

Used by evaluation (whole trials) and random collection (whole episodes). The processes are
spawned, not forked: the parent's simulator and renderer (SAPIEN, Warp) are not fork-safe. A
worker ignores SIGINT, which reaches the whole process group, so the parent alone decides what an
interrupt keeps. Each worker builds its env in its first task rather than in the pool's
initializer: an error there would make the pool restart the worker for ever, while a task's error
reaches the parent.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal

import torch

__all__ = ["worker_env", "env_pool", "cores", "interruptible"]

_WORKER: dict = {}  # in a worker: its env factory, and its env once built


def cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _start_worker(env_factory, threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    _WORKER["factory"] = env_factory


def worker_env():
    """This worker's env, built by ``env_factory()`` on the first call."""
    if "env" not in _WORKER:
        _WORKER["env"] = _WORKER["factory"]()
    return _WORKER["env"]


def _started() -> bool:
    return True


@contextlib.contextmanager
def env_pool(workers: int, env_factory, start_timeout: float = 300.0):
    """A pool of ``workers`` spawned processes sharing the cores; each task calls :func:`worker_env`.
    On leaving, also by an exception or an interrupt, the workers are stopped: the tasks under way
    are lost, never half kept. A worker that cannot start (its process dies before the first task,
    e.g. when the code it imports was changed under a running job) would be restarted by the pool
    for ever; a pool none of whose workers answers within ``start_timeout`` seconds raises instead."""
    pool = multiprocessing.get_context("spawn").Pool(workers, _start_worker, (env_factory, max(1, cores() // workers)))
    try:
        try:
            pool.apply_async(_started).get(timeout=start_timeout)
        except multiprocessing.TimeoutError:
            raise RuntimeError(
                f"the {workers} worker process(es) did not start within {start_timeout:g} s (their errors are "
                "printed above); a worker imports this folder's code: was it changed under the running job?"
            ) from None
        yield pool
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def interruptible(results, boundary, poll: float = 0.5):
    """The results of a pool's ``imap`` / ``imap_unordered`` iterator, reading ``boundary`` (a
    :class:`~foldrl.interrupts.StepBoundary`) every ``poll`` seconds while waiting, so that a signal
    ends the wait without waiting for a long task to finish."""
    while True:
        boundary.check()
        try:
            item = results.next(timeout=poll)
        except StopIteration:
            return
        except multiprocessing.TimeoutError:
            continue
        yield item
