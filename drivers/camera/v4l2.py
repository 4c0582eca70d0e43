"""`v4l2` backend: a Video4Linux2 capture device (``/dev/videoN``) by raw ioctls.

NOT RUN AGAINST A REAL DEVICE. The machine this was written on has no /dev/video* and no
v4l2loopback, so the streaming path (S_FMT, REQBUFS, mmap, QBUF/DQBUF, STREAMON) has only
run against the software model of the kernel in `tests/test_v4l2.py`, which was written
from the V4L2 specification by the same hand as this driver. What is checked against the
real system: the struct layouts and ioctl numbers (against linux/videodev2.h compiled by
gcc, when present), opening a missing path (CameraNotFound) and a non-V4L2 file such as
/dev/null (VIDIOC_QUERYCAP fails with ENOTTY), and the system-call seam `LinuxDeviceIO`
(ioctl filling a ctypes structure, mmap at an offset, poll) on a pty, a file and a pipe.
Try it on a real camera before relying on it.

How it works: open the node non-blocking, VIDIOC_QUERYCAP (must be a single-planar video
capture device with streaming I/O), S_FMT to GREY (8-bit grey, "Mono8"), falling back to
YUYV whose Y bytes are the grey image, S_PARM for the frame rate, REQBUFS a ring of `buffers`
mmap buffers, queue them all, STREAMON. A read polls the fd for up to the timeout, DQBUFs
one buffer, copies the image out of the mapping and queues the buffer again at once, so the
driver never runs dry because of us.

Frames: `seq` is the kernel's buffer `sequence` (it counts frames the driver dropped for
want of a free buffer too, so those show as sequence gaps), unwrapped past 2**32.
`t_device_ns` is the buffer timestamp when the driver marks it
V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC: then it is CLOCK_MONOTONIC, the clock of
`time.monotonic_ns()`, taken by the driver at end of frame (most) or start of exposure
(V4L2_BUF_FLAG_TSTAMP_SRC_SOE). Other timestamp kinds give None (counted). A buffer with
V4L2_BUF_FLAG_ERROR is CORRUPT; fewer bytes than the image needs is INCOMPLETE (the
missing pixels are zero).

Unplug: the kernel answers ENODEV; the read raises `CameraDisconnected` after releasing the
buffers and the fd, and later reads reopen the same path (counted as reconnects). A USB
camera replugged may come back under another /dev/videoN: configure a stable
/dev/v4l/by-id/... path. Multi-planar-only devices (many MIPI CSI receivers) are refused
with a clear error; so are compressed formats (MJPG).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import logging
import math
import mmap
import os
import select
import time
from dataclasses import dataclass
from typing import NoReturn, Protocol

import numpy as np
import numpy.typing as npt

from drivers.camera.base import Camera, CameraState, Frame, FrameStatus, host_now_ns
from drivers.camera.errors import (
    CameraDisconnected,
    CameraError,
    CameraNotFound,
    CameraProtocolError,
    CameraTimeout,
)

_log = logging.getLogger(__name__)

# -- ioctl request encoding (asm-generic/ioctl.h; x86, arm, arm64, riscv) -------------------
_IOC_NRBITS, _IOC_TYPEBITS, _IOC_SIZEBITS = 8, 8, 14
_IOC_NRSHIFT = 0
_IOC_TYPESHIFT = _IOC_NRSHIFT + _IOC_NRBITS
_IOC_SIZESHIFT = _IOC_TYPESHIFT + _IOC_TYPEBITS
_IOC_DIRSHIFT = _IOC_SIZESHIFT + _IOC_SIZEBITS
IOC_NONE, IOC_WRITE, IOC_READ = 0, 1, 2


def ioc(direction: int, type_char: str, nr: int, size: int) -> int:
    """The `_IOC` macro: an ioctl request number."""
    if not 0 <= size < (1 << _IOC_SIZEBITS):
        raise ValueError(f"ioctl argument size {size} does not fit in {_IOC_SIZEBITS} bits")
    return ((direction << _IOC_DIRSHIFT) | (size << _IOC_SIZESHIFT)
            | (ord(type_char) << _IOC_TYPESHIFT) | (nr << _IOC_NRSHIFT))


def ior(type_char: str, nr: int, ctype: type[ctypes._CData]) -> int:
    return ioc(IOC_READ, type_char, nr, ctypes.sizeof(ctype))


def iow(type_char: str, nr: int, ctype: type[ctypes._CData]) -> int:
    return ioc(IOC_WRITE, type_char, nr, ctypes.sizeof(ctype))


def iowr(type_char: str, nr: int, ctype: type[ctypes._CData]) -> int:
    return ioc(IOC_READ | IOC_WRITE, type_char, nr, ctypes.sizeof(ctype))


# -- linux/videodev2.h structures -----------------------------------------------------------
class V4L2Capability(ctypes.Structure):
    _fields_ = [
        ("driver", ctypes.c_char * 16),
        ("card", ctypes.c_char * 32),
        ("bus_info", ctypes.c_char * 32),
        ("version", ctypes.c_uint32),
        ("capabilities", ctypes.c_uint32),
        ("device_caps", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32 * 3),
    ]


class V4L2FmtDesc(ctypes.Structure):
    _fields_ = [
        ("index", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("description", ctypes.c_char * 32),
        ("pixelformat", ctypes.c_uint32),
        ("mbus_code", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32 * 3),
    ]


class V4L2PixFormat(ctypes.Structure):
    _fields_ = [
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("pixelformat", ctypes.c_uint32),
        ("field", ctypes.c_uint32),
        ("bytesperline", ctypes.c_uint32),
        ("sizeimage", ctypes.c_uint32),
        ("colorspace", ctypes.c_uint32),
        ("priv", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("ycbcr_enc", ctypes.c_uint32),  # a union with hsv_enc: same size
        ("quantization", ctypes.c_uint32),
        ("xfer_func", ctypes.c_uint32),
    ]


class _V4L2FormatUnion(ctypes.Union):
    # v4l2_window in the kernel's union holds pointers: the union is pointer-aligned, which
    # puts it at offset 8 on 64-bit (208 bytes in all) and 4 on 32-bit (204).
    _fields_ = [
        ("pix", V4L2PixFormat),
        ("raw_data", ctypes.c_uint8 * 200),
        ("_align", ctypes.c_void_p),
    ]


class V4L2Format(ctypes.Structure):
    _fields_ = [("type", ctypes.c_uint32), ("fmt", _V4L2FormatUnion)]


class V4L2Fract(ctypes.Structure):
    _fields_ = [("numerator", ctypes.c_uint32), ("denominator", ctypes.c_uint32)]


class V4L2CaptureParm(ctypes.Structure):
    _fields_ = [
        ("capability", ctypes.c_uint32),
        ("capturemode", ctypes.c_uint32),
        ("timeperframe", V4L2Fract),
        ("extendedmode", ctypes.c_uint32),
        ("readbuffers", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32 * 4),
    ]


class _V4L2StreamParmUnion(ctypes.Union):
    _fields_ = [("capture", V4L2CaptureParm), ("raw_data", ctypes.c_uint8 * 200)]


class V4L2StreamParm(ctypes.Structure):
    _fields_ = [("type", ctypes.c_uint32), ("parm", _V4L2StreamParmUnion)]


class V4L2RequestBuffers(ctypes.Structure):
    _fields_ = [
        ("count", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("memory", ctypes.c_uint32),
        ("capabilities", ctypes.c_uint32),
        ("flags", ctypes.c_uint8),
        ("reserved", ctypes.c_uint8 * 3),
    ]


class Timeval(ctypes.Structure):
    # struct timeval as the kernel's v4l2_buffer has it on LP64 (two longs)
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_usec", ctypes.c_long)]


class V4L2Timecode(ctypes.Structure):
    _fields_ = [
        ("type", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("frames", ctypes.c_uint8),
        ("seconds", ctypes.c_uint8),
        ("minutes", ctypes.c_uint8),
        ("hours", ctypes.c_uint8),
        ("userbits", ctypes.c_uint8 * 4),
    ]


class _V4L2BufferM(ctypes.Union):
    _fields_ = [
        ("offset", ctypes.c_uint32),
        ("userptr", ctypes.c_ulong),
        ("planes", ctypes.c_void_p),
        ("fd", ctypes.c_int32),
    ]


class V4L2Buffer(ctypes.Structure):
    _fields_ = [
        ("index", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("bytesused", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("field", ctypes.c_uint32),
        ("timestamp", Timeval),
        ("timecode", V4L2Timecode),
        ("sequence", ctypes.c_uint32),
        ("memory", ctypes.c_uint32),
        ("m", _V4L2BufferM),
        ("length", ctypes.c_uint32),
        ("reserved2", ctypes.c_uint32),
        ("request_fd", ctypes.c_int32),  # a union with `reserved`: same size
    ]


# -- ioctl requests -------------------------------------------------------------------------
VIDIOC_QUERYCAP = ior("V", 0, V4L2Capability)
VIDIOC_ENUM_FMT = iowr("V", 2, V4L2FmtDesc)
VIDIOC_G_FMT = iowr("V", 4, V4L2Format)
VIDIOC_S_FMT = iowr("V", 5, V4L2Format)
VIDIOC_REQBUFS = iowr("V", 8, V4L2RequestBuffers)
VIDIOC_QUERYBUF = iowr("V", 9, V4L2Buffer)
VIDIOC_QBUF = iowr("V", 15, V4L2Buffer)
VIDIOC_DQBUF = iowr("V", 17, V4L2Buffer)
VIDIOC_STREAMON = iow("V", 18, ctypes.c_int)
VIDIOC_STREAMOFF = iow("V", 19, ctypes.c_int)
VIDIOC_G_PARM = iowr("V", 21, V4L2StreamParm)
VIDIOC_S_PARM = iowr("V", 22, V4L2StreamParm)

# -- constants ------------------------------------------------------------------------------
V4L2_CAP_VIDEO_CAPTURE = 0x00000001
V4L2_CAP_VIDEO_CAPTURE_MPLANE = 0x00001000
V4L2_CAP_META_CAPTURE = 0x00800000
V4L2_CAP_STREAMING = 0x04000000
V4L2_CAP_DEVICE_CAPS = 0x80000000
V4L2_CAP_TIMEPERFRAME = 0x1000  # v4l2_captureparm.capability

V4L2_BUF_TYPE_VIDEO_CAPTURE = 1
V4L2_MEMORY_MMAP = 1
V4L2_FIELD_ANY = 0
V4L2_FIELD_NONE = 1

V4L2_BUF_FLAG_QUEUED = 0x00000002
V4L2_BUF_FLAG_DONE = 0x00000004
V4L2_BUF_FLAG_ERROR = 0x00000040
V4L2_BUF_FLAG_TIMESTAMP_MASK = 0x0000E000
V4L2_BUF_FLAG_TIMESTAMP_UNKNOWN = 0x00000000
V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC = 0x00002000
V4L2_BUF_FLAG_TIMESTAMP_COPY = 0x00004000
V4L2_BUF_FLAG_TSTAMP_SRC_MASK = 0x00070000
V4L2_BUF_FLAG_TSTAMP_SRC_SOE = 0x00010000

#: most devices allow no more; a bigger ring only hides a slow reader for longer
MAX_BUFFERS = 32
#: fds closed, buffers unmapped: an unplugged device yields ENODEV; ENXIO for some drivers
_GONE_ERRNOS = frozenset({errno.ENODEV, errno.ENXIO})


def fourcc(code: str) -> int:
    """`v4l2_fourcc('G','R','E','Y')`: four ASCII characters, the first in the low byte."""
    raw = code.encode("ascii")
    if len(raw) != 4:
        raise ValueError(f"a fourcc is four characters, got {code!r}")
    return raw[0] | (raw[1] << 8) | (raw[2] << 16) | (raw[3] << 24)


def fourcc_str(value: int) -> str:
    """The four characters of a fourcc (non-printable bytes as '?')."""
    chars = [(value >> s) & 0xFF for s in (0, 8, 16, 24)]
    return "".join(chr(c) if 32 <= c < 127 else "?" for c in chars)


V4L2_PIX_FMT_GREY = fourcc("GREY")
V4L2_PIX_FMT_YUYV = fourcc("YUYV")

#: accepted `pixel_format` names -> fourcc; GREY is GenICam's Mono8
PIXEL_FORMATS: dict[str, int] = {
    "GREY": V4L2_PIX_FMT_GREY,
    "Y8": V4L2_PIX_FMT_GREY,
    "Y800": V4L2_PIX_FMT_GREY,
    "MONO8": V4L2_PIX_FMT_GREY,
    "YUYV": V4L2_PIX_FMT_YUYV,
}
#: bytes per pixel of the formats this backend decodes
_BYTES_PER_PIXEL = {V4L2_PIX_FMT_GREY: 1, V4L2_PIX_FMT_YUYV: 2}


def pixel_format_code(name: str) -> int:
    """The fourcc of a `pixel_format` option; CameraError if unsupported."""
    try:
        return PIXEL_FORMATS[name.strip().upper()]
    except KeyError:
        known = ", ".join(PIXEL_FORMATS)
        raise CameraError(f"v4l2 camera: pixel_format {name!r} not supported "
                          f"(known: {known})") from None


def format_preference(requested: int) -> tuple[int, ...]:
    """The formats to try, in order: the requested one, then the other decodable one."""
    return (requested, *(f for f in (V4L2_PIX_FMT_GREY, V4L2_PIX_FMT_YUYV) if f != requested))


# -- pure pieces ----------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class PixFormat:
    """The negotiated image format (what S_FMT answered)."""

    width_px: int
    height_px: int
    fourcc: int
    bytesperline: int
    sizeimage: int

    @property
    def bytes_per_pixel(self) -> int:
        return _BYTES_PER_PIXEL[self.fourcc]

    @property
    def image_bytes(self) -> int:
        """Bytes that must arrive for every pixel to be there (the last row's padding,
        which some drivers do not count, is not needed)."""
        return self.bytesperline * (self.height_px - 1) + self.width_px * self.bytes_per_pixel

    @staticmethod
    def from_struct(fmt: V4L2Format, device: str) -> PixFormat:
        """Check S_FMT's answer; CameraError naming `device` if this backend cannot use it."""
        pix = fmt.fmt.pix
        code = int(pix.pixelformat)
        if code not in _BYTES_PER_PIXEL:
            raise CameraError(f"{device}: format {fourcc_str(code)} not supported "
                              "(this backend decodes GREY and YUYV)")
        width, height = int(pix.width), int(pix.height)
        if width <= 0 or height <= 0:
            raise CameraProtocolError(f"{device}: driver reports an empty image {width}x{height}")
        row_bytes = width * _BYTES_PER_PIXEL[code]
        # Drivers may leave bytesperline 0 for "packed"; fewer than a row is a driver bug.
        bpl = int(pix.bytesperline) or row_bytes
        if bpl < row_bytes:
            raise CameraProtocolError(f"{device}: bytesperline {bpl} < {row_bytes} bytes for "
                                      f"{width} px of {fourcc_str(code)}")
        return PixFormat(width, height, code, bpl, int(pix.sizeimage))


