"""The topics of a rigd recording, their schemas, and how messages are encoded.

Images go out as `foxglove.RawImage` protobuf (Foxglove and `rerun mcap convert` show
them); everything else as JSON (message encoding ``json``) described by a JSON Schema
(schema encoding ``jsonschema``), so Foxglove can plot every field.

`encode(topic, obj)` takes a frozen dataclass or a dict. IntEnum values become ints, and a
top-level IntEnum field ``x`` also gets ``x_name`` (e.g. ``reason`` and ``reason_name``).
JSON has no NaN: non-finite floats are written as ``null`` and `decode` turns them back
into NaN for the fields the schema declares as numbers. bytes become a hex string (CAN
``data``), numpy arrays become lists.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from drivers.camera.base import Frame
from rigd.measure.types import SlipSample

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
JSON_ENCODING = "json"  # MCAP message encoding of the JSON channels
JSONSCHEMA_ENCODING = "jsonschema"  # MCAP schema encoding of the JSON channels
PROTOBUF_ENCODING = "protobuf"

IMAGE_TOPIC = "/camera/image"
IMAGE_SCHEMA_NAME = "foxglove.RawImage"
IMAGE_FRAME_ID = "camera"

# Field kinds of the JSON schemas below.
_INT = "int"
_INT_OR_NULL = "int?"
_NUM = "num"  # number; null stands for NaN / inf (JSON has none)
_BOOL = "bool"
_STR = "str"
_NUM_ARRAY = "num[]"
_INT_ARRAY = "int[]"
_OBJECT = "object"  # free-form map (queue depths, per-stage times, config dump)

_KIND_SCHEMA: dict[str, dict[str, Any]] = {
    _INT: {"type": "integer"},
    _INT_OR_NULL: {"type": ["integer", "null"]},
    _NUM: {"type": ["number", "null"]},
    _BOOL: {"type": "boolean"},
    _STR: {"type": "string"},
    _NUM_ARRAY: {"type": "array", "items": {"type": ["number", "null"]}},
    _INT_ARRAY: {"type": "array", "items": {"type": "integer"}},
    _OBJECT: {"type": "object"},
}


class UnknownTopicError(ValueError):
    """A message for a topic that has no schema in `TOPICS`."""

    def __init__(self, topic: str) -> None:
        known = ", ".join(sorted(TOPICS))
        super().__init__(f"unknown recording topic {topic!r} (known topics: {known})")
        self.topic = topic


class EncodeError(ValueError):
    """An object does not fit the schema of its topic (e.g. a required field is missing)."""


@dataclass(frozen=True, slots=True)
class Topic:
    """One JSON channel: its name, schema, and which fields are required."""

    name: str
    schema_name: str
    title: str
    fields: Mapping[str, str]  # field name -> kind (see _KIND_SCHEMA)
    required: tuple[str, ...]
    descriptions: Mapping[str, str] = dataclasses.field(default_factory=dict)

    @property
    def schema(self) -> dict[str, Any]:
        """The JSON Schema (2020-12) of the messages on this topic."""
        properties: dict[str, Any] = {}
        for name, kind in self.fields.items():
            prop = dict(_KIND_SCHEMA[kind])
            if name in self.descriptions:
                prop["description"] = self.descriptions[name]
            properties[name] = prop
        return {
            "$schema": JSON_SCHEMA_DIALECT,
            "title": self.schema_name,
            "description": self.title,
            "type": "object",
            "properties": properties,
            "required": list(self.required),
        }

    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema, sort_keys=True).encode()

    def encode(self, obj: Any) -> bytes:
        """The JSON message bytes of `obj` (a dataclass or a dict) on this topic."""
        return encode(self.name, obj)

    def decode(self, data: bytes) -> dict[str, Any]:
        return decode(self.name, data)

    @property
    def nan_fields(self) -> frozenset[str]:
        return frozenset(name for name, kind in self.fields.items() if kind == _NUM)


def _slip_fields() -> dict[str, str]:
    """The /slip fields follow SlipSample, so a field added there is recorded too."""
    kinds = {int: _INT, float: _NUM, bool: _BOOL}
    hints = typing.get_type_hints(SlipSample)
    out: dict[str, str] = {}
    for f in dataclasses.fields(SlipSample):
        hint = hints[f.name]
        if isinstance(hint, type) and issubclass(hint, enum.IntEnum):
            out[f.name] = _INT
            out[f"{f.name}_name"] = _STR
        else:
            out[f.name] = kinds[hint]
    return out


_SLIP_FIELDS = _slip_fields()


def _topic(
    name: str,
    schema_name: str,
    title: str,
    fields: dict[str, str],
    required: Sequence[str] | None = None,
    descriptions: dict[str, str] | None = None,
) -> Topic:
    req = tuple(fields) if required is None else tuple(required)
    unknown = set(req) - set(fields)
    if unknown:  # a typo here would make every message fail to encode
        raise AssertionError(f"{name}: required fields not in schema: {sorted(unknown)}")
    return Topic(name, schema_name, title, MappingProxyType(fields), req,
                 MappingProxyType(descriptions or {}))


_JSON_TOPICS = [
    _topic(
        "/camera/frame_info", "rigd.FrameInfo", "timing and status of every camera frame",
        {"seq": _INT, "t_device_ns": _INT_OR_NULL, "t_host_ns": _INT, "status": _INT,
         "status_name": _STR, "width_px": _INT, "height_px": _INT, "image_logged": _BOOL},
        required=["seq", "t_device_ns", "t_host_ns", "status"],
        descriptions={"t_device_ns": "device timestamp, null when the camera has none",
                      "t_host_ns": "host monotonic time the frame was received",
                      "image_logged": "false when decimation left the image out"},
    ),
    _topic(
        "/slip", "rigd.SlipSample", "slip ratio from one frame pair (DIC method)",
        _SLIP_FIELDS, required=[n for n in _SLIP_FIELDS if not n.endswith("_name")],
        descriptions={"slip": "(V_tyre - V_road) / V_road, SAE sign; null when not measured"},
    ),
    _topic(
        "/slip/reference", "rigd.ReferenceSlip", "traditional slip from wheel speed (eq. 1)",
        {"t_ns": _INT, "slip": _NUM, "omega_rad_s": _NUM, "r_e_m": _NUM, "speed_m_s": _NUM,
         "valid": _BOOL},
    ),
    _topic(
        "/wft", "rigd.WheelForceTransducer", "wheel force transducer reading",
        {"t_ns": _INT, "fx_n": _NUM, "fy_n": _NUM, "fz_n": _NUM, "mx_nm": _NUM, "my_nm": _NUM,
         "mz_nm": _NUM, "wheel_angle_rad": _NUM, "omega_rad_s": _NUM, "valid": _BOOL},
        required=["fx_n", "fy_n", "fz_n", "mx_nm", "my_nm", "mz_nm"],
    ),
    _topic(
        "/laser", "rigd.LaserDistance", "laser distance sensor reading",
        {"t_ns": _INT, "distance_m": _NUM, "valid": _BOOL},
        required=["distance_m", "valid"],
    ),
    _topic(
        "/gps", "rigd.Gps", "GPS speed and fix",
        {"t_ns": _INT, "speed_m_s": _NUM, "fix_quality": _INT, "course_deg": _NUM,
         "lat_deg": _NUM, "lon_deg": _NUM, "alt_m": _NUM, "n_satellites": _INT, "hdop": _NUM,
         "valid": _BOOL},
        required=["speed_m_s", "fix_quality"],
    ),
    _topic(
        "/can", "rigd.CanFrame", "one CAN frame received or sent",
        {"arbitration_id": _INT, "is_extended": _BOOL, "dlc": _INT, "data": _STR,
         "direction": _STR, "channel": _STR, "t_ns": _INT},
        required=["arbitration_id", "is_extended", "dlc", "data", "direction", "channel"],
        descriptions={"data": "payload bytes as lower-case hex", "direction": "rx or tx"},
    ),
    _topic(
        "/diagnostics", "rigd.Diagnostics", "pipeline health: queues, drops, stage times",
        {"t_ns": _INT, "fps": _NUM, "camera_state": _INT, "camera_state_name": _STR,
         "queue_depths": _OBJECT, "drops": _OBJECT, "stage_ms": _OBJECT,
         "frame_to_can_latency_ms": _NUM, "recorder": _OBJECT, "can_bus": _OBJECT},
        required=[],
        descriptions={"stage_ms": "per-stage processing time, ms",
                      "can_bus": ("CAN controller state from its error frames and the "
                                  "kernel's link state"),
                      "frame_to_can_latency_ms": "frame received to slip on CAN, ms"},
    ),
    _topic(
        "/events", "rigd.Event", "start/stop, alarms, configuration dump",
        {"kind": _STR, "text": _STR, "data": _OBJECT},
        required=["kind"],
    ),
    _topic(
        "/features", "rigd.Features", "keypoints of one frame pair with their cluster class",
        {"frame": _INT, "t_ns": _INT, "x_px": _NUM_ARRAY, "y_px": _NUM_ARRAY,
         "dx_px": _NUM_ARRAY, "dy_px": _NUM_ARRAY, "cls": _INT_ARRAY},
        required=["x_px", "y_px", "dx_px", "dy_px", "cls"],
    ),
]

#: JSON topics by name.
TOPICS: Mapping[str, Topic] = MappingProxyType({t.name: t for t in _JSON_TOPICS})
#: Every topic a Recorder accepts (the JSON ones and the image topic).
ALL_TOPICS: frozenset[str] = frozenset([*TOPICS, IMAGE_TOPIC])


def topic(name: str) -> Topic:
    """The JSON topic `name`, or `UnknownTopicError` listing the known ones."""
    try:
        return TOPICS[name]
    except KeyError:
        raise UnknownTopicError(name) from None


# -- JSON -----------------------------------------------------------------------------
def to_jsonable(value: Any, fallback: Callable[[Any], Any] | None = None) -> Any:
    """`value` as plain JSON types; non-finite floats become None (JSON has no NaN).

    A value of another type is `fallback(value)` if given (e.g. `str` for a configuration
    dump holding paths), else `EncodeError`.
    """
    if value is None or isinstance(value, (str, bool)):
        return value
    if isinstance(value, enum.Enum):
        return value.value if not isinstance(value, enum.IntEnum) else int(value)
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f" and not bool(np.isfinite(value).all()):
            return to_jsonable(value.tolist())
        return value.tolist()
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    if isinstance(value, Mapping) or (dataclasses.is_dataclass(value)
                                      and not isinstance(value, type)):
        return _to_dict(value, fallback)
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, fallback) for v in value]
    if fallback is not None:
        return fallback(value)
    raise EncodeError(f"cannot encode {type(value).__name__} as JSON")


def _to_dict(obj: Any, fallback: Callable[[Any], Any] | None = None) -> dict[str, Any]:
    # Not dataclasses.asdict: it deep-copies every value, and enums must stay enums
    # until to_jsonable sees them (for the `_name` companions).
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        items: Mapping[str, Any] = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    elif isinstance(obj, Mapping):
        items = obj
    else:
        raise EncodeError(f"expected a dataclass or a dict, got {type(obj).__name__}")
    out: dict[str, Any] = {}
    for key, value in items.items():
        out[str(key)] = to_jsonable(value, fallback)
        if isinstance(value, enum.IntEnum) and f"{key}_name" not in items:
            out[f"{key}_name"] = value.name
    return out


def to_message_dict(topic_name: str, obj: Any) -> dict[str, Any]:
    """The JSON-ready dict of `obj` for `topic_name` (checks the required fields)."""
    t = topic(topic_name)
    out = _to_dict(obj)
    missing = [name for name in t.required if name not in out]
    if missing:
        raise EncodeError(
            f"{topic_name}: {type(obj).__name__} lacks required field(s) {', '.join(missing)}"
        )
    return out


def encode(topic_name: str, obj: Any) -> bytes:
    """The JSON message bytes of `obj` (a dataclass or a dict) on the JSON topic `topic_name`."""
    return json.dumps(to_message_dict(topic_name, obj), allow_nan=False,
                      separators=(",", ":")).encode()


def decode(topic_name: str, data: bytes) -> dict[str, Any]:
    """A JSON message back to a dict; null in a number field of a known topic -> NaN.
    ValueError if it is not a JSON object (every topic's messages are)."""
    out: dict[str, Any] = json.loads(data)
    if not isinstance(out, dict):
        raise ValueError(f"{topic_name}: a JSON {type(out).__name__}, not an object")
    t = TOPICS.get(topic_name)
    if t is not None:
        for name in t.nan_fields:
            if name in out and out[name] is None:
                out[name] = math.nan
    return out


# -- images ---------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RecordedImage:
    """A `/camera/image` message decoded: the pixels and the RawImage header.

    `t_ns` is the RawImage timestamp (the device time of the exposure, or host time when
    the camera has no clock); `seq` is the camera's frame counter (MCAP message sequence,
    modulo 2**32).
    """

    image: npt.NDArray[np.uint8]
    t_ns: int
    seq: int
    frame_id: str
    encoding: str

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> npt.NDArray[Any]:
        """`np.asarray(recorded)` is the pixels, so code that wants an array gets one."""
        if dtype is None or np.dtype(dtype) == self.image.dtype:
            return self.image.copy() if copy else self.image
        return self.image.astype(dtype)


def image_encoding(image: npt.NDArray[Any]) -> str:
    """The RawImage encoding of `image`, or ValueError if rigd does not record that kind."""
    if image.dtype != np.uint8:
        raise ValueError(f"images are recorded as uint8, got {image.dtype}")
    if image.ndim == 2:
        return "mono8"
    if image.ndim == 3 and image.shape[2] == 3:
        return "bgr8"  # OpenCV's channel order
    raise ValueError(f"images are recorded as (H, W) or (H, W, 3), got shape {image.shape}")


def encode_image(image: npt.NDArray[np.uint8], t_ns: int) -> bytes:
    """A `foxglove.RawImage` for `image` stamped `t_ns` (device time of the exposure)."""
    encoding = image_encoding(image)
    height, width = image.shape[:2]
    channels = 1 if image.ndim == 2 else image.shape[2]
    msg = RawImage(
        frame_id=IMAGE_FRAME_ID,
        width=width,
        height=height,
        encoding=encoding,
        step=width * channels,
        data=np.ascontiguousarray(image).tobytes(),
    )
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)
    return bytes(msg.SerializeToString())


