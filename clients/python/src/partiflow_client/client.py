"""A thin, typed client of the partiflow ``SimulationService`` gRPC API.

Example::

    from partiflow_client import Client, read_frames

    with Client("127.0.0.1:50051") as client:
        job = client.submit(open("scene.toml").read())
        job = client.wait(job.id, timeout=600)
        path = client.download(job.id, "result.mcap")
    frames = read_frames(path)
"""

from __future__ import annotations

import datetime as _dt
import enum
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc

from ._proto.partiflow.v1 import simulation_pb2 as pb
from ._proto.partiflow.v1 import simulation_pb2_grpc as pb_grpc
from .errors import (
    JobFailed,
    PartiflowError,
    StreamError,
    WaitTimeout,
    from_rpc_error,
)

__all__ = ["Client", "Job", "JobState", "JobEvent", "JobEventKind"]

DEFAULT_ADDRESS = "127.0.0.1:50051"


class JobState(enum.IntEnum):
    """The life-cycle state of a job (mirrors ``partiflow.v1.JobState``)."""

    UNSPECIFIED = pb.JOB_STATE_UNSPECIFIED
    QUEUED = pb.JOB_STATE_QUEUED
    RUNNING = pb.JOB_STATE_RUNNING
    SUCCEEDED = pb.JOB_STATE_SUCCEEDED
    FAILED = pb.JOB_STATE_FAILED
    CANCELLED = pb.JOB_STATE_CANCELLED

    @property
    def terminal(self) -> bool:
        """Whether the job can no longer change (succeeded, failed or cancelled)."""
        return self in (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED)


class JobEventKind(enum.IntEnum):
    """What a :class:`JobEvent` reports (mirrors ``partiflow.v1.JobEventKind``)."""

    UNSPECIFIED = pb.JOB_EVENT_KIND_UNSPECIFIED
    SNAPSHOT = pb.JOB_EVENT_KIND_SNAPSHOT
    STATE_CHANGED = pb.JOB_EVENT_KIND_STATE_CHANGED
    PROGRESS = pb.JOB_EVENT_KIND_PROGRESS
    FRAME_WRITTEN = pb.JOB_EVENT_KIND_FRAME_WRITTEN


def _enum_or_int(cls: type[enum.IntEnum], value: int) -> Any:
    """``cls(value)``, or the plain int for values this client does not know."""
    try:
        return cls(value)
    except ValueError:
        return value


def _timestamp(msg: pb.Job, field: str) -> _dt.datetime | None:
    """A ``google.protobuf.Timestamp`` field as an aware UTC datetime, or None if unset."""
    if not msg.HasField(field):
        return None
    return getattr(msg, field).ToDatetime(tzinfo=_dt.timezone.utc)


@dataclass(frozen=True)
class Job:
    """A snapshot of a job, as the server reported it.

    Times are timezone-aware UTC datetimes, ``None`` until the event happened.
    """

    id: str
    state: JobState
    progress: float
    error: str
    submitted_at: _dt.datetime | None
    started_at: _dt.datetime | None
    finished_at: _dt.datetime | None
    scene_name: str
    solver: str
    frames: int
    steps: int
    sim_time: float
    end_time: float
    attempts: int
    result_bytes: int

    @classmethod
    def from_proto(cls, msg: pb.Job) -> Job:
        """Build a :class:`Job` from a ``partiflow.v1.Job`` message."""
        return cls(
            id=msg.id,
            state=_enum_or_int(JobState, msg.state),
            progress=msg.progress,
            error=msg.error,
            submitted_at=_timestamp(msg, "submitted_at"),
            started_at=_timestamp(msg, "started_at"),
            finished_at=_timestamp(msg, "finished_at"),
            scene_name=msg.scene_name,
            solver=msg.solver,
            frames=msg.frames,
            steps=msg.steps,
            sim_time=msg.sim_time,
            end_time=msg.end_time,
            attempts=msg.attempts,
            result_bytes=msg.result_bytes,
        )

    @property
    def done(self) -> bool:
        """Whether the job is in a terminal state."""
        return isinstance(self.state, JobState) and self.state.terminal


