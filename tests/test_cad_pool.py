"""The isolating worker pool: hangs and crashes cost one task, and random geometry never takes the
process down (it builds, or fails with the kernel's typed error)."""

from __future__ import annotations

import ctypes
import math
import operator
import os
import subprocess
import sys
import threading
import time
from functools import partial

import numpy as np
import pytest
from conftest import ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cadrecon.cad import constants as C
from cadrecon.cad.geometry import ArcGeom, CircleGeom, ExtrudeGeom, LineGeom, PlaneGeom
from cadrecon.cad.mesh import BuildJob
from cadrecon.cad.pool import (
    CRASHED,
    FAILED,
    OK,
    TIMEOUT,
    WorkerPool,
    WorkerStartError,
    build_many,
    default_start_method,
)

# Tasks are stdlib calls run by ``operator.call``: workers unpickle them without importing this
# module (and hypothesis), so a replacement worker is ready in milliseconds.
HANG = partial(time.sleep, 60)
EXIT = partial(os._exit, 3)
SEGFAULT = partial(ctypes.string_at, 0)  # reads address 0
RAISE = partial(math.sqrt, -1.0)  # ValueError: math domain error


def square(x: float) -> partial:
    return partial(pow, x, 2)


@pytest.fixture(scope="module")
def pool():
    with WorkerPool(workers=2, timeout_s=20.0) as shared:
        yield shared


@pytest.mark.parametrize("start_method", ["fork", "forkserver"])
def test_hang_and_crashes_cost_one_task_each(start_method):
    items = [square(0), square(1), HANG, square(2), EXIT, square(3), SEGFAULT, square(4), RAISE, square(5)]
    results = build_many(items, operator.call, workers=2, timeout_s=1.0, chunk_size=1, start_method=start_method)
    assert [r.index for r in results] == list(range(len(items)))
    hang, crash, segfault, error = (results[items.index(task)] for task in (HANG, EXIT, SEGFAULT, RAISE))
    assert hang.status == TIMEOUT and hang.reason == "no result within 1 s"
    assert crash.status == CRASHED and crash.reason == "worker exited with code 3"
    assert segfault.status == CRASHED and segfault.reason == "worker killed by SIGSEGV"
    assert error.status == FAILED and error.reason == "ValueError: math domain error"
    assert [r.value for r in results if r.ok] == [0, 1, 4, 9, 16, 25]
    assert sum(r.ok for r in results) == 6


def test_the_rest_of_a_crashed_chunk_is_retried_on_a_fresh_worker():
    # One chunk holding everything: the crash and the hang lose only their own task.
    items = [square(1), EXIT, square(2), HANG, square(3)]
    results = build_many(items, operator.call, workers=1, timeout_s=1.0, chunk_size=len(items))
    assert [r.status for r in results] == [OK, CRASHED, OK, TIMEOUT, OK]
    assert [r.value for r in results if r.ok] == [1, 4, 9]


def test_a_pool_is_reusable_and_recycles_workers():
    with WorkerPool(workers=1, timeout_s=10.0, max_tasks_per_worker=2) as recycling:
        first = list(recycling.imap_unordered(operator.call, [os.getpid] * 6, chunk_size=1))
        second = list(recycling.imap_unordered(operator.call, [square(7)]))
    assert len({r.value for r in first}) == 3  # six tasks, a fresh worker every two
    assert second[0].value == 49


def test_fork_is_the_default_only_without_other_threads():
    assert default_start_method() == ("forkserver" if "torch" in sys.modules else "fork")
    stop = threading.Event()
    thread = threading.Thread(target=stop.wait)
    thread.start()
    try:
        assert default_start_method() == "forkserver"
    finally:
        stop.set()
        thread.join()


ORPHAN_SCRIPT = """
import operator, os, sys, time
from cadrecon.cad.pool import WorkerPool
if __name__ == "__main__":
    pool = WorkerPool(workers=2, timeout_s=10.0)
    pids = {r.value for r in pool.imap_unordered(operator.call, [os.getpid] * 8, chunk_size=1)}
    print(" ".join(map(str, pids)), flush=True)
    time.sleep(60)
"""


def test_workers_exit_when_the_pool_process_is_killed(tmp_path):
    script = tmp_path / "orphans.py"
    script.write_text(ORPHAN_SCRIPT)
    owner = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    worker_pids = [int(pid) for pid in owner.stdout.readline().split()]
    assert len(worker_pids) == 2
    owner.kill()  # no clean-up code runs
    owner.wait()
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in worker_pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in worker_pids)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


