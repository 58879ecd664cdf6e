//! The small linear-algebra helpers that several stages share (one of each).

use faer::linalg::matmul::matmul;
use faer::{Accum, ColMut, ColRef, MatRef, Par};

use crate::simd::{Isa, IsaKind};
use crate::{Error, Result};

/// The parallelism for a dense product or decomposition of `work` multiply-adds: the caller's
/// ([`crate::set_threads`]) above `threshold`, one thread below it (where waking threads costs
/// more than it saves).
pub fn par_above(work: f64, threshold: f64) -> Par {
    if work > threshold {
        faer::get_global_parallelism()
    } else {
        Par::Seq
    }
}

/// y = β y + α M x (β = 0 replaces y), allocation-free, on the caller's thread.
pub fn mat_vec(y: &mut [f64], m: MatRef<'_, f64>, x: &[f64], alpha: f64, accumulate: bool) {
    matmul(
        ColMut::from_slice_mut(y).as_mat_mut(),
        if accumulate {
            Accum::Add
        } else {
            Accum::Replace
        },
        m,
        ColRef::from_slice(x).as_mat(),
        alpha,
        Par::Seq,
    );
}

/// The regular grid that points lie on along one coordinate: its spacing (the smallest gap
/// between distinct values; 1 when all are equal), its origin and each point's index. A
/// non-finite coordinate, or a point off the grid, is an error naming `name` (and the point).
pub fn grid_indices(
    points: &[(f64, f64)],
    coord: impl Fn(&(f64, f64)) -> f64,
    name: &str,
) -> Result<(f64, f64, Vec<usize>)> {
    let mut v: Vec<f64> = points.iter().map(&coord).collect();
    if v.is_empty() || v.iter().any(|x| !x.is_finite()) {
        return Err(Error::invalid(
            name,
            "empty or non-finite coordinates",
            "must be finite",
        ));
    }
    v.sort_by(f64::total_cmp);
    let (lo, hi) = (v[0], v[v.len() - 1]);
    let tol = 1e-9 * (hi - lo).max(f64::MIN_POSITIVE);
    let step = v
        .windows(2)
        .map(|p| p[1] - p[0])
        .filter(|d| *d > tol)
        .fold(f64::INFINITY, f64::min);
    let step = if step.is_finite() { step } else { 1.0 };
    let idx = points
        .iter()
        .map(|p| {
            let f = (coord(p) - lo) / step;
            if (f - f.round()).abs() > 1e-6 {
                Err(Error::invalid(
                    name,
                    format!("({}, {})", p.0, p.1),
                    format!("must lie on a regular grid (spacing {step} m)"),
                ))
            } else {
                Ok(f.round() as usize)
            }
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((step, lo, idx))
}

/// sin x and cos x of every element of `x` into `sin` and `cos` (equal lengths, checked by a
/// panic), vectorized: AVX2 + FMA where the CPU has them ([`Isa::detect`]),
/// the same arithmetic on baseline x86-64 (SSE2) otherwise; see [`sin_cos_into_isa`].
///
/// The argument is reduced to r = x − j π/2, |r| ≤ π/4, by a three-part Cody–Waite reduction
/// (fdlibm's 33 + 33 + 53-bit split of π/2, exact products for |j| < 2²⁰), and sin r, cos r are
/// fdlibm's degree-13 and degree-14 minimax polynomials, the quadrant j mod 4 choosing and
/// signing them. **Error:** at most 2.3e-16 absolute (sin and cos are ≤ 1, so about 1 ulp) against
/// libm's `f64::sin_cos` for |x| ≤ 2¹⁹ π/2 ≈ 8.2e5 (measured in `sin_cos_into_matches_libm`);
/// larger or non-finite arguments are passed to libm element by element (so they cost more but
/// are as exact, NaN and ±∞ giving NaN).
pub(crate) fn sin_cos_into(x: &[f64], sin: &mut [f64], cos: &mut [f64]) {
    sin_cos_into_isa(Isa::detect(), x, sin, cos);
}

/// Largest |x| that [`sin_cos_into`] reduces itself (|j| < 2¹⁹ keeps j·π/2's first two parts
/// exact); beyond it, libm.
const SIN_COS_LIMIT: f64 = 524_288.0 * std::f64::consts::FRAC_PI_2;

/// [`sin_cos_into`] compiled for `isa` (the caller must have it from `Isa::detect` or a lower
/// one; `Isa::BASELINE` always works). AVX-512 runs the AVX2 code.
pub(crate) fn sin_cos_into_isa(isa: Isa, x: &[f64], sin: &mut [f64], cos: &mut [f64]) {
    assert!(
        sin.len() == x.len() && cos.len() == x.len(),
        "sin_cos_into lengths"
    );
    match isa.kind() {
        #[cfg(target_arch = "x86_64")]
        IsaKind::Avx2 | IsaKind::Avx512 => {
            // SAFETY: an `Isa` of this kind exists only where detection found AVX2
            // and FMA (`crate::simd`).
            unsafe { sin_cos_avx2(x, sin, cos) }
        }
        _ => sin_cos_kernel::<false>(x, sin, cos),
    }
    // One vectorized pass to see whether any argument needs libm (rarely), then the fix-up.
    if x.iter()
        .fold(false, |a, &x| a | (x.abs() > SIN_COS_LIMIT) | x.is_nan())
    {
        for ((&x, s), c) in x.iter().zip(sin.iter_mut()).zip(cos.iter_mut()) {
            if x.abs() > SIN_COS_LIMIT || x.is_nan() {
                (*s, *c) = x.sin_cos();
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sin_cos_avx2(x: &[f64], sin: &mut [f64], cos: &mut [f64]) {
    sin_cos_kernel::<true>(x, sin, cos)
}

/// The branch-free body of [`sin_cos_into`]: a plain `a * b + c`, fused only where the caller was
/// compiled with FMA (never the libm `fma` fallback).
#[inline(always)]
#[allow(clippy::excessive_precision)] // fdlibm's constants, digit for digit as published
fn sin_cos_kernel<const FMA: bool>(x: &[f64], sin: &mut [f64], cos: &mut [f64]) {
    #[inline(always)]
    fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
        if FMA { a.mul_add(b, c) } else { a * b + c }
    }
    // fdlibm (e_rem_pio2.c): π/2 = PIO2_1 + PIO2_2 + PIO2_3, the first two with 33 bits.
    const PIO2_1: f64 = 1.570_796_326_734_125_614_17e0;
    const PIO2_2: f64 = 6.077_100_506_303_965_976_60e-11;
    const PIO2_3: f64 = 2.022_266_248_711_166_455_80e-21;
    // fdlibm (k_sin.c, k_cos.c): minimax on [−π/4, π/4].
    const S: [f64; 6] = [
        -1.666_666_666_666_663_243_48e-1,
        8.333_333_333_322_489_461_24e-3,
        -1.984_126_982_985_794_931_34e-4,
        2.755_731_370_707_006_767_89e-6,
        -2.505_076_025_340_686_341_95e-8,
        1.589_690_995_211_550_102_21e-10,
    ];
    const C: [f64; 6] = [
        4.166_666_666_666_660_190_37e-2,
        -1.388_888_888_887_410_957_49e-3,
        2.480_158_728_947_672_941_78e-5,
        -2.755_731_435_139_066_330_35e-7,
        2.087_572_321_298_174_827_90e-9,
        -1.135_964_755_778_819_482_65e-11,
    ];
    // Adding 1.5·2⁵² rounds to an integer (to nearest) and leaves j mod 2³² in the low bits.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    for ((&x, s), c) in x.iter().zip(sin.iter_mut()).zip(cos.iter_mut()) {
        let t = madd::<FMA>(x, std::f64::consts::FRAC_2_PI, MAGIC);
        let q = t.to_bits();
        let j = t - MAGIC;
        let r = ((x - j * PIO2_1) - j * PIO2_2) - j * PIO2_3;
        let z = r * r;
        let ps = madd::<FMA>(
            z,
            madd::<FMA>(
                z,
                madd::<FMA>(z, madd::<FMA>(z, madd::<FMA>(z, S[5], S[4]), S[3]), S[2]),
                S[1],
            ),
            S[0],
        );
        let sr = madd::<FMA>(r * z, ps, r);
        let pc = madd::<FMA>(
            z,
            madd::<FMA>(
                z,
                madd::<FMA>(z, madd::<FMA>(z, madd::<FMA>(z, C[5], C[4]), C[3]), C[2]),
                C[1],
            ),
            C[0],
        );
        let cr = madd::<FMA>(z * z, pc, madd::<FMA>(-0.5, z, 1.0));
        // Quadrant j mod 4: (sin, cos) = (s, c), (c, −s), (−s, −c), (−c, s).
        let swap = q & 1 == 1;
        let (a, b) = if swap { (cr, sr) } else { (sr, cr) };
        let sign_s = (q & 2) << 62;
        let sign_c = ((q + 1) & 2) << 62;
        *s = f64::from_bits(a.to_bits() ^ sign_s);
        *c = f64::from_bits(b.to_bits() ^ sign_c);
    }
}

/// The largest eigenvalue of a symmetric positive semi-definite operator on `n`-vectors
/// (`op(x, y)` sets `y = A x`), by Lanczos with full reorthogonalisation from a fixed start,
/// stopped when the Ritz value's residual bound `β_k |s_k|` is at most `tol` times it (its
/// error is at most that, and at most its square over the gap). Costs one `op` per step.
pub fn largest_eigenvalue(n: usize, tol: f64, mut op: impl FnMut(&[f64], &mut [f64])) -> f64 {
    use faer::{Mat, Side};
    if n == 0 {
        return 0.0;
    }
    let max_steps = n.min(400);
    // A fixed start with every component non-zero (no eigenvector is missed by symmetry).
    let mut v: Vec<f64> = (0..n)
        .map(|i| 1.0 + 0.5 * ((i as f64 + 1.0) * 0.754_877_666).fract())
        .collect();
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    v.iter_mut().for_each(|x| *x /= norm);
    let mut basis: Vec<Vec<f64>> = vec![];
    let (mut alpha, mut beta) = (Vec::<f64>::new(), Vec::<f64>::new());
    let mut w = vec![0.0; n];
    let mut theta = 0.0;
    for k in 0..max_steps {
        op(&v, &mut w);
        let a: f64 = v.iter().zip(&w).map(|(x, y)| x * y).sum();
        alpha.push(a);
        basis.push(std::mem::take(&mut v));
        // Full reorthogonalisation against the whole basis, twice.
        for _ in 0..2 {
            for q in &basis {
                let h: f64 = q.iter().zip(&w).map(|(x, y)| x * y).sum();
                w.iter_mut().zip(q).for_each(|(y, x)| *y -= h * x);
            }
        }
        let b = w.iter().map(|x| x * x).sum::<f64>().sqrt();
        let steps = k + 1;
        let t = Mat::<f64>::from_fn(steps, steps, |i, j| {
            if i == j {
                alpha[i]
            } else if i == j + 1 {
                beta[j]
            } else if j == i + 1 {
                beta[i]
            } else {
                0.0
            }
        });
        let Ok(evd) = t.self_adjoint_eigen(Side::Lower) else {
            return f64::NAN;
        };
        theta = evd.S().column_vector()[steps - 1];
        let s_last = evd.U()[(steps - 1, steps - 1)];
        if b * s_last.abs() <= tol * theta.abs() || b <= f64::EPSILON * theta.abs() {
            return theta;
        }
        beta.push(b);
        v = w.iter().map(|x| x / b).collect();
    }
    theta
}

/// ln x of every element of `x` into `out` (equal lengths, checked by a panic), vectorized like
/// [`sin_cos_into_isa`] (AVX2 + FMA code for `Isa::Avx2` and `Isa::Avx512`, baseline SSE2
/// otherwise; the caller must have `isa` from `Isa::detect` or a lower one).
///
/// fdlibm's `e_log.c` without its branches: x = 2ᵏ (1 + f) with √2/2 ≤ 1 + f < √2, s = f/(2 + f),
/// ln(1 + f) = f − s (f − R(s²)) (or its ½f² form where fdlibm uses it, chosen by a blend), R
/// fdlibm's degree-14 minimax polynomial, and k ln 2 in two parts. The multiply-adds are never
/// fused, so every instruction set gives the same bits. **Error:** below 1 ulp against libm's
/// `f64::ln` over positive normal x (measured in `ln_into_matches_libm`); zero, negative,
/// subnormal, infinite and NaN arguments are passed to libm element by element.
pub(crate) fn ln_into_isa(isa: Isa, x: &[f64], out: &mut [f64]) {
    assert!(out.len() == x.len(), "ln_into lengths");
    match isa.kind() {
        #[cfg(target_arch = "x86_64")]
        IsaKind::Avx2 | IsaKind::Avx512 => {
            // SAFETY: an `Isa` of this kind exists only where detection found AVX2
            // and FMA (`crate::simd`).
            unsafe { ln_avx2(x, out) }
        }
        _ => ln_kernel(x, out),
    }
    let normal = |x: f64| (f64::MIN_POSITIVE..f64::INFINITY).contains(&x);
    if x.iter().fold(false, |a, &x| a | !normal(x)) {
        for (&x, o) in x.iter().zip(out.iter_mut()) {
            if !normal(x) {
                *o = x.ln();
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn ln_avx2(x: &[f64], out: &mut [f64]) {
    ln_kernel(x, out)
}

/// The branch-free body of [`ln_into_isa`] (positive normal arguments; others are fixed after).
#[inline(always)]
#[allow(clippy::excessive_precision)] // fdlibm's constants, digit for digit as published
fn ln_kernel(x: &[f64], out: &mut [f64]) {
    const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
    const LG: [f64; 7] = [
        6.666_666_666_666_735_130e-1,
        3.999_999_999_940_941_908e-1,
        2.857_142_874_366_239_149e-1,
        2.222_219_843_214_978_396e-1,
        1.818_357_216_161_805_012e-1,
        1.531_383_769_920_937_332e-1,
        1.479_819_860_511_658_591e-1,
    ];
    for (&x, o) in x.iter().zip(out.iter_mut()) {
        let bits = x.to_bits();
        let hx = (bits >> 32) as i64;
        // fdlibm: k from the exponent, one more where the mantissa is beyond √2 (i = 0x100000),
        // and the mantissa rescaled into [√2/2, √2).
        let m = hx & 0x000f_ffff;
        let i = (m + 0x9_5f64) & 0x10_0000;
        let k = ((hx >> 20) - 1023) + (i >> 20);
        let y = f64::from_bits((((m | (i ^ 0x3ff0_0000)) as u64) << 32) | (bits & 0xffff_ffff));
        let f = y - 1.0;
        let dk = k as f64;
        let s = f / (2.0 + f);
        let z = s * s;
        let w = z * z;
        let t1 = w * (LG[1] + w * (LG[3] + w * LG[5]));
        let t2 = z * (LG[0] + w * (LG[2] + w * (LG[4] + w * LG[6])));
        let r = t2 + t1;
        let hfsq = 0.5 * f * f;
        // fdlibm's choice between its two forms, on the mantissa's high bits.
        let wide = ((m - 0x6_147a) | (0x6_b851 - m)) > 0;
        let a = hfsq - (s * (hfsq + r) + dk * LN2_LO);
        let b = s * (f - r) - dk * LN2_LO;
        *o = dk * LN2_HI - ((if wide { a } else { b }) - f);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::Isa;

    /// Lanczos' largest eigenvalue equals the dense solver's, for a random symmetric positive
    /// definite matrix whose top eigenvalues are clustered (1 + 1e-6 apart) and for a small one.
    #[test]
    fn largest_eigenvalue_equals_the_dense_one() {
        use faer::{Mat, Side};
        for n in [3usize, 300] {
            let g = Mat::<f64>::from_fn(n, n, |i, j| ((i * 37 + j * 11) as f64 * 0.61).sin());
            let (q, _) = (g.qr().compute_thin_Q(), ());
            let d: Vec<f64> = (0..n)
                .map(|i| {
                    if i < 2 {
                        50.0 * (1.0 + 1e-6 * i as f64)
                    } else {
                        1.0 + (i % 17) as f64
                    }
                })
                .collect();
            let a = Mat::<f64>::from_fn(n, n, |i, j| {
                (0..n).map(|k| q[(i, k)] * d[k] * q[(j, k)]).sum()
            });
            let dense = a.self_adjoint_eigenvalues(Side::Lower).unwrap()[n - 1];
            let mut steps = 0;
            let l = largest_eigenvalue(n, 1e-12, |x, y| {
                steps += 1;
                mat_vec(y, a.as_ref(), x, 1.0, false)
            });
            assert!(
                (l - dense).abs() <= 1e-11 * dense,
                "n = {n}: {l} against {dense}"
            );
            assert!(steps <= n.min(400), "{steps} steps");
        }
    }

    #[test]
    fn sin_cos_into_matches_libm() {
        // A dense sweep of [−8π, 8π], the quadrant boundaries and their neighbours, and large
        // arguments up to the reduction's limit; then the libm fallback beyond it.
        let mut x: Vec<f64> = (-400_000..=400_000).map(|i| i as f64 * 6.283e-5).collect();
        for j in -40i64..=40 {
            let b = j as f64 * std::f64::consts::FRAC_PI_4;
            x.extend([b, b.next_up(), b.next_down(), b + 1e-9, b - 1e-9]);
        }
        let mut big = 1.234_567;
        while big < SIN_COS_LIMIT {
            x.extend([big, -big]);
            big *= 1.37;
        }
        x.extend([SIN_COS_LIMIT, 1e7, -3e12, 1e300, 0.0, -0.0, 1e-300]);
        let isas = Isa::available();
        for isa in isas {
            let (mut s, mut c) = (vec![0.0; x.len()], vec![0.0; x.len()]);
            sin_cos_into_isa(isa, &x, &mut s, &mut c);
            let (mut es, mut ec): (f64, f64) = (0.0, 0.0);
            for ((&x, &s), &c) in x.iter().zip(&s).zip(&c) {
                let (ls, lc) = x.sin_cos();
                es = es.max((s - ls).abs());
                ec = ec.max((c - lc).abs());
            }
            println!("{}: largest |error| sin {es:.2e}, cos {ec:.2e}", isa.name());
            assert!(es <= 2.3e-16 && ec <= 2.3e-16, "{isa:?}: {es:e} {ec:e}");
        }
        let (mut s, mut c) = ([0.0; 3], [0.0; 3]);
        sin_cos_into(
            &[f64::NAN, f64::INFINITY, f64::NEG_INFINITY],
            &mut s,
            &mut c,
        );
        assert!(s.iter().chain(&c).all(|v| v.is_nan()));
        // Every element, whatever the length (no remainder left out).
        for n in 0..20 {
            let x: Vec<f64> = (0..n).map(|i| 0.3 * i as f64).collect();
            let (mut s, mut c) = (vec![9.0; n], vec![9.0; n]);
            sin_cos_into(&x, &mut s, &mut c);
            for i in 0..n {
                assert!((s[i] - x[i].sin()).abs() < 1e-15 && (c[i] - x[i].cos()).abs() < 1e-15);
            }
        }
    }

    #[test]
    fn ln_into_matches_libm() {
        // (0, 1] densely (Box–Muller's range), the smallest normals, [1, 1e6], around 1 and
        // the mantissa boundaries of fdlibm's two forms, then libm's fallbacks.
        let mut x: Vec<f64> = (1..=400_000).map(|i| i as f64 / 400_000.0).collect();
        x.extend((0..2000).map(|i| f64::MIN_POSITIVE * (1.0 + i as f64 * 0.37)));
        x.extend((0..200_000).map(|i| 1.0 + i as f64 * 5.0));
        x.extend((0..2000).map(|i| 1.0 + (i as f64 - 1000.0) * 1e-12));
        x.extend((1..60).map(|e| (2f64).powi(-e)));
        x.extend([
            1.0f64.next_up(),
            1.0f64.next_down(),
            f64::MAX,
            1e-300,
            1e300,
        ]);
        for isa in [Isa::BASELINE, Isa::detect()] {
            let mut out = vec![0.0; x.len()];
            ln_into_isa(isa, &x, &mut out);
            let worst = x
                .iter()
                .zip(&out)
                .map(|(&x, &o)| {
                    let l = x.ln();
                    let ulp = (l.abs().next_up() - l.abs()).max(f64::MIN_POSITIVE);
                    (o - l).abs() / ulp
                })
                .fold(0.0f64, f64::max);
            println!("{}: ln largest error {worst:.2} ulp", isa.name());
            assert!(worst <= 1.0, "{isa:?}: {worst} ulp");
            if isa != Isa::BASELINE {
                let mut base = vec![0.0; x.len()];
                ln_into_isa(Isa::BASELINE, &x, &mut base);
                assert!(base == out, "instruction sets differ");
            }
        }
        let special = [0.0, -0.0, -1.0, f64::INFINITY, f64::NAN, 1e-310, 4.9e-324];
        let mut out = [9.0; 7];
        ln_into_isa(Isa::detect(), &special, &mut out);
        for (&x, &o) in special.iter().zip(&out) {
            let l = x.ln();
            assert!(o == l || (o.is_nan() && l.is_nan()), "ln {x}: {o} vs {l}");
        }
    }
}
