"""Result files of a real server: streaming, downloading and reading them."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from _helpers import JOB_TIMEOUT_S, FinishedJob, vortex_scene
from partiflow_client import Client, Frame, JobState, read_diagnostics, read_frames, read_metadata

REQUESTED = ["id", "c", "u", "v"]


def _by_id(frame: Frame) -> dict[str, np.ndarray]:
    """The frame's fields with the particles sorted by their id."""
    order = np.argsort(frame["id"], kind="stable")
    return {name: values[order] for name, values in frame.fields.items()}


def test_frames_have_requested_fields_and_times(full_period_job: FinishedJob) -> None:
    frames = read_frames(full_period_job.path)
    assert [frame.t for frame in frames] == pytest.approx([float(k) for k in range(9)])
    assert [frame.log_time for frame in frames] == [k * 1_000_000_000 for k in range(9)]
    n = len(frames[0])
    assert n > 100, "a single vortex at h = 0.02 should have many particles"
    for frame in frames:
        assert list(frame.fields) == ["x", "y", "z", *REQUESTED]
        assert all(values.dtype == np.float64 and values.shape == (n,) for values in frame.fields.values())
        assert np.all(np.isfinite(frame.positions))
    ids = frames[0]["id"]
    assert len(np.unique(ids)) == n, "particle ids are not unique"
    assert full_period_job.job.frames == len(frames)


