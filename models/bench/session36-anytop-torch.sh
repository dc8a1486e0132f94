#!/usr/bin/env bash
# Session 36: AnyTop size against PyTorch eager, alternating, on an AVX-512 AMD EPYC; then the
# shipped weights. torch lives in a throwaway venv (see models/bench/anytop_reference.py).
set -euo pipefail
B=target/release/vips-bench
PY=${PY:-/tmp/tv/bin/python}
for r in 1 2 3; do
  echo "== vips AnyTop size, round $r"
  $B --repeats 5 --threads 2
  echo "== PyTorch eager AnyTop size, round $r"
  $PY models/bench/anytop_reference.py --repeats 5
  echo "== shipped allht12d, round $r"
  $B --weights models/weights/default --repeats 7 --latency-only --threads 2
done