@dataclass(frozen=True)
class JobEvent:
    """One event of :meth:`Client.watch`: what happened, and the job after it."""

    kind: JobEventKind
    job: Job

    @classmethod
    def from_proto(cls, msg: pb.JobEvent) -> JobEvent:
        """Build a :class:`JobEvent` from a ``partiflow.v1.JobEvent`` message."""
        return cls(kind=_enum_or_int(JobEventKind, msg.kind), job=Job.from_proto(msg.job))


class Client:
    """A connection to a partiflow server's gRPC API.

    Args:
        address: ``host:port`` of the server's gRPC listener.
        timeout: Deadline in seconds for each unary call (submit, get, list,
            cancel); ``None`` waits as long as it takes. Streaming calls have
            no deadline except where a method takes its own ``timeout``.
        channel: An already configured :class:`grpc.Channel` to use instead of
            opening an insecure one to ``address``.

    Every method raises a :class:`~partiflow_client.errors.PartiflowError`
    subclass when the server answers with an error status. Use the client as a
    context manager, or call :meth:`close`, to release the channel.
    """

    def __init__(
        self,
        address: str = DEFAULT_ADDRESS,
        *,
        timeout: float | None = 30.0,
        channel: grpc.Channel | None = None,
    ) -> None:
        self.address = address
        self.timeout = timeout
        self._channel = channel if channel is not None else grpc.insecure_channel(address)
        self._stub = pb_grpc.SimulationServiceStub(self._channel)

    # -- lifetime ---------------------------------------------------------

    def close(self) -> None:
        """Close the underlying channel; the client cannot be used afterwards."""
        self._channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.address!r})"

    # -- unary calls ------------------------------------------------------

    def _call(self, method: Any, request: Any) -> Any:
        try:
            return method(request, timeout=self.timeout)
        except grpc.RpcError as err:
            raise from_rpc_error(err) from err

    def submit(self, scene_toml: str) -> Job:
        """Validate a scene (the text of a scene TOML file) and queue a job for it.

        Raises:
            SceneError: The scene is invalid; the message names each bad key.
        """
        return Job.from_proto(self._call(self._stub.SubmitJob, pb.SubmitJobRequest(scene_toml=scene_toml)))

    def get(self, job_id: str) -> Job:
        """The job's current state.

        Raises:
            JobNotFound: No job has this id.
        """
        return Job.from_proto(self._call(self._stub.GetJob, pb.GetJobRequest(id=job_id)))

    def list(self, state: JobState | None = None, limit: int = 0) -> list[Job]:
        """Jobs, newest first.

        Args:
            state: Only jobs in this state; ``None`` lists all.
            limit: At most this many jobs; 0 means the server's default.
        """
        request = pb.ListJobsRequest(state=pb.JobState.Name(int(state or JobState.UNSPECIFIED)), limit=limit)
        response = self._call(self._stub.ListJobs, request)
        return [Job.from_proto(job) for job in response.jobs]

    def cancel(self, job_id: str) -> Job:
        """Cancel a queued or running job and return its state after the request.

        A running job stops at its next step; cancelling a finished job changes
        nothing. Use :meth:`wait` to see it reach CANCELLED.

        Raises:
            JobNotFound: No job has this id.
        """
        return Job.from_proto(self._call(self._stub.CancelJob, pb.CancelJobRequest(id=job_id)))

    # -- streaming calls --------------------------------------------------

    def watch(self, job_id: str, *, timeout: float | None = None) -> Iterator[JobEvent]:
        """Follow a job: its current state first, then one event per change.

        The iterator ends after the job reaches a terminal state.

        Args:
            job_id: The job to follow.
            timeout: Deadline in seconds for the whole stream (``None``: none).

        Raises:
            JobNotFound: No job has this id.
            WaitTimeout: The deadline passed before the stream ended.
        """
        call = self._stub.WatchJob(pb.WatchJobRequest(id=job_id), timeout=timeout)
        try:
            for event in call:
                yield JobEvent.from_proto(event)
        except grpc.RpcError as err:
            if err.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                raise WaitTimeout(f"watching job {job_id}: deadline of {timeout} s exceeded", err.code()) from err
            raise from_rpc_error(err) from err
        finally:
            call.cancel()

    def wait(self, job_id: str, timeout: float | None = None) -> Job:
        """Block until the job reaches a terminal state and return it.

        A CANCELLED job is returned like a SUCCEEDED one (check ``job.state``);
        a FAILED job raises :class:`~partiflow_client.errors.JobFailed`.

        If the watch stream ends early (e.g. the server restarted), the job is
        polled and watched again until it is done or ``timeout`` passes.

        Args:
            job_id: The job to wait for.
            timeout: Give up after this many seconds (``None``: never).

        Raises:
            JobFailed: The job failed; ``err.job.error`` says why.
            JobNotFound: No job has this id.
            WaitTimeout: ``timeout`` passed first.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            job: Job | None = None
            try:
                for event in self.watch(job_id, timeout=remaining):
                    job = event.job
                    if job.done:
                        break
            except WaitTimeout:
                raise WaitTimeout(
                    f"job {job_id} not finished after {timeout} s"
                    + (f" (state {getattr(job.state, 'name', job.state)}, progress {job.progress:.0%})" if job else ""),
                    None,
                ) from None
            except PartiflowError as err:
                # A dropped connection ends the stream with UNAVAILABLE; retry below.
                if err.code != grpc.StatusCode.UNAVAILABLE:
                    raise
            if job is None or not job.done:
                job = self.get(job_id)
            if job.done:
                if job.state == JobState.FAILED:
                    raise JobFailed(job)
                return job
            if deadline is not None and time.monotonic() >= deadline:
                raise WaitTimeout(f"job {job_id} not finished after {timeout} s", None)
            time.sleep(0.2)

    def stream_frames(self, job_id: str) -> Iterator[bytes]:
        """The job's MCAP bytes from the first byte, live while it runs.

        The chunks concatenate to the job's result file; the iterator ends when
        the job ends. Each chunk's offset is checked against the bytes received
        so far.

        Raises:
            JobNotFound: No job has this id.
            StreamError: The server sent a chunk out of order.
        """
        yield from self._byte_stream(self._stub.StreamFrames, pb.StreamFramesRequest(id=job_id))

    def download(self, job_id: str, path: str | os.PathLike[str]) -> Path:
        """Save the finished job's result MCAP at ``path`` and return the path.

        The file is written next to ``path`` under a temporary name and renamed
        into place once complete, so ``path`` never holds a partial download.

        Raises:
            ResultNotReady: The job has not finished yet.
            JobNotFound: No job has this id, or the job has no result.
        """
        target = Path(path)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
        try:
            with os.fdopen(fd, "wb") as out:
                for data in self._byte_stream(self._stub.DownloadResult, pb.DownloadResultRequest(id=job_id)):
                    out.write(data)
            os.replace(tmp_name, target)
        except BaseException:
            os.unlink(tmp_name)
            raise
        return target

    def download_bytes(self, job_id: str) -> bytes:
        """The finished job's result MCAP, in memory (see :meth:`download`)."""
        return b"".join(self._byte_stream(self._stub.DownloadResult, pb.DownloadResultRequest(id=job_id)))

    def _byte_stream(self, method: Any, request: Any) -> Iterator[bytes]:
        """Yield the data of a ``DataChunk`` stream, checking that offsets are contiguous."""
        call = method(request)
        received = 0
        try:
            for chunk in call:
                if chunk.offset != received:
                    raise StreamError(
                        f"chunk at offset {chunk.offset}, expected {received}: the stream has a gap or overlap"
                    )
                received += len(chunk.data)
                yield chunk.data
        except grpc.RpcError as err:
            raise from_rpc_error(err) from err
        finally:
            call.cancel()
