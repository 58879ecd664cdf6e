//! Measuring the bench that a design drives (`wtao calibrate`): its interaction matrices,
//! reference slopes and slope noise, through the same streams `wtao run` uses.
//!
//! **Push-pull.** Each pattern P_k of a mirror (a mode, an actuator, or a Hadamard row; see
//! [`patterns`]) is held at +a P_k and then at −a P_k, a the mirror's poke amplitude (surface
//! metres at the pattern's largest actuator), each for the bench's settling time plus N frames
//! (`--frames-per-poke`); with s̄₊ and s̄₋ the means of those N frames,
//!
//! ```text
//! r_k = (s̄₊ − s̄₋) / (2a),        H = R W  (slopes × modes, rad per m RMS of mode),
//! ```
//!
//! W = P⁺ A mapping the pattern responses R to the design's modal basis A (A_T, A_W), so that
//! H_T and H_W have the design file's shapes and units, as `[sensor.calibration] kind =
//! "measured"` reads them. The difference cancels the static reference and, to first order,
//! drift. The reference slopes are the mean with both mirrors flat, measured in the same run;
//! the noise of each slope is its spread about each phase's mean, pooled over every phase.
//! Zonal and Hadamard pokes also give the actuator responses H_act = R P⁺, from which the
//! actuators far below the median are reported ([`patterns::dead_actuators`]).
//!
//! **Timing.** Frame by frame, as `wtao run` answers a camera: wait for the WFS stream's next
//! frame ([`crate::live`]'s reader: a torn copy read again, camera frames turned into slopes),
//! take it ([`schedule::Calibrator::on_frame`]), write both mirrors' commands (float32 maps
//! over their lattices, µm). A lockstep bench (`wtao simulate --live`) thus runs with it. The
//! frames after each change of the commands that the bench needs to settle are skipped: by
//! default the settling time of each mirror is measured first by a test poke
//! ([`schedule`]), so a lagging woofer is waited for and a fast tweeter is not.
//!
//! **Stopping.** On `stop` (SIGINT, SIGTERM, `wtao ctl stop`), a time-out or an error, both
//! mirrors are written flat and nothing is returned to write.

pub mod patterns;
pub mod schedule;
mod server;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use faer::Mat;

use crate::io::fits::{self, Hdu, Key};
use crate::live::pixels::Camera;
use crate::live::{Input, MirrorOutput, Status, Wait, WfsReader, await_stream};
use crate::optics::mirror::ActuatorGrid;
use crate::rtc::RtDesign;
use crate::{Error, Result};
pub use patterns::{Basis, DeadActuator};
pub use schedule::Probe;
use schedule::{Calibrator, MirrorPlan};

/// The default poke amplitude: this fraction of the mirror's stroke …
pub const DEFAULT_STROKE_FRACTION: f64 = 0.05;

/// … and at most the design's model poke ([`crate::sensing::calibration::DEFAULT_POKE_M`]).
pub const DEFAULT_AMPLITUDE_M: f64 = crate::sensing::calibration::DEFAULT_POKE_M;

/// An actuator responding below this fraction of the median is reported dead. On shaneao the
/// actuators at the pupil's extreme edge respond at 0.12 of the median (relative to the model,
/// [`patterns::dead_actuators`]) and dead ones at 1e-4: 0.05 tells them apart.
pub const DEFAULT_DEAD_FRACTION: f64 = 0.05;

/// The mirrors' names, tweeter first.
pub const MIRRORS: [&str; 2] = ["tweeter", "woofer"];

/// What a calibration measures for: the design file, read once, here.
#[derive(Debug)]
pub struct Target {
    /// The design file.
    pub path: PathBuf,
    /// Its controller's matrices (A_T, A_W give the modal basis; H_T, H_W the model).
    pub design: RtDesign,
    /// The mirrors' lattices (`ACTMAP_T`, `ACTMAP_W`).
    pub grids: [ActuatorGrid; 2],
    /// Each mirror's smallest stroke, surface m.
    pub strokes: [f64; 2],
    /// What the WFS stream carries.
    pub input: Input,
}

