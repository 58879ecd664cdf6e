//! A simulation request as a front end makes it (the CLI's flags, Python's keyword arguments):
//! the system, the overrides on top of its TOML, and the strategies to run, turned into runs of
//! [`Simulation`] with their telemetry. Every front end gets the same policy from here: the
//! default atmosphere, the settling window, the faint-star warning, strategies side by side.

use std::ops::ControlFlow;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

use crate::atmosphere::AtmosphereConfig;
use crate::config::SystemConfig;
use crate::control::config::LoopOverrides;
use crate::control::law::Strategy;
use crate::design::Design;
use crate::io::aot::{AotSink, AotSystem};
use crate::io::telemetry::{
    FitsSink, RecordLayout, Tee, Telemetry, TelemetrySink, TelemetrySummary,
};
use crate::optics::misregistration::BenchFaults;
use crate::rtc::kernel::Precision;
use crate::sensing::diffractive::{Centroid, Lenslets};
use crate::simulation::live::LiveBench;
use crate::simulation::{Corrector, FrameView, Options, Outcome, Simulation};
use crate::{Error, Result};

/// The most frames a run may ask for (about three hours at 1 kHz); a system may allow fewer
/// ([`crate::simulation::MEMORY_BUDGET_BYTES`]).
pub const MAX_FRAMES: usize = 10_000_000;

/// Below this spot SNR (every pixel read), a run warns unless the centroid is thresholded.
pub const SNR_WARNING: f64 = 5.0;

/// What a caller may set on top of a system's TOML; `None` keeps the TOML's value.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Overrides {
    /// Frames to run (`[simulation].frames`).
    pub frames: Option<usize>,
    /// Seed of the turbulence (`[atmosphere].seed`).
    pub seed: Option<u64>,
    /// A strategy's name, or `all` (`[simulation].strategy`).
    pub strategy: Option<String>,
    /// Fried parameter at 500 nm, m (`[atmosphere].r0_m`).
    pub r0_m: Option<f64>,
    /// Wind speed of every layer, m/s.
    pub wind_mps: Option<f64>,
    /// Guide-star R magnitude: the diffractive sensor at this flux (`[sensor.lenslets]`).
    pub magnitude: Option<f64>,
    /// Loop gain of both mirrors (`[control].gain`).
    pub gain: Option<f64>,
    /// Integrator leak of both mirrors (`[control].gamma`).
    pub gamma: Option<f64>,
    /// A seeing burst, `R0:START:DURATION` (m at 500 nm, s, s): [`crate::simulation::Burst`].
    pub burst: Option<String>,
    /// Storage of the real-time controller's matrix: `f32` (default), `f16` or `bf16`.
    pub precision: Option<String>,
    /// The simulated mirrors misregistered, `MIRROR:DX:DY:ROT:MAG` each
    /// ([`crate::optics::misregistration::Misregistration::parse`]); the design keeps its model.
    pub misregister: Vec<String>,
    /// Dead actuators of the simulated mirrors, `MIRROR:i,j,…` each.
    pub dead: Vec<String>,
    /// A FITS file of per-mode gains (`[control].modal_gains`): `GAIN_MODES_T`, `GAIN_MODES_W`.
    pub modal_gains: Option<std::path::PathBuf>,
}

impl Overrides {
    /// Checks the values that are not TOML keys (the others are checked with the TOML).
    fn validate(&self) -> Result<()> {
        use crate::atmosphere::{R0_RANGE_M, WIND_RANGE_MPS};
        let within = |x: f64, (lo, hi): (f64, f64)| x >= lo && x <= hi;
        if let Some(r0) = self.r0_m.filter(|&r| !within(r, R0_RANGE_M)) {
            return Err(Error::invalid(
                "r0",
                r0,
                format!(
                    "must be from {} to {} m at 500 nm",
                    R0_RANGE_M.0, R0_RANGE_M.1
                ),
            ));
        }
        if let Some(v) = self.wind_mps.filter(|&v| !within(v, WIND_RANGE_MPS)) {
            return Err(Error::invalid(
                "wind",
                v,
                format!(
                    "must be from {} to {} m/s",
                    WIND_RANGE_MPS.0, WIND_RANGE_MPS.1
                ),
            ));
        }
        if let Some(n) = self.frames.filter(|n| !(1..=MAX_FRAMES).contains(n)) {
            return Err(Error::invalid(
                "frames",
                n,
                format!("must be a whole number from 1 to {MAX_FRAMES}"),
            ));
        }
        use crate::sensing::diffractive::MAGNITUDE_RANGE;
        if let Some(m) = self.magnitude.filter(|&m| !within(m, MAGNITUDE_RANGE)) {
            return Err(Error::invalid(
                "magnitude",
                m,
                format!(
                    "must be from {} to {} (R band)",
                    MAGNITUDE_RANGE.0, MAGNITUDE_RANGE.1
                ),
            ));
        }
        Ok(())
    }
}

