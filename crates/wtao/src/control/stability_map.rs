//! Stability maps: the controllable spectral radius of the loop over a grid of two of its
//! parameters, turning the paper's "robust to a wide range of α, γ and g" into a picture.
//!
//! Each grid point is the worse of the shared mode and the isolated tweeter mode (with their
//! delay states): the loop is stable where that radius is below 1.

use rayon::prelude::*;

use crate::control::ranges::{ALPHA, BETA, GAIN, LEAK, MAX_DELAY, check_delay};

use crate::control::stability::{LoopParams, StateSpace};
use crate::{Error, Result};

/// A loop parameter that a map can sweep.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Param {
    /// Feedback gain g (the tweeter's; the woofer's too unless it was set apart).
    Gain,
    /// Woofer feedback gain g_w.
    GainWoofer,
    /// Integrator leak γ (the tweeter's; the woofer's too unless it was set apart).
    Gamma,
    /// Woofer integrator leak γ_w.
    GammaWoofer,
    /// Crossover low-pass pole α.
    Alpha,
    /// Woofer lag β.
    Beta,
    /// Extra delay d in frames (integer).
    Delay,
}

impl Param {
    /// The names accepted on the command line.
    pub const NAMES: &'static str = "gain, gain-woofer, gamma, gamma-woofer, alpha, beta, delay";

    /// Parses a parameter name.
    pub fn from_name(name: &str) -> Option<Param> {
        Some(match name {
            "gain" | "g" => Param::Gain,
            "gain-woofer" => Param::GainWoofer,
            "gamma" => Param::Gamma,
            "gamma-woofer" => Param::GammaWoofer,
            "alpha" => Param::Alpha,
            "beta" => Param::Beta,
            "delay" | "d" => Param::Delay,
            _ => return None,
        })
    }

    /// The parameter's name.
    pub fn name(&self) -> &'static str {
        match self {
            Param::Gain => "gain",
            Param::GainWoofer => "gain-woofer",
            Param::Gamma => "gamma",
            Param::GammaWoofer => "gamma-woofer",
            Param::Alpha => "alpha",
            Param::Beta => "beta",
            Param::Delay => "delay",
        }
    }

    /// Returns `base` with this parameter set to `value`. Setting `gain` (or `gamma`) also sets the
    /// woofer's when `base` runs the paper's law with equal tweeter and woofer values.
    pub fn apply(&self, base: &LoopParams, value: f64) -> LoopParams {
        let mut p = *base;
        let g = &mut p.gains;
        match self {
            Param::Gain => {
                if base.gains.gain_woofer == base.gains.gain_tweeter {
                    g.gain_woofer = value;
                }
                g.gain_tweeter = value;
            }
            Param::GainWoofer => g.gain_woofer = value,
            Param::Gamma => {
                if base.gains.gamma_woofer == base.gains.gamma_tweeter {
                    g.gamma_woofer = value;
                }
                g.gamma_tweeter = value;
            }
            Param::GammaWoofer => g.gamma_woofer = value,
            Param::Alpha => g.alpha = value,
            Param::Beta => p.beta = value,
            Param::Delay => p.delay = value.round() as usize,
        }
        p
    }

    fn check(&self, flag: &str, value: f64) -> Result<()> {
        let name = format!("{flag} {}", self.name());
        match self {
            Param::Gain | Param::GainWoofer => GAIN.check(&name, value).map(drop),
            Param::Gamma | Param::GammaWoofer => LEAK.check(&name, value).map(drop),
            Param::Alpha => ALPHA.check(&name, value).map(drop),
            Param::Beta => BETA.check(&name, value).map(drop),
            Param::Delay => {
                if !(value.is_finite() && value >= 0.0) {
                    return Err(Error::invalid(
                        &name,
                        value,
                        format!("must be an integer in [0, {MAX_DELAY}]"),
                    ));
                }
                check_delay(&name, value as usize)?;
                if value.fract() != 0.0 {
                    return Err(Error::invalid(
                        name,
                        value,
                        "must be a whole number of frames",
                    ));
                }
                Ok(())
            }
        }
    }
}

/// The most points along one axis of a map.
pub const MAX_AXIS_POINTS: usize = 2000;

/// The most points of a map (an eigenproblem each: about a minute on two cores).
pub const MAX_GRID_POINTS: usize = 1_000_000;

/// One axis of a map: `n` evenly spaced values of `param` from `min` to `max`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Axis {
    /// The swept parameter.
    pub param: Param,
    /// First value.
    pub min: f64,
    /// Last value.
    pub max: f64,
    /// Number of values, at least 2.
    pub n: usize,
}

