"""A real formation-server for the tests: the binary from $FORMATION_SERVER
(``tests/python.rs`` sets it to the one cargo built) or the workspace's
``target/debug/formation-server``, on an ephemeral port."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Iterator, List, Optional

import pytest

from formation_client import Client

ROOT = Path(__file__).resolve().parents[3]


def binary() -> str:
    b = os.environ.get("FORMATION_SERVER") or str(ROOT / "target" / "debug" / "formation-server")
    if not Path(b).exists():
        pytest.fail(f"no server binary at {b}: build it (cargo build) or set FORMATION_SERVER")
    return b


class Server:
    """The binary as a child process; ``url`` once it listens."""

    def __init__(self, *args: str, listen: str = "127.0.0.1:0", demo: bool = False):
        self.dir = tempfile.mkdtemp(prefix="formation-py-")
        cmd = [binary(), "--listen", listen, "--recordings-dir", self.dir, *args]
        if not demo:
            cmd += ["--no-demo"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env={**os.environ, "RUST_LOG": "warn"})
        assert self.proc.stdout is not None
        first = self.proc.stdout.readline()
        m = re.search(r"listening on (\S+)", first)
        if not m:
            self.proc.kill()
            raise RuntimeError(f"the server printed {first!r}")
        self.url = m.group(1).rstrip("/")
        self.lines: List[str] = []
        threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True).start()  # type: ignore[arg-type]

    @property
    def port(self) -> int:
        return int(self.url.rsplit(":", 1)[1])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def server() -> Iterator[Server]:
    # Tests create sessions as fast as they like (the limit has its own test).
    s = Server("--session-creates-per-second", "1000")
    yield s
    s.stop()


@pytest.fixture()
def client(server: Server) -> Iterator[Client]:
    with Client(server.url) as c:
        yield c


def wait_for(f, timeout: float = 10.0, every: float = 0.05):
    """Polls ``f`` until it returns something truthy; that, or the last value after ``timeout``."""
    end = time.monotonic() + timeout
    v = f()
    while not v and time.monotonic() < end:
        time.sleep(every)
        v = f()
    return v
