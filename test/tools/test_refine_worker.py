"""The refine worker process: same result as in the process, cancel, a dying child, errors."""

from __future__ import annotations

import dataclasses
import os
import signal
import queue

import numpy as np
import pytest

from helpers import feed, synthetic_survey
from wiener_mapping.errors import WienerMappingError
from wiener_mapping.record import Record
from wiener_mapping.stream.mapper import OnlineMapper
from wiener_mapping.stream.refine_window import RefineTask
from wiener_mapping.tools.refine_worker import HARD_CANCEL_S, Outcome, RefineWorker

#: Generous: the child imports numpy and scipy (about a second, more on a loaded machine).
WAIT_S = 60.0


@pytest.fixture(scope='module')
def task() -> RefineTask:
    survey = synthetic_survey(300, seed=3)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey)
    job = mapper.begin_refine()
    job.cancel()
    return job.task


@pytest.fixture()
def worker():  # noqa: ANN201
    w = RefineWorker()
    yield w
    w.close()


class _Waiter:
    """Outcomes in the order they arrive."""

    def __init__(self) -> None:
        self.outcomes: queue.Queue[Outcome] = queue.Queue()

    def __call__(self, outcome: Outcome) -> None:
        self.outcomes.put(outcome)

    def wait(self) -> Outcome:
        return self.outcomes.get(timeout=WAIT_S)


def _endless(task: RefineTask, method: str = 'survey') -> RefineTask:
    return dataclasses.replace(task, method=method, epsilon=1e-15, max_iterations=100_000)


def test_the_worker_computes_what_the_process_computes(task: RefineTask,
                                                       worker: RefineWorker) -> None:
    from wiener_mapping.stream.refine_window import run_task
    expected, _ = run_task(task)
    done = _Waiter()
    worker.submit(task, done)
    out = done.wait()
    assert out.status == 'done' and out.seconds > 0
    assert out.estimate is not None
    np.testing.assert_array_equal(out.estimate.theta, expected.theta)
    np.testing.assert_array_equal(out.estimate.states_cov, expected.states_cov)
    assert worker.pid is not None and worker.pid != os.getpid()


def test_cancel_stops_the_survey_method_within_an_iteration(task: RefineTask,
                                                            worker: RefineWorker) -> None:
    done = _Waiter()
    job = worker.submit(_endless(task), done)
    worker.submit(task, done)              # queued behind it: runs after the cancel
    assert worker.cancel(job)
    out = done.wait()
    assert out.status == 'cancelled' and 'cancelled at iteration' in out.message
    assert done.wait().status == 'done'
    assert not worker.cancel(job)          # already over


def test_a_dual_estimator_that_cannot_poll_is_killed_and_the_worker_restarts(
        task: RefineTask, worker: RefineWorker) -> None:
    short = dataclasses.replace(task, record=Record.create(
        task.record.displacements[:200], task.record.dts[:200], task.record.depths[:200],
        task.record.variances[:200]), stamps_ns=task.stamps_ns[:200])
    done = _Waiter()
    worker.start()
    first = worker.pid
    job = worker.submit(_endless(short, 'dual'), done)
    assert worker.cancel(job)
    out = done.wait()
    assert out.status == 'cancelled' and 'worker stopped' in out.message
    assert done.outcomes.empty()
    worker.submit(task, done)
    assert done.wait().status == 'done' and worker.pid != first
    assert HARD_CANCEL_S <= 5.0


def test_a_child_that_dies_fails_its_task_with_the_exit_status(task: RefineTask,
                                                               worker: RefineWorker) -> None:
    done = _Waiter()
    worker.submit(_endless(task), done)
    assert worker.pid is not None
    os.kill(worker.pid, signal.SIGKILL)
    out = done.wait()
    assert out.status == 'failed' and f'status {-signal.SIGKILL}' in out.message
    worker.submit(task, done)
    assert done.wait().status == 'done'


def test_estimator_errors_come_back_as_failures_with_the_reason(task: RefineTask,
                                                                worker: RefineWorker) -> None:
    rec = task.record
    bad = dataclasses.replace(task, record=Record.create(rec.displacements, rec.dts,
                                                         np.full(len(rec), 1e200),
                                                         rec.variances))
    done = _Waiter()
    worker.submit(bad, done)
    out = done.wait()
    assert out.status == 'failed' and out.message.startswith('EstimatorError: ')
    assert out.estimate is None


def test_a_closed_worker_refuses_tasks(task: RefineTask) -> None:
    w = RefineWorker()
    w.start()
    pid = w.pid
    w.close()
    with pytest.raises(WienerMappingError, match='closed'):
        w.submit(task, lambda outcome: None)
    assert pid is not None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


@pytest.mark.parametrize(('priority', 'policy', 'nice'), [
    ('idle', getattr(os, 'SCHED_IDLE', None), 0), ('low', os.SCHED_OTHER, 10),
    ('normal', os.SCHED_OTHER, 0)])
def test_the_child_runs_at_the_configured_priority(priority: str, policy: int | None,
                                                   nice: int) -> None:
    if policy is None:
        pytest.skip('no SCHED_IDLE on this platform')
    import time
    w = RefineWorker(priority=priority)
    try:
        w.start()
        assert w.pid is not None
        own = os.getpriority(os.PRIO_PROCESS, 0)
        want = (policy, min(own + nice, 19))
        # the child sets it first thing; an idle child may then wait long for CPU time, so
        # this polls the kernel instead of waiting for a task
        deadline = time.monotonic() + WAIT_S
        got = None
        while time.monotonic() < deadline:
            got = (os.sched_getscheduler(w.pid), os.getpriority(os.PRIO_PROCESS, w.pid))
            if got == want:
                break
            time.sleep(0.05)
        assert got == want
    finally:
        w.close()


def test_an_unknown_priority_is_refused() -> None:
    from wiener_mapping.errors import ValidationError
    with pytest.raises(ValidationError, match='priority: expected one of idle, low, normal'):
        RefineWorker(priority='high')