@dataclass(frozen=True, slots=True)
class BufferInfo:
    """What DQBUF said about one filled buffer."""

    index: int
    bytesused: int
    flags: int
    sequence: int
    tv_sec: int
    tv_usec: int

    @staticmethod
    def from_struct(buf: V4L2Buffer) -> BufferInfo:
        return BufferInfo(int(buf.index), int(buf.bytesused), int(buf.flags),
                          int(buf.sequence), int(buf.timestamp.tv_sec),
                          int(buf.timestamp.tv_usec))


def device_timestamp_ns(info: BufferInfo) -> int | None:
    """The buffer timestamp on CLOCK_MONOTONIC in ns, or None if it is not that clock.

    TIMESTAMP_COPY (copied from an output buffer) and UNKNOWN are not the exposure time on
    the host clock, so they are not passed on as device time.
    """
    if info.flags & V4L2_BUF_FLAG_TIMESTAMP_MASK != V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC:
        return None
    if info.tv_sec == 0 and info.tv_usec == 0:
        return None  # a driver that never filled it in
    return info.tv_sec * 1_000_000_000 + info.tv_usec * 1_000


def decode_image(data: bytes | bytearray | memoryview, fmt: PixFormat,
                 bytesused: int) -> tuple[npt.NDArray[np.uint8], bool]:
    """A new (height, width) uint8 grey image from a buffer's bytes, and whether all of
    its pixels arrived. GREY rows are taken as they are, YUYV gives its Y (even) bytes;
    row padding (bytesperline) is skipped. Bytes beyond `bytesused` are zero."""
    total = fmt.bytesperline * fmt.height_px
    valid = max(0, min(bytesused, len(data), total))
    if valid == total:
        plane = np.frombuffer(data, dtype=np.uint8, count=total)  # a view: copied below
    else:
        plane = np.zeros(total, dtype=np.uint8)
        if valid:
            plane[:valid] = np.frombuffer(data, dtype=np.uint8, count=valid)
    rows = plane.reshape(fmt.height_px, fmt.bytesperline)
    if fmt.fourcc == V4L2_PIX_FMT_YUYV:
        image = rows[:, 0:2 * fmt.width_px:2]
    else:
        image = rows[:, :fmt.width_px]
    # one copy out of the (mapped) buffer, which the driver refills once queued again
    return np.array(image, dtype=np.uint8, order="C", copy=True), valid >= fmt.image_bytes


