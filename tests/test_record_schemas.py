"""Schemas and encoding of the MCAP topics (rigd.record.schemas)."""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass

import jsonschema  # type: ignore[import-untyped]
import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

from drivers.camera.base import Frame, FrameStatus
from rigd.measure.types import Reason, SlipSample
from rigd.record import schemas


class Direction(enum.Enum):
    RX = "rx"
    TX = "tx"


@dataclass(frozen=True, slots=True)
class CanRecord:
    arbitration_id: int
    is_extended: bool
    dlc: int
    data: bytes
    direction: Direction
    channel: str


def slip_sample(i: int = 3, slip: float = -0.125, reason: Reason = Reason.OK) -> SlipSample:
    return SlipSample(
        frame=i, t_ns=1_000_000_000 + i * 10_000_000, dt_s=0.01, slip=slip,
        v_tyre_px_s=1530.5, v_road_px_s=1750.25, contact_y_px=412.0, n_tyre=80, n_road=120,
        n_outlier=7, road_fit_rms_px_s=3.5, tyre_fit_rms_px_s=4.25,
        tyre_gradient_px_s_per_px=0.0, valid=reason is Reason.OK, reason=reason,
    )


def examples() -> dict[str, object]:
    """One message per JSON topic, as a producer would hand it over."""
    return {
        "/camera/frame_info": schemas.frame_info(
            Frame(7, 123, 456, np.zeros((4, 6), np.uint8), FrameStatus.INCOMPLETE), True),
        "/slip": slip_sample(),
        "/slip/reference": {"t_ns": 5, "slip": 0.02, "omega_rad_s": 40.0, "r_e_m": 0.3,
                            "speed_m_s": 11.76, "valid": True},
        "/wft": {"t_ns": 9, "fx_n": 1200.0, "fy_n": -30.5, "fz_n": 4000.0, "mx_nm": 1.5,
                 "my_nm": 330.0, "mz_nm": -2.0, "wheel_angle_rad": 3.14},
        "/laser": {"t_ns": 9, "distance_m": 0.2875, "valid": True},
        "/gps": {"t_ns": 9, "speed_m_s": 12.5, "fix_quality": 4, "n_satellites": 11},
        "/can": CanRecord(0x18FF50E5, True, 8, bytes([1, 2, 3, 0xAB, 0, 0, 0, 0xFF]),
                          Direction.TX, "vcan_rigd"),
        "/diagnostics": {"t_ns": 9, "fps": 99.8, "camera_state": 1,
                         "queue_depths": {"frames": 2, "record": 17},
                         "drops": {"frames": 0}, "stage_ms": {"features": 3.5, "slip": 1.25},
                         "frame_to_can_latency_ms": 6.5},
        "/events": {"kind": "alarm", "text": "camera stalled", "data": {"seq": 44}},
        "/features": {"frame": 3, "t_ns": 9, "x_px": np.array([1.0, 2.5]),
                      "y_px": [3.0, 4.0], "dx_px": np.array([0.5, -0.5], np.float32),
                      "dy_px": [0.0, 0.0], "cls": np.array([0, 1])},
    }


def test_every_schema_is_valid_json_schema_and_examples_cover_every_topic() -> None:
    assert set(examples()) == set(schemas.TOPICS)
    for t in schemas.TOPICS.values():
        schema = json.loads(t.schema_bytes())
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["$schema"] == schemas.JSON_SCHEMA_DIALECT
        assert set(schema["required"]) <= set(schema["properties"]), t.name


@pytest.mark.parametrize("topic", sorted(schemas.TOPICS))
def test_encoded_example_validates_against_its_schema(topic: str) -> None:
    data = schemas.encode(topic, examples()[topic])
    message = json.loads(data)  # strict JSON: no NaN tokens
    jsonschema.validate(message, schemas.TOPICS[topic].schema)


def test_encoding_details() -> None:
    can = json.loads(schemas.encode("/can", examples()["/can"]))
    assert can["data"] == "010203ab000000ff"
    assert can["direction"] == "tx"
    slip = schemas.decode("/slip", schemas.encode("/slip", slip_sample(reason=Reason.LOW_SPEED,
                                                                       slip=math.nan)))
    assert slip["reason"] == 7 and slip["reason_name"] == "LOW_SPEED"
    assert math.isnan(slip["slip"])  # null on the wire, NaN again after decode
    assert b"NaN" not in schemas.encode("/slip", slip_sample(slip=math.nan))
    laser = schemas.topic("/laser")
    assert laser.decode(laser.encode({"distance_m": 0.5, "valid": True})) == \
        {"distance_m": 0.5, "valid": True}
    info = schemas.decode("/camera/frame_info", schemas.encode(
        "/camera/frame_info", examples()["/camera/frame_info"]))
    assert info["status"] == 1 and info["status_name"] == "INCOMPLETE"
    feats = json.loads(schemas.encode("/features", examples()["/features"]))
    assert feats["dx_px"] == [0.5, -0.5] and feats["cls"] == [0, 1]


def test_unknown_topic_and_missing_field_are_rejected_clearly() -> None:
    with pytest.raises(schemas.UnknownTopicError, match=r"'/nope'.*known topics: /camera"):
        schemas.encode("/nope", {"a": 1})
    with pytest.raises(schemas.EncodeError, match=r"/laser: dict lacks required field\(s\) valid"):
        schemas.encode("/laser", {"distance_m": 1.0})
    with pytest.raises(schemas.EncodeError, match=r"expected a dataclass or a dict"):
        schemas.encode("/laser", [1.0, True])


def test_raw_image_fields_and_round_trip() -> None:
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    data = schemas.encode_image(image, 12_345_678_901)
    msg = RawImage()
    msg.ParseFromString(data)
    assert (msg.width, msg.height, msg.step) == (640, 480, 640)
    assert msg.encoding == "mono8" and msg.frame_id == "camera"
    assert (msg.timestamp.seconds, msg.timestamp.nanos) == (12, 345_678_901)
    back = schemas.decode_image(data, seq=5)
    assert back.image.dtype == np.uint8 and back.image.shape == (480, 640)
    assert np.array_equal(back.image, image)
    assert back.t_ns == 12_345_678_901 and back.seq == 5
    assert np.asarray(back, np.uint8) is back.image  # array-like for code that wants pixels
    assert np.array_equal(np.asarray(back, np.float32), image.astype(np.float32))
    with pytest.raises(ValueError, match=r"uint8"):
        schemas.encode_image(image.astype(np.uint16), 0)
    truncated = RawImage()
    truncated.ParseFromString(data)
    truncated.data = truncated.data[:100]
    with pytest.raises(ValueError, match=r"640x480"):
        schemas.decode_image(truncated.SerializeToString())
