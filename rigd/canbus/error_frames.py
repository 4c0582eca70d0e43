"""The CAN controller's state, from the error frames SocketCAN delivers.

python-can's socketcan interface asks the kernel for every error class
(CAN_RAW_ERR_FILTER) and hands each error frame over as a `can.Message` with
`is_error_frame` set: the error classes in its identifier, the controller's status in data
byte 1 and, where the driver reports them, the TX and RX error counters in bytes 6 and 7
(linux/can/error.h). A controller that went error-passive or bus-off says so only there:
sends may still succeed into the TX queue for a while, so the daemon reads its state from
these frames and reports every change.

    decode(msg) -> ErrorFrame                 what one error frame says
    BusStateTracker.update(msg) -> BusState | None   the new state, when it changed
    BusStateTracker.observe(state, tx, rx)           the same for the kernel's account
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import can

# error classes: bits of the error frame's identifier (linux/can/error.h)
_CLASSES = {
    0x001: "tx_timeout",
    0x002: "lost_arbitration",
    0x004: "controller",
    0x008: "protocol",
    0x010: "transceiver",
    0x020: "no_ack",
    0x040: "bus_off",
    0x080: "bus_error",
    0x100: "restarted",
    0x200: "counters",
}
_CRTL, _BUSOFF, _RESTARTED, _CNT = 0x004, 0x040, 0x100, 0x200
# data[1] for the controller class
_CTRL_BITS = {
    0x01: "rx_overflow",
    0x02: "tx_overflow",
    0x04: "rx_warning",
    0x08: "tx_warning",
    0x10: "rx_passive",
    0x20: "tx_passive",
    0x40: "active",
}


class BusState(enum.IntEnum):
    """ISO 11898 fault confinement, as the controller reports it."""

    ACTIVE = 0  # error counters < 96: normal
    WARNING = 1  # a counter >= 96
    PASSIVE = 2  # a counter >= 128: this node may no longer signal errors actively
    BUS_OFF = 3  # TX counter > 255: the controller left the bus until restarted
    STOPPED = 4  # the interface is down or gone (the kernel says so; no error frame does)

    @property
    def label(self) -> str:
        """As people write it: active, warning, passive, bus-off."""
        return self.name.lower().replace("_", "-")


@dataclass(frozen=True, slots=True)
class ErrorFrame:
    classes: tuple[str, ...]  # the error classes set, in bit order
    controller: tuple[str, ...] = ()  # data[1] of a controller error
    tx_errors: int | None = None  # the controller's counters, where reported
    rx_errors: int | None = None

    @property
    def state(self) -> BusState | None:
        """The state this frame reports; None: it reports none (a protocol error, say)."""
        if "bus_off" in self.classes:
            return BusState.BUS_OFF
        if "restarted" in self.classes or "active" in self.controller:
            return BusState.ACTIVE
        if {"rx_passive", "tx_passive"} & set(self.controller):
            return BusState.PASSIVE
        if {"rx_warning", "tx_warning"} & set(self.controller):
            return BusState.WARNING
        return None


def decode(msg: can.Message) -> ErrorFrame:
    """What an error frame says; ValueError for a frame that is not one."""
    if not msg.is_error_frame:
        raise ValueError(f"CAN frame 0x{msg.arbitration_id:X} is not an error frame")
    bits = int(msg.arbitration_id)
    data = bytes(msg.data)
    classes = tuple(name for bit, name in _CLASSES.items() if bits & bit)
    controller: tuple[str, ...] = ()
    if bits & _CRTL and len(data) > 1:
        controller = tuple(name for bit, name in _CTRL_BITS.items() if data[1] & bit)
    tx = rx = None
    if bits & _CNT and len(data) >= 8:
        tx, rx = data[6], data[7]
    return ErrorFrame(classes, controller, tx, rx)


@dataclass(slots=True)
class BusStateTracker:
    """The controller's last reported state and what the error frames said so far."""

    state: BusState = BusState.ACTIVE
    changes: int = 0
    counts: dict[str, int] = field(default_factory=dict)  # error class -> frames
    tx_errors: int | None = None
    rx_errors: int | None = None
    worst: BusState = BusState.ACTIVE

    def update(self, msg: can.Message) -> BusState | None:
        """Take one error frame; the new state if it changed, else None."""
        frame = decode(msg)
        for name in frame.classes:
            self.counts[name] = self.counts.get(name, 0) + 1
        if frame.tx_errors is not None:
            self.tx_errors, self.rx_errors = frame.tx_errors, frame.rx_errors
        new = frame.state
        if new is None or new is self.state:
            return None
        return self._enter(new)

    def observe(self, state: BusState, tx_errors: int | None = None,
                rx_errors: int | None = None) -> BusState | None:
        """Take the state the kernel reports for the link (`rigd.canbus.link_state`);
        the new state if it changed, else None."""
        if tx_errors is not None:
            self.tx_errors, self.rx_errors = tx_errors, rx_errors
        if state is self.state:
            return None
        return self._enter(state)

    def _enter(self, new: BusState) -> BusState:
        self.state = new
        self.changes += 1
        self.worst = max(self.worst, new)
        return new

    def describe(self) -> str:
        counters = ("" if self.tx_errors is None
                    else f" (TX errors {self.tx_errors}, RX errors {self.rx_errors})")
        return f"{self.state.label}{counters}"

    def as_dict(self) -> dict[str, object]:
        return {"state": self.state.name, "worst": self.worst.name, "changes": self.changes,
                "tx_errors": -1 if self.tx_errors is None else self.tx_errors,
                "rx_errors": -1 if self.rx_errors is None else self.rx_errors,
                "error_classes": dict(self.counts)}
