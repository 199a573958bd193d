"""service.ownership on its own, in process: when the owner of a robot's pub/sub request answers it.
(The fleet behaviour, two real replicas and a SIGSTOP, is in tests/reliability/test_stall.py.)"""

from __future__ import annotations

import time

from service.ownership import FREEZE_S, Ownership


def test_an_owner_resumed_from_a_freeze_leaves_its_old_request_even_before_its_watcher_ticks():
    # the watcher thread is not started: nothing of this replica runs, as in a SIGSTOPped process
    ownership = Ownership("replica-a", margin_s=0.5, take_over=lambda p: None, rejoin=lambda quiet_s: None)
    pending = ownership.track("req-1", "robot-1", deadline=time.perf_counter() + 30)
    assert pending.rank == 0 and ownership.may_answer(pending)  # the only replica: it owns the request
    time.sleep(FREEZE_S + 0.2)
    assert not ownership.may_answer(pending)  # well within the deadline, but its stand-in answers now
