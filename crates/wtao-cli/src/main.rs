//! The `wtao` command: parses, prints and plots; all physics and control live in the `wtao` library.

mod bench_cmd;
mod calibrate_cmd;
mod commands;
mod display_cmd;
mod identify_cmd;
mod live_cmd;
mod presets_cmd;
mod simulate_cmd;

use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use wtao::control::config::LoopOverrides;
use wtao::control::ranges::{self, Range};
use wtao::control::stability::LoopParams;
// The plots live in this package's library, which Python's report folder draws with too.
use wtao_cli::{Failure, plot, report};

/// Woofer-tweeter adaptive-optics control (Gavel & Norton 2014): stability, responses and maps.
#[derive(Parser, Debug)]
#[command(name = "wtao", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: TopCommand,
}

/// The analysis and design commands, then the benchmarks.
#[derive(Subcommand, Debug)]
enum TopCommand {
    #[command(flatten)]
    Core(Command),
    /// Benchmarks of the real-time path (`wtao bench rtc`).
    #[command(subcommand)]
    Bench(bench_cmd::BenchCommand),
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the built-in system presets, or print one's TOML to start a file from.
    Presets {
        /// Print this preset's TOML (with its cited values) instead of the list.
        #[arg(long, value_name = "NAME")]
        show: Option<String>,
    },
    /// Eigenvalues of the shared-mode and isolated-tweeter-mode closed loops, and whether it is
    /// stable; with --config or --preset, also the full closed-loop matrix T of the designed system
    /// (its loop parameters then come from the TOML's [control] table).
    Stability {
        #[command(flatten)]
        params: LoopArgs,
        #[command(flatten)]
        system: SystemArgs,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// How the full T of a designed system is analysed: dense (every eigenvalue), krylov
        /// (block Arnoldi on T's action: the largest controllable ones) or auto (dense up to
        /// 3000 states of the dense eigenproblem, krylov above).
        #[arg(long, value_enum, default_value = "auto")]
        method: MethodArg,
        /// Largest Krylov dimension before the iteration gives up [2000].
        #[arg(long, value_name = "N")]
        krylov_dim: Option<usize>,
    },
    /// Build a system from its description: modes, cross-fits, interaction matrices, reconstructor,
    /// and the closed loop's stability; write every matrix to a FITS file.
    Design {
        #[command(flatten)]
        system: SystemArgs,
        /// FITS file to write (one named image HDU per matrix).
        #[arg(long, value_name = "FILE.fits")]
        out: std::path::PathBuf,
        /// Folder for PNG images of each mirror's first modes (like the paper's Figure 1).
        #[arg(long, value_name = "DIR")]
        plot_modes: Option<std::path::PathBuf>,
    },
    /// Write a modal basis of one mirror as a FITS cube (mode, y, x) on the pupil grid.
    Modes {
        /// Which basis.
        #[arg(long, value_enum)]
        basis: BasisArg,
        /// Which mirror of the system.
        #[arg(long, value_enum)]
        mirror: MirrorArg,
        /// Number of modes (default: all the mirror supports, or 21 Zernikes).
        #[arg(long, value_parser = frames)]
        count: Option<usize>,
        /// Pupil sampling (points across), overriding the system's.
        #[arg(long, value_parser = clap::value_parser!(u32).range(8..=1024))]
        grid: Option<u32>,
        #[command(flatten)]
        system: SystemArgs,
        /// FITS file to write.
        #[arg(long, value_name = "FILE.fits")]
        out: std::path::PathBuf,
    },
    /// Close the loop through frozen-flow turbulence: residual, Strehl, stroke use, the woofer's
    /// share of the shared modes, fighting; a summary table (or --json) and a report folder.
    Simulate(Box<simulate_cmd::SimulateArgs>),
    /// Run the controller on a live bench: slopes from an ImageStreamIO stream, both mirrors'
    /// commands to two more, with guards, telemetry and `wtao ctl`.
    Run(live_cmd::RunArgs),
    /// Talk to a running `wtao run`: status, open, close, gain, leak, zero, reference, stop.
    Ctl(live_cmd::CtlArgs),
    /// Measure the bench a design drives through its streams (push-pull pokes of modes,
    /// actuators or Hadamard patterns): H_T, H_W, reference slopes, noise, dead actuators.
    Calibrate(Box<calibrate_cmd::CalibrateArgs>),
    /// Identify the loop from its telemetry (woofer lag, delay, transfer functions, noise) and
    /// suggest the gains that minimise the residual (Gendron & Léna 1994).
    Identify(Box<identify_cmd::IdentifyArgs>),
    /// The operator's page in the browser (127.0.0.1): a running loop live from its streams, or a
    /// telemetry file replayed; slopes, mirror maps, time series, shared-mode PSDs, ctl buttons.
    Display(display_cmd::DisplayArgs),
    /// Write one von Kármán phase screen (FFT with subharmonics) as a FITS image, radians at 500 nm.
    PhaseScreen(simulate_cmd::PhaseScreenArgs),
    /// Time response of a shared mode to a step plus a sinusoid (the paper's Figure 3).
    StepResponse {
        #[command(flatten)]
        params: LoopArgs,
        /// Number of frames to simulate (at most 10⁶).
        #[arg(long, default_value_t = 200, value_parser = response_frames)]
        frames: usize,
        /// Height of the disturbance step (from frame 0 on).
        #[arg(long, default_value_t = 1.0, value_parser = finite, allow_hyphen_values = true)]
        step: f64,
        /// Amplitude of the disturbance sinusoid.
        #[arg(long, default_value_t = 0.3, value_parser = finite, allow_hyphen_values = true)]
        sine_amp: f64,
        /// Frequency of the disturbance sinusoid in Hz (at most Nyquist).
        #[arg(long, default_value_t = 250.0, value_parser = non_negative, allow_hyphen_values = true)]
        sine_hz: f64,
        /// RMS of the measurement noise of the noisy run (the CSV holds the noisy run).
        #[arg(long, default_value_t = 0.07, value_parser = non_negative, allow_hyphen_values = true)]
        noise_rms: f64,
        /// Seed of the noise stream.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// CSV file to write (one row per frame).
        #[arg(long, value_name = "FILE")]
        csv: std::path::PathBuf,
        /// PNG file for the two panels of Figure 3 (noise-free and noisy).
        #[arg(long, value_name = "FILE.png")]
        plot: Option<std::path::PathBuf>,
    },
    /// Rejection e/d and woofer/tweeter shares of a shared mode versus frequency.
    Transfer {
        #[command(flatten)]
        params: LoopArgs,
        /// Number of log-spaced frequencies from Nyquist/1000 to Nyquist.
        #[arg(long, default_value_t = 400, value_parser = response_points)]
        points: usize,
        /// CSV file to write.
        #[arg(long, value_name = "FILE")]
        csv: std::path::PathBuf,
        /// PNG file for the Bode magnitude plot.
        #[arg(long, value_name = "FILE.png")]
        plot: Option<std::path::PathBuf>,
    },
    /// Controllable spectral radius over a grid of two loop parameters.
    StabilityMap {
        /// Horizontal axis as NAME:MIN:MAX:N (NAME: gain, gain-woofer, gamma, gamma-woofer, alpha, beta, delay).
        #[arg(long, value_name = "NAME:MIN:MAX:N")]
        x: String,
        /// Vertical axis as NAME:MIN:MAX:N.
        #[arg(long, value_name = "NAME:MIN:MAX:N")]
        y: String,
        #[command(flatten)]
        params: LoopArgs,
        /// CSV file to write (one row per grid point).
        #[arg(long, value_name = "FILE")]
        csv: std::path::PathBuf,
        /// PNG heat map with the |λ| = 1 contour.
        #[arg(long, value_name = "FILE.png")]
        plot: Option<std::path::PathBuf>,
    },
}

