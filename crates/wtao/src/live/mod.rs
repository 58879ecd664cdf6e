//! The controller on a live bench: slopes in from a shared-memory stream, both mirrors' commands
//! out to two more, at the camera's rate, with the guards a bench needs. `wtao run` is this
//! module's [`run`]; `wtao ctl` talks to it through [`ctl`].
//!
//! **One frame.** Wait for the WFS stream's next frame ([`Wait::Semaphore`]: `sem_timedwait` on
//! a claimed semaphore; [`Wait::Spin`]: poll cnt0), copy it (a torn copy is read again), count
//! cnt0 gaps as missed frames, subtract the reference slopes, step the
//! [`RtController`] (the one `wtao simulate` runs) if the loop is closed, and write each mirror's
//! commands as a float32 map over its actuator lattice, in micrometres of surface (0 at sites
//! without an actuator). Latency is from the WFS frame's write time to the end of the second
//! mirror write, on the streams' clock ([`crate::io::stream::stream_clock_ns`]).
//!
//! **Guards.** A frame with a non-finite slope, or one that would give a non-finite state, is
//! rejected by the controller: the mirrors hold (the held commands are written again, so a
//! lockstep bench moves on). No frame for [`LoopOptions::timeout`]: the mirrors hold, the
//! time-out is counted and reported once, the WFS stream's file is watched for a re-creation
//! (a new inode) and re-attached, and the loop resumes with the next frame. A loop that
//! diverges (more than [`Guard::clipped_fraction`] of either mirror's actuators clipped, or the
//! slope RMS above [`Guard::slope_rms_rad`], for [`Guard::frames`] frames in a row) opens
//! itself, holds the mirrors and says why. On `stop` (SIGINT/SIGTERM, or `wtao ctl stop`) the
//! loop opens, the mirrors hold, the telemetry is flushed and the summary returned.
//!
//! The loop thread allocates nothing per frame and takes no lock: requests from [`ctl`] come
//! through a channel read between frames.

pub mod camera;
pub mod ctl;
pub mod display;
pub mod latency;
pub mod pixels;
pub mod realtime;
pub mod web;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, TryRecvError, channel};
use std::time::{Duration, Instant};

use crate::control::law::{Gains, ModalGains};
use crate::io::stream::{Datatype, Stream, stream_clock_ns};
use crate::io::telemetry::{
    FLAG_REJECTED, FLAG_REPEATED, RecordLayout, Telemetry, TelemetrySummary,
};
use crate::optics::mirror::ActuatorGrid;
use crate::rtc::{RtController, RtDesign, RtOptions, Strokes};
use crate::{Error, Result};
use ctl::{Action, Message, Reply, Request};
use latency::{Histogram, Percentiles};

/// Micrometres per metre: mirror streams carry surface in µm.
pub const UM_PER_M: f32 = 1e6;

/// Semaphore index the loop prefers on the WFS stream.
pub const PREFERRED_SEMAPHORE: usize = 2;

/// Telemetry records the ring holds before the writer must catch up (about 4 s at 1 kHz).
pub const TELEMETRY_RING: usize = 4096;

/// How the loop waits for the next WFS frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Wait {
    /// Block in `sem_timedwait` on a claimed semaphore (the CPU is free between frames).
    Semaphore,
    /// Spin on the frame counter (the lowest latency; the loop's CPU stays busy).
    Spin,
}

impl Wait {
    /// `semaphore` or `spin`; `flag` names the option in the error.
    pub fn parse(text: &str, flag: &str) -> Result<Wait> {
        match text {
            "semaphore" => Ok(Wait::Semaphore),
            "spin" => Ok(Wait::Spin),
            _ => Err(Error::invalid(flag, text, "must be semaphore or spin")),
        }
    }
}

/// When the loop opens itself; see the [module documentation](self).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Guard {
    /// Fraction of either mirror's actuators clipped in a frame, above which the frame counts
    /// as diverging.
    pub clipped_fraction: f64,
    /// Slope RMS (radians) above which a frame counts as diverging (infinite: never).
    pub slope_rms_rad: f64,
    /// Diverging frames in a row that open the loop.
    pub frames: u64,
}

impl Default for Guard {
    /// A quarter of either mirror clipped, for 100 frames in a row; no slope limit.
    fn default() -> Self {
        Guard {
            clipped_fraction: 0.25,
            slope_rms_rad: f64::INFINITY,
            frames: 100,
        }
    }
}

