//! A geometric Shack-Hartmann wavefront sensor: slopes as pupil-weighted average gradients.
//!
//! The paper's sensor model is
//!
//! ```text
//! s_j = ∫ w_j(x) ∇φ(x) dx + n_j,
//! ```
//!
//! with w_j the (normalised) illuminated part of subaperture j. [`ShackHartmann`] divides the pupil
//! grid into n_sub × n_sub square subapertures of side d = D/n_sub; a grid point belongs to the
//! subaperture that contains its pixel centre, so when N is not a multiple of n_sub the subapertures
//! hold ⌊N/n_sub⌋ or ⌈N/n_sub⌉ points per side (at least 2 are required). A subaperture is valid when
//! its illuminated fraction (valid points / points) is at least the threshold and it has two adjacent
//! illuminated points along each axis.
//!
//! **Gradient estimate.** Within a subaperture each row of illuminated points splits into runs of
//! adjacent points (the obstruction or a spider may cut a row). A run of L ≥ 2 points 1 … L gives
//! the mean of ∂φ/∂x over its full extent (L pixels), with φ at the run's two outer pixel edges
//! extrapolated linearly from the two points next to each edge:
//!
//! ```text
//! g_run = [ (3/2 φ_L − 1/2 φ_(L−1)) − (3/2 φ_1 − 1/2 φ_2) ] / (L p),
//! ```
//!
//! which is (φ_2 − φ_1)/p for L = 2 and exact for any quadratic φ (the two extrapolation errors are
//! equal and cancel). The subaperture's x slope is the mean of its runs' g_run weighted by their
//! pupil area (Σ of the runs' quadrature weights); the y slope does the same down the columns. The
//! estimate is therefore exact for tilts, equals ∇φ at the centroid of the contributing points for any
//! quadratic (for a fully illuminated subaperture: at its centre), and converges to the continuous
//! subaperture-average gradient as O(p²) for smooth fields. Single-point runs carry no gradient
//! information and are left out.
//!
//! **Units and ordering.** Slopes are angles of arrival in radians, i.e. metres of optical path per
//! metre. The slope vector holds the x slopes of all valid subapertures, then their y slopes; valid
//! subapertures are in row-major order of the subaperture grid (y outer, x inner), as listed by
//! [`ShackHartmann::valid_subapertures`].
//!
//! The whole sensor is the sparse linear operator G (2·n_valid × n_points): s = G φ, and the
//! interaction matrix of a mirror with OPD influence matrix R (from [`crate::optics::mirror`]) and mode
//! matrix A is G·R·A.
//!
//! ```
//! use wtao::optics::pupil::Pupil;
//! use wtao::sensing::shack_hartmann::ShackHartmann;
//! let pupil = Pupil::new(128, 3.0, 0.27, None).unwrap();
//! let wfs = ShackHartmann::new(&pupil, 16, 0.5).unwrap();
//! // A tilt of 1 µrad along x: every x slope is 1e-6, every y slope 0.
//! let phase: Vec<f64> = pupil.positions().iter().map(|p| 1e-6 * p[0]).collect();
//! let mut s = vec![0.0; wfs.n_slopes()];
//! wfs.measure(&phase, &mut s).unwrap();
//! let n = wfs.n_valid();
//! assert!(s[..n].iter().all(|v| (v - 1e-6).abs() < 1e-18));
//! assert!(s[n..].iter().all(|v| v.abs() < 1e-18));
//! ```

use faer::sparse::{SparseColMat, Triplet};
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

use crate::config::Check;
use crate::optics::pupil::Pupil;
use crate::sensing::calibration::CalibrationConfig;
use crate::sensing::diffractive::LensletsConfig;
use crate::{Error, Result};

