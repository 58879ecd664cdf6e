//! Exact Poisson sampling for the detector's photon noise, costing a few uniforms per sample
//! whatever the mean (rand_distr's Knuth method draws about λ + 1 uniforms per sample).
//!
//! - λ < 10: **inversion by sequential search** (one uniform U; the smallest k with
//!   F(k) = Σ_{i ≤ k} e^{−λ} λⁱ / i! ≥ U), about λ + 1 multiply-adds and one `exp`;
//! - λ ≥ 10: **PTRS**, Hörmann's transformed rejection with squeeze (W. Hörmann 1993, "The
//!   transformed rejection method for generating Poisson random variables", Insurance:
//!   Mathematics and Economics 12, 39–45), the method numpy uses: two uniforms per trial, about
//!   1.1 trials per sample, most accepted by the squeeze without a logarithm.
//!
//! Both are exact up to floating-point rounding (no normal approximation at any λ). Uniforms are
//! the top 53 bits of one `u64`, in [0, 1).

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

/// Below this mean, inversion; at and above it, PTRS (Hörmann's method needs λ ≥ 10).
const PTRS_FROM: f64 = 10.0;

/// ln k! for k < `LOG_FACTORIAL_TABLE`, tabulated; beyond, Stirling's series.
const LOG_FACTORIAL_TABLE: usize = 256;

/// Tabulated ln k! for small k, built once per sampler.
#[derive(Debug, Clone)]
pub(crate) struct PoissonSampler {
    log_factorial: Vec<f64>,
    /// 1/k for k < `LOG_FACTORIAL_TABLE` (the inversion's recurrence without a division).
    inverse: Vec<f64>,
}

impl Default for PoissonSampler {
    fn default() -> Self {
        Self::new()
    }
}

#[inline]
fn uniform<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

impl PoissonSampler {
    pub(crate) fn new() -> PoissonSampler {
        let mut log_factorial = vec![0.0; LOG_FACTORIAL_TABLE];
        for k in 1..LOG_FACTORIAL_TABLE {
            log_factorial[k] = log_factorial[k - 1] + (k as f64).ln();
        }
        let inverse = (0..LOG_FACTORIAL_TABLE)
            .map(|k| if k == 0 { 0.0 } else { 1.0 / k as f64 })
            .collect();
        PoissonSampler {
            log_factorial,
            inverse,
        }
    }

    /// ln k! (exact sum below 256; Stirling's series to 1/k⁵ above, error < 1e-15 there).
    #[inline]
    fn ln_factorial(&self, k: f64) -> f64 {
        if k < LOG_FACTORIAL_TABLE as f64 {
            self.log_factorial[k as usize]
        } else {
            let n = k + 1.0;
            let r = 1.0 / n;
            let r2 = r * r;
            // ln Γ(n) = (n − ½) ln n − n + ½ ln 2π + 1/(12n) − 1/(360n³) + 1/(1260n⁵).
            (n - 0.5) * n.ln() - n
                + 0.918_938_533_204_672_7
                + r * (1.0 / 12.0 - r2 * (1.0 / 360.0 - r2 / 1260.0))
        }
    }

    /// One Poisson(λ) variate as f64; λ ≤ 0 or NaN gives 0 (no photons).
    #[cfg(test)]
    pub(crate) fn sample<R: Rng + ?Sized>(&self, lambda: f64, rng: &mut R) -> f64 {
        let mut p0 = [0.0];
        exp_neg_into(&[lambda], &mut p0);
        self.sample_with(lambda, p0[0], rng)
    }

    /// Each mean of `image` replaced by a Poisson variate of it plus, when `read_noise` > 0,
    /// `read_noise` times a standard normal (Poisson then normal, pixel by pixel, from `rng`);
    /// `scratch` (as long as `image`) takes the e^−λ of the inversions, computed together.
    pub(crate) fn read_out<R: Rng + ?Sized>(
        &self,
        image: &mut [f64],
        scratch: &mut [f64],
        read_noise: f64,
        rng: &mut R,
    ) {
        exp_neg_into(image, scratch);
        for (v, &p0) in image.iter_mut().zip(scratch.iter()) {
            let mut e = self.sample_with(*v, p0, rng);
            if read_noise > 0.0 {
                let z: f64 = rng.sample(StandardNormal);
                e += read_noise * z;
            }
            *v = e;
        }
    }

    /// One Poisson(λ) variate; `p0` is e^−λ where λ < 10 (unused above).
    #[inline]
    fn sample_with<R: Rng + ?Sized>(&self, lambda: f64, p0: f64, rng: &mut R) -> f64 {
        if lambda.is_nan() || lambda <= 0.0 {
            0.0
        } else if lambda < PTRS_FROM {
            self.inversion(lambda, p0, rng)
        } else {
            self.ptrs(lambda, rng)
        }
    }

