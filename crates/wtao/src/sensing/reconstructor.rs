//! Modal reconstructors, paper eq. H: `H† = (Q + Hᵀ P H)⁻¹ Hᵀ P`.
//!
//! `H` is the interaction matrix (slopes × modes), `H†` (modes × slopes) maps slopes to mode
//! coefficients, `c = H† s` (eq. R), and `R = A H†` maps slopes to actuator commands (eq. R2).
//! The named variants choose `P` (slope weighting) and `Q` (regularisation):
//!
//! | [`Method`] | `P` | `Q` | solved by |
//! | --- | --- | --- | --- |
//! | `LeastSquares` | `I` | `0` | Cholesky of `HᵀH` when `cond(H) ≤` [`NORMAL_EQUATIONS_MAX_CONDITION`], else SVD of `H` (full rank required) |
//! | `TruncatedSvd` | `I` | — | SVD, singular values below `threshold σ_max` dropped |
//! | `Tikhonov` | `I` | `λ I` | Cholesky of `HᵀH + λI` as least squares, else SVD filter `σ / (σ² + λ)` |
//! | `MinimumVariance` | `I / σ_n²` | `C⁻¹` | Cholesky in whitened coordinates |
//!
//! Actuator penalties add `Q += μ Aᵀ Pₐ A` with `Pₐ = p pᵀ / pᵀp` the projector onto an actuator
//! pattern `p` (waffle, piston; see [`waffle_pattern`], [`piston_pattern`]); with penalties the
//! normal equations `(Q + HᵀPH) X = HᵀP` are solved by Cholesky.
//!
//! Minimum variance (MAP) never inverts the prior covariance `C` (modes × modes, m², e.g.
//! [`crate::modes::modal_covariance`] or, for Zernikes, [`crate::modes::zernike::noll_covariance`]
//! scaled): with `C = S Sᵀ` (`S = V Λ^(1/2)` from its eigendecomposition, zero-variance
//! directions (below 1e-12 of the largest variance) dropped), `c = S z` turns eq. H into
//! `H† = S (I + Sᵀ Hᵀ P H S)⁻¹ Sᵀ Hᵀ P`, algebraically the same matrix, whose system matrix has
//! every eigenvalue ≥ 1. A mode with zero prior variance (Noll's piston) is never estimated.
//!
//! No ill-conditioned matrix is ever inverted explicitly (the normal equations invert `HᵀH`
//! only when its condition is at most [`NORMAL_EQUATIONS_MAX_CONDITION`]²); the diagnostics
//! kept with the result report the condition number of `H` and of the system actually solved, the noise propagation
//! `trace(H† H†ᵀ)` (the coefficient error variance per unit slope noise variance, for white
//! noise), and the number of modes kept.

use crate::config::Check;
use crate::{Error, Result};
use faer::linalg::solvers::Solve;
use faer::{Mat, MatRef, Side};

/// Which reconstructor to build (the choice of `P` and `Q` in eq. H).
#[derive(Clone, Debug)]
pub enum Method {
    /// Least squares, `P = I`, `Q = 0`.
    LeastSquares,
    /// Truncated SVD: singular values below `threshold × σ_max` are dropped; `threshold` in
    /// (0, 1).
    TruncatedSvd {
        /// Relative singular-value threshold.
        threshold: f64,
    },
    /// Tikhonov, `Q = λ I` (`λ ≥ 0`, in units of `HᵀH`: slope² per coefficient²).
    Tikhonov {
        /// Regularisation weight.
        lambda: f64,
    },
    /// Minimum variance / MAP: `P = I / noise_rms²` (white slope noise of that RMS, in slope
    /// units), `Q = covariance⁻¹` (the modes' prior covariance, modes × modes, in
    /// coefficient units², symmetric positive semi-definite).
    MinimumVariance {
        /// Slope noise RMS, > 0.
        noise_rms: f64,
        /// Prior covariance of the mode coefficients.
        covariance: Mat<f64>,
    },
}

/// An actuator penalty `μ Aᵀ Pₐ A`, `Pₐ` the projector onto `pattern` (one entry per actuator).
#[derive(Clone, Debug, PartialEq)]
pub struct ActuatorPenalty {
    /// Actuator pattern to suppress (any non-zero scale).
    pub pattern: Vec<f64>,
    /// Penalty weight `μ ≥ 0`, in units of `HᵀPH`.
    pub weight: f64,
}

/// Diagnostics kept with a reconstructor.
#[derive(Clone, Debug, PartialEq)]
pub struct Diagnostics {
    /// Condition number of `H`, `σ_max / σ_min` (infinite if rank deficient).
    pub condition_h: f64,
    /// Condition number of the system actually solved (for SVD variants, the ratio of the
    /// largest to the smallest singular value used or filtered denominator; for Cholesky
    /// variants, of the system matrix).
    pub condition_system: f64,
    /// `trace(H† H†ᵀ)`: coefficient error variance per unit white slope-noise variance.
    pub noise_propagation: f64,
    /// Modes kept (TSVD: singular values above threshold; otherwise all).
    pub modes_kept: usize,
    /// Singular values of `H`, decreasing: all of them from an SVD; the largest and the
    /// smallest only where the normal equations replaced it (least squares and Tikhonov with
    /// `cond(H) ≤` [`NORMAL_EQUATIONS_MAX_CONDITION`]).
    pub singular_values: Vec<f64>,
}

/// A reconstructor `H†` (modes × slopes) with its diagnostics.
#[derive(Clone, Debug)]
pub struct Reconstructor {
    matrix: Mat<f64>,
    diagnostics: Diagnostics,
}

impl Reconstructor {
    /// `H†` (modes × slopes).
    pub fn matrix(&self) -> MatRef<'_, f64> {
        self.matrix.as_ref()
    }
    /// The diagnostics of the build.
    pub fn diagnostics(&self) -> &Diagnostics {
        &self.diagnostics
    }
    /// Mode coefficients `c = H† s` for one slope vector.
    pub fn apply(&self, slopes: &[f64]) -> Result<Vec<f64>> {
        if slopes.len() != self.matrix.ncols() {
            return Err(Error::shape("slopes", self.matrix.ncols(), slopes.len()));
        }
        Ok((0..self.matrix.nrows())
            .map(|i| {
                (0..slopes.len())
                    .map(|j| self.matrix[(i, j)] * slopes[j])
                    .sum()
            })
            .collect())
    }
}

