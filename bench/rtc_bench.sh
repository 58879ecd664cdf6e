#!/bin/sh
# numpy's f32 product and `wtao bench rtc`, back to back in one run, for BENCHMARKS.md (rtc section).
#
#   cargo build --release -p wtao-cli
#   python3 -m venv /tmp/npvenv && /tmp/npvenv/bin/pip install -r bench/requirements.txt
#   PY=/tmp/npvenv/bin/python sh bench/rtc_bench.sh > rtc-bench.jsonl
#
# One JSON line per case, each prefixed with the case name and a tab. numpy runs the stacked matrix's
# own shape (rows = tweeter + woofer actuators + woofer modes, cols = slopes + woofer modes) and the
# issue's reference shape, before and after the wtao runs. SHANEAO_ONLY=1 stops after the ShaneAO cases. The elt-like f32 two-thread run goes
# through /usr/bin/time -v for its peak memory (its report goes to $OUT/elt_time.txt).
set -eu
PY=${PY:-bench/.venv/bin/python}
W=${W:-target/release/wtao}
OUT=${OUT:-/tmp/rtc-bench}
FRAMES=${FRAMES:-20000}
ELT_FRAMES=${ELT_FRAMES:-1000}
mkdir -p "$OUT"
case_() { name=$1; shift; printf '%s\t%s\n' "$name" "$("$@")"; }
np() { "$PY" bench/numpy_mvm.py "$@"; }
rtc() { "$W" bench rtc --json "$@"; }

echo "# $(date -u +%FT%TZ) load: $(cut -d' ' -f1-3 /proc/loadavg)"
case_ numpy_1128x340_a np --rows 1128 --cols 340 --frames "$FRAMES"
case_ numpy_1128x288_a np --rows 1128 --cols 288 --frames "$FRAMES"
case_ shaneao_f32 rtc --preset shaneao --frames "$FRAMES" --plot "$OUT/shaneao_f32.png"
case_ shaneao_f32_tlm rtc --preset shaneao --frames "$FRAMES" --telemetry "$OUT/shaneao.fits"
case_ shaneao_bf16 rtc --preset shaneao --frames "$FRAMES" --precision bf16
case_ shaneao_f32_2t rtc --preset shaneao --frames "$FRAMES" --threads 2
case_ shaneao_f16 rtc --preset shaneao --frames "$FRAMES" --precision f16
case_ shaneao_f16_2t rtc --preset shaneao --frames "$FRAMES" --precision f16 --threads 2
case_ shaneao_i16 rtc --preset shaneao --frames "$FRAMES" --precision i16
case_ shaneao_i16_2t rtc --preset shaneao --frames "$FRAMES" --precision i16 --threads 2
case_ numpy_1128x340_b np --rows 1128 --cols 340 --frames "$FRAMES"
case_ shaneao_f32_b rtc --preset shaneao --frames "$FRAMES"
case_ shaneao_f16_b rtc --preset shaneao --frames "$FRAMES" --precision f16
if [ "${SHANEAO_ONLY:-0}" = 1 ]; then echo "# done $(date -u +%FT%TZ) load: $(cut -d' ' -f1-3 /proc/loadavg)"; exit 0; fi
echo "# elt-like, load: $(cut -d' ' -f1-3 /proc/loadavg)"
case_ numpy_5800x9400_1t np --rows 5800 --cols 9400 --frames "$ELT_FRAMES" --threads 1
case_ numpy_5800x9400_2t np --rows 5800 --cols 9400 --frames "$ELT_FRAMES" --threads 2
case_ elt_f32_1t rtc --preset elt-like --frames "$ELT_FRAMES" --threads 1
case_ elt_f32_2t /usr/bin/time -v -o "$OUT/elt_time.txt" "$W" bench rtc --json --preset elt-like \
    --frames "$ELT_FRAMES" --threads 2 --plot "$OUT/elt_f32_2t.png"
case_ elt_f32_2t_tlm rtc --preset elt-like --frames "$ELT_FRAMES" --threads 2 --telemetry "$OUT/elt.fits"
case_ elt_bf16_1t rtc --preset elt-like --frames "$ELT_FRAMES" --threads 1 --precision bf16
case_ elt_bf16_2t rtc --preset elt-like --frames "$ELT_FRAMES" --threads 2 --precision bf16
case_ elt_f16_1t rtc --preset elt-like --frames "$ELT_FRAMES" --threads 1 --precision f16
case_ elt_f16_2t rtc --preset elt-like --frames "$ELT_FRAMES" --threads 2 --precision f16
case_ numpy_5000x9000_2t np --rows 5000 --cols 9000 --frames "$ELT_FRAMES" --threads 2
echo "# peak RSS of elt_f32_2t: $(grep 'Maximum resident' "$OUT/elt_time.txt")"
echo "# done $(date -u +%FT%TZ) load: $(cut -d' ' -f1-3 /proc/loadavg)"
