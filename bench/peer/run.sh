#!/bin/sh
# wtao simulate (shaneao preset) and the HCIPy peer loop (bench/peer/hcipy_loop.py), back to back in
# one shell command, 2000 frames each; prints both frames/s and the ratio wtao / peer.
#
#   cargo build --release -p wtao-cli
#   python3 -m venv /tmp/peervenv && /tmp/peervenv/bin/pip install -r bench/peer/requirements.txt
#   PY=/tmp/peervenv/bin/python sh bench/peer/run.sh
#
# The peer runs twice: with HCIPy's default sub-pixel screen shifts (order-5 spline), the
# like-for-like case, and with use_interpolation=False (whole-pixel shifts only, cheaper, not
# the same physics) to show what the spline costs. Then the diffractive case: `wtao simulate
# --magnitude 6` (lenslet spots, photon and read noise, centroids) beside `hcipy_loop.py
# --diffractive` (HCIPy's own diffractive Shack-Hartmann with the same flux and noise); DIFFRACTIVE=0
# skips it, DIFFRACTIVE=only runs only it. Full JSON goes to $OUT.
set -eu
PY=${PY:-/tmp/peervenv/bin/python}
W=${W:-target/release/wtao}
OUT=${OUT:-/tmp/peer-bench}
FRAMES=${FRAMES:-2000}
mkdir -p "$OUT"
fps() { "$PY" -c 'import json,sys; print("%.1f" % json.load(open(sys.argv[1]))["frames_per_second"])' "$1"; }
rms() { "$PY" -c 'import json,sys; print("%.1f" % json.load(open(sys.argv[1]))["residual_rms_nm"])' "$1"; }

echo "# $(date -u +%FT%TZ) $(uname -m) $(nproc) cores; load: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "# $("$W" --version 2>/dev/null || echo wtao) | $("$PY" -c 'import sys,hcipy,numpy,scipy; print("python", sys.version.split()[0], "hcipy", hcipy.__version__, "numpy", numpy.__version__, "scipy", scipy.__version__)')"

DIFFRACTIVE=${DIFFRACTIVE:-1}
if [ "$DIFFRACTIVE" != only ]; then
"$W" simulate --frames "$FRAMES" --out "$OUT/wtao" --json > "$OUT/wtao.json"
echo "# after wtao, load: $(cut -d' ' -f1-3 /proc/loadavg)"
"$PY" bench/peer/hcipy_loop.py --frames "$FRAMES" > "$OUT/hcipy.json"
echo "# after hcipy, load: $(cut -d' ' -f1-3 /proc/loadavg)"
"$PY" bench/peer/hcipy_loop.py --frames "$FRAMES" --no-interpolation > "$OUT/hcipy_noint.json"
echo "# after hcipy --no-interpolation, load: $(cut -d' ' -f1-3 /proc/loadavg)"

w=$(fps "$OUT/wtao.json"); h=$(fps "$OUT/hcipy.json"); n=$(fps "$OUT/hcipy_noint.json")
printf '%-34s %10s %14s\n' case frames/s residual_nm
printf '%-34s %10s %14s\n' "wtao simulate (shaneao)" "$w" "$(rms "$OUT/wtao.json")"
printf '%-34s %10s %14s\n' "hcipy loop (spline shifts)" "$h" "$(rms "$OUT/hcipy.json")"
printf '%-34s %10s %14s\n' "hcipy loop (whole-pixel shifts)" "$n" "$(rms "$OUT/hcipy_noint.json")"
"$PY" -c 'import sys; w,h,n=map(float,sys.argv[1:]); print("ratio wtao/hcipy: %.2f (spline shifts), %.2f (whole-pixel shifts)" % (w/h, w/n))' "$w" "$h" "$n"
fi

if [ "$DIFFRACTIVE" != 0 ]; then
# Diffractive sensor: wtao's threads as in the issue's row (2), HCIPy with its default threading.
"$W" simulate --frames "$FRAMES" --magnitude 6 --threads "${THREADS:-2}" --out "$OUT/wtao_diffractive" --json > "$OUT/wtao_diffractive.json"
echo "# after wtao --magnitude 6, load: $(cut -d' ' -f1-3 /proc/loadavg)"
"$PY" bench/peer/hcipy_loop.py --frames "$FRAMES" --diffractive > "$OUT/hcipy_diffractive.json"
echo "# after hcipy --diffractive, load: $(cut -d' ' -f1-3 /proc/loadavg)"
wd=$(fps "$OUT/wtao_diffractive.json"); hd=$(fps "$OUT/hcipy_diffractive.json")
printf '%-34s %10s %14s\n' case frames/s residual_nm
printf '%-34s %10s %14s\n' "wtao simulate --magnitude 6" "$wd" "$(rms "$OUT/wtao_diffractive.json")"
printf '%-34s %10s %14s\n' "hcipy loop --diffractive" "$hd" "$(rms "$OUT/hcipy_diffractive.json")"
"$PY" -c 'import sys; w,h=map(float,sys.argv[1:]); print("ratio wtao/hcipy, diffractive sensor: %.2f" % (w/h))' "$wd" "$hd"
fi
