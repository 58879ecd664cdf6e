//! Deformable mirrors: actuator layouts, influence functions, stroke, and the sparse influence matrix.
//!
//! A mirror's commands are **surface metres at an actuator's peak**: command a_i = 1e-6 raises the
//! surface by 1 µm at actuator i (for an influence function whose peak is 1). A wavefront reflected
//! off a surface displaced by h gains an optical path of 2h, so the wavefront the mirror adds at pupil
//! point x is
//!
//! ```text
//! φ(x) = REFLECTION · Σ_i a_i r_i(x),        REFLECTION = 2,
//! ```
//!
//! with r_i the surface influence function of actuator i (paper: φ_b(x) = Σ_i a_i r_i(x) + e_fit). This
//! module applies the factor [`REFLECTION`] in exactly one place, when it builds the matrix returned by
//! [`Mirror::opd_influence`]: the (valid pupil points × actuators) matrix R_opd = 2 [r_i(x_k)] that
//! maps commands to wavefront optical path in metres. Everything downstream (modes, sensor,
//! interaction matrices, simulation) uses that matrix, [`Mirror::opd`] or [`Mirror::add_opd`], never
//! the factor itself.
//!
//! Influence functions are either Gaussian with coupling c at one pitch,
//!
//! ```text
//! r(ρ) = exp(ln(c) · (ρ / pitch)²),     truncated where r < cutoff, i.e. ρ > pitch · sqrt(ln cutoff / ln c),
//! ```
//!
//! or measured maps on the pupil grid (e.g. read from a FITS cube). Both are local, so R_opd is kept
//! sparse as a `faer::sparse::SparseColMat<usize, f64>`: faer's CSC type so that the mode and
//! reconstructor code can use faer's sparse products (RᵀWR, G·R) directly, and one column per actuator
//! so that building it and applying it (Σ_i a_i r_i) are both contiguous per-actuator loops. An
//! 80×80-actuator mirror over a 240×240 pupil has ~1e6 non-zeros (~16 MB) where the dense matrix would
//! take 2.3 GB; [`Mirror::opd_influence_dense`] exists only for small mirrors.
//!
//! ```
//! use wtao::optics::mirror::{Influence, Layout, Mirror, Stroke};
//! use wtao::optics::pupil::Pupil;
//! let pupil = Pupil::new(64, 3.0, 0.27, None).unwrap();
//! let woofer = Mirror::new(
//!     &pupil,
//!     &Layout::SquareMinusCorners { n: 8, per_corner: 3 },
//!     3.0 / 7.0,
//!     Influence::Gaussian { coupling: 0.3, cutoff: wtao::optics::mirror::DEFAULT_CUTOFF },
//!     &Stroke::Uniform(25e-6),
//! )
//! .unwrap();
//! assert_eq!(woofer.n_actuators(), 52);
//! let mut phase = vec![0.0; pupil.n_valid()];
//! woofer.opd(&vec![0.0; 52], &mut phase).unwrap();
//! assert!(phase.iter().all(|&v| v == 0.0));
//! ```

use faer::Mat;
use faer::sparse::{SparseColMat, SymbolicSparseColMat};

use crate::config::{Check, shape_text};
pub use crate::optics::misregistration::Misregistration;
use crate::optics::pupil::Pupil;
use crate::simd::{Isa, IsaKind};
use crate::{Error, Result};

/// Optical path added per metre of surface displacement on reflection (normal incidence). Applied
/// once, in the construction of [`Mirror::opd_influence`].
pub const REFLECTION: f64 = 2.0;

/// Default truncation of influence functions: values below 1e-4 of the peak are dropped.
pub const DEFAULT_CUTOFF: f64 = 1e-4;

/// Largest number of entries [`Mirror::opd_influence_dense`] will allocate (2²⁶ f64 = 512 MiB).
pub const DENSE_LIMIT: usize = 1 << 26;

/// Where the actuators are, on a square lattice of the mirror's pitch centred on the optical axis.
///
/// Lattice site (i, j), i along x and j along y, both in 0 … n−1, sits at
/// ((i − (n−1)/2) · pitch, (j − (n−1)/2) · pitch). Actuators are numbered row by row (j outer, i inner),
/// skipping removed sites.
#[derive(Debug, Clone, PartialEq)]
pub enum Layout {
    /// All n×n sites (e.g. a 32×32 MEMS, 1024 actuators).
    Square {
        /// Sites per side.
        n: usize,
    },
    /// n×n sites less a triangle of `per_corner` sites at each corner (a triangular number: 1, 3, 6,
    /// …; the triangle with legs m holds m(m+1)/2). 8×8 less 3 per corner is the 52-actuator ALPAO DM52.
    SquareMinusCorners {
        /// Sites per side.
        n: usize,
        /// Sites removed at each corner.
        per_corner: usize,
    },
    /// The sites of an n×n lattice within `radius` metres of the axis (e.g. ALPAO DM97: n = 11).
    Circular {
        /// Sites per side of the underlying lattice.
        n: usize,
        /// Radius in metres, as projected on the pupil.
        radius: f64,
    },
}

/// Sites per side accepted by a layout.
const MAX_SIDE: usize = 1024;

impl Layout {
    /// Actuator positions (x, y) in metres for a lattice `pitch` in metres, in actuator order.
    ///
    /// Errors if the layout's parameters are out of range or it has no actuator.
    pub fn positions(&self, pitch: f64) -> Result<Vec<[f64; 2]>> {
        if !(pitch.is_finite() && pitch > 0.0) {
            return Err(Error::invalid(
                "actuator pitch",
                pitch,
                "must be finite and > 0 metres",
            ));
        }
        let n = match *self {
            Layout::Square { n }
            | Layout::SquareMinusCorners { n, .. }
            | Layout::Circular { n, .. } => n,
        };
        if !(1..=MAX_SIDE).contains(&n) {
            return Err(Error::invalid(
                "actuators per side",
                n,
                format!("must be in [1, {MAX_SIDE}]"),
            ));
        }
        let keep: Box<dyn Fn(usize, usize, f64, f64) -> bool> = match *self {
            Layout::Square { .. } => Box::new(|_, _, _, _| true),
            Layout::SquareMinusCorners { per_corner, .. } => {
                // Legs m of the triangle: m(m+1)/2 = per_corner.
                let m = (0..=n)
                    .find(|m| m * (m + 1) / 2 >= per_corner)
                    .unwrap_or(n + 1);
                if m * (m + 1) / 2 != per_corner || 2 * m > n {
                    return Err(Error::invalid(
                        "actuators removed per corner",
                        per_corner,
                        format!(
                            "must be a triangular number m(m+1)/2 (0, 1, 3, 6, 10, …) with 2m <= n = {n}"
                        ),
                    ));
                }
                Box::new(move |i, j, _, _| i.min(n - 1 - i) + j.min(n - 1 - j) >= m)
            }
            Layout::Circular { radius, .. } => {
                if !(radius.is_finite() && radius > 0.0) {
                    return Err(Error::invalid(
                        "actuator radius",
                        radius,
                        "must be finite and > 0 metres",
                    ));
                }
                let r = radius * (1.0 + 1e-12);
                Box::new(move |_, _, x: f64, y: f64| x.hypot(y) <= r)
            }
        };
        let c = (n as f64 - 1.0) / 2.0;
        let mut out = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let (x, y) = ((i as f64 - c) * pitch, (j as f64 - c) * pitch);
                if keep(i, j, x, y) {
                    out.push([x, y]);
                }
            }
        }
        if out.is_empty() {
            return Err(Error::invalid(
                "actuator layout",
                format!("{self:?}"),
                "has no actuator",
            ));
        }
        Ok(out)
    }
}

