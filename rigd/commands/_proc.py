"""CPU time of processes and threads from Linux /proc (the benches' figures; psutil is not
a dependency). Not a sub-command (the leading underscore keeps cli.py from listing it)."""

from __future__ import annotations

import os


def proc_cpu_s(stat_path: str) -> float | None:
    """user + system CPU seconds from a /proc/.../stat file; None if it is gone."""
    try:
        with open(stat_path, encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    # fields after the command: state is [0], utime [11], stime [12]
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_ticks() -> tuple[int, int] | None:
    """(steal, total) clock ticks of all CPUs since boot from /proc/stat's `cpu` line;
    None where there is none. Steal: time this VM was runnable but its hypervisor ran
    something else, the one slowness no change to rigd can remove."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    # user nice system idle iowait irq softirq steal [guest guest_nice: inside user/nice]
    ticks = [int(v) for v in fields[1:9]]
    return ticks[7], sum(ticks)
