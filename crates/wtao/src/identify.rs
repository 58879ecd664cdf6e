//! The loop identified and tuned from its own closed-loop telemetry (`wtao identify`).
//!
//! **Modal series.** Each frame k of a telemetry file holds the slopes s_k and both mirrors'
//! commands after the step, a_t,k and a_w,k. With the design's matrices they become, per mode j
//! (the shared modes through M_w C_wt, then the tweeter's isolated modes when C_wt = [I 0]):
//!
//! ```text
//! y_k = K H_t† s_k          the modes the sensor saw
//! t_k = K H_t† H_t A_t† a_t,k   the tweeter's command as the sensor sees it
//! w_k = K H_t† H_w A_w† a_w,k   the woofer's command as the sensor sees it
//! ```
//!
//! **Plant** (eq. wooferLag and the loop's delay): the woofer's position follows
//! w̄_k = β w̄_k-1 + (1−β) w_k-1, and the correction applied during frame k is the state D frames
//! old, D = 1 + d (the paper's one frame plus d extra; fractional D interpolates linearly). Then
//!
//! ```text
//! y_k = t_k-D + w̄_k-D − φ_k + n_k,     φ̂_k(β, D) = t_k-D + w̄_k-D − y_k = φ_k − n_k
//! ```
//!
//! is the **pseudo-open-loop** (POL) disturbance: the turbulence the sensor would have seen with
//! the loop open, plus the measurement noise.
//!
//! **Identification, and its limit.** In a closed loop without added excitation every command
//! is a known causal filter of the past slopes, so a wrong (β, D) turns the POL into
//! R(β, D)·φ̂ with R monic and causal (the command error depends on past frames only). For a
//! minimum-phase R the innovation variance of R·φ̂ equals φ̂'s (Kolmogorov–Szegő), so the
//! textbook direct prediction-error fit with a free disturbance model is flat in (β, D)
//! (`a_free_disturbance_model_cannot_tell_plants_apart` shows it): telemetry alone identifies
//! the plant only through a prior on the turbulence.
//!
//! **From rest** (a run recorded from frame 0, as `wtao simulate` writes it) the prior is
//! strong and nearly exact: while the loop closes the mirrors move by the whole open-loop
//! wavefront in a few frames, and the turbulence barely moves. (β, D) minimise
//! Σ_j ln of the variance of φ̂_j about its least-squares quadratic in k over the first
//! 10 + ⌈D₀⌉ frames (D₀ from the smoothness criterion below; a grid, then Nelder–Mead).
//!
//! **In steady state** (telemetry starting mid-run) two weaker priors are used, in turn:
//!
//! 1. smoothness: the true plant makes the POL smoothest, V = Σ_j ln ⟨(Δ³ φ̂_j)²⟩ over the
//!    shared modes (Δ the first difference; a grid in τ and D, then Nelder–Mead);
//! 2. whitening, from there: each mode's POL is whitened by its least-squares AR(8) filter A_j
//!    at the current estimate, and (β, D) minimise Σ_j ln ⟨(A_j φ̂_j)²⟩ with the A_j fixed
//!    (the command error, a function of past frames, is orthogonal to the true plant's
//!    innovations); repeated to a fixed point.
//!
//! Both are approximate (measurement noise, and the frozen-flow screens' interpolation, make
//! the POL rougher than smooth turbulence, and the whitening's fixed point depends on where it
//! starts): on the small test system with the first 200 frames skipped they give τ = 0.9 ms for
//! 5 ms and 0 for 2 ms, D = 1.00 for 1 and 1.49 for 2, where the transient gives 2%. So the
//! steady-state estimate is reported but not used: the gains are then tuned on the design's β
//! and delay. The uncertainties are the standard errors of the mean of the same estimate made on
//! each shared mode alone, σ = std_j / √n_w; they do not include the priors' bias.
//!
//! **Transfer functions.** Measured, from Welch cross-spectra summed over the shared modes:
//! e/d = S_φ̂e / S_φ̂φ̂ with e_k = −y_k, and the shares c_t/d = S_φ̂t / S_φ̂φ̂, c̄_w/d = S_φ̂w̄ / S_φ̂φ̂
//! (t, w̄ delayed by D), so e/d + c_t/d + c̄_w/d = 1 as in the model
//! ([`crate::control::response::shared_mode_frequency_response`]).
//!
//! **Noise and turbulence PSDs.** White noise adds σ²_n at lag 0 only of the POL's
//! autocovariance r(τ); a smooth (differentiable) turbulence series has r(τ) ≈ r(0) − cτ², so
//! σ²_n = r(0) − (4 r(1) − r(2))/3, and the turbulence PSD is S_φ(f) = S_φ̂(f) − 2σ²_n/f_s.
//!
//! **Modal gains** (Gendron & Léna 1994, A&A 291, 337): for each mode the gain g minimises the
//! residual variance predicted from the loop's rejection E_g = e/d and noise transfer 1 − E_g,
//!
//! ```text
//! σ²_res(g) = ∫ |E_g(f)|² S_φ(f) df + ∫ |1 − E_g(f)|² 2σ²_n/f_s df
//! ```
//!
//! over the gains for which the loop (identified β and delay) is stable. A shared mode's E_g is the
//! woofer-tweeter loop's with both gains scaled by g / g_t (their ratio kept); an isolated
//! tweeter mode's is the integrator's, E = 1 / (1 + g z^−D / (1 − γ_t z^−1)). The design file holds
//! one gain per mirror, so the gain suggested for it is the common one minimising the sum over
//! all modes; the per-mode optima are reported beside it.

use faer::{Mat, c64};

use std::path::Path;

use crate::control::law::{Dims, Gains, Matrices, ModalGains};
use crate::control::ranges::{GAIN, MAX_DELAY};
use crate::control::response::{
    FrequencyPoint, crossover_hz, rejection_bandwidth_hz, shared_mode_frequency_response,
};
use crate::control::stability::{LoopParams, ModalStability};
use crate::io::design_file::{self, Retune};
use crate::io::telemetry::{self, Record};
use crate::rtc::{RtController, RtDesign, RtOptions, Shape, Stability, Strokes};
use crate::spectrum::Welch;
use crate::{Error, Result};

/// The fewest usable (consecutive, unrejected) frames an identification accepts.
pub const MIN_FRAMES: usize = 256;

/// The largest loop gain allowed ([`GAIN`]'s upper end).
const MAX_GAIN: f64 = 4.0;

/// The shared-mode gain grid's step (gains from this step up to the stability limit).
pub const GAIN_STEP: f64 = 0.005;

/// What [`identify`] may be told besides the telemetry and the system.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Options {
    /// Largest extra delay d searched, frames (D from 1 to 1 + this).
    pub max_delay: usize,
    /// Frames left out at the start of the usable segment (the loop closing, say).
    pub skip_frames: usize,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            max_delay: 4,
            skip_frames: 0,
        }
    }
}

impl Options {
    fn validate(&self) -> Result<()> {
        if self.max_delay > MAX_DELAY {
            return Err(Error::invalid(
                "max-delay",
                self.max_delay,
                format!("must be a whole number of frames in [0, {MAX_DELAY}]"),
            ));
        }
        Ok(())
    }
}