/// A geometric Shack-Hartmann sensor on a pupil; see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct ShackHartmann {
    n_sub: usize,
    threshold: f64,
    subaperture_size: f64,
    n_points: usize,
    valid: Vec<usize>,
    centres: Vec<[f64; 2]>,
    fractions: Vec<f64>,
    gradient: SparseColMat<usize, f64>,
    /// G again by rows (slope k's terms are `by_slope_ptr[k]..by_slope_ptr[k + 1]`), for
    /// [`ShackHartmann::measure`]: a gather writes each slope once, where the CSC product adds
    /// into the same few slopes point after point (a chain of dependent adds).
    by_slope_ptr: Vec<usize>,
    by_slope_point: Vec<u32>,
    by_slope_coef: Vec<f64>,
}

/// Grid index range [start, end) of subaperture `s` of `n_sub` on an `n`-point axis: the points i
/// whose pixel centre (i + 1/2)·D/n lies in [s·D/n_sub, (s + 1)·D/n_sub), i.e. with
/// ⌊(2i + 1)·n_sub / (2n)⌋ = s.
pub(crate) fn span(s: usize, n_sub: usize, n: usize) -> std::ops::Range<usize> {
    // Smallest i with (2i + 1)·n_sub >= 2·s·n.
    let first = |s: usize| (2 * s * n).saturating_sub(n_sub).div_ceil(2 * n_sub);
    let end = if s + 1 == n_sub { n } else { first(s + 1) };
    first(s)..end
}

impl ShackHartmann {
    /// Builds an `n_sub`×`n_sub` sensor on `pupil`, keeping subapertures whose illuminated fraction is at
    /// least `threshold` (in (0, 1]).
    ///
    /// Errors: `n_sub` must be in [1, N/2] so that each subaperture spans at least 2 points per side;
    /// the threshold must be in (0, 1]; at least one subaperture must be valid.
    pub fn new(pupil: &Pupil, n_sub: usize, threshold: f64) -> Result<ShackHartmann> {
        let n = pupil.grid_size();
        if n_sub == 0 || 2 * n_sub > n {
            return Err(Error::invalid(
                "subapertures per side",
                n_sub,
                format!(
                    "must be in [1, {}] so that each spans >= 2 points of the {n}-point pupil grid",
                    n / 2
                ),
            ));
        }
        if !(threshold > 0.0 && threshold <= 1.0) {
            return Err(Error::invalid(
                "subaperture threshold",
                threshold,
                "must be in (0, 1]",
            ));
        }
        let p = pupil.pixel_scale();
        let d = pupil.diameter() / n_sub as f64;
        let half = pupil.diameter() / 2.0;
        let w = pupil.weights();

        // One gradient row per valid subaperture and axis: (points, coefficients).
        let mut rows_x: Vec<Vec<(usize, f64)>> = Vec::new();
        let mut rows_y: Vec<Vec<(usize, f64)>> = Vec::new();
        let (mut valid, mut centres, mut fractions) = (Vec::new(), Vec::new(), Vec::new());
        for sy in 0..n_sub {
            let ys = span(sy, n_sub, n);
            for sx in 0..n_sub {
                let xs = span(sx, n_sub, n);
                let total = xs.len() * ys.len();
                let lit = ys
                    .clone()
                    .flat_map(|iy| xs.clone().map(move |ix| (ix, iy)))
                    .filter(|&(ix, iy)| pupil.point_at(ix, iy).is_some())
                    .count();
                let fraction = lit as f64 / total as f64;
                if fraction < threshold {
                    continue;
                }
                // x: runs along each row; y: runs down each column.
                let gx = runs_gradient(
                    ys.clone()
                        .map(|iy| xs.clone().map(move |ix| (ix, iy)).collect::<Vec<_>>()),
                    pupil,
                    w,
                    p,
                );
                let gy = runs_gradient(
                    xs.clone()
                        .map(|ix| ys.clone().map(move |iy| (ix, iy)).collect::<Vec<_>>()),
                    pupil,
                    w,
                    p,
                );
                let (Some(gx), Some(gy)) = (gx, gy) else {
                    continue;
                };
                rows_x.push(gx);
                rows_y.push(gy);
                valid.push(sy * n_sub + sx);
                centres.push([(sx as f64 + 0.5) * d - half, (sy as f64 + 0.5) * d - half]);
                fractions.push(fraction);
            }
        }
        if valid.is_empty() {
            return Err(Error::invalid(
                "subaperture threshold",
                threshold,
                format!("leaves no valid subaperture of {n_sub}x{n_sub} on this pupil"),
            ));
        }
        let n_valid = valid.len();
        let mut triplets = Vec::new();
        for (r, row) in rows_x.iter().chain(&rows_y).enumerate() {
            triplets.extend(row.iter().map(|&(k, c)| Triplet::new(r, k, c)));
        }
        let gradient = SparseColMat::try_new_from_triplets(2 * n_valid, pupil.n_valid(), &triplets)
            .map_err(|e| {
                Error::Numerical(format!("building the sensor's gradient operator: {e:?}"))
            })?;
        let by_rows = gradient.to_row_major().map_err(|e| {
            Error::Numerical(format!("the sensor's gradient operator by rows: {e:?}"))
        })?;
        let (symbolic, coef) = by_rows.parts();
        Ok(ShackHartmann {
            by_slope_ptr: symbolic.row_ptr().to_vec(),
            by_slope_point: symbolic.col_idx().iter().map(|&k| k as u32).collect(),
            by_slope_coef: coef.to_vec(),
            n_sub,
            threshold,
            subaperture_size: d,
            n_points: pupil.n_valid(),
            valid,
            centres,
            fractions,
            gradient,
        })
    }

