"""A pyusb backend (`usb.backend.IBackend`) presenting emulated cameras as USB devices.

pyusb's `usb.core.find(backend=EmulatorBackend(...))` sees them exactly as it sees
devices through libusb: descriptors, string descriptors over control transfers, claimed
interfaces, bulk transfers with libusb's error conventions (USBTimeoutError, EPIPE for a
halted endpoint, ENODEV once unplugged, EBUSY for an interface claimed elsewhere).
"""

from __future__ import annotations

import array
import errno
import itertools
import struct
import threading
from dataclasses import dataclass, field
from typing import Any

import usb.backend
import usb.core

from drivers.camera.u3v.emulator.device import (
    SPEED_HIGH,
    SPEED_SUPER,
    DeviceGone,
    EmulatedCamera,
    EndpointHalted,
)

VENDOR_POINT_GREY = 0x1E10
PRODUCT_FLEA3 = 0x3300
LIBUSB_SPEED_HIGH = 3
LIBUSB_SPEED_SUPER = 4

EP_CTRL_OUT = 0x01
EP_CTRL_IN = 0x81
EP_STREAM_IN = 0x82

# string descriptor indices
S_VENDOR, S_MODEL, S_SERIAL, S_GUID, S_FAMILY, S_VERSION, S_INFO, S_USER = range(1, 9)


@dataclass(slots=True)
class _Desc:
    """A descriptor: pyusb only reads attributes (it copies the listed fields)."""

    fields: dict[str, Any]

    def __getattr__(self, name: str) -> Any:
        try:
            return self.fields[name]
        except KeyError:
            raise AttributeError(name) from None


@dataclass(slots=True)
class _Handle:
    camera: EmulatedCamera
    generation: int
    claimed: set[int] = field(default_factory=set)


def _usb_error(text: str, err: int) -> usb.core.USBError:
    return usb.core.USBError(text, None, err)