/// Builds `H†` for `h` (slopes × modes) by `method`, without actuator penalties.
pub fn build(h: MatRef<'_, f64>, method: &Method) -> Result<Reconstructor> {
    build_with_penalties(h, method, None, &[])
}

/// Builds `H†` with actuator penalties `Q += Σ μ Aᵀ Pₐ A`; `a` is the basis' `A` (actuators ×
/// modes), required when `penalties` is not empty.
pub fn build_with_penalties(
    h: MatRef<'_, f64>,
    method: &Method,
    a: Option<MatRef<'_, f64>>,
    penalties: &[ActuatorPenalty],
) -> Result<Reconstructor> {
    build_inner(h, method, a, penalties, true)
}

/// [`build_with_penalties`]; `normal` allows the normal-equations path (tests compare it with
/// the SVD's).
fn build_inner(
    h: MatRef<'_, f64>,
    method: &Method,
    a: Option<MatRef<'_, f64>>,
    penalties: &[ActuatorPenalty],
    normal: bool,
) -> Result<Reconstructor> {
    let (ns, nm) = (h.nrows(), h.ncols());
    if ns == 0 || nm == 0 {
        return Err(Error::shape(
            "H (slopes x modes)",
            "at least 1 x 1",
            format!("{ns} x {nm}"),
        ));
    }
    if let Some(v) = (0..nm)
        .flat_map(|j| (0..ns).map(move |i| (i, j)))
        .map(|(i, j)| h[(i, j)])
        .find(|v| !v.is_finite())
    {
        return Err(Error::invalid("H", v, "entries must be finite"));
    }
    // Penalty vectors u_k = sqrt(mu) Aᵀ p / |p| (modes), so Q_pen = Σ u_k u_kᵀ.
    let pen = penalty_vectors(nm, a, penalties)?;
    // Least squares and Tikhonov without penalties on a well-conditioned H: the normal equations
    // (see [`normal_equations`]), the same matrix to rounding at a third of the SVD's cost.
    let lambda_plain = match method {
        Method::LeastSquares if pen.is_empty() => Some(0.0),
        Method::Tikhonov { lambda } if pen.is_empty() && lambda.is_finite() && *lambda >= 0.0 => {
            Some(*lambda)
        }
        _ => None,
    };
    if let Some(lambda) = lambda_plain
        && normal
        && let Some(r) = normal_equations(h, lambda)?
    {
        return Ok(r);
    }
    // The vectors of the SVD only where its filter forms H† (the other paths solve by Cholesky
    // and need only the singular values, for the diagnostics).
    let with_vectors =
        matches!(method, Method::TruncatedSvd { .. }) || (lambda_plain.is_some() && pen.is_empty());
    let (sv, u, v) = if with_vectors {
        thin_svd(h)?
    } else {
        let sv = h
            .singular_values()
            .map_err(|e| Error::Numerical(format!("SVD of H failed: {e:?}")))?;
        (sv, Mat::zeros(0, 0), Mat::zeros(0, 0))
    };
    let (u, v) = (u.as_ref(), v.as_ref());
    let smax = sv[0];
    let smin = sv[sv.len() - 1];
    let rank_floor = smax * f64::EPSILON * ns.max(nm) as f64;
    // More modes than slopes: the thin SVD has only ns values, and the rank is below nm however
    // large they are.
    let smin = if nm > ns { 0.0 } else { smin };
    let condition_h = if smin > 0.0 {
        smax / smin
    } else {
        f64::INFINITY
    };

    let svd_filter = |f: &dyn Fn(f64) -> f64| -> Mat<f64> {
        // V diag(f(σ)) Uᵀ
        let k = sv.len();
        let vs = Mat::from_fn(nm, k, |i, j| v[(i, j)] * f(sv[j]));
        let mut out = Mat::zeros(nm, ns);
        // Large products (ELT size: 4632 × 4632 × 9264) on faer's parallel path.
        let par = crate::math::par_above((nm * k) as f64 * ns as f64, 2e9);
        faer::linalg::matmul::matmul(
            out.as_mut(),
            faer::Accum::Replace,
            vs.as_ref(),
            u.transpose(),
            1.0,
            par,
        );
        out
    };

    let (matrix, condition_system, modes_kept) = match method {
        Method::TruncatedSvd { threshold } => {
            if !(threshold.is_finite() && *threshold > 0.0 && *threshold < 1.0) {
                return Err(Error::invalid("threshold", threshold, "must be in (0, 1)"));
            }
            if !pen.is_empty() {
                return Err(Error::invalid(
                    "penalties",
                    penalties.len(),
                    "actuator penalties need a regularised method (Tikhonov, MinimumVariance or LeastSquares)",
                ));
            }
            let cut = threshold * smax;
            let kept = sv.iter().filter(|&&s| s >= cut && s > 0.0).count();
            let smallest = sv[kept - 1];
            (
                svd_filter(&|s| if s >= cut && s > 0.0 { 1.0 / s } else { 0.0 }),
                smax / smallest,
                kept,
            )
        }
        Method::LeastSquares | Method::Tikhonov { .. } if pen.is_empty() => {
            let lambda = match method {
                Method::Tikhonov { lambda } => {
                    if !(lambda.is_finite() && *lambda >= 0.0) {
                        return Err(Error::invalid("lambda", lambda, "must be finite and >= 0"));
                    }
                    *lambda
                }
                _ => 0.0,
            };
            if lambda == 0.0 && smin <= rank_floor {
                return Err(rank_error(condition_h));
            }
            // LS solves with H itself (its SVD); Tikhonov's system is HᵀH + λI.
            let cond = if lambda == 0.0 {
                condition_h
            } else {
                (smax * smax + lambda) / (smin * smin + lambda)
            };
            (svd_filter(&|s| s / (s * s + lambda)), cond, nm)
        }
        Method::LeastSquares | Method::Tikhonov { .. } => {
            let lambda = match method {
                Method::Tikhonov { lambda } => {
                    if !(lambda.is_finite() && *lambda >= 0.0) {
                        return Err(Error::invalid("lambda", lambda, "must be finite and >= 0"));
                    }
                    *lambda
                }
                _ => 0.0,
            };
            let mut n = h.transpose() * h;
            for i in 0..nm {
                n[(i, i)] += lambda;
            }
            add_outer(&mut n, &pen);
            let rhs = h.transpose().to_owned();
            let (x, cond) = cholesky_solve(n, rhs)?;
            (x, cond, nm)
        }
        Method::MinimumVariance {
            noise_rms,
            covariance,
        } => {
            if !(noise_rms.is_finite() && *noise_rms > 0.0) {
                return Err(Error::invalid(
                    "noise_rms",
                    noise_rms,
                    "must be finite and > 0",
                ));
            }
            let s = covariance_factor(covariance.as_ref(), nm)?;
            let p = 1.0 / (noise_rms * noise_rms);
            let hs = h * &s; // slopes × r
            let r = s.ncols();
            let mut n = hs.transpose() * &hs * faer::Scale(p);
            for i in 0..r {
                n[(i, i)] += 1.0;
            }
            let pen_z: Vec<Vec<f64>> = pen
                .iter()
                .map(|uk| {
                    (0..r)
                        .map(|j| (0..nm).map(|i| s[(i, j)] * uk[i]).sum())
                        .collect()
                })
                .collect();
            add_outer(&mut n, &pen_z);
            let rhs = hs.transpose() * faer::Scale(p);
            let (x, cond) = cholesky_solve(n, rhs)?;
            (&s * x, cond, nm)
        }
    };
    let noise_propagation = matrix.squared_norm_l2();
    Ok(Reconstructor {
        matrix,
        diagnostics: Diagnostics {
            condition_h,
            condition_system,
            noise_propagation,
            modes_kept,
            singular_values: sv,
        },
    })
}

