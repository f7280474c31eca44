"""The source's pure bookkeeping (stream/dispatch.py): credit, blocks, outstanding, re-sending, confirmation."""

from __future__ import annotations

import pytest

from gelstream.stream.dispatch import Dispatcher


def _feed(d: Dispatcher, n: int) -> None:
    for i in range(n):
        d.add_frame(f"f{i}")


def _run(d: Dispatcher, workers: list[str], n_frames: int, *, credit: int = 2) -> list:
    """Deliver every pair with the given workers, each returning one credit per pair; the sends in order."""
    for w in workers:
        d.ready(w, credit, 0.0)
    _feed(d, n_frames)
    log = []
    t = 0.0
    while not d.idle():
        t += 1.0
        sends = d.sends(t)
        assert sends, "nothing to send although pairs are pending"
        for s in sends:
            log.append(s)
            d.confirm([s.seq])
            d.ready(s.worker, 1, t, done_seq=s.seq)
    return log


def test_no_pair_goes_out_without_credit_and_the_first_frame_has_none():
    d = Dispatcher(block_pairs=4)
    _feed(d, 3)
    assert d.sends(0.0) == [] and d.pending() == [1, 2]
    assert d.ready("w", 1, 0.0) is True
    (s,) = d.sends(0.0)
    assert (s.seq, s.prev, s.cur, s.send_prev, s.use_predictor) == (1, "f0", "f1", True, False)
    assert d.sends(0.0) == []  # credit spent
    assert d.counts["pairs_dispatched"] == 2