/// The shape of each actuator's surface response.
#[derive(Debug, Clone, Copy)]
pub enum Influence<'a> {
    /// r(ρ) = exp(ln(c)(ρ/pitch)²) with `coupling` c in (0, 1) at one pitch, set to zero where
    /// r < `cutoff` (in (0, 1); [`DEFAULT_CUTOFF`] is a good choice).
    Gaussian {
        /// Surface response at one pitch from a poked actuator, relative to its peak.
        coupling: f64,
        /// Relative value below which the function is truncated.
        cutoff: f64,
    },
    /// Measured surface responses sampled on the pupil grid: `maps` holds n_actuators × N × N values,
    /// (actuator, y, x) row-major as a FITS cube (NAXIS1 = x) reads, in surface metres per metre of
    /// command (peak ≈ 1). Values at dark pupil points are ignored; values below `cutoff` (in [0, 1))
    /// times the map's largest |value| are dropped.
    Measured {
        /// The maps, n_actuators × N × N.
        maps: &'a [f64],
        /// Relative magnitude below which values are dropped (0 keeps every non-zero value).
        cutoff: f64,
    },
}

/// Stroke limits: each actuator's command may range over ±stroke (surface metres about zero).
#[derive(Debug, Clone, PartialEq)]
pub enum Stroke {
    /// The same limit for every actuator.
    Uniform(f64),
    /// One limit per actuator, in actuator order.
    PerActuator(Vec<f64>),
}

/// A deformable mirror on a given pupil; see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct Mirror {
    layout: Layout,
    pitch: f64,
    positions: Vec<[f64; 2]>,
    stroke: Vec<f64>,
    n_points: usize,
    opd_influence: SparseColMat<usize, f64>,
    /// R_opd again by rows with u32 columns: what [`Mirror::opd`] runs every frame.
    rows: Rows,
    /// The Gaussian's (coupling, cutoff), to build the mirror again elsewhere
    /// ([`Mirror::on_bench`]); `None` for measured maps.
    gaussian: Option<(f64, f64)>,
}

/// R_opd again by rows, for the per-frame surface: each row's non-zeros in chunks of four
/// consecutive actuators (a chunk's first column, then its four values, zero where the row has no
/// entry). A local influence function covers a few runs of neighbouring actuators (74–78 % of a
/// chunk's slots are filled on the presets), so a chunk is one unaligned load of four commands,
/// one of four values and one fused multiply-add: a quarter of a scalar gather's loads. Rows are
/// grouped by their number of chunks, so that the inner loop's trip count is the same for a
/// whole group and its exit branch is predicted: in pupil order, rows of 3 to 10 chunks
/// mispredicted about once a row, most of the product's time. The values stay f64 (the same
/// sums as the CSC in another order): in f32 the product was only 10 % faster.
#[derive(Debug, Clone)]
struct Rows {
    /// Groups of rows with the same chunk count: (chunks per row, rows), in `row` order.
    groups: Vec<(u32, u32)>,
    /// The output row of each grouped row, groups one after the other (pupil order within one).
    row: Vec<u32>,
    /// First column of each chunk (at most n − 4, so that the four columns exist), rows one
    /// after the other in `row` order.
    start: Vec<u32>,
    val: Vec<[f64; CHUNK]>,
    n_cols: usize,
    isa: Isa,
}

/// Columns per chunk of [`Rows`].
const CHUNK: usize = 4;

impl Rows {
    fn new(m: &SparseColMat<usize, f64>) -> Rows {
        let t = m
            .to_row_major()
            .expect("a CSR copy of the influence matrix");
        let (symbolic, val) = t.parts();
        let (ptr, cols) = (symbolic.row_ptr(), symbolic.col_idx());
        let n_cols = m.ncols();
        // Each row's chunks.
        let chunks: Vec<Vec<(u32, [f64; CHUNK])>> = (0..m.nrows())
            .map(|k| {
                let (c, v) = (&cols[ptr[k]..ptr[k + 1]], &val[ptr[k]..ptr[k + 1]]);
                let mut row = Vec::new();
                let mut i = 0;
                while i < c.len() {
                    // The chunk holding column c[i]: shifted left at the last columns, where the
                    // columns it gains were taken by earlier chunks (columns are sorted).
                    let s = c[i].min(n_cols.saturating_sub(CHUNK));
                    let mut chunk = [0.0f64; CHUNK];
                    while i < c.len() && c[i] < s + CHUNK {
                        chunk[c[i] - s] = v[i];
                        i += 1;
                    }
                    row.push((s as u32, chunk));
                }
                row
            })
            .collect();
        let mut order: Vec<usize> = (0..m.nrows()).collect();
        order.sort_by_key(|&k| chunks[k].len()); // stable: pupil order within a group
        let mut rows = Rows {
            groups: Vec::new(),
            row: order.iter().map(|&k| k as u32).collect(),
            start: Vec::new(),
            val: Vec::new(),
            n_cols,
            isa: Isa::detect(),
        };
        for &k in &order {
            let len = chunks[k].len() as u32;
            match rows.groups.last_mut() {
                Some((l, n)) if *l == len => *n += 1,
                _ => rows.groups.push((len, 1)),
            }
            for &(s, v) in &chunks[k] {
                rows.start.push(s);
                rows.val.push(v);
            }
        }
        rows
    }

    /// out_k ← α Σ_j R_kj a_j, added to out_k when `add`.
    fn apply(&self, a: &[f64], alpha: f64, add: bool, out: &mut [f64]) {
        assert!(a.len() == self.n_cols && out.len() == self.row.len());
        match self.isa.kind() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: an `Isa` of this kind exists only where detection found AVX2
            // and FMA (`crate::simd`); n_cols ≥ 4 is what makes every chunk's columns exist.
            IsaKind::Avx2 | IsaKind::Avx512 if self.n_cols >= CHUNK => unsafe {
                apply_avx2(self, a, alpha, add, out)
            },
            _ => apply_chunks(self, a, alpha, add, out),
        }
    }
}

/// [`Rows::apply`] with AVX2 and FMA: per chunk one 4-wide load of commands, one of values and
/// one FMA (rows are independent, so out-of-order execution overlaps their
/// accumulation chains).
///
/// # Safety
/// The CPU must have AVX2 and FMA, `r.n_cols` ≥ 4, `a.len() == r.n_cols` and
/// `out.len() == r.row.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn apply_avx2(r: &Rows, a: &[f64], alpha: f64, add: bool, out: &mut [f64]) {
    use std::arch::x86_64::*;
    let (ap, sp, vp) = (a.as_ptr(), r.start.as_ptr(), r.val.as_ptr());
    let (mut c, mut i) = (0usize, 0usize);
    for &(len, n) in &r.groups {
        for &k in &r.row[i..i + n as usize] {
            // SAFETY: the groups hold `start.len() == val.len()` chunks (`Rows::new`); every
            // chunk's start is at most n_cols − 4 and `a` has n_cols elements, so each 4-wide
            // load is inside `a`; k < out.len().
            unsafe {
                let mut acc = _mm256_setzero_pd();
                for _ in 0..len {
                    let v = _mm256_loadu_pd((*vp.add(c)).as_ptr());
                    let x = _mm256_loadu_pd(ap.add(*sp.add(c) as usize));
                    acc = _mm256_fmadd_pd(v, x, acc);
                    c += 1;
                }
                let pair = _mm_add_pd(_mm256_castpd256_pd128(acc), _mm256_extractf128_pd(acc, 1));
                let sum = alpha * _mm_cvtsd_f64(_mm_add_sd(pair, _mm_unpackhi_pd(pair, pair)));
                let o = out.get_unchecked_mut(k as usize);
                *o = if add { *o + sum } else { sum };
            }
        }
        i += n as usize;
    }
}

