"""Fixtures that run the tests against a real partiflow server.

The server binary comes from the environment variable ``PARTIFLOW_BIN``; the
server tests fail (never skip) when it is not set. One server is started for
the whole session on ephemeral ports with a temporary data directory, and is
stopped with SIGTERM at the end; it must then exit cleanly.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import threading
from collections.abc import Iterator

import pytest

from partiflow_client import Client

from _helpers import FinishedJob, Server, run_job, vortex_scene

LISTENING = re.compile(r"^listening grpc=(\S+) http=(\S+)$")
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 30.0


def _server_binary() -> str:
    binary = os.environ.get("PARTIFLOW_BIN")
    if not binary:
        pytest.fail(
            "PARTIFLOW_BIN is not set: point it at the partiflow server binary "
            "(these tests run against a real server and do not skip)",
            pytrace=False,
        )
    if not (os.path.isfile(binary) and os.access(binary, os.X_OK)):
        pytest.fail(f"PARTIFLOW_BIN={binary!r} is not an executable file", pytrace=False)
    return binary


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """Start ``partiflow serve`` for the session and stop it afterwards."""
    binary = _server_binary()
    root = tmp_path_factory.mktemp("partiflow")
    data_dir = root / "data"
    data_dir.mkdir()
    log_path = root / "server.log"
    with open(log_path, "w") as log:
        process = subprocess.Popen(
            [
                binary, "serve",
                "--data-dir", str(data_dir),
                "--grpc", "127.0.0.1:0",
                "--http", "127.0.0.1:0",
                "--workers", "1",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
        )

    # Read stdout on a thread: the first line announces the addresses, and
    # anything after it is drained so the server never blocks on a full pipe.
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, name="partiflow-stdout", daemon=True).start()

    srv: Server | None = None
    try:
        try:
            first = lines.get(timeout=START_TIMEOUT_S)
        except queue.Empty:
            first = None
            reason = f"no output within {START_TIMEOUT_S:.0f} s"
        else:
            reason = "it exited" if first is None else f"its first line was {first!r}"
        match = LISTENING.match(first.rstrip("\n")) if first else None
        if match is None:
            process.kill()
            process.wait()
            tail = log_path.read_text(errors="replace")[-4000:]
            pytest.fail(
                f"partiflow serve did not print 'listening grpc=... http=...': {reason} "
                f"(exit code {process.returncode}); stderr:\n{tail}",
                pytrace=False,
            )
        srv = Server(match.group(1), match.group(2), data_dir, log_path, process)
        yield srv
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
                pytest.fail(f"partiflow serve did not stop within {STOP_TIMEOUT_S:.0f} s of SIGTERM", pytrace=False)
        if srv is not None and process.returncode != 0:
            pytest.fail(
                f"partiflow serve exited with code {process.returncode} after SIGTERM; stderr:\n{srv.log_tail()}",
                pytrace=False,
            )


@pytest.fixture(scope="session")
def client(server: Server) -> Iterator[Client]:
    """A :class:`Client` connected to the session's server."""
    with Client(server.grpc_address) as c:
        yield c


@pytest.fixture(scope="session")
def full_period_job(client: Client, tmp_path_factory: pytest.TempPathFactory) -> FinishedJob:
    """A single vortex run for exactly one period (end = period = 8, a frame every 1)."""
    return run_job(client, vortex_scene(8.0, name="full period"), tmp_path_factory.mktemp("full"))


@pytest.fixture(scope="session")
def half_period_job(client: Client, tmp_path_factory: pytest.TempPathFactory) -> FinishedJob:
    """A single vortex run for half a period (end = 4, period = 8)."""
    return run_job(client, vortex_scene(4.0, name="half period"), tmp_path_factory.mktemp("half"))
