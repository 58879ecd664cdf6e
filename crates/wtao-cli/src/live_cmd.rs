//! `wtao run` (the controller on a live bench) and `wtao ctl` (talking to it).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::{Args, Subcommand, ValueEnum};
use wtao::io::stream::shm_dir;
use wtao::live::ctl::{Request, send, socket_path};
use wtao::live::pixels::Camera;
use wtao::live::{Event, Guard, Input, LoopOptions, Status, Wait};
use wtao::rtc::RtDesign;
use wtao::rtc::kernel::Precision;

use crate::Failure;

/// What the WFS stream carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum InputArg {
    /// float32 slopes in the design's order (x then y over the valid subapertures).
    Slopes,
    /// Camera frames of the design's lenslet array (uint16, float32 or any numeric type):
    /// dark, flat, the design's centroid and calibration make the slopes.
    Pixels,
}

/// How the loop waits for frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum WaitArg {
    /// sem_timedwait on a claimed semaphore of the WFS stream.
    Semaphore,
    /// Spin on the WFS stream's frame counter (lowest latency; keeps its CPU busy).
    Spin,
}

/// The bench's three streams and what its WFS stream carries: the flags `wtao run` and
/// `wtao calibrate` share.
#[derive(Args, Debug, Clone)]
pub struct BenchStreams {
    /// WFS stream to read (in $MILK_SHM_DIR, else /milk/shm, else /tmp).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name)]
    pub wfs: String,
    /// Tweeter command stream to write (float32 map over its actuator lattice, µm of surface;
    /// created if absent).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name)]
    pub tweeter: String,
    /// Woofer command stream to write (as the tweeter's, over the woofer's lattice).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name)]
    pub woofer: String,
    /// What the WFS stream carries.
    #[arg(long, value_enum, default_value = "slopes")]
    pub input: InputArg,
    /// With --input pixels: a dark frame (FITS image, the camera's shape) subtracted from each.
    #[arg(long, value_name = "FILE.fits")]
    pub dark: Option<PathBuf>,
    /// With --input pixels: a flat field (FITS image, > 0) each dark-subtracted frame is divided by.
    #[arg(long, value_name = "FILE.fits")]
    pub flat: Option<PathBuf>,
}

impl BenchStreams {
    /// The dark and flat frames of `--input pixels` (`None` for slopes); either given with slopes
    /// is refused, naming it.
    pub fn camera_frames(&self) -> Result<Option<[Option<&Path>; 2]>, Failure> {
        match self.input {
            InputArg::Pixels => Ok(Some([self.dark.as_deref(), self.flat.as_deref()])),
            InputArg::Slopes => match [("--dark", &self.dark), ("--flat", &self.flat)]
                .into_iter()
                .find_map(|(f, v)| v.is_some().then_some(f))
            {
                Some(flag) => Err(Failure::Usage(format!(
                    "{flag} applies to camera frames: give --input pixels"
                ))),
                None => Ok(None),
            },
        }
    }
}

/// Flags of `wtao run`.
#[derive(Args, Debug, Clone)]
pub struct RunArgs {
    /// Design file written by `wtao design --out`.
    #[arg(long, value_name = "FILE.fits")]
    design: PathBuf,
    /// The bench's streams.
    #[command(flatten)]
    streams: BenchStreams,
    /// Reference slopes (FITS image of the design's slope count) subtracted from every frame's;
    /// or record them with the loop open: `wtao ctl reference`.
    #[arg(long, value_name = "FILE.fits")]
    reference: Option<PathBuf>,
    /// Frames to run (default: until stopped).
    #[arg(long, value_parser = crate::frames)]
    frames: Option<usize>,
    /// Telemetry file: every frame's slopes, commands, latency (.fits or .tlm).
    #[arg(long, value_name = "FILE.fits")]
    telemetry: Option<PathBuf>,
    /// CPU to pin the loop thread to.
    #[arg(long, value_name = "N")]
    cpu: Option<usize>,
    /// No frame for this long: hold the mirrors and say so, in ms (1 to 600000).
    #[arg(long, value_name = "T", default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=600_000))]
    timeout_ms: u64,
    /// How to wait for frames: spin (default: the fewest missed frames and the lowest latency
    /// measured, BENCHMARKS.md; its CPU stays busy) or semaphore (the CPU is free between frames).
    #[arg(long, value_enum, default_value = "spin")]
    wait: WaitArg,
    /// The loop's name for `wtao ctl --name` (its socket is <stream dir>/NAME.ctl.sock).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name, default_value = "wtao")]
    name: String,
    /// Guard: fraction of either mirror's actuators clipped that counts a frame as diverging, in
    /// (0, 1].
    #[arg(long, value_name = "F", default_value_t = Guard::default().clipped_fraction, value_parser = fraction)]
    guard_clipped: f64,
    /// Guard: slope RMS (radians) that counts a frame as diverging (default: none).
    #[arg(long, value_name = "RAD", value_parser = crate::non_negative)]
    guard_slope_rms: Option<f64>,
    /// Guard: diverging frames in a row that open the loop.
    #[arg(long, value_name = "N", default_value_t = Guard::default().frames as usize, value_parser = crate::frames)]
    guard_frames: usize,
    /// Threads of the controller's product (rows split; the others spin between frames), 1 to 64.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=64))]
    threads: u8,
    /// Storage of the controller's stacked matrix: f32, f16, i16 or bf16 (half the bytes a step
    /// reads: 11 significant bits, 16-bit fixed point per row, 8 bits; accumulation stays f32).
    #[arg(long, default_value = "f32", value_parser = crate::bench_cmd::precision)]
    precision: Precision,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
}

