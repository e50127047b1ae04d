"""Independent tasks on a local process pool, or on a dask.distributed cluster.

The studies (``bench/reproduce.py``, ``bench/surveys.py``) and ``wiener-mapping map`` over a
folder of bags consist of independent tasks: a function applied to each of many arguments, every
result written as it arrives. :func:`run_tasks` runs them

* in this process, in order, with ``workers=1`` (debugging, tests);
* on a local :class:`~concurrent.futures.ProcessPoolExecutor` by default — ``workers``
  single-threaded processes, at most ``2·workers`` tasks queued so that results stream back in
  roughly the order of the tasks;
* on a `dask.distributed <https://distributed.dask.org>`_ cluster with ``scheduler=ADDRESS``
  (``tcp://host:8786``, from ``dask scheduler`` and ``dask worker`` on the machines), when the
  work outgrows one machine. The function and its arguments travel by cloudpickle, so a
  function defined in a script works too; each task must be seeded by its arguments (they are
  all the package's), so the results do not depend on where a task ran.

Results are yielded as :class:`Done` values as they complete; a task that raised is reported
with its exception instead of ending the whole run, so a long study keeps what it has.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_int

T = TypeVar('T')
R = TypeVar('R')

__all__ = ['Done', 'run_tasks']


@dataclass(frozen=True)
class Done(Generic[T, R]):
    """A finished task: its argument, and its result or the exception it raised.

    Attributes:
        task: the argument the function was called with.
        result: the return value (None when the task failed).
        error: the exception (None when it succeeded).
    """

    task: T
    result: R | None
    error: BaseException | None = None


def _limit_threads_and_nice(nice: int) -> None:
    # Each worker is one single-threaded job: BLAS threads on top of the worker processes would
    # oversubscribe the cores. Both only apply to what the worker imports from now on.
    for var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
        os.environ.setdefault(var, '1')
    if nice:
        os.nice(nice)


def run_tasks(fn: Callable[[T], R], tasks: Iterable[T], *, workers: int | None = None,
              scheduler: str | None = None, nice: int = 0,
              connect_timeout: float = 10.0) -> Iterator[Done[T, R]]:
    """Apply ``fn`` to every task, locally or on a dask cluster; yield each :class:`Done`.

    Args:
        fn: a function of one argument; must be picklable (a module-level function) for the
            process pool.
        tasks: the arguments.
        workers: local worker processes (default: the number of CPUs); 1 runs in this
            process. Ignored with ``scheduler``.
        scheduler: address of a dask.distributed scheduler (``tcp://host:8786``), or None for
            the local pool.
        nice: niceness increment of the local workers (≥ 0), so a long study leaves a shared
            machine usable.
        connect_timeout: seconds to wait for the scheduler before giving up (``scheduler``
            only).

    Raises:
        ValidationError: invalid ``workers`` or ``nice``; a scheduler that cannot be reached
            (one line naming it).
    """
    n = as_int((os.cpu_count() or 1) if workers is None else workers, "workers", 1)
    nice = as_int(nice, 'nice', 0)
    if scheduler is not None:
        yield from _run_dask(fn, tasks, scheduler, connect_timeout)
    elif n == 1:
        for task in tasks:
            try:
                yield Done(task, fn(task))
            except Exception as exc:  # noqa: BLE001 - reported to the caller, the run goes on
                yield Done(task, None, exc)
    else:
        yield from _run_pool(fn, tasks, n, nice)


def _run_pool(fn: Callable[[T], R], tasks: Iterable[T], workers: int,
              nice: int) -> Iterator[Done[T, R]]:
    queue = iter(tasks)
    with ProcessPoolExecutor(workers, initializer=_limit_threads_and_nice,
                             initargs=(nice,)) as pool:
        pending: dict[Future[R], T] = {}

        def top_up() -> None:
            while len(pending) < 2 * workers:
                task = next(queue, _END)
                if task is _END:
                    return
                pending[pool.submit(fn, task)] = task  # type: ignore[arg-type]

        top_up()
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                task = pending.pop(fut)
                exc = fut.exception()
                yield Done(task, None, exc) if exc is not None else Done(task, fut.result())
            top_up()


_END: Any = object()


def _run_dask(fn: Callable[[T], R], tasks: Iterable[T], scheduler: str,
              connect_timeout: float) -> Iterator[Done[T, R]]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        msg = ('scheduler: dask.distributed is not installed (pip install -r requirements.txt '
               'installs the pinned version)')
        raise ValidationError(msg) from None
    try:
        client = Client(scheduler, timeout=f'{connect_timeout:g}s')
    except (OSError, TimeoutError) as exc:
        msg = f'scheduler: cannot reach the dask scheduler at {scheduler!r} ({exc})'
        raise ValidationError(msg) from None
    with client:
        items = list(tasks)
        # pure=False: two equal arguments are two runs (dask would otherwise merge them)
        futures = client.map(fn, items, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures):
            task = items[index[fut.key]]
            if fut.status == 'error':
                yield Done(task, None, fut.exception())
            else:
                yield Done(task, fut.result())
