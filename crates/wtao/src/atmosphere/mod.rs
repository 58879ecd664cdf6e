//! Atmospheric turbulence: von Kármán phase screens, screens that extend without end for frozen
//! flow, and a layered atmosphere sampled on the pupil.
//!
//! # Units
//!
//! Phase is in **radians at the reference wavelength λ_ref = 500 nm** ([`REFERENCE_WAVELENGTH`]), the
//! wavelength at which the Fried parameter r0 is given. Turbulence is achromatic in optical path, so
//! the optical path difference in metres is OPD = φ λ_ref / 2π ([`phase_to_opd`]) and the phase at
//! another wavelength λ is φ λ_ref / λ. Lengths are metres, times seconds, speeds m/s, spatial
//! frequencies f in cycles per metre.
//!
//! # Statistics
//!
//! The phase power spectral density of von Kármán turbulence, per (cycle/m)², is
//!
//! ```text
//! Φ(f) = 0.023 r0^(−5/3) (f² + 1/L0²)^(−11/6),        σ² = ∫ Φ(f) d²f,
//! ```
//!
//! with r0 the Fried parameter and L0 the outer scale (L0 = ∞ is Kolmogorov). The phase covariance
//! and structure function that follow from it are (ν = 5/6, K_ν the modified Bessel function of the
//! second kind, [`bessel_k`])
//!
//! ```text
//! B(r) = c (L0/r0)^(5/3) x^ν K_ν(x),    x = 2π r / L0,
//! c    = Γ(11/6) / (2^(5/6) π^(8/3)) · (24/5 Γ(6/5))^(5/6) ≈ 0.08583,
//! D(r) = 2 (B(0) − B(r))  →  6.88 (r/r0)^(5/3)  for r ≪ L0,
//! ```
//!
//! and B(0) ≈ 0.0863 (L0/r0)^(5/3) rad² is the (finite) phase variance; see [`VonKarman`].
//!
//! # Methods
//!
//! - [`PhaseScreen`] / [`ScreenGenerator`]: the FFT method. Each frequency f_k = k/(N p) of the N×N
//!   grid gets a complex Gaussian amplitude c_k = (a_k + i b_k) √P_k with a_k, b_k ~ N(0, 1) and
//!   power P_k = Φ(f_k) Δf², Δf = 1/(N p); the inverse FFT Σ_k c_k exp(2πi f_k·x) gives two
//!   independent screens, its real and imaginary parts. The periodic grid misses the frequencies
//!   below Δf, which carry most of the power; they are added by subharmonics (Lane, Glindemann &
//!   Dainty 1992): for levels p = 1, 2, 3 a 3×3 grid of frequencies spaced Δf/3^p (centre
//!   excluded), evaluated directly on the grid. Near the origin Φ ∝ f^(−11/3) varies by large
//!   factors across a cell, and sampling it at the cell centre leaves D(r) 9–16% low at 0.1–1 m on
//!   a 20-m screen (the problem Johansson & Gavel 1994 point out in Lane's weights). Here, in the
//!   same spirit, the subharmonic cells and the FFT cells with max(|kx|, |ky|) ≤ 2 get the
//!   tilt-preserving cell power P = ∫_cell Φ |f|² d²f / |f_c|², which makes each cell's small-r
//!   structure function exact, and what is left below the last level (|f| < Δf/54, 5–10% of D at
//!   0.1–1 m when L0 → ∞) is added as a random tilt with slope variance 2π² ∫ Φ |f|² d²f per axis.
//!   The expected D is then within 1.5% of 6.88 (r/r0)^(5/3) from 0.1 to 1 m on a 20-m screen
//!   (the rest is the cut at the Nyquist frequency); the screen mean is removed.
//! - [`InfiniteScreen`]: Assémat, Wilson & Gendron (2006). The screen is a strip `width` points
//!   across that grows by one column at a time. The new column X (W points) is drawn given the
//!   stencil Z of earlier points from the exact von Kármán covariance:
//!
//!   ```text
//!   X = A Z + B β,    A = C_xz C_zz⁻¹,    B Bᵀ = C_xx − A C_zx,    β ~ N(0, I).
//!   ```
//!
//!   Assémat's stencil is the last k full columns. With it alone, separations along the strip
//!   beyond about a quarter of its width come out low (on a 64-pixel strip, k = 2: D along is 0.89
//!   of von Kármán at 32 pixels and 0.78 at 63; k = 4 is no better, k = 1 far worse), because
//!   nothing ties the new column to columns further back. The default [`Stencil`] therefore adds
//!   sparse points at lags 2k, 4k, 8k, … with every 2nd, 4th, 8th, … row (as in the stencils of
//!   Fried & Clark 2008), which brings those figures to 0.95 and 0.92, with D across within 2.5%
//!   at all lags. The first k columns are drawn exactly (eigendecomposition of C_zz), then the
//!   near stencil runs until the far points exist, then a burn-in of two buffer lengths. The
//!   screen never wraps around; over 10⁵ columns its statistics do not drift (tested). Cost per
//!   new column: one W × (n + W) matrix-vector product for the n ≈ 3W stencil points and W random
//!   normals; building a screen adds the covariances, two eigendecompositions and the burn-in
//!   (`cargo bench -p wtao --bench atmosphere`).
//! - [`Atmosphere`]: layers of frozen flow. Each layer has a fraction w_i of the total
//!   ∫Cn² (Σ w_i = 1, so r0_i = r0 w_i^(−3/5) and Σ r0_i^(−5/3) = r0^(−5/3)), a wind speed v_i and the
//!   direction θ_i the wind blows towards. Its screen moves rigidly: φ_i(x, t) = S_i(x − v_i t ŵ_i).
//!   The layer's infinite screen is laid along the wind, so a pupil point x samples it at the
//!   screen coordinates (in pixels p, the pupil's pixel scale)
//!
//!   ```text
//!   s = s0 + (v t − x·ŵ)/p  (along: grows with time),    q = q0 + (x·ŵ⊥)/p  (across),
//!   ```
//!
//!   with ŵ = (cos θ, sin θ), ŵ⊥ = (−sin θ, cos θ), read by bilinear interpolation, so the wind may
//!   have any direction and move any fraction of a pixel per frame. (The map x ↦ (s, q) is a rotation
//!   with a reflection; von Kármán statistics are invariant under both.) Bilinear interpolation
//!   smooths the screen slightly at scales of a pixel except at whole-pixel shifts. Sampling costs
//!   a bilinear read per pupil point and layer, plus the new columns the wind brings in; `cargo
//!   bench -p wtao --bench atmosphere` measures it on ShaneAO-like and ELT-like pupils.
//!
//! ```
//! use wtao::atmosphere::{Atmosphere, Layer, VonKarman};
//! use wtao::optics::pupil::Pupil;
//! let pupil = Pupil::new(32, 3.0, 0.0, None).unwrap();
//! let turbulence = VonKarman::new(0.12, 30.0).unwrap();
//! let layers = [Layer { fraction: 1.0, speed: 10.0, direction: 0.3 }];
//! let mut atmosphere = Atmosphere::new(turbulence, &layers, &pupil, 7).unwrap();
//! let mut phase = vec![0.0; pupil.n_valid()];
//! atmosphere.phase_at(0.001, &pupil, &mut phase).unwrap(); // radians at 500 nm
//! assert!(pupil.rms_piston_removed(&phase).unwrap() > 0.0);
//! ```

use std::f64::consts::PI;
use std::sync::Arc;

use faer::{ColRef, Mat, Side};
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

use crate::config::Check;
use crate::modes::zernike::gamma;
use crate::optics::pupil::{MAX_GRID, Pupil};
use crate::{Error, Result};

/// The wavelength (m) at which r0 is given and phase is expressed: 500 nm.
pub const REFERENCE_WAVELENGTH: f64 = 500e-9;

/// Converts a phase in radians at [`REFERENCE_WAVELENGTH`] to optical path difference in metres:
/// OPD = φ λ_ref / 2π.
pub fn phase_to_opd(phase: f64) -> f64 {
    phase * REFERENCE_WAVELENGTH / (2.0 * PI)
}

/// The order ν = 5/6 of the Bessel function in the von Kármán covariance.
const NU: f64 = 5.0 / 6.0;

/// Above this argument x^ν K_ν(x) is computed from [`bessel_k`], below it from the power series.
const SERIES_LIMIT: f64 = 2.0;

/// Von Kármán turbulence strength: Fried parameter r0 at 500 nm and outer scale L0; see the
/// [module documentation](self) for the spectrum, covariance and structure function.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VonKarman {
    r0: f64,
    outer_scale: f64,
}

impl VonKarman {
    /// Turbulence with Fried parameter `r0` (metres at 500 nm, finite and > 0) and outer scale
    /// `outer_scale` (metres, > 0; `f64::INFINITY` gives Kolmogorov turbulence, which only the FFT
    /// screens accept).
    pub fn new(r0: f64, outer_scale: f64) -> Result<VonKarman> {
        if !(r0.is_finite() && r0 > 0.0) {
            return Err(Error::invalid(
                "r0",
                r0,
                "must be finite and > 0 metres (at 500 nm)",
            ));
        }
        if outer_scale.is_nan() || outer_scale <= 0.0 {
            return Err(Error::invalid(
                "outer scale L0",
                outer_scale,
                "must be > 0 metres (infinity allowed)",
            ));
        }
        Ok(VonKarman { r0, outer_scale })
    }

    /// Fried parameter r0 in metres at 500 nm.
    pub fn r0(&self) -> f64 {
        self.r0
    }

    /// Outer scale L0 in metres (possibly infinite).
    pub fn outer_scale(&self) -> f64 {
        self.outer_scale
    }

    /// The same outer scale with r0 of a layer holding `fraction` of the integrated Cn²:
    /// r0 · fraction^(−3/5).
    pub fn layer(&self, fraction: f64) -> Result<VonKarman> {
        if !(fraction > 0.0 && fraction <= 1.0) {
            return Err(Error::invalid(
                "layer fraction",
                fraction,
                "must be in (0, 1] of the total Cn²",
            ));
        }
        VonKarman::new(self.r0 * fraction.powf(-0.6), self.outer_scale)
    }

    /// Phase power spectral density Φ(f) in rad² per (cycle/m)² at spatial frequency |f| = `f`
    /// cycles per metre.
    pub fn psd(&self, f: f64) -> f64 {
        let f0 = 1.0 / self.outer_scale;
        0.023 * self.r0.powf(-5.0 / 3.0) * (f * f + f0 * f0).powf(-11.0 / 6.0)
    }

    /// Phase structure function D(r) = ⟨(φ(x + r) − φ(x))²⟩ in rad² at separation `r` metres
    /// (≥ 0); 6.88 (r/r0)^(5/3) when L0 is infinite.
    pub fn structure_function(&self, r: f64) -> f64 {
        let r = r.abs();
        if self.outer_scale.is_infinite() {
            return KOLMOGOROV * (r / self.r0).powf(5.0 / 3.0);
        }
        let x = 2.0 * PI * r / self.outer_scale;
        2.0 * self.prefactor() * xk_deficit(x)
    }

    /// Phase covariance B(r) = ⟨φ(x) φ(x + r)⟩ in rad² at separation `r` metres; infinite when L0 is.
    pub fn covariance(&self, r: f64) -> f64 {
        if self.outer_scale.is_infinite() {
            return f64::INFINITY;
        }
        let x = 2.0 * PI * r.abs() / self.outer_scale;
        self.prefactor() * xk(x)
    }