/// Largest condition number of `H` for which [`normal_equations`] replaces the SVD. The normal
/// matrix squares it: `H†` and the singular values computed from `HᵀH` carry relative rounding
/// errors of order `ε κ²` (1e-10 at κ = 670; elt-like's `H_t` has κ ≈ 185, 8e-12).
pub const NORMAL_EQUATIONS_MAX_CONDITION: f64 = 600.0;

/// Least squares (`lambda` = 0) or Tikhonov without penalties by the normal equations:
/// `N = HᵀH` (its lower triangle, one parallel product), its largest and smallest eigenvalues
/// (the squared extreme singular values of `H`, for the gate and the diagnostics) by Lanczos
/// on `N` and on `N⁻¹` (through its Cholesky factor), then `H† = (N + λI)⁻¹ Hᵀ` as one product
/// with the inverse from the Cholesky factor: the same `V diag(σ / (σ² + λ)) Uᵀ` as the SVD
/// filter, to rounding (`N`'s condition is at most [`NORMAL_EQUATIONS_MAX_CONDITION`]²), without
/// `U` and `V`. For an ELT-size `H` (8800 × 4400) this is about a fifth of the SVD's
/// multiply-adds, all in matrix products. `None` (the caller uses the SVD) when `H` has more
/// modes than slopes, is rank deficient or has `cond(H) >` [`NORMAL_EQUATIONS_MAX_CONDITION`].
fn normal_equations(h: MatRef<'_, f64>, lambda: f64) -> Result<Option<Reconstructor>> {
    use faer::linalg::matmul::triangular::{self, BlockStructure};
    use faer::linalg::solvers::{DenseSolveCore, SolveCore};
    let (ns, nm) = h.shape();
    if nm > ns || nm == 0 {
        return Ok(None);
    }
    let par = crate::math::par_above(ns as f64 * nm as f64 * nm as f64 / 2.0, 2e9);
    let mut n = Mat::<f64>::zeros(nm, nm);
    triangular::matmul(
        n.as_mut(),
        BlockStructure::TriangularLower,
        faer::Accum::Replace,
        h.transpose(),
        BlockStructure::Rectangular,
        h,
        BlockStructure::Rectangular,
        1.0,
        par,
    );
    for j in 0..nm {
        for i in 0..j {
            n[(i, j)] = n[(j, i)];
        }
    }
    let Ok(llt) = n.llt(Side::Lower) else {
        return Ok(None);
    };
    let hi = crate::math::largest_eigenvalue(nm, EIGENVALUE_TOLERANCE, |x, y| {
        crate::math::mat_vec(y, n.as_ref(), x, 1.0, false)
    });
    let inv_lo = crate::math::largest_eigenvalue(nm, EIGENVALUE_TOLERANCE, |x, y| {
        y.copy_from_slice(x);
        let y = faer::ColMut::from_slice_mut(y);
        llt.solve_in_place_with_conj(faer::Conj::No, y.as_mat_mut());
    });
    let lo = 1.0 / inv_lo;
    let max_ratio = NORMAL_EQUATIONS_MAX_CONDITION * NORMAL_EQUATIONS_MAX_CONDITION;
    if !(lo > 0.0 && hi.is_finite()) || hi > max_ratio * lo {
        return Ok(None);
    }
    let (smax, smin) = (hi.sqrt(), lo.sqrt());
    let condition_h = smax / smin;
    let condition_system = if lambda == 0.0 {
        condition_h
    } else {
        (smax * smax + lambda) / (smin * smin + lambda)
    };
    let inverse = if lambda == 0.0 {
        llt.inverse()
    } else {
        drop(llt);
        for i in 0..nm {
            n[(i, i)] += lambda;
        }
        let Ok(llt) = n.llt(Side::Lower) else {
            return Ok(None);
        };
        llt.inverse()
    };
    drop(n);
    let mut matrix = Mat::<f64>::zeros(nm, ns);
    faer::linalg::matmul::matmul(
        matrix.as_mut(),
        faer::Accum::Replace,
        inverse.as_ref(),
        h.transpose(),
        1.0,
        crate::math::par_above(ns as f64 * nm as f64 * nm as f64, 2e9),
    );
    let noise_propagation = matrix.squared_norm_l2();
    Ok(Some(Reconstructor {
        matrix,
        diagnostics: Diagnostics {
            condition_h,
            condition_system,
            noise_propagation,
            modes_kept: nm,
            singular_values: vec![smax, smin],
        },
    }))
}

/// The relative residual to which [`normal_equations`] finds `HᵀH`'s extreme eigenvalues: their
/// square roots, `H`'s extreme singular values, are then good to half of it or better.
const EIGENVALUE_TOLERANCE: f64 = 1e-12;

