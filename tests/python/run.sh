#!/usr/bin/env bash
# Python grpcio client test of vips-server: a client nobody on the team wrote.
#
#   tests/python/run.sh [BIN_DIR]
#
# BIN_DIR holds the built `vips-server` and `vips` binaries (default: $CARGO_TARGET_DIR/debug or
# target/debug). The script creates a venv, installs grpcio + grpcio-tools + pytest from PyPI,
# generates stubs from proto/vips/v1/pose_space.proto, and runs pytest, which starts the server
# on a free loopback port. Exits non-zero on any failure.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
target="${CARGO_TARGET_DIR:-$root/target}"
bin_dir="${1:-$target/debug}"
# Absolute, since pytest runs from this folder.
bin_dir="$(cd "$bin_dir" && pwd)"
venv="${VIPS_PY_VENV:-$target/py-venv}"
gen="$target/py-gen"

for b in vips-server vips; do
  if [[ ! -x "$bin_dir/$b" ]]; then
    echo "missing $bin_dir/$b: build it first (cargo build -p vips-server -p vips-client --bins)" >&2
    exit 2
  fi
done

if [[ ! -x "$venv/bin/python" ]]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check grpcio grpcio-tools pytest

rm -rf "$gen" && mkdir -p "$gen"
"$venv/bin/python" -m grpc_tools.protoc -I "$root/proto" -I "$here" \
  --python_out="$gen" --grpc_python_out="$gen" \
  "$root/proto/vips/v1/pose_space.proto" "$here/health.proto"

export VIPS_SERVER_BIN="$bin_dir/vips-server"
export VIPS_CLI_BIN="$bin_dir/vips"
export VIPS_PY_GEN="$gen"
cd "$here"
exec "$venv/bin/python" -m pytest -q -p no:cacheprovider "$here"
