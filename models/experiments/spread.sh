#!/usr/bin/env bash
# How much `vips-eval` tables of near-identical recipes scatter, per rig and per run.
#
#   bash models/experiments/spread.sh REF_SEED1.md REF_SEED2.md OTHER.md [OTHER.md ...]
#
# For every rig: the number of tables, the geometric mean of the model's FSD ratio over all
# of them, the standard deviation of its logarithm (so 0.04 reads as about ±4 % per run), and
# where the first two tables (the reference's two seeds) sit against that pooled mean. Then
# each table's headline ratio, and the pool's geometric mean and log standard deviation.
# Single-change experiments are compared with one reference pair (compare.sh); this says how
# far that pair, and any one rig of it, can sit from the recipe's typical score by chance.
# Pass only runs whose change left the mean within the seed noise, or the spread overstates it.
#
# Column layout as in compare.sh: fields split on '|', 2 rig, 4 method, 6 FSD ratio; the
# headline row ('| vips |') has its ratio in field 5.
set -euo pipefail

# shellcheck source=tables.sh
source "$(dirname "$0")/tables.sh"
check_tables 3 "REF_SEED1.md REF_SEED2.md OTHER.md [OTHER.md ...]" "$@"

echo "per rig (FSD ratio over $# tables; the reference is the first two):"
awk -F'|' '
    FNR == 1 { file++ }
    {
        rig = $2; method = $4; gsub(/ /, "", rig); gsub(/ /, "", method)
        if (method != "vips" || rig == "vips" || $6 + 0 <= 0) next
        if (!(rig in n)) order[++k] = rig
        v = log($6 + 0); n[rig]++; s[rig] += v; ss[rig] += v * v
        if (file <= 2) { ref[rig] += v; nref[rig]++ }
    }
    END {
        printf "  %-16s %5s %8s %8s %10s\n", "rig", "runs", "geomean", "sd(log)", "ref/pool"
        for (i = 1; i <= k; i++) {
            r = order[i]; m = s[r] / n[r]; var = ss[r] / n[r] - m * m
            rel = nref[r] ? sprintf("%+9.1f%%", (exp(ref[r] / nref[r] - m) - 1) * 100) : "        -"
            printf "  %-16s %5d %8.4f %8.3f %s\n", r, n[r], exp(m), sqrt(var > 0 ? var : 0), rel
        }
    }' "$@"

echo
echo "headline (geometric-mean FSD ratio over the rigs), per table and pooled:"
for f in "$@"; do
    grep '^| vips |' "$f" | head -n 1 | awk -F'|' -v f="$f" '{ gsub(/ /, "", $5); print f, $5 }'
done | awk '
    { printf "  %-52s %s\n", $1, $2; v = log($2 + 0); n++; s += v; ss += v * v
      if (n <= 2) ref += v }
    END { m = s / n; var = ss / n - m * m
          printf "  pool: %d tables, geomean %.4f, sd(log) %.3f; the reference pair sits %+.1f %%\n",
                 n, exp(m), sqrt(var > 0 ? var : 0), (exp(ref / 2 - m) - 1) * 100 }'
