//! The real-time matrix-vector product y = A x, at the memory-bandwidth limit.
//!
//! A [`PackedMatrix`] is stored row-major with each row padded with zeros to a multiple of
//! [`LINE`] = 32 elements and every row starting on a 64-byte boundary, so the kernel has no
//! column remainder and no unaligned row start. The row count is padded to a multiple of 4 with
//! zero rows. The kernel reads **four rows at a time**, loads each 32-element line of x once per
//! four rows, and keeps 4 × L independent f32 accumulators (L = 16 with AVX-512 or AVX2, 8 on
//! baseline x86-64), with a plain `a * b + acc` (a fused multiply-add only where FMA is enabled at
//! compile time of that function, never the libm fallback). The instruction set is detected once,
//! when the matrix is built, and the same arithmetic is compiled for each; [`mul_vec_reference`]
//! is the plain, obviously correct loop the kernel is tested against.
//!
//! Entries are stored as f32 or, optionally, in two bytes, which halves the bytes that bound a
//! large product: bf16 (the upper half of an f32: 8 significant bits, relative rounding error
//! ≤ 2⁻⁹, widened by a shift everywhere) or IEEE f16 (11 significant bits, error ≤ 2⁻¹², widened
//! by the F16C instruction `vcvtph2ps` where the CPU has it, by the `half` crate's conversion
//! elsewhere). f16's range is ±65504, so an f16 matrix is stored as A / s with s a power of two
//! that puts max |A_ij| / s in (2¹⁴, 2¹⁵]; the product is multiplied by s (exact). Accumulation is
//! f32.
//!
//! Or as 16-bit fixed point (i16): each line of 32 entries of a row as integers q_ij,
//! |q_ij| ≤ 16383, times the line's scale s = max |A_ij| / 16383 over it (error ≤ 2⁻¹⁵ of the
//! line's largest entry; one f32 scale per 64 bytes). At each product x is quantized the same
//! way, per line, and each line's 32 products per row are summed exactly in integers (AVX2's `vpmaddwd`, 16 multiply-adds per instruction, no
//! widening), then scaled and accumulated in f32. On this kind of CPU F16C's `vcvtph2ps`
//! (8 entries per cycle) bounds the f16 product; i16 needs no conversion per entry.

use half::{bf16, f16};

use crate::{Error, Result};

/// Row padding unit in elements; rows are padded to a multiple of it.
pub const LINE: usize = 32;

/// How the matrix entries are stored (accumulation is always f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    /// IEEE single precision: 4 bytes per entry.
    #[default]
    F32,
    /// bfloat16 (8 significant bits, f32's range): 2 bytes per entry, relative error ≤ 2⁻⁹.
    Bf16,
    /// IEEE half (11 significant bits, scaled into its range): 2 bytes per entry, relative
    /// error ≤ 2⁻¹²; F16C widens it in one instruction on AVX2 and AVX-512 CPUs.
    F16,
    /// 16-bit fixed point per line of 32 entries, x quantized the same way (see the [module
    /// documentation](self)): 2 bytes per entry (and a scale per 32), error ≤ 2⁻¹⁵ of the line's
    /// largest entry; integer products on AVX2 and AVX-512 CPUs.
    I16,
}

impl Precision {
    /// Bytes per stored entry.
    pub fn bytes(self) -> usize {
        match self {
            Precision::F32 => 4,
            Precision::Bf16 | Precision::F16 | Precision::I16 => 2,
        }
    }

    /// The name used on the command line and in reports (`f32`, `bf16`, `f16`, `i16`).
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::F16 => "f16",
            Precision::I16 => "i16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            "f16" => Ok(Precision::F16),
            "i16" => Ok(Precision::I16),
            _ => Err(Error::invalid(
                "precision",
                s,
                "must be f32, f16, i16 or bf16",
            )),
        }
    }
}

pub use crate::simd::{Isa, IsaKind};

/// One 64-byte-aligned run of [`LINE`] elements.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
pub struct Line<E>(pub [E; LINE]);

/// Storage of matrix entries: f32, bf16 or f16, widened to f32 in the kernel.
pub trait Elem: Copy + Send + Sync + 'static {
    /// The zero entry (padding).
    const ZERO: Self;
    /// Rounds an f64 to the stored type (round to nearest even).
    fn narrow(x: f64) -> Self;
    /// The stored value as f32, exactly.
    fn widen(self) -> f32;
}

impl Elem for f32 {
    const ZERO: Self = 0.0;
    #[inline(always)]
    fn narrow(x: f64) -> Self {
        x as f32
    }
    #[inline(always)]
    fn widen(self) -> f32 {
        self
    }
}

impl Elem for bf16 {
    const ZERO: Self = bf16::ZERO;
    #[inline(always)]
    fn narrow(x: f64) -> Self {
        bf16::from_f64(x)
    }
    #[inline(always)]
    fn widen(self) -> f32 {
        // bf16 is the upper half of an f32: widening is a shift, which vectorises everywhere.
        f32::from_bits(u32::from(self.to_bits()) << 16)
    }
}

