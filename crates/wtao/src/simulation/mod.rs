//! The closed loop through turbulence, frame by frame: what the paper claims happens on sky.
//!
//! One frame k (DESIGN.md's timing: the state before frame 0 is zero):
//!
//! ```text
//! d_k  = atmosphere at t = kT                          (optical path, m, on the pupil points)
//! e_k  = d_k − R_t a_t,applied − R_w ā_w,applied        the residual (R: OPD influence, ×2 inside)
//! s_k  = G (−e_k) + n_k                                  slopes of the correction minus d_k
//! a_t,k, a_w,k = law(s_k)                                one step of the chosen Strategy,
//! clip a_t,k, a_w,k to stroke, in the integrator state   by the real-time controller (f32)
//! plant: woofer lag β, d extra frames of delay           what is applied during frame k+1
//! ```
//!
//! The law is run by [`crate::rtc::RtController`], the controller a bench runs: the
//! [`crate::control::law::FoldedLaw`] of the strategy in f32, one stacked product per frame, the
//! clip to each actuator's stroke in the integrators' state (anti-windup, counted per mirror),
//! and its guards (a non-finite frame is rejected and the commands held).
//!
//! The sensor is the geometric Shack-Hartmann of the design with Gaussian slope noise of the
//! configured RMS, or, given [`Options::lenslets`], the diffractive one of
//! [`crate::sensing::diffractive`] (spots on a detector, photon and read noise, centroiding) read
//! through the same reconstructor. Metrics are taken over the frames after `settle_frames`:
//!
//! - the residual wavefront RMS (piston removed) per frame, and its quadratic mean;
//! - Strehl at the science wavelength, by Maréchal (exp(−σ²) of the mean residual variance) and
//!   from the long-exposure PSF ([`crate::optics::psf`]) of the residual;
//! - the stroke each mirror uses, as a fraction of its limit: the peak over actuators and frames,
//!   and the RMS over actuators and frames; clipped actuator-frames over all actuator-frames;
//! - the shared modes (the woofer's modes): their coefficients on each mirror, c_w = A_w† ā_w
//!   (the woofer as applied) and c_t = M_w C_wt A_t† a_t (the tweeter's share of the same modes);
//!   the woofer's fraction of their variance Σ⟨c_w²⟩ / (Σ⟨c_w²⟩ + Σ⟨c_t²⟩); their temporal power
//!   spectra on each mirror; and the **fighting** amplitude below.
//!
//! **Fighting.** The fighting mode is the state in which the two mirrors hold a shared mode in
//! opposite directions, changing nothing the sensor sees; it is unreachable from the slopes, so it
//! is only excited when something breaks the linear law (a clip). It is measured from the
//! controller's state, per shared mode j, through the mode's left eigenvector (its modal
//! coordinate evolves as z_k = γ z_k-1 with no input), scaled to metres on each mirror:
//!
//! ```text
//! woofer-tweeter   z = (α−γ) c_t + (γ−1) c_w + v,   f = z / (2γ − α − 1)   (γ = γ_t)
//! naive-split      f = (c_w − c_t) / 2
//! static-split     f = c_t        (the tweeter's shared content, never driven)
//! tweeter-only     f = 0        (and open loop)
//! ```
//!
//! with c_t = M_w C_wt A_t† a_t,k and c_w = A_w† a_w,k the commands' shared-mode coefficients and
//! v the crossover state. The amplitude is √(Σ_j f_j²). It is 0 (to the f32 rounding of the
//! state, about 1e-7 of the commands) while nothing clips and the leaks are equal; for the
//! woofer-tweeter law with γ = 1 it is the paper's invariant v_k = (1−α) c_t,k. With unequal leaks
//! it is a diagnostic, not an invariant.

mod exposure;
pub mod live;
pub mod report;
pub mod run;

use std::ops::ControlFlow;
use std::time::Instant;

use faer::{Mat, Par};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::atmosphere::{Atmosphere, AtmosphereConfig, Layer, VonKarman};
use crate::control::law::Strategy;
use crate::control::plant::Plant;
use crate::design::Design;
use crate::math::mat_vec;
use crate::optics::mirror::Mirror;
use crate::optics::misregistration::{BenchFaults, MirrorFaults};
use crate::optics::psf::Imager;
use crate::rtc::RtController;
use crate::sensing::diffractive::{DiffractiveShackHartmann, Lenslets, LensletsConfig};
use crate::spectrum::{welch_frequencies, welch_sum};
use crate::{Error, Result};
use exposure::Exposure;

/// Outer scale used when the configuration asks for pure Kolmogorov turbulence (`l0_m = inf`):
/// the infinite screens need a finite one; at 1 km it is Kolmogorov on any telescope.
pub const KOLMOGOROV_OUTER_SCALE_M: f64 = 1e3;

/// How a run is set up, besides the design and the atmosphere.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Options {
    /// Frames to run (> settle_frames).
    pub frames: usize,
    /// Frames left out of the statistics while the loop closes.
    pub settle_frames: usize,
    /// How the two mirrors share the modes ([`Strategy::OpenLoop`]: they stay flat).
    pub strategy: Strategy,
    /// Threads for one run: above 1, the tweeter's surface is formed beside the atmosphere and
    /// the woofer in each frame (rayon::join, in the caller's pool) and the law is folded on
    /// faer's parallel path. The control law itself runs on one thread.
    pub threads: usize,
    /// Seed of the slope noise (the atmosphere has its own in [`AtmosphereConfig::seed`]).
    pub seed: u64,
    /// Additive slope noise, RMS per slope, radians.
    pub slope_noise_rad: f64,
    /// Wavelength of the science image (Strehl, PSF), metres.
    pub science_wavelength_m: f64,
    /// Add every n-th settled frame to the long-exposure PSF (≥ 1).
    pub psf_every: usize,
    /// PSF samples per λ/D (2 = Nyquist).
    pub psf_oversampling: usize,
    /// The diffractive sensor's camera; `None`: the geometric sensor.
    pub lenslets: Option<Lenslets>,
    /// A seeing burst during the run, if any.
    pub burst: Option<Burst>,
    /// Storage of the real-time controller's stacked matrix (f32 accumulation either way).
    pub precision: crate::rtc::kernel::Precision,
}

/// A seeing burst: from frame `start`, for `frames` frames, the Fried parameter drops to
/// `r0_m`: the turbulence's optical path is scaled by (r0 / r0_burst)^(5/6) (same screens, the
/// Kolmogorov structure function D(r) = 6.88 (r/r0)^(5/3) at the burst's r0).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Burst {
    /// r0 during the burst, m at 500 nm.
    pub r0_m: f64,
    /// First frame of the burst.
    pub start: usize,
    /// Frames it lasts.
    pub frames: usize,
}