/// Thin SVD `H = U diag(s) Vᵀ` (singular values decreasing), on faer's parallel path for
/// ELT-size matrices (8800 × 4400: 10¹¹ multiply-adds), sequential below.
fn thin_svd(h: MatRef<'_, f64>) -> Result<(Vec<f64>, Mat<f64>, Mat<f64>)> {
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::linalg::svd::{self, ComputeSvdVectors};
    let (m, n) = h.shape();
    let k = m.min(n);
    let work = m as f64 * n as f64 * k as f64;
    let par = crate::math::par_above(work, 1e10);
    let mut u = Mat::<f64>::zeros(m, k);
    let mut v = Mat::<f64>::zeros(n, k);
    let mut s = faer::diag::Diag::<f64>::zeros(k);
    let scratch = svd::svd_scratch::<f64>(
        m,
        n,
        ComputeSvdVectors::Thin,
        ComputeSvdVectors::Thin,
        par,
        Default::default(),
    );
    svd::svd(
        h,
        s.as_mut(),
        Some(u.as_mut()),
        Some(v.as_mut()),
        par,
        MemStack::new(&mut MemBuffer::new(scratch)),
        Default::default(),
    )
    .map_err(|e| Error::Numerical(format!("SVD of H failed: {e:?}")))?;
    let sv = s.column_vector().iter().copied().collect();
    Ok((sv, u, v))
}

fn rank_error(cond: f64) -> Error {
    Error::Numerical(format!(
        "H is rank deficient (condition number {cond:.3e}): some modes are invisible to the sensor; \
         use TruncatedSvd, Tikhonov, MinimumVariance or an actuator penalty"
    ))
}

fn penalty_vectors(
    nm: usize,
    a: Option<MatRef<'_, f64>>,
    penalties: &[ActuatorPenalty],
) -> Result<Vec<Vec<f64>>> {
    if penalties.is_empty() {
        return Ok(Vec::new());
    }
    let a = a.ok_or_else(|| {
        Error::invalid(
            "a",
            "None",
            "actuator penalties need the basis' A (actuators x modes)",
        )
    })?;
    if a.ncols() != nm {
        return Err(Error::shape("A's columns against H's modes", nm, a.ncols()));
    }
    penalties
        .iter()
        .enumerate()
        .map(|(k, pnl)| {
            if pnl.pattern.len() != a.nrows() {
                return Err(Error::shape(
                    format!("penalties[{k}].pattern against A's actuators"),
                    a.nrows(),
                    pnl.pattern.len(),
                ));
            }
            if !(pnl.weight.is_finite() && pnl.weight >= 0.0) {
                return Err(Error::invalid(
                    format!("penalties[{k}].weight"),
                    pnl.weight,
                    "must be finite and >= 0",
                ));
            }
            let norm = pnl.pattern.iter().map(|x| x * x).sum::<f64>().sqrt();
            if !(norm.is_finite() && norm > 0.0) {
                return Err(Error::invalid(
                    format!("penalties[{k}].pattern"),
                    "zero or non-finite",
                    "needs a finite, non-zero pattern",
                ));
            }
            let scale = pnl.weight.sqrt() / norm;
            Ok((0..nm)
                .map(|j| {
                    scale
                        * (0..a.nrows())
                            .map(|i| a[(i, j)] * pnl.pattern[i])
                            .sum::<f64>()
                })
                .collect())
        })
        .collect()
}

fn add_outer(n: &mut Mat<f64>, vecs: &[Vec<f64>]) {
    for u in vecs {
        for i in 0..u.len() {
            for j in 0..u.len() {
                n[(i, j)] += u[i] * u[j];
            }
        }
    }
}

/// Solves the SPD system `N X = B` by Cholesky and returns `X` with `cond(N)` (from its
/// eigenvalues).
fn cholesky_solve(n: Mat<f64>, rhs: Mat<f64>) -> Result<(Mat<f64>, f64)> {
    let eig = n
        .self_adjoint_eigenvalues(Side::Lower)
        .map_err(|e| Error::Numerical(format!("eigenvalues of the normal matrix failed: {e:?}")))?;
    let (lo, hi) = (eig[0], eig[eig.len() - 1]);
    let cond = if lo > 0.0 { hi / lo } else { f64::INFINITY };
    if lo.is_nan() || lo <= hi * f64::EPSILON * n.nrows() as f64 {
        return Err(rank_error(cond));
    }
    let llt = n.llt(Side::Lower).map_err(|_| rank_error(cond))?;
    Ok((llt.solve(rhs.as_ref()), cond))
}

/// `S` with `C = S Sᵀ`, from the eigendecomposition of `C`; directions with (relative)
/// eigenvalue below 1e-12 are dropped, negative ones below -1e-6 are an error.
fn covariance_factor(c: MatRef<'_, f64>, nm: usize) -> Result<Mat<f64>> {
    if c.nrows() != nm || c.ncols() != nm {
        return Err(Error::shape(
            "covariance against H's modes",
            format!("{nm} x {nm}"),
            format!("{} x {}", c.nrows(), c.ncols()),
        ));
    }
    for i in 0..nm {
        for j in 0..nm {
            let (x, y) = (c[(i, j)], c[(j, i)]);
            if !x.is_finite() {
                return Err(Error::invalid("covariance", x, "entries must be finite"));
            }
            if (x - y).abs() > 1e-10 * (x.abs() + y.abs()).max(f64::MIN_POSITIVE) {
                return Err(Error::invalid(
                    format!("covariance[({i}, {j})]"),
                    x,
                    format!("must equal covariance[({j}, {i})] = {y} (symmetric)"),
                ));
            }
        }
    }
    // Decompose C / max|C_ij| (covariances in m² are ~1e-13; keep the solver in unit range).
    let scale = (0..nm)
        .flat_map(|j| (0..nm).map(move |i| (i, j)))
        .map(|(i, j)| c[(i, j)].abs())
        .fold(0.0, f64::max);
    if scale == 0.0 {
        return Err(Error::invalid(
            "covariance",
            "all zero",
            "must be positive semi-definite and non-zero",
        ));
    }
    let cs = Mat::from_fn(nm, nm, |i, j| c[(i, j)] / scale);
    let evd = cs.self_adjoint_eigen(Side::Lower).map_err(|e| {
        Error::Numerical(format!(
            "eigendecomposition of the covariance failed: {e:?}"
        ))
    })?;
    let vals: Vec<f64> = evd.S().column_vector().iter().copied().collect();
    let top = vals.iter().copied().fold(0.0, f64::max);
    if top <= 0.0 {
        return Err(Error::invalid(
            "covariance",
            "no positive eigenvalue",
            "must be positive semi-definite and non-zero",
        ));
    }
    if let Some(&neg) = vals.iter().find(|&&l| l < -1e-6 * top) {
        return Err(Error::invalid(
            "covariance",
            format!("eigenvalue {neg:e}"),
            "must be positive semi-definite",
        ));
    }
    // Covariances computed by FFT or quadrature are positive semi-definite only to rounding
    // (~1e-12 of the largest variance); directions below 1e-12 are treated as zero variance.
    let keep: Vec<usize> = (0..nm).filter(|&k| vals[k] > 1e-12 * top).collect();
    let u = evd.U();
    Ok(Mat::from_fn(nm, keep.len(), |i, j| {
        u[(i, keep[j])] * (vals[keep[j]] * scale).sqrt()
    }))
}

