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


def test_the_served_view_listens_where_the_config_says() -> None:
    """`[view] bind`: 127.0.0.1 by default (nothing but this computer reaches it); an
    address this computer does not have is refused up front, naming it."""
    import pytest

    from rigd.config import parse_config
    from rigd.errors import InputError

    cfg = parse_config("[view]\nmode = 'serve'\n", "view.toml")
    assert cfg.view.bind == "127.0.0.1"
    with pytest.raises(InputError, match=r"port \d+ on 192\.0\.2\.1"):
        LiveView.from_option("", "rigd-test", grpc_port=_free_port(), bind_ip="192.0.2.1")
    with pytest.raises(InputError, match=r"192\.0\.2\.1"):
        LiveView.from_config(parse_config("[view]\nmode = 'serve'\nbind = '192.0.2.1'\n",
                                          "view.toml").view)