impl Axis {
    /// Parses `NAME:MIN:MAX:N` as given to the command-line flag `flag` (named in errors).
    pub fn parse(flag: &str, text: &str) -> Result<Axis> {
        let parts: Vec<&str> = text.split(':').collect();
        let form = format!("must be NAME:MIN:MAX:N with NAME one of {}", Param::NAMES);
        let [name, min, max, n] = parts[..] else {
            return Err(Error::invalid(flag, text, form));
        };
        let param =
            Param::from_name(name).ok_or_else(|| Error::invalid(flag, text, form.clone()))?;
        let num = |s: &str, what: &str| -> Result<f64> {
            s.parse::<f64>()
                .map_err(|_| Error::invalid(flag, text, format!("{what} `{s}` is not a number")))
        };
        let (min, max) = (num(min, "MIN")?, num(max, "MAX")?);
        let n: usize = n.parse().map_err(|_| {
            Error::invalid(flag, text, format!("N `{n}` must be a whole number >= 2"))
        })?;
        let axis = Axis { param, min, max, n };
        axis.validate(flag)?;
        Ok(axis)
    }

    /// Checks the range and the count; errors name `flag`.
    pub fn validate(&self, flag: &str) -> Result<()> {
        if !(2..=MAX_AXIS_POINTS).contains(&self.n) {
            return Err(Error::invalid(
                format!("{flag} N"),
                self.n,
                format!("must be from 2 to {MAX_AXIS_POINTS}"),
            ));
        }
        self.param.check(flag, self.min)?;
        self.param.check(flag, self.max)?;
        if self.max <= self.min {
            return Err(Error::invalid(
                format!("{flag} MAX"),
                self.max,
                format!("must be greater than MIN = {}", self.min),
            ));
        }
        if self.param == Param::Delay && (self.max - self.min) as usize + 1 < self.n {
            return Err(Error::invalid(
                format!("{flag} N"),
                self.n,
                format!(
                    "at most {} whole delays lie in [{}, {}]",
                    (self.max - self.min) as usize + 1,
                    self.min,
                    self.max
                ),
            ));
        }
        Ok(())
    }

    /// The i-th value (delays rounded to whole frames).
    pub fn value(&self, i: usize) -> f64 {
        let v = self.min + (self.max - self.min) * i as f64 / (self.n - 1) as f64;
        if self.param == Param::Delay {
            v.round()
        } else {
            v
        }
    }
}

/// The controllable spectral radius over a grid (`radius[iy * x.n + ix]`).
#[derive(Clone, Debug, PartialEq)]
pub struct StabilityMap {
    /// The horizontal axis.
    pub x: Axis,
    /// The vertical axis.
    pub y: Axis,
    /// max(shared, isolated) controllable spectral radius, row-major in y.
    pub radius: Vec<f64>,
}

impl StabilityMap {
    /// Computes the map around `base`, in parallel over the grid points (rayon's global pool).
    pub fn compute(base: &LoopParams, x: Axis, y: Axis) -> Result<StabilityMap> {
        if x.n.saturating_mul(y.n) > MAX_GRID_POINTS {
            return Err(Error::invalid(
                "--x N × --y N",
                format!("{} × {}", x.n, y.n),
                format!("must be at most {MAX_GRID_POINTS} grid points"),
            ));
        }
        base.validate()?;
        x.validate("--x")?;
        y.validate("--y")?;
        if x.param == y.param {
            return Err(Error::invalid(
                "--y",
                y.param.name(),
                "must be a different parameter from --x",
            ));
        }
        let radius = (0..x.n * y.n)
            .into_par_iter()
            .map(|i| {
                let p = y
                    .param
                    .apply(&x.param.apply(base, x.value(i % x.n)), y.value(i / x.n));
                controllable_radius(&p)
            })
            .collect::<Result<Vec<f64>>>()?;
        Ok(StabilityMap { x, y, radius })
    }

    /// The radius at grid point (ix, iy).
    pub fn at(&self, ix: usize, iy: usize) -> f64 {
        self.radius[iy * self.x.n + ix]
    }

    /// Segments of the level-`level` contour of a grid (marching squares), in grid-index coordinates.
    pub fn contour(&self, level: f64) -> Vec<[(f64, f64); 2]> {
        let mut out = vec![];
        for iy in 0..self.y.n - 1 {
            for ix in 0..self.x.n - 1 {
                let c = [
                    (ix as f64, iy as f64, self.at(ix, iy)),
                    (ix as f64 + 1.0, iy as f64, self.at(ix + 1, iy)),
                    (ix as f64 + 1.0, iy as f64 + 1.0, self.at(ix + 1, iy + 1)),
                    (ix as f64, iy as f64 + 1.0, self.at(ix, iy + 1)),
                ];
                let mut pts = vec![];
                for e in 0..4 {
                    let (a, b) = (c[e], c[(e + 1) % 4]);
                    if (a.2 < level) != (b.2 < level) {
                        let t = (level - a.2) / (b.2 - a.2);
                        pts.push((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)));
                    }
                }
                // Two crossings: one segment; four (a saddle): pair them in order around the cell.
                for pair in pts.chunks(2) {
                    if let [p, q] = pair {
                        out.push([*p, *q]);
                    }
                }
            }
        }
        out
    }
}

