"""Encoding a `SlipSample` into the E2E-protected RigdSlip frame (configs/rigd.dbc).

`encode_slip` is a pure function of (sample, counter); `SlipTx` holds the alive counter
and makes the `can.Message`. A sample is only sent as valid when it is valid, its reason
is OK and its slip is finite and inside the DBC's range; anything else goes out with
SlipValid = 0, SlipRatio = 0 and a reason, so a wrong value is never flagged valid.
"""

from __future__ import annotations

import math

import cantools.database

from rigd.canbus.e2e import SLIP_DATA_ID, protect
from rigd.canbus.protected_tx import ProtectedTx
from rigd.measure.types import Reason, SlipSample

MESSAGE_NAME = "RigdSlip"
_COUNT_MAX = 255  # SlipTyrePoints / SlipRoadPoints saturate here


def slip_fields(sample: SlipSample, slip_min: float, slip_max: float) -> dict[str, int | float]:
    """The signal values (before E2E) that represent `sample` on CAN."""
    valid = (
        sample.valid
        and sample.reason is Reason.OK
        and math.isfinite(sample.slip)
        and slip_min <= sample.slip <= slip_max
    )
    if valid:
        reason = Reason.OK
    elif sample.reason is Reason.OK:
        # claimed valid but unsendable (NaN/out of range), or invalid without a reason
        reason = Reason.INCONSISTENT
    else:
        reason = sample.reason
    return {
        "SlipCRC": 0,
        "SlipCounter": 0,
        "SlipValid": 1 if valid else 0,
        "SlipRatio": sample.slip if valid else 0.0,
        "SlipReason": int(reason),
        "SlipTyrePoints": max(0, min(sample.n_tyre, _COUNT_MAX)),
        "SlipRoadPoints": max(0, min(sample.n_road, _COUNT_MAX)),
        "SlipFrameSeq": sample.frame % 256,
    }


def encode_slip(
    message: cantools.database.Message,
    sample: SlipSample,
    counter: int,
    data_id: int = SLIP_DATA_ID,
) -> bytes:
    """The 8 data bytes of RigdSlip for `sample` with alive `counter` (0..14) and CRC."""
    sig = message.get_signal_by_name("SlipRatio")
    slip_min = sig.minimum if sig.minimum is not None else -1.5
    slip_max = sig.maximum if sig.maximum is not None else 0.5
    payload = message.encode(slip_fields(sample, slip_min, slip_max), strict=True)
    return protect(data_id, payload, counter)


class SlipTx(ProtectedTx[SlipSample]):
    """Consecutive RigdSlip messages (`message(sample)`); one per bus (owns the counter).

    `arbitration_id` overrides the DBC's frame id (configuration `can.slip_id`); the CRC's
    data ID stays fixed (`data_id`), as documented in the DBC.
    """

    def __init__(self, db: cantools.database.Database, arbitration_id: int | None = None,
                 data_id: int = SLIP_DATA_ID) -> None:
        super().__init__(db, MESSAGE_NAME, encode_slip, data_id, arbitration_id)