/// Camera frames on the WFS stream (`--input pixels`), with their dark and flat.
#[derive(Clone, Copy, Debug, Default)]
pub struct CameraFrames<'a> {
    /// A dark frame (FITS), subtracted from each.
    pub dark: Option<&'a Path>,
    /// A flat field (FITS), each dark-subtracted frame divided by it.
    pub flat: Option<&'a Path>,
}

impl Target {
    /// Reads the design file `path` (the one place a calibration reads one: its controller
    /// through [`RtDesign::read`], and with `pixels` its camera through
    /// [`Camera::from_design_file`]); refuses a file without actuator maps or strokes.
    pub fn read(path: &Path, pixels: Option<CameraFrames<'_>>) -> Result<Target> {
        let design = RtDesign::read(path)?;
        let missing = |hdu: &str, problem: &str| Error::Fits {
            path: path.to_path_buf(),
            hdu: hdu.into(),
            problem: problem.into(),
        };
        let grids = design.grids.clone().ok_or_else(|| {
            missing(
                "ACTMAP_T",
                "no actuator maps ACTMAP_T/ACTMAP_W: write the design again with `wtao design --out`",
            )
        })?;
        let strokes = design.strokes.as_ref().ok_or_else(|| {
            missing(
                "PRIMARY",
                "no header keys STROKE_T and STROKE_W (surface m)",
            )
        })?;
        let least = |s: &[f64]| s.iter().copied().fold(f64::INFINITY, f64::min);
        let strokes = [least(&strokes.tweeter), least(&strokes.woofer)];
        let input = match pixels {
            None => Input::Slopes,
            Some(frames) => {
                let mut camera = Camera::from_design_file(path)?;
                if let Some(p) = frames.dark {
                    camera.load_calibration_frame(p, false, "--dark")?;
                }
                if let Some(p) = frames.flat {
                    camera.load_calibration_frame(p, true, "--flat")?;
                }
                Input::Pixels(Box::new(camera))
            }
        };
        Ok(Target {
            path: path.to_path_buf(),
            design,
            grids,
            strokes,
            input,
        })
    }

    /// The default poke amplitude of mirror `m`: [`DEFAULT_STROKE_FRACTION`] of its stroke, at
    /// most [`DEFAULT_AMPLITUDE_M`].
    pub fn default_amplitude(&self, m: usize) -> f64 {
        (DEFAULT_STROKE_FRACTION * self.strokes[m]).min(DEFAULT_AMPLITUDE_M)
    }
}

/// How to calibrate, besides the design.
#[derive(Clone, Debug)]
pub struct Options {
    /// What is poked.
    pub basis: Basis,
    /// Poke amplitude per mirror (tweeter, woofer), surface m at a pattern's largest actuator;
    /// `None`: [`Target::default_amplitude`].
    pub amplitude: [Option<f64>; 2],
    /// Frames kept per sign of each pattern (≥ 1).
    pub frames_per_poke: usize,
    /// Frames skipped after each change of the commands; `None`: measured per mirror by a
    /// test poke.
    pub settle: Option<usize>,
    /// An actuator below this fraction of the median response is reported dead (zonal and
    /// Hadamard pokes).
    pub dead_fraction: f64,
    /// The stream directory.
    pub dir: PathBuf,
    /// The WFS stream (read).
    pub wfs: String,
    /// The tweeter's command stream (written; created if absent).
    pub tweeter: String,
    /// The woofer's command stream.
    pub woofer: String,
    /// The ctl socket (`wtao ctl --name`), if any.
    pub socket: Option<PathBuf>,
    /// No frame for this long after the first: the calibration fails (mirrors flat).
    pub timeout: Duration,
}

/// What a calibration says as it runs.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// Waiting for the WFS stream to appear.
    Waiting(String),
    /// The settling times are known (measured by the test pokes, or given), and so is the
    /// number of frames the calibration takes.
    Settled {
        /// The test pokes, if the settling was measured.
        probes: Option<[Probe; 2]>,
        /// Frames skipped after a change, per mirror.
        settle: [usize; 2],
        /// Frames the whole calibration takes.
        frames: u64,
    },
    /// Frames taken so far (every 50 frames).
    Frame(u64),
}

