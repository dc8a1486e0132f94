#!/bin/bash
# A/B: old = commit 63c7576 (AVX2 GEMM, kernels before this session), new = working tree.
cd /work/main
OLD=/tmp/wt-avx2/target/release/vips-bench
NEW=./target/release/vips-bench
for round in 1 2; do
  for which in old new; do
    B=$OLD; [ $which = new ] && B=$NEW
    echo "### round $round $which shipped $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)"
    $B --weights models/weights/default --repeats 5
    echo "### round $round $which anytop $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)"
    $B --repeats 5
  done
done
