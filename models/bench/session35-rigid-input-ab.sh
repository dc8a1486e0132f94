#!/usr/bin/env bash
# Session 35: quiet two-thread A/B of the rigid-fit input's cost on the shipped shape.
set -euo pipefail
B=target/release/vips-bench
for r in 1 2 3 4 5 6; do
  echo "== shipped (trained allht12d) round $r"
  $B --weights models/weights/default --repeats 7 --latency-only --threads 2
  echo "== shipped shape, random weights, rigid-fit input off, round $r"
  $B --like models/weights/default --rigid-input-scale 0 --repeats 7 --latency-only --threads 2
  echo "== shipped shape, random weights, rigid-fit input on (0.115985624), round $r"
  $B --like models/weights/default --rigid-input-scale 0.115985624 --repeats 7 --latency-only --threads 2
done
