//! `wtao simulate` and `wtao phase-screen`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use wtao::atmosphere::{REFERENCE_WAVELENGTH, phase_screen as fft_screen};
use wtao::control::response::design_crossover_hz;
use wtao::design::Design;
use wtao::io::fits::{self, Hdu, Key};
use wtao::io::output::{StagedFolder, check_writable};
use wtao::io::stream::shm_dir;
use wtao::sensing::diffractive::MAX_PHOTONS_PER_SUBAPERTURE;
use wtao::simulation::Summary;
use wtao::simulation::live::{Clock, LiveBench};
use wtao::simulation::run::{Overrides, Plan, Recording, faint_star_warning, run, run_live};

use crate::commands::load_system;
use crate::{Failure, SystemArgs};

/// Flags of `wtao simulate`.
#[derive(Args, Debug, Clone)]
pub struct SimulateArgs {
    #[command(flatten)]
    system: SystemArgs,
    /// Frames to run (default: the TOML's [simulation].frames, 5000).
    #[arg(long, value_parser = crate::frames)]
    frames: Option<usize>,
    /// Seed of the turbulence (default: the TOML's [atmosphere].seed).
    #[arg(long)]
    seed: Option<u64>,
    /// woofer-tweeter, tweeter-only, naive-split, static-split, open-loop, or all (runs each and
    /// prints the comparison).
    #[arg(long, value_name = "NAME")]
    strategy: Option<String>,
    /// Fried parameter r0 at 500 nm, metres (default: the TOML's [atmosphere].r0_m).
    #[arg(long, value_name = "M", value_parser = positive, allow_hyphen_values = true)]
    r0: Option<f64>,
    /// Wind speed of every layer, m/s (default: the TOML's layers).
    #[arg(long, value_name = "MPS", value_parser = crate::non_negative, allow_hyphen_values = true)]
    wind: Option<f64>,
    /// Guide-star R magnitude: simulate the diffractive Shack-Hartmann (spots, photon and read
    /// noise, centroiding; the TOML's [sensor.lenslets] or its defaults) at this flux.
    #[arg(long, value_name = "MAG", value_parser = crate::finite, allow_hyphen_values = true)]
    magnitude: Option<f64>,
    /// Loop gain of both mirrors, overriding the TOML's [control].gain, in [0, 4].
    #[arg(long, value_parser = crate::gain, allow_hyphen_values = true)]
    gain: Option<f64>,
    /// Integrator leak of both mirrors, overriding the TOML's [control].gamma, in [0, 1].
    #[arg(long, value_parser = crate::leak, allow_hyphen_values = true)]
    gamma: Option<f64>,
    /// A seeing burst: r0 drops to R0 (m at 500 nm) from START for DURATION seconds; the summary
    /// says how many frames the loop took to recover and what clipped ("burst").
    #[arg(long, value_name = "R0:START:DURATION")]
    burst: Option<String>,
    /// Per-mode gains: a FITS file with GAIN_MODES_T and GAIN_MODES_W (one gain per tweeter and
    /// per woofer mode; `wtao identify --apply` writes them), run in place of the common gains.
    #[arg(long, value_name = "FILE.fits")]
    modal_gains: Option<PathBuf>,
    /// Storage of the real-time controller's matrix: f32, f16, i16 or bf16 (f32 accumulation), as
    /// `wtao run --precision` would deploy it.
    #[arg(long, value_name = "f32|f16|i16|bf16")]
    precision: Option<String>,
    /// A bench unlike its model: the simulated MIRROR (tweeter or woofer) shifted by DX, DY of its
    /// actuator pitches, rotated ROT degrees and scaled MAG (1: none) about the pupil centre; the
    /// controller keeps the design (repeatable, once per mirror).
    #[arg(long, value_name = "MIRROR:DX:DY:ROT:MAG", allow_hyphen_values = true)]
    misregister: Vec<String>,
    /// Dead actuators of the simulated MIRROR (indices i, j, …): they give no surface; the
    /// controller keeps the design (repeatable).
    #[arg(long, value_name = "MIRROR:i,j,…")]
    dead: Vec<String>,
    /// Report folder (PNG plots, telemetry FITS, frames CSV, summary JSON).
    #[arg(long, value_name = "DIR", default_value = "wtao-report")]
    out: PathBuf,
    /// Also write the run's telemetry as an ESO AOT 2.0.0 file (aotpy reads it; one strategy).
    #[arg(long, value_name = "FILE.fits")]
    aot: Option<PathBuf>,
    /// Print the summary as one JSON object (an array with --strategy all).
    #[arg(long)]
    json: bool,
    /// Threads: the tweeter's surface beside the atmosphere in each frame, and the strategies side
    /// by side with --strategy all (default: all cores).
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=256))]
    threads: Option<u16>,
    /// The bench in software: close the loop through a controller in another process (`wtao
    /// run`), writing slopes to --wfs and reading the mirrors from --tweeter and --woofer.
    #[arg(long, requires_all = ["wfs", "tweeter", "woofer"])]
    live: bool,
    /// With --live: the WFS stream to write (float32 slopes; created if absent).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name, requires = "live")]
    wfs: Option<String>,
    /// With --live: the tweeter command stream to read.
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name, requires = "live")]
    tweeter: Option<String>,
    /// With --live: the woofer command stream to read.
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name, requires = "live")]
    woofer: Option<String>,
    /// With --live: free-running at this frame rate (Hz) instead of in lockstep.
    #[arg(long, value_name = "HZ", requires = "live", value_parser = crate::rate)]
    rate: Option<f64>,
    /// With --live: how long to wait for the controller (at start, and per frame in lockstep), ms.
    #[arg(long, value_name = "T", default_value_t = 10_000, requires = "live", value_parser = clap::value_parser!(u64).range(1..=600_000))]
    timeout_ms: u64,
}