/// A calibration's results.
#[derive(Clone, Debug)]
pub struct Measurement {
    /// The design it was measured for.
    pub design: PathBuf,
    /// A hash of the design's modal basis (A_T, A_W), hex: the basis H_T and H_W are in.
    pub design_hash: String,
    /// What was poked.
    pub basis: Basis,
    /// Whether the WFS stream carried camera frames.
    pub pixels: bool,
    /// Poke amplitudes, surface m (tweeter, woofer).
    pub amplitude: [f64; 2],
    /// Frames kept per sign of each pattern.
    pub frames_per_poke: usize,
    /// Frames of the reference.
    pub reference_frames: usize,
    /// Frames skipped after each change, per mirror.
    pub settle: [usize; 2],
    /// The test pokes, if the settling was measured.
    pub probes: Option<[Probe; 2]>,
    /// Patterns poked per mirror.
    pub patterns: [usize; 2],
    /// Frames taken.
    pub frames: u64,
    /// Frames the bench published that the calibration never saw.
    pub missed: u64,
    /// Seconds from the first frame to the last.
    pub seconds: f64,
    /// H_T and H_W (slopes × modes, rad per m RMS of mode).
    pub h: [Mat<f64>; 2],
    /// The actuator responses (slopes × actuators, rad per surface m), zonal and Hadamard.
    pub h_act: Option<[Mat<f64>; 2]>,
    /// Reference slopes with both mirrors flat, rad.
    pub reference: Vec<f64>,
    /// Each slope's noise in one frame, rad RMS.
    pub noise: Vec<f64>,
    /// Each mode's SNR (its response over its noise), per mirror.
    pub snr: [Vec<f64>; 2],
    /// Actuators below [`Options::dead_fraction`] of the median, per mirror (zonal and
    /// Hadamard).
    pub dead: Option<[Vec<DeadActuator>; 2]>,
    /// ‖H − H_model‖_F / ‖H_model‖_F against the design's H_T and H_W.
    pub model_difference: [f64; 2],
}

/// The poke amplitudes of `options` on `target`, checked: finite, > 0, within each stroke.
pub fn amplitudes(target: &Target, options: &Options) -> Result<[f64; 2]> {
    let mut out = [0.0; 2];
    for (m, flag) in ["--amplitude", "--amplitude-woofer"]
        .into_iter()
        .enumerate()
    {
        let a = options.amplitude[m].unwrap_or_else(|| target.default_amplitude(m));
        let stroke = target.strokes[m];
        if !(a.is_finite() && a > 0.0 && a <= stroke) {
            return Err(Error::invalid(
                flag,
                a,
                format!(
                    "must be > 0 and at most the {}'s stroke, {stroke:e} surface m (default \
                     {:e}: {} of it, at most {DEFAULT_AMPLITUDE_M:e})",
                    MIRRORS[m],
                    target.default_amplitude(m),
                    DEFAULT_STROKE_FRACTION
                ),
            ));
        }
        out[m] = a;
    }
    Ok(out)
}

