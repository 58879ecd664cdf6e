//! A diffractive Shack-Hartmann sensor: lenslet spot images on a detector, photon and read noise,
//! and centroiding, giving slopes in the same units and order as the geometric [`ShackHartmann`].
//!
//! **Optics.** Each valid subaperture j of the geometric sensor is a lenslet. Its pupil field is the
//! unit amplitude on the subaperture's illuminated pupil points times the phase of the optical path
//! difference at the sensing wavelength λ,
//!
//! ```text
//! f_ab = exp(i 2π OPD_ab / λ),     a, b = 0 … m−1   (pupil samples at pitch p, x = a p, y = b p),
//! ```
//!
//! and the field in the lenslet's focal plane, as a function of the angle θ = (θ_x, θ_y), is the
//! Fourier sum
//!
//! ```text
//! E(θ) = Σ_ab f_ab exp(−i 2π (a p θ_x + b p θ_y) / λ).
//! ```
//!
//! It is evaluated directly on the detector's angular grid as two small matrix products, the matrix
//! Fourier transform of Soummer et al. (2007, Opt. Express 15, 15935), E = W_y · f · W_xᵀ with
//! W_uk = exp(−i 2π k p θ_u / λ). Unlike a zero-padded FFT, whose sample spacing λ/(L p) is tied to
//! an integer FFT size L, this honours any detector pixel scale exactly, and for the few pupil
//! samples of a subaperture (8×8 on a ShaneAO-like 128-point pupil) it costs fewer operations than
//! the 32² or 64² FFT that would be needed. Moving the origin of x or y only multiplies E(θ) by a
//! phase, so |E|² does not depend on where the subaperture sits: a flat wavefront puts the spot on
//! the lenslet's axis, the centre of its pixel block.
//!
//! **Arithmetic.** The phase 2π OPD/λ is reduced and its sine and cosine taken in f64
//! ([`crate::math`]'s vectorized `sin_cos_into`, within about 1 ulp of libm); the transform runs in
//! f32, eight subapertures at a time, one per SIMD lane (AVX2 + FMA where the CPU has them,
//! detected at run time as in [`crate::simd::Isa`], else the same sums on baseline SSE2;
//! [`DiffractiveShackHartmann::with_isa`] forces one). Because θ_{K−1−u} = −θ_u, the kernel's second
//! half is the conjugate of its first, and each stage forms two outputs from one half-kernel
//! product (half the multiply-adds). |E|² is summed into pixels in f64, so a centrosymmetric field
//! gives a centrosymmetric image to f64 rounding. The images agree with a direct f64 transform
//! (libm phases) within 1.1–1.7·10⁻⁷ of each subaperture's peak pixel, both instruction sets
//! (tested to 2·10⁻⁶; the f32 spot storage alone rounds at 6·10⁻⁸).
//!
//! **Detector.** Each lenslet has an n × n block of detector pixels of angular size s
//! ([`Lenslets::pixel_scale_rad`]), centred on its axis: pixel i spans
//! θ ∈ [(i − n/2) s, (i + 1 − n/2) s). The pixel integral of |E|² is approximated by summing q × q
//! sub-samples at the centres of a grid of spacing h = s/q, where the oversampling q is the smallest
//! integer making h ≤ λ/(4 m p) (half the Nyquist interval λ/(2 m p) of an intensity whose pupil is
//! m p wide; see [`DiffractiveShackHartmann::oversampling`]). Because the pupil is sampled, E(θ) is
//! periodic with period λ/p: the detector field of view n s must not exceed λ/p, or a spot would
//! appear twice (an error at construction).
//!
//! **Flux.** The mean photo-electron count in pixel i of subaperture j is
//!
//! ```text
//! Ī_i = N_ph · (lit_j / pts_j) · (h p / λ)² · Σ_(sub-samples in i) |E|² / lit_j,
//! ```
//!
//! where N_ph is [`Lenslets::photons_per_subaperture`] (a fully illuminated subaperture, per frame,
//! after throughput and quantum efficiency), lit_j / pts_j the subaperture's illuminated fraction
//! (as the geometric sensor counts it), and (h p/λ)² Σ|E|² / lit_j the fraction of the lenslet's
//! light that lands in the pixel (by Parseval, ∫ |E|² over one period (λ/p)² is (λ/p)² lit_j). Light
//! falling outside the pixel block is lost, as at a field stop. With noise, each pixel reads
//!
//! ```text
//! I_i = Poisson(Ī_i) + σ_read · N(0, 1)        (photo-electrons; no bias, no quantisation),
//! ```
//!
//! subaperture j from its own stream: each noisy frame takes one `u64` seed from the caller's RNG,
//! and subaperture j reads ChaCha8 stream j of that seed (`ChaCha8Rng::seed_from_u64(seed)`,
//! `set_stream(j)`), so the same seed gives the same frames whatever the number of threads. The
//! subaperture's image is read out at once (`poisson`'s `PoissonSampler::read_out`): its uniforms
//! in one fill of the stream, exact Poisson variates by an inversion run eight pixels together
//! below a mean of 32 and Hörmann's PTRS above, and the read noise's normals by Box–Muller.
//! (Before 2026-12-17 the variates came straight from the caller's RNG in subaperture order, by
//! rand_distr's samplers; on 2026-12-17 pixel by pixel from each subaperture's stream, inversion
//! below 10 and ziggurat normals; since 2026-12-18 as above: the same law, each time another
//! sequence.)
//!
//! **Centroid.** With pixel coordinates x_i = i + 1/2 − n/2 (so the axis is at 0), the
//! [`Centroid`] estimates are
//!
//! ```text
//! centre of gravity:  c = Σ x_i I_i / Σ I_i
//! thresholded:        c = Σ x_i (I_i − T)₊ / Σ (I_i − T)₊,    T = fraction · max_i I_i
//! weighted:           c = Σ x_i w_i I_i / Σ w_i I_i,          w_i = exp(−4 ln 2 r_i² / FWHM²)
//! ```
//!
//! (r_i the distance of pixel i from the axis, in pixels; the weight is fixed on the axis). A frame
//! whose denominator is not positive gives zero slopes.
//!
//! **Calibration.** The slopes are (s_x, s_y) = M_j (c_x, c_y) with one 2×2 matrix M_j per
//! subaperture (radians per pixel), fitted at construction by least squares to noise-free tilts of
//! ±0.1 … ±0.5 pixels along each axis, M_j = (Σ θ_k c_kᵀ)(Σ c_k c_kᵀ)⁻¹ (see
//! [`DiffractiveShackHartmann::calibration`]): a pure tilt θ then gives slopes ≈ θ for small θ, the
//! regime of a closed loop. For the centre of gravity on a spot that fits its pixel block, M_j is
//! within a few per cent of s·I; the weighted centroid needs gains above 1 (1.24 for a 4-pixel FWHM
//! at Nyquist sampling), and its off-diagonal terms take out the cross-talk that a circular weight
//! gives the asymmetric spots of partial subapertures.
//!
//! **Linear range** (measured in the tests, 8×8 Nyquist pixels s = λ/(2d), a field of ±2 λ/d). A
//! centroid on a finite pixel block saturates, and the centre of gravity of a truncated sinc² spot
//! under-reads as the spot moves (0.931 of the tilt at 0.5 λ/d before calibration): after
//! calibration the slopes follow the tilt within 2% up to ±0.25 λ/d (half a pixel), within 6% up to
//! ±1 λ/d, within 10% up to ±1.5 λ/d, and fall 24% short at ±2 λ/d, the edge of the field. The
//! weighted centroid is within 1% up to ±0.25 λ/d. The thresholded centroid of a diffraction-limited
//! Nyquist spot is markedly non-linear below half a pixel, because the pixels next to the peak sit
//! near the threshold: with fraction 0.1 within 23% of the tilt from 0.05 to 0.25 λ/d, with 0.2
//! within 47%; it suits broad (seeing-limited or undersampled-by-design) spots better.
//!
//! **Units and ordering** are those of [`ShackHartmann`]: slopes are angles of arrival in radians, all
//! x slopes of the valid subapertures, then all y slopes, valid subapertures in row-major order, so the
//! same reconstructor serves both sensors. [`DiffractiveShackHartmann::measure`] allocates nothing;
//! with [`DiffractiveShackHartmann::with_threads`] a frame's subapertures are split over the
//! caller's rayon pool in contiguous runs, each thread with its own scratch.
//!
//! Not modelled: amplitude scintillation, lenslet cross-talk and field stops beyond the pixel block,
//! detector bias, gain and quantisation, sky background, and spot elongation.
//!
//! ```
//! use rand::SeedableRng;
//! use wtao::optics::pupil::Pupil;
//! use wtao::sensing::shack_hartmann::ShackHartmann;
//! use wtao::sensing::diffractive::{Centroid, DiffractiveShackHartmann, Lenslets};
//! let pupil = Pupil::new(32, 3.0, 0.0, None).unwrap();
//! let geometric = ShackHartmann::new(&pupil, 4, 0.5).unwrap();
//! let lambda = 0.7e-6;
//! let d = geometric.subaperture_size();
//! let lenslets = Lenslets {
//!     wavelength_m: lambda,
//!     pixels_per_subaperture: 8,
//!     pixel_scale_rad: lambda / (2.0 * d), // Nyquist pixels
//!     photons_per_subaperture: 1e4,
//!     read_noise_electrons: 1.0,
//!     centroid: Centroid::CenterOfGravity,
//! };
//! let mut wfs = DiffractiveShackHartmann::new(&geometric, &pupil, lenslets).unwrap();
//! // A tilt of 0.1 µrad along x (about a tenth of λ/d = 0.93 µrad).
//! let opd: Vec<f64> = pupil.positions().iter().map(|q| 1e-7 * q[0]).collect();
//! let mut s = vec![0.0; wfs.n_slopes()];
//! wfs.measure_noiseless(&opd, &mut s).unwrap();
//! let n = wfs.n_valid();
//! assert!(s[..n].iter().all(|v| (v - 1e-7).abs() < 0.03 * 1e-7));
//! assert!(s[n..].iter().all(|v| v.abs() < 0.03 * 1e-7));
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
//! wfs.measure(&opd, &mut rng, &mut s).unwrap(); // with photon and read noise
//! ```

use std::f64::consts::{LN_2, TAU};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::poisson::{PoissonSampler, Readout};
use super::shack_hartmann::{ShackHartmann, span};
use crate::config::Check;
use crate::optics::pupil::Pupil;
use crate::simd::{Isa, IsaKind};
use crate::{Error, Result};

/// Largest detector block per lenslet, pixels per side.
pub const MAX_PIXELS_PER_SUBAPERTURE: usize = 64;

/// Largest photon count per subaperture and frame accepted (well inside the Poisson sampler's range).
pub const MAX_PHOTONS_PER_SUBAPERTURE: f64 = 1e15;

/// Detector sub-samples per Nyquist interval λ/(2 m p) of the spot's intensity: h ≤ λ/(4 m p).
const SUBSAMPLES_PER_NYQUIST: f64 = 2.0;

/// Calibration tilts for the slope gains, in detector pixels (each used with both signs).
const CALIBRATION_TILTS_PIXELS: &[f64] = &[0.1, 0.2, 0.3, 0.4, 0.5];

/// How a subaperture's spot image becomes a centroid; see the [module documentation](self).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Centroid {
    /// Plain centre of gravity Σ x I / Σ I over the pixel block.
    CenterOfGravity,
    /// Centre of gravity of (I − T)₊ with T = `fraction` × the frame's peak pixel: pixels below the
    /// threshold count as 0 and the threshold is subtracted from the others (Thomas et al. 2006,
    /// MNRAS 371, 323), which keeps the estimate continuous as a pixel crosses T.
    Thresholded {
        /// Threshold as a fraction of the peak pixel, in [0, 1).
        fraction: f64,
    },
    /// Centre of gravity of w I with a fixed circular Gaussian weight centred on the lenslet axis.
    Weighted {
        /// Full width at half maximum of the weight, in detector pixels (> 0).
        fwhm_pixels: f64,
    },
}