/// The woofer's lag and the loop's delay as estimated, with their 1σ uncertainties.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct PlantEstimate {
    /// Woofer lag β (eq. wooferLag).
    pub beta: f64,
    /// 1σ of β.
    pub beta_sigma: f64,
    /// Woofer time constant τ = −T / ln β, seconds.
    pub tau_s: f64,
    /// 1σ of τ, seconds.
    pub tau_sigma_s: f64,
    /// Pure delay D from a frame's measurement to its correction, frames (1 + extra delay).
    pub delay_frames: f64,
    /// 1σ of D, frames.
    pub delay_sigma_frames: f64,
    /// D in seconds.
    pub delay_s: f64,
    /// The nearest whole extra delay d = round(D − 1) (`[control].delay_frames`, `DELAY`).
    pub extra_delay_frames: usize,
    /// The design's β.
    pub design_beta: f64,
    /// The design's τ, seconds (0 when β = 0).
    pub design_tau_s: f64,
    /// The design's extra delay d.
    pub design_extra_delay_frames: usize,
    /// The minimised criterion at the estimate.
    pub criterion: f64,
    /// Which part of the telemetry pinned the plant.
    pub method: Method,
}

/// The shared modes' transfer functions measured and predicted, on the Welch frequencies.
#[derive(Clone, Debug, PartialEq)]
pub struct Transfer {
    /// Measured e/d, c̄_w/d, c_t/d.
    pub measured: Vec<FrequencyPoint>,
    /// The design's prediction (its β and delay) at the same frequencies.
    pub design: Vec<FrequencyPoint>,
    /// The prediction of the loop the gains are tuned on (the identified β and delay from a
    /// closing transient, else the design's) with the design's gains.
    pub identified: Vec<FrequencyPoint>,
}

/// One mode's POL statistics and its Gendron–Léna gain.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ModeTuning {
    /// The tweeter mode's index (the first ones are the shared woofer modes when C_wt = [I 0];
    /// otherwise the index of the woofer mode).
    pub index: usize,
    /// A shared (woofer) mode, or an isolated tweeter mode.
    pub shared: bool,
    /// POL variance (turbulence and noise), mode units².
    pub pol_variance: f64,
    /// Measurement noise variance σ²_n, mode units².
    pub noise_variance: f64,
    /// The gain minimising this mode's residual (of the tweeter; the woofer's scales with it).
    pub optimal_gain: f64,
    /// Predicted residual variance at the current gains.
    pub residual_current: f64,
    /// Predicted residual variance at the suggested common gain.
    pub residual_suggested: f64,
    /// Predicted residual variance at this mode's optimal gain.
    pub residual_optimal: f64,
    /// POL one-sided PSD (units² per Hz) on [`Identification::psd_freqs_hz`].
    #[serde(skip)]
    pub pol_psd: Vec<f64>,
}

/// The gains: current, suggested, and what each predicts.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct GainSuggestion {
    /// The design's (tweeter, woofer) gains.
    pub current: [f64; 2],
    /// The suggested common gains (tweeter, woofer), the woofer's at the design's ratio.
    pub suggested: [f64; 2],
    /// Largest tweeter gain (step [`GAIN_STEP`]) with the identified plant still stable.
    pub max_stable_gain: f64,
    /// Predicted residual over the controlled modes at the current gains, nm RMS.
    pub residual_current_nm: f64,
    /// Predicted residual at the suggested gains, nm RMS.
    pub residual_suggested_nm: f64,
    /// Predicted residual with every mode at its own optimal gain, nm RMS (not storable in a
    /// design file: it holds one gain per mirror).
    pub residual_modal_nm: f64,
    /// The residual the sensor saw (Σ_j var y_j), nm RMS: measured …
    pub sensor_residual_measured_nm: f64,
    /// … and predicted by the model at the current gains (a check of the model).
    pub sensor_residual_predicted_nm: f64,
    /// (tweeter gain, predicted residual nm) over the stable grid.
    #[serde(skip)]
    pub curve: Vec<(f64, f64)>,
}

/// Everything [`identify`] found.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Identification {
    /// Rows in the file.
    pub frames: usize,
    /// Frames used (the longest run of consecutive, unrejected frames, less the skipped ones).
    pub used_frames: usize,
    /// Frame counter of the first frame used.
    pub first_frame: u64,
    /// Frame rate, Hz (the design's).
    pub rate_hz: f64,
    /// Shared modes and isolated tweeter modes analysed.
    pub shared_modes: usize,
    /// Isolated tweeter modes analysed (0 unless C_wt = [I 0] and M_w = I).
    pub isolated_modes: usize,
    /// Woofer lag and delay.
    pub plant: PlantEstimate,
    /// Crossover (|c̄_w/d| = |c_t/d|) measured, Hz.
    pub crossover_measured_hz: Option<f64>,
    /// Crossover of the design, Hz.
    pub crossover_design_hz: Option<f64>,
    /// −3 dB rejection bandwidth measured, Hz.
    pub bandwidth_measured_hz: Option<f64>,
    /// −3 dB rejection bandwidth of the design, Hz.
    pub bandwidth_design_hz: Option<f64>,
    /// The gains.
    pub gains: GainSuggestion,
    /// Per mode (shared first).
    pub modes: Vec<ModeTuning>,
    /// Frequencies of the PSDs and measured transfer functions, Hz.
    #[serde(skip)]
    pub psd_freqs_hz: Vec<f64>,
    /// The transfer functions.
    #[serde(skip)]
    pub transfer: Transfer,
    /// V over β at the estimated D and over D at the estimated β: (value, V) pairs.
    #[serde(skip)]
    pub criterion_slices: [Vec<(f64, f64)>; 2],
}

impl Identification {
    /// The suggested gains with the design's leaks and α, the identified β and delay.
    pub fn suggested_params(&self, design: &LoopParams) -> LoopParams {
        let mut p = *design;
        p.gains.gain_tweeter = self.gains.suggested[0];
        p.gains.gain_woofer = self.gains.suggested[1];
        p
    }

    /// One JSON object (the `--json` output).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("identification serialises")
    }

    /// The per-mode gains of the Gendron–Léna optima for a system of `dims` whose loop runs
    /// `gains`: each identified mode at its [`ModeTuning::optimal_gain`] (a shared mode's woofer
    /// gain at the suggested woofer-to-tweeter ratio, as the common gain scales it), the modes
    /// not identified at the suggested common gains.
    pub fn modal_gains(&self, gains: Gains, dims: Dims) -> ModalGains {
        let suggested = scaled_gains(gains, self.gains.suggested[0]);
        let ratio = if suggested.gain_tweeter > 0.0 {
            suggested.gain_woofer / suggested.gain_tweeter
        } else {
            1.0
        };
        let mut g = ModalGains {
            tweeter: vec![suggested.gain_tweeter; dims.tweeter_modes],
            woofer: vec![suggested.gain_woofer; dims.woofer_modes],
        };
        for m in &self.modes {
            if let Some(t) = g.tweeter.get_mut(m.index) {
                *t = m.optimal_gain;
            }
            if m.shared
                && let Some(w) = g.woofer.get_mut(m.index)
            {
                *w = (m.optimal_gain * ratio).min(4.0);
            }
        }
        g
    }
}

/// What [`apply`] wrote.
#[derive(Clone, Debug)]
pub struct Applied {
    /// The common gains written (`GAIN`, `GAIN_W`).
    pub gains: Gains,
    /// The per-mode gains written, if they passed the stability check.
    pub modal_gains: Option<ModalGains>,
    /// The controllable spectral radius of the closed loop written.
    pub radius: f64,
    /// Why the per-mode gains were not written, when they were not: their check's refusal.
    pub modal_refused: Option<String>,
}