/// Calibrates the bench behind the streams of `options` for `target`; see the
/// [module documentation](self). `Ok(None)`: stopped (both mirrors flat). `events` is called
/// on the calling thread for what the caller should print.
pub fn run(
    target: &Target,
    options: &Options,
    stop: &AtomicBool,
    events: &mut dyn FnMut(Event),
) -> Result<Option<Measurement>> {
    let amplitude = amplitudes(target, options)?;
    if !(options.dead_fraction > 0.0 && options.dead_fraction < 1.0) {
        return Err(Error::invalid(
            "dead fraction",
            options.dead_fraction,
            "must be in (0, 1)",
        ));
    }
    let m = &target.design.matrices;
    let a = [&m.a_t, &m.a_w];
    let slopes = m.recon.ncols();
    let plan = |k: usize| -> Result<MirrorPlan> {
        Ok(MirrorPlan {
            patterns: patterns::Patterns::new(options.basis, a[k].as_ref())?,
            probe: schedule::first_mode(a[k].as_ref()),
            amplitude: amplitude[k],
            actuators: a[k].nrows(),
        })
    };
    let mut calibrator = Calibrator::new(
        [plan(0)?, plan(1)?],
        slopes,
        options.frames_per_poke,
        options.settle.map(|s| [s, s]),
    )?;
    crate::live::check_input(&target.input, slopes)?;
    crate::live::distinct_streams(&options.wfs, &options.tweeter, &options.woofer)?;
    let [grid_t, grid_w] = target.grids.clone();
    let mut outputs = [
        MirrorOutput::open(&options.dir, &options.tweeter, "--tweeter", grid_t)?,
        MirrorOutput::open(&options.dir, &options.woofer, "--woofer", grid_w)?,
    ];
    let shared = Arc::new(server::Shared::default());
    let socket = match &options.socket {
        Some(p) => Some(server::start(p, shared.clone())?),
        None => None,
    };
    let result = measure(
        target,
        options,
        &mut calibrator,
        &mut outputs,
        &shared,
        stop,
        events,
    );
    // Whatever happened: both mirrors flat.
    let zeros = [0, 1].map(|k| vec![0f32; a[k].nrows()]);
    let flat = outputs
        .iter_mut()
        .zip(&zeros)
        .try_for_each(|(o, z)| o.write(z));
    shared.ended.store(true, Ordering::Relaxed);
    if let Some(h) = socket {
        let _ = h.join();
    }
    let taken = result?;
    flat?;
    let Some((missed, seconds)) = taken else {
        return Ok(None);
    };
    finish(target, options, &calibrator, amplitude, missed, seconds).map(Some)
}

/// The frame loop: `Some((missed, seconds))` when the calibration is over, `None` if stopped.
fn measure(
    target: &Target,
    options: &Options,
    calibrator: &mut Calibrator,
    outputs: &mut [MirrorOutput; 2],
    shared: &server::Shared,
    stop: &AtomicBool,
    events: &mut dyn FnMut(Event),
) -> Result<Option<(u64, f64)>> {
    let stopped = || stop.load(Ordering::Relaxed) || shared.stop.load(Ordering::Relaxed);
    for (o, c) in outputs.iter_mut().zip(calibrator.commands()) {
        o.write(c)?;
    }
    let stream = await_stream(&options.dir, &options.wfs, &mut |waiting| {
        if let Some(m) = waiting {
            events(Event::Waiting(m));
        }
        Ok(stopped())
    })?;
    let Some(stream) = stream else {
        return Ok(None);
    };
    let n = target.design.matrices.recon.ncols();
    let mut wfs = WfsReader::attach(stream, &target.input, n, Wait::Semaphore)?;
    shared.attached.store(true, Ordering::Relaxed);
    let mut status = Status::default();
    let mut slopes = vec![0f32; n];
    let slice = options.timeout.min(Duration::from_millis(50));
    let mut since = Instant::now();
    let mut start = None;
    let mut settled = false;
    loop {
        if stopped() {
            return Ok(None);
        }
        let [t, w] = &*outputs;
        if let Some(why) = crate::live::cut_short([wfs.stream(), t.stream(), w.stream()]) {
            return Err(Error::invalid(
                "bench",
                why.replace("loop stopped, mirrors held", "calibration stopped"),
                "must keep its streams while the calibration runs",
            ));
        }
        let Some(cnt0) = wfs.next(slice, &mut slopes, &mut status)? else {
            if since.elapsed() >= options.timeout {
                return Err(Error::invalid(
                    "bench",
                    format!(
                        "no frame on stream {} for {} ms",
                        options.wfs,
                        options.timeout.as_millis()
                    ),
                    "must publish camera frames while the calibration runs (both mirrors are \
                     flat again; nothing was written)",
                ));
            }
            continue;
        };
        since = Instant::now();
        start.get_or_insert(since);
        let done = calibrator.on_frame(&slopes)?;
        for (o, c) in outputs.iter_mut().zip(calibrator.commands()) {
            o.write(c)?;
        }
        let frames = calibrator.frames();
        shared.frames.store(frames, Ordering::Relaxed);
        shared.missed.store(status.missed, Ordering::Relaxed);
        shared.cnt0.store(cnt0, Ordering::Relaxed);
        if !settled
            && let (Some(total), Some(settle)) = (calibrator.total_frames(), calibrator.settle())
        {
            settled = true;
            shared.total.store(total, Ordering::Relaxed);
            events(Event::Settled {
                probes: calibrator.probes(),
                settle,
                frames: total,
            });
        }
        if frames.is_multiple_of(50) {
            events(Event::Frame(frames));
        }
        if done {
            let seconds = start.map_or(0.0, |s| s.elapsed().as_secs_f64());
            return Ok(Some((status.missed, seconds)));
        }
    }
}

