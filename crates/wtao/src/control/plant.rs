//! The mirrors' dynamics as the loop sees them (paper eq. wooferLag, plus a pure delay).
//!
//! The tweeter responds instantaneously. The woofer is a first-order lag on its command,
//!
//! ```text
//! ā_w,k = β ā_w,k-1 + (1−β) a_w,k-1,      β = exp(−T/τ)
//! ```
//!
//! and, beyond the paper, the correction reaches the sensor after `d` extra frames: the
//! correction applied during frame k is (a_t, ā_w) after frame k−1−d. With d = 0 this is the
//! paper's model, s_k = H_t A_t† a_t,k-1 + H_w A_w† ā_w,k-1.

use crate::Result;
use crate::control::ranges::{BETA, check_delay};

pub use crate::control::ranges::MAX_DELAY;

/// Woofer lag and loop delay over actuator vectors. [`advance`](Plant::advance) allocates nothing.
#[derive(Clone, Debug)]
pub struct Plant {
    beta: f64,
    delay: usize,
    woofer_actual: Vec<f64>,
    woofer_last_command: Vec<f64>,
    /// Ring of the last d+1 (tweeter, actual woofer) states; `head` is the newest.
    tweeter_ring: Vec<Vec<f64>>,
    woofer_ring: Vec<Vec<f64>>,
    head: usize,
}

impl Plant {
    /// A plant at rest for `tweeter` and `woofer` actuators, woofer lag `beta` in [0, 1) and
    /// `delay` extra frames (at most [`MAX_DELAY`]).
    pub fn new(tweeter: usize, woofer: usize, beta: f64, delay: usize) -> Result<Self> {
        BETA.check("beta", beta)?;
        check_delay("delay", delay)?;
        Ok(Plant {
            beta,
            delay,
            woofer_actual: vec![0.0; woofer],
            woofer_last_command: vec![0.0; woofer],
            tweeter_ring: vec![vec![0.0; tweeter]; delay + 1],
            woofer_ring: vec![vec![0.0; woofer]; delay + 1],
            head: 0,
        })
    }

    /// The tweeter correction applied during the coming frame (after frame k−1−d).
    pub fn applied_tweeter(&self) -> &[f64] {
        &self.tweeter_ring[self.oldest()]
    }

    /// The woofer's actual position applied during the coming frame (ā_w after frame k−1−d).
    pub fn applied_woofer(&self) -> &[f64] {
        &self.woofer_ring[self.oldest()]
    }

    /// The woofer's actual position ā_w,k after the last [`advance`](Plant::advance), undelayed.
    pub fn woofer_actual(&self) -> &[f64] {
        &self.woofer_actual
    }

    /// Ends frame k: takes the commands a_t,k and a_w,k just computed, moves the woofer by its lag
    /// (ā_w,k = β ā_w,k-1 + (1−β) a_w,k-1) and pushes the new state into the delay line.
    ///
    /// # Panics
    /// If the command lengths differ from the sizes given to [`Plant::new`] (a programming error).
    pub fn advance(&mut self, tweeter: &[f64], woofer: &[f64]) {
        assert_eq!(
            tweeter.len(),
            self.tweeter_ring[0].len(),
            "tweeter command length"
        );
        assert_eq!(
            woofer.len(),
            self.woofer_actual.len(),
            "woofer command length"
        );
        let b = self.beta;
        for ((actual, last), &new) in self
            .woofer_actual
            .iter_mut()
            .zip(&mut self.woofer_last_command)
            .zip(woofer)
        {
            *actual = b * *actual + (1.0 - b) * *last;
            *last = new;
        }
        self.head = (self.head + 1) % (self.delay + 1);
        self.tweeter_ring[self.head].copy_from_slice(tweeter);
        self.woofer_ring[self.head].copy_from_slice(&self.woofer_actual);
    }

    /// Returns to rest.
    pub fn reset(&mut self) {
        for v in self.tweeter_ring.iter_mut().chain(&mut self.woofer_ring) {
            v.fill(0.0);
        }
        self.woofer_actual.fill(0.0);
        self.woofer_last_command.fill(0.0);
        self.head = 0;
    }

    /// The woofer lag β.
    pub fn beta(&self) -> f64 {
        self.beta
    }

    /// The extra delay d in frames.
    pub fn delay(&self) -> usize {
        self.delay
    }

    fn oldest(&self) -> usize {
        (self.head + 1) % (self.delay + 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn woofer_lag_follows_the_papers_recursion() {
        let mut p = Plant::new(1, 1, 0.82, 0).unwrap();
        let mut wbar = 0.0;
        let mut last = 0.0;
        for k in 0..20 {
            let cmd = if k >= 3 { 1.0 } else { 0.0 };
            p.advance(&[0.0], &[cmd]);
            wbar = 0.82 * wbar + 0.18 * last;
            last = cmd;
            assert!((p.woofer_actual()[0] - wbar).abs() < 1e-15);
            assert_eq!(
                p.applied_woofer()[0],
                p.woofer_actual()[0],
                "d = 0 applies the newest state"
            );
        }
    }

    #[test]
    fn delay_shifts_the_applied_correction_by_d_frames() {
        let d = 3;
        let mut p = Plant::new(1, 1, 0.5, d).unwrap();
        let mut history = vec![];
        for k in 0..12 {
            let t = k as f64 + 1.0;
            p.advance(&[t], &[0.0]);
            history.push(t);
            let expect = if history.len() > d {
                history[history.len() - 1 - d]
            } else {
                0.0
            };
            assert_eq!(p.applied_tweeter()[0], expect, "frame {k}");
        }
        p.reset();
        assert_eq!(p.applied_tweeter()[0], 0.0);
    }

    #[test]
    fn bad_beta_and_delay_are_refused() {
        assert!(
            Plant::new(1, 1, 1.0, 0)
                .unwrap_err()
                .to_string()
                .starts_with("beta")
        );
        assert!(Plant::new(1, 1, -0.1, 0).is_err());
        assert!(
            Plant::new(1, 1, 0.5, MAX_DELAY + 1)
                .unwrap_err()
                .to_string()
                .starts_with("delay")
        );
    }
}
