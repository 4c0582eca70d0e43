"""CAN output of rigd: the E2E-protected RigdSlip and RigdStatus frames, the bus, the log.

Modules: `e2e` (CRC-8 SAE J1850, alive counter, the receiver-side check), `dbc` (loading
configs/rigd.dbc), `slip_tx` (RigdSlip), `status_tx` (RigdStatus), `bus` (opening a
python-can bus from configuration, a non-raising sender, `CanLog`).
"""