@pytest.mark.parametrize("n_workers", [1, 2, 3])
def test_the_predictor_is_used_exactly_off_the_block_starts_whatever_the_number_of_workers(n_workers):
    d = Dispatcher(block_pairs=4, window=64)
    log = _run(d, [f"w{i}" for i in range(n_workers)], 21)
    assert sorted(s.seq for s in log) == list(range(1, 21))
    by_seq = {s.seq: s for s in log}
    assert [seq for seq, s in sorted(by_seq.items()) if not s.use_predictor] == [1, 5, 9, 13, 17]
    for seq, s in by_seq.items():  # a block stays on one worker, and a predicted pair follows its own
        assert s.worker == by_seq[1 + 4 * ((seq - 1) // 4)].worker
        if s.use_predictor:
            assert not s.send_prev  # the worker holds the earlier image: it is not sent again


def test_a_block_is_not_split_between_live_workers():
    d = Dispatcher(block_pairs=4, window=64)
    d.ready("a", 1, 0.0)
    d.ready("b", 3, 0.0)
    _feed(d, 9)  # pairs 1..8: blocks 0 (1-4) and 1 (5-8)
    first = d.sends(0.0)
    got = {s.seq: s.worker for s in first}
    assert got[1] != got[5] and len({got[s] for s in got if s <= 4}) == 1 and len({got[s] for s in got if s > 4}) == 1


def test_each_worker_gets_an_image_once_when_its_pairs_follow_each_other():
    d = Dispatcher(block_pairs=8, window=64)
    log = _run(d, ["w"], 17)
    assert [s.send_prev for s in log] == [True] + [False] * 15  # only the first pair carries prev_image


def test_a_dead_workers_unconfirmed_pairs_are_resent_in_order_and_a_gap_is_never_left():
    d = Dispatcher(block_pairs=4, window=64)
    d.ready("a", 3, 0.0)
    d.ready("b", 3, 0.0)
    _feed(d, 9)
    sends = d.sends(0.0)
    a_seqs = sorted(s.seq for s in sends if s.worker == "a")
    d.confirm([a_seqs[0]])  # one of a's results reached the aggregator before a died
    assert d.lost("a") == len(a_seqs) - 1
    assert d.counts["workers_lost"] == 1
    d.ready("b", 6, 1.0)
    resent = [s for s in d.sends(1.0) if s.resent]
    assert sorted(s.seq for s in resent) == a_seqs[1:]
    assert all(s.worker == "b" for s in resent)
    assert resent[0].send_prev and not resent[0].use_predictor  # a new chain: nothing to predict from
    assert d.counts["resent_pairs"] == len(a_seqs) - 1


def test_a_stalled_worker_has_its_pairs_put_back_and_rejoins_with_the_credit_it_returns():
    d = Dispatcher(block_pairs=4, window=64)
    d.ready("slow", 2, 0.0)
    _feed(d, 4)
    assert [s.seq for s in d.sends(0.0)] == [1, 2]
    assert d.stalled(30.0, 10.0) == []  # not watched before its first result (start-up, compilation)
    d.confirm([1])
    d.ready("slow", 1, 31.0, done_seq=1)
    assert [s.seq for s in d.sends(31.0)] == [3]
    assert d.stalled(40.0, 10.0) == []
    assert d.stalled(41.5, 10.0) == [("slow", 2)]
    assert d.active() == [] and d.pending() == [2, 3]
    d.ready("other", 2, 42.0)
    assert sorted(s.seq for s in d.sends(42.0)) == [2, 3]
    d.confirm([2, 3])
    d.ready("slow", 1, 43.0, done_seq=2)  # it wakes up: its late work is a duplicate, its credit lets it back in
    assert "slow" in d.active() and d.counts["workers_rejoined"] == 1


def test_flow_control_holds_new_frames_within_the_window_of_the_oldest_unconfirmed_pair():
    d = Dispatcher(block_pairs=4, window=5)
    d.ready("w", 10, 0.0)
    n = 0
    while d.has_room():
        d.add_frame(n)
        n += 1
    assert n == 6  # seqs 0..5: pairs 1..5 unconfirmed
    d.sends(0.0)
    d.confirm([2])
    assert not d.has_room()  # pair 1 is still the oldest
    d.confirm([1])
    assert d.has_room()


def test_frames_are_released_once_both_pairs_that_need_them_are_confirmed():
    d = Dispatcher(block_pairs=4, window=64)
    d.ready("w", 10, 0.0)
    _feed(d, 4)
    d.sends(0.0)
    d.confirm([2])
    assert sorted(d.frames) == [0, 1, 2, 3]
    d.confirm([1])
    assert sorted(d.frames) == [2, 3]  # frame 2 is pair 3's earlier frame
    d.confirm([3])
    assert d.frames == {} and d.idle()


def test_a_failed_send_puts_the_pair_back_first_and_abandon_lists_the_rest():
    d = Dispatcher(block_pairs=4, window=64)
    d.ready("w", 2, 0.0)
    _feed(d, 4)
    _s1, s2 = d.sends(0.0)
    d.unsent(s2)
    assert d.pending() == [1, 2, 3] and d.workers["w"].credit == 0
    assert d.abandon() == [1, 2, 3] and d.idle() and d.frames == {}


def test_a_pair_resent_mid_block_carries_its_blocks_frames_so_the_chain_is_the_same():
    """chains (predictor on): w1 dies holding pairs 3, 4 of block 1..4; w2 gets 3 with frames 0, 1 (it recomputes
    pairs 1, 2) and the predictor, then 4 following it; frames go only once the whole block is confirmed."""
    d = Dispatcher(block_pairs=4, window=64, chains=True)
    d.ready("w1", 2, 0.0)
    _feed(d, 5)
    assert [(s.seq, s.use_predictor, s.chain) for s in d.sends(0.0)] == [(1, False, ()), (2, True, ())]
    d.confirm([1, 2])
    d.ready("w1", 2, 1.0, done_seq=2)
    assert [s.seq for s in d.sends(1.0)] == [3, 4]
    assert sorted(d.frames) == [0, 1, 2, 3, 4]  # pairs 3, 4 may need the block's chain
    assert d.lost("w1") == 2
    d.ready("w2", 2, 2.0)
    s3, s4 = d.sends(2.0)
    assert (s3.seq, s3.chain, s3.chain_from, s3.use_predictor, s3.send_prev) == (3, ("f0", "f1"), 1, True, True)
    assert (s4.seq, s4.chain, s4.use_predictor, s4.send_prev) == (4, (), True, False)
    assert d.counts["resent_chains"] == 1 and d.counts["pairs_cold_restart"] == 0
    d.confirm([3, 4])
    assert sorted(d.frames) == [4] and d.idle()  # frame 4 starts the chain of the block still being read


def test_without_chains_a_resent_pair_starts_cold_and_a_pair_whose_block_frames_are_gone_too():
    d = Dispatcher(block_pairs=4, window=64)
    d.ready("w1", 2, 0.0)
    _feed(d, 3)
    d.sends(0.0)
    d.confirm([1])
    d.lost("w1")
    d.ready("w2", 2, 1.0)
    (s2,) = d.sends(1.0)
    assert (s2.seq, s2.chain, s2.use_predictor) == (2, (), False)
    c = Dispatcher(block_pairs=4, window=64, chains=True)
    c.add_frame("f0")
    c.add_frame("f1", pair=False)  # sent alone: pair 1 was never made, frame 0 not kept
    c.add_frame("f2")
    c.ready("w", 1, 0.0)
    (s,) = c.sends(0.0)
    assert (s.seq, s.chain, s.use_predictor) == (2, (), False) and c.counts["pairs_cold_restart"] == 1