/// Which system to build: a TOML file or a built-in preset (`wtao presets` lists them).
#[derive(Args, Debug, Clone)]
struct SystemArgs {
    /// System description (TOML).
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    config: Option<std::path::PathBuf>,
    /// Built-in preset name.
    #[arg(long, value_name = "NAME")]
    preset: Option<String>,
}

/// Modal bases for `wtao modes`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum BasisArg {
    /// Natural mirror modes (eigenvectors of ∫ r_i r_j).
    Natural,
    /// Noll-ordered Zernikes fitted by the mirror.
    Zernike,
    /// Karhunen–Loève modes of von Kármán turbulence on the mirror's space.
    Kl,
}

/// Spectrum methods for `wtao stability --method`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum MethodArg {
    /// Dense staircase decomposition and eigenvalues (the reference).
    Dense,
    /// Block Arnoldi on T's action.
    Krylov,
    /// Dense up to 3000 states, Krylov above.
    Auto,
}

/// Mirrors for `wtao modes`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum MirrorArg {
    /// The high-order mirror.
    Tweeter,
    /// The low-order, large-stroke mirror.
    Woofer,
}

/// The loop parameters shared by the analysis commands. Without a system they default to the
/// paper's Figure 3 (shown in brackets); with `--config`/`--preset` the flags given replace the
/// system's `[control]` values and the others keep them.
#[derive(Args, Debug, Clone)]
struct LoopArgs {
    /// Crossover low-pass pole α, in [0, 1) [0.82].
    #[arg(long, value_parser = alpha, allow_hyphen_values = true)]
    alpha: Option<f64>,
    /// Woofer lag β = exp(−T/τ), in [0, 1) [0.82].
    #[arg(long, value_parser = beta, allow_hyphen_values = true)]
    beta: Option<f64>,
    /// Integrator leak γ, in [0, 1] (the tweeter's, and the woofer's unless --gamma-woofer) [1].
    #[arg(long, value_parser = leak, allow_hyphen_values = true)]
    gamma: Option<f64>,
    /// Feedback gain g, in [0, 4] (the tweeter's, and the woofer's unless --gain-woofer) [1].
    #[arg(long, value_parser = gain, allow_hyphen_values = true)]
    gain: Option<f64>,
    /// Woofer integrator leak γ_w, in [0, 1] [γ].
    #[arg(long, value_parser = leak, allow_hyphen_values = true)]
    gamma_woofer: Option<f64>,
    /// Woofer feedback gain g_w, in [0, 4] [g].
    #[arg(long, value_parser = gain, allow_hyphen_values = true)]
    gain_woofer: Option<f64>,
    /// Extra frames of delay between correction and measurement, 0 to 64 [0].
    #[arg(long, value_parser = clap::value_parser!(u8).range(0..=ranges::MAX_DELAY as i64))]
    delay: Option<u8>,
    /// Frame rate in Hz [1000].
    #[arg(long, value_parser = rate, allow_hyphen_values = true)]
    rate: Option<f64>,
}

