"""How every node process of the package runs: signals, init, spin loops, shutdown (docs/ros.md §3).

rclpy's default signal handling left occasional tracebacks under load; the pattern below was
clean 40 times of 40. :func:`run_node` applies it around a node's ``body``:

1. Own SIGINT and SIGTERM handlers that only set :attr:`NodeRunner.stop` (an Event), installed
   before ``rclpy.init(signal_handler_options=NO)``; every loop checks it at least every 0.1 s.
2. The body creates its nodes and executors through the runner and spins with
   :meth:`NodeRunner.spin` (or its own loop on :meth:`NodeRunner.ok`); helper executors spin
   in threads started by :meth:`NodeRunner.spin_in_thread`.
3. On the way out, always: set the stop flag, join the helper threads (*before* any node is
   destroyed, otherwise the process can abort with ``terminate called without an active
   exception``), run the shutdown callbacks, shut the executors down, destroy the nodes (last
   created first), ``rclpy.try_shutdown()``.

Exit status: the body's (0 if it returns None); 0 after SIGINT/SIGTERM; :data:`EXIT_CONFIG_ERROR`
(2) with one line on stderr for an invalid configuration (a
:class:`~wiener_mapping.errors.ValidationError` from the body, logged as FATAL by the node's
logger) or for arguments rclpy cannot initialise with.

Example::

    def main(args=None) -> int:
        def body(run: NodeRunner) -> None:
            node = run.own(MyNode())
            run.spin(run.executor(node))
        return run_node('my_node', body, args)
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import TypeVar

import rclpy
import rclpy.logging
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from wiener_mapping.errors import ValidationError

__all__ = ['EXIT_CONFIG_ERROR', 'NodeRunner', 'run_node', 'usage_text', 'wants_help']

#: Exit status for an invalid configuration (parameters or ROS arguments).
EXIT_CONFIG_ERROR = 2

#: Longest wait (s) for a helper spin thread at shutdown.
THREAD_JOIN_TIMEOUT = 5.0

#: Longest wait (s) for an executor to shut down.
EXECUTOR_SHUTDOWN_TIMEOUT = 1.0

NodeT = TypeVar('NodeT', bound=Node)


def _oneline(exc: BaseException) -> str:
    return ' '.join(str(exc).split()) or type(exc).__name__


class NodeRunner:
    """What a node process owns, released in the right order (see the module docstring).

    Attributes:
        name: the process's node name, for its messages.
        stop: set by SIGINT, SIGTERM, a failed helper thread or the body; every loop ends on it.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.stop = threading.Event()
        self._nodes: list[Node] = []
        self._executors: list[SingleThreadedExecutor] = []
        self._threads: list[threading.Thread] = []
        self._on_shutdown: list[Callable[[], None]] = []

    def ok(self) -> bool:
        """Neither stopped nor shut down."""
        return not self.stop.is_set() and rclpy.ok()

    def own(self, node: NodeT) -> NodeT:
        """Destroy ``node`` at shutdown (after the threads are joined); returns it."""
        self._nodes.append(node)
        return node

    def executor(self, *nodes: Node) -> SingleThreadedExecutor:
        """A :class:`SingleThreadedExecutor` with ``nodes``, shut down at shutdown."""
        executor = SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        self._executors.append(executor)
        return executor

    def on_shutdown(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` at shutdown, after the threads are joined and before the executors
        and nodes go (e.g. to wait for workers that use the nodes)."""
        self._on_shutdown.append(callback)

    def spin(self, executor: SingleThreadedExecutor, timeout_sec: float = 0.1,
             until: Callable[[], bool] | None = None) -> None:
        """Spin ``executor`` in this thread until stopped (or until ``until()`` is true)."""
        while self.ok() and not (until is not None and until()):
            executor.spin_once(timeout_sec=timeout_sec)

    def spin_in_thread(self, executor: SingleThreadedExecutor, name: str,
                       timeout_sec: float = 0.05) -> threading.Thread:
        """Spin ``executor`` in a thread of its own until stopped (joined at shutdown).

        An exception in it is reported on stderr and stops the process; one raised by the
        shutdown itself ends the thread quietly.
        """
        def loop() -> None:
            try:
                while not self.stop.is_set() and executor.context.ok():
                    executor.spin_once(timeout_sec=timeout_sec)
            except (ExternalShutdownException, KeyboardInterrupt):
                pass
            except Exception as exc:  # noqa: BLE001 - reported once, then the process stops
                if not self.stop.is_set():
                    print(f'{self.name}: {name} stopped: {type(exc).__name__}: {_oneline(exc)}',
                          file=sys.stderr)
                    self.stop.set()

        thread = threading.Thread(target=loop, name=name, daemon=True)
        self._threads.append(thread)
        thread.start()
        return thread

    def shutdown(self) -> None:
        """Release everything in order (idempotent; :func:`run_node` calls it)."""
        self.stop.set()
        threads, self._threads = self._threads, []
        for thread in threads:
            thread.join(THREAD_JOIN_TIMEOUT)
        callbacks, self._on_shutdown = self._on_shutdown, []
        for callback in callbacks:
            callback()
        executors, self._executors = self._executors, []
        for executor in reversed(executors):
            executor.shutdown(timeout_sec=EXECUTOR_SHUTDOWN_TIMEOUT)
        nodes, self._nodes = self._nodes, []
        for node in reversed(nodes):
            node.destroy_node()


def usage_text(command: str, doc: str, parameters: dict[str, object]) -> str:
    """``--help`` text: the command line, the first paragraph of ``doc`` and one line per
    parameter (``name (type, default): meaning [unit]``) of ParamSpec-like ``parameters``."""
    first = doc.strip().split('\n\n')[0].replace('\n', ' ')
    lines = [f'usage: {command} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] '
             '[-r FROM:=TO ...]]', '', first, '', 'parameters (-p NAME:=VALUE):']
    for pname, spec in parameters.items():
        unit = f' [{spec.unit}]' if getattr(spec, 'unit', '') else ''  # type: ignore[attr-defined]
        default = spec.default  # type: ignore[attr-defined]
        lines.append(f'  {pname} (default {default!r}){unit}: '
                     f'{spec.description}')  # type: ignore[attr-defined]
    lines += ['', 'Topics are ROS names: remap them with -r FROM:=TO as well.']
    return '\n'.join(lines)


def wants_help(args: Sequence[str]) -> bool:
    """Whether ``-h`` or ``--help`` comes before any ``--ros-args`` in ``args`` (argv[1:])."""
    for arg in args:
        if arg == '--ros-args':
            return False
        if arg in ('-h', '--help'):
            return True
    return False


def run_node(name: str, body: Callable[[NodeRunner], int | None],
             args: Sequence[str] | None = None, usage: str | None = None) -> int:
    """Run ``body`` as a node process with the pattern of docs/ros.md §3.

    Args:
        name: node name, for the error messages.
        body: creates nodes and executors through the runner it gets and spins them; returns
            the exit status (None: 0). A :class:`ValidationError` it raises is an invalid
            configuration.
        args: command line for ``rclpy.init`` (None: ``sys.argv``).
        usage: printed for ``-h``/``--help`` (before any ``--ros-args``), which then exits 0
            without initialising ROS.

    Returns:
        The exit status: the body's, 0 when stopped by a signal or after ``--help``,
        :data:`EXIT_CONFIG_ERROR` for an invalid configuration.
    """
    argv = list(sys.argv if args is None else args)
    if usage is not None and wants_help(argv[1:] if args is None else argv):
        try:
            print(usage)
        except BrokenPipeError:     # e.g. piped into head
            pass
        return 0
    runner = NodeRunner(name)
    signal.signal(signal.SIGINT, lambda _s, _f: runner.stop.set())
    signal.signal(signal.SIGTERM, lambda _s, _f: runner.stop.set())
    try:
        rclpy.init(args=None if args is None else list(args),
                   signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - malformed --ros-args: report, no traceback
        print(f'{name}: cannot initialise ROS: {_oneline(exc)}', file=sys.stderr)
        return EXIT_CONFIG_ERROR
    try:
        status = body(runner)
        return 0 if status is None else int(status)
    except ValidationError as exc:
        rclpy.logging.get_logger(name).fatal(f'invalid configuration: {_oneline(exc)}')
        return EXIT_CONFIG_ERROR
    except (ExternalShutdownException, KeyboardInterrupt):
        return 0
    finally:
        runner.shutdown()
        rclpy.try_shutdown()
