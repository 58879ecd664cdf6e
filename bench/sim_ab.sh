#!/bin/sh
# Two wtao binaries' `simulate` frames/s, alternating, in one run (for the same-run ratios of
# BENCHMARKS.md): A, B, A, B, ... ROUNDS times each, printing per run the frames/s, the sensor
# stage (µs per frame, from summary.json's stage table), the residual and the Strehl (an
# optimisation must not change the physics), then the medians and B / A.
#
#   sh bench/sim_ab.sh OLD_BINARY NEW_BINARY [ROUNDS] [simulate flags ...]
#   e.g. sh bench/sim_ab.sh /tmp/wtao-old target/release/wtao 5 --preset shaneao --frames 5000 --threads 2
#        sh bench/sim_ab.sh /tmp/wtao-old target/release/wtao 3 --frames 2000 --threads 2 --magnitude 6
set -eu
A=$1; B=$2; ROUNDS=${3:-3}
shift 3 2>/dev/null || shift $#
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
echo "# $(date -u +%FT%TZ) load: $(cut -d' ' -f1-3 /proc/loadavg); flags: $*"
echo "# binary frames/s sensor_us residual_nm strehl"
i=0
while [ "$i" -lt "$ROUNDS" ]; do
  for bin in "$A" "$B"; do
    "$bin" simulate --out "$OUT/r" "$@" >/dev/null 2>&1
    line=$(python3 - "$OUT/r/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(round(s["frames_per_second"], 1), round(s["stage_us_per_frame"]["sensor"]), round(s["residual_rms_nm"], 3), round(s["strehl"]["psf"], 4))
PY
)
    echo "$bin $line" | tee -a "$OUT/all"
  done
  i=$((i + 1))
done
python3 - "$OUT/all" "$A" "$B" <<'PY'
import statistics, sys
rows = [l.split() for l in open(sys.argv[1])]
col = lambda b, i: statistics.median(float(r[i]) for r in rows if r[0] == b)
a, b = sys.argv[2], sys.argv[3]
print(f"median frames/s: A {col(a, 1):.0f}, B {col(b, 1):.0f}; B / A = {col(b, 1) / col(a, 1):.2f}")
print(f"median sensor µs/frame: A {col(a, 2):.0f}, B {col(b, 2):.0f}; A / B = {col(a, 2) / col(b, 2):.2f}")
PY
echo "# done $(date -u +%FT%TZ) load: $(cut -d' ' -f1-3 /proc/loadavg)"
