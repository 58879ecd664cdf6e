//! Modal bases of a deformable mirror, the woofer-tweeter cross-fits, and Gram–Schmidt.
//!
//! One type, [`ModeBasis`], serves every basis (natural mirror modes, Zernikes fitted by a
//! mirror, Karhunen–Loève modes, the shared woofer-tweeter modes). It holds, for `n` modes on a
//! mirror of `m` actuators sampled at `p` pupil points:
//!
//! - `A` (m × n), paper eq. A, `a = A c`: column i is the actuator commands (surface metres)
//!   that best produce mode i;
//! - `A† = (AᵀA)⁻¹Aᵀ` (n × m), computed from a thin QR factorisation of `A`, so `A† A = I`;
//! - the modes `b_i` sampled on the pupil points (p × n), optical path in metres per unit
//!   coefficient. For natural and KL modes and the tweeter's shared modes these are exactly
//!   `R A` (`R` the influence matrix, points × actuators, reflection factor inside). For modes
//!   defined as target functions (Zernikes, the woofer's shared modes) they are the targets,
//!   and `R A` differs from them by the per-mode fit error the basis carries, as in the paper's
//!   `phi_b = sum a_i r_i + e_fit`.
//!   A basis built from a sparse `R` (the design's mirrors) keeps `R` and `Rᵀ W R` rather than
//!   these maps: pupil inner products of such modes run in actuator space,
//!   `<R x, R y> = xᵀ (Rᵀ W R) y`, and the points × n maps are formed only when
//!   [`ModeBasis::modes`] is called (ELT size: 39 900 × 4400 values, 1.4 GB).
//!
//! **Pupil inner product.** All pupil integrals are weighted sums normalised by the total
//! weight, `<f, g> = sum_p w_p f_p g_p / sum_p w_p`, i.e. means over the pupil. A mode with
//! `<b, b> = 1` has unit RMS wavefront; bases built here are normalised that way, so an
//! orthonormal basis has `M = I` and coefficients in metres RMS of optical path.
//!
//! **Natural modes** (paper section 2.2): eigenvectors `v_i` of `M_ij = <r_i, r_j>`
//! (`= Rᵀ W R / sum w`), ordered by decreasing eigenvalue `lambda_i`; `A_i = v_i / sqrt(lambda_i)`
//! makes mode i unit RMS, and the modes are orthonormal in the pupil inner product. Eigenvalues
//! below `1e-12 lambda_1` are numerically outside the pupil and never kept.
//!
//! **Cross-fits** (eqs. M, C, CrossFit, HilbertNotation): `M_w = [<b_wi, b_wj>]⁻¹`,
//! `M_t = [<b_ti, b_tj>]⁻¹`, `C_wt = [<b_wi, b_tj>]` (woofer modes × tweeter modes); the
//! tweeter-to-woofer projection is `c_w = M_w C_wt c_t`, and `M_t C_wtᵀ` gives the least-squares
//! fit of each woofer mode by the tweeter's modes. See [`cross_fit`].
//!
//! **Gram–Schmidt** ([`shared_modes`], the paper's section 4 construction): the tweeter basis
//! is the pupil-inner-product Gram–Schmidt of [the woofer modes as fitted by the tweeter, then
//! the tweeter's natural modes in order], truncated to a requested count. The first `n_w` of
//! these are the shared modes; the woofer's modes are defined as the same functions (the
//! woofer's commands are its least-squares fit of them), so `C_wt = [I 0]`, `M_w = I`,
//! `M_t = I` and the overlap identity `M_t C_wtᵀ M_w C_wt c_t = c_t` hold to rounding, while
//! what the woofer physically produces differs by its fit error (reported, with the cross-fit
//! of the woofer's as-built modes against the tweeter).
//! Functions the sensor cannot see (pupil piston) can be excluded: every mode is then
//! orthogonal to their tweeter fits, which keeps `H_t` well conditioned (ShaneAO size:
//! cond(H_t) 17 with piston excluded, 5e3 without).
//!
//! **Karhunen–Loève modes** ([`kl_modes`]): the eigenvectors of the von Kármán phase covariance
//! restricted to a mirror's mode space, `C_ij = <<b_i(x) B(x - x') b_j(x')>>`, ordered by
//! variance. The point-by-point covariance (p² entries, 1.2 GB at p = 12000) is never formed:
//! the pupil points must lie on a regular grid, and each weighted mode map is convolved with the
//! stationary covariance kernel `B(r)` by FFT on a grid padded to at least `2N - 1` (exact, no
//! wrap-around), see [`modal_covariance`].

mod symmetry;
pub mod zernike;

use crate::atmosphere::{VonKarman, phase_to_opd};
use crate::config::Check;
use crate::{Error, Result};
use faer::linalg::matmul::matmul;
use faer::sparse::{SparseColMat, SparseColMatRef, Triplet};
use faer::{Accum, Mat, MatRef, Par, Side};
use rustfft::FftPlanner;
use rustfft::num_complex::Complex64;
use std::sync::{Arc, OnceLock};

/// Eigenvalues below this fraction of the largest are numerically null (outside the pupil).
const NULL_EIGENVALUE: f64 = 1e-12;
/// A Gram–Schmidt candidate whose part outside the span so far is below this fraction of its
/// RMS is already spanned and skipped (normalising it would amplify rounding into a mode).
const GS_DROP: f64 = 1e-2;
/// Gram–Schmidt candidates projected together by matrix products (see [`shared_modes`]).
const GS_BLOCK: usize = 64;

/// An influence matrix `R` (pupil points × actuators): column j is actuator j's wavefront (metres
/// of optical path per metre of surface command, reflection factor included) at each point.
///
/// Implemented for faer's sparse column matrices and for dense matrix views.
pub trait Influence {
    /// Number of pupil points (rows).
    fn n_points(&self) -> usize;
    /// Number of actuators (columns).
    fn n_actuators(&self) -> usize;
    /// `R X` for a matrix `X` of actuator vectors (actuators × k), returning points × k.
    ///
    /// # Panics
    /// If `x.nrows() != self.n_actuators()` (an internal shape contract).
    fn apply(&self, x: MatRef<'_, f64>) -> Mat<f64>;
    /// `Rᵀ diag(w) R` (actuators × actuators).
    ///
    /// # Panics
    /// If `w.len() != self.n_points()` (an internal shape contract).
    fn weighted_gram(&self, w: &[f64]) -> Mat<f64>;
    /// An owned sparse copy, when the matrix is sparse: a basis built from it then keeps `R`
    /// (and `Rᵀ W R`) instead of its modes sampled on the pupil (see [`ModeBasis::modes`]).
    fn to_sparse(&self) -> Option<SparseColMat<usize, f64>> {
        None
    }
}

impl Influence for SparseColMatRef<'_, usize, f64> {
    fn n_points(&self) -> usize {
        self.nrows()
    }
    fn n_actuators(&self) -> usize {
        self.ncols()
    }
    fn apply(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        assert_eq!(x.nrows(), self.ncols());
        sparse_mul(*self, x)
    }
    fn weighted_gram(&self, w: &[f64]) -> Mat<f64> {
        assert_eq!(w.len(), self.nrows());
        // Row lists (actuator, value) per point, then sum w_p r_pi r_pj over each row's pairs:
        // cost sum_p k_p², k_p the actuators touching point p.
        let mut rows: Vec<Vec<(usize, f64)>> = vec![Vec::new(); self.nrows()];
        for j in 0..self.ncols() {
            for (i, &v) in self.row_idx_of_col(j).zip(self.val_of_col(j)) {
                rows[i].push((j, v));
            }
        }
        let n = self.ncols();
        let mut g = Mat::zeros(n, n);
        for (p, row) in rows.iter().enumerate() {
            for &(a, va) in row {
                for &(b, vb) in row {
                    g[(a, b)] += w[p] * va * vb;
                }
            }
        }
        g
    }
    fn to_sparse(&self) -> Option<SparseColMat<usize, f64>> {
        let t: Vec<Triplet<usize, usize, f64>> = (0..self.ncols())
            .flat_map(|j| {
                self.row_idx_of_col(j)
                    .zip(self.val_of_col(j))
                    .map(move |(i, &v)| Triplet::new(i, j, v))
            })
            .collect();
        SparseColMat::try_new_from_triplets(self.nrows(), self.ncols(), &t).ok()
    }
}

impl Influence for MatRef<'_, f64> {
    fn n_points(&self) -> usize {
        self.nrows()
    }
    fn n_actuators(&self) -> usize {
        self.ncols()
    }
    fn apply(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        assert_eq!(x.nrows(), self.ncols());
        let mut out = Mat::zeros(self.nrows(), x.ncols());
        matmul(out.as_mut(), Accum::Replace, *self, x, 1.0, Par::Seq);
        out
    }
    fn weighted_gram(&self, w: &[f64]) -> Mat<f64> {
        assert_eq!(w.len(), self.nrows());
        let wr = scale_rows(*self, w);
        let mut g = Mat::zeros(self.ncols(), self.ncols());
        matmul(
            g.as_mut(),
            Accum::Replace,
            self.transpose(),
            wr.as_ref(),
            1.0,
            Par::Seq,
        );
        g
    }
}

/// How many modes of an ordered basis to keep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Truncation {
    /// Every mode (for natural modes: every mode above the numerical null floor).
    All,
    /// The first `n` modes.
    Count(usize),
    /// Modes whose ordering value (eigenvalue, variance) is at least this fraction of the first
    /// mode's; must be in (0, 1].
    Relative(f64),
}

/// Which construction produced a [`ModeBasis`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BasisKind {
    /// Natural mirror modes (eigenvectors of `M_ij = <r_i, r_j>`).
    Natural,
    /// Noll Zernikes fitted by a mirror.
    Zernike,
    /// Karhunen–Loève modes of von Kármán turbulence in a mirror's space.
    KarhunenLoeve,
    /// Target functions given by the caller, fitted by a mirror.
    Fitted,
    /// Gram–Schmidt shared woofer-tweeter modes (see [`shared_modes`]).
    Shared,
}

/// A set of modes on one mirror: the mode-to-actuator matrix `A`, its left inverse, and the
/// modes sampled on the pupil. See the module documentation for conventions.
#[derive(Clone, Debug)]
pub struct ModeBasis {
    kind: BasisKind,
    a: Mat<f64>,
    a_pinv: OnceLock<Mat<f64>>,
    samples: Samples,
    weights: Vec<f64>,
    values: Vec<f64>,
    fit_errors: Vec<f64>,
    orthonormal: bool,
}

/// How a basis holds its modes on the pupil.
#[derive(Clone, Debug)]
enum Samples {
    /// The modes sampled on the pupil points (points × modes).
    Dense(Mat<f64>),
    /// The modes are exactly `R A`: the sparse influence matrix `R` and its weighted Gram matrix
    /// `Rᵀ W R` (weights normalised) are kept, so pupil inner products run in actuator space
    /// (`<R x, R y> = xᵀ (Rᵀ W R) y`) or through sparse products, and the dense points × modes
    /// matrix is formed only when [`ModeBasis::modes`] is called.
    Influence {
        r: Arc<SparseColMat<usize, f64>>,
        gram: Arc<SparseColMat<usize, f64>>,
        cache: OnceLock<Mat<f64>>,
    },
}

impl Samples {
    fn influence(r: &Arc<SparseColMat<usize, f64>>, gram: &Arc<SparseColMat<usize, f64>>) -> Self {
        Samples::Influence {
            r: r.clone(),
            gram: gram.clone(),
            cache: OnceLock::new(),
        }
    }
}

/// Dense work above this many multiply-adds runs on faer's parallel (rayon) path; below it,
/// thread wake-ups cost more than they save (CRATES.md).
const PARALLEL_WORK: f64 = 2e9;

fn par_for(work: f64) -> Par {
    crate::math::par_above(work, PARALLEL_WORK)
}

/// `A B` (dense), parallel when large.
fn mul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    mul_par(a, b, PARALLEL_WORK)
}

/// The Gram–Schmidt's block projections (n_s × k × 64, 10⁷–10⁹ multiply-adds each at ELT
/// size, a few ms to 40 ms) run in parallel above this: the split costs microseconds. At
/// [`PARALLEL_WORK`] all of elt-like's ran on one thread (10 s of the design).
const GS_PARALLEL_WORK: f64 = 1e8;

/// `A B` (dense), parallel above `threshold` multiply-adds.
fn mul_par(a: MatRef<'_, f64>, b: MatRef<'_, f64>, threshold: f64) -> Mat<f64> {
    let mut out = Mat::zeros(a.nrows(), b.ncols());
    let work = a.nrows() as f64 * a.ncols() as f64 * b.ncols() as f64;
    matmul(
        out.as_mut(),
        Accum::Replace,
        a,
        b,
        1.0,
        crate::math::par_above(work, threshold),
    );
    out
}

