//! `wtao simulate` and `wtao phase-screen`.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{Value, json};
use wtao::atmosphere::AtmosphereConfig;
use wtao::atmosphere::{REFERENCE_WAVELENGTH, phase_screen as fft_screen};
use wtao::config::{STRATEGIES, SystemConfig};
use wtao::control::law::Strategy;
use wtao::control::response;
use wtao::design::Design;
use wtao::io::fits::{self, Hdu, Key};
use wtao::io::output::{check_writable, write_atomic};
use wtao::io::telemetry::{FitsSink, RecordLayout, Telemetry};
use wtao::simulation::{Options, Outcome, Simulation, Summary};

use crate::commands::load_system;
use crate::{Failure, SystemArgs, report};

/// Below this spot SNR (every pixel read), `simulate` warns unless the centroid is thresholded.
const SNR_WARNING: f64 = 5.0;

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
    #[arg(long, value_name = "M", value_parser = positive, allow_negative_numbers = true)]
    r0: Option<f64>,
    /// Wind speed of every layer, m/s (default: the TOML's layers).
    #[arg(long, value_name = "MPS", value_parser = crate::non_negative, allow_negative_numbers = true)]
    wind: Option<f64>,
    /// Guide-star R magnitude: simulate the diffractive Shack-Hartmann (spots, photon and read
    /// noise, centroiding; the TOML's [sensor.lenslets] or its defaults) at this flux.
    #[arg(long, value_name = "MAG", value_parser = crate::finite, allow_negative_numbers = true)]
    magnitude: Option<f64>,
    /// Loop gain of both mirrors, overriding the TOML's [control].gain, in [0, 4].
    #[arg(long, value_parser = crate::gain, allow_negative_numbers = true)]
    gain: Option<f64>,
    /// Integrator leak of both mirrors, overriding the TOML's [control].gamma, in [0, 1].
    #[arg(long, value_parser = crate::leak, allow_negative_numbers = true)]
    gamma: Option<f64>,
    /// Report folder (PNG plots, telemetry FITS, frames CSV, summary JSON).
    #[arg(long, value_name = "DIR", default_value = "wtao-report")]
    out: PathBuf,
    /// Print the summary as one JSON object (an array with --strategy all).
    #[arg(long)]
    json: bool,
    /// Threads: the tweeter's surface beside the atmosphere in each frame, and the strategies side
    /// by side with --strategy all (default: all cores).
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=256))]
    threads: Option<u16>,
}