/// [`Rows::apply`] without AVX2 (the tested fallback; the same sums in another order).
fn apply_chunks(r: &Rows, a: &[f64], alpha: f64, add: bool, out: &mut [f64]) {
    let (mut c, mut i) = (0usize, 0usize);
    for &(len, n) in &r.groups {
        for &k in &r.row[i..i + n as usize] {
            let mut acc = [0.0f64; CHUNK];
            for (&s, v) in r.start[c..c + len as usize]
                .iter()
                .zip(&r.val[c..c + len as usize])
            {
                let s = s as usize;
                // Columns past the last exist only in a mirror of fewer than four actuators.
                for (j, acc) in acc.iter_mut().enumerate().take(a.len() - s.min(a.len())) {
                    *acc += v[j] * a[s + j];
                }
            }
            let sum = alpha * ((acc[0] + acc[1]) + (acc[2] + acc[3]));
            let o = &mut out[k as usize];
            *o = if add { *o + sum } else { sum };
            c += len as usize;
        }
        i += n as usize;
    }
}

impl Mirror {
    /// Builds a mirror of `layout` with lattice `pitch` metres (as projected on the pupil), the given
    /// influence functions and stroke, sampled on `pupil`.
    ///
    /// Errors name the parameter: pitch, layout, coupling and cutoff ranges, the length and finiteness
    /// of measured maps (and a map that is zero on the pupil), and positive finite strokes of the right
    /// count. Actuators whose influence does not reach the pupil are kept, with an empty column; see
    /// [`Mirror::illuminated_actuators`].
    pub fn new(
        pupil: &Pupil,
        layout: &Layout,
        pitch: f64,
        influence: Influence<'_>,
        stroke: &Stroke,
    ) -> Result<Mirror> {
        let positions = layout.positions(pitch)?;
        let n_act = positions.len();
        let stroke = match stroke {
            Stroke::Uniform(s) => vec![*s; n_act],
            Stroke::PerActuator(v) => {
                if v.len() != n_act {
                    return Err(Error::shape("per-actuator stroke", n_act, v.len()));
                }
                v.clone()
            }
        };
        if let Some((i, s)) = stroke
            .iter()
            .enumerate()
            .find(|(_, s)| !(s.is_finite() && **s > 0.0))
        {
            return Err(Error::invalid(
                format!("stroke of actuator {i}"),
                s,
                "must be finite and > 0 surface metres",
            ));
        }
        let (columns, gaussian) = match influence {
            Influence::Gaussian { coupling, cutoff } => (
                gaussian_columns(pupil, &positions, pitch, coupling, cutoff)?,
                Some((coupling, cutoff)),
            ),
            Influence::Measured { maps, cutoff } => {
                (measured_columns(pupil, n_act, maps, cutoff)?, None)
            }
        };
        Mirror::assemble(
            layout.clone(),
            pitch,
            positions,
            stroke,
            columns.into_matrix(pupil.n_valid()),
            gaussian,
        )
    }

    fn assemble(
        layout: Layout,
        pitch: f64,
        positions: Vec<[f64; 2]>,
        stroke: Vec<f64>,
        opd_influence: SparseColMat<usize, f64>,
        gaussian: Option<(f64, f64)>,
    ) -> Result<Mirror> {
        if opd_influence.compute_nnz() > u32::MAX as usize {
            return Err(Error::invalid(
                "influence matrix entries",
                opd_influence.compute_nnz(),
                "must be below 2^32",
            ));
        }
        Ok(Mirror {
            layout,
            pitch,
            positions,
            stroke,
            n_points: opd_influence.nrows(),
            rows: Rows::new(&opd_influence),
            opd_influence,
            gaussian,
        })
    }

    /// The mirror as a bench that is not its model holds it, on the same `pupil`: each
    /// influence function centred on its actuator moved by `misregistration`
    /// ([`Misregistration::apply`]) and, for a magnification m, m times as wide (the whole
    /// mirror is imaged m times larger on the pupil); the actuators in `dead` give no surface
    /// (their columns of R_opd are empty). The actuator numbering, the lattice
    /// ([`ActuatorGrid::of`]) and the stroke stay the model's.
    ///
    /// Errors: a dead actuator out of range (named), and a misregistration of a mirror with
    /// measured influence maps (they would have to be resampled, which this does not do).
    pub fn on_bench(
        &self,
        pupil: &Pupil,
        misregistration: &Misregistration,
        dead: &[usize],
    ) -> Result<Mirror> {
        let n = self.n_actuators();
        if let Some(&i) = dead.iter().find(|&&i| i >= n) {
            return Err(Error::invalid(
                "dead actuator",
                i,
                format!(
                    "is out of range: the mirror has {n} actuators (0 to {})",
                    n - 1
                ),
            ));
        }
        if pupil.n_valid() != self.n_points {
            return Err(Error::shape(
                "pupil points of the mirror on the bench",
                self.n_points,
                pupil.n_valid(),
            ));
        }
        let (positions, influence) = if misregistration.is_identity() {
            (self.positions.clone(), self.opd_influence.clone())
        } else {
            let Some((coupling, cutoff)) = self.gaussian else {
                return Err(Error::invalid(
                    "misregistration",
                    misregistration,
                    "applies to Gaussian influence functions; this mirror's are measured maps",
                ));
            };
            let positions = misregistration.apply(&self.positions, self.pitch);
            let width = self.pitch * misregistration.magnification;
            let columns = gaussian_columns(pupil, &positions, width, coupling, cutoff)?;
            (positions, columns.into_matrix(pupil.n_valid()))
        };
        let influence = if dead.is_empty() {
            influence
        } else {
            without_columns(&influence, dead)
        };
        Mirror::assemble(
            self.layout.clone(),
            self.pitch,
            positions,
            self.stroke.clone(),
            influence,
            self.gaussian,
        )
    }

    /// Number of actuators (the length of a command vector).
    pub fn n_actuators(&self) -> usize {
        self.positions.len()
    }

    /// Number of pupil points the mirror was sampled on (the length of [`Mirror::opd`]'s output).
    pub fn n_points(&self) -> usize {
        self.n_points
    }

    /// The layout the mirror was built with.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Actuator pitch in metres, as projected on the pupil.
    pub fn pitch(&self) -> f64 {
        self.pitch
    }

    /// Actuator positions (x, y) in metres on the pupil, in actuator order.
    pub fn positions(&self) -> &[[f64; 2]] {
        &self.positions
    }

    /// Per-actuator stroke: commands are limited to ±stroke surface metres.
    pub fn stroke(&self) -> &[f64] {
        &self.stroke
    }

    /// The sparse (valid pupil points × actuators) matrix R_opd that maps commands (surface metres) to
    /// wavefront optical path (metres): R_opd = [`REFLECTION`] · [r_i(x_k)].
    pub fn opd_influence(&self) -> &SparseColMat<usize, f64> {
        &self.opd_influence
    }

    /// R_opd as a dense matrix, for small mirrors only: errors when points × actuators exceeds
    /// [`DENSE_LIMIT`].
    pub fn opd_influence_dense(&self) -> Result<Mat<f64>> {
        let entries = self.n_points.saturating_mul(self.n_actuators());
        if entries > DENSE_LIMIT {
            return Err(Error::invalid(
                "dense influence matrix entries",
                entries,
                format!("must be <= {DENSE_LIMIT}; use the sparse opd_influence()"),
            ));
        }
        Ok(self.opd_influence.to_dense())
    }

    /// Actuators whose influence function reaches at least one valid pupil point.
    pub fn illuminated_actuators(&self) -> Vec<usize> {
        let col_ptr = self.opd_influence.symbolic().col_ptr();
        (0..self.n_actuators())
            .filter(|&j| col_ptr[j + 1] > col_ptr[j])
            .collect()
    }

    /// Writes the mirror's wavefront optical path φ = R_opd · a (metres, one value per valid pupil point)
    /// into `out`, without allocating. Errors if a length is wrong.
    pub fn opd(&self, commands: &[f64], out: &mut [f64]) -> Result<()> {
        self.check_lengths(commands, out)?;
        self.rows.apply(commands, 1.0, false, out);
        Ok(())
    }

