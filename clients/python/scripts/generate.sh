#!/usr/bin/env bash
# Regenerates the committed gRPC/protobuf stubs of partiflow_client from the
# project's .proto files (../../proto relative to clients/python).
#
# Needs a Python with grpcio-tools installed:
#     PYTHON=path/to/python scripts/generate.sh   (default: python3)
#
# The generated modules check the protobuf and grpcio runtime versions against
# the versions of the generator; after regenerating with a newer grpcio-tools,
# raise the lower bounds of `grpcio` and `protobuf` in pyproject.toml to match
# (tests/test_stubs.py fails until they do).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
proto_root="$(cd "$here/../../proto" && pwd)"
out="$here/src/partiflow_client/_proto"
python="${PYTHON:-python3}"

if ! "$python" -c 'import grpc_tools' 2>/dev/null; then
    echo "generate.sh: $python has no grpcio-tools (pip install grpcio-tools)" >&2
    exit 1
fi

rm -f "$out"/partiflow/v1/simulation_pb2*.py "$out"/partiflow/v1/simulation_pb2*.pyi
mkdir -p "$out/partiflow/v1"

"$python" -m grpc_tools.protoc \
    -I "$proto_root" \
    --python_out="$out" \
    --pyi_out="$out" \
    --grpc_python_out="$out" \
    partiflow/v1/simulation.proto

# protoc writes imports relative to the proto root (`from partiflow.v1 import
# ...`); make them absolute inside this package.
"$python" - "$out" <<'PY'
import pathlib
import re
import sys

out = pathlib.Path(sys.argv[1])
for path in sorted(out.rglob("*.py*")):
    if path.suffix not in (".py", ".pyi"):
        continue
    text = path.read_text()
    fixed = re.sub(
        r"^from partiflow\.", "from partiflow_client._proto.partiflow.", text, flags=re.M
    )
    fixed = re.sub(
        r"^import partiflow\.", "import partiflow_client._proto.partiflow.", fixed, flags=re.M
    )
    if fixed != text:
        path.write_text(fixed)
        print(f"fixed imports in {path.relative_to(out)}")
PY

for pkg in "$out" "$out/partiflow" "$out/partiflow/v1"; do
    [ -f "$pkg/__init__.py" ] || echo '"""Generated protobuf modules (see scripts/generate.sh)."""' > "$pkg/__init__.py"
done

echo "generated stubs in $out with $("$python" -m grpc_tools.protoc --version)"
