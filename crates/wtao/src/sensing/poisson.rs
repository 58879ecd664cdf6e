//! Exact Poisson sampling for the detector's photon noise, and the read-out of a whole image
//! (Poisson counts plus Gaussian read noise), costing a few uniforms per pixel whatever the mean.
//!
//! - small means: **inversion by sequential search** (one uniform U; the smallest k with
//!   F(k) = Σ_{i ≤ k} e^{−λ} λⁱ / i! ≥ U), about λ + 1 multiplies and adds and one `exp`;
//! - large means: **PTRS**, Hörmann's transformed rejection with squeeze (W. Hörmann 1993, "The
//!   transformed rejection method for generating Poisson random variables", Insurance:
//!   Mathematics and Economics 12, 39–45), the method numpy uses: two uniforms per trial, about
//!   1.1 trials per sample, the squeeze accepting from about a third of them near λ = 10 to most
//!   at large λ, the others costing a logarithm or two.
//!
//! One variate ([`PoissonSampler::sample`], the tests' reference) switches at λ = 10. A read-out
//! ([`PoissonSampler::read_out`]) switches at λ = 32: its inversions run eight pixels together
//! in two AVX2 registers (the searches advance in step until the last one stops; the same
//! operations as the scalar search, so the same counts), which up to a few tens costs less per
//! pixel than one PTRS variate, and its uniforms, e^−λ and read-noise normals are computed for
//! the whole image in vectorized loops: the normals by Box–Muller, √(−2 ln u₁)(cos 2πu₂,
//! sin 2πu₂), with [`crate::math::ln_into_isa`] and [`crate::math::sin_cos_into_isa`].
//!
//! All are exact up to floating-point rounding (no normal approximation at any λ). Uniforms are
//! the top 53 bits of one `u64`, in [0, 1) (Box–Muller's u₁ is 1 − U, in (0, 1]).

use rand::Rng;

use crate::simd::{Isa, IsaKind};

/// Below this mean, inversion; at and above it, PTRS (Hörmann's method needs λ ≥ 10): one
/// variate at a time ([`PoissonSampler::sample`], the tests' reference).
#[cfg(test)]
const PTRS_FROM: f64 = 10.0;

/// The same limit for a whole read-out ([`PoissonSampler::read_out`]), whose inversions run four
/// or eight pixels together and cost less per step than one PTRS variate up to a few tens.
const INVERSION_BELOW: f64 = 32.0;

/// The largest λ whose e^−λ [`exp_neg_into`] computes (it gives e^−64 above).
const EXP_NEG_MAX: f64 = 64.0;

/// ln k! for k < `LOG_FACTORIAL_TABLE`, tabulated; beyond, Stirling's series.
const LOG_FACTORIAL_TABLE: usize = 256;

