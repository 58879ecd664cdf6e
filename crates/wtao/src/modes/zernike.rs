//! Zernike polynomials in Noll's ordering and normalisation, and Noll's Kolmogorov covariance.
//!
//! Noll (1976), "Zernike polynomials and atmospheric turbulence", JOSA 66, 207: for the Noll
//! index `j` with radial order `n` and azimuthal order `m`,
//!
//! ```text
//! Z_j(rho, theta) = sqrt(n + 1) R_n^0(rho)                       m = 0
//!                 = sqrt(2 (n + 1)) R_n^m(rho) cos(m theta)      m != 0, j even
//!                 = sqrt(2 (n + 1)) R_n^m(rho) sin(m theta)      m != 0, j odd
//! ```
//!
//! so that every mode has unit RMS over the full unit disk (`<Z_j Z_k> = delta_jk`, the mean
//! taken over the disk). `j = 1` is piston, `2` and `3` are tip and tilt (`2 rho cos theta`,
//! `2 rho sin theta`), `4` is defocus `sqrt(3) (2 rho^2 - 1)`. The radial polynomials are
//! evaluated through the Jacobi recurrence `R_n^m(rho) = rho^m P_k^(0,m)(2 rho^2 - 1)`,
//! `k = (n - m) / 2`, which stays accurate at high order where the explicit factorial sum
//! cancels catastrophically.
//!
//! Angles follow the usual mathematical convention: `theta = atan2(y, x)`, counter-clockwise
//! from the +x axis (the same as aotools' `zernike_noll` with `rot = 0`).

use crate::{Error, Result};
use faer::Mat;

/// The radial order `n` and signed azimuthal order `m` of Noll index `j` (`j >= 1`).
///
/// `m > 0` means the cosine mode, `m < 0` the sine mode, `m = 0` a rotationally symmetric one.
pub fn noll_to_nm(j: usize) -> Result<(usize, i64)> {
    if j == 0 {
        return Err(Error::invalid("j", j, "Noll indices start at 1 (piston)"));
    }
    // The radial order n is the largest with n (n + 1) / 2 < j.
    let mut n = 0usize;
    while (n + 1) * (n + 2) / 2 < j {
        n += 1;
    }
    // Position inside the radial order (0-based); m grows in steps of 2 with parity of n.
    let p = j - n * (n + 1) / 2 - 1;
    let m_abs = if n.is_multiple_of(2) {
        2 * p.div_ceil(2)
    } else {
        2 * (p / 2) + 1
    };
    let m = if m_abs == 0 {
        0
    } else if j.is_multiple_of(2) {
        m_abs as i64
    } else {
        -(m_abs as i64)
    };
    Ok((n, m))
}

/// The Zernike radial polynomial `R_n^m(rho)` (`n - m` even and non-negative; unnormalised,
/// `R_n^m(1) = 1`). Internal: callers pass indices from [`noll_to_nm`].
fn radial(n: usize, m: usize, rho: f64) -> f64 {
    debug_assert!(m <= n && (n - m).is_multiple_of(2));
    let k = (n - m) / 2;
    let x = 2.0 * rho * rho - 1.0;
    // Jacobi P_k^(alpha = 0, beta = m)(x) by the three-term recurrence.
    let b = m as f64;
    let mut p_prev = 1.0;
    let mut p = if k == 0 {
        1.0
    } else {
        // P_1^(0,b)(x) = 1 + (b + 2)(x - 1)/2
        1.0 + (b + 2.0) * (x - 1.0) / 2.0
    };
    for kk in 2..=k {
        let kf = kk as f64;
        let s = 2.0 * kf + b; // 2k + alpha + beta
        let a1 = 2.0 * kf * (kf + b) * (s - 2.0);
        let a2 = (s - 1.0) * (s * (s - 2.0) * x - b * b);
        let a3 = 2.0 * (kf - 1.0) * (kf + b - 1.0) * s;
        let next = (a2 * p - a3 * p_prev) / a1;
        p_prev = p;
        p = next;
    }
    rho.powi(m as i32) * p
}

