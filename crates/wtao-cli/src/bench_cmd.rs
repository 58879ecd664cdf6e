//! `wtao bench rtc`: latency, jitter and memory bandwidth of the real-time controller's step.
//!
//! The step timed is the library's [`RtController::step`], the same call a live loop makes; the
//! measurement itself is [`wtao::rtc::bench::run_controller`]. With `--preset` the controller is
//! built on a random stacked matrix of the preset's shape (the step does exactly the work of a
//! designed one; building the ELT-size design itself takes far too long for a benchmark); with
//! `--design` it is the controller of a design file written by `wtao design --out`.

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};
use serde_json::json;
use wtao::io::output::check_writable;
use wtao::io::telemetry::sink_for_path;
use wtao::rtc::bench::{BenchConfig, BenchReport, run_controller};
use wtao::rtc::kernel::Precision;
use wtao::rtc::{RtController, RtDesign, Shape, Stability, Strokes};

use crate::{Failure, plot};

/// The benchmarks.
#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Time the real-time controller's step on synthetic slopes: latency median, p99, p99.9 and
    /// max, achieved GB/s against a STREAM-like read of the same bytes measured in the same run.
    Rtc(RtcArgs),
    /// A synthetic camera for timing `wtao run`: random slopes (±1e-9 rad) written to a WFS
    /// stream at a fixed rate.
    Camera(CameraArgs),
}

/// Flags of `wtao bench camera`.
#[derive(Args, Debug)]
pub struct CameraArgs {
    /// The WFS stream to write (float32, slopes × 1; created if absent).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name)]
    wfs: String,
    /// A design file: its slope count.
    #[arg(long, value_name = "FILE.fits")]
    design: PathBuf,
    /// Frame rate, Hz.
    #[arg(long, value_parser = crate::rate)]
    rate: f64,
    /// Frames to write.
    #[arg(long, value_parser = bench_frames)]
    frames: usize,
    /// CPU to pin the camera to.
    #[arg(long, value_name = "N")]
    cpu: Option<usize>,
}

/// Flags of `wtao bench rtc`.
#[derive(Args, Debug)]
pub struct RtcArgs {
    /// Shape to benchmark on a synthetic (random) matrix: shaneao (288 slopes, 1024 + 52
    /// actuators, 52 woofer modes) or elt-like (9000 slopes, 5000 + 400 actuators, 400 modes).
    /// Default shaneao.
    #[arg(long, value_name = "NAME", conflicts_with = "design")]
    preset: Option<String>,
    /// A design file (`wtao design --out`): benchmark the controller of its matrices and gains.
    #[arg(long, value_name = "FILE.fits")]
    design: Option<PathBuf>,
    /// Timed frames (a warm-up of min(N/10, 200) frames comes first), 1 to 10^7.
    #[arg(long, default_value_t = 10_000, value_parser = bench_frames)]
    frames: usize,
    /// Threads of the step's product (and of the bandwidth read), 1 to 64.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=64))]
    threads: u8,
    /// Storage of the stacked matrix: f32, f16 (half the bytes, 11 bits, widened by F16C), i16
    /// (half the bytes, 16-bit fixed point per row, integer products) or bf16 (half the bytes,
    /// 8 bits); f32 accumulation.
    #[arg(long, default_value = "f32", value_parser = precision)]
    precision: Precision,
    /// Record every frame to this file from a writer thread: .fits (a FITS binary table) or
    /// .tlm (wtao's plain binary format).
    #[arg(long, value_name = "FILE")]
    telemetry: Option<PathBuf>,
    /// Seed of the synthetic matrix and slopes.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// PNG histogram of the step latency (log counts) with median, p99 and p99.9 marked.
    #[arg(long, value_name = "FILE.png")]
    plot: Option<PathBuf>,
}

fn bench_frames(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=10_000_000).contains(&n) => Ok(n),
        _ => Err("must be a whole number in [1, 10000000]".into()),
    }
}

