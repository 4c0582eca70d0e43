"""Device timestamp ticks -> host monotonic ns, by an offset-and-drift fit.

Each latch pairs a device clock reading with the host time half-way through the register
transaction that latched it. A round trip much slower than usual (a busy host, a
PENDING_ACK) makes the host time uncertain, so such samples are dropped; the fit itself
rejects residual outliers (median absolute deviation) and refits. Until two samples
exist, the nominal tick period is used with the one offset.

Latches bound the map from both sides only as well as their round trips allow; on a loaded
host every round trip is slow, and the map can put exposures after their frames arrived.
The frames themselves bound it from above, exactly: a frame is never received before it
was exposed. So each frame's receive time is an observation too (`bound`), and the map is
moved earlier by as much as the recent frames say it is late (never later: that is the
latches' job).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class ClockFit:
    """host_ns = host_ref_ns + (ticks - ticks_ref) * ns_per_tick."""

    ticks_ref: int
    host_ref_ns: int
    ns_per_tick: float
    samples: int
    residual_ns: float  # RMS of the kept samples

    def drift_ppm(self, nominal_ns_per_tick: float) -> float:
        """How much faster the host runs than the device, in ppm of nominal."""
        return (self.ns_per_tick / nominal_ns_per_tick - 1.0) * 1e6


class TimeMap:
    """A sliding-window robust fit of host time against device ticks."""

    def __init__(self, nominal_ns_per_tick: float = 1.0, window: int = 64,
                 max_rtt_factor: float = 3.0, arrivals: int = 256) -> None:
        self.nominal_ns_per_tick = nominal_ns_per_tick
        self._samples: collections.deque[tuple[int, int]] = collections.deque(maxlen=window)
        self._rtts: collections.deque[int] = collections.deque(maxlen=window)
        # the round trip of each kept sample (self._rtts also holds rejected ones)
        self._sample_rtts: collections.deque[int] = collections.deque(maxlen=window)
        self._max_rtt_factor = max_rtt_factor
        self.fit: ClockFit | None = None
        self.rejected = 0
        # the last frames' (ticks, host receive ns): upper bounds of their exposure times
        self._arrivals: collections.deque[tuple[int, int]] = collections.deque(maxlen=arrivals)
        #: <= 0: how much earlier than the latches' fit the frames say the map must be
        self.causal_shift_ns = 0
        #: frames whose time would move the map further than the latches' round trips
        #: allow (a corrupt timestamp): not used as bounds
        self.implausible = 0

    def reset(self) -> None:
        """Forget everything (the device rebooted: its clock restarted)."""
        self._samples.clear()
        self._rtts.clear()
        self._sample_rtts.clear()
        self._arrivals.clear()
        self.causal_shift_ns = 0
        self.fit = None

    def add(self, ticks: int, host_before_ns: int, host_after_ns: int) -> bool:
        """One latch; False if it was rejected for a slow round trip."""
        rtt = host_after_ns - host_before_ns
        if rtt < 0:
            self.rejected += 1
            return False
        if len(self._rtts) >= 4:
            typical = float(np.median(self._rtts))
            if rtt > self._max_rtt_factor * typical + 200_000:
                self.rejected += 1
                self._rtts.append(rtt)  # so a lasting slowdown becomes the new normal
                return False
        self._rtts.append(rtt)
        self._samples.append((ticks, host_before_ns + rtt // 2))
        self._sample_rtts.append(rtt)
        self._refit()
        return True

    def _refit(self) -> None:
        ticks = np.array([s[0] for s in self._samples], dtype=np.int64)
        host = np.array([s[1] for s in self._samples], dtype=np.int64)
        # The host time of a latch is known to +-rtt/2: latches whose round trip was much
        # slower than the quickest in the window would drag the fit (and make the mapped
        # times step at a refit), so only the quick ones are fitted.
        rtts = np.array(self._sample_rtts, dtype=np.int64)
        quick = rtts <= 2 * int(rtts.min()) + 100_000
        if quick.sum() >= 1:
            ticks, host = ticks[quick], host[quick]
        t_ref, h_ref = int(ticks[-1]), int(host[-1])
        x = (ticks - t_ref).astype(np.float64)
        y = (host - h_ref).astype(np.float64)
        keep = np.ones(len(x), bool)
        slope = self.nominal_ns_per_tick
        icpt = float(np.median(y - slope * x))
        for _ in range(3):
            if keep.sum() >= 3 and np.ptp(x[keep]) > 0:
                slope, icpt = (float(v) for v in np.polyfit(x[keep], y[keep], 1))
            else:
                icpt = float(np.median(y[keep] - slope * x[keep]))
            resid = y - (slope * x + icpt)
            centre = float(np.median(resid[keep]))
            mad = float(np.median(np.abs(resid[keep] - centre)))
            new_keep = np.abs(resid - centre) <= max(5.0 * 1.4826 * mad, 20_000.0)
            if np.array_equal(new_keep, keep) or new_keep.sum() < 2:
                break
            keep = new_keep
        rms = float(np.sqrt(np.mean(resid[keep] ** 2))) if keep.any() else 0.0
        self.fit = ClockFit(t_ref, h_ref + round(icpt), slope, int(keep.sum()), rms)
        # the recent frames' bounds against the new fit (it may need less shift, or more)
        self.causal_shift_ns = 0
        for ticks_i, received_i in self._arrivals:
            self._tighten(ticks_i, received_i, count=False)

    def bound(self, ticks: int, received_ns: int) -> None:
        """A frame exposed at device time `ticks` was received at host `received_ns`: the
        map must not put its exposure later."""
        self._arrivals.append((ticks, received_ns))
        if self.fit is not None:
            self._tighten(ticks, received_ns, count=True)

    def _tighten(self, ticks: int, received_ns: int, *, count: bool) -> None:
        fit = self.fit
        assert fit is not None
        late_ns = fit.host_ref_ns + round((ticks - fit.ticks_ref) * fit.ns_per_tick) - received_ns
        if -late_ns >= self.causal_shift_ns:
            return
        # A latch is known to +-rtt/2: a fit much later than that (20 ms of play for a
        # device that latches a little after the write) is not the latches' error but a
        # bad timestamp, which must not drag every frame's time.
        if late_ns > max(self._sample_rtts, default=0) // 2 + 20_000_000:
            if count:
                self.implausible += 1
            return
        self.causal_shift_ns = -late_ns

    def to_host_ns(self, ticks: int) -> int | None:
        fit = self.fit
        if fit is None:
            return None
        return (fit.host_ref_ns + round((ticks - fit.ticks_ref) * fit.ns_per_tick)
                + self.causal_shift_ns)
