"""The `v4l2` camera backend.

This machine has no /dev/video* device, so two kinds of test:

* against the real system: struct layouts and ioctl numbers (the kernel's documented values,
  and linux/videodev2.h compiled by gcc when present), opening a missing path and a file
  that is not a V4L2 device (/dev/null, a regular file);
* the camera's whole open/stream/read/close path against `KernelTwin`, a model of the
  kernel's V4L2 mmap-streaming ioctls written here from the V4L2 specification. It gets the
  driver's real ctypes structures and request numbers (and checks that the size encoded in
  each request is the size of the structure passed), and hands out real (anonymous) mmap
  buffers. It is a model by the driver's author, not the kernel: it shows the driver does
  what its author believes the kernel wants, not that the kernel agrees.
"""

from __future__ import annotations

import ctypes
import errno
import mmap
import os
import platform
import select
import shutil
import subprocess
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from drivers.camera import CameraState, FrameStatus, open_camera
from drivers.camera import v4l2 as v
from drivers.camera.errors import (
    CameraDisconnected,
    CameraError,
    CameraNotFound,
    CameraProtocolError,
    CameraTimeout,
)

LP64_X86 = platform.machine() == "x86_64" and ctypes.sizeof(ctypes.c_void_p) == 8
GREY, YUYV, MJPG = v.fourcc("GREY"), v.fourcc("YUYV"), v.fourcc("MJPG")


# == the kernel model ======================================================================
@dataclass
class TwinDevice:
    """One emulated /dev/videoN and its driver's choices."""

    card: str = "Twin Cam"
    caps: int = v.V4L2_CAP_VIDEO_CAPTURE | v.V4L2_CAP_STREAMING
    formats: tuple[int, ...] = (GREY,)
    sizes: tuple[tuple[int, int], ...] = ((64, 48),)
    row_padding: int = 0  # bytes after each row (bytesperline > width * bpp)
    rates: tuple[int, ...] = (30, 100)  # frame/s the driver can set; () = no S_PARM
    max_buffers: int = 32
    einval_unknown_format: bool = False  # old drivers refuse instead of substituting
    timestamp_flags: int = v.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC
    present: bool = True
    # state
    fmt: tuple[int, int, int] = (0, 0, 0)  # width, height, fourcc
    fps: int = 30
    maps: list[mmap.mmap] = field(default_factory=list)
    queued: deque[int] = field(default_factory=deque)
    done: deque[tuple[int, int, int, int, int]] = field(default_factory=deque)
    streaming: bool = False
    sequence: int = 0
    sequence_stuck: bool = False  # a driver that never fills in `sequence`
    streamon_ignored: bool = False  # a broken driver: STREAMON succeeds, nothing streams
    dropped: int = 0  # frames the "hardware" had no free buffer for
    owner: int | None = None  # the fd that allocated buffers
    fail_next: dict[int, int] = field(default_factory=dict)  # request -> errno, once
    fail_open: int | None = None  # errno of the next open(), once
    calls: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        w, h = self.sizes[0]
        self.fmt = (w, h, self.formats[0])

    @property
    def bpp(self) -> int:
        return 2 if self.fmt[2] == YUYV else 1

    @property
    def bytesperline(self) -> int:
        return self.fmt[0] * self.bpp + self.row_padding

    @property
    def sizeimage(self) -> int:
        return self.bytesperline * self.fmt[1]

    # -- the "sensor" ---------------------------------------------------------------------
    def produce(self, payload: bytes, *, bytesused: int | None = None, flags: int = 0,
                t_ns: int | None = None) -> int:
        """One frame from the hardware; returns its sequence number. Without a queued
        buffer the frame is lost, and `sequence` still counts it (as vb2 drivers do)."""
        assert self.streaming
        seq = self.sequence
        self.sequence += 1
        if not self.queued:
            self.dropped += 1
            return seq
        index = self.queued.popleft()
        buf = self.maps[index]
        buf[: len(payload)] = payload
        t = time.monotonic_ns() if t_ns is None else t_ns
        used = len(payload) if bytesused is None else bytesused
        self.done.append((index, used, flags | self.timestamp_flags,
                          0 if self.sequence_stuck else seq, t))
        return seq

    def grey_payload(self, image: np.ndarray) -> bytes:
        """`image` laid out as this device sends it (its format, row padding)."""
        h, w = image.shape
        assert (w, h) == self.fmt[:2]
        if self.fmt[2] == YUYV:
            rows = np.zeros((h, 2 * w), np.uint8)
            rows[:, 0::2] = image
            rows[:, 1::2] = 128  # chroma the driver must drop
        else:
            rows = image.astype(np.uint8)
        pad = np.full((h, self.row_padding), 0xEE, np.uint8)
        return np.hstack([rows, pad]).tobytes()


