"""A live estimator that bootstraps beside the stream instead of holding it up.

A pair with no tyre motion known (the first of a run, the first after a camera gap or
after the tyre was lost) bootstraps it: SIFT of the tyre region, 30-50 ms on the rig's
two busy cores, several frame periods. Run in the frame's turn, it holds up every frame
behind it: each goes out late, and the backlog takes ~20 frames to drain (frames 20-70 ms
late at every start of the daemon). `BootstrapAside` runs that update on a thread of its
own instead; the frames that arrive meanwhile are answered at once, unmeasured
(`Reason.BOOTSTRAPPING`), and kept as partners for the pairs after it. The first frame
after the bootstrap is then measured with the motion the bootstrap found, paired with the
last frame kept (as after any update, the motion is scaled to that interval).

Live only: which frames are measured depends on how long the bootstrap took. A lossless
replay uses the estimator as it is (every frame measured: the same input, the same
output), and so does the offline analysis.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from rigd.measure.estimator import FrameFeatures, SlipEstimator
from rigd.measure.types import Reason, SlipSample

log = logging.getLogger(__name__)


class BootstrapAside:
    """`SlipEstimator`'s frame-order calls (`update`, `invalid`, `prepare_next`), with
    bootstrapping pairs run on a thread beside the stream. One caller thread (the ordered
    stage); the estimator is touched only by that thread or, while a bootstrap runs, only
    by the bootstrap's thread (`extract` is the estimator's own: pure, any thread)."""

    def __init__(self, estimator: SlipEstimator) -> None:
        self.estimator = estimator
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        #: the frames answered while the bootstrap runs: (features, t_ns, frame)
        self._kept: list[tuple[FrameFeatures, int, int]] = []
        #: frames answered unmeasured so far (Reason.BOOTSTRAPPING), and bootstraps run aside
        self.unmeasured = 0
        self.bootstraps = 0

    # -- what the ordered stage calls --------------------------------------------------
    def extract(self, image: Any) -> FrameFeatures:
        return self.estimator.extract(image)

    def update(self, features: FrameFeatures, t_ns: int, frame: int) -> SlipSample:
        if self.running:
            self._kept.append((features, t_ns, frame))
            return self._unmeasured(t_ns, frame)
        self._settle()
        if not self.estimator.bootstraps_next(t_ns):
            return self.estimator.update(features, t_ns, frame)
        self.bootstraps += 1
        self._error = None
        self._thread = threading.Thread(target=self._bootstrap, args=(features, t_ns, frame),
                                        name="measure-bootstrap", daemon=True)
        self._thread.start()
        return self._unmeasured(t_ns, frame)

    def invalid(self, t_ns: int, frame: int, reason: Reason) -> SlipSample:
        """As the estimator's: the next frame starts afresh (after the bootstrap ends)."""
        self.wait()
        return self.estimator.invalid(t_ns, frame, reason)

    def prepare_next(self) -> None:
        """The estimator's, unless a bootstrap is running (it owns the estimator then);
        the tyre SIFT of a bootstrap's first frame is left to the bootstrap's thread,
        not done here in the next frame's way."""
        if not self.running:
            self._settle()
            self.estimator.prepare_next(sift_ahead=False)

    @property
    def last_quality(self) -> dict[str, float]:
        return {} if self.running else self.estimator.last_quality

    @property
    def last_debug(self) -> Any:
        return None if self.running else self.estimator.last_debug

    # -- the bootstrap -----------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for a running bootstrap and take its result; False if it is still running."""
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                return False
        self._settle()
        return True

    def _bootstrap(self, features: FrameFeatures, t_ns: int, frame: int) -> None:
        try:
            # its sample already went out (unmeasured): the update is for the state it
            # leaves, the motions that predict the next pairs
            self.estimator.update(features, t_ns, frame)
        except BaseException as err:  # taken up by the caller's thread in _settle
            self._error = err

    def _settle(self) -> None:
        """After a bootstrap: the frames answered meanwhile become partners."""
        if self._thread is None:
            return
        self._thread = None
        kept, self._kept = self._kept, []
        err, self._error = self._error, None
        est = self.estimator
        if err is not None:
            # as a failed update in turn: logged, and the measurement starts afresh
            log.error("estimator update failed (a bootstrap): %s", err, exc_info=err)
            est.invalid(0, -1, Reason.INCONSISTENT)
            return
        for features, t_ns, frame in kept:
            est.remember(features, t_ns, frame)

    def _unmeasured(self, t_ns: int, frame: int) -> SlipSample:
        self.unmeasured += 1
        # (reads only the contact row, which the bootstrap may be moving: either is right)
        return self.estimator.unmeasured(t_ns, frame, Reason.BOOTSTRAPPING)


__all__ = ["BootstrapAside"]
