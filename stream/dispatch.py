"""The source's bookkeeping of pairs and workers, without sockets: the `Dispatcher`.

It numbers frames (seq 0, 1, ...), makes the pair (seq - 1, seq) of every frame after the first,
and decides which worker gets which pair:

- **Credit.** A pair goes only to a worker holding credit (``ready``), so nothing waits in a socket
  queue beyond the credit and a late worker loses nothing.
- **Blocks.** Pairs are dealt in fixed blocks of ``block_pairs`` consecutive seqs (block k holds seqs
  ``1 + k*B .. (k+1)*B``); a block goes to one worker, in order. The first pair of a block runs without
  predictor and every other with the field of the pair before it, computed by the same worker: the
  results do not depend on how many workers share the run (`Send.use_predictor`).
- **Each image once per worker.** A worker keeps the later image of the pair it was sent last, so a pair
  that follows it on the same worker travels without ``prev_image`` (`Send.send_prev`).
- **Outstanding until confirmed.** A pair stays the source's until the aggregator confirms its result
  (`confirm`); a worker declared dead (`lost`) or stalled (`stalled`) has its unconfirmed pairs put back
  (re-sent, in seq order, to whoever has credit).
- **Chains kept on re-sending.** With ``chains`` (the run uses the predictor) the frames of a block are
  kept until every pair of it is confirmed, and a pair sent to a worker that does not hold the field of
  seq - 1 (re-sent after a worker died or stalled mid-block) carries its block's earlier frames
  (`Send.chain`): the worker recomputes the block's chain from its first pair, so the pair gets the very
  predictor an uninterrupted run gives it. Where those frames are gone (frames recorded alone while no
  worker was left) the pair runs without predictor (``pairs_cold_restart``).
- **Flow control.** No new frame is taken more than ``window`` seqs past the oldest unconfirmed pair
  (`has_room`), so the aggregator never holds more than about that many out of order.
"""

from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass, field
from typing import Generic, TypeVar

F = TypeVar("F")  # a frame: the dispatcher never looks inside one
W = TypeVar("W")  # a worker's identity (bytes on the ROUTER)


@dataclass(frozen=True)
class Send(Generic[F, W]):
    """One pair to send now: to ``worker``, frames (``prev``, ``cur``) as ``seq``."""

    worker: W
    seq: int
    prev: F
    cur: F
    send_prev: bool
    use_predictor: bool
    resent: bool = False
    chain: tuple[F, ...] = ()  # frames chain_from - 1 .. seq - 2: the worker recomputes pairs chain_from .. seq - 1
    chain_from: int | None = None


@dataclass
class _Worker:
    credit: int = 0
    outstanding: dict[int, float] = field(default_factory=dict)  # seq -> when sent
    last_sent: int | None = None  # seq of the pair sent to it last (it holds that pair's later image)
    last_progress: float = 0.0  # when it last returned a pair, or got its first one after being idle
    stalled: bool = False
    done: int = 0  # pairs it returned (a worker is watched for stalling once it has returned one)
    taken: int = 0  # pairs dealt to it


