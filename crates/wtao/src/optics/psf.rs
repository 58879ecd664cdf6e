//! The image of a point source through the pupil: short- and long-exposure PSFs by FFT, Strehl
//! ratios and widths.
//!
//! A wavefront error e(x) (optical path, metres) on the pupil gives, at wavelength λ, the field
//! P(x) exp(i 2π e(x)/λ) and the far-field intensity
//!
//! ```text
//! I(θ) = | Σ_x P(x) exp(i 2π e(x)/λ) exp(−i 2π θ·x/λ) |²
//! ```
//!
//! computed by a 2-D FFT of the N×N pupil grid zero-padded to M = q·N points (q the oversampling:
//! the image pixel is λ/(M p) = (1/q) λ/D for a pupil pixel p = D/N, so q = 2 samples the image at
//! Nyquist). The long-exposure PSF is the mean of the frames' intensities. Both are normalised so
//! that the diffraction-limited PSF (e = 0) peaks at 1; the Strehl ratio of a long exposure is then
//! its peak, and its width is the FWHM of the azimuthally symmetric equivalent: a PSF whose half-
//! maximum contour encloses area A has FWHM = 2 √(A/π).
//!
//! ```
//! use wtao::optics::psf::Imager;
//! use wtao::optics::pupil::Pupil;
//! let pupil = Pupil::new(32, 1.0, 0.0, None).unwrap();
//! let mut imager = Imager::new(&pupil, 1e-6, 2).unwrap();
//! imager.add_frame(&vec![0.0; pupil.n_valid()]).unwrap();
//! assert!((imager.strehl().unwrap() - 1.0).abs() < 1e-12);
//! ```

use std::sync::Arc;

use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};

use crate::math::sin_cos_into;
use crate::optics::pupil::Pupil;
use crate::{Error, Result};

/// Largest FFT size M accepted (the image is M² complex values).
pub const MAX_IMAGE: usize = 4096;

/// Long-exposure imaging of a point source through a pupil; see the [module documentation](self).
pub struct Imager {
    n: usize,
    m: usize,
    wavelength: f64,
    pixel_scale: f64,
    valid: Vec<usize>,
    fft: Arc<dyn Fft<f64>>,
    /// The pupil field, N rows of M (the other rows of the zero-padded grid are zero).
    field: Vec<Complex64>,
    /// The field transformed along x, transposed: M rows of M (y fastest).
    columns: Vec<Complex64>,
    scratch: Vec<Complex64>,
    /// Per valid point: the phase k e, then its sine and cosine.
    phase: Vec<f64>,
    sin: Vec<f64>,
    cos: Vec<f64>,
    /// Σ |FFT|² of the frames, transposed (y fastest), unnormalised.
    sum: Vec<f64>,
    frames: usize,
    /// Peak of the unnormalised diffraction-limited intensity, (Σ_x P(x))².
    peak: f64,
}

impl std::fmt::Debug for Imager {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Imager")
            .field("size", &self.m)
            .field("wavelength", &self.wavelength)
            .field("frames", &self.frames)
            .finish()
    }
}

impl Imager {
    /// An imager at `wavelength` (metres, > 0) with `oversampling` q (2 to 8) image samples per
    /// λ/D.
    pub fn new(pupil: &Pupil, wavelength: f64, oversampling: usize) -> Result<Imager> {
        if !(wavelength.is_finite() && wavelength > 0.0) {
            return Err(Error::invalid(
                "science wavelength",
                wavelength,
                "must be finite and > 0 metres",
            ));
        }
        let n = pupil.grid_size();
        if !(2..=8).contains(&oversampling) || n * oversampling > MAX_IMAGE {
            return Err(Error::invalid(
                "PSF oversampling",
                oversampling,
                format!("must be in [2, 8] with grid × oversampling <= {MAX_IMAGE} (grid {n})"),
            ));
        }
        let m = n * oversampling;
        let fft = FftPlanner::new().plan_fft_forward(m);
        let scratch = vec![Complex64::ZERO; fft.get_inplace_scratch_len()];
        Ok(Imager {
            n,
            m,
            wavelength,
            pixel_scale: wavelength / (m as f64 * pupil.pixel_scale()),
            valid: pupil.valid_indices().to_vec(),
            fft,
            field: vec![Complex64::ZERO; n * m],
            columns: vec![Complex64::ZERO; m * m],
            scratch,
            phase: vec![0.0; pupil.n_valid()],
            sin: vec![0.0; pupil.n_valid()],
            cos: vec![0.0; pupil.n_valid()],
            sum: vec![0.0; m * m],
            frames: 0,
            peak: (pupil.n_valid() as f64).powi(2),
        })
    }