impl Burst {
    /// Parses `R0:START_S:DURATION_S` (m, s, s) at `rate_hz`; errors name `flag`.
    pub fn parse(flag: &str, text: &str, rate_hz: f64) -> Result<Burst> {
        let form = "must be R0:START:DURATION (m at 500 nm, s, s), e.g. 0.03:1.0:0.5";
        let v: Vec<f64> = text
            .split(':')
            .map(|t| t.trim().parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| Error::invalid(flag, text, form))?;
        let [r0_m, start_s, duration_s] = v[..] else {
            return Err(Error::invalid(flag, text, form));
        };
        let (lo, hi) = crate::atmosphere::R0_RANGE_M;
        if !(r0_m >= lo && r0_m <= hi) {
            return Err(Error::invalid(
                flag,
                text,
                format!("its r0 must be from {lo} to {hi} m"),
            ));
        }
        if !(start_s >= 0.0 && duration_s > 0.0 && (start_s + duration_s).is_finite()) {
            return Err(Error::invalid(
                flag,
                text,
                "its start must be >= 0 s and its duration > 0 s",
            ));
        }
        Ok(Burst {
            r0_m,
            start: (start_s * rate_hz).round() as usize,
            frames: ((duration_s * rate_hz).round() as usize).max(1),
        })
    }

    /// The factor on the optical path at frame `k` of a run at `r0_m`.
    fn scale(&self, k: usize, r0_m: f64) -> f64 {
        if (self.start..self.start + self.frames).contains(&k) {
            (r0_m / self.r0_m).powf(5.0 / 6.0)
        } else {
            1.0
        }
    }
}

/// How the loop came back from a [`Burst`] (`summary.json` `"burst"`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Recovery {
    /// The burst.
    pub burst: Burst,
    /// Residual RMS over the settled frames before the burst (at most 500), nm.
    pub residual_before_nm: f64,
    /// Residual RMS during the burst, nm.
    pub residual_during_nm: f64,
    /// Frames after the burst until the residual, averaged over the next
    /// [`Recovery::WINDOW`] frames, is back within 10% of its level before; `None` if never.
    pub frames_to_recover: Option<usize>,
    /// Actuator-frames clipped during the burst (both mirrors).
    pub clipped_during: usize,
    /// Actuator-frames clipped from the recovery to the end of the run (both mirrors).
    pub clipped_after: usize,
}

impl Recovery {
    /// Frames of the moving RMS that decides the recovery.
    pub const WINDOW: usize = 20;

    /// The recovery from `burst` in `frames`, or `None` when the run has no settled frame before
    /// it or ends during it.
    pub fn measure(frames: &[FrameStats], burst: Burst, settle: usize) -> Option<Recovery> {
        let end = burst.start + burst.frames;
        if burst.start <= settle || end >= frames.len() {
            return None;
        }
        let quad = |f: &[FrameStats]| {
            (f.iter().map(|s| s.residual_rms_m.powi(2)).sum::<f64>() / f.len() as f64).sqrt()
        };
        let before = quad(&frames[settle.max(burst.start.saturating_sub(500))..burst.start]);
        let clipped = |f: &[FrameStats]| -> usize {
            f.iter().map(|s| s.tweeter_clipped + s.woofer_clipped).sum()
        };
        let back = (end..frames.len().saturating_sub(Self::WINDOW))
            .find(|&k| quad(&frames[k..k + Self::WINDOW]) <= 1.1 * before);
        Some(Recovery {
            burst,
            residual_before_nm: before * 1e9,
            residual_during_nm: quad(&frames[burst.start..end]) * 1e9,
            frames_to_recover: back.map(|k| k - end),
            clipped_during: clipped(&frames[burst.start..end]),
            clipped_after: back.map_or(0, |k| clipped(&frames[k..])),
        })
    }
}

impl Options {
    /// `frames` frames of the paper's law, 200 (or a tenth of the run) to settle, 1.65 µm science
    /// image sampled at Nyquist from every 5th frame, no slope noise.
    pub fn new(frames: usize) -> Options {
        Options {
            frames,
            settle_frames: 200.min(frames / 10),
            strategy: Strategy::WooferTweeter,
            threads: 1,
            seed: 1,
            slope_noise_rad: 0.0,
            science_wavelength_m: 1.65e-6,
            psf_every: 5,
            psf_oversampling: 2,
            lenslets: None,
            burst: None,
            precision: crate::rtc::kernel::Precision::F32,
        }
    }

    fn validate(&self) -> Result<()> {
        if self.frames == 0 || self.settle_frames >= self.frames {
            return Err(Error::invalid(
                "frames",
                self.frames,
                format!(
                    "must be more than the {} frames left to settle",
                    self.settle_frames
                ),
            ));
        }
        if self.psf_every == 0 {
            return Err(Error::invalid("psf_every", 0, "must be >= 1"));
        }
        if !(self.slope_noise_rad.is_finite() && self.slope_noise_rad >= 0.0) {
            return Err(Error::invalid(
                "slope noise",
                self.slope_noise_rad,
                "must be finite and >= 0 radians",
            ));
        }
        Ok(())
    }
}

/// What one frame measured.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameStats {
    /// Residual wavefront RMS, piston removed, metres.
    pub residual_rms_m: f64,
    /// Uncorrected wavefront RMS, piston removed, metres.
    pub open_loop_rms_m: f64,
    /// Largest |command| / stroke over the tweeter's actuators.
    pub tweeter_peak_fraction: f64,
    /// Largest |command| / stroke over the woofer's actuators.
    pub woofer_peak_fraction: f64,
    /// RMS of command / stroke over the tweeter's actuators.
    pub tweeter_rms_fraction: f64,
    /// RMS of command / stroke over the woofer's actuators.
    pub woofer_rms_fraction: f64,
    /// Tweeter actuators clipped this frame.
    pub tweeter_clipped: usize,
    /// Woofer actuators clipped this frame.
    pub woofer_clipped: usize,
    /// Fighting amplitude on the shared modes, metres RMS of optical path.
    pub fighting_m: f64,
    /// The controller rejected this frame (a non-finite slope or result): the commands held.
    pub rejected: bool,
}

/// The frame just run, borrowed from the simulation (for telemetry).
#[derive(Clone, Copy, Debug)]
pub struct FrameView<'a> {
    /// Frame index k.
    pub frame: usize,
    /// The slopes s_k given to the controller (radians), in the controller's f32.
    pub slopes: &'a [f32],
    /// The tweeter commands after the step and the clip (surface metres).
    pub tweeter: &'a [f32],
    /// The woofer commands after the step and the clip (surface metres).
    pub woofer: &'a [f32],
    /// The frame's measurements.
    pub stats: FrameStats,
}