def frame_status(info: BufferInfo, complete: bool) -> FrameStatus:
    if info.flags & V4L2_BUF_FLAG_ERROR:
        return FrameStatus.CORRUPT
    return FrameStatus.OK if complete else FrameStatus.INCOMPLETE


class SequenceUnwrapper:
    """The kernel's 32-bit `sequence` as an ever-growing count.

    It wraps after 497 days at 100 Hz: rare, but a wrap must not look like a restart. A
    driver that does not advance it (some leave it 0) or steps back would give repeated
    numbers; those frames get the next number instead, and the call says so (drops are
    then invisible for that driver).
    """

    __slots__ = ("_last_out", "_last_raw", "_offset")

    def __init__(self) -> None:
        self._offset = 0
        self._last_raw: int | None = None
        self._last_out: int | None = None

    def reset(self) -> None:
        """A new open: count from the kernel's 0 again (like any re-bootstrapped device)."""
        self._offset = 0
        self._last_raw = self._last_out = None

    def restart(self) -> None:
        """STREAMOFF/STREAMON restarts the kernel's count at 0: carry on after the last
        number given out, so one open's numbers never repeat."""
        if self._last_out is not None:
            self._offset = self._last_out + 1
        self._last_raw = None

    def __call__(self, sequence: int) -> tuple[int, bool]:
        """(the frame's number, whether the kernel's sequence advanced as it should)."""
        advanced = True
        if self._last_raw is not None and self._last_out is not None:
            if self._last_raw - sequence > (1 << 31):
                self._offset += 1 << 32
            elif sequence <= self._last_raw:
                advanced = False
                self._offset = self._last_out + 1 - sequence
        self._last_raw = sequence
        self._last_out = self._offset + sequence
        return self._last_out, advanced


