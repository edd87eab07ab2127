"""examples/plot_frame.py runs end to end and writes a PNG."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from _helpers import FinishedJob, Server, vortex_scene

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plot_frame.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(EXAMPLE), *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(autouse=True)
def _needs_matplotlib() -> None:
    pytest.importorskip("matplotlib", reason="the example needs the [plot] extra")


def test_plot_a_result_file(full_period_job: FinishedJob, tmp_path: Path) -> None:
    out = tmp_path / "frame.png"
    result = _run("--mcap", str(full_period_job.path), "--frame", "4", "--field", "c", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert out.read_bytes().startswith(PNG_MAGIC)
    assert "t = 4" in result.stdout


def test_plot_a_submitted_scene(server: Server, tmp_path: Path) -> None:
    scene = tmp_path / "scene.toml"
    scene.write_text(vortex_scene(1.0, name="example"))
    out = tmp_path / "speed.png"
    result = _run("--server", server.grpc_address, "--scene", str(scene), "--field", "speed", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert out.read_bytes().startswith(PNG_MAGIC)


def test_unknown_field_is_reported(full_period_job: FinishedJob, tmp_path: Path) -> None:
    result = _run("--mcap", str(full_period_job.path), "--field", "nope", "--out", str(tmp_path / "x.png"))
    assert result.returncode != 0
    assert "no field 'nope'" in result.stderr
