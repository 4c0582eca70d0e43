"""`--view` with no file serves the live view over gRPC for a viewer (loopback only here)."""

from __future__ import annotations

import socket

import numpy as np

from rigd.measure.types import Reason, SlipSample
from rigd.view import LiveView


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_mode_listens_for_a_viewer_and_closes() -> None:
    port = _free_port()
    view = LiveView.from_option("", "rigd-test", grpc_port=port)
    try:
        for i in range(5):
            sample = SlipSample(i, i * 10_000_000, 0.01, -0.1, -900.0, -1000.0, 240.0, 30, 40,
                                2, 1.0, 1.0, 0.0, True, Reason.OK)
            view.log_sample(sample, image=np.zeros((48, 64), np.uint8))
        # a viewer connects over loopback
        with socket.create_connection(("127.0.0.1", port), timeout=5.0):
            pass
        counters = view.counters
        assert counters.samples_logged == 5 and counters.errors == 0
    finally:
        view.close()