fn fraction(s: &str) -> Result<f64, String> {
    let x = crate::number(s)?;
    if x > 0.0 && x <= 1.0 {
        Ok(x)
    } else {
        Err(format!("{x} is not allowed: must be in (0, 1]"))
    }
}

/// Installs the SIGINT/SIGTERM handler that sets the returned flag.
pub fn stop_flag() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    // A handler may already be installed (tests calling twice); then the signal just kills.
    let _ = ctrlc::set_handler(move || s.store(true, Ordering::Relaxed));
    stop
}

pub fn run(args: &RunArgs) -> Result<(), Failure> {
    wtao::io::same_file::check_distinct(
        &[
            ("--design", Some(&args.design)),
            ("--reference", args.reference.as_deref()),
            ("--dark", args.streams.dark.as_deref()),
            ("--flat", args.streams.flat.as_deref()),
        ],
        &[("--telemetry", args.telemetry.as_deref())],
    )?;
    let design = RtDesign::read(&args.design)?;
    if let Some(p) = &args.telemetry {
        wtao::io::output::check_writable(p, "--telemetry")?;
    }
    let input = match args.streams.camera_frames()? {
        None => Input::Slopes,
        Some([dark, flat]) => {
            let mut camera = Camera::from_design_file(&args.design)?;
            if let Some(p) = dark {
                camera.load_calibration_frame(p, false, "--dark")?;
            }
            if let Some(p) = flat {
                camera.load_calibration_frame(p, true, "--flat")?;
            }
            Input::Pixels(Box::new(camera))
        }
    };
    let reference = args
        .reference
        .as_deref()
        .map(wtao::live::read_reference)
        .transpose()?;
    let dir = shm_dir().to_path_buf();
    let options = LoopOptions {
        input,
        reference,
        socket: Some(socket_path(&dir, &args.name)),
        dir,
        wfs: args.streams.wfs.clone(),
        tweeter: args.streams.tweeter.clone(),
        woofer: args.streams.woofer.clone(),
        frames: args.frames.map(|n| n as u64),
        timeout: Duration::from_millis(args.timeout_ms),
        wait: match args.wait {
            WaitArg::Semaphore => Wait::Semaphore,
            WaitArg::Spin => Wait::Spin,
        },
        cpu: args.cpu,
        guard: Guard {
            clipped_fraction: args.guard_clipped,
            slope_rms_rad: args.guard_slope_rms.unwrap_or(f64::INFINITY),
            frames: args.guard_frames as u64,
        },
        telemetry: args.telemetry.clone(),
        threads: usize::from(args.threads),
        precision: args.precision,
    };
    let stop = stop_flag();
    if !args.json {
        eprintln!(
            "wtao run: {} slopes -> tweeter {} and woofer {} in {} (ctl: --name {}); Ctrl-C stops",
            args.streams.wfs,
            args.streams.tweeter,
            args.streams.woofer,
            options.dir.display(),
            args.name
        );
    }
    // Events go to stderr with or without --json (stdout carries the summary).
    let mut events = |e: Event| {
        let line = match e {
            Event::WaitingForStream(m) | Event::Reattached(m) | Event::Control(m) => m,
            Event::Degraded(m) => format!("warning: {m}"),
            Event::Timeout(t) => format!(
                "no frame for {} ms: mirrors held (resumes when frames return)",
                t.as_millis()
            ),
            Event::Resumed => "frames are back: loop resumed".into(),
            Event::GuardOpened(m) => format!("warning: {m}"),
        };
        eprintln!("{line}");
    };
    let summary = wtao::live::run(&design, &options, &stop, &mut events)?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&summary.status).unwrap_or_default()
        );
    } else {
        print!("{}", status_text(&summary.status));
        if let (Some(t), Some(p)) = (&summary.telemetry, &args.telemetry) {
            println!(
                "telemetry: {} of {} frames written to {}",
                t.written,
                t.recorded,
                p.display()
            );
        }
    }
    Ok(())
}

