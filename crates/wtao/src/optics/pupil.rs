//! The telescope pupil sampled on a square grid, and integrals over it as weighted sums.
//!
//! A [`Pupil`] is an N×N grid of sample points spanning the telescope diameter D, so the pixel scale is
//! p = D/N. Point (ix, iy) sits at the centre of its pixel,
//!
//! ```text
//! x = (ix + 1/2) p − D/2,    y = (iy + 1/2) p − D/2,    ix, iy = 0 … N−1,
//! ```
//!
//! so the grid is centred on the optical axis. Grid images are stored row-major with x fastest (flat
//! index iy·N + ix), which is the (y, x) layout of a FITS image. A point is *valid* (illuminated) when
//! D_obs/2 ≤ r ≤ D/2 and it is not under a spider vane.
//!
//! Fields over the pupil (wavefronts, mirror modes, influence functions) are vectors with one value per
//! valid point, in increasing flat grid index. Every pupil integral of the paper (eq. M, eq. C) is a
//! weighted sum over those points with quadrature weights w_k:
//!
//! ```text
//! ∫ f(x) dx ≈ Σ_k w_k f_k,      ⟨f, g⟩ = Σ_k w_k f_k g_k,      rms(f) = sqrt(⟨f, f⟩ / Σ_k w_k).
//! ```
//!
//! The weights are the pixel area p² inside the pupil, corrected near its edges (the lit fraction of
//! each cut pixel) and for the midpoint rule's O(p²) error, so that a smooth field integrates to
//! O(p³): see [`Pupil::weights`]. The points themselves, and the 0/1 [`Pupil::mask`] that optics use
//! for the transmission, are the pixel centres inside the aperture.
//!
//! ```
//! use wtao::optics::pupil::Pupil;
//! let pupil = Pupil::new(64, 3.0, 0.8 / 3.0, None).unwrap();
//! let ones = vec![1.0; pupil.n_valid()];
//! assert!((pupil.integrate(&ones).unwrap() - pupil.area()).abs() < 1e-12);
//! ```

use crate::config::Check;
use crate::{Error, Result};

/// Largest grid size accepted (points per side): 8192² points is already 0.5 GiB per f64 image.
pub const MAX_GRID: usize = 8192;

/// Spider vanes that hold the secondary mirror: `count` straight vanes of `width` metres running
/// radially outwards from the optical axis, the first at `angle` radians from the +x axis (towards +y),
/// the others equally spaced by 2π/count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spiders {
    /// Number of vanes (at least 1).
    pub count: usize,
    /// Full width of each vane in metres, as projected on the pupil.
    pub width: f64,
    /// Angle of the first vane in radians, counter-clockwise from +x.
    pub angle: f64,
}

/// A sampled annular pupil with optional spiders; see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct Pupil {
    n: usize,
    diameter: f64,
    obstruction: f64,
    spiders: Option<Spiders>,
    /// Flat grid index (iy·N + ix) of each valid point, increasing.
    valid: Vec<usize>,
    /// For each grid cell, the index of its valid point or `usize::MAX`.
    grid_to_valid: Vec<usize>,
    positions: Vec<[f64; 2]>,
    weights: Vec<f64>,
    /// Σ w_k, kept (the statistics of every frame divide by it).
    area: f64,
}

