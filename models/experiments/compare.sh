#!/usr/bin/env bash
# Compare two or more `vips-eval` tables, the first as the reference.
#
#   bash models/experiments/compare.sh runs/ht6.ddim1.md runs/nm6s1.ddim1.md [more.md ...]
#
# Prints each table's headline `vips` row (the geometric-mean FSD ratio, spread, precision,
# recall, bone error), then the per-rig FSD ratio of every table with its change against the
# first. With WITHOUT=RIG in the environment it also prints each table's geometric mean over
# the rigs other than RIG (to see how much of a change one fragile rig carries). Experiments
# since session 4 were read this way; keeping the script in the tree
# means the next comparison does not start from a hand-written awk line.
#
# Column layout (fields split on '|'): 2 rig, 4 method, 6 FSD ratio, 8 spread, 9 precision,
# 10 recall, 12 bone error %. The headline row has no family, so its fields sit one
# column to the left: 5 ratio, 7 spread, 8 precision, 9 recall, 11 bone error.
set -euo pipefail

# shellcheck source=tables.sh
source "$(dirname "$0")/tables.sh"
check_tables 2 "REFERENCE.md OTHER.md [OTHER.md ...]" "$@"

echo "headline (geometric-mean FSD ratio over the rigs):"
for f in "$@"; do
    grep '^| vips |' "$f" | head -n 1 | awk -F'|' -v f="$f" '{
        gsub(/ /, "", $5); gsub(/ /, "", $7); gsub(/ /, "", $8); gsub(/ /, "", $9); gsub(/ /, "", $11)
        printf "  %-44s ratio %s  spread %s  P %s  R %s  bone %s %%\n", f, $5, $7, $8, $9, $11
    }'
done

echo
echo "per rig (FSD ratio; change against $1):"
awk -F'|' -v without="${WITHOUT:-}" '
    FNR == 1 { file++ ; name[file] = FILENAME }
    $4 ~ /^ vips $/ {
        rig = $2; gsub(/ /, "", rig)
        r = $6; gsub(/ /, "", r)
        if (file == 1) { order[++n] = rig }
        ratio[file, rig] = r
    }
    END {
        for (i = 1; i <= n; i++) {
            rig = order[i]
            line = sprintf("  %-16s %s", rig, ratio[1, rig])
            for (k = 2; k <= file; k++) {
                v = ratio[k, rig]
                if (v == "") { line = line "   —" ; continue }
                line = line sprintf("   %s (%+.0f%%)", v, (v / ratio[1, rig] - 1) * 100)
            }
            print line
        }
        if (without == "") { exit }
        line = sprintf("  %-16s", "without " without)
        for (k = 1; k <= file; k++) {
            logs = 0; count = 0
            for (i = 1; i <= n; i++) {
                rig = order[i]
                if (rig == without || ratio[k, rig] == "") { continue }
                logs += log(ratio[k, rig]); count++
            }
            g[k] = exp(logs / count)
            line = line sprintf(k == 1 ? " %.4f" : "   %.4f (%+.1f%%)", g[k], (g[k] / g[1] - 1) * 100)
        }
        print line
    }' "$@"