fn status_text(s: &Status) -> String {
    let l = &s.latency;
    let g = &s.gains;
    format!(
        "loop {}{}: {} frames, {} missed, {} rejected ({} more left out of a reference), {} repeated, {} time-outs; clipped actuator-frames: \
         tweeter {}, woofer {}\n\
         gains: g_t {}, g_w {}, leaks γ_t {}, γ_w {}, α {}; reference slopes {}\n\
         latency (WFS write to both mirror writes): p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, \
         max {:.1} µs; of which the step: p50 {:.1} µs, p99.9 {:.1} µs\n",
        if s.closed { "closed" } else { "open" },
        s.guard
            .as_ref()
            .map(|g| format!(" ({g})"))
            .unwrap_or_default(),
        s.frames,
        s.missed,
        s.rejected,
        s.reference_rejected,
        s.repeated,
        s.timeouts,
        s.tweeter_clipped,
        s.woofer_clipped,
        g.gain,
        g.gain_woofer,
        g.leak,
        g.leak_woofer,
        g.alpha,
        if s.reference { "subtracted" } else { "none" },
        l.p50_us,
        l.p99_us,
        l.p999_us,
        l.max_us,
        s.step.p50_us,
        s.step.p999_us
    )
}

/// Flags of `wtao ctl`.
#[derive(Args, Debug, Clone)]
pub struct CtlArgs {
    /// The loop's name (`wtao run --name`).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name, default_value = "wtao", global = true)]
    name: String,
    /// Print the reply as JSON.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: CtlCommand,
}

/// What to ask the loop.
#[derive(Subcommand, Debug, Clone)]
pub enum CtlCommand {
    /// Frames, missed, rejected, clipped, open or closed, gains, leaks, latency.
    Status,
    /// Open the loop (mirrors hold).
    Open,
    /// Close the loop.
    Close,
    /// Set the gain (both mirrors, or the woofer's with --woofer); refused if unstable.
    Gain {
        /// Tweeter gain (and the woofer's unless --woofer), in [0, 4].
        #[arg(value_parser = crate::gain)]
        gain: f64,
        /// Woofer gain, in [0, 4].
        #[arg(long, value_parser = crate::gain)]
        woofer: Option<f64>,
    },
    /// Per-mode gains from a FITS file (GAIN_MODES_T, GAIN_MODES_W: `wtao identify --apply`'s
    /// design file), swapped in between frames; refused if unstable.
    Gains {
        /// The file.
        #[arg(long, value_name = "FILE.fits")]
        file: PathBuf,
    },
    /// Set the leak (both mirrors, or the woofer's with --woofer); refused if unstable.
    Leak {
        /// Tweeter leak (and the woofer's unless --woofer), in [0, 1].
        #[arg(value_parser = crate::leak)]
        leak: f64,
        /// Woofer leak, in [0, 1].
        #[arg(long, value_parser = crate::leak)]
        woofer: Option<f64>,
    },
    /// Flatten both mirrors (the controller's state to zero).
    Zero,
    /// Record reference slopes (loop open) over --frames frames.
    Reference {
        /// Frames averaged.
        #[arg(long, default_value_t = 100, value_parser = crate::frames)]
        frames: usize,
    },
    /// Stop the loop.
    Stop,
}

pub fn ctl(args: &CtlArgs) -> Result<(), Failure> {
    let request = match args.command {
        CtlCommand::Status => Request::Status,
        CtlCommand::Open => Request::Open,
        CtlCommand::Close => Request::Close,
        CtlCommand::Gain { gain, woofer } => Request::Gain {
            tweeter: gain,
            woofer,
        },
        CtlCommand::Gains { ref file } => Request::Gains {
            // The loop runs in another folder: it gets the file's absolute path.
            file: std::path::absolute(file)
                .map_err(|e| Failure::Usage(format!("--file {}: {e}", file.display())))?,
        },
        CtlCommand::Leak { leak, woofer } => Request::Leak {
            tweeter: leak,
            woofer,
        },
        CtlCommand::Zero => Request::Zero,
        CtlCommand::Reference { frames } => Request::Reference { frames },
        CtlCommand::Stop => Request::Stop,
    };
    let socket = socket_path(shm_dir(), &args.name);
    let reply = send(&socket, &request, Duration::from_secs(120))?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&reply).unwrap_or_default()
        );
    } else if matches!(request, Request::Status) && reply.ok {
        print!(
            "{}",
            reply.status.as_ref().map(status_text).unwrap_or_default()
        );
    } else {
        println!("{}", reply.message);
    }
    if reply.ok {
        Ok(())
    } else {
        Err(Failure::Usage(reply.message))
    }
}