def test_single_vortex_returns_after_one_period(full_period_job: FinishedJob) -> None:
    frames = read_frames(full_period_job.path)
    start, end = _by_id(frames[0]), _by_id(frames[-1])
    assert frames[-1].t == pytest.approx(8.0)
    np.testing.assert_array_equal(start["id"], end["id"])
    np.testing.assert_allclose(end["x"], start["x"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(end["y"], start["y"], rtol=0, atol=1e-5)
    # ... while in between the flow moved them.
    middle = _by_id(frames[4])
    assert np.max(np.hypot(middle["x"] - start["x"], middle["y"] - start["y"])) > 0.05


def test_single_vortex_before_one_period_has_moved(half_period_job: FinishedJob) -> None:
    frames = read_frames(half_period_job.path)
    assert frames[-1].t == pytest.approx(4.0)
    start, end = _by_id(frames[0]), _by_id(frames[-1])
    displacement = np.hypot(end["x"] - start["x"], end["y"] - start["y"])
    assert np.max(displacement) > 0.05
    assert not np.allclose(end["x"], start["x"], rtol=0, atol=1e-5)


def test_f32_precision_gives_float32_fields(client: Client, tmp_path: Path) -> None:
    job = client.wait(client.submit(vortex_scene(1.0, precision="f32", name="f32")).id, timeout=JOB_TIMEOUT_S)
    frames = read_frames(client.download(job.id, tmp_path / "f32.mcap"))
    assert len(frames) == 2
    for frame in frames:
        assert list(frame.fields) == ["x", "y", "z", *REQUESTED]
        assert all(values.dtype == np.float32 for values in frame.fields.values())


@pytest.fixture(scope="module")
def two_second_frames(client: Client) -> list[Frame]:
    """The frames of a 2-unit single vortex run with the default compression."""
    job = client.wait(client.submit(vortex_scene(2.0, name="compression reference")).id, timeout=JOB_TIMEOUT_S)
    return read_frames(client.download_bytes(job.id))


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_every_chunk_compression_reads_the_same(
    client: Client, two_second_frames: list[Frame], compression: str
) -> None:
    scene = vortex_scene(2.0, name=f"compression {compression}").replace(
        'precision = "f64"', f'precision = "f64"\ncompression = "{compression}"'
    )
    job = client.wait(client.submit(scene).id, timeout=JOB_TIMEOUT_S)
    data = client.download_bytes(job.id)
    frames = read_frames(data)
    assert [frame.t for frame in frames] == [0.0, 1.0, 2.0]
    assert len(frames) == len(two_second_frames)
    for a, b in zip(frames, two_second_frames):
        a_fields, b_fields = _by_id(a), _by_id(b)
        for name in b_fields:
            np.testing.assert_array_equal(a_fields[name], b_fields[name])
    assert len(read_diagnostics(data)) == len(frames)


def test_stream_frames_matches_download(client: Client) -> None:
    # Enough frames (161) that the stream starts well before the job ends.
    job = client.submit(vortex_scene(8.0, every=0.05, name="stream"))
    chunks: list[bytes] = []
    live: list[tuple[JobState, int]] = []  # (job state, complete frames so far) at a few points
    for data in client.stream_frames(job.id):
        chunks.append(data)
        if len(chunks) in (1, 5, 25, 50):
            state = client.get(job.id).state
            live.append((state, len(read_frames(b"".join(chunks)))))
    streamed = b"".join(chunks)

    final = client.wait(job.id, timeout=JOB_TIMEOUT_S)
    assert final.state == JobState.SUCCEEDED
    downloaded = client.download_bytes(job.id)
    assert len(streamed) == len(downloaded) == final.result_bytes
    assert streamed == downloaded
    assert len(read_frames(streamed)) == final.frames == 161

    # The stream was live: chunks came while the job ran, and the part
    # received so far already read as complete frames.
    assert live and live[0][0] in (JobState.QUEUED, JobState.RUNNING), (
        f"the stream's first chunk arrived only after the job had finished: {live}"
    )
    counts = [count for _, count in live]
    assert counts == sorted(counts)
    assert any(state == JobState.RUNNING and 0 < count < 161 for state, count in live), live

    # Streaming a finished job gives the whole file again.
    assert b"".join(client.stream_frames(job.id)) == downloaded


def test_reader_accepts_path_bytes_and_file(full_period_job: FinishedJob) -> None:
    from_path = read_frames(full_period_job.path)
    from_str = read_frames(str(full_period_job.path))
    from_bytes = read_frames(full_period_job.data)
    with open(full_period_job.path, "rb") as f:
        from_file = read_frames(f)
    from_buffer = read_frames(io.BytesIO(full_period_job.data))
    for other in (from_str, from_bytes, from_file, from_buffer):
        assert len(other) == len(from_path)
        for a, b in zip(from_path, other):
            assert a.t == b.t
            for name in a.fields:
                np.testing.assert_array_equal(a[name], b[name])


def test_reader_stops_cleanly_at_a_truncated_end(full_period_job: FinishedJob) -> None:
    data = full_period_job.data
    full = read_frames(data)
    diagnostics = read_diagnostics(data)
    assert read_frames(b"") == [] and read_frames(data[:5]) == []

    seen_counts = set()
    for cut in sorted({*range(0, len(data), max(len(data) // 97, 1)), len(data) - 1, len(data) - 9}):
        partial = read_frames(data[:cut])
        seen_counts.add(len(partial))
        assert len(partial) <= len(full)
        for a, b in zip(partial, full):
            assert a.t == b.t
            for name in b.fields:
                np.testing.assert_array_equal(a[name], b[name])
        assert read_diagnostics(data[:cut]) == diagnostics[: len(read_diagnostics(data[:cut]))]
    # Every frame of a cut-off file is readable up to where it was cut.
    assert len(read_frames(data[: len(data) - 1])) == len(full)
    assert len(seen_counts) > 2, f"truncation points only ever gave {sorted(seen_counts)} frames"


def test_diagnostics(full_period_job: FinishedJob) -> None:
    records = read_diagnostics(full_period_job.path)
    frames = read_frames(full_period_job.path)
    assert records
    for record in records:
        for key in ("t", "step", "dt", "n_particles", "wall_s"):
            assert key in record, f"diagnostics record without {key!r}: {record}"
        assert record["n_particles"] == len(frames[0])
        assert record["dt"] >= 0 and record["wall_s"] >= 0
    times = [r["t"] for r in records]
    steps = [r["step"] for r in records]
    assert times == sorted(times) and steps == sorted(steps)
    assert times[0] == pytest.approx(0.0)
    assert times[-1] == pytest.approx(8.0)
    assert steps[-1] == full_period_job.job.steps


def test_metadata_records_scene_and_version(full_period_job: FinishedJob) -> None:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    metadata = read_metadata(full_period_job.path)
    assert "toml" in metadata["scene"]
    recorded = tomllib.loads(metadata["scene"]["toml"])
    submitted = tomllib.loads(full_period_job.scene_toml)
    assert recorded["preset"] == submitted["preset"] == "single_vortex"
    assert recorded["time"]["end"] == submitted["time"]["end"]
    assert recorded["params"]["period"] == submitted["params"]["period"]
    assert metadata["partiflow"].get("version"), metadata["partiflow"]