    #[inline]
    fn inversion<R: Rng + ?Sized>(&self, lambda: f64, p0: f64, rng: &mut R) -> f64 {
        // With λ < 10, F(k) is within rounding of 1 well before k = 150 (the tail beyond is below
        // 1e-90); a U above the rounded F (probability ~1e-16) is drawn again rather than looping.
        const K_MAX: usize = 150;
        loop {
            let u = uniform(rng);
            let (mut k, mut p, mut f) = (0usize, p0, p0);
            while u > f && k < K_MAX {
                k += 1;
                p *= lambda * self.inverse[k];
                f += p;
            }
            if u <= f {
                return k as f64;
            }
        }
    }

    #[inline]
    fn ptrs<R: Rng + ?Sized>(&self, lambda: f64, rng: &mut R) -> f64 {
        let slam = lambda.sqrt();
        let b = 0.931 + 2.53 * slam;
        let a = -0.059 + 0.02483 * b;
        let inv_alpha = 1.1239 + 1.1328 / (b - 3.4);
        let vr = 0.9277 - 3.6224 / (b - 2.0);
        let mut log_lambda = f64::NAN; // only if the squeeze fails
        loop {
            let u = uniform(rng) - 0.5;
            let v = uniform(rng);
            let us = 0.5 - u.abs();
            let k = ((2.0 * a / us + b) * u + lambda + 0.43).floor();
            if us >= 0.07 && v <= vr {
                return k;
            }
            if k < 0.0 || (us < 0.013 && v > us) {
                continue;
            }
            if log_lambda.is_nan() {
                log_lambda = lambda.ln();
            }
            // ln V + ln(1/α) − ln(a/us² + b) ≤ −λ + k ln λ − ln k!, with one logarithm
            // (ln 0 = −∞ accepts).
            if (v * inv_alpha / (a / (us * us) + b)).ln()
                <= -lambda + k * log_lambda - self.ln_factorial(k)
            {
                return k;
            }
        }
    }
}

