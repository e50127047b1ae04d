"""Shared helpers for tests that run real ROS 2 nodes (no mocks): processes, probes, waits.

Import it from a test module as ``import ros_harness`` (pytest puts ``test/`` on ``sys.path``);
``conftest.py`` has already isolated the ROS domain and confined discovery to loopback.

Typical use::

    from ros_harness import ProbeNode, reliable_qos, start_node

    def test_something():
        with start_node('wiener_mapping_sim.sim_node', params={'speed_factor': 20.0}) as proc, \\
                ProbeNode() as probe:
            inbox = probe.subscribe(TwistStamped, '/auv/velocity', reliable_qos())
            probe.wait_for(lambda: len(inbox) >= 10, timeout=15.0, what='10 velocity messages',
                           process=proc)
            assert proc.stop() == 0

Rules the helpers follow (docs/ros.md §3-4): never a fixed sleep, wait for data or matching
with at least 10 s (discovery of a late joiner takes 0.5 s or 2.5-3.6 s); stop processes gently
(SIGINT, then SIGTERM, then SIGKILL, each after a timeout); every rclpy object lives in its own
Context and is destroyed on exit, so tests never leak nodes into each other.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from types import TracebackType
from typing import IO, Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: Default time (s) to wait for data from another process: far above the worst discovery seen
#: (3.6 s) plus a node's start (1.5 CPU s), which on two busy workers and a loaded machine took
#: over 15 s of wall time; a wait ends as soon as its condition holds.
DISCOVERY_TIMEOUT = 60.0

#: Wait (s) after each signal of the SIGINT → SIGTERM → SIGKILL escalation.
STOP_TIMEOUT = 5.0


# --------------------------------------------------------------------------------------------
# Waiting
# --------------------------------------------------------------------------------------------


class WaitTimeout(AssertionError):
    """A waited-for condition did not become true in time (an assertion failure in tests)."""


def wait_for(predicate: Callable[[], bool], timeout: float, *, what: str = 'condition',
             interval: float = 0.02, step: Callable[[float], None] | None = None,
             process: NodeProcess | None = None) -> float:
    """Poll ``predicate`` until it is true; return the time it took (s).

    Args:
        predicate: the condition.
        timeout: give up after this many seconds.
        what: description used in the failure message.
        interval: time per poll (s); passed to ``step`` or slept.
        step: called with ``interval`` instead of sleeping (e.g. a spin of an executor).
        process: fail early, with its stderr, if this process exits meanwhile.

    Raises:
        WaitTimeout: not true within ``timeout`` (or ``process`` died first).
    """
    start = time.monotonic()
    deadline = start + timeout
    while True:
        if predicate():
            return time.monotonic() - start
        if process is not None and process.poll() is not None:
            msg = (f'waiting for {what}: process exited with {process.returncode}\n'
                   f'--- stderr ---\n{process.stderr_text()}')
            raise WaitTimeout(msg)
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            extra = '' if process is None else f'\n--- stderr ---\n{process.stderr_text()}'
            msg = f'timed out after {timeout:g} s waiting for {what}{extra}'
            raise WaitTimeout(msg)
        dt = min(interval, remaining)
        if step is None:
            time.sleep(dt)
        else:
            step(dt)


# --------------------------------------------------------------------------------------------
# Node processes
# --------------------------------------------------------------------------------------------


def format_param(value: object) -> str:
    """Write a Python value as a ``-p name:=value`` literal with the right ROS type.

    Floats always carry a decimal point (``2.0``, never ``2``: an integer literal is rejected
    by a double parameter), booleans are ``true``/``false``, sequences become ``[a, b]``.
    """
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            msg = f'format_param: non-finite value {value!r} has no ROS literal'
            raise ValueError(msg)
        return repr(value)
    if isinstance(value, str):
        return value
    if isinstance(value, Sequence):
        return '[' + ', '.join(format_param(v) for v in value) + ']'
    msg = f'format_param: unsupported type {type(value).__name__}'
    raise TypeError(msg)


def ros_args(params: Mapping[str, object] | None = None, *,
             remaps: Mapping[str, str] | None = None,
             params_file: str | os.PathLike[str] | None = None,
             extra: Iterable[str] = ()) -> list[str]:
    """Build the ``--ros-args`` part of a node's command line.

    Args:
        params: parameter overrides, formatted with :func:`format_param`.
        remaps: name remappings, e.g. ``{'__ns': '/sim'}`` or ``{'auv/velocity': 'v'}``.
        params_file: a YAML parameters file (applied before ``params``, which win).
        extra: more arguments appended verbatim.
    """
    out = ['--ros-args']
    if params_file is not None:
        out += ['--params-file', os.fspath(params_file)]
    for name, value in (params or {}).items():
        out += ['-p', f'{name}:={format_param(value)}']
    for src, dst in (remaps or {}).items():
        out += ['-r', f'{src}:={dst}']
    out += list(extra)
    return out


class NodeProcess:
    """A node running as a child process, its stdout/stderr captured in temporary files.

    Files rather than pipes: a chatty node can never block on a full pipe, and the output can
    be read at any time (also while it runs). Use as a context manager, or call :meth:`stop`.

    Args:
        argv: the full command line.
        env: environment (default: this process's, which carries the test isolation).
    """

    def __init__(self, argv: Sequence[str], env: Mapping[str, str] | None = None) -> None:
        self.argv = list(argv)
        self.signals_sent: list[str] = []
        self._out: IO[bytes] = tempfile.TemporaryFile()
        self._err: IO[bytes] = tempfile.TemporaryFile()
        self._proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=self._out,
                                      stderr=self._err, env=dict(env) if env is not None
                                      else None)
        self._closed = False
        self._cache: dict[bool, str] = {}  # captured output once the files are closed

    @property
    def pid(self) -> int:
        """Process id."""
        return self._proc.pid

    @property
    def returncode(self) -> int | None:
        """Exit status (negative: killed by that signal), None while running."""
        return self._proc.returncode

    def poll(self) -> int | None:
        """Exit status if the process has ended, else None."""
        return self._proc.poll()

    def wait(self, timeout: float) -> int | None:
        """Wait up to ``timeout`` s for the exit; return the status or None if still running."""
        try:
            return self._proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def send_signal(self, sig: int) -> None:
        """Send ``sig`` (no-op if the process has already ended)."""
        if self._proc.poll() is None:
            self.signals_sent.append(signal.Signals(sig).name)
            self._proc.send_signal(sig)

    def stop(self, sig: int = signal.SIGINT, timeout: float = STOP_TIMEOUT) -> int:
        """Stop the process: ``sig``, then SIGTERM, then SIGKILL, each after ``timeout`` s.

        :attr:`signals_sent` records the escalation, so a test can assert that the first,
        gentle signal was enough.

        Returns:
            The exit status.
        """
        ladder = [sig] + [s for s in (signal.SIGTERM, signal.SIGKILL) if s != sig]
        for s in ladder:
            if self._proc.poll() is not None:
                break
            self.send_signal(s)
            if self.wait(timeout) is not None:
                break
        rc = self._proc.wait()
        return rc

    def _read(self, f: IO[bytes]) -> str:
        if self._closed:
            return self._cache[f is self._err]
        f.flush()
        pos = f.tell()
        f.seek(0)
        data = f.read().decode(errors='replace')
        f.seek(pos)
        return data

    def stdout_text(self) -> str:
        """Everything the process wrote to stdout so far."""
        return self._read(self._out)

    def stderr_text(self) -> str:
        """Everything the process wrote to stderr so far (rclpy logs go here)."""
        return self._read(self._err)

    def close(self) -> None:
        """Stop the process if needed and release the capture files (output stays readable)."""
        if self._closed:
            return
        if self._proc.poll() is None:
            self.stop()
        self._cache = {False: self._read(self._out), True: self._read(self._err)}
        self._out.close()
        self._err.close()
        self._closed = True

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def unique_namespace(test_name: str) -> str:
    """A valid ROS namespace derived from a test's name (e.g. ``request.node.name``).

    Give every node process of a test its own namespace (``remaps={'__ns': ns}``) so that a
    process of another test, still shutting down, can never feed this test's subscriptions.
    """
    return '/' + re.sub(r'\W+', '_', 't_' + test_name).strip('_')


def start_node(module: str, params: Mapping[str, object] | None = None, *,
               args: Sequence[str] = (), env: Mapping[str, str] | None = None,
               **ros_arg_options: Any) -> NodeProcess:
    """Start ``python -m module --ros-args ...`` with this interpreter.

    Args:
        module: importable module with a ``__main__`` entry (e.g. ``wiener_mapping_sim.sim_node``).
        params: parameter overrides (see :func:`ros_args`).
        args: arguments placed before ``--ros-args``.
        env: environment (default: inherited).
        **ros_arg_options: ``remaps``, ``params_file``, ``extra`` of :func:`ros_args`.
    """
    argv = [sys.executable, '-m', module, *args, *ros_args(params, **ros_arg_options)]
    return NodeProcess(argv, env)


def assert_clean_exit(proc: NodeProcess, expected: int = 0) -> None:
    """Assert the exit status and that stderr holds no Python traceback."""
    err = proc.stderr_text()
    assert proc.returncode == expected, (
        f'exit status {proc.returncode}, expected {expected}; signals {proc.signals_sent}\n{err}')
    assert 'Traceback' not in err, err


# --------------------------------------------------------------------------------------------
# In-test ROS node
# --------------------------------------------------------------------------------------------


def reliable_qos(depth: int = 200) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth``: receives everything a reliable publisher sends."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Reliable + transient-local: a late subscriber still gets the last ``depth`` messages."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_sec(stamp: Any) -> float:
    """A ``builtin_interfaces/Time`` as float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


class Inbox:
    """Messages of one subscription, in arrival order, with their wall arrival times (s)."""

    def __init__(self) -> None:
        self.messages: list[Any] = []
        self.arrivals: list[float] = []

    def _add(self, msg: Any) -> None:
        self.messages.append(msg)
        self.arrivals.append(time.monotonic())

    def __len__(self) -> int:
        return len(self.messages)

    def snapshot(self) -> list[Any]:
        """A copy of the messages received so far."""
        return list(self.messages)

    def clear(self) -> None:
        """Forget everything received so far."""
        self.messages.clear()
        self.arrivals.clear()


class ProbeNode:
    """An rclpy node for the test itself, in a fresh Context, spun on demand in this thread.

    Nothing runs in the background: callbacks only fire inside :meth:`spin_for` and
    :meth:`wait_for`, so tests read :class:`Inbox` contents without locks. Subscriptions keep
    up to their QoS depth while the probe is not spinning.

    Args:
        name: node name.
        namespace: node namespace.
    """

    def __init__(self, name: str = 'test_probe', namespace: str | None = None) -> None:
        self._name = name
        self._namespace = namespace
        self.context: rclpy.Context | None = None
        self._node: Node | None = None
        self._executor: SingleThreadedExecutor | None = None

    def __enter__(self) -> ProbeNode:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        try:
            self._node = rclpy.create_node(self._name, namespace=self._namespace,
                                           context=self.context)
            self._executor = SingleThreadedExecutor(context=self.context)
            self._executor.add_node(self._node)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._executor is not None:
            self._executor.shutdown()
            self._executor = None
        if self._node is not None:
            self._node.destroy_node()
            self._node = None
        if self.context is not None:
            rclpy.try_shutdown(context=self.context)
            self.context = None

    @property
    def node(self) -> Node:
        """The underlying rclpy node (for publishers, clients, graph queries)."""
        if self._node is None:
            msg = 'ProbeNode is not entered'
            raise RuntimeError(msg)
        return self._node

    def subscribe(self, msg_type: Any, topic: str, qos: QoSProfile | int | None = None) -> Inbox:
        """Subscribe to ``topic`` (default QoS: :func:`reliable_qos`); returns its inbox."""
        inbox = Inbox()
        self.node.create_subscription(msg_type, topic, inbox._add,
                                      reliable_qos() if qos is None else qos)
        return inbox

    def spin_once(self, timeout: float) -> None:
        """Process at most one ready callback, waiting at most ``timeout`` s."""
        assert self._executor is not None, 'ProbeNode is not entered'
        self._executor.spin_once(timeout_sec=timeout)

    def spin_for(self, seconds: float) -> None:
        """Process callbacks for ``seconds`` of wall time."""
        deadline = time.monotonic() + seconds
        while (remaining := deadline - time.monotonic()) > 0:
            self.spin_once(min(remaining, 0.05))

    def _spin_step(self, dt: float) -> None:
        # drain everything that is ready, then block for at most dt
        deadline = time.monotonic() + dt
        self.spin_once(dt)
        while time.monotonic() < deadline:
            self.spin_once(0.0)
            if time.monotonic() >= deadline:
                break

    def wait_for(self, predicate: Callable[[], bool], timeout: float = DISCOVERY_TIMEOUT, *,
                 what: str = 'condition', process: NodeProcess | None = None) -> float:
        """Spin until ``predicate`` holds (see :func:`wait_for`); returns the time taken (s)."""
        return wait_for(predicate, timeout, what=what, interval=0.02, step=self._spin_step,
                        process=process)

    def wait_for_messages(self, inbox: Inbox, count: int = 1,
                          timeout: float = DISCOVERY_TIMEOUT, *, what: str | None = None,
                          process: NodeProcess | None = None) -> list[Any]:
        """Spin until ``inbox`` holds ``count`` messages; returns a snapshot."""
        label = what or f'{count} message(s)'
        self.wait_for(lambda: len(inbox) >= count, timeout, what=label, process=process)
        return inbox.snapshot()

    def wait_for_publisher(self, topic: str, timeout: float = DISCOVERY_TIMEOUT, *,
                           process: NodeProcess | None = None) -> float:
        """Spin until the graph shows a publisher on ``topic``; returns the time taken (s)."""
        return self.wait_for(lambda: self.node.count_publishers(topic) > 0, timeout,
                             what=f'a publisher on {topic}', process=process)
