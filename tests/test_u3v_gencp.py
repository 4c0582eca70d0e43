"""GenCP over the emulated camera's control endpoints, through pyusb."""

from __future__ import annotations

import struct
from typing import Any

import pytest

from drivers.camera.u3v import descriptors
from drivers.camera.u3v.bootstrap import read_bootstrap
from drivers.camera.u3v.emulator import EmulatedCamera, EmulatorBackend
from drivers.camera.u3v.emulator import genicam_xml as gx
from drivers.camera.u3v.emulator.device import MANIFEST, XML_ADDR
from drivers.camera.u3v.gencp import GenCP, GenCPError

WIDTH_ADDR = gx.FEATURE_BASE + gx.WIDTH


def _port(emu: EmulatedCamera, **kw: Any) -> GenCP:
    dev, _ = descriptors.find_camera(emu.serial, EmulatorBackend(emu))
    eps = descriptors.endpoints(dev)
    return GenCP(dev, eps.control_out, eps.control_in, **kw)


def test_read_write_round_trip() -> None:
    emu = EmulatedCamera()
    port = _port(emu)
    port.write_u32(WIDTH_ADDR, 320)
    assert port.read_u32(WIDTH_ADDR) == 320
    assert emu.feature(gx.WIDTH) == 320  # the device really holds it
    assert port.read_string(0x144) == emu.serial


def test_large_transfers_are_split_to_the_device_limits() -> None:
    emu = EmulatedCamera(max_cmd_bytes=32, max_ack_bytes=64)
    port = _port(emu)
    boot = read_bootstrap(port)  # 0x210 bytes of ABRM through 52-byte acks
    assert (boot.max_cmd_bytes, boot.max_ack_bytes) == (32, 64)
    before = emu.stats.commands
    data = port.read(XML_ADDR, len(emu.xml_file))
    assert data == emu.xml_file
    assert emu.stats.commands - before == -(-len(emu.xml_file) // 52)
    # 24 bytes of SIRM sizes: the device refuses commands longer than 32 bytes
    sizes = struct.pack("<IIIIII", 64, 4096, 1, 0, 0, 64)
    port.write(boot.sirm_address + 0x18, sizes)
    assert port.read(boot.sirm_address + 0x18, 24) == sizes


def test_pending_ack_extends_the_deadline() -> None:
    emu = EmulatedCamera()
    port = _port(emu, timeout_ms=80)
    emu.faults.pending_acks, emu.faults.pending_ms = 2, 200  # longer than the timeout
    assert port.read_u64(MANIFEST) == 1
    port.write_u32(WIDTH_ADDR, 640)
    assert port.counters.pending_acks == 2
    assert port.counters.retries == 0


def test_lost_ack_is_retried_and_exhausted_retries_time_out() -> None:
    emu = EmulatedCamera()
    port = _port(emu, timeout_ms=100, retries=2)
    emu.faults.drop_acks = 1
    assert port.read_u32(WIDTH_ADDR) == 1280
    assert port.counters.retries == 1
    emu.faults.drop_acks = 3
    with pytest.raises(TimeoutError, match="no ack after 3 tries"):
        port.read_u32(WIDTH_ADDR)


def test_invalid_address_and_write_protect_map_to_named_statuses() -> None:
    port = _port(EmulatedCamera())
    with pytest.raises(GenCPError) as err:
        port.read(0x0090_0000, 4)
    assert err.value.status_name == "invalid address" and err.value.status == 0x8003
    with pytest.raises(GenCPError) as err:
        port.write_u32(gx.FEATURE_BASE + gx.PAYLOAD_SIZE, 1)
    assert err.value.status_name == "write protect"


def test_request_id_wraps_skipping_zero() -> None:
    emu = EmulatedCamera()
    port = _port(emu, first_request_id=0xFFFE)
    values = [port.read_u32(WIDTH_ADDR) for _ in range(3)]  # ids 0xFFFE, 0xFFFF, 1
    assert values == [1280, 1280, 1280]
    assert port.next_request_id == 2
    assert port.counters.stale_acks == 0
