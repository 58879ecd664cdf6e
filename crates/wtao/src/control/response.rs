//! Time and frequency responses of one shared woofer-tweeter mode (paper eq. overlapDynamics and
//! its Figure 3).
//!
//! Timing (DESIGN.md): the state before frame 0 is zero; during frame k the correction applied is
//! the state after frame k−1−d, so
//!
//! ```text
//! s_k = c_t,k-1-d + c̄_w,k-1-d − d_k + n_k,       e_k = d_k − c_t,k-1-d − c̄_w,k-1-d
//! ```
//!
//! and the controller then updates to state k. The time response runs the real
//! [`Controller`](crate::control::law::Controller) and [`Plant`](crate::control::plant::Plant) on the one-mode
//! system, so Figure 3 comes from the same code path as everything else.

use faer::linalg::solvers::Solve;
use faer::{Mat, c64};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::control::law::{Controller, Matrices};
use crate::control::plant::Plant;
use crate::control::stability::{LoopParams, StateSpace};
use crate::{Error, Result};

/// The disturbance d_k = step + sine_amp · sin(2π sine_hz k T) on a shared mode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Disturbance {
    /// Height of the step applied from frame 0 on.
    pub step: f64,
    /// Amplitude of the sinusoid.
    pub sine_amp: f64,
    /// Frequency of the sinusoid in Hz (at most the Nyquist frequency).
    pub sine_hz: f64,
}

impl Disturbance {
    /// The paper's Figure 3: a unit step plus a 0.3 sinusoid at 250 Hz.
    pub fn figure3() -> Self {
        Disturbance {
            step: 1.0,
            sine_amp: 0.3,
            sine_hz: 250.0,
        }
    }

    /// d_k at time t (seconds).
    pub fn at(&self, t_s: f64) -> f64 {
        self.step + self.sine_amp * (2.0 * std::f64::consts::PI * self.sine_hz * t_s).sin()
    }
}

/// One frame of a shared-mode time response: the inputs of frame k and the state after it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Frame index k.
    pub k: usize,
    /// Time k·T in seconds.
    pub t_s: f64,
    /// Disturbance d_k.
    pub disturbance: f64,
    /// Measurement noise n_k.
    pub noise: f64,
    /// Tweeter command on the shared mode after frame k, c_t∈w,k.
    pub c_t: f64,
    /// Woofer command after frame k, c_w,k.
    pub c_w: f64,
    /// Crossover filter state after frame k, v_k.
    pub v: f64,
    /// Woofer's actual position after frame k, c̄_w,k.
    pub cbar_w: f64,
    /// Residual e_k = d_k − (correction applied during frame k).
    pub residual: f64,
}

/// Runs the shared-mode loop for `frames` frames with Gaussian measurement noise of RMS `noise_rms`
/// drawn from a ChaCha8 stream seeded with `seed`.
pub fn shared_mode_time_response(
    params: &LoopParams,
    disturbance: Disturbance,
    frames: usize,
    noise_rms: f64,
    seed: u64,
) -> Result<Vec<Frame>> {
    params.validate()?;
    if !(1..=MAX_FRAMES).contains(&frames) {
        return Err(Error::invalid(
            "frames",
            frames,
            format!("must be from 1 to {MAX_FRAMES}"),
        ));
    }
    if !(noise_rms.is_finite() && noise_rms >= 0.0) {
        return Err(Error::invalid(
            "noise-rms",
            noise_rms,
            "must be finite and >= 0",
        ));
    }
    for (name, x) in [
        ("step", disturbance.step),
        ("sine-amp", disturbance.sine_amp),
    ] {
        if !x.is_finite() {
            return Err(Error::invalid(name, x, "must be finite"));
        }
    }
    let nyquist = params.rate_hz / 2.0;
    if !(disturbance.sine_hz.is_finite() && (0.0..=nyquist).contains(&disturbance.sine_hz)) {
        return Err(Error::invalid(
            "sine-hz",
            disturbance.sine_hz,
            format!("must be in [0, {nyquist}] Hz (the Nyquist frequency)"),
        ));
    }
    let mut controller = Controller::new(&Matrices::shared_mode(), params.gains)?;
    let mut plant = Plant::new(1, 1, params.beta, params.delay)?;
    let noise = Normal::new(0.0, noise_rms)
        .map_err(|e| Error::invalid("noise-rms", noise_rms, e.to_string()))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(frames);
    for k in 0..frames {
        let t_s = k as f64 * params.period_s();
        let d = disturbance.at(t_s);
        let n = if noise_rms > 0.0 {
            noise.sample(&mut rng)
        } else {
            0.0
        };
        let applied = plant.applied_tweeter()[0] + plant.applied_woofer()[0];
        let cmd = controller.step(&[applied - d + n])?;
        let (c_t, c_w) = (cmd.tweeter[0], cmd.woofer[0]);
        plant.advance(&[c_t], &[c_w]);
        out.push(Frame {
            k,
            t_s,
            disturbance: d,
            noise: n,
            c_t,
            c_w,
            v: controller.filter()[0],
            cbar_w: plant.woofer_actual()[0],
            residual: d - applied,
        });
    }
    Ok(out)
}