/// The loop's controllable spectral radius: the worse of the shared and isolated modes.
pub fn controllable_radius(p: &LoopParams) -> Result<f64> {
    let shared = StateSpace::shared_mode(p)?
        .spectrum()?
        .controllable_spectral_radius();
    let isolated = StateSpace::isolated_mode(p)?
        .spectrum()?
        .controllable_spectral_radius();
    Ok(shared.max(isolated))
}

#[cfg(test)]
mod tests {
    #[test]
    fn contour_of_a_linear_field_is_a_straight_line_at_the_level() {
        let x = Axis {
            param: Param::Gain,
            min: 0.0,
            max: 1.0,
            n: 5,
        };
        let y = Axis {
            param: Param::Alpha,
            min: 0.0,
            max: 0.5,
            n: 3,
        };
        // r = 0.5 + ix·0.25: the level 1 lies at ix = 2, on every row.
        let radius = (0..15).map(|i| 0.5 + (i % 5) as f64 * 0.25).collect();
        let segs = StabilityMap { x, y, radius }.contour(1.0);
        assert_eq!(segs.len(), 2, "one cell per row pair crosses the level");
        for s in segs {
            for (i, _) in s {
                assert!((i - 2.0).abs() < 1e-12);
            }
        }
    }

    use super::*;

    #[test]
    fn map_agrees_with_pointwise_analysis_and_finds_the_gain_limit() {
        let x = Axis::parse("--x", "gain:0.1:2.5:7").unwrap();
        let y = Axis::parse("--y", "delay:0:2:3").unwrap();
        let mut base = LoopParams::figure3();
        base.gains = crate::control::law::Gains::paper(0.82, 0.99, 1.0);
        let map = StabilityMap::compute(&base, x, y).unwrap();
        assert_eq!(map.radius.len(), 21);
        for iy in 0..3 {
            for ix in 0..7 {
                let p = y
                    .param
                    .apply(&x.param.apply(&base, x.value(ix)), y.value(iy));
                assert_eq!(map.at(ix, iy), controllable_radius(&p).unwrap());
                assert_eq!(p.delay, iy);
            }
        }
        // No delay: isolated mode |γ − g| < 1 up to g < 1 + γ = 1.99. One delay: g < 1 (|λ|² = g).
        assert!(
            map.at(4, 0) < 1.0 && map.at(5, 0) > 1.0,
            "{:?}",
            &map.radius[..7]
        );
        assert!(
            map.at(2, 1) < 1.0 && map.at(3, 1) > 1.0,
            "{:?}",
            &map.radius[7..14]
        );
    }

    #[test]
    fn gain_axis_moves_both_gains_only_under_the_papers_law() {
        let base = LoopParams::figure3();
        let p = Param::Gain.apply(&base, 0.4);
        assert_eq!((p.gains.gain_tweeter, p.gains.gain_woofer), (0.4, 0.4));
        let mut split = base;
        split.gains.gain_woofer = 0.3;
        let p = Param::Gain.apply(&split, 0.4);
        assert_eq!((p.gains.gain_tweeter, p.gains.gain_woofer), (0.4, 0.3));
    }

    #[test]
    fn bad_axes_are_refused_with_the_flag() {
        for (text, needle) in [
            ("gain:0:1", "NAME:MIN:MAX:N"),
            ("speed:0:1:4", "NAME:MIN:MAX:N"),
            ("gain:0:1:1", "from 2 to 2000"),
            ("alpha:0:1:5", "[0, 1)"),
            ("gain:nan:1:5", "[0, 4]"),
            ("gain:1:0.5:5", "greater than MIN"),
            ("delay:0:1.5:3", "whole number"),
            ("gain:0:1:x", "whole number"),
        ] {
            let e = Axis::parse("--x", text).unwrap_err().to_string();
            assert!(e.starts_with("--x") && e.contains(needle), "{text}: {e}");
        }
        let a = Axis::parse("--x", "gain:0.1:1:3").unwrap();
        let e = StabilityMap::compute(&LoopParams::figure3(), a, a)
            .unwrap_err()
            .to_string();
        assert!(e.contains("different parameter"), "{e}");
    }
}