/// Flags of `wtao phase-screen`.
#[derive(Args, Debug, Clone)]
pub struct PhaseScreenArgs {
    /// Screen side in pixels (16 to 8192).
    #[arg(long, value_parser = clap::value_parser!(u32).range(16..=8192))]
    size: u32,
    /// Pixel size, metres.
    #[arg(long, value_name = "M", value_parser = positive, allow_hyphen_values = true)]
    pixel_scale: f64,
    /// Fried parameter r0 at 500 nm, metres.
    #[arg(long, value_name = "M", value_parser = positive, allow_hyphen_values = true)]
    r0: f64,
    /// Outer scale L0, metres (`inf` for Kolmogorov).
    #[arg(long = "L0", value_name = "M", default_value_t = f64::INFINITY, value_parser = outer_scale, allow_hyphen_values = true)]
    l0: f64,
    /// Random seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// FITS file to write.
    #[arg(long, value_name = "FILE.fits")]
    out: PathBuf,
}

fn positive(s: &str) -> Result<f64, String> {
    let x = crate::number(s)?;
    if x.is_finite() && x > 0.0 {
        Ok(x)
    } else {
        Err(format!("{x} is not allowed: must be a finite number > 0"))
    }
}

fn outer_scale(s: &str) -> Result<f64, String> {
    let x = crate::number(s)?;
    if x > 0.0 {
        Ok(x)
    } else {
        Err(format!(
            "{x} is not allowed: must be > 0 metres (inf allowed)"
        ))
    }
}

impl SimulateArgs {
    fn overrides(&self) -> Overrides {
        Overrides {
            frames: self.frames,
            seed: self.seed,
            strategy: self.strategy.clone(),
            r0_m: self.r0,
            wind_mps: self.wind,
            magnitude: self.magnitude,
            gain: self.gain,
            gamma: self.gamma,
            burst: self.burst.clone(),
            precision: self.precision.clone(),
            misregister: self.misregister.clone(),
            dead: self.dead.clone(),
            modal_gains: self.modal_gains.clone(),
        }
    }
}

/// The files a one-strategy report folder holds (`--aot` may not take one of their names).
const REPORT_FILES: [&str; 9] = [
    "summary.json",
    "frames.csv",
    "telemetry.fits",
    "residual.png",
    "psf.png",
    "stroke.png",
    "fighting.png",
    "shared_psd.png",
    "commands.png",
];