/// What the WFS stream carries.
#[derive(Clone, Debug)]
pub enum Input {
    /// float32 slopes in the design's order (any shape with that many elements).
    Slopes,
    /// Camera frames of the design's lenslet array (any numeric type, width × width), turned
    /// into slopes by [`pixels::Camera`].
    Pixels(Box<pixels::Camera>),
}

/// How `wtao run` runs.
#[derive(Clone, Debug)]
pub struct LoopOptions {
    /// What the WFS stream carries.
    pub input: Input,
    /// Reference slopes subtracted from every frame's (`None`: none until `wtao ctl reference`).
    pub reference: Option<Vec<f32>>,
    /// The stream directory ([`crate::io::stream::shm_dir`]).
    pub dir: PathBuf,
    /// The WFS stream: float32 slopes in the design's order.
    pub wfs: String,
    /// The tweeter's command stream (created if absent).
    pub tweeter: String,
    /// The woofer's command stream (created if absent).
    pub woofer: String,
    /// Frames to run; `None`: until stopped.
    pub frames: Option<u64>,
    /// No frame for this long: hold, count, say so.
    pub timeout: Duration,
    /// How to wait for frames.
    pub wait: Wait,
    /// CPU to pin the loop thread to.
    pub cpu: Option<usize>,
    /// Divergence guard.
    pub guard: Guard,
    /// The ctl socket; `None`: no `wtao ctl`.
    pub socket: Option<PathBuf>,
    /// Telemetry file (.fits or .tlm).
    pub telemetry: Option<PathBuf>,
    /// Threads of the controller's product.
    pub threads: usize,
    /// Storage of the controller's stacked matrix.
    pub precision: crate::rtc::kernel::Precision,
}

/// What the loop says as it runs, for its caller to print (at most once per episode).
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// The WFS stream does not exist yet; waiting for it.
    WaitingForStream(String),
    /// A real-time request the machine refused (pinning is an error, not this).
    Degraded(String),
    /// No frame for the time-out: holding.
    Timeout(Duration),
    /// Frames came back after a time-out.
    Resumed,
    /// The WFS stream was re-created and re-attached.
    Reattached(String),
    /// The divergence guard opened the loop.
    GuardOpened(String),
    /// A request from `wtao ctl`, and what came of it.
    Control(String),
}

/// The loop's counts and state (`wtao ctl status --json`, and the summary at the end).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Status {
    /// Frames processed.
    pub frames: u64,
    /// Frames the WFS stream published that the loop never saw (cnt0 gaps).
    pub missed: u64,
    /// Frames the controller rejected (a NaN, infinite or absurd slope, `rtc::MAX_SLOPE`):
    /// mirrors held.
    pub rejected: u64,
    /// Frames that repeated the previous one bit for bit (a stuck camera or pipeline): not
    /// integrated twice, mirrors held.
    #[serde(default)]
    pub repeated: u64,
    /// Frames left out of a reference recording because a slope was NaN, infinite or absurd
    /// (|s| > `rtc::MAX_SLOPE`): one such frame would poison the reference and so every later
    /// frame.
    #[serde(default)]
    pub reference_rejected: u64,
    /// Time-outs (no frame for the time-out).
    pub timeouts: u64,
    /// Copies read again because the writer was writing.
    pub torn: u64,
    /// Tweeter actuator-frames clipped.
    pub tweeter_clipped: u64,
    /// Woofer actuator-frames clipped.
    pub woofer_clipped: u64,
    /// Whether the WFS stream is attached (frames are taken from then on).
    pub attached: bool,
    /// Whether the loop is closed.
    pub closed: bool,
    /// Why the loop opened itself, if it did.
    pub guard: Option<String>,
    /// Whether reference slopes are subtracted.
    pub reference: bool,
    /// Gains and leaks in use.
    pub gains: GainsView,
    /// The WFS frame counter last processed.
    pub cnt0: u64,
    /// Latency, write of the WFS frame to the end of both mirror writes.
    pub latency: Percentiles,
    /// Of which the controller's step (reference, law, guard), alone.
    pub step: Percentiles,
    /// Telemetry records dropped (the writer fell behind).
    pub telemetry_dropped: u64,
}