/// `f(A)` row by row for an `A` with zero rows (a mode space's unlit actuators), `f` a product
/// on the left: `f` is given only the others, and its result's rows for them are zero.
fn on_lit_rows(a: MatRef<'_, f64>, f: impl FnOnce(MatRef<'_, f64>) -> Mat<f64>) -> Mat<f64> {
    let rows = nonzero_rows(a);
    let p = f(rows_of(a, &rows).as_ref());
    let mut out = Mat::<f64>::zeros(a.nrows(), p.ncols());
    for (r, &i) in rows.iter().enumerate() {
        for j in 0..p.ncols() {
            out[(i, j)] = p[(r, j)];
        }
    }
    out
}

/// The rows `rows` of `a`, in that order.
fn rows_of(a: MatRef<'_, f64>, rows: &[usize]) -> Mat<f64> {
    Mat::from_fn(rows.len(), a.ncols(), |r, j| a[(rows[r], j)])
}

/// `A B` for an `A` with zero rows: only the others are multiplied.
fn mul_lit_rows(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    on_lit_rows(a, |a_lit| mul(a_lit, b))
}

/// `S X` for a sparse `S`.
fn sparse_mul(s: SparseColMatRef<'_, usize, f64>, x: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::zeros(s.nrows(), x.ncols());
    faer::sparse::linalg::matmul::sparse_dense_matmul(
        out.as_mut(),
        Accum::Replace,
        s,
        x,
        1.0,
        Par::Seq,
    );
    out
}

/// `Sᵀ X` for a sparse `S`.
fn sparse_t_mul(s: SparseColMatRef<'_, usize, f64>, x: MatRef<'_, f64>) -> Mat<f64> {
    let mut out = Mat::zeros(s.ncols(), x.ncols());
    faer::sparse::linalg::matmul::sparse_dense_matmul(
        out.as_mut(),
        Accum::Replace,
        s.transpose(),
        x,
        1.0,
        Par::Seq,
    );
    out
}

/// The non-zero entries of a dense matrix as a sparse one.
fn sparsify(m: &Mat<f64>) -> Result<SparseColMat<usize, f64>> {
    let mut t = Vec::new();
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if m[(i, j)] != 0.0 {
                t.push(Triplet::new(i, j, m[(i, j)]));
            }
        }
    }
    SparseColMat::try_new_from_triplets(m.nrows(), m.ncols(), &t)
        .map_err(|e| Error::Numerical(format!("sparse Gram matrix: {e:?}")))
}

/// The rows of `a` with a non-zero entry (the actuators a basis uses; the others contribute
/// exact zeros to every product over actuators).
fn nonzero_rows(a: MatRef<'_, f64>) -> Vec<usize> {
    let mut used = vec![false; a.nrows()];
    for j in 0..a.ncols() {
        for (u, &x) in used.iter_mut().zip(a.col(j).iter()) {
            *u |= x != 0.0;
        }
    }
    (0..a.nrows()).filter(|&i| used[i]).collect()
}

/// `Aᵀ G A` for a symmetric sparse `G` (actuators²): the lower triangle by one product (half
/// the multiply-adds of the full one), mirrored.
/// Only the rows where `A` is not zero (the lit actuators) enter the product.
fn influence_gram(a: MatRef<'_, f64>, g: SparseColMatRef<'_, usize, f64>) -> Mat<f64> {
    use faer::linalg::matmul::triangular::{self, BlockStructure};
    let ga = sparse_mul(g, a);
    let rows = nonzero_rows(a);
    let n = a.ncols();
    let (a_lit, ga_lit) = (rows_of(a, &rows), rows_of(ga.as_ref(), &rows));
    drop(ga);
    let mut out = Mat::<f64>::zeros(n, n);
    let work = rows.len() as f64 * n as f64 * n as f64 / 2.0;
    triangular::matmul(
        out.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Replace,
        a_lit.transpose(),
        BlockStructure::Rectangular,
        ga_lit.as_ref(),
        BlockStructure::Rectangular,
        1.0,
        par_for(work),
    );
    for j in 0..n {
        for i in 0..j {
            out[(i, j)] = out[(j, i)];
        }
    }
    out
}

impl ModeBasis {
    /// A basis whose `A` has full column rank by construction (its left inverse is formed when
    /// first asked for).
    fn full_rank(
        kind: BasisKind,
        a: Mat<f64>,
        samples: Samples,
        weights: Vec<f64>,
        values: Vec<f64>,
        fit_errors: Vec<f64>,
        orthonormal: bool,
    ) -> Self {
        ModeBasis {
            kind,
            a,
            a_pinv: OnceLock::new(),
            samples,
            weights,
            values,
            fit_errors,
            orthonormal,
        }
    }

    /// A basis whose `A` is checked for full column rank now (its left inverse is computed).
    fn build(
        kind: BasisKind,
        a: Mat<f64>,
        modes: Mat<f64>,
        weights: Vec<f64>,
        values: Vec<f64>,
        fit_errors: Vec<f64>,
        orthonormal: bool,
    ) -> Result<Self> {
        let b = Self::full_rank(
            kind,
            a,
            Samples::Dense(modes),
            weights,
            values,
            fit_errors,
            orthonormal,
        );
        b.a_pinv()?;
        Ok(b)
    }

    /// `[<b_i, phi_j>]` (modes × k) for wavefronts `phi` on the pupil points (points × k).
    fn project(&self, phi: MatRef<'_, f64>) -> Mat<f64> {
        match &self.samples {
            Samples::Dense(m) => weighted_cross(m.as_ref(), phi, &self.weights),
            Samples::Influence { r, .. } => {
                let wphi = scale_rows(phi, &self.weights);
                let rt = sparse_t_mul((**r).as_ref(), wphi.as_ref());
                mul(self.a.transpose(), rt.as_ref())
            }
        }
    }

    /// `B c` (points × k): the wavefronts of coefficient vectors `c` (modes × k).
    fn synthesise(&self, c: MatRef<'_, f64>) -> Mat<f64> {
        match &self.samples {
            Samples::Dense(m) => mul(m.as_ref(), c),
            Samples::Influence { r, .. } => {
                let ac = mul(self.a.as_ref(), c);
                sparse_mul((**r).as_ref(), ac.as_ref())
            }
        }
    }

    /// `[<b_i, o_j>]` (self's modes × other's modes) for two bases on the same pupil.
    fn cross(&self, other: &ModeBasis) -> Mat<f64> {
        match (&self.samples, &other.samples) {
            (Samples::Influence { r, gram, .. }, Samples::Influence { r: r2, .. })
                if Arc::ptr_eq(r, r2) =>
            {
                let mo = sparse_mul((**gram).as_ref(), other.a.as_ref());
                mul(self.a.transpose(), mo.as_ref())
            }
            (_, Samples::Influence { .. }) => other.project(self.modes()).transpose().to_owned(),
            _ => self.project(other.modes()),
        }
    }

    /// Which construction produced this basis.
    pub fn kind(&self) -> BasisKind {
        self.kind
    }
    /// Number of modes.
    pub fn n_modes(&self) -> usize {
        self.a.ncols()
    }
    /// Number of mirror actuators.
    pub fn n_actuators(&self) -> usize {
        self.a.nrows()
    }
    /// Number of pupil points the modes are sampled on.
    pub fn n_points(&self) -> usize {
        self.weights.len()
    }
    /// `A` (actuators × modes): column i is the surface commands (metres) producing mode i.
    pub fn a(&self) -> MatRef<'_, f64> {
        self.a.as_ref()
    }
    /// `A† = (AᵀA)⁻¹Aᵀ` (modes × actuators), from a QR factorisation of `A`, formed when first
    /// asked for (an error if `A` is rank deficient).
    pub fn a_pinv(&self) -> Result<MatRef<'_, f64>> {
        if let Some(p) = self.a_pinv.get() {
            return Ok(p.as_ref());
        }
        let p = left_inverse(self.a.as_ref())?;
        Ok(self.a_pinv.get_or_init(|| p).as_ref())
    }
    /// The modes on the pupil points (points × modes), metres of optical path per unit
    /// coefficient. A basis built from a sparse influence matrix (natural, KL and shared
    /// tweeter modes) forms this dense matrix, `R A`, on the first call and keeps it.
    pub fn modes(&self) -> MatRef<'_, f64> {
        match &self.samples {
            Samples::Dense(m) => m.as_ref(),
            Samples::Influence { r, cache, .. } => cache
                .get_or_init(|| sparse_mul((**r).as_ref(), self.a.as_ref()))
                .as_ref(),
        }
    }
    /// The pupil quadrature weights, normalised to sum to 1.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    /// What each mode was ordered by: natural modes the eigenvalue of `M` (mean-square
    /// wavefront per unit command norm², m²/m²); KL modes the turbulence variance (m²); Zernike
    /// modes the Noll index; shared modes the originating mode's value (woofer) or the
    /// candidate's index in [fitted woofer modes, tweeter natural modes] (tweeter).
    pub fn values(&self) -> &[f64] {
        &self.values
    }
    /// Per mode, the RMS over the pupil of `R A_i - b_i` relative to the RMS of `b_i`: how well
    /// the mirror produces the mode (0 for modes defined as `R A`).
    pub fn fit_errors(&self) -> &[f64] {
        &self.fit_errors
    }

    /// The Gram matrix `[<b_i, b_j>]` in the pupil inner product (modes × modes).
    pub fn gram(&self) -> Mat<f64> {
        match &self.samples {
            Samples::Influence { gram, .. } => influence_gram(self.a.as_ref(), (**gram).as_ref()),
            Samples::Dense(_) => self.cross(self),
        }
    }

    /// The first modes of this basis, chosen by `truncation` (values must be ordered, as every
    /// constructor here leaves them).
    pub fn truncated(&self, truncation: Truncation) -> Result<ModeBasis> {
        let n = count_for(truncation, &self.values, self.n_modes())?;
        self.subset(0, n)
    }

    /// Modes `first .. first + count` of this basis (e.g. a woofer's natural modes without the
    /// piston-like first one).
    pub fn subset(&self, first: usize, count: usize) -> Result<ModeBasis> {
        if count == 0 || first + count > self.n_modes() {
            return Err(Error::invalid(
                "mode range",
                format!("{first}..{}", first + count),
                format!("must be a non-empty range within 0..{}", self.n_modes()),
            ));
        }
        let r = first..first + count;
        // Columns of a full-column-rank A (every basis is checked or full rank by construction).
        let samples = match &self.samples {
            Samples::Dense(m) => Samples::Dense(m.subcols(first, count).to_owned()),
            Samples::Influence { r, gram, .. } => Samples::influence(r, gram),
        };
        Ok(ModeBasis::full_rank(
            self.kind,
            self.a.subcols(first, count).to_owned(),
            samples,
            self.weights.clone(),
            self.values[r.clone()].to_vec(),
            self.fit_errors[r].to_vec(),
            self.orthonormal,
        ))
    }

    /// Least-squares coefficients (modes × k) of wavefronts sampled on the same pupil points
    /// (points × k) in the pupil inner product: `c = M [<b_i, phi>]` (the paper's `c_w`, `c_t`).
    pub fn coefficients(&self, wavefronts: MatRef<'_, f64>) -> Result<Mat<f64>> {
        if wavefronts.nrows() != self.n_points() {
            return Err(Error::shape(
                "wavefronts (points x k) against the basis' pupil points",
                format!("{} rows", self.n_points()),
                format!("{} rows", wavefronts.nrows()),
            ));
        }
        let proj = self.project(wavefronts);
        if self.orthonormal {
            // One step of refinement absorbs the basis' rounding-level non-orthogonality.
            let fitted = self.synthesise(proj.as_ref());
            let resid = wavefronts - &fitted;
            let corr = self.project(resid.as_ref());
            Ok(proj + corr)
        } else {
            let g = self.gram();
            let llt = g.llt(Side::Lower).map_err(|_| {
                Error::Numerical(format!(
                    "the {} modes' Gram matrix is not positive definite (modes linearly dependent)",
                    self.n_modes()
                ))
            })?;
            Ok(faer::linalg::solvers::Solve::solve(&llt, proj.as_ref()))
        }
    }

    /// The same commands `A` with the modes replaced by what the mirror produces, `R A`
    /// (fit errors then 0): the basis as built, for checking a design against the hardware.
    pub fn as_built(&self, r: &impl Influence) -> Result<ModeBasis> {
        check_influence(r, self.n_points(), Some(self.n_actuators()))?;
        let modes = r.apply(self.a());
        ModeBasis::build(
            self.kind,
            self.a.clone(),
            modes,
            self.weights.clone(),
            self.values.clone(),
            vec![0.0; self.n_modes()],
            false,
        )
    }
}