/// The whole run's figures, over the settled frames: the schema of `summary.json` (what
/// `wtao simulate --json` prints; units in the names).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Strategy run.
    pub strategy: Strategy,
    /// Frames run.
    pub frames: usize,
    /// Frames left out of the statistics while the loop closed.
    pub settle_frames: usize,
    /// Fried parameter of the run at 500 nm, m.
    pub r0_m: f64,
    /// Quadratic mean of the residual RMS (piston removed), nm.
    pub residual_rms_nm: f64,
    /// Quadratic mean of the uncorrected RMS, nm.
    pub open_loop_rms_nm: f64,
    /// Strehl ratio at the science wavelength, two ways.
    pub strehl: Strehl,
    /// FWHM of the long-exposure PSF, arcsec.
    pub psf_fwhm_arcsec: f64,
    /// Peak tweeter stroke used, fraction of its limit.
    pub tweeter_stroke_peak_fraction: f64,
    /// RMS tweeter stroke used, fraction of its limit.
    pub tweeter_stroke_rms_fraction: f64,
    /// Peak woofer stroke used, fraction of its limit.
    pub woofer_stroke_peak_fraction: f64,
    /// RMS woofer stroke used, fraction of its limit.
    pub woofer_stroke_rms_fraction: f64,
    /// Clipped tweeter actuator-frames over all tweeter actuator-frames.
    pub tweeter_clipped_fraction: f64,
    /// Clipped woofer actuator-frames over all woofer actuator-frames.
    pub woofer_clipped_fraction: f64,
    /// Woofer's fraction of the shared modes' variance.
    pub woofer_shared_variance_fraction: f64,
    /// RMS fighting amplitude on the shared modes, nm.
    pub fighting_rms_nm: f64,
    /// Largest fighting amplitude, nm.
    pub fighting_peak_nm: f64,
    /// Frames the controller rejected (a non-finite slope or result), over the whole run.
    pub rejected_frames: usize,
    /// Frames per second of the loop (all work included), wall clock.
    pub frames_per_second: f64,
    /// Mean time per frame of each stage, µs.
    pub stage_us_per_frame: StageTimes,
    /// Whether the run was stopped (Ctrl-C) before its last frame.
    pub interrupted: bool,
    /// Where the loop diverged ([`Divergence::find`]), or `None` (`null`).
    pub diverged: Option<Divergence>,
    /// How the loop came back from the run's seeing burst, if it had one.
    pub burst: Option<Recovery>,
}

/// A diverged loop: from `frame` on, the residual stayed above [`Divergence::RATIO`] times the
/// uncorrected wavefront for [`Divergence::FRAMES`] frames in a row (an unstable loop runs away
/// until the mirrors clip, and the correction then adds to the turbulence).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Divergence {
    /// The first frame of the run-away.
    pub frame: usize,
    /// The residual RMS there and after, nm (quadratic mean over the run-away frames).
    pub residual_rms_nm: f64,
    /// The uncorrected RMS over the same frames, nm.
    pub open_loop_rms_nm: f64,
}

impl Divergence {
    /// Residual over uncorrected RMS above which a frame counts as run away.
    pub const RATIO: f64 = 1.5;
    /// Run-away frames in a row that make a divergence.
    pub const FRAMES: usize = 50;

    /// The first divergence in `frames`, if any.
    pub fn find(frames: &[FrameStats]) -> Option<Divergence> {
        let away = |f: &FrameStats| {
            !f.residual_rms_m.is_finite() || f.residual_rms_m > Self::RATIO * f.open_loop_rms_m
        };
        let mut start = 0;
        for (k, f) in frames.iter().enumerate() {
            if !away(f) {
                start = k + 1;
            } else if k + 1 - start >= Self::FRAMES {
                let tail = &frames[start..];
                let quad = |g: fn(&FrameStats) -> f64| {
                    (tail.iter().map(|f| g(f).powi(2)).sum::<f64>() / tail.len() as f64).sqrt()
                        * 1e9
                };
                return Some(Divergence {
                    frame: start,
                    residual_rms_nm: quad(|f| f.residual_rms_m),
                    open_loop_rms_nm: quad(|f| f.open_loop_rms_m),
                });
            }
        }
        None
    }
}

impl Summary {
    /// Pretty JSON, as written to `summary.json`.
    pub fn to_json(&self) -> String {
        // A struct of numbers, strings and booleans always serialises.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// The Strehl ratio at the science wavelength.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Strehl {
    /// Science wavelength, m.
    pub wavelength_m: f64,
    /// The long-exposure PSF's peak over the diffraction-limited peak.
    pub psf: f64,
    /// Maréchal, exp(−(2π σ/λ)²) of the mean residual variance.
    pub marechal: f64,
}

/// Time spent per stage of a frame (seconds while running; µs per frame in a [`Summary`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StageTimes {
    /// Sampling the turbulence on the pupil and subtracting the two mirrors' surfaces (sparse
    /// influence products), side by side when there are two threads.
    pub atmosphere_and_mirrors: f64,
    /// The wavefront sensor (and its noise).
    pub sensor: f64,
    /// The control law, the clip and the plant.
    pub control: f64,
    /// Stroke use, shared modes, fighting and the PSF.
    #[serde(rename = "metrics_and_psf")]
    pub metrics: f64,
}

/// Seconds since `clock`, which moves to now.
fn lap(clock: &mut Instant) -> f64 {
    let now = Instant::now();
    let dt = (now - *clock).as_secs_f64();
    *clock = now;
    dt
}

/// The shared modes' temporal power spectra on each mirror, summed over the modes.
#[derive(Clone, Debug, PartialEq)]
pub struct SharedSpectra {
    /// Number of shared modes summed.
    pub modes: usize,
    /// Frequencies, Hz (from 1/segment to the Nyquist rate).
    pub frequency_hz: Vec<f64>,
    /// One-sided PSD of the woofer's shared-mode coefficients, m²/Hz.
    pub woofer: Vec<f64>,
    /// One-sided PSD of the tweeter's shared-mode coefficients, m²/Hz.
    pub tweeter: Vec<f64>,
}

/// Everything a run produced.
#[derive(Debug)]
pub struct Outcome {
    /// The figures.
    pub summary: Summary,
    /// Every frame's measurements.
    pub frames: Vec<FrameStats>,
    /// Shared-mode spectra.
    pub spectra: SharedSpectra,
    /// Long-exposure PSF (M×M, peak normalised to the diffraction limit) and its pixel, radians.
    pub psf: Vec<f64>,
    /// Diffraction-limited PSF on the same pixels.
    pub psf_diffraction: Vec<f64>,
    /// PSF pixel, radians.
    pub psf_pixel_rad: f64,
    /// The last frame's tweeter and woofer commands (surface metres).
    pub last_tweeter: Vec<f64>,
    /// The last frame's woofer commands.
    pub last_woofer: Vec<f64>,
}