impl Pupil {
    /// Samples a pupil of `diameter` metres on an `n`×`n` grid.
    ///
    /// `obstruction` is the central obstruction as a ratio of diameters D_obs/D, in [0, 1); `spiders` adds
    /// vanes (or `None`). Errors name the offending parameter: `n` in [2, [`MAX_GRID`]], a finite positive
    /// diameter, a spider width in [0, D) and a finite angle, and at least one illuminated point.
    pub fn new(
        n: usize,
        diameter: f64,
        obstruction: f64,
        spiders: Option<Spiders>,
    ) -> Result<Pupil> {
        if !(2..=MAX_GRID).contains(&n) {
            return Err(Error::invalid(
                "pupil grid size",
                n,
                format!("must be in [2, {MAX_GRID}]"),
            ));
        }
        if !(diameter.is_finite() && diameter > 0.0) {
            return Err(Error::invalid(
                "pupil diameter",
                diameter,
                "must be finite and > 0 metres",
            ));
        }
        if !(0.0..1.0).contains(&obstruction) {
            return Err(Error::invalid(
                "pupil obstruction",
                obstruction,
                "must be a diameter ratio in [0, 1)",
            ));
        }
        if let Some(s) = spiders {
            if s.count == 0 {
                return Err(Error::invalid(
                    "spider count",
                    0,
                    "must be >= 1 (or give no spiders)",
                ));
            }
            if !(s.width.is_finite() && (0.0..diameter).contains(&s.width)) {
                return Err(Error::invalid(
                    "spider width",
                    s.width,
                    format!("must be in [0, {diameter}) metres (the pupil diameter)"),
                ));
            }
            if !s.angle.is_finite() {
                return Err(Error::invalid(
                    "spider angle",
                    s.angle,
                    "must be finite (radians)",
                ));
            }
        }

        let p = diameter / n as f64;
        let r_out = diameter / 2.0;
        let r_in = obstruction * diameter / 2.0;
        let vanes: Vec<(f64, f64)> = match spiders {
            Some(s) => (0..s.count)
                .map(|k| {
                    let t = s.angle + std::f64::consts::TAU * k as f64 / s.count as f64;
                    (t.cos(), t.sin())
                })
                .collect(),
            None => Vec::new(),
        };
        let half_width = spiders.map_or(0.0, |s| s.width / 2.0);

        let lit = |x: f64, y: f64| {
            let r = x.hypot(y);
            (r_in..=r_out).contains(&r)
                && !vanes.iter().any(|&(c, s)| {
                    let along = x * c + y * s;
                    let across = -x * s + y * c;
                    along > 0.0 && across.abs() < half_width
                })
        };
        // A pixel farther than its half-diagonal from every edge is wholly lit or wholly dark.
        let reach = p / std::f64::consts::SQRT_2;
        let may_be_cut = |x: f64, y: f64| {
            let r = x.hypot(y);
            (r - r_out).abs() <= reach
                || (r_in > 0.0 && (r - r_in).abs() <= reach)
                || vanes.iter().any(|&(c, s)| {
                    let along = x * c + y * s;
                    let across = -x * s + y * c;
                    let side = along >= -reach && (across.abs() - half_width).abs() <= reach;
                    let end = along.abs() <= reach && across.abs() <= half_width + reach;
                    side || end
                })
        };

        let mut valid = Vec::new();
        let mut grid_to_valid = vec![usize::MAX; n * n];
        let mut positions = Vec::new();
        for iy in 0..n {
            let y = (iy as f64 + 0.5) * p - r_out;
            for ix in 0..n {
                let x = (ix as f64 + 0.5) * p - r_out;
                if !lit(x, y) {
                    continue;
                }
                grid_to_valid[iy * n + ix] = valid.len();
                valid.push(iy * n + ix);
                positions.push([x, y]);
            }
        }
        if valid.is_empty() {
            return Err(Error::invalid(
                "pupil",
                format!("n = {n}, obstruction = {obstruction}"),
                "no grid point is illuminated; use a finer grid or a smaller obstruction",
            ));
        }
        let weights = quadrature_weights(n, p, &grid_to_valid, valid.len(), lit, may_be_cut);
        Ok(Pupil {
            n,
            diameter,
            obstruction,
            spiders,
            valid,
            grid_to_valid,
            positions,
            area: weights.iter().sum(),
            weights,
        })
    }

    /// Points per side of the grid (N).
    pub fn grid_size(&self) -> usize {
        self.n
    }

    /// Pixel scale p = D/N in metres.
    pub fn pixel_scale(&self) -> f64 {
        self.diameter / self.n as f64
    }

    /// Telescope diameter D in metres (the side of the grid).
    pub fn diameter(&self) -> f64 {
        self.diameter
    }

    /// Central obstruction as a diameter ratio D_obs/D.
    pub fn obstruction(&self) -> f64 {
        self.obstruction
    }

    /// The spider vanes, if any.
    pub fn spiders(&self) -> Option<Spiders> {
        self.spiders
    }

    /// Number of valid (illuminated) points: the length of every field vector.
    pub fn n_valid(&self) -> usize {
        self.valid.len()
    }

    /// Flat grid index iy·N + ix of each valid point, in increasing order.
    pub fn valid_indices(&self) -> &[usize] {
        &self.valid
    }

    /// (x, y) in metres of each valid point.
    pub fn positions(&self) -> &[[f64; 2]] {
        &self.positions
    }

