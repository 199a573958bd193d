"""Who answers a robot's pub/sub steer request, and who answers when that replica does not.

Every replica hears every request on P/robots/*/steer/request and every answer on .../steer/result
(each answer carries the request id and the answering server in its attachment). Each replica ranks
the live replicas for the robot by rendezvous hashing over their liveliness tokens: the first owns the
request; the one ranked r >= 1 answers it with a 504 if nobody has by its deadline + r x margin. So a
robot gets an answer even from a fleet whose owner hangs without dropping its token (SIGSTOP, a stuck
process), and a replica that answers in its owner's place does so only once the owner's time is up.

A replica that was answered for is suspected by the others: they rank it last until it announces itself
again. The suspect learns it from the answers it hears (or from its own clock jumping: it was frozen),
stops answering what it took before, and re-declares its token, which clears the suspicion everywhere.
An owner that finds its answer later than deadline + margin / 2 drops it: its stand-in answers.
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("forewarn.ownership")
TICK_S = 0.05  # how often the watcher looks at its clock and its timers


@dataclass(eq=False)
class Pending:
    """One robot request as this replica saw it arrive."""

    request_id: str
    robot: str
    owner: str
    rank: int | None  # this replica's place in the ranking at arrival (0: owner); None: not ranked
    ahead: tuple[str, ...]  # the replicas ranked before this one at arrival
    deadline: float  # perf_counter time
    epoch: int  # the owner's announcement it was accepted under
    answered_by: str | None = None


class Ownership:
    def __init__(self, server_id: str, margin_s: float, take_over: Callable[[Pending], None],
                 rejoin: Callable[[], None]):
        self.server_id, self.margin = server_id, margin_s
        self._take_over, self._rejoin = take_over, rejoin
        self._live = {server_id}
        self._suspects: set[str] = set()
        self._pending: dict[str, Pending] = {}
        self._timers: list[tuple[float, int, Pending]] = []
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self._epoch = 0
        self._rejoining = False
        self._tick = time.perf_counter()
        self._stop = False
        self._thread = threading.Thread(target=self._watch, name="forewarn-ownership", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(2.0)

    # ------------------------------------------------------------ membership
    def joined(self, server: str) -> None:
        """A liveliness token appeared (a start, or a suspect announcing itself again)."""
        with self._cond:
            self._live.add(server)
            self._suspects.discard(server)

    def left(self, server: str) -> None:
        with self._cond:
            if server != self.server_id:
                self._live.discard(server)
                self._suspects.discard(server)

    def announced(self) -> None:
        """Our token is declared again: the others rank us as before."""
        with self._cond:
            self._rejoining = False

    def ranking(self, robot: str) -> list[str]:
        """The replicas in the order in which they answer for `robot`: trusted ones by rendezvous hash,
        then suspects; this replica not at all while it may be stale (rejoining, or frozen just now)."""
        with self._cond:
            me_stale = self._rejoining or time.perf_counter() - self._tick > self.margin
            servers = [s for s in self._live if not (s == self.server_id and me_stale)]
            suspects = self._suspects
        score = {s: hashlib.sha256(f"{robot}/{s}".encode()).digest() for s in servers}
        return sorted(servers, key=lambda s: (s not in suspects, score[s]), reverse=True)

    # ------------------------------------------------------------ requests
    def track(self, request_id: str, robot: str, deadline: float) -> Pending:
        """Note a request as it arrives; the answer says whether this replica owns it."""
        ranking = self.ranking(robot)
        rank = ranking.index(self.server_id) if self.server_id in ranking else None
        with self._cond:
            p = Pending(request_id, robot, ranking[0] if ranking else "", rank, tuple(ranking[:rank or 0]),
                        deadline, self._epoch)
            self._pending[request_id] = p
            # the owner's entry is only forgotten; a stand-in's fires its takeover; unranked: forgotten last
            when = deadline + self.margin * (max(rank, 1) if rank is not None else len(ranking) + 1)
            heapq.heappush(self._timers, (when, next(self._seq), p))
            self._cond.notify_all()
        return p

    def may_answer(self, p: Pending) -> bool:
        """Whether the owner still answers `p`: nobody did, we were not suspected since, and the
        stand-ins are not yet due."""
        with self._cond:
            return (p.answered_by is None and p.epoch == self._epoch
                    and time.perf_counter() <= p.deadline + self.margin / 2)

    def answered(self, request_id: str, server: str) -> None:
        """An answer was heard (our own included)."""
        with self._cond:
            p = self._pending.pop(request_id, None)
            if p is None:
                return
            p.answered_by = server
            if server == p.owner:
                return
            if p.owner != self.server_id:
                self._suspects.add(p.owner)  # a stand-in answered: the owner did not
                return
        log.warning("request %s of robot %s was answered by %s in our place: announcing again", request_id,
                    p.robot, server)
        self._start_rejoin()

    def _start_rejoin(self) -> None:
        with self._cond:
            if not self._mark_rejoining():
                return
        self._rejoin()

    def _mark_rejoining(self) -> bool:
        """Stop owning (under the lock): what we accepted so far is left to the stand-ins."""
        if self._rejoining:
            return False
        self._rejoining, self._epoch = True, self._epoch + 1
        return True

    # ------------------------------------------------------------ the watcher
    def _watch(self) -> None:
        while True:
            due = []
            with self._cond:
                if self._stop:
                    return
                now = time.perf_counter()
                gap = now - self._tick
                rejoin = gap > self.margin and self._mark_rejoining()  # before the tick moves on
                self._tick = now
                while self._timers and self._timers[0][0] <= now:
                    p = heapq.heappop(self._timers)[2]
                    if self._pending.get(p.request_id) is p:
                        del self._pending[p.request_id]
                        if p.rank:  # a stand-in whose turn came: the replicas before it did not answer
                            due.append(p)
                wait = min(TICK_S, self._timers[0][0] - now) if self._timers else TICK_S
            if rejoin:
                log.warning("this process was frozen for %.1f s: announcing again", gap)
                self._rejoin()
            for p in due:
                with self._cond:
                    self._suspects.update(p.ahead)
                self._take_over(p)
            with self._cond:
                if not self._stop:
                    self._cond.wait(max(wait, 0.001))