/// A closed-loop run in progress; see the [module documentation](self).
pub struct Simulation<'d> {
    design: &'d Design,
    options: Options,
    atmosphere: Atmosphere,
    /// The law as deployed: f32, one stacked product, clip in the state, guards.
    controller: RtController,
    plant: Plant,
    /// The long-exposure PSF (on its own thread with more than one).
    exposure: Exposure,
    diffractive: Option<DiffractiveShackHartmann>,
    rng: ChaCha8Rng,
    period: f64,
    /// r0 of the run's atmosphere at 500 nm (for the summary).
    r0_m: f64,
    /// M_w C_wt A_t† (woofer modes × tweeter actuators): the tweeter's share of the shared modes.
    tweeter_shared: Mat<f64>,
    /// A_w† (woofer modes × woofer actuators).
    woofer_pinv: Mat<f64>,
    k: usize,
    disturbance: Vec<f64>,
    residual: Vec<f64>,
    /// R_t a_t: the tweeter's optical path on the pupil.
    tweeter_surface: Vec<f64>,
    sensed: Vec<f64>,
    slopes: Vec<f64>,
    /// The slopes as the controller takes them.
    slopes32: Vec<f32>,
    /// The controller's commands in f64, for the plant and the metrics.
    tweeter: Vec<f64>,
    woofer: Vec<f64>,
    /// The crossover state v_k, in f64 (for the fighting amplitude).
    filter: Vec<f64>,
    /// The commands' shared-mode coefficients (the fighting amplitude, and the modal plant's
    /// input).
    cmd_w: Vec<f64>,
    cmd_t: Vec<f64>,
    /// The plant again, on the commands' shared-mode coefficients: the plant is the same linear
    /// filter on every actuator, so it commutes with the projections, and its applied output is
    /// c_w = A_w† ā_w and c_t = M_w C_wt A_t† a_t as applied, without projecting the applied
    /// positions too (one product per mirror and frame instead of two).
    modal_plant: Plant,
    /// Shared-mode coefficients per settled frame, mode-major: [mode][frame].
    history_w: Vec<Vec<f64>>,
    history_t: Vec<Vec<f64>>,
    times: StageTimes,
    /// The last frame's measurements.
    stats: FrameStats,
    /// Commands given by a [`Corrector`] (f32, surface metres), when one closes the loop.
    external: Option<(Vec<f32>, Vec<f32>)>,
    /// The bench's own tweeter and woofer, when it is not its model ([`Simulation::with_faults`]).
    bench: Option<Box<[Mirror; 2]>>,
}

/// What frame k's sensor gave, for a [`Corrector`].
#[derive(Clone, Copy, Debug)]
pub struct Sensed<'a> {
    /// Frame index k.
    pub frame: usize,
    /// The slopes s_k (radians, f32, x then y over the valid subapertures).
    pub slopes: &'a [f32],
    /// The diffractive sensor's spot images ([`DiffractiveShackHartmann::spots`]), if it is used.
    pub spots: Option<&'a [f32]>,
}

/// A controller outside the simulation that closes its loop (a real-time controller across
/// shared-memory streams, [`live`]): it takes frame k's measurement and gives the commands the
/// mirrors apply from frame k+1, as the in-process controller does.
pub trait Corrector {
    /// Writes the commands after frame `sensed` into `tweeter` and `woofer` (surface metres).
    fn correct(
        &mut self,
        sensed: Sensed<'_>,
        tweeter: &mut [f32],
        woofer: &mut [f32],
    ) -> Result<()>;
}

impl std::fmt::Debug for Simulation<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulation")
            .field("options", &self.options)
            .field("frame", &self.k)
            .finish()
    }
}

/// The memory a run's per-frame statistics may take.
pub const MEMORY_BUDGET_BYTES: usize = 4 << 30;

