"""Simulated wheel force transducer: WFT_* frames (encoded with the DBC) on a CAN bus."""

from __future__ import annotations

import can
import cantools.database

from drivers.can_sensors.encode import wft_frames
from drivers.can_sensors.types import WftReading
from drivers.sim_sensors.truth import TruthFn


class SimWft:
    """`emit(t_s)` sends WFT_Forces, WFT_Moments, WFT_Angle for the sample at `t_s`.

    Fx and Fz from the truth; My = -Fx * R_e (the brake torque the hub reacts); Fy, Mx,
    Mz zero. Send failures are counted (`send_errors`), never raised. `garbage_every`:
    every n-th sample is preceded by a frame with an id not in the DBC and a WFT_Forces
    frame of the wrong length (counted in `garbage_injected`, 2 per injection).
    """

    def __init__(self, truth_at: TruthFn, bus: can.BusABC, db: cantools.database.Database,
                 *, rate_hz: float = 100.0, garbage_every: int = 0) -> None:
        self.truth_at = truth_at
        self.bus = bus
        self.db = db
        self.rate_hz = rate_hz
        self.garbage_every = garbage_every
        self._seq = 0
        self._n = 0
        self.send_errors = 0
        self.garbage_injected = 0

    def emit(self, t_s: float) -> list[can.Message]:
        tr = self.truth_at(t_s)
        reading = WftReading(
            t_ns=0, fx_n=tr.fx_N, fy_n=0.0, fz_n=tr.fz_N, mx_nm=0.0,
            my_nm=-tr.fx_N * tr.wheel_centre_height_m, mz_nm=0.0,
            wheel_angle_rad=tr.theta_rad, seq=self._seq,
            device_time_us=round(t_s * 1e6) % 65536,  # the transducer's sample clock
        )
        self._seq = (self._seq + 1) % 256
        frames = wft_frames(self.db, reading)
        self._n += 1
        if self.garbage_every and self._n % self.garbage_every == 0:
            forces_id = self.db.get_message_by_name("WFT_Forces").frame_id
            junk = [
                can.Message(arbitration_id=0x7EE, data=b"\xde\xad", is_extended_id=False),
                can.Message(arbitration_id=forces_id, data=b"\x01\x02\x03",
                            is_extended_id=False),
            ]
            self.garbage_injected += len(junk)
            frames = junk + frames
        for f in frames:
            try:
                self.bus.send(f)
            except can.CanError:
                self.send_errors += 1
        return frames
