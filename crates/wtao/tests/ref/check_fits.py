#!/usr/bin/env python3
"""Manual check that astropy reads wtao's FITS files as documented (not run by cargo test).

Write the sample files, then run this with a Python that has astropy:

    WTAO_FITS_SAMPLE=/tmp/wtao-fits cargo test -p wtao --lib sample_for_astropy
    python3 crates/wtao/tests/ref/check_fits.py /tmp/wtao-fits/design.fits /tmp/wtao-fits/modes.fits

For the sample design, the test matrices hold M[i, j] = s + 100 i + j (s per matrix), so the
orientation check below is exact: numpy's data[i, j] must equal the Rust Mat's M[(i, j)].
"""
import sys

import numpy as np
from astropy.io import fits

SAMPLE_OFFSETS = {"H_T": 0.5, "H_W": 0.25, "A_T": 0.0, "A_W": 0.0, "M_T": 1.0, "M_W": 1.0,
                  "C_WT": -1.0, "RECON": 0.125}


def show(path):
    print(f"== {path}")
    with fits.open(path) as hdul:
        hdul.verify("exception")
        hdul.info()
        primary = hdul[0].header
        for key in ("ORIGIN", "NEXTEND", "ALPHA", "BETA", "GAMMA", "GAIN", "GAMMA_W", "GAIN_W",
                    "DELAY", "RATE", "PRESET"):
            if key in primary:
                print(f"  {key:8s} = {primary[key]!r}")
        for hdu in hdul[1:]:
            data = hdu.data
            flat = data.ravel()
            print(f"  {hdu.name:7s} shape={data.shape} dtype={data.dtype} BUNIT={hdu.header.get('BUNIT')!r} "
                  f"first={flat[:3].tolist()} last={flat[-1]!r}")
            s = SAMPLE_OFFSETS.get(hdu.name)
            if s is not None and "PRESET" in primary and primary["PRESET"] == "test":
                r, c = data.shape
                expect = s + 100 * np.arange(r)[:, None] + np.arange(c)[None, :]
                assert np.array_equal(data, expect), hdu.name
                print(f"          data[i, j] == {s} + 100 i + j for all {r} x {c}: OK")
            if hdu.name == "MODES":
                k, ny, nx = data.shape
                expect = (100 * np.arange(k)[:, None, None] + 10 * np.arange(ny)[None, :, None]
                          + np.arange(nx)[None, None, :])
                assert np.array_equal(data, expect)
                print(f"          data[mode, y, x] == 100 mode + 10 y + x: OK")


if __name__ == "__main__":
    for p in sys.argv[1:]:
        show(p)
