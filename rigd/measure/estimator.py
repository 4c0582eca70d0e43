"""The stateful measurement: all ten steps, frame by frame, in frame order.

`extract` is a pure function of one frame (the worker pool runs it in parallel): with a
calibration it undistorts the whole image; the SIFT tracker then detects keypoints over
the frame. The LK tracker detects only in the contact-patch region, which depends on the
contact row, so in `update` (a quarter of the frame: 1 ms instead of 3 ms). `update` must see the
frames in order: it keeps the contact point, the tyre seeds, the previous velocity lines
and surface motions, and a short history of frames for variable-interval pairing.

Every step of the paper (section 3) runs; where the default deviates, the paper's
variant stays selectable (MeasureConfig) and the reason is measured on the synthetic
scenes (tests/test_accuracy.py):

* tracking (step 2): LK by default, after warping frame t+k back by each surface's
  predicted motion (the tyre turns ~8 degrees per frame at 4 m/s, the road shears by
  its parallax: a translating LK window drifts otherwise). The first pair (no motion
  yet): the road's shear from phase correlation in strips, the tyre by SIFT (rotation
  invariant). `tracker="sift"` is the paper's tracker throughout.
* clustering (step 5) as the paper describes (local-centroid linkage by default, see
  clustering.py), then each surface's plane motion (a homography, RANSAC + least
  squares) fitted on its cluster and extended to every match it explains.
* contact (step 6): "dense" by default (contact.dense_contact: every pixel near the
  tyre's lower edge judged by the two motions), filtered by eq. 7; "midpoint" (paper),
  "boundary", "changepoint" remain. Cluster rows are ambiguous near the edge, where
  tracking windows straddle both surfaces, and a few pixels of contact row are a few
  slip points (ds/dR = (g_tyre v_road - g_road v_tyre) / v_road^2).
* velocities (steps 7, 8): each surface's motion evaluated at the contact point (x and
  y: camera yaw and roll make the road's speed depend on the column), as the
  instantaneous velocity of the motion's generator (motion.py); the tyre's speed is
  corrected by the residual motion of the rows just above the edge (a bulged sidewall
  is not a plane). The paper's parallax line and tyre mean / gradient line are always
  fitted (predictions, residuals, the gradient check); `velocity_method="line"` uses
  them for the slip.
* quality (step 10): the slip's standard error combines the velocities' errors (fit
  residuals and leverage at the contact point), the contact row's error times the slip's
  sensitivity to it, and for the line variant the lines' disagreement with the motions;
  a sample is valid only when that error is below `max_slip_sigma` and enough points
  support both motions.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import cv2
import numpy as np
import numpy.typing as npt

from rigd.measure import _motion_kernels, kernels
from rigd.measure.bootstrap import (
    TyreSift,
    road_shear_guess,
    sift_tyre,
    sift_tyre_matches,
    tyre_region,
)
from rigd.measure.clustering import Label, cluster
from rigd.measure.config import MeasureConfig
from rigd.measure.contact import ContactPoint, DenseContact, dense_contact
from rigd.measure.homography import fit_road_plane, transfer
from rigd.measure.linefit import LineFit
from rigd.measure.locate import MIN_CHORD_SHIFT_PX, LocatedContact, locate_contact
from rigd.measure.matches import Matches
from rigd.measure.motion import SurfaceMotion, fit_motion, recruit
from rigd.measure.outliers import vertical_inliers
from rigd.measure.quality import EdgeCorrectionFilter, contact_sigma, edge_correction
from rigd.measure.slip import interval_frames, slip_ratio, slip_sigma
from rigd.measure.tracker import CompensatedLk, FrameFeatures, make_tracker
from rigd.measure.types import Reason, SlipSample
from rigd.measure.undistort import Calibration, Undistorter
from rigd.measure.velocity import road_velocity, tyre_velocity
from rigd.measure.windows import keypoint_region, regions, select_keypoints

FloatArray = npt.NDArray[np.float64]


class CameraModel(Protocol):
    """What undistortion needs of a calibration (see rigd.measure.undistort); one with an
    `image_size` (width, height) refuses frames of another size."""

    @property
    def camera_matrix(self) -> npt.NDArray[np.float64]: ...

    @property
    def dist_coeffs(self) -> npt.NDArray[np.float64]: ...


@dataclass(frozen=True, slots=True)
class PairDebug:
    """Everything needed to draw the paper's Figure 3 for the last pair."""

    frame0: int
    frame1: int
    matches: Matches
    labels: npt.NDArray[np.int8]  # clustering.Label per match
    window_rows_px: tuple[float, float]
    road_rows_px: tuple[float, float]
    contact_y_px: float
    road_line: LineFit | None
    tyre_line: LineFit | None
    contact_x_px: float = math.nan
    dense: DenseContact | None = None  # the tyre's lower edge per column block


class _Detection:
    """A frame's keypoint detection on the auxiliary pool, started when the ordered stage
    has its own OpenCV work done (`start`; the caller's update then runs its Python steps
    beside it) and at the latest when its result is needed."""

    __slots__ = ("_job", "_run")

    def __init__(self, run: Callable[[], FrameFeatures]) -> None:
        self._run = run
        self._job: Future[FrameFeatures] | None = None

    def start(self) -> None:
        if self._job is None:
            self._job = _aux_pool().submit(self._run)

    def result(self) -> FrameFeatures:
        self.start()
        assert self._job is not None
        return self._job.result()


@dataclass(slots=True)
class _Past:
    features: FrameFeatures
    t_ns: int
    frame: int
    #: keypoints being detected for the frame's next pair (see SlipEstimator.update)
    pending: _Detection | None = None
    #: the frame's tyre-region SIFT, computed ahead for a pair that bootstraps
    #: (SlipEstimator.prepare_next)
    sift: TyreSift | None = None


_T = TypeVar("_T")
_AUX: ThreadPoolExecutor | None = None  # shared by every estimator of the process
_AUX_LOCK = threading.Lock()
_OVERLAP = True


class _InlineExecutor(Executor):
    """Runs what is submitted at once, on the submitting thread (overlap off)."""

    def submit(self, fn: Callable[..., _T], /, *args: Any, **kwargs: Any) -> Future[_T]:
        done: Future[_T] = Future()
        try:
            done.set_result(fn(*args, **kwargs))
        except BaseException as err:  # as a pool's future would hold it
            done.set_exception(err)
        return done


_INLINE = _InlineExecutor()


def set_step_overlap(enabled: bool) -> None:
    """Whether the ordered stage's OpenCV work that can overlap runs on two auxiliary
    threads (the default: less wall time per update while a core is free) or inline on
    the calling thread, in the same order and with the same results. On the simulated
    rig's two busy cores the threads cost more CPU than they save time (rigd.config
    PipelineConfig.measure_overlap), so the daemon's measurement process turns them off."""
    global _OVERLAP
    _OVERLAP = bool(enabled)


def _aux_pool() -> Executor:
    """Two threads for the ordered stage's OpenCV work that can overlap (OpenCV releases
    the GIL): the next pair's keypoint detection, the tyre's tracking beside the road's.
    With overlap off (`set_step_overlap`), an executor that runs it inline."""
    global _AUX
    if not _OVERLAP:
        return _INLINE
    with _AUX_LOCK:
        if _AUX is None:
            _AUX = ThreadPoolExecutor(max_workers=2, thread_name_prefix="measure-aux")
        return _AUX


@dataclass(slots=True)
class StepTimes:
    """Milliseconds spent in each step of the last `update` (and totals for benches)."""

    last_ms: dict[str, float] = field(default_factory=dict)
    total_ms: dict[str, float] = field(default_factory=dict)
    count: int = 0

    def add(self, name: str, t0: float) -> float:
        now = time.perf_counter()
        ms = (now - t0) * 1e3
        self.last_ms[name] = ms
        self.total_ms[name] = self.total_ms.get(name, 0.0) + ms
        return now


#: the least standard error a pair's slip is taken to have when the slip's rate is fitted
#: (the pairs' own figures at speed, 0.05-0.2 points, leave out what pairs share)
_SLIP_NOISE_FLOOR = 0.002
#: the pairs in the candidate lines of `_slip_lag`'s ICI rule, and its interval half-width
#: in standard errors (2 let a line through two pairs follow one 2 points off: seed 114)
_ICI_SIZES = (2, 3, 4, 6, 8, 12, 16, 20)
_MIN_IMAGE_PX = 32  # a frame smaller than this a side is not an image of the contact
_ICI_GAMMA = 2.5


def _slip_per_column_px(road: SurfaceMotion, tyre: SurfaceMotion, at_xy: tuple[float, float],
                        dt: float) -> float:
    """How much the slip measured at `at_xy` changes per pixel of contact column (a
    central difference over 10 px along the row); NaN where the road stands still."""
    x, y = at_xy

    def slip_at(xq: float) -> float:
        vr = road.velocity_at((xq, y), dt)[0]
        return tyre.velocity_at((xq, y), dt)[0] / vr - 1.0 if vr else math.nan

    return abs(slip_at(x + 5.0) - slip_at(x - 5.0)) / 10.0


# the road's mean image direction at the contact (`SlipEstimator._measure_row_rate_px_s`):
# averaged with this gain after the first 1/gain pairs (half a second at 100 Hz), used after
# this many
_ROAD_DIR_GAIN = 0.02
_ROAD_DIR_MIN_PAIRS = 10


#: the tyre's rows, in window half heights above the contact, while it is thin (see
#: SlipEstimator._tyre_height_px): seed 10 at 200 px a frame, 2 of 60 pairs valid with the
#: window's 70 px, 27 with 100, 43 with 130
_TALL_TYRE = 2.0
_TALL_BOOTSTRAP = 3.0  # the taller bootstrap region's height, in window heights (above)
#: a pair that locates nothing is followed by this many tries on the pairs right after it
_QUICK_LOCATE_RETRIES = 2
#: a chord found whose next this many pairs are none well measured is located again
_RELOCATE_AFTER_PAIRS = 20
_LOCKED = -1.0  # the slip of a locked wheel (SAE/ISO sign: RIG.md)