/// Flags of `wtao phase-screen`.
#[derive(Args, Debug, Clone)]
pub struct PhaseScreenArgs {
    /// Screen side in pixels (16 to 8192).
    #[arg(long, value_parser = clap::value_parser!(u32).range(16..=8192))]
    size: u32,
    /// Pixel size, metres.
    #[arg(long, value_name = "M", value_parser = positive, allow_negative_numbers = true)]
    pixel_scale: f64,
    /// Fried parameter r0 at 500 nm, metres.
    #[arg(long, value_name = "M", value_parser = positive, allow_negative_numbers = true)]
    r0: f64,
    /// Outer scale L0, metres (`inf` for Kolmogorov).
    #[arg(long = "L0", value_name = "M", default_value_t = f64::INFINITY, value_parser = outer_scale, allow_negative_numbers = true)]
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

/// One strategy of a run: the paper's law and its variants, or the loop left open.
fn options_for(name: &str, cfg: &SystemConfig, frames: usize) -> Result<Options, Failure> {
    let sim = &cfg.simulation;
    let mut o = Options::new(frames);
    o.settle_frames = if frames == sim.frames {
        sim.settle_frames
    } else {
        sim.settle_frames.min(frames / 10)
    };
    o.seed = sim.seed;
    o.science_wavelength_m = sim.science_wavelength_m;
    o.psf_every = sim.psf_every;
    o.slope_noise_rad = cfg.sensor.slope_noise_rad;
    if name == "open-loop" {
        o.open_loop = true;
    } else {
        o.strategy = Strategy::parse("--strategy", name)?;
    }
    Ok(o)
}

/// The atmosphere of the run: the TOML's (or the default one 10 m/s layer at r0 = 0.12 m), with
/// the flags' overrides.
fn atmosphere(cfg: &SystemConfig, args: &SimulateArgs) -> AtmosphereConfig {
    let mut a = cfg.atmosphere.clone().unwrap_or_default();
    if let Some(r0) = args.r0 {
        a.r0_m = r0;
    }
    if let Some(v) = args.wind {
        a.layers.iter_mut().for_each(|l| l.wind_speed_mps = v);
    }
    if let Some(seed) = args.seed {
        a.seed = seed;
    }
    a
}

pub fn simulate(args: &SimulateArgs) -> Result<(), Failure> {
    let (mut cfg, label) = load_system(&args.system)?;
    if let Some(g) = args.gain {
        cfg.control.gain = g;
        cfg.control.gain_woofer = None;
    }
    if let Some(g) = args.gamma {
        cfg.control.gamma = g;
        cfg.control.gamma_woofer = None;
    }
    if let Some(m) = args.magnitude {
        cfg.sensor
            .lenslets
            .get_or_insert_with(Default::default)
            .magnitude = Some(m);
    }
    cfg.validate("the command line")?;
    let strategy = args
        .strategy
        .clone()
        .unwrap_or_else(|| cfg.simulation.strategy.clone());
    let names: Vec<&str> = if strategy == "all" {
        STRATEGIES.to_vec()
    } else if STRATEGIES.contains(&strategy.as_str()) {
        vec![strategy.as_str()]
    } else {
        return Err(Failure::Usage(format!(
            "--strategy = \"{strategy}\" is not allowed: must be one of {}, or all",
            STRATEGIES.join(", ")
        )));
    };
    let frames = args.frames.unwrap_or(cfg.simulation.frames);
    let options: Vec<Options> = names
        .iter()
        .map(|n| options_for(n, &cfg, frames))
        .collect::<Result<_, _>>()?;
    let atmosphere = atmosphere(&cfg, args);
    prepare_folder(&args.out)?;
    // Ctrl-C ends the run at the current frame: the report and telemetry cover the frames run.
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // A handler may already be installed (tests calling twice); then Ctrl-C just kills.
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed));
    }
    if !args.json {
        eprintln!("wtao simulate: {label}: building the design …");
    }
    let design = Design::build(&cfg)?;
    let lenslets = cfg
        .sensor
        .lenslets
        .as_ref()
        .map(|l| wtao::simulation::lenslets(l, &design))
        .transpose()?;
    if let Some(l) = &lenslets {
        let snr = l.snr();
        let thresholded = matches!(
            l.centroid,
            wtao::sensing::diffractive::Centroid::Thresholded { .. }
        );
        if snr < SNR_WARNING && !thresholded {
            eprintln!(
                "warning: a full subaperture's spot has SNR {snr:.1} ({:.0} photo-electrons against the read noise of all {} pixels): slopes that weigh every pixel are mostly noise and the loop may diverge (on shaneao at magnitude 10 it does, at gain 0.4 and at 0.1); sensor.lenslets.centroid = \"thresholded\" reads only the spot's bright pixels",
                l.photons_per_subaperture,
                l.pixels_per_subaperture * l.pixels_per_subaperture
            );
        }
    }
    let options: Vec<Options> = options
        .into_iter()
        .map(|mut o| {
            o.lenslets = lenslets;
            o
        })
        .collect();
    let atm_line = format!(
        "r0 = {} m at 500 nm, L0 = {} m, {} layer(s), wind {} m/s, seed {}",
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
    let threads = args.threads.map_or_else(
        || std::thread::available_parallelism().map_or(1, |n| n.get()),
        usize::from,
    );
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Failure::Runtime(format!("could not start {threads} threads: {e}")))?;
    let outcomes: Vec<Outcome> = if options.len() == 1 {
        let o = options[0];
        let sim = Simulation::new(&design, &atmosphere, o)?;
        let bar = progress(o.frames, args.json);
        // Every frame's slopes and commands, drained to FITS by the telemetry thread.
        let dims = design.matrices.dims()?;
        let layout = RecordLayout {
            slopes: dims.slopes,
            tweeter: dims.tweeter_actuators,
            woofer: dims.woofer_actuators,
        };
        let path = args.out.join("telemetry.fits");
        let mut telemetry = Telemetry::start(layout, 4096, Box::new(FitsSink::new(&path)?))?;
        let (mut s32, mut t32, mut w32) = (
            vec![0f32; layout.slopes],
            vec![0f32; layout.tweeter],
            vec![0f32; layout.woofer],
        );
        let mut failed = None;
        let out = pool.install(|| {
            sim.run(|v| {
                let flow = if stop.load(Ordering::Relaxed) {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                };
                if v.frame % 50 == 0 {
                    bar.set_position(v.frame as u64);
                }
                let copy = |dst: &mut [f32], src: &[f64]| {
                    dst.iter_mut().zip(src).for_each(|(d, s)| *d = *s as f32)
                };
                copy(&mut s32, v.slopes);
                copy(&mut t32, v.tweeter);
                copy(&mut w32, v.woofer);
                if let Err(e) = telemetry.record(v.frame as u64, 0, 0, &s32, &t32, &w32) {
                    failed.get_or_insert(e);
                }
                flow
            })
        });
        // Whatever happened, close the telemetry so what was written is a valid file.
        let t = telemetry.finish();
        let out = out?;
        let t = t?;
        bar.finish_and_clear();
        if let Some(e) = failed {
            return Err(e.into());
        }
        if !args.json {
            eprintln!(
                "telemetry: {} of {} frames written to {}{}",
                t.written,
                t.recorded,
                path.display(),
                if t.dropped > 0 {
                    format!(", {} dropped (the disk fell behind)", t.dropped)
                } else {
                    String::new()
                }
            );
        }
        vec![out]
    } else {
        if !args.json {
            eprintln!(
                "running {} strategies of {frames} frames on {threads} thread(s) …",
                options.len()
            );
        }
        use rayon::prelude::*;
        pool.install(|| {
            options
                .par_iter()
                .map(|&o| {
                    Simulation::new(&design, &atmosphere, o)?.run(|_| {
                        if stop.load(Ordering::Relaxed) {
                            ControlFlow::Break(())
                        } else {
                            ControlFlow::Continue(())
                        }
                    })
                })
                .collect::<wtao::Result<Vec<_>>>()
        })?
    };
    if stop.load(Ordering::Relaxed) && !args.json {
        eprintln!("interrupted: the report covers the frames run before Ctrl-C");
    }
    let crossover = crossover_hz(&design);
    for out in &outcomes {
        let dir = if outcomes.len() == 1 {
            args.out.clone()
        } else {
            let d = args.out.join(&out.summary.strategy);
            prepare_folder(&d)?;
            d
        };
        write_report(&dir, &design, &atmosphere, out, crossover)?;
    }
    let summaries: Vec<&Summary> = outcomes.iter().map(|o| &o.summary).collect();
    if args.json {
        let v: Vec<Value> = summaries
            .iter()
            .map(|s| summary_json(s, &atmosphere))
            .collect();
        let v = if v.len() == 1 {
            v.into_iter().next().unwrap_or(Value::Null)
        } else {
            Value::Array(v)
        };
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
    } else {
        println!("wtao simulate: {label} ({})", cfg.description);
        println!("  atmosphere: {atm_line}");
        match &lenslets {
            Some(l) => println!(
                "  sensor: diffractive Shack-Hartmann at {} nm, {} px/subaperture of {:.3}\", {} photons/subaperture/frame, {} e⁻ read noise, {:?}",
                l.wavelength_m * 1e9,
                l.pixels_per_subaperture,
                l.pixel_scale_rad.to_degrees() * 3600.0,
                if l.photons_per_subaperture
                    >= wtao::sensing::diffractive::MAX_PHOTONS_PER_SUBAPERTURE
                {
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
        println!(
            "  loop: {} Hz, gain {}, leak {}, α = {}, β = {:.3}, delay {} frame(s); crossover {}",
            design.params.rate_hz,
            design.params.gains.gain_tweeter,
            design.params.gains.gamma_tweeter,
            design.params.gains.alpha,
            design.params.beta,
            design.params.delay,
            crossover.map_or("–".into(), |f| format!("{f:.1} Hz"))
        );
        print_table(&summaries);
        for s in &summaries {
            let t = &s.stage_us;
            println!(
                "  {:<15} µs per frame: atmosphere and mirrors {:.0}, sensor {:.0}, control {:.0}, metrics and PSF {:.0}",
                s.strategy, t.atmosphere_and_mirrors, t.sensor, t.control, t.metrics
            );
        }
        println!("  report: {}", args.out.display());
    }
    Ok(())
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

/// The shared-mode crossover of the design's loop (where woofer and tweeter shares are equal).
fn crossover_hz(design: &Design) -> Option<f64> {
    let f = response::log_frequencies(design.params.rate_hz, 400).ok()?;
    let fr = response::shared_mode_frequency_response(&design.params, &f).ok()?;
    response::crossover_hz(&fr)
}

/// Creates the report folder if needed; refuses a path that is a file.
fn prepare_folder(dir: &Path) -> Result<(), Failure> {
    if dir.exists() && !dir.is_dir() {
        return Err(Failure::Usage(format!(
            "--out = {} is not allowed: it is a file, not a folder",
            dir.display()
        )));
    }
    std::fs::create_dir_all(dir).map_err(|e| {
        Failure::Usage(format!(
            "--out = {} is not allowed: cannot create the folder: {e}",
            dir.display()
        ))
    })
}

fn summary_json(s: &Summary, a: &AtmosphereConfig) -> Value {
    json!({
        "strategy": s.strategy,
        "frames": s.frames,
        "settle_frames": s.settle_frames,
        "r0_m": a.r0_m,
        "residual_rms_nm": s.residual_rms_nm,
        "open_loop_rms_nm": s.open_loop_rms_nm,
        "strehl": {
            "wavelength_m": s.science_wavelength_m,
            "psf": s.strehl_psf,
            "marechal": s.strehl_marechal,
        },
        "psf_fwhm_arcsec": s.psf_fwhm_rad.to_degrees() * 3600.0,
        "woofer_stroke_peak_fraction": s.woofer_stroke_peak_fraction,
        "woofer_stroke_rms_fraction": s.woofer_stroke_rms_fraction,
        "tweeter_stroke_peak_fraction": s.tweeter_stroke_peak_fraction,
        "tweeter_stroke_rms_fraction": s.tweeter_stroke_rms_fraction,
        "tweeter_clipped_fraction": s.tweeter_clipped_fraction,
        "woofer_clipped_fraction": s.woofer_clipped_fraction,
        "woofer_shared_variance_fraction": s.woofer_shared_variance_fraction,
        "fighting_rms_nm": s.fighting_rms_nm,
        "fighting_peak_nm": s.fighting_peak_nm,
        "frames_per_second": s.frames_per_second,
        "stage_us_per_frame": {
            "atmosphere_and_mirrors": s.stage_us.atmosphere_and_mirrors,
            "sensor": s.stage_us.sensor,
            "control": s.stage_us.control,
            "metrics_and_psf": s.stage_us.metrics,
        },
    })
}

fn print_table(rows: &[&Summary]) {
    let lambda = rows.first().map_or(0.0, |s| s.science_wavelength_m * 1e6);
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
            "  {:<15} {:>9.1} {:>9.3} {:>9.3} {:>7.1}% {:>7.1}% {:>8.1e} {:>9.1}% {:>8.2} {:>9.1} {:>7.0}",
            s.strategy,
            s.residual_rms_nm,
            s.strehl_psf,
            s.strehl_marechal,
            100.0 * s.tweeter_stroke_peak_fraction,
            100.0 * s.woofer_stroke_peak_fraction,
            s.tweeter_clipped_fraction,
            100.0 * s.woofer_shared_variance_fraction,
            s.fighting_rms_nm,
            s.open_loop_rms_nm,
            s.frames_per_second
        );
    }
}

/// The report folder: summary.json, frames.csv, telemetry FITS and the PNG plots.
fn write_report(
    dir: &Path,
    design: &Design,
    atmosphere: &AtmosphereConfig,
    out: &Outcome,
    crossover: Option<f64>,
) -> Result<(), Failure> {
    let s = &out.summary;
    let text = serde_json::to_string_pretty(&summary_json(s, atmosphere)).unwrap_or_default();
    write_atomic(&dir.join("summary.json"), |w| writeln!(w, "{text}"))?;
    let period = 1.0 / design.params.rate_hz;
    write_atomic(&dir.join("frames.csv"), |w| {
        writeln!(
            w,
            "frame,time_s,residual_rms_nm,open_loop_rms_nm,tweeter_peak_fraction,woofer_peak_fraction,\
             tweeter_rms_fraction,woofer_rms_fraction,tweeter_clipped,woofer_clipped,fighting_nm"
        )?;
        for (k, f) in out.frames.iter().enumerate() {
            writeln!(
                w,
                "{k},{:.6},{:.4},{:.4},{:.6},{:.6},{:.6},{:.6},{},{},{:.5}",
                k as f64 * period,
                f.residual_rms_m * 1e9,
                f.open_loop_rms_m * 1e9,
                f.tweeter_peak_fraction,
                f.woofer_peak_fraction,
                f.tweeter_rms_fraction,
                f.woofer_rms_fraction,
                f.tweeter_clipped,
                f.woofer_clipped,
                f.fighting_m * 1e9
            )?;
        }
        Ok(())
    })?;
    let m = out.psf.len().isqrt();
    let pixel_arcsec = out.psf_pixel_rad.to_degrees() * 3600.0;
    fits::write(
        &dir.join("psf.fits"),
        &[
            Key::str("STRATEGY", &s.strategy, "control strategy"),
            Key::float("WAVELEN", s.science_wavelength_m, "[m] science wavelength"),
            Key::float("PIXSCALE", pixel_arcsec, "[arcsec] image pixel"),
            Key::float(
                "STREHL",
                s.strehl_psf,
                "long-exposure peak / diffraction peak",
            ),
        ],
        &[
            Hdu::array("PSF", &[m, m], &out.psf, "")?
                .comment("long-exposure PSF, peak of the diffraction-limited PSF = 1"),
            Hdu::array("PSF_DL", &[m, m], &out.psf_diffraction, "")?
                .comment("diffraction-limited PSF of the same pupil"),
        ],
    )?;
    report::plots(dir, design, out, crossover)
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