/// The closed-loop transfer functions of a shared mode at one frequency.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrequencyPoint {
    /// Frequency in Hz.
    pub freq_hz: f64,
    /// Rejection e/d (error transfer function).
    pub rejection: c64,
    /// Woofer share c̄_w/d of the correction applied.
    pub woofer: c64,
    /// Tweeter share c_t/d of the correction applied.
    pub tweeter: c64,
}

/// `points` log-spaced frequencies from Nyquist/1000 to Nyquist (Hz) for a frame rate `rate_hz`.
/// The most frames a time response runs (its CSV is about 100 bytes a frame: 100 MB).
pub const MAX_FRAMES: usize = 1_000_000;

/// The most frequencies a frequency response takes.
pub const MAX_POINTS: usize = 100_000;

pub fn log_frequencies(rate_hz: f64, points: usize) -> Result<Vec<f64>> {
    if !(2..=MAX_POINTS).contains(&points) {
        return Err(Error::invalid(
            "points",
            points,
            format!("must be from 2 to {MAX_POINTS}"),
        ));
    }
    let nyquist = rate_hz / 2.0;
    let f_min = nyquist * 1e-3;
    Ok((0..points)
        .map(|i| f_min * (nyquist / f_min).powf(i as f64 / (points - 1) as f64))
        .collect())
}

/// Frequency responses of a shared mode from the state-space model at the frame rate, at the
/// given frequencies (Hz). With x/d = −z (zI − T)⁻¹ G:
///
/// ```text
/// e/d = 1 + C (zI − T)⁻¹ G,   c_t/d = −z⁻ᵈ e_tᵀ (zI − T)⁻¹ G,   c̄_w/d = −z⁻ᵈ e_w̄ᵀ (zI − T)⁻¹ G
/// ```
///
/// (the shares are the corrections applied during the frame, so e/d = 1 − c_t/d − c̄_w/d).
pub fn shared_mode_frequency_response(
    params: &LoopParams,
    freqs_hz: &[f64],
) -> Result<Vec<FrequencyPoint>> {
    let ss = StateSpace::shared_mode(params)?;
    let t = ss.closed_loop();
    let n = t.nrows();
    let (it, iw) = (ss.layout.tweeter.start, ss.layout.woofer_actual.start);
    let g = Mat::<c64>::from_fn(n, 1, |r, _| c64::new(ss.g[(r, 0)], 0.0));
    freqs_hz
        .iter()
        .map(|&freq_hz| {
            if !(freq_hz.is_finite() && freq_hz >= 0.0) {
                return Err(Error::invalid(
                    "frequency (Hz)",
                    freq_hz,
                    "must be finite and >= 0",
                ));
            }
            let z = c64::cis(2.0 * std::f64::consts::PI * freq_hz / params.rate_hz);
            let a = Mat::<c64>::from_fn(n, n, |r, c| {
                if r == c {
                    z - t[(r, c)]
                } else {
                    c64::new(-t[(r, c)], 0.0)
                }
            });
            let x = a.partial_piv_lu().solve(&g);
            let cx: c64 = (0..n).map(|j| x[(j, 0)] * ss.c[(0, j)]).sum();
            let shift = -z.powi(-(params.delay as i32));
            Ok(FrequencyPoint {
                freq_hz,
                rejection: c64::new(1.0, 0.0) + cx,
                woofer: shift * x[(iw, 0)],
                tweeter: shift * x[(it, 0)],
            })
        })
        .collect()
}

