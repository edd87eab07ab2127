#!/usr/bin/env bash
# Installs partiflow-client with its test extras into a virtual environment and
# runs its tests against a real partiflow server binary.
#
#     clients/python/run_tests.sh PATH/TO/partiflow [PYTEST ARGS...]
#
# The venv lives in clients/python/.venv (override with PARTIFLOW_CLIENT_VENV);
# PYTHON picks the interpreter that creates it (default python3, >= 3.10).
# Exits non-zero when installing or any test fails.
set -euo pipefail

if [ $# -lt 1 ] || [ -z "$1" ]; then
    echo "usage: $0 PATH/TO/partiflow [PYTEST ARGS...]" >&2
    exit 2
fi
bin="$1"
shift
if [ ! -x "$bin" ]; then
    echo "run_tests.sh: $bin is not an executable file" >&2
    exit 2
fi
bin="$(cd "$(dirname "$bin")" && pwd)/$(basename "$bin")"

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${PARTIFLOW_CLIENT_VENV:-$here/.venv}"
python="${PYTHON:-python3}"

if [ ! -x "$venv/bin/python" ]; then
    echo "creating virtual environment $venv" >&2
    "$python" -m venv "$venv"
fi
export PIP_DISABLE_PIP_VERSION_CHECK=1
# A stale setuptools build directory could carry removed modules into the wheel.
rm -rf "$here/build"
"$venv/bin/python" -m pip install --quiet "$here[test]"

cd "$here"
PARTIFLOW_BIN="$bin" "$venv/bin/python" -m pytest tests -v "$@"
