"""One E2E-protected transmit message: owns its alive counter, makes `can.Message`s.

`SlipTx` and `StatusTx` are this with their message name, data ID and encoder.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

import can
import cantools.database

from rigd.canbus.e2e import next_counter

T = TypeVar("T")
#: (DBC message, value, alive counter, data ID) -> the 8 protected data bytes
Encoder = Callable[[cantools.database.Message, T, int, int], bytes]


class ProtectedTx(Generic[T]):
    """Consecutive frames of one message; one instance per bus (it owns the counter).

    `arbitration_id` overrides the DBC's frame id (configuration); the CRC's data ID stays
    fixed (`data_id`), as documented in the DBC.
    """

    def __init__(self, db: cantools.database.Database, message_name: str, encoder: Encoder[T],
                 data_id: int, arbitration_id: int | None = None) -> None:
        self._message = db.get_message_by_name(message_name)
        self._encode = encoder
        self.arbitration_id = (
            self._message.frame_id if arbitration_id is None else arbitration_id
        )
        self.data_id = data_id
        self._counter = 0

    @property
    def counter(self) -> int:
        """The counter the next message will carry."""
        return self._counter

    def message(self, value: T) -> can.Message:
        """The next frame for `value` (advances the alive counter)."""
        data = self._encode(self._message, value, self._counter, self.data_id)
        self._counter = next_counter(self._counter)
        return can.Message(
            arbitration_id=self.arbitration_id, data=data, is_extended_id=False, dlc=8
        )
