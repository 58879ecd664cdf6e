#!/bin/bash
# Issue 23 measurements on shaneao; W = the release binary of the calibrate branch.
# Usage (from the repository root, after `cargo build --release`): bash bench/calibrate_bench.sh
# Writes its files to $D (default /tmp/calbench); prints one line per calibration and per loop.
set -u
W=${W:-$PWD/target/release/wtao}
D=${D:-/tmp/calbench}
export MILK_SHM_DIR=$D/shm
rm -rf $D/shm; mkdir -p $D/shm
cd $D
$W design --preset shaneao --out model.fits > design.txt 2>&1
$W presets --show shaneao > shaneao.toml
# calibrate NAME "BENCH FLAGS" "CALIBRATE FLAGS"
cal() {
  local name=$1 bench=$2 flags=$3
  rm -f $D/shm/*
  $W simulate --preset shaneao --live --wfs wfs --tweeter dmt --woofer dmw --frames 200000 \
     --threads 1 --timeout-ms 60000 --out rep-$name --json $bench > /dev/null 2> bench-$name.err &
  local b=$!
  /usr/bin/time -f "%e s wall, %U s user" $W calibrate --design model.fits --wfs wfs --tweeter dmt --woofer dmw \
     --out $name.fits --json $flags > $name.json 2> cal-$name.err
  kill $b; wait $b 2>/dev/null
  python3 -c "import json;s=json.load(open('$name.json'));print('$name', s['frames'], 'frames', round(s['seconds'],2), 's, missed', s['missed'], 'settle', s['tweeter']['settle_frames'], s['woofer']['settle_frames'], 'H diff', round(100*s['tweeter']['model_difference'],3), round(100*s['woofer']['model_difference'],3), '%')"
  tail -1 cal-$name.err
}
measured_toml() { # NAME -> NAME.toml: the preset with [sensor.calibration] measured
  python3 - "$1" "$D" <<'PY'
import re, sys
name, d = sys.argv[1], sys.argv[2]
s = open(f"{d}/shaneao.toml").read()
s = re.sub(r'\[sensor\.calibration\]\n(?:[a-z_]+ = .*\n)*', f'[sensor.calibration]\nkind = "measured"\nfile = "{d}/{name}.fits"\n', s)
open(f"{d}/{name}.toml", "w").write(s)
PY
}
resid() { # LABEL SYSTEM-FLAGS...
  local label=$1; shift
  $W simulate --frames 2000 --threads 1 --json --out rep-sim "$@" 2>/dev/null | python3 -c "import json,sys;s=json.load(sys.stdin);print('$label', 'residual', round(s['residual_rms_nm'],2), 'nm, Strehl', round(s['strehl']['psf'],4), 'diverged' if s.get('diverged') else '')"
}
echo "== matched, lockstep"; cal matched "--r0 1000" ""
echo "== matched, 1 kHz free-running"; cal rate1k "--r0 1000 --rate 1000" ""
echo "== misregistered tweeter 0.5 pitch x, 2 deg"; cal mis_t "--r0 1000 --misregister tweeter:0.5:0:2:1" ""
echo "== misregistered woofer 0.25 pitch x"; cal mis_w "--r0 1000 --misregister woofer:0.25:0:0:1" ""
echo "== both"; cal mis_b "--r0 1000 --misregister tweeter:0.5:0:2:1 --misregister woofer:0.25:0:0:1" ""
echo "== dead, hadamard"; cal dead "--r0 1000 --dead tweeter:300,400,500,600,700" "--basis hadamard --frames-per-poke 1"
python3 -c "import json;s=json.load(open('dead.json'));print('dead found', s['tweeter']['dead_actuators'])"
for n in matched mis_t mis_w mis_b; do measured_toml $n; done
echo "== loops (2000 frames, in process)"
resid "model design, matched bench" --preset shaneao
resid "measured design, matched bench" --config matched.toml
resid "model design, tweeter misregistered" --preset shaneao --misregister tweeter:0.5:0:2:1
resid "measured design, tweeter misregistered" --config mis_t.toml --misregister tweeter:0.5:0:2:1
resid "model design, woofer misregistered" --preset shaneao --misregister woofer:0.25:0:0:1
resid "measured design, woofer misregistered" --config mis_w.toml --misregister woofer:0.25:0:0:1
resid "model design, both misregistered" --preset shaneao --misregister tweeter:0.5:0:2:1 --misregister woofer:0.25:0:0:1
resid "measured design, both misregistered" --config mis_b.toml --misregister tweeter:0.5:0:2:1 --misregister woofer:0.25:0:0:1
echo "== single misregistrations, and the tweeter-only strategy"
for m in tweeter:0.1:0:0:1 tweeter:0.5:0:0:1 tweeter:0:0:2:1; do
  n=x_$(echo $m | tr ':.' '__')
  cal $n "--r0 1000 --misregister $m" "" > /dev/null
  measured_toml $n
  resid "$m, model design" --preset shaneao --misregister $m
  resid "$m, measured design" --config $n.toml --misregister $m
done
resid "tweeter 0.5 pitch x, tweeter-only, model design" --preset shaneao --misregister tweeter:0.5:0:0:1 --strategy tweeter-only
resid "tweeter 0.5 pitch x, tweeter-only, measured design" --config x_tweeter_0_5_0_0_1.toml --misregister tweeter:0.5:0:0:1 --strategy tweeter-only
resid "tweeter 0.5 pitch x 2 deg, tweeter-only, model design" --preset shaneao --misregister tweeter:0.5:0:2:1 --strategy tweeter-only
resid "tweeter 0.5 pitch x 2 deg, tweeter-only, measured design" --config mis_t.toml --misregister tweeter:0.5:0:2:1 --strategy tweeter-only
echo "== turbulence on (r0 = 0.12 m): the test poke drowns, so --settle 35"
for n in 4 16 64; do cal turb$n "--r0 0.12" "--frames-per-poke $n --settle 35"; done
