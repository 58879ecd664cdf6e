#!/usr/bin/env python3
"""A closed AO loop of the size of wtao's `shaneao` preset, written with HCIPy, for a speed peer.

Per frame, as `wtao simulate` does for shaneao:
  * frozen-flow infinite phase screen (HCIPy InfiniteAtmosphericLayer, r0 0.12 m at 500 nm,
    10 m/s, L0 = 1000 m: HCIPy's layer cannot take L0 = inf) on make_pupil_grid(128, 3.048), annular aperture (obstruction 0.26);
  * minus 2x the surfaces of two HCIPy DeformableMirror objects with Gaussian influence functions
    (make_gaussian_influence_functions, sparse): tweeter 32x32, pitch D/31, crosstalk 0.15;
    woofer 8x8 minus 3 actuators per corner = 52, pitch D/6, crosstalk 0.25;
  * a geometric 16x16 Shack-Hartmann: a scipy.sparse averaging-gradient matrix (average of the
    finite differences along each run of lit pixels in a subaperture) applied to the residual OPD;
    subapertures with >= half their pixels lit are valid;
  * a dense least-squares reconstructor from push-pull pokes of the actuators: tweeter 1024x392
    (pseudo-inverse truncated to 196 modes, projected off the woofer's slope space) and woofer
    52x392; leaky integrators (gain 0.4, leak 0.99) on both mirrors, clipped to the strokes
    (+/-1.75 um tweeter, +/-10 um woofer) in the integrator state; the woofer follows its command
    through a first-order lag beta = exp(-1 ms / 5 ms);
  * every 5th frame a 1.65 um long-exposure PSF through HCIPy's FraunhoferPropagator onto
    make_focal_grid(q=2, num_airy=64) (a 256x256 FFT).

With --diffractive the geometric sensor is replaced by HCIPy's own diffractive Shack-Hartmann, the
counterpart of `wtao simulate --magnitude 6`: SquareShackHartmannWavefrontSensorOptics (16x16
lenslets, a micro-lens array and Fresnel propagation to its focal plane) on the 128x128 grid, 8
detector pixels per lenslet at Nyquist (f-number 2 pixels / 0.7 um), the field exp(i 2 pi OPD /
0.7 um); photon noise (numpy Poisson) and 3 e- read noise on 913 photo-electrons per full
subaperture and frame (wtao's R = 6 flux); ShackHartmannWavefrontSensorEstimator's centre of gravity
on the subapertures with >= half their points lit, minus the flat-wavefront reference; the
reconstructors from noise-free push-pull pokes through the same sensor.

Only the loop is timed (the build of screens, mirrors, sensor and reconstructor is not). Prints one
JSON object: frames_per_second, residual RMS (nm, piston removed, over frames >= 200 and at frame
200), open-loop RMS, Strehl at 1.65 um from the long-exposure PSF, versions, and with --profile a
per-stage breakdown (seconds per frame).
"""
import argparse
import json
import platform
import sys
import time

import numpy as np
import scipy
import scipy.sparse as sp

import hcipy
from hcipy import (
    Cn_squared_from_fried_parameter,
    DeformableMirror,
    FraunhoferPropagator,
    InfiniteAtmosphericLayer,
    ModeBasis,
    Wavefront,
    make_focal_grid,
    make_fourier_transform,
    make_gaussian_influence_functions,
    make_obstructed_circular_aperture,
    make_pupil_grid,
)

D = 3.048
OBSTRUCTION = 0.787 / 3.048  # 0.258, the preset's 0.787 m secondary
N_PUPIL = 128
N_SUB = 16
N_MODES_TWEETER = 196
RATE = 1000.0
WIND = 10.0
R0 = 0.12
GAIN = 0.4
GAMMA = 0.99
BETA = float(np.exp(-1.0 / RATE / 0.005))
TWEETER_STROKE = 1.75e-6
WOOFER_STROKE = 1.0e-5
SCIENCE_WL = 1.65e-6
PSF_EVERY = 5
SETTLE = 200
L0 = 1000.0  # HCIPy's infinite layer needs a finite outer scale (its covariance is NaN at inf)


