"""The simulated inkjet driver's parts, each alone: the receiver's sequence numbers (inkjet_seq), the drop tile
(inkjet_tile) and the firing record (inkjet_record), with no link, no clock and no encoder. The whole board over
a real link is tests/test_sim_inkjet.py and the protocol vectors."""
from __future__ import annotations

import zlib

import numpy as np

from helixhost import wire as P
from helixsim.inkjet_record import FiringRecord
from helixsim.inkjet_seq import DISCARD, DUPLICATE, GAP, RUN, RxSeq
from helixsim.inkjet_tile import TileStore


def test_sequence_numbers_run_duplicate_gap_and_abort_discard():
    r = RxSeq()
    assert [r.take(0), r.take(1), r.take(1), r.take(0)] == [RUN, RUN, DUPLICATE, DUPLICATE] and not r.nak
    assert r.take(3) == GAP and r.nak and r.expected == 2          # 2 was lost: NAK, 3 not taken
    r.nak = False
    assert r.take(2) == RUN and r.expected == 3
    assert not r.probe(3) and r.probe(5) and r.nak                 # the host sent 3, 4: both lost
    r.abort(through_seq=5)                                         # 3 and 4 were sent before the ABORT
    assert [r.take(3), r.take(4), r.take(5)] == [DISCARD, DISCARD, RUN]
    r.expected = 65535
    assert r.take(65535) == RUN and r.expected == 0                # wraps
    broken = RxSeq(nak_on_gap=False, honour_abort=False)
    assert broken.take(1) == GAP and not broken.nak
    broken.abort(through_seq=2)
    assert broken.take(0) == RUN


def test_tile_store_checks_the_upload_and_counts_it_apart_from_power_on():
    N, bpp = 8, 2
    tile = (np.arange(4 * N).reshape(4, N) % 4).astype(np.uint8)
    msgs = P.tile_messages(7, tile, bpp)
    ts = TileStore(capacity=1 << 20, max_nozzles=64)
    for m in msgs[:-1]:
        assert ts.take(m) == (None, False)
    assert ts.status().tile_state == P.TileState.LOADING
    assert ts.take(msgs[-1]) == (None, True)
    assert np.array_equal(ts.tile, tile) and ts.status().tile_state == P.TileState.READY
    assert (ts.loaded, ts.uploads, ts.uploads_started) == (1, 1, 1)
    bad = list(msgs)
    bad[0] = P.TileBegin(**{**{f: getattr(msgs[0], f) for f in msgs[0].FIELDS}, "crc": zlib.crc32(b"x")})
    for m in bad[:-1]:
        ts.take(m)
    why, report = ts.take(bad[-1])
    assert "CRC-32" in why and report and ts.tile is None           # the old tile went with the new upload
    assert (ts.loaded, ts.uploads, ts.uploads_started) == (1, 1, 2)
    why, _ = ts.take(msgs[0], busy="ACTIVE")                       # a codec-2 job runs on the tile
    assert why and "ACTIVE" in why and ts.uploads_started == 2
    ts.lose()
    assert ts.status().tile_state == P.TileState.NONE and ts.uploads == 1


class Job:
    job_id, nozzles, lines_per_rev, bits_per_pixel, codec = 5, 4, 100, 2, 1


def test_record_merges_ranges_and_counts_lines_fired_twice():
    rec = FiringRecord(keep_levels=True)
    job = Job()
    rec.start_job((5, 4, 100, 2))
    lv = np.ones((10, 4), np.uint8)
    rec.record(job, 0, lv)
    rec.record(job, 10, lv)
    assert rec.fired_ranges() == [(0, 19)] and rec.lines_fired_twice == 0
    rec.record(job, 15, lv)                                        # lines 15..19 again: a host fault
    assert rec.lines_fired_twice == 5
    s = rec.summary(job, boot_id=1, last_fired=24)
    assert s["lines"] == 25 and s["firings"] == 30 and s["fired_twice"] == 5 and s["ranges"] == [[0, 24]]
    rec.start_job((5, 4, 100, 2))                                  # the same job resumed: the record goes on
    assert rec.summary(job, 1, 24)["lines"] == 25
    rec.boot_ended(1, 24)
    assert [b["firings"] for b in rec.summary(job, 2, 24)["boots"]] == [30, 0]
    rec.start_job((6, 4, 100, 2))                                  # another job: a fresh job record
    assert rec.summary(job, 2, 24)["lines"] == 0 and rec.lines_fired_twice == 5
    lines, levels = rec.fired_levels(4)
    assert lines.shape == (30,) and levels.shape == (30, 4)