/// Natural mirror modes: eigenvectors of `M_ij = <r_i, r_j>` in decreasing eigenvalue order,
/// normalised to unit RMS wavefront over the pupil (so orthonormal, `M = I`).
///
/// `weights` are the pupil points' quadrature weights (any positive scale). Modes with eigenvalue
/// below `1e-12` of the largest are never kept; [`Truncation::Count`] beyond the rest is an
/// error. Cost: one dense symmetric eigendecomposition of the actuators that reach the pupil
/// (the others have zero rows and columns in `M` and only null eigenvalues). From a sparse `R`
/// the basis keeps `R` and `M` rather than its modes on the pupil (see [`ModeBasis::modes`]).
pub fn natural_modes(
    r: &impl Influence,
    weights: &[f64],
    truncation: Truncation,
) -> Result<ModeBasis> {
    natural_modes_on(r, weights, None, truncation)
}

/// [`natural_modes`], faster on a pupil and mirror symmetric under x → −x and/or y → −y:
/// `points` are the pupil points (x, y) relative to its centre, from which the symmetry is
/// detected and then verified on `M` (module `symmetry`); the eigendecomposition then runs on
/// the symmetry classes' blocks. Without such a symmetry it is [`natural_modes`]. Inside a
/// degenerate eigenvalue the modes may be another orthonormal basis of the same space.
pub fn natural_modes_symmetric(
    r: &impl Influence,
    weights: &[f64],
    points: &[(f64, f64)],
    truncation: Truncation,
) -> Result<ModeBasis> {
    natural_modes_on(r, weights, Some(points), truncation)
}

fn natural_modes_on(
    r: &impl Influence,
    weights: &[f64],
    points: Option<&[(f64, f64)]>,
    truncation: Truncation,
) -> Result<ModeBasis> {
    check_influence(r, weights.len(), None)?;
    let w = normalised_weights(weights, r.n_points())?;
    let m = r.weighted_gram(&w);
    let lit: Vec<usize> = (0..m.nrows()).filter(|&i| m[(i, i)] > 0.0).collect();
    let (vals, vecs) = match points.and_then(|p| symmetry::detect(r, &w, p, m.as_ref(), &lit)) {
        Some(reflections) => reflections.eigen_descending(m.as_ref(), &lit)?,
        None => eigen_descending(
            Mat::from_fn(lit.len(), lit.len(), |i, j| m[(lit[i], lit[j])]).as_ref(),
        )?,
    };
    if vals.is_empty() || vals[0].is_nan() || vals[0] <= 0.0 {
        return Err(Error::Numerical(
            "the influence functions have no support on the pupil (M = 0)".into(),
        ));
    }
    let n_live = vals
        .iter()
        .take_while(|&&l| l > NULL_EIGENVALUE * vals[0])
        .count();
    let n = count_for(truncation, &vals[..n_live], n_live)?;
    let mut a = Mat::<f64>::zeros(r.n_actuators(), n);
    for k in 0..n {
        let s = vals[k].sqrt();
        for (ii, &i) in lit.iter().enumerate() {
            a[(i, k)] = vecs[(ii, k)] / s;
        }
    }
    drop(vecs);
    let samples = match r.to_sparse() {
        Some(rs) => Samples::influence(&Arc::new(rs), &Arc::new(sparsify(&m)?)),
        None => Samples::Dense(r.apply(a.as_ref())),
    };
    // A = V Λ^(-1/2) with V's columns orthonormal: full column rank.
    Ok(ModeBasis::full_rank(
        BasisKind::Natural,
        a,
        samples,
        w,
        vals[..n].to_vec(),
        vec![0.0; n],
        true,
    ))
}

/// Target functions (points × modes) fitted by a mirror: `A = A_s c` with `c` the
/// least-squares coefficients of each target on the mirror's space `space` (its natural modes,
/// all of them, for the best fit). The result's modes are the targets; its fit errors are the
/// relative RMS residuals of the fit.
pub fn fitted_modes(space: &ModeBasis, targets: MatRef<'_, f64>) -> Result<ModeBasis> {
    fit_into(
        space,
        targets.to_owned(),
        BasisKind::Fitted,
        (1..=targets.ncols()).map(|k| k as f64).collect(),
    )
}

fn fit_into(
    space: &ModeBasis,
    targets: Mat<f64>,
    kind: BasisKind,
    values: Vec<f64>,
) -> Result<ModeBasis> {
    let c = space.coefficients(targets.as_ref())?;
    let achieved = space.synthesise(c.as_ref());
    let w = &space.weights;
    let fit_errors = (0..targets.ncols())
        .map(|k| {
            let t = rms(targets.col(k).iter().copied(), w);
            let e = rms(
                targets
                    .col(k)
                    .iter()
                    .zip(achieved.col(k).iter())
                    .map(|(a, b)| a - b),
                w,
            );
            if t > 0.0 { e / t } else { 0.0 }
        })
        .collect();
    let a = mul_lit_rows(space.a.as_ref(), c.as_ref());
    ModeBasis::build(kind, a, targets, w.clone(), values, fit_errors, false)
}

/// The first `n_modes` Noll Zernikes over a disk of `radius` metres, fitted by the mirror whose
/// mode space is `space` (normally its full natural basis), with each one's fit error.
///
/// `points` are the pupil points (x, y) in metres relative to the pupil centre, the same points
/// `space` is sampled on. On an annular pupil the Zernikes are not orthonormal; the fit errors
/// are relative to each Zernike's RMS over the pupil.
pub fn zernike_modes(
    space: &ModeBasis,
    points: &[(f64, f64)],
    radius: f64,
    n_modes: usize,
) -> Result<ModeBasis> {
    if points.len() != space.n_points() {
        return Err(Error::shape(
            "points against the basis' pupil points",
            space.n_points(),
            points.len(),
        ));
    }
    let z = crate::modes::zernike::zernike_basis(n_modes, points, radius)?;
    fit_into(
        space,
        z,
        BasisKind::Zernike,
        (1..=n_modes).map(|j| j as f64).collect(),
    )
}

/// Optical-path covariance `B(r)` in m² between two points `r` metres apart: the phase covariance
/// of [`VonKarman::covariance`] (rad² at 500 nm) times (λ_ref / 2π)².
fn opd_covariance(turbulence: &VonKarman, r: f64) -> f64 {
    turbulence.covariance(r) * phase_to_opd(1.0).powi(2)
}

/// Covariance (modes × modes, m²) of the least-squares coefficients of von Kármán turbulence on
/// `basis`: `M S M` with `S_ij = <<b_i(x) B(x - x') b_j(x')>>` and `M` the inverse Gram matrix
/// (`S` itself for an orthonormal basis). This is the modal prior of a minimum-variance
/// reconstructor and the matrix [`kl_modes`] diagonalises.
///
/// `points` (metres) must be the basis' pupil points and lie on a regular rectangular grid;
/// `S` is computed by FFT convolution on a padded grid (see the module documentation).
pub fn modal_covariance(
    basis: &ModeBasis,
    points: &[(f64, f64)],
    turbulence: &VonKarman,
) -> Result<Mat<f64>> {
    if !turbulence.outer_scale().is_finite() {
        return Err(Error::invalid(
            "outer scale L0",
            turbulence.outer_scale(),
            "must be finite for a covariance (piston's variance grows as L0^(5/3))",
        ));
    }
    if points.len() != basis.n_points() {
        return Err(Error::shape(
            "points against the basis' pupil points",
            basis.n_points(),
            points.len(),
        ));
    }
    let grid = Grid::from_points(points)?;
    let w = &basis.weights;
    let wb = scale_rows(basis.modes(), w);
    let kwb = grid.convolve(wb.as_ref(), turbulence);
    let s = weighted_cross(wb.as_ref(), kwb.as_ref(), &vec![1.0; w.len()]);
    let s = symmetrise(s);
    if basis.orthonormal {
        return Ok(s);
    }
    let g = basis.gram();
    let llt = g
        .llt(Side::Lower)
        .map_err(|_| Error::Numerical("the basis' Gram matrix is not positive definite".into()))?;
    use faer::linalg::solvers::Solve;
    let ms = llt.solve(s.as_ref());
    let msm = llt.solve(ms.transpose().to_owned());
    Ok(symmetrise(msm))
}

/// Karhunen–Loève modes of von Kármán turbulence in the space of `space` (an orthonormal basis
/// such as a mirror's natural modes): the eigenvectors of [`modal_covariance`], ordered by
/// decreasing variance (the values, m²). The modes stay unit RMS and orthonormal.
pub fn kl_modes(
    space: &ModeBasis,
    points: &[(f64, f64)],
    turbulence: &VonKarman,
    truncation: Truncation,
) -> Result<ModeBasis> {
    if !space.orthonormal {
        return Err(Error::invalid(
            "space",
            format!("{:?} basis", space.kind),
            "KL modes need an orthonormal space (natural, KL or shared tweeter modes)",
        ));
    }
    let c = modal_covariance(space, points, turbulence)?;
    let (vars, v) = eigen_descending(c.as_ref())?;
    let n = count_for(truncation, &vars, vars.len())?;
    let v = v.subcols(0, n);
    let samples = match &space.samples {
        Samples::Dense(m) => Samples::Dense(mul(m.as_ref(), v)),
        Samples::Influence { r, gram, .. } => Samples::influence(r, gram),
    };
    // A_s V with A_s of full column rank and V orthonormal: full column rank.
    Ok(ModeBasis::full_rank(
        BasisKind::KarhunenLoeve,
        mul(space.a.as_ref(), v),
        samples,
        space.weights.clone(),
        vars[..n].to_vec(),
        vec![0.0; n],
        true,
    ))
}

/// The cross-fit matrices between a woofer basis and a tweeter basis on the same pupil
/// (eqs. M, C, CrossFit), with the fit of each woofer mode by the tweeter's modes.
#[derive(Clone, Debug)]
pub struct CrossFit {
    /// `M_w = [<b_wi, b_wj>]⁻¹` (woofer modes × woofer modes).
    pub m_w: Mat<f64>,
    /// `M_t = [<b_ti, b_tj>]⁻¹` (tweeter modes × tweeter modes).
    pub m_t: Mat<f64>,
    /// `C_wt = [<b_wi, b_tj>]` (woofer modes × tweeter modes).
    pub c_wt: Mat<f64>,
    /// Per woofer mode: RMS residual of its least-squares fit by the tweeter's modes, relative
    /// to the mode's RMS. The paper's key assumption is that these are small; a large one means
    /// the tweeter cannot produce that woofer mode and the caller should warn.
    pub fit_errors: Vec<f64>,
    /// The overlap identity check: `max_i |M_t C_wtᵀ M_w C_wt c_i - c_i| / |c_i|` over the
    /// woofer modes' tweeter coefficients `c_i = M_t C_wtᵀ e_i` (0 to rounding when the woofer
    /// space lies in the tweeter's).
    pub overlap_error: f64,
}

impl CrossFit {
    /// The largest per-mode fit error of a woofer mode by the tweeter.
    pub fn worst_fit_error(&self) -> f64 {
        self.fit_errors.iter().copied().fold(0.0, f64::max)
    }
}

/// Cross-fits between two bases sampled on the same pupil (same points and weights).
///
/// `M_w` and `M_t` are inverted through a Cholesky factorisation of the Gram matrices (which
/// are the identity for orthonormal bases); a singular Gram matrix is an error.
pub fn cross_fit(woofer: &ModeBasis, tweeter: &ModeBasis) -> Result<CrossFit> {
    same_pupil(woofer, tweeter)?;
    let m_t = spd_inverse(tweeter.gram(), "tweeter")?;
    cross_fit_with(woofer, tweeter, m_t)
}

/// [`cross_fit`] with the tweeter's `M_t` already computed.
fn cross_fit_with(woofer: &ModeBasis, tweeter: &ModeBasis, m_t: Mat<f64>) -> Result<CrossFit> {
    let w = &woofer.weights;
    let m_w = spd_inverse(woofer.gram(), "woofer")?;
    let c_wt = woofer.cross(tweeter);
    let f = mul(m_t.as_ref(), c_wt.transpose()); // tweeter coefficients of each woofer mode
    let fitted = tweeter.synthesise(f.as_ref());
    let wm = woofer.modes();
    let fit_errors = (0..woofer.n_modes())
        .map(|k| {
            let t = rms(wm.col(k).iter().copied(), w);
            let e = rms(
                wm.col(k)
                    .iter()
                    .zip(fitted.col(k).iter())
                    .map(|(a, b)| a - b),
                w,
            );
            if t > 0.0 { e / t } else { 0.0 }
        })
        .collect();
    let round = mul(
        m_t.as_ref(),
        mul(
            c_wt.transpose(),
            mul(m_w.as_ref(), mul(c_wt.as_ref(), f.as_ref()).as_ref()).as_ref(),
        )
        .as_ref(),
    );
    let overlap_error = (0..f.ncols())
        .map(|k| {
            let num = (round.col(k) - f.col(k)).norm_l2();
            let den = f.col(k).norm_l2();
            if den > 0.0 { num / den } else { 0.0 }
        })
        .fold(0.0, f64::max);
    Ok(CrossFit {
        m_w,
        m_t,
        c_wt,
        fit_errors,
        overlap_error,
    })
}