/// `wtao identify --apply`: the design file `design` written again to `out` with the
/// identification's gains, each checked first by the design's own closed-loop stability check
/// (its matrices, β and delay, as `wtao run` makes it): the per-mode gains
/// ([`Identification::modal_gains`]) when `modal` and they are stable, else the suggested common
/// gains alone; refused (nothing written) when those are unstable too.
pub fn apply(design: &Path, out: &Path, id: &Identification, modal: bool) -> Result<Applied> {
    let d = RtDesign::read(design)?;
    let gains = scaled_gains(d.gains, id.gains.suggested[0]);
    let dims = d.matrices.dims()?;
    let check = |modal: Option<&ModalGains>| -> Result<f64> {
        // The check does not depend on the strokes.
        let strokes = Strokes::uniform(Shape::of(dims), 1.0, 1.0);
        let options = RtOptions::new(d.beta, d.delay);
        let rt = RtController::with_modal_gains(&d.matrices, gains, modal, strokes, options)?;
        Ok(match rt.stability() {
            Stability::Stable { radius } => radius,
            _ => f64::NAN,
        })
    };
    let per_mode = id.modal_gains(gains, dims);
    let (modal_gains, radius, modal_refused) = match modal.then(|| check(Some(&per_mode))) {
        Some(Ok(radius)) => (Some(per_mode), radius, None),
        refused => {
            let refused = refused.and_then(|r| r.err()).map(|e| e.to_string());
            let radius = check(None).map_err(|e| {
                Error::invalid(
                    "--apply",
                    design.display(),
                    format!(
                        "the suggested gains {:.3} / {:.3} are refused by the design's stability \
                         check: {e}",
                        gains.gain_tweeter, gains.gain_woofer
                    ),
                )
            })?;
            (None, radius, refused)
        }
    };
    design_file::write_retuned(
        design,
        out,
        &Retune {
            gains,
            identified_beta: id.plant.beta,
            identified_delay: id.plant.delay_frames,
            gain_before: id.gains.current[0],
            modal_gains: modal_gains.as_ref(),
        },
    )?;
    Ok(Applied {
        gains,
        modal_gains,
        radius,
        modal_refused,
    })
}

/// Modal series of a telemetry file: y, t, w per mode (mode-major), see the module docs.
struct Series {
    y: Vec<Vec<f64>>,
    t: Vec<Vec<f64>>,
    w: Vec<Vec<f64>>,
    shared: usize,
    /// Commands before the first frame are zero (a run recorded from frame 0).
    from_rest: bool,
    frames: usize,
    first_frame: u64,
}

/// Identifies the woofer lag and the delay, measures the transfer functions and suggests the
/// gains from the telemetry file `path` (`wtao simulate`'s `telemetry.fits`, `wtao run
/// --telemetry`) of the system with matrices `m` and loop parameters `params`.
pub fn identify(
    path: &std::path::Path,
    m: &Matrices,
    params: &LoopParams,
    options: &Options,
) -> Result<Identification> {
    options.validate()?;
    params.validate()?;
    let s = read_series(path, m, options)?;
    analyse(&s, params, options)
}

fn read_series(path: &std::path::Path, m: &Matrices, options: &Options) -> Result<Series> {
    let d = m.dims()?;
    let (nt, nw) = (d.tweeter_modes, d.woofer_modes);
    // K: the shared modes (M_w C_wt), then the isolated tweeter modes when the basis splits.
    let s = &m.m_w * &m.c_wt;
    let splits = nt > nw && {
        let mut err = 0.0f64;
        for i in 0..nw {
            for j in 0..nt {
                let want = if i == j { 1.0 } else { 0.0 };
                err = err.max((s[(i, j)] - want).abs());
            }
        }
        err < 1e-6
    };
    let n_iso = if splits { nt - nw } else { 0 };
    let k = Mat::from_fn(nw + n_iso, nt, |i, j| {
        if i < nw {
            s[(i, j)]
        } else if j == i {
            1.0
        } else {
            0.0
        }
    });
    let ky = &k * &m.recon;
    let kt = &ky * &m.h_t * crate::modes::left_inverse(m.a_t.as_ref())?;
    let kw = &ky * &m.h_w * crate::modes::left_inverse(m.a_w.as_ref())?;
    let n = nw + n_iso;
    let mut frames: Vec<u64> = vec![];
    let mut good: Vec<bool> = vec![];
    let mut cols: [Vec<Vec<f64>>; 3] = [vec![vec![]; n], vec![vec![]; n], vec![vec![]; n]];
    let (mut sv, mut tv, mut wv) = (vec![0.0; d.slopes], vec![], vec![]);
    let mut out = vec![0.0; n];
    let mut shape_error = None;
    let push = |cols: &mut Vec<Vec<f64>>, out: &[f64]| {
        for (c, &v) in cols.iter_mut().zip(out) {
            c.push(v);
        }
    };
    let info = telemetry::read_fits(path, |r: Record<'_>| {
        if shape_error.is_some() {
            return;
        }
        if r.slopes.len() != d.slopes
            || r.tweeter.len() != d.tweeter_actuators
            || r.woofer.len() != d.woofer_actuators
        {
            shape_error = Some((r.slopes.len(), r.tweeter.len(), r.woofer.len()));
            return;
        }
        let widen = |dst: &mut Vec<f64>, src: &[f32]| {
            dst.clear();
            dst.extend(src.iter().map(|&x| f64::from(x)));
        };
        widen(&mut sv, r.slopes);
        widen(&mut tv, r.tweeter);
        widen(&mut wv, r.woofer);
        let finite = sv.iter().chain(&tv).chain(&wv).all(|x| x.is_finite());
        frames.push(r.frame);
        good.push(finite && r.flags & telemetry::FLAG_REJECTED == 0);
        for (c, (mat, x)) in cols.iter_mut().zip([(&ky, &sv), (&kt, &tv), (&kw, &wv)]) {
            if finite {
                crate::math::mat_vec(&mut out, mat.as_ref(), x, 1.0, false);
            } else {
                out.fill(0.0);
            }
            push(c, &out);
        }
    })?;
    if let Some((s, t, w)) = shape_error {
        return Err(Error::shape(
            format!(
                "telemetry {} (slopes, tweeter, woofer per frame) against the design",
                path.display()
            ),
            format!(
                "({}, {}, {})",
                d.slopes, d.tweeter_actuators, d.woofer_actuators
            ),
            format!("({s}, {t}, {w})"),
        ));
    }
    // The longest run of consecutive, unrejected frames.
    let (mut best, mut start) = ((0usize, 0usize), 0usize);
    for i in 0..=frames.len() {
        let breaks = i == frames.len() || !good[i] || (i > start && frames[i] != frames[i - 1] + 1);
        if breaks {
            if i - start > best.1 - best.0 {
                best = (start, i);
            }
            start = if i < frames.len() && good[i] {
                i
            } else {
                i + 1
            };
        }
    }
    let (a, b) = (best.0 + options.skip_frames.min(best.1 - best.0), best.1);
    if b - a < MIN_FRAMES {
        return Err(Error::invalid(
            format!("telemetry {}", path.display()),
            format!(
                "{} usable frames ({} rows, longest run of consecutive unrejected frames {}, {} skipped)",
                b - a,
                info.rows,
                best.1 - best.0,
                options.skip_frames
            ),
            format!("needs at least {MIN_FRAMES}"),
        ));
    }
    let [y, t, w] = cols.map(|c| c.into_iter().map(|v| v[a..b].to_vec()).collect());
    Ok(Series {
        y,
        t,
        w,
        shared: nw,
        from_rest: frames[a] == 0,
        frames: frames.len(),
        first_frame: frames[a],
    })
}

