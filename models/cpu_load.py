"""How busy this machine's CPUs are with other processes (from /proc/stat), so that a decision (or a
CPU decode) can use fewer torch threads beside another job."""

from __future__ import annotations

import contextlib
import os
import time

import torch


def _busy_seconds(cpus: set[int]) -> float | None:
    """Seconds the given CPUs spent busy (any process) since boot, from /proc/stat; None elsewhere."""
    try:
        with open("/proc/stat") as f:
            lines = [line.split() for line in f if line.startswith("cpu") and line[3:4].isdigit()]
    except OSError:
        return None
    hz = os.sysconf("SC_CLK_TCK")
    busy = 0
    for name, *fields in lines:
        if int(name[3:]) in cpus:
            user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in fields[:8])
            busy += user + nice + system + irq + softirq + steal
    return busy / hz


class CpuShare:
    """How many cores a CPU computation may use now: its thread cap, or fewer while other processes keep
    cores busy. With the cores taken by another job, a second torch thread waits on the first one
    instead of working and a decode runs several times slower than with one thread (measured on the
    2-core machine beside a 2-thread job: narrate 2.7 s at 2 threads, 1.7 s at 1; alone, 0.8 s at
    2). Other processes' use is the CPUs' busy time (/proc/stat, the CPUs this process may run on)
    less this process's own, since the previous look."""

    def __init__(self, min_window_s: float = 0.2):
        self.min_window_s = min_window_s
        try:
            self.cpus = set(os.sched_getaffinity(0))
        except AttributeError:  # not Linux
            self.cpus = set(range(os.cpu_count() or 1))
        self._last: tuple[float, float, float] | None = None
        self._free = float(len(self.cpus))

    def free_cores(self) -> float:
        """Cores not used by other processes over the window since the previous look (all of them at
        the first look, or where /proc/stat cannot be read)."""
        busy = _busy_seconds(self.cpus)
        if busy is None:
            return self._free
        now, own = time.monotonic(), time.process_time()
        if self._last is not None and now - self._last[0] >= self.min_window_s:
            wall, busy0, own0 = now - self._last[0], self._last[1], self._last[2]
            others = max(0.0, (busy - busy0) - (own - own0)) / wall
            self._free = max(0.0, len(self.cpus) - others)
        if self._last is None or now - self._last[0] >= self.min_window_s:
            self._last = (now, busy, own)
        return self._free

    def threads(self, cap: int) -> int:
        """cap while the cores are free; one per free core (at least one) while others are busy."""
        return max(1, min(cap, int(self.free_cores() + 0.25)))

    @contextlib.contextmanager
    def torch_threads(self):
        """torch's threads cut to threads(cap) for the block, where cap is torch's count, given back
        after it."""
        cap = torch.get_num_threads()
        use = self.threads(cap) if cap > 1 else cap
        if use == cap:
            yield
            return
        torch.set_num_threads(use)
        try:
            yield
        finally:
            torch.set_num_threads(cap)
