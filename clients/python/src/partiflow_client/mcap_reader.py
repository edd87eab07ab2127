"""Read partiflow result files (MCAP) into numpy arrays.

A job's MCAP file holds:

* channel ``/particles``: one ``foxglove.PointCloud`` message (protobuf, with
  its schema embedded as a FileDescriptorSet) per output frame, logged at the
  simulated time in nanoseconds. Each point has the fields ``x``, ``y``, ``z``
  and then the scene's requested output fields (``id``, ``c``, ``u``, ...),
  packed little-endian with ``point_stride`` bytes per point;
* channel ``/diagnostics``: JSON messages with ``t``, ``step``, ``dt``,
  ``n_particles``, ``wall_s`` and method-specific values;
* metadata records ``scene`` (key ``toml``: the scene file) and ``partiflow``
  (the server's version).

The file of a running job is still being written: it has no summary section
and may end in the middle of a record. Every function here therefore reads the
file front to back (``log_time_order=False``) and stops quietly at a truncated
end, returning what was complete; this makes them usable on a file that is
being downloaded or streamed (:meth:`partiflow_client.Client.stream_frames`).
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import IO, Any, Callable, Union

import numpy as np
from mcap.decoder import DecoderFactory
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

__all__ = [
    "Frame",
    "McapFormatError",
    "Source",
    "PARTICLES_TOPIC",
    "DIAGNOSTICS_TOPIC",
    "iter_frames",
    "read_frames",
    "read_diagnostics",
    "read_metadata",
    "point_cloud_fields",
]

PARTICLES_TOPIC = "/particles"
DIAGNOSTICS_TOPIC = "/diagnostics"
POINT_CLOUD_SCHEMA = "foxglove.PointCloud"

#: Where to read an MCAP from: a path, the file's bytes, or a binary file object
#: (read from its current position; not closed).
Source = Union[str, "os.PathLike[str]", bytes, bytearray, memoryview, IO[bytes]]

# foxglove.PackedElementField.NumericType names -> little-endian numpy dtypes.
_NUMERIC_TYPES: dict[str, str] = {
    "UINT8": "u1",
    "INT8": "i1",
    "UINT16": "<u2",
    "INT16": "<i2",
    "UINT32": "<u4",
    "INT32": "<i4",
    "FLOAT32": "<f4",
    "FLOAT64": "<f8",
}


class McapFormatError(McapError, ValueError):
    """The MCAP is readable but its content is not what partiflow writes."""


@dataclass
class Frame:
    """One output frame of the ``/particles`` channel.

    Attributes:
        t: Simulated time in seconds.
        log_time: Simulated time in nanoseconds (the message's log time).
        fields: One 1-D array per point field, in the file's order (``x``,
            ``y``, ``z`` first); dtype float32 or float64 as written.
        frame_id: The point cloud's coordinate frame name.
    """

    t: float
    log_time: int
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    frame_id: str = ""

    def __len__(self) -> int:
        """The number of particles."""
        return len(next(iter(self.fields.values()))) if self.fields else 0

    def __getitem__(self, name: str) -> np.ndarray:
        """The array of field ``name`` (``frame["x"]``)."""
        return self.fields[name]

    @property
    def positions(self) -> np.ndarray:
        """An ``(n, 3)`` array of the particles' x, y, z."""
        return np.column_stack([self.fields["x"], self.fields["y"], self.fields["z"]])


class _JsonDecoderFactory(DecoderFactory):
    """Decodes ``json`` messages into Python objects."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding != "json":
            return None
        return json.loads


class _ExactReader:
    """A read-only stream whose ``read(n)`` returns exactly ``n`` bytes or raises EndOfFile.

    The mcap reader treats a short read as data; at the end of an unfinished
    file that would turn a cut-off record into a silently shortened one. This
    wrapper makes any short read mean "truncated here".
    """

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw

    def read(self, size: int | None = -1) -> bytes:
        if size is None or size < 0:
            return self._raw.read()
        parts: list[bytes] = []
        remaining = size
        while remaining > 0:
            part = self._raw.read(remaining)
            if not part:
                break
            parts.append(part)
            remaining -= len(part)
        if remaining > 0:
            raise EndOfFile()
        return b"".join(parts)


@contextmanager
def _open(source: Source) -> Iterator[IO[bytes]]:
    """A binary stream over ``source`` (closed afterwards only if opened here)."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        yield io.BytesIO(bytes(source))
    elif isinstance(source, (str, os.PathLike)):
        with open(source, "rb") as f:
            yield f
    elif hasattr(source, "read"):
        yield source
    else:
        raise TypeError(f"expected a path, bytes or a binary file object, got {type(source).__name__}")