/// The parts of the correction applied during each frame for woofer lag `beta` and delay `delay`
/// (frames, ≥ 1; fractional delays interpolate linearly): (tweeter t_k-D, woofer w̄_k-D).
fn applied(t: &[f64], w: &[f64], beta: f64, delay: f64, from_rest: bool) -> (Vec<f64>, Vec<f64>) {
    let n = t.len();
    let (pre_t, pre_w) = if from_rest { (0.0, 0.0) } else { (t[0], w[0]) };
    // w̄ after frame k: β w̄_k-1 + (1−β) w_k-1.
    let mut wbar = Vec::with_capacity(n);
    let (mut last_bar, mut last_w) = (pre_w, pre_w);
    for &wk in w {
        let b = beta * last_bar + (1.0 - beta) * last_w;
        wbar.push(b);
        last_bar = b;
        last_w = wk;
    }
    let delay = delay.max(0.0);
    let m = delay.floor() as usize;
    let f = delay - m as f64;
    let at = |x: &[f64], pre: f64, k: usize, back: usize| if k >= back { x[k - back] } else { pre };
    let mut ut = Vec::with_capacity(n);
    let mut uw = Vec::with_capacity(n);
    for k in 0..n {
        ut.push((1.0 - f) * at(t, pre_t, k, m) + f * at(t, pre_t, k, m + 1));
        uw.push((1.0 - f) * at(&wbar, pre_w, k, m) + f * at(&wbar, pre_w, k, m + 1));
    }
    (ut, uw)
}

/// Biased autocovariance r(0..=lags) of `x` about its mean.
fn autocovariance(x: &[f64], lags: usize) -> Vec<f64> {
    let n = x.len();
    let mean = x.iter().sum::<f64>() / n.max(1) as f64;
    let c: Vec<f64> = x.iter().map(|v| v - mean).collect();
    (0..=lags)
        .map(|l| {
            if l >= n {
                0.0
            } else {
                c[..n - l]
                    .iter()
                    .zip(&c[l..])
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
                    / n as f64
            }
        })
        .collect()
}

/// σ²_n = r(0) − (4 r(1) − r(2)) / 3 (white noise at lag 0 only, smooth turbulence), ≥ 0.
fn noise_variance(r: &[f64]) -> f64 {
    (r[0] - (4.0 * r[1] - r[2]) / 3.0).max(0.0)
}

/// The POL series φ̂ = t_k-D + w̄_k-D − y_k of mode `j`, from frame `from` on.
fn pol(s: &Series, j: usize, beta: f64, delay: f64, from: usize) -> Vec<f64> {
    let (ut, uw) = applied(&s.t[j], &s.w[j], beta, delay, s.from_rest);
    (from..s.y[j].len())
        .map(|k| ut[k] + uw[k] - s.y[j][k])
        .collect()
}

/// The order q of the difference whose power measures the POL's roughness (first estimate).
const DIFFERENCE_ORDER: usize = 3;

/// Order p of the AR whitening filter of the POL (refined estimate).
const AR_ORDER: usize = 8;

/// Whitening iterations of the refined estimate.
const WHITENING_ITERATIONS: usize = 6;

/// `x` less its mean.
fn centred(x: &[f64]) -> Vec<f64> {
    let mean = x.iter().sum::<f64>() / x.len().max(1) as f64;
    x.iter().map(|v| v - mean).collect()
}

/// ln of the mean square of the q-th difference (1 − z⁻¹)^q of `x`.
fn roughness(x: &[f64]) -> f64 {
    let mut d = x.to_vec();
    for _ in 0..DIFFERENCE_ORDER {
        d = d.windows(2).map(|w| w[1] - w[0]).collect();
    }
    (d.iter().map(|v| v * v).sum::<f64>() / d.len().max(1) as f64)
        .max(1e-300)
        .ln()
}

/// Least-squares AR(p) coefficients a_1…a_p of `x` (mean removed):
/// min Σ_k (x_k − Σ_i a_i x_k-i)² (the covariance method, unbiased for the near-unit-root
/// poles of turbulence series, unlike Yule–Walker).
fn ar_fit(x: &[f64], order: usize) -> Vec<f64> {
    let c = centred(x);
    let n = c.len();
    let p = order.min(n.saturating_sub(2));
    if p == 0 {
        return vec![];
    }
    // S(i, j) = Σ_k x_k-i x_k-j = S(i−1, j−1) + x_p-i x_p-j − x_N-i x_N-j.
    let mut s = vec![vec![0.0; p + 1]; p + 1];
    for j in 0..=p {
        s[0][j] = (p..n).map(|k| c[k] * c[k - j]).sum();
    }
    for i in 1..=p {
        for j in i..=p {
            s[i][j] = s[i - 1][j - 1] + c[p - i] * c[p - j] - c[n - i] * c[n - j];
        }
    }
    let a_mat = Mat::from_fn(p, p, |i, j| {
        let (i, j) = (i.min(j) + 1, i.max(j) + 1);
        s[i][j]
    });
    let b = Mat::from_fn(p, 1, |i, _| s[0][i + 1]);
    use faer::linalg::solvers::Solve;
    let a = a_mat.partial_piv_lu().solve(&b);
    (0..p)
        .map(|i| a[(i, 0)])
        .map(|v| if v.is_finite() { v } else { 0.0 })
        .collect()
}

/// ln of the mean square of `x` (mean removed) through the whitening filter 1 − Σ a_i z^−i.
fn whitened(x: &[f64], a: &[f64]) -> f64 {
    let c = centred(x);
    let p = a.len();
    let n = c.len();
    let sum: f64 = (p..n)
        .map(|k| {
            let e = c[k]
                - a.iter()
                    .enumerate()
                    .map(|(i, ai)| ai * c[k - 1 - i])
                    .sum::<f64>();
            e * e
        })
        .sum();
    (sum / (n - p).max(1) as f64).max(1e-300).ln()
}

/// Frames of the loop's closing transient fitted, after the first correction arrives, when a
/// run was recorded from rest (measured on the small test system: 8 to 12 frames recover τ and
/// D within 2%, 30 frames bias τ by 20% as the frozen flow moves the turbulence on).
const TRANSIENT_FRAMES: usize = 10;

/// ln of the residual variance of `x` about its least-squares quadratic in k.
fn off_quadratic(x: &[f64]) -> f64 {
    let n = x.len();
    let t: Vec<f64> = (0..n).map(|k| k as f64 / n as f64 - 0.5).collect();
    let a = Mat::from_fn(n, 3, |i, j| t[i].powi(j as i32));
    let b = Mat::from_fn(n, 1, |i, _| x[i]);
    let at = a.transpose();
    use faer::linalg::solvers::Solve;
    let coef = (at * &a).partial_piv_lu().solve(at * &b);
    let r: f64 = (0..n)
        .map(|i| {
            let f: f64 = (0..3).map(|j| coef[(j, 0)] * a[(i, j)]).sum();
            (x[i] - f).powi(2)
        })
        .sum();
    (r / n as f64).max(1e-300).ln()
}

/// The transient criterion: Σ_j ln of the POL's variance about a quadratic in k over the first
/// `frames` frames of a run recorded from rest (the turbulence barely moves while the
/// loop closes on it, while the mirrors move by the whole open-loop wavefront).
fn transient_criterion(
    s: &Series,
    modes: std::ops::Range<usize>,
    frames: usize,
    beta: f64,
    delay: f64,
) -> f64 {
    modes
        .map(|j| {
            let (ut, uw) = applied(&s.t[j], &s.w[j], beta, delay, s.from_rest);
            let x: Vec<f64> = (0..frames.min(s.y[j].len()))
                .map(|k| ut[k] + uw[k] - s.y[j][k])
                .collect();
            off_quadratic(&x)
        })
        .sum()
}

