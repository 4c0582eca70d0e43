"""SocketCAN error frames (linux/can/error.h layout, as python-can delivers them) decoded
into the controller's fault-confinement state."""

from __future__ import annotations

import can
import pytest

from rigd.canbus.error_frames import BusState, BusStateTracker, decode

# error classes and controller status bits, as the kernel header numbers them
CRTL, PROT, BUSOFF, BUSERROR, RESTARTED, CNT = 0x004, 0x008, 0x040, 0x080, 0x100, 0x200
TX_WARNING, RX_WARNING, TX_PASSIVE, ACTIVE = 0x08, 0x04, 0x20, 0x40


def error_frame(classes: int, ctrl: int = 0, tx: int = 0, rx: int = 0) -> can.Message:
    data = bytearray(8)
    data[1], data[6], data[7] = ctrl, tx, rx
    return can.Message(arbitration_id=classes, is_error_frame=True, data=bytes(data))


def test_controller_state_and_counters_are_read() -> None:
    frame = decode(error_frame(CRTL | CNT, TX_PASSIVE, tx=130, rx=4))
    assert frame.classes == ("controller", "counters")
    assert frame.controller == ("tx_passive",)
    assert (frame.tx_errors, frame.rx_errors) == (130, 4)
    assert frame.state is BusState.PASSIVE
    assert decode(error_frame(CRTL, RX_WARNING)).state is BusState.WARNING
    assert decode(error_frame(CRTL, ACTIVE)).state is BusState.ACTIVE
    assert decode(error_frame(BUSOFF)).state is BusState.BUS_OFF
    assert decode(error_frame(RESTARTED)).state is BusState.ACTIVE
    # a protocol error says nothing of the state; counters absent unless flagged
    other = decode(error_frame(PROT | BUSERROR))
    assert other.state is None and other.classes == ("protocol", "bus_error")
    assert other.tx_errors is None
    # a short error frame (no data) still decodes its classes
    bare = decode(can.Message(arbitration_id=CRTL, is_error_frame=True, data=b""))
    assert bare.classes == ("controller",) and bare.controller == () and bare.state is None


def test_a_data_frame_is_not_an_error_frame() -> None:
    with pytest.raises(ValueError, match="0x120"):
        decode(can.Message(arbitration_id=0x120, data=b"\x00"))


def test_tracker_follows_warning_passive_bus_off_and_recovery() -> None:
    tracker = BusStateTracker()
    sequence = [
        (error_frame(CRTL | CNT, TX_WARNING, tx=97), BusState.WARNING),
        (error_frame(PROT | BUSERROR), None),  # no state in it: no change
        (error_frame(CRTL | CNT, TX_PASSIVE, tx=129), BusState.PASSIVE),
        (error_frame(CRTL | CNT, TX_PASSIVE, tx=140), None),  # the same state again
        (error_frame(BUSOFF), BusState.BUS_OFF),
        (error_frame(RESTARTED), BusState.ACTIVE),
    ]
    for msg, change in sequence:
        assert tracker.update(msg) is change
    assert tracker.state is BusState.ACTIVE and tracker.worst is BusState.BUS_OFF
    assert tracker.changes == 4
    assert tracker.counts["controller"] == 3 and tracker.counts["bus_off"] == 1
    assert tracker.tx_errors == 140  # the last counters reported
    assert tracker.as_dict()["worst"] == "BUS_OFF"
    assert tracker.describe() == "active (TX errors 140, RX errors 0)"