/// The matrices, noise, SNR and dead actuators of a finished calibration.
fn finish(
    target: &Target,
    options: &Options,
    c: &Calibrator,
    amplitude: [f64; 2],
    missed: u64,
    seconds: f64,
) -> Result<Measurement> {
    let m = &target.design.matrices;
    let a = [&m.a_t, &m.a_w];
    let model = [&m.h_t, &m.h_w];
    let noise = c.noise();
    let mut h = Vec::with_capacity(2);
    let mut snr = Vec::with_capacity(2);
    let mut h_act = Vec::with_capacity(2);
    let mut dead = Vec::with_capacity(2);
    let mut difference = [0.0; 2];
    for k in 0..2 {
        let p = &c.mirrors()[k].patterns;
        let w = p.mode_weights(a[k].as_ref());
        let hk = &c.responses[k] * &w;
        snr.push(patterns::mode_snr(
            hk.as_ref(),
            w.as_ref(),
            amplitude[k],
            c.frames_per_poke(),
            &noise,
        ));
        difference[k] = (&hk - model[k]).norm_l2() / model[k].norm_l2();
        if let Some(act) = p.actuator_responses(c.responses[k].as_ref()) {
            dead.push(patterns::dead_actuators(
                act.as_ref(),
                model[k].as_ref(),
                a[k].as_ref(),
                options.dead_fraction,
            )?);
            h_act.push(act);
        }
        h.push(hk);
    }
    let pair = |mut v: Vec<Mat<f64>>| -> Option<[Mat<f64>; 2]> {
        let w = v.pop()?;
        let t = v.pop()?;
        Some([t, w])
    };
    let [h_t, h_w] = pair(h).ok_or_else(|| Error::Numerical("two mirrors".into()))?;
    let [snr_t, snr_w]: [Vec<f64>; 2] = snr
        .try_into()
        .map_err(|_| Error::Numerical("two mirrors".into()))?;
    let dead = match dead.len() {
        2 => {
            let w = dead.pop().unwrap_or_default();
            let t = dead.pop().unwrap_or_default();
            Some([t, w])
        }
        _ => None,
    };
    Ok(Measurement {
        design: target.path.clone(),
        design_hash: basis_hash(&m.a_t, &m.a_w),
        basis: options.basis,
        pixels: matches!(target.input, Input::Pixels(_)),
        amplitude,
        frames_per_poke: c.frames_per_poke(),
        reference_frames: c.reference_frames(),
        settle: c.settle().unwrap_or_default(),
        probes: c.probes(),
        patterns: [
            c.mirrors()[0].patterns.count(),
            c.mirrors()[1].patterns.count(),
        ],
        frames: c.frames(),
        missed,
        seconds,
        h: [h_t, h_w],
        h_act: pair(h_act),
        reference: c.reference.clone(),
        noise,
        snr: [snr_t, snr_w],
        dead,
        model_difference: difference,
    })
}