    /// Quadrature weight of each valid point (m²), so that ∫ f ≈ Σ w_k f_k.
    ///
    /// Inside the pupil a weight is the pixel area p². Within a pixel or two of an edge (rim, central
    /// obstruction, spiders) it carries the lit part of the cut pixels and the midpoint rule's
    /// correction −(p²/24)∫∇²f, folded onto the lit samples; the weights sum to the lit area and are
    /// never negative (on a grid too coarse for its edges, they are the lit fractions). On a
    /// 128-pixel disk the first 21 Zernikes are orthonormal under them to 7.0e-4.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Index into the field vector of grid point (ix, iy), or `None` if it is outside the grid or dark.
    pub fn point_at(&self, ix: usize, iy: usize) -> Option<usize> {
        if ix >= self.n || iy >= self.n {
            return None;
        }
        let k = self.grid_to_valid[iy * self.n + ix];
        (k != usize::MAX).then_some(k)
    }

    /// The illumination mask on the full grid (row-major, x fastest): `true` where a point is valid.
    pub fn mask(&self) -> Vec<bool> {
        self.grid_to_valid
            .iter()
            .map(|&k| k != usize::MAX)
            .collect()
    }

    /// Illuminated area Σ w_k in m² (π(D² − D_obs²)/4 less the spiders, to within sampling error).
    pub fn area(&self) -> f64 {
        self.area
    }

    /// ∫ f over the pupil for a field given on the valid points.
    pub fn integrate(&self, f: &[f64]) -> Result<f64> {
        self.check_field("field", f)?;
        Ok(weighted_sum(&self.weights, f, f, |a, _| a))
    }

    /// The pupil inner product ⟨f, g⟩ = ∫ f g.
    pub fn inner(&self, f: &[f64], g: &[f64]) -> Result<f64> {
        self.check_field("first field", f)?;
        self.check_field("second field", g)?;
        Ok(weighted_sum(&self.weights, f, g, |a, b| a * b))
    }

    /// The area-weighted mean (piston) of a field, ∫ f / ∫ 1.
    pub fn mean(&self, f: &[f64]) -> Result<f64> {
        Ok(self.integrate(f)? / self.area())
    }

    /// RMS about zero, sqrt(∫ f² / ∫ 1): piston included. See [`Pupil::rms_piston_removed`].
    pub fn rms(&self, f: &[f64]) -> Result<f64> {
        Ok((self.inner(f, f)? / self.area()).sqrt())
    }

    /// RMS about the mean, sqrt(∫ (f − f̄)² / ∫ 1): the usual "wavefront error" of a residual.
    pub fn rms_piston_removed(&self, f: &[f64]) -> Result<f64> {
        let m = self.mean(f)?;
        let ss = weighted_sum(&self.weights, f, f, |v, _| (v - m) * (v - m));
        Ok((ss / self.area()).sqrt())
    }

    /// How many petals [`Pupil::petals`] gives: the number of spider vanes if there are two or
    /// more, else 0.
    pub fn petal_count(&self) -> usize {
        match self.spiders {
            Some(s) if s.count >= 2 => s.count,
            _ => 0,
        }
    }

    /// The petals: one 0/1 field per segment of the pupil between consecutive spider vanes
    /// (segment k lies between vane k and vane k + 1, counter-clockwise), or none with fewer
    /// than two vanes (the pupil is then in one piece). A petal's piston, a step at the vanes,
    /// is all but invisible to a Shack-Hartmann sensor whose subapertures the vanes cut.
    pub fn petals(&self) -> Vec<Vec<f64>> {
        let Some(s) = self.spiders.filter(|s| s.count == self.petal_count()) else {
            return Vec::new();
        };
        let sector = std::f64::consts::TAU / s.count as f64;
        let mut petals = vec![vec![0.0; self.n_valid()]; s.count];
        for (k, &[x, y]) in self.positions.iter().enumerate() {
            let t = (y.atan2(x) - s.angle).rem_euclid(std::f64::consts::TAU);
            petals[((t / sector) as usize).min(s.count - 1)][k] = 1.0;
        }
        petals
    }

    /// Scatters a field on the valid points into a full N×N image (row-major, x fastest), writing `fill`
    /// at dark points.
    pub fn to_grid(&self, f: &[f64], fill: f64) -> Result<Vec<f64>> {
        self.check_field("field", f)?;
        let mut grid = vec![fill; self.n * self.n];
        for (&g, &v) in self.valid.iter().zip(f) {
            grid[g] = v;
        }
        Ok(grid)
    }