/// Tabulated ln k! for small k, built once per sampler.
#[derive(Debug, Clone)]
pub(crate) struct PoissonSampler {
    log_factorial: Vec<f64>,
    /// 1/k for k < `LOG_FACTORIAL_TABLE` (the inversion's recurrence without a division).
    inverse: Vec<f64>,
    /// [`read_out`](Self::read_out)'s limit between inversion and PTRS (≤ `EXP_NEG_MAX`).
    pub(crate) inversion_below: f64,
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
            inversion_below: INVERSION_BELOW,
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
    /// `read_noise` times a standard normal, drawing from `rng` in this order: one `u64` per
    /// pixel for the inversions (used or not), two per pair of pixels for the normals (Box–Muller),
    /// then, pixel by pixel, whatever the means ≥ 10 (PTRS) and the inversions' rare redraws
    /// need. `scratch` is reused from call to call; `isa` (from [`Isa::detect`] or a lower one)
    /// chooses the vectorized code, every instruction set giving the same counts.
    pub(crate) fn read_out<R: Rng + ?Sized>(
        &self,
        isa: Isa,
        image: &mut [f64],
        scratch: &mut Readout,
        read_noise: f64,
        rng: &mut R,
    ) {
        let n = image.len();
        let pairs = if read_noise > 0.0 { n.div_ceil(2) } else { 0 };
        let s = scratch;
        s.resize(n, pairs);
        // SAFETY: the u64s' bytes, in place (any bytes are a valid u64).
        let bytes = unsafe {
            std::slice::from_raw_parts_mut(s.words.as_mut_ptr().cast::<u8>(), s.words.len() * 8)
        };
        rng.fill_bytes(bytes);
        for w in s.words.iter_mut() {
            *w = u64::from_le(*w);
        }
        let (wp, wn) = s.words.split_at(n);
        match isa.kind() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `Isa` of this kind exists only where detection found AVX2
            // and FMA (`crate::simd`).
            IsaKind::Avx2 | IsaKind::Avx512 => unsafe {
                prepare_avx2(
                    self.inversion_below,
                    image,
                    wp,
                    wn,
                    &mut s.lambda,
                    &mut s.p0,
                    &mut s.u,
                    &mut s.x,
                    &mut s.theta,
                );
                inversions_avx2(&s.lambda, &s.p0, &s.u, &self.inverse, &mut s.counts);
            },
            _ => {
                prepare::<false>(
                    self.inversion_below,
                    image,
                    wp,
                    wn,
                    &mut s.lambda,
                    &mut s.p0,
                    &mut s.u,
                    &mut s.x,
                    &mut s.theta,
                );
                for i in 0..n {
                    s.counts[i] = inversion_from(s.lambda[i], s.p0[i], s.u[i], &self.inverse);
                }
            }
        }
        // The means the inversions left out (PTRS), listed without a branch per pixel.
        let mut m = 0;
        for (i, &v) in image.iter().enumerate() {
            s.bright[m] = i as u32;
            m += (v >= self.inversion_below) as usize;
        }
        for &i in &s.bright[..m] {
            s.counts[i as usize] = self.ptrs(image[i as usize], rng);
        }
        // The inversions to draw again (about one pixel in 10¹⁶).
        if s.counts.iter().fold(false, |a, &c| a | (c < 0.0)) {
            for (c, &l) in s.counts.iter_mut().zip(&s.lambda) {
                if *c < 0.0 {
                    let mut p0 = [0.0];
                    exp_neg_into(&[l], &mut p0);
                    *c = self.inversion(l, p0[0], rng);
                }
            }
        }
        if pairs == 0 {
            image.copy_from_slice(&s.counts);
            return;
        }
        // Box–Muller: √(−2 ln u₁) (cos 2πu₂, sin 2πu₂), u₁ ∈ (0, 1], u₂ ∈ [0, 1): pair i's
        // cosine normal to pixel i, its sine normal to pixel `pairs` + i.
        crate::math::ln_into_isa(isa, &s.x, &mut s.ln);
        crate::math::sin_cos_into_isa(isa, &s.theta, &mut s.sin, &mut s.cos);
        match isa.kind() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            IsaKind::Avx2 | IsaKind::Avx512 => unsafe {
                add_normals_avx2(image, &s.counts, read_noise, &mut s.ln, &s.sin, &s.cos)
            },
            _ => add_normals(image, &s.counts, read_noise, &mut s.ln, &s.sin, &s.cos),
        }
    }

    /// One Poisson(λ) variate; `p0` is e^−λ where λ < 10 (unused above).
    #[cfg(test)]
    fn sample_with<R: Rng + ?Sized>(&self, lambda: f64, p0: f64, rng: &mut R) -> f64 {
        if lambda.is_nan() || lambda <= 0.0 {
            0.0
        } else if lambda < PTRS_FROM {
            self.inversion(lambda, p0, rng)
        } else {
            self.ptrs(lambda, rng)
        }
    }

    /// Inversion with uniforms from `rng`, drawn again in the rare case
    /// [`inversion_from`] gives up.
    #[inline]
    fn inversion<R: Rng + ?Sized>(&self, lambda: f64, p0: f64, rng: &mut R) -> f64 {
        loop {
            let k = inversion_from(lambda, p0, uniform(rng), &self.inverse);
            if k >= 0.0 {
                return k;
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
            let k = floor((2.0 * a / us + b) * u + lambda + 0.43);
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

/// ⌊x⌋ for |x| < 2⁶³ without a libm call (baseline x86-64 has no rounding instruction).
#[inline(always)]
fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

/// With λ < 32 (the read-out's limit), F(k) is within rounding of 1 well before k = 150 (the
/// tail beyond is below 1e-50); a U above the rounded F (probability ~1e-16) is drawn again rather than looping.
const K_MAX: usize = 150; // even: the vectorized search takes two steps at a time

/// The smallest k with F(k) = Σ_{i ≤ k} e^{−λ} λⁱ / i! ≥ `u` (sequential search from k = 0;
/// `p0` = e^−λ, `inverse` the table of 1/k), or −1 if `u` is above F(`K_MAX`) as rounded (the
/// caller draws again). λ = 0 (`p0` = 1) gives 0.
#[inline(always)]
fn inversion_from(lambda: f64, p0: f64, u: f64, inverse: &[f64]) -> f64 {
    let (mut k, mut p, mut f) = (0usize, p0, p0);
    while u > f && k < K_MAX {
        k += 1;
        p *= lambda * inverse[k];
        f += p;
    }
    if u <= f { k as f64 } else { -1.0 }
}

/// One read-out's scratch, sized by [`PoissonSampler::read_out`] to its image.
#[derive(Debug, Clone, Default)]
pub(crate) struct Readout {
    /// The uniforms' `u64`s: one per pixel, then two per pair of pixels for the normals.
    words: Vec<u64>,
    /// Per pixel: the mean if it is in (0, 10) (the inversion's), else 0; e^−that; the
    /// inversion's uniform; the counts.
    lambda: Vec<f64>,
    p0: Vec<f64>,
    u: Vec<f64>,
    counts: Vec<f64>,
    /// Per pair: Box–Muller's u₁ ∈ (0, 1] and its logarithm, 2πu₂ and its sine and cosine.
    x: Vec<f64>,
    ln: Vec<f64>,
    theta: Vec<f64>,
    sin: Vec<f64>,
    cos: Vec<f64>,
    /// The pixels left to PTRS.
    bright: Vec<u32>,
}

impl Readout {
    fn resize(&mut self, n: usize, pairs: usize) {
        self.words.resize(n + 2 * pairs, 0);
        for v in [
            &mut self.lambda,
            &mut self.p0,
            &mut self.u,
            &mut self.counts,
        ] {
            v.resize(n, 0.0);
        }
        for v in [
            &mut self.x,
            &mut self.ln,
            &mut self.theta,
            &mut self.sin,
            &mut self.cos,
        ] {
            v.resize(pairs, 0.0);
        }
        self.bright.resize(n, 0);
    }
}

/// 2⁻⁵³: a `u64`'s top 53 bits times this are a uniform in [0, 1).
const TWO_M53: f64 = 1.0 / (1u64 << 53) as f64;

/// The read-out's elementwise part before the searches: the inversions' means (0 where the
/// mean is not in (0, 10), NaN included), their e^−λ and uniforms from `wp` (one per pixel), and
/// Box–Muller's u₁ ∈ (0, 1] and 2πu₂ from `wn` (two per pair).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn prepare<const FMA: bool>(
    below: f64,
    image: &[f64],
    wp: &[u64],
    wn: &[u64],
    lambda: &mut [f64],
    p0: &mut [f64],
    u: &mut [f64],
    x: &mut [f64],
    theta: &mut [f64],
) {
    for (l, &v) in lambda.iter_mut().zip(image) {
        *l = if v > 0.0 && v < below { v } else { 0.0 };
    }
    exp_neg_kernel::<FMA>(lambda, p0);
    for (u, &w) in u.iter_mut().zip(wp) {
        *u = unit(w);
    }
    for ((x, t), w) in x.iter_mut().zip(theta.iter_mut()).zip(wn.chunks_exact(2)) {
        // 1 − U: in (0, 1], so that ln u₁ is finite.
        *x = 1.0 - unit(w[0]);
        *t = unit(w[1]) * std::f64::consts::TAU;
    }
}

/// (w >> 11) · 2⁻⁵³, the same uniform as [`uniform`], without a 64-bit integer conversion
/// (which AVX2 lacks): the top 52 bits as the mantissa of a number in [1, 2), minus 1, plus
/// the 53rd bit's 2⁻⁵³. Both terms and their sum are exact.
#[inline(always)]
fn unit(w: u64) -> f64 {
    let hi = f64::from_bits((w >> 12) | 0x3ff0_0000_0000_0000) - 1.0;
    let lo = if w & (1 << 11) != 0 { TWO_M53 } else { 0.0 };
    hi + lo
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn prepare_avx2(
    below: f64,
    image: &[f64],
    wp: &[u64],
    wn: &[u64],
    lambda: &mut [f64],
    p0: &mut [f64],
    u: &mut [f64],
    x: &mut [f64],
    theta: &mut [f64],
) {
    prepare::<true>(below, image, wp, wn, lambda, p0, u, x, theta)
}

/// image = counts + σ √(−2 ln u₁) × (cos 2πu₂ for the first `pairs` pixels, sin 2πu₂ for the
/// rest), `ln` holding ln u₁ (overwritten by the radius).
#[inline(always)]
fn add_normals(
    image: &mut [f64],
    counts: &[f64],
    read_noise: f64,
    ln: &mut [f64],
    sin: &[f64],
    cos: &[f64],
) {
    for r in ln.iter_mut() {
        *r = read_noise * (-2.0 * *r).sqrt();
    }
    let pairs = ln.len();
    let (first, second) = image.split_at_mut(pairs);
    let (c1, c2) = counts.split_at(pairs);
    for (((v, &c), &r), &cs) in first.iter_mut().zip(c1).zip(ln.iter()).zip(cos) {
        *v = c + r * cs;
    }
    for (((v, &c), &r), &sn) in second.iter_mut().zip(c2).zip(ln.iter()).zip(sin) {
        *v = c + r * sn;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn add_normals_avx2(
    image: &mut [f64],
    counts: &[f64],
    read_noise: f64,
    ln: &mut [f64],
    sin: &[f64],
    cos: &[f64],
) {
    add_normals(image, counts, read_noise, ln, sin, cos)
}

/// [`inversion_from`] for every pixel, eight at a time in two AVX2 registers: the searches
/// advance together (per register one multiply and one add per step for its four, the exit
/// tested every second step) until the last of them stops, each lane's count growing only while
/// its uniform is above its F. The same operations in the same order as the scalar search, so
/// the same counts.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn inversions_avx2(
    lambda: &[f64],
    p0: &[f64],
    u: &[f64],
    inverse: &[f64],
    counts: &mut [f64],
) {
    use std::arch::x86_64::*;
    let n = lambda.len();
    assert!(p0.len() == n && u.len() == n && counts.len() == n && inverse.len() > K_MAX);
    let full = n / 8 * 8;
    // SAFETY: every load and store is at i + 0..8 ≤ full ≤ n, the lengths checked above, and
    // `inverse` is read at steps ≤ K_MAX < its length.
    unsafe {
        // 2⁵² as bits and as f64: an integer k < 2⁵² or'ed into its mantissa, minus 2⁵², is k.
        let magic_bits = _mm256_set1_epi64x(0x4330_0000_0000_0000);
        let magic = _mm256_set1_pd(4_503_599_627_370_496.0);
        let minus_one = _mm256_set1_pd(-1.0);
        for i in (0..full).step_by(8) {
            let ld = |v: &[f64], o: usize| _mm256_loadu_pd(v.as_ptr().add(i + o));
            let (la, lb) = (ld(lambda, 0), ld(lambda, 4));
            let (ua, ub) = (ld(u, 0), ld(u, 4));
            let (mut pa, mut pb) = (ld(p0, 0), ld(p0, 4));
            let (mut fa, mut fb) = (pa, pb);
            // Counts as integers: a true comparison is all ones, −1, subtracted.
            let (mut ka, mut kb) = (_mm256_setzero_si256(), _mm256_setzero_si256());
            let mut step = 0;
            // Two steps per test of the exit (a lane that stops at the first stays stopped:
            // F only grows).
            loop {
                let aa = _mm256_cmp_pd::<_CMP_GT_OQ>(ua, fa);
                let ab = _mm256_cmp_pd::<_CMP_GT_OQ>(ub, fb);
                if _mm256_movemask_pd(_mm256_or_pd(aa, ab)) == 0 || step == K_MAX {
                    break;
                }
                ka = _mm256_sub_epi64(ka, _mm256_castpd_si256(aa));
                kb = _mm256_sub_epi64(kb, _mm256_castpd_si256(ab));
                let r = _mm256_set1_pd(*inverse.get_unchecked(step + 1));
                pa = _mm256_mul_pd(pa, _mm256_mul_pd(la, r));
                pb = _mm256_mul_pd(pb, _mm256_mul_pd(lb, r));
                fa = _mm256_add_pd(fa, pa);
                fb = _mm256_add_pd(fb, pb);
                let aa = _mm256_cmp_pd::<_CMP_GT_OQ>(ua, fa);
                let ab = _mm256_cmp_pd::<_CMP_GT_OQ>(ub, fb);
                ka = _mm256_sub_epi64(ka, _mm256_castpd_si256(aa));
                kb = _mm256_sub_epi64(kb, _mm256_castpd_si256(ab));
                let r = _mm256_set1_pd(*inverse.get_unchecked(step + 2));
                pa = _mm256_mul_pd(pa, _mm256_mul_pd(la, r));
                pb = _mm256_mul_pd(pb, _mm256_mul_pd(lb, r));
                fa = _mm256_add_pd(fa, pa);
                fb = _mm256_add_pd(fb, pb);
                step += 2;
            }
            let to_f64 =
                |k| _mm256_sub_pd(_mm256_castsi256_pd(_mm256_or_si256(k, magic_bits)), magic);
            let (mut ca, mut cb) = (to_f64(ka), to_f64(kb));
            if step == K_MAX {
                // Lanes still above F(K_MAX): −1, drawn again by the caller.
                ca = _mm256_blendv_pd(ca, minus_one, _mm256_cmp_pd::<_CMP_GT_OQ>(ua, fa));
                cb = _mm256_blendv_pd(cb, minus_one, _mm256_cmp_pd::<_CMP_GT_OQ>(ub, fb));
            }
            _mm256_storeu_pd(counts.as_mut_ptr().add(i), ca);
            _mm256_storeu_pd(counts.as_mut_ptr().add(i + 4), cb);
        }
    }
    for i in full..n {
        counts[i] = inversion_from(lambda[i], p0[i], u[i], inverse);
    }
}

/// out_i = e^−min(λ_i, 64) (λ_i ≤ 0 or NaN gives e⁰ = 1): the inversion's P(0), for a
/// whole image in one branch-free loop. 2^n e^r with n = round(x / ln 2), r = x − n ln 2
/// (|r| ≤ ln 2 / 2, a two-part ln 2) and e^r by its Taylor series to r¹³ (remainder < 5e-18):
/// within 3e-16 relative of libm's `exp` (tested).
fn exp_neg_into(lambda: &[f64], out: &mut [f64]) {
    exp_neg_kernel::<false>(lambda, out)
}

/// The body of [`exp_neg_into`], inlined into its callers' instruction sets; `FMA` fuses the
/// series' multiply-adds (where the caller was compiled with FMA).
#[inline(always)]
#[allow(clippy::excessive_precision)] // fdlibm's split of ln 2, digit for digit
#[allow(clippy::manual_clamp)] // max then min, not clamp: a NaN mean maps to 0, not NaN
fn exp_neg_kernel<const FMA: bool>(lambda: &[f64], out: &mut [f64]) {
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
        let x = -(l.max(0.0).min(EXP_NEG_MAX));
        let t = x * std::f64::consts::LOG2_E + MAGIC;
        let n = t - MAGIC;
        let r = (x - n * LN2_HI) - n * LN2_LO;
        let mut p = INV_FACTORIAL[13];
        for &c in INV_FACTORIAL[..13].iter().rev() {
            p = if FMA { p.mul_add(r, c) } else { p * r + c };
        }
        // 2^n from the low bits of t (n ∈ [−93, 0]).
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
        let l: Vec<f64> = (0..=640_000).map(|i| i as f64 * 1e-4).collect();
        let mut out = vec![0.0; l.len()];
        exp_neg_into(&l, &mut out);
        let worst = l
            .iter()
            .zip(&out)
            .map(|(&l, &o)| (o / (-l).exp() - 1.0).abs())
            .fold(0.0f64, f64::max);
        println!("e^−λ on [0, 64]: largest relative error {worst:.2e}");
        assert!(worst < 3e-16, "{worst}");
        let mut o = [0.0; 3];
        exp_neg_into(&[-1.0, f64::NAN, 500.0], &mut o);
        assert_eq!(o[0], 1.0);
        assert_eq!(o[1], 1.0);
        assert!((o[2] / (-64f64).exp() - 1.0).abs() < 3e-16);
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

    /// Mean, variance and third central moment of the samples `xs` against λ, λ, λ, each within 5
    /// standard errors (the standard error of the sample variance of a Poisson is
    /// sqrt((λ + 2λ²)/n), of the third moment about sqrt((λ + 18λ² + 6λ³)/n)), and (λ ≤ 1000) the
    /// frequencies of k against the pmf by a χ² test on the cells with expected count ≥ 20.
    /// Pearson's χ² over cells of (observed, expected) counts, those expected below 20 pooled
    /// into one, below 5 standard deviations above its mean (d cells: mean d − 1, sd
    /// sqrt(2(d − 1))).
    fn assert_chi2(cells: impl Iterator<Item = (f64, f64)>, what: &str) {
        let (mut chi2, mut dof) = (0.0, 0usize);
        let (mut pooled_e, mut pooled_o) = (0.0, 0.0);
        for (o, e) in cells {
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
        let bound = dof as f64 + 5.0 * (2.0 * dof as f64).sqrt() + 5.0;
        println!("    χ² = {chi2:.1} on {dof} cells (bound {bound:.1})");
        assert!(chi2 < bound, "{what}: χ² {chi2} on {dof} cells");
    }

    fn check_poisson_law(xs: &[f64], lambda: f64, what: &str) {
        assert!(
            xs.iter().all(|&x| x >= 0.0 && x.fract() == 0.0),
            "{what}: not counts"
        );
        let nf = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / nf;
        let m2 = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (nf - 1.0);
        let m3 = xs.iter().map(|x| (x - mean).powi(3)).sum::<f64>() / nf;
        let se_mean = (lambda / nf).sqrt();
        let se_var = ((lambda + 2.0 * lambda * lambda) / nf).sqrt();
        let se_m3 = ((lambda + 18.0 * lambda * lambda + 6.0 * lambda.powi(3)) / nf).sqrt();
        println!(
            "{what} λ = {lambda}: mean {mean:.5} ({:+.2} σ), variance {m2:.5} ({:+.2} σ), third moment {m3:.4} ({:+.2} σ)",
            (mean - lambda) / se_mean,
            (m2 - lambda) / se_var,
            (m3 - lambda) / se_m3
        );
        assert!(
            (mean - lambda).abs() < 5.0 * se_mean,
            "{what} λ = {lambda}: mean {mean}"
        );
        assert!(
            (m2 - lambda).abs() < 5.0 * se_var,
            "{what} λ = {lambda}: variance {m2}"
        );
        assert!(
            (m3 - lambda).abs() < 5.0 * se_m3,
            "{what} λ = {lambda}: m3 {m3}"
        );
        // χ² on the pmf, cells of expected count >= 20, the rest pooled.
        if lambda <= 1000.0 {
            let lo = (lambda - 8.0 * lambda.sqrt() - 5.0).max(0.0) as u64;
            let hi = (lambda + 8.0 * lambda.sqrt() + 10.0) as u64;
            let pmf = |k: u64| (-lambda + k as f64 * lambda.ln() - ln_fact(k)).exp();
            let mut counts = std::collections::HashMap::new();
            for &x in xs {
                *counts.entry(x as u64).or_insert(0usize) += 1;
            }
            assert_chi2(
                (lo..=hi).map(|k| (*counts.get(&k).unwrap_or(&0) as f64, pmf(k) * nf)),
                &format!("{what} λ = {lambda}"),
            );
        }
    }

    #[test]
    fn moments_and_frequencies_match_the_poisson_law() {
        let s = PoissonSampler::new();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        for lambda in [
            1e-3, 0.1, 0.5, 1.0, 3.7, 9.99, 10.0, 10.5, 25.0, 140.0, 1000.0, 1e5,
        ] {
            let xs: Vec<f64> = (0..200_000).map(|_| s.sample(lambda, &mut rng)).collect();
            check_poisson_law(&xs, lambda, "sample");
        }
        assert_eq!(s.sample(0.0, &mut rng), 0.0);
        assert_eq!(s.sample(-1.0, &mut rng), 0.0);
        assert_eq!(s.sample(f64::NAN, &mut rng), 0.0);
    }

    /// The instruction sets this CPU can run, baseline first.
    fn isas() -> Vec<Isa> {
        Isa::available()
    }

    /// `calls` read-outs of `means` (one stream), per pixel position the values in order.
    fn read_outs(
        isa: Isa,
        means: &[f64],
        read_noise: f64,
        calls: usize,
        seed: u64,
    ) -> Vec<Vec<f64>> {
        let s = PoissonSampler::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut scratch = Readout::default();
        let mut per_pixel = vec![Vec::with_capacity(calls); means.len()];
        let mut image = means.to_vec();
        for _ in 0..calls {
            image.copy_from_slice(means);
            s.read_out(isa, &mut image, &mut scratch, read_noise, &mut rng);
            for (v, x) in per_pixel.iter_mut().zip(&image) {
                v.push(*x);
            }
        }
        per_pixel
    }

    #[test]
    fn unit_is_the_top_53_bits() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut words: Vec<u64> = (0..100_000).map(|_| rng.next_u64()).collect();
        words.extend([0, u64::MAX, 1 << 11, 1 << 12, (1 << 11) - 1, 1 << 63]);
        for w in words {
            assert_eq!(unit(w), (w >> 11) as f64 * TWO_M53, "{w:#x}");
        }
        assert_eq!(unit(u64::MAX), 1.0 - TWO_M53);
    }

    /// The read-out's counts (no read noise) follow the Poisson law at every mean, the small
    /// ones of the inversions and both sides of the switch to PTRS included, on an image whose
    /// length (67) leaves a partial group of eight and a partial register of four; every
    /// instruction set, and the same counts from each.
    #[test]
    fn read_out_counts_match_the_poisson_law() {
        let lambdas = [
            1e-3, 0.05, 0.3, 1.0, 3.7, 9.99, 10.0, 20.0, 31.99, 32.0, 50.0, 140.0,
        ];
        let n = 67;
        for (i, &lambda) in lambdas.iter().enumerate() {
            let mut first: Option<Vec<Vec<f64>>> = None;
            for isa in isas() {
                let px = read_outs(isa, &vec![lambda; n], 0.0, 3000, 100 + i as u64);
                let xs: Vec<f64> = px.iter().flatten().copied().collect();
                check_poisson_law(&xs, lambda, &format!("read-out ({})", isa.name()));
                match &first {
                    None => first = Some(px),
                    Some(f) => assert!(
                        f == &px,
                        "λ = {lambda}: {} differs from baseline",
                        isa.name()
                    ),
                }
            }
        }
    }

    /// Each pixel of an image of mixed means (dark, tiny, moderate, either side of 32, bright,
    /// and non-finite or negative ones, which read 0) follows its own Poisson law: the
    /// eight-lane searches stop per lane.
    #[test]
    fn read_out_of_mixed_means_matches_each_pixels_law() {
        let means = [
            0.02,
            7.5,
            45.0,
            0.0,
            2.0,
            31.0,
            12.0,
            0.4,
            300.0,
            1e-3,
            5.0,
            f64::NAN,
            -3.0,
            33.0,
            0.9,
            18.0,
            1.5,
            64.0,
            9.0,
        ];
        for isa in isas() {
            let px = read_outs(isa, &means, 0.0, 40_000, 9);
            for (&m, xs) in means.iter().zip(&px) {
                if m > 0.0 {
                    check_poisson_law(xs, m, &format!("mixed ({})", isa.name()));
                } else {
                    assert!(xs.iter().all(|&x| x == 0.0), "mean {m}");
                }
            }
        }
    }

    /// The read noise alone (dark pixels): standard normal times σ. Mean, variance, third and
    /// fourth moments within 5 standard errors, and a χ² on cells of width σ/4 over ±5σ plus
    /// the two tails (those expecting fewer than 20 pooled), the cells' probabilities by
    /// Simpson's rule on the density.
    #[test]
    fn read_noise_is_normal() {
        let sigma = 2.5;
        for isa in isas() {
            // An odd length: the last pixel takes half a Box–Muller pair.
            let px = read_outs(isa, &[0.0; 37], sigma, 8000, 77);
            let z: Vec<f64> = px.iter().flatten().map(|x| x / sigma).collect();
            let nf = z.len() as f64;
            let m = |p: i32| z.iter().map(|x| x.powi(p)).sum::<f64>() / nf;
            let (m1, m2, m3, m4) = (m(1), m(2), m(3), m(4));
            // Standard errors of the raw moments of N(0, 1): sqrt(E z^2p − (E z^p)²) / sqrt(n).
            let se = |var: f64| (var / nf).sqrt();
            println!(
                "{}: mean {m1:+.5}, variance {m2:.5}, m3 {m3:+.5}, m4 {m4:.5} ({} samples)",
                isa.name(),
                z.len()
            );
            assert!(m1.abs() < 5.0 * se(1.0), "mean {m1}");
            assert!((m2 - 1.0).abs() < 5.0 * se(2.0), "variance {m2}");
            assert!(m3.abs() < 5.0 * se(15.0), "m3 {m3}");
            assert!((m4 - 3.0).abs() < 5.0 * se(96.0), "m4 {m4}");
            let pdf = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
            let simpson = |a: f64, b: f64| {
                let h = (b - a) / 200.0;
                let mut acc = pdf(a) + pdf(b);
                for i in 1..200 {
                    acc += pdf(a + i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
                }
                acc * h / 3.0
            };
            let mut edges: Vec<f64> = (0..=40).map(|i| -5.0 + 0.25 * i as f64).collect();
            edges.insert(0, f64::NEG_INFINITY);
            edges.push(f64::INFINITY);
            let inner: f64 = (0..40).map(|i| simpson(edges[i + 1], edges[i + 2])).sum();
            // The cells of the tails (beyond about ±3.9σ here) are pooled.
            assert_chi2(
                edges.windows(2).map(|w| {
                    let p = if w[0].is_infinite() || w[1].is_infinite() {
                        (1.0 - inner) / 2.0
                    } else {
                        simpson(w[0], w[1])
                    };
                    let o = z.iter().filter(|&&x| x >= w[0] && x < w[1]).count() as f64;
                    (o, p * nf)
                }),
                "read noise",
            );
        }
    }

    /// Photon and read noise together: mean λ, variance λ + σ², third central moment λ (the
    /// normal adds none), and the same counts under the noise on every instruction set (the
    /// normals agree to rounding).
    #[test]
    fn photon_plus_read_noise_has_the_summed_moments() {
        let (lambda, sigma) = (3.0, 2.0);
        let mut all = Vec::new();
        for isa in isas() {
            let px = read_outs(isa, &[lambda; 24], sigma, 10_000, 5);
            let x: Vec<f64> = px.iter().flatten().copied().collect();
            let nf = x.len() as f64;
            let mean = x.iter().sum::<f64>() / nf;
            let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (nf - 1.0);
            let m3 = x.iter().map(|v| (v - mean).powi(3)).sum::<f64>() / nf;
            let v = lambda + sigma * sigma;
            println!(
                "{}: mean {mean:.4}, variance {var:.4} (want {v}), m3 {m3:.4}",
                isa.name()
            );
            assert!((mean - lambda).abs() < 5.0 * (v / nf).sqrt());
            // Var of the sample variance ≈ (μ4 − σ⁴)/n with μ4 = 3v² + λ for this sum.
            assert!((var - v).abs() < 5.0 * ((2.0 * v * v + lambda) / nf).sqrt());
            assert!((m3 - lambda).abs() < 5.0 * ((15.0 * v.powi(3)) / nf).sqrt());
            all.push(x);
        }
        if let [a, b] = &all[..] {
            let worst = a
                .iter()
                .zip(b)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            println!("largest baseline/avx2 difference {worst:.2e}");
            assert!(worst < 1e-12, "{worst}");
        }
    }
}
