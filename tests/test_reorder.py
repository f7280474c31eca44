"""The aggregator's pure reorder buffer (stream/reorder.py): frames and fields joined by seq, in order."""

from __future__ import annotations

from gelstream.stream.reorder import ReorderBuffer


def test_frames_are_recorded_in_order_before_their_fields_arrive():
    b = ReorderBuffer(max_pending=8, gap_wait_s=5.0)
    for seq in (2, 0, 1):
        b.add_frame(seq, f"f{seq}")
    assert [s for s, _ in b.frames_out(0.0)] == [0, 1, 2]  # recording does not wait for analysis
    out = b.pairs_out()
    assert [(a.seq, a.result) for a in out] == [(0, None)]  # seq 0 has no pair
    b.add_result(2, "r2")
    assert b.pairs_out() == []  # seq 1's field first
    b.add_result(1, "r1")
    assert [(a.seq, a.frame, a.result) for a in b.pairs_out()] == [(1, "f1", "r1"), (2, "f2", "r2")]


def test_a_field_that_arrives_before_its_frame_waits_for_it():
    b = ReorderBuffer()
    b.add_frame(0, "f0")
    b.add_result(1, "r1")
    b.frames_out(0.0)
    assert [a.seq for a in b.pairs_out()] == [0]
    b.add_frame(1, "f1")
    b.frames_out(0.0)
    assert [(a.seq, a.result) for a in b.pairs_out()] == [(1, "r1")]


def test_a_missing_frame_is_skipped_after_the_wait_and_is_a_gap():
    b = ReorderBuffer(max_pending=8, gap_wait_s=2.0)
    for seq in (0, 2, 3):
        b.add_frame(seq, seq)
    b.add_result(1, "lost frame's field")
    assert [s for s, _ in b.frames_out(0.0)] == [0]
    assert b.frames_out(1.9) == [] and b.waiting_for() == 1
    assert [s for s, _ in b.frames_out(2.1)] == [2, 3]
    assert b.seen == {0, 2, 3} and b.counts["gap_frames"] == 1
    b.add_result(2, "r2")
    b.add_result(3, "r3")
    assert [a.seq for a in b.pairs_out()] == [0, 2, 3]  # the field of the missing frame is dropped


def test_alone_frames_are_analysed_without_waiting_and_duplicates_are_counted():
    b = ReorderBuffer()
    b.add_frame(0, "f0")
    b.add_frame(1, "f1")
    b.add_frame(2, "f2", alone=True)  # sent alone by the source: no field will come
    b.frames_out(0.0)
    b.add_result(1, "r1")
    assert [(a.seq, a.result) for a in b.pairs_out()] == [(0, None), (1, "r1"), (2, None)]
    assert b.add_frame(1, "again") is False and b.counts["duplicate_seq"] == 1
    assert b.add_result(1, "late") is False and b.counts["late_results"] == 1
    b.add_frame(3, "f3")
    b.mark_alone([3])  # the run-stop's unanalysed
    b.frames_out(0.0)
    assert [a.seq for a in b.pairs_out()] == [3]


def test_memory_is_bounded_when_fields_never_come():
    b = ReorderBuffer(max_pending=4, gap_wait_s=100.0)
    for seq in range(10):
        b.add_frame(seq, seq)
    assert len(b.frames_out(0.0)) == 10  # every frame recorded
    out = b.pairs_out()
    assert [a.seq for a in out] == [0, 1, 2, 3, 4, 5] and len(b.recorded) == 4
    assert b.counts["fields_missing"] == 5
    assert [a.seq for a in b.pairs_out(force=True)] == [6, 7, 8, 9]


def test_a_limit_hands_out_the_pairs_in_order_over_several_calls():
    b: ReorderBuffer[str, str] = ReorderBuffer(max_pending=16)
    for s in range(6):
        b.add_frame(s, f"f{s}")
        if s:
            b.add_result(s, f"r{s}")
    b.frames_out(0.0)
    got = []
    while batch := b.pairs_out(limit=2):
        assert len(batch) <= 2
        got += [(a.seq, a.result) for a in batch]
    assert got == [(0, None)] + [(s, f"r{s}") for s in range(1, 6)]