def encode_frame(frame: Frame) -> bytes:
    return encode_image(frame.image, frame.t_ns)


def decode_image(data: bytes, seq: int = 0) -> RecordedImage:
    """A RawImage message back to pixels; ValueError if its size fields do not add up."""
    msg = RawImage()
    msg.ParseFromString(data)
    channels = {"mono8": 1, "8UC1": 1, "bgr8": 3, "rgb8": 3}.get(msg.encoding)
    if channels is None:
        raise ValueError(f"unsupported RawImage encoding {msg.encoding!r}")
    if msg.step < msg.width * channels or len(msg.data) < msg.step * msg.height:
        raise ValueError(
            f"RawImage {msg.width}x{msg.height} step {msg.step} has {len(msg.data)} bytes"
        )
    rows = np.frombuffer(msg.data, dtype=np.uint8, count=msg.step * msg.height)
    rows = rows.reshape(msg.height, msg.step)[:, : msg.width * channels]
    shape = (msg.height, msg.width) if channels == 1 else (msg.height, msg.width, channels)
    image = np.array(rows, dtype=np.uint8, copy=True).reshape(shape)  # writable, owns data
    t_ns = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
    return RecordedImage(image, t_ns, seq, msg.frame_id, msg.encoding)


def frame_info(frame: Frame, image_logged: bool) -> dict[str, Any]:
    """The `/camera/frame_info` message of `frame`."""
    return {
        "seq": frame.seq,
        "t_device_ns": frame.t_device_ns,
        "t_host_ns": frame.t_host_ns,
        "status": int(frame.status),
        "status_name": frame.status.name,
        "width_px": int(frame.image.shape[1]) if frame.image.ndim >= 2 else 0,
        "height_px": int(frame.image.shape[0]) if frame.image.ndim >= 2 else 0,
        "image_logged": image_logged,
    }