    /// Subapertures per side of the lenslet grid.
    pub fn n_sub(&self) -> usize {
        self.n_sub
    }

    /// The illuminated-fraction threshold the sensor was built with.
    pub fn threshold(&self) -> f64 {
        self.threshold
    }

    /// Side d = D/n_sub of a subaperture in metres.
    pub fn subaperture_size(&self) -> f64 {
        self.subaperture_size
    }

    /// Number of valid subapertures.
    pub fn n_valid(&self) -> usize {
        self.valid.len()
    }

    /// Length of the slope vector: 2 × [`ShackHartmann::n_valid`].
    pub fn n_slopes(&self) -> usize {
        2 * self.valid.len()
    }

    /// Number of pupil points the sensor reads (the length of a phase vector).
    pub fn n_points(&self) -> usize {
        self.n_points
    }

    /// Flat index sy·n_sub + sx of each valid subaperture, in slope order.
    pub fn valid_subapertures(&self) -> &[usize] {
        &self.valid
    }

    /// Geometric centre (x, y) in metres of each valid subaperture.
    pub fn subaperture_centres(&self) -> &[[f64; 2]] {
        &self.centres
    }

    /// Illuminated fraction of each valid subaperture.
    pub fn illuminated_fractions(&self) -> &[f64] {
        &self.fractions
    }

    /// The sparse gradient operator G (2·n_valid × n_points) with s = G φ, slopes in radians for φ in
    /// metres of optical path.
    pub fn gradient_operator(&self) -> &SparseColMat<usize, f64> {
        &self.gradient
    }

    /// Writes the noise-free slopes s = G φ of `phase` (metres of optical path on the valid pupil
    /// points) into `slopes`, without allocating. Errors if a length is wrong.
    pub fn measure(&self, phase: &[f64], slopes: &mut [f64]) -> Result<()> {
        if phase.len() != self.n_points {
            return Err(Error::shape(
                "sensor phase input",
                self.n_points,
                phase.len(),
            ));
        }
        if slopes.len() != self.n_slopes() {
            return Err(Error::shape(
                "sensor slope output",
                self.n_slopes(),
                slopes.len(),
            ));
        }
        for (k, s) in slopes.iter_mut().enumerate() {
            let range = self.by_slope_ptr[k]..self.by_slope_ptr[k + 1];
            let (points, coef) = (
                &self.by_slope_point[range.clone()],
                &self.by_slope_coef[range],
            );
            // Four partial sums, against the adds' latency.
            let mut acc = [0.0f64; 4];
            let mut quads = points.chunks_exact(4).zip(coef.chunks_exact(4));
            for (p, c) in &mut quads {
                for i in 0..4 {
                    acc[i] += c[i] * phase[p[i] as usize];
                }
            }
            let tail = points.len() - points.len() % 4;
            for (&p, &c) in points[tail..].iter().zip(&coef[tail..]) {
                acc[0] += c * phase[p as usize];
            }
            *s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
        }
        Ok(())
    }

