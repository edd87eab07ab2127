"""The committed gRPC stubs must match the project's .proto and the package's pins.

These tests do not need a server. They need grpcio-tools (a test extra) to
compile the .proto afresh, and are skipped only if it is not installed.
"""

from __future__ import annotations

import importlib.metadata
import re
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2

from partiflow_client._proto.partiflow.v1 import simulation_pb2, simulation_pb2_grpc

PROTO_ROOT = Path(__file__).resolve().parents[3] / "proto"
PROTO_FILE = "partiflow/v1/simulation.proto"


def _fresh_descriptor(tmp_path: Path) -> descriptor_pb2.FileDescriptorProto:
    """Compile the .proto with grpc_tools.protoc and return its FileDescriptorProto."""
    grpc_tools = pytest.importorskip("grpc_tools", reason="grpcio-tools is needed to compile the .proto")
    assert (PROTO_ROOT / PROTO_FILE).is_file(), f"{PROTO_ROOT / PROTO_FILE} is missing"
    include = Path(grpc_tools.__file__).parent / "_proto"
    out = tmp_path / "simulation.binpb"
    result = subprocess.run(
        [
            sys.executable, "-m", "grpc_tools.protoc",
            f"-I{PROTO_ROOT}", f"-I{include}",
            f"--descriptor_set_out={out}",
            PROTO_FILE,
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, f"protoc failed:\n{result.stderr}"
    descriptor_set = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    (fresh,) = [f for f in descriptor_set.file if f.name == PROTO_FILE]
    return fresh


def _default_json_name(name: str) -> str:
    """protoc's lowerCamelCase JSON name of a field (underscores dropped, next letter upper)."""
    out, upper = [], False
    for ch in name:
        if ch == "_":
            upper = True
        else:
            out.append(ch.upper() if upper else ch)
            upper = False
    return "".join(out)


def _drop_default_json_names(messages: Iterable[descriptor_pb2.DescriptorProto]) -> None:
    """Clear json_name where protoc merely filled in the default.

    protoc writes every field's json_name into --descriptor_set_out, while the
    descriptor embedded in generated Python keeps only explicit ones.
    """
    for message in messages:
        for f in list(message.field) + list(message.extension):
            if f.json_name == _default_json_name(f.name):
                f.ClearField("json_name")
        _drop_default_json_names(message.nested_type)


def test_committed_stubs_match_proto(tmp_path: Path) -> None:
    """Fails when the .proto changed and scripts/generate.sh was not run."""
    fresh = _fresh_descriptor(tmp_path)
    _drop_default_json_names(fresh.message_type)
    for f in fresh.extension:
        if f.json_name == _default_json_name(f.name):
            f.ClearField("json_name")
    committed_bytes = simulation_pb2.DESCRIPTOR.serialized_pb
    fresh_bytes = fresh.SerializeToString(deterministic=True)
    if committed_bytes != fresh_bytes:
        committed = descriptor_pb2.FileDescriptorProto.FromString(committed_bytes)
        pytest.fail(
            "the committed stubs in partiflow_client/_proto are stale: run scripts/generate.sh\n"
            f"--- committed\n{committed}\n--- compiled from {PROTO_FILE}\n{fresh}"
        )


def test_grpc_stub_has_every_rpc() -> None:
    """The generated stub class offers each method of the service in the descriptor."""
    service = simulation_pb2.DESCRIPTOR.services_by_name["SimulationService"]
    stub_source = Path(simulation_pb2_grpc.__file__).read_text()
    for method in service.methods:
        assert f"'/partiflow.v1.SimulationService/{method.name}'" in stub_source, method.name


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r"\d+", text)[:3])


def _lower_bound(requirement_name: str) -> tuple[int, ...]:
    try:
        requires = importlib.metadata.requires("partiflow-client") or []
    except importlib.metadata.PackageNotFoundError:
        pytest.fail("partiflow-client is not installed (pip install ./clients/python[test])")
    for req in requires:
        match = re.match(rf"^{re.escape(requirement_name)}\s*>=\s*([\d.]+)", req)
        if match and "extra ==" not in req:
            return _version(match.group(1))
    pytest.fail(f"partiflow-client does not require {requirement_name}>=...")


def test_dependency_bounds_cover_generated_code() -> None:
    """The stubs refuse runtimes older than their generator: the pins must say so."""
    grpc_source = Path(simulation_pb2_grpc.__file__).read_text()
    grpc_generated = re.search(r"GRPC_GENERATED_VERSION = '([\d.]+)'", grpc_source)
    assert grpc_generated, "GRPC_GENERATED_VERSION not found in the grpc stub"
    assert _lower_bound("grpcio") >= _version(grpc_generated.group(1))

    pb_source = Path(simulation_pb2.__file__).read_text()
    pb_generated = re.search(
        r"ValidateProtobufRuntimeVersion\(\s*_runtime_version\.Domain\.PUBLIC,\s*(\d+),\s*(\d+),\s*(\d+),", pb_source
    )
    assert pb_generated, "protobuf gencode version not found in simulation_pb2"
    assert _lower_bound("protobuf") >= tuple(int(g) for g in pb_generated.groups())


def test_stub_imports_are_package_absolute() -> None:
    """generate.sh rewrote protoc's root-relative imports into the package."""
    grpc_source = Path(simulation_pb2_grpc.__file__).read_text()
    assert "from partiflow_client._proto.partiflow.v1 import simulation_pb2" in grpc_source
    assert not re.search(r"^from partiflow\.", grpc_source, flags=re.M)
