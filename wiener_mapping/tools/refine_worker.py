"""Refinements in a worker process, so that the estimator's interpreter stays free.

A refinement of a long survey computes for seconds. In a thread of the node it would compete
with the filter thread for the interpreter lock (docs/ros.md §2), so the node runs it in a
child process instead: :class:`RefineWorker` starts ``python -m
wiener_mapping.tools.refine_worker`` (no ROS is imported there), sends it a
:class:`~wiener_mapping.stream.refine_window.RefineTask` and reports the outcome through a
callback, from a reader thread that sleeps in a blocking read meanwhile.

Protocol (pickled frames with an 8-byte length, over the child's stdin and stdout; the child's
stderr is the parent's)::

    parent -> child   ('run', id, task) | ('cancel', id) | ('exit',)
    child -> parent   ('done', id, estimate, seconds) | ('failed', id, error type, message)
                      | ('cancelled', id, message)

* The child polls its stdin once per iteration of the survey method (``should_stop``), so a
  cancel takes effect within one iteration; the dual estimator cannot poll, so a cancel that
  is not acknowledged within :data:`HARD_CANCEL_S` kills the child (the next task starts a new
  one).
* The child runs with one BLAS thread and at the priority ``priority``
  (:data:`~wiener_mapping.params.REFINE_PRIORITY_CHOICES`, docs/refinement.md §7): by default
  ``'low'``, ``nice`` :data:`NICE` above the parent, so on a loaded machine the filter's process
  gets the cores first; ``'idle'`` is Linux ``SCHED_IDLE`` (it runs only on CPU time that no
  other process wants, and a waking filter thread always preempts it; but any other busy
  process starves it: on a saturated machine a refinement may not progress at all); where
  ``SCHED_IDLE`` is not available ``'idle'`` is ``nice`` :data:`IDLE_NICE`. ``'normal'``
  keeps the parent's priority.
* The child exits when its stdin closes (the parent ended, even by SIGKILL) and ignores SIGINT
  (a Ctrl-C to the terminal's process group stops the parent, which then closes the child).
* A child that dies (killed, out of memory) fails the running task with the exit status; the
  next :meth:`RefineWorker.submit` starts a new one.
"""

from __future__ import annotations

import os

#: Priority increment of the child process with ``priority='low'``.
NICE = 10
#: Priority increment with ``priority='idle'`` where ``SCHED_IDLE`` is not available.
IDLE_NICE = 19


def set_priority(priority: str) -> str:
    """Lower this process's CPU priority (module docstring): ``'idle'``, ``'low'`` or
    ``'normal'``. Returns what was applied (``'SCHED_IDLE'``, ``'nice N'`` or ``'normal'``)."""
    if priority == 'idle':
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return 'SCHED_IDLE'
        except (AttributeError, OSError):
            increment = IDLE_NICE
    elif priority == 'low':
        increment = NICE
    else:
        return 'normal'
    try:
        os.nice(increment)
    except OSError:
        return 'normal'
    return f'nice {increment}'


if __name__ == '__main__':
    # The child: lower priority before its imports (a second of numpy and scipy) compete with
    # the node, and one BLAS thread (set before numpy is imported below).
    set_priority(os.environ.get('WIENER_MAPPING_REFINE_PRIORITY', 'low'))
    os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
    os.environ.setdefault('OMP_NUM_THREADS', '1')

import pickle
import select
from collections import deque
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, Any, Final

from wiener_mapping.batch.smoother import RefineCancelled
from wiener_mapping.errors import WienerMappingError
from wiener_mapping.params import REFINE_PRIORITY_CHOICES
from wiener_mapping.stream.refine_window import Estimate, RefineTask, run_task
from wiener_mapping.validation import as_choice

#: Seconds a cancelled task may run on before the child is killed (the dual estimator).
HARD_CANCEL_S: Final = 2.0

_LENGTH: Final = 8