impl Elem for f16 {
    const ZERO: Self = f16::ZERO;
    #[inline(always)]
    fn narrow(x: f64) -> Self {
        f16::from_f64(x)
    }
    #[inline(always)]
    fn widen(self) -> f32 {
        self.to_f32()
    }
}

/// A row-major matrix padded for the kernel; see the [module documentation](self).
#[derive(Clone, Debug)]
pub struct PackedMatrix {
    rows: usize,
    cols: usize,
    storage: Storage,
    isa: Isa,
    /// Whether this CPU widens f16 in hardware (F16C with AVX2 and FMA), found once.
    f16c: bool,
}

#[derive(Clone, Debug)]
enum Storage {
    F32(Vec<Line<f32>>),
    Bf16(Vec<Line<bf16>>),
    /// Entries A_ij / scale.
    F16 {
        lines: Vec<Line<f16>>,
        scale: f32,
    },
    /// Entries A_ij / scale, rounded to integers in ±[`I16_MAX`]; one scale per line.
    I16 {
        lines: Vec<Line<i16>>,
        scale: Vec<f32>,
    },
}

impl PackedMatrix {
    /// Builds a `rows × cols` matrix with entries `f(i, j)`, rounded to `precision`. The error
    /// names the first non-finite entry (before or after rounding).
    pub fn from_fn(
        rows: usize,
        cols: usize,
        precision: Precision,
        f: impl FnMut(usize, usize) -> f64,
    ) -> Result<Self> {
        let storage = match precision {
            Precision::F32 => Storage::F32(pack(rows, cols, f)?),
            Precision::Bf16 => Storage::Bf16(pack(rows, cols, f)?),
            Precision::F16 => pack_f16(pack(rows, cols, f)?),
            Precision::I16 => pack_i16(pack(rows, cols, f)?),
        };
        Ok(PackedMatrix {
            rows,
            cols,
            storage,
            isa: Isa::detect(),
            f16c: f16c(),
        })
    }

    /// Builds from a faer matrix.
    pub fn from_mat(m: faer::MatRef<'_, f64>, precision: Precision) -> Result<Self> {
        Self::from_fn(m.nrows(), m.ncols(), precision, |i, j| m[(i, j)])
    }

    /// Forces an instruction set (for tests and benchmarks); refused if the CPU lacks it.
    pub fn with_isa(mut self, isa: Isa) -> Result<Self> {
        self.isa = isa;
        Ok(self)
    }

    /// Number of rows (unpadded).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns (unpadded).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Rows padded to a multiple of 4: the length of `y` in [`mul_vec`](Self::mul_vec).
    pub fn padded_rows(&self) -> usize {
        self.rows.div_ceil(4) * 4
    }

    /// Columns padded to a multiple of [`LINE`]: the length of `x` in [`mul_vec`](Self::mul_vec).
    pub fn stride(&self) -> usize {
        self.lines_per_row() * LINE
    }

    fn lines_per_row(&self) -> usize {
        self.cols.div_ceil(LINE)
    }

    /// The storage precision.
    pub fn precision(&self) -> Precision {
        match self.storage {
            Storage::F32(_) => Precision::F32,
            Storage::Bf16(_) => Precision::Bf16,
            Storage::F16 { .. } => Precision::F16,
            Storage::I16 { .. } => Precision::I16,
        }
    }

    /// The instruction set the kernel runs with.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Bytes of matrix storage the kernel reads per product (padding included).
    pub fn bytes(&self) -> usize {
        self.padded_rows() * self.stride() * self.precision().bytes()
    }

    /// Entry (i, j) as stored, widened to f32 (0 in the padding).
    pub fn get(&self, i: usize, j: usize) -> f32 {
        if i >= self.rows || j >= self.cols {
            return 0.0;
        }
        let at = i * self.lines_per_row() + j / LINE;
        match &self.storage {
            Storage::F32(v) => v[at].0[j % LINE],
            Storage::Bf16(v) => v[at].0[j % LINE].widen(),
            Storage::F16 { lines, scale } => lines[at].0[j % LINE].widen() * scale,
            Storage::I16 { lines, scale } => f32::from(lines[at].0[j % LINE]) * scale[at],
        }
    }

    /// y = A x over all rows. `x` has [`stride`](Self::stride) entries (zeros beyond
    /// [`cols`](Self::cols)), `y` has [`padded_rows`](Self::padded_rows).
    pub fn mul_vec(&self, x: &[f32], y: &mut [f32]) -> Result<()> {
        self.mul_rows(0, self.padded_rows(), x, y)
    }