def frame_from_buffer(info: BufferInfo, data: bytes | bytearray | memoryview, fmt: PixFormat,
                      seq: int, t_host_ns: int) -> Frame:
    """The `Frame` of one dequeued buffer (a copy: the buffer can be queued again)."""
    image, complete = decode_image(data, fmt, info.bytesused)
    return Frame(seq=seq, t_device_ns=device_timestamp_ns(info), t_host_ns=t_host_ns,
                 image=image, status=frame_status(info, complete))


def os_error_to_camera_error(err: OSError, device: str, what: str) -> CameraError:
    """The camera error of a failed system call `what` on `device`."""
    code = err.errno
    name = errno.errorcode.get(code or 0, str(code))
    text = f"{device}: {what} failed: {err.strerror or err} ({name})"
    if code in _GONE_ERRNOS:
        return CameraDisconnected(f"{device}: device gone ({what}: {name})")
    if what == "open" and code == errno.ENOENT:
        return CameraNotFound(f"{device}: no such device (is the camera plugged in? "
                              "`v4l2-ctl --list-devices` lists them)")
    if code in (errno.EACCES, errno.EPERM):
        return CameraError(f"{text}: permission denied (is the user in the 'video' group?)")
    if code == errno.EBUSY:
        return CameraError(f"{text}: device busy (is another program streaming from it?)")
    if code == errno.ENOTTY and what == "VIDIOC_QUERYCAP":
        return CameraError(f"{device}: not a V4L2 device (VIDIOC_QUERYCAP: ENOTTY)")
    return CameraProtocolError(text)