/// The result of [`shared_modes`]: woofer and tweeter bases with the woofer's modes an
/// orthonormal subset of the tweeter's.
#[derive(Clone, Debug)]
pub struct SharedModes {
    /// The woofer's modes: the shared functions, with the woofer's commands fitting them (its
    /// fit errors are how far the woofer is from producing them).
    pub woofer: ModeBasis,
    /// The tweeter's modes: the shared modes first, then the rest; exactly `R_t A_t`.
    pub tweeter: ModeBasis,
    /// Cross-fit of the design bases: `C_wt = [I 0]`, `M_w = I`, `M_t = I` to rounding.
    pub cross: CrossFit,
    /// Cross-fit of what the woofer actually produces (`R_w A_w`) against the tweeter basis:
    /// its fit errors and overlap error show the design's assumption on the hardware.
    pub as_built: CrossFit,
    /// Per original woofer mode: relative RMS residual of its best fit by the whole tweeter
    /// space, before Gram–Schmidt (the paper's "can the tweeter fit the woofer" check).
    pub tweeter_fit_errors: Vec<f64>,
}

/// Gram–Schmidt woofer-tweeter modes (the paper's section 4; DESIGN.md's trap): the tweeter
/// basis is the pupil-inner-product Gram–Schmidt of [each woofer mode as fitted by the
/// tweeter, then the tweeter's natural modes in order], truncated to `n_tweeter` modes.
///
/// - `woofer_modes`: the woofer modes to share (e.g. its natural modes, truncated);
/// - `woofer_space`, `tweeter_space`: each mirror's full orthonormal space (natural modes,
///   [`Truncation::All`]), in which the fits are least squares; `tweeter_space`'s order is the
///   order in which its modes are added after the woofer's;
/// - `n_tweeter`: tweeter modes to keep (at least the number of woofer modes; about half the
///   number of slopes is a good choice).
///
/// - `exclude`: wavefronts (points × k) every mode must be orthogonal to, typically the pupil
///   piston (a column of ones), which a slope sensor cannot see: their tweeter fits are the
///   first Gram–Schmidt vectors and are then dropped. Without it the woofer's piston-like
///   mode makes an invisible tweeter mode and a rank-deficient `H_t`. Pass the woofer's modes
///   without their piston-like one (see [`ModeBasis::subset`]).
///
/// Cost: the Gram–Schmidt runs in the tweeter space's coordinates (vectors of its `n_s`
/// modes, where the pupil inner product is the dot product): the woofer's fits and the
/// excluded functions by blocked CGS2, the natural modes by a Cholesky factorisation of their
/// Gram matrix (`O(n_t³)` in matrix products, see `natural_by_cholesky`), followed by one
/// Cholesky-QR pass that restores exact orthonormality. With a
/// tweeter space built from a sparse influence matrix (the design's case) every pupil inner
/// product runs in actuator space with `Rᵀ W R`, `O(m n_t²)` for `m` actuators, and the pupil
/// maps `R A` are formed only for the woofer's `n_w` modes; no points × `n_t` product is made.
///
/// A candidate already spanned to 1% of its RMS is skipped. Two woofer modes the tweeter
/// cannot tell apart are an error; a woofer mode the tweeter fits badly is not (it is reported
/// in `tweeter_fit_errors`, for the caller to warn).
pub fn shared_modes(
    woofer_modes: &ModeBasis,
    woofer_space: &ModeBasis,
    tweeter_space: &ModeBasis,
    n_tweeter: usize,
    exclude: Option<MatRef<'_, f64>>,
) -> Result<SharedModes> {
    shared_modes_excluding(
        woofer_modes,
        woofer_space,
        tweeter_space,
        n_tweeter,
        exclude,
        None,
    )
}

/// [`shared_modes`] whose tweeter-only modes (those after the woofer's) are also orthogonal to
/// `exclude_own` (points × k wavefronts), less what the woofer's modes hold of them.
///
/// This is for functions the sensor cannot see but the woofer's modes overlap, such as the
/// petal pistons of a pupil cut by spider vanes (see [`crate::optics::pupil::Pupil::petals`]). A tilt
/// overlaps them, so they cannot leave the shared modes, but the tweeter's own modes need not
/// make them: without this, the reconstructor turns slope residuals into petal modes.
/// In the Gram–Schmidt they come after the woofer's fits and are then dropped.
pub fn shared_modes_excluding(
    woofer_modes: &ModeBasis,
    woofer_space: &ModeBasis,
    tweeter_space: &ModeBasis,
    n_tweeter: usize,
    exclude: Option<MatRef<'_, f64>>,
    exclude_own: Option<MatRef<'_, f64>>,
) -> Result<SharedModes> {
    shared_modes_with(
        woofer_modes,
        woofer_space,
        tweeter_space,
        n_tweeter,
        exclude,
        exclude_own,
        true,
    )
}

/// [`shared_modes_excluding`], its natural-mode candidates orthogonalised by
/// [`natural_by_cholesky`] (`by_cholesky`) or, like the others, by the blocked CGS2 loop (the
/// reference the tests compare it with).
fn shared_modes_with(
    woofer_modes: &ModeBasis,
    woofer_space: &ModeBasis,
    tweeter_space: &ModeBasis,
    n_tweeter: usize,
    exclude: Option<MatRef<'_, f64>>,
    exclude_own: Option<MatRef<'_, f64>>,
    by_cholesky: bool,
) -> Result<SharedModes> {
    same_pupil(woofer_modes, tweeter_space)?;
    same_pupil(woofer_space, tweeter_space)?;
    if woofer_modes.n_actuators() != woofer_space.n_actuators() {
        return Err(Error::shape(
            "woofer_modes' actuators against woofer_space's",
            woofer_space.n_actuators(),
            woofer_modes.n_actuators(),
        ));
    }
    if !tweeter_space.orthonormal || !woofer_space.orthonormal {
        return Err(Error::invalid(
            "tweeter_space / woofer_space",
            format!("{:?} / {:?}", tweeter_space.kind, woofer_space.kind),
            "must be orthonormal mirror spaces (natural modes, Truncation::All)",
        ));
    }
    let n_w = woofer_modes.n_modes();
    if n_tweeter < n_w || n_tweeter > tweeter_space.n_modes() {
        return Err(Error::invalid(
            "n_tweeter",
            n_tweeter,
            format!(
                "must be between the number of woofer modes ({n_w}) and the tweeter space's modes ({})",
                tweeter_space.n_modes()
            ),
        ));
    }
    let w = &tweeter_space.weights;
    // 1. Fit each woofer mode by the whole tweeter space.
    let wm = woofer_modes.modes();
    let c = tweeter_space.coefficients(wm)?;
    let fits = tweeter_space.synthesise(c.as_ref());
    let tweeter_fit_errors: Vec<f64> = (0..n_w)
        .map(|k| {
            let t = rms(wm.col(k).iter().copied(), w);
            let e = rms(
                wm.col(k).iter().zip(fits.col(k).iter()).map(|(a, b)| a - b),
                w,
            );
            if t > 0.0 { e / t } else { 0.0 }
        })
        .collect();
    drop(fits);
    // 2. Gram–Schmidt, each candidate projected out twice (CGS2), over [excluded fits, woofer
    //    fits, natural modes], in the coordinates of the orthonormal tweeter space (n_s-vectors
    //    instead of pupil maps: the pupil inner product of B x and B y is xᵀy there); excluded
    //    ones dropped at the end. Candidates come in blocks: the projection on the vectors
    //    accepted before a block is two matrix products, the rest is done vector by vector.
    let cx = match exclude {
        Some(x) => tweeter_space.coefficients(x)?,
        None => Mat::zeros(tweeter_space.n_modes(), 0),
    };
    let co = match exclude_own {
        Some(x) => tweeter_space.coefficients(x)?,
        None => Mat::zeros(tweeter_space.n_modes(), 0),
    };
    let (n_ex, n_eo) = (cx.ncols(), co.ncols());
    let n_s = tweeter_space.n_modes();
    let own0 = n_ex + n_w;
    let nat0 = own0 + n_eo;
    // The loop accepts at most its candidates: those before the natural modes, or all of them.
    let cap = if by_cholesky {
        nat0.min(n_tweeter + n_ex + n_eo)
    } else {
        n_tweeter + n_ex + n_eo
    };
    let mut x = Mat::<f64>::zeros(n_s, cap);
    // Per accepted vector: kept as a mode, or an excluded function's.
    let mut kept = Vec::with_capacity(cap);
    let mut origin = Vec::with_capacity(n_tweeter);
    let mut k = 0;
    let mut n_kept = 0;
    // Candidates: [excluded, woofer fits, excluded from the own modes, natural modes].
    let n_cand = nat0 + n_s;
    let candidate = |cand: usize, i: usize| -> f64 {
        if cand < n_ex {
            cx[(i, cand)]
        } else if cand < own0 {
            c[(i, cand - n_ex)]
        } else if cand < nat0 {
            co[(i, cand - own0)]
        } else if i == cand - nat0 {
            1.0
        } else {
            0.0
        }
    };
    let loop_end = if by_cholesky { nat0 } else { n_cand };
    let mut start = 0;
    'blocks: while start < loop_end && n_kept < n_tweeter {
        let b = GS_BLOCK.min(loop_end - start);
        let mut v = Mat::from_fn(n_s, b, |i, j| candidate(start + j, i));
        if k > 0 {
            for _ in 0..2 {
                let xs = x.subcols(0, k);
                let h = mul_par(xs.transpose(), v.as_ref(), GS_PARALLEL_WORK);
                v -= mul_par(xs, h.as_ref(), GS_PARALLEL_WORK);
            }
        }
        let k_block = k;
        for j in 0..b {
            if n_kept == n_tweeter {
                break 'blocks;
            }
            let cand = start + j;
            let norm0 = (0..n_s)
                .map(|i| candidate(cand, i).powi(2))
                .sum::<f64>()
                .sqrt();
            let mut vj = v.col(j).to_owned();
            if k > k_block {
                for _ in 0..2 {
                    let xs = x.subcols(k_block, k - k_block);
                    let h = xs.transpose() * &vj;
                    vj -= xs * &h;
                }
            }
            let norm = vj.norm_l2();
            if norm.is_nan() || norm <= GS_DROP * norm0 {
                if (n_ex..n_ex + n_w).contains(&cand) {
                    let m = cand - n_ex;
                    return Err(Error::Numerical(format!(
                        "woofer mode {m} as fitted by the tweeter is (to {GS_DROP}) a combination of the \
                         excluded functions and the previous modes (its tweeter fit error is {:.3}): the \
                         tweeter cannot tell them apart",
                        tweeter_fit_errors.get(m).copied().unwrap_or(f64::NAN)
                    )));
                }
                continue;
            }
            let keep = (n_ex..own0).contains(&cand) || cand >= nat0;
            if keep {
                // The woofer mode's index, or n_w + the natural mode's.
                origin.push(if cand < own0 {
                    cand - n_ex
                } else {
                    n_w + cand - nat0
                } as f64);
                n_kept += 1;
            }
            kept.push(keep);
            for i in 0..n_s {
                x[(i, k)] = vj[i] / norm;
            }
            k += 1;
        }
        start += b;
    }
    let natural = (by_cholesky && n_kept < n_tweeter)
        .then(|| natural_by_cholesky(x.subcols(0, k), n_tweeter - n_kept));
    for &j in natural.iter().flat_map(|g| &g.picked) {
        origin.push((n_w + j) as f64);
        n_kept += 1;
    }
    if n_kept < n_tweeter {
        return Err(Error::invalid(
            "n_tweeter",
            n_tweeter,
            format!("the tweeter space yields only {n_kept} independent modes"),
        ));
    }
    let columns: Vec<usize> = (0..k).filter(|&j| kept[j]).collect();
    // B X for the kept vectors X: the loop's by one product, the natural ones without forming
    // them (see `NaturalModes::times`).
    let times_modes = |b: MatRef<'_, f64>| -> Mat<f64> {
        let bx = mul(b, x.subcols(0, k));
        let mut out = Mat::<f64>::zeros(b.nrows(), n_tweeter);
        for (c, &j) in columns.iter().enumerate() {
            out.col_mut(c).copy_from(bx.col(j));
        }
        if let Some(g) = &natural {
            g.times_into(
                b,
                bx.as_ref(),
                out.subcols_mut(columns.len(), g.picked.len()),
            );
        }
        out
    };
    let qa = on_lit_rows(tweeter_space.a.as_ref(), times_modes);
    let samples = match &tweeter_space.samples {
        Samples::Dense(m) => Samples::Dense(times_modes(m.as_ref())),
        Samples::Influence { r, gram, .. } => Samples::influence(r, gram),
    };
    drop(x);
    // A_s X with A_s of full column rank and X orthonormal: full column rank.
    let mut tweeter = ModeBasis::full_rank(
        BasisKind::Shared,
        qa,
        samples,
        w.clone(),
        origin,
        vec![0.0; n_tweeter],
        true,
    );
    // 3. One Cholesky-QR pass in the pupil inner product itself (in actuator space,
    //    qaᵀ (Rᵀ W R) qa, for a sparse R), q <- q L⁻ᵀ with qᵀWq = L Lᵀ: removes the tweeter
    //    space's rounding-level non-orthonormality (~eps lambda_1 / lambda_i), so M_t = I and
    //    C_wt = [I 0] hold to rounding.
    let g = tweeter.gram();
    let llt = g.llt(Side::Lower).map_err(|_| {
        Error::Numerical("the Gram-Schmidt tweeter modes are not independent on the pupil".into())
    })?;
    let l = llt.L();
    solve_right_lower_transpose(&mut tweeter.a, l);
    if let Samples::Dense(q) = &mut tweeter.samples {
        solve_right_lower_transpose(q, l);
    }
    // 4. The woofer's modes are the shared functions; its commands fit them.
    let shared = tweeter.subset(0, n_w)?.modes().to_owned();
    let mut woofer = fit_into(
        woofer_space,
        shared,
        BasisKind::Shared,
        woofer_modes.values.clone(),
    )?;
    woofer.orthonormal = true;
    let m_t = spd_inverse(tweeter.gram(), "tweeter")?;
    let cross = cross_fit_with(&woofer, &tweeter, m_t.clone())?;
    let cw = woofer_space.coefficients(woofer.modes())?;
    let built = ModeBasis {
        samples: Samples::Dense(woofer_space.synthesise(cw.as_ref())),
        fit_errors: vec![0.0; n_w],
        orthonormal: false,
        ..woofer.clone()
    };
    let as_built = cross_fit_with(&built, &tweeter, m_t)?;
    Ok(SharedModes {
        woofer,
        tweeter,
        cross,
        as_built,
        tweeter_fit_errors,
    })
}