    /// Phase variance B(0) ≈ 0.0863 (L0/r0)^(5/3) rad²; infinite when L0 is.
    pub fn variance(&self) -> f64 {
        self.covariance(0.0)
    }

    /// c (L0/r0)^(5/3).
    fn prefactor(&self) -> f64 {
        VK_CONSTANT * (self.outer_scale / self.r0).powf(5.0 / 3.0)
    }
}

/// 2 (24/5 Γ(6/5))^(5/6) = 6.8839: the Kolmogorov structure-function constant.
const KOLMOGOROV: f64 = 6.883_877_182_293_81;

/// Γ(11/6) / (2^(5/6) π^(8/3)) · (24/5 Γ(6/5))^(5/6).
const VK_CONSTANT: f64 = 0.085_830_681_062_285_46;

// ---------------------------------------------------------------------------------------------
// Special functions
// ---------------------------------------------------------------------------------------------

/// The modified Bessel function of the second kind K_ν(x), for real order `nu` and `x` > 0.
///
/// Computed from K_ν(x) = ∫₀^∞ exp(−x cosh t) cosh(ν t) dt by the trapezoidal rule with step min(0.05, 0.3/√x),
/// which converges exponentially for this analytic, doubly-exponentially decaying integrand
/// (relative error near 1e-15 for |ν| ≤ 5 and 1e-3 ≤ x ≤ 700). Returns NaN for x ≤ 0 or NaN
/// arguments, 0 for x = +∞ (and where the value underflows, x ≳ 745).
pub fn bessel_k(nu: f64, x: f64) -> f64 {
    if x.is_nan() || nu.is_nan() || x <= 0.0 || nu.is_infinite() {
        return f64::NAN;
    }
    if x.is_infinite() {
        return 0.0;
    }
    let nu = nu.abs();
    // Steps of at most a third of the integrand's width near its peak (≈ 1/√x for large x).
    let h = 0.05f64.min(0.3 / x.sqrt());
    // The exponent ν t − x cosh t peaks where sinh t = ν / x; past it the terms fall monotonically.
    let t_peak = (nu / x).asinh();
    let term = |t: f64| 0.5 * ((nu * t - x * t.cosh()).exp() + (-nu * t - x * t.cosh()).exp());
    let mut sum = 0.5 * term(0.0);
    for j in 1..100_000 {
        let t = j as f64 * h;
        let v = term(t);
        sum += v;
        if t > t_peak && v <= 1e-18 * sum {
            break;
        }
    }
    sum * h
}

/// x^ν K_ν(x) for ν = 5/6 and x ≥ 0 (its limit 2^(ν−1) Γ(ν) at 0).
fn xk(x: f64) -> f64 {
    if x < SERIES_LIMIT {
        let (head, tail, s2) = xk_series(x);
        PI / (2.0 * (NU * PI).sin())
            * (2f64.powf(NU) * (head + tail) - 2f64.powf(-NU) * x.powf(2.0 * NU) * s2)
    } else {
        x.powf(NU) * bessel_k(NU, x)
    }
}

/// x^ν K_ν(x) at 0 minus its value at x (ν = 5/6), without cancellation at small x.
fn xk_deficit(x: f64) -> f64 {
    if x < SERIES_LIMIT {
        let (_, tail, s2) = xk_series(x);
        PI / (2.0 * (NU * PI).sin())
            * (-(2f64.powf(NU)) * tail + 2f64.powf(-NU) * x.powf(2.0 * NU) * s2)
    } else {
        xk(0.0) - xk(x)
    }
}

/// The sums of x^ν K_ν(x) = π / (2 sin νπ) [2^ν S1 − 2^(−ν) x^(2ν) S2] (from
/// K_ν = π (I_−ν − I_ν) / (2 sin νπ)): S1 = Σ_k (x²/4)^k / (k! Γ(k + 1 − ν)),
/// S2 = Σ_k (x²/4)^k / (k! Γ(k + 1 + ν)). Returns S1's first term, the rest of S1 (kept apart so
/// that the deficit keeps full relative precision at small x), and S2.
fn xk_series(x: f64) -> (f64, f64, f64) {
    let q = x * x / 4.0;
    let head = 1.0 / gamma(1.0 - NU);
    let mut t1 = head;
    let mut t2 = 1.0 / gamma(1.0 + NU);
    let (mut tail1, mut s2) = (0.0, t2);
    for k in 1..60 {
        let kf = k as f64;
        t1 *= q / (kf * (kf - NU));
        t2 *= q / (kf * (kf + NU));
        tail1 += t1;
        s2 += t2;
        if t1.abs() < 1e-18 * head && t2 < 1e-18 * s2 {
            break;
        }
    }
    (head, tail1, s2)
}

// ---------------------------------------------------------------------------------------------
// FFT screens
// ---------------------------------------------------------------------------------------------

/// Subharmonic levels added below the FFT grid's lowest frequency.
const SUBHARMONIC_LEVELS: usize = 3;

/// FFT cells with max(|kx|, |ky|) up to this get the cell-integrated, tilt-preserving power.
const NEAR_CELLS: usize = 2;

/// The power given to one Fourier component standing for the square cell of side `side` centred
/// on (fx, fy) ≠ 0: P = ∫_cell Φ |f|² d²f / |f_c|², which gives the cell's exact small-separation
/// structure function 4π² ∫ Φ (f·r)² averaged over directions (and exactly, summed over the cells
/// of a symmetric ring). Point sampling Φ(f_c) side² instead underestimates near the origin, where
/// Φ ∝ f^(−11/3) changes by large factors across a cell. Midpoint rule, 24×24 points.
fn cell_power(t: &VonKarman, fx: f64, fy: f64, side: f64) -> f64 {
    const M: usize = 24;
    let h = side / M as f64;
    let mut sum = 0.0;
    for i in 0..M {
        let x = fx - side / 2.0 + (i as f64 + 0.5) * h;
        for j in 0..M {
            let y = fy - side / 2.0 + (j as f64 + 0.5) * h;
            let f2 = x * x + y * y;
            sum += t.psd(f2.sqrt()) * f2;
        }
    }
    sum * h * h / (fx * fx + fy * fy)
}

/// ∫ Φ |f|² d²f over the square |fx|, |fy| < side/2 (it holds the origin, where the integrand
/// goes as |f|^(−5/3)): 8 ∫₀^(π/4) dθ ∫₀^(side/(2 cos θ)) Φ(ρ) ρ³ dρ with ρ = R u³, which makes the
/// radial integrand smooth; midpoint rule in θ and u.
fn central_tilt_power(t: &VonKarman, side: f64) -> f64 {
    const NT: usize = 64;
    const NU_STEPS: usize = 256;
    let mut sum = 0.0;
    for i in 0..NT {
        let theta = (i as f64 + 0.5) / NT as f64 * PI / 4.0;
        let r_max = side / (2.0 * theta.cos());
        let mut radial = 0.0;
        for j in 0..NU_STEPS {
            let u = (j as f64 + 0.5) / NU_STEPS as f64;
            let rho = r_max * u * u * u;
            radial += t.psd(rho) * rho.powi(3) * 3.0 * r_max * u * u;
        }
        sum += radial / NU_STEPS as f64;
    }
    8.0 * sum / NT as f64 * PI / 4.0
}

/// Draws von Kármán phase screens by the FFT method with subharmonics (see the
/// [module documentation](self)), two independent N×N screens per call, reusing its FFT plan and
/// buffers.
///
/// Screens are row-major with x fastest (flat index iy·N + ix), point (ix, iy) at (ix p, iy p), in
/// radians at 500 nm. They are periodic apart from the subharmonics, so use a screen at least twice
/// the size of the aperture it feeds.
pub struct ScreenGenerator {
    n: usize,
    pixel_scale: f64,
    turbulence: VonKarman,
    fft: Arc<dyn Fft<f64>>,
    /// Amplitude of each bin in FFT order (row-major, fx fastest); 0 at f = 0.
    amplitude: Vec<f64>,
    /// Amplitude for each level and each of the 3×3 subharmonic frequencies (index 3 (l+1) + (m+1)).
    sub_amplitude: [[f64; 9]; SUBHARMONIC_LEVELS],
    /// Standard deviation (rad/m) of each slope of the random tilt standing for the lowest frequencies.
    tilt_sigma: f64,
    /// exp(2πi m Δf_p j p) for each level, m = −1, 0, 1 and j = 0..N (level-major, then m, then j).
    sub_phasor: Vec<Complex<f64>>,
    field: Vec<Complex<f64>>,
    low: Vec<Complex<f64>>,
    scratch: Vec<Complex<f64>>,
}

impl std::fmt::Debug for ScreenGenerator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ScreenGenerator")
            .field("n", &self.n)
            .field("pixel_scale", &self.pixel_scale)
            .field("turbulence", &self.turbulence)
            .finish_non_exhaustive()
    }
}