class Dispatcher(Generic[F, W]):
    """Credit, blocks, outstanding pairs, re-sending and confirmation of one run (no sockets, no clock).

    Parameters
    ----------
    block_pairs : int
        Consecutive pairs dealt to one worker (the first of each runs without predictor).
    window : int
        Most seqs past the oldest unconfirmed pair a new frame may have.
    chains : bool
        Keep each block's frames until the block is confirmed and send a re-sent pair with its block's
        earlier frames (the run uses the predictor: the re-sent pair's result equals an uninterrupted run's).
    """

    def __init__(self, *, block_pairs: int = 8, window: int = 32, chains: bool = False) -> None:
        if block_pairs < 1 or window < 1:
            raise ValueError(f"block_pairs={block_pairs} and window={window} must be >= 1")
        self.block_pairs = block_pairs
        self.window = window
        self.chains = chains
        self.next_seq = 0
        self.frames: dict[int, F] = {}  # frames that a pending pair still needs
        self.last: tuple[int, F] | None = None  # the newest frame (the next pair's earlier one)
        self.todo: list[int] = []  # sorted: pairs to send (new or put back)
        self.resend: set[int] = set()  # of todo: put back after a worker was lost or stalled
        self.owner: dict[int, W] = {}  # block -> the worker dealt it
        self.holder: dict[int, W] = {}  # seq -> the worker holding it (sent, unconfirmed)
        self.workers: dict[W, _Worker] = {}
        self.counts: Counter = Counter()

    # --- frames ---------------------------------------------------------------------------------
    def has_room(self) -> bool:
        """Whether a new frame may be taken (flow control against the oldest unconfirmed pair)."""
        oldest = min(self.todo[0] if self.todo else self.next_seq, min(self.holder, default=self.next_seq))
        return self.next_seq - oldest < self.window

    def add_frame(self, frame: F, *, pair: bool = True) -> int:
        """Number a new frame and, unless it is the first or ``pair`` is False, queue its pair; return its seq."""
        seq = self.next_seq
        self.next_seq += 1
        if self.chains and seq > 1 and self.block_start(seq):  # the block before is complete: its frames may go
            for f in range(self.first_of_block(seq - 1) - 1, seq - 1):
                self._free(f)
        if pair and self.last is not None and self.last[0] == seq - 1:
            self.frames[seq - 1] = self.last[1]
            self.frames[seq] = frame
            bisect.insort(self.todo, seq)
            self.counts["pairs_dispatched"] += 1
        self.last = (seq, frame)
        return seq

    def resume_at(self, seq: int, prev: F | None) -> None:
        """Continue a run at ``seq`` (a block start): ``prev`` is frame ``seq - 1``, recorded before."""
        self.next_seq = seq
        self.last = (seq - 1, prev) if prev is not None else None

    def block(self, seq: int) -> int:
        """The block of a pair's seq."""
        return (seq - 1) // self.block_pairs

    def block_start(self, seq: int) -> bool:
        """Whether a pair is the first of its block (it runs without predictor)."""
        return (seq - 1) % self.block_pairs == 0

    def first_of_block(self, seq: int) -> int:
        """The seq of the first pair of a pair's block."""
        return 1 + self.block(seq) * self.block_pairs

    # --- workers --------------------------------------------------------------------------------
    def ready(self, worker: W, credit: int, now: float, *, done_seq: int | None = None) -> bool:
        """A worker gives ``credit`` (joins if new); returns True when it is new."""
        new = worker not in self.workers
        w = self.workers.setdefault(worker, _Worker(last_progress=now))
        w.credit += credit
        if done_seq is not None:
            self.counts["pairs_done"] += 1
            w.last_progress = now
            w.done += 1
            if w.stalled:
                w.stalled = False
                self.counts["workers_rejoined"] += 1
        return new

    def lost(self, worker: W) -> int:
        """A worker is dead: forget it, put back its unconfirmed pairs; returns how many."""
        n = self._put_back(worker)
        self.workers.pop(worker, None)
        self.counts["workers_lost"] += 1
        return n

    def stalled(self, now: float, timeout_s: float) -> list[tuple[W, int]]:
        """Workers holding pairs that returned none for ``timeout_s``: their pairs are put back.

        A worker is watched once it has returned a pair (its first one may wait for compilation and
        start-up; a worker that never answers is found dead by its heartbeats). A stalled worker stays
        known with no credit; the credit it gives back later lets it rejoin. Returns ``(worker, pairs
        put back)`` for each newly stalled one.
        """
        out = []
        for ident, w in self.workers.items():
            if w.stalled or not w.outstanding or not w.done:
                continue
            if now - max(w.last_progress, min(w.outstanding.values())) > timeout_s:
                w.stalled = True
                w.credit = 0
                out.append((ident, self._put_back(ident)))
                self.counts["workers_stalled"] += 1
        return out

    def _put_back(self, worker: W) -> int:
        w = self.workers.get(worker)
        if w is None:
            return 0
        for seq in w.outstanding:
            self.holder.pop(seq, None)
            bisect.insort(self.todo, seq)
            self.resend.add(seq)
        n = len(w.outstanding)
        w.outstanding.clear()
        w.last_sent = None
        for blk in [b for b, o in self.owner.items() if o == worker]:
            del self.owner[blk]
        return n

    def active(self) -> list[W]:
        """Workers that are known and not stalled."""
        return [i for i, w in self.workers.items() if not w.stalled]

    # --- sending --------------------------------------------------------------------------------
    def sends(self, now: float) -> list[Send[F, W]]:
        """The pairs to send now (credit taken, pairs marked outstanding)."""
        out: list[Send[F, W]] = []
        # most credit first, then the one dealt to least: idle workers take blocks in turn
        for ident in sorted(self.active(), key=lambda i: (-self.workers[i].credit, self.workers[i].taken)):
            w = self.workers[ident]
            while w.credit > 0:
                seq = self._pick(ident, w)
                if seq is None:
                    break
                out.append(self._take(ident, w, seq, now))
        return out

    def _pick(self, ident: W, w: _Worker) -> int | None:
        """Its own block's next pair first, else the lowest pair no other active worker was dealt."""
        if w.last_sent is not None:
            nxt = w.last_sent + 1
            if self.owner.get(self.block(nxt)) == ident and nxt in self.frames and self._queued(nxt):
                return nxt
        active = set(self.active())
        for seq in self.todo:
            owner = self.owner.get(self.block(seq))
            if owner is None or owner == ident or owner not in active:
                return seq
        return None

    def _queued(self, seq: int) -> bool:
        i = bisect.bisect_left(self.todo, seq)
        return i < len(self.todo) and self.todo[i] == seq

    def _take(self, ident: W, w: _Worker, seq: int, now: float) -> Send[F, W]:
        self.todo.remove(seq)
        resent = seq in self.resend
        self.resend.discard(seq)
        if resent:
            self.counts["resent_pairs"] += 1
        follows = w.last_sent == seq - 1
        chain: tuple[F, ...] = ()
        chain_from = None
        if self.chains and not follows and not self.block_start(seq):  # its predictor is the block's chain
            first = self.first_of_block(seq)
            if all(f in self.frames for f in range(first - 1, seq - 1)):
                chain, chain_from = tuple(self.frames[f] for f in range(first - 1, seq - 1)), first
                self.counts["resent_chains"] += 1
            else:
                self.counts["pairs_cold_restart"] += 1
        send = Send(worker=ident, seq=seq, prev=self.frames[seq - 1], cur=self.frames[seq], send_prev=not follows,
                    use_predictor=(follows or chain_from is not None) and not self.block_start(seq), resent=resent,
                    chain=chain, chain_from=chain_from)
        self.owner[self.block(seq)] = ident
        if not w.outstanding:
            w.last_progress = now  # it was idle: its clock for stalling starts now
        w.credit -= 1
        w.taken += 1
        w.outstanding[seq] = now
        w.last_sent = seq
        self.holder[seq] = ident
        return send

    def unsent(self, send: Send[F, W]) -> None:
        """A send failed (the worker is unreachable): the pair goes back, the worker keeps no credit."""
        w = self.workers.get(send.worker)
        if w is not None:
            w.outstanding.pop(send.seq, None)
            w.credit = 0
            w.last_sent = None
        self.holder.pop(send.seq, None)
        bisect.insort(self.todo, send.seq)
        if send.resent:
            self.resend.add(send.seq)
            self.counts["resent_pairs"] -= 1

    # --- confirmation ---------------------------------------------------------------------------
    def confirm(self, seqs: list[int]) -> int:
        """The aggregator has the results of these seqs: no longer ours; returns how many were pending."""
        n = 0
        for seq in seqs:
            ident = self.holder.pop(seq, None)
            if ident is not None:
                w = self.workers.get(ident)
                if w is not None:
                    w.outstanding.pop(seq, None)
                n += 1
            elif self._queued(seq):  # put back, but its result arrived after all
                self.todo.remove(seq)
                self.resend.discard(seq)
                n += 1
            else:
                continue
            for f in range(self.first_of_block(seq) - 1 if self.chains else seq - 1, seq + 1):
                self._free(f)
        self.counts["pairs_confirmed"] += n
        return n

    def _free(self, f: int) -> None:
        if f in self.frames and not self._needed(f):
            del self.frames[f]

    def _needed(self, f: int) -> bool:
        """Whether a pending pair needs frame ``f`` (as one of its frames, or, with chains, of its block's chain)."""
        if self._pending(f) or self._pending(f + 1):
            return True
        if not self.chains:
            return False
        first = self.first_of_block(f + 1)
        if self.next_seq <= first + self.block_pairs - 1:
            return True  # f's block is still being read: a pair of it may yet have to be re-sent with its chain
        return any(self._pending(p) for p in range(f + 2, first + self.block_pairs))  # whose chain holds f

    def _pending(self, seq: int) -> bool:
        return seq in self.holder or self._queued(seq)

    def pending(self) -> list[int]:
        """Seqs of every pair not yet confirmed (queued or outstanding), sorted."""
        return sorted({*self.todo, *self.holder})

    def idle(self) -> bool:
        """No pair queued or outstanding."""
        return not self.todo and not self.holder

    def abandon(self) -> list[int]:
        """End of the run: every unconfirmed pair is given up; returns their seqs (their frames go unanalysed)."""
        seqs = self.pending()
        self.todo.clear()
        self.resend.clear()
        self.holder.clear()
        for w in self.workers.values():
            w.outstanding.clear()
        self.frames.clear()
        return seqs



def ranges(seqs: list[int]) -> list[list[int]]:
    """Sorted seqs as inclusive ``[first, last]`` runs (e.g. [1, 2, 3, 7] -> [[1, 3], [7, 7]])."""
    out: list[list[int]] = []
    for s in sorted(set(seqs)):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return out


__all__ = ["Dispatcher", "Send", "ranges"]