/// Noll-normalised Zernike polynomial `Z_j(rho, theta)` (unit RMS over the unit disk).
///
/// `rho` is the radius in units of the disk radius and `theta` the angle in radians from the
/// +x axis. Points with `rho > 1` get the polynomial's continuation (callers mask the disk).
/// Errors if `j == 0` or `rho` is negative or not finite.
pub fn zernike(j: usize, rho: f64, theta: f64) -> Result<f64> {
    let (n, m) = noll_to_nm(j)?;
    if !(rho.is_finite() && rho >= 0.0) {
        return Err(Error::invalid("rho", rho, "must be finite and >= 0"));
    }
    if !theta.is_finite() {
        return Err(Error::invalid("theta", theta, "must be finite"));
    }
    Ok(eval_nm(n, m, rho, theta))
}

fn eval_nm(n: usize, m: i64, rho: f64, theta: f64) -> f64 {
    let ma = m.unsigned_abs() as usize;
    let r = radial(n, ma, rho);
    if m == 0 {
        ((n + 1) as f64).sqrt() * r
    } else {
        let norm = (2.0 * (n + 1) as f64).sqrt();
        let angle = ma as f64 * theta;
        if m > 0 {
            norm * r * angle.cos()
        } else {
            norm * r * angle.sin()
        }
    }
}

/// The first `n_modes` Noll Zernikes (`j = 1 ..= n_modes`) sampled at `points`, as a
/// points × modes matrix.
///
/// `points` are `(x, y)` in metres relative to the pupil centre and `radius` is the disk radius
/// in metres (half the telescope diameter), so a mode's value at a point is
/// `Z_j(hypot(x, y) / radius, atan2(y, x))`.
pub fn zernike_basis(n_modes: usize, points: &[(f64, f64)], radius: f64) -> Result<Mat<f64>> {
    if n_modes == 0 {
        return Err(Error::invalid("n_modes", n_modes, "must be >= 1"));
    }
    if !(radius.is_finite() && radius > 0.0) {
        return Err(Error::invalid(
            "radius",
            radius,
            "must be finite and > 0 (metres)",
        ));
    }
    if let Some(&(x, y)) = points
        .iter()
        .find(|(x, y)| !(x.is_finite() && y.is_finite()))
    {
        return Err(Error::invalid(
            "points",
            format!("({x}, {y})"),
            "coordinates must be finite",
        ));
    }
    let nm: Vec<(usize, i64)> = (1..=n_modes).map(noll_to_nm).collect::<Result<_>>()?;
    Ok(Mat::from_fn(points.len(), n_modes, |p, k| {
        let (x, y) = points[p];
        let (n, m) = nm[k];
        eval_nm(n, m, x.hypot(y) / radius, y.atan2(x))
    }))
}

