"""Finding USB3 Vision cameras by their class codes, and reading their device info.

A U3V device is class EF/02/01 with a control interface EF/05/00 (carrying the
class-specific device-info descriptor, type 0x24 subtype 0x01) and a stream interface
EF/05/02. Old Point Grey Flea3 firmware enumerates with a vendor-specific (0xFF)
interface instead; it is listed with `usable=False` and a reason, so a user learns to
update the firmware instead of seeing "no camera".
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import usb.core
import usb.util

from drivers.camera.errors import BackendUnavailable, CameraNotFound

DEVICE_CLASS = (0xEF, 0x02, 0x01)
CONTROL_CLASS = (0xEF, 0x05, 0x00)
EVENT_CLASS = (0xEF, 0x05, 0x01)
STREAM_CLASS = (0xEF, 0x05, 0x02)
VENDOR_POINT_GREY = 0x1E10
DEVICE_INFO_TYPE = 0x24
DEVICE_INFO_SUBTYPE = 0x01

OLD_FIRMWARE_MESSAGE = (
    "not USB3 Vision firmware: update the firmware with FlyCapture or use another backend"
)


class NotU3VFirmware(CameraNotFound):
    """A Point Grey camera with its old vendor-specific (non-U3V) USB firmware."""


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """The U3V device-info descriptor, its string indices resolved."""

    gencp_version: int
    u3v_version: int
    guid: str
    vendor: str
    model: str
    family: str
    device_version: str
    manufacturer_info: str
    serial: str
    user_name: str
    speed_support: int


@dataclass(frozen=True, slots=True)
class Endpoints:
    """The interface numbers and endpoint addresses the driver talks to."""

    control_intf: int
    control_out: int
    control_in: int
    stream_intf: int
    stream_in: int


@dataclass(frozen=True, slots=True)
class CameraListing:
    """One camera found on the bus (usable or not)."""

    vendor: str
    model: str
    serial: str
    bus: int | None
    address: int | None
    usable: bool
    problem: str = ""  # why it cannot be used (old firmware)

    def describe(self) -> str:
        where = f"bus {self.bus} address {self.address}"
        state = "" if self.usable else f"  UNUSABLE: {self.problem}"
        return f"{self.vendor} {self.model} serial {self.serial} ({where}){state}"


def _classes(intf: Any) -> tuple[int, int, int]:
    return (int(intf.bInterfaceClass), int(intf.bInterfaceSubClass),
            int(intf.bInterfaceProtocol))


def _string(dev: Any, index: int) -> str:
    if index == 0:
        return ""
    try:
        return str(usb.util.get_string(dev, index) or "")
    except (usb.core.USBError, ValueError):
        return ""


def is_u3v(dev: Any) -> bool:
    if (int(dev.bDeviceClass), int(dev.bDeviceSubClass), int(dev.bDeviceProtocol)) \
            != DEVICE_CLASS:
        return False
    return any(_classes(i) == CONTROL_CLASS for cfg in dev for i in cfg)


def is_old_point_grey(dev: Any) -> bool:
    """A Point Grey device with a vendor-specific interface: pre-U3V firmware."""
    if int(dev.idVendor) != VENDOR_POINT_GREY:
        return False
    return any(int(i.bInterfaceClass) == 0xFF for cfg in dev for i in cfg)


def parse_device_info(extra: bytes) -> tuple[int, int, list[int], int] | None:
    """(gencp version, u3v version, string indices [guid..user], speed bits), or None.

    Walks the class-specific descriptors in an interface's extra bytes; a truncated or
    foreign descriptor is skipped, never trusted.
    """
    pos = 0
    while pos + 2 <= len(extra):
        length = extra[pos]
        if length < 2 or pos + length > len(extra):
            return None
        if length >= 20 and extra[pos + 1] == DEVICE_INFO_TYPE and \
                extra[pos + 2] == DEVICE_INFO_SUBTYPE:
            gencp, u3v = struct.unpack_from("<II", extra, pos + 3)
            indices = list(extra[pos + 11 : pos + 19])
            return int(gencp), int(u3v), indices, int(extra[pos + 19])
        pos += length
    return None


def device_info(dev: Any) -> DeviceInfo:
    """The device-info descriptor of a U3V device, strings read from the device."""
    for cfg in dev:
        for intf in cfg:
            if _classes(intf) != CONTROL_CLASS:
                continue
            parsed = parse_device_info(bytes(intf.extra_descriptors or b""))
            if parsed is None:
                break
            gencp, u3v, idx, speeds = parsed
            s = [_string(dev, i) for i in idx]
            return DeviceInfo(gencp, u3v, s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7],
                              speeds)
    raise CameraNotFound(
        f"USB device {int(dev.idVendor):04x}:{int(dev.idProduct):04x} has no U3V device-info "
        "descriptor on its control interface"
    )


def endpoints(dev: Any) -> Endpoints:
    """The control and stream endpoints of the active (first) configuration."""
    control = stream = None
    for intf in dev[0]:
        if _classes(intf) == CONTROL_CLASS:
            control = intf
        elif _classes(intf) == STREAM_CLASS:
            stream = intf
    if control is None or stream is None:
        raise CameraNotFound("U3V device lacks a control or a stream interface")

    def ep(intf: Any, direction: int) -> int:
        for e in intf:
            if usb.util.endpoint_direction(e.bEndpointAddress) == direction and \
                    usb.util.endpoint_type(e.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK:
                return int(e.bEndpointAddress)
        raise CameraNotFound(f"U3V interface {intf.bInterfaceNumber} lacks a bulk endpoint")

    return Endpoints(int(control.bInterfaceNumber), ep(control, usb.util.ENDPOINT_OUT),
                     ep(control, usb.util.ENDPOINT_IN), int(stream.bInterfaceNumber),
                     ep(stream, usb.util.ENDPOINT_IN))


def _find_all(backend: Any) -> Iterator[Any]:
    try:
        return iter(list(usb.core.find(find_all=True, backend=backend)))
    except usb.core.NoBackendError as err:
        raise BackendUnavailable(
            "camera backend 'u3v' unavailable: pyusb finds no libusb (install libusb-1.0)"
        ) from err


def list_cameras(backend: Any = None) -> list[CameraListing]:
    """Every U3V camera on the bus, and old-firmware Point Grey cameras marked unusable.

    Raises `BackendUnavailable` when pyusb finds no libusb.
    """
    found: list[CameraListing] = []
    for dev in _find_all(backend):
        try:
            if is_u3v(dev):
                info = device_info(dev)
                found.append(CameraListing(info.vendor, info.model, info.serial, dev.bus,
                                           dev.address, True))
            elif is_old_point_grey(dev):
                found.append(CameraListing(_string(dev, int(dev.iManufacturer)),
                                           _string(dev, int(dev.iProduct)),
                                           _string(dev, int(dev.iSerialNumber)), dev.bus,
                                           dev.address, False, OLD_FIRMWARE_MESSAGE))
        except usb.core.USBError:
            continue  # unplugged while we looked, or no permission: not a usable camera
        finally:
            usb.util.dispose_resources(dev)
    return found


def find_camera(serial: str | None, backend: Any = None) -> tuple[Any, DeviceInfo]:
    """The pyusb device of the camera with `serial` (None: the only camera).

    Raises `NotU3VFirmware` if the only match is an old-firmware Point Grey camera,
    `CameraNotFound` if nothing (or, with serial=None, more than one camera) matches.
    """
    matches: list[tuple[Any, DeviceInfo]] = []
    old: list[str] = []
    seen: list[str] = []
    for dev in _find_all(backend):
        try:
            if is_u3v(dev):
                info = device_info(dev)
                seen.append(info.serial)
                if serial is None or info.serial == serial:
                    matches.append((dev, info))
                    continue
            elif is_old_point_grey(dev):
                sn = _string(dev, int(dev.iSerialNumber))
                if serial is None or sn == serial:
                    old.append(f"{_string(dev, int(dev.iProduct))} serial {sn}")
        except usb.core.USBError:
            pass
        usb.util.dispose_resources(dev)
    if len(matches) == 1:
        return matches[0]
    if len(matches) > 1:
        for dev, _ in matches:
            usb.util.dispose_resources(dev)
        serials = ", ".join(i.serial for _, i in matches)
        raise CameraNotFound(f"several USB3 Vision cameras found ({serials}): set camera.serial")
    if old:
        raise NotU3VFirmware(f"camera {old[0]}: {OLD_FIRMWARE_MESSAGE}")
    want = "any serial" if serial is None else f"serial {serial!r}"
    others = f" (found: {', '.join(seen)})" if seen else " (no USB3 Vision camera found)"
    raise CameraNotFound(f"no USB3 Vision camera with {want}{others}")
