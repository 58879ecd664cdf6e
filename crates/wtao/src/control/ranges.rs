//! The allowed range of each loop parameter, in one place: the TOML validation
//! ([`crate::config`]), the library's own checks and the command-line flags all use these.

use crate::{Error, Result};

/// An interval of allowed values; NaN and infinities are never in it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Range {
    lo: f64,
    hi: f64,
    lo_inclusive: bool,
    hi_inclusive: bool,
}

impl Range {
    /// The interval from `lo` to `hi`, each end included or not.
    pub const fn new(lo: f64, lo_inclusive: bool, hi: f64, hi_inclusive: bool) -> Range {
        Range {
            lo,
            hi,
            lo_inclusive,
            hi_inclusive,
        }
    }

    /// Whether `x` is finite and inside.
    pub fn contains(&self, x: f64) -> bool {
        let above = if self.lo_inclusive {
            x >= self.lo
        } else {
            x > self.lo
        };
        let below = if self.hi_inclusive {
            x <= self.hi
        } else {
            x < self.hi
        };
        x.is_finite() && above && below
    }

    /// What is allowed, in words: "must be in [0, 1)", or "must be a finite number > 0".
    pub fn allowed(&self) -> String {
        if self.hi == f64::INFINITY {
            let op = if self.lo_inclusive { "≥" } else { ">" };
            return format!("must be a finite number {op} {}", self.lo);
        }
        let open = if self.lo_inclusive { '[' } else { '(' };
        let close = if self.hi_inclusive { ']' } else { ')' };
        format!("must be in {open}{}, {}{close}", self.lo, self.hi)
    }

    /// `x`, or an error naming `name` (the flag, TOML key or field), the value and the range.
    pub fn check(&self, name: &str, x: f64) -> Result<f64> {
        if self.contains(x) {
            Ok(x)
        } else {
            Err(Error::invalid(name, x, self.allowed()))
        }
    }
}

/// Crossover low-pass pole α (its time constant is T / ln α⁻¹).
pub const ALPHA: Range = Range::new(0.0, true, 1.0, false);
/// Woofer lag β = exp(−T/τ) (eq. wooferLag).
pub const BETA: Range = Range::new(0.0, true, 1.0, false);
/// Integrator leak γ of either mirror (1: a pure integrator).
pub const LEAK: Range = Range::new(0.0, true, 1.0, true);
/// Feedback gain g of either mirror. Wide enough to show where a loop goes unstable; whether a
/// gain is stable is the closed-loop analysis's answer, not the range's.
pub const GAIN: Range = Range::new(0.0, true, 4.0, true);
/// Frame rate 1/T, Hz.
pub const RATE_HZ: Range = Range::new(0.0, false, f64::INFINITY, false);
/// Extra frames of loop delay, at most (the plant's delay line and the closed loop's delay states).
pub const MAX_DELAY: usize = 64;

/// `delay`, or an error naming `name`, the value and the range 0 … [`MAX_DELAY`].
pub fn check_delay(name: &str, delay: usize) -> Result<usize> {
    if delay <= MAX_DELAY {
        Ok(delay)
    } else {
        Err(Error::invalid(
            name,
            delay,
            format!("must be an integer in [0, {MAX_DELAY}]"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ends_are_included_as_declared_and_non_finite_values_never() {
        assert!(ALPHA.contains(0.0) && !ALPHA.contains(1.0));
        assert!(LEAK.contains(1.0) && LEAK.contains(0.0));
        assert!(
            !RATE_HZ.contains(0.0) && RATE_HZ.contains(1e6) && !RATE_HZ.contains(f64::INFINITY)
        );
        assert!(!GAIN.contains(f64::NAN) && !GAIN.contains(4.5));
        assert_eq!(ALPHA.allowed(), "must be in [0, 1)");
        assert_eq!(RATE_HZ.allowed(), "must be a finite number > 0");
        let e = GAIN.check("--gain", -1.0).unwrap_err().to_string();
        assert_eq!(e, "--gain = -1 is not allowed: must be in [0, 4]");
        assert!(check_delay("control.delay_frames", 80).is_err());
    }
}