/// Gains and leaks, as `wtao ctl status` shows them.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GainsView {
    /// Crossover pole α.
    pub alpha: f64,
    /// Tweeter gain g_t.
    pub gain: f64,
    /// Woofer gain g_w.
    pub gain_woofer: f64,
    /// Tweeter leak γ_t.
    pub leak: f64,
    /// Woofer leak γ_w.
    pub leak_woofer: f64,
    /// The per-mode gains' range, (tweeter min, max, woofer min, max), when the law runs them in
    /// place of `gain` and `gain_woofer`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub per_mode: Option<[f64; 4]>,
}

impl From<Gains> for GainsView {
    fn from(g: Gains) -> Self {
        GainsView {
            alpha: g.alpha,
            gain: g.gain_tweeter,
            gain_woofer: g.gain_woofer,
            leak: g.gamma_tweeter,
            leak_woofer: g.gamma_woofer,
            per_mode: None,
        }
    }
}

impl GainsView {
    /// `gains`, with the range of the per-mode gains `modal` where the law runs them.
    pub fn with_modal(gains: Gains, modal: Option<&ModalGains>) -> GainsView {
        GainsView {
            per_mode: modal.map(|m| {
                let [[t0, t1], [w0, w1]] = m.ranges();
                [t0, t1, w0, w1]
            }),
            ..gains.into()
        }
    }

    /// What `controller` runs.
    pub fn of(controller: &RtController) -> GainsView {
        Self::with_modal(controller.gains(), controller.modal_gains())
    }
}

/// What a run returns.
#[derive(Clone, Debug)]
pub struct Summary {
    /// The final status.
    pub status: Status,
    /// What the telemetry writer did, if there was one.
    pub telemetry: Option<TelemetrySummary>,
}

/// Reference slopes from the first image of a FITS file (`--reference`): every value finite.
/// Their count is checked against the design by [`run`].
pub fn read_reference(path: &Path) -> Result<Vec<f32>> {
    let image = crate::io::fits::read(path)?
        .images
        .into_iter()
        .find(|i| !i.data.is_empty())
        .ok_or_else(|| Error::invalid("--reference", path.display(), "must hold an image"))?;
    if let Some(v) = image.data.iter().find(|v| !v.is_finite()) {
        return Err(Error::invalid(
            "--reference",
            format!("{} (a slope {v})", path.display()),
            "must be finite everywhere",
        ));
    }
    Ok(image.data.iter().map(|&v| v as f32).collect())
}

/// One mirror's command stream as a loop writes it: a float32 map over the mirror's actuator
/// lattice, in micrometres of surface (0 at sites without an actuator); created if absent,
/// refused (naming it) if present with another shape.
pub(crate) struct MirrorOutput {
    stream: Stream,
    grid: ActuatorGrid,
    map: Vec<f32>,
}

impl MirrorOutput {
    /// Opens (or creates) the mirror stream `name` and takes it as its one writer
    /// ([`Stream::claim_writer`]); `flag` names the option.
    pub(crate) fn open(
        dir: &Path,
        name: &str,
        flag: &str,
        grid: ActuatorGrid,
    ) -> Result<MirrorOutput> {
        let n = grid.side;
        let mut stream = Stream::open_or_create(dir, name, &[n, n], Datatype::F32)?;
        stream.claim_writer(flag)?;
        Ok(MirrorOutput {
            stream,
            map: vec![0.0; n * n],
            grid,
        })
    }

    /// The stream.
    pub(crate) fn stream(&self) -> &Stream {
        &self.stream
    }

    /// Writes `commands` (surface metres, actuator order).
    pub(crate) fn write(&mut self, commands: &[f32]) -> Result<()> {
        self.grid.scatter(commands, UM_PER_M, &mut self.map);
        self.stream.write(&self.map)?;
        Ok(())
    }
}

/// What to say when one of `streams` was cut short by another process (it reads zero from
/// then on), if one was.
pub(crate) fn cut_short(streams: [&Stream; 3]) -> Option<String> {
    streams.into_iter().find(|s| s.truncated()).map(|s| {
        format!(
            "stream {} ({}) was cut short by another process: loop stopped, mirrors held",
            s.name(),
            s.path().display()
        )
    })
}