impl<'d> Simulation<'d> {
    /// Sets up a run of `design` through `atmosphere` (r0, L0, layers, seed; an infinite L0 is
    /// taken as [`KOLMOGOROV_OUTER_SCALE_M`]).
    pub fn new(
        design: &'d Design,
        atmosphere: &AtmosphereConfig,
        options: Options,
    ) -> Result<Simulation<'d>> {
        options.validate()?;
        // Every frame keeps its figures and the shared modes on both mirrors for the report.
        let per_frame = std::mem::size_of::<FrameStats>() + 16 * design.woofer_modes.n_modes();
        let most = MEMORY_BUDGET_BYTES / per_frame;
        if options.frames > most {
            return Err(Error::invalid(
                "frames",
                options.frames,
                format!(
                    "must be at most {most} for this system: each frame keeps {per_frame} bytes of \
                     statistics, and a run holds at most {} GiB",
                    MEMORY_BUDGET_BYTES >> 30
                ),
            ));
        }
        let r0 = atmosphere.r0_m;
        let l0 = if atmosphere.l0_m.is_finite() {
            atmosphere.l0_m
        } else {
            KOLMOGOROV_OUTER_SCALE_M
        };
        let turbulence = VonKarman::new(atmosphere.r0_m, l0)?;
        let layers: Vec<Layer> = atmosphere
            .layers
            .iter()
            .map(|l| Layer {
                fraction: l.weight,
                speed: l.wind_speed_mps,
                direction: l.direction_deg.to_radians(),
            })
            .collect();
        let pupil = &design.pupil;
        let atmosphere = Atmosphere::new(turbulence, &layers, pupil, atmosphere.seed)?;
        let m = &design.matrices;
        let d = m.dims()?;
        let p = &design.params;
        let par = if options.threads > 1 {
            Par::rayon(options.threads)
        } else {
            Par::Seq
        };
        let controller = design.rt_controller(options.strategy, par, options.precision)?;
        let plant = Plant::new(d.tweeter_actuators, d.woofer_actuators, p.beta, p.delay)?;
        let imager = Imager::new(
            pupil,
            options.science_wavelength_m,
            options.psf_oversampling,
        )?;
        let exposure = Exposure::new(imager, options.threads > 1)?;
        let tweeter_shared = &m.m_w * &m.c_wt * design.tweeter_modes.a_pinv()?;
        let woofer_pinv = design.woofer_modes.a_pinv()?.to_owned();
        let diffractive = options
            .lenslets
            .map(|l| {
                DiffractiveShackHartmann::new(&design.sensor, pupil, l)
                    .map(|w| w.with_threads(options.threads))
            })
            .transpose()?;
        let n = pupil.n_valid();
        let settled = options.frames - options.settle_frames;
        Ok(Simulation {
            design,
            options,
            atmosphere,
            controller,
            plant,
            exposure,
            diffractive,
            rng: ChaCha8Rng::seed_from_u64(options.seed),
            period: 1.0 / p.rate_hz,
            r0_m: r0,
            tweeter_shared,
            woofer_pinv,
            k: 0,
            disturbance: vec![0.0; n],
            residual: vec![0.0; n],
            tweeter_surface: vec![0.0; n],
            sensed: vec![0.0; n],
            slopes: vec![0.0; d.slopes],
            slopes32: vec![0.0; d.slopes],
            tweeter: vec![0.0; d.tweeter_actuators],
            woofer: vec![0.0; d.woofer_actuators],
            filter: vec![0.0; d.woofer_modes],
            cmd_w: vec![0.0; d.woofer_modes],
            cmd_t: vec![0.0; d.woofer_modes],
            modal_plant: Plant::new(d.woofer_modes, d.woofer_modes, p.beta, p.delay)?,
            history_w: vec![Vec::with_capacity(settled); d.woofer_modes],
            history_t: vec![Vec::with_capacity(settled); d.woofer_modes],
            times: StageTimes::default(),
            stats: FrameStats::default(),
            external: None,
            bench: None,
        })
    }

    /// The same run on a bench that is not its model: the simulated mirrors' surfaces are the
    /// design's under `faults` ([`Mirror::on_bench`]: misregistered, dead actuators); the
    /// controller, its strokes and the metrics keep the design.
    pub fn with_faults(mut self, faults: &BenchFaults) -> Result<Simulation<'d>> {
        self.bench = if faults.is_none() {
            None
        } else {
            let d = self.design;
            let on_bench =
                |m: &Mirror, f: &MirrorFaults| m.on_bench(&d.pupil, &f.misregistration, &f.dead);
            Some(Box::new([
                on_bench(&d.tweeter, &faults.tweeter)?,
                on_bench(&d.woofer, &faults.woofer)?,
            ]))
        };
        Ok(self)
    }

    /// Runs one frame, closed by the in-process controller, and returns what it measured.
    pub fn step(&mut self) -> Result<FrameView<'_>> {
        self.advance(None)?;
        Ok(self.view())
    }

    /// One frame, closed by `corrector` if given, else by the in-process controller.
    fn advance<'c>(&mut self, corrector: Option<&mut (dyn Corrector + 'c)>) -> Result<()> {
        let design = self.design;
        let pupil = &design.pupil;
        let [tweeter_mirror, woofer_mirror] = match self.bench.as_deref() {
            Some([t, w]) => [t, w],
            None => [&design.tweeter, &design.woofer],
        };
        let t = self.k as f64 * self.period;
        let mut clock = Instant::now();
        // e_k = d_k − R_t a_t − R_w ā_w (as applied during this frame). With more than one rayon
        // thread the tweeter's surface (the largest sparse product) is formed beside the
        // atmosphere and the woofer.
        let (atmosphere, disturbance, residual) = (
            &mut self.atmosphere,
            &mut self.disturbance,
            &mut self.residual,
        );
        let (plant, surface) = (&self.plant, &mut self.tweeter_surface);
        let burst = self
            .options
            .burst
            .map_or(1.0, |b| b.scale(self.k, self.r0_m));
        let mut air_and_woofer = || -> Result<()> {
            atmosphere.opd_at(t, pupil, disturbance)?;
            if burst != 1.0 {
                disturbance.iter_mut().for_each(|d| *d *= burst);
            }
            residual.copy_from_slice(disturbance);
            woofer_mirror.add_opd(plant.applied_woofer(), -1.0, residual)
        };
        let mut tweeter = || tweeter_mirror.opd(plant.applied_tweeter(), surface);
        let (a, b) = if self.options.threads > 1 {
            rayon::join(air_and_woofer, tweeter)
        } else {
            (air_and_woofer(), tweeter())
        };
        a?;
        b?;
        for (e, s) in self.residual.iter_mut().zip(&self.tweeter_surface) {
            *e -= s;
        }
        self.times.atmosphere_and_mirrors += lap(&mut clock);
        let mut stats = FrameStats {
            residual_rms_m: pupil.rms_piston_removed(&self.residual)?,
            open_loop_rms_m: pupil.rms_piston_removed(&self.disturbance)?,
            ..FrameStats::default()
        };
        // s_k = G (correction − d_k) + n_k
        for (s, e) in self.sensed.iter_mut().zip(&self.residual) {
            *s = -e;
        }
        match &mut self.diffractive {
            Some(wfs) => wfs.measure(&self.sensed, &mut self.rng, &mut self.slopes)?,
            None => design.sensor.measure(&self.sensed, &mut self.slopes)?,
        }
        design.sensor.add_noise(
            &mut self.slopes,
            self.options.slope_noise_rad,
            &mut self.rng,
        )?;
        self.times.sensor += lap(&mut clock);
        for (x, &s) in self.slopes32.iter_mut().zip(&self.slopes) {
            *x = s as f32;
        }
        let measured_fighting = match corrector {
            None => {
                self.controller.step(&self.slopes32)?;
                let counters = self.controller.counters();
                stats.tweeter_clipped = counters.last_tweeter_clipped as usize;
                stats.woofer_clipped = counters.last_woofer_clipped as usize;
                stats.rejected = counters.last_rejected;
                widen(&mut self.tweeter, self.controller.tweeter());
                widen(&mut self.woofer, self.controller.woofer());
                widen(&mut self.filter, self.controller.filter());
                true
            }
            Some(c) => {
                let (t, w) = self.external.get_or_insert_with(|| {
                    (vec![0.0; self.tweeter.len()], vec![0.0; self.woofer.len()])
                });
                let sensed = Sensed {
                    frame: self.k,
                    slopes: &self.slopes32,
                    spots: self.diffractive.as_ref().map(|d| d.spots()),
                };
                c.correct(sensed, t, w)?;
                widen(&mut self.tweeter, t);
                widen(&mut self.woofer, w);
                // The clip counts and the crossover state stay in the other controller.
                false
            }
        };
        self.times.control += lap(&mut clock);
        (stats.tweeter_peak_fraction, stats.tweeter_rms_fraction) =
            stroke_use(&self.tweeter, design.tweeter.stroke());
        (stats.woofer_peak_fraction, stats.woofer_rms_fraction) =
            stroke_use(&self.woofer, design.woofer.stroke());
        self.plant.advance(&self.tweeter, &self.woofer);

        // The shared modes in each mirror's commands, and as applied next frame.
        mat_vec(
            &mut self.cmd_w,
            self.woofer_pinv.as_ref(),
            &self.woofer,
            1.0,
            false,
        );
        mat_vec(
            &mut self.cmd_t,
            self.tweeter_shared.as_ref(),
            &self.tweeter,
            1.0,
            false,
        );
        self.modal_plant.advance(&self.cmd_t, &self.cmd_w);
        stats.fighting_m = if measured_fighting {
            self.fighting()
        } else {
            f64::NAN
        };
        if self.k >= self.options.settle_frames {
            let (c_w, c_t) = (
                self.modal_plant.applied_woofer(),
                self.modal_plant.applied_tweeter(),
            );
            for (j, (&w, &t)) in c_w.iter().zip(c_t).enumerate() {
                self.history_w[j].push(w);
                self.history_t[j].push(t);
            }
            if (self.k - self.options.settle_frames).is_multiple_of(self.options.psf_every) {
                self.exposure.add(&self.residual)?;
            }
        }
        self.times.metrics += lap(&mut clock);
        self.stats = stats;
        self.k += 1;
        Ok(())
    }

    /// The frame just run.
    fn view(&self) -> FrameView<'_> {
        let (tweeter, woofer) = match &self.external {
            Some((t, w)) => (&t[..], &w[..]),
            None => (self.controller.tweeter(), self.controller.woofer()),
        };
        FrameView {
            frame: self.k - 1,
            slopes: &self.slopes32,
            tweeter,
            woofer,
            stats: self.stats,
        }
    }

    /// The fighting amplitude of the controller's state (see the [module documentation](self)).
    fn fighting(&self) -> f64 {
        if matches!(
            self.options.strategy,
            Strategy::TweeterOnly | Strategy::OpenLoop
        ) {
            return 0.0; // one mirror or none: nothing to fight
        }
        let g = self.controller.gains();
        let (alpha, gamma) = (g.alpha, g.gamma_tweeter);
        let v = &self.filter;
        let f = |j: usize| -> f64 {
            let (t, w) = (self.cmd_t[j], self.cmd_w[j]);
            match self.options.strategy {
                Strategy::WooferTweeter => {
                    ((alpha - gamma) * t + (gamma - 1.0) * w + v[j]) / (2.0 * gamma - alpha - 1.0)
                }
                Strategy::NaiveSplit => (w - t) / 2.0,
                Strategy::StaticSplit => t,
                Strategy::TweeterOnly | Strategy::OpenLoop => 0.0,
            }
        };
        (0..self.cmd_w.len())
            .map(|j| f(j).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    /// Runs every frame, calling `each` after each one (for telemetry and progress; it may stop
    /// the run early, e.g. on Ctrl-C, by returning `ControlFlow::Break`), and summarises the frames
    /// run. A run stopped before the loop settled is an error.
    pub fn run(self, each: impl FnMut(&FrameView<'_>) -> ControlFlow<()>) -> Result<Outcome> {
        self.run_frames(None, each)
    }

    /// As [`Simulation::run`], with the loop closed by `corrector` instead of the in-process
    /// controller. The fighting amplitude needs the crossover state, which stays with the
    /// corrector: it is NaN in each frame and in the summary (not measured, `null` in JSON), as
    /// are the clipped fractions (the corrector counts its clips; each frame's are 0 here).
    pub fn run_with(
        self,
        corrector: &mut dyn Corrector,
        each: impl FnMut(&FrameView<'_>) -> ControlFlow<()>,
    ) -> Result<Outcome> {
        self.run_frames(Some(corrector), each)
    }

    fn run_frames<'c>(
        mut self,
        mut corrector: Option<&mut (dyn Corrector + 'c)>,
        mut each: impl FnMut(&FrameView<'_>) -> ControlFlow<()>,
    ) -> Result<Outcome> {
        let start = Instant::now();
        let mut frames = Vec::with_capacity(self.options.frames);
        while self.k < self.options.frames {
            self.advance(corrector.as_deref_mut())?;
            let view = self.view();
            let flow = each(&view);
            frames.push(view.stats);
            if flow.is_break() {
                break;
            }
        }
        if frames.len() <= self.options.settle_frames {
            return Err(Error::invalid(
                "simulation",
                format!("stopped after {} frames", frames.len()),
                format!(
                    "needs more than the {} frames left to settle for statistics",
                    self.options.settle_frames
                ),
            ));
        }
        let external = corrector.is_some();
        let mut out = self.finish(frames, start)?;
        if external {
            // Counted by the other controller, not seen here.
            let s = &mut out.summary;
            s.tweeter_clipped_fraction = f64::NAN;
            s.woofer_clipped_fraction = f64::NAN;
        }
        Ok(out)
    }

    /// The outcome of `frames` run since `start` (the PSF thread's last frames included).
    fn finish(self, frames: Vec<FrameStats>, start: Instant) -> Result<Outcome> {
        let imager = self.exposure.finish()?;
        let seconds = start.elapsed().as_secs_f64();
        let mut o = self.options;
        o.frames = frames.len();
        let per_frame = |t: f64| 1e6 * t / frames.len() as f64;
        let stage_us_per_frame = StageTimes {
            atmosphere_and_mirrors: per_frame(self.times.atmosphere_and_mirrors),
            sensor: per_frame(self.times.sensor),
            control: per_frame(self.times.control),
            metrics: per_frame(self.times.metrics),
        };
        let settled = &frames[o.settle_frames..];
        let n = settled.len() as f64;
        let quad = |f: fn(&FrameStats) -> f64| {
            (settled.iter().map(|s| f(s).powi(2)).sum::<f64>() / n).sqrt()
        };
        let peak = |f: fn(&FrameStats) -> f64| settled.iter().map(f).fold(0.0, f64::max);
        let residual = quad(|s| s.residual_rms_m);
        let lambda = o.science_wavelength_m;
        let sigma = 2.0 * std::f64::consts::PI * residual / lambda;
        let (nat, naw) = (self.tweeter.len() as f64, self.woofer.len() as f64);
        let var_w: f64 = self.history_w.iter().flatten().map(|c| c * c).sum();
        let var_t: f64 = self.history_t.iter().flatten().map(|c| c * c).sum();
        let summary = Summary {
            strategy: o.strategy,
            frames: o.frames,
            settle_frames: o.settle_frames,
            residual_rms_nm: residual * 1e9,
            open_loop_rms_nm: quad(|s| s.open_loop_rms_m) * 1e9,
            r0_m: self.r0_m,
            strehl: Strehl {
                wavelength_m: lambda,
                psf: imager.strehl()?,
                marechal: (-sigma * sigma).exp(),
            },
            psf_fwhm_arcsec: imager.fwhm()?.to_degrees() * 3600.0,
            tweeter_stroke_peak_fraction: peak(|s| s.tweeter_peak_fraction),
            tweeter_stroke_rms_fraction: quad(|s| s.tweeter_rms_fraction),
            woofer_stroke_peak_fraction: peak(|s| s.woofer_peak_fraction),
            woofer_stroke_rms_fraction: quad(|s| s.woofer_rms_fraction),
            tweeter_clipped_fraction: settled
                .iter()
                .map(|s| s.tweeter_clipped as f64)
                .sum::<f64>()
                / (n * nat),
            woofer_clipped_fraction: settled.iter().map(|s| s.woofer_clipped as f64).sum::<f64>()
                / (n * naw),
            woofer_shared_variance_fraction: if var_w + var_t > 0.0 {
                var_w / (var_w + var_t)
            } else {
                0.0
            },
            fighting_rms_nm: quad(|s| s.fighting_m) * 1e9,
            fighting_peak_nm: peak(|s| s.fighting_m) * 1e9,
            rejected_frames: frames.iter().filter(|f| f.rejected).count(),
            frames_per_second: o.frames as f64 / seconds,
            stage_us_per_frame,
            interrupted: o.frames < self.options.frames,
            diverged: Divergence::find(&frames),
            burst: o
                .burst
                .and_then(|b| Recovery::measure(&frames, b, o.settle_frames)),
        };
        let rate = 1.0 / self.period;
        let spectra = SharedSpectra {
            modes: self.history_w.len(),
            frequency_hz: welch_frequencies(settled.len(), rate),
            woofer: welch_sum(&self.history_w, rate),
            tweeter: welch_sum(&self.history_t, rate),
        };
        Ok(Outcome {
            summary,
            frames,
            spectra,
            psf: imager.long_exposure()?,
            psf_diffraction: imager.diffraction_limited(),
            psf_pixel_rad: imager.pixel_scale(),
            last_tweeter: self.tweeter,
            last_woofer: self.woofer,
        })
    }
}

/// The diffractive sensor's camera of a design from its `[sensor.lenslets]` table:
/// [`Lenslets::from_config`] at the design's subaperture size and frame rate.
pub fn lenslets(cfg: &LensletsConfig, design: &Design) -> Result<Lenslets> {
    Lenslets::from_config(cfg, design.sensor.subaperture_size(), design.params.rate_hz)
}

/// (peak, RMS) of |command| / stroke.
pub(crate) fn stroke_use(commands: &[f64], stroke: &[f64]) -> (f64, f64) {
    let mut peak = 0.0f64;
    let mut ss = 0.0;
    for (a, s) in commands.iter().zip(stroke) {
        let f = a.abs() / s;
        peak = peak.max(f);
        ss += f * f;
    }
    (peak, (ss / commands.len().max(1) as f64).sqrt())
}

/// f64 copies of the controller's f32 values.
fn widen(dst: &mut [f64], src: &[f32]) {
    dst.iter_mut()
        .zip(src)
        .for_each(|(d, &s)| *d = f64::from(s));
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    use crate::config::SystemConfig;

    /// A small woofer-tweeter system (1.5 m, 48-point pupil, 12×12 tweeter, 5×5 woofer, 8×8
    /// sensor) that builds in well under a second.
    pub(crate) fn small(tweeter_stroke: f64, gamma: f64) -> (Design, AtmosphereConfig) {
        let text = small_toml(tweeter_stroke, gamma);
        let cfg = SystemConfig::from_toml_str(&text, "test").unwrap();
        let atm = cfg.atmosphere.clone().unwrap();
        (Design::build(&cfg).unwrap(), atm)
    }

    /// The TOML of [`small`].
    pub(crate) fn small_toml(tweeter_stroke: f64, gamma: f64) -> String {
        format!(
            r#"
[telescope]
diameter_m = 1.5
obstruction_m = 0.3
[pupil]
grid = 48
[tweeter]
layout = "square"
actuators_across = 12
pitch_m = 0.13636
stroke_m = {tweeter_stroke}
[tweeter.influence]
kind = "gaussian"
coupling = 0.15
[woofer]
layout = "square"
actuators_across = 5
pitch_m = 0.375
stroke_m = 1e-5
time_constant_s = 0.005
[woofer.influence]
kind = "gaussian"
coupling = 0.25
[modes]
gram_schmidt = true
[sensor]
subapertures_across = 8
[control]
alpha = 0.82
gamma = {gamma}
gain = 0.4
rate_hz = 1000.0
[atmosphere]
r0_m = 0.1
seed = 3
[[atmosphere.layers]]
weight = 1.0
wind_speed_mps = 10.0
"#
        )
    }

    fn run(d: &Design, atm: &AtmosphereConfig, strategy: Strategy) -> Outcome {
        let mut o = Options::new(600);
        o.settle_frames = 100;
        o.strategy = strategy;
        o.psf_every = 10;
        Simulation::new(d, atm, o)
            .unwrap()
            .run(|_| ControlFlow::Continue(()))
            .unwrap()
    }

    /// The paper's claims on a small system: the loop corrects, the woofer takes the shared
    /// modes, nothing clips, and the fighting mode stays at rounding level.
    #[test]
    fn woofer_tweeter_loop_corrects_and_the_woofer_takes_the_shared_modes() {
        crate::set_threads(1);
        let (d, atm) = small(1e-5, 0.99);
        let open = run(&d, &atm, Strategy::OpenLoop).summary;
        let wt = run(&d, &atm, Strategy::WooferTweeter);
        let s = &wt.summary;
        eprintln!("{s:?}");
        assert!(s.residual_rms_nm < 0.25 * open.residual_rms_nm, "{s:?}");
        assert_eq!(open.open_loop_rms_nm, s.open_loop_rms_nm, "same turbulence");
        assert!(s.woofer_shared_variance_fraction > 0.95, "{s:?}");
        assert_eq!(s.tweeter_clipped_fraction, 0.0);
        // Zero but for the f32 rounding of the controller's state (≈ 1e-7 of the commands).
        assert!(
            s.fighting_peak_nm < 1e-5 * s.open_loop_rms_nm,
            "fighting {} nm",
            s.fighting_peak_nm
        );
        assert!(s.strehl.psf > open.strehl.psf && s.strehl.psf <= 1.0);
        // Maréchal and the PSF agree for a good correction.
        assert!((s.strehl.psf - s.strehl.marechal).abs() < 0.1, "{s:?}");
        assert_eq!(wt.frames.len(), 600);
        // Same seeds, same run.
        let again = run(&d, &atm, Strategy::WooferTweeter);
        assert_eq!(again.summary.residual_rms_nm, s.residual_rms_nm);
    }

    /// Two threads (the tweeter's surface beside the atmosphere, the PSF on a thread of its own)
    /// give the run of one, bit for bit.
    #[test]
    fn two_threads_give_the_same_run_and_image() {
        let (d, atm) = small(1e-5, 0.99);
        let runs: Vec<Outcome> = [1, 2]
            .iter()
            .map(|&threads| {
                let mut o = Options::new(300);
                o.settle_frames = 50;
                o.psf_every = 3;
                o.threads = threads;
                Simulation::new(&d, &atm, o)
                    .unwrap()
                    .run(|_| ControlFlow::Continue(()))
                    .unwrap()
            })
            .collect();
        let (a, b) = (&runs[0], &runs[1]);
        assert_eq!(a.psf, b.psf);
        assert_eq!(a.summary.strehl.psf, b.summary.strehl.psf);
        assert_eq!(a.summary.residual_rms_nm, b.summary.residual_rms_nm);
        assert!(a.summary.strehl.psf > 0.0);
    }

    /// The controller's matrix stored in f16, bf16 or i16 gives the residual and Strehl of f32
    /// within 1 % (speed must not change the physics).
    #[test]
    fn half_precision_storage_keeps_the_residual_and_strehl() {
        use crate::rtc::kernel::Precision;
        let (d, atm) = small(1e-5, 0.99);
        let run = |precision| {
            let mut o = Options::new(400);
            o.settle_frames = 100;
            o.psf_every = 10;
            o.precision = precision;
            Simulation::new(&d, &atm, o)
                .unwrap()
                .run(|_| ControlFlow::Continue(()))
                .unwrap()
                .summary
        };
        let f32_run = run(Precision::F32);
        for p in [Precision::F16, Precision::Bf16, Precision::I16] {
            let s = run(p);
            let rel = |a: f64, b: f64| (a / b - 1.0).abs();
            assert!(
                rel(s.residual_rms_nm, f32_run.residual_rms_nm) < 0.01,
                "{p:?}: {} nm against {} nm",
                s.residual_rms_nm,
                f32_run.residual_rms_nm
            );
            assert!(rel(s.strehl.psf, f32_run.strehl.psf) < 0.01, "{p:?}");
        }
    }

    /// Each strategy splits the shared modes as its name says.
    #[test]
    fn strategies_split_the_shared_modes_as_named() {
        crate::set_threads(1);
        let (d, atm) = small(1e-5, 0.99);
        let only = run(&d, &atm, Strategy::TweeterOnly).summary;
        assert_eq!(only.woofer_stroke_peak_fraction, 0.0);
        assert_eq!(only.woofer_shared_variance_fraction, 0.0);
        let naive = run(&d, &atm, Strategy::NaiveSplit).summary;
        assert!(
            (naive.woofer_shared_variance_fraction - 0.5).abs() < 0.1,
            "{naive:?}"
        );
        assert!(
            naive.fighting_peak_nm < 1e-5 * naive.open_loop_rms_nm,
            "no clip, no fighting (but f32 rounding): {naive:?}"
        );
        let fixed = run(&d, &atm, Strategy::StaticSplit).summary;
        assert!(fixed.woofer_shared_variance_fraction > 0.999, "{fixed:?}");
        for s in [&only, &naive, &fixed] {
            assert!(s.residual_rms_nm < 0.3 * s.open_loop_rms_nm, "{s:?}");
        }
    }

    /// With γ = 1 and a tweeter that clips, the naive split's fighting mode is excited and never
    /// decays; clipping is counted.
    #[test]
    fn a_clipping_naive_split_fights() {
        crate::set_threads(1);
        let (d, atm) = small(1.5e-7, 1.0);
        let naive = run(&d, &atm, Strategy::NaiveSplit);
        let s = &naive.summary;
        assert!(s.tweeter_clipped_fraction > 0.0, "{s:?}");
        assert!(s.fighting_rms_nm > 1.0, "{s:?}");
        // Once excited, it stays: no decay at γ = 1 while the clip persists.
        let last = naive.frames.last().unwrap().fighting_m * 1e9;
        assert!(
            last > 0.5 * s.fighting_peak_nm,
            "{last} vs peak {}",
            s.fighting_peak_nm
        );
    }

    #[test]
    fn the_loop_recovers_from_a_seeing_burst_and_nothing_stays_clipped() {
        // r0 0.1 → 0.025 m for 0.3 s (the factor on the optical path is 4^(5/6) = 3.17).
        let (d, atm) = small(1e-5, 0.99);
        let mut o = Options::new(1200);
        o.settle_frames = 100;
        o.psf_every = 10;
        o.burst = Some(Burst::parse("--burst", "0.025:0.5:0.3", 1000.0).unwrap());
        let run = |o: Options| {
            Simulation::new(&d, &atm, o)
                .unwrap()
                .run(|_| ControlFlow::Continue(()))
                .unwrap()
        };
        let out = run(o);
        let calm = run(Options { burst: None, ..o });
        let r = out.summary.burst.expect("a recovery");
        assert_eq!((r.burst.start, r.burst.frames), (500, 300));
        assert!(calm.summary.burst.is_none());
        // The same screens, their optical path 4^(5/6) = 3.17 times larger during the burst only.
        let open = |x: &Outcome, k: usize| x.frames[k].open_loop_rms_m;
        for k in [499, 500, 650, 799, 800] {
            let want = if (500..800).contains(&k) {
                4f64.powf(5.0 / 6.0)
            } else {
                1.0
            };
            let ratio = open(&out, k) / open(&calm, k);
            assert!(
                (ratio - want).abs() < 1e-9,
                "frame {k}: {ratio} against {want}"
            );
        }
        assert!(r.residual_during_nm > 2.0 * r.residual_before_nm, "{r:?}");
        let back = r.frames_to_recover.expect("recovered");
        assert!(back < 50, "{back} frames to recover: {r:?}");
        assert_eq!(r.clipped_after, 0, "{r:?}");
        assert!(
            Burst::parse("--burst", "0.03:1", 1000.0)
                .unwrap_err()
                .to_string()
                .contains("--burst")
        );
        assert!(
            Burst::parse("--burst", "1e-9:1:1", 1000.0)
                .unwrap_err()
                .to_string()
                .contains("r0")
        );
    }

    #[test]
    fn a_run_shorter_than_its_settling_is_refused() {
        let (d, atm) = small(1e-5, 0.99);
        let mut o = Options::new(100);
        o.settle_frames = 100;
        let e = Simulation::new(&d, &atm, o).unwrap_err().to_string();
        assert!(e.contains("frames = 100"), "{e}");
    }

    #[test]
    fn stroke_use_is_peak_and_rms_of_the_fractions() {
        let (peak, rms) = stroke_use(&[1.0, -2.0, 0.0, 0.0], &[2.0, 4.0, 1.0, 1.0]);
        assert_eq!(peak, 0.5);
        assert!((rms - (0.5f64 / 4.0).sqrt()).abs() < 1e-15);
    }
}