impl LoopArgs {
    /// The flags given.
    fn overrides(&self) -> LoopOverrides {
        LoopOverrides {
            alpha: self.alpha,
            beta: self.beta,
            gamma: self.gamma,
            gain: self.gain,
            gamma_woofer: self.gamma_woofer,
            gain_woofer: self.gain_woofer,
            delay: self.delay.map(usize::from),
            rate_hz: self.rate,
        }
    }

    /// The loop of the flags over the paper's Figure 3.
    fn params(&self) -> LoopParams {
        self.overrides().over(&LoopParams::figure3())
    }
}

pub(crate) fn number(s: &str) -> Result<f64, String> {
    s.parse::<f64>()
        .map_err(|_| format!("`{s}` is not a number"))
}

/// A flag's value checked against the library's range for it (clap names the flag).
fn ranged(s: &str, range: Range) -> Result<f64, String> {
    let x = number(s)?;
    if range.contains(x) {
        Ok(x)
    } else {
        Err(format!("{x} is not allowed: {}", range.allowed()))
    }
}

fn alpha(s: &str) -> Result<f64, String> {
    ranged(s, ranges::ALPHA)
}

fn beta(s: &str) -> Result<f64, String> {
    ranged(s, ranges::BETA)
}

pub(crate) fn leak(s: &str) -> Result<f64, String> {
    ranged(s, ranges::LEAK)
}

pub(crate) fn gain(s: &str) -> Result<f64, String> {
    ranged(s, ranges::GAIN)
}

pub(crate) fn finite(s: &str) -> Result<f64, String> {
    let x = number(s)?;
    if x.is_finite() {
        Ok(x)
    } else {
        Err(format!("{x} is not allowed: must be finite"))
    }
}

pub(crate) fn non_negative(s: &str) -> Result<f64, String> {
    ranged(s, Range::new(0.0, true, f64::INFINITY, false))
}

pub(crate) fn rate(s: &str) -> Result<f64, String> {
    ranged(s, ranges::RATE_HZ)
}

fn count(s: &str, min: usize) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n >= min => Ok(n),
        _ => Err(format!("must be a whole number >= {min}")),
    }
}

fn bounded(s: &str, min: usize, max: usize) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (min..=max).contains(&n) => Ok(n),
        _ => Err(format!("must be a whole number from {min} to {max}")),
    }
}

fn response_frames(s: &str) -> Result<usize, String> {
    bounded(s, 1, wtao::control::response::MAX_FRAMES)
}

fn response_points(s: &str) -> Result<usize, String> {
    bounded(s, 2, wtao::control::response::MAX_POINTS)
}

pub(crate) fn frames(s: &str) -> Result<usize, String> {
    count(s, 1)
}

/// A stream or loop name (`--wfs`, `--tweeter`, `--woofer`, `--name`): the library's one rule,
/// [`wtao::io::stream::check_name`].
pub(crate) fn stream_name(s: &str) -> Result<String, String> {
    wtao::io::stream::check_name("name", s)
        .map(|()| s.to_string())
        .map_err(|_| wtao::io::stream::NAME_RULE.to_string())
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if !e.use_stderr() => {
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            eprintln!("{}", one_line(&e.render().to_string()));
            return ExitCode::from(2);
        }
    };
    plot::register_font();
    if !matches!(
        cli.command,
        TopCommand::Core(Command::Run(_) | Command::Display(_) | Command::Calibrate(_))
            | TopCommand::Bench(_)
    ) {
        wtao::io::output::end_quietly_on_closed_pipe();
    }
    // The design's large products and decompositions may use every core; per-frame work takes
    // its threads from its own flags.
    wtao::set_threads(std::thread::available_parallelism().map_or(1, |n| n.get()));
    let result = match cli.command {
        TopCommand::Core(command) => commands::run(command),
        TopCommand::Bench(bench) => bench_cmd::run(bench),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Usage(m)) => {
            eprintln!("error: {m}");
            ExitCode::from(2)
        }
        Err(Failure::Runtime(m)) => {
            eprintln!("error: {m}");
            ExitCode::from(1)
        }
    }
}

/// clap's multi-line messages folded into one line (usage hints dropped).
fn one_line(rendered: &str) -> String {
    rendered
        .lines()
        .map(str::trim)
        .filter(|l| {
            !l.is_empty() && !l.starts_with("Usage:") && !l.starts_with("For more information")
        })
        .collect::<Vec<_>>()
        .join(" ")
}