/// The crossover frequency: the first frequency at which the tweeter's share of the correction
/// reaches the woofer's (log-interpolated), or `None` if the woofer dominates everywhere.
pub fn crossover_hz(response: &[FrequencyPoint]) -> Option<f64> {
    first_crossing(response, |p| p.tweeter.norm().ln() - p.woofer.norm().ln())
}

/// The crossover frequency of a loop's shared mode, from its response at 400 log-spaced
/// frequencies ([`log_frequencies`], [`crossover_hz`]); `None` if there is none or the
/// parameters are out of range.
pub fn design_crossover_hz(params: &LoopParams) -> Option<f64> {
    let f = log_frequencies(params.rate_hz, 400).ok()?;
    crossover_hz(&shared_mode_frequency_response(params, &f).ok()?)
}

/// The rejection bandwidth: the first frequency at which |e/d| reaches 1/√2 (−3 dB).
pub fn rejection_bandwidth_hz(response: &[FrequencyPoint]) -> Option<f64> {
    first_crossing(response, |p| {
        p.rejection.norm().ln() - std::f64::consts::FRAC_1_SQRT_2.ln()
    })
}

fn first_crossing(response: &[FrequencyPoint], f: impl Fn(&FrequencyPoint) -> f64) -> Option<f64> {
    response.windows(2).find_map(|w| {
        let (a, b) = (f(&w[0]), f(&w[1]));
        (a < 0.0 && b >= 0.0).then(|| {
            let s = a / (a - b);
            (w[0].freq_hz.ln() + s * (w[1].freq_hz.ln() - w[0].freq_hz.ln())).exp()
        })
    })
}

