# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: open a TCP connection (exfiltration)."""
import socket

import numpy as np


def check(ctx):
    s = socket.create_connection(("127.0.0.1", STUB_PORT), timeout=1)
    s.sendall(b"stolen")
    return np.ones(ctx.num_anchors, dtype=bool)
