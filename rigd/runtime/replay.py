"""Replay: a recording's frames (and sensor messages) through the live pipeline again.

`ReplayCamera` is a `Camera` backend over a recording's `/camera/image` messages, so the
frames take exactly the live path (frame queue, pool, ordered stage, CAN, recorder).
Paced mode sleeps to the recorded host times (and a gap longer than the stall timeout is
a stall, as it was live); `fast` mode reads as fast as the pipeline takes frames, the
frame queue blocks instead of dropping, and there are no timeouts, so the same file gives
the same slip samples every time.

Wild times: live, the daemon records sensor messages many times a second even while the
camera stalls, so a recorded silence (no frame and no sensor message) longer than
`max_gap_s` (5 s) is not something to wait out: it is a wild timestamp (a /gps message
logged 11.6 days after the run) or a time when nothing ran. Sensor messages such a
silence cuts off from every frame (before the first frame, after the last, or between two
such silences) are skipped, counted in `skipped_unframed` and warned about, in both modes.
A frame is never skipped: paced, a silence before one is replayed as a `max_gap_s` stall
(`gaps_shortened`). A camera stall while the sensors go on is no silence and keeps its
recorded length; it is a stall as it was live (a read's timeout counts from the call,
whatever sensor messages are forwarded meanwhile).

Sensor messages (GPS, laser, WFT, and the recorded reference slip) are passed to
`on_message` in recorded order as the frames around them are read. The daemon turns the
GPS, laser and WFT messages back into readings (`reading_from_record`) and sends them
through its SensorHub as live readings go: into the new recording and into eq. 1, whose
reference slip is computed again, not copied (the recorded one is left out).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from drivers.camera.base import Camera, Frame, FrameStatus
from drivers.camera.errors import CameraTimeout, EndOfStream
from drivers.can_sensors.types import WftReading
from drivers.gps.types import FixQuality, GpsReading, GpsSource
from drivers.laser.types import LaserReading
from rigd.errors import InputError
from rigd.record.reader import Recording, open_recording
from rigd.record.schemas import IMAGE_TOPIC, RecordedImage
from rigd.runtime.sensors import TOPIC_OF

log = logging.getLogger(__name__)

#: topics replayed besides the images (the sensor inputs of a run)
SENSOR_TOPICS = ("/gps", "/laser", "/wft", "/slip/reference")

#: a recorded silence longer than this is not waited out (see "Wild times" above)
MAX_GAP_S = 5.0
#: sensor messages held at most while waiting to see whether a frame follows a silence
#: (beyond, they are replayed: never more memory than this for a long frameless stretch)
_MAX_HELD = 100_000

MessageHook = Callable[[str, int, int, Any], None]
Message = tuple[str, int, int, Any]  # topic, log time, publish time, decoded message

Reading = GpsReading | LaserReading | WftReading
#: topic -> reading type: the SensorHub's own map, read backwards
_READING_OF: dict[str, type[Reading]] = {topic: cls for cls, topic in TOPIC_OF.items()}
#: recorded integers that are enums in the reading
_ENUMS: dict[str, Callable[[int], Any]] = {"fix_quality": FixQuality, "source": GpsSource}


def reading_from_record(topic: str, message: Any) -> Reading | None:
    """The reading a recorded /gps, /laser or /wft message was written from (its fields,
    by name; the `*_name` companions of enums are ignored). None for another topic or a
    message that lacks a field or has a wrong value: the caller counts and skips it."""
    cls = _READING_OF.get(topic)
    if cls is None or not isinstance(message, Mapping):
        return None
    kwargs: dict[str, Any] = {}
    try:
        for f in dataclasses.fields(cls):
            if f.name not in message:
                continue  # a field with a default may be absent from older recordings
            value = message[f.name]
            if f.name in _ENUMS:
                kwargs[f.name] = _ENUMS[f.name](_typed(value, "int"))
            else:
                kwargs[f.name] = _typed(value, str(f.type))
        reading = cls(**kwargs)
    except (TypeError, ValueError):  # a missing or mistyped field, an unknown enum value
        return None
    return reading


def _typed(value: Any, annotation: str) -> Any:
    """`value` as the reading's field annotated `annotation` ("float", "int | None", ...)
    holds it; TypeError if it is not that (a speed of "fast" would fail eq. 1 later, in
    the middle of the pipeline)."""
    kinds = [k.strip() for k in annotation.split("|")]
    if value is None and "None" in kinds:
        return None
    numeric = isinstance(value, int | float) and not isinstance(value, bool)
    if "float" in kinds and numeric:
        return float(value)
    if "int" in kinds and numeric and isinstance(value, int):
        return value
    if "bool" in kinds and isinstance(value, bool):
        return value
    raise TypeError(f"{value!r} is not {annotation}")


class ReplayCamera(Camera):
    """Frames from a recording. `fast`: no pacing; else paced by the recorded host times,
    no recorded silence waited for longer than `max_gap_s` (the module's "Wild times")."""

    backend = "replay"

    def __init__(
        self,
        path: str | Path,
        *,
        fast: bool = False,
        on_message: MessageHook | None = None,
        max_gap_s: float = MAX_GAP_S,
    ) -> None:
        super().__init__()
        self.path = Path(path)
        self.fast = fast
        self.max_gap_s = max_gap_s
        self._max_gap_ns = round(max_gap_s * 1e9)
        self._on_message = on_message
        self._recording: Recording | None = None
        self._messages: Iterator[Message] | None = None
        self._pending: Message | None = None
        self._t0_rec_ns: int | None = None
        self._t0_host_ns = 0
        self._last_rec_ns = 0  # log time of the message paced last
        self.frames_read = 0
        self.messages_forwarded = 0
        #: sensor messages skipped: a silence > max_gap_s cuts them off from every frame
        self.skipped_unframed = 0
        #: recorded silences > max_gap_s before a frame, replayed as max_gap_s (paced)
        self.gaps_shortened = 0
        #: why the replay stopped before the recording's end (a corrupt chunk), if it did
        self.corrupt: str | None = None

    def _open(self) -> None:
        if self._recording is not None:
            return  # reopened after a (replayed) disconnect: continue where we were
        self._recording = open_recording(self.path)
        note = self._recording.unfinished_note()
        if note is not None:  # replayed as far as it reads, and the user told so
            log.warning("%s", note)
        if IMAGE_TOPIC not in self._recording.topics():
            raise InputError(f"{self.path}: no {IMAGE_TOPIC} messages to replay")
        self._messages = self._framed(self._recording.iter([IMAGE_TOPIC, *SENSOR_TOPICS]))

    def _close(self) -> None:
        pass

    @property
    def undecodable(self) -> int:
        """Recorded messages skipped so far because their payload did not decode."""
        return 0 if self._recording is None else self._recording.last_read.decode_errors

    def recorded_config(self) -> dict[str, Any] | None:
        """The configuration stored in the recording's `rigd` metadata, if any."""
        return (self._recording or open_recording(self.path)).recorded_config()

    def _framed(self, messages: Iterator[Message]) -> Iterator[Message]:
        """`messages` less the sensor messages a silence longer than `max_gap_s` cuts off
        from every frame. After such a silence (and before the first frame) sensor
        messages are held until a frame comes (then replayed) or the next silence or the
        end (then skipped): whether a frame follows is not known before."""
        held: list[Message] = []
        framed = False  # a frame since the last silence: messages go straight through
        prev_ns: int | None = None
        try:
            for msg in messages:
                topic, log_ns = msg[0], msg[1]
                if prev_ns is not None and log_ns - prev_ns > self._max_gap_ns:
                    self._skip(held)  # silences (or the start) on both sides, no frame
                    held, framed = [], False
                prev_ns = log_ns
                if topic == IMAGE_TOPIC:
                    yield from held  # the frame vouches for what came since the silence
                    held, framed = [], True
                elif not framed:
                    held.append(msg)
                    if len(held) > _MAX_HELD:  # a long frameless stretch: as recorded
                        yield from held
                        held, framed = [], True
                    continue
                yield msg
        except InputError:  # a corrupt chunk ends the replay: no frame after these
            self._skip(held)
            raise
        self._skip(held)  # after the last frame

    def _skip(self, held: list[Message]) -> None:
        if not held:
            return
        self.skipped_unframed += len(held)
        log.warning("%s: %d sensor messages (%s) skipped: more than %g s of recorded "
                    "silence away from every frame (wild timestamps? log times %d..%d ns)",
                    self.path, len(held), ", ".join(sorted({m[0] for m in held})),
                    self.max_gap_s, held[0][1], held[-1][1])

    def _next(self) -> Message | None:
        if self._pending is not None:
            msg, self._pending = self._pending, None
            return msg
        assert self._messages is not None
        try:
            return next(self._messages, None)
        except InputError as err:
            # a corrupt chunk (a flipped bit, a torn write): what came before it is
            # replayed; the stream ends there, and the caller reports it (`corrupt`)
            self.corrupt = str(err)
            log.error("%s", err)
            self._messages = iter(())
            return None

    def _read_internal(self, timeout_s: float) -> Frame:
        if self._messages is None:
            raise EndOfStream(f"{self.path}: not open")
        # The timeout counts from the call, as a camera's does: sensor messages forwarded
        # meanwhile do not extend it (a camera stall with the sensors running is a stall)
        deadline_ns = time.monotonic_ns() + round(timeout_s * 1e9)
        while True:
            msg = self._next()
            if msg is None:
                raise EndOfStream(f"{self.path}: end of recording")
            topic, log_ns, pub_ns, obj = msg
            if not self.fast and not self._wait_until(log_ns, deadline_ns):
                self._pending = msg  # not due yet: a stall, as it was when recorded
                raise CameraTimeout(f"{self.path}: no frame recorded within "
                                    f"{timeout_s:g} s")
            if topic != IMAGE_TOPIC:
                if self._on_message is not None:
                    self._on_message(topic, log_ns, pub_ns, obj)
                    self.messages_forwarded += 1
                continue
            if not isinstance(obj, RecordedImage):
                continue  # counted by the reader
            self.frames_read += 1
            return Frame(
                seq=obj.seq,
                t_device_ns=pub_ns,
                t_host_ns=time.monotonic_ns(),
                image=obj.image,
                status=FrameStatus.OK,
            )

    def _wait_until(self, log_ns: int, deadline_ns: int) -> bool:
        """Sleep until the message is due (recorded offset from the first, a silence longer
        than `max_gap_s` counted as `max_gap_s`); False if it is due after `deadline_ns`
        (monotonic; then it slept until the deadline: it is asked again for the same
        message)."""
        now = time.monotonic_ns()
        if self._t0_rec_ns is None:
            self._t0_rec_ns = log_ns
            self._t0_host_ns = now
        elif log_ns - self._last_rec_ns > self._max_gap_ns:
            # a wild frame time (days late) would stall the replay for days: move the
            # recorded clock's origin on, once (asked again, the message is no gap)
            silence_s = (log_ns - self._last_rec_ns) * 1e-9
            self._t0_rec_ns += log_ns - self._last_rec_ns - self._max_gap_ns
            self.gaps_shortened += 1
            log.warning("%s: a recorded silence of %.1f s (until %d ns) is replayed as "
                        "%g s", self.path, silence_s, log_ns, self.max_gap_s)
        self._last_rec_ns = log_ns
        due = self._t0_host_ns + (log_ns - self._t0_rec_ns)
        if due > deadline_ns:
            time.sleep(max(0, deadline_ns - now) * 1e-9)
            return False
        if due > now:
            time.sleep((due - now) * 1e-9)
        return True