/// The piston pattern (all ones) for `n_actuators`.
pub fn piston_pattern(n_actuators: usize) -> Vec<f64> {
    vec![1.0; n_actuators]
}

/// The waffle pattern `(-1)^(i + j)` of actuators on a square grid, from their positions
/// (metres); `(i, j)` are the grid indices, inferred from the smallest spacing. Errors if the
/// positions are not on a regular grid.
pub fn waffle_pattern(positions: &[(f64, f64)]) -> Result<Vec<f64>> {
    if positions.is_empty() {
        return Err(Error::invalid(
            "positions",
            "none",
            "need at least one actuator",
        ));
    }
    let (_, _, ix) = crate::math::grid_indices(positions, |p| p.0, "positions")?;
    let (_, _, iy) = crate::math::grid_indices(positions, |p| p.1, "positions")?;
    Ok(ix
        .iter()
        .zip(&iy)
        .map(|(i, j)| if (i + j) % 2 == 0 { 1.0 } else { -1.0 })
        .collect())
}

// ---------------------------------------------------------------------------------------------
// Configuration: `[reconstructor]`
// ---------------------------------------------------------------------------------------------

/// The variant of eq. H a configuration asks for (TOML `kind = "least-squares"`, the default,
/// `"tsvd"` with `threshold`, `"tikhonov"` with `lambda`, or `"map"`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum ReconstructorKind {
    /// P = I, Q = 0.
    #[default]
    LeastSquares,
    /// Truncated SVD: singular values below `threshold` × the largest are dropped.
    Tsvd {
        /// Relative singular-value cut-off, in (0, 1).
        threshold: f64,
    },
    /// Q = λ·λ_max(HᵀH)·I.
    Tikhonov {
        /// λ relative to the largest eigenvalue of HᵀH, > 0.
        lambda: f64,
    },
    /// Minimum variance / MAP: P = (σ² I)⁻¹ from `sensor.slope_noise_rad`, Q = the von Kármán
    /// covariance⁻¹ of the modes at the atmosphere's r0 and L0.
    Map,
}

impl ReconstructorKind {
    /// The TOML spelling of the kind.
    pub fn name(&self) -> &'static str {
        match self {
            ReconstructorKind::LeastSquares => "least-squares",
            ReconstructorKind::Tsvd { .. } => "tsvd",
            ReconstructorKind::Tikhonov { .. } => "tikhonov",
            ReconstructorKind::Map => "map",
        }
    }
}

/// `[reconstructor]`.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "ReconstructorToml", into = "ReconstructorToml")]
pub struct ReconstructorConfig {
    /// Which variant, with its parameter. Default least squares.
    pub kind: ReconstructorKind,
    /// Actuator penalty on the waffle pattern, relative to λ_max(HᵀH), ≥ 0. Default 0.
    pub waffle_penalty: f64,
    /// Actuator penalty on piston, relative to λ_max(HᵀH), ≥ 0. Default 0.
    pub piston_penalty: f64,
}

/// The TOML form of [`ReconstructorConfig`].
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ReconstructorToml {
    #[serde(default = "least_squares")]
    kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    threshold: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    lambda: Option<f64>,
    #[serde(default)]
    waffle_penalty: f64,
    #[serde(default)]
    piston_penalty: f64,
}

fn least_squares() -> String {
    "least-squares".into()
}

impl TryFrom<ReconstructorToml> for ReconstructorConfig {
    type Error = String;

    fn try_from(t: ReconstructorToml) -> std::result::Result<Self, String> {
        use crate::config::keyed_error;
        let only = |k: &str, kind: &str| {
            keyed_error(k, "(set)", format!("only applies to kind = \"{kind}\""))
        };
        let kind = match t.kind.as_str() {
            "least-squares" => ReconstructorKind::LeastSquares,
            "tsvd" => ReconstructorKind::Tsvd {
                threshold: t.threshold.ok_or_else(|| {
                    keyed_error(
                        "threshold",
                        "(missing)",
                        "required for kind = \"tsvd\": relative cut-off in (0, 1)",
                    )
                })?,
            },
            "tikhonov" => ReconstructorKind::Tikhonov {
                lambda: t.lambda.ok_or_else(|| {
                    keyed_error(
                        "lambda",
                        "(missing)",
                        "required for kind = \"tikhonov\": relative weight > 0",
                    )
                })?,
            },
            "map" => ReconstructorKind::Map,
            other => {
                return Err(keyed_error(
                    "kind",
                    format!("\"{other}\""),
                    "must be one of least-squares, tsvd, tikhonov, map",
                ));
            }
        };
        if t.threshold.is_some() && !matches!(kind, ReconstructorKind::Tsvd { .. }) {
            return Err(only("threshold", "tsvd"));
        }
        if t.lambda.is_some() && !matches!(kind, ReconstructorKind::Tikhonov { .. }) {
            return Err(only("lambda", "tikhonov"));
        }
        Ok(ReconstructorConfig {
            kind,
            waffle_penalty: t.waffle_penalty,
            piston_penalty: t.piston_penalty,
        })
    }
}

impl From<ReconstructorConfig> for ReconstructorToml {
    fn from(r: ReconstructorConfig) -> Self {
        let (threshold, lambda) = match r.kind {
            ReconstructorKind::Tsvd { threshold } => (Some(threshold), None),
            ReconstructorKind::Tikhonov { lambda } => (None, Some(lambda)),
            _ => (None, None),
        };
        ReconstructorToml {
            kind: r.kind.name().into(),
            threshold,
            lambda,
            waffle_penalty: r.waffle_penalty,
            piston_penalty: r.piston_penalty,
        }
    }
}

