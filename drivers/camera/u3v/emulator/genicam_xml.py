"""The emulated camera's GenICam description file (our own, with SFNC feature names).

The register addresses here are the emulated device's map (`FEATURE_BASE` + offsets);
the host driver never sees them except through this XML, as with a real camera.
"""

from __future__ import annotations

import io
import zipfile

FEATURE_BASE = 0x0002_0000

# offsets from FEATURE_BASE (u32 little endian unless noted)
WIDTH = 0x00
HEIGHT = 0x04
OFFSET_X = 0x08
OFFSET_Y = 0x0C
PIXEL_FORMAT = 0x10
PAYLOAD_SIZE = 0x14
EXPOSURE_AUTO = 0x18
EXPOSURE_TIME = 0x20  # f64
GAIN_AUTO = 0x28
GAIN = 0x30  # f64
TRIGGER_SELECTOR = 0x38
ACQUISITION_MODE = 0x3C
ACQUISITION_START = 0x40
ACQUISITION_STOP = 0x44
CHUNK_MODE_ACTIVE = 0x48
CHUNK_SELECTOR = 0x4C
WIDTH_MAX = 0x50
HEIGHT_MAX = 0x54
CHUNK_ENABLE = 0x60  # + 4 * ChunkSelector value
TRIGGER_BLOCK = 0x80  # + 0x10 * TriggerSelector value: mode, source, activation
TRIGGER_MODE = 0x0
TRIGGER_SOURCE = 0x4
TRIGGER_ACTIVATION = 0x8

MONO8 = 0x01080001
CHUNK_ID_IMAGE = 0x0000_0001
CHUNK_ID_TIMESTAMP = 0x0000_0002
CHUNK_ID_FRAME_COUNTER = 0x0000_0003

#: TriggerSelector enum values (the emulated device offers a subset)
TRIGGER_SELECTORS = {"FrameStart": 0, "ExposureStart": 1}
CHUNK_SELECTORS = {"Timestamp": 0, "FrameCounter": 1}


def _reg(name: str, offset: int, access: str = "RW", cache: bool = True,
         length: int = 4, address: int | None = None) -> str:
    addr = FEATURE_BASE + offset if address is None else address
    cachable = "" if cache else "<Cachable>NoCache</Cachable>"
    return (
        f'<IntReg Name="{name}"><Address>0x{addr:X}</Address><Length>{length}</Length>'
        f"<AccessMode>{access}</AccessMode><pPort>Device</pPort>{cachable}"
        "<Sign>Unsigned</Sign><Endianess>LittleEndian</Endianess></IntReg>"
    )


def _indexed_reg(name: str, offset: int, index_node: str, stride: int) -> str:
    return (
        f'<IntReg Name="{name}"><Address>0x{FEATURE_BASE + offset:X}</Address>'
        f'<pIndex Offset="{stride}">{index_node}</pIndex><Length>4</Length>'
        "<AccessMode>RW</AccessMode><pPort>Device</pPort><Cachable>NoCache</Cachable>"
        "<Sign>Unsigned</Sign><Endianess>LittleEndian</Endianess></IntReg>"
    )


def _float(name: str, offset: int, unit: str, lo: float, hi: float) -> str:
    return (
        f'<Float Name="{name}"><pValue>{name}Reg</pValue><Min>{lo}</Min><Max>{hi}</Max>'
        f"<Unit>{unit}</Unit></Float>"
        f'<FloatReg Name="{name}Reg"><Address>0x{FEATURE_BASE + offset:X}</Address>'
        "<Length>8</Length><AccessMode>RW</AccessMode><pPort>Device</pPort>"
        "<Endianess>LittleEndian</Endianess></FloatReg>"
    )


def _enum(name: str, entries: dict[str, int], reg: str, selected: tuple[str, ...] = ()) -> str:
    body = "".join(
        f'<EnumEntry Name="{k}"><Value>{v}</Value></EnumEntry>' for k, v in entries.items()
    )
    sel = "".join(f"<pSelected>{s}</pSelected>" for s in selected)
    return f'<Enumeration Name="{name}">{body}<pValue>{reg}</pValue>{sel}</Enumeration>'