    /// Adds `scale` · R_opd · a to `out` without allocating: with `scale` = −1 this subtracts the
    /// mirror's correction from a wavefront in place. Errors if a length is wrong.
    pub fn add_opd(&self, commands: &[f64], scale: f64, out: &mut [f64]) -> Result<()> {
        self.check_lengths(commands, out)?;
        self.rows.apply(commands, scale, true, out);
        Ok(())
    }

    fn check_lengths(&self, commands: &[f64], out: &[f64]) -> Result<()> {
        if commands.len() != self.n_actuators() {
            return Err(Error::shape(
                "mirror commands",
                self.n_actuators(),
                commands.len(),
            ));
        }
        if out.len() != self.n_points {
            return Err(Error::shape(
                "mirror wavefront output",
                self.n_points,
                out.len(),
            ));
        }
        Ok(())
    }
}

/// `m` with the columns in `dead` emptied.
fn without_columns(m: &SparseColMat<usize, f64>, dead: &[usize]) -> SparseColMat<usize, f64> {
    let (symbolic, val) = m.parts();
    let (ptr, rows) = (symbolic.col_ptr(), symbolic.row_idx());
    let mut cols = Columns::new(m.ncols());
    for j in 0..m.ncols() {
        if !dead.contains(&j) {
            cols.row_idx.extend_from_slice(&rows[ptr[j]..ptr[j + 1]]);
            cols.val.extend_from_slice(&val[ptr[j]..ptr[j + 1]]);
        }
        cols.end_column();
    }
    cols.into_matrix(m.nrows())
}

/// CSC parts of R_opd, assembled column by column with sorted rows.
struct Columns {
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    val: Vec<f64>,
}

impl Columns {
    fn new(n_act: usize) -> Columns {
        let mut col_ptr = Vec::with_capacity(n_act + 1);
        col_ptr.push(0);
        Columns {
            col_ptr,
            row_idx: Vec::new(),
            val: Vec::new(),
        }
    }

    /// Adds one surface sample of the current column; the reflection factor is applied here and
    /// nowhere else in the crate.
    fn push(&mut self, point: usize, surface: f64) {
        self.row_idx.push(point);
        self.val.push(REFLECTION * surface);
    }

    fn end_column(&mut self) {
        self.col_ptr.push(self.row_idx.len());
    }

    fn into_matrix(self, n_points: usize) -> SparseColMat<usize, f64> {
        let n_act = self.col_ptr.len() - 1;
        // Rows are pushed in increasing pupil order within each column, as new_checked requires.
        let symbolic =
            SymbolicSparseColMat::new_checked(n_points, n_act, self.col_ptr, None, self.row_idx);
        SparseColMat::new(symbolic, self.val)
    }
}

fn gaussian_columns(
    pupil: &Pupil,
    positions: &[[f64; 2]],
    pitch: f64,
    coupling: f64,
    cutoff: f64,
) -> Result<Columns> {
    if !(coupling > 0.0 && coupling < 1.0) {
        return Err(Error::invalid(
            "influence coupling",
            coupling,
            "must be in (0, 1)",
        ));
    }
    if !(cutoff > 0.0 && cutoff < 1.0) {
        return Err(Error::invalid(
            "influence cutoff",
            cutoff,
            "must be in (0, 1)",
        ));
    }
    let ln_c = coupling.ln();
    // r(ρ) >= cutoff  ⇔  (ρ/pitch)² <= ln(cutoff)/ln(c).
    let u_max = cutoff.ln() / ln_c;
    let rho_max = pitch * u_max.sqrt();
    let n = pupil.grid_size();
    let p = pupil.pixel_scale();
    let half = pupil.diameter() / 2.0;
    // Grid index range whose pixel centres lie within [lo, hi] metres.
    let range = |lo: f64, hi: f64| {
        let a = ((lo + half) / p - 0.5).ceil().max(0.0);
        let b = ((hi + half) / p - 0.5).floor().min(n as f64 - 1.0);
        if b < a {
            0..0
        } else {
            a as usize..b as usize + 1
        }
    };
    let mut cols = Columns::new(positions.len());
    let inv_pitch2 = 1.0 / (pitch * pitch);
    for &[xa, ya] in positions {
        for iy in range(ya - rho_max, ya + rho_max) {
            let dy = (iy as f64 + 0.5) * p - half - ya;
            for ix in range(xa - rho_max, xa + rho_max) {
                let Some(k) = pupil.point_at(ix, iy) else {
                    continue;
                };
                let dx = (ix as f64 + 0.5) * p - half - xa;
                let u = (dx * dx + dy * dy) * inv_pitch2;
                if u <= u_max {
                    cols.push(k, (ln_c * u).exp());
                }
            }
        }
        cols.end_column();
    }
    Ok(cols)
}

fn measured_columns(pupil: &Pupil, n_act: usize, maps: &[f64], cutoff: f64) -> Result<Columns> {
    let n = pupil.grid_size();
    let per_map = n * n;
    if maps.len() != n_act * per_map {
        return Err(Error::shape(
            "measured influence maps",
            format!("{n_act} x {n} x {n} = {} values", n_act * per_map),
            maps.len(),
        ));
    }
    if !(0.0..1.0).contains(&cutoff) {
        return Err(Error::invalid(
            "influence cutoff",
            cutoff,
            "must be in [0, 1)",
        ));
    }
    if let Some(i) = maps.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(
            format!(
                "measured influence map {} at (y, x) = ({}, {})",
                i / per_map,
                i % per_map / n,
                i % n
            ),
            maps[i],
            "must be finite",
        ));
    }
    let mut cols = Columns::new(n_act);
    for map in maps.chunks_exact(per_map) {
        let peak = pupil
            .valid_indices()
            .iter()
            .map(|&g| map[g].abs())
            .fold(0.0, f64::max);
        // A map that is zero on the pupil is an actuator outside it (a corner of the grid, as the
        // models' own are): an empty column.
        let floor = cutoff * peak;
        for (k, &g) in pupil.valid_indices().iter().enumerate() {
            let v = map[g];
            if v != 0.0 && v.abs() >= floor {
                cols.push(k, v);
            }
        }
        cols.end_column();
    }
    Ok(cols)
}

impl std::fmt::Display for Layout {
    /// The TOML spelling (`layout = "..."` of `[tweeter]` / `[woofer]`).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Layout::Square { .. } => "square",
            Layout::SquareMinusCorners { .. } => "square-minus-corners",
            Layout::Circular { .. } => "circular",
        })
    }
}

/// A mirror's actuators on the n × n sites of its lattice: the 2-D command maps of shared-memory
/// streams and displays (row-major, y outer, x first as in [`Layout`]; unused sites hold 0).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ActuatorGrid {
    /// Sites per side n.
    pub side: usize,
    /// Per site, row-major: the actuator there, or −1.
    pub sites: Vec<i32>,
}

impl ActuatorGrid {
    /// The grid of a mirror: each actuator at the lattice site of its model position (the
    /// layout's, also for a mirror [on a bench](Mirror::on_bench) that moved it).
    pub fn of(mirror: &Mirror) -> ActuatorGrid {
        let n = mirror.layout().side();
        let half = (n as f64 - 1.0) / 2.0;
        let mut sites = vec![-1; n * n];
        let model = mirror
            .layout()
            .positions(mirror.pitch())
            .unwrap_or_default();
        for (k, p) in model.iter().enumerate() {
            let site = |c: f64| ((c / mirror.pitch() + half).round() as usize).min(n - 1);
            sites[site(p[1]) * n + site(p[0])] = k as i32;
        }
        ActuatorGrid { side: n, sites }
    }