/// A validated request: the system with the overrides applied, its atmosphere, the strategies
/// and the frame count. `source` names where the overrides came from in errors.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The system, overrides applied and validated.
    pub config: SystemConfig,
    /// The turbulence of the run.
    pub atmosphere: AtmosphereConfig,
    /// The strategies to run, in the order of the comparison table.
    pub strategies: Vec<Strategy>,
    /// Frames per run.
    pub frames: usize,
    /// The seeing burst of each run, if any.
    pub burst: Option<crate::simulation::Burst>,
    /// Storage of the controller's matrix.
    pub precision: Precision,
    /// What the simulated mirrors do differently from the design's (none by default).
    pub faults: BenchFaults,
}

impl Plan {
    /// Applies `o` to `config` and validates the result (errors name the key or `source`).
    pub fn new(mut config: SystemConfig, o: &Overrides, source: &str) -> Result<Plan> {
        o.validate()?;
        config.control.apply(&LoopOverrides {
            gain: o.gain,
            gamma: o.gamma,
            ..Default::default()
        });
        if let Some(path) = &o.modal_gains {
            crate::io::design_file::read_modal_gains(path)
                .and_then(|g| {
                    g.map(|_| ()).ok_or_else(|| {
                        Error::invalid("file", path.display(), "has no GAIN_MODES_T, GAIN_MODES_W")
                    })
                })
                .map_err(|e| Error::invalid("modal-gains", path.display(), e.to_string()))?;
            config.control.modal_gains = Some(path.clone());
        }
        if let Some(m) = o.magnitude {
            config
                .sensor
                .lenslets
                .get_or_insert_with(Default::default)
                .magnitude = Some(m);
        }
        config.validate(source)?;
        let name = o
            .strategy
            .clone()
            .unwrap_or_else(|| config.simulation.strategy.clone());
        let key = if o.strategy.is_some() {
            "--strategy"
        } else {
            "simulation.strategy"
        };
        let strategies = Strategy::parse_choice(key, &name)?;
        let mut atmosphere = config.atmosphere.clone().unwrap_or_default();
        if let Some(r0) = o.r0_m {
            atmosphere.r0_m = r0;
        }
        if let Some(v) = o.wind_mps {
            atmosphere
                .layers
                .iter_mut()
                .for_each(|l| l.wind_speed_mps = v);
        }
        if let Some(seed) = o.seed {
            atmosphere.seed = seed;
        }
        let burst = o
            .burst
            .as_deref()
            .map(|t| crate::simulation::Burst::parse("burst", t, config.control.rate_hz))
            .transpose()?;
        let faults = BenchFaults::parse(
            &o.misregister,
            &o.dead,
            [
                config.tweeter.actuator_count(),
                config.woofer.actuator_count(),
            ],
        )?;
        Ok(Plan {
            faults,
            burst,
            precision: match &o.precision {
                Some(p) => p.parse()?,
                None => Precision::F32,
            },
            frames: o.frames.unwrap_or(config.simulation.frames),
            config,
            atmosphere,
            strategies,
        })
    }

    /// The diffractive sensor's camera of `design`, when the system has `[sensor.lenslets]`.
    pub fn lenslets(&self, design: &Design) -> Result<Option<Lenslets>> {
        self.config
            .sensor
            .lenslets
            .as_ref()
            .map(|l| crate::simulation::lenslets(l, design))
            .transpose()
    }