    /// Adds independent Gaussian measurement noise of `rms` radians to every slope (the paper's n_j).
    /// Errors if the length is wrong or `rms` is negative or not finite.
    pub fn add_noise<R: Rng + ?Sized>(
        &self,
        slopes: &mut [f64],
        rms: f64,
        rng: &mut R,
    ) -> Result<()> {
        if slopes.len() != self.n_slopes() {
            return Err(Error::shape("sensor slopes", self.n_slopes(), slopes.len()));
        }
        add_gaussian_noise(slopes, rms, rng)
    }
}

/// Adds N(0, rms²) to every element; shared with [`crate::sensing::calibration`].
pub(crate) fn add_gaussian_noise<R: Rng + ?Sized>(
    v: &mut [f64],
    rms: f64,
    rng: &mut R,
) -> Result<()> {
    if !(rms.is_finite() && rms >= 0.0) {
        return Err(Error::invalid(
            "slope noise rms",
            rms,
            "must be finite and >= 0 radians",
        ));
    }
    if rms > 0.0 {
        for s in v.iter_mut() {
            let z: f64 = rng.sample(StandardNormal);
            *s += rms * z;
        }
    }
    Ok(())
}

/// One run of adjacent illuminated points along a line: its first two and last two points (equal
/// for short runs), its length and its pupil area.
#[derive(Clone, Copy)]
struct Run {
    first: usize,
    second: usize,
    penultimate: usize,
    last: usize,
    len: usize,
    area: f64,
}

/// Gradient coefficients (point, coefficient), sorted by point, of one subaperture along one axis.
/// `lines` are the subaperture's rows (for x) or columns (for y) as grid coordinates in increasing
/// order along the axis. Returns `None` when no run of two or more adjacent illuminated points exists.
fn runs_gradient(
    lines: impl Iterator<Item = Vec<(usize, usize)>>,
    pupil: &Pupil,
    w: &[f64],
    p: f64,
) -> Option<Vec<(usize, f64)>> {
    let mut runs: Vec<Run> = Vec::new();
    for line in lines {
        let mut current: Option<Run> = None;
        for (ix, iy) in line {
            match (pupil.point_at(ix, iy), current.as_mut()) {
                (Some(k), Some(run)) => {
                    if run.len == 1 {
                        run.second = k;
                    }
                    run.penultimate = run.last;
                    run.last = k;
                    run.len += 1;
                    run.area += w[k];
                }
                (Some(k), None) => {
                    current = Some(Run {
                        first: k,
                        second: k,
                        penultimate: k,
                        last: k,
                        len: 1,
                        area: w[k],
                    })
                }
                (None, _) => runs.extend(current.take().filter(|r| r.len >= 2)),
            }
        }
        runs.extend(current.filter(|r| r.len >= 2));
    }
    if runs.is_empty() {
        return None;
    }
    let area: f64 = runs.iter().map(|r| r.area).sum();
    let mut coeffs = Vec::with_capacity(4 * runs.len());
    for r in runs {
        // φ at the run's outer pixel edges by linear extrapolation over half a pixel, differenced
        // over the run's full length L·p: exact for quadratics, whose extrapolation errors are equal
        // at both ends; for L = 2 it reduces to (φ_last − φ_first) / p.
        let c = r.area / area / (r.len as f64 * p);
        coeffs.extend([
            (r.last, 1.5 * c),
            (r.penultimate, -0.5 * c),
            (r.second, 0.5 * c),
            (r.first, -1.5 * c),
        ]);
    }
    coeffs.sort_by_key(|&(k, _)| k);
    let mut merged: Vec<(usize, f64)> = Vec::with_capacity(coeffs.len());
    for (k, c) in coeffs {
        match merged.last_mut() {
            Some(last) if last.0 == k => last.1 += c,
            _ => merged.push((k, c)),
        }
    }
    merged.retain(|&(_, c)| c.abs() > 1e-12 * (1.0 / p));
    Some(merged)
}