def _iter_decoded(source: Source, topics: Iterable[str]) -> Iterator[tuple[Schema | None, Any, Any, Any]]:
    """Decoded messages of ``topics`` in file order, stopping at a truncated end."""
    with _open(source) as stream:
        reader = NonSeekingReader(
            _ExactReader(stream),  # type: ignore[arg-type]
            decoder_factories=[ProtobufDecoderFactory(), _JsonDecoderFactory()],
        )
        try:
            yield from reader.iter_decoded_messages(topics=list(topics), log_time_order=False)
        except EndOfFile:
            # A live or partly transferred file: everything complete was read.
            return


def point_cloud_fields(cloud: Any) -> dict[str, np.ndarray]:
    """Unpack a decoded ``foxglove.PointCloud`` message into one array per field.

    Arrays are copies in native byte order with the dtype that the field's
    ``NumericType`` names (FLOAT32 -> float32, FLOAT64 -> float64, ...).

    Raises:
        McapFormatError: The stride, offsets or data length are inconsistent.
    """
    stride = int(cloud.point_stride)
    data = bytes(cloud.data)
    if not cloud.fields:
        if data:
            raise McapFormatError("point cloud has data but no fields")
        return {}
    if stride <= 0 or len(data) % stride:
        raise McapFormatError(f"point cloud data of {len(data)} bytes is not a multiple of point_stride {stride}")

    type_enum = cloud.fields[0].DESCRIPTOR.fields_by_name["type"].enum_type
    names, formats, offsets = [], [], []
    for f in cloud.fields:
        value = type_enum.values_by_number.get(f.type)
        type_name = value.name if value is not None else str(f.type)
        if type_name not in _NUMERIC_TYPES:
            raise McapFormatError(f"field {f.name!r} has unsupported numeric type {type_name}")
        fmt = np.dtype(_NUMERIC_TYPES[type_name])
        if f.offset + fmt.itemsize > stride:
            raise McapFormatError(f"field {f.name!r} at offset {f.offset} overruns point_stride {stride}")
        names.append(f.name)
        formats.append(fmt)
        offsets.append(f.offset)

    record = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": stride})
    points = np.frombuffer(data, dtype=record, count=len(data) // stride)
    return {name: points[name].astype(fmt.newbyteorder("="), copy=True) for name, fmt in zip(names, formats)}


def iter_frames(source: Source, topic: str = PARTICLES_TOPIC) -> Iterator[Frame]:
    """Yield the frames of ``topic`` in file order (see :func:`read_frames`)."""
    for schema, channel, message, cloud in _iter_decoded(source, [topic]):
        if schema is None or schema.name != POINT_CLOUD_SCHEMA:
            name = schema.name if schema is not None else "no schema"
            raise McapFormatError(f"channel {channel.topic} has schema {name}, expected {POINT_CLOUD_SCHEMA}")
        yield Frame(
            t=message.log_time / 1e9,
            log_time=message.log_time,
            fields=point_cloud_fields(cloud),
            frame_id=cloud.frame_id,
        )


def read_frames(source: Source, topic: str = PARTICLES_TOPIC) -> list[Frame]:
    """All complete particle frames of a partiflow MCAP, in file order.

    Args:
        source: A path, the file's bytes, or a binary file object. The file may
            be unfinished (a running job's): reading stops at its last
            complete record.
        topic: The point cloud channel to read.

    Returns:
        One :class:`Frame` per ``foxglove.PointCloud`` message.

    Raises:
        McapFormatError: The channel does not carry ``foxglove.PointCloud``
            messages, or a point cloud is malformed.
        mcap.exceptions.InvalidMagic: ``source`` is not an MCAP file.
    """
    return list(iter_frames(source, topic))


def read_diagnostics(source: Source, topic: str = DIAGNOSTICS_TOPIC) -> list[dict[str, Any]]:
    """All complete diagnostics records (decoded JSON objects), in file order.

    Each record has at least ``t``, ``step``, ``dt``, ``n_particles`` and
    ``wall_s``, plus values specific to the solver. Works on unfinished files
    like :func:`read_frames`.
    """
    records = []
    for _schema, channel, _message, value in _iter_decoded(source, [topic]):
        if not isinstance(value, dict):
            raise McapFormatError(f"{channel.topic} message is {type(value).__name__}, expected a JSON object")
        records.append(value)
    return records


def read_metadata(source: Source) -> dict[str, dict[str, str]]:
    """The file's metadata records by name, e.g. ``{"scene": {"toml": ...}, "partiflow": {...}}``.

    Works on unfinished files: only the records written so far are returned.
    """
    metadata: dict[str, dict[str, str]] = {}
    with _open(source) as stream:
        reader = NonSeekingReader(_ExactReader(stream))  # type: ignore[arg-type]
        try:
            for record in reader.iter_metadata():
                metadata[record.name] = dict(record.metadata)
        except EndOfFile:
            pass
    return metadata