    /// The frames left to settle before the statistics: the TOML's when the run has the TOML's
    /// length, and at most a tenth of the run otherwise.
    pub fn settle_frames(&self) -> usize {
        let sim = &self.config.simulation;
        if self.frames == sim.frames {
            sim.settle_frames
        } else {
            sim.settle_frames.min(self.frames / 10)
        }
    }

    /// What a front end says when the run's length shortened the TOML's settling window.
    pub fn settle_note(&self) -> Option<String> {
        let (asked, used) = (self.config.simulation.settle_frames, self.settle_frames());
        (used < asked).then(|| {
            format!(
                "{} frames is short for simulation.settle_frames = {asked}: the statistics \
                 start after {used} frames (a tenth of the run)",
                self.frames
            )
        })
    }

    /// The options of one strategy's run. The settling window is the TOML's when the run has
    /// the TOML's length, and at most a tenth of the run otherwise.
    pub fn options(&self, strategy: Strategy, lenslets: Option<Lenslets>) -> Options {
        let sim = &self.config.simulation;
        let mut o = Options::new(self.frames);
        o.settle_frames = self.settle_frames();
        o.strategy = strategy;
        o.seed = sim.seed;
        o.science_wavelength_m = sim.science_wavelength_m;
        o.psf_every = sim.psf_every;
        o.slope_noise_rad = self.config.sensor.slope_noise_rad;
        o.lenslets = lenslets;
        o.burst = self.burst;
        o.precision = self.precision;
        o
    }
}

/// The warning for a camera whose spots are too faint for a centroid that weighs every pixel,
/// or `None`.
pub fn faint_star_warning(l: &Lenslets) -> Option<String> {
    let snr = l.snr();
    let thresholded = matches!(l.centroid, Centroid::Thresholded { .. });
    (snr < SNR_WARNING && !thresholded).then(|| {
        format!(
            "a full subaperture's spot has SNR {snr:.1} ({:.0} photo-electrons against the read \
             noise of all {} pixels): slopes that weigh every pixel are mostly noise and the loop \
             may diverge (on shaneao at magnitude 10 it does, at gain 0.4 and at 0.1); \
             sensor.lenslets.centroid = \"thresholded\" reads only the spot's bright pixels",
            l.photons_per_subaperture,
            l.pixels_per_subaperture * l.pixels_per_subaperture
        )
    })
}

/// The files a single run records every frame's slopes and commands to.
#[derive(Clone, Copy, Debug, Default)]
pub struct Recording<'a> {
    /// A FITS binary table (`telemetry.fits`, [`FitsSink`]).
    pub fits: Option<&'a Path>,
    /// An ESO AOT file ([`AotSink`]); its `SYS-NAME` is `label`.
    pub aot: Option<&'a Path>,
    /// What the system is called (a preset's name, a file's path).
    pub label: &'a str,
}

/// What [`run`] produced.
#[derive(Debug)]
pub struct Runs {
    /// One outcome per strategy of the plan, in its order.
    pub outcomes: Vec<Outcome>,
    /// The telemetry written, for a single run with a telemetry file.
    pub telemetry: Option<TelemetrySummary>,
    /// Whether `stop` ended the runs early.
    pub interrupted: bool,
}

