"""A slicing worker killed while the pool starts (chaos scenarios 114 and 123 of `bench/chaos.py --scenarios 200
--seed 1`: worker_kill@prefill; the job failed "the slicing workers died while starting"): the pipeline starts a
fresh pool and learns the same job; only K breaks in a row give up, naming the cause."""
from __future__ import annotations

import asyncio
import os
import signal

import pytest

from test_pipeline import mini, model  # noqa: F401 (the module's fixtures)
from helixhost.host.pipeline import PipelineError, RevolutionPipeline

pytestmark = pytest.mark.timeout(180)


async def kill_starting_workers(pipe, pools: int, seen: set) -> int:
    """SIGKILL the workers of ``pools`` pools in a row as soon as each pool's first worker exists."""
    killed = 0
    for _ in range(pools):
        while not (pids := set(pipe.worker_pids()) - seen):
            await asyncio.sleep(0.01)
        for p in pids:
            seen.add(p)
            try:
                os.kill(p, signal.SIGKILL)
                killed += 1
            except ProcessLookupError:
                pass
    return killed


async def test_a_worker_killed_while_starting_is_replaced_and_the_job_is_the_same(mini, model):
    ref = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1)
    want = await ref.start()
    await ref.aclose()

    pipe = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1)
    killer = asyncio.get_running_loop().create_task(kill_starting_workers(pipe, 1, set()))
    try:
        got = await pipe.start()
        assert await killer >= 1
        assert pipe.pool_restarts == 1
        assert (got.first_line, got.last_line, got.revolutions) == (want.first_line, want.last_line,
                                                                     want.revolutions)
        pipe.seek(got.first_line)
        rev = await pipe.next()            # the fresh pool slices
        assert rev is not None
    finally:
        killer.cancel()
        await pipe.aclose()


async def test_breaks_in_a_row_while_starting_give_up_with_the_cause(mini, model):
    pipe = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1)
    killer = asyncio.get_running_loop().create_task(
        kill_starting_workers(pipe, RevolutionPipeline.MAX_BROKEN_IN_ROW, set()))
    try:
        with pytest.raises(PipelineError, match="died 3 times in a row while starting"):
            await pipe.start()
        assert pipe.pool_restarts == RevolutionPipeline.MAX_BROKEN_IN_ROW
    finally:
        killer.cancel()
        await pipe.aclose()