/// The natural modes' Gram–Schmidt vectors, `X = (E_K − Q Q_Kᵀ) L_K⁻ᵀ` (see
/// [`natural_by_cholesky`]), kept as its factors.
struct NaturalModes {
    /// The candidates kept, `K`, in order.
    picked: Vec<usize>,
    /// `L_K⁻¹` (lower triangular).
    linv: Mat<f64>,
    /// `Q_Kᵀ L_K⁻ᵀ` (`k₀ × |K|`).
    t: Mat<f64>,
}

impl NaturalModes {
    /// `y = B X` from `B` (`r × n_s`) and `B Q` (its first `k₀` columns are used): `B_K L_K⁻ᵀ`,
    /// a triangular product, less `(B Q) T`. Half the multiply-adds of `B X` with `X` formed.
    fn times_into(&self, b: MatRef<'_, f64>, bq: MatRef<'_, f64>, mut y: faer::MatMut<'_, f64>) {
        use faer::linalg::matmul::triangular::{self, BlockStructure};
        let (r, kk, k0) = (b.nrows(), self.picked.len(), self.t.nrows());
        let b_k = Mat::<f64>::from_fn(r, kk, |i, a| b[(i, self.picked[a])]);
        triangular::matmul(
            y.as_mut(),
            BlockStructure::Rectangular,
            Accum::Replace,
            b_k.as_ref(),
            BlockStructure::Rectangular,
            self.linv.transpose(),
            BlockStructure::TriangularUpper,
            1.0,
            par_for(r as f64 * kk as f64 * kk as f64 / 2.0),
        );
        drop(b_k);
        matmul(
            y,
            Accum::Add,
            bq.subcols(0, k0),
            self.t.as_ref(),
            -1.0,
            par_for(r as f64 * k0 as f64 * kk as f64),
        );
    }
}

/// The Gram–Schmidt of the natural-mode candidates, the unit vectors `e_j` of the space's
/// coordinates, after the orthonormal vectors `Q` (`n_s × k₀`) already accepted: at most
/// `want` orthonormal vectors, in candidate order.
///
/// The candidates' parts outside `Q` are `P e_j` with `P = I − QQᵀ`, and their Gram matrix is
/// `G = I − Q_m Q_mᵀ` (`Q_m` the first `m` rows of `Q`): its Cholesky factor, dropping each
/// candidate whose pivot (squared residual norm) is at most `GS_DROP²`, is the Gram–Schmidt's
/// triangle, and the vectors are `(E_K − Q Q_Kᵀ) L_K⁻ᵀ` over the kept candidates `K`. This is
/// about `2m³/3` multiply-adds in matrix products, against the CGS2 loop's `4 n_s m²`
/// (elt-like: 27 s of the design). `L` is conditioned to `1/GS_DROP`: the vectors are
/// orthonormal to `ε/GS_DROP²` before the Cholesky-QR pass that follows them.
fn natural_by_cholesky(q: MatRef<'_, f64>, want: usize) -> NaturalModes {
    use faer::linalg::matmul::triangular::{self, BlockStructure};
    let (n_s, k0) = q.shape();
    // Enough candidates for `want` unless more than `k₀ + GS_BLOCK` are dropped; else all.
    let mut m = n_s.min(want + k0 + GS_BLOCK);
    let (picked, g) = loop {
        let qm = q.subrows(0, m);
        let mut g = Mat::<f64>::identity(m, m);
        triangular::matmul(
            g.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            qm,
            BlockStructure::Rectangular,
            qm.transpose(),
            BlockStructure::Rectangular,
            -1.0,
            par_for(m as f64 * m as f64 * k0 as f64 / 2.0),
        );
        let picked = dropping_cholesky(&mut g, GS_DROP * GS_DROP, want);
        if picked.len() == want || m == n_s {
            break (picked, g);
        }
        m = n_s;
    };
    let kk = picked.len();
    let lk = Mat::<f64>::from_fn(kk, kk, |a, b| {
        if a >= b {
            g[(picked[a], picked[b])]
        } else {
            0.0
        }
    });
    drop(g);
    let mut linv = Mat::<f64>::zeros(kk, kk);
    let work = kk as f64 * kk as f64 * kk as f64 / 6.0;
    faer::linalg::triangular_inverse::invert_lower_triangular(
        linv.as_mut(),
        lk.as_ref(),
        par_for(work),
    );
    drop(lk);
    let q_k = Mat::<f64>::from_fn(kk, k0, |a, c| q[(picked[a], c)]);
    let t = mul(q_k.transpose(), linv.transpose());
    NaturalModes { picked, linv, t }
}

/// The Cholesky factor of `g`'s lower triangle in place (column `j` of `L` in column `j`),
/// skipping each column whose pivot is at most `drop2` (left zero) and stopping once `want`
/// are kept: the Gram–Schmidt triangle of vectors whose Gram matrix is `g`, less those already
/// spanned. Blocked: the columns of a block are factored one by one (left-looking inside the
/// block), then the rest of the matrix is updated by one triangular product. Returns the kept
/// columns.
fn dropping_cholesky(g: &mut Mat<f64>, drop2: f64, want: usize) -> Vec<usize> {
    use faer::linalg::matmul::triangular::{self, BlockStructure};
    let m = g.nrows();
    let mut kept = Vec::with_capacity(want);
    let mut s = 0;
    while s < m && kept.len() < want {
        let e = (s + GS_BLOCK).min(m);
        for j in s..e {
            let (left, mut right) = g.as_mut().split_at_col_mut(j);
            let mut col = right.as_mut().col_mut(0).subrows_mut(j, m - j);
            if j > s {
                let p = left.as_ref().subcols(s, j - s);
                let pj = p.row(j).transpose().to_owned();
                matmul(
                    col.as_mut().as_mat_mut(),
                    Accum::Add,
                    p.subrows(j, m - j),
                    pj.as_mat(),
                    -1.0,
                    Par::Seq,
                );
            }
            let d = col[0];
            if d.is_nan() || d <= drop2 {
                col.fill(0.0);
                continue;
            }
            col *= faer::Scale(1.0 / d.sqrt());
            kept.push(j);
            if kept.len() == want {
                return kept;
            }
        }
        if e < m {
            let (left, right) = g.as_mut().split_at_col_mut(e);
            let l21 = left.as_ref().submatrix(e, s, m - e, e - s);
            let work = (m - e) as f64 * (m - e) as f64 * (e - s) as f64 / 2.0;
            triangular::matmul(
                right.submatrix_mut(e, 0, m - e, m - e),
                BlockStructure::TriangularLower,
                Accum::Add,
                l21,
                BlockStructure::Rectangular,
                l21.transpose(),
                BlockStructure::Rectangular,
                -1.0,
                par_for(work),
            );
        }
        s = e;
    }
    kept
}

/// `m <- m L⁻ᵀ` for a lower-triangular `L`.
/// Zero rows of `m` (unlit actuators) stay zero and are left out of the solve.
fn solve_right_lower_transpose(m: &mut Mat<f64>, l: MatRef<'_, f64>) {
    let rows = nonzero_rows(m.as_ref());
    let mut mt = Mat::from_fn(m.ncols(), rows.len(), |j, k| m[(rows[k], j)]);
    let work = l.nrows() as f64 * l.nrows() as f64 * rows.len() as f64 / 2.0;
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, mt.as_mut(), par_for(work));
    for (k, &i) in rows.iter().enumerate() {
        for j in 0..m.ncols() {
            m[(i, j)] = mt[(j, k)];
        }
    }
}

// ---------------------------------------------------------------------------------------------
// helpers

fn check_influence(r: &impl Influence, n_points: usize, n_act: Option<usize>) -> Result<()> {
    if r.n_points() != n_points {
        return Err(Error::shape(
            "influence matrix rows against pupil points",
            n_points,
            r.n_points(),
        ));
    }
    if let Some(na) = n_act
        && r.n_actuators() != na
    {
        return Err(Error::shape(
            "influence matrix columns against actuators",
            na,
            r.n_actuators(),
        ));
    }
    if r.n_actuators() == 0 {
        return Err(Error::invalid(
            "influence matrix",
            "0 actuators",
            "needs at least one actuator",
        ));
    }
    Ok(())
}

fn normalised_weights(weights: &[f64], n_points: usize) -> Result<Vec<f64>> {
    if weights.len() != n_points {
        return Err(Error::shape(
            "weights against pupil points",
            n_points,
            weights.len(),
        ));
    }
    if let Some((i, w)) = weights
        .iter()
        .enumerate()
        .find(|(_, w)| !(w.is_finite() && **w >= 0.0))
    {
        return Err(Error::invalid(
            format!("weights[{i}]"),
            w,
            "must be finite and >= 0",
        ));
    }
    let total: f64 = weights.iter().sum();
    if total <= 0.0 {
        return Err(Error::invalid(
            "weights",
            "all zero",
            "need a positive total weight",
        ));
    }
    Ok(weights.iter().map(|w| w / total).collect())
}

fn same_pupil(a: &ModeBasis, b: &ModeBasis) -> Result<()> {
    if a.weights.len() != b.weights.len() {
        return Err(Error::shape(
            "the two bases' pupil points",
            a.weights.len(),
            b.weights.len(),
        ));
    }
    let diff = a
        .weights
        .iter()
        .zip(&b.weights)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    if diff > 1e-12 {
        return Err(Error::invalid(
            "pupil weights",
            format!("differ by {diff:e}"),
            "both bases must be sampled on the same pupil",
        ));
    }
    Ok(())
}

/// Weighted RMS with weights summing to 1.
fn rms(x: impl Iterator<Item = f64>, w: &[f64]) -> f64 {
    x.zip(w).map(|(v, w)| w * v * v).sum::<f64>().sqrt()
}

fn scale_rows(m: MatRef<'_, f64>, w: &[f64]) -> Mat<f64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| w[i] * m[(i, j)])
}

/// `Xᵀ diag(w) Y`.
fn weighted_cross(x: MatRef<'_, f64>, y: MatRef<'_, f64>, w: &[f64]) -> Mat<f64> {
    let wy = scale_rows(y, w);
    let mut out = Mat::zeros(x.ncols(), y.ncols());
    matmul(
        out.as_mut(),
        Accum::Replace,
        x.transpose(),
        wy.as_ref(),
        1.0,
        Par::Seq,
    );
    out
}

fn symmetrise(m: Mat<f64>) -> Mat<f64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| 0.5 * (m[(i, j)] + m[(j, i)]))
}