def _write_frame(stream: IO[bytes], obj: object) -> None:
    _write_bytes(stream, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _write_bytes(stream: IO[bytes], data: bytes) -> None:
    stream.write(len(data).to_bytes(_LENGTH, 'little'))
    stream.write(data)
    stream.flush()


class _FrameReader:
    """Frames from a file descriptor, without Python's buffering (so ``select`` sees every
    byte that is not yet consumed)."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._buf = bytearray()
        self.closed = False

    def _frame(self) -> Any:
        if len(self._buf) < _LENGTH:
            return None
        n = int.from_bytes(self._buf[:_LENGTH], 'little')
        if len(self._buf) < _LENGTH + n:
            return None
        data = bytes(self._buf[_LENGTH:_LENGTH + n])
        del self._buf[:_LENGTH + n]
        return pickle.loads(data)   # noqa: S301 - our own child/parent, over our own pipe

    def _fill(self) -> None:
        chunk = os.read(self._fd, 1 << 20)
        if not chunk:
            self.closed = True
        self._buf.extend(chunk)

    def read(self) -> Any:
        """The next frame, blocking; None at end of file."""
        while True:
            frame = self._frame()
            if frame is not None:
                return frame
            if self.closed:
                return None
            self._fill()

    def poll(self) -> Any:
        """A complete frame if one can be had without blocking for long, else None."""
        while True:
            frame = self._frame()
            if frame is not None or self.closed:
                return frame
            ready, _, _ = select.select([self._fd], [], [], 0.0)
            if not ready:
                return None
            self._fill()


def _child() -> int:
    """The worker process: run tasks from stdin until ``exit`` or end of file."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = sys.stdout.buffer
    sys.stdout = sys.stderr           # nothing else may write into the frame channel
    reader = _FrameReader(sys.stdin.fileno())
    queued: deque[tuple[Any, ...]] = deque()     # tasks that arrived during a run
    while True:
        msg = queued.popleft() if queued else reader.read()
        if msg is None or msg[0] == 'exit':
            return 0
        if msg[0] != 'run':
            continue                  # a cancel for a task that has already finished
        job_id, task = msg[1], msg[2]
        stop = {'exit': False}

        def should_stop(job_id: int = job_id, stop: dict[str, bool] = stop) -> bool:
            while True:
                m = reader.poll()
                if m is None:
                    return stop['exit'] or reader.closed
                if m[0] == 'exit':
                    stop['exit'] = True
                elif m[0] == 'run':
                    queued.append(m)
                elif m[0] == 'cancel':
                    if m[1] == job_id:
                        return True
                    # a queued task cancelled before it started
                    for q in list(queued):
                        if q[1] == m[1]:
                            queued.remove(q)
                            _write_frame(out, ('cancelled', m[1], 'refinement cancelled '
                                                                  'before it started'))

        try:
            est, seconds = run_task(task, should_stop)
            reply: tuple[Any, ...] = ('done', job_id, est, seconds)
        except RefineCancelled as exc:
            reply = ('cancelled', job_id, str(exc))
        except WienerMappingError as exc:
            reply = ('failed', job_id, type(exc).__name__, str(exc))
        except Exception as exc:  # noqa: BLE001 - reported to the caller, the worker goes on
            reply = ('failed', job_id, type(exc).__name__, f'internal error: {exc}')
        try:
            _write_frame(out, reply)
        except (BrokenPipeError, OSError):
            return 0
        if stop['exit'] or reader.closed:
            return 0


@dataclass(frozen=True)
class Outcome:
    """How a submitted task ended.

    Attributes:
        status: ``'done'``, ``'failed'`` or ``'cancelled'``.
        estimate: the estimate (``'done'`` only).
        seconds: its computation time in the worker (s; ``'done'`` only).
        message: the reason (``'failed'``, ``'cancelled'``).
    """

    status: str
    estimate: Estimate | None = None
    seconds: float = 0.0
    message: str = ''


class RefineWorker:
    """A worker process for refinement tasks, one task at a time (see the module docstring).

    Args:
        python: interpreter of the child (default: this one).
        priority: the child's CPU priority, one of
            :data:`~wiener_mapping.params.REFINE_PRIORITY_CHOICES` (module docstring).

    Raises:
        ValidationError: an unknown ``priority``.

    Thread-safe: :meth:`submit`, :meth:`cancel` and :meth:`close` may be called from any
    thread; ``on_done`` callbacks run in the reader thread.
    """

    def __init__(self, python: str | None = None, priority: str = 'low') -> None:
        self._python = python or sys.executable
        self._priority = as_choice(priority, 'priority', REFINE_PRIORITY_CHOICES)
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[bytes] | None = None
        self._reader: threading.Thread | None = None
        self._next_id = 0
        # task id -> (callback, the process it was sent to)
        self._pending: dict[int, tuple[Callable[[Outcome], None], subprocess.Popen[bytes]]] = {}
        self._cancelling: set[int] = set()
        self._closed = False

    def start(self) -> None:
        """Start the child now (it takes about a second to import numpy and scipy)."""
        with self._lock:
            self._ensure_started()

    def _ensure_started(self) -> subprocess.Popen[bytes]:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            return proc
        if self._closed:
            msg = 'the refine worker is closed'
            raise WienerMappingError(msg)
        env = {**os.environ, 'WIENER_MAPPING_REFINE_PRIORITY': self._priority}
        proc = subprocess.Popen([self._python, '-m', 'wiener_mapping.tools.refine_worker'],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                close_fds=True, env=env)
        self._proc = proc
        reader = threading.Thread(target=self._read, args=(proc,), name='refine_worker_reader',
                                  daemon=True)
        self._reader = reader
        reader.start()
        return proc

    @property
    def pid(self) -> int | None:
        """The child's process id (None before it starts)."""
        proc = self._proc
        return None if proc is None else proc.pid

    def _read(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        reader = _FrameReader(proc.stdout.fileno())
        while True:
            try:
                msg = reader.read()
            except (OSError, pickle.UnpicklingError, EOFError) as exc:
                msg = None
                sys.stderr.write(f'refine worker: unreadable reply: {exc}\n')
            if msg is None:
                break
            self._finish(msg[1], self._outcome(msg))
        status = proc.wait()
        for stream in (proc.stdin, proc.stdout):
            try:
                if stream is not None:
                    stream.close()
            except OSError:
                pass
        with self._lock:
            pending = {i: cb for i, (cb, p) in self._pending.items() if p is proc}
            cancelling = set(self._cancelling)
            for job_id in pending:
                self._pending.pop(job_id, None)
                self._cancelling.discard(job_id)
        for job_id, callback in pending.items():
            if job_id in cancelling:
                callback(Outcome('cancelled', message='refinement cancelled (worker stopped)'))
            else:
                callback(Outcome('failed', message=f'the refine worker exited with status '
                                                   f'{status} during the refinement'))

    @staticmethod
    def _outcome(msg: tuple[Any, ...]) -> Outcome:
        kind = msg[0]
        if kind == 'done':
            return Outcome('done', msg[2], float(msg[3]))
        if kind == 'cancelled':
            return Outcome('cancelled', message=msg[2])
        return Outcome('failed', message=f'{msg[2]}: {msg[3]}')

    def _finish(self, job_id: int, outcome: Outcome) -> None:
        with self._lock:
            entry = self._pending.pop(job_id, None)
            self._cancelling.discard(job_id)
        if entry is not None:
            entry[0](outcome)

    def submit(self, task: RefineTask, on_done: Callable[[Outcome], None]) -> int:
        """Send ``task`` to the child; ``on_done(outcome)`` is called once when it ends.

        Returns:
            The task's id (for :meth:`cancel`).

        Raises:
            WienerMappingError: the worker is closed or cannot be started or written to.
        """
        with self._lock:
            job_id = self._next_id
            self._next_id += 1
            try:
                data = pickle.dumps(('run', job_id, task), protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as exc:  # noqa: BLE001 - any unpicklable part of the task
                msg = f'cannot send the refinement to the worker process: {exc}'
                raise WienerMappingError(msg) from None
            try:
                proc = self._ensure_started()
                assert proc.stdin is not None
                self._pending[job_id] = (on_done, proc)
                _write_bytes(proc.stdin, data)
            except OSError as exc:
                self._pending.pop(job_id, None)
                msg = f'cannot run the refinement in the worker process: {exc}'
                raise WienerMappingError(msg) from None
        return job_id

    def cancel(self, job_id: int) -> bool:
        """Ask the child to stop task ``job_id``; its callback reports ``'cancelled'``.

        Returns:
            Whether the task was still running.
        """
        with self._lock:
            if job_id not in self._pending:
                return False
            self._cancelling.add(job_id)
            proc = self._proc
            try:
                if proc is not None and proc.stdin is not None:
                    _write_frame(proc.stdin, ('cancel', job_id))
            except OSError:
                pass
        timer = threading.Timer(HARD_CANCEL_S, self._hard_cancel, args=(job_id, proc))
        timer.daemon = True
        timer.start()
        return True

    def _hard_cancel(self, job_id: int, proc: subprocess.Popen[bytes] | None) -> None:
        with self._lock:
            still = job_id in self._pending and self._proc is proc
        if still and proc is not None and proc.poll() is None:
            proc.kill()           # the reader thread reports the task cancelled

    def close(self, timeout: float = 2.0) -> None:
        """Stop the child (``exit``, then SIGTERM, then SIGKILL) and wait for it."""
        with self._lock:
            self._closed = True
            proc = self._proc
            if proc is None:
                return
            try:
                if proc.stdin is not None:
                    _write_frame(proc.stdin, ('exit',))
                    proc.stdin.close()
            except OSError:
                pass
        deadline = time.monotonic() + timeout
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            if sig is not None and proc.poll() is None:
                proc.send_signal(sig)
            try:
                proc.wait(max(deadline - time.monotonic(), 0.2))
                break
            except subprocess.TimeoutExpired:
                continue
        reader = self._reader
        if reader is not None:
            reader.join(1.0)      # it closes the pipes


if __name__ == '__main__':
    sys.exit(_child())
