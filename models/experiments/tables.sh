# Shared argument check for the scripts that read `vips-eval` tables (compare.sh, spread.sh).
# Source it, then call: check_tables MIN_COUNT "USAGE ARGS" "$@"
# It exits 2 with the usage line when fewer than MIN_COUNT tables are given, and 1 when a file
# has no headline '| vips |' row (so a wrong path or a training log fails loudly, not as an
# empty comparison).
check_tables() {
    local min="$1" usage="$2"
    shift 2
    if [ "$#" -lt "$min" ]; then
        echo "usage: $0 $usage" >&2
        exit 2
    fi
    local f
    for f in "$@"; do
        if ! grep -q '^| vips |' "$f"; then
            echo "$f: no headline '| vips |' row; is it a vips-eval table?" >&2
            exit 1
        fi
    done
}