/// The lenslet array's detector and its read-out: wavelength, pixels, flux, noise and centroiding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lenslets {
    /// Sensing wavelength λ in metres (monochromatic).
    pub wavelength_m: f64,
    /// Detector pixels per side of each lenslet's block (n; 2 to [`MAX_PIXELS_PER_SUBAPERTURE`]).
    pub pixels_per_subaperture: usize,
    /// Angular size s of one detector pixel, radians on the sky (s = λ/(2d) is Nyquist sampling).
    pub pixel_scale_rad: f64,
    /// Photo-electrons per frame from a fully illuminated subaperture (after throughput and QE); a
    /// partial subaperture gets its illuminated fraction of it. See [`photons_per_frame`].
    pub photons_per_subaperture: f64,
    /// Gaussian read noise per pixel and frame, electrons RMS (0 for none).
    pub read_noise_electrons: f64,
    /// The centroid estimator.
    pub centroid: Centroid,
}

impl Lenslets {
    /// Signal-to-noise ratio of a fully illuminated subaperture's spot when every one of its n²
    /// pixels enters the centroid (the plain centre of gravity):
    ///
    /// ```text
    /// SNR = N / sqrt(N + n² σ²),      N photo-electrons, σ the read noise in e⁻ RMS,
    /// ```
    ///
    /// infinite for a noise-free sensor. Below a few, the centre of gravity's slopes are mostly
    /// noise; a thresholded or weighted centroid reads fewer pixels and does better.
    pub fn snr(&self) -> f64 {
        if self.photons_per_subaperture >= MAX_PHOTONS_PER_SUBAPERTURE {
            return f64::INFINITY;
        }
        let n = self.photons_per_subaperture;
        let pixels = (self.pixels_per_subaperture * self.pixels_per_subaperture) as f64;
        let variance = n + pixels * self.read_noise_electrons.powi(2);
        if variance > 0.0 {
            n / variance.sqrt()
        } else {
            0.0
        }
    }

