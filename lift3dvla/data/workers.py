"""Concurrency for collection: worker processes with progress events, and a background store writer.

Worker processes are spawned (never forked: no inherited GL context, and the child imports
``lift3dvla.envs`` before MuJoCo when it unpickles the job). Killing them at any moment is safe:
stores keep every committed episode.
"""

from __future__ import annotations

import multiprocessing as mp
import queue as queue_module
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, TypeVar

Result = TypeVar("Result")
# job(item, progress) -> result; progress(*event) reports to the parent
Job = Callable[[Any, Callable[..., None] | None], Result]

_progress_queue: mp.Queue | None = None


def init_worker(progress_queue: mp.Queue | None = None) -> None:
    """Set up a worker process: progress events go to ``progress_queue``; torch runs single-threaded
    (one process per core, and torch's intra-op threads would contend with the software renderer's
    for the small per-frame tensors)."""
    global _progress_queue
    _progress_queue = progress_queue
    import torch

    torch.set_num_threads(1)


def _send(*event: Any) -> None:
    _progress_queue.put(event)


def _run_job(job: Job, item: Any) -> Any:
    return job(item, _send if _progress_queue is not None else None)


def run_in_processes(job: Job, items: list, processes: int, progress: Callable[..., None] | None = None) -> list:
    """``[job(item, progress) for item in items]`` in up to ``processes`` spawned processes, one item
    per process at a time. ``progress`` receives the workers' events in this process. The first error
    in any worker stops all of them and is raised here."""
    context = mp.get_context("spawn")
    progress_queue = context.Queue()
    pool = context.Pool(min(processes, len(items)), initializer=init_worker, initargs=(progress_queue,))
    try:
        results = [pool.apply_async(_run_job, (job, item)) for item in items]
        while not all(result.ready() for result in results):
            _drain(progress_queue, progress, timeout=0.2)
            for result in results:
                if result.ready() and not result.successful():
                    result.get()  # re-raises the worker's error; the handler below stops the others
        _drain(progress_queue, progress, timeout=0.0)
        outputs = [result.get() for result in results]
    except BaseException:  # an error or Ctrl-C: stop every worker now
        pool.terminate()
        raise
    else:
        pool.close()  # let the workers exit on their own, releasing what they hold
    finally:
        pool.join()
        progress_queue.close()
        progress_queue.join_thread()
    return outputs


def _drain(progress_queue: mp.Queue, progress: Callable[..., None] | None, timeout: float) -> None:
    """Hand every queued event to ``progress``, waiting up to ``timeout`` for the first."""
    try:
        event = progress_queue.get(timeout=timeout) if timeout else progress_queue.get_nowait()
        while True:
            if progress:
                progress(*event)
            event = progress_queue.get_nowait()
    except queue_module.Empty:
        pass


class BackgroundWriter:
    """Runs writes, in order, on one background thread: an episode is compressed and written while the
    next one records. At most one write is in flight, so memory stays at one pending episode."""

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="store-writer")
        self._pending: Future | None = None

    def submit(self, fn: Callable, *args: Any, **kwargs: Any) -> None:
        self.wait()
        self._pending = self._pool.submit(fn, *args, **kwargs)

    def wait(self) -> None:
        """Block until the last write is done; re-raises its error."""
        if self._pending is not None:
            self._pending.result()
            self._pending = None

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self._pool.shutdown()