pub fn simulate(args: &SimulateArgs) -> Result<(), Failure> {
    let report: Vec<PathBuf> = REPORT_FILES.iter().map(|f| args.out.join(f)).collect();
    let outputs: Vec<(&str, Option<&Path>)> = report
        .iter()
        .map(|p| ("--out", Some(p.as_path())))
        .chain([("--aot", args.aot.as_deref())])
        .collect();
    wtao::io::same_file::check_distinct(&[("--config", args.system.config.as_deref())], &outputs)?;
    let (cfg, label) = load_system(&args.system)?;
    let plan = Plan::new(cfg, &args.overrides(), "the command line")?;
    if let (Some(path), true) = (&args.aot, plan.strategies.len() > 1) {
        return Err(Failure::Usage(format!(
            "--aot = {} is not allowed: it records one run; choose one --strategy, not all",
            path.display()
        )));
    }
    // Ctrl-C ends the run at the current frame: the report and telemetry cover the frames run.
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // A handler may already be installed (tests calling twice); then Ctrl-C just kills.
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed));
    }
    // The report is written in a hidden folder beside --out and swapped in whole at the end: a
    // run that fails or is interrupted before it has statistics leaves the previous one intact.
    let staged = StagedFolder::begin(&args.out, "--out")?;
    // An AOT file named inside the report folder is written with the report.
    let aot = args.aot.as_deref().map(|p| staged.place(p, &args.out));
    if let Some(path) = &aot {
        check_writable(path, "--aot")?;
    }
    if let (Some(note), false) = (plan.settle_note(), args.json) {
        eprintln!("note: {note}");
    }
    if !args.json {
        eprintln!("wtao simulate: {label}: building the design …");
    }
    let threads = args.threads.map_or_else(
        || std::thread::available_parallelism().map_or(1, |n| n.get()),
        usize::from,
    );
    wtao::set_threads(threads);
    let design = Design::build(&plan.config)?;
    let lenslets = plan.lenslets(&design)?;
    if let Some(w) = lenslets.as_ref().and_then(faint_star_warning) {
        eprintln!("warning: {w}");
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Failure::Runtime(format!("could not start {threads} threads: {e}")))?;
    let single = plan.strategies.len() == 1;
    let bar = progress(plan.frames, args.json || !single);
    if !args.json && !single {
        eprintln!(
            "running {} strategies of {} frames on {threads} thread(s) …",
            plan.strategies.len(),
            plan.frames
        );
    }
    let telemetry = staged.path().join("telemetry.fits");
    let recording = Recording {
        fits: single.then_some(telemetry.as_path()),
        aot: aot.as_deref(),
        label: &label,
    };
    let progress = |k: usize| {
        if k.is_multiple_of(50) {
            bar.set_position(k as u64);
        }
    };
    let runs = if args.live {
        let names = [&args.wfs, &args.tweeter, &args.woofer].map(|n| n.as_deref().unwrap_or(""));
        let clock = args.rate.map_or(Clock::Lockstep, Clock::Rate);
        let mut bench = LiveBench::open(
            shm_dir(),
            names,
            &design,
            args.magnitude.is_some(),
            clock,
            Duration::from_millis(args.timeout_ms),
            &stop,
        )?;
        let runs = pool
            .install(|| {
                run_live(
                    &plan, &design, threads, &stop, &recording, &progress, &mut bench,
                )
            })
            .map_err(|e| interrupted(e, &stop, &args.out))?;
        if bench.late() > 0 && !args.json {
            eprintln!(
                "warning: {} frames were published late: the simulation is slower than --rate",
                bench.late()
            );
        }
        runs
    } else {
        pool.install(|| run(&plan, &design, threads, &stop, &recording, &progress))
            .map_err(|e| interrupted(e, &stop, &args.out))?
    };
    bar.finish_and_clear();
    if let (Some(t), false) = (&runs.telemetry, args.json) {
        eprintln!(
            "telemetry: {} of {} frames written to {}{}",
            t.written,
            t.recorded,
            args.out.join("telemetry.fits").display(),
            if t.dropped > 0 {
                format!(", {} dropped (the disk fell behind)", t.dropped)
            } else {
                String::new()
            }
        );
    }
    if let (Some(path), false) = (&args.aot, args.json) {
        eprintln!("AOT telemetry: {}", path.display());
    }
    if runs.interrupted && !args.json {
        eprintln!("interrupted: the report covers the frames run before Ctrl-C");
    }
    for s in runs.outcomes.iter().map(|o| &o.summary) {
        if let (Some(r), false) = (s.burst, args.json) {
            eprintln!(
                "burst: {}: r0 {} m for {} frames from frame {}: residual {:.1} nm before, {:.1} \
                 nm during; back within 10% {}; clipped actuator-frames {} during, {} after",
                s.strategy,
                r.burst.r0_m,
                r.burst.frames,
                r.burst.start,
                r.residual_before_nm,
                r.residual_during_nm,
                r.frames_to_recover
                    .map_or("never".into(), |k| format!("{k} frames after it")),
                r.clipped_during,
                r.clipped_after
            );
        }
        if let Some(d) = s.diverged {
            eprintln!(
                "diverged: {}: from frame {} the residual ({:.0} nm RMS) stayed above {}× the \
                 uncorrected wavefront ({:.0} nm): the loop is unstable or its mirrors saturate \
                 (summary.json \"diverged\")",
                s.strategy,
                d.frame,
                d.residual_rms_nm,
                wtao::simulation::Divergence::RATIO,
                d.open_loop_rms_nm
            );
        }
    }
    crate::report::folder(staged, &design, &runs.outcomes)?;
    let crossover = design_crossover_hz(&design.params);
    let summaries: Vec<&Summary> = runs.outcomes.iter().map(|o| &o.summary).collect();
    if args.json {
        let text = if let [one] = &summaries[..] {
            one.to_json()
        } else {
            serde_json::to_string_pretty(&summaries).unwrap_or_default()
        };
        println!("{text}");
        return Ok(());
    }
    let cfg = &plan.config;
    let atmosphere = &plan.atmosphere;
    println!("wtao simulate: {label} ({})", cfg.description);
    println!(
        "  atmosphere: r0 = {} m at 500 nm, L0 = {} m, {} layer(s), wind {} m/s, seed {}",
        atmosphere.r0_m,
        atmosphere.l0_m,
        atmosphere.layers.len(),
        atmosphere
            .layers
            .iter()
            .map(|l| l.wind_speed_mps.to_string())
            .collect::<Vec<_>>()
            .join("/"),
        atmosphere.seed
    );
    match &lenslets {
        Some(l) => println!(
            "  sensor: diffractive Shack-Hartmann at {} nm, {} px/subaperture of {:.3}\", {} photons/subaperture/frame, {} e⁻ read noise, {:?}",
            l.wavelength_m * 1e9,
            l.pixels_per_subaperture,
            l.pixel_scale_rad.to_degrees() * 3600.0,
            if l.photons_per_subaperture >= MAX_PHOTONS_PER_SUBAPERTURE {
                "unlimited (noise-free)".to_string()
            } else {
                format!("{:.0}", l.photons_per_subaperture)
            },
            l.read_noise_electrons,
            l.centroid
        ),
        None => println!(
            "  sensor: geometric Shack-Hartmann, {} rad slope noise",
            cfg.sensor.slope_noise_rad
        ),
    }
    for (name, f) in [
        ("tweeter", &plan.faults.tweeter),
        ("woofer", &plan.faults.woofer),
    ] {
        if !f.is_none() {
            println!(
                "  bench unlike its model: simulated {name} {}{}",
                f.misregistration,
                if f.dead.is_empty() {
                    String::new()
                } else {
                    format!(", dead actuators {:?}", f.dead)
                }
            );
        }
    }
    let p = &design.params;
    println!(
        "  loop: {} Hz, gain {}, leak {}, α = {}, β = {:.3}, delay {} frame(s); crossover {}",
        p.rate_hz,
        p.gains.gain_tweeter,
        p.gains.gamma_tweeter,
        p.gains.alpha,
        p.beta,
        p.delay,
        crossover.map_or("–".into(), |f| format!("{f:.1} Hz"))
    );
    if let Some(g) = &design.modal_gains {
        println!(
            "  per-mode gains (in place of the common gains): {}",
            g.describe()
        );
    }
    print_table(&summaries);
    for s in &summaries {
        let t = &s.stage_us_per_frame;
        println!(
            "  {:<15} µs per frame: atmosphere and mirrors {:.0}, sensor {:.0}, control {:.0}, metrics and PSF {:.0}",
            s.strategy.name(),
            t.atmosphere_and_mirrors,
            t.sensor,
            t.control,
            t.metrics
        );
    }
    println!("  report: {}", args.out.display());
    Ok(())
}