pub(crate) fn precision(s: &str) -> Result<Precision, String> {
    s.parse::<Precision>()
        .map_err(|_| "must be f32, f16, i16 or bf16".to_string())
}

/// Runs one benchmark subcommand.
pub fn run(command: BenchCommand) -> Result<(), Failure> {
    match command {
        BenchCommand::Rtc(args) => rtc(&args),
        BenchCommand::Camera(args) => camera(&args),
    }
}

fn camera(args: &CameraArgs) -> Result<(), Failure> {
    let design = wtao::rtc::RtDesign::read(&args.design)?;
    let slopes = design.matrices.recon.ncols();
    if let Some(cpu) = args.cpu {
        wtao::live::realtime::pin(cpu)?;
    }
    if let Err(why) = wtao::live::realtime::fifo() {
        eprintln!("warning: {why}");
    }
    let stop = crate::live_cmd::stop_flag();
    let r = wtao::live::camera::run(
        wtao::io::stream::shm_dir(),
        &args.wfs,
        slopes,
        args.rate,
        args.frames as u64,
        1e-9,
        &stop,
    )?;
    println!(
        "camera: {} frames of {slopes} slopes in {:.2} s ({:.1} Hz), {} ticks missed",
        r.written,
        r.seconds,
        r.written as f64 / r.seconds,
        r.late
    );
    Ok(())
}