    /// y = A[rows start..end] x, for `start` and `end` multiples of 4 (or `end` =
    /// [`padded_rows`](Self::padded_rows)); `y` has `end − start` entries. Allocation-free.
    pub fn mul_rows(&self, start: usize, end: usize, x: &[f32], y: &mut [f32]) -> Result<()> {
        let pr = self.padded_rows();
        if !start.is_multiple_of(4) || !end.is_multiple_of(4) || start > end || end > pr {
            return Err(Error::invalid(
                "row block",
                format!("{start}..{end}"),
                format!("must be multiples of 4 within 0..{pr}"),
            ));
        }
        if x.len() != self.stride() {
            return Err(Error::shape(
                "x given to PackedMatrix::mul_rows (padded columns)",
                self.stride(),
                x.len(),
            ));
        }
        if y.len() != end - start {
            return Err(Error::shape(
                "y given to PackedMatrix::mul_rows (rows of the block)",
                end - start,
                y.len(),
            ));
        }
        let lpr = self.lines_per_row();
        match &self.storage {
            Storage::F32(v) => dispatch(self.isa, &v[start * lpr..end * lpr], lpr, x, y),
            Storage::Bf16(v) => dispatch(self.isa, &v[start * lpr..end * lpr], lpr, x, y),
            Storage::F16 { lines, scale } => {
                let a = &lines[start * lpr..end * lpr];
                match self.isa.kind() {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: F16C, AVX2 and FMA were detected when the matrix was built.
                    IsaKind::Avx2 | IsaKind::Avx512 if self.f16c => unsafe {
                        mv_f16c(a, lpr, x, *scale, y)
                    },
                    _ => {
                        mv::<f16, 8, false, false>(a, lpr, x, y);
                        y.iter_mut().for_each(|v| *v *= scale);
                    }
                }
            }
            Storage::I16 { lines, scale } => {
                let (a, scale) = (
                    &lines[start * lpr..end * lpr],
                    &scale[start * lpr..end * lpr],
                );
                match self.isa.kind() {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: an `Isa` of this kind exists only where detection found AVX2
                    // and FMA (`crate::simd`).
                    IsaKind::Avx2 | IsaKind::Avx512 => unsafe { mv_i16_avx2(a, lpr, x, scale, y) },
                    _ => mv_i16_generic(a, lpr, x, scale, y),
                }
            }
        }
        Ok(())
    }
}

fn pack<E: Elem>(
    rows: usize,
    cols: usize,
    mut f: impl FnMut(usize, usize) -> f64,
) -> Result<Vec<Line<E>>> {
    let lpr = cols.div_ceil(LINE);
    let padded_rows = rows.div_ceil(4) * 4;
    let mut data = vec![Line([E::ZERO; LINE]); padded_rows * lpr];
    for i in 0..rows {
        for j in 0..cols {
            let x = f(i, j);
            let e = E::narrow(x);
            if !(x.is_finite() && e.widen().is_finite()) {
                return Err(Error::invalid(
                    format!("matrix entry ({i}, {j})"),
                    x,
                    "must be finite in the storage precision",
                ));
            }
            data[i * lpr + j / LINE].0[j % LINE] = e;
        }
    }
    Ok(data)
}

/// f32 entries as f16 divided by a power of two s that puts the largest |A_ij| / s in
/// (2¹⁴, 2¹⁵] (f16's largest finite value is 65504): entries stay in f16's normal range down
/// to 2⁻²⁹ of the largest; the scale is exact.
fn pack_f16(staged: Vec<Line<f32>>) -> Storage {
    let max = staged
        .iter()
        .flat_map(|l| l.0.iter())
        .fold(0.0f32, |m, v| m.max(v.abs()));
    let scale = if max > 0.0 {
        // At least 2⁻¹²⁶ (f32's smallest normal), so that the scale itself is never zero.
        2f32.powi((max.log2().ceil() as i32 - 15).max(-126))
    } else {
        1.0
    };
    let lines = staged
        .iter()
        .map(|l| Line(l.0.map(|v| f16::from_f32(v / scale))))
        .collect();
    Storage::F16 { lines, scale }
}

/// The largest |integer| of the i16 storage and of x's quantization: four products of two of
/// them, one `vpmaddwd` lane's share of a line, stay below 2³⁰ (no i32 overflow).
pub const I16_MAX: i16 = 16383;

/// `v / s` rounded into ±[`I16_MAX`], with `s` = max |v| / [`I16_MAX`] (0 for an all-zero `v`).
fn quantize(v: &[f32], q: &mut [i16]) -> f32 {
    let max = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    if max == 0.0 {
        q.fill(0);
        return 0.0;
    }
    let inv = f32::from(I16_MAX) / max;
    // Adding and subtracting 1.5·2²³ rounds to the nearest integer, ties to even, below 2²²:
    // plain arithmetic, which vectorises and gives the same bits on every instruction set.
    const ROUND: f32 = 12_582_912.0;
    for (q, &x) in q.iter_mut().zip(v) {
        // |x · inv| ≤ I16_MAX up to rounding, which the clamp absorbs.
        let r = (x * inv).clamp(-f32::from(I16_MAX), f32::from(I16_MAX));
        *q = ((r + ROUND) - ROUND) as i16;
    }
    max / f32::from(I16_MAX)
}

/// f32 entries as i16 times one scale per line ([`quantize`] on each).
fn pack_i16(staged: Vec<Line<f32>>) -> Storage {
    let mut lines = vec![Line([0i16; LINE]); staged.len()];
    let scale = staged
        .iter()
        .zip(lines.iter_mut())
        .map(|(v, q)| quantize(&v.0, &mut q.0))
        .collect();
    Storage::I16 { lines, scale }
}

/// Lines of x quantized at a time, on the stack: 4 KiB of integers.
const I16_CHUNK: usize = 64;

