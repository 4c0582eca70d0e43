"""The U3V bootstrap register maps (ABRM, SBRM, SIRM) and the link speed check."""

from __future__ import annotations

import enum
import logging
import struct
from dataclasses import dataclass

from drivers.camera.errors import CameraProtocolError
from drivers.camera.u3v.gencp import GenCP

_log = logging.getLogger(__name__)


class Abrm(enum.IntEnum):
    GENCP_VERSION = 0x000
    MANUFACTURER = 0x004
    MODEL = 0x044
    FAMILY = 0x084
    DEVICE_VERSION = 0x0C4
    MANUFACTURER_INFO = 0x104
    SERIAL = 0x144
    USER_NAME = 0x184
    CAPABILITY = 0x1C4
    MAX_RESPONSE_TIME_MS = 0x1CC
    MANIFEST_TABLE = 0x1D0
    SBRM_ADDRESS = 0x1D8
    DEVICE_CONFIGURATION = 0x1E0
    HEARTBEAT_TIMEOUT = 0x1E8
    MESSAGE_CHANNEL_ID = 0x1EC
    TIMESTAMP = 0x1F0
    TIMESTAMP_LATCH = 0x1F8
    TIMESTAMP_INCREMENT = 0x1FC
    ACCESS_PRIVILEGE = 0x204
    PROTOCOL_ENDIANNESS = 0x208
    IMPLEMENTATION_ENDIANNESS = 0x20C


class Sbrm(enum.IntEnum):
    U3V_VERSION = 0x00
    U3V_CAPABILITY = 0x04
    CONFIGURATION = 0x0C
    MAX_CMD_TRANSFER = 0x14
    MAX_ACK_TRANSFER = 0x18
    NUM_STREAM_CHANNELS = 0x1C
    SIRM_ADDRESS = 0x20
    SIRM_LENGTH = 0x28
    EIRM_ADDRESS = 0x2C
    EIRM_LENGTH = 0x34
    IIDC2_ADDRESS = 0x38
    CURRENT_SPEED = 0x40


class Sirm(enum.IntEnum):
    INFO = 0x00
    CONTROL = 0x04
    REQ_PAYLOAD_SIZE = 0x08
    REQ_LEADER_SIZE = 0x10
    REQ_TRAILER_SIZE = 0x14
    MAX_LEADER_SIZE = 0x18
    PAYLOAD_TRANSFER_SIZE = 0x1C
    PAYLOAD_TRANSFER_COUNT = 0x20
    FINAL_TRANSFER1_SIZE = 0x24
    FINAL_TRANSFER2_SIZE = 0x28
    MAX_TRAILER_SIZE = 0x2C


class LinkSpeed(enum.IntFlag):
    """Current link speed / bmSpeedSupport bits."""

    LOW = 0x01
    FULL = 0x02
    HIGH = 0x04  # USB 2: about 40 MB/s usable, too little for 640x480 Mono8 at 100 Hz
    SUPER = 0x08
    SUPER_PLUS = 0x10


TIMESTAMP_LATCH_BIT = 0x2  # ABRM 0x1F8 bit 1 latches the timestamp into 0x1F0


@dataclass(frozen=True, slots=True)
class Bootstrap:
    """What the driver needs from ABRM and SBRM."""

    gencp_version: int
    manufacturer: str
    model: str
    serial: str
    device_version: str
    max_response_time_ms: int
    manifest_address: int
    sbrm_address: int
    timestamp_increment_ns: int
    max_cmd_bytes: int
    max_ack_bytes: int
    stream_channels: int
    sirm_address: int
    link_speed: int

    @property
    def superspeed(self) -> bool:
        return bool(self.link_speed & (LinkSpeed.SUPER | LinkSpeed.SUPER_PLUS))


def read_bootstrap(port: GenCP) -> Bootstrap:
    """Read ABRM then SBRM; adopt the device's GenCP limits as soon as they are known."""
    abrm = port.read(0, 0x210)
    sbrm_addr = int(struct.unpack_from("<Q", abrm, Abrm.SBRM_ADDRESS)[0])
    resp_ms = int(struct.unpack_from("<I", abrm, Abrm.MAX_RESPONSE_TIME_MS)[0])
    sbrm = port.read(sbrm_addr, 0x44)
    max_cmd, max_ack, n_streams = struct.unpack_from("<III", sbrm, Sbrm.MAX_CMD_TRANSFER)
    port.set_limits(int(max_cmd), int(max_ack), resp_ms)

    def text(off: int) -> str:
        return abrm[off : off + 64].split(b"\0", 1)[0].decode("ascii", "replace")

    if n_streams < 1:
        raise CameraProtocolError(f"camera {text(Abrm.SERIAL)} reports no stream channel")
    inc = int(struct.unpack_from("<Q", abrm, Abrm.TIMESTAMP_INCREMENT)[0])
    return Bootstrap(
        gencp_version=int(struct.unpack_from("<I", abrm, Abrm.GENCP_VERSION)[0]),
        manufacturer=text(Abrm.MANUFACTURER),
        model=text(Abrm.MODEL),
        serial=text(Abrm.SERIAL),
        device_version=text(Abrm.DEVICE_VERSION),
        max_response_time_ms=resp_ms,
        manifest_address=int(struct.unpack_from("<Q", abrm, Abrm.MANIFEST_TABLE)[0]),
        sbrm_address=sbrm_addr,
        timestamp_increment_ns=inc if inc > 0 else 1,
        max_cmd_bytes=int(max_cmd),
        max_ack_bytes=int(max_ack),
        stream_channels=int(n_streams),
        sirm_address=int(struct.unpack_from("<Q", sbrm, Sbrm.SIRM_ADDRESS)[0]),
        link_speed=int(struct.unpack_from("<I", sbrm, Sbrm.CURRENT_SPEED)[0]),
    )


def link_alarm_message(boot: Bootstrap) -> str | None:
    """A warning text if the camera is not on a SuperSpeed link, else None."""
    if boot.superspeed:
        return None
    names = [s.name for s in LinkSpeed if boot.link_speed & s] or [f"0x{boot.link_speed:X}"]
    return (f"camera {boot.serial} runs at {'/'.join(str(n) for n in names)} USB speed, not "
            "SuperSpeed: it cannot hold 100 Hz; use a USB 3 port and cable")


def latch_timestamp(port: GenCP) -> int:
    """Latch the device clock and read it (ticks)."""
    port.write_u32(Abrm.TIMESTAMP_LATCH, TIMESTAMP_LATCH_BIT)
    return port.read_u64(Abrm.TIMESTAMP)
