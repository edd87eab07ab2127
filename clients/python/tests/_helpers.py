"""Scene builders and job helpers shared by the server tests."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

from partiflow_client import Client, Job

JOB_TIMEOUT_S = 300.0


@dataclass
class Server:
    """A running ``partiflow serve`` process."""

    grpc_address: str
    http_address: str
    data_dir: Path
    log_path: Path
    process: subprocess.Popen[str]

    def url(self, path: str) -> str:
        """The HTTP URL of ``path`` (which starts with ``/``)."""
        return f"http://{self.http_address}{path}"

    def log_tail(self, n: int = 40) -> str:
        """The last ``n`` lines the server wrote to stderr."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def vortex_scene(
    end: float,
    *,
    period: float = 8.0,
    h: float = 0.02,
    every: float = 1.0,
    fields: tuple[str, ...] = ("id", "c", "u", "v"),
    precision: str = "f64",
    name: str = "single vortex",
) -> str:
    """The TOML text of a ``single_vortex`` scene of the ``advect2d`` solver."""
    field_list = ", ".join(f'"{f}"' for f in fields)
    return f"""\
name = "{name}"
solver = "advect2d"
preset = "single_vortex"

[params]
period = {period!r}

[resolution]
h = {h!r}

[time]
end = {end!r}

[output]
every = {every!r}
fields = [{field_list}]
precision = "{precision}"
"""


@dataclass
class FinishedJob:
    """A job that ran to completion, with its downloaded result."""

    job: Job
    scene_toml: str
    path: Path
    data: bytes


def run_job(client: Client, scene_toml: str, directory: Path) -> FinishedJob:
    """Submit ``scene_toml``, wait for success and download the result into ``directory``."""
    job = client.wait(client.submit(scene_toml).id, timeout=JOB_TIMEOUT_S)
    path = client.download(job.id, directory / f"{job.id}.mcap")
    return FinishedJob(job, scene_toml, path, path.read_bytes())