fn count_for(truncation: Truncation, values: &[f64], available: usize) -> Result<usize> {
    match truncation {
        Truncation::All => Ok(available),
        Truncation::Count(n) => {
            if n == 0 || n > available {
                Err(Error::invalid(
                    "mode count",
                    n,
                    format!("must be in 1..={available}"),
                ))
            } else {
                Ok(n)
            }
        }
        Truncation::Relative(t) => {
            if !(t > 0.0 && t <= 1.0) {
                return Err(Error::invalid("relative threshold", t, "must be in (0, 1]"));
            }
            let first = values.first().copied().unwrap_or(0.0);
            Ok(values
                .iter()
                .take(available)
                .take_while(|&&v| v >= t * first)
                .count()
                .max(1))
        }
    }
}

/// Symmetric eigendecomposition, eigenvalues decreasing, each eigenvector's largest-magnitude
/// entry positive (a deterministic sign).
fn eigen_descending(m: MatRef<'_, f64>) -> Result<(Vec<f64>, Mat<f64>)> {
    let evd = m
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| Error::Numerical(format!("symmetric eigendecomposition failed: {e:?}")))?;
    let n = m.nrows();
    let s = evd.S().column_vector();
    let u = evd.U();
    let vals: Vec<f64> = (0..n).rev().map(|i| s[i]).collect();
    let mut vecs = Mat::from_fn(n, n, |i, k| u[(i, n - 1 - k)]);
    largest_entry_positive(&mut vecs);
    Ok((vals, vecs))
}

/// Flips each column whose (first) largest-magnitude entry is negative.
fn largest_entry_positive(vecs: &mut Mat<f64>) {
    let n = vecs.nrows();
    for k in 0..vecs.ncols() {
        let (mut big, mut sign) = (0.0f64, 1.0);
        for i in 0..n {
            if vecs[(i, k)].abs() > big {
                big = vecs[(i, k)].abs();
                sign = vecs[(i, k)].signum();
            }
        }
        if sign < 0.0 {
            for i in 0..n {
                vecs[(i, k)] = -vecs[(i, k)];
            }
        }
    }
}

/// `(AᵀA)⁻¹Aᵀ` as `R⁻¹Qᵀ` from a thin QR of `A`; rank deficiency is an error.
pub(crate) fn left_inverse(a: MatRef<'_, f64>) -> Result<Mat<f64>> {
    let (m, n) = (a.nrows(), a.ncols());
    if n == 0 || m < n {
        return Err(Error::shape(
            "A (actuators x modes): need at least as many actuators as modes",
            format!(">= {n} rows"),
            m,
        ));
    }
    let qr = a.qr();
    let r = qr.thin_R();
    let diag_max = (0..n).map(|i| r[(i, i)].abs()).fold(0.0, f64::max);
    let diag_min = (0..n)
        .map(|i| r[(i, i)].abs())
        .fold(f64::INFINITY, f64::min);
    if diag_min.is_nan() || diag_min <= 1e-13 * diag_max {
        return Err(Error::Numerical(format!(
            "A is rank deficient (QR diagonal ratio {:.1e}): the modes' commands are linearly dependent",
            diag_min / diag_max
        )));
    }
    let mut x = qr.compute_thin_Q().transpose().to_owned();
    faer::linalg::triangular_solve::solve_upper_triangular_in_place(r, x.as_mut(), Par::Seq);
    Ok(x)
}

/// `G` within this (Frobenius norm) of `I` is inverted as `2I − G`: the rest of the series
/// `I − E + E² − …` is below `1e-16` (the Gram–Schmidt's orthonormal modes, `‖E‖ ~ 1e-13`).
const NEAR_IDENTITY: f64 = 1e-8;

/// `G⁻¹` from the Cholesky factor (`L⁻ᵀ L⁻¹`, a third of the work of solving against `I`), or
/// `2I − G` when `G` is within [`NEAR_IDENTITY`] of `I`.
fn spd_inverse(g: Mat<f64>, which: &str) -> Result<Mat<f64>> {
    let n = g.nrows();
    let off = (0..n)
        .flat_map(|j| (0..n).map(move |i| (i, j)))
        .map(|(i, j)| (g[(i, j)] - if i == j { 1.0 } else { 0.0 }).powi(2))
        .sum::<f64>()
        .sqrt();
    if off <= NEAR_IDENTITY {
        let mut inv = g * faer::Scale(-1.0);
        for i in 0..n {
            inv[(i, i)] += 2.0;
        }
        return Ok(symmetrise(inv));
    }
    let llt = g.llt(Side::Lower).map_err(|_| {
        Error::Numerical(format!(
            "the {which} modes' Gram matrix is singular (modes linearly dependent)"
        ))
    })?;
    Ok(symmetrise(faer::linalg::solvers::DenseSolveCore::inverse(
        &llt,
    )))
}

/// Pupil points on a regular grid, for FFT convolution with a stationary kernel.
struct Grid {
    dx: f64,
    dy: f64,
    nx: usize,
    ny: usize,
    index: Vec<(usize, usize)>,
}

impl Grid {
    fn from_points(points: &[(f64, f64)]) -> Result<Grid> {
        if points.is_empty() {
            return Err(Error::invalid(
                "points",
                "none",
                "need at least one pupil point",
            ));
        }
        let (dx, _, ix) = crate::math::grid_indices(points, |p| p.0, "points")?;
        let (dy, _, iy) = crate::math::grid_indices(points, |p| p.1, "points")?;
        let nx = ix.iter().max().unwrap() + 1;
        let ny = iy.iter().max().unwrap() + 1;
        if nx.max(ny) > 8192 {
            return Err(Error::invalid(
                "points",
                format!("{nx} x {ny} grid"),
                "at most 8192 per side",
            ));
        }
        Ok(Grid {
            dx,
            dy,
            nx,
            ny,
            index: ix.into_iter().zip(iy).collect(),
        })
    }

    /// `K X` at the grid's points for each column of `x` (points × k), `K_pq = B(x_p - x_q)`.
    fn convolve(&self, x: MatRef<'_, f64>, turb: &VonKarman) -> Mat<f64> {
        let p = (2 * self.nx.max(self.ny) - 1).next_power_of_two();
        let mut planner = FftPlanner::<f64>::new();
        let fwd = planner.plan_fft_forward(p);
        let inv = planner.plan_fft_inverse(p);
        let fft2 = |buf: &mut Vec<Complex64>, f: &std::sync::Arc<dyn rustfft::Fft<f64>>| {
            f.process(buf);
            transpose(buf, p);
            f.process(buf);
        };
        // Kernel, wrapped: offsets -(n-1)..=(n-1) on each axis; values from a quadrant table.
        let table: Vec<f64> = (0..self.ny * self.nx)
            .map(|k| {
                opd_covariance(
                    turb,
                    ((k % self.nx) as f64 * self.dx).hypot((k / self.nx) as f64 * self.dy),
                )
            })
            .collect();
        let mut ker = vec![Complex64::new(0.0, 0.0); p * p];
        for j in -(self.ny as i64 - 1)..=(self.ny as i64 - 1) {
            for i in -(self.nx as i64 - 1)..=(self.nx as i64 - 1) {
                let v = table[j.unsigned_abs() as usize * self.nx + i.unsigned_abs() as usize];
                ker[(j.rem_euclid(p as i64) as usize) * p + i.rem_euclid(p as i64) as usize] =
                    Complex64::new(v, 0.0);
            }
        }
        fft2(&mut ker, &fwd);
        let scale = 1.0 / (p * p) as f64;
        let mut out = Mat::zeros(x.nrows(), x.ncols());
        let mut buf = vec![Complex64::new(0.0, 0.0); p * p];
        // Two real maps per complex transform (the kernel is real and even).
        for c in (0..x.ncols()).step_by(2) {
            buf.iter_mut().for_each(|z| *z = Complex64::new(0.0, 0.0));
            let has2 = c + 1 < x.ncols();
            for (pt, &(i, j)) in self.index.iter().enumerate() {
                let im = if has2 { x[(pt, c + 1)] } else { 0.0 };
                buf[j * p + i] = Complex64::new(x[(pt, c)], im);
            }
            fft2(&mut buf, &fwd);
            buf.iter_mut().zip(&ker).for_each(|(z, k)| *z *= k);
            fft2(&mut buf, &inv);
            for (pt, &(i, j)) in self.index.iter().enumerate() {
                let z = buf[j * p + i] * scale;
                out[(pt, c)] = z.re;
                if has2 {
                    out[(pt, c + 1)] = z.im;
                }
            }
        }
        out
    }
}

/// In-place transpose of a square p × p row-major buffer.
fn transpose(buf: &mut [Complex64], p: usize) {
    for i in 0..p {
        for j in i + 1..p {
            buf.swap(i * p + j, j * p + i);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Configuration: `[modes]`
// ---------------------------------------------------------------------------------------------

/// Modal bases (TOML `"natural"`, `"zernike"`, `"kl"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Basis {
    /// Eigenvectors of M_ij = ∫ r_i r_j over the pupil, by decreasing eigenvalue (the paper's choice).
    #[default]
    Natural,
    /// Zernike polynomials, Noll order and normalisation (unit RMS on the full disk).
    Zernike,
    /// Karhunen–Loève modes of Kolmogorov turbulence on the mirror's space (needs `[atmosphere]`).
    Kl,
}

/// `[modes]`: the mode spaces of the two mirrors.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModesConfig {
    /// The tweeter's basis. Default: natural modes, about half as many as valid slopes.
    #[serde(default)]
    pub tweeter: BasisConfig,
    /// The woofer's basis. Default: natural modes, as many as the woofer has actuators.
    #[serde(default)]
    pub woofer: BasisConfig,
    /// Make the woofer's modes an orthonormal subset of the tweeter's by Gram–Schmidt of [the woofer modes
    /// fitted by the tweeter, then the tweeter's own modes], so that C_wt = [I 0]. Default true.
    #[serde(default = "yes")]
    pub gram_schmidt: bool,
    /// With Gram–Schmidt and two or more spider vanes: the tweeter's own modes leave out the
    /// petal pistons (the segments between the vanes), which the sensor cannot see, so that the
    /// reconstructor does not turn slope residuals into them. Default true.
    #[serde(default = "yes")]
    pub exclude_petals: bool,
}

fn yes() -> bool {
    true
}

impl Default for ModesConfig {
    fn default() -> Self {
        ModesConfig {
            tweeter: BasisConfig::default(),
            woofer: BasisConfig::default(),
            gram_schmidt: true,
            exclude_petals: true,
        }
    }
}

/// `[modes.tweeter]` / `[modes.woofer]`: a basis and its truncation.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct BasisConfig {
    /// Which basis. Default natural.
    #[serde(default)]
    pub basis: Basis,
    /// Keep the first `count` modes (≥ 1, at most the mirror's actuators). Default: see [`ModesConfig`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<usize>,
    /// Or keep the modes whose eigenvalue is at least `threshold` × the largest, in (0, 1); natural and KL
    /// only, and not together with `count`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threshold: Option<f64>,
}

impl BasisConfig {
    /// How this basis is truncated: [`Truncation::Count`] or [`Truncation::Relative`], or `None` for
    /// the default (about half the valid slopes for the tweeter, every actuator for the woofer; see
    /// [`crate::config::SystemConfig::default_tweeter_modes`]).
    pub fn truncation(&self) -> Option<Truncation> {
        match (self.count, self.threshold) {
            (Some(n), _) => Some(Truncation::Count(n)),
            (None, Some(t)) => Some(Truncation::Relative(t)),
            (None, None) => None,
        }
    }
}

