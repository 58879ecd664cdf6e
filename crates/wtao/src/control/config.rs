//! `[control]`: the controller of eqs. filterState2, wooferState, tweeterState with the leak γ and
//! gain g of the stability section, as configured; [`ControlConfig::loop_params`] resolves the
//! defaults into [`LoopParams`].

use serde::{Deserialize, Serialize};

use crate::Result;
use crate::config::Check;
use crate::control::law::Gains;
use crate::control::ranges::{ALPHA, BETA, GAIN, LEAK, MAX_DELAY, RATE_HZ, Range};
use crate::control::stability::LoopParams;

/// `[control]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// Crossover low-pass pole α, in [0, 1). Default: β (the paper matches α to the woofer).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    /// Woofer lag β, in [0, 1). Default exp(−T/τ) from `woofer.time_constant_s` and `rate_hz`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beta: Option<f64>,
    /// Integrator leak γ (of the tweeter, and of the woofer unless `gamma_woofer`), in [0, 1] (`control::ranges::LEAK`).
    pub gamma: f64,
    /// Loop gain g (of the tweeter, and of the woofer unless `gain_woofer`), in [0, 4] (`control::ranges::GAIN`; stability is the closed-loop analysis's answer).
    pub gain: f64,
    /// Woofer integrator leak, in [0, 1]. Default `gamma`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gamma_woofer: Option<f64>,
    /// Woofer loop gain, in [0, 4]. Default `gain`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_woofer: Option<f64>,
    /// Frames of delay beyond the paper's one (0 to 64, `control::ranges::MAX_DELAY`). Default 0.
    #[serde(default)]
    pub delay_frames: u32,
    /// Frame rate 1/T, Hz (> 0).
    pub rate_hz: f64,
    /// A FITS file with per-mode gains (`GAIN_MODES_T`, `GAIN_MODES_W`: a design file written by
    /// `wtao identify --apply`, say) that the law runs in place of `gain` and `gain_woofer`
    /// ([`crate::control::law::ModalGains`]). Relative to the TOML file's folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub modal_gains: Option<std::path::PathBuf>,
}

/// Loop parameters given on top of a `[control]` table (command-line flags, keyword arguments);
/// `None` keeps the table's value. A gain or leak set without its woofer counterpart sets both
/// mirrors', as the table's own `gain` and `gamma` do.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LoopOverrides {
    /// `control.alpha`.
    pub alpha: Option<f64>,
    /// `control.beta`.
    pub beta: Option<f64>,
    /// `control.gamma`.
    pub gamma: Option<f64>,
    /// `control.gain`.
    pub gain: Option<f64>,
    /// `control.gamma_woofer`.
    pub gamma_woofer: Option<f64>,
    /// `control.gain_woofer`.
    pub gain_woofer: Option<f64>,
    /// `control.delay_frames`.
    pub delay: Option<usize>,
    /// `control.rate_hz`.
    pub rate_hz: Option<f64>,
}

impl LoopOverrides {
    /// These values over `base` (the loop of no system: the paper's Figure 3, say).
    pub fn over(&self, base: &LoopParams) -> LoopParams {
        let g = &base.gains;
        let gamma = self.gamma.unwrap_or(g.gamma_tweeter);
        let gain = self.gain.unwrap_or(g.gain_tweeter);
        LoopParams {
            gains: Gains {
                alpha: self.alpha.unwrap_or(g.alpha),
                gamma_tweeter: gamma,
                gamma_woofer: self.gamma_woofer.unwrap_or(if self.gamma.is_some() {
                    gamma
                } else {
                    g.gamma_woofer
                }),
                gain_tweeter: gain,
                gain_woofer: self.gain_woofer.unwrap_or(if self.gain.is_some() {
                    gain
                } else {
                    g.gain_woofer
                }),
            },
            beta: self.beta.unwrap_or(base.beta),
            delay: self.delay.unwrap_or(base.delay),
            rate_hz: self.rate_hz.unwrap_or(base.rate_hz),
        }
    }
}

impl ControlConfig {
    /// Puts the given values of `o` into the table (validate the system afterwards).
    pub fn apply(&mut self, o: &LoopOverrides) {
        if let Some(g) = o.gain {
            self.gain = g;
            self.gain_woofer = None;
        }
        if let Some(g) = o.gamma {
            self.gamma = g;
            self.gamma_woofer = None;
        }
        self.gain_woofer = o.gain_woofer.or(self.gain_woofer);
        self.gamma_woofer = o.gamma_woofer.or(self.gamma_woofer);
        self.alpha = o.alpha.or(self.alpha);
        self.beta = o.beta.or(self.beta);
        self.delay_frames = o.delay.map_or(self.delay_frames, |d| d as u32);
        self.rate_hz = o.rate_hz.unwrap_or(self.rate_hz);
    }

    /// Checks every key against its [`crate::control::ranges`] constant.
    pub(crate) fn validate(&self, v: &Check) -> Result<()> {
        let within = |k: &str, x: f64, r: Range| {
            if r.contains(x) {
                Ok(())
            } else {
                Err(v.err(k, x, r.allowed()))
            }
        };
        within("control.rate_hz", self.rate_hz, RATE_HZ)?;
        if let Some(a) = self.alpha {
            within("control.alpha", a, ALPHA)?;
        }
        if let Some(b) = self.beta {
            within("control.beta", b, BETA)?;
        }
        within("control.gamma", self.gamma, LEAK)?;
        within("control.gain", self.gain, GAIN)?;
        if let Some(g) = self.gamma_woofer {
            within("control.gamma_woofer", g, LEAK)?;
        }
        if let Some(g) = self.gain_woofer {
            within("control.gain_woofer", g, GAIN)?;
        }
        v.int_range(
            "control.delay_frames",
            self.delay_frames as usize,
            0,
            MAX_DELAY,
        )
    }

    /// The loop parameters with defaults resolved for a woofer of time constant `woofer_tau_s`:
    /// β = exp(−T/τ) (eq. wooferLag) unless given (0 when τ = 0), α = β unless given, woofer leak
    /// and gain = the tweeter's unless given.
    pub fn loop_params(&self, woofer_tau_s: f64) -> LoopParams {
        let period_s = 1.0 / self.rate_hz;
        let beta = self.beta.unwrap_or(if woofer_tau_s > 0.0 {
            (-period_s / woofer_tau_s).exp()
        } else {
            0.0
        });
        LoopParams {
            gains: Gains {
                alpha: self.alpha.unwrap_or(beta),
                gamma_tweeter: self.gamma,
                gamma_woofer: self.gamma_woofer.unwrap_or(self.gamma),
                gain_tweeter: self.gain,
                gain_woofer: self.gain_woofer.unwrap_or(self.gain),
            },
            beta,
            delay: self.delay_frames as usize,
            rate_hz: self.rate_hz,
        }
    }
}