class KernelTwin:
    """`DeviceIO` over emulated devices (paths -> TwinDevice)."""

    PAGE = mmap.PAGESIZE

    def __init__(self, devices: dict[str, TwinDevice]) -> None:
        self.devices = devices
        self.fds: dict[int, str] = {}
        self._next_fd = 100

    def _dev(self, fd: int) -> TwinDevice:
        if fd not in self.fds:
            raise OSError(errno.EBADF, "bad fd")
        dev = self.devices[self.fds[fd]]
        if not dev.present:
            raise OSError(errno.ENODEV, "No such device")
        return dev

    # -- DeviceIO -----------------------------------------------------------------------
    def open(self, path: str) -> int:
        dev = self.devices.get(path)
        if dev is None or not dev.present:
            raise OSError(errno.ENOENT, "No such file or directory", path)
        if dev.fail_open is not None:
            code, dev.fail_open = dev.fail_open, None
            raise OSError(code, os.strerror(code), path)
        fd = self._next_fd
        self._next_fd += 1
        self.fds[fd] = path
        return fd

    def close(self, fd: int) -> None:
        path = self.fds.pop(fd)
        dev = self.devices[path]
        if dev.owner == fd:  # the kernel frees the queue on the last close
            dev.streaming, dev.owner = False, None
            dev.queued.clear()
            dev.done.clear()
            dev.maps = []

    def mmap(self, fd: int, length: int, offset: int) -> mmap.mmap:
        dev = self._dev(fd)
        index, rest = divmod(offset, self._buf_span(dev))
        assert rest == 0 and 0 <= index < len(dev.maps) and length == len(dev.maps[index])
        return dev.maps[index]

    def poll(self, fd: int, timeout_s: float) -> int:
        dev = self.devices[self.fds[fd]]
        if not dev.present:
            return select.POLLERR | select.POLLHUP
        if dev.done:
            return select.POLLIN
        if not dev.streaming or not dev.queued:
            return select.POLLERR
        time.sleep(timeout_s)  # nothing will arrive: this model has no clock of its own
        return 0

    def _buf_span(self, dev: TwinDevice) -> int:
        return -(-dev.sizeimage // self.PAGE) * self.PAGE

    def ioctl(self, fd: int, request: int, arg: v.IoctlArg) -> None:
        dev = self._dev(fd)
        # the size field of the request must be the size of what is passed
        assert (request >> 16) & 0x3FFF == ctypes.sizeof(arg), hex(request)
        name = {getattr(v, n): n for n in dir(v) if n.startswith("VIDIOC_")}.get(request)
        if name is None:
            raise OSError(errno.ENOTTY, "Inappropriate ioctl for device")
        dev.calls.append(name)
        if request in dev.fail_next:
            raise OSError(dev.fail_next.pop(request), "injected")
        getattr(self, "_" + name.lower())(dev, fd, arg)

    # -- the ioctls -----------------------------------------------------------------------
    def _vidioc_querycap(self, dev: TwinDevice, fd: int, cap: v.V4L2Capability) -> None:
        cap.driver, cap.card, cap.bus_info = b"twin", dev.card.encode(), b"usb-0000:00:14.0-1"
        cap.capabilities = dev.caps | v.V4L2_CAP_DEVICE_CAPS
        cap.device_caps = dev.caps

    def _vidioc_enum_fmt(self, dev: TwinDevice, fd: int, desc: v.V4L2FmtDesc) -> None:
        if desc.index >= len(dev.formats):
            raise OSError(errno.EINVAL, "Invalid argument")
        desc.pixelformat = dev.formats[desc.index]

    def _fill_fmt(self, dev: TwinDevice, fmt: v.V4L2Format) -> None:
        pix = fmt.fmt.pix
        pix.width, pix.height, pix.pixelformat = dev.fmt
        pix.field = v.V4L2_FIELD_NONE
        pix.bytesperline, pix.sizeimage = dev.bytesperline, dev.sizeimage

    def _vidioc_g_fmt(self, dev: TwinDevice, fd: int, fmt: v.V4L2Format) -> None:
        assert fmt.type == v.V4L2_BUF_TYPE_VIDEO_CAPTURE
        self._fill_fmt(dev, fmt)

    def _vidioc_s_fmt(self, dev: TwinDevice, fd: int, fmt: v.V4L2Format) -> None:
        assert fmt.type == v.V4L2_BUF_TYPE_VIDEO_CAPTURE
        if dev.maps:
            raise OSError(errno.EBUSY, "Device or resource busy")
        pix = fmt.fmt.pix
        code = int(pix.pixelformat)
        if code not in dev.formats:
            if dev.einval_unknown_format:
                raise OSError(errno.EINVAL, "Invalid argument")
            code = dev.formats[0]
        w, h = min(dev.sizes, key=lambda s: abs(s[0] - pix.width) + abs(s[1] - pix.height))
        dev.fmt = (w, h, code)
        self._fill_fmt(dev, fmt)

    def _vidioc_g_parm(self, dev: TwinDevice, fd: int, parm: v.V4L2StreamParm) -> None:
        cap = parm.parm.capture
        cap.capability = v.V4L2_CAP_TIMEPERFRAME if dev.rates else 0
        cap.timeperframe.numerator, cap.timeperframe.denominator = 1, dev.fps

    def _vidioc_s_parm(self, dev: TwinDevice, fd: int, parm: v.V4L2StreamParm) -> None:
        tpf = parm.parm.capture.timeperframe
        want = tpf.denominator / tpf.numerator
        dev.fps = min(dev.rates, key=lambda r: abs(r - want))
        self._vidioc_g_parm(dev, fd, parm)

    def _vidioc_reqbufs(self, dev: TwinDevice, fd: int, req: v.V4L2RequestBuffers) -> None:
        assert req.memory == v.V4L2_MEMORY_MMAP
        if dev.streaming:
            raise OSError(errno.EBUSY, "Device or resource busy")
        dev.queued.clear()
        dev.done.clear()
        dev.maps = [mmap.mmap(-1, self._buf_span(dev))
                    for _ in range(min(req.count, dev.max_buffers))]
        dev.owner = fd if dev.maps else None
        req.count = len(dev.maps)

    def _vidioc_querybuf(self, dev: TwinDevice, fd: int, buf: v.V4L2Buffer) -> None:
        if buf.index >= len(dev.maps):
            raise OSError(errno.EINVAL, "Invalid argument")
        buf.length = self._buf_span(dev)
        buf.m.offset = buf.index * self._buf_span(dev)

    def _vidioc_qbuf(self, dev: TwinDevice, fd: int, buf: v.V4L2Buffer) -> None:
        index = int(buf.index)
        if index >= len(dev.maps) or index in dev.queued or \
                any(d[0] == index for d in dev.done):
            raise OSError(errno.EINVAL, "Invalid argument")
        dev.queued.append(index)

    def _vidioc_dqbuf(self, dev: TwinDevice, fd: int, buf: v.V4L2Buffer) -> None:
        if not dev.streaming:
            raise OSError(errno.EINVAL, "Invalid argument")
        if not dev.done:
            raise OSError(errno.EAGAIN, "Resource temporarily unavailable")
        index, used, flags, seq, t_ns = dev.done.popleft()
        buf.index, buf.bytesused, buf.flags, buf.sequence = index, used, flags, seq
        buf.timestamp.tv_sec, rest_ns = divmod(t_ns, 1_000_000_000)
        buf.timestamp.tv_usec = rest_ns // 1000
        buf.length = len(dev.maps[index])

    def _vidioc_streamon(self, dev: TwinDevice, fd: int, arg: ctypes.c_int) -> None:
        assert arg.value == v.V4L2_BUF_TYPE_VIDEO_CAPTURE
        dev.streaming, dev.sequence = not dev.streamon_ignored, 0

    def _vidioc_streamoff(self, dev: TwinDevice, fd: int, arg: ctypes.c_int) -> None:
        dev.streaming = False
        dev.queued.clear()
        dev.done.clear()  # every buffer goes back to the application, dequeued


def twin_camera(dev: TwinDevice | None = None, path: str = "/dev/video7",
                **options: object) -> tuple[v.V4L2Camera, TwinDevice, KernelTwin]:
    dev = dev or TwinDevice()
    kernel = KernelTwin({path: dev})
    cam = v.V4L2Camera(device=path, io=kernel, reconnect_poll_s=0.001, **options)  # type: ignore[arg-type]
    return cam, dev, kernel


def state_of(cam: v.V4L2Camera) -> CameraState:
    return cam.state  # read afresh (mypy keeps a narrowed attribute across calls)


def ramp(w: int = 64, h: int = 48, k: int = 0) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return ((xx * 3 + yy * 5 + k * 7) % 256).astype(np.uint8)


# == layouts and numbers, checked against the kernel's =====================================
#: from linux/videodev2.h on x86_64 (as `gcc` computes them; see also the compiled check)
KERNEL_X86_64 = {
    "VIDIOC_QUERYCAP": 0x80685600, "VIDIOC_ENUM_FMT": 0xC0405602, "VIDIOC_G_FMT": 0xC0D05604,
    "VIDIOC_S_FMT": 0xC0D05605, "VIDIOC_REQBUFS": 0xC0145608, "VIDIOC_QUERYBUF": 0xC0585609,
    "VIDIOC_QBUF": 0xC058560F, "VIDIOC_DQBUF": 0xC0585611, "VIDIOC_STREAMON": 0x40045612,
    "VIDIOC_STREAMOFF": 0x40045613, "VIDIOC_G_PARM": 0xC0CC5615, "VIDIOC_S_PARM": 0xC0CC5616,
}
SIZES_X86_64 = {"V4L2Buffer": 88, "V4L2Format": 208, "V4L2Capability": 104,
                "V4L2RequestBuffers": 20, "V4L2StreamParm": 204, "V4L2FmtDesc": 64,
                "V4L2PixFormat": 48}


@pytest.mark.skipif(not LP64_X86, reason="the documented values are those of x86_64")
def test_ioctl_numbers_and_struct_sizes_are_the_kernels() -> None:
    for name, value in KERNEL_X86_64.items():
        assert getattr(v, name) == value, name
    for name, size in SIZES_X86_64.items():
        assert ctypes.sizeof(getattr(v, name)) == size, name
    # the fields the driver reads, where the kernel has them
    assert v.V4L2Buffer.timestamp.offset == 24 and v.V4L2Buffer.sequence.offset == 56
    assert v.V4L2Buffer.m.offset == 64 and v.V4L2Buffer.length.offset == 72
    assert v.V4L2Format.fmt.offset == 8


def test_ioc_macro() -> None:
    assert v.ioc(v.IOC_READ, "V", 0, 104) == 0x80685600
    assert v.ioc(v.IOC_READ | v.IOC_WRITE, "V", 17, 88) == 0xC0585611
    assert v.iow("V", 18, ctypes.c_int) == (1 << 30) | (4 << 16) | (0x56 << 8) | 18
    with pytest.raises(ValueError, match="14 bits"):
        v.ioc(v.IOC_READ, "V", 1, 1 << 14)


HEADER = Path("/usr/include/linux/videodev2.h")
C_PROGRAM = r"""
#include <stdio.h>
#include <stddef.h>
#include <linux/videodev2.h>
#define P(x) printf(#x " %lu\n", (unsigned long)(x))
int main(void) {
  P(VIDIOC_QUERYCAP); P(VIDIOC_ENUM_FMT); P(VIDIOC_G_FMT); P(VIDIOC_S_FMT);
  P(VIDIOC_REQBUFS); P(VIDIOC_QUERYBUF); P(VIDIOC_QBUF); P(VIDIOC_DQBUF);
  P(VIDIOC_STREAMON); P(VIDIOC_STREAMOFF); P(VIDIOC_G_PARM); P(VIDIOC_S_PARM);
  P(sizeof(struct v4l2_buffer)); P(sizeof(struct v4l2_format));
  P(sizeof(struct v4l2_capability)); P(sizeof(struct v4l2_requestbuffers));
  P(sizeof(struct v4l2_streamparm)); P(sizeof(struct v4l2_fmtdesc));
  P(offsetof(struct v4l2_buffer, timestamp)); P(offsetof(struct v4l2_buffer, sequence));
  P(offsetof(struct v4l2_buffer, m)); P(offsetof(struct v4l2_buffer, length));
  P(offsetof(struct v4l2_format, fmt)); P(offsetof(struct v4l2_captureparm, timeperframe));
  P(V4L2_PIX_FMT_GREY); P(V4L2_PIX_FMT_YUYV); P(V4L2_BUF_FLAG_ERROR);
  P(V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC); P(V4L2_BUF_FLAG_TIMESTAMP_MASK);
  P(V4L2_CAP_VIDEO_CAPTURE); P(V4L2_CAP_STREAMING); P(V4L2_CAP_DEVICE_CAPS);
  P(V4L2_CAP_TIMEPERFRAME); P(V4L2_CAP_VIDEO_CAPTURE_MPLANE); P(V4L2_CAP_META_CAPTURE);
  return 0;
}
"""


def test_layouts_match_the_installed_kernel_header(tmp_path: Path) -> None:
    """The header of this machine, compiled: whatever the architecture."""
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None or not HEADER.exists():
        pytest.skip("needs a C compiler and linux/videodev2.h (linux-libc-dev)")
    src = tmp_path / "v4l2_layout.c"
    src.write_text(C_PROGRAM)
    exe = tmp_path / "v4l2_layout"
    subprocess.run([gcc, str(src), "-o", str(exe)], check=True, capture_output=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout
    got = {k: int(x) for k, x in (line.rsplit(maxsplit=1) for line in out.splitlines())}
    ours = {
        **{n: getattr(v, n) for n in KERNEL_X86_64},
        "sizeof(struct v4l2_buffer)": ctypes.sizeof(v.V4L2Buffer),
        "sizeof(struct v4l2_format)": ctypes.sizeof(v.V4L2Format),
        "sizeof(struct v4l2_capability)": ctypes.sizeof(v.V4L2Capability),
        "sizeof(struct v4l2_requestbuffers)": ctypes.sizeof(v.V4L2RequestBuffers),
        "sizeof(struct v4l2_streamparm)": ctypes.sizeof(v.V4L2StreamParm),
        "sizeof(struct v4l2_fmtdesc)": ctypes.sizeof(v.V4L2FmtDesc),
        "offsetof(struct v4l2_buffer, timestamp)": v.V4L2Buffer.timestamp.offset,
        "offsetof(struct v4l2_buffer, sequence)": v.V4L2Buffer.sequence.offset,
        "offsetof(struct v4l2_buffer, m)": v.V4L2Buffer.m.offset,
        "offsetof(struct v4l2_buffer, length)": v.V4L2Buffer.length.offset,
        "offsetof(struct v4l2_format, fmt)": v.V4L2Format.fmt.offset,
        "offsetof(struct v4l2_captureparm, timeperframe)": v.V4L2CaptureParm.timeperframe.offset,
        **{n: getattr(v, n) for n in (
            "V4L2_PIX_FMT_GREY", "V4L2_PIX_FMT_YUYV", "V4L2_BUF_FLAG_ERROR",
            "V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC", "V4L2_BUF_FLAG_TIMESTAMP_MASK",
            "V4L2_CAP_VIDEO_CAPTURE", "V4L2_CAP_STREAMING", "V4L2_CAP_DEVICE_CAPS",
            "V4L2_CAP_TIMEPERFRAME", "V4L2_CAP_VIDEO_CAPTURE_MPLANE", "V4L2_CAP_META_CAPTURE")},
    }
    assert got == ours


def test_fourcc() -> None:
    assert v.fourcc("GREY") == 0x59455247 == v.V4L2_PIX_FMT_GREY
    assert v.fourcc("YUYV") == 0x56595559
    assert v.fourcc_str(v.fourcc("MJPG")) == "MJPG"
    assert v.fourcc_str(0x00000001) == "????"
    with pytest.raises(ValueError, match="four characters"):
        v.fourcc("Y8")


def test_pixel_format_names() -> None:
    for name in ("GREY", "grey", "Y8", "Mono8", "Y800"):
        assert v.pixel_format_code(name) == GREY
    assert v.pixel_format_code("YUYV") == YUYV
    with pytest.raises(CameraError, match=r"'MJPG' not supported \(known: GREY"):
        v.pixel_format_code("MJPG")
    assert v.format_preference(GREY) == (GREY, YUYV)
    assert v.format_preference(YUYV) == (YUYV, GREY)


def test_fps_to_timeperframe() -> None:
    assert v.fps_to_timeperframe(100.0) == (1000, 100_000)
    assert v.fps_to_timeperframe(29.97) == (1000, 29_970)
    with pytest.raises(ValueError):
        v.fps_to_timeperframe(0.0)


# == buffer -> frame =======================================================================
def grey_fmt(w: int = 5, h: int = 3, bpl: int = 8) -> v.PixFormat:
    return v.PixFormat(w, h, GREY, bpl, bpl * h)


def info(bytesused: int, flags: int = v.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC, seq: int = 0,
         sec: int = 12, usec: int = 345_678) -> v.BufferInfo:
    return v.BufferInfo(0, bytesused, flags, seq, sec, usec)


def test_grey_rows_skip_the_line_padding() -> None:
    fmt = grey_fmt()
    data = bytes(range(24))  # 3 rows of 8 bytes; 5 pixels each
    image, complete = v.decode_image(data, fmt, 24)
    assert complete and image.shape == (3, 5) and image.flags.c_contiguous
    assert image.tolist() == [[0, 1, 2, 3, 4], [8, 9, 10, 11, 12], [16, 17, 18, 19, 20]]
    image.fill(0)  # a copy: writable, and the buffer is untouched
    assert data[0:2] == b"\x00\x01"


def test_last_row_padding_is_not_needed() -> None:
    fmt = grey_fmt()
    assert fmt.image_bytes == 8 * 2 + 5
    _, complete = v.decode_image(bytes(24), fmt, 21)
    assert complete
    image, complete = v.decode_image(bytes(range(1, 25)), fmt, 20)
    assert not complete
    assert image[2].tolist() == [17, 18, 19, 20, 0]  # the byte that did not come is zero


def test_short_buffer_is_incomplete_and_zero_filled() -> None:
    fmt = grey_fmt()
    frame = v.frame_from_buffer(info(10), bytes(range(1, 25)), fmt, seq=7, t_host_ns=99)
    assert frame.status is FrameStatus.INCOMPLETE
    assert frame.image[0].tolist() == [1, 2, 3, 4, 5]
    assert frame.image[1].tolist() == [9, 10, 0, 0, 0] and not frame.image[2].any()


def test_yuyv_gives_its_y_channel() -> None:
    w, h = 4, 2
    bpl = 2 * w + 4
    fmt = v.PixFormat(w, h, YUYV, bpl, bpl * h)
    y = np.array([[10, 20, 30, 40], [50, 60, 70, 80]], np.uint8)
    rows = np.full((h, bpl), 0xEE, np.uint8)
    rows[:, 0:2 * w:2] = y
    rows[:, 1:2 * w:2] = [[100, 200, 101, 201]] * h  # U0 V0 U1 V1
    image, complete = v.decode_image(rows.tobytes(), fmt, bpl * h)
    assert complete and np.array_equal(image, y)


def test_error_flag_is_corrupt_even_when_complete() -> None:
    flags = v.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | v.V4L2_BUF_FLAG_ERROR
    frame = v.frame_from_buffer(info(24, flags), bytes(24), grey_fmt(), 0, 0)
    assert frame.status is FrameStatus.CORRUPT
    assert v.frame_from_buffer(info(24), bytes(24), grey_fmt(), 0, 0).status is FrameStatus.OK


def test_monotonic_timestamp_only() -> None:
    assert v.device_timestamp_ns(info(0)) == 12_345_678_000
    soe = v.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | v.V4L2_BUF_FLAG_TSTAMP_SRC_SOE
    assert v.device_timestamp_ns(info(0, soe)) == 12_345_678_000
    assert v.device_timestamp_ns(info(0, v.V4L2_BUF_FLAG_TIMESTAMP_COPY)) is None
    assert v.device_timestamp_ns(info(0, v.V4L2_BUF_FLAG_TIMESTAMP_UNKNOWN)) is None
    assert v.device_timestamp_ns(info(0, sec=0, usec=0)) is None
    frame = v.frame_from_buffer(info(24, seq=3), bytes(24), grey_fmt(), 3, 13_000_000_000)
    assert frame.t_device_ns == 12_345_678_000 and frame.t_ns == 12_345_678_000


def test_buffer_info_from_the_kernel_struct() -> None:
    buf = v.V4L2Buffer(index=2, bytesused=3072, flags=0x2041, sequence=4_000_000_000)
    buf.timestamp.tv_sec, buf.timestamp.tv_usec = 5, 6
    raw = bytes(buf)  # what the kernel wrote: parse from bytes, as ioctl hands them back
    parsed = v.BufferInfo.from_struct(v.V4L2Buffer.from_buffer_copy(raw))
    assert parsed == v.BufferInfo(2, 3072, 0x2041, 4_000_000_000, 5, 6)


def test_sequence_unwrap_restart_and_reset() -> None:
    u = v.SequenceUnwrapper()
    assert [u(s) for s in (2**32 - 2, 2**32 - 1, 0, 1)] == [
        (2**32 - 2, True), (2**32 - 1, True), (2**32, True), (2**32 + 1, True)]
    u.restart()  # STREAMOFF/ON: the kernel counts from 0 again; we carry on
    assert [u(0), u(1), u(3)] == [(2**32 + 2, True), (2**32 + 3, True), (2**32 + 5, True)]
    u.reset()
    assert u(5) == (5, True)


def test_sequence_that_does_not_advance_still_gives_unique_numbers() -> None:
    u = v.SequenceUnwrapper()
    assert [u(0) for _ in range(4)] == [(0, True), (1, False), (2, False), (3, False)]
    u.reset()
    # a step back (not a wrap) continues after the last number given out
    assert [u(10), u(11), u(4), u(5)] == [(10, True), (11, True), (12, False), (13, True)]


# == errors ================================================================================
@pytest.mark.parametrize(("code", "what", "cls", "text"), [
    (errno.ENODEV, "VIDIOC_DQBUF", CameraDisconnected, "device gone"),
    (errno.ENXIO, "open", CameraDisconnected, "device gone"),
    (errno.ENOENT, "open", CameraNotFound, "no such device"),
    (errno.EACCES, "open", CameraError, "'video' group"),
    (errno.EBUSY, "VIDIOC_S_FMT", CameraError, "another program"),
    (errno.ENOTTY, "VIDIOC_QUERYCAP", CameraError, "not a V4L2 device"),
    (errno.EIO, "VIDIOC_QBUF", CameraProtocolError, "VIDIOC_QBUF failed"),
])
def test_error_mapping(code: int, what: str, cls: type[CameraError], text: str) -> None:
    err = v.os_error_to_camera_error(OSError(code, os.strerror(code)), "/dev/video3", what)
    assert type(err) is cls
    assert str(err).startswith("/dev/video3") and text in str(err)


def caps_struct(caps: int) -> v.V4L2Capability:
    return v.V4L2Capability(card=b"Cam", capabilities=caps | v.V4L2_CAP_DEVICE_CAPS,
                            device_caps=caps)


def test_capability_checks() -> None:
    v.check_capabilities(caps_struct(v.V4L2_CAP_VIDEO_CAPTURE | v.V4L2_CAP_STREAMING), "/d")
    with pytest.raises(CameraError, match=r"/dev/video1 \(Cam\): not a video capture.*meta"):
        v.check_capabilities(caps_struct(v.V4L2_CAP_META_CAPTURE | v.V4L2_CAP_STREAMING),
                             "/dev/video1")
    with pytest.raises(CameraError, match="multi-planar"):
        v.check_capabilities(caps_struct(v.V4L2_CAP_VIDEO_CAPTURE_MPLANE), "/d")
    with pytest.raises(CameraError, match="no streaming"):
        v.check_capabilities(caps_struct(v.V4L2_CAP_VIDEO_CAPTURE), "/d")
    # a driver without device_caps: the `capabilities` field is the node's
    old = v.V4L2Capability(card=b"Old", capabilities=v.V4L2_CAP_VIDEO_CAPTURE
                           | v.V4L2_CAP_STREAMING)
    v.check_capabilities(old, "/d")


def test_constructor_checks() -> None:
    with pytest.raises(CameraError, match="/dev/video0: give both width and height"):
        v.V4L2Camera(width=640)
    with pytest.raises(CameraError, match=r"buffers must be 2\.\.32"):
        v.V4L2Camera(buffers=1)
    with pytest.raises(CameraError, match="fps must be > 0"):
        v.V4L2Camera(fps=0)
    with pytest.raises(CameraError, match="pixel_format 'RGB3'"):
        v.V4L2Camera(pixel_format="RGB3")


# == the real system calls =================================================================
def test_missing_device_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "video9"
    cam = open_camera("v4l2", device=str(path))
    with pytest.raises(CameraNotFound, match=f"{path}: no such device"):
        cam.open()
    assert cam.state is CameraState.CLOSED


@pytest.mark.skipif(not os.path.exists("/dev/null"), reason="needs /dev/null")
def test_dev_null_is_not_a_v4l2_device() -> None:
    cam = v.V4L2Camera(device="/dev/null")
    with pytest.raises(CameraError, match=r"^/dev/null: not a V4L2 device \(VIDIOC_QUERYCAP"):
        cam.open()
    with pytest.raises(CameraError, match="not open"):
        cam.read_frame(0.01)


def test_regular_file_is_not_a_v4l2_device(tmp_path: Path) -> None:
    path = tmp_path / "frame.raw"
    path.write_bytes(bytes(4096))
    with pytest.raises(CameraError, match="not a V4L2 device"):
        v.V4L2Camera(device=str(path)).open()


def test_real_ioctl_fills_a_ctypes_structure_in_place() -> None:
    """`LinuxDeviceIO.ioctl` with a ctypes structure, on a pty (TIOCSWINSZ/TIOCGWINSZ):
    the mechanism every V4L2 call relies on, with a kernel that answers."""
    import pty
    import termios

    class Winsize(ctypes.Structure):
        _fields_ = [("rows", ctypes.c_ushort), ("cols", ctypes.c_ushort),
                    ("xpixel", ctypes.c_ushort), ("ypixel", ctypes.c_ushort)]

    master, slave = pty.openpty()
    try:
        io = v.LinuxDeviceIO()
        io.ioctl(slave, termios.TIOCSWINSZ, Winsize(rows=37, cols=101))
        got = Winsize()
        io.ioctl(master, termios.TIOCGWINSZ, got)
        assert (got.rows, got.cols) == (37, 101)
        count = ctypes.c_int(-1)
        os.write(master, b"abc\n")
        assert io.poll(slave, 5.0) & select.POLLIN  # the line discipline delivers it
        io.ioctl(slave, termios.FIONREAD, count)
        assert count.value == 4
        with pytest.raises(OSError) as err:  # what the V4L2 calls get from a non-V4L2 fd
            io.ioctl(slave, v.VIDIOC_QUERYCAP, v.V4L2Capability())
        assert err.value.errno == errno.ENOTTY
    finally:
        os.close(master)
        os.close(slave)


def test_real_mmap_at_an_offset(tmp_path: Path) -> None:
    page = mmap.PAGESIZE
    path = tmp_path / "buffers"
    path.write_bytes(bytes(page) + b"\x07" * page)
    io = v.LinuxDeviceIO()
    fd = io.open(str(path))
    try:
        m = io.mmap(fd, page, page)
        with memoryview(m) as view:
            image, complete = v.decode_image(view, v.PixFormat(64, 64, GREY, 64, page),
                                             page)
        m.close()
    finally:
        io.close(fd)
    assert complete and image.shape == (64, 64) and (image == 7).all()


def test_real_poll_reports_a_readable_fd(tmp_path: Path) -> None:
    """`LinuxDeviceIO.poll` on a pipe: ready after a write, 0 after the timeout."""
    r, w = os.pipe()
    try:
        io = v.LinuxDeviceIO()
        assert io.poll(r, 0.0) == 0
        os.write(w, b"x")
        assert io.poll(r, 1.0) & select.POLLIN
    finally:
        os.close(r)
        os.close(w)


# == streaming, on the kernel model ========================================================
def test_streams_frames_with_kernel_sequence_and_timestamps() -> None:
    dev = TwinDevice(row_padding=16)
    cam, dev, kernel = twin_camera(dev, width=64, height=48, buffers=4)
    with cam:
        assert cam.format == v.PixFormat(64, 48, GREY, 80, 80 * 48)
        assert len(dev.maps) == 4 and len(dev.queued) == 4 and dev.streaming
        for k in range(10):
            t_before = time.monotonic_ns()
            dev.produce(dev.grey_payload(ramp(k=k)))
            frame = cam.read_frame(1.0)
            assert frame.seq == k and frame.status is FrameStatus.OK
            assert np.array_equal(frame.image, ramp(k=k))
            # the kernel's CLOCK_MONOTONIC stamp (to the microsecond), before our host stamp
            assert frame.t_device_ns is not None
            assert t_before - 1000 <= frame.t_device_ns <= frame.t_host_ns
        assert len(dev.queued) == 4  # every buffer went back
        counters = cam.counters()
    assert counters["frames"] == 10 and counters["seq_gaps"] == 0 and counters["errors"] == 0
    # close: STREAMOFF, free the buffers, close the fd
    assert dev.calls[-2:] == ["VIDIOC_STREAMOFF", "VIDIOC_REQBUFS"] and not dev.maps
    assert kernel.fds == {} and cam.state is CameraState.CLOSED
    assert dev.calls[:4] == ["VIDIOC_QUERYCAP", "VIDIOC_G_FMT", "VIDIOC_S_FMT",
                             "VIDIOC_REQBUFS"]


def test_slow_reader_loses_frames_as_sequence_gaps() -> None:
    cam, dev, _ = twin_camera(buffers=4)
    with cam:
        seqs = [dev.produce(dev.grey_payload(ramp(k=k))) for k in range(7)]
        assert seqs == list(range(7)) and dev.dropped == 3  # 4 buffers for 7 frames
        got = [cam.read_frame(1.0) for _ in range(4)]
        assert [f.seq for f in got] == [0, 1, 2, 3]
        dev.produce(dev.grey_payload(ramp(k=7)))
        late = cam.read_frame(1.0)
        assert late.seq == 7 and np.array_equal(late.image, ramp(k=7))
        assert cam.counters()["seq_gaps"] == 3


def test_yuyv_only_device_falls_back_to_its_y_channel(caplog: pytest.LogCaptureFixture) -> None:
    cam, dev, _ = twin_camera(TwinDevice(formats=(MJPG, YUYV), row_padding=8))
    with cam:
        assert cam.format is not None and cam.format.fourcc == YUYV
        dev.produce(dev.grey_payload(ramp(k=3)))
        frame = cam.read_frame(1.0)
    assert np.array_equal(frame.image, ramp(k=3)) and frame.status is FrameStatus.OK
    assert "GREY not offered, using YUYV" in caplog.text


def test_old_driver_refusing_unknown_formats_still_gets_yuyv() -> None:
    cam, _, _ = twin_camera(TwinDevice(formats=(YUYV,), einval_unknown_format=True))
    with cam:
        assert cam.format is not None and cam.format.fourcc == YUYV


def test_unsupported_formats_are_listed() -> None:
    cam, _, kernel = twin_camera(TwinDevice(formats=(MJPG, fourcc_h264 := v.fourcc("H264"))))
    assert v.fourcc_str(fourcc_h264) == "H264"
    with pytest.raises(CameraError, match=r"^/dev/video7: format not supported.*64x48 "
                                          r"\(the device offers: MJPG, H264\)"):
        cam.open()
    assert kernel.fds == {}  # the fd was closed on the way out


def test_size_the_driver_cannot_do_is_an_error() -> None:
    cam, _, kernel = twin_camera(TwinDevice(sizes=((640, 480), (320, 240))),
                                 width=1280, height=1024)
    with pytest.raises(CameraError, match=r"1280x1024 GREY not supported; the driver offers "
                                          r"640x480"):
        cam.open()
    assert kernel.fds == {}


def test_default_size_is_the_drivers_current_one() -> None:
    cam, _, _ = twin_camera(TwinDevice(sizes=((320, 240), (64, 48))))
    with cam:
        assert cam.format is not None and (cam.format.width_px, cam.format.height_px) == \
            (320, 240)


def test_not_a_capture_node_on_the_model() -> None:
    cam, _, _ = twin_camera(TwinDevice(caps=v.V4L2_CAP_META_CAPTURE | v.V4L2_CAP_STREAMING))
    with pytest.raises(CameraError, match="not a video capture device"):
        cam.open()


def test_frame_rate_is_set_and_read_back(caplog: pytest.LogCaptureFixture) -> None:
    cam, dev, _ = twin_camera(fps=100.0)
    with cam:
        assert dev.fps == 100 and cam.actual_fps == 100.0
    cam, dev, _ = twin_camera(fps=60.0)
    with cam:
        assert cam.actual_fps == 30.0 and cam.counters()["fps_adjusted"] == 1
    assert "asked for 60.000 frame/s, the driver set 30.000" in caplog.text
    cam, _, _ = twin_camera(TwinDevice(rates=()), fps=100.0)
    with pytest.raises(CameraError, match="/dev/video7: the driver cannot set the frame rate"):
        cam.open()


def test_driver_grants_fewer_buffers() -> None:
    cam, dev, _ = twin_camera(TwinDevice(max_buffers=3), buffers=8)
    with cam:
        assert len(dev.maps) == 3
    cam, _, kernel = twin_camera(TwinDevice(max_buffers=1))
    with pytest.raises(CameraError, match="granted 1 mmap buffers"):
        cam.open()
    assert kernel.fds == {}


def test_timeout_when_no_frame_comes() -> None:
    cam, dev, _ = twin_camera()
    with cam:
        with pytest.raises(CameraTimeout, match=r"/dev/video7: no frame within 0\.010 s"):
            cam.read_frame(0.01)
        assert cam.state is CameraState.STALLED and cam.counters()["timeouts"] == 1
        dev.produce(dev.grey_payload(ramp()))
        assert cam.read_frame(1.0).seq == 0 and state_of(cam) is CameraState.STREAMING


def test_error_flag_and_short_buffers_are_flagged_and_counted() -> None:
    cam, dev, _ = twin_camera()
    with cam:
        payload = dev.grey_payload(ramp())
        dev.produce(payload, flags=v.V4L2_BUF_FLAG_ERROR)
        dev.produce(payload, bytesused=1000)
        dev.produce(payload)
        frames = [cam.read_frame(1.0) for _ in range(3)]
        assert [f.status for f in frames] == [FrameStatus.CORRUPT, FrameStatus.INCOMPLETE,
                                              FrameStatus.OK]
        assert not frames[1].image.ravel()[1000:].any()
        c = cam.counters()
    assert c["incomplete"] == 2 and c["buffer_errors"] == 1 and c["short_buffers"] == 1


def test_timestamp_not_monotonic_gives_no_device_time() -> None:
    cam, dev, _ = twin_camera(TwinDevice(timestamp_flags=v.V4L2_BUF_FLAG_TIMESTAMP_COPY))
    with cam:
        dev.produce(dev.grey_payload(ramp()))
        frame = cam.read_frame(1.0)
        assert frame.t_device_ns is None and frame.t_ns == frame.t_host_ns
        assert cam.counters()["no_monotonic_timestamp"] == 1


def test_unplug_then_replug_reopens_the_same_path() -> None:
    cam, dev, kernel = twin_camera(fps=100.0)
    with cam:
        for k in range(3):
            dev.produce(dev.grey_payload(ramp(k=k)))
        assert [cam.read_frame(1.0).seq for _ in range(2)] == [0, 1]
        dev.present = False  # unplugged, frame 2 still in its buffer
        with pytest.raises(CameraDisconnected, match="/dev/video7: device gone"):
            cam.read_frame(1.0)
        assert cam.state is CameraState.DISCONNECTED and kernel.fds == {}
        with pytest.raises(CameraDisconnected, match="/dev/video7: still gone"):
            cam.read_frame(0.02)
        dev.present = True  # the node is back, but udev has not set its permissions yet
        dev.fail_open = errno.EACCES
        dev.streaming, dev.maps, dev.owner = False, [], None
        with pytest.raises(CameraDisconnected, match=r"still gone .*'video' group"):
            cam.read_frame(0.0)
        dev.present = True  # replugged: a fresh device, counting from 0 again
        dev.streaming, dev.maps, dev.owner = False, [], None
        dev.fps = 30
        calls_before = len(dev.calls)
        dev.fail_next[v.VIDIOC_DQBUF] = errno.EAGAIN  # not ready at once: reopened anyway
        with pytest.raises(CameraTimeout):
            cam.read_frame(0.01)
        assert "VIDIOC_S_PARM" in dev.calls[calls_before:] and dev.fps == 100  # re-applied
        dev.produce(dev.grey_payload(ramp(k=9)))
        frame = cam.read_frame(1.0)
        assert frame.seq == 0 and np.array_equal(frame.image, ramp(k=9))
        c = cam.counters()
    assert c["reconnects"] == 1 and c["disconnects"] == 1 and c["seq_gaps"] == 0
    assert c["errors"] == 3  # the three failed reads


def test_driver_without_sequence_numbers() -> None:
    cam, dev, _ = twin_camera(TwinDevice(sequence_stuck=True))
    with cam:
        for k in range(3):
            dev.produce(dev.grey_payload(ramp(k=k)))
        assert [cam.read_frame(1.0).seq for _ in range(3)] == [0, 1, 2]
        assert cam.counters()["sequence_not_advancing"] == 2


def test_driver_without_g_parm_cannot_take_fps() -> None:
    dev = TwinDevice()
    dev.fail_next[v.VIDIOC_G_PARM] = errno.ENOTTY
    cam, _, _ = twin_camera(dev, fps=100.0)
    with pytest.raises(CameraError, match="cannot set the frame rate"):
        cam.open()


def test_open_twice_leaks_nothing() -> None:
    cam, dev, kernel = twin_camera()
    cam.open()
    cam.open()
    assert len(kernel.fds) == 1 and len(dev.queued) == 4
    cam.close()
    assert kernel.fds == {}


def test_eio_restarts_the_stream_and_keeps_numbers_unique() -> None:
    cam, dev, _ = twin_camera()
    with cam:
        for k in range(2):
            dev.produce(dev.grey_payload(ramp(k=k)))
        assert cam.read_frame(1.0).seq == 0
        dev.fail_next[v.VIDIOC_DQBUF] = errno.EIO
        with pytest.raises(CameraProtocolError, match=r"I/O error.*stream restarted"):
            cam.read_frame(1.0)
        assert dev.streaming and len(dev.queued) == 4  # the whole ring is back in the driver
        dev.produce(dev.grey_payload(ramp(k=5)))  # the kernel's sequence is 0 again
        frame = cam.read_frame(1.0)
        assert frame.seq == 1 and np.array_equal(frame.image, ramp(k=5))
        c = cam.counters()
    assert c["stream_restarts"] == 1 and c["reconnects"] == 0 and c["errors"] == 1


def test_stream_stopped_under_us_is_restarted_once() -> None:
    cam, dev, kernel = twin_camera()
    with cam:
        dev.produce(dev.grey_payload(ramp(k=1)))
        assert cam.read_frame(1.0).seq == 0
        dev.streaming = False  # the driver stopped the queue: POLLERR, DQBUF says EINVAL
        with pytest.raises(CameraTimeout):
            cam.read_frame(0.01)  # restarted, then no frame within the timeout
        assert dev.streaming and len(dev.queued) == 4
        assert cam.counters()["stream_restarts"] == 1
        dev.produce(dev.grey_payload(ramp(k=2)))
        frame = cam.read_frame(1.0)
        assert frame.seq == 1 and np.array_equal(frame.image, ramp(k=2))
        # a driver whose STREAMON does not take: one restart per read, then an error
        dev.streaming, dev.streamon_ignored = False, True
        with pytest.raises(CameraProtocolError, match="not running even after a restart"):
            cam.read_frame(1.0)
        assert cam.counters()["stream_restarts"] == 2
        # a STREAMON that fails: the session is dropped, the next read reopens the device
        dev.streaming, dev.streamon_ignored = False, False
        dev.fail_next[v.VIDIOC_STREAMON] = errno.EPIPE
        with pytest.raises(CameraProtocolError, match="VIDIOC_STREAMON failed"):
            cam.read_frame(1.0)
        assert cam.state is CameraState.ERROR and cam.counters()["stream_failures"] == 1
        assert kernel.fds == {} and not dev.maps  # released: fd closed, buffers freed
        with pytest.raises(CameraTimeout):
            cam.read_frame(0.01)
        assert cam.counters()["reconnects"] == 1 and dev.streaming


def test_qbuf_failing_keeps_the_frame_in_hand() -> None:
    cam, dev, _ = twin_camera()
    with cam:
        dev.produce(dev.grey_payload(ramp(k=1)))
        dev.fail_next[v.VIDIOC_QBUF] = errno.EINVAL
        frame = cam.read_frame(1.0)
        assert np.array_equal(frame.image, ramp(k=1)) and frame.status is FrameStatus.OK
        assert cam.counters()["qbuf_errors"] == 1 and cam.counters()["stream_restarts"] == 1
        assert len(dev.queued) == 4
        dev.produce(dev.grey_payload(ramp(k=2)))
        assert cam.read_frame(1.0).seq == 1


def test_misspelt_option_is_a_type_error_the_daemon_reports() -> None:
    # rigd's build_camera turns this TypeError into a ConfigError naming camera.options
    with pytest.raises(TypeError, match="devcie"):
        open_camera("v4l2", devcie="/dev/video0")
