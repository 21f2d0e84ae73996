"""The revolution pipeline survives a killed worker (chaos finding 5): the pool is restarted and the
revolutions in flight are submitted again; the revolution that comes back equals the one an unbroken
pipeline makes (slicing is deterministic); only K breaks in a row give up, with PipelineBroken."""
from __future__ import annotations

import asyncio
import os
import signal

import numpy as np
import pytest

from test_pipeline import mini, model  # noqa: F401 (the module's fixtures)
from helixhost.host.pipeline import PipelineBroken, RevolutionPipeline

pytestmark = pytest.mark.timeout(180)


async def kill_workers(pipe, times: int, seen: set) -> None:
    """SIGKILL every worker of the current pool, ``times`` pools in a row (each new pool's workers)."""
    for _ in range(times):
        while not (pids := set(pipe.worker_pids()) - seen):
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        for p in pids:
            seen.add(p)
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass


def blocks_bytes(rev) -> list:
    return [b._pack() for b in rev.blocks]      # the frames' payloads, as the driver would get them


async def test_one_break_is_healed_and_the_revolution_is_the_same(mini, model):
    ref = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1)
    await ref.start()
    n0 = ref.info.revolutions.start + 1
    ref.seek(n0 * mini.lines_per_rev)
    want = await ref.next()
    await ref.aclose()

    pipe = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1, worker_delay_s=1.5)
    await pipe.start()
    pipe.seek(n0 * mini.lines_per_rev)
    killer = asyncio.get_running_loop().create_task(kill_workers(pipe, 1, set()))
    try:
        got = await pipe.next()
    finally:
        killer.cancel()
        await pipe.aclose()
    assert pipe.pool_restarts == 1
    assert got.n == want.n and got.first_line == want.first_line and got.end_line == want.end_line
    assert got.encoded_bytes == want.encoded_bytes
    assert blocks_bytes(got) == blocks_bytes(want)


async def test_k_breaks_in_a_row_give_up_with_a_reason_and_leave_a_fresh_pool(mini, model):
    pipe = RevolutionPipeline(model, mini, workers=1, lookahead_revs=1, worker_delay_s=1.5)
    await pipe.start()
    pipe.seek(pipe.info.first_line)
    killer = asyncio.get_running_loop().create_task(kill_workers(pipe, pipe.MAX_BROKEN_IN_ROW, set()))
    try:
        with pytest.raises(PipelineBroken, match=f"died {pipe.MAX_BROKEN_IN_ROW} times in a row"):
            await pipe.next()
        assert pipe.pool_restarts == pipe.MAX_BROKEN_IN_ROW
        rev = await pipe.next()           # the pool restarted: a resume goes on
        assert rev.n == pipe.info.revolutions.start
    finally:
        killer.cancel()
        await pipe.aclose()
