"""Python client of the partiflow simulation service.

* :class:`Client` talks to a server's gRPC API: submit scenes, follow jobs,
  stream or download their MCAP results.
* :func:`read_frames`, :func:`read_diagnostics` and :func:`read_metadata` read
  those MCAP files (finished or still being written) into numpy arrays and
  Python objects.
"""

from .client import Client, Job, JobEvent, JobEventKind, JobState
from .errors import (
    JobFailed,
    JobNotFound,
    PartiflowError,
    ResultNotReady,
    SceneError,
    ServerUnavailable,
    StreamError,
    WaitTimeout,
)
from .mcap_reader import Frame, McapFormatError, iter_frames, read_diagnostics, read_frames, read_metadata

__version__ = "0.1.0"

__all__ = [
    "Client",
    "Job",
    "JobEvent",
    "JobEventKind",
    "JobState",
    "PartiflowError",
    "SceneError",
    "JobNotFound",
    "ResultNotReady",
    "ServerUnavailable",
    "StreamError",
    "JobFailed",
    "WaitTimeout",
    "Frame",
    "McapFormatError",
    "iter_frames",
    "read_frames",
    "read_diagnostics",
    "read_metadata",
    "__version__",
]