    /// Checks every field on its own, naming the first bad one with its value and allowed range.
    /// (Whether the field of view fits the pupil sampling is checked by
    /// [`DiffractiveShackHartmann::new`], which knows the pupil.)
    pub fn validate(&self) -> Result<()> {
        if !(self.wavelength_m.is_finite() && self.wavelength_m > 0.0 && self.wavelength_m <= 1e-4)
        {
            return Err(Error::invalid(
                "lenslets wavelength_m",
                self.wavelength_m,
                "must be finite and in (0, 1e-4] metres",
            ));
        }
        if !(2..=MAX_PIXELS_PER_SUBAPERTURE).contains(&self.pixels_per_subaperture) {
            return Err(Error::invalid(
                "lenslets pixels_per_subaperture",
                self.pixels_per_subaperture,
                format!("must be in [2, {MAX_PIXELS_PER_SUBAPERTURE}]"),
            ));
        }
        if !(self.pixel_scale_rad.is_finite() && self.pixel_scale_rad > 0.0) {
            return Err(Error::invalid(
                "lenslets pixel_scale_rad",
                self.pixel_scale_rad,
                "must be finite and > 0 radians",
            ));
        }
        if !(self.photons_per_subaperture > 0.0
            && self.photons_per_subaperture <= MAX_PHOTONS_PER_SUBAPERTURE)
        {
            return Err(Error::invalid(
                "lenslets photons_per_subaperture",
                self.photons_per_subaperture,
                format!(
                    "must be in (0, {MAX_PHOTONS_PER_SUBAPERTURE:e}] photo-electrons per frame"
                ),
            ));
        }
        if !(self.read_noise_electrons.is_finite() && self.read_noise_electrons >= 0.0) {
            return Err(Error::invalid(
                "lenslets read_noise_electrons",
                self.read_noise_electrons,
                "must be finite and >= 0 electrons RMS",
            ));
        }
        match self.centroid {
            Centroid::CenterOfGravity => {}
            Centroid::Thresholded { fraction } => {
                if !(0.0..1.0).contains(&fraction) {
                    return Err(Error::invalid(
                        "lenslets centroid threshold fraction",
                        fraction,
                        "must be in [0, 1) of the peak pixel",
                    ));
                }
            }
            Centroid::Weighted { fwhm_pixels } => {
                if !(fwhm_pixels.is_finite() && fwhm_pixels > 0.0) {
                    return Err(Error::invalid(
                        "lenslets centroid weight fwhm_pixels",
                        fwhm_pixels,
                        "must be finite and > 0 pixels",
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Johnson–Cousins–Glass photometric bands with the zero points of Bessell, Castelli & Plez (1998,
/// A&A 333, 231, Table A2: effective wavelength and f_λ of a zero-magnitude star).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Band {
    /// U, 0.366 µm.
    U,
    /// B, 0.438 µm.
    B,
    /// V, 0.545 µm.
    V,
    /// R (Cousins), 0.641 µm.
    R,
    /// I (Cousins), 0.798 µm.
    I,
    /// J, 1.22 µm.
    J,
    /// H, 1.63 µm.
    H,
    /// K, 2.19 µm.
    K,
}

/// Planck constant (J s) times the speed of light (m/s), exact in the 2019 SI.
const HC: f64 = 6.626_070_15e-34 * 299_792_458.0;

impl Band {
    /// (effective wavelength in µm, f_λ of magnitude 0 in 10⁻¹¹ erg cm⁻² s⁻¹ Å⁻¹), Bessell,
    /// Castelli & Plez (1998) Table A2.
    fn table(self) -> (f64, f64) {
        match self {
            Band::U => (0.366, 417.5),
            Band::B => (0.438, 632.0),
            Band::V => (0.545, 363.1),
            Band::R => (0.641, 217.7),
            Band::I => (0.798, 112.6),
            Band::J => (1.22, 31.47),
            Band::H => (1.63, 11.38),
            Band::K => (2.19, 3.961),
        }
    }

    /// Effective wavelength λ_eff in metres.
    pub fn effective_wavelength(self) -> f64 {
        self.table().0 * 1e-6
    }

    /// Photon flux density of a magnitude-0 star at λ_eff, photons s⁻¹ m⁻² per metre of bandwidth:
    /// Φ₀ = f_λ λ_eff / (h c), with 1 erg cm⁻² s⁻¹ Å⁻¹ = 10⁷ W m⁻² m⁻¹. For V this is
    /// 9.96·10¹⁰ photons s⁻¹ m⁻² µm⁻¹ (the familiar "1000 photons s⁻¹ cm⁻² Å⁻¹").
    pub fn zero_point(self) -> f64 {
        let (um, f) = self.table();
        f * 1e-11 * 1e7 * (um * 1e-6) / HC
    }
}

/// Photons per frame from a star of `magnitude` in `band`, collected over `bandwidth_m` (metres of
/// wavelength, the sensor's pass band; the flux density is taken constant at the band's λ_eff) on
/// `area_m2` with end-to-end `throughput` (optics × quantum efficiency) in `frame_s` seconds:
///
/// ```text
/// N = Φ₀(band) · 10^(−0.4 m) · Δλ · A · η · T.
/// ```
///
/// With A = d² (one subaperture) this is [`Lenslets::photons_per_subaperture`]. Errors name a
/// non-finite magnitude, a bandwidth, area or frame time that is not finite and > 0, or a throughput
/// outside (0, 1].
///
/// ```
/// use wtao::sensing::diffractive::{Band, photons_per_frame};
/// // A V = 10 star, 0.1 µm band, 1 m², 50% throughput, 1 ms: about 498 photons.
/// let n = photons_per_frame(10.0, Band::V, 0.1e-6, 1.0, 0.5, 1e-3).unwrap();
/// assert!((n - 498.1).abs() < 0.5);
/// ```
pub fn photons_per_frame(
    magnitude: f64,
    band: Band,
    bandwidth_m: f64,
    area_m2: f64,
    throughput: f64,
    frame_s: f64,
) -> Result<f64> {
    if !magnitude.is_finite() {
        return Err(Error::invalid(
            "guide star magnitude",
            magnitude,
            "must be finite",
        ));
    }
    for (name, v, unit) in [
        ("bandwidth", bandwidth_m, "metres"),
        ("collecting area", area_m2, "m²"),
        ("frame time", frame_s, "seconds"),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Error::invalid(
                name,
                v,
                format!("must be finite and > 0 {unit}"),
            ));
        }
    }
    if !(throughput > 0.0 && throughput <= 1.0) {
        return Err(Error::invalid(
            "throughput",
            throughput,
            "must be in (0, 1]",
        ));
    }
    Ok(band.zero_point()
        * 10f64.powf(-0.4 * magnitude)
        * bandwidth_m
        * area_m2
        * throughput
        * frame_s)
}

/// A Shack-Hartmann sensor that forms, reads and centroids lenslet spot images; see the
/// [module documentation](self).
#[derive(Debug, Clone)]
pub struct DiffractiveShackHartmann {
    lenslets: Lenslets,
    n_points: usize,
    /// Per valid subaperture: side lengths (mx, my).
    sides: Vec<[usize; 2]>,
    /// Per valid subaperture: the 2×2 matrix M_j (rad per pixel) with slopes = M_j · centroid.
    calibration: Vec<[[f64; 2]; 2]>,
    /// What every worker reads: geometry, kernel, batches, the Poisson sampler, the centroider.
    optics: Optics,
    /// With several threads four per thread (one alone), each with its own scratch and a
    /// contiguous run of batches.
    workers: Vec<Worker>,
    threads: usize,
    /// The last frame's images, n_valid × n × n, photo-electrons, slope order, row-major (y outer).
    spots: Vec<f32>,
    /// The last frame's centroids (pixels), per valid subaperture.
    centroids: Vec<[f64; 2]>,
}

/// The read-only part of a frame, shared by the workers.
#[derive(Debug, Clone)]
struct Optics {
    isa: Isa,
    /// Detector pixels per side (n) and sub-samples per pixel per side (q).
    n_pix: usize,
    q: usize,
    /// Largest subaperture side in pupil points (m): every batch is padded to m × m.
    m_max: usize,
    /// 2π p h / λ: the kernel's phase is −`phase_step` · k · (u + ½ − K/2) for pupil offset k and
    /// sub-sample u of K = n q. (Read again only by the tests' f64 reference.)
    #[cfg_attr(not(test), allow(dead_code))]
    phase_step: f64,
    /// Half the kernel (θ_u < 0 and, for odd K, θ = 0), transposed: W[u·m + k] =
    /// exp(−i 2π k p θ_u / λ) for u < ⌈K/2⌉, k < m, in f32. θ_{K−1−u} = −θ_u, so the other half is
    /// its complex conjugate.
    w_re: Vec<f32>,
    w_im: Vec<f32>,
    /// 2π/λ.
    wavenumber: f64,
    /// Groups of up to [`LANES`] consecutive valid subapertures, one per SIMD lane.
    batches: Vec<Batch>,
    read_noise: f64,
    sampler: PoissonSampler,
    centroider: Centroider,
}

/// Up to [`LANES`] consecutive valid subapertures imaged together, one per lane.
#[derive(Debug, Clone)]
struct Batch {
    /// The first subaperture (slope order) and how many lanes are used.
    first: usize,
    lanes: usize,
    /// [(b·m + a)·LANES + lane]: pupil point of local sample (a, b) of the lane's subaperture (0
    /// where dark, outside a smaller subaperture, or in an unused lane), and whether it is lit
    /// (1 or 0: the field's amplitude).
    points: Vec<u32>,
    lit: Vec<f32>,
    /// Per lane: mean photo-electrons per unit of |E|² in one sub-sample (0 in unused lanes).
    photon_scale: [f64; LANES],
}

/// One thread's share of a frame: its batches and its scratch, sized at construction.
#[derive(Debug, Clone)]
struct Worker {
    batches: std::ops::Range<usize>,
    /// m² × LANES phases and their sines and cosines, in `Batch::points` order.
    phase: Vec<f64>,
    sin: Vec<f64>,
    cos: Vec<f64>,
    /// The pupil field f[b·m + a], per lane.
    field_re: Vec<V8>,
    field_im: Vec<V8>,
    /// G = f · Wᵀ, m × K, per lane.
    g_re: Vec<V8>,
    g_im: Vec<V8>,
    /// Σ |E|² per detector pixel (n²), per lane, in f64 so that a centrosymmetric image stays so.
    image: Vec<[f64; LANES]>,
    /// One subaperture's image, n × n, photo-electrons, and the read-out's scratch.
    pixels: Vec<f64>,
    readout: Readout,
}

/// Subapertures per batch: the f32 lanes of one AVX2 register.
const LANES: usize = 8;

/// Eight f32 lanes, one per subaperture of a batch; the arithmetic is written lane by lane and
/// compiled to one AVX2 (or two SSE2) instructions per operation.
#[derive(Debug, Clone, Copy, Default)]
#[repr(C, align(32))]
struct V8([f32; LANES]);

impl V8 {
    /// self + w·x.
    #[inline(always)]
    fn madd<const FMA: bool>(self, w: f32, x: V8) -> V8 {
        let mut o = self;
        for l in 0..LANES {
            o.0[l] = if FMA {
                w.mul_add(x.0[l], self.0[l])
            } else {
                w * x.0[l] + self.0[l]
            };
        }
        o
    }

    #[inline(always)]
    fn add(self, x: V8) -> V8 {
        let mut o = self;
        for l in 0..LANES {
            o.0[l] += x.0[l];
        }
        o
    }

    #[inline(always)]
    fn sub(self, x: V8) -> V8 {
        let mut o = self;
        for l in 0..LANES {
            o.0[l] -= x.0[l];
        }
        o
    }

    /// Adds re² + im² (in f32), widened, to `acc`.
    #[inline(always)]
    fn add_norm_to(re: V8, im: V8, acc: &mut [f64; LANES]) {
        for ((a, &r), &i) in acc.iter_mut().zip(&re.0).zip(&im.0) {
            *a += (r * r + i * i) as f64;
        }
    }
}

impl DiffractiveShackHartmann {
    /// Builds the diffractive sensor on the subapertures of `geometric` (built on `pupil`) with the
    /// detector and read-out of `lenslets`, and calibrates its slope gains. It runs on the calling
    /// thread; see [`DiffractiveShackHartmann::with_threads`].
    ///
    /// Errors: any bad [`Lenslets`] field (see [`Lenslets::validate`]); a `geometric` sensor built on
    /// another pupil (its point count); a field of view n·s larger than the λ/p period of the sampled
    /// pupil's spot pattern; a centroid that does not respond to a tilt (e.g. a threshold so high that
    /// one pixel is left).
    pub fn new(
        geometric: &ShackHartmann,
        pupil: &Pupil,
        lenslets: Lenslets,
    ) -> Result<DiffractiveShackHartmann> {
        lenslets.validate()?;
        if geometric.n_points() != pupil.n_valid() {
            return Err(Error::shape(
                "geometric sensor's pupil points against the pupil",
                pupil.n_valid(),
                geometric.n_points(),
            ));
        }
        if pupil.n_valid() >= u32::MAX as usize {
            return Err(Error::invalid(
                "pupil points",
                pupil.n_valid(),
                "must be below 2³² − 1 for the diffractive sensor",
            ));
        }
        let n = pupil.grid_size();
        let n_sub = geometric.n_sub();
        let p = pupil.pixel_scale();
        let lambda = lenslets.wavelength_m;
        let s = lenslets.pixel_scale_rad;
        let n_pix = lenslets.pixels_per_subaperture;
        let period = lambda / p;
        if n_pix as f64 * s > period * (1.0 + 1e-12) {
            return Err(Error::invalid(
                "lenslets pixels_per_subaperture × pixel_scale_rad",
                format!("{n_pix} × {s:e} = {:e} rad", n_pix as f64 * s),
                format!(
                    "the field of view must be <= λ/p = {period:e} rad, the period of the spot \
                     pattern of a pupil sampled at p = {p:e} m (use fewer or smaller pixels, or a \
                     finer pupil grid)"
                ),
            ));
        }

        let mut sides = Vec::with_capacity(geometric.n_valid());
        let mut starts = Vec::with_capacity(geometric.n_valid());
        let mut points = Vec::new();
        let mut m_max = 0;
        for &j in geometric.valid_subapertures() {
            let (xs, ys) = (span(j % n_sub, n_sub, n), span(j / n_sub, n_sub, n));
            sides.push([xs.len(), ys.len()]);
            starts.push(points.len());
            m_max = m_max.max(xs.len()).max(ys.len());
            for iy in ys {
                for ix in xs.clone() {
                    points.push(pupil.point_at(ix, iy).unwrap_or(usize::MAX));
                }
            }
        }

        // Sub-sample spacing h = s/q <= λ/(SUBSAMPLES_PER_NYQUIST · 2 m_max p).
        let nyquist = lambda / (2.0 * m_max as f64 * p);
        let q = ((s * SUBSAMPLES_PER_NYQUIST / nyquist) * (1.0 - 1e-12))
            .ceil()
            .max(1.0) as usize;
        let h = s / q as f64;
        let k_len = n_pix * q;
        let half = k_len.div_ceil(2);
        let phase_step = TAU * p * h / lambda;
        let mut w_re = vec![0.0; half * m_max];
        let mut w_im = vec![0.0; half * m_max];
        for u in 0..half {
            for k in 0..m_max {
                let arg = -phase_step * k as f64 * (u as f64 + 0.5 - k_len as f64 / 2.0);
                w_re[u * m_max + k] = arg.cos() as f32;
                w_im[u * m_max + k] = arg.sin() as f32;
            }
        }
        let scale = lenslets.photons_per_subaperture * (h * p / lambda).powi(2);
        let photon_scale: Vec<f64> = sides
            .iter()
            .map(|&[mx, my]| scale / (mx * my) as f64)
            .collect();
        let n_valid = sides.len();
        let batches = (0..n_valid.div_ceil(LANES))
            .map(|i| {
                let first = i * LANES;
                let lanes = LANES.min(n_valid - first);
                let mut pts = vec![0; m_max * m_max * LANES];
                let mut lit = vec![0.0; m_max * m_max * LANES];
                let mut ps = [0.0; LANES];
                for l in 0..lanes {
                    let j = first + l;
                    let [mx, my] = sides[j];
                    ps[l] = photon_scale[j];
                    for b in 0..my {
                        for a in 0..mx {
                            let k = points[starts[j] + b * mx + a];
                            if k != usize::MAX {
                                pts[(b * m_max + a) * LANES + l] = k as u32;
                                lit[(b * m_max + a) * LANES + l] = 1.0;
                            }
                        }
                    }
                }
                Batch {
                    first,
                    lanes,
                    points: pts,
                    lit,
                    photon_scale: ps,
                }
            })
            .collect();

        let optics = Optics {
            isa: Isa::detect(),
            n_pix,
            q,
            m_max,
            phase_step,
            w_re,
            w_im,
            wavenumber: TAU / lambda,
            batches,
            read_noise: lenslets.read_noise_electrons,
            sampler: PoissonSampler::new(),
            centroider: Centroider::new(n_pix, lenslets.centroid),
        };
        let mut wfs = DiffractiveShackHartmann {
            lenslets,
            n_points: pupil.n_valid(),
            sides,
            calibration: vec![[[s, 0.0], [0.0, s]]; n_valid],
            workers: Vec::new(),
            threads: 1,
            optics,
            spots: vec![0.0; n_valid * n_pix * n_pix],
            centroids: vec![[0.0; 2]; n_valid],
        };
        wfs.set_workers(1);
        wfs.calibrate(pupil, geometric)?;
        Ok(wfs)
    }

    /// The sensor forming its images on up to `threads` threads of the caller's rayon pool (0 or 1:
    /// the calling thread), in contiguous runs of subapertures. The frames, noise included, are
    /// the same bit for bit for any thread count.
    pub fn with_threads(mut self, threads: usize) -> DiffractiveShackHartmann {
        self.set_workers(threads.max(1));
        self
    }

    /// The sensor with its image kernel and sines compiled for `isa` instead of the best this CPU
    /// has ([`Isa::detect`]); an error if the CPU lacks it. `Isa::BASELINE` (SSE2, no fused
    /// multiply-add) always works; AVX-512 runs the AVX2 code. The images of two instruction sets
    /// differ by f32 rounding (a few 1e-7 of the peak).
    pub fn with_isa(mut self, isa: Isa) -> Result<DiffractiveShackHartmann> {
        self.optics.isa = isa;
        Ok(self)
    }

    /// The instruction set the images are formed with.
    pub fn isa(&self) -> Isa {
        self.optics.isa
    }

    /// Threads a frame is split over (1: the calling thread), as given to
    /// [`DiffractiveShackHartmann::with_threads`].
    pub fn threads(&self) -> usize {
        self.threads
    }

    fn set_workers(&mut self, threads: usize) {
        let o = &self.optics;
        let n_batches = o.batches.len();
        // With several threads, four runs of batches per thread, so that a thread that wakes late
        // (rayon's sleeping workers, a loaded machine) still finds work to steal.
        self.threads = threads;
        let groups = if threads > 1 { 4 * threads } else { 1 };
        let groups = groups.min(n_batches).max(1);
        let per = n_batches.div_ceil(groups);
        let (m, k_len) = (o.m_max, o.n_pix * o.q);
        self.workers = (0..n_batches.div_ceil(per))
            .map(|g| Worker {
                batches: g * per..((g + 1) * per).min(n_batches),
                phase: vec![0.0; m * m * LANES],
                sin: vec![0.0; m * m * LANES],
                cos: vec![0.0; m * m * LANES],
                field_re: vec![V8::default(); m * m],
                field_im: vec![V8::default(); m * m],
                g_re: vec![V8::default(); m * k_len],
                g_im: vec![V8::default(); m * k_len],
                image: vec![[0.0; LANES]; o.n_pix * o.n_pix],
                pixels: vec![0.0; o.n_pix * o.n_pix],
                readout: Readout::default(),
            })
            .collect();
    }

    /// Sets each subaperture's 2×2 calibration M_j by least squares over noise-free tilts: for tilt
    /// vectors a_k = (±0.1 … ±0.5, 0) and (0, ±0.1 … ±0.5) pixels with centroids c_k (pixels),
    /// M_j = s (Σ a_k c_kᵀ)(Σ c_k c_kᵀ)⁻¹ radians per centroid pixel. The off-diagonal terms take out
    /// the cross-talk of asymmetric (partial-subaperture) spots, which the weighted centroid has.
    fn calibrate(&mut self, pupil: &Pupil, geometric: &ShackHartmann) -> Result<()> {
        let s = self.lenslets.pixel_scale_rad;
        let n = self.n_valid();
        // Per subaperture: Σ a cᵀ, Σ c cᵀ, and per axis the smallest own-axis c/a.
        let mut ac = vec![[[0.0; 2]; 2]; n];
        let mut cc = vec![[[0.0; 2]; 2]; n];
        let mut worst = vec![[f64::INFINITY; 2]; n];
        let mut c = vec![0.0; 2 * n];
        self.calibration.fill([[1.0, 0.0], [0.0, 1.0]]); // centroids in pixels
        for axis in 0..2 {
            for &a in CALIBRATION_TILTS_PIXELS {
                for a in [a, -a] {
                    let tilt: Vec<f64> =
                        pupil.positions().iter().map(|r| a * s * r[axis]).collect();
                    self.run(&tilt, None, &mut c);
                    for j in 0..n {
                        let cj = [c[j], c[n + j]];
                        for r in 0..2 {
                            ac[j][axis][r] += a * cj[r];
                            for (q, &cq) in cj.iter().enumerate() {
                                cc[j][r][q] += cj[r] * cq;
                            }
                        }
                        worst[j][axis] = worst[j][axis].min(cj[axis] / a);
                    }
                }
            }
        }
        for j in 0..n {
            let [[a, b], [_, d]] = cc[j];
            let det = a * d - b * b;
            for (axis, &w) in worst[j].iter().enumerate() {
                // Every calibration tilt must move the centroid its way by at least 5% of itself.
                if !(w.is_finite() && w > 0.05 && det > 1e-12 * (a * d)) {
                    return Err(Error::invalid(
                        "lenslets centroid",
                        format!("{:?}", self.lenslets.centroid),
                        format!(
                            "must respond to a tilt: on subaperture {} ({} axis) a tilt of up to \
                             ±{} pixels moves the centroid by as little as {w:.3} of it (lower the \
                             threshold or widen the weight)",
                            geometric.valid_subapertures()[j],
                            ["x", "y"][axis],
                            CALIBRATION_TILTS_PIXELS[CALIBRATION_TILTS_PIXELS.len() - 1]
                        ),
                    ));
                }
            }
            let inv = [[d / det, -b / det], [-b / det, a / det]];
            // ac[j][axis][r] = Σ a_axis c_r, i.e. (Σ a cᵀ)[axis][r].
            let mut m = [[0.0; 2]; 2];
            for (row, out) in m.iter_mut().enumerate() {
                for (col, o) in out.iter_mut().enumerate() {
                    *o = s * (ac[j][row][0] * inv[0][col] + ac[j][row][1] * inv[1][col]);
                }
            }
            self.calibration[j] = m;
        }
        Ok(())
    }

    /// Number of valid subapertures (as the geometric sensor's).
    pub fn n_valid(&self) -> usize {
        self.sides.len()
    }

    /// Length of the slope vector: 2 × [`DiffractiveShackHartmann::n_valid`].
    pub fn n_slopes(&self) -> usize {
        2 * self.sides.len()
    }

    /// Number of pupil points the sensor reads (the length of an OPD vector).
    pub fn n_points(&self) -> usize {
        self.n_points
    }

    /// The detector and read-out parameters the sensor was built with.
    pub fn lenslets(&self) -> &Lenslets {
        &self.lenslets
    }

    /// Sub-samples q per detector pixel per side used to integrate the intensity over a pixel.
    pub fn oversampling(&self) -> usize {
        self.optics.q
    }

    /// The calibration of each valid subaperture, in slope order: the 2×2 matrix M_j in radians
    /// per centroid pixel with (s_x, s_y) = M_j (c_x, c_y); M_j / s is the identity for an ideal
    /// centroid.
    pub fn calibration(&self) -> &[[[f64; 2]; 2]] {
        &self.calibration
    }

    /// The last frame's detector images: n_valid blocks of n × n pixels (n =
    /// [`Lenslets::pixels_per_subaperture`]) in photo-electrons, in slope order, each row-major with
    /// y outer and x inner; pixel (0, 0) is at the most negative θ_x and θ_y.
    pub fn spots(&self) -> &[f32] {
        &self.spots
    }

    /// Forms, reads out (photon and read noise) and centroids one frame of `opd_m` (metres of
    /// optical path on the valid pupil points, as for [`ShackHartmann::measure`]), writing slopes in
    /// radians into `slopes`, without allocating. The noise takes one `u64` from `rng` per frame
    /// (see the [module documentation](self)). Errors if a length is wrong.
    pub fn measure<R: Rng + ?Sized>(
        &mut self,
        opd_m: &[f64],
        rng: &mut R,
        slopes: &mut [f64],
    ) -> Result<()> {
        self.check(opd_m, slopes)?;
        let seed = rng.next_u64();
        self.run(opd_m, Some(seed), slopes);
        Ok(())
    }

    /// As [`DiffractiveShackHartmann::measure`] with neither photon nor read noise: the mean images.
    pub fn measure_noiseless(&mut self, opd_m: &[f64], slopes: &mut [f64]) -> Result<()> {
        self.check(opd_m, slopes)?;
        self.run(opd_m, None, slopes);
        Ok(())
    }

    fn check(&self, opd_m: &[f64], slopes: &[f64]) -> Result<()> {
        if opd_m.len() != self.n_points {
            return Err(Error::shape(
                "diffractive sensor OPD input",
                self.n_points,
                opd_m.len(),
            ));
        }
        if slopes.len() != self.n_slopes() {
            return Err(Error::shape(
                "diffractive sensor slope output",
                self.n_slopes(),
                slopes.len(),
            ));
        }
        Ok(())
    }

    /// The frame: per batch of subapertures, images, optional noise (from the frame's `seed`),
    /// centroids; then the calibration. Lengths are checked.
    fn run(&mut self, opd: &[f64], seed: Option<u64>, slopes: &mut [f64]) {
        let n_valid = self.n_valid();
        let optics = &self.optics;
        let np2 = optics.n_pix * optics.n_pix;
        match self.workers.as_mut_slice() {
            [w] => w.run(optics, opd, seed, &mut self.spots, &mut self.centroids),
            workers => {
                use rayon::prelude::*;
                // Every worker but the last has the same number of full batches.
                let per = (workers[0].batches.len() * LANES).max(1);
                workers
                    .par_iter_mut()
                    .zip(self.spots.par_chunks_mut(per * np2))
                    .zip(self.centroids.par_chunks_mut(per))
                    .for_each(|((w, spots), centroids)| w.run(optics, opd, seed, spots, centroids));
            }
        }
        for (j, (&[cx, cy], m)) in self.centroids.iter().zip(&self.calibration).enumerate() {
            slopes[j] = m[0][0] * cx + m[0][1] * cy;
            slopes[n_valid + j] = m[1][0] * cx + m[1][1] * cy;
        }
    }
}

impl Worker {
    /// This worker's batches: images into `spots` and centroids into `centroids`, both starting
    /// at its first subaperture.
    fn run(
        &mut self,
        o: &Optics,
        opd: &[f64],
        seed: Option<u64>,
        spots: &mut [f32],
        centroids: &mut [[f64; 2]],
    ) {
        let np2 = o.n_pix * o.n_pix;
        let first = self.batches.start * LANES;
        for batch in &o.batches[self.batches.clone()] {
            self.form_images(o, batch, opd);
            for l in 0..batch.lanes {
                let j = batch.first + l;
                let scale = batch.photon_scale[l];
                for (v, acc) in self.pixels.iter_mut().zip(&self.image) {
                    *v = scale * acc[l];
                }
                if let Some(seed) = seed {
                    // Subaperture j's own stream: the same noise whatever the thread split.
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    rng.set_stream(j as u64);
                    o.sampler.read_out(
                        o.isa,
                        &mut self.pixels,
                        &mut self.readout,
                        o.read_noise,
                        &mut rng,
                    );
                }
                let k = j - first;
                for (s, &v) in spots[k * np2..(k + 1) * np2].iter_mut().zip(&self.pixels) {
                    *s = v as f32;
                }
                centroids[k] = o.centroider.centroid(&self.pixels).unwrap_or([0.0, 0.0]);
            }
        }
    }

    /// The field of `batch` from `opd`, then its images Σ|E|² per pixel (not yet scaled to
    /// photo-electrons) into `self.image`.
    fn form_images(&mut self, o: &Optics, batch: &Batch, opd: &[f64]) {
        for (ph, &k) in self.phase.iter_mut().zip(&batch.points) {
            *ph = o.wavenumber * opd[k as usize];
        }
        crate::math::sin_cos_into_isa(o.isa, &self.phase, &mut self.sin, &mut self.cos);
        for (i, (fr, fi)) in self
            .field_re
            .iter_mut()
            .zip(self.field_im.iter_mut())
            .enumerate()
        {
            let r = i * LANES..(i + 1) * LANES;
            for (((r, im), &c), (&s, &lit)) in
                fr.0.iter_mut()
                    .zip(fi.0.iter_mut())
                    .zip(&self.cos[r.clone()])
                    .zip(self.sin[r.clone()].iter().zip(&batch.lit[r]))
            {
                *r = c as f32 * lit;
                *im = s as f32 * lit;
            }
        }
        let k = Kernel {
            m: o.m_max,
            k_len: o.n_pix * o.q,
            n_pix: o.n_pix,
            q: o.q,
            w_re: &o.w_re,
            w_im: &o.w_im,
        };
        let s = &mut *self;
        match o.isa.kind() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `Isa` of this kind exists only where detection found AVX2
            // and FMA (`crate::simd`).
            IsaKind::Avx2 | IsaKind::Avx512 => unsafe {
                mft_avx2(
                    &k,
                    &s.field_re,
                    &s.field_im,
                    &mut s.g_re,
                    &mut s.g_im,
                    &mut s.image,
                )
            },
            _ => mft::<false>(
                &k,
                &s.field_re,
                &s.field_im,
                &mut s.g_re,
                &mut s.g_im,
                &mut s.image,
            ),
        }
    }
}

/// The matrix Fourier transform's sizes and half kernel (see [`Optics::w_re`]).
struct Kernel<'a> {
    m: usize,
    k_len: usize,
    n_pix: usize,
    q: usize,
    w_re: &'a [f32],
    w_im: &'a [f32],
}

/// Sub-samples per block of the transform's inner loops (8 independent accumulators).
const UB: usize = 2;

/// A batch's lenslet images, lane by lane: E = W_y · f · W_xᵀ in two stages, each using
/// W_{K−1−u} = conj(W_u) to form two outputs from one half-kernel product, then Σ|E|² per pixel.
///
/// Stage 1, G[b][u] = Σ_a f[b][a] W[u][a]: with P = Σ fr wr, Q = Σ fi wi, R = Σ fr wi,
/// S = Σ fi wr, G[b][u] = (P − Q, R + S) and G[b][K−1−u] = (P + Q, S − R).
/// Stage 2, E[v][u] = Σ_b W[v][b] G[b][u]: with A = Σ wr Gr, B = Σ wi Gi, C = Σ wr Gi,
/// D = Σ wi Gr, E[v][u] = (A − B, C + D) and E[K−1−v][u] = (A + B, C − D).
#[inline(always)]
fn mft<const FMA: bool>(
    k: &Kernel<'_>,
    field_re: &[V8],
    field_im: &[V8],
    g_re: &mut [V8],
    g_im: &mut [V8],
    image: &mut [[f64; LANES]],
) {
    let (m, kl, q, n) = (k.m, k.k_len, k.q, k.n_pix);
    let half = kl.div_ceil(2);
    let z = V8::default();
    for b in 0..m {
        let (fr, fi) = (&field_re[b * m..(b + 1) * m], &field_im[b * m..(b + 1) * m]);
        let mut u0 = 0;
        while u0 < half {
            let nb = UB.min(half - u0);
            let (mut p, mut qq, mut r, mut s) = ([z; UB], [z; UB], [z; UB], [z; UB]);
            for a in 0..m {
                for i in 0..UB {
                    let u = (u0 + i).min(half - 1);
                    let (wr, wi) = (k.w_re[u * m + a], k.w_im[u * m + a]);
                    p[i] = p[i].madd::<FMA>(wr, fr[a]);
                    qq[i] = qq[i].madd::<FMA>(wi, fi[a]);
                    r[i] = r[i].madd::<FMA>(wi, fr[a]);
                    s[i] = s[i].madd::<FMA>(wr, fi[a]);
                }
            }
            for i in 0..nb {
                let u = u0 + i;
                g_re[b * kl + u] = p[i].sub(qq[i]);
                g_im[b * kl + u] = r[i].add(s[i]);
                let u2 = kl - 1 - u;
                if u2 != u {
                    g_re[b * kl + u2] = p[i].add(qq[i]);
                    g_im[b * kl + u2] = s[i].sub(r[i]);
                }
            }
            u0 += UB;
        }
    }
    image.fill([0.0; LANES]);
    for v in 0..half {
        let v2 = kl - 1 - v;
        let (row1, row2) = ((v / q) * n, (v2 / q) * n);
        let (wv_re, wv_im) = (&k.w_re[v * m..(v + 1) * m], &k.w_im[v * m..(v + 1) * m]);
        let mut u0 = 0;
        while u0 < kl {
            let nb = UB.min(kl - u0);
            let (mut a_, mut b_, mut c_, mut d_) = ([z; UB], [z; UB], [z; UB], [z; UB]);
            for b in 0..m {
                let (wr, wi) = (wv_re[b], wv_im[b]);
                for i in 0..UB {
                    let u = (u0 + i).min(kl - 1);
                    let (gr, gi) = (g_re[b * kl + u], g_im[b * kl + u]);
                    a_[i] = a_[i].madd::<FMA>(wr, gr);
                    b_[i] = b_[i].madd::<FMA>(wi, gi);
                    c_[i] = c_[i].madd::<FMA>(wr, gi);
                    d_[i] = d_[i].madd::<FMA>(wi, gr);
                }
            }
            for i in 0..nb {
                let col = (u0 + i) / q;
                V8::add_norm_to(a_[i].sub(b_[i]), c_[i].add(d_[i]), &mut image[row1 + col]);
                if v2 != v {
                    V8::add_norm_to(a_[i].add(b_[i]), c_[i].sub(d_[i]), &mut image[row2 + col]);
                }
            }
            u0 += UB;
        }
    }
}

/// The AVX2 + FMA form of [`mft`]: the same sums in the same order, one `__m256` per [`V8`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn mft_avx2(
    k: &Kernel<'_>,
    field_re: &[V8],
    field_im: &[V8],
    g_re: &mut [V8],
    g_im: &mut [V8],
    image: &mut [[f64; LANES]],
) {
    use std::arch::x86_64::*;
    let (m, kl, q, n) = (k.m, k.k_len, k.q, k.n_pix);
    let half = kl.div_ceil(2);
    assert!(
        field_re.len() >= m * m
            && field_im.len() >= m * m
            && g_re.len() >= m * kl
            && g_im.len() >= m * kl
            && k.w_re.len() >= half * m
            && k.w_im.len() >= half * m
            && image.len() >= n * n
            && (kl - 1) / q < n
    );
    // SAFETY: (every pointer below) the indices stay within the lengths asserted above; V8 is
    // 32-byte aligned; `[f64; 8]` is read and written unaligned.
    unsafe {
        let ld = |v: *const V8| _mm256_load_ps(v as *const f32);
        let st = |v: *mut V8, x: __m256| _mm256_store_ps(v as *mut f32, x);
        let (fr, fi, gr, gi) = (
            field_re.as_ptr(),
            field_im.as_ptr(),
            g_re.as_mut_ptr(),
            g_im.as_mut_ptr(),
        );
        let (wr, wi) = (k.w_re.as_ptr(), k.w_im.as_ptr());
        for b in 0..m {
            let mut u0 = 0;
            while u0 < half {
                let u1 = (u0 + 1).min(half - 1);
                let z = _mm256_setzero_ps();
                let (mut p0, mut q0, mut r0, mut s0) = (z, z, z, z);
                let (mut p1, mut q1, mut r1, mut s1) = (z, z, z, z);
                for a in 0..m {
                    let (xr, xi) = (ld(fr.add(b * m + a)), ld(fi.add(b * m + a)));
                    let (wr0, wi0) = (
                        _mm256_broadcast_ss(&*wr.add(u0 * m + a)),
                        _mm256_broadcast_ss(&*wi.add(u0 * m + a)),
                    );
                    let (wr1, wi1) = (
                        _mm256_broadcast_ss(&*wr.add(u1 * m + a)),
                        _mm256_broadcast_ss(&*wi.add(u1 * m + a)),
                    );
                    p0 = _mm256_fmadd_ps(wr0, xr, p0);
                    q0 = _mm256_fmadd_ps(wi0, xi, q0);
                    r0 = _mm256_fmadd_ps(wi0, xr, r0);
                    s0 = _mm256_fmadd_ps(wr0, xi, s0);
                    p1 = _mm256_fmadd_ps(wr1, xr, p1);
                    q1 = _mm256_fmadd_ps(wi1, xi, q1);
                    r1 = _mm256_fmadd_ps(wi1, xr, r1);
                    s1 = _mm256_fmadd_ps(wr1, xi, s1);
                }
                for (i, (p, qq, r, s)) in [(p0, q0, r0, s0), (p1, q1, r1, s1)]
                    .into_iter()
                    .enumerate()
                    .take(2.min(half - u0))
                {
                    let u = u0 + i;
                    st(gr.add(b * kl + u), _mm256_sub_ps(p, qq));
                    st(gi.add(b * kl + u), _mm256_add_ps(r, s));
                    let u2 = kl - 1 - u;
                    if u2 != u {
                        st(gr.add(b * kl + u2), _mm256_add_ps(p, qq));
                        st(gi.add(b * kl + u2), _mm256_sub_ps(s, r));
                    }
                }
                u0 += 2;
            }
        }
        image.fill([0.0; LANES]);
        let img = image.as_mut_ptr() as *mut f64;
        let add_norm = |pix: usize, re: __m256, im: __m256| {
            let e = _mm256_fmadd_ps(re, re, _mm256_mul_ps(im, im));
            let lo = _mm256_cvtps_pd(_mm256_castps256_ps128(e));
            let hi = _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(e));
            let p = img.add(pix * LANES);
            _mm256_storeu_pd(p, _mm256_add_pd(_mm256_loadu_pd(p), lo));
            _mm256_storeu_pd(p.add(4), _mm256_add_pd(_mm256_loadu_pd(p.add(4)), hi));
        };
        for v in 0..half {
            let v2 = kl - 1 - v;
            let (row1, row2) = ((v / q) * n, (v2 / q) * n);
            let mut u0 = 0;
            while u0 < kl {
                let u1 = (u0 + 1).min(kl - 1);
                let z = _mm256_setzero_ps();
                let (mut a0, mut b0, mut c0, mut d0) = (z, z, z, z);
                let (mut a1, mut b1, mut c1, mut d1) = (z, z, z, z);
                for b in 0..m {
                    let wvr = _mm256_broadcast_ss(&*wr.add(v * m + b));
                    let wvi = _mm256_broadcast_ss(&*wi.add(v * m + b));
                    let (xr0, xi0) = (ld(gr.add(b * kl + u0)), ld(gi.add(b * kl + u0)));
                    let (xr1, xi1) = (ld(gr.add(b * kl + u1)), ld(gi.add(b * kl + u1)));
                    a0 = _mm256_fmadd_ps(wvr, xr0, a0);
                    b0 = _mm256_fmadd_ps(wvi, xi0, b0);
                    c0 = _mm256_fmadd_ps(wvr, xi0, c0);
                    d0 = _mm256_fmadd_ps(wvi, xr0, d0);
                    a1 = _mm256_fmadd_ps(wvr, xr1, a1);
                    b1 = _mm256_fmadd_ps(wvi, xi1, b1);
                    c1 = _mm256_fmadd_ps(wvr, xi1, c1);
                    d1 = _mm256_fmadd_ps(wvi, xr1, d1);
                }
                for (i, (a, bb, c, d)) in [(a0, b0, c0, d0), (a1, b1, c1, d1)]
                    .into_iter()
                    .enumerate()
                    .take(2.min(kl - u0))
                {
                    let col = (u0 + i) / q;
                    add_norm(row1 + col, _mm256_sub_ps(a, bb), _mm256_add_ps(c, d));
                    if v2 != v {
                        add_norm(row2 + col, _mm256_add_ps(a, bb), _mm256_sub_ps(c, d));
                    }
                }
                u0 += 2;
            }
        }
    }
}

/// A subaperture's centroid estimator of [`Centroid`] on an n × n pixel block: the one the
/// diffractive sensor applies, and the one a live loop applies to camera frames
/// ([`crate::live::pixels`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Centroider {
    method: Centroid,
    /// Pixel coordinates from the axis, x_i = i + 1/2 − n/2.
    pixel_x: Vec<f64>,
    /// Weight per pixel (ones unless [`Centroid::Weighted`]), row-major.
    weight: Vec<f64>,
}