def _sift_tyre_prediction(m: Matches, frames: int, road_h: FloatArray | None = None
                          ) -> FloatArray | None:
    """The tyre's motion (3x3) that most of the bootstrap's SIFT matches agree on, as a
    rotation, scale and shift (four parameters: robust with a dozen matches, and enough
    to predict the tracking); None with fewer than six in agreement. Matches the road's
    first motion `road_h` explains are left out: the road seen beside the tyre in the
    region's rows would otherwise win the consensus with its shift (no turn)."""
    if road_h is not None and len(m):
        m = m.select(~_motion_kernels.inliers_of(road_h, m.p0, m.p1,
                                                 2.0 * math.sqrt(frames)))
    if len(m) < 6:
        return None
    a, inl = cv2.estimateAffinePartial2D(
        m.p0.reshape(-1, 1, 2), m.p1.reshape(-1, 1, 2), method=cv2.RANSAC,
        ransacReprojThreshold=2.0 * math.sqrt(frames), maxIters=500, confidence=0.99)
    if a is None or inl is None or int(inl.sum()) < 6:
        return None
    return np.vstack([np.asarray(a, np.float64), [0.0, 0.0, 1.0]])


def _weighted_slope(t: FloatArray, v: FloatArray, w: FloatArray
                    ) -> tuple[float, float, float] | None:
    """(slope, its standard error, the weighted centre of t) of the line through (t, v)
    weighted by w (1 / each value's variance); None where the times do not spread (a
    single point)."""
    sw = float(w.sum())
    t_bar = float(w @ t) / sw
    s_tt = float(w @ (t - t_bar) ** 2)
    if s_tt <= 0.0:
        return None
    return float(w @ ((t - t_bar) * (v - float(w @ v) / sw))) / s_tt, 1.0 / math.sqrt(s_tt), t_bar


def _concat(a: Matches, b: Matches) -> Matches:
    return Matches(np.concatenate([a.p0, b.p0]), np.concatenate([a.p1, b.p1]))


def _median_shift_px(h: FloatArray, p: FloatArray) -> float:
    """Median displacement (px) of the points p under H."""
    return float(np.median(np.linalg.norm(transfer(h, p) - p, axis=1)))


def _predicted_px(points: FloatArray, contact_y: float, road_h: FloatArray,
                  tyre_h: FloatArray) -> FloatArray:
    """Where each point (N, 2) of frame t goes in frame t+k by its surface's predicted
    motion: the tyre's above the contact row, the road's below (as the compensated
    tracking takes them)."""
    above = points[:, 1] < contact_y
    q = np.empty_like(points)
    q[above], q[~above] = transfer(tyre_h, points[above]), transfer(road_h, points[~above])
    return q


def _scaled(h: FloatArray, factor: float) -> FloatArray:
    """A homography's motion scaled to another interval: the matrix power H^f (the same
    motion continued for f times as long; a turning tyre's rotation grows with it),
    through the eigen-decomposition; first order (I + f (H - I)) if that fails."""
    hn = h / h[2, 2]
    if factor == 1.0:
        return np.asarray(hn)
    try:
        w, v = np.linalg.eig(hn)
        powered = (v * w.astype(np.complex128) ** factor) @ np.linalg.inv(v)
        if np.all(np.isfinite(powered)) and np.abs(powered.imag).max() < 1e-6:
            out = powered.real
            return np.asarray(out / out[2, 2])
    except np.linalg.LinAlgError:
        pass
    return np.asarray(np.eye(3) + factor * (hn - np.eye(3)))