/// Noll's (1976) covariance of the Noll-normalised Zernike coefficients of Kolmogorov phase,
/// `<a_j a_k>` for `j, k = 1 ..= n_modes`, in units of `(D / r0)^(5/3)` rad².
///
/// Noll's eq. (25) in the form of Wang & Markey (1978):
///
/// ```text
/// <a_j a_k> = K_jk delta_mm' Gamma((n + n' - 5/3) / 2)
///             / (Gamma((n - n' + 17/3) / 2) Gamma((n' - n + 17/3) / 2) Gamma((n + n' + 23/3) / 2))
/// K_jk = Gamma(14/3) ((24/5) Gamma(6/5))^(5/6) Gamma(11/6)^2 / (2^(8/3) pi)
///        (-1)^((n + n' - 2m) / 2) sqrt((n + 1)(n' + 1))
/// ```
///
/// non-zero only for equal `|m|` and the same parity (both cosine, both sine, or `m = 0`).
/// The constant is the exact one for the Kolmogorov spectrum
/// `0.02290 r0^(-5/3) f^(-11/3)` (the one whose structure function is `6.88 (r/r0)^(5/3)`);
/// the often-quoted `... / (2 pi^2)` is 1% larger. It gives tilt variance 0.4489, where Noll's
/// rounded table has 0.448 and a Monte-Carlo integral of the structure function 0.4490(6).
/// Piston's variance is infinite for Kolmogorov turbulence; its row and column are set to 0
/// here, which a reconstructor reads as "do not estimate piston" (it is invisible to a slope
/// sensor anyway). Multiply by `(D / r0)^(5/3)` for rad² at r0's wavelength.
pub fn noll_covariance(n_modes: usize) -> Result<Mat<f64>> {
    if n_modes == 0 {
        return Err(Error::invalid("n_modes", n_modes, "must be >= 1"));
    }
    let nm: Vec<(usize, i64)> = (1..=n_modes).map(noll_to_nm).collect::<Result<_>>()?;
    let k0 = gamma(14.0 / 3.0)
        * (24.0 / 5.0 * gamma(6.0 / 5.0)).powf(5.0 / 6.0)
        * gamma(11.0 / 6.0).powi(2)
        / (2f64.powf(8.0 / 3.0) * std::f64::consts::PI);
    Ok(Mat::from_fn(n_modes, n_modes, |a, b| {
        let (n, m) = nm[a];
        let (np, mp) = nm[b];
        if n == 0 || np == 0 {
            return 0.0;
        }
        if m.abs() != mp.abs() {
            return 0.0;
        }
        if m != 0 && (a + 1) % 2 != (b + 1) % 2 {
            return 0.0;
        }
        let (nf, npf) = (n as f64, np as f64);
        let sign_exp = (n + np - 2 * m.unsigned_abs() as usize) / 2;
        let sign = if sign_exp.is_multiple_of(2) {
            1.0
        } else {
            -1.0
        };
        let kjk = k0 * sign * ((nf + 1.0) * (npf + 1.0)).sqrt();
        kjk * gamma((nf + npf - 5.0 / 3.0) / 2.0)
            / (gamma((nf - npf + 17.0 / 3.0) / 2.0)
                * gamma((npf - nf + 17.0 / 3.0) / 2.0)
                * gamma((nf + npf + 23.0 / 3.0) / 2.0))
    }))
}