def check_capabilities(cap: V4L2Capability, device: str) -> None:
    """CameraError naming `device` unless it is a streaming single-planar capture device."""
    caps = int(cap.device_caps) if cap.capabilities & V4L2_CAP_DEVICE_CAPS \
        else int(cap.capabilities)
    card = cap.card.decode(errors="replace")
    if not caps & V4L2_CAP_VIDEO_CAPTURE:
        if caps & V4L2_CAP_VIDEO_CAPTURE_MPLANE:
            raise CameraError(f"{device} ({card}): multi-planar capture only; this backend "
                              "supports single-planar capture devices")
        hint = " (a UVC camera's metadata node: try the neighbouring /dev/videoN)" \
            if caps & V4L2_CAP_META_CAPTURE else ""
        raise CameraError(f"{device} ({card}): not a video capture device "
                          f"(device_caps 0x{caps:08x}){hint}")
    if not caps & V4L2_CAP_STREAMING:
        raise CameraError(f"{device} ({card}): no streaming I/O (read() only); not supported")


def fps_to_timeperframe(fps: float) -> tuple[int, int]:
    """(numerator, denominator) of the frame period for S_PARM, to 1/1000 frame/s."""
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    return 1000, max(1, round(fps * 1000))


# -- the system calls, behind one seam ------------------------------------------------------
IoctlArg = ctypes.Structure | ctypes.c_int


class DeviceIO(Protocol):
    """The system calls the camera makes. `LinuxDeviceIO` is the kernel; the tests run the
    same camera code on a model of it. Failures raise OSError with the kernel's errno."""

    def open(self, path: str) -> int: ...
    def close(self, fd: int) -> None: ...
    def ioctl(self, fd: int, request: int, arg: IoctlArg) -> None: ...
    def mmap(self, fd: int, length: int, offset: int) -> mmap.mmap: ...
    def poll(self, fd: int, timeout_s: float) -> int: ...


class LinuxDeviceIO:
    """The real system calls."""

    def open(self, path: str) -> int:
        # non-blocking: DQBUF must never wait past our own deadline (we poll instead)
        return os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)

    def close(self, fd: int) -> None:
        os.close(fd)

    def ioctl(self, fd: int, request: int, arg: IoctlArg) -> None:
        while True:
            try:
                fcntl.ioctl(fd, request, arg, True)
                return
            except InterruptedError:
                continue  # EINTR: a signal arrived; the call did nothing (cf. libv4l2's xioctl)

    def mmap(self, fd: int, length: int, offset: int) -> mmap.mmap:
        return mmap.mmap(fd, length, flags=mmap.MAP_SHARED,
                         prot=mmap.PROT_READ | mmap.PROT_WRITE, offset=offset)

    def poll(self, fd: int, timeout_s: float) -> int:
        poller = select.poll()
        # no POLLPRI: we subscribe to no V4L2 events, and a stray one would spin us
        poller.register(fd, select.POLLIN)
        # rounded up: never give up before the deadline; EINTR is retried by Python
        events = poller.poll(max(0, math.ceil(timeout_s * 1000)))
        return events[0][1] if events else 0


# -- the camera -----------------------------------------------------------------------------
@dataclass(slots=True)
class _Session:
    """One open of the device node: fd, negotiated format and mapped ring."""

    fd: int
    fmt: PixFormat | None = None
    maps: list[mmap.mmap] | None = None
    streaming: bool = False