/// Which sink a telemetry file name asks for (checked before any work).
/// Where the benchmarked controller comes from.
#[derive(Clone, Copy)]
enum Source<'a> {
    Design(&'a Path),
    Preset(&'static str, Shape),
}

/// Stroke of a design that has none in its header: ±1 m, far beyond any mirror (no clipping).
const NO_STROKE_M: f64 = 1.0;

fn rtc(a: &RtcArgs) -> Result<(), Failure> {
    // Every input and output checked before any work.
    if let Some(p) = &a.plot {
        check_writable(p, "--plot")?;
        let png = p.extension().and_then(|e| e.to_str());
        if !png.is_some_and(|e| e.eq_ignore_ascii_case("png")) {
            return Err(Failure::Usage(format!(
                "--plot = {} is not allowed: must be a .png file",
                p.display()
            )));
        }
    }
    // Creates no file yet: the sink's file appears (atomically) when the run finishes.
    let sink = a
        .telemetry
        .as_deref()
        .map(|p| sink_for_path(p, "--telemetry"))
        .transpose()?;
    let source = match (&a.design, a.preset.as_deref()) {
        (Some(path), _) => Source::Design(path),
        (None, None | Some("shaneao")) => Source::Preset("shaneao", Shape::shaneao()),
        (None, Some("elt-like")) => Source::Preset("elt-like", Shape::elt_like()),
        (None, Some(other)) => {
            return Err(Failure::Usage(format!(
                "--preset = {other} is not allowed: must be shaneao or elt-like (or give --design FILE.fits)"
            )));
        }
    };
    if let Source::Design(d) = source
        && !d.is_file()
    {
        return Err(Failure::Usage(format!(
            "--design = {} is not allowed: no such file",
            d.display()
        )));
    }
    let shape = match source {
        Source::Preset(_, s) => s,
        Source::Design(_) => Shape::shaneao(), // unused: the design's own shape is benchmarked
    };
    let mut cfg = BenchConfig::new(shape, a.frames);
    cfg.threads = a.threads as usize;
    cfg.precision = a.precision;
    cfg.seed = a.seed;
    let mut notes = vec![];
    let (report, label) = match source {
        Source::Design(path) => {
            let design = RtDesign::read(path)?;
            let shape = Shape::of(design.matrices.dims()?);
            let strokes = design.strokes.clone().unwrap_or_else(|| {
                notes.push(
                    "the design file has no STROKE_T / STROKE_W keys: strokes of ±1 m used (no clipping)"
                        .to_string(),
                );
                Strokes::uniform(shape, NO_STROKE_M, NO_STROKE_M)
            });
            let mut options = design.options();
            options.threads = cfg.threads;
            options.precision = cfg.precision;
            options.spin = cfg.spin;
            let rt = RtController::from_design(&design, strokes, options)?;
            if let Stability::Stable { radius } = rt.stability() {
                notes.push(format!(
                    "closed loop stable (controllable spectral radius {radius:.6})"
                ));
            }
            let cfg = BenchConfig {
                telemetry_capacity: BenchConfig::new(rt.shape(), a.frames).telemetry_capacity,
                ..cfg
            };
            (
                run_controller(rt, &cfg, sink)?,
                format!("design {}", path.display()),
            )
        }
        Source::Preset(name, _) => (
            wtao::rtc::bench::run(&cfg, sink)?,
            format!(
                "preset {name}: synthetic random matrices of its shape (not a designed system)"
            ),
        ),
    };
    let source = label;
    if let Some(p) = &a.plot {
        let title = format!(
            "Step latency, {} frames: {}, {} thread(s), {}",
            report.frames,
            source_short(a),
            report.threads,
            report.precision
        );
        plot::latency_histogram(p, &title, &report.latencies_us, &report.latency)?;
    }
    if a.json {
        let mut v = serde_json::to_value(&report)
            .map_err(|e| Failure::Runtime(format!("could not serialise the report: {e}")))?;
        let t = report.telemetry;
        if let Some(obj) = v.as_object_mut() {
            obj.insert("source".into(), json!(source));
            obj.insert("telemetry_written".into(), json!(t.map(|t| t.written)));
            obj.insert("telemetry_dropped".into(), json!(t.map(|t| t.dropped)));
            obj.insert("telemetry_file".into(), json!(a.telemetry));
            obj.insert("plot".into(), json!(a.plot));
        }
        println!("{v}");
        return Ok(());
    }
    print_report(&report, &source, &notes, a);
    Ok(())
}

fn source_short(a: &RtcArgs) -> String {
    match &a.design {
        Some(p) => p
            .file_name()
            .map_or("design".into(), |n| n.to_string_lossy().into_owned()),
        None => format!("{} (synthetic)", a.preset.as_deref().unwrap_or("shaneao")),
    }
}

fn print_report(r: &BenchReport, source: &str, notes: &[String], a: &RtcArgs) {
    let l = &r.latency;
    println!("wtao bench rtc: {source}");
    println!(
        "  {} slopes → {} tweeter + {} woofer actuators, {} woofer modes; stacked matrix {:.2} MB ({}), {} thread(s), {} kernel",
        r.slopes,
        r.tweeter_actuators,
        r.woofer_actuators,
        r.woofer_modes,
        r.matrix_bytes as f64 * 1e-6,
        r.precision,
        r.threads,
        r.isa
    );
    for n in notes {
        println!("  {n}");
    }
    println!(
        "  step latency over {} frames: median {:.2} µs, p99 {:.2} µs, p99.9 {:.2} µs, max {:.2} µs (mean {:.2} µs); p99.9 / median {:.2}",
        r.frames,
        l.median_us,
        l.p99_us,
        l.p999_us,
        l.max_us,
        l.mean_us,
        l.p999_us / l.median_us
    );
    println!(
        "  achieved {:.2} GB/s (matrix bytes / median step); STREAM-like read of the same bytes on the same threads {:.2} GB/s; ratio {:.2}",
        r.achieved_gbps, r.memory_bandwidth_gbps, r.bandwidth_ratio
    );
    println!(
        "  rejected frames {}; clipped actuator-frames: tweeter {}, woofer {}",
        r.rejected, r.tweeter_clipped, r.woofer_clipped
    );
    if let (Some(t), Some(p)) = (r.telemetry, &a.telemetry) {
        println!(
            "  telemetry: {} records offered, {} written to {}, {} dropped",
            t.recorded,
            t.written,
            p.display(),
            t.dropped
        );
    }
    if let Some(p) = &a.plot {
        println!("wrote {}", p.display());
    }
}
