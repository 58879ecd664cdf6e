#!/usr/bin/env bash
# Times `wtao run` on shaneao against a synthetic camera (`wtao bench camera`) on another core:
# missed frames and latency from the camera frame's write to both mirror writes, for each wait
# mode, precision and rate. Usage: [PRECISIONS="f32 bf16"] bench/live.sh [FRAMES] [RATES...];
# prints one JSON line per run.
set -euo pipefail
cd "$(dirname "$0")/.."
frames=${1:-100000}
shift || true
rates=${*:-1000 3000}
W=target/release/wtao
cargo build --release -q -p wtao-cli
export MILK_SHM_DIR=$(mktemp -d)
trap 'pkill -f "wtao run --design $MILK_SHM_DIR" || true; rm -rf "$MILK_SHM_DIR"' EXIT
$W design --preset shaneao --out "$MILK_SHM_DIR/shaneao.fits" >/dev/null 2>&1
for rate in $rates; do
  for precision in ${PRECISIONS:-f32 bf16}; do
    for wait in semaphore spin; do
      rm -f "$MILK_SHM_DIR"/*.im.shm
      $W run --design "$MILK_SHM_DIR/shaneao.fits" --wfs wfs --tweeter dmt --woofer dmw \
        --cpu 1 --wait "$wait" --precision "$precision" --json >"$MILK_SHM_DIR/run.json" \
        2>"$MILK_SHM_DIR/run.err" &
      pid=$!
      until $W ctl status --json 2>/dev/null | grep -q '"attached": false'; do sleep 0.1; done
      # The camera creates the WFS stream; the loop attaches within 20 ms, before frame 0.
      $W bench camera --wfs wfs --design "$MILK_SHM_DIR/shaneao.fits" --rate "$rate" \
        --frames 1 --cpu 0 >/dev/null
      until $W ctl status --json 2>/dev/null | grep -q '"attached": true'; do sleep 0.1; done
      camera=$($W bench camera --wfs wfs --design "$MILK_SHM_DIR/shaneao.fits" --rate "$rate" \
        --frames "$frames" --cpu 0)
      sleep 0.2
      $W ctl stop >/dev/null
      wait $pid
      python3 - "$rate" "$precision" "$wait" "$camera" "$MILK_SHM_DIR/run.json" <<'PY'
import json, sys
rate, precision, wait, camera, path = sys.argv[1:]
s = json.load(open(path))
l, st = s["latency"], s["step"]
print(json.dumps({"rate_hz": int(rate), "precision": precision, "wait": wait,
    "frames": s["frames"], "missed": s["missed"], "p50_us": l["p50_us"], "p99_us": l["p99_us"],
    "p999_us": l["p999_us"], "max_us": l["max_us"], "step_p50_us": st["p50_us"],
    "step_p999_us": st["p999_us"], "camera": camera}))
PY
    done
  done
done