def _int(name: str, reg: str, lo: int, hi: int, inc: int = 1, access: str | None = None) -> str:
    imposed = f"<ImposedAccessMode>{access}</ImposedAccessMode>" if access else ""
    return (
        f'<Integer Name="{name}">{imposed}<pValue>{reg}</pValue><Min>{lo}</Min><Max>{hi}</Max>'
        f"<Inc>{inc}</Inc></Integer>"
    )


def _command(name: str, reg: str) -> str:
    return f'<Command Name="{name}"><pValue>{reg}</pValue><CommandValue>1</CommandValue></Command>'


def _string(name: str, address: int) -> str:
    return (
        f'<StringReg Name="{name}"><Address>0x{address:X}</Address><Length>64</Length>'
        "<AccessMode>RO</AccessMode><pPort>Device</pPort></StringReg>"
    )


def _chunk_value(name: str, chunk_id: int) -> str:
    port = f"{name}Port"
    return (
        f'<Integer Name="{name}"><pValue>{name}Reg</pValue></Integer>'
        f'<IntReg Name="{name}Reg"><Address>0x0</Address><Length>8</Length>'
        f"<AccessMode>RO</AccessMode><pPort>{port}</pPort><Cachable>NoCache</Cachable>"
        "<Sign>Unsigned</Sign><Endianess>LittleEndian</Endianess></IntReg>"
        f'<Port Name="{port}"><ChunkID>{chunk_id:X}</ChunkID></Port>'
    )


