"""The CAN controller's state as the kernel keeps it, read over rtnetlink.

Error frames (`rigd.canbus.error_frames`) tell of a change only when the driver sends
one, and only to a socket reading at the time: a controller already bus-off when the
daemon starts, a driver that reports no state changes, or an interface taken down
(`ip link set can0 down`, a USB-CAN adapter unplugged) says nothing there. The kernel
keeps the state and the error counters on the link itself (IFLA_CAN_STATE and
IFLA_CAN_BERR_COUNTER in the link's IFLA_INFO_DATA: what `ip -details link show can0`
prints), so on SocketCAN the daemon also reads them once a second. pyroute2 speaks the
netlink protocol and decodes the CAN attributes.

    read_link_state(channel)  -> LinkState (STOPPED, "ABSENT" for no such interface), or
                                 LinkStateError naming the interface (not a CAN device)
    link_state_of(msg)        -> LinkState of one RTM_NEWLINK message; None: not CAN
    describe(link)            -> "error-passive, TX errors 130, RX errors 0, restart-ms 100"
    LinkStatePoller(channel)  -> read() on one netlink socket kept open; close()
"""

from __future__ import annotations

import errno
from dataclasses import dataclass
from typing import Any

from rigd.canbus.error_frames import BusState
from rigd.errors import RigdError

# linux/can/netlink.h enum can_state, as pyroute2 names it
_KERNEL_STATES = {
    "ERROR_ACTIVE": BusState.ACTIVE,
    "ERROR_WARNING": BusState.WARNING,
    "ERROR_PASSIVE": BusState.PASSIVE,
    "BUS_OFF": BusState.BUS_OFF,
    "STOPPED": BusState.STOPPED,  # the interface is down
    "SLEEPING": BusState.STOPPED,  # a controller in sleep mode sends nothing either
}


class LinkStateError(RigdError):
    """The interface cannot be read: absent, not a CAN device, or netlink refused."""


@dataclass(frozen=True, slots=True)
class LinkState:
    state: BusState
    kernel_state: str  # the kernel's name for it, e.g. "ERROR_PASSIVE"
    tx_errors: int | None = None  # the controller's error counters, where reported
    rx_errors: int | None = None
    #: how long after bus-off the kernel restarts the controller; 0: never by itself
    restart_ms: int | None = None


def link_state_of(msg: Any) -> LinkState | None:
    """The CAN state in one decoded RTM_NEWLINK message (pyroute2's ifinfmsg); None for a
    link that is not a CAN device. A CAN link whose driver reports no state (vcan) reads
    as active while its interface is up, stopped while it is down."""
    info = msg.get("IFLA_LINKINFO")
    if info is None or info.get("IFLA_INFO_KIND") not in ("can", "vcan", "vxcan"):
        return None
    data = info.get("IFLA_INFO_DATA")
    kernel = data.get("IFLA_CAN_STATE") if data is not None else None
    if kernel is None:  # vcan, vxcan: no controller, the link's own state says it all
        up = msg.get("IFLA_OPERSTATE") in ("UP", "UNKNOWN")
        kernel = "ERROR_ACTIVE" if up else "STOPPED"
    state = _KERNEL_STATES.get(str(kernel))
    if state is None:
        raise LinkStateError(f"CAN state {kernel!r} unknown")
    counters = data.get("IFLA_CAN_BERR_COUNTER") if data is not None else None
    tx = rx = None
    if counters is not None:
        tx, rx = int(counters["txerr"]), int(counters["rxerr"])
    restart = data.get("IFLA_CAN_RESTART_MS") if data is not None else None
    return LinkState(state, str(kernel), tx, rx, None if restart is None else int(restart))


class LinkStatePoller:
    """One netlink socket, asked about one interface on each `read()` (~1 ms)."""

    def __init__(self, channel: str) -> None:
        from pyroute2 import IPRoute

        self.channel = channel
        try:
            self._ipr = IPRoute()
        except OSError as err:
            raise LinkStateError(f"CAN interface {channel!r}: netlink: {err}") from err

    def read(self) -> LinkState:
        try:
            links = self._ipr.get_links(ifname=self.channel)
        except Exception as err:  # pyroute2's NetlinkError and socket errors
            if getattr(err, "code", None) == errno.ENODEV:  # how some versions say "none"
                links = ()
            else:
                raise LinkStateError(f"CAN interface {self.channel!r}: {err}") from err
        if not links:  # unplugged (a USB adapter) or never there: nothing can be sent
            return LinkState(BusState.STOPPED, "ABSENT")
        state = link_state_of(links[0])
        if state is None:
            info = links[0].get("IFLA_LINKINFO")
            kind = info.get("IFLA_INFO_KIND") if info is not None else None
            raise LinkStateError(f"network interface {self.channel!r} is not a CAN device"
                                 + (f" (kind {kind!r})" if kind else ""))
        return state

    def close(self) -> None:
        self._ipr.close()


def describe(link: LinkState) -> str:
    """As `rigd devices` shows it: "error-passive, TX errors 130, RX errors 0, restart-ms
    100"; an absent interface reads "absent"."""
    if link.kernel_state == "ABSENT":
        return "absent"
    parts = [link.kernel_state.lower().replace("_", "-")]
    if link.tx_errors is not None:
        parts.append(f"TX errors {link.tx_errors}, RX errors {link.rx_errors}")
    if link.restart_ms is not None:
        parts.append(f"restart-ms {link.restart_ms}"
                     + (" (stays bus-off until restarted by hand)" if link.restart_ms == 0
                        else ""))
    return ", ".join(parts)


def read_link_state(channel: str) -> LinkState:
    """The state of `channel` now (one netlink socket opened and closed)."""
    poller = LinkStatePoller(channel)
    try:
        return poller.read()
    finally:
        poller.close()