impl ScreenGenerator {
    /// A generator of `n`×`n` screens (n in [4, [`MAX_GRID`]]) with `pixel_scale` metres per point.
    pub fn new(n: usize, pixel_scale: f64, turbulence: VonKarman) -> Result<ScreenGenerator> {
        if !(4..=MAX_GRID).contains(&n) {
            return Err(Error::invalid(
                "screen size",
                n,
                format!("must be in [4, {MAX_GRID}] points per side"),
            ));
        }
        if !(pixel_scale.is_finite() && pixel_scale > 0.0) {
            return Err(Error::invalid(
                "screen pixel scale",
                pixel_scale,
                "must be finite and > 0 metres",
            ));
        }
        let df = 1.0 / (n as f64 * pixel_scale);
        let freq = |k: usize| {
            if k < n.div_ceil(2) {
                k as f64
            } else {
                k as f64 - n as f64
            }
        };
        let mut amplitude = vec![0.0; n * n];
        for ky in 0..n {
            for kx in 0..n {
                let (fx, fy) = (df * freq(kx), df * freq(ky));
                let near = freq(kx).abs().max(freq(ky).abs());
                amplitude[ky * n + kx] = if near == 0.0 {
                    0.0
                } else if near <= NEAR_CELLS as f64 {
                    cell_power(&turbulence, fx, fy, df).sqrt()
                } else {
                    turbulence.psd(fx.hypot(fy)).sqrt() * df
                };
            }
        }
        let mut sub_amplitude = [[0.0; 9]; SUBHARMONIC_LEVELS];
        let mut sub_phasor = Vec::with_capacity(SUBHARMONIC_LEVELS * 3 * n);
        let mut dfp = df;
        for amps in sub_amplitude.iter_mut() {
            dfp /= 3.0;
            for (i, a) in amps.iter_mut().enumerate() {
                let (m, l) = ((i % 3) as f64 - 1.0, (i / 3) as f64 - 1.0);
                if i != 4 {
                    *a = cell_power(&turbulence, m * dfp, l * dfp, dfp).sqrt();
                }
            }
            for m in [-1.0, 0.0, 1.0] {
                for j in 0..n {
                    let arg = 2.0 * PI * m * dfp * j as f64 * pixel_scale;
                    sub_phasor.push(Complex::new(arg.cos(), arg.sin()));
                }
            }
        }
        // What is left, |fx|, |fy| < Δf/54, acts on the screen as a tilt a·x: its structure function
        // 4π² r² ∫ Φ fx² d²f = 2π² r² ∫ Φ |f|² d²f is matched by iid N(0, σ²) slopes.
        let tilt_sigma = (2.0 * PI * PI * central_tilt_power(&turbulence, dfp)).sqrt();
        let fft = FftPlanner::new().plan_fft_inverse(n);
        let scratch = vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()];
        Ok(ScreenGenerator {
            n,
            pixel_scale,
            turbulence,
            fft,
            amplitude,
            sub_amplitude,
            sub_phasor,
            tilt_sigma,
            field: vec![Complex::new(0.0, 0.0); n * n],
            low: vec![Complex::new(0.0, 0.0); n * n],
            scratch,
        })
    }

    /// Points per side N.
    pub fn size(&self) -> usize {
        self.n
    }

    /// Metres per point.
    pub fn pixel_scale(&self) -> f64 {
        self.pixel_scale
    }

    /// The turbulence the screens follow.
    pub fn turbulence(&self) -> VonKarman {
        self.turbulence
    }

    /// Draws two independent screens into `first` and `second` (N² values each, radians at
    /// 500 nm), consuming 2 N² + 58 normal deviates from `rng`.
    pub fn next_pair<R: Rng + ?Sized>(
        &mut self,
        rng: &mut R,
        first: &mut [f64],
        second: &mut [f64],
    ) -> Result<()> {
        let n = self.n;
        for (what, len) in [
            ("first screen", first.len()),
            ("second screen", second.len()),
        ] {
            if len != n * n {
                return Err(Error::shape(
                    what,
                    format!("{n}x{n} = {} values", n * n),
                    len,
                ));
            }
        }
        for (c, &a) in self.field.iter_mut().zip(&self.amplitude) {
            let re: f64 = rng.sample(StandardNormal);
            let im: f64 = rng.sample(StandardNormal);
            *c = Complex::new(re * a, im * a);
        }
        // Row transforms, transpose, row transforms: the transpose of the 2-D inverse DFT, which is
        // a screen with the same (isotropic) statistics; one transpose instead of two.
        self.fft
            .process_with_scratch(&mut self.field, &mut self.scratch);
        for i in 0..n {
            for j in i + 1..n {
                self.field.swap(i * n + j, j * n + i);
            }
        }
        self.fft
            .process_with_scratch(&mut self.field, &mut self.scratch);

        self.low
            .iter_mut()
            .for_each(|c| *c = Complex::new(0.0, 0.0));
        for level in 0..SUBHARMONIC_LEVELS {
            let mut coef = [Complex::new(0.0, 0.0); 9];
            for (c, &a) in coef.iter_mut().zip(&self.sub_amplitude[level]) {
                let re: f64 = rng.sample(StandardNormal);
                let im: f64 = rng.sample(StandardNormal);
                *c = Complex::new(re * a, im * a);
            }
            let ph = &self.sub_phasor[level * 3 * n..(level + 1) * 3 * n];
            let (ex, ey) = (ph, ph);
            for iy in 0..n {
                // Σ_{m,l} c_ml e_m(x) e_l(y) = Σ_m (Σ_l c_ml e_l(y)) e_m(x).
                let mut row = [Complex::new(0.0, 0.0); 3];
                for (m, r) in row.iter_mut().enumerate() {
                    for l in 0..3 {
                        *r += coef[3 * l + m] * ey[l * n + iy];
                    }
                }
                let out = &mut self.low[iy * n..(iy + 1) * n];
                for (ix, o) in out.iter_mut().enumerate() {
                    *o += row[0] * ex[ix] + row[1] * ex[n + ix] + row[2] * ex[2 * n + ix];
                }
            }
        }
        let mut slope = [Complex::new(0.0, 0.0); 2];
        for c in slope.iter_mut() {
            let re: f64 = rng.sample(StandardNormal);
            let im: f64 = rng.sample(StandardNormal);
            *c = Complex::new(re, im) * self.tilt_sigma * self.pixel_scale;
        }
        for iy in 0..n {
            let ty = slope[1] * iy as f64;
            for (ix, o) in self.low[iy * n..(iy + 1) * n].iter_mut().enumerate() {
                *o += slope[0] * ix as f64 + ty;
            }
        }
        let mean = self.low.iter().sum::<Complex<f64>>() / (n * n) as f64;
        for (((c, l), a), b) in self
            .field
            .iter()
            .zip(&self.low)
            .zip(first.iter_mut())
            .zip(second.iter_mut())
        {
            let v = c + l - mean;
            *a = v.re;
            *b = v.im;
        }
        Ok(())
    }
}

/// One N×N von Kármán phase screen by the FFT method with subharmonics, in radians at 500 nm.
#[derive(Debug, Clone)]
pub struct PhaseScreen {
    n: usize,
    pixel_scale: f64,
    turbulence: VonKarman,
    phase: Vec<f64>,
}

impl PhaseScreen {
    /// Draws an `n`×`n` screen of `pixel_scale` metres per point, deterministically from `seed`
    /// (ChaCha8, stream 0). See [`ScreenGenerator`] for the layout and method.
    pub fn new(
        n: usize,
        pixel_scale: f64,
        turbulence: VonKarman,
        seed: u64,
    ) -> Result<PhaseScreen> {
        let mut generator = ScreenGenerator::new(n, pixel_scale, turbulence)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut phase = vec![0.0; n * n];
        let mut other = vec![0.0; n * n];
        generator.next_pair(&mut rng, &mut phase, &mut other)?;
        Ok(PhaseScreen {
            n,
            pixel_scale,
            turbulence,
            phase,
        })
    }

    /// Points per side N.
    pub fn size(&self) -> usize {
        self.n
    }

    /// Metres per point.
    pub fn pixel_scale(&self) -> f64 {
        self.pixel_scale
    }

    /// The turbulence the screen was drawn from.
    pub fn turbulence(&self) -> VonKarman {
        self.turbulence
    }

    /// The phase, row-major with x fastest (flat index iy·N + ix), radians at 500 nm.
    pub fn phase(&self) -> &[f64] {
        &self.phase
    }

    /// The phase at point (ix, iy), or `None` outside the screen.
    pub fn at(&self, ix: usize, iy: usize) -> Option<f64> {
        (ix < self.n && iy < self.n).then(|| self.phase[iy * self.n + ix])
    }

    /// Takes the phase vector (layout as in [`PhaseScreen::phase`]).
    pub fn into_phase(self) -> Vec<f64> {
        self.phase
    }
}

/// One `n`×`n` screen (row-major, x fastest) in radians at 500 nm, with r0 in metres at 500 nm and
/// outer scale `outer_scale` metres (`f64::INFINITY` for Kolmogorov), deterministic from `seed`:
/// the library side of `wtao phase-screen`.
pub fn phase_screen(
    n: usize,
    pixel_scale: f64,
    r0: f64,
    outer_scale: f64,
    seed: u64,
) -> Result<Vec<f64>> {
    let turbulence = VonKarman::new(r0, outer_scale)?;
    Ok(PhaseScreen::new(n, pixel_scale, turbulence, seed)?.into_phase())
}

/// `count` independent screens sampled on the valid points of `pupil` (radians at 500 nm), for
/// Monte-Carlo checks of pupil statistics (Noll residuals, piston-removed variance).
///
/// Each comes from an FFT screen with subharmonics of twice the pupil grid (same pixel scale), the
/// pupil at its centre; each FFT gives two screens. Deterministic from `seed`.
pub fn screens_on_pupil(
    pupil: &Pupil,
    turbulence: VonKarman,
    count: usize,
    seed: u64,
) -> Result<Vec<Vec<f64>>> {
    let n = pupil.grid_size();
    let m = (2 * n).max(16);
    let offset = (m - n) / 2;
    let mut generator = ScreenGenerator::new(m, pupil.pixel_scale(), turbulence)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut a, mut b) = (vec![0.0; m * m], vec![0.0; m * m]);
    let gather = |screen: &[f64]| -> Vec<f64> {
        pupil
            .valid_indices()
            .iter()
            .map(|&g| screen[(g / n + offset) * m + g % n + offset])
            .collect()
    };
    let mut out = Vec::with_capacity(count);
    while out.len() < count {
        generator.next_pair(&mut rng, &mut a, &mut b)?;
        out.push(gather(&a));
        if out.len() < count {
            out.push(gather(&b));
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Infinite screens
// ---------------------------------------------------------------------------------------------

/// Which earlier points a new column of an [`InfiniteScreen`] is conditioned on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stencil {
    /// The last k full columns (k in [1, 16]): Assémat et al. 2006.
    pub near_columns: usize,
    /// Also sparse points further back, at lags 2k, 4k, 8k, … columns (while kept) with every
    /// 2nd, 4th, 8th, … row: they carry the correlations at large separations along the strip,
    /// which the near columns alone lose (Fried & Clark 2008 use such a sparse stencil).
    pub far_points: bool,
}

impl Default for Stencil {
    /// Two near columns and the far points: what [`Atmosphere`] uses.
    fn default() -> Stencil {
        Stencil {
            near_columns: 2,
            far_points: true,
        }
    }
}

/// The stencil points (lag in columns back from the new column, row) for width `w`, keeping
/// `length` columns.
fn stencil_points(w: usize, stencil: Stencil, length: usize) -> Vec<(usize, usize)> {
    let k = stencil.near_columns;
    let mut points: Vec<(usize, usize)> =
        (1..=k).flat_map(|j| (0..w).map(move |r| (j, r))).collect();
    if stencil.far_points {
        let (mut lag, mut step) = (2 * k, 2);
        while lag <= length {
            points.extend((0..w).step_by(step).map(|r| (lag, r)));
            if !(w - 1).is_multiple_of(step) {
                points.push((lag, w - 1));
            }
            lag *= 2;
            step *= 2;
        }
    }
    points
}

/// The conditional step for stencil `points` of a strip `w` wide: [A B] row-major (W × (n + W)),
/// A = C_xz C_zz⁻¹, B Bᵀ = C_xx − A C_zx, and U √Λ of C_zz (to draw Z exactly).
fn conditional_step(
    points: &[(usize, usize)],
    w: usize,
    cov: impl Fn(f64, f64) -> f64,
) -> Result<(Vec<f64>, Mat<f64>)> {
    let n = points.len();
    let pt = |i: usize| (points[i].0 as f64, points[i].1 as f64);
    let czz = Mat::from_fn(n, n, |i, l| {
        let ((a, r), (b, q)) = (pt(i), pt(l));
        cov(a - b, r - q)
    });
    let cxz = Mat::from_fn(w, n, |i, l| {
        let (a, r) = pt(l);
        cov(a, i as f64 - r)
    });
    let cxx = Mat::from_fn(w, w, |i, l| cov(0.0, i as f64 - l as f64));
    let eig = czz
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| Error::Numerical(format!("eigendecomposition of C_zz: {e:?}")))?;
    let (u, s) = (eig.U(), eig.S().column_vector());
    let s_max = s.iter().fold(0.0f64, |m, &v| m.max(v));
    let cutoff = s_max * 1e-14;
    // A = C_xz U Λ⁺ Uᵀ, with eigenvalues below the cutoff (rounding) dropped.
    let cxz_u = &cxz * u;
    let scaled = Mat::from_fn(w, n, |i, l| {
        if s[l] > cutoff {
            cxz_u[(i, l)] / s[l]
        } else {
            0.0
        }
    });
    let a = &scaled * u.transpose();
    let cond = &cxx - &a * cxz.transpose();
    let cond = Mat::from_fn(w, w, |i, l| 0.5 * (cond[(i, l)] + cond[(l, i)]));
    let eig_c = cond
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| Error::Numerical(format!("eigendecomposition of C_xx|z: {e:?}")))?;
    let (uc, sc) = (eig_c.U(), eig_c.S().column_vector());
    let mut ab = Vec::with_capacity(w * (n + w));
    for i in 0..w {
        ab.extend((0..n).map(|l| a[(i, l)]));
        ab.extend((0..w).map(|l| uc[(i, l)] * sc[l].max(0.0).sqrt()));
    }
    let root = Mat::from_fn(n, n, |i, l| u[(i, l)] * s[l].max(0.0).sqrt());
    Ok((ab, root))
}