def build_xml(model: str, vendor: str, width_max: int, height_max: int,
              trigger_selectors: tuple[str, ...], version: tuple[int, int, int]) -> str:
    """The description file text for one emulated camera model."""
    features = [
        "DeviceVendorName", "DeviceModelName", "DeviceSerialNumber", "Width", "Height",
        "OffsetX", "OffsetY", "WidthMax", "HeightMax", "PixelFormat", "PayloadSize",
        "ExposureAuto", "ExposureTime", "GainAuto", "Gain", "TriggerSelector", "TriggerMode",
        "TriggerSource", "TriggerActivation", "AcquisitionMode", "AcquisitionStart",
        "AcquisitionStop", "ChunkModeActive", "ChunkSelector", "ChunkEnable",
        "ChunkTimestamp", "ChunkFrameCounter", "TimestampLatch", "TimestampLatchValue",
    ]
    trig = {k: TRIGGER_SELECTORS[k] for k in trigger_selectors}
    parts = [
        '<Category Name="Root">'
        + "".join(f"<pFeature>{f}</pFeature>" for f in features)
        + "</Category>",
        _string("DeviceVendorName", 0x004),
        _string("DeviceModelName", 0x044),
        _string("DeviceSerialNumber", 0x144),
        _int("Width", "WidthReg", 8, width_max, 8),
        _reg("WidthReg", WIDTH),
        _int("Height", "HeightReg", 8, height_max, 2),
        _reg("HeightReg", HEIGHT),
        _int("OffsetX", "OffsetXReg", 0, width_max - 8, 8),
        _reg("OffsetXReg", OFFSET_X),
        _int("OffsetY", "OffsetYReg", 0, height_max - 8, 2),
        _reg("OffsetYReg", OFFSET_Y),
        _int("WidthMax", "WidthMaxReg", 0, width_max, access="RO"),
        _reg("WidthMaxReg", WIDTH_MAX, "RO"),
        _int("HeightMax", "HeightMaxReg", 0, height_max, access="RO"),
        _reg("HeightMaxReg", HEIGHT_MAX, "RO"),
        _enum("PixelFormat", {"Mono8": MONO8}, "PixelFormatReg"),
        _reg("PixelFormatReg", PIXEL_FORMAT),
        _int("PayloadSize", "PayloadSizeReg", 0, 1 << 30, access="RO"),
        _reg("PayloadSizeReg", PAYLOAD_SIZE, "RO", cache=False),
        _enum("ExposureAuto", {"Off": 0, "Continuous": 2}, "ExposureAutoReg"),
        _reg("ExposureAutoReg", EXPOSURE_AUTO),
        _float("ExposureTime", EXPOSURE_TIME, "us", 10.0, 1_000_000.0),
        _enum("GainAuto", {"Off": 0, "Continuous": 2}, "GainAutoReg"),
        _reg("GainAutoReg", GAIN_AUTO),
        _float("Gain", GAIN, "dB", 0.0, 24.0),
        _enum("TriggerSelector", trig, "TriggerSelectorReg",
              ("TriggerMode", "TriggerSource", "TriggerActivation")),
        _reg("TriggerSelectorReg", TRIGGER_SELECTOR),
        _enum("TriggerMode", {"Off": 0, "On": 1}, "TriggerModeReg"),
        _indexed_reg("TriggerModeReg", TRIGGER_BLOCK + TRIGGER_MODE, "TriggerSelectorReg", 16),
        _enum("TriggerSource", {"Software": 0, "Line0": 1, "Line2": 3}, "TriggerSourceReg"),
        _indexed_reg("TriggerSourceReg", TRIGGER_BLOCK + TRIGGER_SOURCE, "TriggerSelectorReg",
                     16),
        _enum("TriggerActivation", {"RisingEdge": 0, "FallingEdge": 1}, "TriggerActivationReg"),
        _indexed_reg("TriggerActivationReg", TRIGGER_BLOCK + TRIGGER_ACTIVATION,
                     "TriggerSelectorReg", 16),
        _enum("AcquisitionMode", {"Continuous": 0, "SingleFrame": 1}, "AcquisitionModeReg"),
        _reg("AcquisitionModeReg", ACQUISITION_MODE),
        _command("AcquisitionStart", "AcquisitionStartReg"),
        _reg("AcquisitionStartReg", ACQUISITION_START, "WO"),
        _command("AcquisitionStop", "AcquisitionStopReg"),
        _reg("AcquisitionStopReg", ACQUISITION_STOP, "WO"),
        '<Boolean Name="ChunkModeActive"><pValue>ChunkModeActiveReg</pValue>'
        "<OnValue>1</OnValue><OffValue>0</OffValue></Boolean>",
        _reg("ChunkModeActiveReg", CHUNK_MODE_ACTIVE),
        _enum("ChunkSelector", CHUNK_SELECTORS, "ChunkSelectorReg", ("ChunkEnable",)),
        _reg("ChunkSelectorReg", CHUNK_SELECTOR),
        '<Boolean Name="ChunkEnable"><pValue>ChunkEnableReg</pValue>'
        "<OnValue>1</OnValue><OffValue>0</OffValue></Boolean>",
        _indexed_reg("ChunkEnableReg", CHUNK_ENABLE, "ChunkSelectorReg", 4),
        _chunk_value("ChunkTimestamp", CHUNK_ID_TIMESTAMP),
        _chunk_value("ChunkFrameCounter", CHUNK_ID_FRAME_COUNTER),
        # the bootstrap timestamp latch, exposed under its SFNC names
        _command("TimestampLatch", "TimestampLatchReg"),
        _reg("TimestampLatchReg", 0, "WO", address=0x1F8),
        _int("TimestampLatchValue", "TimestampLatchValueReg", 0, (1 << 63) - 1, access="RO"),
        _reg("TimestampLatchValueReg", 0, "RO", cache=False, length=8, address=0x1F0),
        '<Port Name="Device"/>',
    ]
    major, minor, sub = version
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n'
        f'<RegisterDescription ModelName="{model.replace(" ", "_")}" VendorName="'
        f'{vendor.replace(" ", "_")}" ToolTip="emulated USB3 Vision camera for rigd tests" '
        'StandardNameSpace="None" SchemaMajorVersion="1" SchemaMinorVersion="1" '
        f'SchemaSubMinorVersion="0" MajorVersion="{major}" MinorVersion="{minor}" '
        f'SubMinorVersion="{sub}" ProductGuid="5B2B4C5E-0C4A-4C39-9E2F-2F6A2A3C1E10" '
        'VersionGuid="9D3A7E21-6B1C-4F0A-8D55-1A2B3C4D5E6F" '
        'xmlns="http://www.genicam.org/GenApi/Version_1_1" '
        'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
        'xsi:schemaLocation="http://www.genicam.org/GenApi/Version_1_1 '
        'http://www.genicam.org/GenApi/GenApiSchema_Version_1_1.xsd">\n'
        + "\n".join(parts)
        + "\n</RegisterDescription>\n"
    )


def zip_xml(xml: str, name: str = "camera.xml") -> bytes:
    """The description file as the device stores it (a zip archive with one member)."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(name, xml)
    return out.getvalue()