    /// Gathers the valid points of a full N×N image (row-major, x fastest) into a field vector.
    pub fn from_grid(&self, grid: &[f64]) -> Result<Vec<f64>> {
        if grid.len() != self.n * self.n {
            return Err(Error::shape(
                "pupil image",
                format!("{0}x{0} = {1} values", self.n, self.n * self.n),
                grid.len(),
            ));
        }
        Ok(self.valid.iter().map(|&g| grid[g]).collect())
    }

    fn check_field(&self, what: &str, f: &[f64]) -> Result<()> {
        if f.len() == self.valid.len() {
            Ok(())
        } else {
            Err(Error::shape(
                format!("{what} on the pupil"),
                format!("{} values (one per valid point)", self.valid.len()),
                f.len(),
            ))
        }
    }
}

/// Sub-samples per side used to measure how much of a pixel cut by an edge is lit.
const EDGE_SUBSAMPLES: usize = 32;

/// A corrected weight below this fraction of p² makes [`quadrature_weights`] fall back to the lit
/// fractions (the corrections assume edges a few pixels apart).
const MIN_WEIGHT: f64 = 0.05;

/// Quadrature weights (m²) of the valid points: a pixel-centre rule with its O(p²) error cancelled.
///
/// The plain rule ∫ f ≈ p² Σ f_k errs by −(p²/24)∫∇²f inside the pupil (the midpoint rule) and, on
/// pixels an edge cuts, by the first moment m_k of the lit part about the centre. Both corrections are
/// linear in the samples, so they fold into the weights: with φ the lit fraction of each pixel,
///
/// ```text
/// w = p² (φ + Δφ/24 − ∇·m),      Δ, ∇ the 5-point Laplacian and central difference (adjoints),
/// ```
///
/// which reaches one pixel beyond the lit samples. Those outer weights are moved onto the two nearest
/// lit samples along a grid axis by linear extrapolation (f₀ ≈ 2f₁ − f₂), so every weight sits on a
/// valid point. On a 128-pixel disk this takes the first 21 Zernikes' Gram matrix from 9.2e-3 (a 0/1
/// mask) or 3.7e-3 (lit fractions alone) to 7.0e-4 from the identity. Should a corrected weight come
/// out below [`MIN_WEIGHT`] p² (edges a pixel or two apart), the lit fractions are used instead.
/// Σ_k w_k h(f_k, g_k) in eight partial sums, so that it vectorises (a plain iterator sum keeps
/// the strict order: one add per add latency, a quarter of the frame's pupil statistics). The
/// lengths are the caller's to check.
#[inline]
fn weighted_sum(w: &[f64], f: &[f64], g: &[f64], h: impl Fn(f64, f64) -> f64) -> f64 {
    const L: usize = 8;
    let n = w.len().min(f.len()).min(g.len());
    let (w, f, g) = (&w[..n], &f[..n], &g[..n]);
    let mut acc = [0.0; L];
    for ((w, f), g) in w
        .chunks_exact(L)
        .zip(f.chunks_exact(L))
        .zip(g.chunks_exact(L))
    {
        for i in 0..L {
            acc[i] += w[i] * h(f[i], g[i]);
        }
    }
    let tail = n - n % L;
    let rest: f64 = (tail..n).map(|k| w[k] * h(f[k], g[k])).sum();
    acc.iter().sum::<f64>() + rest
}