/// A phase screen that extends without end, one column at a time (Assémat et al. 2006, with an
/// optional sparse far stencil; see the [module documentation](self) and [`Stencil`]).
///
/// Points are (c, r): column c (along the direction of growth), row r = 0..W (across), at
/// (c p, r p). Only the last `length` columns are kept, in a ring buffer. Radians at 500 nm.
pub struct InfiniteScreen {
    width: usize,
    length: usize,
    stencil: Stencil,
    pixel_scale: f64,
    turbulence: VonKarman,
    /// (lag, row) of each stencil point: column newest + 1 − lag.
    points: Vec<(usize, usize)>,
    /// [A B], row-major W × (n + W) for the n stencil points; it multiplies u = [Z; β].
    ab: Vec<f64>,
    /// Ring buffer of 2 × length slots: absolute column c lives at slot c mod length and again at
    /// slot c mod length + length, values contiguous by row, so that any `length` consecutive
    /// columns are contiguous in memory.
    columns: Vec<f64>,
    /// Absolute index of the newest column.
    newest: usize,
    /// u = [Z; β], n + W.
    u: Vec<f64>,
    rng: ChaCha8Rng,
}

impl std::fmt::Debug for InfiniteScreen {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InfiniteScreen")
            .field("width", &self.width)
            .field("length", &self.length)
            .field("stencil", &self.stencil)
            .field("stencil_points", &self.points.len())
            .field("pixel_scale", &self.pixel_scale)
            .field("turbulence", &self.turbulence)
            .field("newest", &self.newest)
            .finish_non_exhaustive()
    }
}

impl InfiniteScreen {
    /// A screen `width` points across (W in [2, 4096]) keeping the last `length` columns
    /// (≥ k + 1), conditioned on `stencil`, pixel scale `pixel_scale` metres, von Kármán
    /// `turbulence` with a finite outer scale, random numbers from `rng` (which the screen keeps:
    /// one stream per screen).
    ///
    /// Builds the stencil covariance and its eigendecomposition once (O(n³) for n stencil points,
    /// about 2W for the near columns alone and 3W with the far points). The first k columns are
    /// drawn exactly, then the near stencil runs until the far points exist, then the full stencil
    /// runs for a burn-in of 2 × `length` columns so that every kept column comes from it. Columns
    /// [`oldest`](InfiniteScreen::oldest) ..= [`newest`](InfiniteScreen::newest) are then available.
    pub fn new(
        width: usize,
        length: usize,
        stencil: Stencil,
        pixel_scale: f64,
        turbulence: VonKarman,
        rng: ChaCha8Rng,
    ) -> Result<InfiniteScreen> {
        let k = stencil.near_columns;
        if !(2..=4096).contains(&width) {
            return Err(Error::invalid(
                "infinite screen width",
                width,
                "must be in [2, 4096] points",
            ));
        }
        if !(1..=16).contains(&k) {
            return Err(Error::invalid("stencil columns", k, "must be in [1, 16]"));
        }
        if length <= k || length > 1 << 20 {
            return Err(Error::invalid(
                "infinite screen length",
                length,
                format!("must be in [{}, 1048576] columns", k + 1),
            ));
        }
        if !(pixel_scale.is_finite() && pixel_scale > 0.0) {
            return Err(Error::invalid(
                "screen pixel scale",
                pixel_scale,
                "must be finite and > 0 metres",
            ));
        }
        if !turbulence.outer_scale().is_finite() {
            return Err(Error::invalid(
                "outer scale L0",
                turbulence.outer_scale(),
                "must be finite for an infinite screen (its covariance); use e.g. 1e3 m for 'very large'",
            ));
        }
        let w = width;
        let cov = |dc: f64, dr: f64| turbulence.covariance(pixel_scale * dc.hypot(dr));
        let near = stencil_points(
            w,
            Stencil {
                near_columns: k,
                far_points: false,
            },
            length,
        );
        let (ab_near, root) = conditional_step(&near, w, cov)?;
        let mut rng = rng;
        let xi: Vec<f64> = (0..near.len())
            .map(|_| rng.sample(StandardNormal))
            .collect();
        let z0 = &root * ColRef::from_slice(&xi);

        let mut screen = InfiniteScreen {
            width,
            length,
            stencil,
            pixel_scale,
            turbulence,
            points: near,
            ab: ab_near,
            columns: vec![0.0; 2 * length * width],
            newest: k - 1,
            u: Vec::new(),
            rng,
        };
        screen.u = vec![0.0; screen.points.len() + w];
        // The first k columns, exactly: point (lag j, row r) of a new column k is column k − j.
        for (i, &(j, r)) in screen.points.iter().enumerate() {
            screen.columns[(k - j) * w + r] = z0[i];
        }
        screen.columns.copy_within(0..k * w, length * w);
        let full = stencil_points(w, stencil, length);
        if full.len() > screen.points.len() {
            let max_lag = full.iter().map(|p| p.0).max().unwrap_or(k);
            screen.extend_to(max_lag - 1);
            let (ab_full, _) = conditional_step(&full, w, cov)?;
            screen.u = vec![0.0; full.len() + w];
            screen.points = full;
            screen.ab = ab_full;
        }
        let burn_in = screen.newest + 2 * length;
        screen.extend_to(burn_in);
        Ok(screen)
    }

    /// Points across W.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Columns kept in memory.
    pub fn length(&self) -> usize {
        self.length
    }

    /// The stencil new columns are conditioned on.
    pub fn stencil(&self) -> Stencil {
        self.stencil
    }

    /// Metres per point.
    pub fn pixel_scale(&self) -> f64 {
        self.pixel_scale
    }

    /// The turbulence the screen follows.
    pub fn turbulence(&self) -> VonKarman {
        self.turbulence
    }

    /// Absolute index of the newest column.
    pub fn newest(&self) -> usize {
        self.newest
    }

    /// Absolute index of the oldest column still kept.
    pub fn oldest(&self) -> usize {
        (self.newest + 1).saturating_sub(self.length)
    }

    /// Column `c` (W values, by row), or `None` if it is not yet generated or already dropped.
    pub fn column(&self, c: usize) -> Option<&[f64]> {
        (c >= self.oldest() && c <= self.newest).then(|| {
            let s = c % self.length;
            &self.columns[s * self.width..(s + 1) * self.width]
        })
    }

    /// Adds one column: X = A Z + B β. Allocation-free; one W × (n + W) matrix-vector product
    /// for the n stencil points.
    pub fn add_column(&mut self) {
        let (w, n) = (self.width, self.points.len());
        for (u, &(lag, row)) in self.u.iter_mut().zip(&self.points) {
            *u = self.columns[((self.newest + 1 - lag) % self.length) * w + row];
        }
        for x in self.u[n..].iter_mut() {
            *x = self.rng.sample(StandardNormal);
        }
        self.newest += 1;
        let s = self.newest % self.length;
        let out = &mut self.columns[s * w..(s + 1) * w];
        for (o, row) in out.iter_mut().zip(self.ab.chunks_exact(n + w)) {
            *o = dot(row, &self.u);
        }
        self.columns
            .copy_within(s * w..(s + 1) * w, (s + self.length) * w);
    }

    /// Adds columns until column `c` exists.
    pub fn extend_to(&mut self, c: usize) {
        while self.newest < c {
            self.add_column();
        }
    }
}

/// Σ a_i b_i with eight independent accumulators (so that it vectorises).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let mut acc = [0.0; 8];
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f64>() + tail
}

// ---------------------------------------------------------------------------------------------
// Layered atmosphere
// ---------------------------------------------------------------------------------------------

/// One frozen-flow layer of an [`Atmosphere`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layer {
    /// Fraction of the integrated Cn² in this layer, in (0, 1]; the fractions sum to 1.
    pub fraction: f64,
    /// Wind speed in m/s (≥ 0).
    pub speed: f64,
    /// Direction the wind blows towards, radians counter-clockwise from +x.
    pub direction: f64,
}

/// Shape of the pupil an atmosphere was built for.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Geometry {
    grid: usize,
    diameter: f64,
    n_valid: usize,
}

#[derive(Debug)]
struct LayerScreen {
    layer: Layer,
    screen: InfiniteScreen,
    /// Along-wind screen coordinate (pixels) of the pupil centre at t = 0.
    s0: f64,
    /// floor(−x·ŵ/p) of the most upwind valid point.
    along_min: i64,
    /// Largest `Sample::along`.
    along_span: usize,
    /// Where each valid pupil point reads the screen, fixed for the layer.
    samples: Vec<Sample>,
}

/// A pupil point's place on a layer's screen: s = s_base + along_min + along + frac (the part
/// s_base = s0 + v t / p moves with time), q = row + dq; `offset` = along · W + row.
#[derive(Debug, Clone, Copy)]
struct Sample {
    offset: usize,
    frac: f64,
    dq: f64,
}

/// Several frozen-flow layers, each an [`InfiniteScreen`] moving with its wind, summed on the pupil;
/// see the [module documentation](self).
#[derive(Debug)]
pub struct Atmosphere {
    turbulence: VonKarman,
    layers: Vec<LayerScreen>,
    geometry: Geometry,
    pixel_scale: f64,
    /// Largest distance of a valid pupil point from the axis, in pixels.
    radius: f64,
}

