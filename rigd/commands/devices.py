"""`rigd devices`: the cameras, CAN interfaces and serial ports this machine can see."""

from __future__ import annotations

import argparse
import sys

from rigd.commands._args import number

NAME = "devices"
HELP = "list USB3 Vision cameras, CAN interfaces and serial ports"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--emulated", action="store_true",
                   help="list cameras on an emulated USB bus (one Flea3 twin), to demonstrate "
                   "discovery without hardware")
    p.add_argument("--can-timeout", type=number(0.0, 600.0), default=2.0, metavar="S",
                   help="seconds to wait for CAN interface detection (default 2)")


def _cameras(emulated: bool) -> list[str]:
    import usb.core

    from drivers.camera.errors import BackendUnavailable
    from drivers.camera.u3v import list_cameras

    backend = None
    if emulated:
        from drivers.camera.u3v.emulator import EmulatedCamera, EmulatorBackend

        backend = EmulatorBackend(EmulatedCamera("13374201"),
                                  EmulatedCamera("13374202", legacy_firmware=True))
    try:
        found = list_cameras(backend)
    except BackendUnavailable:
        return ["  (no libusb backend: install libusb-1.0 to see USB cameras)"]
    except usb.core.USBError as err:
        return [f"  (cannot enumerate USB devices: {err}; permissions? see "
                "systemd/99-rigd-camera.rules)"]
    if not found:
        return ["  (none)"]
    return [f"  {c.describe()}" for c in found]


def _can(timeout_s: float) -> list[str]:
    import can

    # only the interfaces the rig uses: probing every python-can plugin is slow and noisy
    try:
        configs = can.detect_available_configs(interfaces=["socketcan"], timeout=timeout_s)
    except Exception as err:  # a plugin failing to probe must not hide the other devices
        return [f"  (CAN detection failed: {err})"]
    lines = [f"  {c.get('interface')}: {c.get('channel')}{_link(str(c.get('channel')))}"
             for c in configs]
    lines.append("  virtual: any channel name (in-process bus, used by the simulated rig)")
    return lines


def _link(channel: str) -> str:
    """The controller's state as the kernel reports it, e.g. " (error-active, TX errors 0,
    RX errors 0, restart-ms 100)"; empty where it cannot be read."""
    from rigd.canbus.link_state import LinkStateError, describe, read_link_state

    try:
        return f" ({describe(read_link_state(channel))})"
    except LinkStateError:
        return ""


def _serial() -> list[str]:
    from serial.tools import list_ports

    ports = sorted(list_ports.comports(), key=lambda p: p.device)
    if not ports:
        return ["  (none)"]
    return [f"  {p.device}: {p.description}" + (f" [{p.hwid}]" if p.hwid != "n/a" else "")
            for p in ports]


def run(args: argparse.Namespace) -> int:
    if args.can_timeout < 0:
        print("rigd devices: --can-timeout must be >= 0", file=sys.stderr)
        return 2
    sections = (
        ("cameras (USB3 Vision)" + (", emulated bus" if args.emulated else ""),
         lambda: _cameras(args.emulated)),
        ("CAN interfaces", lambda: _can(args.can_timeout)),
        ("serial ports", _serial),
    )
    for title, fn in sections:
        print(f"{title}:")
        for line in fn():
            print(line)
    return 0
