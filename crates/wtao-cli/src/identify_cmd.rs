//! `wtao identify`: the loop identified and tuned from its own telemetry (library:
//! `wtao::identify`); this file parses, prints, plots and writes the tuned design.

use std::path::PathBuf;

use wtao::control::stability::LoopParams;
use wtao::design::Design;
use wtao::identify::{self, Identification, Options};
use wtao::io::output::check_writable;
use wtao::rtc::RtDesign;

use crate::{Failure, SystemArgs};

/// `wtao identify TELEMETRY.fits [--design FILE | --config FILE | --preset NAME] …`
#[derive(clap::Args, Debug)]
pub struct IdentifyArgs {
    /// Telemetry: the FITS table of `wtao simulate` (telemetry.fits) or `wtao run --telemetry`.
    #[arg(value_name = "TELEMETRY.fits")]
    telemetry: PathBuf,
    /// The design file the loop ran (from `wtao design`); default: --apply's file, else the system.
    #[arg(long, value_name = "FILE.fits", conflicts_with_all = ["config", "preset"])]
    design: Option<PathBuf>,
    /// System description (TOML) the loop ran, built as `wtao design` does.
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    config: Option<PathBuf>,
    /// Built-in preset the loop ran (default shaneao when no file is given).
    #[arg(long, value_name = "NAME")]
    preset: Option<String>,
    /// Largest extra delay searched, frames (0 to 64).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(0..=64))]
    max_delay: u8,
    /// Frames left out at the start of the telemetry.
    #[arg(long, default_value_t = 0)]
    skip: usize,
    /// Folder for the plots (transfer.png, pol_psd.png, gains.png, plant.png).
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
    /// Print one JSON object instead of the report.
    #[arg(long)]
    json: bool,
    /// A design file to write again with the suggested gains (after its stability check).
    #[arg(long, value_name = "FILE.fits", requires = "out")]
    apply: Option<PathBuf>,
    /// Where --apply writes the tuned design.
    #[arg(long, value_name = "FILE.fits", requires = "apply")]
    out: Option<PathBuf>,
}

pub fn identify(args: &IdentifyArgs) -> Result<(), Failure> {
    let plots: Vec<PathBuf> = args
        .plots
        .iter()
        .flat_map(|d| wtao_cli::identify_plot::PLOT_FILES.map(|f| d.join(f)))
        .collect();
    let outputs: Vec<(&str, Option<&std::path::Path>)> = [("--out", args.out.as_deref())]
        .into_iter()
        .chain(plots.iter().map(|p| ("--plots", Some(p.as_path()))))
        .collect();
    wtao::io::same_file::check_distinct(
        &[
            ("TELEMETRY", Some(&args.telemetry)),
            ("--design", args.design.as_deref()),
            ("--config", args.config.as_deref()),
            ("--apply", args.apply.as_deref()),
        ],
        &outputs,
    )?;
    if let Some(dir) = &args.plots
        && !dir.is_dir()
    {
        let parent = match dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => std::path::Path::new("."),
        };
        if dir.exists() || !parent.is_dir() {
            return Err(Failure::Usage(format!(
                "--plots = {} is not allowed: must be a folder, or a new one in an existing folder",
                dir.display()
            )));
        }
    }
    if let Some(out) = &args.out {
        check_writable(out, "--out")?;
    }
    if !args.telemetry.is_file() {
        return Err(Failure::Usage(format!(
            "TELEMETRY = {} is not allowed: must be a telemetry FITS file (wtao simulate's \
             telemetry.fits or wtao run --telemetry)",
            args.telemetry.display()
        )));
    }
    let (matrices, params, label) = match (&args.design, &args.apply) {
        (Some(path), _) => from_file(path, "--design")?,
        (None, Some(path)) if args.config.is_none() && args.preset.is_none() => {
            from_file(path, "--apply")?
        }
        _ => {
            let system = SystemArgs {
                config: args.config.clone(),
                preset: args.preset.clone(),
            };
            let (config, label) = crate::commands::load_system(&system)?;
            let d = Design::build(&config)?;
            (d.matrices, d.params, label)
        }
    };
    let options = Options {
        max_delay: args.max_delay as usize,
        skip_frames: args.skip,
    };
    let id = identify::identify(&args.telemetry, &matrices, &params, &options)?;
    let plots = match &args.plots {
        Some(dir) => {
            if !dir.is_dir() {
                std::fs::create_dir(dir).map_err(|e| {
                    Failure::Usage(format!(
                        "--plots = {}: cannot create it: {e}",
                        dir.display()
                    ))
                })?;
            }
            wtao_cli::identify_plot::identify_plots(dir, &id)?
        }
        None => vec![],
    };
    let tuned = match (&args.apply, &args.out) {
        (Some(apply), Some(out)) => Some(apply_gains(apply, out, &id)?),
        _ => None,
    };
    if args.json {
        println!("{}", id.to_json());
    } else {
        print_report(&id, &label);
        for p in &plots {
            println!("  wrote {}", p.display());
        }
        if let Some(t) = tuned {
            println!("{t}");
        }
    }
    Ok(())
}