impl Atmosphere {
    /// Builds the layers for `pupil`: total turbulence `turbulence` (r0 at 500 nm, finite L0), the
    /// `layers` (at least one, fractions in (0, 1] summing to 1 within 1e-6, finite speeds ≥ 0 m/s,
    /// finite directions), screens at the pupil's pixel scale just wide enough for the pupil, and one
    /// random stream per layer (ChaCha8 from `seed`, stream = layer index).
    pub fn new(
        turbulence: VonKarman,
        layers: &[Layer],
        pupil: &Pupil,
        seed: u64,
    ) -> Result<Atmosphere> {
        if layers.is_empty() {
            return Err(Error::invalid(
                "layers",
                "none",
                "give at least one turbulent layer",
            ));
        }
        for (i, l) in layers.iter().enumerate() {
            if !(l.fraction > 0.0 && l.fraction <= 1.0) {
                return Err(Error::invalid(
                    format!("layer {i} fraction"),
                    l.fraction,
                    "must be in (0, 1] of the total Cn²",
                ));
            }
            if !(l.speed.is_finite() && l.speed >= 0.0) {
                return Err(Error::invalid(
                    format!("layer {i} wind speed"),
                    l.speed,
                    "must be finite and >= 0 m/s",
                ));
            }
            if !l.direction.is_finite() {
                return Err(Error::invalid(
                    format!("layer {i} wind direction"),
                    l.direction,
                    "must be finite (radians)",
                ));
            }
        }
        let total: f64 = layers.iter().map(|l| l.fraction).sum();
        if (total - 1.0).abs() > 1e-6 {
            return Err(Error::invalid(
                "layer fractions",
                format!("sum {total}"),
                "must sum to 1 (within 1e-6)",
            ));
        }
        let p = pupil.pixel_scale();
        let radius = pupil
            .positions()
            .iter()
            .map(|x| x[0].hypot(x[1]))
            .fold(0.0f64, f64::max)
            / p;
        // Across: rows 0..W cover q0 ± radius with one spare row for the bilinear neighbour.
        let width = (2.0 * radius).ceil() as usize + 3;
        // Along: the pupil spans 2 radius + 2 columns at a time; keep a few more for the stencil
        // and for the newest column running ahead.
        let length = (2.0 * radius).ceil() as usize + 4 + Stencil::default().near_columns;
        let mut states = Vec::with_capacity(layers.len());
        let q0 = (width - 1) as f64 / 2.0;
        for (i, l) in layers.iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(i as u64);
            let screen = InfiniteScreen::new(
                width,
                length,
                Stencil::default(),
                p,
                turbulence.layer(l.fraction)?,
                rng,
            )?;
            let s0 = screen.oldest() as f64 + radius + 1.0;
            let (cos, sin) = (l.direction.cos(), l.direction.sin());
            let along: Vec<f64> = pupil
                .positions()
                .iter()
                .map(|x| -(x[0] * cos + x[1] * sin) / p)
                .collect();
            let along_min = along.iter().fold(f64::INFINITY, |m, &a| m.min(a)).floor();
            let samples: Vec<Sample> = along
                .iter()
                .zip(pupil.positions())
                .map(|(&a, x)| {
                    let q = q0 + (x[1] * cos - x[0] * sin) / p;
                    let (af, qf) = (a.floor(), q.floor().min((width - 2) as f64));
                    Sample {
                        offset: (af - along_min) as usize * width + qf as usize,
                        frac: a - af,
                        dq: q - qf,
                    }
                })
                .collect();
            let along_span = samples.iter().map(|s| s.offset / width).max().unwrap_or(0);
            states.push(LayerScreen {
                layer: *l,
                screen,
                s0,
                along_min: along_min as i64,
                along_span,
                samples,
            });
        }
        Ok(Atmosphere {
            turbulence,
            layers: states,
            geometry: Geometry {
                grid: pupil.grid_size(),
                diameter: pupil.diameter(),
                n_valid: pupil.n_valid(),
            },
            pixel_scale: p,
            radius,
        })
    }

    /// The total turbulence.
    pub fn turbulence(&self) -> VonKarman {
        self.turbulence
    }

    /// The layers as given.
    pub fn layers(&self) -> impl Iterator<Item = &Layer> {
        self.layers.iter().map(|l| &l.layer)
    }

    /// The infinite screen of layer `i`, if there is one.
    pub fn screen(&self, i: usize) -> Option<&InfiniteScreen> {
        self.layers.get(i).map(|l| &l.screen)
    }

    /// Writes the summed phase of all layers at time `t` seconds on the valid points of `pupil`
    /// (the pupil the atmosphere was built for) into `out`, radians at 500 nm.
    ///
    /// Time may run at any rate but only forwards, apart from going back within the columns still
    /// kept (about one pupil crossing). Allocation-free; new screen columns are drawn as the wind
    /// needs them.
    pub fn phase_at(&mut self, t: f64, pupil: &Pupil, out: &mut [f64]) -> Result<()> {
        self.sample(t, pupil, out, 1.0)
    }

    /// As [`Atmosphere::phase_at`], in optical path difference (metres), in the same single pass.
    pub fn opd_at(&mut self, t: f64, pupil: &Pupil, out: &mut [f64]) -> Result<()> {
        self.sample(t, pupil, out, phase_to_opd(1.0))
    }

    /// The summed layers times `scale` (1 for radians at 500 nm).
    fn sample(&mut self, t: f64, pupil: &Pupil, out: &mut [f64], scale: f64) -> Result<()> {
        let geometry = Geometry {
            grid: pupil.grid_size(),
            diameter: pupil.diameter(),
            n_valid: pupil.n_valid(),
        };
        if geometry != self.geometry {
            return Err(Error::shape(
                "pupil given to the atmosphere",
                format!(
                    "the pupil it was built for ({}x{} grid, {} m, {} valid points)",
                    self.geometry.grid,
                    self.geometry.grid,
                    self.geometry.diameter,
                    self.geometry.n_valid
                ),
                format!(
                    "{}x{} grid, {} m, {} valid points",
                    geometry.grid, geometry.grid, geometry.diameter, geometry.n_valid
                ),
            ));
        }
        if out.len() != pupil.n_valid() {
            return Err(Error::shape(
                "phase on the pupil",
                format!("{} values (one per valid point)", pupil.n_valid()),
                out.len(),
            ));
        }
        if !(t.is_finite() && t >= 0.0) {
            return Err(Error::invalid("time", t, "must be finite and >= 0 seconds"));
        }
        // All checks first, then the work: a failed call changes nothing.
        let inv_p = 1.0 / self.pixel_scale;
        for l in &self.layers {
            let s_base = l.s0 + l.layer.speed * t * inv_p;
            if s_base + self.radius + 4.0 > (1u64 << 52) as f64 {
                return Err(Error::invalid(
                    "time",
                    t,
                    "moves a layer beyond 2^52 screen columns",
                ));
            }
            let first = (s_base.floor() as i64 + l.along_min) as usize;
            let newest_after = l.screen.newest().max(first + l.along_span + 2);
            if first + l.screen.length() <= newest_after {
                return Err(Error::invalid(
                    "time",
                    t,
                    "is earlier than the screen columns still kept; frozen-flow time only runs forwards",
                ));
            }
        }
        out.iter_mut().for_each(|v| *v = 0.0);
        for l in &mut self.layers {
            let s_base = l.s0 + l.layer.speed * t * inv_p;
            let whole = s_base.floor();
            let sigma = s_base - whole;
            // Absolute column of the most upwind point before any carry of sigma + frac.
            let first = (whole as i64 + l.along_min) as usize;
            l.screen.extend_to(first + l.along_span + 2);
            let screen = &l.screen;
            let w = screen.width;
            // The window of columns from `first` on is contiguous (doubled ring buffer).
            let data = &screen.columns[(first % screen.length) * w..];
            for (o, pt) in out.iter_mut().zip(&l.samples) {
                let f = pt.frac + sigma;
                let carry = f >= 1.0;
                let ds = if carry { f - 1.0 } else { f };
                let i0 = pt.offset + if carry { w } else { 0 };
                let i1 = i0 + w;
                let v0 = data[i0] + pt.dq * (data[i0 + 1] - data[i0]);
                let v1 = data[i1] + pt.dq * (data[i1 + 1] - data[i1]);
                *o += scale * (v0 + ds * (v1 - v0));
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Configuration: `[atmosphere]`
// ---------------------------------------------------------------------------------------------

/// `[atmosphere]`: frozen-flow turbulence layers.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AtmosphereConfig {
    /// Fried parameter at 500 nm, m (> 0).
    pub r0_m: f64,
    /// Outer scale L0, m (> 0; `inf` for pure Kolmogorov). Default inf.
    #[serde(default = "infinite")]
    pub l0_m: f64,
    /// Seed of the phase screens. Default 1.
    #[serde(default = "one")]
    pub seed: u64,
    /// The layers (at least one); their weights sum to 1.
    pub layers: Vec<LayerConfig>,
}

fn infinite() -> f64 {
    f64::INFINITY
}

fn one() -> u64 {
    1
}

/// `[[atmosphere.layers]]`: one turbulent layer.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayerConfig {
    /// Fraction of the total Cn² in this layer, in (0, 1]; the layers' weights sum to 1.
    pub weight: f64,
    /// Altitude, m (≥ 0). Default 0.
    #[serde(default)]
    pub altitude_m: f64,
    /// Wind speed, m/s (≥ 0).
    pub wind_speed_mps: f64,
    /// Wind direction from +x, degrees. Default 0.
    #[serde(default)]
    pub direction_deg: f64,
}

impl Default for AtmosphereConfig {
    /// One ground layer of Kolmogorov turbulence, r0 = 0.12 m, wind 10 m/s along +x, seed 1.
    fn default() -> Self {
        AtmosphereConfig {
            r0_m: 0.12,
            l0_m: f64::INFINITY,
            seed: 1,
            layers: vec![LayerConfig {
                weight: 1.0,
                altitude_m: 0.0,
                wind_speed_mps: 10.0,
                direction_deg: 0.0,
            }],
        }
    }
}

/// The Fried parameters a run may take (at 500 nm): 1 mm, far below any site's worst seeing,
/// to 1 km, no turbulence at all; beyond them the screens' (D/r0)^(5/6) scale over- or
/// underflows.
pub const R0_RANGE_M: (f64, f64) = (1e-3, 1e3);

/// The wind speeds a layer may take: still air to 300 m/s (three times the fastest jet stream).
pub const WIND_RANGE_MPS: (f64, f64) = (0.0, 300.0);

impl AtmosphereConfig {
    /// Checks r0, L0 and every layer; the weights must sum to 1.
    pub(crate) fn validate(&self, v: &Check) -> Result<()> {
        v.within("atmosphere.r0_m", self.r0_m, R0_RANGE_M, "m at 500 nm")?;
        if self.l0_m.is_nan() || self.l0_m <= 0.0 {
            return Err(v.err(
                "atmosphere.l0_m",
                self.l0_m,
                "must be > 0 (inf for pure Kolmogorov)",
            ));
        }
        if self.layers.is_empty() {
            return Err(v.err(
                "atmosphere.layers",
                "[]",
                "give at least one [[atmosphere.layers]]",
            ));
        }
        let mut sum = 0.0;
        for (i, l) in self.layers.iter().enumerate() {
            let key = |k: &str| format!("atmosphere.layers[{i}].{k}");
            if !(l.weight > 0.0 && l.weight <= 1.0) {
                return Err(v.err(&key("weight"), l.weight, "must be in (0, 1]"));
            }
            sum += l.weight;
            v.at_least(&key("altitude_m"), l.altitude_m, 0.0)?;
            v.within(
                &key("wind_speed_mps"),
                l.wind_speed_mps,
                WIND_RANGE_MPS,
                "m/s",
            )?;
            v.finite(&key("direction_deg"), l.direction_deg)?;
        }
        if (sum - 1.0).abs() > 1e-3 {
            return Err(v.err(
                "atmosphere.layers",
                format!("weights summing to {sum}"),
                "the layers' weights must sum to 1",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    /// Mean of (φ(x + lag) − φ(x))² over an N×N screen along x and along y, for each lag in pixels.
    fn structure_xy(phase: &[f64], n: usize, lags: &[usize], acc: &mut [f64]) {
        for (a, &lag) in acc.iter_mut().zip(lags) {
            let mut sum = 0.0;
            for iy in 0..n {
                let row = &phase[iy * n..(iy + 1) * n];
                sum += row[lag..]
                    .iter()
                    .zip(row)
                    .map(|(b, a)| (b - a) * (b - a))
                    .sum::<f64>();
            }
            for iy in 0..n - lag {
                let (r0, r1) = (&phase[iy * n..(iy + 1) * n], &phase[(iy + lag) * n..]);
                sum += r0
                    .iter()
                    .zip(r1)
                    .map(|(a, b)| (b - a) * (b - a))
                    .sum::<f64>();
            }
            *a += sum / (2 * n * (n - lag)) as f64;
        }
    }

    #[test]
    fn gamma_matches_known_values() {
        assert!(rel(gamma(0.5), PI.sqrt()) < 1e-14);
        assert!(rel(gamma(5.0), 24.0) < 1e-14);
        assert!(rel(gamma(1.0 / 3.0), 2.678_938_534_707_747_6) < 1e-14);
        assert!(rel(gamma(11.0 / 6.0), 0.940_655_858_256_771_9) < 1e-13);
    }

    /// K_0 and K_1 from Abramowitz & Stegun table 9.8; half-integer orders in closed form.
    #[test]
    fn bessel_k_matches_tabulated_values() {
        let table = [
            (0.0, 0.1, 2.427_069_024_702_017),
            (0.0, 0.5, 0.924_419_071_227_665_9),
            (0.0, 1.0, 0.421_024_438_240_708_3),
            (0.0, 2.0, 0.113_893_872_749_533_4),
            (0.0, 5.0, 0.003_691_098_334_042_594),
            (1.0, 0.1, 9.853_844_780_870_606),
            (1.0, 0.5, 1.656_441_120_003_301),
            (1.0, 1.0, 0.601_907_230_197_234_6),
            (1.0, 2.0, 0.139_865_881_816_522_4),
            (1.0, 5.0, 0.004_044_613_445_452_164),
        ];
        for (nu, x, k) in table {
            let got = bessel_k(nu, x);
            assert!(rel(got, k) < 1e-9, "K_{nu}({x}) = {got}, table {k}");
        }
        for x in [1e-3, 0.05, 0.7, 3.0, 20.0, 300.0] {
            let half = (PI / (2.0 * x)).sqrt() * (-x).exp();
            assert!(rel(bessel_k(0.5, x), half) < 1e-13, "K_1/2({x})");
            assert!(rel(bessel_k(-0.5, x), half) < 1e-13);
            assert!(
                rel(bessel_k(1.5, x), half * (1.0 + 1.0 / x)) < 1e-13,
                "K_3/2({x})"
            );
        }
        // The recurrence K_(ν+1) = K_(ν−1) + (2ν/x) K_ν at the von Kármán order (K_−1/6 = K_1/6).
        for x in [0.01, 0.3, 1.0, 4.0, 50.0] {
            let lhs = bessel_k(NU + 1.0, x);
            let rhs = bessel_k(1.0 / 6.0, x) + 2.0 * NU / x * bessel_k(NU, x);
            assert!(rel(lhs, rhs) < 1e-13, "recurrence at {x}: {lhs} vs {rhs}");
        }
        assert!(bessel_k(NU, 0.0).is_nan() && bessel_k(NU, -1.0).is_nan());
        assert!(bessel_k(NU, f64::NAN).is_nan());
        assert_eq!(bessel_k(NU, f64::INFINITY), 0.0);
    }

    #[test]
    fn series_and_integral_agree_for_the_von_karman_order() {
        for x in [0.02, 0.1, 0.5, 1.0, 1.5, 1.99] {
            let series = xk(x);
            let integral = x.powf(NU) * bessel_k(NU, x);
            assert!(
                rel(series, integral) < 1e-13,
                "x = {x}: {series} vs {integral}"
            );
            let deficit = xk_deficit(x);
            assert!(
                rel(deficit, xk(0.0) - integral) < 1e-11 / x,
                "deficit at {x}"
            );
        }
        // x^ν K_ν(x) → 2^(ν−1) Γ(ν) at 0, continuously.
        assert!(rel(xk(1e-8), 2f64.powf(NU - 1.0) * gamma(NU)) < 1e-8);
        assert!(rel(xk(1.999_999_9), xk(2.000_000_1)) < 1e-6);
    }

    #[test]
    fn von_karman_constants_and_limits() {
        let c = gamma(11.0 / 6.0) / (2f64.powf(5.0 / 6.0) * PI.powf(8.0 / 3.0))
            * (24.0 / 5.0 * gamma(1.2)).powf(5.0 / 6.0);
        assert!(rel(VK_CONSTANT, c) < 1e-13);
        assert!(rel(KOLMOGOROV, 2.0 * (24.0 / 5.0 * gamma(1.2)).powf(5.0 / 6.0)) < 1e-13);
        // Variance 0.0863 (L0/r0)^(5/3).
        let t = VonKarman::new(0.1, 30.0).unwrap();
        assert!(rel(t.variance(), 0.086_314 * 300f64.powf(5.0 / 3.0)) < 1e-4);
        // D = 2 (B(0) − B(r)), and D → 6.88 (r/r0)^(5/3) for r ≪ L0.
        for r in [0.01, 0.3, 3.0, 30.0, 300.0] {
            let d = 2.0 * (t.variance() - t.covariance(r));
            assert!(rel(t.structure_function(r), d) < 1e-9 * t.variance() / d);
        }
        // The finite-L0 correction is first order in (2π r / L0)^(1/3): D ≈ 6.88 (r/r0)^(5/3)
        // [1 − 0.80 (2π r/L0)^(1/3)] from the two leading terms of the series.
        let big = VonKarman::new(0.1, 1e7).unwrap();
        let kol = VonKarman::new(0.1, f64::INFINITY).unwrap();
        for r in [1e-3, 0.1, 1.0, 10.0] {
            let k = 6.883_88 * (r / 0.1f64).powf(5.0 / 3.0);
            let x: f64 = 2.0 * PI * r / 1e7;
            let first_order = k * (1.0 - 0.8041 * x.cbrt());
            let got = big.structure_function(r);
            assert!(
                rel(got, first_order) < 2.0 * x.cbrt().powi(2),
                "r = {r}: {got} vs {first_order}"
            );
            assert!(rel(kol.structure_function(r), k) < 1e-5);
        }
        // Saturation at 2 B(0) far beyond L0; the layer split keeps Σ r0_i^(−5/3).
        assert!(rel(t.structure_function(1e4), 2.0 * t.variance()) < 1e-6);
        let l = t.layer(0.25).unwrap();
        assert!(rel(l.r0().powf(-5.0 / 3.0), 0.25 * 0.1f64.powf(-5.0 / 3.0)) < 1e-12);
        assert!(kol.variance().is_infinite());
    }

    /// The expected structure function of the generator's spectrum (FFT cells, subharmonics and
    /// residual tilt, summed analytically along x) is within 2% of 6.88 (r/r0)^(5/3): a seed-free
    /// check of the weights, whose remaining deficit is the truncation at the Nyquist frequency.
    #[test]
    fn generator_spectrum_gives_the_kolmogorov_structure_function() {
        let (n, side, r0) = (512, 20.0, 0.2);
        let p = side / n as f64;
        let g = ScreenGenerator::new(n, p, VonKarman::new(r0, 1e6).unwrap()).unwrap();
        let df = 1.0 / side;
        for lag in [3usize, 5, 8, 13, 18, 26] {
            let r = lag as f64 * p;
            let mut d = 0.0;
            for ky in 0..n {
                for kx in 0..n {
                    let a = g.amplitude[ky * n + kx];
                    d += 2.0 * a * a * (1.0 - (2.0 * PI * (kx * lag) as f64 / n as f64).cos());
                }
            }
            for (level, amps) in g.sub_amplitude.iter().enumerate() {
                let dfp = df / 3f64.powi(level as i32 + 1);
                for (i, a) in amps.iter().enumerate() {
                    let m = (i % 3) as f64 - 1.0;
                    d += 2.0 * a * a * (1.0 - (2.0 * PI * m * dfp * r).cos());
                }
            }
            d += g.tilt_sigma.powi(2) * r * r;
            let k = 6.88 * (r / r0).powf(5.0 / 3.0);
            assert!(rel(d, k) < 0.02, "r = {r}: expected D {d}, Kolmogorov {k}");
        }
    }

    /// Mean structure function of `2 pairs` screens of 20 m (512², L0 = 10⁶ m, r0 = 0.2 m) at
    /// 0.1 … 1 m, as ratios to 6.88 (r/r0)^(5/3).
    fn fft_structure_ratios(pairs: usize, seed: u64) -> Vec<(f64, f64)> {
        let (n, side, r0) = (512, 20.0, 0.2);
        let p = side / n as f64;
        let turbulence = VonKarman::new(r0, 1e6).unwrap();
        let mut generator = ScreenGenerator::new(n, p, turbulence).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let lags: Vec<usize> = [0.1, 0.2, 0.3, 0.5, 0.7, 1.0]
            .iter()
            .map(|r| (r / p).round() as usize)
            .collect();
        let mut acc = vec![0.0; lags.len()];
        let (mut a, mut b) = (vec![0.0; n * n], vec![0.0; n * n]);
        for _ in 0..pairs {
            generator.next_pair(&mut rng, &mut a, &mut b).unwrap();
            structure_xy(&a, n, &lags, &mut acc);
            structure_xy(&b, n, &lags, &mut acc);
        }
        lags.iter()
            .zip(&acc)
            .map(|(&lag, d)| {
                let r = lag as f64 * p;
                let d = d / (2 * pairs) as f64;
                let ratio = d / (6.88 * (r / r0).powf(5.0 / 3.0));
                eprintln!("r = {r:.3} m: D / 6.88 (r/r0)^5/3 = {ratio:.4}");
                (r, ratio)
            })
            .collect()
    }

    /// Issue 4 with few screens (fast): 16 screens leave a few per cent of sampling noise in the
    /// low-order content, so the bound here is 8%; the 5% bound of the issue is checked on 64
    /// screens by the ignored test below and, seed-free, by the spectrum test above.
    #[test]
    fn fft_screens_follow_the_kolmogorov_structure_function() {
        for (r, ratio) in fft_structure_ratios(8, 2014) {
            assert!((ratio - 1.0).abs() < 0.08, "r = {r}: ratio {ratio}");
        }
    }

    /// Issue 4: D(r) = 6.88 (r/r0)^(5/3) within 5% from 0.1 to 1 m on a 20-m screen, L0 very
    /// large, averaged over 64 screens (slow in a debug build):
    /// `cargo test --release -p wtao atmosphere -- --ignored`.
    #[test]
    #[ignore = "64 screens of 512²: run with --release --ignored"]
    fn fft_screens_follow_the_kolmogorov_structure_function_within_5_percent() {
        for (r, ratio) in fft_structure_ratios(32, 1992) {
            assert!((ratio - 1.0).abs() < 0.05, "r = {r}: ratio {ratio}");
        }
    }

    /// Issue 4: piston-removed variance over a full 3-m disk = 1.0299 (D/r0)^(5/3) within 15%.
    #[test]
    fn pupil_piston_removed_variance_matches_noll() {
        let (d, r0) = (3.0, 0.1);
        let pupil = Pupil::new(48, d, 0.0, None).unwrap();
        let turbulence = VonKarman::new(r0, 1e6).unwrap();
        let screens = screens_on_pupil(&pupil, turbulence, 400, 1976).unwrap();
        assert_eq!(screens.len(), 400);
        let mean: f64 = screens
            .iter()
            .map(|s| pupil.rms_piston_removed(s).unwrap().powi(2))
            .sum::<f64>()
            / screens.len() as f64;
        let noll = 1.0299 * (d / r0).powf(5.0 / 3.0);
        eprintln!(
            "piston-removed variance {mean:.2} rad², Noll {noll:.2}, ratio {:.4}",
            mean / noll
        );
        assert!(rel(mean, noll) < 0.15, "{mean} vs {noll}");
    }

    /// Issue 4: residual variance after removing the first J Noll Zernikes (J = 1 … 21) matches
    /// Noll (1976), table IV, within 10%, averaged over 800 screens on a full 3-m disk.
    #[test]
    fn zernike_residuals_match_nolls_table() {
        const NOLL: [f64; 21] = [
            1.0299, 0.582, 0.134, 0.111, 0.0880, 0.0648, 0.0587, 0.0525, 0.0463, 0.0401, 0.0377,
            0.0352, 0.0328, 0.0304, 0.0279, 0.0267, 0.0255, 0.0243, 0.0232, 0.0220, 0.0208,
        ];
        let (d, r0) = (3.0, 0.1);
        let pupil = Pupil::new(64, d, 0.0, None).unwrap();
        let points: Vec<(f64, f64)> = pupil.positions().iter().map(|p| (p[0], p[1])).collect();
        let z = crate::modes::zernike::zernike_basis(21, &points, d / 2.0).unwrap();
        let w = pupil.weights();
        // Least-squares fits of the first J modes in the pupil inner product: residual variance
        // by a QR of √w Z, one prefix at a time (the QR of a prefix is the prefix of the QR).
        let sz = Mat::from_fn(z.nrows(), z.ncols(), |i, j| w[i].sqrt() * z[(i, j)]);
        let q = sz.qr().compute_thin_Q();
        // 800 screens: one mode's variance then has a standard error of 5% (with 400 screens and
        // another seed the astigmatism's scatter put J = 5 at 11.5%).
        let screens = screens_on_pupil(&pupil, VonKarman::new(r0, 1e6).unwrap(), 800, 7).unwrap();
        let area: f64 = w.iter().sum();
        let mut residual = [0.0; 21];
        for s in &screens {
            let sw: Vec<f64> = s.iter().zip(w).map(|(v, w)| v * w.sqrt()).collect();
            let mut left = sw.iter().map(|v| v * v).sum::<f64>();
            for (j, r) in residual.iter_mut().enumerate() {
                let c: f64 = q.col(j).iter().zip(&sw).map(|(a, b)| a * b).sum();
                left -= c * c;
                *r += left / area / screens.len() as f64;
            }
        }
        let scale = (d / r0).powf(5.0 / 3.0);
        let mut worst = 0.0f64;
        for (j, (&got, &noll)) in residual.iter().zip(&NOLL).enumerate() {
            let ratio = got / (noll * scale);
            eprintln!(
                "J = {:2}: residual {got:8.3} rad², Noll {:8.3}, ratio {ratio:.3}",
                j + 1,
                noll * scale
            );
            worst = worst.max((ratio - 1.0).abs());
        }
        assert!(worst < 0.10, "worst ratio error {worst}");
    }

    /// Structure functions along (column lags) and across (row lags) and the mean square, for the
    /// columns [start, start + count) of a long run of an infinite screen.
    struct BlockStats {
        along: Vec<f64>,
        across: Vec<f64>,
        mean_square: f64,
    }

    fn run_infinite(
        width: usize,
        stencil: Stencil,
        turbulence: VonKarman,
        pixel_scale: f64,
        blocks: &[(usize, usize)],
        lags: &[usize],
        seed: u64,
    ) -> Vec<BlockStats> {
        let max_lag = *lags.iter().max().unwrap();
        let mut screen = InfiniteScreen::new(
            width,
            max_lag + stencil.near_columns + 1,
            stencil,
            pixel_scale,
            turbulence,
            ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap();
        // Block starts count from the first column with `max_lag` kept columns before it.
        let origin = screen.oldest() + max_lag;
        let end = blocks.iter().map(|b| b.0 + b.1).max().unwrap();
        let mut stats: Vec<BlockStats> = blocks
            .iter()
            .map(|_| BlockStats {
                along: vec![0.0; lags.len()],
                across: vec![0.0; lags.len()],
                mean_square: 0.0,
            })
            .collect();
        for i in 0..end {
            let c = origin + i;
            screen.extend_to(c);
            for (st, &(start, count)) in stats.iter_mut().zip(blocks) {
                if i < start || i >= start + count {
                    continue;
                }
                let x = screen.column(c).unwrap();
                st.mean_square += x.iter().map(|v| v * v).sum::<f64>() / (width * count) as f64;
                for (k, &lag) in lags.iter().enumerate() {
                    let y = screen.column(c - lag).unwrap();
                    st.along[k] += x.iter().zip(y).map(|(a, b)| (a - b) * (a - b)).sum::<f64>()
                        / (width * count) as f64;
                    if lag < width {
                        st.across[k] += x[lag..]
                            .iter()
                            .zip(x)
                            .map(|(a, b)| (a - b) * (a - b))
                            .sum::<f64>()
                            / ((width - lag) * count) as f64;
                    }
                }
            }
        }
        stats
    }

    /// Issue 4: an infinite screen's statistics do not drift over 10⁵ columns. In ten blocks of
    /// 10⁴ columns the structure functions along and across the strip (0.05 … 0.4 m) stay within
    /// 15% of von Kármán in every block and within 3% over all blocks, the first and second halves
    /// agree within 8%, and the mean square stays near B(0) (it would grow if the recursion were
    /// unstable). Block-to-block scatter is physical: each block is only 25 outer scales long.
    #[test]
    fn infinite_screen_statistics_do_not_drift() {
        let (w, p) = (16, 0.05);
        let turbulence = VonKarman::new(0.1, 20.0).unwrap();
        let lags = [1, 2, 4, 8];
        let blocks: Vec<(usize, usize)> = (0..10).map(|b| (100 + b * 10_000, 10_000)).collect();
        let stats = run_infinite(w, Stencil::default(), turbulence, p, &blocks, &lags, 2006);
        let ratio = |d: f64, lag: usize| d / turbulence.structure_function(lag as f64 * p);
        for (b, st) in stats.iter().enumerate() {
            for (k, &lag) in lags.iter().enumerate() {
                let (al, ac) = (ratio(st.along[k], lag), ratio(st.across[k], lag));
                assert!((al - 1.0).abs() < 0.15, "block {b}, lag {lag}: along {al}");
                assert!((ac - 1.0).abs() < 0.15, "block {b}, lag {lag}: across {ac}");
            }
            let v = st.mean_square / turbulence.variance();
            assert!(
                (0.6..1.4).contains(&v),
                "block {b}: mean square / B(0) = {v}"
            );
        }
        for (k, &lag) in lags.iter().enumerate() {
            for (name, get) in [
                (
                    "along",
                    (|s: &BlockStats, k: usize| s.along[k]) as fn(&BlockStats, usize) -> f64,
                ),
                ("across", |s: &BlockStats, k: usize| s.across[k]),
            ] {
                let mean = |bs: &[BlockStats]| {
                    bs.iter().map(|s| ratio(get(s, k), lag)).sum::<f64>() / bs.len() as f64
                };
                let (all, first, second) = (mean(&stats), mean(&stats[..5]), mean(&stats[5..]));
                eprintln!(
                    "{name} lag {lag}: all {all:.4}, first half {first:.4}, second {second:.4}"
                );
                assert!(
                    (all - 1.0).abs() < 0.03,
                    "{name} lag {lag}: mean ratio {all}"
                );
                assert!(
                    (first / second - 1.0).abs() < 0.08,
                    "{name} lag {lag}: {first} vs {second}"
                );
            }
        }
    }

    fn one_layer(speed: f64, direction: f64) -> [Layer; 1] {
        [Layer {
            fraction: 1.0,
            speed,
            direction,
        }]
    }

    /// Frozen flow: after the wind has carried the screen by one pixel (along x, y, −x or the
    /// diagonal), each point sees what its upwind neighbour saw before.
    #[test]
    fn phase_moves_with_the_wind() {
        let pupil = Pupil::new(24, 1.2, 0.0, None).unwrap();
        let p = pupil.pixel_scale();
        let turbulence = VonKarman::new(0.1, 25.0).unwrap();
        let n = pupil.n_valid();
        for (direction, dx, dy) in [
            (0.0, 1i64, 0i64),
            (PI / 2.0, 0, 1),
            (PI, -1, 0),
            (PI / 4.0, 1, 1),
            (-3.0 * PI / 4.0, -1, -1),
        ] {
            let speed = 7.3;
            let step = p * ((dx * dx + dy * dy) as f64).sqrt() / speed;
            let layers = one_layer(speed, direction);
            let mut atm = Atmosphere::new(turbulence, &layers, &pupil, 11).unwrap();
            let (mut before, mut after) = (vec![0.0; n], vec![0.0; n]);
            let t0 = 0.0123;
            atm.phase_at(t0, &pupil, &mut before).unwrap();
            atm.phase_at(t0 + step, &pupil, &mut after).unwrap();
            let mut compared = 0;
            for iy in 0..24i64 {
                for ix in 0..24i64 {
                    let (jx, jy) = (ix + dx, iy + dy);
                    if !(0..24).contains(&jx) || !(0..24).contains(&jy) {
                        continue;
                    }
                    let from = pupil.point_at(ix as usize, iy as usize);
                    let to = pupil.point_at(jx as usize, jy as usize);
                    if let (Some(a), Some(b)) = (from, to) {
                        assert!(
                            (before[a] - after[b]).abs() < 1e-9 * (1.0 + before[a].abs()),
                            "direction {direction}: {} vs {}",
                            before[a],
                            after[b]
                        );
                        compared += 1;
                    }
                }
            }
            assert!(compared > n / 2);
            // Half a pixel later the phase is between (bilinear), and it has changed.
            atm.phase_at(t0 + step / 2.0, &pupil, &mut after).unwrap();
            assert!(before.iter().zip(&after).any(|(a, b)| (a - b).abs() > 1e-3));
        }
    }

    #[test]
    fn atmosphere_is_deterministic_with_one_stream_per_layer() {
        let pupil = Pupil::new(16, 1.0, 0.2, None).unwrap();
        let turbulence = VonKarman::new(0.15, 30.0).unwrap();
        let layers = [
            Layer {
                fraction: 0.6,
                speed: 5.0,
                direction: 0.0,
            },
            Layer {
                fraction: 0.4,
                speed: 12.0,
                direction: 2.0,
            },
        ];
        let run = |seed: u64| {
            let mut atm = Atmosphere::new(turbulence, &layers, &pupil, seed).unwrap();
            let mut out = vec![0.0; pupil.n_valid()];
            let mut all = Vec::new();
            for k in 0..50 {
                atm.phase_at(k as f64 * 1e-3, &pupil, &mut out).unwrap();
                all.extend_from_slice(&out);
            }
            (all, atm)
        };
        let (a, atm) = run(5);
        let (b, _) = run(5);
        let (c, _) = run(6);
        assert_eq!(a, b);
        assert!(a.iter().zip(&c).any(|(x, y)| x != y));
        // The two layers draw from different streams: their screens are not proportional.
        let (s0, s1) = (atm.screen(0).unwrap(), atm.screen(1).unwrap());
        let (c0, c1) = (
            s0.column(s0.newest()).unwrap(),
            s1.column(s1.newest()).unwrap(),
        );
        let scale = (s0.turbulence().r0() / s1.turbulence().r0()).powf(5.0 / 6.0);
        assert!(c0.iter().zip(c1).any(|(x, y)| (x * scale - y).abs() > 1e-6));
        // Layer r0: Σ r0_i^(−5/3) = r0^(−5/3).
        let sum: f64 = (0..2)
            .map(|i| atm.screen(i).unwrap().turbulence().r0().powf(-5.0 / 3.0))
            .sum();
        assert!(rel(sum, 0.15f64.powf(-5.0 / 3.0)) < 1e-12);
        assert_eq!(atm.layers().count(), 2);
        assert!(atm.screen(2).is_none());
    }

    /// Long runs in oblique winds stay inside the strip (no panic), cost-free in memory.
    #[test]
    fn long_oblique_runs_stay_in_bounds() {
        let pupil = Pupil::new(20, 2.0, 0.0, None).unwrap();
        let turbulence = VonKarman::new(0.1, 20.0).unwrap();
        let layers = [
            Layer {
                fraction: 0.5,
                speed: 37.0,
                direction: 1.1,
            },
            Layer {
                fraction: 0.3,
                speed: 0.0,
                direction: 0.0,
            },
            Layer {
                fraction: 0.2,
                speed: 3.3,
                direction: -2.5,
            },
        ];
        let mut atm = Atmosphere::new(turbulence, &layers, &pupil, 3).unwrap();
        let mut out = vec![0.0; pupil.n_valid()];
        let mut opd = vec![0.0; pupil.n_valid()];
        for k in 0..3000 {
            let t = k as f64 * 7e-4;
            atm.phase_at(t, &pupil, &mut out).unwrap();
            assert!(out.iter().all(|v| v.is_finite()));
        }
        atm.opd_at(2.1, &pupil, &mut opd).unwrap();
        atm.phase_at(2.1, &pupil, &mut out).unwrap();
        assert!(rel(opd[3], out[3] * 500e-9 / (2.0 * PI)) < 1e-12);
        assert!(rel(phase_to_opd(2.0 * PI), 500e-9) < 1e-15);
        let first = atm.screen(0).unwrap();
        assert!(first.newest() > 700 && first.length() < 40);
    }

    #[test]
    fn bad_input_is_an_error_naming_the_parameter() {
        let msg = |e: Error| e.to_string();
        assert!(msg(VonKarman::new(0.0, 30.0).unwrap_err()).contains("r0 = 0"));
        assert!(msg(VonKarman::new(-0.1, 30.0).unwrap_err()).contains("r0 = -0.1"));
        assert!(msg(VonKarman::new(f64::NAN, 30.0).unwrap_err()).contains("r0 = NaN"));
        assert!(msg(VonKarman::new(0.1, 0.0).unwrap_err()).contains("outer scale L0 = 0"));
        assert!(msg(VonKarman::new(0.1, f64::NAN).unwrap_err()).contains("outer scale L0 = NaN"));
        let t = VonKarman::new(0.1, 30.0).unwrap();
        assert!(msg(t.layer(0.0).unwrap_err()).contains("layer fraction = 0"));
        assert!(msg(phase_screen(2, 0.1, 0.1, 30.0, 1).unwrap_err()).contains("screen size = 2"));
        assert!(msg(phase_screen(64, 0.0, 0.1, 30.0, 1).unwrap_err()).contains("pixel scale = 0"));
        assert!(msg(phase_screen(64, 0.1, -1.0, 30.0, 1).unwrap_err()).contains("r0 = -1"));
        let mut g = ScreenGenerator::new(8, 0.1, t).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let e = g
            .next_pair(&mut rng, &mut [0.0; 64], &mut [0.0; 10])
            .unwrap_err();
        assert!(msg(e).contains("second screen"));
        let kol = VonKarman::new(0.1, f64::INFINITY).unwrap();
        let rng = ChaCha8Rng::seed_from_u64(0);
        let e = InfiniteScreen::new(8, 8, Stencil::default(), 0.1, kol, rng.clone()).unwrap_err();
        assert!(msg(e).contains("outer scale L0 = inf"));
        assert!(
            msg(InfiniteScreen::new(8, 2, Stencil::default(), 0.1, t, rng.clone()).unwrap_err())
                .contains("length = 2")
        );
        assert!(
            msg(InfiniteScreen::new(1, 8, Stencil::default(), 0.1, t, rng.clone()).unwrap_err())
                .contains("width = 1")
        );
        assert!(
            msg(InfiniteScreen::new(
                8,
                8,
                Stencil {
                    near_columns: 0,
                    far_points: true
                },
                0.1,
                t,
                rng
            )
            .unwrap_err())
            .contains("stencil columns = 0")
        );

        let pupil = Pupil::new(16, 1.0, 0.0, None).unwrap();
        let layer = |fraction, speed, direction| Layer {
            fraction,
            speed,
            direction,
        };
        let build = |ls: &[Layer]| Atmosphere::new(t, ls, &pupil, 1).map(|_| ()).unwrap_err();
        assert!(msg(build(&[])).contains("layers"));
        assert!(msg(build(&[layer(0.5, 1.0, 0.0)])).contains("layer fractions = sum 0.5"));
        assert!(msg(build(&[layer(1.5, 1.0, 0.0)])).contains("layer 0 fraction = 1.5"));
        assert!(msg(build(&[layer(1.0, -1.0, 0.0)])).contains("layer 0 wind speed = -1"));
        assert!(msg(build(&[layer(1.0, 1.0, f64::NAN)])).contains("layer 0 wind direction = NaN"));
        let kol_err = Atmosphere::new(kol, &[layer(1.0, 1.0, 0.0)], &pupil, 1).unwrap_err();
        assert!(msg(kol_err).contains("outer scale L0 = inf"));

        let mut atm = Atmosphere::new(t, &[layer(1.0, 10.0, 0.0)], &pupil, 1).unwrap();
        let mut out = vec![0.0; pupil.n_valid()];
        assert!(msg(atm.phase_at(-1.0, &pupil, &mut out).unwrap_err()).contains("time = -1"));
        assert!(msg(atm.phase_at(f64::NAN, &pupil, &mut out).unwrap_err()).contains("time = NaN"));
        let e = atm.phase_at(0.0, &pupil, &mut out[1..]).unwrap_err();
        assert!(msg(e).contains("phase on the pupil"));
        let other = Pupil::new(20, 1.0, 0.0, None).unwrap();
        let mut out2 = vec![0.0; other.n_valid()];
        assert!(msg(atm.phase_at(0.0, &other, &mut out2).unwrap_err()).contains("pupil given"));
        // Forwards 10 s (100 m of wind), then back to 0: those columns are gone.
        atm.phase_at(10.0, &pupil, &mut out).unwrap();
        let e = msg(atm.phase_at(0.0, &pupil, &mut out).unwrap_err());
        assert!(
            e.contains("earlier than the screen columns still kept"),
            "{e}"
        );
        // A failed call changes nothing: 10 s again gives the same phase.
        let mut again = vec![0.0; pupil.n_valid()];
        atm.phase_at(10.0, &pupil, &mut again).unwrap();
        assert_eq!(out, again);
    }

    /// Infinite screens through the layered atmosphere, open loop on a 3-m disk: the mean
    /// piston-removed variance over frames a pupil-crossing apart, against the FFT screens and
    /// Noll's 1.0299 (D/r0)^(5/3) (printed; L0 = 10⁴ m here because the covariance needs it finite).
    #[test]
    fn infinite_screens_piston_removed_variance() {
        let (d, r0) = (3.0, 0.1);
        let pupil = Pupil::new(32, d, 0.0, None).unwrap();
        let turbulence = VonKarman::new(r0, 1e4).unwrap();
        let mut atm = Atmosphere::new(turbulence, &one_layer(d, 0.4), &pupil, 77).unwrap();
        let mut out = vec![0.0; pupil.n_valid()];
        let frames = 300;
        let mut sum = 0.0;
        for k in 0..frames {
            atm.phase_at(k as f64, &pupil, &mut out).unwrap();
            sum += pupil.rms_piston_removed(&out).unwrap().powi(2);
        }
        let mean = sum / frames as f64;
        let noll = 1.0299 * (d / r0).powf(5.0 / 3.0);
        eprintln!(
            "infinite screens: piston-removed variance / Noll = {:.4}",
            mean / noll
        );
        assert!(rel(mean, noll) < 0.15, "{mean} vs {noll}");
    }

    /// How the stencil size k shapes the large scales of an infinite screen (W = 64, 2·10⁴
    /// columns, L0 = 20 m, pixel 5 cm), the figures of the module documentation: with the last k
    /// columns alone, D along the strip falls short at lags beyond a quarter of the width (k = 2:
    /// 0.89 of von Kármán at 32 pixels, 0.78 at 63), k = 4 is no better and k = 1 worse; the far
    /// points of the default stencil bring those to 0.95 and 0.92, with D across within 2.5% at
    /// all lags. `cargo test -p wtao --lib stencil_sizes -- --nocapture` prints the ratios.
    #[test]
    fn stencil_sizes_and_large_scales() {
        let (w, p) = (64, 0.05);
        let turbulence = VonKarman::new(0.1, 20.0).unwrap();
        let lags = [1, 4, 16, 32, 63];
        // D along and across the strip at each lag over von Kármán's.
        let ratios = |near_columns: usize, far_points: bool| {
            let stencil = Stencil {
                near_columns,
                far_points,
            };
            let stats = run_infinite(w, stencil, turbulence, p, &[(100, 20_000)], &lags, 7);
            let ratio = |d: &[f64]| -> Vec<f64> {
                lags.iter()
                    .zip(d)
                    .map(|(&l, &d)| d / turbulence.structure_function(l as f64 * p))
                    .collect()
            };
            let (along, across) = (ratio(&stats[0].along), ratio(&stats[0].across));
            eprintln!(
                "k = {near_columns}, far {far_points}: lags {lags:?} along {along:.3?} across {across:.3?}"
            );
            (along, across)
        };
        let (k1, _) = ratios(1, false);
        let (k2, k2_across) = ratios(2, false);
        let (k4, _) = ratios(4, false);
        let (k1_far, _) = ratios(1, true);
        let (default, default_across) = ratios(2, true);
        let (l32, l63) = (3, 4);
        // The last columns alone: low at the largest lags along, and more of them do not help.
        assert!(k2[l32] < 0.93 && k2[l63] < 0.83, "k = 2 along {k2:?}");
        assert!(k4[l63] < 0.85, "k = 4 along {k4:?}");
        assert!(k1[l63] < k2[l63], "k = 1 along {k1:?} against k = 2 {k2:?}");
        // Far points lift the large lags (for k = 1 too) and the default stencil is close to
        // von Kármán along and across at every lag.
        assert!(default[l63] > k2[l63] + 0.08, "{default:?} against {k2:?}");
        assert!(k1_far[l63] > k1[l63], "k = 1 far {k1_far:?} against {k1:?}");
        assert!(
            default[l32] > 0.92 && default[l63] > 0.89,
            "default along {default:?}"
        );
        for (i, (&a, &c)) in default.iter().zip(&default_across).enumerate() {
            assert!(
                (a - 1.0).abs() < 0.1,
                "default along at lag {}: {a}",
                lags[i]
            );
            assert!(
                (c - 1.0).abs() < 0.04,
                "default across at lag {}: {c}",
                lags[i]
            );
        }
        assert!(
            k2_across.iter().all(|c| (c - 1.0).abs() < 0.1),
            "{k2_across:?}"
        );
    }
}