/// The first criterion V(β, D) = Σ_j ln ⟨(Δ³ φ̂_j)²⟩ over the shared modes `modes`.
fn criterion(s: &Series, modes: std::ops::Range<usize>, beta: f64, delay: f64, from: usize) -> f64 {
    modes
        .map(|j| roughness(&pol(s, j, beta, delay, from)))
        .sum()
}

/// The refined criterion V_A(β, D) = Σ_j ln ⟨(A_j φ̂_j)²⟩ with the whitening filters A_j fixed.
fn whitened_criterion(
    s: &Series,
    modes: std::ops::Range<usize>,
    filters: &[Vec<f64>],
    beta: f64,
    delay: f64,
    from: usize,
) -> f64 {
    modes
        .map(|j| whitened(&pol(s, j, beta, delay, from), &filters[j]))
        .sum()
}

/// Largest β searched (τ = 200 frames).
const BETA_MAX: f64 = 0.995;

/// Nelder–Mead on a 2-D function from `x0` with initial steps `step`, within the box `lo..hi`.
fn nelder_mead(
    f: &dyn Fn([f64; 2]) -> f64,
    x0: [f64; 2],
    step: [f64; 2],
    lo: [f64; 2],
    hi: [f64; 2],
) -> [f64; 2] {
    let clamp = |x: [f64; 2]| [x[0].clamp(lo[0], hi[0]), x[1].clamp(lo[1], hi[1])];
    let eval = |x: [f64; 2]| {
        let c = clamp(x);
        f(c)
    };
    let mut pts = [
        clamp(x0),
        clamp([x0[0] + step[0], x0[1]]),
        clamp([x0[0], x0[1] + step[1]]),
    ];
    if pts[1] == pts[0] {
        pts[1] = clamp([x0[0] - step[0], x0[1]]);
    }
    if pts[2] == pts[0] {
        pts[2] = clamp([x0[0], x0[1] - step[1]]);
    }
    let mut v: Vec<f64> = pts.iter().map(|&p| eval(p)).collect();
    for _ in 0..300 {
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
        let (b, m, w) = (idx[0], idx[1], idx[2]);
        let size = (pts[w][0] - pts[b][0]).abs() / step[0].max(1e-12)
            + (pts[w][1] - pts[b][1]).abs() / step[1].max(1e-12);
        if size < 1e-6 || (v[w] - v[b]).abs() < 1e-12 * v[b].abs().max(1.0) {
            break;
        }
        let c = [(pts[b][0] + pts[m][0]) / 2.0, (pts[b][1] + pts[m][1]) / 2.0];
        let along = |t: f64| clamp([c[0] + t * (pts[w][0] - c[0]), c[1] + t * (pts[w][1] - c[1])]);
        let r = along(-1.0);
        let fr = eval(r);
        if fr < v[b] {
            let e = along(-2.0);
            let fe = eval(e);
            if fe < fr {
                pts[w] = e;
                v[w] = fe;
            } else {
                pts[w] = r;
                v[w] = fr;
            }
        } else if fr < v[m] {
            pts[w] = r;
            v[w] = fr;
        } else {
            let k = if fr < v[w] { along(-0.5) } else { along(0.5) };
            let fk = eval(k);
            if fk < v[w].min(fr) {
                pts[w] = k;
                v[w] = fk;
            } else {
                for i in [m, w] {
                    pts[i] = clamp([(pts[i][0] + pts[b][0]) / 2.0, (pts[i][1] + pts[b][1]) / 2.0]);
                    v[i] = eval(pts[i]);
                }
            }
        }
    }
    let best = (0..3).min_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap_or(0);
    pts[best]
}

/// Estimates (β, D) from the criterion over all shared modes (a grid, then Nelder–Mead), and
/// their standard errors from the spread of the estimates of each mode alone:
/// σ = std_j(x_j) / √n_w.
fn estimate_plant(
    s: &Series,
    o: &Options,
    from: usize,
) -> ([f64; 2], [f64; 2], f64, Method, usize) {
    let n = s.shared;
    let d_max = 1.0 + o.max_delay as f64;
    let (lo, hi) = ([0.0, 1.0], [BETA_MAX, d_max]);
    let v = |x: [f64; 2]| criterion(s, 0..n, x[0], x[1], from);
    let mut best = ([0.0, 1.0], f64::INFINITY);
    for i in 0..=(4 * o.max_delay) {
        let d = 1.0 + 0.25 * i as f64;
        for k in 0..=40 {
            // τ from 0 to 200 frames, denser at short τ.
            let b = if k == 0 {
                0.0
            } else {
                (-1.0 / (0.2 * 1.14f64.powi(k))).exp()
            };
            let x = v([b.min(BETA_MAX), d]);
            if x < best.1 {
                best = ([b.min(BETA_MAX), d], x);
            }
        }
    }
    let x = nelder_mead(&v, best.0, [0.02, 0.1], lo, hi);
    let mut x = nelder_mead(&v, x, [0.004, 0.02], lo, hi);
    if s.from_rest {
        // The loop's closing transient: the mirrors move by the whole open-loop wavefront
        // while the turbulence barely moves.
        let frames = TRANSIENT_FRAMES + x[1].ceil() as usize;
        let vt = |y: [f64; 2]| transient_criterion(s, 0..n, frames, y[0], y[1]);
        let mut best = (x, f64::INFINITY);
        for i in 0..=(4 * o.max_delay) {
            let d = 1.0 + 0.25 * i as f64;
            for k in 0..=40 {
                let b = if k == 0 {
                    0.0
                } else {
                    (-1.0 / (0.2 * 1.14f64.powi(k))).exp().min(BETA_MAX)
                };
                let c = vt([b, d]);
                if c < best.1 {
                    best = ([b, d], c);
                }
            }
        }
        let x = nelder_mead(&vt, best.0, [0.01, 0.05], lo, hi);
        let x = nelder_mead(&vt, x, [0.002, 0.01], lo, hi);
        let per_mode: Vec<[f64; 2]> = (0..n)
            .map(|j| {
                let vj = |y: [f64; 2]| transient_criterion(s, j..j + 1, frames, y[0], y[1]);
                nelder_mead(&vj, x, [0.004, 0.02], lo, hi)
            })
            .collect();
        return (
            x,
            standard_errors(&per_mode),
            vt(x),
            Method::Transient,
            frames,
        );
    }
    // Refine: whiten each mode's POL at the current estimate, then minimise with the whitening
    // filters fixed (the command error a wrong plant leaves depends on past frames only, so it
    // is orthogonal to the innovations the true plant's filters leave).
    let mut filters: Vec<Vec<f64>> = vec![];
    for _ in 0..WHITENING_ITERATIONS {
        filters = (0..n)
            .map(|j| ar_fit(&pol(s, j, x[0], x[1], from), AR_ORDER))
            .collect();
        let vw = |y: [f64; 2]| whitened_criterion(s, 0..n, &filters, y[0], y[1], from);
        let next = nelder_mead(&vw, x, [0.02, 0.05], lo, hi);
        let moved = (next[0] - x[0]).abs() + (next[1] - x[1]).abs();
        x = next;
        if moved < 1e-5 {
            break;
        }
    }
    let per_mode: Vec<[f64; 2]> = (0..n)
        .map(|j| {
            let vj = |y: [f64; 2]| whitened_criterion(s, j..j + 1, &filters, y[0], y[1], from);
            nelder_mead(&vj, x, [0.004, 0.02], lo, hi)
        })
        .collect();
    let v0 = whitened_criterion(s, 0..n, &filters, x[0], x[1], from);
    (x, standard_errors(&per_mode), v0, Method::SteadyState, 0)
}

