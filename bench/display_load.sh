#!/usr/bin/env bash
# wtao display against a free-running shaneao loop at 1 kHz: the loop's missed frames without and
# with the display attached (and a client asking for updates as the page does, about 20 per
# second), and the updates per second the display served.
# Usage: bench/display_load.sh [WTAO_BINARY] [FRAMES]   (default target/release/wtao, 20000)
# CLIENT=0: the display attached but nobody asking for updates (its stream poller alone).
# WAIT=semaphore: the loop waits on a semaphore (SCHED_FIFO) instead of spinning.
set -euo pipefail
wtao="${1:-target/release/wtao}"
frames="${2:-20000}"
dir="$(mktemp -d)"
export MILK_SHM_DIR="$dir"
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$dir"' EXIT
"$wtao" design --preset shaneao --out "$dir/shaneao.fits" >/dev/null

one_run() { # $1: with display (1) or not (0)
  rm -f "$dir"/*.im.shm
  "$wtao" run --design "$dir/shaneao.fits" --wfs wfs --tweeter dmt --woofer dmw --cpu 1 \
    --wait "${WAIT:-spin}" --json >"$dir/run.json" 2>"$dir/run.err" &
  local run=$!
  while [ ! -e "$dir/dmw.im.shm" ]; do sleep 0.05; done
  taskset -c 0 "$wtao" bench camera --wfs wfs --design "$dir/shaneao.fits" --rate 1000 \
    --frames "$frames" --cpu 0 >"$dir/camera.out" 2>&1 &
  local cam=$!
  local display=""
  if [ "$1" = 1 ]; then
    while [ ! -e "$dir/wfs.im.shm" ]; do sleep 0.05; done
    taskset -c 0 "$wtao" display --design "$dir/shaneao.fits" --wfs wfs --tweeter dmt \
      --woofer dmw >"$dir/display.out" 2>"$dir/display.err" &
    display=$!
    while ! grep -q http "$dir/display.out"; do sleep 0.05; done
    url="$(sed -n 's/^wtao display: //p' "$dir/display.out")"
    # The page's loop: one update, then the next at most 50 ms after the previous one started.
    [ "${CLIENT:-1}" = 1 ] || url="none"
    taskset -c 0 python3 - "$url" "$cam" <<'PY' &
import json, os, sys, time, urllib.request
url, cam = sys.argv[1], int(sys.argv[2])
n, t0, took, sizes, seen = 0, time.monotonic(), [], [], set()
while url == "none":
    try:
        os.kill(cam, 0)
    except OSError:
        sys.exit(0)
    time.sleep(0.2)
while True:
    try:
        os.kill(cam, 0)
    except OSError:
        break
    s = time.monotonic()
    try:
        body = urllib.request.urlopen(url + "api/update", timeout=5).read()
        u = json.loads(body)
        n += 1; took.append(time.monotonic() - s); sizes.append(len(body)); seen.add(u["sample"]["frame"])
    except Exception:
        pass
    time.sleep(max(0.0, 0.05 - (time.monotonic() - s)))
dt = time.monotonic() - t0
took.sort()
print(json.dumps({"updates": n, "seconds": round(dt, 2), "updates_per_s": round(n / dt, 1),
                  "distinct_frames": len(seen), "update_ms_p50": round(1e3 * took[len(took)//2], 2),
                  "update_ms_max": round(1e3 * took[-1], 2), "kb_per_update": round(sum(sizes)/len(sizes)/1e3, 1)}))
PY
    client=$!
  fi
  wait "$cam"
  if [ -n "$display" ]; then wait "$client"; fi
  sleep 0.5
  "$wtao" ctl stop >/dev/null
  wait "$run"
  if [ -n "$display" ]; then
    # CPU seconds the display used (user + system clock ticks of /proc/PID/stat).
    awk -v hz="$(getconf CLK_TCK)" '{printf "{\"display_cpu_s\": %.2f}\n", ($14 + $15) / hz}' "/proc/$display/stat"
    kill "$display"
  fi
  python3 -c 'import json,sys; s=json.load(open(sys.argv[1])); print(json.dumps({k: s[k] for k in ("frames","missed","rejected","timeouts")} | {"latency_p50_us": s["latency"]["p50_us"], "latency_p99_us": s["latency"]["p99_us"]}))' "$dir/run.json"
}
for with in 0 1 0 1; do
  echo "display $([ $with = 1 ] && echo on || echo off):"
  one_run $with
done