fn quadrature_weights(
    n: usize,
    p: f64,
    grid_to_valid: &[usize],
    n_valid: usize,
    lit: impl Fn(f64, f64) -> bool,
    may_be_cut: impl Fn(f64, f64) -> bool,
) -> Vec<f64> {
    // A padded grid: two cells each side so that the stencils never leave it.
    const PAD: usize = 2;
    let m = n + 2 * PAD;
    let centre = |i: usize| (i as f64 - PAD as f64 + 0.5) * p - n as f64 * p / 2.0;
    let mut phi = vec![0.0; m * m];
    let mut mx = vec![0.0; m * m];
    let mut my = vec![0.0; m * m];
    let s = EDGE_SUBSAMPLES;
    for iy in 0..m {
        let y = centre(iy);
        for ix in 0..m {
            let x = centre(ix);
            let k = iy * m + ix;
            if !may_be_cut(x, y) {
                phi[k] = f64::from(u8::from(lit(x, y)));
                continue;
            }
            let (mut count, mut sx, mut sy) = (0usize, 0.0, 0.0);
            for a in 0..s {
                let dy = (a as f64 + 0.5) / s as f64 - 0.5;
                for b in 0..s {
                    let dx = (b as f64 + 0.5) / s as f64 - 0.5;
                    if lit(x + dx * p, y + dy * p) {
                        count += 1;
                        sx += dx;
                        sy += dy;
                    }
                }
            }
            let total = (s * s) as f64;
            phi[k] = count as f64 / total;
            mx[k] = sx / total;
            my[k] = sy / total;
        }
    }
    // w/p² on the padded grid; the border cells of the padding stay 0 and never reach the pupil.
    let mut w = vec![0.0; m * m];
    for iy in 1..m - 1 {
        for ix in 1..m - 1 {
            let k = iy * m + ix;
            let laplacian = phi[k - 1] + phi[k + 1] + phi[k - m] + phi[k + m] - 4.0 * phi[k];
            let divergence = (mx[k - 1] - mx[k + 1] + my[k - m] - my[k + m]) / 2.0;
            w[k] = phi[k] + laplacian / 24.0 + divergence;
        }
    }
    let valid_at = |ix: isize, iy: isize| -> Option<usize> {
        let (gx, gy) = (ix - PAD as isize, iy - PAD as isize);
        if gx < 0 || gy < 0 || gx >= n as isize || gy >= n as isize {
            return None;
        }
        let v = grid_to_valid[gy as usize * n + gx as usize];
        (v != usize::MAX).then_some(v)
    };
    // Moves each dark cell's weight onto lit samples: by linear extrapolation from two lit
    // samples along each axis that has them (`extrapolate`), else shared among its lit neighbours.
    let fold = |w: &[f64], extrapolate: bool| -> Vec<f64> {
        let mut weights = vec![0.0; n_valid];
        for iy in 0..m as isize {
            for ix in 0..m as isize {
                let wk = w[iy as usize * m + ix as usize];
                if wk == 0.0 {
                    continue;
                }
                if let Some(v) = valid_at(ix, iy) {
                    weights[v] += wk;
                    continue;
                }
                let axes: Vec<(usize, usize)> = [(1, 0), (-1, 0), (0, 1), (0, -1)]
                    .iter()
                    .filter(|_| extrapolate)
                    .filter_map(|&(dx, dy)| {
                        Some((
                            valid_at(ix + dx, iy + dy)?,
                            valid_at(ix + 2 * dx, iy + 2 * dy)?,
                        ))
                    })
                    .collect();
                if !axes.is_empty() {
                    let share = wk / axes.len() as f64;
                    for (near, far) in axes {
                        weights[near] += 2.0 * share;
                        weights[far] -= share;
                    }
                    continue;
                }
                let neighbours: Vec<usize> = (-1..=1)
                    .flat_map(|dy| (-1..=1).map(move |dx| (dx, dy)))
                    .filter_map(|(dx, dy)| valid_at(ix + dx, iy + dy))
                    .collect();
                for &v in &neighbours {
                    weights[v] += wk / neighbours.len() as f64;
                }
            }
        }
        weights
    };
    let mut weights = fold(&w, true);
    // On a grid too coarse for its edges (a few pixels across a vane or the pupil) the
    // corrections can make a weight small or negative: fall back to the lit fractions, each dark
    // cell's shared among its lit neighbours, which are positive and keep the lit area.
    if weights.iter().any(|&x| x < MIN_WEIGHT) {
        weights = fold(&phi, false);
    }
    weights.iter_mut().for_each(|x| *x *= p * p);
    weights
}

// ---------------------------------------------------------------------------------------------
// Configuration: `[telescope]` and `[pupil]`
// ---------------------------------------------------------------------------------------------

/// `[telescope]`: the aperture.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TelescopeConfig {
    /// Primary mirror diameter D, m. Required, > 0.
    pub diameter_m: f64,
    /// Central obstruction diameter, m; 0 for none. Default 0; must be < `diameter_m`.
    #[serde(default)]
    pub obstruction_m: f64,
    /// Spider vanes holding the secondary. Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spiders: Option<SpiderConfig>,
}

/// `[telescope.spiders]`: straight vanes through the centre.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpiderConfig {
    /// Number of vanes, evenly spaced in angle (1 to 16).
    pub count: u32,
    /// Width of each vane, m (> 0, less than the diameter).
    pub width_m: f64,
    /// Angle of the first vane from the +x axis, degrees. Default 0.
    #[serde(default)]
    pub angle_deg: f64,
}

