"""Who answers a robot's pub/sub steer request, and who answers when that replica does not.

Every replica hears every request on P/robots/*/steer/request and every answer on .../steer/result
(each answer carries the request id and the answering server in its attachment). Each replica ranks
the live replicas for the robot by rendezvous hashing over their liveliness tokens: the first owns the
request; the one ranked r >= 1 answers it with a 504 if nobody has by its deadline + r x margin. So a
robot gets an answer even from a fleet whose owner hangs without dropping its token (SIGSTOP, a stuck
engine), and a replica answers in its owner's place only once the owner's time is up. An owner that
finds its answer later than deadline + margin / 2 drops it: its stand-in is about to answer.

An owner that was answered for is suspected for SUSPECT_S by every replica that hears that answer,
itself included: all rank it last, so its robots' next requests go to the next replica, and it
returns to its place when the time is up (or when its token appears anew: a restart).

A replica that was frozen (its clock jumped by more than FREEZE_S between two ticks) trusts nothing it
knew: the answers it would have heard may have been dropped while it was not reading, its sessions may
have closed (zenoh's lease), and what waits in its sockets is old. It forgets what it was to stand in
for, leaves the ranking, withdraws its token and declares it again after a quiet period as long as the
freeze (at most FREEZE_QUIET_MAX_S), in which it reads its backlog and its peers reconnect.
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("forewarn.ownership")
TICK_S = 0.05  # how often the watcher looks at its clock and its timers
FREEZE_S = 2.0  # a longer gap between two ticks: the process was frozen (shorter ones: a busy machine)
FREEZE_QUIET_MAX_S = 5.0
SUSPECT_S = 30.0
# another replica's answer heard before its request (a fast owner, a busy stand-in): kept this long for it
EARLY_S, EARLY_ANSWERS = 10.0, 4096


@dataclass(eq=False)
class Pending:
    """One robot request as this replica saw it arrive."""

    request_id: str
    robot: str
    owner: str
    rank: int | None  # this replica's place in the ranking at arrival (0: owner); None: not ranked
    ahead: tuple[str, ...]  # the replicas ranked before this one at arrival
    deadline: float  # perf_counter time
    epoch: int  # how many freezes this replica had seen at arrival
    answered_by: str | None = None


class Ownership:
    def __init__(self, server_id: str, margin_s: float, take_over: Callable[[Pending], None],
                 rejoin: Callable[[float], None]):
        """`take_over(p)` answers p in its owner's place; `rejoin(quiet_s)` withdraws our token and
        declares it again (then calls announced()) after quiet_s."""
        self.server_id, self.margin = server_id, margin_s
        self._take_over, self._rejoin = take_over, rejoin
        self._live = {server_id}
        self._suspects: dict[str, float] = {}  # server -> until (perf_counter time)
        self._pending: dict[str, Pending] = {}
        self._early: OrderedDict[str, tuple[str, float]] = OrderedDict()  # request id -> (who, when)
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
        """A liveliness token appeared (a start, or a frozen replica announcing itself again)."""
        with self._cond:
            self._live.add(server)
            self._suspects.pop(server, None)

    def left(self, server: str) -> None:
        with self._cond:
            if server != self.server_id:
                self._live.discard(server)
                self._suspects.pop(server, None)

    def announced(self) -> None:
        """Our token is declared again: we take our place in the ranking."""
        with self._cond:
            self._rejoining = False
            self._suspects.pop(self.server_id, None)

    def _suspect(self, servers) -> None:
        until = time.perf_counter() + SUSPECT_S
        for server in servers:
            if server not in self._suspects:
                log.warning("%s did not answer in time: ranked last for %.0f s", server, SUSPECT_S)
            self._suspects[server] = until

    def _freeze_unnoticed(self, now: float) -> bool:
        """The watcher has not ticked for longer than a freeze: this process was just stopped and the
        watcher has not yet run to say so (the caller holds the lock)."""
        return now - self._tick > FREEZE_S

    def ranking(self, robot: str) -> list[str]:
        """The replicas in the order in which they answer for `robot`: by rendezvous hash, suspects
        last; this replica not at all while it may be stale (frozen just now, not yet announced)."""
        now = time.perf_counter()
        with self._cond:
            me_stale = self._rejoining or self._freeze_unnoticed(now)
            servers = [s for s in self._live if not (s == self.server_id and me_stale)]
            suspects = {s for s, until in self._suspects.items() if until > now}
        score = {s: hashlib.sha256(f"{robot}/{s}".encode()).digest() for s in servers}
        return sorted(servers, key=lambda s: (s not in suspects, score[s]), reverse=True)

    # ------------------------------------------------------------ requests
    def track(self, request_id: str, robot: str, deadline: float) -> Pending:
        """Note a request as it arrives; its rank says whether this replica owns it."""
        ranking = self.ranking(robot)
        rank = ranking.index(self.server_id) if self.server_id in ranking else None
        with self._cond:
            early = self._early.pop(request_id, None)
            answered_by = early[0] if early and time.perf_counter() - early[1] < EARLY_S else None
            p = Pending(request_id, robot, ranking[0] if ranking else "", rank, tuple(ranking[:rank or 0]),
                        deadline, self._epoch, answered_by)
            if answered_by is not None:
                return p
            self._pending[request_id] = p
            # the owner's entry is only forgotten; a stand-in's fires its takeover; unranked: forgotten last
            when = deadline + self.margin * (max(rank, 1) if rank is not None else len(ranking) + 1)
            heapq.heappush(self._timers, (when, next(self._seq), p))
            self._cond.notify_all()
        return p

    def may_answer(self, p: Pending) -> bool:
        """Whether the owner still answers `p`: nobody did, it was not frozen since (also a freeze the
        watcher has not ticked after yet: the engine's thread may resume first, and a peer whose link
        the freeze broke would not hear the answer and answer again), and the stand-ins are not yet due."""
        now = time.perf_counter()
        with self._cond:
            return (p.answered_by is None and p.epoch == self._epoch and not self._freeze_unnoticed(now)
                    and now <= p.deadline + self.margin / 2)

    def answered(self, request_id: str, server: str) -> None:
        """An answer was heard (our own included); one from a stand-in makes the owner a suspect."""
        with self._cond:
            p = self._pending.pop(request_id, None)
            if p is None:
                if server != self.server_id:  # its request may still be on its way to us
                    self._early[request_id] = (server, time.perf_counter())
                    if len(self._early) > EARLY_ANSWERS:
                        self._early.popitem(last=False)
                return
            p.answered_by = server
            if server != p.owner:
                self._suspect([p.owner])

    # ------------------------------------------------------------ the watcher
    def _watch(self) -> None:
        while True:
            due = []
            with self._cond:
                if self._stop:
                    return
                now = time.perf_counter()
                gap = now - self._tick
                frozen = gap > FREEZE_S and not self._rejoining
                if frozen:  # before the tick moves on, so that ranking() never trusts a stale view
                    self._rejoining, self._epoch = True, self._epoch + 1
                    self._pending.clear()
                    self._timers.clear()
                self._tick = now
                while self._timers and self._timers[0][0] <= now:
                    p = heapq.heappop(self._timers)[2]
                    if self._pending.get(p.request_id) is p:
                        del self._pending[p.request_id]
                        if p.rank:  # a stand-in whose turn came: the replicas before it did not answer
                            self._suspect(p.ahead)
                            due.append(p)
                wait = min(TICK_S, self._timers[0][0] - now) if self._timers else TICK_S
            if frozen:
                log.warning("this process was frozen for %.1f s: announcing again", gap)
                self._rejoin(min(gap, FREEZE_QUIET_MAX_S) + self.margin)
            for p in due:
                self._take_over(p)
            with self._cond:
                if not self._stop:
                    self._cond.wait(max(wait, 0.001))