/// x's lines `first..first + n` quantized into `q`, one scale per line into `s`.
#[inline(always)]
fn quantize_lines(x: &[f32], first: usize, q: &mut [[i16; LINE]], s: &mut [f32]) {
    for (c, (q, s)) in q.iter_mut().zip(s.iter_mut()).enumerate() {
        let l = first + c;
        *s = quantize(&x[l * LINE..(l + 1) * LINE], q);
    }
}

/// The i16 product, portable: per row and line, the 32 integer products summed exactly, then
/// scaled by the line's and x's line's scales and accumulated in f32.
fn mv_i16_generic(a: &[Line<i16>], lpr: usize, x: &[f32], scale: &[f32], y: &mut [f32]) {
    y.fill(0.0);
    let (mut q, mut s) = ([[0i16; LINE]; I16_CHUNK], [0.0f32; I16_CHUNK]);
    for first in (0..lpr).step_by(I16_CHUNK) {
        let n = I16_CHUNK.min(lpr - first);
        let (q, s) = (&mut q[..n], &mut s[..n]);
        quantize_lines(x, first, q, s);
        for (i, yi) in y.iter_mut().enumerate() {
            let mut acc = 0.0f32;
            for c in 0..n {
                let at = i * lpr + first + c;
                let dot: i32 = a[at]
                    .0
                    .iter()
                    .zip(&q[c])
                    .map(|(&a, &b)| i32::from(a) * i32::from(b))
                    .sum();
                acc += dot as f32 * (scale[at] * s[c]);
            }
            *yi += acc;
        }
    }
}

/// The i16 product with AVX2: four rows at a time, each line's 32 entries by two `vpmaddwd`
/// against x's quantized line (eight i32 lanes of four exact products each), converted to f32
/// and fused-multiply-added with the product of the two lines' scales into the row's
/// accumulator.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn mv_i16_avx2(a: &[Line<i16>], lpr: usize, x: &[f32], scale: &[f32], y: &mut [f32]) {
    use std::arch::x86_64::*;
    y.fill(0.0);
    let (mut q, mut s) = ([[0i16; LINE]; I16_CHUNK], [0.0f32; I16_CHUNK]);
    for first in (0..lpr).step_by(I16_CHUNK) {
        let n = I16_CHUNK.min(lpr - first);
        let (q, s) = (&mut q[..n], &mut s[..n]);
        quantize_lines(x, first, q, s);
        for ((rows, out), sa) in a
            .chunks_exact(4 * lpr)
            .zip(y.chunks_exact_mut(4))
            .zip(scale.chunks_exact(4 * lpr))
        {
            let mut acc = [_mm256_setzero_ps(); 4];
            for c in 0..n {
                let xp = q[c].as_ptr().cast::<__m256i>();
                // SAFETY: a quantized line is 32 i16 = two 32-byte loads (unaligned allowed).
                let (x0, x1) = unsafe { (_mm256_loadu_si256(xp), _mm256_loadu_si256(xp.add(1))) };
                for (r, acc) in acc.iter_mut().enumerate() {
                    let at = r * lpr + first + c;
                    let p = rows[at].0.as_ptr().cast::<__m256i>();
                    // SAFETY: a line is 32 i16, 64-byte aligned: two aligned 32-byte loads.
                    let (a0, a1) = unsafe { (_mm256_load_si256(p), _mm256_load_si256(p.add(1))) };
                    let d = _mm256_add_epi32(_mm256_madd_epi16(a0, x0), _mm256_madd_epi16(a1, x1));
                    let sc = _mm256_set1_ps(sa[at] * s[c]);
                    *acc = _mm256_fmadd_ps(_mm256_cvtepi32_ps(d), sc, *acc);
                }
            }
            // Three horizontal adds transpose and sum the four rows' eight lanes.
            let t = _mm256_hadd_ps(
                _mm256_hadd_ps(acc[0], acc[1]),
                _mm256_hadd_ps(acc[2], acc[3]),
            );
            let sums = _mm_add_ps(_mm256_castps256_ps128(t), _mm256_extractf128_ps::<1>(t));
            // SAFETY: out holds 4 f32.
            unsafe {
                _mm_storeu_ps(
                    out.as_mut_ptr(),
                    _mm_add_ps(_mm_loadu_ps(out.as_ptr()), sums),
                );
            }
        }
    }
}

