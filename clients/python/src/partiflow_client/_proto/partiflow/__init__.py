"""Generated protobuf modules (see scripts/generate.sh)."""