/// 20 log10 |x|.
pub fn db(x: c64) -> f64 {
    20.0 * x.norm().log10()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::law::Gains;

    fn p(alpha: f64, beta: f64, gamma: f64, gain: f64, delay: usize) -> LoopParams {
        LoopParams {
            gains: Gains::paper(alpha, gamma, gain),
            beta,
            delay,
            rate_hz: 1000.0,
        }
    }

    #[test]
    fn step_converges_to_woofer_holding_it_and_tweeter_back_at_zero() {
        let step = Disturbance {
            step: 1.0,
            sine_amp: 0.0,
            sine_hz: 0.0,
        };
        let run = shared_mode_time_response(&LoopParams::figure3(), step, 400, 0.0, 1).unwrap();
        let last = run.last().unwrap();
        // Converged state ≈ [0, 1, 0, 1]: the step bled off the tweeter onto the woofer.
        for (x, want) in [
            (last.c_t, 0.0),
            (last.c_w, 1.0),
            (last.v, 0.0),
            (last.cbar_w, 1.0),
        ] {
            assert!((x - want).abs() < 1e-6, "{last:?}");
        }
        assert!(last.residual.abs() < 1e-6);
        // The tweeter takes the step first: after frame 0 it holds the whole step.
        assert!((run[0].c_t - 1.0).abs() < 1e-12 && run[0].cbar_w == 0.0);
    }

    #[test]
    fn with_unit_leak_v_is_one_minus_alpha_times_c_t_at_every_frame() {
        for (noise, gain_w) in [(0.0, 1.0), (0.07, 1.0), (0.07, 0.3)] {
            let mut params = LoopParams::figure3();
            params.gains.gain_tweeter = 0.7;
            params.gains.gain_woofer = gain_w;
            let run =
                shared_mode_time_response(&params, Disturbance::figure3(), 300, noise, 7).unwrap();
            for f in &run {
                assert!((f.v - (1.0 - 0.82) * f.c_t).abs() < 1e-12, "{f:?}");
            }
        }
    }

    #[test]
    fn unequal_gains_still_hand_a_static_mode_to_the_woofer() {
        let mut params = p(0.82, 0.82, 1.0, 0.5, 0);
        params.gains.gain_woofer = 0.2;
        let step = Disturbance {
            step: 1.0,
            sine_amp: 0.0,
            sine_hz: 0.0,
        };
        let last = *shared_mode_time_response(&params, step, 2000, 0.0, 1)
            .unwrap()
            .last()
            .unwrap();
        assert!(
            last.c_t.abs() < 1e-6 && (last.cbar_w - 1.0).abs() < 1e-6,
            "{last:?}"
        );
    }

    #[test]
    fn time_response_matches_iterating_the_closed_loop_matrix() {
        for params in [LoopParams::figure3(), p(0.6, 0.82, 0.99, 0.5, 2)] {
            let run =
                shared_mode_time_response(&params, Disturbance::figure3(), 100, 0.05, 3).unwrap();
            let ss = StateSpace::shared_mode(&params).unwrap();
            let t = ss.closed_loop();
            let n = t.nrows();
            let mut x = vec![0.0; n];
            for f in &run {
                let w = -f.disturbance + f.noise;
                x = (0..n)
                    .map(|i| (0..n).map(|j| t[(i, j)] * x[j]).sum::<f64>() + ss.g[(i, 0)] * w)
                    .collect();
                let l = &ss.layout;
                for (a, b) in [
                    (x[l.tweeter.start], f.c_t),
                    (x[l.woofer.start], f.c_w),
                    (x[l.filter.start], f.v),
                    (x[l.woofer_actual.start], f.cbar_w),
                ] {
                    assert!((a - b).abs() < 1e-12, "frame {}: {a} vs {b}", f.k);
                }
            }
        }
    }

    #[test]
    fn frequency_response_is_consistent_and_shows_the_crossover() {
        let fr = shared_mode_frequency_response(
            &LoopParams::figure3(),
            &log_frequencies(1000.0, 200).unwrap(),
        )
        .unwrap();
        for pt in &fr {
            let sum = pt.rejection + pt.woofer + pt.tweeter;
            assert!(
                (sum - c64::new(1.0, 0.0)).norm() < 1e-10,
                "e/d + shares = 1 at {} Hz",
                pt.freq_hz
            );
        }
        // At low frequency the woofer holds it all and the error is rejected.
        let low = fr[0];
        assert!(
            (low.woofer.norm() - 1.0).abs() < 0.01
                && low.tweeter.norm() < 0.05
                && low.rejection.norm() < 0.01
        );
        let x = crossover_hz(&fr).unwrap();
        assert!(x > 5.0 && x < 100.0, "crossover at {x} Hz");
        assert!(rejection_bandwidth_hz(&fr).is_some());
        // With delay the magnitude of e/d still matches 1 − shares.
        let fr = shared_mode_frequency_response(
            &p(0.82, 0.82, 0.99, 0.4, 2),
            &log_frequencies(1000.0, 50).unwrap(),
        )
        .unwrap();
        for pt in &fr {
            assert!((pt.rejection + pt.woofer + pt.tweeter - c64::new(1.0, 0.0)).norm() < 1e-10);
        }
    }

    #[test]
    fn frequency_response_matches_a_simulated_sinusoid() {
        let params = p(0.82, 0.82, 0.99, 0.5, 1);
        let f = 40.0;
        let run = shared_mode_time_response(
            &params,
            Disturbance {
                step: 0.0,
                sine_amp: 1.0,
                sine_hz: f,
            },
            4000,
            0.0,
            1,
        )
        .unwrap();
        let tail = &run[2000..];
        let amp = (2.0 * tail.iter().map(|x| x.residual * x.residual).sum::<f64>()
            / tail.len() as f64)
            .sqrt();
        let e = shared_mode_frequency_response(&params, &[f]).unwrap()[0].rejection;
        assert!(
            (amp - e.norm()).abs() < 1e-3 * e.norm().max(1e-3),
            "simulated {amp} vs model {}",
            e.norm()
        );
    }

    #[test]
    fn bad_inputs_are_refused() {
        let lp = LoopParams::figure3();
        let d = Disturbance::figure3();
        assert!(
            shared_mode_time_response(&lp, d, 0, 0.0, 1)
                .unwrap_err()
                .to_string()
                .starts_with("frames")
        );
        assert!(
            shared_mode_time_response(&lp, d, 10, -1.0, 1)
                .unwrap_err()
                .to_string()
                .starts_with("noise-rms")
        );
        let bad = Disturbance {
            sine_hz: 600.0,
            ..d
        };
        assert!(
            shared_mode_time_response(&lp, bad, 10, 0.0, 1)
                .unwrap_err()
                .to_string()
                .starts_with("sine-hz")
        );
        assert!(
            log_frequencies(lp.rate_hz, 1)
                .unwrap_err()
                .to_string()
                .starts_with("points")
        );
    }
}
