#!/bin/sh
# Two wtao binaries' `simulate` frames/s, alternating, in one run (for the same-run ratios of
# BENCHMARKS.md): A, B, A, B, ... ROUNDS times each, then the median of each and B / A.
# Each run's residual and Strehl are printed too: an optimisation must not change the physics.
#
#   sh bench/sim_ab.sh OLD_BINARY NEW_BINARY [ROUNDS] [simulate flags ...]
#   e.g. sh bench/sim_ab.sh /tmp/wtao-old target/release/wtao 5 --preset shaneao --frames 5000 --threads 2
set -eu
A=$1; B=$2; ROUNDS=${3:-5}
shift 3 2>/dev/null || shift $#
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
echo "# $(date -u +%FT%TZ) load: $(cut -d' ' -f1-3 /proc/loadavg); flags: $*"
i=0
while [ "$i" -lt "$ROUNDS" ]; do
  for bin in "$A" "$B"; do
    line=$("$bin" simulate --out "$OUT/r" "$@" >/dev/null 2>&1; python3 - "$OUT/r/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(round(s["frames_per_second"], 1), round(s["residual_rms_nm"], 3), round(s["strehl"]["psf"], 4))
PY
)
    echo "$bin $line" | tee -a "$OUT/all"
  done
  i=$((i + 1))
done
python3 - "$OUT/all" "$A" "$B" <<'PY'
import statistics, sys
rows = [l.split() for l in open(sys.argv[1])]
a = [float(r[1]) for r in rows if r[0] == sys.argv[2]]
b = [float(r[1]) for r in rows if r[0] == sys.argv[3]]
ma, mb = statistics.median(a), statistics.median(b)
print(f"median frames/s: A {ma:.0f}, B {mb:.0f}; B / A = {mb / ma:.2f}")
PY
echo "# done $(date -u +%FT%TZ) load: $(cut -d' ' -f1-3 /proc/loadavg)"