impl Centroider {
    /// The estimator `method` on blocks of `n_pix` × `n_pix` pixels.
    pub fn new(n_pix: usize, method: Centroid) -> Centroider {
        let pixel_x: Vec<f64> = (0..n_pix)
            .map(|i| i as f64 + 0.5 - n_pix as f64 / 2.0)
            .collect();
        let weight = match method {
            Centroid::Weighted { fwhm_pixels } => {
                let c = 4.0 * LN_2 / (fwhm_pixels * fwhm_pixels);
                let mut w = Vec::with_capacity(n_pix * n_pix);
                for &y in &pixel_x {
                    for &x in &pixel_x {
                        w.push((-c * (x * x + y * y)).exp());
                    }
                }
                w
            }
            _ => vec![1.0; n_pix * n_pix],
        };
        Centroider {
            method,
            pixel_x,
            weight,
        }
    }

    /// Pixels per side of a block.
    pub fn pixels(&self) -> usize {
        self.pixel_x.len()
    }

    /// The centroid (x, y) in pixels from the axis of an n × n `image` (row-major, y outer), or
    /// `None` when its denominator is not positive.
    pub fn centroid(&self, image: &[f64]) -> Option<[f64; 2]> {
        let n = self.pixel_x.len();
        let threshold = match self.method {
            Centroid::Thresholded { fraction } => {
                let peak = image.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                Some(fraction * peak.max(0.0))
            }
            _ => None,
        };
        let (mut sum, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for (iy, &y) in self.pixel_x.iter().enumerate() {
            for (ix, &x) in self.pixel_x.iter().enumerate() {
                let k = iy * n + ix;
                let v = match threshold {
                    Some(t) => (image[k] - t).max(0.0),
                    None => image[k] * self.weight[k],
                };
                sum += v;
                sx += x * v;
                sy += y * v;
            }
        }
        (sum > 0.0 && sum.is_finite()).then(|| [sx / sum, sy / sum])
    }
}

// ---------------------------------------------------------------------------------------------
// Configuration: `[sensor.lenslets]`
// ---------------------------------------------------------------------------------------------

/// The guide-star magnitudes a run may take.
pub const MAGNITUDE_RANGE: (f64, f64) = (-2.0, 25.0);

/// `[sensor.lenslets]`: the diffractive Shack-Hartmann's camera and guide star.
///
/// In TOML the centroid is `centroid = "cog" | "thresholded" | "weighted"` with, for the last two,
/// `centroid_parameter`: the threshold as a fraction of the peak (default 0.1) or the weighting FWHM
/// in pixels (default 4).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "LensletsToml", into = "LensletsToml")]
pub struct LensletsConfig {
    /// Sensing wavelength, m. Default 0.7e-6 (R band).
    pub wavelength_m: f64,
    /// Detector pixels across a subaperture (2 to 64). Default 8.
    pub pixels_per_subaperture: usize,
    /// Detector pixel on the sky, arcsec. Default: Nyquist for the spot, λ/(2d).
    pub pixel_scale_arcsec: Option<f64>,
    /// Guide-star magnitude in the R band (Bessell zero point). Default: none, noise-free spots.
    pub magnitude: Option<f64>,
    /// Sensor pass band, m. Default 0.3e-6.
    pub bandwidth_m: f64,
    /// End-to-end throughput (optics × quantum efficiency), in (0, 1]. Default 0.3.
    pub throughput: f64,
    /// Read noise, electrons RMS per pixel (≥ 0). Default 3.
    pub read_noise_electrons: f64,
    /// The centroid estimator. Default centre of gravity.
    pub centroid: Centroid,
}

impl Default for LensletsConfig {
    fn default() -> Self {
        LensletsConfig {
            wavelength_m: 0.7e-6,
            pixels_per_subaperture: 8,
            pixel_scale_arcsec: None,
            magnitude: None,
            bandwidth_m: 0.3e-6,
            throughput: 0.3,
            read_noise_electrons: 3.0,
            centroid: Centroid::CenterOfGravity,
        }
    }
}

/// The TOML form of [`LensletsConfig`].
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct LensletsToml {
    #[serde(default = "default_wfs_wavelength")]
    wavelength_m: f64,
    #[serde(default = "default_pixels")]
    pixels_per_subaperture: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pixel_scale_arcsec: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    magnitude: Option<f64>,
    #[serde(default = "default_bandwidth")]
    bandwidth_m: f64,
    #[serde(default = "default_throughput")]
    throughput: f64,
    #[serde(default = "default_read_noise")]
    read_noise_electrons: f64,
    #[serde(default = "default_centroid")]
    centroid: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    centroid_parameter: Option<f64>,
}

fn default_wfs_wavelength() -> f64 {
    LensletsConfig::default().wavelength_m
}

fn default_pixels() -> usize {
    LensletsConfig::default().pixels_per_subaperture
}

fn default_bandwidth() -> f64 {
    LensletsConfig::default().bandwidth_m
}

fn default_throughput() -> f64 {
    LensletsConfig::default().throughput
}

fn default_read_noise() -> f64 {
    LensletsConfig::default().read_noise_electrons
}

fn default_centroid() -> String {
    "cog".into()
}

impl TryFrom<LensletsToml> for LensletsConfig {
    type Error = String;