    /// Image side M in pixels.
    pub fn size(&self) -> usize {
        self.m
    }

    /// Image pixel in radians on the sky, λ/(M p).
    pub fn pixel_scale(&self) -> f64 {
        self.pixel_scale
    }

    /// The wavelength, metres.
    pub fn wavelength(&self) -> f64 {
        self.wavelength
    }

    /// Frames accumulated so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Adds one frame of wavefront error `opd` (metres on the pupil's valid points) to the long
    /// exposure. Allocation-free.
    pub fn add_frame(&mut self, opd: &[f64]) -> Result<()> {
        if opd.len() != self.valid.len() {
            return Err(Error::shape(
                "wavefront given to the imager",
                self.valid.len(),
                opd.len(),
            ));
        }
        let (n, m) = (self.n, self.m);
        self.field.fill(Complex64::ZERO);
        let k = 2.0 * std::f64::consts::PI / self.wavelength;
        for (p, &e) in self.phase.iter_mut().zip(opd) {
            *p = k * e;
        }
        sin_cos_into(&self.phase, &mut self.sin, &mut self.cos);
        for ((&g, &s), &c) in self.valid.iter().zip(&self.sin).zip(&self.cos) {
            let (iy, ix) = (g / n, g % n);
            self.field[iy * m + ix] = Complex64::new(c, s);
        }
        // Rows: only the first n hold the pupil; the others transform to zero.
        self.fft
            .process_with_scratch(&mut self.field, &mut self.scratch);
        transpose_padded(&self.field, n, m, &mut self.columns);
        self.fft
            .process_with_scratch(&mut self.columns, &mut self.scratch);
        for (s, f) in self.sum.iter_mut().zip(&self.columns) {
            *s += f.norm_sqr();
        }
        self.frames += 1;
        Ok(())
    }

    /// The long-exposure PSF (M×M, row-major, x fastest, centred at (M/2, M/2)), normalised to a
    /// diffraction-limited peak of 1. Errors before the first frame.
    pub fn long_exposure(&self) -> Result<Vec<f64>> {
        if self.frames == 0 {
            return Err(Error::invalid(
                "long-exposure PSF",
                "no frames",
                "add at least one frame first",
            ));
        }
        let norm = 1.0 / (self.peak * self.frames as f64);
        Ok(self.centred(|i| self.sum[i] * norm))
    }

    /// The diffraction-limited PSF of the same pupil, on the same pixels, peak 1.
    pub fn diffraction_limited(&self) -> Vec<f64> {
        let mut other = Imager {
            fft: self.fft.clone(),
            field: vec![Complex64::ZERO; self.n * self.m],
            columns: vec![Complex64::ZERO; self.m * self.m],
            scratch: self.scratch.clone(),
            phase: self.phase.clone(),
            sin: self.sin.clone(),
            cos: self.cos.clone(),
            sum: vec![0.0; self.m * self.m],
            frames: 0,
            valid: self.valid.clone(),
            ..*self
        };
        // The shapes match by construction.
        let _ = other.add_frame(&vec![0.0; self.valid.len()]);
        other.centred(|i| other.sum[i] / other.peak)
    }

    /// The long exposure's Strehl ratio: its peak over the diffraction-limited peak.
    pub fn strehl(&self) -> Result<f64> {
        Ok(self
            .long_exposure()?
            .iter()
            .fold(0.0, |a: f64, &b| a.max(b)))
    }

