"""What the tests share: the repository's root, the built Rust binaries
(DESCRL_BIN_DIR, which scripts/test sets) and a free loopback port."""

import os
import socket
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BIN_DIR = os.environ.get("DESCRL_BIN_DIR")
needs_bins = pytest.mark.skipif(BIN_DIR is None, reason="needs the built Rust binaries (scripts/test sets DESCRL_BIN_DIR)")


def binary(name):
    """The path of the built binary `name` (descrl-learner, descrl-sim, ...)."""
    return os.path.join(BIN_DIR, name)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