    /// A grid read back from a file (`ACTMAP_T`/`ACTMAP_W` of a design file): `sites` must be
    /// side² entries holding each of `actuators` indices once and −1 elsewhere.
    pub fn from_sites(side: usize, sites: Vec<i32>, actuators: usize, what: &str) -> Result<Self> {
        let mut seen = vec![false; actuators];
        let ok = sites.len() == side * side
            && sites.iter().all(|&k| {
                k == -1
                    || (k >= 0
                        && (k as usize) < actuators
                        && !std::mem::replace(&mut seen[k as usize], true))
            })
            && seen.iter().all(|&b| b);
        if ok {
            Ok(ActuatorGrid { side, sites })
        } else {
            Err(Error::invalid(
                what,
                format!("a {side}×{side} map"),
                format!("must place each of the {actuators} actuators on one site, -1 elsewhere"),
            ))
        }
    }

    /// Writes `commands` (actuator order) × `scale` into the site map `out` (side², 0 where no
    /// actuator).
    pub fn scatter(&self, commands: &[f32], scale: f32, out: &mut [f32]) {
        for (o, &k) in out.iter_mut().zip(&self.sites) {
            *o = if k >= 0 {
                commands[k as usize] * scale
            } else {
                0.0
            };
        }
    }

    /// Reads the site map `map` × `scale` into `commands` (actuator order).
    pub fn gather(&self, map: &[f32], scale: f64, commands: &mut [f64]) {
        for (&v, &k) in map.iter().zip(&self.sites) {
            if k >= 0 {
                commands[k as usize] = f64::from(v) * scale;
            }
        }
    }
}