/// The standard errors of the mean of per-mode estimates, σ = std_j / √n.
fn standard_errors(per_mode: &[[f64; 2]]) -> [f64; 2] {
    let n = per_mode.len();
    if n < 2 {
        return [f64::NAN, f64::NAN];
    }
    let se = |i: usize| {
        let m = per_mode.iter().map(|p| p[i]).sum::<f64>() / n as f64;
        let var = per_mode.iter().map(|p| (p[i] - m).powi(2)).sum::<f64>() / (n - 1) as f64;
        (var / n as f64).sqrt()
    };
    [se(0), se(1)]
}

/// Which part of the telemetry pinned the plant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The loop's closing transient of a run recorded from frame 0 (rest).
    Transient,
    /// The steady state only: the smoothness and whitening priors (unreliable, see the module
    /// docs; the gains are then tuned on the design's plant).
    SteadyState,
}

/// An isolated tweeter mode's rejection e/d = 1 / (1 + g z^−D / (1 − γ z^−1)) at `freqs`.
fn isolated_rejection(gain: f64, gamma: f64, delay: usize, rate: f64, freqs: &[f64]) -> Vec<c64> {
    freqs
        .iter()
        .map(|&f| {
            let zi = c64::cis(-2.0 * std::f64::consts::PI * f / rate);
            let l = zi.powi(delay as i32 + 1) * gain / (c64::new(1.0, 0.0) - zi * gamma);
            c64::new(1.0, 0.0) / (c64::new(1.0, 0.0) + l)
        })
        .collect()
}

/// σ²_res = Σ_f (|E|² S_φ + |1 − E|² S_n) Δf (Gendron & Léna 1994).
fn residual_variance(e: &[c64], turbulence: &[f64], noise_psd: f64, df: f64) -> f64 {
    e.iter()
        .zip(turbulence)
        .map(|(e, s)| {
            let n = c64::new(1.0, 0.0) - e;
            (e.norm_sqr() * s + n.norm_sqr() * noise_psd) * df
        })
        .sum()
}

/// The loop parameters with tweeter gain `g` (the woofer's at the design's ratio).
fn with_gain(p: &LoopParams, g: f64) -> LoopParams {
    let mut q = *p;
    let ratio = if p.gains.gain_tweeter > 0.0 {
        p.gains.gain_woofer / p.gains.gain_tweeter
    } else {
        1.0
    };
    q.gains.gain_tweeter = g;
    q.gains.gain_woofer = (g * ratio).min(MAX_GAIN);
    q
}

/// The rejection of a shared mode (`shared`) or an isolated mode for the loop `p`.
fn rejection(p: &LoopParams, shared: bool, freqs: &[f64]) -> Result<Vec<c64>> {
    Ok(if shared {
        shared_mode_frequency_response(p, freqs)?
            .into_iter()
            .map(|pt| pt.rejection)
            .collect()
    } else {
        isolated_rejection(
            p.gains.gain_tweeter,
            p.gains.gamma_tweeter,
            p.delay,
            p.rate_hz,
            freqs,
        )
    })
}

fn analyse(s: &Series, design: &LoopParams, o: &Options) -> Result<Identification> {
    let rate = design.rate_hz;
    let period = 1.0 / rate;
    let from = if s.from_rest {
        o.max_delay + 2
    } else {
        200.min(s.y[0].len() / 5)
    };
    let (x, sigma, v0, method, window) = estimate_plant(s, o, from);
    let (beta, delay) = (x[0], x[1]);
    let tau = |b: f64| if b > 0.0 { -period / b.ln() } else { 0.0 };
    let tau_sigma = if beta > 0.0 {
        sigma[0] * period / (beta * beta.ln().powi(2))
    } else {
        f64::NAN
    };
    let extra = ((delay - 1.0).round().max(0.0) as usize).min(o.max_delay);
    let plant = PlantEstimate {
        beta,
        beta_sigma: sigma[0],
        tau_s: tau(beta),
        tau_sigma_s: tau_sigma,
        delay_frames: delay,
        delay_sigma_frames: sigma[1],
        delay_s: delay * period,
        extra_delay_frames: extra,
        design_beta: design.beta,
        design_tau_s: tau(design.beta),
        design_extra_delay_frames: design.delay,
        criterion: v0,
        method,
    };
    // The loop as identified: the design's law on the identified plant.
    // The loop the gains are tuned on: the identified plant when the closing transient pinned
    // it, the design's otherwise (the steady-state priors are not trusted that far).
    let mut identified = *design;
    if method == Method::Transient {
        identified.beta = beta.min(BETA_MAX);
        identified.delay = extra;
    }

    let n_modes = s.y.len();
    let len = s.y[0].len() - from;
    let welch = Welch::new(len);
    let freqs = welch.freqs(rate);
    let nf = freqs.len();
    let df = rate / welch.l as f64;
    let zero = c64::new(0.0, 0.0);
    let (mut s_pp, mut s_pe, mut s_pt, mut s_pw) = (
        vec![zero; nf],
        vec![zero; nf],
        vec![zero; nf],
        vec![zero; nf],
    );
    let mut modes = Vec::with_capacity(n_modes);
    let mut noise_psd = Vec::with_capacity(n_modes);
    let mut turbulence = Vec::with_capacity(n_modes);
    let mut sensor_measured = 0.0;
    for j in 0..n_modes {
        let (ut, uw) = applied(&s.t[j], &s.w[j], beta, delay, s.from_rest);
        let y = &s.y[j][from..];
        let (ut, uw) = (&ut[from..], &uw[from..]);
        let p: Vec<f64> = (0..len).map(|k| ut[k] + uw[k] - y[k]).collect();
        let r = autocovariance(&p, 2);
        let sn = noise_variance(&r);
        let seg_p = welch.segments(&p);
        let mut psd = vec![zero; nf];
        welch.accumulate(&seg_p, &seg_p, rate, &mut psd);
        let psd: Vec<f64> = psd.iter().map(|c| c.re).collect();
        sensor_measured += autocovariance(y, 0)[0];
        if j < s.shared {
            let e: Vec<f64> = y.iter().map(|v| -v).collect();
            for (series, acc) in [(e.as_slice(), &mut s_pe), (ut, &mut s_pt), (uw, &mut s_pw)] {
                welch.accumulate(&seg_p, &welch.segments(series), rate, acc);
            }
            for (a, b) in s_pp.iter_mut().zip(&psd) {
                *a += c64::new(*b, 0.0);
            }
        }
        let n_psd = 2.0 * sn / rate;
        turbulence.push(
            psd.iter()
                .map(|v| (v - n_psd).max(0.0))
                .collect::<Vec<f64>>(),
        );
        noise_psd.push(n_psd);
        modes.push(ModeTuning {
            index: j,
            shared: j < s.shared,
            pol_variance: r[0],
            noise_variance: sn,
            optimal_gain: 0.0,
            residual_current: 0.0,
            residual_suggested: 0.0,
            residual_optimal: 0.0,
            pol_psd: psd,
        });
    }
    let ratio = |a: &[c64]| -> Vec<c64> { a.iter().zip(&s_pp).map(|(x, p)| *x / *p).collect() };
    let (he, ht, hw) = (ratio(&s_pe), ratio(&s_pt), ratio(&s_pw));
    let measured: Vec<FrequencyPoint> = (0..nf)
        .map(|k| FrequencyPoint {
            freq_hz: freqs[k],
            rejection: he[k],
            woofer: hw[k],
            tweeter: ht[k],
        })
        .collect();
    let transfer = Transfer {
        design: shared_mode_frequency_response(design, &freqs)?,
        identified: shared_mode_frequency_response(&identified, &freqs)?,
        measured,
    };

    // Gendron–Léna over the stable gain grid, on the identified plant.
    let cost = |j: usize, e_shared: &[c64], e_iso: &[c64]| {
        let e = if modes[j].shared { e_shared } else { e_iso };
        residual_variance(e, &turbulence[j], noise_psd[j], df)
    };
    let mut grid: Vec<(f64, Vec<f64>)> = vec![];
    let mut g = GAIN_STEP;
    while GAIN.contains(g) {
        let p = with_gain(&identified, g);
        if !ModalStability::new(&p)?.stable() {
            break;
        }
        let es = rejection(&p, true, &freqs)?;
        let ei = rejection(&p, false, &freqs)?;
        grid.push((g, (0..n_modes).map(|j| cost(j, &es, &ei)).collect()));
        g += GAIN_STEP;
    }
    if grid.is_empty() {
        return Err(Error::invalid(
            "identified loop",
            format!("β = {beta:.4}, delay {extra}"),
            format!("is unstable at every gain from {GAIN_STEP}: nothing to suggest"),
        ));
    }
    let total = |c: &[f64]| c.iter().sum::<f64>();
    let best = grid
        .iter()
        .min_by(|a, b| total(&a.1).total_cmp(&total(&b.1)))
        .expect("grid is not empty");
    let current_p = {
        let mut p = identified;
        p.gains = design.gains;
        p
    };
    let es = rejection(&current_p, true, &freqs)?;
    let ei = rejection(&current_p, false, &freqs)?;
    let current: Vec<f64> = (0..n_modes).map(|j| cost(j, &es, &ei)).collect();
    let mut sensor_predicted = 0.0;
    for (j, m) in modes.iter_mut().enumerate() {
        let (g_j, r_j) = grid
            .iter()
            .map(|(g, c)| (*g, c[j]))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("grid is not empty");
        m.optimal_gain = g_j;
        m.residual_optimal = r_j;
        m.residual_current = current[j];
        m.residual_suggested = best.1[j];
        // The sensor sees y = −E (φ + n): its variance at the current gains.
        let e = if m.shared { &es } else { &ei };
        sensor_predicted += e
            .iter()
            .zip(&turbulence[j])
            .map(|(e, t)| e.norm_sqr() * (t + noise_psd[j]) * df)
            .sum::<f64>();
    }
    let nm = |v: f64| v.max(0.0).sqrt() * 1e9;
    let suggested = with_gain(design, best.0).gains;
    let gains = GainSuggestion {
        current: [design.gains.gain_tweeter, design.gains.gain_woofer],
        suggested: [suggested.gain_tweeter, suggested.gain_woofer],
        max_stable_gain: grid.last().map_or(0.0, |g| g.0),
        residual_current_nm: nm(total(&current)),
        residual_suggested_nm: nm(total(&best.1)),
        residual_modal_nm: nm(modes.iter().map(|m| m.residual_optimal).sum()),
        sensor_residual_measured_nm: nm(sensor_measured),
        sensor_residual_predicted_nm: nm(sensor_predicted),
        curve: grid.iter().map(|(g, c)| (*g, nm(total(c)))).collect(),
    };
    // The criterion's slices through the estimate, for the plot.
    let crit = |b: f64, d: f64| match method {
        Method::Transient => transient_criterion(s, 0..s.shared, window, b, d),
        // The refined criterion's filters are gone; the first one shows the landscape.
        Method::SteadyState => criterion(s, 0..s.shared, b, d, from),
    };
    let slice_b = (0..=60)
        .map(|i| {
            let b = (beta - 0.15 + 0.005 * i as f64).clamp(0.0, BETA_MAX);
            (b, crit(b, delay))
        })
        .collect();
    let d_max = 1.0 + o.max_delay as f64;
    let slice_d = (0..=(o.max_delay * 10))
        .map(|i| {
            let d = (1.0 + 0.1 * i as f64).min(d_max);
            (d, crit(beta, d))
        })
        .collect();
    Ok(Identification {
        frames: s.frames,
        used_frames: len,
        first_frame: s.first_frame + from as u64,
        rate_hz: rate,
        shared_modes: s.shared,
        isolated_modes: n_modes - s.shared,
        crossover_measured_hz: crossover_hz(&transfer.measured),
        crossover_design_hz: crossover_hz(&transfer.design),
        bandwidth_measured_hz: rejection_bandwidth_hz(&transfer.measured),
        bandwidth_design_hz: rejection_bandwidth_hz(&transfer.design),
        plant,
        gains,
        modes,
        psd_freqs_hz: freqs,
        transfer,
        criterion_slices: [slice_b, slice_d],
    })
}

