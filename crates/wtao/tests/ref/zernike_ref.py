#!/usr/bin/env python3
"""Regenerate crates/wtao/tests/data/zernike_noll_aotools.txt, the golden values that
wtao::modes::zernike is tested against (Noll j = 1..21 from aotools' zernike_noll).

Usage (aotools is a test helper only, not vendored):
    python3 -m venv /tmp/aoenv && /tmp/aoenv/bin/pip install aotools
    /tmp/aoenv/bin/python crates/wtao/tests/ref/zernike_ref.py > crates/wtao/tests/data/zernike_noll_aotools.txt
"""
import importlib.metadata
import sys

import aotools
import numpy

N = 24  # pixels across the diameter
J = 21
coords = (numpy.arange(N) - N / 2.0 + 0.5) / (N / 2.0)  # aotools' own grid (pixel centres)
X, Y = numpy.meshgrid(coords, coords)
Z = numpy.array([aotools.zernike_noll(j, N) for j in range(1, J + 1)])
mask = aotools.circle(N / 2.0, N) * (numpy.hypot(X, Y) <= 1.0)

out = sys.stdout
out.write(f"# aotools {importlib.metadata.version('aotools')} (PyPI) zernike_noll(j, N={N}), Noll j = 1..{J}, numpy {numpy.__version__}\n")
out.write(f"# grid: {N}x{N} pixel centres x, y = (i - {N}/2 + 0.5) / ({N}/2), unit-radius disk; points where\n")
out.write("# aotools' circle() mask is 1; theta = atan2(y, x). Columns: x y Z_1 ... Z_21\n")
for i in range(N):
    for k in range(N):
        if mask[i, k] != 0:
            vals = [X[i, k], Y[i, k]] + [Z[j, i, k] for j in range(J)]
            out.write(" ".join(f"{v:.15e}" for v in vals) + "\n")