impl ReconstructorConfig {
    /// Checks `[reconstructor]`; MAP needs an atmosphere (`has_atmosphere`) and a slope noise
    /// `slope_noise_rad` > 0 (P is its inverse covariance).
    pub(crate) fn validate(
        &self,
        v: &Check,
        has_atmosphere: bool,
        slope_noise_rad: f64,
    ) -> Result<()> {
        match self.kind {
            ReconstructorKind::Tsvd { threshold: t } => {
                if !(t > 0.0 && t < 1.0) {
                    return Err(v.err("reconstructor.threshold", t, "must be in (0, 1)"));
                }
            }
            ReconstructorKind::Tikhonov { lambda } => v.positive("reconstructor.lambda", lambda)?,
            ReconstructorKind::Map => {
                if !has_atmosphere {
                    return Err(v.err("reconstructor.kind", "\"map\"", "the MAP reconstructor needs an [atmosphere] section (r0 for the mode covariance)"));
                }
                if slope_noise_rad <= 0.0 {
                    return Err(v.err(
                        "sensor.slope_noise_rad",
                        slope_noise_rad,
                        "must be > 0 for reconstructor.kind = \"map\" (P is the inverse noise covariance)",
                    ));
                }
            }
            ReconstructorKind::LeastSquares => {}
        }
        v.at_least("reconstructor.waffle_penalty", self.waffle_penalty, 0.0)?;
        v.at_least("reconstructor.piston_penalty", self.piston_penalty, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::modes::tests::{gaussian, pupil};
    use crate::modes::{Truncation, natural_modes};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// A geometric Shack-Hartmann on the test pupil grid: `n` pixels across `d`, subapertures
    /// of `k` x `k` pixels, valid when fully illuminated; slope = mean finite-difference
    /// gradient over the subaperture. Returns the gradient operator (slopes x points).
    fn shack_hartmann(pts: &[(f64, f64)], n: usize, d: f64, k: usize) -> Mat<f64> {
        let h = d / n as f64;
        let mut at = vec![usize::MAX; n * n];
        for (p, &(x, y)) in pts.iter().enumerate() {
            let i = ((x + d / 2.0) / h - 0.5).round() as usize;
            let j = ((y + d / 2.0) / h - 0.5).round() as usize;
            at[j * n + i] = p;
        }
        let ns = n / k;
        let mut rows: Vec<Vec<(usize, f64)>> = Vec::new();
        let mut ys: Vec<Vec<(usize, f64)>> = Vec::new();
        for sj in 0..ns {
            for si in 0..ns {
                let px = |a: usize, b: usize| at[(sj * k + b) * n + si * k + a];
                if (0..k).any(|a| (0..k).any(|b| px(a, b) == usize::MAX)) {
                    continue;
                }
                let c = 1.0 / (k as f64 * (k - 1) as f64 * h);
                let mut rx = Vec::new();
                let mut ry = Vec::new();
                for b in 0..k {
                    rx.push((px(k - 1, b), c));
                    rx.push((px(0, b), -c));
                    ry.push((px(b, k - 1), c));
                    ry.push((px(b, 0), -c));
                }
                rows.push(rx);
                ys.push(ry);
            }
        }
        rows.extend(ys);
        let mut g = Mat::zeros(rows.len(), pts.len());
        for (r, row) in rows.iter().enumerate() {
            for &(p, v) in row {
                g[(r, p)] += v;
            }
        }
        g
    }

    struct System {
        h: Mat<f64>,
        a: Mat<f64>,
        positions: Vec<(f64, f64)>,
    }

    /// H for the first `n_modes` natural modes of a 9 x 9 mirror on a 24-pixel pupil seen by
    /// an 8 x 8 Shack-Hartmann (Fried geometry: actuators at subaperture corners).
    fn system(n_modes: usize) -> System {
        let (n, d) = (24, 2.0);
        let pts = pupil(n, d, 0.0);
        let r = gaussian(&pts, 9, d, 0.15);
        let w = vec![1.0; pts.len()];
        let b = natural_modes(&r.as_ref(), &w, Truncation::Count(n_modes)).unwrap();
        let g = shack_hartmann(&pts, n, d, 3);
        let pitch = d / 8.0;
        let positions = (0..81)
            .map(|a| ((a % 9) as f64 * pitch - 1.0, (a / 9) as f64 * pitch - 1.0))
            .collect();
        System {
            h: &g * b.modes(),
            a: b.a().to_owned(),
            positions,
        }
    }

    fn rel(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
        (a - b).norm_l2() / b.norm_l2()
    }

    #[test]
    fn least_squares_recovers_modes_from_noise_free_slopes() {
        let sys = system(40);
        assert!(sys.h.nrows() >= 80, "{} slopes", sys.h.nrows());
        // Drop the (invisible) piston mode for a full-rank H.
        let h = sys.h.subcols(1, 39).to_owned();
        let rec = build(h.as_ref(), &Method::LeastSquares).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let c = Mat::from_fn(39, 1, |_, _| StandardNormal.sample(&mut rng));
        let s = &h * &c;
        let chat = rec.matrix() * &s;
        assert!(
            rel(chat.as_ref(), c.as_ref()) < 1e-8,
            "{}",
            rel(chat.as_ref(), c.as_ref())
        );
        let d = rec.diagnostics();
        assert_eq!(d.modes_kept, 39);
        assert!(
            d.condition_h > 1.0 && d.condition_h < 1e4,
            "cond {}",
            d.condition_h
        );
        assert_eq!(d.condition_system, d.condition_h);
        let via_apply = rec.apply(s.col_as_slice(0)).unwrap();
        assert!((via_apply[5] - chat[(5, 0)]).abs() < 1e-12);
        // A mode exactly invisible to the sensor (piston: every slope of a constant is 0)
        // makes H rank deficient, and least squares refuses.
        let hp = Mat::from_fn(
            h.nrows(),
            40,
            |i, j| if j == 0 { 0.0 } else { h[(i, j - 1)] },
        );
        let err = build(hp.as_ref(), &Method::LeastSquares).unwrap_err();
        assert!(err.to_string().contains("rank deficient"), "{err}");
    }

    /// The normal-equations path against the SVD's (the computation it replaced): the same
    /// reconstructor, singular values and diagnostics to 1e-10 relative, least squares and
    /// Tikhonov; and the SVD is kept where κ exceeds NORMAL_EQUATIONS_MAX_CONDITION.
    #[test]
    fn normal_equations_equal_the_svd() {
        let sys = system(40);
        let h = sys.h.subcols(1, 39).to_owned();
        let s2 = build_inner(h.as_ref(), &Method::LeastSquares, None, &[], false)
            .unwrap()
            .diagnostics()
            .singular_values[0]
            .powi(2);
        for method in [
            Method::LeastSquares,
            Method::Tikhonov { lambda: 1e-3 * s2 },
            Method::Tikhonov { lambda: 0.0 },
        ] {
            let svd = build_inner(h.as_ref(), &method, None, &[], false).unwrap();
            let ne = build_inner(h.as_ref(), &method, None, &[], true).unwrap();
            let kappa = svd.diagnostics().condition_h;
            assert!(
                kappa > 2.0 && kappa < NORMAL_EQUATIONS_MAX_CONDITION,
                "κ {kappa}"
            );
            let normal = normal_equations(h.as_ref(), 0.0).unwrap();
            assert!(normal.is_some(), "the fast path is the one taken");
            let d = rel(ne.matrix(), svd.matrix());
            assert!(d < 1e-10, "{method:?}: H† differs by {d:e}");
            let (a, b) = (ne.diagnostics(), svd.diagnostics());
            let close = |x: f64, y: f64| (x - y).abs() <= 1e-10 * y.abs();
            assert!(close(a.condition_h, b.condition_h), "{a:?} {b:?}");
            assert!(close(a.condition_system, b.condition_system));
            assert!(close(a.noise_propagation, b.noise_propagation));
            assert_eq!(a.modes_kept, b.modes_kept);
            // The normal equations keep the extreme singular values only.
            let (sa, sb) = (&a.singular_values, &b.singular_values);
            assert_eq!(sa.len(), 2);
            for (x, y) in [(sa[0], sb[0]), (sa[1], sb[sb.len() - 1])] {
                assert!((x - y).abs() <= 1e-10 * y, "{x} {y}");
            }
        }
        // An ill-conditioned H (one column nearly a copy of another) keeps the SVD.
        let mut bad = h.clone();
        for i in 0..bad.nrows() {
            bad[(i, 1)] = h[(i, 0)] + 1e-6 * h[(i, 1)];
        }
        assert!(normal_equations(bad.as_ref(), 0.0).unwrap().is_none());
        let a = build_inner(bad.as_ref(), &Method::LeastSquares, None, &[], true).unwrap();
        let b = build_inner(bad.as_ref(), &Method::LeastSquares, None, &[], false).unwrap();
        assert_eq!(a.matrix(), b.matrix());
        // More modes than slopes: no normal path (and least squares refuses, as before).
        assert!(normal_equations(h.transpose(), 0.0).unwrap().is_none());
    }

    #[test]
    fn noise_error_variance_matches_trace() {
        let sys = system(40);
        let h = sys.h.subcols(1, 39).to_owned();
        let rec = build(h.as_ref(), &Method::LeastSquares).unwrap();
        let sigma = 0.3;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let draws = 2000;
        let ns = h.nrows();
        let noise = Mat::from_fn(ns, draws, |_, _| {
            sigma * Distribution::<f64>::sample(&StandardNormal, &mut rng)
        });
        // c_hat - c = H† n for noise-free-consistent slopes.
        let err = rec.matrix() * &noise;
        let measured = err.squared_norm_l2() / draws as f64;
        let predicted = rec.diagnostics().noise_propagation * sigma * sigma;
        assert!(
            (measured / predicted - 1.0).abs() < 0.1,
            "measured {measured}, predicted {predicted}"
        );
    }

    #[test]
    fn tikhonov_tends_to_least_squares() {
        let sys = system(40);
        let h = sys.h.subcols(1, 39).to_owned();
        let ls = build(h.as_ref(), &Method::LeastSquares).unwrap();
        let s2 = ls.diagnostics().singular_values[0].powi(2);
        let mut last = f64::INFINITY;
        for &l in &[1e-2, 1e-4, 1e-6, 1e-10] {
            let t = build(h.as_ref(), &Method::Tikhonov { lambda: l * s2 }).unwrap();
            let d = rel(t.matrix(), ls.matrix());
            assert!(d < last, "lambda {l}: {d} not below {last}");
            last = d;
            assert!(
                t.diagnostics().noise_propagation
                    <= ls.diagnostics().noise_propagation * (1.0 + 1e-12)
            );
        }
        assert!(last < 1e-6, "{last}");
        // The Cholesky path (used with penalties) gives the same matrix as the SVD filter.
        let lam = 1e-3 * s2;
        let t = build(h.as_ref(), &Method::Tikhonov { lambda: lam }).unwrap();
        let zero = ActuatorPenalty {
            pattern: piston_pattern(81),
            weight: 0.0,
        };
        let tc = build_with_penalties(
            h.as_ref(),
            &Method::Tikhonov { lambda: lam },
            Some(sys.a.subcols(1, 39)),
            &[zero],
        )
        .unwrap();
        assert!(rel(tc.matrix(), t.matrix()) < 1e-10);
        assert!(build(h.as_ref(), &Method::Tikhonov { lambda: -1.0 }).is_err());
    }

    #[test]
    fn truncated_svd_drops_modes_below_threshold() {
        let sys = system(60);
        let full = build(sys.h.as_ref(), &Method::TruncatedSvd { threshold: 1e-12 }).unwrap();
        let sv = full.diagnostics().singular_values.clone();
        let thr = 0.05;
        let t = build(sys.h.as_ref(), &Method::TruncatedSvd { threshold: thr }).unwrap();
        let kept = sv.iter().filter(|&&s| s >= thr * sv[0]).count();
        assert!(kept < 60 && kept > 10, "kept {kept}");
        assert_eq!(t.diagnostics().modes_kept, kept);
        assert!(
            (t.diagnostics().condition_system - sv[0] / sv[kept - 1]).abs()
                < 1e-9 * sv[0] / sv[kept - 1]
        );
        // H† H is the projector onto the kept right singular vectors: rank = kept, idempotent.
        let p = t.matrix() * &sys.h;
        let trace: f64 = (0..60).map(|i| p[(i, i)]).sum();
        assert!((trace - kept as f64).abs() < 1e-8, "trace {trace}");
        assert!(rel((&p * &p).as_ref(), p.as_ref()) < 1e-8);
        // Slopes along a dropped left singular vector reconstruct to zero.
        let svd = sys.h.thin_svd().unwrap();
        let u_drop = svd.U().col(kept).to_owned();
        let c = t.matrix() * &u_drop;
        assert!(c.norm_l2() < 1e-10 * t.matrix().norm_l2());
        assert!(build(sys.h.as_ref(), &Method::TruncatedSvd { threshold: 1.5 }).is_err());
    }

    #[test]
    fn minimum_variance_is_eq_h_with_the_kolmogorov_prior() {
        use crate::atmosphere::VonKarman;
        use crate::modes::modal_covariance;
        let (n, d) = (24, 2.0);
        let pts = pupil(n, d, 0.0);
        let r = gaussian(&pts, 9, d, 0.15);
        let w = vec![1.0; pts.len()];
        let b = natural_modes(&r.as_ref(), &w, Truncation::Count(40)).unwrap();
        let h = shack_hartmann(&pts, n, d, 3) * b.modes();
        let turb = VonKarman::new(0.1, 30.0).unwrap();
        let c = modal_covariance(&b, &pts, &turb).unwrap();
        let sigma = 1e-7; // slope noise (rad of tilt)
        let mv = build(
            h.as_ref(),
            &Method::MinimumVariance {
                noise_rms: sigma,
                covariance: c.clone(),
            },
        )
        .unwrap();
        // Independent primal form of eq. H with Q = C⁻¹, P = I/σ², by LU (C is well conditioned
        // enough here for the check).
        let cinv = c.partial_piv_lu().solve(Mat::<f64>::identity(40, 40));
        let p = 1.0 / (sigma * sigma);
        let nmat = &cinv + h.transpose() * &h * faer::Scale(p);
        let primal = nmat.partial_piv_lu().solve(h.transpose() * faer::Scale(p));
        assert!(
            rel(mv.matrix(), primal.as_ref()) < 1e-6,
            "{}",
            rel(mv.matrix(), primal.as_ref())
        );
        // MV beats LS in expected error: E|c_hat - c|² = tr((I - H†H) C (I - H†H)ᵀ) + σ² tr(H†H†ᵀ).
        let err = |hd: MatRef<'_, f64>| {
            let e = Mat::<f64>::identity(40, 40) - hd * &h;
            (&e * &c * e.transpose())
                .diagonal()
                .column_vector()
                .iter()
                .sum::<f64>()
                + sigma * sigma * hd.squared_norm_l2()
        };
        let ls = build(h.as_ref(), &Method::TruncatedSvd { threshold: 1e-6 }).unwrap();
        assert!(err(mv.matrix()) < err(ls.matrix()));
        assert!(mv.diagnostics().condition_system >= 1.0);
        // A zero prior variance (Noll's piston) means "never estimated".
        let mut c0 = c.clone();
        for k in 0..40 {
            c0[(0, k)] = 0.0;
            c0[(k, 0)] = 0.0;
        }
        let mv0 = build(
            h.as_ref(),
            &Method::MinimumVariance {
                noise_rms: sigma,
                covariance: c0,
            },
        )
        .unwrap();
        assert!(mv0.matrix().row(0).norm_l2() < 1e-12 * mv0.matrix().norm_l2());
        // Bad input.
        assert!(
            build(
                h.as_ref(),
                &Method::MinimumVariance {
                    noise_rms: 0.0,
                    covariance: c.clone()
                }
            )
            .is_err()
        );
        assert!(
            build(
                h.as_ref(),
                &Method::MinimumVariance {
                    noise_rms: 1.0,
                    covariance: Mat::identity(3, 3)
                }
            )
            .is_err()
        );
        let mut asym = c.clone();
        asym[(1, 2)] *= 2.0;
        assert!(
            build(
                h.as_ref(),
                &Method::MinimumVariance {
                    noise_rms: 1.0,
                    covariance: asym
                }
            )
            .is_err()
        );
    }

    #[test]
    fn waffle_and_piston_penalties_suppress_their_patterns() {
        let sys = system(60);
        let waffle = waffle_pattern(&sys.positions).unwrap();
        assert_eq!(waffle[0], 1.0);
        assert_eq!(waffle[1], -1.0);
        assert_eq!(waffle[9], -1.0);
        let s2 = build(sys.h.as_ref(), &Method::TruncatedSvd { threshold: 1e-12 })
            .unwrap()
            .diagnostics()
            .singular_values[0]
            .powi(2);
        let method = Method::Tikhonov { lambda: 1e-8 * s2 };
        let plain = build(sys.h.as_ref(), &method).unwrap();
        let pens = [
            ActuatorPenalty {
                pattern: waffle.clone(),
                weight: s2,
            },
            ActuatorPenalty {
                pattern: piston_pattern(81),
                weight: s2,
            },
        ];
        let pen =
            build_with_penalties(sys.h.as_ref(), &method, Some(sys.a.as_ref()), &pens).unwrap();
        // Pattern content of the commands R = A H† for random slopes.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let s = Mat::from_fn(sys.h.nrows(), 200, |_, _| {
            Distribution::<f64>::sample(&StandardNormal, &mut rng)
        });
        let content = |hd: MatRef<'_, f64>, p: &[f64]| {
            let cmds = &sys.a * hd * &s;
            let pn = p.iter().map(|x| x * x).sum::<f64>().sqrt();
            (0..200)
                .map(|k| (0..81).map(|i| p[i] * cmds[(i, k)]).sum::<f64>().powi(2))
                .sum::<f64>()
                .sqrt()
                / pn
        };
        let (w0, w1) = (
            content(plain.matrix(), &waffle),
            content(pen.matrix(), &waffle),
        );
        let (p0, p1) = (
            content(plain.matrix(), &piston_pattern(81)),
            content(pen.matrix(), &piston_pattern(81)),
        );
        assert!(w1 < 0.1 * w0, "waffle {w0} -> {w1}");
        assert!(p1 < 0.1 * p0, "piston {p0} -> {p1}");
        assert!(pen.diagnostics().condition_system < plain.diagnostics().condition_system);
        // Misuse is refused.
        assert!(build_with_penalties(sys.h.as_ref(), &method, None, &pens).is_err());
        assert!(
            build_with_penalties(
                sys.h.as_ref(),
                &Method::TruncatedSvd { threshold: 0.1 },
                Some(sys.a.as_ref()),
                &pens
            )
            .is_err()
        );
        let short = [ActuatorPenalty {
            pattern: vec![1.0; 3],
            weight: 1.0,
        }];
        assert!(
            build_with_penalties(sys.h.as_ref(), &method, Some(sys.a.as_ref()), &short).is_err()
        );
        assert!(waffle_pattern(&[(0.0, 0.0), (1.0, 0.0), (1.3, 0.0)]).is_err());
    }

    #[test]
    fn bad_h_is_refused() {
        let mut h = Mat::<f64>::identity(4, 2);
        h[(0, 1)] = f64::NAN;
        assert!(build(h.as_ref(), &Method::LeastSquares).is_err());
        assert!(build(Mat::<f64>::zeros(0, 2).as_ref(), &Method::LeastSquares).is_err());
        let rec = build(Mat::<f64>::identity(4, 2).as_ref(), &Method::LeastSquares).unwrap();
        assert!(rec.apply(&[1.0, 2.0]).is_err());
    }
}