    /// The long exposure's FWHM in radians (equivalent-disk width of its half-maximum area).
    pub fn fwhm(&self) -> Result<f64> {
        Ok(fwhm_pixels(&self.long_exposure()?) * self.pixel_scale)
    }

    /// Shifts the FFT's zero frequency to the centre and undoes the transposition.
    fn centred(&self, value: impl Fn(usize) -> f64) -> Vec<f64> {
        let m = self.m;
        let h = m / 2;
        let mut out = vec![0.0; m * m];
        for y in 0..m {
            for x in 0..m {
                // sum is transposed: index x * m + y holds frequency (x, y).
                out[((y + h) % m) * m + (x + h) % m] = value(x * m + y);
            }
        }
        out
    }
}

/// FWHM in pixels of a square image: 2 √(A/π) for the area A (pixels) at or above half its peak.
pub fn fwhm_pixels(image: &[f64]) -> f64 {
    let peak = image.iter().fold(0.0f64, |a, &b| a.max(b));
    let area = image.iter().filter(|&&v| v >= 0.5 * peak).count() as f64;
    2.0 * (area / std::f64::consts::PI).sqrt()
}

/// Azimuthal mean of a square image about (M/2, M/2) in rings one pixel wide: (radius px, mean).
pub fn radial_profile(image: &[f64]) -> Vec<(f64, f64)> {
    let m = (image.len() as f64).sqrt() as usize;
    let h = (m / 2) as f64;
    let rings = m / 2;
    let mut sum = vec![0.0; rings];
    let mut count = vec![0usize; rings];
    for y in 0..m {
        for x in 0..m {
            let r = ((x as f64 - h).hypot(y as f64 - h) + 0.5) as usize;
            if r < rings {
                sum[r] += image[y * m + x];
                count[r] += 1;
            }
        }
    }
    (0..rings)
        .filter(|&r| count[r] > 0)
        .map(|r| (r as f64, sum[r] / count[r] as f64))
        .collect()
}