/// Three different streams: a loop must not read what it writes, nor drive both mirrors
/// through one stream (and its writer lock is one per stream).
pub(crate) fn distinct_streams(wfs: &str, tweeter: &str, woofer: &str) -> Result<()> {
    for (flag, name, other_flag, other) in [
        ("--tweeter", tweeter, "--wfs", wfs),
        ("--woofer", woofer, "--wfs", wfs),
        ("--woofer", woofer, "--tweeter", tweeter),
    ] {
        if name == other {
            return Err(Error::invalid(
                flag,
                name,
                format!("is also the {other_flag} stream: give each its own stream"),
            ));
        }
    }
    Ok(())
}

/// Waits for the WFS stream `name` to appear in `dir` and opens it. `poll` is called every
/// 20 ms meanwhile (a loop serves its requests there), with the "waiting for stream" message
/// the first time; it returns true to stop waiting (then `Ok(None)`).
pub(crate) fn await_stream(
    dir: &Path,
    name: &str,
    poll: &mut dyn FnMut(Option<String>) -> Result<bool>,
) -> Result<Option<Stream>> {
    let path = crate::io::stream::stream_path(dir, name);
    let (mut said, mut appeared): (bool, Option<Instant>) = (false, None);
    loop {
        let message = (!said && !path.exists())
            .then(|| format!("waiting for stream {name} ({})", path.display()));
        said |= message.is_some();
        if poll(message)? {
            return Ok(None);
        }
        if path.exists() {
            match Stream::open(dir, name) {
                Ok(s) => return Ok(Some(s)),
                // A stream being created has no version yet: give its writer a second.
                Err(Error::Fits { .. })
                    if appeared.get_or_insert_with(Instant::now).elapsed()
                        < Duration::from_secs(1) => {}
                Err(e) => return Err(e),
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A camera's slopes against the design's `slopes`.
pub(crate) fn check_input(input: &Input, slopes: usize) -> Result<()> {
    match input {
        Input::Pixels(c) if c.slopes() != slopes => Err(Error::shape(
            "the design's camera (WFS_SUBAPS) against its reconstructor (slopes)",
            slopes,
            c.slopes(),
        )),
        _ => Ok(()),
    }
}

/// The WFS stream as a loop takes its frames: float32 slopes in the design's order, or camera
/// frames turned into slopes ([`pixels::Camera`]); each frame read whole (a torn copy is read
/// again), cnt0 gaps counted as missed frames.
pub(crate) struct WfsReader {
    stream: Stream,
    camera: Option<pixels::Camera>,
    wait: Wait,
    slopes: usize,
    last: u64,
}

impl WfsReader {
    /// Attaches `stream`, carrying `input` for a design of `slopes` slopes: its shape checked, a
    /// semaphore claimed for [`Wait::Semaphore`]; frames are taken from the next one published.
    pub(crate) fn attach(
        mut stream: Stream,
        input: &Input,
        slopes: usize,
        wait: Wait,
    ) -> Result<WfsReader> {
        check_input(input, slopes)?;
        let camera = match input {
            Input::Slopes => None,
            Input::Pixels(c) => Some((**c).clone()),
        };
        if wait == Wait::Semaphore {
            stream.claim_semaphore(PREFERRED_SEMAPHORE)?;
        }
        let reader = WfsReader {
            last: stream.cnt0(),
            stream,
            camera,
            wait,
            slopes,
        };
        reader.check()?;
        Ok(reader)
    }

    /// The stream's shape against the design's slopes or camera.
    fn check(&self) -> Result<()> {
        let s = &self.stream;
        if let Some(w) = self.camera.as_ref().map(|c| c.width()) {
            if s.size() != [w, w] {
                return Err(Error::invalid(
                    format!("stream {} (--wfs, --input pixels)", s.name()),
                    format!("{} {:?}", s.datatype(), s.size()),
                    format!("must be a {w} x {w} camera frame of the design's lenslet array"),
                ));
            }
            Ok(())
        } else if s.len() != self.slopes {
            Err(Error::invalid(
                format!("stream {} (--wfs)", s.name()),
                format!("{} {:?} ({} elements)", s.datatype(), s.size(), s.len()),
                format!(
                    "must hold the design's {} slopes (x then y over the valid subapertures)",
                    self.slopes
                ),
            ))
        } else {
            Ok(())
        }
    }

    /// The stream.
    pub(crate) fn stream(&self) -> &Stream {
        &self.stream
    }

    /// Waits up to `slice` for a frame after the last one taken and reads it into `slopes`;
    /// its cnt0, or `None` if none came (or every copy was torn by the writer). Torn copies
    /// and missed frames are counted in `status`.
    pub(crate) fn next(
        &mut self,
        slice: Duration,
        slopes: &mut [f32],
        status: &mut Status,
    ) -> Result<Option<u64>> {
        let posted = match self.wait {
            Wait::Semaphore => self.stream.wait(slice)?,
            Wait::Spin => self.stream.wait_spin(self.last, slice),
        };
        if !posted || self.stream.cnt0() == self.last {
            return Ok(None);
        }
        let mut got = None;
        for attempt in 0..4 {
            let target = match self.camera.as_mut() {
                Some(c) => c.frame_mut(),
                None => &mut slopes[..],
            };
            got = self.stream.read_f32(target)?;
            if got.is_some() {
                break;
            }
            if attempt < 3 {
                status.torn += 1;
            }
        }
        let Some(cnt0) = got else { return Ok(None) };
        // A copy taken while the file was cut short (its mapping guarded) is no frame.
        if self.stream.truncated() {
            return Ok(None);
        }
        if let Some(c) = self.camera.as_mut() {
            c.measure(slopes)?;
        }
        if cnt0 > self.last + 1 {
            status.missed += cnt0 - self.last - 1;
        }
        self.last = cnt0;
        Ok(Some(cnt0))
    }

    /// After a time-out: if the stream's file was re-created, attaches the new one (its shape
    /// checked, frames from its next one). `None`: not re-created.
    pub(crate) fn reattach(&mut self, path: &Path) -> Option<Result<()>> {
        if !(self.stream.recreated() && path.exists()) {
            return None;
        }
        Some(self.stream.reopen().and_then(|()| {
            self.check()?;
            self.last = self.stream.cnt0();
            Ok(())
        }))
    }
}

/// Runs the loop of `design` on the streams of `options` until `stop`, the frame count, or
/// `wtao ctl stop`; see the [module documentation](self). `events` is called on the loop thread
/// for what the caller should print.
pub fn run(
    design: &RtDesign,
    options: &LoopOptions,
    stop: &AtomicBool,
    events: &mut dyn FnMut(Event),
) -> Result<Summary> {
    let [grid_t, grid_w] = design.grids.clone().ok_or_else(|| Error::Fits {
        path: design.path.clone(),
        hdu: "ACTMAP_T".into(),
        problem: "no actuator maps ACTMAP_T/ACTMAP_W: write the design again with `wtao design \
                  --out` (this version adds them)"
            .into(),
    })?;
    let strokes: Strokes = design.strokes.clone().ok_or_else(|| Error::Fits {
        path: design.path.clone(),
        hdu: "PRIMARY".into(),
        problem: "no header keys STROKE_T and STROKE_W (surface m)".into(),
    })?;
    let mut rt_options: RtOptions = design.options();
    rt_options.threads = options.threads;
    rt_options.precision = options.precision;
    let mut controller = RtController::from_design(design, strokes.clone(), rt_options)?;
    let shape = controller.shape();
    check_input(&options.input, shape.slopes)?;
    distinct_streams(&options.wfs, &options.tweeter, &options.woofer)?;
    let mut tweeter = MirrorOutput::open(&options.dir, &options.tweeter, "--tweeter", grid_t)?;
    let mut woofer = MirrorOutput::open(&options.dir, &options.woofer, "--woofer", grid_w)?;
    let mut telemetry = match &options.telemetry {
        Some(path) => Some(Telemetry::start(
            RecordLayout {
                slopes: shape.slopes,
                tweeter: shape.tweeter_actuators,
                woofer: shape.woofer_actuators,
            },
            TELEMETRY_RING,
            crate::io::telemetry::sink_for_path(path, "--telemetry")?,
        )?),
        None => None,
    };
    let (to_loop, requests) = channel::<Message>();
    let socket_stop = Arc::new(AtomicBool::new(false));
    let server = match &options.socket {
        Some(path) => Some(
            ctl::Server {
                design: design.clone(),
                strokes,
                options: rt_options,
                gains: controller.gains(),
                patience: options.timeout.max(Duration::from_millis(100)),
            }
            .start(path, to_loop, socket_stop.clone())?,
        ),
        None => None,
    };
    // The socket answers from here on; the frames start once the WFS stream exists.
    let mut state = LoopState {
        status: Status {
            closed: true,
            gains: GainsView::of(&controller),
            ..Status::default()
        },
        latency: Histogram::new(),
        step: Histogram::new(),
        slopes: vec![0.0; shape.slopes],
        previous: vec![0.0; shape.slopes],
        reference: vec![0.0; shape.slopes],
        recording: None,
        diverging: 0,
        stop_requested: false,
    };
    let wfs_path = crate::io::stream::stream_path(&options.dir, &options.wfs);
    if let Some(r) = &options.reference {
        if r.len() != shape.slopes {
            return Err(Error::shape(
                "reference slopes (--reference)",
                shape.slopes,
                r.len(),
            ));
        }
        state.reference.copy_from_slice(r);
        state.status.reference = true;
    }
    let opened = await_stream(&options.dir, &options.wfs, &mut |waiting| {
        if let Some(m) = waiting {
            events(Event::WaitingForStream(m));
        }
        if stop.load(Ordering::Relaxed) || state.stop_requested {
            return Ok(true);
        }
        state.serve(
            &requests,
            &mut controller,
            &mut tweeter,
            &mut woofer,
            &telemetry,
            events,
        )?;
        Ok(false)
    });
    let wfs = match opened {
        Ok(Some(w)) => w,
        stopped_or_failed => {
            socket_stop.store(true, Ordering::Relaxed);
            if let Some(h) = server {
                let _ = h.join();
            }
            let telemetry = telemetry.map(Telemetry::finish).transpose()?;
            stopped_or_failed?;
            state.status.closed = false;
            return Ok(Summary {
                status: state.status,
                telemetry,
            });
        }
    };
    let mut wfs = WfsReader::attach(wfs, &options.input, shape.slopes, options.wait)?;
    state.status.attached = true;
    // Threads spawned above keep every CPU; only the loop thread is pinned and raised.
    if let Some(cpu) = options.cpu {
        realtime::pin(cpu)?;
    }
    let fifo =
        if options.wait == Wait::Spin && realtime::rt_throttled() {
            Err("SCHED_FIFO not asked for: the kernel throttles real-time threads that never sleep \
             (sched_rt_runtime_us is not -1), so the spinning loop runs at normal priority on \
             its CPU"
            .to_string())
        } else {
            realtime::fifo()
        };
    for step in [realtime::lock_memory(), fifo] {
        if let Err(why) = step {
            events(Event::Degraded(why));
        }
    }
    // Frames published before the loop started are not this loop's: the reader takes them
    // from the current one.
    let slice = options.timeout.min(Duration::from_millis(50));
    let mut since_frame = Instant::now();
    let mut in_timeout = false;
    let mut refused_reopen = false;
    let result = (|| -> Result<()> {
        while !stop.load(Ordering::Relaxed) && !state.stop_requested {
            if options.frames.is_some_and(|n| state.status.frames >= n) {
                break;
            }
            // A stream cut short by another process reads zero from then on: stop with the
            // summary.
            if let Some(why) = cut_short([wfs.stream(), tweeter.stream(), woofer.stream()]) {
                events(Event::Degraded(why));
                break;
            }
            state.serve(
                &requests,
                &mut controller,
                &mut tweeter,
                &mut woofer,
                &telemetry,
                events,
            )?;
            let Some(cnt0) = wfs.next(slice, &mut state.slopes, &mut state.status)? else {
                if since_frame.elapsed() >= options.timeout && !in_timeout {
                    in_timeout = true;
                    state.status.timeouts += 1;
                    events(Event::Timeout(options.timeout));
                }
                if in_timeout {
                    match wfs.reattach(&wfs_path) {
                        Some(Ok(())) => {
                            refused_reopen = false;
                            events(Event::Reattached(format!(
                                "stream {} re-created: attached again",
                                wfs.stream().name()
                            )));
                        }
                        Some(Err(e)) if !refused_reopen => {
                            refused_reopen = true;
                            events(Event::Degraded(format!("{e}; mirrors held")));
                        }
                        _ => {}
                    }
                }
                continue;
            };
            since_frame = Instant::now();
            if in_timeout {
                in_timeout = false;
                events(Event::Resumed);
            }
            let t0 = wfs.stream().write_time_ns();
            let t_step = Instant::now();
            let flags = state.frame(&mut controller, &options.guard, events)?;
            state.step.add(t_step.elapsed().as_nanos() as u64);
            tweeter.write(controller.tweeter())?;
            woofer.write(controller.woofer())?;
            let latency = stream_clock_ns().saturating_sub(t0);
            state.latency.add(latency);
            state.status.frames += 1;
            state.status.cnt0 = cnt0;
            if let Some(t) = telemetry.as_mut() {
                t.record(
                    cnt0,
                    latency.min(u64::from(u32::MAX)) as u32,
                    flags,
                    &state.slopes,
                    controller.tweeter(),
                    controller.woofer(),
                )?;
            }
        }
        Ok(())
    })();
    // Stopped: open, hold (the mirrors keep the last commands written), flush.
    state.status.closed = false;
    socket_stop.store(true, Ordering::Relaxed);
    if let Some(h) = server {
        let _ = h.join();
    }
    let telemetry = telemetry.map(Telemetry::finish).transpose();
    result?;
    let telemetry = telemetry?;
    state.refresh(&controller, None);
    if let Some(t) = &telemetry {
        state.status.telemetry_dropped = t.dropped;
    }
    Ok(Summary {
        status: state.status,
        telemetry,
    })
}

/// Reference slopes being recorded.
struct Recording {
    frames: usize,
    seen: usize,
    reply: std::sync::mpsc::Sender<Reply>,
}

/// The loop thread's own state.
struct LoopState {
    status: Status,
    latency: Histogram,
    step: Histogram,
    slopes: Vec<f32>,
    /// The previous frame's slopes as read, to tell a repeated frame.
    previous: Vec<f32>,
    reference: Vec<f32>,
    recording: Option<Recording>,
    diverging: u64,
    stop_requested: bool,
}

impl LoopState {
    /// One frame's control: reference, controller, guard. Returns the telemetry flags.
    fn frame(
        &mut self,
        controller: &mut RtController,
        guard: &Guard,
        events: &mut dyn FnMut(Event),
    ) -> Result<u32> {
        // A frame equal to the last bit for bit is a stuck source, not a measurement.
        let same = self
            .slopes
            .iter()
            .zip(&self.previous)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        if same && self.status.frames > 0 {
            self.status.repeated += 1;
            return Ok(FLAG_REPEATED);
        }
        self.previous.copy_from_slice(&self.slopes);
        if let Some(r) = self.recording.as_mut() {
            let poisoned = self
                .slopes
                .iter()
                .any(|s| !s.is_finite() || s.abs() > crate::rtc::MAX_SLOPE);
            if poisoned {
                self.status.reference_rejected += 1;
                return Ok(FLAG_REJECTED);
            }
            for (acc, &s) in self.reference.iter_mut().zip(&self.slopes) {
                *acc += s;
            }
            r.seen += 1;
            if r.seen == r.frames {
                let n = r.frames as f32;
                self.reference.iter_mut().for_each(|v| *v /= n);
                self.status.reference = true;
                let r = self.recording.take().expect("recording");
                let _ = r.reply.send(Reply::done(
                    format!("reference slopes recorded over {} frames", r.frames),
                    self.status.clone(),
                ));
            }
            return Ok(0);
        }
        if self.status.reference {
            for (s, &r) in self.slopes.iter_mut().zip(&self.reference) {
                *s -= r;
            }
        }
        if !self.status.closed {
            return Ok(0);
        }
        controller.step(&self.slopes)?;
        let c = controller.counters();
        self.status.rejected = c.rejected;
        self.status.tweeter_clipped = c.tweeter_clipped;
        self.status.woofer_clipped = c.woofer_clipped;
        if c.last_rejected {
            return Ok(FLAG_REJECTED);
        }
        let shape = controller.shape();
        let frac_t = c.last_tweeter_clipped as f64 / shape.tweeter_actuators.max(1) as f64;
        let frac_w = c.last_woofer_clipped as f64 / shape.woofer_actuators.max(1) as f64;
        let rms = (self
            .slopes
            .iter()
            .map(|&s| f64::from(s).powi(2))
            .sum::<f64>()
            / self.slopes.len().max(1) as f64)
            .sqrt();
        let bad = frac_t > guard.clipped_fraction
            || frac_w > guard.clipped_fraction
            || rms > guard.slope_rms_rad;
        self.diverging = if bad { self.diverging + 1 } else { 0 };
        if self.diverging >= guard.frames {
            let why = format!(
                "loop opened by its guard after {} diverging frames: tweeter {:.0}% and woofer \
                 {:.0}% of actuators clipped (limit {:.0}%), slope RMS {:.3e} rad (limit {:.3e}); \
                 mirrors held",
                guard.frames,
                100.0 * frac_t,
                100.0 * frac_w,
                100.0 * guard.clipped_fraction,
                rms,
                guard.slope_rms_rad
            );
            self.status.closed = false;
            self.status.guard = Some(why.clone());
            self.diverging = 0;
            events(Event::GuardOpened(why));
        }
        Ok(0)
    }

    fn refresh(&mut self, controller: &RtController, telemetry: Option<&Telemetry>) {
        let c = controller.counters();
        self.status.rejected = c.rejected;
        self.status.tweeter_clipped = c.tweeter_clipped;
        self.status.woofer_clipped = c.woofer_clipped;
        self.status.gains = GainsView::of(controller);
        self.status.latency = self.latency.percentiles();
        self.status.step = self.step.percentiles();
        if let Some(t) = telemetry {
            self.status.telemetry_dropped = t.dropped();
        }
    }

    /// Carries out the requests waiting in the channel (between frames).
    fn serve(
        &mut self,
        requests: &Receiver<Message>,
        controller: &mut RtController,
        tweeter: &mut MirrorOutput,
        woofer: &mut MirrorOutput,
        telemetry: &Option<Telemetry>,
        events: &mut dyn FnMut(Event),
    ) -> Result<()> {
        loop {
            let msg = match requests.try_recv() {
                Ok(m) => m,
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => return Ok(()),
            };
            let reply = match msg.action {
                Action::Swap(mut new) => {
                    new.continue_from(controller)?;
                    std::mem::swap(controller, &mut new);
                    "re-tuned".to_string()
                }
                Action::Request(Request::Status) => "status".into(),
                Action::Request(Request::Open) => {
                    self.status.closed = false;
                    "loop open: mirrors held".into()
                }
                Action::Request(Request::Close) => {
                    // A recording in progress would keep the closed loop from stepping.
                    if let Some(r) = self.recording.take() {
                        self.reference.fill(0.0);
                        let _ = r.reply.send(Reply::refused(
                            "reference recording cancelled: the loop was closed",
                        ));
                    }
                    self.status.closed = true;
                    self.status.guard = None;
                    self.diverging = 0;
                    "loop closed".into()
                }
                Action::Request(Request::Zero) => {
                    controller.reset();
                    tweeter.write(controller.tweeter())?;
                    woofer.write(controller.woofer())?;
                    "mirrors flattened (controller state zeroed)".into()
                }
                Action::Request(Request::Stop) => {
                    self.stop_requested = true;
                    "stopping".into()
                }
                Action::Request(Request::Reference { frames }) => {
                    if self.status.closed {
                        let _ = msg
                            .reply
                            .send(Reply::refused("open the loop first (`wtao ctl open`)"));
                        continue;
                    }
                    if !(1..=ctl::MAX_REFERENCE_FRAMES).contains(&frames) {
                        let _ = msg.reply.send(Reply::refused(format!(
                            "reference frames = {frames}: must be 1 to {}",
                            ctl::MAX_REFERENCE_FRAMES
                        )));
                        continue;
                    }
                    if self.recording.is_some() {
                        let _ = msg
                            .reply
                            .send(Reply::refused("a reference is being recorded already"));
                        continue;
                    }
                    self.reference.fill(0.0);
                    self.status.reference = false;
                    self.recording = Some(Recording {
                        frames,
                        seen: 0,
                        reply: msg.reply,
                    });
                    continue;
                }
                Action::Request(
                    Request::Gain { .. } | Request::Leak { .. } | Request::Gains { .. },
                ) => "handled by the socket's thread".into(),
            };
            self.refresh(controller, telemetry.as_ref());
            if reply != "status" {
                events(Event::Control(reply.clone()));
            }
            let _ = msg.reply.send(Reply::done(reply, self.status.clone()));
        }
    }
}