/// FNV-1a over the bits of A_T then A_W, as 16 hex digits.
pub fn basis_hash(a_t: &Mat<f64>, a_w: &Mat<f64>) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for a in [a_t, a_w] {
        for x in [a.nrows() as u64, a.ncols() as u64] {
            for b in x.to_le_bytes() {
                h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
            }
        }
        for j in 0..a.ncols() {
            for &v in a.col(j).iter() {
                for b in v.to_bits().to_le_bytes() {
                    h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
                }
            }
        }
    }
    format!("{h:016x}")
}

impl Measurement {
    /// Writes the measurement (atomically, [`fits::write`]): HDUs `H_T`, `H_W` (slopes ×
    /// modes, rad per m, as the design file's: `[sensor.calibration] kind = "measured"` reads
    /// them), `REFERENCE` and `NOISE` (slopes, rad), for zonal and Hadamard pokes `H_ACT_T` and
    /// `H_ACT_W` (slopes × actuators, rad per surface m); in the primary header the amplitudes
    /// (`AMP_T`, `AMP_W`), frames (`NFRAMES`, `FRAMES`, `REFFRAME`), settling and latency
    /// (`SETTLE_T`, `SETTLE_W`, `LATENCY`, `LATENC_W`), `DATE`, and the design (`DESIGN`, its
    /// file name; `DSGNHASH`, [`basis_hash`]).
    pub fn write(&self, path: &Path) -> Result<()> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let name = self
            .design
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        let name: String = name.chars().take(68).collect();
        let mut keys = vec![
            Key::str("DESIGN", &name, "design file measured for"),
            Key::str("DSGNHASH", &self.design_hash, "FNV-1a of its A_T, A_W"),
            Key::str(
                "DATE",
                &crate::io::aot::iso_utc(now),
                "UTC of the measurement",
            ),
            Key::str("BASIS", self.basis.name(), "patterns poked"),
            Key::str(
                "INPUT",
                if self.pixels { "pixels" } else { "slopes" },
                "WFS stream",
            ),
            Key::float("AMP_T", self.amplitude[0], "[m] tweeter poke, surface"),
            Key::float("AMP_W", self.amplitude[1], "[m] woofer poke, surface"),
            Key::int(
                "FRAMES",
                self.frames_per_poke as i64,
                "frames kept per sign",
            ),
            Key::int(
                "REFFRAME",
                self.reference_frames as i64,
                "frames of REFERENCE",
            ),
            Key::int("NFRAMES", self.frames as i64, "frames taken"),
            Key::int("MISSED", self.missed as i64, "frames missed"),
            Key::int("SETTLE_T", self.settle[0] as i64, "frames skipped, tweeter"),
            Key::int("SETTLE_W", self.settle[1] as i64, "frames skipped, woofer"),
            Key::bool("SETTLEMS", self.probes.is_some(), "settling measured"),
        ];
        if let Some(p) = self.probes {
            keys.push(Key::int(
                "LATENCY",
                p[0].latency_frames as i64,
                "frames, tweeter",
            ));
            keys.push(Key::int(
                "LATENC_W",
                p[1].latency_frames as i64,
                "frames, woofer",
            ));
        }
        let mut hdus = vec![
            Hdu::matrix("H_T", self.h[0].as_ref(), "rad/m")
                .comment("measured interaction matrix of the tweeter modes (slopes x modes)"),
            Hdu::matrix("H_W", self.h[1].as_ref(), "rad/m")
                .comment("measured interaction matrix of the woofer modes (slopes x modes)"),
            Hdu::array("REFERENCE", &[self.reference.len()], &self.reference, "rad")?
                .comment("mean slopes with both mirrors flat"),
            Hdu::array("NOISE", &[self.noise.len()], &self.noise, "rad")?
                .comment("RMS of each slope in one frame, pooled over the phases"),
        ];
        if let Some(act) = &self.h_act {
            hdus.push(
                Hdu::matrix("H_ACT_T", act[0].as_ref(), "rad/m")
                    .comment("tweeter actuator responses (slopes x actuators), per surface m"),
            );
            hdus.push(
                Hdu::matrix("H_ACT_W", act[1].as_ref(), "rad/m")
                    .comment("woofer actuator responses (slopes x actuators), per surface m"),
            );
        }
        fits::write(path, &keys, &hdus)
    }

    /// The summary `wtao calibrate --json` prints.
    pub fn summary(&self, out: Option<&Path>) -> Summary {
        let per = |f: &dyn Fn(usize) -> MirrorSummary| Mirrors {
            tweeter: f(0),
            woofer: f(1),
        };
        Summary {
            out: out.map(Path::to_path_buf),
            design: self.design.clone(),
            basis: self.basis,
            input: if self.pixels { "pixels" } else { "slopes" },
            frames: self.frames,
            missed: self.missed,
            seconds: self.seconds,
            frames_per_poke: self.frames_per_poke,
            reference_frames: self.reference_frames,
            settle_measured: self.probes.is_some(),
            noise_median_rad: crate::design::median_and_max(&self.noise).0,
            reference_rms_rad: (self.reference.iter().map(|r| r * r).sum::<f64>()
                / self.reference.len().max(1) as f64)
                .sqrt(),
            mirrors: per(&|k| {
                let snr = &self.snr[k];
                let mut order: Vec<usize> = (0..snr.len()).collect();
                order.sort_by(|&i, &j| snr[i].total_cmp(&snr[j]));
                MirrorSummary {
                    amplitude_m: self.amplitude[k],
                    patterns: self.patterns[k],
                    settle_frames: self.settle[k],
                    latency_frames: self.probes.map(|p| p[k].latency_frames),
                    model_difference: self.model_difference[k],
                    snr: snr.iter().map(|&s| s.is_finite().then_some(s)).collect(),
                    weakest_modes: order.iter().take(5).copied().collect(),
                    dead_actuators: self.dead.as_ref().map(|d| d[k].clone()),
                }
            }),
        }
    }
}