/// `[pupil]`: the square grid of N × N points over the aperture on which all pupil integrals are sums.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PupilConfig {
    /// Points across the diameter D (8 to 2048; at least 2 per subaperture).
    pub grid: usize,
}

impl TelescopeConfig {
    /// Checks `[telescope]` (and its spiders) on its own.
    pub(crate) fn validate(&self, v: &Check) -> Result<()> {
        v.positive("telescope.diameter_m", self.diameter_m)?;
        v.at_least("telescope.obstruction_m", self.obstruction_m, 0.0)?;
        if self.obstruction_m >= self.diameter_m {
            return Err(v.err(
                "telescope.obstruction_m",
                self.obstruction_m,
                format!(
                    "must be smaller than telescope.diameter_m = {} m",
                    self.diameter_m
                ),
            ));
        }
        if let Some(s) = &self.spiders {
            v.int_range("telescope.spiders.count", s.count as usize, 1, 16)?;
            v.positive("telescope.spiders.width_m", s.width_m)?;
            if s.width_m >= self.diameter_m {
                return Err(v.err(
                    "telescope.spiders.width_m",
                    s.width_m,
                    format!(
                        "must be smaller than telescope.diameter_m = {} m",
                        self.diameter_m
                    ),
                ));
            }
            v.finite("telescope.spiders.angle_deg", s.angle_deg)?;
        }
        Ok(())
    }
}