def woofer_influence(pupil_grid):
    """52 actuators: 8x8 at pitch D/6, minus a 3-actuator triangle in each corner."""
    pitch = D / 6
    full = make_gaussian_influence_functions(pupil_grid, 8, pitch, crosstalk=0.25)
    keep = []
    for iy in range(8):
        for ix in range(8):
            cx = min(ix, 7 - ix)
            cy = min(iy, 7 - iy)
            if cx + cy >= 2:  # drops (0,0), (0,1), (1,0) in each corner
                keep.append(iy * 8 + ix)
    # make_actuator_positions orders x fastest, so index iy*8+ix is actuator (ix, iy).
    matrix = full.transformation_matrix.tocsc()[:, keep]
    return ModeBasis(matrix, pupil_grid)


def geometric_sh(aperture_2d, n_sub, pixel):
    """Sparse (2 n_valid x N^2) operator: per valid subaperture the mean OPD gradient along x then y.

    Within a subaperture each row (column) splits into runs of adjacent lit pixels; a run of L >= 2
    pixels contributes (phi_last - phi_first) / ((L - 1) p), weighted by L. Same operator family as
    wtao's (wtao extrapolates to the run's pixel edges, exact for quadratics).
    """
    n = aperture_2d.shape[0]
    s = n // n_sub
    lit = aperture_2d > 0.5
    valid = []
    for sy in range(n_sub):
        for sx in range(n_sub):
            block = lit[sy * s:(sy + 1) * s, sx * s:(sx + 1) * s]
            if block.mean() >= 0.5:
                valid.append((sy, sx))

    def runs(line_idx):
        # line_idx: list of flat indices along a line; yields (first, last, length) of lit runs
        out, cur = [], []
        for k in line_idx:
            if lit.flat[k]:
                cur.append(k)
            else:
                if len(cur) >= 2:
                    out.append((cur[0], cur[-1], len(cur)))
                cur = []
        if len(cur) >= 2:
            out.append((cur[0], cur[-1], len(cur)))
        return out

    rows, cols, vals = [], [], []
    nv = len(valid)
    for j, (sy, sx) in enumerate(valid):
        ys = range(sy * s, (sy + 1) * s)
        xs = range(sx * s, (sx + 1) * s)
        for axis, lines in ((0, [[y * n + x for x in xs] for y in ys]),
                            (1, [[y * n + x for y in ys] for x in xs])):
            rs = [r for line in lines for r in runs(line)]
            w = sum(r[2] for r in rs)
            row = j + axis * nv
            for first, last, length in rs:
                c = length / w / ((length - 1) * pixel)
                rows += [row, row]
                cols += [last, first]
                vals += [c, -c]
    g = sp.csr_matrix((vals, (rows, cols)), shape=(2 * nv, n * n))
    g.sum_duplicates()
    return g, nv


def interaction_matrix(dm, n_slopes, measure, amp):
    """Push-pull pokes of each actuator: `measure(opd)` of the mirror's OPD (2x surface) per metre."""
    m = np.zeros((n_slopes, dm.num_actuators))
    for i in range(dm.num_actuators):
        a = np.zeros(dm.num_actuators)
        a[i] = amp
        dm.actuators = a
        plus = measure(2 * np.asarray(dm.surface))
        dm.actuators = -a
        minus = measure(2 * np.asarray(dm.surface))
        m[:, i] = (plus - minus) / (2 * amp)
    dm.flatten()
    return m


def truncated_pinv(m, n_modes):
    u, sv, vt = np.linalg.svd(m, full_matrices=False)
    keep = min(n_modes, int(np.sum(sv > sv[0] * 1e-10)))
    return (vt[:keep].T / sv[:keep]) @ u[:, :keep].T