class EmulatorBackend(usb.backend.IBackend):
    """The USB bus the emulated cameras are plugged into."""

    def __init__(self, *cameras: EmulatedCamera) -> None:
        super().__init__()
        self.cameras = list(cameras)
        self._lock = threading.Lock()
        self._claims: dict[tuple[int, int], _Handle] = {}  # (camera id, intf) -> owner
        self._addresses = itertools.count(5)
        self._address: dict[tuple[int, int], int] = {}

    def add(self, camera: EmulatedCamera) -> EmulatedCamera:
        self.cameras.append(camera)
        return camera

    # -- enumeration ------------------------------------------------------------------
    def enumerate_devices(self) -> list[EmulatedCamera]:
        return [c for c in self.cameras if c.plugged]

    def get_parent(self, dev: EmulatedCamera) -> None:
        return None

    def _addr(self, dev: EmulatedCamera) -> int:
        key = (id(dev), dev.generation)  # a replugged device gets a new bus address
        with self._lock:
            if key not in self._address:
                self._address[key] = next(self._addresses)
            return self._address[key]

    def get_device_descriptor(self, dev: EmulatedCamera) -> _Desc:
        superspeed = dev.link_speed >= SPEED_SUPER
        legacy = dev.legacy_firmware
        return _Desc({
            "bLength": 18, "bDescriptorType": 1, "bcdUSB": 0x0300 if superspeed else 0x0210,
            "bDeviceClass": 0x00 if legacy else 0xEF,
            "bDeviceSubClass": 0x00 if legacy else 0x02,
            "bDeviceProtocol": 0x00 if legacy else 0x01,
            "bMaxPacketSize0": 9 if superspeed else 64,
            "idVendor": VENDOR_POINT_GREY, "idProduct": PRODUCT_FLEA3, "bcdDevice": 0x0208,
            "iManufacturer": S_VENDOR, "iProduct": S_MODEL, "iSerialNumber": S_SERIAL,
            "bNumConfigurations": 1, "address": self._addr(dev), "bus": 2,
            "port_number": 1, "port_numbers": (1,),
            "speed": LIBUSB_SPEED_SUPER if superspeed else LIBUSB_SPEED_HIGH,
        })

    def get_configuration_descriptor(self, dev: EmulatedCamera, config: int) -> _Desc:
        if config != 0:
            raise IndexError("configuration index out of range")
        n_intf = 1 if dev.legacy_firmware else 2
        return _Desc({
            "bLength": 9, "bDescriptorType": 2, "wTotalLength": 9 + n_intf * 9 + 7 * 3 + 20,
            "bNumInterfaces": n_intf, "bConfigurationValue": 1, "iConfiguration": 0,
            "bmAttributes": 0x80, "bMaxPower": 112, "extra_descriptors": [],
        })

    def _interfaces(self, dev: EmulatedCamera) -> list[tuple[tuple[int, int, int], list[int]]]:
        if dev.legacy_firmware:
            return [((0xFF, 0x00, 0x00), [EP_CTRL_OUT, EP_CTRL_IN, EP_STREAM_IN])]
        return [((0xEF, 0x05, 0x00), [EP_CTRL_OUT, EP_CTRL_IN]),
                ((0xEF, 0x05, 0x02), [EP_STREAM_IN])]

    def _device_info(self, dev: EmulatedCamera) -> list[int]:
        speeds = SPEED_SUPER | SPEED_HIGH
        raw = struct.pack("<BBBII" + "B" * 8 + "B", 20, 0x24, 0x01, 0x0001_0000, 0x0001_0000,
                          S_GUID, S_VENDOR, S_MODEL, S_FAMILY, S_VERSION, S_INFO, S_SERIAL,
                          S_USER, speeds)
        return list(raw)

    def get_interface_descriptor(self, dev: EmulatedCamera, intf: int, alt: int,
                                 config: int) -> _Desc:
        interfaces = self._interfaces(dev)
        if config != 0 or alt != 0 or intf >= len(interfaces):
            raise IndexError("interface index out of range")
        (cls, sub, proto), eps = interfaces[intf]
        extra = self._device_info(dev) if (intf == 0 and not dev.legacy_firmware) else []
        return _Desc({
            "bLength": 9, "bDescriptorType": 4, "bInterfaceNumber": intf,
            "bAlternateSetting": 0, "bNumEndpoints": len(eps), "bInterfaceClass": cls,
            "bInterfaceSubClass": sub, "bInterfaceProtocol": proto, "iInterface": 0,
            "extra_descriptors": extra,
        })

    def get_endpoint_descriptor(self, dev: EmulatedCamera, ep: int, intf: int, alt: int,
                                config: int) -> _Desc:
        eps = self._interfaces(dev)[intf][1]
        if ep >= len(eps):
            raise IndexError("endpoint index out of range")
        return _Desc({
            "bLength": 7, "bDescriptorType": 5, "bEndpointAddress": eps[ep],
            "bmAttributes": 0x02, "wMaxPacketSize": 1024 if dev.link_speed >= SPEED_SUPER
            else 512, "bInterval": 0, "bRefresh": 0, "bSynchAddress": 0,
            "extra_descriptors": [],
        })

    # -- handles ----------------------------------------------------------------------
    def open_device(self, dev: EmulatedCamera) -> _Handle:
        if not dev.plugged:
            raise _usb_error("No such device (it may have been disconnected)", errno.ENODEV)
        return _Handle(dev, dev.generation)

    def close_device(self, dev_handle: _Handle) -> None:
        with self._lock:  # closing a handle releases its interfaces, as the kernel does
            for key in [k for k, h in self._claims.items() if h is dev_handle]:
                del self._claims[key]

    def _live(self, h: _Handle) -> EmulatedCamera:
        if not h.camera.plugged or h.generation != h.camera.generation:
            raise _usb_error("No such device (it may have been disconnected)", errno.ENODEV)
        return h.camera

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        self._live(dev_handle)

    def get_configuration(self, dev_handle: _Handle) -> int:
        self._live(dev_handle)
        return 1

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        self._live(dev_handle)

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        cam = self._live(dev_handle)
        key = (id(cam), intf)
        with self._lock:
            owner = self._claims.get(key)
            if owner is not None and owner is not dev_handle and owner.generation == (
                cam.generation
            ):
                raise _usb_error("Resource busy", errno.EBUSY)
            self._claims[key] = dev_handle
            dev_handle.claimed.add(intf)

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        with self._lock:
            key = (id(dev_handle.camera), intf)
            if self._claims.get(key) is dev_handle:
                del self._claims[key]
            dev_handle.claimed.discard(intf)

    def claimed_interfaces(self, camera: EmulatedCamera) -> list[int]:
        """Interfaces of `camera` some handle holds (tests check nothing leaks)."""
        with self._lock:
            return sorted(i for (cid, i), h in self._claims.items()
                          if cid == id(camera) and h.generation == camera.generation)

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        return None

    # -- transfers --------------------------------------------------------------------
    def _require_claim(self, h: _Handle, intf: int) -> None:
        if intf not in h.claimed:
            raise _usb_error("Entity not found (interface not claimed)", errno.ENOENT)

    def bulk_write(self, dev_handle: _Handle, ep: int, intf: int, data: array.array[int],
                   timeout: int) -> int:
        cam = self._live(dev_handle)
        self._require_claim(dev_handle, intf)
        if ep != EP_CTRL_OUT:
            raise _usb_error("Pipe error", errno.EPIPE)
        try:
            cam.control_out(dev_handle.generation, data.tobytes())
        except DeviceGone:
            raise _usb_error("No such device (it may have been disconnected)",
                             errno.ENODEV) from None
        return len(data) * data.itemsize

    def bulk_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array.array[int],
                  timeout: int) -> int:
        cam = self._live(dev_handle)
        self._require_claim(dev_handle, intf)
        timeout_s = (timeout if timeout else 1_000_000) / 1000.0  # 0 means forever in libusb
        view = memoryview(buff).cast("B")
        try:
            if ep == EP_CTRL_IN:
                data = cam.control_in(dev_handle.generation, len(view), timeout_s)
                view[: len(data)] = data
                return len(data)
            if ep == EP_STREAM_IN:
                return cam.stream_in(dev_handle.generation, view, timeout_s)
        except DeviceGone:
            raise _usb_error("No such device (it may have been disconnected)",
                             errno.ENODEV) from None
        except EndpointHalted:
            raise _usb_error("Pipe error", errno.EPIPE) from None
        except TimeoutError:
            raise usb.core.USBTimeoutError("Operation timed out", None,
                                           errno.ETIMEDOUT) from None
        raise _usb_error("Pipe error", errno.EPIPE)

    def ctrl_transfer(self, dev_handle: _Handle, bmRequestType: int, bRequest: int,
                      wValue: int, wIndex: int, data: array.array[int], timeout: int) -> int:
        cam = self._live(dev_handle)
        recipient = bmRequestType & 0x1F
        if bmRequestType == 0x80 and bRequest == 0x06 and (wValue >> 8) == 3:
            raw = self._string(cam, wValue & 0xFF)
            view = memoryview(data).cast("B")
            n = min(len(raw), len(view))
            view[:n] = raw[:n]
            return n
        if recipient == 0x02 and bRequest in (0x01, 0x03) and wValue == 0:
            cam.set_halt(wIndex, halted=bRequest == 0x03)  # CLEAR/SET_FEATURE ENDPOINT_HALT
            return 0
        raise _usb_error("Pipe error", errno.EPIPE)  # unsupported request: the device stalls

    def _string(self, cam: EmulatedCamera, index: int) -> bytes:
        if index == 0:
            return bytes([4, 3, 0x09, 0x04])
        texts = {S_VENDOR: cam.vendor, S_MODEL: cam.model, S_SERIAL: cam.serial,
                 S_GUID: f"1E10{cam.serial:0>12}", S_FAMILY: "Flea3", S_VERSION: "FW 2.8.3.0",
                 S_INFO: "emulated", S_USER: ""}
        if index not in texts:
            raise _usb_error("Pipe error", errno.EPIPE)
        raw = texts[index].encode("utf-16-le")
        return bytes([2 + len(raw), 3]) + raw

    def clear_halt(self, dev_handle: _Handle, ep: int) -> None:
        cam = self._live(dev_handle)
        cam.set_halt(ep, halted=False)

    def reset_device(self, dev_handle: _Handle) -> None:
        cam = self._live(dev_handle)
        cam.set_halt(EP_STREAM_IN, halted=False)