/// out_i = e^−min(λ_i, 10) (λ_i ≤ 0 or NaN gives e⁰ = 1): the inversion's P(0), for a
/// whole image in one branch-free loop. 2^n e^r with n = round(x / ln 2), r = x − n ln 2
/// (|r| ≤ ln 2 / 2, a two-part ln 2) and e^r by its Taylor series to r¹³ (remainder < 5e-18):
/// within 3e-16 relative of libm's `exp` (tested).
#[allow(clippy::excessive_precision)] // fdlibm's split of ln 2, digit for digit
#[allow(clippy::manual_clamp)] // max then min, not clamp: a NaN mean maps to 0, not NaN
fn exp_neg_into(lambda: &[f64], out: &mut [f64]) {
    /// 1/k!, k = 0 … 13.
    const INV_FACTORIAL: [f64; 14] = {
        let mut t = [1.0; 14];
        let mut k = 1;
        while k < 14 {
            t[k] = t[k - 1] / k as f64;
            k += 1;
        }
        t
    };
    const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    for (o, &l) in out.iter_mut().zip(lambda) {
        let x = -(l.max(0.0).min(PTRS_FROM));
        let t = x * std::f64::consts::LOG2_E + MAGIC;
        let n = t - MAGIC;
        let r = (x - n * LN2_HI) - n * LN2_LO;
        let mut p = INV_FACTORIAL[13];
        for &c in INV_FACTORIAL[..13].iter().rev() {
            p = p * r + c;
        }
        // 2^n from the low bits of t (n ∈ [−15, 0]).
        let scale = f64::from_bits(t.to_bits().wrapping_add(1023) << 52);
        *o = p * scale;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// ln k! by direct summation.
    fn ln_fact(k: u64) -> f64 {
        (1..=k).map(|i| (i as f64).ln()).sum()
    }

    #[test]
    fn exp_neg_matches_libm() {
        let l: Vec<f64> = (0..=100_000).map(|i| i as f64 * 1e-4).collect();
        let mut out = vec![0.0; l.len()];
        exp_neg_into(&l, &mut out);
        let worst = l
            .iter()
            .zip(&out)
            .map(|(&l, &o)| (o / (-l).exp() - 1.0).abs())
            .fold(0.0f64, f64::max);
        println!("e^−λ on [0, 10]: largest relative error {worst:.2e}");
        assert!(worst < 3e-16, "{worst}");
        let mut o = [0.0; 3];
        exp_neg_into(&[-1.0, f64::NAN, 50.0], &mut o);
        assert_eq!(o[0], 1.0);
        assert_eq!(o[1], 1.0);
        assert!((o[2] / (-10f64).exp() - 1.0).abs() < 3e-16);
    }

    #[test]
    fn stirling_matches_the_sum() {
        let s = PoissonSampler::new();
        for k in [256u64, 300, 1000, 5000] {
            let e = (s.ln_factorial(k as f64) - ln_fact(k)).abs() / ln_fact(k);
            assert!(e < 1e-13, "{k}: {e}");
        }
        assert_eq!(s.ln_factorial(0.0), 0.0);
        assert!((s.ln_factorial(10.0) - 3_628_800f64.ln()).abs() < 1e-12);
    }

    /// Mean, variance and third central moment of n samples against λ, λ, λ, each within 5
    /// standard errors (the standard error of the sample variance of a Poisson is
    /// sqrt((λ + 2λ²)/n), of the third moment about sqrt((λ + 18λ² + 6λ³)/n)), and the
    /// frequencies of k against the pmf by a χ² test on the cells with expected count ≥ 20.
    #[test]
    fn moments_and_frequencies_match_the_poisson_law() {
        let s = PoissonSampler::new();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        for lambda in [
            1e-3, 0.1, 0.5, 1.0, 3.7, 9.99, 10.0, 10.5, 25.0, 140.0, 1000.0, 1e5,
        ] {
            let n = 200_000;
            let xs: Vec<f64> = (0..n).map(|_| s.sample(lambda, &mut rng)).collect();
            assert!(xs.iter().all(|&x| x >= 0.0 && x.fract() == 0.0));
            let nf = n as f64;
            let mean = xs.iter().sum::<f64>() / nf;
            let m2 = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (nf - 1.0);
            let m3 = xs.iter().map(|x| (x - mean).powi(3)).sum::<f64>() / nf;
            let se_mean = (lambda / nf).sqrt();
            let se_var = ((lambda + 2.0 * lambda * lambda) / nf).sqrt();
            let se_m3 = ((lambda + 18.0 * lambda * lambda + 6.0 * lambda.powi(3)) / nf).sqrt();
            println!(
                "λ = {lambda}: mean {mean:.5} ({:+.2} σ), variance {m2:.5} ({:+.2} σ), third moment {m3:.4} ({:+.2} σ)",
                (mean - lambda) / se_mean,
                (m2 - lambda) / se_var,
                (m3 - lambda) / se_m3
            );
            assert!(
                (mean - lambda).abs() < 5.0 * se_mean,
                "λ = {lambda}: mean {mean}"
            );
            assert!(
                (m2 - lambda).abs() < 5.0 * se_var,
                "λ = {lambda}: variance {m2}"
            );
            assert!((m3 - lambda).abs() < 5.0 * se_m3, "λ = {lambda}: m3 {m3}");
            // χ² on the pmf, cells of expected count >= 20, the rest pooled into two tails.
            if lambda <= 1000.0 {
                let lo = (lambda - 8.0 * lambda.sqrt() - 5.0).max(0.0) as u64;
                let hi = (lambda + 8.0 * lambda.sqrt() + 10.0) as u64;
                let pmf = |k: u64| (-lambda + k as f64 * lambda.ln() - ln_fact(k)).exp();
                let (mut chi2, mut dof) = (0.0, 0usize);
                let (mut pooled_e, mut pooled_o) = (0.0, 0.0);
                for k in lo..=hi {
                    let e = pmf(k) * nf;
                    let o = xs.iter().filter(|&&x| x == k as f64).count() as f64;
                    if e >= 20.0 {
                        chi2 += (o - e).powi(2) / e;
                        dof += 1;
                    } else {
                        pooled_e += e;
                        pooled_o += o;
                    }
                }
                if pooled_e >= 20.0 {
                    chi2 += (pooled_o - pooled_e).powi(2) / pooled_e;
                    dof += 1;
                }
                // χ² with d cells: mean d − 1, sd sqrt(2(d − 1)); 5 sd above the mean.
                let bound = dof as f64 + 5.0 * (2.0 * dof as f64).sqrt() + 5.0;
                println!("    χ² = {chi2:.1} on {dof} cells (bound {bound:.1})");
                assert!(chi2 < bound, "λ = {lambda}: χ² {chi2} on {dof} cells");
            }
        }
        assert_eq!(s.sample(0.0, &mut rng), 0.0);
        assert_eq!(s.sample(-1.0, &mut rng), 0.0);
        assert_eq!(s.sample(f64::NAN, &mut rng), 0.0);
    }
}