class V4L2Camera(Camera):
    """A V4L2 capture device. See the module docstring (and its warning)."""

    backend = "v4l2"

    def __init__(
        self,
        device: str = "/dev/video0",
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        pixel_format: str = "GREY",
        buffers: int = 4,
        reconnect_poll_s: float = 0.25,
        io: DeviceIO | None = None,
    ) -> None:
        super().__init__()
        self.device = str(device)
        if (width is None) != (height is None):
            raise CameraError(f"{self.device}: give both width and height, or neither "
                              f"(got width={width}, height={height})")
        if width is not None and height is not None and not (width > 0 and height > 0):
            raise CameraError(f"{self.device}: width and height must be > 0, "
                              f"got {width}x{height}")
        if fps is not None and not fps > 0:
            raise CameraError(f"{self.device}: fps must be > 0, got {fps}")
        if not 2 <= buffers <= MAX_BUFFERS:
            raise CameraError(f"{self.device}: buffers must be 2..{MAX_BUFFERS}, got {buffers}")
        self.width = width
        self.height = height
        self.fps = fps
        self.pixel_format = pixel_format_code(pixel_format)
        self.buffers = int(buffers)
        self.reconnect_poll_s = float(reconnect_poll_s)
        self._io: DeviceIO = io if io is not None else LinuxDeviceIO()
        self._session: _Session | None = None
        self._opened = False
        self._unwrap = SequenceUnwrapper()
        #: what the device reported at the last open (for diagnostics)
        self.card = ""
        self.driver = ""
        self.bus_info = ""
        self.format: PixFormat | None = None
        self.actual_fps: float | None = None

    # -- Camera hooks -----------------------------------------------------------------
    def _open(self) -> None:
        if self._session is not None:  # opened twice: start afresh, leak nothing
            self._close()
        self._connect()
        self._opened = True

    def _close(self) -> None:
        self._opened = False
        session, self._session = self._session, None
        if session is not None:
            self._teardown(session, device_alive=True)

    def _read_internal(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + max(0.0, timeout_s)
        if not self._opened:
            raise CameraError(f"{self.device}: camera is not open")
        if self._session is None:
            self._reconnect(deadline)
        session = self._session
        assert session is not None and session.fmt is not None and session.maps is not None
        restarted = False
        while True:
            left = deadline - time.monotonic()
            try:
                revents = self._io.poll(session.fd, max(0.0, left))
            except OSError as err:
                self._fail(err, "poll")
            if revents == 0:
                raise CameraTimeout(f"{self.device}: no frame within {timeout_s:.3f} s "
                                    "(is the camera triggered / streaming?)")
            # POLLERR/POLLHUP: DQBUF below tells why (ENODEV after an unplug)
            buf = V4L2Buffer(type=V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=V4L2_MEMORY_MMAP)
            try:
                self._io.ioctl(session.fd, VIDIOC_DQBUF, buf)
            except OSError as err:
                stalled = err.errno == errno.EINVAL or (
                    isinstance(err, BlockingIOError) and bool(revents & select.POLLERR))
                if not isinstance(err, BlockingIOError) and not stalled:
                    self._dqbuf_failed(session, err)
                if stalled:
                    # EINVAL: the queue is not streaming; POLLERR without a buffer: nothing
                    # to wait for. Restart once per read, so a stuck driver is not hammered.
                    if restarted:
                        raise CameraProtocolError(
                            f"{self.device}: VIDIOC_DQBUF: stream not running even after a "
                            f"restart ({errno.errorcode.get(err.errno or 0, err.errno)})"
                        ) from err
                    self._restart_stream(session, f"VIDIOC_DQBUF: {err.strerror}")
                    restarted = True
                if time.monotonic() >= deadline:
                    raise CameraTimeout(f"{self.device}: no frame within {timeout_s:.3f} s "
                                        "(is the camera triggered / streaming?)") from None
                continue  # woken without a buffer ready: wait again
            t_host = host_now_ns()
            return self._take(session, buf, t_host)

    def _dqbuf_failed(self, session: _Session, err: OSError) -> NoReturn:
        if err.errno == errno.EIO:
            # the spec allows the driver to have dequeued a buffer anyway, which would
            # shrink our ring for good: STREAMOFF takes every buffer back
            self._restart_stream(session, f"VIDIOC_DQBUF: EIO ({err.strerror})")
            raise CameraProtocolError(f"{self.device}: VIDIOC_DQBUF: I/O error "
                                      "(signal lost?); stream restarted") from err
        self._fail(err, "VIDIOC_DQBUF")

    # -- frames -----------------------------------------------------------------------
    def _take(self, session: _Session, buf: V4L2Buffer, t_host_ns: int) -> Frame:
        assert session.fmt is not None and session.maps is not None
        info = BufferInfo.from_struct(buf)
        if not 0 <= info.index < len(session.maps):
            raise CameraProtocolError(f"{self.device}: DQBUF returned buffer {info.index} "
                                      f"of {len(session.maps)}")
        seq, advanced = self._unwrap(info.sequence)
        with memoryview(session.maps[info.index]) as view:
            frame = frame_from_buffer(info, view, session.fmt, seq, t_host_ns)
        # the copy is made: give the buffer back before anything else can fail
        self._requeue(session, info.index)
        if not advanced:
            self.count("sequence_not_advancing")
        if frame.t_device_ns is None:
            self.count("no_monotonic_timestamp")
        if info.flags & V4L2_BUF_FLAG_ERROR:
            self.count("buffer_errors")
        elif frame.status is FrameStatus.INCOMPLETE:
            self.count("short_buffers")
        return frame

    def _requeue(self, session: _Session, index: int) -> None:
        """QBUF a buffer whose image is already copied. A failure costs the ring, never
        the frame in hand: a vanished device is released (the next read reopens it), any
        other failure restarts the stream so the buffer is not lost from the ring."""
        buf = V4L2Buffer(index=index, type=V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=V4L2_MEMORY_MMAP)
        try:
            self._io.ioctl(session.fd, VIDIOC_QBUF, buf)
        except OSError as err:
            self.count("qbuf_errors")
            if err.errno in _GONE_ERRNOS:
                self._release_lost(session, "VIDIOC_QBUF", gone=True)
                return
            with contextlib.suppress(CameraError):
                self._restart_stream(session, f"VIDIOC_QBUF: {err}")

    # -- connection -------------------------------------------------------------------
    def _connect(self) -> None:
        try:
            fd = self._io.open(self.device)
        except OSError as err:
            raise os_error_to_camera_error(err, self.device, "open") from err
        session = _Session(fd)
        try:
            self._configure(session)
            self._map_buffers(session)
            self._start(session)
        except BaseException as err:
            gone = isinstance(err, CameraDisconnected)
            self._teardown(session, device_alive=not gone)
            raise
        self._session = session
        self._unwrap.reset()

    def _call(self, session: _Session, request: int, arg: IoctlArg, what: str) -> None:
        try:
            self._io.ioctl(session.fd, request, arg)
        except OSError as err:
            raise os_error_to_camera_error(err, self.device, what) from err

    def _configure(self, session: _Session) -> None:
        cap = V4L2Capability()
        self._call(session, VIDIOC_QUERYCAP, cap, "VIDIOC_QUERYCAP")
        check_capabilities(cap, self.device)
        card = cap.card.decode(errors="replace")
        if self.card and card != self.card:
            _log.warning("%s: now %r, was %r", self.device, card, self.card)
            self.count("reconnect_other_card")
        self.card = card
        self.driver = cap.driver.decode(errors="replace")
        self.bus_info = cap.bus_info.decode(errors="replace")
        session.fmt = self._negotiate_format(session)
        self.format = session.fmt
        if self.fps is not None:
            self.actual_fps = self._set_fps(session, self.fps)

    def _negotiate_format(self, session: _Session) -> PixFormat:
        current = V4L2Format(type=V4L2_BUF_TYPE_VIDEO_CAPTURE)
        self._call(session, VIDIOC_G_FMT, current, "VIDIOC_G_FMT")
        width = self.width if self.width is not None else int(current.fmt.pix.width)
        height = self.height if self.height is not None else int(current.fmt.pix.height)
        for code in format_preference(self.pixel_format):
            fmt = V4L2Format(type=V4L2_BUF_TYPE_VIDEO_CAPTURE)
            fmt.fmt.pix.width, fmt.fmt.pix.height = width, height
            fmt.fmt.pix.pixelformat = code
            fmt.fmt.pix.field = V4L2_FIELD_NONE  # progressive; an interlaced pair is no use
            try:
                self._io.ioctl(session.fd, VIDIOC_S_FMT, fmt)
            except OSError as err:
                if err.errno == errno.EINVAL:
                    continue  # old drivers refuse an unknown format instead of adjusting it
                raise os_error_to_camera_error(err, self.device, "VIDIOC_S_FMT") from err
            if int(fmt.fmt.pix.pixelformat) != code:
                continue  # the driver substituted a format of its own
            got = PixFormat.from_struct(fmt, self.device)
            if (got.width_px, got.height_px) != (width, height):
                raise CameraError(
                    f"{self.device}: {width}x{height} {fourcc_str(code)} not supported; the "
                    f"driver offers {got.width_px}x{got.height_px} (set camera width/height)")
            if int(fmt.fmt.pix.field) not in (V4L2_FIELD_ANY, V4L2_FIELD_NONE):
                raise CameraError(f"{self.device}: only interlaced video (field "
                                  f"{int(fmt.fmt.pix.field)}); not supported")
            if code != self.pixel_format:
                _log.warning("%s: %s not offered, using %s (its Y channel)", self.device,
                             fourcc_str(self.pixel_format), fourcc_str(code))
            _log.info("%s (%s): %dx%d %s, %d bytes per line", self.device, self.card,
                      got.width_px, got.height_px, fourcc_str(code), got.bytesperline)
            return got
        offered = ", ".join(self._enum_formats(session)) or "none listed"
        raise CameraError(f"{self.device}: format not supported: neither GREY nor YUYV at "
                          f"{width}x{height} (the device offers: {offered})")

    def _enum_formats(self, session: _Session) -> list[str]:
        names: list[str] = []
        for index in range(64):  # bounded: a broken driver must not loop us forever
            desc = V4L2FmtDesc(index=index, type=V4L2_BUF_TYPE_VIDEO_CAPTURE)
            try:
                self._io.ioctl(session.fd, VIDIOC_ENUM_FMT, desc)
            except OSError:
                break  # EINVAL ends the list
            names.append(fourcc_str(int(desc.pixelformat)))
        return names

    def _set_fps(self, session: _Session, fps: float) -> float | None:
        parm = V4L2StreamParm(type=V4L2_BUF_TYPE_VIDEO_CAPTURE)
        try:
            self._io.ioctl(session.fd, VIDIOC_G_PARM, parm)
        except OSError as err:
            if err.errno not in (errno.ENOTTY, errno.EINVAL):
                raise os_error_to_camera_error(err, self.device, "VIDIOC_G_PARM") from err
            parm.parm.capture.capability = 0  # no G_PARM at all: no frame-rate control
        if not parm.parm.capture.capability & V4L2_CAP_TIMEPERFRAME:
            raise CameraError(f"{self.device}: the driver cannot set the frame rate "
                              f"(fps={fps}); leave fps unset")
        num, den = fps_to_timeperframe(fps)
        parm.parm.capture.timeperframe.numerator = num
        parm.parm.capture.timeperframe.denominator = den
        self._call(session, VIDIOC_S_PARM, parm, "VIDIOC_S_PARM")
        tpf = parm.parm.capture.timeperframe
        if tpf.numerator == 0 or tpf.denominator == 0:
            return None
        actual = tpf.denominator / tpf.numerator
        if abs(actual - fps) > 1e-3 * fps:
            # drivers round to a rate they have; the trigger, not this, paces a triggered rig
            _log.warning("%s: asked for %.3f frame/s, the driver set %.3f", self.device, fps,
                         actual)
            self.count("fps_adjusted")
        return actual

    def _map_buffers(self, session: _Session) -> None:
        req = V4L2RequestBuffers(count=self.buffers, type=V4L2_BUF_TYPE_VIDEO_CAPTURE,
                                 memory=V4L2_MEMORY_MMAP)
        self._call(session, VIDIOC_REQBUFS, req, "VIDIOC_REQBUFS")
        if req.count < 2:
            raise CameraError(f"{self.device}: driver granted {req.count} mmap buffers "
                              "(need at least 2)")
        session.maps = []
        assert session.fmt is not None
        for index in range(req.count):
            buf = V4L2Buffer(index=index, type=V4L2_BUF_TYPE_VIDEO_CAPTURE,
                             memory=V4L2_MEMORY_MMAP)
            self._call(session, VIDIOC_QUERYBUF, buf, "VIDIOC_QUERYBUF")
            if buf.length < session.fmt.image_bytes:
                raise CameraProtocolError(f"{self.device}: buffer {index} holds {buf.length} "
                                          f"bytes, the image needs {session.fmt.image_bytes}")
            try:
                session.maps.append(self._io.mmap(session.fd, buf.length, buf.m.offset))
            except OSError as err:
                raise os_error_to_camera_error(err, self.device, "mmap") from err

    def _start(self, session: _Session) -> None:
        assert session.maps is not None
        for index in range(len(session.maps)):
            buf = V4L2Buffer(index=index, type=V4L2_BUF_TYPE_VIDEO_CAPTURE,
                             memory=V4L2_MEMORY_MMAP)
            self._call(session, VIDIOC_QBUF, buf, "VIDIOC_QBUF")
        self._call(session, VIDIOC_STREAMON, ctypes.c_int(V4L2_BUF_TYPE_VIDEO_CAPTURE),
                   "VIDIOC_STREAMON")
        session.streaming = True

    def _restart_stream(self, session: _Session, why: str) -> None:
        """STREAMOFF (which returns every buffer to us), queue them all, STREAMON. If that
        fails the session is released and the next read reopens the device."""
        _log.warning("%s: %s: restarting the stream", self.device, why)
        self.count("stream_restarts")
        try:
            self._call(session, VIDIOC_STREAMOFF, ctypes.c_int(V4L2_BUF_TYPE_VIDEO_CAPTURE),
                       "VIDIOC_STREAMOFF")
            session.streaming = False
            self._start(session)
        except CameraDisconnected:
            self._lost(session, "restarting the stream")
        except CameraError:
            self._release_lost(session, "restarting the stream", gone=False)
            raise
        self._unwrap.restart()

    def _teardown(self, session: _Session, device_alive: bool) -> None:
        """Stop, unmap, free, close; never raises (the device may be gone)."""
        if device_alive and session.streaming:
            with contextlib.suppress(OSError):
                self._io.ioctl(session.fd, VIDIOC_STREAMOFF,
                               ctypes.c_int(V4L2_BUF_TYPE_VIDEO_CAPTURE))
        session.streaming = False
        for m in session.maps or []:
            with contextlib.suppress(BufferError, OSError, ValueError):
                m.close()
        if device_alive and session.maps is not None:
            with contextlib.suppress(OSError):
                self._io.ioctl(session.fd, VIDIOC_REQBUFS, V4L2RequestBuffers(
                    count=0, type=V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=V4L2_MEMORY_MMAP))
        session.maps = None
        with contextlib.suppress(OSError):
            self._io.close(session.fd)

    def _fail(self, err: OSError, what: str) -> NoReturn:
        mapped = os_error_to_camera_error(err, self.device, what)
        if isinstance(mapped, CameraDisconnected) and self._session is not None:
            self._release_lost(self._session, what, gone=True)
        raise mapped from err

    def _release_lost(self, session: _Session, what: str, gone: bool) -> None:
        """Forget a session whose device is gone (or whose stream cannot be restarted);
        the next read reopens the device."""
        if self._session is session:
            self._session = None
        self._teardown(session, device_alive=not gone)
        self.state = CameraState.DISCONNECTED if gone else CameraState.ERROR
        self.count("disconnects" if gone else "stream_failures")
        _log.warning("%s: %s (%s); will reopen it", self.device,
                     "device gone" if gone else "stream failed", what)

    def _lost(self, session: _Session, what: str) -> NoReturn:
        self._release_lost(session, what, gone=True)
        raise CameraDisconnected(f"{self.device}: device gone ({what})")

    def _reconnect(self, deadline: float) -> None:
        """Reopen the same path until `deadline`, with the same configuration."""

        def connect() -> bool:
            self._connect()
            return self._session is not None

        self.poll_reconnect(deadline, connect, poll_s=self.reconnect_poll_s,
                            still_gone=f"{self.device}: still gone (reopening it)",
                            back=f"{self.device}: reopened ({self.card})")