class SlipEstimator:
    def __init__(self, config: MeasureConfig | None = None,
                 calibration: CameraModel | None = None, seed: int = 0) -> None:
        self.config = config or MeasureConfig()
        self.calibration = calibration
        self.tracker = make_tracker(self.config)
        #: LK tracking of frame t+k warped back by each surface's predicted motion
        self._compensates = self.config.compensate_motion and self.config.tracker == "lk"
        kernels.warm_up()  # compiled (or loaded) now, not on the first frame
        self._rng = np.random.default_rng(seed)
        self._history: deque[_Past] = deque(maxlen=self.config.max_interval_frames)
        self.contact: ContactPoint | None = None
        self._road_line: LineFit | None = None  # px/s against row
        self._tyre_line: LineFit | None = None
        self._tyre_seed: FloatArray = np.zeros((0, 3))  # features (vx, y, err) of seeds
        self._used_seed_px: FloatArray = np.zeros((0, 2))  # seeds may not seed again
        self._v_road_px_s: float | None = None  # last measured, even if not valid
        # previous pair's surface motions (road, tyre) and its interval in frames: they
        # predict the next pair's motion (motion-compensated tracking)
        # the last pair's surface motions and that pair's interval (s): scaled by time, so
        # a dropped frame (a longer interval) is predicted as well as a regular one
        self._motion_pred: tuple[SurfaceMotion, SurfaceMotion, float] | None = None
        self.contact_x_px: float | None = None  # eq. 7-filtered column of the contact
        self._initial_motion: tuple[FloatArray, FloatArray] | None = None  # no model yet
        self._pred_age = 0  # pairs since both surfaces' motions were last measured
        self._x_innovation_px = 0.0  # last new contact column minus the filtered one
        # (mid time ns, interval-mean slip, its standard error) of the last well-measured
        # pairs, and their slip's rates (mid ns, 1/s, its standard error): `_slip_lag`
        self._recent_slips: deque[tuple[int, float, float]] = deque(maxlen=20)
        self._slip_rates: deque[tuple[int, float, float]] = deque(maxlen=8)
        self._road_fb_rms_px = math.nan  # forward-backward error of the road's tracks
        #: the tyre was thin in a recent pair: its keypoints are taken higher up too
        #: (`_tyre_height_px`)
        self._tyre_tall = False
        self._edge = EdgeCorrectionFilter(self.config.edge_correction_gain)
        self._road_dir = 0.0  # the road's mean image direction (vy / vx) at the contact
        self._road_dir_updates = 0
        self._undistorter: Undistorter | None = None
        # this frame's keypoints being detected beside its update (see `update`)
        self._incoming: tuple[FrameFeatures, _Detection] | None = None
        self._sift: cv2.SIFT | None = None  # bootstraps the tyre's motion (LK tracker)
        # the contact located over the whole image (`locate_contact`) while no sample has
        # been valid: attempts left, the earliest frame time of the next
        c0 = self.config
        self._locate_left = c0.locate_attempts if c0.initial_contact_y_px is None else 0
        self._locate_next_ns: int | None = None
        #: the pair length (s) the next attempt takes, after one whose pair was too short
        #: (`LocatedContact.too_short`); None: the measured pair's own
        self._locate_pair_s: float | None = None
        self._locate_quick_left = _QUICK_LOCATE_RETRIES  # tries left on the next pair
        #: pairs since the last chord found, and whether one of them was well measured
        self._located_pairs, self._located_measured = 0, False
        self._locate_sift: cv2.SIFT | None = None
        self._ever_valid = False
        #: what `locate_contact` found (None: not located, or not tried)
        self.located: LocatedContact | None = None
        #: quality figures of the last measured pair (standard errors, residuals)
        self.last_quality: dict[str, float] = {}
        self.last_debug: PairDebug | None = None
        self.times = StepTimes()
        self.extract_ms_total = 0.0
        self.extracted = 0

    # -- per frame, parallel ---------------------------------------------------------------
    def extract(self, image: npt.NDArray[np.uint8]) -> FrameFeatures:
        t0 = time.perf_counter()
        if image.ndim not in (2, 3) or min(image.shape[:2], default=0) < _MIN_IMAGE_PX:
            # an empty or degenerate frame (a corrupt recording's 0 x 0 image): OpenCV's
            # own error would say less; callers count it as a BAD_FRAME
            raise ValueError(f"a {'x'.join(map(str, image.shape))} image: too small to "
                             f"measure (at least {_MIN_IMAGE_PX} px a side)")
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self.calibration is not None:
            # The whole image is undistorted (maps computed once): the surfaces' motions
            # are homographies only in undistorted coordinates, and the motion-compensated
            # tracking and the dense contact search warp images with them.
            if self._undistorter is None:
                # made for another size (another camera, binning), its lens would be wrong
                # here: the undistortion refuses every frame of another size (BAD_FRAME)
                h, w = image.shape[:2]
                size = getattr(self.calibration, "image_size", None)
                self._undistorter = Undistorter(Calibration(
                    np.asarray(self.calibration.camera_matrix, np.float64),
                    np.asarray(self.calibration.dist_coeffs, np.float64).ravel(),
                    (w, h) if size is None else (int(size[0]), int(size[1])), 0.0))
            image = self._undistorter.undistort(image)
        if self.tracker.detects_in_region:
            # keypoints later, in the region the frame's pair needs (`_keypoints`)
            empty = np.zeros((0, 2), np.float32)
            out = FrameFeatures(image, empty, empty.astype(np.float64))
        else:
            pts, f = self.tracker.detect(image)
            assert f is not None
            out = FrameFeatures(image, pts, pts.astype(np.float64), f.descriptors, f.region)
        self.extract_ms_total += (time.perf_counter() - t0) * 1e3
        self.extracted += 1
        return out

    def _undistort(self, pts: npt.NDArray[np.float32]) -> FloatArray:
        if self.calibration is None or pts.shape[0] == 0:
            return pts.astype(np.float64)
        k = np.asarray(self.calibration.camera_matrix, np.float64)
        d = np.asarray(self.calibration.dist_coeffs, np.float64)
        und = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), k, d, P=k)
        return np.asarray(und.reshape(-1, 2), np.float64)

    # -- in frame order -----------------------------------------------------------------------
    def invalid(self, t_ns: int, frame: int, reason: Reason) -> SlipSample:
        """A sample for a frame that could not be measured; the next frame starts afresh."""
        self._history.clear()
        return self.unmeasured(t_ns, frame, reason)

    def unmeasured(self, t_ns: int, frame: int, reason: Reason) -> SlipSample:
        """The sample of a frame not measured, for `reason`; the state is left as it is."""
        contact_y = self.contact.y_px if self.contact is not None else math.nan
        return SlipSample.unmeasured(t_ns, frame, reason, contact_y)

    def update(self, features: FrameFeatures, t_ns: int, frame: int) -> SlipSample:
        """The sample of the pair ending with this frame (steps 2-10)."""
        self._incoming = None
        if self._history and self._history[-1].features.image.shape != features.image.shape:
            # another image size (the camera's region or binning changed, a mixed folder):
            # nothing to pair with, and the tracking would mix the two; BAD_FRAME, the
            # next frame of its size starts afresh
            return self.invalid(t_ns, frame, Reason.BAD_FRAME)
        self._start_contact(features.image.shape[:2])
        if (self.tracker.detects_in_region and self.contact is not None
                and features.region is None):
            # This frame is the next pair's frame t. Its keypoints are detected around the
            # contact as it is now, beside this update (OpenCV releases the GIL) once its
            # tracking is done (the two cores track the tyre and the road meanwhile); the
            # contact moves at most `contact_max_step_px` in this update, well inside the
            # region's margin, so the next update finds them in place (else it detects
            # again). The region is a function of the state: the same keypoints as a
            # detection in the next update, whatever the timing.
            contact_y, tyre_h = self.contact.y_px, self._tyre_height_px()
            self._incoming = (features, _Detection(
                lambda: self._detect_around(features, contact_y, tyre_h)))
        try:
            sample = self._update(features, t_ns, frame)
            self._ever_valid = self._ever_valid or sample.valid
            self._located_pairs += 1
            return sample
        finally:
            self._start_incoming()  # if this update returned before tracking

    def _start_incoming(self) -> None:
        # With overlap off the detection waits for `prepare_next` (after this frame's
        # sample is out) or for the next update, whichever comes first.
        if self._incoming is not None and _OVERLAP:
            self._incoming[1].start()

    def prepare_next(self, *, sift_ahead: bool = True) -> None:
        """Work for the next pair that this update's sample does not need, done now,
        between frames (the daemon calls it once the sample is on its way): frame t's
        keypoints around the contact, and for a pair that will bootstrap (no tyre motion
        known) its tyre-region SIFT, the bulk of a bootstrap's cost (unless `sift_ahead`
        is false: a bootstrap run beside the stream does it there, off the frames' way).
        Both are functions of the frame and the state the update left, so the samples
        are the same whether, and whenever, this runs; what it leaves the next update
        does."""
        t0 = time.perf_counter()
        if self._incoming is not None:
            self._incoming[1].start()
        c = self.config
        if (sift_ahead and self._motion_pred is None and self._compensates
                and self.contact is not None and self._history
                and not self._may_locate_next()):  # (the region would move: in vain)
            past = self._history[-1]
            h, w = past.features.image.shape[:2]
            win, _, cols = regions(self.contact.y_px, (h, w), c)
            region = tyre_region((win[0], self.contact.y_px), cols, (h, w))
            if region is not None and (past.sift is None or past.sift.region != region):
                past.sift = sift_tyre(self._bootstrap_sift(), past.features.image, region)
        self.times.add("prepare", t0)

    def bootstraps_next(self, t_ns: int) -> bool:
        """Whether an update with a frame at `t_ns` would bootstrap the tyre's motion (no
        motion known to predict it: the tyre-region SIFT, several frame periods of work)
        rather than follow the motions it knows (a few ms) or start afresh (nothing); or
        would try to locate the contact (two whole frames' SIFT)."""
        if not self._history or self._beyond_last_frame(t_ns):
            return False
        return self._locate_due(t_ns) or (self._compensates and self._motion_pred is None)

    def remember(self, features: FrameFeatures, t_ns: int, frame: int) -> None:
        """A frame kept unmeasured, as a partner for the next pairs: its sample went out
        while a bootstrapping pair ran beside the stream (`rigd.measure.bootstrap_aside`).
        The motions the bootstrap found then predict the pair of the next frame with the
        last one remembered, as after any update (they are scaled to its interval)."""
        self._incoming = None
        self._start_contact(features.image.shape[:2])
        if self._history and self._beyond_last_frame(t_ns):
            self._history.clear()
        self._history.append(self._past(features, t_ns, frame))

    def _beyond_last_frame(self, t_ns: int) -> bool:
        """A frame at `t_ns` is too long after the last one kept to pair with it."""
        return (t_ns - self._history[-1].t_ns) * 1e-9 > self.config.max_pair_dt_s

    def _bootstrap_sift(self) -> cv2.SIFT:
        if self._sift is None:
            self._sift = cv2.SIFT_create(nfeatures=self.config.max_keypoints)
        return self._sift

    def _start_contact(self, image_hw: tuple[int, int]) -> None:
        if self.contact is None:
            c = self.config
            y0 = (c.initial_contact_y_px if c.initial_contact_y_px is not None
                  else image_hw[0] / 2)
            self.contact = ContactPoint(y0, c.contact_gain, c.contact_method,
                                        c.contact_max_step_px)

    def _past(self, features: FrameFeatures, t_ns: int, frame: int) -> _Past:
        incoming = self._incoming
        pending = incoming[1] if incoming is not None and incoming[0] is features else None
        return _Past(features, t_ns, frame, pending)

    def _detect_around(self, f: FrameFeatures, contact_y: float, tyre_height_px: float
                       ) -> FrameFeatures:
        h, w = f.image.shape[:2]
        # a margin: the contact moves a few pixels a frame, the frame may pair again
        region = keypoint_region(contact_y, (h, w), self.config, margin_px=12,
                                 tyre_height_px=tyre_height_px)
        # the tyre's own ranking ends a tracking window above the contact row: corners
        # whose window straddles the edge mix both surfaces' motions, and are ranked
        # with the road's as before
        split = contact_y - 0.5 * self.config.lk_window_px
        pts, _ = self.tracker.detect(f.image, region, split_y=split)
        return FrameFeatures(f.image, pts, pts.astype(np.float64), None, region)

    def _update(self, features: FrameFeatures, t_ns: int, frame: int) -> SlipSample:
        c = self.config
        times = self.times
        times.count += 1
        t = time.perf_counter()
        h_img, w_img = features.image.shape[:2]
        self._start_contact((h_img, w_img))
        contact = self.contact
        assert contact is not None

        # Partner frame: longer baselines at low speed (variable frequency sampling).
        while self._history and self._beyond_last_frame(t_ns):
            # Over a gap the surfaces' motions and the row's rate are stale (a wheel
            # brakes in 0.1 s): the next pair bootstraps them afresh, as at the start.
            # (Followed instead, seed 12 lost 4 pairs after a 0.28 s gap.)
            self._history.clear()
            self._history.append(self._past(features, t_ns, frame))
            self._forget_motion()
            contact.rate_px_s = None
            return self._sample(frame, t_ns, 0.0, Reason.FRAME_GAP)
        if not self._history:
            self._history.append(self._past(features, t_ns, frame))
            return self._sample(frame, t_ns, 0.0, Reason.STARTING)
        last = self._history[-1]
        frame_dt = (t_ns - last.t_ns) * 1e-9
        k = interval_frames(self._v_road_px_s, frame_dt, min_displacement_px=c.min_displacement_px,
                            max_frames=c.max_interval_frames)
        k = min(k, len(self._history))
        past = self._history[-k]
        while (t_ns - past.t_ns) * 1e-9 > c.max_pair_dt_s and k > 1:
            k -= 1
            past = self._history[-k]
        self._history.append(self._past(features, t_ns, frame))
        dt = (t_ns - past.t_ns) * 1e-9
        if dt <= 0:
            return self._sample(frame, t_ns, dt, Reason.FRAME_GAP)
        if self._locate_due(t_ns):
            self._locate(self._locate_partner(past, t_ns), features.image, t_ns)
            t = times.add("locate", t)
        r = contact.predict(past.t_ns)  # the row at frame t, where the dense search looks
        f0, f1 = self._keypoints(past, r), features

        # the previous pair's motions continued over this interval (both surfaces move
        # steadily over a few frames): they seed the tracking and the motion fits
        predicted: tuple[FloatArray, FloatArray] | None = None
        if self._motion_pred is not None:
            pred_road, pred_tyre, dt_prev = self._motion_pred
            predicted = (_scaled(pred_road.H, dt / dt_prev), _scaled(pred_tyre.H, dt / dt_prev))
        compensate = self._compensates

        # Step 2: keypoints of frame t in the window and the road region, matched in t+k.
        hh = c.window_half_height_px
        p = f0.points
        lands = None
        if compensate and predicted is not None:
            # a point predicted out of the image cannot be tracked (CompensatedLk refuses it)
            q = _predicted_px(p, r, *predicted)
            lands = (q[:, 0] >= 0) & (q[:, 0] < w_img) & (q[:, 1] >= 0) & (q[:, 1] < h_img)
        win_sel = select_keypoints(p, r, (h_img, w_img), c, lands=lands,
                                   tyre_height_px=self._tyre_height_px())
        win, road = win_sel.window_rows_px, win_sel.road_rows_px
        (x_lo, x_hi), select = win_sel.cols_px, win_sel.select
        self._initial_motion = None
        guess = self._predict_displacement(f0, f1, p[select], dt, r, road)
        max_dy = c.max_dy_px * k + c.max_dy_ratio * (
            float(np.max(np.abs(guess[:, 0]))) if guess is not None and guess.size else w_img / 4)
        if compensate and predicted is not None:
            m = self._track_compensated(f0, f1, select, r, *predicted)
        elif compensate and self._initial_motion is not None:
            # No tyre motion known yet: the road from its parallax shear, the tyre (which
            # may turn by tens of degrees per frame at speed) by SIFT, which is invariant
            # to the rotation; from the next pair on both are tracked compensated.
            # SIFT's matches are few on a weakly textured tyre; the motion they agree on
            # (if any) predicts the compensated tracking of all the tyre's corners.
            sift_m = sift_tyre_matches(self._bootstrap_sift(), f0.image, f1.image,
                                       (win[0], r), (x_lo, x_hi), max_dy, c.sift_ratio,
                                       first=past.sift)
            road_h0 = self._initial_motion[0]
            tyre_prediction = _sift_tyre_prediction(sift_m, k, road_h0)
            if tyre_prediction is None:
                # Too few agree in the window's rows (a plain or blurred sidewall near the
                # tread, turning 30 degrees a frame at speed): the sidewall higher up, to
                # three window heights above the contact (its lettering, the rim, which
                # turn with it), gives SIFT more to match; only here: it costs ~3x more.
                top = max(0.0, r - _TALL_BOOTSTRAP * hh)
                tall = sift_tyre_matches(self._bootstrap_sift(), f0.image, f1.image,
                                         (top, r), (x_lo, x_hi), max_dy, c.sift_ratio)
                tall_prediction = _sift_tyre_prediction(tall, k, road_h0)
                if tall_prediction is not None:
                    # the prediction from all of them; into the measurement only those in
                    # the window's rows (higher up, the rim is another plane)
                    tyre_prediction = tall_prediction
                    sift_m = tall.select(tall.p0[:, 1] >= win[0])
            # The first motions are coarse (a shear from phase correlation, SIFT's few
            # matches): their residuals at speed are beyond one level's reach, so the
            # warped frame is tracked with the plain tracker's pyramid.
            m = self._track_compensated(f0, f1, select, r, self._initial_motion[0],
                                        tyre_prediction, levels=c.lk_levels)
            m = _concat(m, sift_m)
        else:
            track = self.tracker.match(f0, f1, select, guess, max_dy)
            m = Matches(f0.points[track.index0], track.p1_raw.astype(np.float64))
        t = times.add("track", t)
        self._start_incoming()
        if len(m) < c.min_matches:
            return self._sample(frame, t_ns, dt, Reason.TOO_FEW_MATCHES, n_outlier=len(m))

        # Step 3: vertical outliers.
        expected_dy = None
        if compensate and predicted is not None and self._turns_steeply(predicted[1], r, w_img):
            expected_dy = _predicted_px(m.p0, r, *predicted)[:, 1] - m.p0[:, 1]
        keep = vertical_inliers(m, max_dy_px=c.max_dy_px, max_dy_ratio=c.max_dy_ratio, frames=k,
                                expected_dy_px=expected_dy)
        n_vertical = int((~keep).sum())
        m = m.select(keep)
        if len(m) < c.min_matches:
            return self._sample(frame, t_ns, dt, Reason.TOO_FEW_MATCHES, n_outlier=n_vertical)

        # Step 4: road-plane homography from the road-only region.
        y_mid = 0.5 * (m.p0[:, 1] + m.p1[:, 1])
        in_road = (m.p0[:, 1] >= road[0]) & (m.p0[:, 1] < road[1])
        plane = fit_road_plane(m, in_road, ransac_px=c.homography_ransac_px * math.sqrt(k),
                               guess=None if predicted is None else predicted[0])
        t = times.add("homography", t)
        if plane is None:
            return self._sample(frame, t_ns, dt, Reason.NO_ROAD_PLANE, n_outlier=len(m))

        # Step 5: clustering on (velocity, row, homography error).
        vx = m.d[:, 0] / dt
        err = np.minimum(plane.errors_px, c.error_clip_px)
        feats = np.column_stack([vx, y_mid, err])
        seed_err = c.road_seed_error_px * math.sqrt(k)
        road_seed = err < seed_err
        if contact.updates:
            road_seed &= y_mid > r
        tyre_seed = self._tyre_seed if self._tyre_seed.shape[0] else self._initial_tyre_seed(
            m, feats, road_seed, seed_err)
        clusters = cluster(feats, road_seed, tyre_seed, threshold=c.cluster_threshold,
                           linkage_k=c.cluster_linkage_k)
        tyre_mask = clusters.mask(Label.TYRE)
        road_mask = clusters.mask(Label.ROAD)
        t = times.add("cluster", t)

        # Surface motions (homographies of the road plane and the sidewall plane) from
        # the clusters; they feed the dense contact search, the velocities and the next
        # pair's motion-compensated tracking.
        thr = c.motion_ransac_px * math.sqrt(k)
        road_guess, tyre_guess = predicted if predicted is not None else (None, None)
        # The road's motion from its cluster's points below the contact row: near the
        # contact the tyre moves almost like the road, and at a low slip the road's cluster
        # can grow into it there; below the row every point is road (beside the tyre,
        # road seen above the row adds little to a plane fitted over the rows below).
        road_fit = road_mask & (m.p0[:, 1] > r)
        if road_fit.sum() < c.min_road:
            road_fit = road_mask
        road_motion = fit_motion(m.p0[road_fit], m.p1[road_fit], threshold_px=thr,
                                 min_points=c.min_road, guess=road_guess)
        tyre_motion = fit_motion(m.p0[tyre_mask], m.p1[tyre_mask], threshold_px=thr,
                                 min_points=c.min_tyre, guess=tyre_guess)
        # A "tyre" that moves like the road is road: its cluster grew from seeds on the
        # road (a wheel slowing faster than the prediction followed, say), and measuring
        # with it would report no slip, with confidence.
        tyre_is_road = self._moves_like_road(tyre_motion, road_motion)
        if tyre_motion is None or tyre_motion.n < c.min_motion_inliers or tyre_is_road:
            # The tyre cluster is thin (its seeds were lost, or the road's cluster took the
            # tyre's points at a similar speed) or is road: the dominant plane motion of
            # the matches above the contact row that the road's motion does not explain.
            not_road = ~road_mask
            if road_motion is not None:
                # every match the road's motion explains, not just those it was fitted
                # to: the road seen beside the tyre, above the contact row, is road too
                # (taken for the tyre, it moves like the road: seed 64 started 3 px low
                # lost its first 57 pairs so, at zero slip)
                not_road = ~_motion_kernels.inliers_of(road_motion.H, m.p0, m.p1, thr)
            cand = not_road & (m.p0[:, 1] < r - 0.5 * c.lk_window_px)
            alt = fit_motion(m.p0[cand], m.p1[cand], threshold_px=thr, min_points=c.min_tyre)
            if (alt is not None and not self._moves_like_road(alt, road_motion)
                    and (tyre_motion is None or tyre_is_road or alt.n > tyre_motion.n)):
                tyre_motion, tyre_is_road = alt, False
        self._note_tyre_thickness(tyre_motion, r)
        if not tyre_is_road and self._stands_still_suddenly(
                tyre_motion, road_motion, None if predicted is None else predicted[1]):
            # A "tyre" that stands still in the image while the road moves, where the
            # previous pair's tyre did not (or there was none): features fixed to the
            # camera (a shadow, a reflection) taken for a locked wheel. A wheel locks
            # over several pairs, which the prediction follows.
            tyre_is_road = True
        if tyre_is_road:
            # The tyre is not found: its state goes, so that the next pair bootstraps
            # its motion afresh (SIFT on the tyre region) instead of following the road.
            self._forget_motion()
            return self._sample(frame, t_ns, dt, Reason.TOO_FEW_TYRE,
                                n_road=road_motion.n if road_motion is not None else 0,
                                n_outlier=len(m) - (road_motion.n if road_motion else 0))
        dense: DenseContact | None = None
        x_sigma_floor = 0.0  # px: the contact column's error when it was not measured

        # Step 6: contact point (eq. 7).
        if c.contact_method == "dense":
            if road_motion is not None and tyre_motion is not None:
                rows_band = (r - 0.5 * hh, r + 0.5 * hh)
                dense = dense_contact(f0.image, f1.image, road_motion.H, tyre_motion.H,
                                      rows=rows_band, cols=(x_lo, x_hi),
                                      block_px=c.dense_block_px,
                                      chord_tol_px=c.dense_chord_tol_px)
                if dense is not None:
                    # Matches whose tracking window straddles the tyre's edge mix both
                    # surfaces' motions: refit both models without them.
                    road_motion, tyre_motion = self._refit_off_edge(
                        m, road_mask, tyre_mask, dense, road_motion, tyre_motion, thr)
            x_new, y_new = (math.nan, math.nan) if dense is None else (dense.x_px, dense.y_px)
            if dense is not None and road_motion is not None and tyre_motion is not None:
                below_hub = self._below_hub(road_motion, tyre_motion, dense, dt)
                if below_hub is not None:
                    x_new, y_new = below_hub
                else:
                    # No root near the chord: the contact's column is somewhere beyond the
                    # span searched (or does not matter: a locked wheel); its error is at
                    # least that span, and the slip's change along the row says how much
                    # that matters (sigma_x below).
                    x_sigma_floor = self._chord_span_px(dense)
            contact.apply(None if dense is None else y_new)
            if dense is not None:
                x_prev = self.contact_x_px if self.contact_x_px is not None else x_new
                self._x_innovation_px = x_new - x_prev
                self.contact_x_px = x_prev + c.contact_gain * (x_new - x_prev)
        else:
            # Road seen beside the tyre (above the contact row) would bias it: only the
            # road points in the columns the tyre points occupy count.
            in_win = (y_mid >= win[0]) & (y_mid < win[1])
            if tyre_mask.sum() >= 3:
                tx = m.p0[tyre_mask, 0]
                lo, hi = np.percentile(tx, [10, 90])
                in_win &= (m.p0[:, 0] >= lo) & (m.p0[:, 0] <= hi)
                self.contact_x_px = float(np.median(tx))
            profile_pts = in_win & (tyre_mask | road_mask)
            contact.update(y_mid[tyre_mask & in_win], y_mid[road_mask & in_win],
                           profile=(y_mid[profile_pts], vx[profile_pts]))
        r_new = contact.y_px
        t = times.add("contact", t)

        r_mid = r_new  # the contact row at the pair's middle (moved below if measured)
        # Steps 7, 8: velocities at the contact point (the paper's lines always: they also
        # predict the next pair's displacements and give the fit residuals).
        floor = c.line_ransac_min_px_s
        road_v = road_velocity(y_mid[road_mask], vx[road_mask], r_new, rel_tol=c.line_ransac_rel,
                               floor_px_s=floor, iterations=c.line_ransac_iterations,
                               rng=self._rng, previous=self._road_line, min_points=c.min_road)
        tyre_v = tyre_velocity(y_mid[tyre_mask], vx[tyre_mask], r_new, rel_tol=c.line_ransac_rel,
                               floor_px_s=floor, iterations=c.line_ransac_iterations,
                               rng=self._rng, previous=self._tyre_line, min_points=c.min_tyre,
                               gradient_t_min=c.gradient_t_min)
        t = times.add("velocity", t)
        self._remember_tyre_seeds(m, feats, tyre_mask, clusters.n_joined_tyre)
        if road_v is not None:
            self._road_line = road_v.line
            self._v_road_px_s = road_v.v_px_s
        if tyre_v is not None:
            self._tyre_line = tyre_v.line
        self._remember_motion(road_motion, tyre_motion, dt)
        x_c = self.contact_x_px if self.contact_x_px is not None else 0.5 * (x_lo + x_hi)
        self.last_debug = PairDebug(past.frame, frame, m, clusters.labels, win, road, r_new,
                                    self._road_line, self._tyre_line, x_c, dense)
        n_tyre, n_road = int(tyre_mask.sum()), int(road_mask.sum())
        if c.velocity_method == "homography":
            # the points the velocities rest on: the motions' inliers (clusters refined)
            n_tyre = tyre_motion.n if tyre_motion is not None else 0
            n_road = road_motion.n if road_motion is not None else 0
        n_out = len(m) - n_tyre - n_road + n_vertical
        counts = {"n_tyre": n_tyre, "n_road": n_road, "n_outlier": n_out}
        if road_v is None or (c.velocity_method == "homography" and road_motion is None):
            reason = Reason.TOO_FEW_ROAD if n_road < c.min_road else Reason.ROAD_FIT_FAILED
            return self._sample(frame, t_ns, dt, reason, **counts)
        # The tyre's speed: its plane motion (homography, the default) or its line. With the
        # motion, a tyre line that failed (its cluster thin, or not straight in the row)
        # does not matter: the motion's inliers are the tyre points, and its fit is what
        # the quality figures below judge.
        if (tyre_motion is None if c.velocity_method == "homography" else tyre_v is None):
            return self._sample(frame, t_ns, dt, Reason.TOO_FEW_TYRE, **counts,
                                v_road=road_v.v_px_s, road_rms=road_v.rms_px_s)
        v_road, se_road = road_v.v_px_s, road_v.se_px_s
        edge_fraction = 0.0  # the edge rows' correction of the tyre speed, relative
        v_tyre, se_tyre = (tyre_v.v_px_s, tyre_v.se_px_s) if tyre_v else (math.nan, math.inf)
        if c.velocity_method == "homography":
            assert road_motion is not None and tyre_motion is not None
            # The velocities are the interval's means: taken at the contact row of its
            # middle. The dense search found frame t's; the road's image motion across the
            # contact line says how fast the row moves (the bounce: several px per frame).
            r_next = r_new  # the contact row in frame t+k
            if dense is not None:
                rate = self._measure_row_rate_px_s(road_motion.velocity_at((x_c, r_new), dt),
                                                   dt)
                contact.rate_px_s = rate
                if rate is not None:
                    r_mid = r_new + 0.5 * dt * rate
                    r_next = r_new + dt * rate
            at = (x_c, r_mid)
            v_road = road_motion.velocity_at(at, dt)[0]
            se_road = road_motion.displacement_se_px(at) / dt
            v_tyre = tyre_motion.velocity_at(at, dt)[0]
            se_tyre = tyre_motion.displacement_se_px(at) / dt
            if dense is not None and c.edge_rows_px > 0:
                corr = edge_correction(f0.image, f1.image, tyre_motion, dense, r_new, -1,
                                       block_px=c.dense_block_px,
                                       edge_rows_px=c.edge_rows_px,
                                       r_next=r_next)
                if corr is not None and abs(v_tyre) * dt >= c.low_speed_px:
                    # (slower: no fraction worth the name) One pair's
                    # fraction is clipped to 1.5x the largest believed: a wild profile
                    # moves the average little, a real large correction still flags.
                    lim = 1.5 * c.max_edge_correction
                    self._edge.update(min(max(corr[0] / dt / v_tyre, -lim), lim),
                                      corr[1] / dt / abs(v_tyre))
                if self._edge.fraction is not None:
                    # the tyre's speed from its homography, times the averaged correction
                    edge_fraction = abs(self._edge.fraction * v_tyre) / max(
                        abs(v_road), abs(v_tyre), 1e-9)
                    se_tyre = math.hypot(se_tyre, self._edge.se * abs(v_tyre))
                    v_tyre *= 1.0 + self._edge.fraction

        # Steps 9, 10: slip and its quality.
        slip = slip_ratio(v_tyre, v_road)
        sigma_v = slip_sigma(v_tyre, se_tyre, v_road, se_road)
        if c.velocity_method == "line" and v_road != 0.0:
            # The lines ignore the column (camera yaw and roll) and the sidewall's shape:
            # their disagreement with the surfaces' motions at the contact point is a
            # measured model error, part of the sample's uncertainty.
            at = (x_c, r_new)
            if road_motion is not None:
                d_road = v_road - road_motion.displacement_at(at)[0] / dt
                sigma_v = math.hypot(sigma_v, v_tyre * d_road / v_road**2)
            if tyre_motion is not None:
                d_tyre = v_tyre - tyre_motion.displacement_at(at)[0] / dt
                sigma_v = math.hypot(sigma_v, d_tyre / v_road)
            else:
                sigma_v = math.inf
        sigma_r, sens = contact_sigma(road_motion, tyre_motion, dense, x_c, r_mid, dt, v_tyre,
                                      v_road, contact_gain=c.contact_gain,
                                      last_innovation_px=contact.last_innovation_px)
        if dense is None and c.contact_method != "dense":
            # The clusters' contact: somewhere between the lowest tyre point and the highest
            # road point below it in the tyre's columns (uniform: gap / sqrt(12)), plus the
            # part of the innovation the filter has not followed.
            ty = y_mid[tyre_mask]
            rd = y_mid[road_mask]
            tx = m.p0[tyre_mask, 0]
            if ty.size and rd.size:
                lo, hi = np.percentile(tx, [10, 90])
                rx = m.p0[road_mask, 0]
                below = rd[(rx >= lo) & (rx <= hi) & (rd > float(ty.max()) - 1e-9)]
                gap = float(below.min() - ty.max()) if below.size else math.inf
            else:
                gap = math.inf
            lag = (1.0 - c.contact_gain) * abs(contact.last_innovation_px)
            sigma_r = math.hypot(max(gap, 1.0) / math.sqrt(12.0), lag)
            sens = (abs(tyre_v.line.slope * v_road - road_v.line.slope * v_tyre) / v_road**2
                    if tyre_v is not None else math.inf)
        sigma = math.hypot(sigma_v, sens * sigma_r)
        with_motions = road_motion is not None and tyre_motion is not None
        if with_motions and c.velocity_method == "homography":
            assert road_motion is not None and tyre_motion is not None
            # The column matters too (yaw, roll): its error, the part of its innovation
            # not yet followed (at least a pixel), times the slip's change along the row.
            sens_x = _slip_per_column_px(road_motion, tyre_motion, (x_c, r_mid), dt)
            sigma_x = max(1.0, (1.0 - c.contact_gain) * abs(self._x_innovation_px),
                          x_sigma_floor)
            sigma = math.hypot(sigma, sens_x * sigma_x) if math.isfinite(sens_x) else math.inf
        # The pair's slip is its interval's mean, the slip half an interval before the
        # later frame it is sent for: while the slip changes (a wheel locking fast, long
        # pairs at low speed) it is behind by the change over that half interval, an
        # error no residual shows. Carried forward by the slip's rate over the last pairs
        # (`_slip_lag`), whose uncertainty joins the sample's. (The rate from pairs whose
        # own measurement was good only: a flagged pair's slip may be far off.)
        t_mid_ns, mean_slip, mean_sigma = t_ns - round(0.5 * dt * 1e9), slip, sigma
        lag, sigma_lag, rate_entry = self._slip_lag(t_mid_ns, slip, sigma, dt)
        if mean_slip + lag < _LOCKED and lag < 0.0:
            # Not carried past the lock: a falling slip stops there, where the wheel stops
            # turning (it turns backwards later, slowly, through the differential), and
            # the rate of the fall says nothing of beyond; a mean already past it (noise,
            # or the slow backwards turn) is not carried further. Carried on, lock-ups sent
            # samples 4.8-5.4 points below it valid: 70-80 ms pairs at 0.39 m/s (seed 26
            # at 2 px a frame, falling 1.2 a second), 30 ms pairs at 0.8 m/s locking in
            # 0.15 s.
            lag = min(0.0, _LOCKED - mean_slip)
        slip += lag
        sigma = math.hypot(sigma, sigma_lag)
        self.last_quality = {"sigma_slip": sigma, "sigma_velocity": sigma_v, "slip_lag": lag,
                             "sigma_slip_lag": sigma_lag,
                             "sigma_contact_px": sigma_r, "slip_per_px": sens,
                             "innovation_px": contact.last_innovation_px,
                             "tyre_motion_rms_px": tyre_motion.rms_px if tyre_motion else math.nan,
                             "road_motion_rms_px": road_motion.rms_px if road_motion else math.nan,
                             "road_fb_rms_px": self._road_fb_rms_px,
                             "edge_correction": edge_fraction}
        reason = Reason.OK
        if edge_fraction > c.max_edge_correction:
            reason = Reason.INCONSISTENT  # the tyre's motion does not describe its edge
        elif abs(v_road) * dt < c.low_speed_px:
            reason = Reason.LOW_SPEED
        elif c.contact_method == "dense" and dense is None:
            reason = Reason.INCONSISTENT  # the contact row was not measured in this pair
        elif n_road < c.min_road or (road_motion is not None
                                     and road_motion.n < c.min_motion_inliers):
            reason = Reason.TOO_FEW_ROAD
        elif n_tyre < c.min_tyre or (tyre_motion is not None
                                     and tyre_motion.n < c.min_motion_inliers):
            reason = Reason.TOO_FEW_TYRE
        elif (not (c.slip_range[0] <= mean_slip <= c.slip_range[1])
              or not mean_sigma <= c.max_slip_sigma):
            reason = Reason.INCONSISTENT
        elif (abs(contact.last_innovation_px) > c.contact_max_innovation_px
              and not sens * abs(contact.last_innovation_px) <= c.max_slip_sigma):
            # The contact point is not where the data says, and that matters: at the row
            # the data says, the slip would differ by more than the limit. (A locked
            # wheel's slip is -1 on every row; its contact, where a still tyre meets a
            # moving road, is hard to pin down and need not be.)
            reason = Reason.INCONSISTENT
        if reason is Reason.OK:
            self._located_measured = True
            # the pair's own measurement is good: its mean slip enters the slip's rate,
            # though carrying it to the later frame may be too uncertain to send it valid
            # (left out, a fast-turning slip would be followed by stale rates)
            self._recent_slips.append((t_mid_ns, mean_slip, mean_sigma))
            if rate_entry is not None:
                self._slip_rates.append(rate_entry)
            if not math.isfinite(sigma_lag) or abs(lag) > c.max_slip_carry:
                # the rate unknown, or too much of the sample a forecast (a rate of 6 a
                # second, carried 15 ms past a release's end: 5.5 points off, valid)
                reason = Reason.RATE_UNKNOWN
            elif (not (c.slip_range[0] <= slip <= c.slip_range[1])
                  or not sigma <= c.max_slip_sigma):
                reason = Reason.INCONSISTENT
        times.add("slip", t)
        return self._sample(frame, t_ns, dt, reason, slip=slip, v_tyre=v_tyre,
                            v_road=v_road, road_rms=road_v.rms_px_s,
                            tyre_rms=tyre_v.rms_px_s if tyre_v else math.nan,
                            gradient=tyre_v.gradient_px_s_per_px if tyre_v else math.nan,
                            **counts)

    # -- helpers ---------------------------------------------------------------------------------
    def _turns_steeply(self, tyre_h: FloatArray, contact_y: float, width_px: int) -> bool:
        """Whether the tyre's predicted motion leaves the contact at more than half the
        vertical outliers' cone to the horizontal (a sidewall turning by an angle per pair
        moves there at half that angle: ~15 degrees at speed through a long lens, turning
        ~30 a frame). Then step 3 judges each match against its surface's predicted motion:
        about the horizontal, the cone left out the contact's neighbours (seed 21 at 200 px
        a frame: 40 % of the matches, TOO_FEW_TYRE for two pairs in three). Below that it
        keeps the cone about the horizontal, which holds the tyre's matches near the hub's
        vertical, where one plane's motion fits the sidewall best (judged against the
        prediction there too, slow scenes lost 5-12 % of their valid samples)."""
        x_c = self.contact_x_px if self.contact_x_px is not None else 0.5 * width_px
        at = np.array([[x_c, contact_y]])
        step = transfer(tyre_h, at)[0] - at[0]
        return bool(abs(step[1]) > 0.5 * self.config.max_dy_ratio * abs(step[0]))

    def _locating(self) -> bool:
        """Whether pairs still try to locate the contact (none valid yet, tries left)."""
        return self._locate_left > 0 and not self._ever_valid

    def _chord_failed(self, pairs: int) -> bool:
        """Whether the chord in use has had `pairs` pairs since it was found, at least
        `_RELOCATE_AFTER_PAIRS`, none of them well measured."""
        return not self._located_measured and pairs >= _RELOCATE_AFTER_PAIRS

    def _may_locate_next(self) -> bool:
        """Whether the next pair may try to locate the contact (and move the windows)."""
        return self._locating() and (self.located is None
                                     or self._chord_failed(self._located_pairs + 1))

    def _locate_due(self, t_ns: int) -> bool:
        """Whether the pair ending with a frame at `t_ns` tries to locate the contact: none
        found yet, at the time set after the last try; or the chord found has failed."""
        if not self._locating():
            return False
        if self.located is not None:
            return self._chord_failed(self._located_pairs)
        return self._locate_next_ns is None or t_ns >= self._locate_next_ns

    def _locate_partner(self, past: _Past, t_ns: int) -> _Past:
        """The earlier frame of a locating pair: the measured pair's, or after a pair too
        short (`_locate_pair_s`) the newest kept frame at least that much older (the
        oldest within `max_pair_dt_s` if none is)."""
        if self._locate_pair_s is None:
            return past
        older = [p for p in list(self._history)[:-1]
                 if (t_ns - p.t_ns) * 1e-9 <= self.config.max_pair_dt_s]
        if not older:
            return past
        long_enough = [p for p in older if (t_ns - p.t_ns) * 1e-9 >= self._locate_pair_s]
        return long_enough[-1] if long_enough else older[0]

    def _locate(self, past: _Past, img1: npt.NDArray[np.uint8], t_ns: int) -> None:
        """One attempt to find the contact over the whole image; if found, the windows
        move to its row. (Not to its column: the chord's centre is tens of px from the
        point below the hub, and a window centred off the image's middle took in the road
        beside the tyre: seeds 35 and 45 lost 17 % of their valid samples.)"""
        c = self.config
        self._locate_left -= 1
        self._locate_next_ns = t_ns + round(c.locate_retry_s * 1e9)
        if self._locate_sift is None:
            # the whole image's keypoints (the tyre's are few among the road's)
            self._locate_sift = cv2.SIFT_create(nfeatures=2 * c.max_keypoints)
        found = locate_contact(past.features.image, img1, self._locate_sift,
                               ratio=max(c.sift_ratio, 0.8), max_dy_ratio=c.max_dy_ratio)
        if found is None:
            # One pair finding nothing says little about the next: the next pairs try at
            # once, _QUICK_LOCATE_RETRIES times in a row, before the tries space out (of
            # the first four pairs of 60 drawn and 30 pitched-down scenes, 5 found
            # nothing, each followed by one that did; seed 22 pitched 8 degrees down lost
            # its first 0.5 s to one)
            if self._locate_quick_left > 0:
                self._locate_quick_left -= 1
                self._locate_next_ns = t_ns
            self._located_pairs = 0  # a chord in use: its next pairs have their chance
            return
        if found.too_short:
            # Slow (2 px a frame): the chord is noise. Try a pair long enough for the
            # road's shift there (frames kept within max_pair_dt_s), as soon as the frames
            # kept reach back that far; the shift seen here is the road's at this chord
            # (one found too high underrates it: the longest pair then).
            pair_s = (t_ns - past.t_ns) * 1e-9
            want_s = pair_s * MIN_CHORD_SHIFT_PX / max(found.road_shift_px, 1e-3)
            self._locate_pair_s = min(1.05 * want_s, c.max_pair_dt_s)
            kept = self._history
            period_s = (kept[-1].t_ns - kept[0].t_ns) * 1e-9 / max(len(kept) - 1, 1)
            reach_s = min(self._locate_pair_s, (c.max_interval_frames - 1) * period_s)
            self._locate_next_ns = min(self._locate_next_ns,
                                       kept[0].t_ns + round(reach_s * 1e9))
            return
        # Not final: if none of the next _RELOCATE_AFTER_PAIRS pairs is well measured
        # (and no sample valid), the contact is located again, and so on while tries are
        # left (2 of those 360 pairs put the chord 49 and 100 px below the contact, with
        # as few column blocks as believed; the windows there see only road). Counted in
        # pairs, not time: live, under load, few pairs are measured at the start, and a
        # right chord must not be tried again before its pairs had their chance.
        self._locate_quick_left = _QUICK_LOCATE_RETRIES
        self._located_pairs, self._located_measured = 0, False
        self.located = found
        assert self.contact is not None
        self.contact.relocate(found.y_px)

    def _keypoints(self, past: _Past, contact_y: float) -> FrameFeatures:
        """Frame t's features with keypoints covering the regions around `contact_y`
        (detected now if the tracker detects by region and they do not yet; kept with the
        frame, so a frame paired twice is searched once unless the contact moved far)."""
        t0 = time.perf_counter()
        if past.pending is not None:
            past.features, past.pending = past.pending.result(), None
        f = past.features
        h, w = f.image.shape[:2]
        tyre_h = self._tyre_height_px()
        need = keypoint_region(contact_y, (h, w), self.config, tyre_height_px=tyre_h)
        if not f.covers(need) and self.tracker.detects_in_region:
            f = past.features = self._detect_around(f, contact_y, tyre_h)
        self.times.add("detect", t0)
        return f

    def _track_compensated(self, f0: FrameFeatures, f1: FrameFeatures,
                           select: npt.NDArray[np.intp], contact_y: float, road_h: FloatArray,
                           tyre_h: FloatArray | None, levels: int | None = None) -> Matches:
        """LK on frame t+k warped back by the predicted motion of each point's surface
        (tyre above the contact row, road below); `levels` of pyramid after the warp
        (default `lk_comp_levels`: a previous pair's motion leaves small residuals)."""
        c = self.config
        comp_levels = c.lk_comp_levels if levels is None else levels
        p = f0.points[select]
        above = p[:, 1] < contact_y
        p0_parts: list[FloatArray] = []
        p1_parts: list[FloatArray] = []

        def track(h_pred: FloatArray, part: npt.NDArray[np.bool_]
                  ) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float32], FloatArray]:
            return CompensatedLk.track(f0.image, f1.image, f0.points_raw[select[part]], h_pred,
                                       window_px=c.lk_window_px, levels=comp_levels,
                                       max_fb_px=c.lk_max_fb_error_px,
                                       iterations=c.lk_comp_iterations)

        # the tyre's points beside the road's (OpenCV releases the GIL): the same results
        tyre_job = (_aux_pool().submit(track, tyre_h, above)
                    if tyre_h is not None and above.any() else None)
        road_res = track(road_h, ~above) if (~above).any() else None
        for res, part in ((None if tyre_job is None else tyre_job.result(), above),
                          (road_res, ~above)):
            if res is None:
                continue
            ok, p1, fb = res
            if res is road_res and ok.sum() >= 8:
                # the tracking noise of the road, independent of any motion model
                self._road_fb_rms_px = float(np.sqrt(np.mean(fb[ok] ** 2)))
            p0_parts.append(f0.points[select[part]][ok])
            p1_parts.append(p1[ok].astype(np.float64))
        if not p0_parts:
            return Matches.empty()
        return Matches(np.concatenate(p0_parts), np.concatenate(p1_parts))

    def _below_hub(self, road: SurfaceMotion, tyre: SurfaceMotion, dense: DenseContact,
                   dt: float) -> tuple[float, float] | None:
        """The contact point proper: the point of the contact line straight below the hub.

        Along the contact line (the sidewall meeting the road) the tyre's material moves
        along the road only below the hub; at a distance X from there it also moves
        vertically (omega X), which the camera's yaw and roll turn into image x speed. So
        it is where the tyre's image velocity is parallel to the road's: the root of their
        cross product along the edge (a line through the chord's blocks). Needs no
        knowledge of the camera; None when the root is not bracketed nearby (a locked
        wheel has no tyre velocity: then the column does not matter)."""
        ok = dense.chord
        if ok.sum() < 2:
            return None
        bx, by = dense.block_x_px[ok], dense.block_y_px[ok]
        slope = float(np.polyfit(bx, by, 1)[0]) if np.ptp(bx) > 0 else 0.0

        def edge(x: float) -> float:
            return dense.y_px + slope * (x - dense.x_px)

        def cross(x: float) -> float:
            vt = tyre.velocity_at((x, edge(x)), dt)
            vr = road.velocity_at((x, edge(x)), dt)
            return vt[0] * vr[1] - vt[1] * vr[0]

        span = self._chord_span_px(dense)
        x1, x2 = dense.x_px - 0.5 * span, dense.x_px + 0.5 * span
        f1, f2 = cross(x1), cross(x2)
        if not (math.isfinite(f1) and math.isfinite(f2)) or f1 == f2:
            return None
        x = x1 - f1 * (x2 - x1) / (f2 - f1)
        # one secant refinement; the root must stay within a chord's length of the chord
        f = cross(x)
        if math.isfinite(f) and f != f1:
            x = x - f * (x - x1) / (f - f1)
        if not abs(x - dense.x_px) <= span:
            # Beyond the chord: searched along the edge only where the column matters
            # (elsewhere, a wheel near lock say, the velocities are parallel almost
            # everywhere, a far root is noise, and the chord's centre serves).
            if self._column_matters(road, tyre, dense, dt, span):
                return self._below_hub_on_edge(road, tyre, dense, dt)
            return None
        return x, edge(x)

    def _column_matters(self, road: SurfaceMotion, tyre: SurfaceMotion, dense: DenseContact,
                        dt: float, span: float) -> bool:
        """Whether taking the chord's centre for the contact column, give or take `span`,
        would cost the slip more than half the uncertainty a valid sample may have."""
        per_px = _slip_per_column_px(road, tyre, (dense.x_px, dense.y_px), dt)
        return math.isfinite(per_px) and per_px * span > 0.5 * self.config.max_slip_sigma

    def _below_hub_on_edge(self, road: SurfaceMotion, tyre: SurfaceMotion,
                           dense: DenseContact, dt: float) -> tuple[float, float] | None:
        """The same root along the measured edge, block by block, where the chord's line
        does not reach it: a camera's roll and yaw tilt the contact line in the image, and
        its lowest blocks (the chord) can lie tens of pixels beside the point below the
        hub (a random scene had it 80 px off: every sample flagged for its column). The
        sign change nearest the chord between two neighbouring measured blocks of the
        edge run that holds the chord, interpolated; None without one."""
        bx, by = dense.block_x_px, dense.block_y_px
        measured = np.isfinite(by)
        chord = np.flatnonzero(dense.chord & measured)
        if chord.size == 0:
            return None
        # the runs of measured blocks (one missing block is no break) from the chord's
        # first block's to its last block's
        idx = np.flatnonzero(measured)
        run_of = np.concatenate([[0], np.cumsum(np.diff(idx) > 2)])
        first, last = run_of[idx == chord[0]][0], run_of[idx == chord[-1]][0]
        run = idx[(run_of >= first) & (run_of <= last)].tolist()
        cross = []
        for i in run:
            vt = tyre.velocity_at((float(bx[i]), float(by[i])), dt)
            vr = road.velocity_at((float(bx[i]), float(by[i])), dt)
            cross.append(vt[0] * vr[1] - vt[1] * vr[0])
        best: tuple[float, float] | None = None
        for j in range(len(run) - 1):
            a, b = cross[j], cross[j + 1]
            if not (math.isfinite(a) and math.isfinite(b)) or a * b > 0 or a == b:
                continue
            f = a / (a - b)  # linear between the two blocks
            i0, i1 = run[j], run[j + 1]
            x = float(bx[i0] + f * (bx[i1] - bx[i0]))
            y = float(by[i0] + f * (by[i1] - by[i0]))
            if best is None or abs(x - dense.x_px) < abs(best[0] - dense.x_px):
                best = (x, y)
        return best

    def _measure_row_rate_px_s(self, v_road: tuple[float, float], dt: float) -> float | None:
        """How fast the contact row moves in the image (px/s), from the road's image
        velocity at the contact point (which adds to the road's mean direction); None until
        that is known, or while the road moves too little to have one (LOW_SPEED).

        The camera rides on the hub: the road's velocity there is V along the contact
        line plus the bounce, which moves the line with it. Along the line the road's
        velocity keeps one direction in the image (the line's); the bounce tilts it by
        its share, and averages out. So the row moves at the road's vertical velocity less
        the part its mean direction accounts for. (The chord's own slope is too coarse at
        speed: a hundredth of 4000 px/s is 40 px/s.)"""
        vx, vy = v_road
        if not (math.isfinite(vx) and math.isfinite(vy)
                and abs(vx) * dt >= self.config.low_speed_px):
            return None
        self._road_dir_updates += 1
        gain = max(_ROAD_DIR_GAIN, 1.0 / self._road_dir_updates)
        self._road_dir += gain * (vy / vx - self._road_dir)
        if self._road_dir_updates < _ROAD_DIR_MIN_PAIRS:
            return None
        return vy - self._road_dir * vx

    def _tyre_height_px(self) -> float:
        """How far above the contact row the tyre's keypoints are taken (step 2).

        The window's half height, or, while the tyre is thin, `_TALL_TYRE` times that: at
        speed a plain sidewall blurs near the tread (10-16 px at the fast end), and 70-80 %
        of its corners there fail the forward-backward check (seed 10 at 200 px a frame:
        8-15 of the 16 points a homography needs, 2 of 60 pairs valid). Higher up it turns
        slower, so blurs less, and carries the lettering; one plane's motion still
        describes it (the edge rows' correction and the slip's standard error judge it as
        always). Only while needed: higher up there may be the rim, another plane."""
        hh = float(self.config.window_half_height_px)
        return _TALL_TYRE * hh if self._tyre_tall else hh

    def _note_tyre_thickness(self, tyre: SurfaceMotion | None, contact_y: float) -> None:
        """Taller tyre rows from the next pair on when this pair's tyre motion is too thin
        to measure with; back to the window's rows once its inliers there alone are twice
        what is needed (hysteresis: no flapping between the two)."""
        c = self.config
        if tyre is None or tyre.n < c.min_motion_inliers:
            self._tyre_tall = True
        elif self._tyre_tall:
            near = int((tyre.p0[:, 1] >= contact_y - c.window_half_height_px).sum())
            self._tyre_tall = near < 2 * c.min_motion_inliers

    def _moves_like_road(self, tyre: SurfaceMotion | None, road: SurfaceMotion | None
                         ) -> bool:
        """The tyre's motion predicts its own points where the road's motion does, to
        within `min_tyre_road_difference` of the road's displacement (90 % of them).
        The sidewall turns where the road translates, so over the tyre's points the two
        differ by tens of percent at any slip (their speeds at the contact may agree)."""
        if tyre is None or road is None or tyre.n == 0:
            return False
        p = tyre.p0
        by_road = transfer(road.H, p)
        apart = np.linalg.norm(transfer(tyre.H, p) - by_road, axis=1)
        moved = float(np.median(np.linalg.norm(by_road - p, axis=1)))
        limit = max(0.5, self.config.min_tyre_road_difference * moved)
        return bool(float(np.percentile(apart, 90)) < limit)

    def _stands_still_suddenly(self, tyre: SurfaceMotion | None, road: SurfaceMotion | None,
                               tyre_predicted: FloatArray | None) -> bool:
        """The tyre's points move less than `max_static_fraction` of the road's
        displacement while the prediction (the previous pair's tyre motion) moved them by
        more than three times that, or there is no prediction."""
        if tyre is None or road is None or tyre.n == 0:
            return False
        p = tyre.p0
        road_px = _median_shift_px(road.H, p)
        limit = self.config.max_static_fraction * road_px
        if road_px < 2.0 or float(np.median(np.linalg.norm(tyre.d, axis=1))) >= limit:
            return False
        if tyre_predicted is None:
            return True
        return _median_shift_px(tyre_predicted, p) > 3.0 * limit

    def _slip_lag(self, t_mid_ns: int, slip: float, sigma: float, dt: float
                  ) -> tuple[float, float, tuple[int, float, float] | None]:
        """(the slip's change from the pair's middle to its later frame, its standard error,
        this pair's rate entry (mid ns, 1/s, its standard error) for `_slip_rates` if the
        pair proves good), from the slip's rate over the last well-measured pairs: a
        weighted line through this pair's mean slip and the last m others (each weighted by
        its standard error, at least `_SLIP_NOISE_FLOOR`), m chosen by the intersection of
        confidence intervals (ICI): of the lines through 2, 3, 4, 6, ... pairs up to
        `slip_rate_window_s` (200 ms) back, the longest whose change (within `_ICI_GAMMA`
        standard errors) agrees with every shorter one's. A steady or slowly changing slip
        takes the longest (its noise averaged: carried over half a long pair at low speed it
        would be amplified, not corrected); one that turns (a lock-up, an ABS-like cycle at
        5-10 Hz) the short ones, whose slope is the rate of now rather than of the window's
        middle (a line over the last 100-200 ms was 3-4 slip points off under an 8 Hz
        cycle). The standard error is infinite while the lag cannot be known: without another
        well-measured pair in that window (the first of a run: (0, inf, None)), or without a
        rate from the last 60 ms to show how fast the rate changes (the next ones)."""
        window_ns = round(self.config.slip_rate_window_s * 1e9)
        pts = [p for p in self._recent_slips if 0 < t_mid_ns - p[0] <= window_ns]
        if not pts or not (math.isfinite(slip) and math.isfinite(sigma)):
            return 0.0, math.inf, None
        t = (np.array([p[0] for p in pts] + [t_mid_ns], np.float64) - t_mid_ns) * 1e-9
        v = np.array([p[1] for p in pts] + [slip], np.float64)
        w = 1.0 / np.maximum(np.array([p[2] for p in pts] + [sigma], np.float64),
                             _SLIP_NOISE_FLOOR) ** 2
        lo, hi = -math.inf, math.inf
        best = (0.0, 0.0, 0.0)  # change, its standard error, the line's centre (s)
        curvature = 0.0  # 1/s^2, where a longer line disagrees
        for m in _ICI_SIZES:
            if m > v.size:
                break
            line = _weighted_slope(t[-m:], v[-m:], w[-m:])
            if line is None:
                continue
            slope, slope_se, t_bar = line
            change, se = slope * 0.5 * dt, slope_se * 0.5 * dt
            lo, hi = max(lo, change - _ICI_GAMMA * se), min(hi, change + _ICI_GAMMA * se)
            if lo > hi:
                # the slip curves: the longer line's slope is the rate at its centre, the
                # shorter one's at its own; their difference over the centres' distance
                # is the slip's second derivative at the scale that matters here
                if best[2] > t_bar:
                    curvature = (best[0] / (0.5 * dt) - slope) / (best[2] - t_bar)
                break
            best = (change, se, t_bar)
        change, se, _ = best
        # Where the lines agreed (too few pairs yet to show it, or by chance at a turn),
        # the rates of the last 60 ms show the curve: the slope of a weighted line through
        # them, with its standard error (the curvature's expected magnitude: rates too
        # noisy to show it leave it unknown, and a long pair at low speed is not carried
        # over a turn it cannot see; a steady slip's long lines pay almost nothing). With
        # no earlier rate in that time (a run's first pairs), the curve is not known at all.
        rate, rate_se = change / (0.5 * dt), se / (0.5 * dt)
        entry = (t_mid_ns, rate, rate_se)
        rates = [e for e in self._slip_rates if 0 < t_mid_ns - e[0] <= 60_000_000] + [entry]
        rate_line = _weighted_slope(
            np.array([e[0] - t_mid_ns for e in rates], np.float64) * 1e-9,
            np.array([e[1] for e in rates], np.float64),
            1.0 / np.maximum(np.array([e[2] for e in rates], np.float64), 1e-6) ** 2)
        if rate_line is None:
            return change, math.inf, entry
        d2, d2_se, _ = rate_line  # 1/s^2
        curvature = max(abs(curvature), math.hypot(d2, d2_se))
        # Where the slip curves, a line carries it badly over a long pair (low speed:
        # 30-40 ms): over the half pair the slip leaves the line by s'' dt^2 / 8, less the
        # pair's mean's offset from its middle, s'' dt^2 / 24; and the line's slope is the
        # rate at its centre, before the pair's middle (two pairs 10 ms apart: 5 ms, another
        # s'' dt^2 / 12 for a 30 ms pair). ~ s'' dt^2 / 6 in all.
        return change, math.hypot(se, curvature * dt * dt / 6.0), entry

    def _chord_span_px(self, dense: DenseContact) -> float:
        """The columns `_below_hub` searches: the chord's extent, at least two blocks."""
        bx = dense.block_x_px[dense.chord]
        return max(float(np.ptp(bx)) if bx.size else 0.0, 2.0 * self.config.dense_block_px)

    def _forget_motion(self) -> None:
        """Drop the surfaces' motions and the tyre's seeds: the next pair bootstraps."""
        self._motion_pred = None
        self._tyre_seed = np.zeros((0, 3))
        self._used_seed_px = np.zeros((0, 2))
        self._tyre_line = None

    def _remember_motion(self, road: SurfaceMotion | None, tyre: SurfaceMotion | None,
                         dt: float) -> None:
        """Motions predicting the next pair; one surface missing keeps its previous motion
        (scaled to this interval) for a few pairs: the motions change slowly."""
        prev = self._motion_pred
        if road is not None and tyre is not None:
            self._motion_pred = (road, tyre, dt)
            self._pred_age = 0
            return
        self._pred_age += 1
        if prev is None or self._pred_age > 3:
            self._motion_pred = None
            return
        old_road, old_tyre, dt_prev = prev
        if road is None:
            road = SurfaceMotion(_scaled(old_road.H, dt / dt_prev), old_road.inliers,
                                 old_road.rms_px, old_road.p0, old_road.d)
        if tyre is None:
            tyre = SurfaceMotion(_scaled(old_tyre.H, dt / dt_prev), old_tyre.inliers,
                                 old_tyre.rms_px, old_tyre.p0, old_tyre.d)
        self._motion_pred = (road, tyre, dt)

    def _refit_off_edge(self, m: Matches, road: npt.NDArray[np.bool_],
                        tyre: npt.NDArray[np.bool_], dense: DenseContact,
                        road_motion: SurfaceMotion, tyre_motion: SurfaceMotion,
                        thr: float) -> tuple[SurfaceMotion, SurfaceMotion]:
        """Both surfaces' motions refitted without the matches within half a tracking
        window of the tyre's edge (from the dense search; columns without a clear edge
        keep their matches)."""
        c = self.config
        ok = np.isfinite(dense.block_y_px)
        if ok.sum() < 2:
            return road_motion, tyre_motion
        edge = np.interp(m.p0[:, 0], dense.block_x_px[ok], dense.block_y_px[ok])
        margin = 0.5 * c.lk_window_px
        dist = m.p0[:, 1] - edge  # > 0 below the edge
        below, above = dist > margin, dist < -margin
        if not c.recruit_by_motion:
            below &= road
            above &= tyre
        # (by default whatever their cluster: at low slip the tyre just above the edge
        # moves like the road and the clustering may have put it there; the model decides)
        rm = recruit(road_motion, m.p0, m.p1, below, thr, c.min_road)
        tm = recruit(tyre_motion, m.p0, m.p1, above, thr, c.min_tyre)
        return rm, tm

    def _predict_displacement(self, f0: FrameFeatures, f1: FrameFeatures, p: FloatArray,
                              dt: float, contact_y: float,
                              road_rows: tuple[float, float]) -> FloatArray | None:
        """Displacement each keypoint is expected to make (seeds LK; bounds SIFT's band)."""
        if p.shape[0] == 0:
            return None
        if self._road_line is not None:
            road = self._road_line
            tyre = self._tyre_line if self._tyre_line is not None else road
            y = p[:, 1]
            v = np.where(y > contact_y, road.intercept + road.slope * y,
                         tyre.intercept + tyre.slope * y)
            # The same lines as motions for the compensated tracker (shear along x).
            self._initial_motion = tuple(  # type: ignore[assignment]
                np.array([[1.0, ln.slope * dt, ln.intercept * dt], [0.0, 1.0, 0.0],
                          [0.0, 0.0, 1.0]]) for ln in (road, tyre))
            return np.column_stack([v * dt, np.zeros_like(v)])
        # No model yet: the road's shear from phase correlation (bootstrap.py).
        first = road_shear_guess(f0.image, f1.image, p, contact_y, road_rows, self._rng,
                                 sift=self._bootstrap_sift() if self._compensates else None,
                                 ratio=self.config.sift_ratio,
                                 max_dy_ratio=self.config.max_dy_ratio)
        if first is None:
            return None
        guess, road_h, tyre_h = first
        self._initial_motion = (road_h, tyre_h)
        return guess

    def _initial_tyre_seed(self, m: Matches, feats: FloatArray, road_seed: npt.NDArray[np.bool_],
                           seed_err: float) -> FloatArray:
        """First frame (or re-initialisation): tyre points a little above the road points,
        moving like the road (no-slip start); else the highest points off the road plane."""
        c = self.config
        y = feats[:, 1]
        if road_seed.any():
            top = float(np.percentile(y[road_seed], 5))
            # Moving like the road: the homography error is small relative to the motion.
            dx = np.abs(m.d[:, 0])
            similar = feats[:, 2] < c.tyre_seed_speed_tol * np.maximum(dx, 1.0)
            cand = (y < top) & (y > top - c.tyre_seed_range_px) & ~road_seed & similar
            if cand.sum() >= 3:
                return np.asarray(feats[cand])
        off_plane = feats[:, 2] > 3 * seed_err
        if off_plane.sum() >= 3:
            idx = np.flatnonzero(off_plane)
            highest = idx[np.argsort(y[idx])[: 2 * c.tyre_seed_count]]
            return np.asarray(feats[highest])
        return np.zeros((0, 3))

    def _remember_tyre_seeds(self, m: Matches, feats: FloatArray, tyre: npt.NDArray[np.bool_],
                             joined: int) -> None:
        """Seeds of the next frame: the highest tyre points, not those that seeded this one."""
        if joined == 0 or not tyre.any():
            self._tyre_seed = np.zeros((0, 3))  # re-initialise next frame
            self._used_seed_px = np.zeros((0, 2))
            return
        idx = np.flatnonzero(tyre)
        if self._used_seed_px.shape[0]:
            dist = np.linalg.norm(m.p0[idx, None, :] - self._used_seed_px[None, :, :], axis=2)
            idx = idx[dist.min(axis=1) > 1.0]
        idx = idx[np.argsort(feats[idx, 1])[: self.config.tyre_seed_count]]
        seed = feats[idx].copy()
        # Carried into the next pair they sit where they moved to in frame t+k.
        seed[:, 1] = m.p1[idx, 1]
        self._tyre_seed = seed
        self._used_seed_px = m.p1[idx].copy()

    def _sample(self, frame: int, t_ns: int, dt: float, reason: Reason, *,
                slip: float = math.nan, v_tyre: float = math.nan, v_road: float = math.nan,
                n_tyre: int = 0, n_road: int = 0, n_outlier: int = 0,
                road_rms: float = math.nan, tyre_rms: float = math.nan,
                gradient: float = 0.0) -> SlipSample:
        contact_y = self.contact.y_px if self.contact is not None else math.nan
        return SlipSample(frame=frame, t_ns=t_ns, dt_s=dt, slip=slip, v_tyre_px_s=v_tyre,
                          v_road_px_s=v_road, contact_y_px=contact_y, n_tyre=n_tyre,
                          n_road=n_road, n_outlier=n_outlier, road_fit_rms_px_s=road_rms,
                          tyre_fit_rms_px_s=tyre_rms, tyre_gradient_px_s_per_px=gradient,
                          valid=reason is Reason.OK, reason=reason)