/// The matrices and loop parameters of a design file (its `RATE` is needed for the frequencies).
fn from_file(
    path: &std::path::Path,
    flag: &str,
) -> Result<(wtao::control::law::Matrices, LoopParams, String), Failure> {
    let d = RtDesign::read(path)?;
    let rate_hz = d.rate_hz.ok_or_else(|| {
        Failure::Usage(format!(
            "{flag} = {} is not allowed: its primary header has no RATE (frame rate, Hz)",
            path.display()
        ))
    })?;
    let params = LoopParams {
        gains: d.gains,
        beta: d.beta,
        delay: d.delay,
        rate_hz,
    };
    Ok((d.matrices, params, path.display().to_string()))
}

fn opt_hz(x: Option<f64>) -> String {
    x.map_or("none".into(), |v| format!("{v:.1} Hz"))
}

fn print_report(id: &Identification, label: &str) {
    let p = &id.plant;
    let g = &id.gains;
    println!(
        "  telemetry: {} frames, {} used from frame {} ({label}, {} Hz, {} shared and {} tweeter modes)",
        id.frames, id.used_frames, id.first_frame, id.rate_hz, id.shared_modes, id.isolated_modes
    );
    println!(
        "  woofer lag: β = {:.4} ± {:.4}, τ = {:.3} ± {:.3} ms (design β = {:.4}, τ = {:.3} ms)",
        p.beta,
        p.beta_sigma,
        p.tau_s * 1e3,
        p.tau_sigma_s * 1e3,
        p.design_beta,
        p.design_tau_s * 1e3
    );
    let from = match p.method {
        identify::Method::Transient => "from the loop's closing transient",
        identify::Method::SteadyState => {
            "from the steady state only: unreliable (τ can be off by a factor of several), the \
             gains are tuned on the design's β and delay; record from the loop's closing for a \
             trustworthy fit"
        }
    };
    println!("  plant identified {from}");
    println!(
        "  delay: D = {:.3} ± {:.3} frames ({:.3} ms), extra delay d = {} (design {})",
        p.delay_frames,
        p.delay_sigma_frames,
        p.delay_s * 1e3,
        p.extra_delay_frames,
        p.design_extra_delay_frames
    );
    println!(
        "  crossover: measured {}, design {};  rejection bandwidth: measured {}, design {}",
        opt_hz(id.crossover_measured_hz),
        opt_hz(id.crossover_design_hz),
        opt_hz(id.bandwidth_measured_hz),
        opt_hz(id.bandwidth_design_hz)
    );
    let noise: f64 = id.modes.iter().map(|m| m.noise_variance).sum();
    let pol: f64 = id.modes.iter().map(|m| m.pol_variance).sum();
    println!(
        "  pseudo-open loop: {:.1} nm RMS over the modes, of which measurement noise {:.1} nm",
        pol.sqrt() * 1e9,
        noise.sqrt() * 1e9
    );
    println!(
        "  sensor-seen residual: measured {:.1} nm, model at the current gains {:.1} nm",
        g.sensor_residual_measured_nm, g.sensor_residual_predicted_nm
    );
    let (lo, hi) = id
        .modes
        .iter()
        .map(|m| m.optimal_gain)
        .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    println!(
        "  gains (Gendron & Léna): current {:.3} / {:.3} (tweeter / woofer) → suggested {:.3} / {:.3} \
         (stable up to {:.3}); per-mode optima {lo:.3} to {hi:.3}",
        g.current[0], g.current[1], g.suggested[0], g.suggested[1], g.max_stable_gain
    );
    println!(
        "  predicted residual of the controlled modes: {:.1} nm at the current gains, {:.1} nm at the \
         suggested, {:.1} nm with every mode at its own gain",
        g.residual_current_nm, g.residual_suggested_nm, g.residual_modal_nm
    );
}

/// `--apply`: [`identify::apply`], and what it wrote in words.
fn apply_gains(
    apply: &std::path::Path,
    out: &std::path::Path,
    id: &Identification,
) -> Result<String, Failure> {
    let a = identify::apply(apply, out, id, true)?;
    let what = match (&a.modal_gains, &a.modal_refused) {
        (Some(g), _) => format!(
            "and per-mode gains {} (GAIN_MODES_T, GAIN_MODES_W: the law runs them)",
            g.describe()
        ),
        (None, Some(why)) => format!("only: the per-mode gains were refused ({why})"),
        (None, None) => "only".to_string(),
    };
    Ok(format!(
        "  wrote {} with gains {:.3} / {:.3} (tweeter / woofer) {what}: stable, controllable \
         spectral radius {:.6}",
        out.display(),
        a.gains.gain_tweeter,
        a.gains.gain_woofer,
        a.radius
    ))
}
