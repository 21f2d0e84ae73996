"""The warm worker pool (issue 20: a job starts at once): the controller keeps one ``WorkerPool`` from its start,
and each job's pipeline uses it instead of spawning workers that import numpy/trimesh/numba first.

Judged against a pipeline with its own per-job pool (the path every other pipeline test takes): the same
revolutions, byte for byte; jobs in a row on the same processes (the worker pids do not change); a built-in
model named ``builtin:propeller`` is built in the workers; a killed worker gives a fresh pool and the job goes on.
"""
from __future__ import annotations

import asyncio
import threading

import pytest

from helixhost.host.pipeline import RevolutionPipeline, WorkerPool
from test_pipeline import mini, model  # noqa: F401 (the module's fixtures)
from test_pipeline_restart import blocks_bytes, kill_workers

pytestmark = pytest.mark.timeout(240)


async def one_rev(pipe, n: int):
    await pipe.start()
    pipe.seek(n * pipe.machine.lines_per_rev)
    try:
        return await pipe.next()
    finally:
        await pipe.aclose()


async def test_jobs_on_the_warm_pool_equal_a_per_job_pool_and_keep_their_processes(mini, model):
    ref = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1, codec=2)
    await ref.start()
    n = ref.info.revolutions.start + 1
    await ref.aclose()
    want = await one_rev(RevolutionPipeline(model, mini, workers=1, lookahead_revs=1, codec=2), n)
    pool = WorkerPool(mini, workers=2)
    pool.start()
    try:
        while pool.status()["warm"] < 2:          # warm: both workers came back from their warm-up
            await asyncio.sleep(0.05)
        pids = sorted(pool.executor()._processes)
        assert len(pids) == 2
        got = []
        for spec in ("builtin:propeller", "builtin:propeller"):     # two jobs in a row, the model by name
            pipe = RevolutionPipeline(spec, mini, workers=2, lookahead_revs=2, codec=2, pool=pool)
            got.append(await one_rev(pipe, n))
            assert pipe.info.revolutions == ref.info.revolutions
        assert sorted(pool.executor()._processes) == pids, "a job spawned workers of its own"
        assert pool.status() == {"workers": 2, "warm": 2, "pools": 1}
        for g in got:
            assert (g.n, g.first_line, g.end_line, g.encoded_bytes) == (want.n, want.first_line, want.end_line,
                                                                         want.encoded_bytes)
            assert blocks_bytes(g) == blocks_bytes(want)
    finally:
        await pool.aclose()


async def test_a_worker_killed_on_the_warm_pool_gives_a_fresh_pool_and_the_same_revolution(mini, model):
    want = await one_rev(RevolutionPipeline("builtin:propeller", mini, workers=1, lookahead_revs=1, codec=2), 3)
    pool = WorkerPool(mini, workers=1)
    pool.start()
    try:
        pipe = RevolutionPipeline("builtin:propeller", mini, workers=1, lookahead_revs=1, codec=2, pool=pool,
                                  worker_delay_s=1.5)
        await pipe.start()
        pipe.seek(3 * mini.lines_per_rev)
        killer = asyncio.get_running_loop().create_task(kill_workers(pipe, 1, set()))
        try:
            got = await pipe.next()
        finally:
            killer.cancel()
            await pipe.aclose()
        assert pipe.pool_restarts == 1 and pool.status()["pools"] == 2
        assert blocks_bytes(got) == blocks_bytes(want)
    finally:
        await pool.aclose()


async def test_an_unknown_builtin_model_is_refused_by_name(mini):
    pool = WorkerPool(mini, workers=1)
    try:
        pipe = RevolutionPipeline("builtin:teapot", mini, workers=1, pool=pool)
        with pytest.raises(Exception) as ei:
            await pipe.start()
        assert "builtin:teapot" in str(ei.value) and "builtin:propeller" in str(ei.value)
        await pipe.aclose()
    finally:
        await pool.aclose()


@pytest.mark.loop_strict
async def test_a_job_started_while_the_warm_pool_spawns_waits_for_it_without_blocking_the_loop(mini):
    """Issue 20: the pool is spawned on the spawner thread; a job's first call made before the spawn is done is
    handed over by that thread once it is. The spawner is held here until the job has asked, so the order is
    forced: the job's start must be waiting (the loop free) while no worker exists yet, then start."""
    from helixhost.host import pipeline
    want = await one_rev(RevolutionPipeline("builtin:propeller", mini, workers=1, lookahead_revs=1, codec=2), 3)
    gate = threading.Event()
    held = pipeline._spawner().submit(gate.wait, 60)      # the spawner busy: the pool's spawn queues behind it
    pool = WorkerPool(mini, workers=1)
    try:
        pool.start()
        pipe = RevolutionPipeline("builtin:propeller", mini, workers=1, lookahead_revs=1, codec=2, pool=pool)
        task = asyncio.get_running_loop().create_task(one_rev(pipe, 3))
        for _ in range(20):
            await asyncio.sleep(0)                       # the job runs up to its first call and waits there
        assert not task.done() and pool.pids() == [] and not pool.current().done()
        gate.set()
        got = await task
        assert pool.status()["pools"] == 1 and len(pool.pids()) == 1
        assert blocks_bytes(got) == blocks_bytes(want)
    finally:
        gate.set()
        held.result(60)
        await pool.aclose()


async def test_a_spawn_that_failed_is_tried_again_by_the_next_call(mini, monkeypatch):
    """A pool that could not be created (here: the first ProcessPoolExecutor refused, as with no file descriptors
    left) fails the calls made on it, naming why; the next call spawns again, as a pool created on demand did."""
    from helixhost.host import pipeline
    real, calls = pipeline.concurrent.futures.ProcessPoolExecutor, []

    def once_refused(*a, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise OSError(24, "Too many open files")
        return real(*a, **kw)
    monkeypatch.setattr(pipeline.concurrent.futures, "ProcessPoolExecutor", once_refused)
    pool = WorkerPool(mini, workers=1)
    try:
        with pytest.raises(OSError, match="Too many open files"):
            await asyncio.wrap_future(pool.submit(pipeline._worker_cpu))
        assert await asyncio.wrap_future(pool.submit(pipeline._worker_cpu)) >= 0
        assert len(calls) == 2 and pool.status()["pools"] == 2
    finally:
        await pool.aclose()
