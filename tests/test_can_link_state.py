"""The CAN controller's state as the kernel reports it over rtnetlink: RTM_NEWLINK
messages built to the kernel's layout (linux/can/netlink.h: IFLA_CAN_STATE a u32 of enum
can_state, IFLA_CAN_BERR_COUNTER two u16) and decoded by the same pyroute2 code that reads
the kernel's answers; and the real kernel asked about interfaces this machine has."""

from __future__ import annotations

from typing import Any

import pytest
from pyroute2.netlink.rtnl.ifinfmsg import ifinfmsg

from rigd.canbus.error_frames import BusState, BusStateTracker
from rigd.canbus.link_state import LinkStateError, LinkStatePoller, describe, link_state_of

RTM_NEWLINK = 16
# enum can_state (linux/can/netlink.h)
ERROR_ACTIVE, ERROR_WARNING, ERROR_PASSIVE, BUS_OFF, STOPPED, SLEEPING = range(6)


def kernel_link(kind: str | None, state: int | None = None, *, tx: int | None = None,
                rx: int | None = None, restart_ms: int | None = None,
                operstate: str = "UP", name: str = "can0") -> Any:
    """An RTM_NEWLINK message as the kernel sends it, as bytes, decoded back by pyroute2."""
    msg = ifinfmsg()
    msg["header"] = {"type": RTM_NEWLINK}
    msg["index"] = 7
    attrs: list[Any] = [("IFLA_IFNAME", name), ("IFLA_OPERSTATE", operstate)]
    if kind is not None:
        data: list[Any] = []
        if state is not None:
            data.append(("IFLA_CAN_STATE", state))
        if tx is not None:
            data.append(("IFLA_CAN_BERR_COUNTER", {"txerr": tx, "rxerr": rx or 0}))
        if restart_ms is not None:
            data.append(("IFLA_CAN_RESTART_MS", restart_ms))
        info: list[Any] = [("IFLA_INFO_KIND", kind)]
        if data:
            info.append(("IFLA_INFO_DATA", {"attrs": data}))
        attrs.append(("IFLA_LINKINFO", {"attrs": info}))
    msg["attrs"] = attrs
    msg.encode()
    wire = bytes(msg.data)
    decoded = ifinfmsg(wire)
    decoded.decode()
    return decoded


@pytest.mark.parametrize(("kernel", "expected"), [
    (ERROR_ACTIVE, BusState.ACTIVE), (ERROR_WARNING, BusState.WARNING),
    (ERROR_PASSIVE, BusState.PASSIVE), (BUS_OFF, BusState.BUS_OFF),
    (STOPPED, BusState.STOPPED), (SLEEPING, BusState.STOPPED)])
def test_every_kernel_can_state_is_read(kernel: int, expected: BusState) -> None:
    link = link_state_of(kernel_link("can", kernel, tx=kernel * 60, rx=3, restart_ms=100))
    assert link is not None and link.state is expected
    assert (link.tx_errors, link.rx_errors, link.restart_ms) == (kernel * 60, 3, 100)


def test_a_controller_without_counters_or_restart_reads_none_for_them() -> None:
    link = link_state_of(kernel_link("can", BUS_OFF, restart_ms=0))
    assert link is not None and link.state is BusState.BUS_OFF
    assert link.kernel_state == "BUS_OFF"
    assert (link.tx_errors, link.rx_errors, link.restart_ms) == (None, None, 0)


def test_a_vcan_link_is_active_while_up_and_stopped_while_down() -> None:
    up = link_state_of(kernel_link("vcan", operstate="UNKNOWN"))  # vcan reports UNKNOWN
    down = link_state_of(kernel_link("vcan", operstate="DOWN"))
    assert up is not None and up.state is BusState.ACTIVE
    assert down is not None and down.state is BusState.STOPPED


def test_a_link_that_is_not_can_has_no_can_state() -> None:
    assert link_state_of(kernel_link(None, name="lo")) is None
    assert link_state_of(kernel_link("bridge", name="br0")) is None


def test_an_unknown_kernel_state_is_an_error_not_a_guess() -> None:
    with pytest.raises(LinkStateError, match="unknown"):
        link_state_of(kernel_link("can", 6))  # CAN_STATE_MAX: no state at all


def test_the_kernel_is_asked_about_real_interfaces() -> None:
    """This machine has no CAN interface: the loopback is refused by name, and an
    interface that is not there (an unplugged USB-CAN adapter) reads as stopped."""
    poller = LinkStatePoller("lo")
    try:
        with pytest.raises(LinkStateError, match="'lo' is not a CAN device"):
            poller.read()
        poller.channel = "rigdnocan0"
        gone = poller.read()
        assert gone.state is BusState.STOPPED and gone.kernel_state == "ABSENT"
    finally:
        poller.close()


def test_a_netlink_failure_is_an_error_naming_the_interface() -> None:
    poller = LinkStatePoller("lo")
    poller.close()  # its socket gone: what a read gets when netlink fails under it
    with pytest.raises(LinkStateError, match=r"CAN interface 'lo': .*Bad file descriptor"):
        poller.read()


def test_the_tracker_follows_the_kernels_account() -> None:
    tracker = BusStateTracker()
    assert tracker.observe(BusState.ACTIVE, 0, 0) is None  # already so: no change
    assert tracker.observe(BusState.PASSIVE, 140, 2) is BusState.PASSIVE
    assert (tracker.tx_errors, tracker.rx_errors) == (140, 2)
    assert tracker.observe(BusState.PASSIVE, 150, 2) is None and tracker.tx_errors == 150
    assert tracker.observe(BusState.STOPPED) is BusState.STOPPED
    assert tracker.observe(BusState.ACTIVE, 0, 0) is BusState.ACTIVE
    assert tracker.changes == 3 and tracker.worst is BusState.STOPPED
    assert tracker.describe() == "active (TX errors 0, RX errors 0)"


def test_a_link_is_described_as_ip_details_would() -> None:
    passive = link_state_of(kernel_link("can", ERROR_PASSIVE, tx=130, rx=0, restart_ms=100))
    stuck = link_state_of(kernel_link("can", BUS_OFF, restart_ms=0))
    assert passive is not None and stuck is not None
    assert describe(passive) == "error-passive, TX errors 130, RX errors 0, restart-ms 100"
    assert describe(stuck) == "bus-off, restart-ms 0 (stays bus-off until restarted by hand)"
    poller = LinkStatePoller("rigdnocan0")
    try:
        assert describe(poller.read()) == "absent"
    finally:
        poller.close()
