"""Controller.step through Python against the Rust step (`wtao bench rtc`) on the shaneao design.

    python bench/python_step.py --wtao target/release/wtao [--frames 20000]

Builds shaneao, writes its design file, then times, in one process and interleaved: the CLI's
`wtao bench rtc --design FILE --json` (the library's RtController::step on that file's controller,
1 thread), and `wtao.Controller(design).step(slopes)` called from Python (float32 slopes in, two
new float32 arrays out), twice each. Prints one JSON line per measurement and the ratio.
"""

import argparse
import json
import statistics
import subprocess
import tempfile
import time

import numpy as np

import wtao


def python_step(design, frames):
    c = wtao.Controller(design)
    n = c.shape[0]
    rng = np.random.default_rng(1)
    slopes = [(rng.standard_normal(n) * 1e-8).astype(np.float32) for _ in range(64)]
    for s in slopes:
        c.step(s)
    times = []
    clock = time.perf_counter_ns
    for k in range(frames):
        s = slopes[k % 64]
        t0 = clock()
        c.step(s)
        times.append(clock() - t0)
    times.sort()
    return {
        "case": "python Controller.step",
        "median_us": statistics.median(times) / 1e3,
        "p99_us": times[int(0.99 * len(times))] / 1e3,
        "mean_us": sum(times) / len(times) / 1e3,
    }


def rust_step(cli, path, frames):
    out = subprocess.run(
        [cli, "bench", "rtc", "--design", path, "--frames", str(frames), "--json"],
        capture_output=True, text=True, check=True,
    ).stdout
    v = json.loads(out)
    return {"case": "wtao bench rtc --design (Rust RtController::step)", "isa": v["isa"],
            **{k: v[k] for k in ("median_us", "p99_us", "mean_us")}}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--wtao", required=True)
    p.add_argument("--frames", type=int, default=20000)
    a = p.parse_args()
    d = wtao.Design.from_preset("shaneao")
    with tempfile.TemporaryDirectory() as tmp:
        path = f"{tmp}/shaneao.fits"
        d.write_fits(path)
        results = []
        for _ in range(2):
            results.append(rust_step(a.wtao, path, a.frames))
            results.append(python_step(d, a.frames))
        for r in results:
            print(json.dumps(r))
        rust = statistics.median(r["median_us"] for r in results[0::2])
        py = statistics.median(r["median_us"] for r in results[1::2])
        print(json.dumps({"rust_median_us": rust, "python_median_us": py, "ratio": py / rust}))


if __name__ == "__main__":
    main()