// ---------------------------------------------------------------------------------------------
// Configuration: `[sensor]`
// ---------------------------------------------------------------------------------------------

/// `[sensor]`: a geometric Shack-Hartmann sensor.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Subapertures across D (2 to 512).
    pub subapertures_across: usize,
    /// A subaperture is valid when at least this fraction of it is illuminated, in (0, 1]. Default 0.5.
    #[serde(default = "half")]
    pub valid_fraction: f64,
    /// Additive slope noise, RMS per slope, rad of wavefront tilt (m/m). Default 0.
    #[serde(default)]
    pub slope_noise_rad: f64,
    /// How the interaction matrices are obtained. Default: push-pull of each mode, see
    /// [`CalibrationConfig`].
    #[serde(default)]
    pub calibration: CalibrationConfig,
    /// The lenslet camera of a diffractive sensor for `wtao simulate` (spots, photon and read
    /// noise, centroiding). Default: none, the simulation uses the geometric sensor (the design
    /// always calibrates with the geometric one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lenslets: Option<LensletsConfig>,
}

fn half() -> f64 {
    0.5
}

impl SensorConfig {
    /// Checks `[sensor]` against a pupil of `grid` points across (at least 2 per subaperture), and its
    /// lenslets; the calibration is checked by [`CalibrationConfig::validate`].
    pub(crate) fn validate(&self, v: &Check, grid: usize) -> Result<()> {
        v.int_range(
            "sensor.subapertures_across",
            self.subapertures_across,
            2,
            512,
        )?;
        if grid < 2 * self.subapertures_across {
            return Err(v.err(
                "pupil.grid",
                grid,
                format!(
                    "gives {:.2} points per subaperture with sensor.subapertures_across = {}; at least 2 are \
                     needed (pupil.grid ≥ {})",
                    grid as f64 / self.subapertures_across as f64,
                    self.subapertures_across,
                    2 * self.subapertures_across
                ),
            ));
        }
        if !(self.valid_fraction > 0.0 && self.valid_fraction <= 1.0) {
            return Err(v.err(
                "sensor.valid_fraction",
                self.valid_fraction,
                "must be in (0, 1]",
            ));
        }
        // 1 rad of slope noise is already 200 000 arcsec: beyond it, nothing is measured.
        v.within(
            "sensor.slope_noise_rad",
            self.slope_noise_rad,
            (0.0, 1.0),
            "rad",
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::pupil::Spiders;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn slopes(wfs: &ShackHartmann, phase: &[f64]) -> Vec<f64> {
        let mut s = vec![0.0; wfs.n_slopes()];
        wfs.measure(phase, &mut s).unwrap();
        s
    }

    #[test]
    fn subaperture_spans_partition_the_grid() {
        for &(n, n_sub) in &[(128, 16), (130, 16), (100, 7), (10, 5), (11, 5), (65, 32)] {
            let mut next = 0;
            for s in 0..n_sub {
                let r = span(s, n_sub, n);
                assert_eq!(r.start, next, "n={n}, n_sub={n_sub}, s={s}");
                assert!(
                    r.len() == n / n_sub || r.len() == n.div_ceil(n_sub),
                    "n={n} n_sub={n_sub} s={s}: {r:?}"
                );
                // Each point's pixel centre is inside its subaperture.
                for i in r.clone() {
                    let c = (i as f64 + 0.5) / n as f64 * n_sub as f64;
                    assert!(c >= s as f64 && c < s as f64 + 1.0);
                }
                next = r.end;
            }
            assert_eq!(next, n);
        }
    }

    #[test]
    fn tilt_gives_uniform_slopes_equal_to_the_tilt() {
        // Spiders and a non-divisible grid make partial and split subapertures: still exact.
        let s = Spiders {
            count: 3,
            width: 0.08,
            angle: 0.4,
        };
        for pupil in [
            Pupil::new(128, 3.0, 0.27, None).unwrap(),
            Pupil::new(150, 3.0, 0.27, Some(s)).unwrap(),
        ] {
            let wfs = ShackHartmann::new(&pupil, 16, 0.3).unwrap();
            let (tx, ty) = (2.5e-6, -1.2e-6);
            let phase: Vec<f64> = pupil
                .positions()
                .iter()
                .map(|q| tx * q[0] + ty * q[1] + 7e-7)
                .collect();
            let s = slopes(&wfs, &phase);
            let n = wfs.n_valid();
            for v in 0..n {
                assert!(
                    (s[v] - tx).abs() < 1e-15 * tx.abs().max(1.0),
                    "x slope {v}: {}",
                    s[v]
                );
                assert!((s[n + v] - ty).abs() < 1e-15, "y slope {v}: {}", s[n + v]);
            }
        }
    }

    /// Area-weighted centroid of the midpoints of the runs of >= 2 lit points along x (for the x slope)
    /// or y, each run weighted by the sum of its points' quadrature weights: where a quadratic's mean
    /// gradient over the runs is evaluated. Computed directly from the mask, not from the operator.
    fn run_centroid(
        pupil: &Pupil,
        xs: std::ops::Range<usize>,
        ys: std::ops::Range<usize>,
        along_x: bool,
    ) -> [f64; 2] {
        let lines: Vec<Vec<(usize, usize)>> = if along_x {
            ys.map(|iy| xs.clone().map(|ix| (ix, iy)).collect())
                .collect()
        } else {
            xs.map(|ix| ys.clone().map(|iy| (ix, iy)).collect())
                .collect()
        };
        let (mut sx, mut sy, mut total) = (0.0, 0.0, 0.0);
        for line in lines {
            for run in line.split(|&(ix, iy)| pupil.point_at(ix, iy).is_none()) {
                if run.len() < 2 {
                    continue;
                }
                let k: Vec<usize> = run
                    .iter()
                    .map(|&(ix, iy)| pupil.point_at(ix, iy).unwrap())
                    .collect();
                let area: f64 = k.iter().map(|&k| pupil.weights()[k]).sum();
                let (a, b) = (pupil.positions()[k[0]], pupil.positions()[k[k.len() - 1]]);
                sx += area * (a[0] + b[0]) / 2.0;
                sy += area * (a[1] + b[1]) / 2.0;
                total += area;
            }
        }
        [sx / total, sy / total]
    }

    /// The valid points of subaperture j.
    fn subaperture_points(
        pupil: &Pupil,
        j: usize,
        n_sub: usize,
    ) -> impl Iterator<Item = usize> + '_ {
        let (xs, ys) = (
            span(j % n_sub, n_sub, pupil.grid_size()),
            span(j / n_sub, n_sub, pupil.grid_size()),
        );
        ys.flat_map(move |iy| xs.clone().filter_map(move |ix| pupil.point_at(ix, iy)))
    }

    #[test]
    fn quadratic_gives_the_gradient_at_the_centroid() {
        // φ = a (x² + y²) + b x y + c x: ∇φ = (2a x + b y + c, 2a y + b x).
        let (a, b, c) = (3e-7, -1.1e-7, 4e-8);
        let s = Spiders {
            count: 4,
            width: 0.1,
            angle: 0.0,
        };
        for (pupil, n_sub) in [
            (Pupil::new(128, 3.0, 0.27, None).unwrap(), 16),
            (Pupil::new(101, 3.0, 0.3, Some(s)).unwrap(), 12),
        ] {
            let wfs = ShackHartmann::new(&pupil, n_sub, 0.2).unwrap();
            let phase: Vec<f64> = pupil
                .positions()
                .iter()
                .map(|q| a * (q[0] * q[0] + q[1] * q[1]) + b * q[0] * q[1] + c * q[0])
                .collect();
            let sl = slopes(&wfs, &phase);
            let n = wfs.n_valid();
            let mut full = 0;
            for (v, &j) in wfs.valid_subapertures().iter().enumerate() {
                let (sx, sy) = (j % n_sub, j / n_sub);
                let (xs, ys) = (
                    span(sx, n_sub, pupil.grid_size()),
                    span(sy, n_sub, pupil.grid_size()),
                );
                let [cx, cy] = run_centroid(&pupil, xs.clone(), ys.clone(), true);
                let ex = 2.0 * a * cx + b * cy + c;
                let [dx, dy] = run_centroid(&pupil, xs, ys, false);
                let ey = 2.0 * a * dy + b * dx;
                assert!((sl[v] - ex).abs() < 1e-18, "subap {j} x: {} vs {ex}", sl[v]);
                assert!(
                    (sl[n + v] - ey).abs() < 1e-18,
                    "subap {j} y: {} vs {ey}",
                    sl[n + v]
                );
                // Fully illuminated away from the edges' weight corrections, divisible grid: the
                // centroid is the subaperture centre, so a defocus gives slopes proportional to the
                // centre's position.
                let p2 = pupil.pixel_scale().powi(2);
                let uniform = subaperture_points(&pupil, j, n_sub)
                    .all(|k| (pupil.weights()[k] - p2).abs() < 1e-12 * p2);
                if wfs.illuminated_fractions()[v] == 1.0
                    && uniform
                    && pupil.grid_size() % n_sub == 0
                {
                    let [x0, y0] = wfs.subaperture_centres()[v];
                    assert!((sl[v] - (2.0 * a * x0 + b * y0 + c)).abs() < 1e-18);
                    assert!((sl[n + v] - (2.0 * a * y0 + b * x0)).abs() < 1e-18);
                    full += 1;
                }
            }
            if pupil.grid_size() % n_sub == 0 {
                assert!(full > 80, "{full} full subapertures");
            }
        }
    }

    #[test]
    fn slopes_are_average_gradient_on_a_smooth_field() {
        // A smooth non-polynomial field: the estimate converges to the continuous subaperture average
        // of ∇φ (computed by fine quadrature) as the grid is refined.
        let k = 2.0;
        let phi = |x: f64, y: f64| 1e-7 * (k * x).sin() * (0.7 * k * y).cos();
        let dphidx = |x: f64, y: f64| 1e-7 * k * (k * x).cos() * (0.7 * k * y).cos();
        let d = 3.0;
        let n_sub = 8;
        let mut errs = Vec::new();
        for n in [64, 128, 256] {
            let pupil = Pupil::new(n, d, 0.0, None).unwrap();
            let wfs = ShackHartmann::new(&pupil, n_sub, 1.0).unwrap(); // full subapertures only
            let phase: Vec<f64> = pupil.positions().iter().map(|q| phi(q[0], q[1])).collect();
            let sl = slopes(&wfs, &phase);
            let mut err: f64 = 0.0;
            for (v, &[x0, y0]) in wfs.subaperture_centres().iter().enumerate() {
                let h = d / n_sub as f64;
                let m = 200;
                let mut avg = 0.0;
                for i in 0..m {
                    for j in 0..m {
                        let x = x0 - h / 2.0 + (i as f64 + 0.5) * h / m as f64;
                        let y = y0 - h / 2.0 + (j as f64 + 0.5) * h / m as f64;
                        avg += dphidx(x, y);
                    }
                }
                avg /= (m * m) as f64;
                err = err.max((sl[v] - avg).abs());
            }
            errs.push(err);
        }
        println!("max |error| at N = 64, 128, 256: {errs:?}");
        // Second-order convergence: halving p divides the error by about 4.
        assert!(
            errs[1] < errs[0] / 3.0 && errs[2] < errs[1] / 3.0,
            "{errs:?}"
        );
        assert!(errs[2] < 1e-3 * 1e-7 * k, "{errs:?}");
    }

    #[test]
    fn shaneao_geometry_valid_subapertures() {
        // 3.0 m, obstruction 0.8 m, 16x16 sensor: count valid subapertures at threshold 0.5.
        for n in [128, 160] {
            let pupil = Pupil::new(n, 3.0, 0.8 / 3.0, None).unwrap();
            let wfs = ShackHartmann::new(&pupil, 16, 0.5).unwrap();
            println!(
                "ShaneAO-like 16x16 on {n} points, threshold 0.5: {} valid subapertures",
                wfs.n_valid()
            );
            // Symmetric: the geometry is invariant under x -> -x, y -> -y and x <-> y.
            let set: std::collections::HashSet<usize> =
                wfs.valid_subapertures().iter().copied().collect();
            for &j in wfs.valid_subapertures() {
                let (sx, sy) = (j % 16, j / 16);
                assert!(set.contains(&(sy * 16 + (15 - sx))));
                assert!(set.contains(&((15 - sy) * 16 + sx)));
                assert!(set.contains(&(sx * 16 + sy)));
            }
            // Close to the pupil area counted in subaperture areas (threshold 0.5 keeps about as many
            // edge subapertures as it drops).
            let area_in_subaps = pupil.area() / wfs.subaperture_size().powi(2);
            assert!((wfs.n_valid() as f64 - area_in_subaps).abs() < 0.1 * area_in_subaps);
            assert_eq!(wfs.n_slopes(), 2 * wfs.n_valid());
            assert_eq!(wfs.n_sub(), 16);
            assert_eq!(wfs.threshold(), 0.5);
        }
    }

    #[test]
    fn noise_has_the_requested_rms_and_is_seeded() {
        let pupil = Pupil::new(64, 3.0, 0.27, None).unwrap();
        let wfs = ShackHartmann::new(&pupil, 8, 0.5).unwrap();
        let mut all = Vec::new();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let mut s = vec![0.0; wfs.n_slopes()];
            wfs.add_noise(&mut s, 0.05, &mut rng).unwrap();
            all.extend(s);
        }
        let rms = (all.iter().map(|v| v * v).sum::<f64>() / all.len() as f64).sqrt();
        assert!(
            (rms - 0.05).abs() < 0.05 * 0.03,
            "rms {rms} from {} samples",
            all.len()
        );
        let mut a = vec![0.0; wfs.n_slopes()];
        let mut b = vec![0.0; wfs.n_slopes()];
        wfs.add_noise(&mut a, 0.1, &mut ChaCha8Rng::seed_from_u64(3))
            .unwrap();
        wfs.add_noise(&mut b, 0.1, &mut ChaCha8Rng::seed_from_u64(3))
            .unwrap();
        assert_eq!(a, b);
        assert!(
            wfs.add_noise(&mut a, -1.0, &mut rng)
                .unwrap_err()
                .to_string()
                .contains("slope noise rms = -1")
        );
        assert!(wfs.add_noise(&mut [0.0; 3], 0.1, &mut rng).is_err());
    }

    #[test]
    fn bad_parameters_are_errors_naming_them() {
        let pupil = Pupil::new(32, 3.0, 0.27, None).unwrap();
        let e = |n, t| ShackHartmann::new(&pupil, n, t).unwrap_err().to_string();
        assert!(e(17, 0.5).contains("subapertures per side = 17"));
        assert!(e(0, 0.5).contains("subapertures per side = 0"));
        assert!(e(8, 0.0).contains("subaperture threshold = 0"));
        assert!(e(8, 1.5).contains("subaperture threshold = 1.5"));
        // A huge obstruction leaves no fully lit subaperture.
        let ring = Pupil::new(32, 3.0, 0.95, None).unwrap();
        assert!(
            ShackHartmann::new(&ring, 2, 1.0)
                .unwrap_err()
                .to_string()
                .contains("no valid subaperture")
        );
        let wfs = ShackHartmann::new(&pupil, 8, 0.5).unwrap();
        let mut s = vec![0.0; wfs.n_slopes()];
        assert!(wfs.measure(&[0.0; 5], &mut s).is_err());
        assert!(
            wfs.measure(&vec![0.0; pupil.n_valid()], &mut [0.0; 2])
                .is_err()
        );
    }
}