/// Whether the CPU widens f16 in hardware (F16C) with AVX2 and FMA.
fn f16c() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("f16c")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The f16 product with F16C: four rows at a time, each 16-entry half-line widened by two
/// `vcvtph2ps` into two ymm registers and fused-multiply-added with x; eight accumulators. The
/// four sums are multiplied by the storage's `scale` as they are stored.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn mv_f16c(a: &[Line<f16>], lpr: usize, x: &[f32], scale: f32, y: &mut [f32]) {
    use std::arch::x86_64::*;
    if lpr == 0 {
        y.fill(0.0);
        return;
    }
    let x = &x[..lpr * LINE];
    for (rows, out) in a.chunks_exact(4 * lpr).zip(y.chunks_exact_mut(4)) {
        let mut acc = [_mm256_setzero_ps(); 8];
        for (l, xl) in x.chunks_exact(LINE).enumerate() {
            for o in [0, 16] {
                // SAFETY: xl holds LINE = 32 f32; o + 16 ≤ 32 (unaligned loads allowed).
                let (x0, x1) = unsafe {
                    (
                        _mm256_loadu_ps(xl.as_ptr().add(o)),
                        _mm256_loadu_ps(xl.as_ptr().add(o + 8)),
                    )
                };
                for r in 0..4 {
                    let p = rows[r * lpr + l].0[o..o + 16].as_ptr().cast::<__m128i>();
                    // SAFETY: 16 f16 = two 16-byte loads inside the line (unaligned allowed).
                    let (h0, h1) = unsafe { (_mm_loadu_si128(p), _mm_loadu_si128(p.add(1))) };
                    acc[2 * r] = _mm256_fmadd_ps(_mm256_cvtph_ps(h0), x0, acc[2 * r]);
                    acc[2 * r + 1] = _mm256_fmadd_ps(_mm256_cvtph_ps(h1), x1, acc[2 * r + 1]);
                }
            }
        }
        let s = |r: usize| _mm256_add_ps(acc[2 * r], acc[2 * r + 1]);
        // Three horizontal adds transpose and sum the four rows' eight lanes.
        let t = _mm256_hadd_ps(_mm256_hadd_ps(s(0), s(1)), _mm256_hadd_ps(s(2), s(3)));
        let sums = _mm_add_ps(_mm256_castps256_ps128(t), _mm256_extractf128_ps::<1>(t));
        let sums = _mm_mul_ps(sums, _mm_set1_ps(scale));
        // SAFETY: out holds 4 f32.
        unsafe { _mm_storeu_ps(out.as_mut_ptr(), sums) };
    }
}

/// The plain reference: y_i = Σ_j A_ij x_j over the unpadded entries, accumulated in f64.
pub fn mul_vec_reference(a: &PackedMatrix, x: &[f32], y: &mut [f32]) {
    for (i, yi) in y.iter_mut().enumerate().take(a.rows()) {
        let mut s = 0.0f64;
        for (j, xj) in x.iter().enumerate().take(a.cols()) {
            s += f64::from(a.get(i, j)) * f64::from(*xj);
        }
        *yi = s as f32;
    }
}