impl Layout {
    /// Sites per side n of the underlying lattice.
    pub fn side(&self) -> usize {
        match *self {
            Layout::Square { n }
            | Layout::SquareMinusCorners { n, .. }
            | Layout::Circular { n, .. } => n,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Configuration: `[tweeter]` and `[woofer]`
// ---------------------------------------------------------------------------------------------

/// `[tweeter]` and `[woofer]`: a deformable mirror as seen from the pupil.
///
/// In TOML the layout is flat: `layout = "square" | "square-minus-corners" | "circular"`,
/// `actuators_across = n` and, for `square-minus-corners` only, `removed_per_corner` (a triangular
/// number 1, 3, 6, 10, ...). A circular layout keeps the sites within n·pitch/2 of the axis.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "MirrorToml", into = "MirrorToml")]
pub struct MirrorConfig {
    /// Actuator layout (n across: 2 to 256).
    pub layout: Layout,
    /// Actuator pitch projected on the primary mirror, m (> 0). The actuators, each covering one pitch,
    /// must cover the pupil: n × pitch ≥ D for a square grid.
    pub pitch_m: f64,
    /// Stroke limit of each actuator, surface metres, ± from flat (> 0).
    pub stroke_m: f64,
    /// First-order response time τ of the mirror, s (≥ 0); gives β = exp(−T/τ) of eq. wooferLag.
    /// Default 0 (instantaneous, as the paper assumes for the tweeter).
    pub time_constant_s: f64,
    /// Influence functions.
    pub influence: InfluenceConfig,
}

/// `[tweeter.influence]` / `[woofer.influence]`: how a mirror's influence functions are modelled.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum InfluenceConfig {
    /// Gaussian `exp(ln(coupling)·(r/pitch)²)`: height `coupling` at one pitch from the actuator.
    Gaussian {
        /// The influence function's height at one pitch, relative to its peak, in (0, 1).
        coupling: f64,
    },
    /// Measured influence functions from a FITS cube (n_act × N × N on the pupil grid, see
    /// [`crate::io::fits`]). A relative path is taken from the folder of the TOML file
    /// ([`crate::config::SystemConfig::load`]) or the working folder.
    Measured {
        /// The FITS cube.
        file: std::path::PathBuf,
    },
}

/// The TOML form of [`MirrorConfig`].
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct MirrorToml {
    layout: String,
    actuators_across: usize,
    #[serde(default)]
    removed_per_corner: usize,
    pitch_m: f64,
    stroke_m: f64,
    #[serde(default)]
    time_constant_s: f64,
    influence: InfluenceConfig,
}

impl TryFrom<MirrorToml> for MirrorConfig {
    type Error = String;

    fn try_from(t: MirrorToml) -> std::result::Result<Self, String> {
        let n = t.actuators_across;
        let layout = match t.layout.as_str() {
            "square-minus-corners" => Layout::SquareMinusCorners {
                n,
                per_corner: t.removed_per_corner,
            },
            "square" | "circular" if t.removed_per_corner != 0 => {
                return Err(crate::config::keyed_error(
                    "removed_per_corner",
                    t.removed_per_corner,
                    format!(
                        "only applies to layout = \"square-minus-corners\" (this mirror is \"{}\")",
                        t.layout
                    ),
                ));
            }
            "square" => Layout::Square { n },
            "circular" => Layout::Circular {
                n,
                radius: t.pitch_m * n as f64 / 2.0,
            },
            other => {
                return Err(crate::config::keyed_error(
                    "layout",
                    format!("\"{other}\""),
                    "must be one of square, square-minus-corners, circular",
                ));
            }
        };
        Ok(MirrorConfig {
            layout,
            pitch_m: t.pitch_m,
            stroke_m: t.stroke_m,
            time_constant_s: t.time_constant_s,
            influence: t.influence,
        })
    }
}

impl From<MirrorConfig> for MirrorToml {
    fn from(m: MirrorConfig) -> Self {
        MirrorToml {
            layout: m.layout.to_string(),
            actuators_across: m.layout.side(),
            removed_per_corner: match m.layout {
                Layout::SquareMinusCorners { per_corner, .. } => per_corner,
                _ => 0,
            },
            pitch_m: m.pitch_m,
            stroke_m: m.stroke_m,
            time_constant_s: m.time_constant_s,
            influence: m.influence,
        }
    }
}

impl MirrorConfig {
    /// Actuator centres on the pupil ([`Layout::positions`] at this pitch); empty for a layout
    /// that [`crate::config::SystemConfig::validate`] refuses.
    pub fn actuator_positions(&self) -> Vec<[f64; 2]> {
        self.layout.positions(self.pitch_m).unwrap_or_default()
    }

    /// Number of actuators the layout keeps.
    pub fn actuator_count(&self) -> usize {
        self.actuator_positions().len()
    }

    /// Diameter of the largest centred disk the actuators cover, m: the disk inscribed in the convex hull
    /// of the actuator centres, grown by half a pitch (each actuator covers one pitch). n × pitch for a
    /// square grid.
    pub fn covered_diameter_m(&self) -> f64 {
        let hull = convex_hull(self.actuator_positions());
        if hull.len() < 3 {
            return 0.0;
        }
        let mut r = f64::INFINITY;
        for k in 0..hull.len() {
            let (p, q) = (hull[k], hull[(k + 1) % hull.len()]);
            let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
            let len = (dx * dx + dy * dy).sqrt();
            // Distance from the origin to the edge's line.
            r = r.min((p[0] * dy - p[1] * dx).abs() / len);
        }
        2.0 * (r + self.pitch_m / 2.0)
    }

    /// Checks the mirror `name` (`"tweeter"` or `"woofer"`): its ranges, its corner cuts, that it
    /// covers a telescope of `diameter_m`, and a measured cube against `grid` × `grid`.
    pub(crate) fn validate(
        &self,
        v: &Check,
        name: &str,
        diameter_m: f64,
        grid: usize,
    ) -> Result<()> {
        let key = |k: &str| format!("{name}.{k}");
        let n = self.layout.side();
        v.int_range(&key("actuators_across"), n, 2, 256)?;
        v.positive(&key("pitch_m"), self.pitch_m)?;
        v.positive(&key("stroke_m"), self.stroke_m)?;
        v.at_least(&key("time_constant_s"), self.time_constant_s, 0.0)?;
        if let Layout::SquareMinusCorners { per_corner: k, .. } = self.layout {
            let Some(side) = triangular_side(k) else {
                return Err(v.err(
                    &key("removed_per_corner"),
                    k,
                    "must be a triangular number 1, 3, 6, 10, ... (a symmetric staircase cut)",
                ));
            };
            if side == 0 || 2 * side > n {
                return Err(v.err(
                    &key("removed_per_corner"),
                    k,
                    format!(
                        "must be at least 1 and the cuts must not meet: a staircase of {side} rows fits \
                         only up to {} rows on a grid {n} across",
                        n / 2
                    ),
                ));
            }
        }
        let covered = self.covered_diameter_m();
        let d = diameter_m;
        if covered < d * (1.0 - 1e-9) {
            return Err(v.err(
                &key("pitch_m"),
                self.pitch_m,
                format!(
                    "the {} actuators ({n} across, {}) cover a disk of only {covered:.4} m, less than \
                     telescope.diameter_m = {d} m; pitch_m must be at least {:.6} m",
                    self.actuator_count(),
                    self.layout,
                    self.pitch_m * d / covered
                ),
            ));
        }
        match &self.influence {
            InfluenceConfig::Gaussian { coupling: c } => {
                if !(*c > 0.0 && *c < 1.0) {
                    return Err(v.err(&key("influence.coupling"), c, "must be in (0, 1)"));
                }
            }
            InfluenceConfig::Measured { file: f } => {
                if !f.is_file() {
                    return Err(v.err(&key("influence.file"), f.display(), "no such file"));
                }
                let want = [self.actuator_count(), grid, grid];
                check_cube(v, &key("influence.file"), f, want, name)?;
            }
        }
        Ok(())
    }
}

/// The side t of a staircase of k = t(t+1)/2 actuators, if k is triangular.
fn triangular_side(k: usize) -> Option<usize> {
    let mut t = 0;
    while t * (t + 1) / 2 < k {
        t += 1;
    }
    (t * (t + 1) / 2 == k).then_some(t)
}

/// Andrew's monotone chain; counter-clockwise, no collinear points.
fn convex_hull(mut pts: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 1e-12
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// A measured influence cube must hold actuators × grid × grid (read from its headers only).
fn check_cube(
    v: &Check,
    key: &str,
    f: &std::path::Path,
    want: [usize; 3],
    mirror: &str,
) -> Result<()> {
    let shapes = crate::io::fits::image_shapes(f)
        .map_err(|e| v.err(key, f.display(), format!("cannot be read: {e}")))?;
    let pick = crate::io::fits::pick_cube(shapes.iter().map(|(n, s)| (n.as_str(), &s[..])), want);
    match pick.map(|i| &shapes[i]) {
        Some((_, s)) if s[..] == want => Ok(()),
        Some((hdu, s)) => Err(v.err(
            key,
            f.display(),
            format!(
                "its cube {hdu} is {}; the {mirror} needs {} ({mirror} actuators × pupil.grid × \
                 pupil.grid)",
                shape_text(s),
                shape_text(&want)
            ),
        )),
        None => Err(v.err(
            key,
            f.display(),
            "holds no 3-D image HDU (actuators × N × N)",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gaussian(coupling: f64) -> Influence<'static> {
        Influence::Gaussian {
            coupling,
            cutoff: DEFAULT_CUTOFF,
        }
    }

    #[test]
    fn configured_layouts_count_and_cover_as_documented() {
        let m = |layout| MirrorConfig {
            layout,
            pitch_m: 1.0,
            stroke_m: 1.0,
            time_constant_s: 0.0,
            influence: InfluenceConfig::Gaussian { coupling: 0.2 },
        };
        let cut = |n, per_corner| m(Layout::SquareMinusCorners { n, per_corner });
        assert_eq!(m(Layout::Square { n: 32 }).actuator_count(), 1024);
        assert_eq!(cut(8, 3).actuator_count(), 52);
        assert_eq!(cut(8, 1).actuator_count(), 60);
        let circular = m(Layout::Circular { n: 8, radius: 4.0 });
        assert_eq!(circular.actuator_count(), 52);
        assert!((m(Layout::Square { n: 32 }).covered_diameter_m() - 32.0).abs() < 1e-12);
        // 8 × 8 minus 3 per corner: the cut's edge x + y = 5 pitches lies 5/√2 from the centre, farther
        // than the 3.5 pitches of the sides, so the sides limit: 2 (3.5 + 0.5) = 8.
        assert!((cut(8, 3).covered_diameter_m() - 8.0).abs() < 1e-12);
        // 8 × 8 minus 6 per corner: the cut edge x + y = 4 lies 4/√2 = 2.83 from the centre.
        let d = cut(8, 6).covered_diameter_m();
        assert!((d - 2.0 * (4.0 / 2f64.sqrt() + 0.5)).abs() < 1e-12, "{d}");
        let pos = m(Layout::Square { n: 3 }).actuator_positions();
        assert_eq!(pos[0], [-1.0, -1.0]);
        assert_eq!(pos[1], [0.0, -1.0], "x fastest");
        assert_eq!(triangular_side(6), Some(3));
        assert_eq!(triangular_side(5), None);
    }

    #[test]
    fn layouts_have_the_published_counts_and_are_centred() {
        let count = |l: Layout| l.positions(1.0).unwrap().len();
        assert_eq!(count(Layout::Square { n: 32 }), 1024);
        assert_eq!(
            count(Layout::SquareMinusCorners {
                n: 8,
                per_corner: 3
            }),
            52
        );
        assert_eq!(
            count(Layout::SquareMinusCorners {
                n: 8,
                per_corner: 0
            }),
            64
        );
        // ALPAO DM97: 11×11 lattice within a radius of 5.5 pitches.
        assert_eq!(count(Layout::Circular { n: 11, radius: 5.5 }), 97);
        // DM52 rows hold 4, 6, 8, 8, 8, 8, 6, 4 actuators.
        let pos = Layout::SquareMinusCorners {
            n: 8,
            per_corner: 3,
        }
        .positions(0.5)
        .unwrap();
        let first_row: Vec<_> = pos.iter().filter(|p| (p[1] + 1.75).abs() < 1e-12).collect();
        assert_eq!(first_row.len(), 4);
        assert!((first_row[0][0] + 0.75).abs() < 1e-12);
        for l in [
            Layout::Square { n: 5 },
            Layout::SquareMinusCorners {
                n: 8,
                per_corner: 3,
            },
        ] {
            let pos = l.positions(0.3).unwrap();
            let (sx, sy) = pos
                .iter()
                .fold((0.0, 0.0), |(a, b), p| (a + p[0], b + p[1]));
            assert!(sx.abs() < 1e-12 && sy.abs() < 1e-12);
        }
        let e = Layout::SquareMinusCorners {
            n: 8,
            per_corner: 4,
        }
        .positions(1.0)
        .unwrap_err();
        assert!(
            e.to_string().contains("actuators removed per corner = 4"),
            "{e}"
        );
        assert!(Layout::Square { n: 0 }.positions(1.0).is_err());
        assert!(Layout::Square { n: 4 }.positions(0.0).is_err());
        assert!(
            Layout::Circular { n: 4, radius: -1.0 }
                .positions(1.0)
                .is_err()
        );
    }

    /// An odd grid puts pixel centres at integer multiples of p, and an even layout with pitch 4p puts
    /// every actuator on a pixel centre.
    fn aligned() -> (Pupil, Mirror) {
        let n = 65;
        let pupil = Pupil::new(n, 6.5, 0.0, None).unwrap(); // p = 0.1 m
        let m = Mirror::new(
            &pupil,
            &Layout::Square { n: 12 },
            0.4,
            gaussian(0.15),
            &Stroke::Uniform(1e-6),
        )
        .unwrap();
        (pupil, m)
    }

    fn point_near(pupil: &Pupil, x: f64, y: f64) -> usize {
        let p = pupil.pixel_scale();
        let h = pupil.diameter() / 2.0;
        let ix = ((x + h) / p).floor() as usize;
        let iy = ((y + h) / p).floor() as usize;
        let k = pupil.point_at(ix, iy).unwrap();
        let q = pupil.positions()[k];
        assert!(
            (q[0] - x).abs() < 1e-9 && (q[1] - y).abs() < 1e-9,
            "no point at ({x}, {y})"
        );
        k
    }

    #[test]
    fn zero_commands_give_a_flat_mirror() {
        let (pupil, m) = aligned();
        let mut out = vec![f64::NAN; pupil.n_valid()];
        m.opd(&vec![0.0; m.n_actuators()], &mut out).unwrap();
        assert!(out.iter().all(|&v| v == 0.0));
        // Adding a correction and then subtracting it leaves the wavefront as it was.
        let cmd: Vec<f64> = (0..m.n_actuators())
            .map(|i| (i as f64 * 0.37).sin() * 1e-7)
            .collect();
        let before: Vec<f64> = pupil.positions().iter().map(|q| 1e-7 * q[0]).collect();
        let mut w = before.clone();
        m.add_opd(&cmd, 1.0, &mut w).unwrap();
        let mut phi = vec![0.0; pupil.n_valid()];
        m.opd(&cmd, &mut phi).unwrap();
        for k in 0..w.len() {
            assert!((w[k] - before[k] - phi[k]).abs() < 1e-21);
        }
        m.add_opd(&cmd, -1.0, &mut w).unwrap();
        assert!(w.iter().zip(&before).all(|(a, b)| (a - b).abs() < 1e-21));
        assert!(m.add_opd(&cmd[1..], 1.0, &mut w).is_err());
    }

    #[test]
    fn peak_is_twice_the_command_and_coupling_at_one_pitch_is_c() {
        let (pupil, m) = aligned();
        let a = 37; // an interior actuator
        let [xa, ya] = m.positions()[a];
        let mut cmd = vec![0.0; m.n_actuators()];
        cmd[a] = 0.5e-6;
        let mut out = vec![0.0; pupil.n_valid()];
        m.opd(&cmd, &mut out).unwrap();
        let peak = out[point_near(&pupil, xa, ya)];
        assert!((peak - REFLECTION * 0.5e-6).abs() < 1e-20, "peak {peak}");
        for (dx, dy) in [(0.4, 0.0), (-0.4, 0.0), (0.0, 0.4), (0.0, -0.4)] {
            let v = out[point_near(&pupil, xa + dx, ya + dy)];
            assert!((v / peak - 0.15).abs() < 1e-12, "coupling {}", v / peak);
        }
        // At √2 pitches the Gaussian gives c².
        let v = out[point_near(&pupil, xa + 0.4, ya + 0.4)];
        assert!((v / peak - 0.15f64.powi(2)).abs() < 1e-12);
    }

    #[test]
    fn truncation_is_where_the_cutoff_says() {
        let (pupil, m) = aligned();
        let rho_max = 0.4 * (DEFAULT_CUTOFF.ln() / 0.15f64.ln()).sqrt();
        let r = m.opd_influence();
        let a = 37;
        let [xa, ya] = m.positions()[a];
        let peak = REFLECTION;
        let range = r.symbolic().col_range(a);
        let rows = &r.symbolic().row_idx()[range.clone()];
        let vals = &r.val()[range];
        let mut max_rho: f64 = 0.0;
        for (&k, &v) in rows.iter().zip(vals) {
            let [x, y] = pupil.positions()[k];
            max_rho = max_rho.max((x - xa).hypot(y - ya));
            assert!(v >= DEFAULT_CUTOFF * peak * (1.0 - 1e-12));
        }
        assert!(max_rho <= rho_max && max_rho > rho_max - pupil.pixel_scale() * 1.5);
        // Every point inside the support radius is present.
        let inside = pupil
            .positions()
            .iter()
            .filter(|q| (q[0] - xa).hypot(q[1] - ya) <= rho_max)
            .count();
        assert_eq!(inside, rows.len());
    }

    #[test]
    fn poke_centroid_sits_on_its_actuator() {
        // Aligned grid: exact by symmetry. Unaligned grid (actuators between pixel centres, 3.75 px
        // per pitch): within a small fraction of a pixel.
        let (pupil, m) = aligned();
        check_centroids(&pupil, &m, 1e-12);
        let pupil = Pupil::new(128, 3.0, 0.27, None).unwrap();
        let m = Mirror::new(
            &pupil,
            &Layout::Square { n: 32 },
            3.0 / 41.0 * 1.2,
            gaussian(0.15),
            &Stroke::Uniform(1.5e-6),
        )
        .unwrap();
        check_centroids(&pupil, &m, 0.02 * pupil.pixel_scale());
    }

    fn check_centroids(pupil: &Pupil, m: &Mirror, tol: f64) {
        let rho_max = m.pitch() * (DEFAULT_CUTOFF.ln() / 0.15f64.ln()).sqrt();
        let mut out = vec![0.0; pupil.n_valid()];
        let mut cmd = vec![0.0; m.n_actuators()];
        let mut checked = 0;
        for (a, &[xa, ya]) in m.positions().iter().enumerate() {
            // Only actuators whose whole support is illuminated have a symmetric poke.
            let r = xa.hypot(ya);
            let r_in = pupil.obstruction() * pupil.diameter() / 2.0;
            if r + rho_max + pupil.pixel_scale() > pupil.diameter() / 2.0
                || r - rho_max - pupil.pixel_scale() < r_in
            {
                continue;
            }
            cmd.fill(0.0);
            cmd[a] = 1e-6;
            m.opd(&cmd, &mut out).unwrap();
            let w = pupil.integrate(&out).unwrap();
            let x: Vec<f64> = pupil
                .positions()
                .iter()
                .zip(&out)
                .map(|(q, v)| q[0] * v)
                .collect();
            let y: Vec<f64> = pupil
                .positions()
                .iter()
                .zip(&out)
                .map(|(q, v)| q[1] * v)
                .collect();
            let cx = pupil.integrate(&x).unwrap() / w;
            let cy = pupil.integrate(&y).unwrap() / w;
            assert!(
                (cx - xa).abs() < tol && (cy - ya).abs() < tol,
                "actuator {a}: ({cx}, {cy}) vs ({xa}, {ya})"
            );
            checked += 1;
        }
        assert!(checked > 10, "only {checked} interior actuators");
    }

    /// The per-frame product by chunks of rows, with AVX2 where the CPU has it and with the
    /// fallback, equals the CSC product R_opd a, on mirrors of 2, 52 and 1024 actuators (the last
    /// chunk of a row shifted left at the last columns; fewer than four columns in all).
    #[test]
    fn the_row_chunks_give_the_csc_product_on_every_instruction_set() {
        let pupil = Pupil::new(64, 3.0, 0.27, None).unwrap();
        for (n, pitch) in [(2, 3.0), (8, 3.0 / 7.0), (32, 3.0 / 31.0)] {
            let m = Mirror::new(
                &pupil,
                &Layout::Square { n },
                pitch,
                gaussian(0.3),
                &Stroke::Uniform(3e-6),
            )
            .unwrap();
            let cmd: Vec<f64> = (0..m.n_actuators())
                .map(|i| (i as f64 * 0.37).sin() * 1e-7)
                .collect();
            let mut reference = vec![0.0; pupil.n_valid()];
            faer::sparse::linalg::matmul::sparse_dense_matmul(
                faer::MatMut::from_column_major_slice_mut(&mut reference, pupil.n_valid(), 1),
                faer::Accum::Replace,
                m.opd_influence().as_ref(),
                faer::MatRef::from_column_major_slice(&cmd, cmd.len(), 1),
                1.0,
                faer::Par::Seq,
            );
            let scale = reference.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            assert!(scale > 0.0);
            for isa in [Isa::detect(), Isa::BASELINE] {
                let mut rows = m.rows.clone();
                rows.isa = isa;
                let mut out = vec![1.0; pupil.n_valid()];
                rows.apply(&cmd, -2.0, true, &mut out);
                for (k, (&o, &r)) in out.iter().zip(&reference).enumerate() {
                    assert!(
                        (o - (1.0 - 2.0 * r)).abs() <= 1e-15,
                        "{n}x{n}, {isa:?}, point {k}: {o} vs {}",
                        1.0 - 2.0 * r
                    );
                }
                rows.apply(&cmd, 1.0, false, &mut out);
                for (&o, &r) in out.iter().zip(&reference) {
                    assert!(
                        (o - r).abs() <= 1e-14 * scale,
                        "{n}x{n}, {isa:?}: {o} vs {r}"
                    );
                }
            }
        }
    }

    #[test]
    fn sparse_and_dense_paths_agree() {
        let pupil = Pupil::new(48, 3.0, 0.27, None).unwrap();
        let m = Mirror::new(
            &pupil,
            &Layout::SquareMinusCorners {
                n: 8,
                per_corner: 3,
            },
            3.0 / 7.0,
            gaussian(0.3),
            &Stroke::Uniform(30e-6),
        )
        .unwrap();
        let dense = m.opd_influence_dense().unwrap();
        assert_eq!((dense.nrows(), dense.ncols()), (pupil.n_valid(), 52));
        let cmd: Vec<f64> = (0..52)
            .map(|i| ((i * 7919) % 13) as f64 * 1e-7 - 6e-7)
            .collect();
        let mut sparse_out = vec![0.0; pupil.n_valid()];
        m.opd(&cmd, &mut sparse_out).unwrap();
        let scale = sparse_out.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        for (k, &s) in sparse_out.iter().enumerate() {
            let d: f64 = (0..52).map(|j| dense[(k, j)] * cmd[j]).sum();
            assert!((d - s).abs() <= 1e-14 * scale, "point {k}: {d} vs {s}");
        }
        // The dense matrix is the analytic Gaussian, times the reflection factor.
        let [xa, ya] = m.positions()[20];
        for (k, q) in pupil.positions().iter().enumerate() {
            let u = ((q[0] - xa).powi(2) + (q[1] - ya).powi(2)) / m.pitch().powi(2);
            let r = (0.3f64.ln() * u).exp();
            let expected = if r >= DEFAULT_CUTOFF {
                REFLECTION * r
            } else {
                0.0
            };
            assert!((dense[(k, 20)] - expected).abs() < 1e-15);
        }
    }

    #[test]
    fn measured_maps_round_trip_a_gaussian_mirror() {
        // Sample the Gaussian mirror's surfaces as grid maps, then rebuild from them.
        let pupil = Pupil::new(40, 3.0, 0.27, None).unwrap();
        let layout = Layout::SquareMinusCorners {
            n: 8,
            per_corner: 3,
        };
        let g = Mirror::new(
            &pupil,
            &layout,
            3.0 / 7.0,
            gaussian(0.3),
            &Stroke::Uniform(30e-6),
        )
        .unwrap();
        let dense = g.opd_influence_dense().unwrap();
        let n2 = 40 * 40;
        let mut maps = vec![0.0; 52 * n2];
        for a in 0..52 {
            let col: Vec<f64> = (0..pupil.n_valid())
                .map(|k| dense[(k, a)] / REFLECTION)
                .collect();
            let grid = pupil.to_grid(&col, 123.0).unwrap(); // junk at dark points is ignored
            maps[a * n2..(a + 1) * n2].copy_from_slice(&grid);
        }
        let m = Mirror::new(
            &pupil,
            &layout,
            3.0 / 7.0,
            Influence::Measured {
                maps: &maps,
                cutoff: 0.0,
            },
            &Stroke::Uniform(30e-6),
        )
        .unwrap();
        let md = m.opd_influence_dense().unwrap();
        assert!((&md - &dense).norm_max() < 1e-15);

        let bad = Mirror::new(
            &pupil,
            &layout,
            3.0 / 7.0,
            Influence::Measured {
                maps: &maps[1..],
                cutoff: 0.0,
            },
            &Stroke::Uniform(1.0),
        );
        assert!(
            bad.unwrap_err()
                .to_string()
                .contains("measured influence maps")
        );
        let mut nan = maps.clone();
        nan[5 * n2 + 3 * 40 + 7] = f64::NAN;
        let e = Mirror::new(
            &pupil,
            &layout,
            1.0,
            Influence::Measured {
                maps: &nan,
                cutoff: 0.0,
            },
            &Stroke::Uniform(1.0),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("map 5 at (y, x) = (3, 7) = NaN"), "{e}");
        // A map that is zero on the pupil is an actuator outside it: an empty column.
        let mut zero = maps.clone();
        zero[2 * n2..3 * n2].fill(0.0);
        let m = Mirror::new(
            &pupil,
            &layout,
            1.0,
            Influence::Measured {
                maps: &zero,
                cutoff: 0.0,
            },
            &Stroke::Uniform(1.0),
        )
        .unwrap();
        assert_eq!(
            m.opd_influence().col_range(2).len(),
            0,
            "actuator 2 reaches nothing"
        );
    }

    #[test]
    fn per_actuator_strokes_and_illumination() {
        let pupil = Pupil::new(16, 1.0, 0.0, None).unwrap();
        let stroke = Stroke::PerActuator(vec![1.0, 2.0, 3.0, 4.0]);
        let m = Mirror::new(
            &pupil,
            &Layout::Square { n: 2 },
            0.5,
            gaussian(0.2),
            &stroke,
        )
        .unwrap();
        assert_eq!(m.stroke(), &[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(m.illuminated_actuators(), vec![0, 1, 2, 3]);
    }

    #[test]
    fn bad_parameters_are_errors_naming_them() {
        let pupil = Pupil::new(16, 1.0, 0.0, None).unwrap();
        let l = Layout::Square { n: 4 };
        let e = |inf, s: &Stroke| {
            Mirror::new(&pupil, &l, 0.3, inf, s)
                .unwrap_err()
                .to_string()
        };
        assert!(e(gaussian(1.0), &Stroke::Uniform(1.0)).contains("influence coupling = 1"));
        assert!(e(gaussian(0.0), &Stroke::Uniform(1.0)).contains("influence coupling = 0"));
        let cut = Influence::Gaussian {
            coupling: 0.2,
            cutoff: 0.0,
        };
        assert!(e(cut, &Stroke::Uniform(1.0)).contains("influence cutoff = 0"));
        assert!(e(gaussian(0.2), &Stroke::Uniform(-1.0)).contains("stroke of actuator 0 = -1"));
        assert!(
            e(gaussian(0.2), &Stroke::PerActuator(vec![1.0; 3])).contains("per-actuator stroke")
        );
        let m = Mirror::new(&pupil, &l, 0.3, gaussian(0.2), &Stroke::Uniform(1.0)).unwrap();
        assert!(m.opd(&[0.0; 3], &mut vec![0.0; pupil.n_valid()]).is_err());
        assert!(m.opd(&[0.0; 16], &mut [0.0; 3]).is_err());
    }

    /// The ELT-like tweeter (80×80 actuators on a 240-point pupil): the dense R_opd, past
    /// [`DENSE_LIMIT`] entries, is refused with a pointer to the sparse one, which stays local
    /// (about 10⁶ non-zeros, as the module documentation says). Its build and `opd()` costs are in
    /// `cargo bench -p wtao --bench design_stages elt`.
    #[test]
    fn elt_like_mirror_is_sparse_and_refuses_the_dense_matrix() {
        let pupil = Pupil::new(240, 39.0, 0.28, None).unwrap();
        let m = Mirror::new(
            &pupil,
            &Layout::Square { n: 80 },
            39.0 / 79.0,
            gaussian(0.15),
            &Stroke::Uniform(1.5e-6),
        )
        .unwrap();
        assert!(pupil.n_valid() * m.n_actuators() > DENSE_LIMIT);
        let e = m.opd_influence_dense().unwrap_err().to_string();
        assert!(e.contains("use the sparse opd_influence()"), "{e}");
        let nnz = m.opd_influence().val().len();
        assert!((5e5..2e6).contains(&(nnz as f64)), "nnz {nnz}");
    }
}