class DiesWhenUnpickled:
    """Stands for a task the workers cannot load (say, a function only the caller can import)."""

    def __reduce__(self):
        return os._exit, (5,)


def test_a_chunk_the_workers_cannot_load_breaks_the_pool_not_a_task():
    with pytest.raises(WorkerStartError, match=r"before starting its tasks \(worker exited with code 5\)"):
        build_many([DiesWhenUnpickled()], operator.call, workers=1)


# ---------------------------------------------------------------- fuzzing the kernel

coordinate = st.floats(-1.0, 1.0, allow_nan=False, width=32)
point = st.tuples(coordinate, coordinate).map(np.array)
# Hypothesis favours boundary values; zero sizes stay possible but do not dominate.
size = st.one_of(st.floats(0.0625, 1.0, width=32), st.floats(0.0625, 1.0, width=32), st.just(0.0))
extent = st.one_of(size, size.map(lambda e: -e))


@st.composite
def planes(draw) -> PlaneGeom:
    normal = np.array(draw(st.tuples(coordinate, coordinate, coordinate)))
    helper = np.array(draw(st.tuples(coordinate, coordinate, coordinate)))
    if np.linalg.norm(normal) < 1e-3 or np.linalg.norm(np.cross(normal, helper)) < 1e-3:
        normal, helper = np.array([0.0, 0, 1]), np.array([1.0, 0, 0])
    normal = normal / np.linalg.norm(normal)
    x_axis = np.cross(helper, normal)
    x_axis /= np.linalg.norm(x_axis)
    return PlaneGeom(origin=np.array(draw(st.tuples(coordinate, coordinate, coordinate))), x_axis=x_axis,
                     y_axis=np.cross(normal, x_axis), normal=normal)


@st.composite
def loops(draw) -> list:
    """A circle (radius possibly 0 or negative); a star-shaped polygon of lines and bulging arcs
    (mostly buildable, so booleans get exercised; repeated angles give zero-length or collinear
    curves); or a chain through arbitrary points, possibly open or self-intersecting."""
    kind = draw(st.sampled_from(["circle", "star", "star", "chain"]))
    if kind == "circle":
        return [CircleGeom(draw(point), draw(extent))]
    if kind == "star":
        center = draw(point)
        angles = sorted(draw(st.lists(st.floats(0.0, 6.25, width=32), min_size=2, max_size=7)))
        radii = draw(st.lists(st.floats(0.0625, 1.0, width=32), min_size=len(angles), max_size=len(angles)))
        corners = [center + r * np.array([np.cos(a), np.sin(a)]) for a, r in zip(angles, radii)]
        corners.append(corners[0])
    else:
        corners = draw(st.lists(point, min_size=1, max_size=6))
        if draw(st.booleans()):
            corners.append(corners[0])
    curves = []
    for start, end in zip(corners, corners[1:] or corners):
        bulge = draw(st.sampled_from([None, None, 0.2, -0.2, 0.5] if kind == "star" else [None, 0.0, 0.3]))
        if bulge is None:
            curves.append(LineGeom(start, end))
        else:
            chord = end - start
            mid = (start + end) / 2 + bulge * np.array([chord[1], -chord[0]])  # off the chord, outwards
            curves.append(ArcGeom(start, mid, end))
    return curves


@st.composite
def programs(draw) -> list:
    return [ExtrudeGeom(plane=draw(planes()), loops=draw(st.lists(loops(), min_size=1, max_size=3)),
                        extent_one=draw(extent), extent_two=draw(size),
                        operation=draw(st.sampled_from([C.NEW_BODY, C.JOIN, C.CUT, C.INTERSECT])),
                        extent_type=draw(st.sampled_from([C.ONE_SIDE, C.SYMMETRIC, C.TWO_SIDES])))
            for _ in range(draw(st.integers(1, 3)))]


KERNEL_ERRORS = ("KernelError", "InvalidSolidError", "EmptyShapeError")


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(batch=st.lists(programs(), min_size=6, max_size=6))
def test_random_geometry_builds_or_raises_a_kernel_error(pool, batch):
    job = BuildJob(n_points=64, require_valid=False)
    results = list(pool.imap_unordered(job, [(str(i), program) for i, program in enumerate(batch)]))
    assert len(results) == len(batch)
    for result in results:
        assert result.status in (OK, FAILED), result  # never a hang or a dead worker
        if result.ok:
            assert result.value.points.shape == (64, 3) and np.isfinite(result.value.points).all()
        else:
            assert result.reason.split(":")[0] in KERNEL_ERRORS, result.reason