/// A run's error, told as an interruption when Ctrl-C came before the run had statistics.
fn interrupted(e: wtao::Error, stop: &AtomicBool, out: &std::path::Path) -> Failure {
    if stop.load(Ordering::Relaxed) {
        Failure::Runtime(format!(
            "interrupted before the run had statistics ({e}); no report written, {} is as it was",
            out.display()
        ))
    } else {
        e.into()
    }
}

fn progress(frames: usize, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    // Drawn to stderr, and hidden by indicatif when stderr is not a terminal.
    let bar = ProgressBar::new(frames as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

fn print_table(rows: &[&Summary]) {
    let lambda = rows.first().map_or(0.0, |s| s.strehl.wavelength_m * 1e6);
    println!(
        "  {:<15} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>10} {:>8} {:>9} {:>7}",
        "strategy",
        "residual",
        "Strehl",
        "Maréchal",
        "tweeter",
        "woofer",
        "clipped",
        "woofer",
        "fighting",
        "open loop",
        "frames"
    );
    println!(
        "  {:<15} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>10} {:>8} {:>9} {:>7}",
        "",
        "nm RMS",
        format!("{lambda:.2} µm"),
        "",
        "peak",
        "peak",
        "tweeter",
        "shared var",
        "nm RMS",
        "nm RMS",
        "per s"
    );
    for s in rows {
        println!(
            "  {:<15} {:>9.1} {:>9.3} {:>9.3} {:>7.1}% {:>7.1}% {:>8} {:>9.1}% {:>8} {:>9.1} {:>7.0}",
            s.strategy.name(),
            s.residual_rms_nm,
            s.strehl.psf,
            s.strehl.marechal,
            100.0 * s.tweeter_stroke_peak_fraction,
            100.0 * s.woofer_stroke_peak_fraction,
            measured(s.tweeter_clipped_fraction, |v| format!("{v:.1e}")),
            100.0 * s.woofer_shared_variance_fraction,
            measured(s.fighting_rms_nm, |v| format!("{v:.2}")),
            s.open_loop_rms_nm,
            s.frames_per_second
        );
    }
}

/// A figure as text, or "n/a" where it was not measured (NaN: a loop closed by another process).
fn measured(v: f64, f: impl Fn(f64) -> String) -> String {
    if v.is_finite() { f(v) } else { "n/a".into() }
}

pub fn phase_screen(args: &PhaseScreenArgs) -> Result<(), Failure> {
    check_writable(&args.out, "--out")?;
    let n = args.size as usize;
    let phase = fft_screen(n, args.pixel_scale, args.r0, args.l0, args.seed)?;
    fits::write(
        &args.out,
        &[
            Key::float("R0", args.r0, "[m] Fried parameter at 500 nm"),
            Key::float(
                "L0",
                if args.l0.is_finite() { args.l0 } else { 0.0 },
                "[m] outer scale (0 = infinite, Kolmogorov)",
            ),
            Key::float("PIXSCALE", args.pixel_scale, "[m] pixel size"),
            Key::float("WAVELEN", REFERENCE_WAVELENGTH, "[m] phase in radians at"),
            Key::int("SEED", args.seed as i64, "random seed"),
        ],
        &[Hdu::array("PHASE", &[n, n], &phase, "rad")?
            .comment("von Karman phase screen (FFT with subharmonics), radians at 500 nm")],
    )?;
    let rms = (phase.iter().map(|p| p * p).sum::<f64>() / phase.len() as f64).sqrt();
    println!(
        "wrote {}: {n}×{n} screen, {} m pixels, r0 = {} m, L0 = {} m, {rms:.2} rad RMS",
        args.out.display(),
        args.pixel_scale,
        args.r0,
        args.l0
    );
    Ok(())
}