fn dispatch<E: Elem>(isa: Isa, a: &[Line<E>], lpr: usize, x: &[f32], y: &mut [f32]) {
    match isa.kind() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: an `Isa` of this kind exists only where detection found AVX-512F, BW and
        // FMA (`crate::simd`).
        IsaKind::Avx512 => unsafe { mv_avx512(a, lpr, x, y) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above, for avx2 and fma.
        IsaKind::Avx2 => unsafe { mv_avx2(a, lpr, x, y) },
        _ => mv::<E, 8, false, false>(a, lpr, x, y),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
unsafe fn mv_avx512<E: Elem>(a: &[Line<E>], lpr: usize, x: &[f32], y: &mut [f32]) {
    mv::<E, 16, true, true>(a, lpr, x, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn mv_avx2<E: Elem>(a: &[Line<E>], lpr: usize, x: &[f32], y: &mut [f32]) {
    mv::<E, 16, true, false>(a, lpr, x, y)
}

/// acc + a·b, fused only where the caller was compiled with FMA (never the libm fallback).
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, acc: f32) -> f32 {
    if FMA { a.mul_add(b, acc) } else { a * b + acc }
}

/// Four rows at a time, L accumulators per row; `a` holds whole groups of four padded rows.
#[inline(always)]
fn mv<E: Elem, const L: usize, const FMA: bool, const X512: bool>(
    a: &[Line<E>],
    lpr: usize,
    x: &[f32],
    y: &mut [f32],
) {
    if lpr == 0 {
        y.fill(0.0);
        return;
    }
    let x = &x[..lpr * LINE];
    for (rows, out) in a.chunks_exact(4 * lpr).zip(y.chunks_exact_mut(4)) {
        let (r0, rest) = rows.split_at(lpr);
        let (r1, rest) = rest.split_at(lpr);
        let (r2, r3) = rest.split_at(lpr);
        let mut acc = [[0.0f32; L]; 4];
        for ((((xl, l0), l1), l2), l3) in x.chunks_exact(LINE).zip(r0).zip(r1).zip(r2).zip(r3) {
            let xl: &[f32; LINE] = xl.try_into().expect("chunks_exact(LINE)");
            for part in 0..LINE / L {
                let o = part * L;
                for k in 0..L {
                    let xv = xl[o + k];
                    acc[0][k] = madd::<FMA>(l0.0[o + k].widen(), xv, acc[0][k]);
                    acc[1][k] = madd::<FMA>(l1.0[o + k].widen(), xv, acc[1][k]);
                    acc[2][k] = madd::<FMA>(l2.0[o + k].widen(), xv, acc[2][k]);
                    acc[3][k] = madd::<FMA>(l3.0[o + k].widen(), xv, acc[3][k]);
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if X512 && L == 16 {
            // SAFETY: L == 16, so `acc` is exactly a [[f32; 16]; 4]; X512 is only set by
            // `mv_avx512`, which runs only where AVX-512F was detected (see `dispatch`).
            let acc16 = unsafe { &*(&acc as *const [[f32; L]; 4] as *const [[f32; 16]; 4]) };
            // SAFETY: AVX-512F is present (X512 above), which is all hsum4_avx512 needs.
            let sums = unsafe { hsum4_avx512(acc16) };
            out.copy_from_slice(&sums);
            continue;
        }
        out.copy_from_slice(&reduce4(&acc));
    }
}

/// The four rows' sums from four zmm accumulators: 512 → 256 → 128 bits by adds of halves, then
/// three horizontal adds that also transpose, about 20 instructions (the portable tree compiles
/// to several times that, as much as a third of a ShaneAO row's multiply-adds).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
#[inline]
unsafe fn hsum4_avx512(acc: &[[f32; 16]; 4]) -> [f32; 4] {
    use std::arch::x86_64::*;
    let half = |r: &[f32; 16]| {
        // SAFETY: r is 16 contiguous f32 (unaligned loads allowed).
        let v = unsafe { _mm512_loadu_ps(r.as_ptr()) };
        let lo = _mm512_castps512_ps256(v);
        let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)));
        let s = _mm256_add_ps(lo, hi);
        _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps::<1>(s))
    };
    let (a, b, c, d) = (half(&acc[0]), half(&acc[1]), half(&acc[2]), half(&acc[3]));
    let r = _mm_hadd_ps(_mm_hadd_ps(a, b), _mm_hadd_ps(c, d));
    let mut out = [0.0f32; 4];
    // SAFETY: out holds 4 f32.
    unsafe { _mm_storeu_ps(out.as_mut_ptr(), r) };
    out
}

/// Pairwise sums of four rows' accumulators: halves folded by vector adds down to 4 lanes, then
/// a fixed tree. At ShaneAO's row length (11 lines) this reduction costs as much as a third of the
/// row's multiply-adds, so its shape matters.
#[inline(always)]
fn reduce4<const L: usize>(acc: &[[f32; L]; 4]) -> [f32; 4] {
    let mut v = *acc;
    let mut n = L;
    while n > 4 {
        n /= 2;
        for row in v.iter_mut() {
            let (lo, hi) = row.split_at_mut(n);
            for (a, b) in lo.iter_mut().zip(&hi[..n]) {
                *a += *b;
            }
        }
    }
    v.map(|r| {
        if L >= 4 {
            (r[0] + r[2]) + (r[1] + r[3])
        } else {
            r.iter().sum()
        }
    })
}

/// Pairwise sum of the accumulators.
#[inline(always)]
fn reduce<const L: usize>(acc: &[f32; L]) -> f32 {
    let mut v = *acc;
    let mut n = L;
    while n > 1 {
        n /= 2;
        for k in 0..n {
            v[k] += v[k + n];
        }
    }
    v[0]
}

/// The element-wise pass of the law after the product: y_i ← λ_i z_i − y_i; returns false if any
/// result is NaN or infinite. Compiled for the detected instruction set like the kernel.
pub(crate) fn leak_pass(isa: Isa, y: &mut [f32], z: &[f32], leak: &[f32]) -> bool {
    match isa.kind() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `isa` comes from `PackedMatrix::isa`, set only after detection (see `dispatch`).
        IsaKind::Avx512 => unsafe { leak_avx512(y, z, leak) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        IsaKind::Avx2 => unsafe { leak_avx2(y, z, leak) },
        _ => leak_generic(y, z, leak),
    }
}

/// z_i ← y_i clipped to ±lim_i; returns how many were clipped. Compiled like [`leak_pass`].
pub(crate) fn clip_pass(isa: Isa, z: &mut [f32], y: &[f32], lim: &[f32]) -> u32 {
    match isa.kind() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as in `leak_pass`.
        IsaKind::Avx512 => unsafe { clip_avx512(z, y, lim) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as in `leak_pass`.
        IsaKind::Avx2 => unsafe { clip_avx2(z, y, lim) },
        _ => clip_generic(z, y, lim),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
unsafe fn leak_avx512(y: &mut [f32], z: &[f32], leak: &[f32]) -> bool {
    leak_generic(y, z, leak)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn leak_avx2(y: &mut [f32], z: &[f32], leak: &[f32]) -> bool {
    leak_generic(y, z, leak)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
unsafe fn clip_avx512(z: &mut [f32], y: &[f32], lim: &[f32]) -> u32 {
    clip_generic(z, y, lim)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn clip_avx2(z: &mut [f32], y: &[f32], lim: &[f32]) -> u32 {
    clip_generic(z, y, lim)
}

#[inline(always)]
fn leak_generic(y: &mut [f32], z: &[f32], leak: &[f32]) -> bool {
    let mut bad = 0u32;
    for ((yi, &zi), &l) in y.iter_mut().zip(z).zip(leak) {
        *yi = l * zi - *yi;
        // Exponent bits all ones: NaN or infinite.
        bad |= u32::from((!yi.to_bits() & 0x7f80_0000) == 0);
    }
    bad == 0
}

#[inline(always)]
fn clip_generic(z: &mut [f32], y: &[f32], lim: &[f32]) -> u32 {
    let mut n = 0u32;
    for ((zi, &yi), &l) in z.iter_mut().zip(y).zip(lim) {
        // Comparisons, not f32::clamp (whose per-element assert would keep this from vectorising).
        let c = if yi > l {
            l
        } else if yi < -l {
            -l
        } else {
            yi
        };
        n += u32::from(c != yi);
        *zi = c;
    }
    n
}

/// A STREAM-like read of `lines`: sums every element (4 × L accumulators, as the kernel) so the
/// read cannot be optimised away. The measure of the memory bandwidth a product of the same bytes
/// can reach.
pub fn read_sum(lines: &[Line<f32>]) -> f32 {
    match Isa::detect().kind() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: detected just above.
        IsaKind::Avx512 => unsafe { sum_avx512(lines) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: detected just above.
        IsaKind::Avx2 => unsafe { sum_avx2(lines) },
        _ => sum::<8>(lines),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
unsafe fn sum_avx512(lines: &[Line<f32>]) -> f32 {
    sum::<32>(lines)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sum_avx2(lines: &[Line<f32>]) -> f32 {
    sum::<16>(lines)
}

#[inline(always)]
fn sum<const L: usize>(lines: &[Line<f32>]) -> f32 {
    let mut acc = [[0.0f32; L]; 4];
    let quads = lines.chunks_exact(4);
    let rest = quads.remainder();
    for q in quads {
        // Written as the product's inner loop is (indices, four lines side by side): the
        // iterator form compiled to shuffles and spills at half the product's speed.
        let (l0, l1, l2, l3) = (&q[0].0, &q[1].0, &q[2].0, &q[3].0);
        for part in 0..LINE / L {
            let o = part * L;
            for k in 0..L {
                acc[0][k] += l0[o + k];
                acc[1][k] += l1[o + k];
                acc[2][k] += l2[o + k];
                acc[3][k] += l3[o + k];
            }
        }
    }
    let mut total: f32 = acc.iter().map(reduce).sum();
    for l in rest {
        total += l.0.iter().sum::<f32>();
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        }
    }

    fn check(rows: usize, cols: usize, precision: Precision, isa: Isa) {
        let mut r = lcg((rows * 1000 + cols) as u64);
        let a = PackedMatrix::from_fn(rows, cols, precision, |_, _| r())
            .unwrap()
            .with_isa(isa)
            .unwrap();
        let mut x = vec![0.0f32; a.stride()];
        for v in x.iter_mut().take(cols) {
            *v = r() as f32;
        }
        let mut y = vec![f32::NAN; a.padded_rows()];
        let mut y_ref = vec![0.0f32; a.padded_rows()];
        a.mul_vec(&x, &mut y).unwrap();
        mul_vec_reference(&a, &x, &mut y_ref);
        // i16 quantizes x per line: each x_j moves by at most half its line's step.
        let step: Vec<f64> = (0..a.stride())
            .map(|j| {
                let line = &x[j / LINE * LINE..(j / LINE + 1) * LINE];
                let max = line.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                if precision == Precision::I16 {
                    0.5 * f64::from(max) / f64::from(I16_MAX)
                } else {
                    0.0
                }
            })
            .collect();
        for i in 0..a.padded_rows() {
            // f32 accumulation of `cols` products of magnitude ≤ 1/4: error ≤ cols·ε·Σ|a x|.
            let bound: f64 = (0..cols)
                .map(|j| {
                    let aij = f64::from(a.get(i, j)).abs();
                    aij * f64::from(x[j]).abs() * f64::from(f32::EPSILON) * 4.0 + aij * step[j]
                })
                .sum::<f64>()
                + 1e-30;
            let err = (f64::from(y[i]) - f64::from(y_ref[i])).abs();
            assert!(
                err <= bound,
                "{rows}×{cols} {precision:?} {isa:?}: row {i}: {} vs {} (bound {bound:e})",
                y[i],
                y_ref[i]
            );
        }
    }

    #[test]
    fn rtc_kernel_matches_reference_on_odd_shapes() {
        let isas = Isa::available();
        for &isa in &isas {
            for precision in [
                Precision::F32,
                Precision::Bf16,
                Precision::F16,
                Precision::I16,
            ] {
                for (rows, cols) in [
                    (0, 0),
                    (0, 7),
                    (5, 0),
                    (1, 1),
                    (3, 17),
                    (4, 32),
                    (7, 33),
                    (13, 65),
                    (17, 100),
                    (64, 31),
                    (130, 288),
                ] {
                    check(rows, cols, precision, isa);
                }
            }
        }
    }

    #[test]
    fn rtc_kernel_row_blocks_and_bad_arguments() {
        let mut r = lcg(3);
        let a = PackedMatrix::from_fn(22, 40, Precision::F32, |_, _| r()).unwrap();
        let x: Vec<f32> = (0..a.stride())
            .map(|j| if j < 40 { j as f32 * 0.1 } else { 0.0 })
            .collect();
        let mut full = vec![0.0; a.padded_rows()];
        a.mul_vec(&x, &mut full).unwrap();
        let mut block = vec![0.0; 24 - 8];
        a.mul_rows(8, 24, &x, &mut block).unwrap();
        assert_eq!(&full[8..24], &block[..]);
        assert!(a.mul_rows(2, 8, &x, &mut [0.0; 6]).is_err());
        assert!(a.mul_rows(0, 28, &x, &mut [0.0; 28]).is_err());
        let e = a.mul_vec(&x[..40], &mut full).unwrap_err().to_string();
        assert!(e.contains("64") && e.contains("40"), "{e}");
        let e = PackedMatrix::from_fn(
            2,
            2,
            Precision::F32,
            |i, _| if i == 1 { f64::NAN } else { 0.0 },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("(1, 0)"), "{e}");
        assert!(PackedMatrix::from_fn(1, 1, Precision::F32, |_, _| 1e300).is_err());
    }

    #[test]
    fn rtc_half_precisions_error_is_bounded_against_f32() {
        let (rows, cols) = (200, 300);
        let mut r = lcg(11);
        // Entries of order 1e-7 (m per rad, say): f16 needs its scale to hold them.
        let vals: Vec<f64> = (0..rows * cols).map(|_| r() * 1e-7).collect();
        let a32 =
            PackedMatrix::from_fn(rows, cols, Precision::F32, |i, j| vals[i * cols + j]).unwrap();
        let mut x = vec![0.0f32; a32.stride()];
        for v in x.iter_mut().take(cols) {
            *v = r() as f32;
        }
        let mut y32 = vec![0.0; a32.padded_rows()];
        a32.mul_vec(&x, &mut y32).unwrap();
        // Each entry is rounded by at most 2^-bits of itself: |Δy_i| ≤ 2^-bits Σ_j |A_ij x_j|.
        for (precision, bits) in [(Precision::Bf16, 9), (Precision::F16, 12)] {
            let a16 =
                PackedMatrix::from_fn(rows, cols, precision, |i, j| vals[i * cols + j]).unwrap();
            assert_eq!(a16.bytes() * 2, a32.bytes());
            let mut y16 = vec![0.0; a16.padded_rows()];
            a16.mul_vec(&x, &mut y16).unwrap();
            let mut worst = 0.0f64;
            for i in 0..rows {
                let l1: f64 = (0..cols)
                    .map(|j| (f64::from(a32.get(i, j)) * f64::from(x[j])).abs())
                    .sum();
                let err = f64::from(y16[i] - y32[i]).abs();
                assert!(
                    err <= l1 * (2f64.powi(-bits) + 1e-5),
                    "{precision:?} row {i}: {err:e} > 2^-{bits}·{l1:e}"
                );
                worst = worst.max(err / l1);
            }
            // Rounding errors are random in sign: the typical error is far below the bound.
            assert!(
                worst < 2f64.powi(-bits - 2),
                "{precision:?}: worst relative error {worst:e}"
            );
        }
        // i16: each entry moves by at most half a step of its line's largest (and x_j of x's
        // line's): |Δy_i| ≤ 2⁻¹⁵ Σ_j (max_line |A_i·| |x_j| + |A_ij| max_line |x|).
        let a16 =
            PackedMatrix::from_fn(rows, cols, Precision::I16, |i, j| vals[i * cols + j]).unwrap();
        assert_eq!(a16.bytes() * 2, a32.bytes());
        let mut y16 = vec![0.0; a16.padded_rows()];
        a16.mul_vec(&x, &mut y16).unwrap();
        let x_line_max = |j: usize| {
            x[j / LINE * LINE..(j / LINE + 1) * LINE]
                .iter()
                .fold(0.0f32, |m, v| m.max(v.abs()))
        };
        let mut worst_f16 = 0.0f64;
        let mut worst_i16 = 0.0f64;
        let f16 =
            PackedMatrix::from_fn(rows, cols, Precision::F16, |i, j| vals[i * cols + j]).unwrap();
        let mut yf = vec![0.0; f16.padded_rows()];
        f16.mul_vec(&x, &mut yf).unwrap();
        for i in 0..rows {
            let a_line_max = |j: usize| {
                (j / LINE * LINE..(j / LINE + 1) * LINE)
                    .fold(0.0f64, |m, k| m.max(f64::from(a32.get(i, k)).abs()))
            };
            let bound: f64 = (0..cols)
                .map(|j| {
                    a_line_max(j) * f64::from(x[j]).abs()
                        + f64::from(a32.get(i, j)).abs() * f64::from(x_line_max(j))
                })
                .sum::<f64>()
                * 2f64.powi(-15)
                * 1.01;
            let err = f64::from(y16[i] - y32[i]).abs();
            assert!(err <= bound, "i16 row {i}: {err:e} > {bound:e}");
            worst_i16 = worst_i16.max(err);
            worst_f16 = worst_f16.max(f64::from(yf[i] - y32[i]).abs());
        }
        // Sixteen bits against f16's eleven: less error than f16 on this matrix.
        assert!(
            worst_i16 < worst_f16,
            "i16 {worst_i16:e} against f16 {worst_f16:e}"
        );
    }

    #[test]
    fn rtc_read_sum_sums_everything() {
        let lines: Vec<Line<f32>> = (0..37).map(|_| Line([0.5f32; LINE])).collect();
        assert_eq!(read_sum(&lines), 37.0 * 32.0 * 0.5);
    }
}
