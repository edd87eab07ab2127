"""Exceptions raised by :mod:`partiflow_client`.

Every error that comes from the server is a :class:`PartiflowError` carrying
the gRPC status code and the server's own message; the most common codes have
their own subclasses so callers can catch exactly what they expect::

    try:
        client.submit(toml_text)
    except SceneError as err:
        print("bad scene:", *err.problems, sep="\\n  ")
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import grpc

if TYPE_CHECKING:  # pragma: no cover - import for type checkers only
    from .client import Job

__all__ = [
    "PartiflowError",
    "SceneError",
    "JobNotFound",
    "ResultNotReady",
    "ServerUnavailable",
    "JobFailed",
    "WaitTimeout",
    "StreamError",
    "from_rpc_error",
]


class PartiflowError(Exception):
    """Base class of every error raised by this package.

    Attributes:
        code: The gRPC status code of the failed call, or ``None`` for errors
            that did not come from a gRPC status (e.g. :class:`JobFailed`).
        details: The server's message (the gRPC status details), verbatim.
    """

    def __init__(self, details: str, code: grpc.StatusCode | None = None) -> None:
        self.code = code
        self.details = details
        prefix = f"{code.name}: " if code is not None else ""
        super().__init__(f"{prefix}{details}")


class SceneError(PartiflowError):
    """The server rejected the scene (``INVALID_ARGUMENT``).

    The server's message has one line per offending key, each naming the key's
    path (for example ``time.end: must be >= 0, got -1``); they are available
    one by one in :attr:`problems`.
    """

    @property
    def problems(self) -> list[str]:
        """The non-empty lines of the server's message."""
        return [line.strip() for line in self.details.splitlines() if line.strip()]


class JobNotFound(PartiflowError):
    """No job has the given id (``NOT_FOUND``), or it has no result file."""


class ResultNotReady(PartiflowError):
    """The job has not finished, so it has no result yet (``FAILED_PRECONDITION``)."""


class ServerUnavailable(PartiflowError):
    """The server could not be reached (``UNAVAILABLE``)."""


class StreamError(PartiflowError):
    """A byte stream from the server broke its contract (e.g. a gap in offsets)."""


class JobFailed(PartiflowError):
    """The job reached the FAILED state; :attr:`job` holds its final state."""

    def __init__(self, job: Job) -> None:
        self.job = job
        reason = job.error or "no reason given"
        super().__init__(f"job {job.id} failed: {reason}")


class WaitTimeout(PartiflowError, TimeoutError):
    """:meth:`Client.wait` gave up before the job reached a terminal state."""


_BY_CODE: dict[grpc.StatusCode, type[PartiflowError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: SceneError,
    grpc.StatusCode.NOT_FOUND: JobNotFound,
    grpc.StatusCode.FAILED_PRECONDITION: ResultNotReady,
    grpc.StatusCode.UNAVAILABLE: ServerUnavailable,
}


def from_rpc_error(err: grpc.RpcError) -> PartiflowError:
    """Turn a :class:`grpc.RpcError` into the matching :class:`PartiflowError`.

    The returned exception keeps the status code and the server's message;
    callers should ``raise from_rpc_error(err) from err`` so the original error
    stays attached as the cause.
    """
    code = err.code() if isinstance(err, grpc.Call) else grpc.StatusCode.UNKNOWN
    details = (err.details() if isinstance(err, grpc.Call) else None) or str(err)
    cls = _BY_CODE.get(code, PartiflowError)
    return cls(details, code)