    fn try_from(t: LensletsToml) -> std::result::Result<Self, String> {
        use crate::config::keyed_error;
        let p = t.centroid_parameter;
        let centroid = match t.centroid.as_str() {
            "cog" => {
                if let Some(p) = p {
                    return Err(keyed_error(
                        "centroid_parameter",
                        p,
                        "only applies to centroid = \"thresholded\" or \"weighted\"",
                    ));
                }
                Centroid::CenterOfGravity
            }
            "thresholded" => Centroid::Thresholded {
                fraction: p.unwrap_or(0.1),
            },
            "weighted" => Centroid::Weighted {
                fwhm_pixels: p.unwrap_or(4.0),
            },
            other => {
                return Err(keyed_error(
                    "centroid",
                    format!("\"{other}\""),
                    "must be one of cog, thresholded, weighted",
                ));
            }
        };
        Ok(LensletsConfig {
            wavelength_m: t.wavelength_m,
            pixels_per_subaperture: t.pixels_per_subaperture,
            pixel_scale_arcsec: t.pixel_scale_arcsec,
            magnitude: t.magnitude,
            bandwidth_m: t.bandwidth_m,
            throughput: t.throughput,
            read_noise_electrons: t.read_noise_electrons,
            centroid,
        })
    }
}

impl From<LensletsConfig> for LensletsToml {
    fn from(l: LensletsConfig) -> Self {
        let (centroid, centroid_parameter) = match l.centroid {
            Centroid::CenterOfGravity => ("cog", None),
            Centroid::Thresholded { fraction } => ("thresholded", Some(fraction)),
            Centroid::Weighted { fwhm_pixels } => ("weighted", Some(fwhm_pixels)),
        };
        LensletsToml {
            wavelength_m: l.wavelength_m,
            pixels_per_subaperture: l.pixels_per_subaperture,
            pixel_scale_arcsec: l.pixel_scale_arcsec,
            magnitude: l.magnitude,
            bandwidth_m: l.bandwidth_m,
            throughput: l.throughput,
            read_noise_electrons: l.read_noise_electrons,
            centroid: centroid.into(),
            centroid_parameter,
        }
    }
}

impl LensletsConfig {
    /// Checks `[sensor.lenslets]` key by key.
    pub(crate) fn validate(&self, v: &Check) -> Result<()> {
        v.positive("sensor.lenslets.wavelength_m", self.wavelength_m)?;
        v.int_range(
            "sensor.lenslets.pixels_per_subaperture",
            self.pixels_per_subaperture,
            2,
            64,
        )?;
        if let Some(p) = self.pixel_scale_arcsec {
            v.within(
                "sensor.lenslets.pixel_scale_arcsec",
                p,
                (1e-3, 100.0),
                "arcsec per pixel",
            )?;
        }
        if let Some(m) = self.magnitude {
            // Brighter than Sirius or fainter than a 10-m telescope's faintest guide star is a
            // typing error, and beyond it the photon counts under- or overflow.
            v.within("sensor.lenslets.magnitude", m, MAGNITUDE_RANGE, "(R band)")?;
        }
        v.positive("sensor.lenslets.bandwidth_m", self.bandwidth_m)?;
        if !(self.throughput > 0.0 && self.throughput <= 1.0) {
            return Err(v.err(
                "sensor.lenslets.throughput",
                self.throughput,
                "must be in (0, 1]",
            ));
        }
        v.at_least(
            "sensor.lenslets.read_noise_electrons",
            self.read_noise_electrons,
            0.0,
        )?;
        match self.centroid {
            Centroid::Thresholded { fraction: p } | Centroid::Weighted { fwhm_pixels: p } => {
                v.positive("sensor.lenslets.centroid_parameter", p)
            }
            Centroid::CenterOfGravity => Ok(()),
        }
    }
}

impl Lenslets {
    /// The camera of a `[sensor.lenslets]` table for subapertures of side `subaperture_size` m read
    /// at `rate_hz`: the pixel scale defaults to Nyquist λ/(2d), and the flux comes from the guide
    /// star's R magnitude over one subaperture in one frame ([`photons_per_frame`]); no magnitude
    /// means noise-free spots (an effectively infinite flux).
    pub fn from_config(
        cfg: &LensletsConfig,
        subaperture_size: f64,
        rate_hz: f64,
    ) -> Result<Lenslets> {
        let d = subaperture_size;
        let photons = match cfg.magnitude {
            Some(m) => photons_per_frame(
                m,
                Band::R,
                cfg.bandwidth_m,
                d * d,
                cfg.throughput,
                1.0 / rate_hz,
            )?,
            None => MAX_PHOTONS_PER_SUBAPERTURE,
        };
        let l = Lenslets {
            wavelength_m: cfg.wavelength_m,
            pixels_per_subaperture: cfg.pixels_per_subaperture,
            pixel_scale_rad: cfg
                .pixel_scale_arcsec
                .map_or(cfg.wavelength_m / (2.0 * d), |a| (a / 3600.0).to_radians()),
            photons_per_subaperture: photons,
            read_noise_electrons: if cfg.magnitude.is_some() {
                cfg.read_noise_electrons
            } else {
                0.0
            },
            centroid: cfg.centroid,
        };
        l.validate()?;
        Ok(l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const LAMBDA: f64 = 0.7e-6;

    #[test]
    fn snr_counts_photon_and_read_noise_over_every_pixel() {
        let l = |photons, read_noise| Lenslets {
            wavelength_m: LAMBDA,
            pixels_per_subaperture: 8,
            pixel_scale_rad: 1e-6,
            photons_per_subaperture: photons,
            read_noise_electrons: read_noise,
            centroid: Centroid::CenterOfGravity,
        };
        // Photon noise alone: sqrt(N).
        assert!((l(400.0, 0.0).snr() - 20.0).abs() < 1e-12);
        // 64 pixels of 3 e⁻: 100 / sqrt(100 + 576).
        assert!((l(100.0, 3.0).snr() - 100.0 / 676f64.sqrt()).abs() < 1e-12);
        assert_eq!(l(MAX_PHOTONS_PER_SUBAPERTURE, 3.0).snr(), f64::INFINITY);
    }

    /// A 3-m pupil on `n` points with `n_sub` subapertures (threshold 0.5 or 1.0 for full ones only)
    /// and a detector of `n_pix` pixels of `pixels_per_lambda_over_d`⁻¹ λ/d each.
    fn sensor(
        n: usize,
        n_sub: usize,
        obstruction: f64,
        threshold: f64,
        lenslets: impl FnOnce(f64) -> Lenslets,
    ) -> (Pupil, ShackHartmann, DiffractiveShackHartmann) {
        let pupil = Pupil::new(n, 3.0, obstruction, None).unwrap();
        let geometric = ShackHartmann::new(&pupil, n_sub, threshold).unwrap();
        let l = lenslets(geometric.subaperture_size());
        let wfs = DiffractiveShackHartmann::new(&geometric, &pupil, l).unwrap();
        (pupil, geometric, wfs)
    }

    /// The bright-star sensor of most tests: 64 pupil points, 8×8 subapertures (obstruction 0.2,
    /// threshold 0.5), 8 Nyquist pixels, 10⁴ photons and no read noise.
    fn bright(centroid: Centroid) -> (Pupil, ShackHartmann, DiffractiveShackHartmann) {
        sensor(64, 8, 0.2, 0.5, nyquist(8, 1e4, 0.0, centroid))
    }

    /// Per valid subaperture: whether it is fully illuminated.
    fn full_subapertures(geo: &ShackHartmann) -> Vec<bool> {
        geo.illuminated_fractions()
            .iter()
            .map(|&f| f == 1.0)
            .collect()
    }

    fn nyquist(
        n_pix: usize,
        photons: f64,
        read_noise: f64,
        centroid: Centroid,
    ) -> impl FnOnce(f64) -> Lenslets {
        move |d| Lenslets {
            wavelength_m: LAMBDA,
            pixels_per_subaperture: n_pix,
            pixel_scale_rad: LAMBDA / (2.0 * d),
            photons_per_subaperture: photons,
            read_noise_electrons: read_noise,
            centroid,
        }
    }

    /// The diagonal of each subaperture's calibration over the pixel scale (1 for an ideal centroid).
    fn gains(wfs: &DiffractiveShackHartmann) -> Vec<[f64; 2]> {
        let s = wfs.lenslets().pixel_scale_rad;
        wfs.calibration()
            .iter()
            .map(|m| [m[0][0] / s, m[1][1] / s])
            .collect()
    }

    fn tilt(pupil: &Pupil, tx: f64, ty: f64) -> Vec<f64> {
        pupil
            .positions()
            .iter()
            .map(|q| tx * q[0] + ty * q[1])
            .collect()
    }

    /// The mean image of subaperture `j` by the two-stage f64 matrix Fourier transform of the
    /// sensor before it was batched in f32 (libm's sin_cos, the full kernel, no symmetry used):
    /// the reference the fast images are checked against.
    fn reference_image(wfs: &DiffractiveShackHartmann, j: usize, opd: &[f64]) -> Vec<f64> {
        let o = &wfs.optics;
        let [mx, my] = wfs.sides[j];
        let (n_pix, q) = (o.n_pix, o.q);
        let k_len = n_pix * q;
        let kernel = |k: usize, u: usize| {
            let arg = -o.phase_step * k as f64 * (u as f64 + 0.5 - k_len as f64 / 2.0);
            (arg.cos(), arg.sin())
        };
        // The subaperture's pupil points, as the batch holds them (None where dark).
        let batch = &o.batches[j / LANES];
        let m = o.m_max;
        let grid: Vec<Option<u32>> = (0..my)
            .flat_map(|b| (0..mx).map(move |a| (b * m + a) * LANES + j % LANES))
            .map(|i| (batch.lit[i] == 1.0).then_some(batch.points[i]))
            .collect();
        let field: Vec<(f64, f64)> = grid
            .iter()
            .map(|&k| {
                if let Some(k) = k {
                    let (s, c) = (o.wavenumber * opd[k as usize]).sin_cos();
                    (c, s)
                } else {
                    (0.0, 0.0)
                }
            })
            .collect();
        let scale = o.batches[j / LANES].photon_scale[j % LANES];
        let mut image = vec![0.0; n_pix * n_pix];
        for v in 0..k_len {
            for u in 0..k_len {
                let (mut er, mut ei) = (0.0, 0.0);
                for b in 0..my {
                    for a in 0..mx {
                        let (fr, fi) = field[b * mx + a];
                        let (xr, xi) = kernel(a, u);
                        let (yr, yi) = kernel(b, v);
                        // f · W_x · W_y
                        let (tr, ti) = (fr * xr - fi * xi, fr * xi + fi * xr);
                        er += tr * yr - ti * yi;
                        ei += tr * yi + ti * yr;
                    }
                }
                image[(v / q) * n_pix + u / q] += scale * (er * er + ei * ei);
            }
        }
        image
    }

    /// A smooth aberration of a few radians across the pupil, with a piston of many waves (the
    /// phase wraps), to exercise the sines' reduction.
    fn aberration(pupil: &Pupil) -> Vec<f64> {
        pupil
            .positions()
            .iter()
            .map(|q| {
                3e-5 + 2e-7
                    * ((1.3 * q[0]).sin() + (2.1 * q[1]).cos() + 0.3 * (5.0 * q[0] * q[1]).sin())
            })
            .collect()
    }

    #[test]
    fn fast_images_equal_the_f64_matrix_fourier_transform() {
        // Partial subapertures of several sizes (a 60-point pupil on 7 subapertures: sides 8 and
        // 9), odd and even sub-sample counts, both instruction sets.
        for (n, n_sub, n_pix, pixels_per_lod) in [(64, 8, 8, 2.0), (60, 7, 5, 1.5), (32, 4, 6, 1.0)]
        {
            let pupil = Pupil::new(n, 3.0, 0.2, None).unwrap();
            let geo = ShackHartmann::new(&pupil, n_sub, 0.3).unwrap();
            let d = geo.subaperture_size();
            let l = Lenslets {
                pixel_scale_rad: LAMBDA / (pixels_per_lod * d),
                ..nyquist(n_pix, 1e4, 0.0, Centroid::CenterOfGravity)(d)
            };
            let opd = aberration(&pupil);
            let isas = Isa::available();
            for isa in isas {
                let mut wfs = DiffractiveShackHartmann::new(&geo, &pupil, l)
                    .unwrap()
                    .with_isa(isa)
                    .unwrap();
                let mut s = vec![0.0; wfs.n_slopes()];
                wfs.measure_noiseless(&opd, &mut s).unwrap();
                let np2 = n_pix * n_pix;
                let mut worst: f64 = 0.0;
                for j in 0..wfs.n_valid() {
                    let reference = reference_image(&wfs, j, &opd);
                    let peak = reference.iter().fold(0.0f64, |a, &b| a.max(b));
                    let fast = &wfs.spots()[j * np2..(j + 1) * np2];
                    for (a, &b) in fast.iter().zip(&reference) {
                        worst = worst.max((*a as f64 - b).abs() / peak);
                    }
                }
                println!(
                    "{n} points, {n_sub}×{n_sub}, {n_pix} pixels of λ/({pixels_per_lod} d), q = {}, {}: \
                     largest |fast − f64 reference| = {worst:.2e} of the subaperture's peak pixel",
                    wfs.oversampling(),
                    isa.name()
                );
                // f32 spots (2⁻²⁴ relative) and an f32 transform of ≤ 81 points.
                assert!(worst < 2e-6, "{isa:?}: {worst}");
            }
        }
    }

    #[test]
    fn frames_are_the_same_for_any_thread_count() {
        let (pupil, geo, wfs) = sensor(
            64,
            8,
            0.2,
            0.5,
            nyquist(8, 500.0, 3.0, Centroid::CenterOfGravity),
        );
        let opd = aberration(&pupil);
        let _ = geo;
        let frames = |threads: usize| {
            let mut wfs = wfs.clone().with_threads(threads);
            assert_eq!(wfs.threads(), threads);
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut s = vec![0.0; wfs.n_slopes()];
            let mut all = Vec::new();
            for _ in 0..3 {
                wfs.measure(&opd, &mut rng, &mut s).unwrap();
                all.extend_from_slice(&s);
                all.extend(wfs.spots().iter().map(|&v| v as f64));
            }
            all
        };
        let one = frames(1);
        for threads in [2, 3, 5, 100] {
            assert!(one == frames(threads), "{threads} threads");
        }
    }

    #[test]
    fn an_unsupported_instruction_set_is_an_error() {
        let (_, _, wfs) = sensor(
            32,
            4,
            0.0,
            0.5,
            nyquist(6, 100.0, 0.0, Centroid::CenterOfGravity),
        );
        assert_eq!(wfs.isa(), Isa::detect());
        if Isa::detect().kind() != IsaKind::Avx512 {
            let e = Isa::supported(IsaKind::Avx512, "instruction set").unwrap_err();
            assert!(e.to_string().contains("supports at most"), "{e}");
        }
    }

    #[test]
    fn tilt_gives_slopes_equal_to_the_tilt_over_the_linear_range() {
        // 8×8 pupil points per subaperture, 8×8 Nyquist pixels (a field of ±2 λ/d), an obstructed
        // pupil so that partial subapertures are included.
        let (pupil, geo, mut wfs) = bright(Centroid::CenterOfGravity);
        let lod = LAMBDA / geo.subaperture_size();
        let n = wfs.n_valid();
        let full = full_subapertures(&geo);
        assert!(full.iter().filter(|&&f| f).count() >= 20);
        // Calibrated gains: near 1 on full subapertures, since the 2-sub-sample pixel integration and
        // the 8-point pupil are fine enough and the spot nearly fills ±2 λ/d.
        let gains = gains(&wfs);
        for (g, &f) in gains.iter().zip(&full) {
            let tol = if f { 0.025 } else { 0.2 };
            assert!(
                (g[0] - 1.0).abs() < tol && (g[1] - 1.0).abs() < tol,
                "gain {g:?}"
            );
        }
        let mut s = vec![0.0; wfs.n_slopes()];
        let mut worst = Vec::new();
        for t in [0.05, 0.25, 0.5, 1.0, 1.5, 2.0] {
            let mut w: f64 = 0.0;
            let mut at_half = Vec::new();
            for sign in [1.0, -1.0] {
                let th = sign * t * lod;
                for (axis, (tx, ty)) in [(th, 0.0), (0.0, th)].into_iter().enumerate() {
                    wfs.measure_noiseless(&tilt(&pupil, tx, ty), &mut s)
                        .unwrap();
                    let (on, off) = if axis == 0 {
                        (&s[..n], &s[n..])
                    } else {
                        (&s[n..], &s[..n])
                    };
                    for j in 0..n {
                        w = w.max((on[j] / th - 1.0).abs());
                        assert!(
                            off[j].abs() < 0.1 * th.abs(),
                            "cross-axis {} at {t} λ/d",
                            off[j] / th
                        );
                        if full[j] && t == 0.5 {
                            at_half.push(on[j] / gains[j][axis] / th);
                        }
                    }
                }
            }
            worst.push(w);
            if t == 0.5 {
                // Full subapertures at 0.5 λ/d, before the calibration: the truncated spot's centre
                // of gravity moves 0.9313 of the tilt (an independent 1-D computation of the same
                // optics with 32 sub-samples per pixel; 0.9317 with 2).
                assert!(
                    at_half.iter().all(|r| (r - 0.9313).abs() < 0.003),
                    "{at_half:?}"
                );
            }
        }
        println!("worst |slope/tilt − 1| at 0.05, 0.25, 0.5, 1, 1.5, 2 λ/d: {worst:.4?}");
        assert!(worst[0] < 0.03 && worst[1] < 0.03, "{worst:?}");
        assert!(
            worst[2] < 0.1 && worst[3] < 0.1 && worst[4] < 0.11,
            "{worst:?}"
        );
        // Saturation at the edge of the field.
        assert!(worst[5] > 0.15, "{worst:?}");
    }

    #[test]
    fn weighted_and_thresholded_are_calibrated_for_small_tilts() {
        // (estimator, bound on |s − θ| / |θ| for tilts up to 0.25 λ/d over all subapertures)
        for (centroid, bound) in [
            (Centroid::Weighted { fwhm_pixels: 3.0 }, 0.05),
            (Centroid::Weighted { fwhm_pixels: 4.0 }, 0.05),
            (Centroid::Thresholded { fraction: 0.1 }, 0.3),
            (Centroid::Thresholded { fraction: 0.2 }, 0.6),
        ] {
            let (pupil, geo, mut wfs) = bright(centroid);
            let lod = LAMBDA / geo.subaperture_size();
            let n = wfs.n_valid();
            let full = full_subapertures(&geo);
            let mut s = vec![0.0; wfs.n_slopes()];
            let (mut errs_full, mut errs_partial) = (Vec::new(), Vec::new());
            for t in [0.05, 0.1, 0.15, 0.25] {
                // A tilt of t λ/d at an angle, so that both axes and the cross terms are exercised.
                let (tx, ty) = (-0.8 * t * lod, 0.6 * t * lod);
                wfs.measure_noiseless(&tilt(&pupil, tx, ty), &mut s)
                    .unwrap();
                let (mut ef, mut ep) = (0.0f64, 0.0f64);
                for j in 0..n {
                    let e = (s[j] - tx).hypot(s[n + j] - ty) / (t * lod);
                    if full[j] {
                        ef = ef.max(e)
                    } else {
                        ep = ep.max(e)
                    }
                }
                errs_full.push(ef);
                errs_partial.push(ep);
            }
            let g = gains(&wfs);
            println!(
                "{centroid:?}: worst |s − θ|/|θ| at 0.05, 0.1, 0.15, 0.25 λ/d: full {errs_full:.3?}, \
                 partial {errs_partial:.3?}; gains/s of a full subaperture {:.3?}",
                g[full.iter().position(|&f| f).unwrap()]
            );
            for e in errs_full.iter().chain(&errs_partial) {
                assert!(*e < bound, "{centroid:?}: {errs_full:?} {errs_partial:?}");
            }
            // Their raw response is close to (thresholded) or below (weighted) the tilt.
            assert!(g.iter().all(|g| g[0] > 0.95 && g[1] > 0.95), "{g:?}");
        }
    }

    #[test]
    fn agrees_with_the_geometric_sensor_on_a_low_order_aberration() {
        let (pupil, geo, mut wfs) = bright(Centroid::CenterOfGravity);
        let lod = LAMBDA / geo.subaperture_size();
        // Defocus, astigmatism and coma-like cubic, scaled to a largest slope of 0.3 λ/d.
        let shape = |x: f64, y: f64| {
            (x * x + y * y) + 0.6 * (x * x - y * y) - 0.8 * x * y + 0.15 * x * (x * x + y * y)
        };
        let raw: Vec<f64> = pupil
            .positions()
            .iter()
            .map(|q| shape(q[0], q[1]))
            .collect();
        let mut sg = vec![0.0; geo.n_slopes()];
        geo.measure(&raw, &mut sg).unwrap();
        let peak = sg.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        let k = 0.3 * lod / peak;
        let opd: Vec<f64> = raw.iter().map(|v| k * v).collect();
        sg.iter_mut().for_each(|v| *v *= k);
        let mut sd = vec![0.0; wfs.n_slopes()];
        wfs.measure_noiseless(&opd, &mut sd).unwrap();
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let diff: Vec<f64> = sd.iter().zip(&sg).map(|(a, b)| a - b).collect();
        let rel = norm(&diff) / norm(&sg);
        let worst = diff.iter().fold(0.0f64, |a, b| a.max(b.abs())) / lod;
        println!("diffractive vs geometric: relative error {rel:.4}, worst {worst:.4} λ/d");
        assert!(rel < 0.05, "{rel}");
        assert!(worst < 0.03, "{worst}");
    }

    /// Slopes of `frames` noisy frames of a flat wavefront, minus the noise-free slopes.
    fn noise_samples(
        wfs: &mut DiffractiveShackHartmann,
        pupil: &Pupil,
        frames: usize,
        seed: u64,
    ) -> Vec<f64> {
        let flat = vec![0.0; pupil.n_valid()];
        let mut truth = vec![0.0; wfs.n_slopes()];
        wfs.measure_noiseless(&flat, &mut truth).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut s = vec![0.0; wfs.n_slopes()];
        let mut out = Vec::with_capacity(frames * s.len());
        for _ in 0..frames {
            wfs.measure(&flat, &mut rng, &mut s).unwrap();
            out.extend(s.iter().zip(&truth).map(|(a, b)| a - b));
        }
        out
    }

    fn rms(v: &[f64]) -> f64 {
        (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
    }

    /// The delta-method standard error of a centre of gravity of Poisson pixels with the means Ī_i of
    /// the last noise-free frame: σ² = Σ Ī_i (x_i − x̄)² / (Σ Ī_i)², times the gain (rad per pixel)
    /// squared; pooled over subapertures and axes, in radians.
    fn delta_method(wfs: &DiffractiveShackHartmann) -> f64 {
        let n_pix = wfs.lenslets().pixels_per_subaperture;
        let s = wfs.lenslets().pixel_scale_rad;
        let gains = gains(wfs);
        let mut var = 0.0;
        for (j, spot) in wfs.spots().chunks(n_pix * n_pix).enumerate() {
            let total: f64 = spot.iter().map(|&v| v as f64).sum();
            for (axis, g) in gains[j].iter().enumerate() {
                let coord = |k: usize| {
                    let i = if axis == 0 { k % n_pix } else { k / n_pix };
                    i as f64 + 0.5 - n_pix as f64 / 2.0
                };
                let mean = spot
                    .iter()
                    .enumerate()
                    .map(|(k, &v)| coord(k) * v as f64)
                    .sum::<f64>()
                    / total;
                let m2: f64 = spot
                    .iter()
                    .enumerate()
                    .map(|(k, &v)| (coord(k) - mean).powi(2) * v as f64)
                    .sum();
                var += m2 / (total * total) * (g * s).powi(2);
            }
        }
        (var / (2 * wfs.n_valid()) as f64).sqrt()
    }

    #[test]
    fn photon_noise_matches_the_analytic_centroid_variance() {
        // Full subapertures only (the 4 central ones of 4×4 on a 32-point disc), Nyquist pixels.
        let setup = |n_pix, photons| {
            sensor(
                32,
                4,
                0.0,
                1.0,
                nyquist(n_pix, photons, 0.0, Centroid::CenterOfGravity),
            )
        };
        for n_pix in [4, 8] {
            let (pupil, geo, mut wfs) = setup(n_pix, 1000.0);
            let lod = LAMBDA / geo.subaperture_size();
            let measured = rms(&noise_samples(&mut wfs, &pupil, 2000, 11)); // leaves the mean frame
            let predicted = delta_method(&wfs);
            // Textbook: a Gaussian spot of FWHM N_T pixels gives σ_φ² = π²/(2 ln 2 N) (N_T/N_D)²
            // rad² of phase across the subaperture (Rousset 1999, as written by Thomas et al. 2006,
            // MNRAS 371, 323); for a diffraction-limited spot N_T = N_D, and with θ = φ λ/(2π d),
            // σ_θ = (λ/d) / (2 sqrt(2 ln 2 N)).
            let textbook = lod / (2.0 * (2.0 * LN_2 * 1000.0).sqrt());
            println!(
                "{n_pix}×{n_pix} Nyquist pixels, N = 1000: σ measured {:.5} λ/d, delta method {:.5} λ/d, \
                 Gaussian-spot formula {:.5} λ/d (measured/formula {:.3})",
                measured / lod,
                predicted / lod,
                textbook / lod,
                measured / textbook
            );
            assert!(
                (measured / predicted - 1.0).abs() < 0.03,
                "{measured} vs {predicted}"
            );
            // The sinc² spot's wings make the centre of gravity's photon noise grow with the window
            // (its second moment diverges); on ±1 λ/d it is close to the Gaussian-spot formula.
            if n_pix == 4 {
                assert!(
                    (measured / textbook - 1.0).abs() < 0.25,
                    "{measured} vs {textbook}"
                );
            }
        }
        // 1/sqrt(N): 100 times the photons, a tenth of the noise.
        let pupil = Pupil::new(32, 3.0, 0.0, None).unwrap();
        let low = rms(&noise_samples(&mut setup(8, 100.0).2, &pupil, 1000, 12));
        let high = rms(&noise_samples(&mut setup(8, 1e4).2, &pupil, 1000, 13));
        println!("8×8 pixels: σ(N = 100) / σ(N = 10⁴) = {:.3}", low / high);
        assert!((low / high / 10.0 - 1.0).abs() < 0.1, "{}", low / high);
    }

    #[test]
    fn thresholded_and_weighted_centroids_resist_read_noise() {
        let mut results = Vec::new();
        for centroid in [
            Centroid::CenterOfGravity,
            Centroid::Thresholded { fraction: 0.25 },
            Centroid::Weighted { fwhm_pixels: 4.0 },
        ] {
            let (pupil, geo, mut wfs) = sensor(32, 4, 0.0, 1.0, nyquist(8, 300.0, 4.0, centroid));
            let lod = LAMBDA / geo.subaperture_size();
            let e = rms(&noise_samples(&mut wfs, &pupil, 500, 21)) / lod;
            results.push(e);
        }
        println!(
            "slope noise RMS (λ/d), 300 photons, 4 e⁻ read noise, 8×8 pixels: CoG {:.4}, thresholded 0.25 {:.4}, weighted FWHM 4 px {:.4}",
            results[0], results[1], results[2]
        );
        assert!(results[1] < 0.7 * results[0], "{results:?}");
        assert!(results[2] < 0.7 * results[0], "{results:?}");
    }

    #[test]
    fn flux_and_spots_follow_the_illuminated_fraction() {
        let (pupil, geo, mut wfs) = sensor(
            64,
            8,
            0.2,
            0.3,
            nyquist(8, 5000.0, 0.0, Centroid::CenterOfGravity),
        );
        let mut s = vec![0.0; wfs.n_slopes()];
        wfs.measure_noiseless(&vec![0.0; pupil.n_valid()], &mut s)
            .unwrap();
        // A flat wavefront: every spot on its axis (centrosymmetric image), zero slopes.
        assert!(s.iter().all(|v| v.abs() < 1e-12 * LAMBDA), "{s:?}");
        let n2 = 64;
        for (j, spot) in wfs.spots().chunks(n2).enumerate() {
            let total: f64 = spot.iter().map(|&v| v as f64).sum();
            let f = geo.illuminated_fractions()[j];
            // Most of the light of the lenslet lands on the ±2 λ/d block.
            let captured = total / (5000.0 * f);
            assert!(
                captured > 0.8 && captured < 1.0,
                "subaperture {j}: {captured}"
            );
        }
        assert_eq!(wfs.spots().len(), wfs.n_valid() * 64);
    }

    /// In-process timing of the read-out on a shaneao-like sensor (128-point pupil, 16×16
    /// subapertures, 8×8 Nyquist pixels, 913 photo-electrons, 3 e⁻): min over alternated calls
    /// of a noisy and a noise-free frame, one thread. `cargo test --release -- --ignored
    /// read_out_cost --nocapture`.
    #[test]
    #[ignore = "timing, not a test"]
    fn read_out_cost() {
        let (pupil, _, wfs) = sensor(
            128,
            16,
            0.15,
            0.5,
            nyquist(8, 913.0, 3.0, Centroid::CenterOfGravity),
        );
        let mut wfs = wfs.with_threads(1);
        let opd = aberration(&pupil);
        let mut s = vec![0.0; wfs.n_slopes()];
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        if let Ok(b) = std::env::var("WTAO_INVERSION_BELOW") {
            wfs.optics.sampler.inversion_below = b.parse().unwrap();
        }
        let (mut noisy, mut clean) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..1000 {
            let t = std::time::Instant::now();
            wfs.measure(&opd, &mut rng, &mut s).unwrap();
            noisy = noisy.min(t.elapsed().as_secs_f64());
            let t = std::time::Instant::now();
            wfs.measure_noiseless(&opd, &mut s).unwrap();
            clean = clean.min(t.elapsed().as_secs_f64());
        }
        let mut hist = [0usize; 6];
        for &v in wfs.spots() {
            let b = [0.1f32, 1.0, 3.0, 10.0, 30.0]
                .iter()
                .filter(|&&e| v >= e)
                .count();
            hist[b] += 1;
        }
        println!("means < 0.1, < 1, < 3, < 10, < 30, ≥ 30: {hist:?}");
        println!(
            "{} subapertures: noisy frame {:.1} µs, noise-free {:.1} µs, read-out {:.1} µs",
            wfs.n_valid(),
            noisy * 1e6,
            clean * 1e6,
            (noisy - clean) * 1e6
        );
    }

    #[test]
    fn same_seed_same_frames() {
        let (pupil, geo, mut wfs) = sensor(
            32,
            4,
            0.2,
            0.5,
            nyquist(6, 200.0, 2.0, Centroid::CenterOfGravity),
        );
        let opd = tilt(&pupil, 0.3 * LAMBDA / geo.subaperture_size(), 0.0);
        let run = |wfs: &mut DiffractiveShackHartmann, seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut s = vec![0.0; wfs.n_slopes()];
            let mut all = Vec::new();
            for _ in 0..3 {
                wfs.measure(&opd, &mut rng, &mut s).unwrap();
                all.extend_from_slice(&s);
            }
            (all, wfs.spots().to_vec())
        };
        let a = run(&mut wfs, 5);
        let b = run(&mut wfs, 5);
        let c = run(&mut wfs, 6);
        assert_eq!(a, b);
        assert_ne!(a.0, c.0);
    }

    #[test]
    fn bad_lenslets_are_errors_naming_the_field() {
        let pupil = Pupil::new(32, 3.0, 0.0, None).unwrap();
        let geo = ShackHartmann::new(&pupil, 4, 0.5).unwrap();
        let good = nyquist(6, 100.0, 1.0, Centroid::CenterOfGravity)(geo.subaperture_size());
        let err = |l: Lenslets| {
            DiffractiveShackHartmann::new(&geo, &pupil, l)
                .unwrap_err()
                .to_string()
        };
        let cases: Vec<(Lenslets, &str)> = vec![
            (
                Lenslets {
                    wavelength_m: 0.0,
                    ..good
                },
                "wavelength_m = 0",
            ),
            (
                Lenslets {
                    wavelength_m: f64::NAN,
                    ..good
                },
                "wavelength_m = NaN",
            ),
            (
                Lenslets {
                    pixels_per_subaperture: 1,
                    ..good
                },
                "pixels_per_subaperture = 1",
            ),
            (
                Lenslets {
                    pixels_per_subaperture: 65,
                    ..good
                },
                "pixels_per_subaperture = 65",
            ),
            (
                Lenslets {
                    pixel_scale_rad: -1e-6,
                    ..good
                },
                "pixel_scale_rad = -0.000001",
            ),
            (
                Lenslets {
                    photons_per_subaperture: 0.0,
                    ..good
                },
                "photons_per_subaperture = 0",
            ),
            (
                Lenslets {
                    photons_per_subaperture: 1e16,
                    ..good
                },
                "photons_per_subaperture = 10000000000000000",
            ),
            (
                Lenslets {
                    read_noise_electrons: -1.0,
                    ..good
                },
                "read_noise_electrons = -1",
            ),
            (
                Lenslets {
                    centroid: Centroid::Thresholded { fraction: 1.0 },
                    ..good
                },
                "threshold fraction = 1",
            ),
            (
                Lenslets {
                    centroid: Centroid::Weighted { fwhm_pixels: 0.0 },
                    ..good
                },
                "fwhm_pixels = 0",
            ),
            // 32 Nyquist pixels are 16 λ/d, twice the λ/p period of 8 pupil points per subaperture.
            (
                Lenslets {
                    pixels_per_subaperture: 32,
                    ..good
                },
                "pixels_per_subaperture × pixel_scale_rad",
            ),
            // One pixel above a 95% threshold: the centroid cannot move.
            (
                Lenslets {
                    pixels_per_subaperture: 7,
                    centroid: Centroid::Thresholded { fraction: 0.95 },
                    ..good
                },
                "must respond to a tilt",
            ),
        ];
        for (l, expected) in cases {
            assert!(
                l.validate().is_err() || expected.contains('×') || expected.contains("respond")
            );
            let e = err(l);
            assert!(e.contains(expected), "{e:?} should contain {expected:?}");
        }
        assert!(good.validate().is_ok());
        // A geometric sensor from another pupil, and wrong lengths.
        let other = Pupil::new(40, 3.0, 0.0, None).unwrap();
        assert!(
            DiffractiveShackHartmann::new(
                &ShackHartmann::new(&other, 4, 0.5).unwrap(),
                &pupil,
                good
            )
            .is_err()
        );
        let mut wfs = DiffractiveShackHartmann::new(&geo, &pupil, good).unwrap();
        let mut s = vec![0.0; wfs.n_slopes()];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert!(wfs.measure(&[0.0; 3], &mut rng, &mut s).is_err());
        assert!(
            wfs.measure_noiseless(&vec![0.0; pupil.n_valid()], &mut [0.0; 3])
                .is_err()
        );
    }

    #[test]
    fn photons_per_frame_by_hand() {
        // V = 0: f_λ = 363.1e-11 erg cm⁻² s⁻¹ Å⁻¹ = 3.631e-2 W m⁻² m⁻¹; one photon at 545 nm carries
        // hc/λ = 1.98645e-25 / 0.545e-6 = 3.6449e-19 J: 9.962e16 photons s⁻¹ m⁻² m⁻¹.
        let phi0 = 3.631e-2 / (1.986_445_857e-25 / 0.545e-6);
        assert!((Band::V.zero_point() / phi0 - 1.0).abs() < 1e-6);
        assert!((Band::V.zero_point() * 1e-6 - 9.962e10).abs() < 1e8);
        // R = 12 through a 0.3 µm band on a 0.1875 m subaperture, 30% throughput, 1 ms:
        // 2.177e-2 W m⁻² m⁻¹ × 0.641e-6 m / hc = 7.0249e16; × 10^-4.8 × 0.3e-6 × 0.1875² × 0.3 × 1e-3.
        let phi_r = 2.177e-2 * 0.641e-6 / 1.986_445_857e-25;
        let by_hand = phi_r * 10f64.powf(-4.8) * 0.3e-6 * 0.1875 * 0.1875 * 0.3 * 1e-3;
        let n = photons_per_frame(12.0, Band::R, 0.3e-6, 0.1875 * 0.1875, 0.3, 1e-3).unwrap();
        println!("R = 12, 0.3 µm, one 0.1875-m subaperture, η = 0.3, 1 ms: {n:.2} photons");
        assert!(
            (n / by_hand - 1.0).abs() < 1e-9 && (n - 3.52).abs() < 0.01,
            "{n} vs {by_hand}"
        );
        // Five magnitudes are a factor 100.
        let m5 = photons_per_frame(17.0, Band::R, 0.3e-6, 0.1875 * 0.1875, 0.3, 1e-3).unwrap();
        assert!((n / m5 - 100.0).abs() < 1e-9);
        assert!((Band::K.effective_wavelength() - 2.19e-6).abs() < 1e-18);
        let e = |r: Result<f64>| r.unwrap_err().to_string();
        assert!(
            e(photons_per_frame(f64::NAN, Band::V, 1e-7, 1.0, 0.5, 1e-3))
                .contains("magnitude = NaN")
        );
        assert!(e(photons_per_frame(10.0, Band::V, 0.0, 1.0, 0.5, 1e-3)).contains("bandwidth = 0"));
        assert!(
            e(photons_per_frame(10.0, Band::V, 1e-7, -1.0, 0.5, 1e-3))
                .contains("collecting area = -1")
        );
        assert!(
            e(photons_per_frame(10.0, Band::V, 1e-7, 1.0, 1.5, 1e-3)).contains("throughput = 1.5")
        );
        assert!(
            e(photons_per_frame(10.0, Band::V, 1e-7, 1.0, 0.5, 0.0)).contains("frame time = 0")
        );
    }
}