/// Gains with the suggested common value, for a design's stability check: the design's `gains`
/// with the tweeter's set to `gain` and the woofer's at their ratio.
pub fn scaled_gains(gains: Gains, gain: f64) -> Gains {
    let p = LoopParams {
        gains,
        beta: 0.0,
        delay: 0,
        rate_hz: 1.0,
    };
    with_gain(&p, gain).gains
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::law::{Controller, Gains};
    use crate::control::plant::Plant;
    use crate::control::stability::StateSpace;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn params(beta: f64, delay: usize, gain: f64) -> LoopParams {
        LoopParams {
            gains: Gains::paper(0.82, 0.99, gain),
            beta,
            delay,
            rate_hz: 1000.0,
        }
    }

    /// `modes` independent shared modes closed by the real controller and plant: a smooth
    /// disturbance (white noise low-passed twice at pole 0.97) and white measurement noise.
    fn closed_loop(p: &LoopParams, modes: usize, frames: usize, noise: f64, seed: u64) -> Series {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let white = Normal::new(0.0, 1.0).unwrap();
        let (mut y, mut t, mut w) = (vec![], vec![], vec![]);
        for _ in 0..modes {
            let mut c = Controller::new(&Matrices::shared_mode(), p.gains).unwrap();
            let mut plant = Plant::new(1, 1, p.beta, p.delay).unwrap();
            let (mut x1, mut d) = (0.0, 0.0);
            // The turbulence is there before the loop closes (the transient of frame 0 on).
            for _ in 0..2000 {
                x1 = 0.97 * x1 + 0.03 * white.sample(&mut rng);
                d = 0.97 * d + 0.03 * x1;
            }
            let (mut ys, mut ts, mut ws) = (vec![], vec![], vec![]);
            for _ in 0..frames {
                x1 = 0.97 * x1 + 0.03 * white.sample(&mut rng);
                d = 0.97 * d + 0.03 * x1;
                let applied = plant.applied_tweeter()[0] + plant.applied_woofer()[0];
                let s = applied - d + noise * white.sample(&mut rng);
                let cmd = c.step(&[s]).unwrap();
                let (ct, cw) = (cmd.tweeter[0], cmd.woofer[0]);
                plant.advance(&[ct], &[cw]);
                ys.push(s);
                ts.push(ct);
                ws.push(cw);
            }
            y.push(ys);
            t.push(ts);
            w.push(ws);
        }
        Series {
            y,
            t,
            w,
            shared: modes,
            from_rest: true,
            frames,
            first_frame: 0,
        }
    }

    #[test]
    fn a_synthetic_lag_and_delay_are_recovered_from_the_closing_transient() {
        for (tau_frames, delay) in [(5.0, 0usize), (2.0, 1), (10.0, 2)] {
            let p = params((-1.0f64 / tau_frames).exp(), delay, 0.4);
            let s = closed_loop(&p, 6, 3000, 0.0, 7);
            let e = analyse(&s, &p, &Options::default()).unwrap().plant;
            assert_eq!(e.method, Method::Transient);
            let tau = e.tau_s * 1e3;
            assert!(
                (tau - tau_frames).abs() < 0.05 * tau_frames,
                "τ {tau}: {e:?}"
            );
            let want = 1.0 + delay as f64;
            assert!((e.delay_frames - want).abs() < 0.05 * want, "{e:?}");
            assert_eq!(e.extra_delay_frames, delay);
            // The truth within 3σ of the per-mode spread.
            assert!((e.beta - p.beta).abs() < 3.0 * e.beta_sigma, "{e:?}");
        }
    }

    /// The limit of the module documentation: with a free AR disturbance model (refitted at each
    /// plant) the innovation variance of the POL hardly depends on the plant.
    #[test]
    fn a_free_disturbance_model_cannot_tell_plants_apart() {
        let p = params(0.82, 0, 0.4);
        let s = closed_loop(&p, 4, 3000, 0.0, 2);
        let free = |beta: f64, delay: f64| -> f64 {
            (0..4)
                .map(|j| {
                    let x = pol(&s, j, beta, delay, 6);
                    whitened(&x, &ar_fit(&x, 16))
                })
                .sum()
        };
        let truth = free(0.82, 1.0);
        for (b, d) in [(0.3, 1.0), (0.95, 1.0), (0.82, 1.5)] {
            // ln σ² moves by less than 0.01 per mode (1 %), against units between plants under
            // the smoothness prior.
            let v = free(b, d);
            assert!((v - truth).abs() < 0.04, "β {b}, D {d}: {v} vs {truth}");
        }
        let rough = |b: f64, d: f64| criterion(&s, 0..4, b, d, 6);
        assert!(rough(0.82, 1.5) - rough(0.82, 1.0) > 0.5);
    }

    #[test]
    fn measured_transfer_functions_follow_the_model() {
        let p = params(0.82, 0, 0.4);
        let s = closed_loop(&p, 8, 4096, 0.0, 11);
        let id = analyse(&s, &p, &Options::default()).unwrap();
        let tr = &id.transfer;
        for (m, d) in tr.measured.iter().zip(&tr.design) {
            // Where the disturbance has power (below ~50 Hz here) the estimate is tight.
            if m.freq_hz < 50.0 {
                for (a, b, what) in [
                    (m.rejection, d.rejection, "e/d"),
                    (m.woofer, d.woofer, "woofer"),
                ] {
                    let err = (a - b).norm() / b.norm().max(0.05);
                    assert!(err < 0.2, "{what} at {} Hz: {a:?} vs {b:?}", m.freq_hz);
                }
            }
            let sum = m.rejection + m.woofer + m.tweeter;
            assert!((sum - c64::new(1.0, 0.0)).norm() < 1e-9);
        }
        let (xm, xd) = (
            id.crossover_measured_hz.unwrap(),
            id.crossover_design_hz.unwrap(),
        );
        assert!((xm - xd).abs() < 0.15 * xd, "crossover {xm} vs {xd}");
    }

    #[test]
    fn noise_is_separated_from_turbulence_and_lowers_the_gains() {
        let p = params(0.82, 0, 0.4);
        let quiet = analyse(&closed_loop(&p, 4, 4096, 0.0, 5), &p, &Options::default()).unwrap();
        let noisy = analyse(&closed_loop(&p, 4, 4096, 0.05, 5), &p, &Options::default()).unwrap();
        for (q, n) in quiet.modes.iter().zip(&noisy.modes) {
            assert!(q.noise_variance < 5e-3 * 0.05f64.powi(2), "{q:?}");
            let ratio = n.noise_variance / 0.05f64.powi(2);
            assert!(
                (ratio - 1.0).abs() < 0.1,
                "noise variance {ratio} of the truth"
            );
            assert!(n.optimal_gain < q.optimal_gain, "{n:?} vs {q:?}");
        }
        assert!(noisy.gains.suggested[0] < quiet.gains.suggested[0]);
        assert!(noisy.gains.residual_suggested_nm <= noisy.gains.residual_current_nm);
        // The model predicts the residual the sensor saw.
        for id in [&quiet, &noisy] {
            let (m, p) = (
                id.gains.sensor_residual_measured_nm,
                id.gains.sensor_residual_predicted_nm,
            );
            assert!((m - p).abs() < 0.1 * m, "sensor residual {m} vs model {p}");
        }
    }

    /// Random-walk turbulence (increments of variance q) and white noise σ² on an integrator
    /// with one frame of delay: e_k+1 = (1 − g) e_k + w_k+1 + g n_k, so
    /// σ²_res(g) = (q + g²σ²) / (g (2 − g)), least at g* = (−q + √(q² + 4qσ²)) / (2σ²).
    #[test]
    fn gendron_lena_matches_the_closed_form_integrator() {
        let (q, noise, rate) = (1.0, 4.0, 1000.0);
        let l = 1 << 14;
        let freqs: Vec<f64> = (1..=l / 2).map(|k| k as f64 * rate / l as f64).collect();
        let df = rate / l as f64;
        let turbulence: Vec<f64> = freqs
            .iter()
            .map(|&f| {
                let zi = c64::cis(-2.0 * std::f64::consts::PI * f / rate);
                2.0 * q / rate / (c64::new(1.0, 0.0) - zi).norm_sqr()
            })
            .collect();
        let closed = |g: f64| (q + g * g * noise) / (g * (2.0 - g));
        let mut best = (0.0, f64::INFINITY);
        for i in 1..400 {
            let g = GAIN_STEP * i as f64;
            let e = isolated_rejection(g, 1.0, 0, rate, &freqs);
            let v = residual_variance(&e, &turbulence, 2.0 * noise / rate, df);
            if g > 0.05 && g < 1.5 {
                assert!(
                    (v - closed(g)).abs() < 5e-3 * closed(g),
                    "g {g}: {v} vs {}",
                    closed(g)
                );
            }
            if v < best.1 {
                best = (g, v);
            }
        }
        let g_star = (-q + (q * q + 4.0 * q * noise).sqrt()) / (2.0 * noise);
        assert!((best.0 - g_star).abs() <= GAIN_STEP, "{best:?} vs {g_star}");
    }

    #[test]
    fn isolated_rejection_is_the_state_space_models() {
        for (g, gamma, d) in [(0.4, 0.99, 0usize), (0.7, 1.0, 2)] {
            let p = LoopParams {
                gains: Gains::paper(0.5, gamma, g),
                beta: 0.5,
                delay: d,
                rate_hz: 1000.0,
            };
            let ss = StateSpace::isolated_mode(&p).unwrap();
            let t = ss.closed_loop();
            let n = t.nrows();
            for f in [1.0, 37.0, 210.0, 499.0] {
                let z = c64::cis(2.0 * std::f64::consts::PI * f / 1000.0);
                let a = Mat::<c64>::from_fn(n, n, |r, c| {
                    let tv = c64::new(t[(r, c)], 0.0);
                    if r == c { z - tv } else { -tv }
                });
                let gm = Mat::<c64>::from_fn(n, 1, |r, _| c64::new(ss.g[(r, 0)], 0.0));
                use faer::linalg::solvers::Solve;
                let x = a.partial_piv_lu().solve(&gm);
                let cx: c64 = (0..n).map(|j| x[(j, 0)] * ss.c[(0, j)]).sum();
                let want = c64::new(1.0, 0.0) + cx;
                let got = isolated_rejection(g, gamma, d, 1000.0, &[f])[0];
                assert!((got - want).norm() < 1e-10, "{f} Hz: {got:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn bad_options_are_refused_by_name() {
        let o = Options {
            max_delay: 65,
            ..Options::default()
        };
        assert!(
            o.validate()
                .unwrap_err()
                .to_string()
                .starts_with("max-delay")
        );
    }
}