/// The gamma function for real arguments (Lanczos, g = 7, 9 terms; relative error ~1e-15),
/// with the reflection formula below 1/2. Poles return infinity.
pub(crate) fn gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    use std::f64::consts::PI;
    if x < 0.5 {
        let s = (PI * x).sin();
        if s == 0.0 {
            return f64::INFINITY;
        }
        return PI / (s * gamma(1.0 - x));
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + G + 0.5;
    for (i, &c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    (2.0 * PI).sqrt() * t.powf(x + 0.5) * (-t).exp() * a
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The explicit factorial sum for R_n^m, an independent reference at low order.
    fn radial_sum(n: usize, m: usize, rho: f64) -> f64 {
        let f = |k: usize| (1..=k).map(|i| i as f64).product::<f64>();
        (0..=(n - m) / 2)
            .map(|s| {
                let sign = if s % 2 == 0 { 1.0 } else { -1.0 };
                sign * f(n - s) / (f(s) * f((n + m) / 2 - s) * f((n - m) / 2 - s))
                    * rho.powi((n - 2 * s) as i32)
            })
            .sum()
    }

    #[test]
    fn noll_indices_match_nolls_table() {
        // Noll (1976) Table 1 for j = 1..=11, signed m: + cosine, - sine.
        let expected = [
            (0, 0),
            (1, 1),
            (1, -1),
            (2, 0),
            (2, -2),
            (2, 2),
            (3, -1),
            (3, 1),
            (3, -3),
            (3, 3),
            (4, 0),
        ];
        for (j, &e) in (1..=11).zip(expected.iter()) {
            assert_eq!(noll_to_nm(j).unwrap(), e, "j = {j}");
        }
        assert!(noll_to_nm(0).is_err());
    }

    #[test]
    fn recurrence_matches_factorial_sum() {
        for n in 0..=12 {
            for m in (n % 2..=n).step_by(2) {
                for i in 0..=20 {
                    let rho = i as f64 / 20.0;
                    let a = radial(n, m, rho);
                    let b = radial_sum(n, m, rho);
                    assert!((a - b).abs() < 1e-11, "n={n} m={m} rho={rho}: {a} vs {b}");
                }
                assert!((radial(n, m, 1.0) - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn low_order_values_are_nolls_formulas() {
        let (rho, th) = (0.7_f64, 0.4_f64);
        let z = |j| zernike(j, rho, th).unwrap();
        assert!((z(1) - 1.0).abs() < 1e-15);
        assert!((z(2) - 2.0 * rho * th.cos()).abs() < 1e-14);
        assert!((z(3) - 2.0 * rho * th.sin()).abs() < 1e-14);
        assert!((z(4) - 3f64.sqrt() * (2.0 * rho * rho - 1.0)).abs() < 1e-14);
        assert!((z(5) - 6f64.sqrt() * rho * rho * (2.0 * th).sin()).abs() < 1e-14);
        assert!((z(6) - 6f64.sqrt() * rho * rho * (2.0 * th).cos()).abs() < 1e-14);
        assert!(zernike(4, -0.1, 0.0).is_err());
        assert!(zernike(4, f64::NAN, 0.0).is_err());
    }

    /// Gauss-Legendre nodes and weights on [-1, 1] (Newton on P_n), test-only quadrature.
    fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
        (0..n)
            .map(|i| {
                let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
                let mut dp = 1.0;
                for _ in 0..100 {
                    let (mut p0, mut p1) = (1.0, x);
                    for k in 2..=n {
                        let kf = k as f64;
                        let p2 = ((2.0 * kf - 1.0) * x * p1 - (kf - 1.0) * p0) / kf;
                        p0 = p1;
                        p1 = p2;
                    }
                    dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
                    let dx = p1 / dp;
                    x -= dx;
                    if dx.abs() < 1e-15 {
                        break;
                    }
                }
                (x, 2.0 / ((1.0 - x * x) * dp * dp))
            })
            .collect()
    }

    fn gram_deviation(z: &Mat<f64>, w: &[f64]) -> f64 {
        let total: f64 = w.iter().sum();
        let wz = Mat::from_fn(z.nrows(), z.ncols(), |p, a| w[p] * z[(p, a)] / total);
        let g = z.transpose() * &wz;
        let mut worst = 0.0f64;
        for a in 0..z.ncols() {
            for b in 0..z.ncols() {
                let e = if a == b { 1.0 } else { 0.0 };
                worst = worst.max((g[(a, b)] - e).abs());
            }
        }
        worst
    }

    #[test]
    fn orthonormal_over_the_disk_with_exact_quadrature() {
        // 128 Gauss-Legendre nodes in rho^2 (area measure) x 128 equally spaced angles
        // integrate these polynomials exactly, so the Gram matrix is I to rounding.
        let gl = gauss_legendre(128);
        let mut pts = Vec::new();
        let mut w = Vec::new();
        for &(u, wu) in &gl {
            let rho = ((u + 1.0) / 2.0).sqrt();
            for k in 0..128 {
                let th = 2.0 * std::f64::consts::PI * k as f64 / 128.0;
                pts.push((rho * th.cos(), rho * th.sin()));
                w.push(wu);
            }
        }
        let z = zernike_basis(66, &pts, 1.0).unwrap();
        let dev = gram_deviation(&z, &w);
        assert!(dev < 1e-12, "Gram matrix deviates from identity by {dev}");
    }

    #[test]
    fn orthonormal_over_the_disk_at_128_sampling() {
        // The pixel centres of a 128-point pupil across the unit disk, under the pupil's own quadrature
        // weights. A 0/1 mask leaves 9.2e-3 for Z_21 (aotools gives the same) and lit fractions alone
        // 3.7e-3: the midpoint rule's own error, which the pupil's weights cancel.
        let pupil = crate::optics::pupil::Pupil::new(128, 2.0, 0.0, None).unwrap();
        let pts: Vec<(f64, f64)> = pupil.positions().iter().map(|p| (p[0], p[1])).collect();
        let z = zernike_basis(21, &pts, 1.0).unwrap();
        let dev = gram_deviation(&z, pupil.weights());
        assert!(dev < 1e-3, "Gram matrix deviates from identity by {dev}");
    }

    #[test]
    fn first_21_match_aotools_golden_file() {
        // Golden values from aotools 1.0.8 (see the file's header and tests/ref/zernike_ref.py).
        // A missing file is a failure, not a skip.
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/zernike_noll_aotools.txt"
        );
        let text = std::fs::read_to_string(path)
            .unwrap_or_else(|e| panic!("golden file {path} missing or unreadable: {e}"));
        let mut rows = 0;
        let mut worst = 0.0f64;
        for line in text
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        {
            let v: Vec<f64> = line
                .split_whitespace()
                .map(|t| t.parse().unwrap())
                .collect();
            assert_eq!(v.len(), 23, "row {rows}: expected x y and 21 values");
            let (x, y) = (v[0], v[1]);
            for j in 1..=21 {
                let ours = zernike(j, x.hypot(y), y.atan2(x)).unwrap();
                worst = worst.max((ours - v[1 + j]).abs());
            }
            rows += 1;
        }
        assert!(rows > 400, "golden file has only {rows} points");
        assert!(worst < 1e-12, "largest difference from aotools: {worst}");
    }

    #[test]
    fn basis_rejects_bad_input() {
        assert!(zernike_basis(0, &[(0.0, 0.0)], 1.0).is_err());
        assert!(zernike_basis(3, &[(0.0, 0.0)], 0.0).is_err());
        assert!(zernike_basis(3, &[(f64::NAN, 0.0)], 1.0).is_err());
    }

    #[test]
    fn gamma_matches_known_values() {
        assert!((gamma(1.0) - 1.0).abs() < 1e-14);
        assert!((gamma(5.0) - 24.0).abs() < 1e-12);
        assert!((gamma(0.5) - std::f64::consts::PI.sqrt()).abs() < 1e-14);
        assert!((gamma(-0.5) + 2.0 * std::f64::consts::PI.sqrt()).abs() < 1e-13);
    }

    #[test]
    fn noll_covariance_reproduces_nolls_residuals() {
        // Noll (1976) Table IV: residual after removing the first J modes, J = 1..=21, in
        // (D/r0)^(5/3) rad^2; the variance of mode J+1 is Delta_J - Delta_(J+1).
        let delta = [
            1.0299, 0.582, 0.134, 0.111, 0.0880, 0.0648, 0.0587, 0.0525, 0.0463, 0.0401, 0.0377,
            0.0352, 0.0328, 0.0304, 0.0279, 0.0267, 0.0255, 0.0243, 0.0232, 0.0220, 0.0208,
        ];
        let c = noll_covariance(21).unwrap();
        for jj in 1..21 {
            let var = c[(jj, jj)];
            let expect = delta[jj - 1] - delta[jj];
            // The table is rounded to 3-4 digits.
            assert!(
                (var - expect).abs() < 1.2e-3,
                "j = {}: {var} vs {expect}",
                jj + 1
            );
        }
        // Tilt variance 0.448 (D/r0)^(5/3), and the known Z2-Z8 (tilt-coma) anticorrelation.
        assert!((c[(1, 1)] - 0.4479).abs() < 1e-3);
        assert!(c[(1, 7)] < 0.0 && c[(1, 7)].abs() > 0.01);
        assert_eq!(c[(1, 6)], 0.0);
        // Symmetric.
        for a in 0..21 {
            for b in 0..21 {
                assert!((c[(a, b)] - c[(b, a)]).abs() < 1e-15);
            }
        }
    }
}