/// What `wtao calibrate --json` prints.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Summary {
    /// The file written.
    pub out: Option<PathBuf>,
    /// The design measured for.
    pub design: PathBuf,
    /// What was poked.
    pub basis: Basis,
    /// `slopes` or `pixels`.
    pub input: &'static str,
    /// Frames taken.
    pub frames: u64,
    /// Frames the bench published that were not seen.
    pub missed: u64,
    /// Seconds from the first frame to the last.
    pub seconds: f64,
    /// Frames kept per sign.
    pub frames_per_poke: usize,
    /// Frames of the reference.
    pub reference_frames: usize,
    /// Whether the settling times were measured (else `--settle`).
    pub settle_measured: bool,
    /// Median per-slope noise, rad RMS.
    pub noise_median_rad: f64,
    /// RMS of the reference slopes, rad.
    pub reference_rms_rad: f64,
    /// Per mirror.
    #[serde(flatten)]
    pub mirrors: Mirrors,
}

/// One summary per mirror.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Mirrors {
    /// The tweeter's.
    pub tweeter: MirrorSummary,
    /// The woofer's.
    pub woofer: MirrorSummary,
}

/// One mirror's part of [`Summary`].
#[derive(Clone, Debug, serde::Serialize)]
pub struct MirrorSummary {
    /// Poke amplitude, surface m.
    pub amplitude_m: f64,
    /// Patterns poked.
    pub patterns: usize,
    /// Frames skipped after each change.
    pub settle_frames: usize,
    /// Frames to half the response, if measured.
    pub latency_frames: Option<usize>,
    /// ‖H − H_model‖_F / ‖H_model‖_F.
    pub model_difference: f64,
    /// Each mode's SNR (`null`: no noise measured).
    pub snr: Vec<Option<f64>>,
    /// The five modes of lowest SNR, weakest first.
    pub weakest_modes: Vec<usize>,
    /// Actuators below the dead fraction of the median (zonal and Hadamard pokes).
    pub dead_actuators: Option<Vec<DeadActuator>>,
}

#[cfg(test)]
mod tests;