/// `out` (M × M) ← the transpose of `rows` (N × M), zero-padded: out[j M + i] = rows[i M + j]
/// for i < N and 0 beyond. In tiles of 16 × 16, so that both sides stay in cache (the element
/// by element swap of the whole M × M grid was 40 % of a PSF frame).
fn transpose_padded(rows: &[Complex64], n: usize, m: usize, out: &mut [Complex64]) {
    const T: usize = 16;
    for jb in (0..m).step_by(T) {
        for ib in (0..n).step_by(T) {
            for j in jb..(jb + T).min(m) {
                let o = &mut out[j * m..j * m + n];
                for i in ib..(ib + T).min(n) {
                    o[i] = rows[i * m + j];
                }
            }
        }
    }
    for j in 0..m {
        out[j * m + n..(j + 1) * m].fill(Complex64::ZERO);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn airy_width_and_first_ring_of_a_clear_disk() {
        // A clear disk: FWHM 1.029 λ/D, first dark ring at 1.22 λ/D (Born & Wolf).
        let pupil = Pupil::new(64, 1.0, 0.0, None).unwrap();
        let mut im = Imager::new(&pupil, 1e-6, 4).unwrap();
        im.add_frame(&vec![0.0; pupil.n_valid()]).unwrap();
        let lambda_d = 1e-6 / 1.0;
        let fwhm = im.fwhm().unwrap() / lambda_d;
        assert!((fwhm - 1.029).abs() < 0.05, "FWHM {fwhm} λ/D");
        let dl = im.diffraction_limited();
        let profile = radial_profile(&dl);
        let first_min = profile
            .windows(3)
            .find(|w| w[1].1 < w[0].1 && w[1].1 < w[2].1)
            .map(|w| w[1].0 * im.pixel_scale() / lambda_d)
            .unwrap();
        assert!(
            (first_min - 1.22).abs() < 0.15,
            "first ring {first_min} λ/D"
        );
        assert!((im.strehl().unwrap() - 1.0).abs() < 1e-12);
        let le = im.long_exposure().unwrap();
        assert!(dl.iter().zip(&le).all(|(a, b)| (a - b).abs() < 1e-12));
    }

    #[test]
    fn strehl_of_a_small_random_aberration_follows_marechal() {
        // Strehl ≈ exp(−σ²) for σ rad RMS (Maréchal), here σ = 0.3 rad of a smooth aberration.
        let pupil = Pupil::new(64, 1.0, 0.0, None).unwrap();
        let lambda = 1e-6;
        let mut im = Imager::new(&pupil, lambda, 2).unwrap();
        let raw: Vec<f64> = pupil
            .positions()
            .iter()
            .map(|p| (3.0 * p[0]).sin() * (2.0 * p[1]).cos() + p[0] * p[1])
            .collect();
        let rms = pupil.rms_piston_removed(&raw).unwrap();
        let sigma = 0.3;
        let opd: Vec<f64> = raw
            .iter()
            .map(|v| v / rms * sigma * lambda / (2.0 * std::f64::consts::PI))
            .collect();
        im.add_frame(&opd).unwrap();
        let s = im.strehl().unwrap();
        assert!((s - (-sigma * sigma).exp()).abs() < 0.02, "Strehl {s}");
    }

    #[test]
    fn a_tilt_moves_the_peak_by_the_tilt_angle() {
        let pupil = Pupil::new(32, 1.0, 0.0, None).unwrap();
        let mut im = Imager::new(&pupil, 1e-6, 2).unwrap();
        let theta = 4.0 * im.pixel_scale();
        let opd: Vec<f64> = pupil.positions().iter().map(|p| theta * p[0]).collect();
        im.add_frame(&opd).unwrap();
        let img = im.long_exposure().unwrap();
        let m = im.size();
        let imax = (0..img.len())
            .max_by(|&a, &b| img[a].total_cmp(&img[b]))
            .unwrap();
        assert_eq!((imax % m, imax / m), (m / 2 + 4, m / 2));
    }

    /// Issue 4: the long-exposure PSF through Kolmogorov turbulence (open loop, unobstructed 3-m
    /// aperture, 500 nm, L0 very large) has the seeing FWHM 0.98 λ/r0 within 20%.
    #[test]
    fn long_exposure_width_is_the_seeing_width() {
        use crate::atmosphere::{VonKarman, phase_to_opd, screens_on_pupil};
        let (d, r0, lambda) = (3.0, 0.12, 500e-9);
        let pupil = Pupil::new(128, d, 0.0, None).unwrap();
        let mut im = Imager::new(&pupil, lambda, 2).unwrap();
        let screens =
            screens_on_pupil(&pupil, VonKarman::new(r0, 1e6).unwrap(), 400, 1994).unwrap();
        for s in &screens {
            let opd: Vec<f64> = s.iter().map(|&p| phase_to_opd(p)).collect();
            im.add_frame(&opd).unwrap();
        }
        let seeing = 0.98 * lambda / r0;
        let fwhm = im.fwhm().unwrap();
        eprintln!(
            "FWHM {:.3}\" vs seeing {:.3}\"",
            fwhm.to_degrees() * 3600.0,
            seeing.to_degrees() * 3600.0
        );
        assert!(
            (fwhm / seeing - 1.0).abs() < 0.2,
            "FWHM {fwhm} vs {seeing} rad"
        );
        assert!(im.strehl().unwrap() < 0.01);
    }

    #[test]
    fn bad_inputs_are_errors_naming_them() {
        let pupil = Pupil::new(32, 1.0, 0.0, None).unwrap();
        let e = |w, q| Imager::new(&pupil, w, q).unwrap_err().to_string();
        assert!(e(0.0, 2).contains("science wavelength = 0"));
        assert!(e(1e-6, 1).contains("PSF oversampling = 1"));
        let mut im = Imager::new(&pupil, 1e-6, 2).unwrap();
        assert!(im.long_exposure().is_err());
        assert!(im.add_frame(&[0.0; 3]).is_err());
    }
}