impl PupilConfig {
    /// Checks `[pupil]` on its own (the sensor checks the points per subaperture).
    pub(crate) fn validate(&self, v: &Check) -> Result<()> {
        v.int_range("pupil.grid", self.grid, 8, 2048)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Area of a band of half-width p/√2 around a circle of radius r: every pixel whose centre-sampled
    /// membership differs from its true covered area lies inside it, so it bounds the sampling error.
    fn band(r: f64, p: f64) -> f64 {
        2.0 * PI * r * 2.0 * p / 2f64.sqrt()
    }

    #[test]
    fn grid_is_centred_with_pixel_centre_points() {
        let pupil = Pupil::new(8, 2.0, 0.0, None).unwrap();
        assert_eq!(pupil.grid_size(), 8);
        assert!((pupil.pixel_scale() - 0.25).abs() < 1e-15);
        let xs: Vec<f64> = pupil.positions().iter().map(|p| p[0]).collect();
        let mean_x = xs.iter().sum::<f64>() / xs.len() as f64;
        assert!(mean_x.abs() < 1e-15);
        // The corner pixel centre (±0.875, ±0.875) lies outside r = 1, the edge-middle one inside.
        assert_eq!(pupil.point_at(0, 0), None);
        let k = pupil.point_at(0, 3).unwrap();
        assert_eq!(pupil.positions()[k], [-0.875, -0.125]);
        assert_eq!(pupil.valid_indices()[k], 3 * 8);
    }

    #[test]
    fn annulus_area_matches_within_sampling_error() {
        for &(n, d, eps) in &[
            (128, 3.0, 0.8 / 3.0),
            (160, 3.0, 0.8 / 3.0),
            (240, 39.0, 0.28),
            (64, 1.0, 0.0),
        ] {
            let pupil = Pupil::new(n, d, eps, None).unwrap();
            let p = pupil.pixel_scale();
            let exact = PI * (d * d - (eps * d).powi(2)) / 4.0;
            let bound = band(d / 2.0, p) + band(eps * d / 2.0, p);
            let err = (pupil.area() - exact).abs();
            assert!(
                err < bound,
                "n={n}: area {} vs {exact}, err {err} > {bound}",
                pupil.area()
            );
            // The corrected weights do far better than the worst-case band of a 0/1 mask.
            assert!(
                err / exact < 5e-4,
                "n={n}: relative area error {}",
                err / exact
            );
        }
    }

    #[test]
    fn weights_are_positive_and_plain_inside() {
        let s = Spiders {
            count: 4,
            width: 0.1,
            angle: 0.3,
        };
        for pupil in [
            Pupil::new(64, 3.0, 0.8 / 3.0, None).unwrap(),
            Pupil::new(101, 3.0, 0.3, Some(s)).unwrap(),
            Pupil::new(240, 39.0, 0.28, Some(s)).unwrap(),
        ] {
            let p2 = pupil.pixel_scale().powi(2);
            let (lo, hi) = pupil
                .weights()
                .iter()
                .fold((f64::MAX, 0.0f64), |(lo, hi), &w| (lo.min(w), hi.max(w)));
            assert!(
                lo > 0.25 * p2 && hi < 2.5 * p2,
                "weights in [{lo}, {hi}] p² = {p2}"
            );
            // Three pixels from every edge a weight is the plain pixel area.
            let k = pupil
                .point_at(pupil.grid_size() / 2, pupil.grid_size() * 3 / 4)
                .unwrap();
            assert_eq!(pupil.weights()[k], p2);
        }
    }

    #[test]
    fn coarse_grids_and_odd_pupils_keep_positive_weights() {
        // Where edges are a pixel or two apart the corrections fall back to lit fractions,
        // which are never negative.
        for n in [2usize, 3, 4, 5, 8, 16, 33, 64] {
            for eps in [0.0, 0.3, 0.6, 0.9, 0.97] {
                for sp in [None, Some((3, 0.02)), Some((4, 0.1)), Some((6, 0.3))] {
                    let s = sp.map(|(count, width)| Spiders {
                        count,
                        width,
                        angle: 0.2,
                    });
                    let Ok(pupil) = Pupil::new(n, 1.0, eps, s) else {
                        continue;
                    };
                    // Zero only for a lit centre whose whole pixel lies under vanes that meet there.
                    let lo = pupil.weights().iter().fold(f64::MAX, |a, &b| a.min(b));
                    assert!(lo >= 0.0, "n={n} eps={eps} {sp:?}: {lo}");
                    assert!(pupil.area() > 0.0);
                }
            }
        }
    }

    #[test]
    fn petals_split_the_pupil_between_the_vanes() {
        let s = Spiders {
            count: 4,
            width: 0.1,
            angle: 0.3,
        };
        let pupil = Pupil::new(101, 3.0, 0.3, Some(s)).unwrap();
        let petals = pupil.petals();
        assert_eq!((petals.len(), pupil.petal_count()), (4, 4));
        // Every lit point is in exactly one petal, and the petals have equal areas.
        for k in 0..pupil.n_valid() {
            assert_eq!(petals.iter().map(|p| p[k]).sum::<f64>(), 1.0);
        }
        let areas: Vec<f64> = petals.iter().map(|p| pupil.integrate(p).unwrap()).collect();
        for a in &areas {
            assert!(
                (a / pupil.area() - 0.25).abs() < 5e-3,
                "petal areas {areas:?}"
            );
        }
        // A point just counter-clockwise of the first vane is in petal 0, past the second in 1.
        let at = |t: f64| {
            let (x, y) = (1.0 * t.cos(), 1.0 * t.sin());
            let p = 3.0 / 101.0;
            pupil
                .point_at(((x + 1.5) / p) as usize, ((y + 1.5) / p) as usize)
                .unwrap()
        };
        assert_eq!(petals[0][at(0.3 + 0.3)], 1.0);
        assert_eq!(petals[1][at(0.3 + PI / 2.0 + 0.3)], 1.0);
        assert!(Pupil::new(64, 3.0, 0.3, None).unwrap().petals().is_empty());
    }

    #[test]
    fn spiders_remove_their_area() {
        let (d, eps, w) = (8.0, 0.25, 0.1);
        let plain = Pupil::new(400, d, eps, None).unwrap();
        let s = Spiders {
            count: 4,
            width: w,
            angle: 0.3,
        };
        let spidered = Pupil::new(400, d, eps, Some(s)).unwrap();
        let removed = plain.area() - spidered.area();
        let expected = 4.0 * w * (d / 2.0 - eps * d / 2.0);
        // Four vanes, two edges each, a band of ±p/√2 along each edge.
        let bound = 4.0 * 2.0 * (d / 2.0) * 2.0 * plain.pixel_scale() / 2f64.sqrt();
        assert!(
            (removed - expected).abs() < bound,
            "removed {removed}, expected {expected}"
        );
        assert!((removed - expected).abs() / expected < 0.1);
        // A point on the first vane is dark, the same radius between vanes is lit.
        let n = 400;
        let p = d / n as f64;
        let at = |x: f64, y: f64| {
            let ix = ((x + d / 2.0) / p).floor() as usize;
            let iy = ((y + d / 2.0) / p).floor() as usize;
            spidered.point_at(ix, iy)
        };
        assert!(at(3.0 * 0.3f64.cos(), 3.0 * 0.3f64.sin()).is_none());
        let t = 0.3 + PI / 4.0;
        assert!(at(3.0 * t.cos(), 3.0 * t.sin()).is_some());
        assert_eq!(spidered.spiders(), Some(s));
    }

    #[test]
    fn integrals_match_analytic_values() {
        let (d, eps) = (2.0, 0.3);
        let pupil = Pupil::new(256, d, eps, None).unwrap();
        let (ro, ri) = (d / 2.0, eps * d / 2.0);
        let x: Vec<f64> = pupil.positions().iter().map(|p| p[0]).collect();
        let y: Vec<f64> = pupil.positions().iter().map(|p| p[1]).collect();
        // ∫ x² over an annulus = π (R⁴ − r⁴) / 4.
        let exact = PI * (ro.powi(4) - ri.powi(4)) / 4.0;
        let got = pupil.inner(&x, &x).unwrap();
        assert!((got - exact).abs() / exact < 2e-4, "{got} vs {exact}");
        // x and y are orthogonal by symmetry of the grid.
        assert!(pupil.inner(&x, &y).unwrap().abs() < 1e-12);
        // Tilt RMS over the annulus: sqrt((R² + r²)/4); its mean is 0.
        let rms_exact = ((ro * ro + ri * ri) / 4.0).sqrt();
        assert!((pupil.rms(&x).unwrap() - rms_exact).abs() / rms_exact < 3e-3);
        assert!(pupil.mean(&x).unwrap().abs() < 1e-12);
        // Piston is removed by rms_piston_removed only.
        let shifted: Vec<f64> = x.iter().map(|v| v + 5.0).collect();
        assert!(
            (pupil.rms_piston_removed(&shifted).unwrap() - pupil.rms(&x).unwrap()).abs() < 1e-12
        );
        assert!(pupil.rms(&shifted).unwrap() > 5.0);
    }

    #[test]
    fn grid_round_trip_is_identity() {
        let pupil = Pupil::new(
            32,
            1.0,
            0.2,
            Some(Spiders {
                count: 3,
                width: 0.05,
                angle: 0.0,
            }),
        )
        .unwrap();
        let f: Vec<f64> = (0..pupil.n_valid()).map(|k| k as f64 * 0.5 - 3.0).collect();
        let grid = pupil.to_grid(&f, f64::NAN).unwrap();
        assert_eq!(grid.len(), 32 * 32);
        let mask = pupil.mask();
        assert_eq!(mask.iter().filter(|&&m| m).count(), pupil.n_valid());
        for (g, m) in grid.iter().zip(&mask) {
            assert_eq!(g.is_nan(), !m);
        }
        assert_eq!(pupil.from_grid(&grid).unwrap(), f);
    }

    #[test]
    fn bad_input_is_an_error_naming_the_parameter() {
        let msg = |r: Result<Pupil>| r.unwrap_err().to_string();
        assert!(msg(Pupil::new(1, 3.0, 0.2, None)).contains("pupil grid size = 1"));
        assert!(msg(Pupil::new(64, -3.0, 0.2, None)).contains("pupil diameter = -3"));
        assert!(msg(Pupil::new(64, f64::NAN, 0.2, None)).contains("pupil diameter = NaN"));
        assert!(msg(Pupil::new(64, 3.0, 1.0, None)).contains("pupil obstruction = 1"));
        let s = Spiders {
            count: 4,
            width: 5.0,
            angle: 0.0,
        };
        assert!(msg(Pupil::new(64, 3.0, 0.2, Some(s))).contains("spider width = 5"));
        let s = Spiders {
            count: 0,
            width: 0.1,
            angle: 0.0,
        };
        assert!(msg(Pupil::new(64, 3.0, 0.2, Some(s))).contains("spider count"));
        let pupil = Pupil::new(16, 1.0, 0.0, None).unwrap();
        let e = pupil.integrate(&[1.0, 2.0]).unwrap_err().to_string();
        assert!(e.contains("shape mismatch") && e.contains("found 2"), "{e}");
        assert!(pupil.from_grid(&[0.0; 10]).is_err());
        // A 2x2 grid with a large obstruction has no lit point.
        assert!(msg(Pupil::new(2, 1.0, 0.99, None)).contains("no grid point"));
    }
}
