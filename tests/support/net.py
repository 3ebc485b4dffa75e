"""Loopback helpers for tests and benches (nothing here leaves the machine)."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 free now (bound and released: another program may take it)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def netns_problem() -> str | None:
    """Why a private network namespace (unshare -n) with python-can's udp_multicast cannot be
    had here, or None when it can."""
    if not sys.platform.startswith("linux") or shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs Linux with unshare and ip"
    r = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    if r.returncode != 0:
        return f"network namespaces not permitted here: {r.stderr.decode().strip()}"
    try:
        import msgpack  # noqa: F401  (python-can's udp_multicast needs it)
    except ImportError:
        return "msgpack not installed (pip install bowdend[udp])"
    return None