WFS_WL = 0.7e-6
PHOTONS_PER_SUBAPERTURE = 913.0  # wtao's R = 6 over a 0.1905 m subaperture, 0.3 um, 0.3, 1 ms
READ_NOISE = 3.0


class DiffractiveSH:
    """HCIPy's diffractive Shack-Hartmann: OPD (m, on the pupil grid) -> slopes (rad), x then y."""

    def __init__(self, pupil_grid, aperture, rng):
        from hcipy import (CartesianGrid, Magnifier, MicroLensArray, SeparatedCoords,
                           ShackHartmannWavefrontSensorEstimator,
                           ShackHartmannWavefrontSensorOptics)
        sh_diameter = 5e-3
        magnification = sh_diameter / D
        self.magnifier = Magnifier(magnification)
        pixel = sh_diameter / N_PUPIL
        f_number = 2 * pixel / WFS_WL  # Nyquist: lambda F = 2 detector pixels
        # 16x16 lenslets on wtao's subaperture boundaries (HCIPy's SquareShackHartmann... helper
        # centres a lenslet on the axis instead, 17 across).
        lenslet = sh_diameter / N_SUB
        x = (np.arange(N_SUB) - N_SUB / 2 + 0.5) * lenslet
        mla_grid = CartesianGrid(SeparatedCoords((x, x)))
        input_grid = pupil_grid.scaled(magnification)
        mla = MicroLensArray(input_grid, mla_grid, f_number * lenslet)
        self.optics = ShackHartmannWavefrontSensorOptics(input_grid, mla)
        lit = np.asarray(aperture).reshape(N_PUPIL, N_PUPIL) > 0.5
        s = N_PUPIL // N_SUB
        fraction = lit.reshape(N_SUB, s, N_SUB, s).mean(axis=(1, 3)).ravel()
        valid = fraction >= 0.5
        self.estimator = ShackHartmannWavefrontSensorEstimator(
            mla_grid, self.optics.micro_lens_array.mla_index, valid)
        self.aperture = aperture
        self.lit_points = float(lit.sum())
        self.rng = rng
        self.n_valid = int(valid.sum())
        # Angle on the sky per metre of centroid on the detector: 1 / (F_lenslet * magnification).
        self.scale = 1.0 / (f_number * sh_diameter / N_SUB) * magnification
        self.ref = 0.0
        self.ref = self.measure(np.zeros(pupil_grid.size), noise=False)

    def measure(self, opd, noise=True):
        wf = Wavefront(self.aperture * np.exp(2j * np.pi / WFS_WL * opd), WFS_WL)
        wf.total_power = PHOTONS_PER_SUBAPERTURE * self.lit_points / (N_PUPIL // N_SUB) ** 2
        image = self.optics(self.magnifier(wf)).power
        if noise:
            noisy = self.rng.poisson(np.asarray(image)) + READ_NOISE * self.rng.standard_normal(image.size)
            image = hcipy.Field(noisy, image.grid)
        c = np.asarray(self.estimator.estimate([image]))
        return np.concatenate([c[0], c[1]]) * self.scale - self.ref

    @property
    def shape(self):
        return (2 * self.n_valid, None)


def build(seed, interpolation=True, diffractive=False):
    pupil_grid = make_pupil_grid(N_PUPIL, D)
    aperture = make_obstructed_circular_aperture(D, OBSTRUCTION)(pupil_grid)
    mask = np.asarray(aperture) > 0.5

    layer = InfiniteAtmosphericLayer(pupil_grid, Cn_squared_from_fried_parameter(R0, 500e-9),
                                     L0=L0, velocity=WIND, seed=seed,
                                     use_interpolation=interpolation)

    tweeter = DeformableMirror(make_gaussian_influence_functions(pupil_grid, 32, D / 31, crosstalk=0.15))
    woofer = DeformableMirror(woofer_influence(pupil_grid))

    pixel = pupil_grid.delta[0]
    if diffractive:
        sensor = DiffractiveSH(pupil_grid, aperture, np.random.default_rng(seed))
        n_valid = sensor.n_valid
        # The diffractive sensor's sign convention takes the negated OPD.
        measure = lambda opd: sensor.measure(-opd, noise=False)  # noqa: E731
        im_w = interaction_matrix(woofer, sensor.shape[0], measure, 2e-8)
        im_t = interaction_matrix(tweeter, sensor.shape[0], measure, 2e-8)
    else:
        sensor, n_valid = geometric_sh(np.asarray(aperture).reshape(N_PUPIL, N_PUPIL), N_SUB, pixel)
        im_w = interaction_matrix(woofer, sensor.shape[0], lambda opd: sensor @ opd, 1e-7)
        im_t = interaction_matrix(tweeter, sensor.shape[0], lambda opd: sensor @ opd, 1e-7)
    r_w = truncated_pinv(im_w, im_w.shape[1])  # 52 x 392
    r_t = truncated_pinv(im_t, N_MODES_TWEETER)  # 1024 x 392, 196 modes
    # Static split: the woofer takes its own slope space, the tweeter the rest.
    r_t = r_t @ (np.eye(im_w.shape[0]) - im_w @ r_w)
    r_t = np.ascontiguousarray(r_t)
    r_w = np.ascontiguousarray(r_w)

    focal_grid = make_focal_grid(q=2, num_airy=64, spatial_resolution=SCIENCE_WL / D)
    prop = FraunhoferPropagator(pupil_grid, focal_grid)
    return dict(pupil_grid=pupil_grid, aperture=aperture, mask=mask, layer=layer, tweeter=tweeter,
                woofer=woofer, sensor=sensor, n_valid=n_valid, r_w=r_w, r_t=r_t, prop=prop,
                focal_grid=focal_grid)


def run(frames, seed, profile, interpolation=True, diffractive=False):
    t_build = time.perf_counter()
    b = build(seed, interpolation, diffractive)
    t_build = time.perf_counter() - t_build
    layer, tweeter, woofer = b['layer'], b['tweeter'], b['woofer']
    sensor, r_w, r_t, prop, mask = b['sensor'], b['r_w'], b['r_t'], b['prop'], b['mask']
    aperture = b['aperture']
    k_sci = 2 * np.pi / SCIENCE_WL
    c_t = np.zeros(tweeter.num_actuators)
    c_w = np.zeros(woofer.num_actuators)
    psf = 0
    n_psf = 0
    rms = np.zeros(frames)
    rms_ol = np.zeros(frames)
    stage = np.zeros(6)  # atmosphere, mirrors, sensor, control, rms, psf
    tick = time.perf_counter if profile else None

    t0 = time.perf_counter()
    for k in range(frames):
        if profile:
            ta = tick()
        layer.evolve_until(k / RATE)
        atm = layer.phase_for(1.0) / (2 * np.pi)  # OPD in m (phase_for(wl) = screen / wl)
        if profile:
            tb = tick(); stage[0] += tb - ta
        res = atm - 2 * (tweeter.surface + woofer.surface)
        if profile:
            tc = tick(); stage[1] += tc - tb
        s = sensor.measure(-res) if diffractive else sensor @ res
        if profile:
            td = tick(); stage[2] += td - tc
        c_t = np.clip(GAMMA * c_t + GAIN * (r_t @ s), -TWEETER_STROKE, TWEETER_STROKE)
        c_w = np.clip(GAMMA * c_w + GAIN * (r_w @ s), -WOOFER_STROKE, WOOFER_STROKE)
        tweeter.actuators = c_t
        woofer.actuators = BETA * woofer.actuators + (1 - BETA) * c_w
        if profile:
            te = tick(); stage[3] += te - td
        r = res[mask]
        rms[k] = np.std(r)
        a = atm[mask]
        rms_ol[k] = np.std(a)
        if profile:
            tf = tick(); stage[4] += tf - te
        if k % PSF_EVERY == 0 and k >= SETTLE:
            wf = Wavefront(aperture * np.exp(1j * k_sci * res), SCIENCE_WL)
            psf = psf + prop(wf).power
            n_psf += 1
        if profile:
            stage[5] += tick() - tf
    elapsed = time.perf_counter() - t0

    wf0 = Wavefront(aperture, SCIENCE_WL)
    psf_dl = prop(wf0).power
    strehl = float(np.max(psf) / n_psf / np.max(psf_dl)) if n_psf else float('nan')
    after = rms[SETTLE:] if frames > SETTLE else rms
    out = {
        'peer': 'hcipy',
        'frames': frames,
        'frames_per_second': frames / elapsed,
        'loop_seconds': elapsed,
        'build_seconds': t_build,
        'residual_rms_nm': float(np.sqrt(np.mean(after ** 2)) * 1e9),
        'residual_rms_nm_at_frame_200': float(rms[min(SETTLE, frames - 1)] * 1e9),
        'open_loop_rms_nm': float(np.sqrt(np.mean(rms_ol[SETTLE:] ** 2 if frames > SETTLE else rms_ol ** 2)) * 1e9),
        'strehl_psf_1.65um': strehl,
        'psf_frames': n_psf,
        'valid_subapertures': int(b['n_valid']),
        'slopes': int(sensor.shape[0]),
        'valid_points': int(mask.sum()),
        'tweeter_actuators': int(tweeter.num_actuators),
        'woofer_actuators': int(woofer.num_actuators),
        'reconstructor_shapes': [[int(v) for v in r_t.shape], [int(v) for v in r_w.shape]],
        'sensor': 'hcipy diffractive Shack-Hartmann (photon + 3 e- read noise)' if diffractive
        else 'geometric (sparse gradient)',
        'sensor_nnz': None if diffractive else int(sensor.nnz),
        'influence_nnz': {'tweeter': int(tweeter.influence_functions.transformation_matrix.nnz),
                          'woofer': int(woofer.influence_functions.transformation_matrix.nnz)},
        'screen_subpixel_interpolation': 'spline order 5 (HCIPy default)' if interpolation else 'none',
        'outer_scale_m': L0,
        'fourier_transform': type(make_fourier_transform(
            b['pupil_grid'], b['focal_grid'].scaled(2 * np.pi / SCIENCE_WL))).__name__,
        'focal_grid': [int(v) for v in b['focal_grid'].shape],
        'versions': {'python': platform.python_version(), 'hcipy': hcipy.__version__,
                     'numpy': np.__version__, 'scipy': scipy.__version__},
    }
    if profile:
        names = ['atmosphere', 'mirrors', 'sensor', 'control', 'rms', 'psf']
        out['seconds_per_frame'] = {n: float(v / frames) for n, v in zip(names, stage)}
    try:
        from threadpoolctl import threadpool_info
        out['blas'] = [{k: i.get(k) for k in ('internal_api', 'num_threads', 'architecture')}
                       for i in threadpool_info()]
    except ImportError:
        pass
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--frames', type=int, default=2000)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--profile', action='store_true',
                    help='time each stage (adds a few timer calls per frame)')
    ap.add_argument('--no-interpolation', action='store_true',
                    help="HCIPy's use_interpolation=False: the screen moves by whole pixels only")
    ap.add_argument('--diffractive', action='store_true',
                    help="HCIPy's diffractive Shack-Hartmann with photon and read noise (wtao --magnitude 6)")
    args = ap.parse_args()
    print(json.dumps(run(args.frames, args.seed, args.profile, not args.no_interpolation,
                         args.diffractive)))


if __name__ == '__main__':
    sys.exit(main())