impl ModesConfig {
    /// Checks both bases against their mirrors' actuator counts `actuators` (tweeter, woofer), the
    /// `slopes` of a full sensor `across` subapertures wide, and whether there is an atmosphere.
    pub(crate) fn validate(
        &self,
        v: &Check,
        actuators: [usize; 2],
        across: usize,
        has_atmosphere: bool,
    ) -> Result<()> {
        let max_slopes = 2 * across * across;
        for ((name, b), acts) in [("tweeter", &self.tweeter), ("woofer", &self.woofer)]
            .into_iter()
            .zip(actuators)
        {
            if b.count.is_some() && b.threshold.is_some() {
                return Err(v.err(
                    &format!("modes.{name}.threshold"),
                    b.threshold.unwrap_or_default(),
                    "give count or threshold, not both",
                ));
            }
            if let Some(n) = b.count {
                if n == 0 || n > acts {
                    return Err(v.err(
                        &format!("modes.{name}.count"),
                        n,
                        format!("must be in [1, {acts}]: the {name} has {acts} actuators, so it cannot have more modes"),
                    ));
                }
                if n > max_slopes {
                    return Err(v.err(
                        &format!("modes.{name}.count"),
                        n,
                        format!("must not exceed the {max_slopes} slopes of a {across} × {across} sensor"),
                    ));
                }
            }
            if let Some(t) = b.threshold {
                if b.basis == Basis::Zernike {
                    return Err(v.err(
                        &format!("modes.{name}.threshold"),
                        t,
                        "Zernike modes have no eigenvalues: give count",
                    ));
                }
                if !(t > 0.0 && t < 1.0) {
                    return Err(v.err(&format!("modes.{name}.threshold"), t, "must be in (0, 1)"));
                }
            }
            if b.basis == Basis::Kl && !has_atmosphere {
                return Err(v.err(
                    &format!("modes.{name}.basis"),
                    "\"kl\"",
                    "KL modes need an [atmosphere] section (r0, L0)",
                ));
            }
        }
        if let (Some(nw), Some(nt)) = (self.woofer.count, self.tweeter.count)
            && nw > nt
        {
            return Err(v.err(
                "modes.woofer.count",
                nw,
                format!("must not exceed modes.tweeter.count = {nt}: the woofer's modes must be a subset of the tweeter's"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A test pupil: `n` x `n` cell centres across diameter `d`, annulus with obstruction ratio
    /// `eps`, unit weights.
    pub(crate) fn pupil(n: usize, d: f64, eps: f64) -> Vec<(f64, f64)> {
        let h = d / n as f64;
        (0..n * n)
            .map(|k| {
                (
                    (k % n) as f64 * h + h / 2.0 - d / 2.0,
                    (k / n) as f64 * h + h / 2.0 - d / 2.0,
                )
            })
            .filter(|(x, y)| {
                let r = x.hypot(*y);
                r <= d / 2.0 && r >= eps * d / 2.0
            })
            .collect()
    }

    /// Gaussian influence functions of an `m` x `m` actuator grid spanning the pupil diameter
    /// `d`, with coupling `c` at one pitch; `2` converts surface to wavefront.
    pub(crate) fn gaussian(points: &[(f64, f64)], m: usize, d: f64, c: f64) -> Mat<f64> {
        let pitch = d / (m as f64 - 1.0);
        Mat::from_fn(points.len(), m * m, |p, a| {
            let (ax, ay) = (
                (a % m) as f64 * pitch - d / 2.0,
                (a / m) as f64 * pitch - d / 2.0,
            );
            let (x, y) = points[p];
            let r2 = ((x - ax).powi(2) + (y - ay).powi(2)) / (pitch * pitch);
            2.0 * (c.ln() * r2).exp()
        })
    }

    pub(crate) fn identity_error(m: MatRef<'_, f64>) -> f64 {
        let mut worst = 0.0f64;
        for i in 0..m.nrows() {
            for j in 0..m.ncols() {
                let e = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((m[(i, j)] - e).abs());
            }
        }
        worst
    }

    fn max_abs(m: MatRef<'_, f64>) -> f64 {
        let mut w = 0.0f64;
        for j in 0..m.ncols() {
            for i in 0..m.nrows() {
                w = w.max(m[(i, j)].abs());
            }
        }
        w
    }

    fn sparse(r: &Mat<f64>) -> faer::sparse::SparseColMat<usize, f64> {
        let mut t = Vec::new();
        for j in 0..r.ncols() {
            for i in 0..r.nrows() {
                if r[(i, j)].abs() > 1e-8 {
                    t.push(faer::sparse::Triplet::new(i, j, r[(i, j)]));
                }
            }
        }
        faer::sparse::SparseColMat::try_new_from_triplets(r.nrows(), r.ncols(), &t).unwrap()
    }

    /// The design-speed products against the plain ones they replace: the Gram matrix of a
    /// basis on a sparse `R` (lower triangle, mirrored) against `Aᵀ (Rᵀ W R) A` in full, the
    /// right-hand triangular solve over the non-zero rows against transposing, solving and
    /// transposing back, and `G⁻¹` from the Cholesky factor against solving `G X = I`, to
    /// 1e-13 relative; zero rows stay exactly zero.
    #[test]
    fn row_restricted_products_equal_the_full_ones() {
        let pts = pupil(24, 3.0, 0.2);
        let r = gaussian(&pts, 11, 3.6, 0.2);
        let w = vec![1.0 / pts.len() as f64; pts.len()];
        let rs = sparse(&r);
        let g = rs.as_ref().weighted_gram(&w);
        let gs = sparsify(&g).unwrap();
        let n = 40;
        // Commands on every other actuator set to zero (an unlit actuator's row).
        let a = Mat::from_fn(r.ncols(), n, |i, j| {
            if i % 3 == 1 {
                0.0
            } else {
                ((i * 7 + j * 13) % 17) as f64 / 17.0 - 0.4
            }
        });
        let full = mul(a.transpose(), mul(g.as_ref(), a.as_ref()).as_ref());
        let fast = influence_gram(a.as_ref(), gs.as_ref());
        let scale = max_abs(full.as_ref());
        assert!(max_abs((&fast - &full).as_ref()) < 1e-13 * scale);
        assert_eq!(fast, fast.transpose().to_owned(), "symmetric");
        let spd = &fast + Mat::<f64>::identity(n, n) * faer::Scale(scale);
        let llt = spd.llt(Side::Lower).unwrap();
        let l = llt.L();
        let mut m = a.clone();
        solve_right_lower_transpose(&mut m, l);
        let mut old = a.transpose().to_owned();
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, old.as_mut(), Par::Seq);
        let old = old.transpose().to_owned();
        assert!(max_abs((&m - &old).as_ref()) < 1e-13 * max_abs(old.as_ref()));
        assert!((0..m.ncols()).all(|j| m[(1, j)] == 0.0));
        // M⁻¹ from the Cholesky factor against solving M X = I.
        use faer::linalg::solvers::Solve;
        let inv = spd_inverse(spd.clone(), "test").unwrap();
        let solved = symmetrise(llt.solve(Mat::<f64>::identity(n, n)));
        assert!(max_abs((&inv - &solved).as_ref()) < 1e-13 * max_abs(solved.as_ref()));
    }

    #[test]
    fn eigen_descending_is_scale_invariant() {
        // faer 0.24.4's symmetric eigensolver, given a covariance in m² (norm ~2e-13), returned
        // a smallest eigenvalue off by 5e-18 (2e-5 of the norm); eigen_descending normalises
        // the matrix first, so scaling the input scales the eigenvalues and nothing else.
        let m = Mat::from_fn(30, 30, |i, j| 1.0 / (1.0 + i as f64 + j as f64));
        let (v1, _) = eigen_descending(m.as_ref()).unwrap();
        let tiny = Mat::from_fn(30, 30, |i, j| 1e-13 * m[(i, j)]);
        let (v2, _) = eigen_descending(tiny.as_ref()).unwrap();
        for k in 0..30 {
            assert!(
                (v2[k] - 1e-13 * v1[k]).abs() <= 1e-13 * 1e-13 * v1[0],
                "eigenvalue {k}"
            );
        }
    }

    #[test]
    fn natural_modes_are_orthonormal_ordered_and_equal_r_a() {
        let pts = pupil(24, 3.0, 0.2);
        let r = gaussian(&pts, 9, 3.0, 0.2);
        let w = vec![1.0; pts.len()];
        let b = natural_modes(&r.as_ref(), &w, Truncation::All).unwrap();
        assert_eq!(b.kind(), BasisKind::Natural);
        // Orthonormal to rounding amplified by the eigenvalue spread: an eigenvector's error is
        // ~eps lambda_1 / lambda_i, and mode i is scaled by 1 / sqrt(lambda_i).
        let spread = b.values()[0] / b.values()[b.n_modes() - 1];
        let tol = 1e3 * f64::EPSILON * spread;
        let dev = identity_error(b.gram().as_ref());
        assert!(
            dev < tol,
            "Gram - I: {dev} (tolerance {tol:e}, spread {spread:e})"
        );
        assert!(b.values().windows(2).all(|v| v[0] >= v[1]));
        let ra = r.as_ref().apply(b.a());
        assert!(max_abs((&ra - b.modes()).as_ref()) < 1e-12 * max_abs(ra.as_ref()));
        let pinv_a = b.a_pinv().unwrap() * b.a();
        assert!(
            identity_error(pinv_a.as_ref()) < 1e-9,
            "A+ A - I: {}",
            identity_error(pinv_a.as_ref())
        );
        // The first natural mode of a Gaussian-influence mirror is nearly piston.
        let m0 = b.modes().col(0);
        let mean: f64 = m0.iter().sum::<f64>() / pts.len() as f64;
        assert!(mean.abs() > 0.9, "first mode mean {mean}");
    }

    #[test]
    fn sparse_and_dense_influence_agree() {
        let pts = pupil(16, 2.0, 0.0);
        let r = gaussian(&pts, 6, 2.0, 0.15);
        let rs = sparse(&r);
        let w: Vec<f64> = (0..pts.len()).map(|i| 1.0 + (i % 3) as f64 * 0.1).collect();
        let gd = r.as_ref().weighted_gram(&w);
        let gs = rs.as_ref().weighted_gram(&w);
        assert!(max_abs((&gd - &gs).as_ref()) < 1e-6 * max_abs(gd.as_ref()));
        let x = Mat::from_fn(36, 3, |i, j| ((i * 7 + j * 3) % 5) as f64 - 2.0);
        let yd = r.as_ref().apply(x.as_ref());
        let ys = rs.as_ref().apply(x.as_ref());
        assert!(max_abs((&yd - &ys).as_ref()) < 1e-6 * max_abs(yd.as_ref()));
        let bd = natural_modes(&r.as_ref(), &w, Truncation::Count(10)).unwrap();
        let bs = natural_modes(&rs.as_ref(), &w, Truncation::Count(10)).unwrap();
        for k in 0..10 {
            assert!((bd.values()[k] - bs.values()[k]).abs() < 1e-6 * bd.values()[0]);
        }
    }

    #[test]
    fn truncation_by_count_and_threshold() {
        let pts = pupil(16, 2.0, 0.0);
        let r = gaussian(&pts, 6, 2.0, 0.15);
        let w = vec![1.0; pts.len()];
        let all = natural_modes(&r.as_ref(), &w, Truncation::All).unwrap();
        let five = all.truncated(Truncation::Count(5)).unwrap();
        assert_eq!(five.n_modes(), 5);
        assert!(identity_error((five.a_pinv().unwrap() * five.a()).as_ref()) < 1e-9);
        let t = 0.1;
        let rel = natural_modes(&r.as_ref(), &w, Truncation::Relative(t)).unwrap();
        let expect = all
            .values()
            .iter()
            .filter(|&&v| v >= t * all.values()[0])
            .count();
        assert_eq!(rel.n_modes(), expect);
        assert!(rel.n_modes() < all.n_modes());
        assert!(natural_modes(&r.as_ref(), &w, Truncation::Count(0)).is_err());
        assert!(natural_modes(&r.as_ref(), &w, Truncation::Count(1000)).is_err());
        assert!(natural_modes(&r.as_ref(), &w, Truncation::Relative(1.5)).is_err());
        assert!(natural_modes(&r.as_ref(), &w[1..], Truncation::All).is_err());
        let mut bad = w.clone();
        bad[3] = f64::NAN;
        assert!(natural_modes(&r.as_ref(), &bad, Truncation::All).is_err());
    }

    #[test]
    fn zernikes_on_a_mirror_carry_their_fit_errors() {
        let d = 3.0;
        let pts = pupil(32, d, 0.0);
        let r = gaussian(&pts, 11, d, 0.2);
        let w = vec![1.0; pts.len()];
        let space = natural_modes(&r.as_ref(), &w, Truncation::All).unwrap();
        let z = zernike_modes(&space, &pts, d / 2.0, 21).unwrap();
        assert_eq!(z.n_modes(), 21);
        // Independent check of each fit error: RMS(R a - Z) / RMS(Z).
        let built = z.as_built(&r.as_ref()).unwrap();
        for k in 0..21 {
            let t = rms(z.modes().col(k).iter().copied(), z.weights());
            let e = rms(
                z.modes()
                    .col(k)
                    .iter()
                    .zip(built.modes().col(k).iter())
                    .map(|(a, b)| a - b),
                z.weights(),
            );
            assert!((e / t - z.fit_errors()[k]).abs() < 1e-9, "mode {k}");
        }
        // An 11 x 11 mirror fits tip, tilt and focus to a few per cent, and Z_21 worse.
        assert!(
            z.fit_errors()[1..4].iter().all(|&e| e < 0.05),
            "{:?}",
            &z.fit_errors()[..4]
        );
        assert!(z.fit_errors()[20] > z.fit_errors()[3]);
        // The basis' modes are the Zernikes themselves.
        let zz = crate::modes::zernike::zernike_basis(21, &pts, d / 2.0).unwrap();
        assert!(max_abs((&zz - z.modes()).as_ref()) == 0.0);
    }

    #[test]
    fn bessel_k_matches_closed_forms() {
        use crate::atmosphere::bessel_k;
        for &x in &[1e-4, 0.01, 0.3, 1.0, 4.0, 20.0] {
            let half = (std::f64::consts::PI / (2.0 * x)).sqrt() * (-x).exp();
            assert!((bessel_k(0.5, x) - half).abs() < 1e-12 * half, "K_1/2({x})");
            let three = half * (1.0 + 1.0 / x);
            assert!(
                (bessel_k(1.5, x) - three).abs() < 1e-12 * three,
                "K_3/2({x})"
            );
        }
    }

    #[test]
    fn von_karman_structure_function_tends_to_kolmogorov() {
        // D(r) = 6.8839 (r/r0)^(5/3) [1 - 1.4853 (r/L0)^(1/3) + O((r/L0)^2)] for r << L0, from
        // the small-argument series of u^(5/6) K_(5/6)(u).
        let t = VonKarman::new(0.1, 1e3).unwrap();
        for &r in &[1e-3, 1e-2, 1e-1] {
            let d = t.structure_function(r);
            let k = 6.8839 * (r / t.r0()).powf(5.0 / 3.0);
            let series = 1.0 - 1.4853 * (r / t.outer_scale()).powf(1.0 / 3.0);
            assert!(
                (d / k - series).abs() < 5e-4,
                "r = {r}: D/D_K = {} vs {series}",
                d / k
            );
        }
        // Saturates at 2 B(0) far beyond the outer scale.
        let far = VonKarman::new(0.1, 1.0).unwrap();
        assert!((far.structure_function(50.0) / (2.0 * far.covariance(0.0)) - 1.0).abs() < 1e-9);
        // The modal covariance needs a finite outer scale.
        assert!(
            modal_covariance(
                &natural_modes(
                    &gaussian(&[(0.0, 0.0)], 2, 1.0, 0.2).as_ref(),
                    &[1.0],
                    Truncation::Count(1)
                )
                .unwrap(),
                &[(0.0, 0.0)],
                &VonKarman::new(0.1, f64::INFINITY).unwrap()
            )
            .is_err()
        );
    }

    #[test]
    fn fft_modal_covariance_matches_direct_double_sum() {
        let d = 2.0;
        let pts = pupil(14, d, 0.25);
        let r = gaussian(&pts, 5, d, 0.2);
        let w: Vec<f64> = (0..pts.len())
            .map(|i| 1.0 + 0.5 * ((i % 4) as f64))
            .collect();
        let t = VonKarman::new(0.15, 20.0).unwrap();
        let b = natural_modes(&r.as_ref(), &w, Truncation::Count(12)).unwrap();
        let fft = modal_covariance(&b, &pts, &t).unwrap();
        // Direct: sum_pq w_p w_q b_ip b_jq B(|x_p - x_q|).
        let wn = b.weights();
        let np = pts.len();
        let kmat = Mat::from_fn(np, np, |p, q| {
            opd_covariance(&t, (pts[p].0 - pts[q].0).hypot(pts[p].1 - pts[q].1))
        });
        let wb = scale_rows(b.modes(), wn);
        let direct = wb.transpose() * &kmat * &wb;
        let scale = max_abs(direct.as_ref());
        assert!(max_abs((&fft - &direct).as_ref()) < 1e-10 * scale);
        // Off the grid is refused.
        let mut off = pts.clone();
        off[0].0 += 0.013;
        assert!(modal_covariance(&b, &off, &t).is_err());
    }

    #[test]
    fn kl_modes_diagonalise_the_covariance() {
        let d = 3.0;
        let pts = pupil(20, d, 0.0);
        let r = gaussian(&pts, 8, d, 0.2);
        let w = vec![1.0; pts.len()];
        let space = natural_modes(&r.as_ref(), &w, Truncation::All).unwrap();
        let t = VonKarman::new(0.1, 30.0).unwrap();
        let kl = kl_modes(&space, &pts, &t, Truncation::Count(20)).unwrap();
        assert_eq!(kl.n_modes(), 20);
        assert!(identity_error(kl.gram().as_ref()) < 1e-10);
        assert!(kl.values().windows(2).all(|v| v[0] >= v[1]));
        let c = modal_covariance(&kl, &pts, &t).unwrap();
        let mut off = 0.0f64;
        for i in 0..20 {
            assert!((c[(i, i)] - kl.values()[i]).abs() < 1e-9 * kl.values()[0]);
            for j in 0..20 {
                if i != j {
                    off = off.max(c[(i, j)].abs());
                }
            }
        }
        assert!(off < 1e-9 * kl.values()[0], "off-diagonal {off}");
        // Relative threshold keeps the modes above it.
        let kl_rel = kl_modes(&space, &pts, &t, Truncation::Relative(1e-3)).unwrap();
        assert!(
            kl_rel
                .values()
                .iter()
                .all(|&v| v >= 1e-3 * kl_rel.values()[0])
        );
    }

    struct Pair {
        pts: Vec<(f64, f64)>,
        rw: Mat<f64>,
        woofer_space: ModeBasis,
        tweeter_space: ModeBasis,
    }

    fn pair(n_w_act: usize, n_t_act: usize) -> Pair {
        let d = 3.0;
        let pts = pupil(28, d, 0.2);
        let w = vec![1.0; pts.len()];
        let rw = gaussian(&pts, n_w_act, d, 0.3);
        let rt = gaussian(&pts, n_t_act, d, 0.15);
        let woofer_space = natural_modes(&rw.as_ref(), &w, Truncation::All).unwrap();
        let tweeter_space = natural_modes(&rt.as_ref(), &w, Truncation::All).unwrap();
        Pair {
            pts,
            rw,
            woofer_space,
            tweeter_space,
        }
    }

    #[test]
    fn gram_schmidt_gives_identity_cross_fit() {
        let p = pair(5, 13);
        // Share woofer modes 1..=12 (not the piston-like mode 0) and keep every mode
        // orthogonal to the tweeter's piston.
        let woofer = p.woofer_space.subset(1, 12).unwrap();
        let piston = Mat::<f64>::from_fn(p.pts.len(), 1, |_, _| 1.0);
        let s = shared_modes(
            &woofer,
            &p.woofer_space,
            &p.tweeter_space,
            60,
            Some(piston.as_ref()),
        )
        .unwrap();
        let tp = p.tweeter_space.coefficients(piston.as_ref()).unwrap();
        let tp = p.tweeter_space.modes() * &tp;
        let leak = weighted_cross(s.tweeter.modes(), tp.as_ref(), s.tweeter.weights());
        // Orthogonal in the tweeter space's coordinates; in the pupil, to that space's own
        // rounding-level non-orthonormality.
        assert_eq!(s.tweeter.values().len(), 60);
        assert!(
            max_abs(leak.as_ref()) < 1e-10,
            "piston leak {}",
            max_abs(leak.as_ref())
        );
        assert_eq!(s.woofer.n_modes(), 12);
        assert_eq!(s.tweeter.n_modes(), 60);
        // C_wt = [I 0], M_w = I, M_t = I.
        let c = &s.cross.c_wt;
        assert!(
            identity_error(c.subcols(0, 12)) < 1e-10,
            "C_wt left block: {}",
            identity_error(c.subcols(0, 12))
        );
        assert!(max_abs(c.subcols(12, 48)) < 1e-10);
        assert!(identity_error(s.cross.m_w.as_ref()) < 1e-10);
        assert!(identity_error(s.cross.m_t.as_ref()) < 1e-10);
        assert!(s.cross.overlap_error < 1e-10);
        // The tweeter's modes are exactly what it produces; it fits the woofer modes well.
        assert!(s.tweeter.fit_errors().iter().all(|&e| e == 0.0));
        assert!(
            s.tweeter_fit_errors.iter().all(|&e| e < 0.1),
            "{:?}",
            s.tweeter_fit_errors
        );
        // The woofer's commands reproduce the shared modes to its fit error: as built, the
        // overlap identity holds to the fit error.
        let built = s.woofer.as_built(&p.rw.as_ref()).unwrap();
        let check = cross_fit(&built, &s.tweeter).unwrap();
        assert!((check.overlap_error - s.as_built.overlap_error).abs() < 1e-9);
        let worst = s
            .woofer
            .fit_errors()
            .iter()
            .copied()
            .fold(0.0, f64::max)
            .max(s.as_built.worst_fit_error());
        assert!(
            s.as_built.overlap_error <= worst,
            "{} > {worst}",
            s.as_built.overlap_error
        );
        assert!(s.as_built.worst_fit_error() < 0.1);
        // The paper's claim, in coordinates: tweeter -> woofer -> tweeter is the identity on
        // the woofer space.
        let ct = Mat::from_fn(
            60,
            1,
            |i, _| if i < 12 { (i as f64 * 0.7).sin() } else { 0.0 },
        );
        let back = &s.cross.m_t * s.cross.c_wt.transpose() * &s.cross.m_w * &s.cross.c_wt * &ct;
        assert!(max_abs((&back - &ct).as_ref()) < 1e-10);
        // Projection of a modal wavefront onto the bases recovers the coefficients.
        let phi = s.tweeter.modes() * &ct;
        let cw = s.woofer.coefficients(phi.as_ref()).unwrap();
        assert!(max_abs((&cw - ct.subrows(0, 12)).as_ref()) < 1e-10);
    }

    /// The natural modes' Gram–Schmidt by the dropping Cholesky gives the CGS2 loop's modes, from
    /// the same candidates, including where candidates are dropped and over several blocks.
    #[test]
    fn natural_modes_by_cholesky_equal_the_cgs2_loop() {
        let p = pair(5, 13);
        let woofer = p.woofer_space.subset(1, 12).unwrap();
        let piston = Mat::<f64>::from_fn(p.pts.len(), 1, |_, _| 1.0);
        let n_s = p.tweeter_space.n_modes();
        assert!(n_s > 2 * GS_BLOCK, "{n_s} modes: one block only");
        // Natural modes 2 and 70 (in the second block) are excluded, so spanned: dropped.
        let modes = p.tweeter_space.modes();
        let own = Mat::<f64>::from_fn(p.pts.len(), 2, |i, k| modes[(i, [2, 70][k])]);
        for n_t in [60, n_s - 13] {
            let [fast, loop_] = [true, false].map(|by_cholesky| {
                let s = shared_modes_with(
                    &woofer,
                    &p.woofer_space,
                    &p.tweeter_space,
                    n_t,
                    Some(piston.as_ref()),
                    Some(own.as_ref()),
                    by_cholesky,
                )
                .unwrap();
                (
                    s.tweeter.values().to_vec(),
                    s.tweeter.a().to_owned(),
                    s.cross.m_t,
                )
            });
            // The same candidates kept, in order: at least one natural mode dropped.
            assert_eq!(fast.0, loop_.0);
            let natural: Vec<f64> = fast.0[12..].iter().map(|o| o - 12.0).collect();
            assert!(
                natural.iter().enumerate().any(|(i, &o)| o != i as f64),
                "no candidate dropped: {natural:?}"
            );
            let scale = max_abs(loop_.1.as_ref());
            let d = max_abs((&fast.1 - &loop_.1).as_ref()) / scale;
            assert!(d < 1e-9, "n_t = {n_t}: commands differ by {d:e}");
            assert!(identity_error(fast.2.as_ref()) < 1e-10);
        }
    }

    #[test]
    fn gram_schmidt_argument_errors() {
        let p = pair(5, 9);
        let woofer = p.woofer_space.truncated(Truncation::Count(10)).unwrap();
        assert!(shared_modes(&woofer, &p.woofer_space, &p.tweeter_space, 5, None).is_err());
        assert!(shared_modes(&woofer, &p.woofer_space, &p.tweeter_space, 10_000, None).is_err());
        assert!(
            shared_modes(
                &woofer,
                &p.woofer_space,
                &woofer.as_built(&p.rw.as_ref()).unwrap(),
                20,
                None
            )
            .is_err()
        );
    }

    #[test]
    fn woofer_the_tweeter_cannot_fit_is_detected() {
        // A 4 x 4 "tweeter" against a 9 x 9 "woofer": high woofer modes are out of its reach.
        let p = pair(9, 4);
        let woofer = p.woofer_space.truncated(Truncation::Count(30)).unwrap();
        let cf = cross_fit(&woofer, &p.tweeter_space).unwrap();
        assert!(cf.worst_fit_error() > 0.5, "worst {}", cf.worst_fit_error());
        // Low modes still fit (piston, tip, tilt).
        assert!(
            cf.fit_errors[..3].iter().all(|&e| e < 0.2),
            "{:?}",
            &cf.fit_errors[..3]
        );
        // Gram-Schmidt refuses woofer modes the tweeter cannot tell apart, naming the fit error.
        let err = shared_modes(&woofer, &p.woofer_space, &p.tweeter_space, 16, None).unwrap_err();
        assert!(
            err.to_string().contains("fit error") || err.to_string().contains("n_tweeter"),
            "{err}"
        );
    }
}
