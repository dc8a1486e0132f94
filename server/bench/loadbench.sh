#!/usr/bin/env bash
# Load-test measurements of server/BENCHMARKS.md. Starts a release vips-server on loopback,
# runs `vips load-test` scenarios against it, stops it. Bounded: every run has a duration.
#
#   server/bench/loadbench.sh OUT_DIR [SCENARIO...]
#
# Scenarios: c1 c32 overload (default: all). LT_ARGS adds load-test flags to each. Needs `cargo build --release -p vips-server
# -p vips-client --bins` first. RAYON_NUM_THREADS defaults to 2 (this machine's cores).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
bin="${CARGO_TARGET_DIR:-$root/target}/release"
out="${1:?usage: loadbench.sh OUT_DIR [SCENARIO...]}"; shift
scenarios=("${@:-c1 c32 overload}")
[[ $# -eq 0 ]] && scenarios=(c1 c32 overload)
mkdir -p "$out"
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}"
rig="$root/client/assets/biped.glb"
port=50071
mport=50072
server_pid=""

start_server() {
  "$bin/vips-server" --listen "127.0.0.1:$port" --metrics-listen "127.0.0.1:$mport" "$@" \
    > "$out/server-$scenario.log" 2>&1 &
  server_pid=$!
  for _ in $(seq 100); do
    if "$bin/vips" --endpoint "http://127.0.0.1:$port" health > /dev/null 2>&1; then return; fi
    sleep 0.1
  done
  echo "server did not become SERVING" >&2; exit 1
}

stop_server() {
  if [[ -n "$server_pid" ]]; then
    curl -s "127.0.0.1:$mport/metrics" > "$out/metrics-$scenario.txt" || true
    kill "$server_pid"; wait "$server_pid" || true; server_pid=""
  fi
}
trap stop_server EXIT

# LT_ARGS: extra load-test flags for every scenario, e.g. LT_ARGS="--bone-guidance 0".
lt() {
  # shellcheck disable=SC2086  # LT_ARGS is a list of flags
  "$bin/vips" --endpoint "http://127.0.0.1:$port" load-test --rig "$rig" --server-pid "$server_pid" ${LT_ARGS:-} "$@"
}

for scenario in "${scenarios[@]}"; do
  echo "== $scenario"
  case "$scenario" in
    c1)
      start_server
      lt --concurrency 1 --duration 20s --count 1 --sampler ddim --steps 25 --warmup 20 \
        --json-out "$out/c1.json"
      ;;
    c32)
      start_server
      lt --concurrency 32 --duration 20s --count 1 --sampler ddim --steps 25 --warmup 64 \
        --json-out "$out/c32.json"
      ;;
    overload)
      # Admission limit ADMIT (default 8). Unloaded: one caller. Capacity: ADMIT callers
      # (closed loop). Overload: open loop at 4x that capacity; excess must be shed.
      admit="${ADMIT:-8}"
      start_server --max-in-flight "$admit"
      lt --concurrency 1 --duration 15s --count 1 --sampler ddim --steps 25 --warmup 20 \
        --json-out "$out/overload-unloaded.json"
      lt --concurrency "$admit" --duration 15s --count 1 --sampler ddim --steps 25 \
        --json-out "$out/overload-capacity.json"
      cap="$(python3 -c "import json; print(json.load(open('$out/overload-capacity.json'))['ok_rps'])")"
      rate="$(python3 -c "print(round(4 * $cap, 1))")"
      echo "capacity $cap req/s at $admit in flight; offering $rate req/s"
      lt --rate "$rate" --duration 20s --count 1 --sampler ddim --steps 25 \
        --json-out "$out/overload-4x.json"
      ;;
    *) echo "unknown scenario $scenario" >&2; exit 2 ;;
  esac
  stop_server
done
