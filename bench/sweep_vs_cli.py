"""A 16-point sweep on a local 2-worker Dask cluster against 16 sequential `wtao simulate` runs.

    python bench/sweep_vs_cli.py --wtao target/release/wtao [--frames 2000]

Grid: strategy (woofer-tweeter, tweeter-only, naive-split, static-split) x r0 (0.05, 0.08, 0.12,
0.16 m) on shaneao. Sequential: one `wtao simulate --json` per point, with `--threads 1` and with
`--threads 2`. Sweep: `wtao.sweep` with a fresh LocalCluster of 2 single-threaded worker processes
(its start-up included). Prints the wall times and checks that every point's summary equals the
`--threads 1` CLI run's (the same settings; timings aside).
"""

import argparse
import json
import subprocess
import tempfile
import time

import wtao

STRATEGIES = ["woofer-tweeter", "tweeter-only", "naive-split", "static-split"]
R0 = [0.05, 0.08, 0.12, 0.16]
TIMINGS = ("frames_per_second", "stage_us_per_frame")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--wtao", required=True)
    p.add_argument("--frames", type=int, default=2000)
    a = p.parse_args()
    points = [(s, r0) for s in STRATEGIES for r0 in R0]
    walls, cli = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for threads in ("1", "2"):
            t0 = time.perf_counter()
            for s, r0 in points:
                out = subprocess.run(
                    [a.wtao, "simulate", "--preset", "shaneao", "--frames", str(a.frames), "--strategy", s,
                     "--r0", str(r0), "--threads", threads, "--json", "--out", f"{tmp}/{s}-{r0}"],
                    capture_output=True, text=True, check=True,
                ).stdout
                cli[(threads, s, r0)] = json.loads(out)
            walls[threads] = time.perf_counter() - t0
    t0 = time.perf_counter()
    df = wtao.sweep({"strategy": STRATEGIES, "r0": R0}, base={"preset": "shaneao", "frames": a.frames})
    swept = time.perf_counter() - t0
    mismatches = []
    for _, row in df.iterrows():
        want = wtao.summary_row(cli[("1", row.strategy, row.r0)])
        for k, v in want.items():
            if not k.startswith(TIMINGS) and row[k] != v:
                mismatches.append((row.strategy, row.r0, k, row[k], v))
    print(json.dumps({
        "points": len(points), "frames": a.frames,
        "sequential_cli_threads_1_s": round(walls["1"], 2),
        "sequential_cli_threads_2_s": round(walls["2"], 2), "dask_2_workers_s": round(swept, 2),
        "speed_up_vs_threads_1": round(walls["1"] / swept, 2),
        "speed_up_vs_threads_2": round(walls["2"] / swept, 2),
        "summaries_equal_to_cli_threads_1": not mismatches,
    }))
    for m in mismatches[:10]:
        print("mismatch", m)
    print(df[["strategy", "r0", "residual_rms_nm", "strehl_psf"]].to_string(index=False))


if __name__ == "__main__":
    main()
