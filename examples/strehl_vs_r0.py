"""Strehl against r0 for each strategy of sharing the modes between the two mirrors.

One Dask task per (r0, strategy) point, on a local cluster of two worker processes (or on the
cluster whose scheduler address is given), then one matplotlib PNG.

    python examples/strehl_vs_r0.py [--frames 2000] [--scheduler tcp://host:8786] [--out strehl_vs_r0.png]
"""

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import wtao  # noqa: E402

STRATEGIES = ["woofer-tweeter", "tweeter-only", "naive-split", "static-split"]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="shaneao")
    p.add_argument("--frames", type=int, default=2000)
    p.add_argument("--r0", type=float, nargs="+", default=[0.05, 0.08, 0.12, 0.16])
    p.add_argument("--gamma", type=float, default=None, help="integrator leak (default: the preset's)")
    p.add_argument("--scheduler", default=None, help="a Dask scheduler address (default: a local 2-worker cluster)")
    p.add_argument("--out", default="strehl_vs_r0.png")
    a = p.parse_args()

    base = {"preset": a.preset, "frames": a.frames}
    if a.gamma is not None:
        base["gamma"] = a.gamma
    df = wtao.sweep({"strategy": STRATEGIES, "r0": a.r0}, base=base, client=a.scheduler)
    print(df[["strategy", "r0", "residual_rms_nm", "strehl_psf", "tweeter_stroke_peak_fraction"]].to_string(index=False))

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    for strategy, rows in df.groupby("strategy", sort=False):
        rows = rows.sort_values("r0")
        ax.plot(rows.r0, rows.strehl_psf, marker="o", label=strategy)
    wavelength = df.strehl_wavelength_m.iloc[0] * 1e6
    ax.set_xlabel("r0 at 500 nm (m)")
    ax.set_ylabel(f"Strehl at {wavelength:.2f} µm (long-exposure PSF)")
    ax.set_title(f"{a.preset}: Strehl against r0, {a.frames} frames per point")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