/// Runs every strategy of `plan` on `design` in the caller's rayon pool (strategies side by side;
/// a single run uses the pool inside its frames when `threads` > 1). A single run records every
/// frame's slopes and commands to the files of `recording`; several strategies record nothing, and
/// asking them for an AOT file is an error. `stop` ends the runs at the
/// current frame (the outcomes cover the frames run); `progress` is told each frame of a single
/// run.
pub fn run(
    plan: &Plan,
    design: &Design,
    threads: usize,
    stop: &AtomicBool,
    recording: &Recording<'_>,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Runs> {
    let lenslets = plan.lenslets(design)?;
    if let (Some(path), true) = (recording.aot, plan.strategies.len() > 1) {
        return Err(Error::invalid(
            "aot",
            path.display(),
            "records one run: choose one strategy, not several",
        ));
    }
    if let [strategy] = plan.strategies[..] {
        let mut o = plan.options(strategy, lenslets);
        o.threads = threads;
        return single(plan, design, o, stop, recording, progress, None);
    }
    let outcomes = plan
        .strategies
        .par_iter()
        .map(|&s| {
            Simulation::new(design, &plan.atmosphere, plan.options(s, lenslets))?
                .with_faults(&plan.faults)?
                .run(|_| flow(stop))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Runs {
        outcomes,
        telemetry: None,
        interrupted: stop.load(Ordering::Relaxed),
    })
}

/// Break once `stop` is set.
fn flow(stop: &AtomicBool) -> ControlFlow<()> {
    if stop.load(Ordering::Relaxed) {
        ControlFlow::Break(())
    } else {
        ControlFlow::Continue(())
    }
}

/// One run of `options`, closed by `corrector` or by the in-process controller, with telemetry
/// and progress as [`run`] describes.
fn single(
    plan: &Plan,
    design: &Design,
    o: Options,
    stop: &AtomicBool,
    recording: &Recording<'_>,
    progress: &(dyn Fn(usize) + Sync),
    corrector: Option<&mut dyn Corrector>,
) -> Result<Runs> {
    let sim = Simulation::new(design, &plan.atmosphere, o)?.with_faults(&plan.faults)?;
    let dims = design.matrices.dims()?;
    let layout = RecordLayout {
        slopes: dims.slopes,
        tweeter: dims.tweeter_actuators,
        woofer: dims.woofer_actuators,
    };
    let mut sinks: Vec<Box<dyn TelemetrySink>> = vec![];
    // Each recording holds every frame's slopes and commands: refuse a run the disk cannot hold.
    let bytes = o.frames as u64 * (20 + 4 * layout.values() as u64);
    for path in [recording.fits, recording.aot].into_iter().flatten() {
        crate::io::output::check_space(path, bytes, "frames", o.frames)?;
    }
    if let Some(path) = recording.fits {
        sinks.push(Box::new(FitsSink::new(path)?));
    }
    if let Some(path) = recording.aot {
        let system = AotSystem::new(
            recording.label,
            design,
            &plan.atmosphere,
            o.strategy,
            o.lenslets.as_ref(),
        )?;
        sinks.push(Box::new(AotSink::new(path, system)?));
    }
    let mut telemetry = match sinks.len() {
        0 => None,
        1 => Some(Telemetry::start(layout, 4096, sinks.remove(0))?),
        _ => Some(Telemetry::start(layout, 4096, Box::new(Tee(sinks)))?),
    };
    let mut failed = None;
    let each = |v: &FrameView<'_>| {
        progress(v.frame);
        if let Some(t) = telemetry.as_mut() {
            let flags = u32::from(v.stats.rejected) * crate::io::telemetry::FLAG_REJECTED;
            if let Err(e) = t.record(v.frame as u64, 0, flags, v.slopes, v.tweeter, v.woofer) {
                failed.get_or_insert(e);
            }
        }
        flow(stop)
    };
    let out = match corrector {
        None => sim.run(each),
        Some(c) => sim.run_with(c, each),
    };
    // Whatever happened, close the telemetry so what was written is a valid file.
    let summary = telemetry.map(Telemetry::finish).transpose();
    let out = out?;
    let summary = summary?;
    if let Some(e) = failed {
        return Err(e);
    }
    Ok(Runs {
        outcomes: vec![out],
        telemetry: summary,
        interrupted: stop.load(Ordering::Relaxed),
    })
}

/// The plan's one run closed through a software bench's streams ([`super::live`]): the
/// controller is another process (`wtao run`). Refuses a plan of several strategies (the
/// strategy is the other controller's).
pub fn run_live(
    plan: &Plan,
    design: &Design,
    threads: usize,
    stop: &AtomicBool,
    recording: &Recording<'_>,
    progress: &(dyn Fn(usize) + Sync),
    bench: &mut LiveBench<'_>,
) -> Result<Runs> {
    if plan.strategies.len() != 1 {
        return Err(Error::invalid(
            "--strategy",
            "all",
            "cannot be used with --live: the controller across the streams runs one law",
        ));
    }
    let mut o = plan.options(plan.strategies[0], plan.lenslets(design)?);
    o.threads = threads;
    single(plan, design, o, stop, recording, progress, Some(bench))
}
