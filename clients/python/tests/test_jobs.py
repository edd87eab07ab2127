"""The job API of a real server: submit, get, list, watch, wait, cancel, errors."""

from __future__ import annotations

import uuid
from pathlib import Path

import grpc
import pytest

from _helpers import JOB_TIMEOUT_S, vortex_scene
from partiflow_client import (
    Client,
    JobEventKind,
    JobNotFound,
    JobState,
    ResultNotReady,
    SceneError,
    read_frames,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"


def test_submit_and_wait(client: Client) -> None:
    submitted = client.submit(vortex_scene(2.0, name="submit and wait"))
    assert submitted.id
    assert submitted.state in (JobState.QUEUED, JobState.RUNNING, JobState.SUCCEEDED)
    assert submitted.scene_name == "submit and wait"
    assert submitted.solver == "advect2d"
    assert submitted.end_time == pytest.approx(2.0)
    assert submitted.submitted_at is not None

    job = client.wait(submitted.id, timeout=JOB_TIMEOUT_S)
    assert job.id == submitted.id
    assert job.state == JobState.SUCCEEDED, job.error
    assert job.error == ""
    assert job.progress == pytest.approx(1.0)
    assert job.sim_time == pytest.approx(2.0)
    assert job.frames == 3  # t = 0, 1, 2
    assert job.steps > 0
    assert job.attempts == 1
    assert job.result_bytes > 0
    assert job.submitted_at is not None and job.started_at is not None and job.finished_at is not None
    assert job.submitted_at <= job.started_at <= job.finished_at

    assert client.get(job.id) == job


def test_list_is_newest_first_and_filters_by_state(client: Client) -> None:
    first = client.submit(vortex_scene(0.0, name="list first"))
    second = client.submit(vortex_scene(0.0, name="list second"))
    ids = [job.id for job in client.list()]
    assert first.id in ids and second.id in ids
    assert ids.index(second.id) < ids.index(first.id), "ListJobs must list newest first"

    client.wait(first.id, timeout=JOB_TIMEOUT_S)
    client.wait(second.id, timeout=JOB_TIMEOUT_S)
    succeeded = client.list(state=JobState.SUCCEEDED)
    assert {first.id, second.id} <= {job.id for job in succeeded}
    assert all(job.state == JobState.SUCCEEDED for job in succeeded)
    assert not any(job.id in (first.id, second.id) for job in client.list(state=JobState.QUEUED))
    assert len(client.list(limit=1)) == 1


def test_watch_reports_every_frame_and_ends_when_done(client: Client) -> None:
    job = client.submit(vortex_scene(4.0, every=0.5, name="watch"))
    events = list(client.watch(job.id, timeout=JOB_TIMEOUT_S))

    assert events, "WatchJob sent nothing"
    assert events[0].kind == JobEventKind.SNAPSHOT
    assert all(event.kind != JobEventKind.SNAPSHOT for event in events[1:])
    assert all(event.job.id == job.id for event in events)
    final = events[-1].job
    assert final.state == JobState.SUCCEEDED, final.error
    assert final.frames == 9  # t = 0, 0.5, ..., 4
    assert not any(event.job.done for event in events[:-1]), "events after the terminal one"

    progress = [event.job.progress for event in events]
    frames = [event.job.frames for event in events]
    assert progress == sorted(progress) and frames == sorted(frames)
    written = sum(1 for event in events if event.kind == JobEventKind.FRAME_WRITTEN)
    assert written == final.frames - events[0].job.frames
    if events[0].job.state != final.state:
        assert any(event.kind == JobEventKind.STATE_CHANGED for event in events)


def test_unknown_job_raises_job_not_found(client: Client) -> None:
    missing = str(uuid.uuid4())
    with pytest.raises(JobNotFound) as err:
        client.get(missing)
    assert err.value.code == grpc.StatusCode.NOT_FOUND
    assert err.value.details
    with pytest.raises(JobNotFound):
        client.cancel(missing)
    with pytest.raises(JobNotFound):
        list(client.watch(missing))
    with pytest.raises(JobNotFound):
        list(client.stream_frames(missing))
    with pytest.raises(JobNotFound):
        client.download_bytes(missing)


def test_unknown_key_is_a_scene_error_naming_it(client: Client) -> None:
    scene = vortex_scene(1.0) + "bogus_key = 1\n"  # lands in [output], the last table
    with pytest.raises(SceneError) as err:
        client.submit(scene)
    assert err.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "output.bogus_key" in str(err.value)


def test_negative_end_is_a_scene_error_naming_time_end(client: Client) -> None:
    with pytest.raises(SceneError) as err:
        client.submit(vortex_scene(-1.0))
    assert any(p.startswith("time.end") for p in err.value.problems), err.value.problems


def test_scene_error_lists_every_bad_key(client: Client) -> None:
    scene = vortex_scene(-1.0).replace('precision = "f64"', 'precision = "f16"\nbogus_key = 1')
    with pytest.raises(SceneError) as err:
        client.submit(scene)
    problems = err.value.problems
    assert len(problems) >= 3, problems
    for key in ("time.end", "output.precision", "output.bogus_key"):
        assert any(key in p for p in problems), f"{key} not named in {problems}"


def test_invalid_toml_is_a_scene_error(client: Client) -> None:
    with pytest.raises(SceneError) as err:
        client.submit('name = "unterminated\n')
    assert "TOML" in str(err.value) or "toml" in str(err.value)


def test_cancel_running_job_keeps_a_readable_result(client: Client, tmp_path: Path) -> None:
    # Long enough that it is still running when cancelled (a frame every 0.1).
    job = client.submit(vortex_scene(1.0e6, every=0.1, name="long"))
    for event in client.watch(job.id, timeout=JOB_TIMEOUT_S):
        if event.job.state == JobState.RUNNING and event.job.frames >= 2:
            break
        assert not event.job.done, f"the long job ended early: {event.job}"
    else:
        pytest.fail("the watch ended before the long job was running")

    with pytest.raises(ResultNotReady) as err:
        client.download_bytes(job.id)
    assert err.value.code == grpc.StatusCode.FAILED_PRECONDITION

    client.cancel(job.id)
    final = client.wait(job.id, timeout=60)
    assert final.state == JobState.CANCELLED
    assert final.finished_at is not None
    assert final.sim_time < final.end_time

    path = client.download(job.id, tmp_path / "cancelled.mcap")
    data = path.read_bytes()
    assert data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC), "the cancelled job's MCAP is not complete"
    assert len(data) == final.result_bytes
    frames = read_frames(data)
    assert len(frames) == final.frames >= 2
    times = [frame.t for frame in frames]
    assert times == sorted(times) and times[0] == 0.0

    again = client.cancel(job.id)
    assert again.state == JobState.CANCELLED and again.finished_at == final.finished_at


def test_cancel_finished_job_changes_nothing(client: Client) -> None:
    job = client.wait(client.submit(vortex_scene(0.0, name="done")).id, timeout=JOB_TIMEOUT_S)
    assert job.state == JobState.SUCCEEDED
    after = client.cancel(job.id)
    assert after.state == JobState.SUCCEEDED
    assert after == client.get(job.id)


def test_cancel_queued_job_never_runs(client: Client) -> None:
    # The session's server has one worker: a long job keeps the next one queued.
    blocker = client.submit(vortex_scene(1.0e6, every=0.1, name="blocker"))
    queued = client.submit(vortex_scene(1.0, name="queued"))
    try:
        assert client.get(queued.id).state == JobState.QUEUED
        client.cancel(queued.id)
        final = client.wait(queued.id, timeout=60)
        assert final.state == JobState.CANCELLED
        assert final.started_at is None and final.frames == 0 and final.attempts == 0
        with pytest.raises(JobNotFound):  # NOT_FOUND: it has no result
            client.download_bytes(queued.id)
    finally:
        client.cancel(blocker.id)
        client.cancel(queued.id)
    assert client.wait(blocker.id, timeout=60).state == JobState.CANCELLED
