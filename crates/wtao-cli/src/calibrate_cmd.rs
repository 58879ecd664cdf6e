//! `wtao calibrate`: measure the bench a design drives ([`wtao::calibrate`]).

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Duration;

use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use wtao::calibrate::{
    Basis, CameraFrames, DEFAULT_DEAD_FRACTION, Event, MIRRORS, Measurement, Options, Target,
};
use wtao::io::output::check_writable;
use wtao::io::stream::shm_dir;
use wtao::live::ctl::socket_path;

use crate::Failure;
use crate::live_cmd::{BenchStreams, stop_flag};

/// What is poked.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BasisArg {
    /// The design's modes (the columns of A_T and A_W): H directly, with every mode's SNR.
    Modes,
    /// One actuator at a time: the actuator responses and dead actuators too.
    Zonal,
    /// Hadamard patterns of all actuators at once (√n more SNR per frame than zonal).
    Hadamard,
}

/// Flags of `wtao calibrate`.
#[derive(Args, Debug, Clone)]
pub struct CalibrateArgs {
    /// Design file written by `wtao design --out`: the modal basis and the model to compare.
    #[arg(long, value_name = "FILE.fits")]
    design: PathBuf,
    /// The bench's streams.
    #[command(flatten)]
    streams: BenchStreams,
    /// The measurement to write (FITS: H_T, H_W, REFERENCE, NOISE, and H_ACT_T, H_ACT_W for
    /// zonal and Hadamard pokes).
    #[arg(long, value_name = "FILE.fits")]
    out: PathBuf,
    /// What is poked.
    #[arg(long, value_enum, default_value = "modes")]
    basis: BasisArg,
    /// Tweeter poke amplitude (and the woofer's unless --amplitude-woofer), surface m at a
    /// pattern's largest actuator: > 0, at most the stroke (default: 5% of the stroke, at most
    /// 1e-7 m).
    #[arg(long, value_name = "M", value_parser = crate::finite, allow_hyphen_values = true)]
    amplitude: Option<f64>,
    /// Woofer poke amplitude, surface m (default: as --amplitude, else 5% of its stroke, at
    /// most 1e-7 m).
    #[arg(long, value_name = "M", value_parser = crate::finite, allow_hyphen_values = true)]
    amplitude_woofer: Option<f64>,
    /// Frames averaged per sign of each pattern (1 to 100000).
    #[arg(long, value_name = "N", default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    frames_per_poke: u32,
    /// Frames skipped after each change of the commands (0 to 100000; default: each mirror's
    /// settling time, measured by a test poke and reported).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(0..=100_000))]
    settle: Option<u32>,
    /// With zonal or Hadamard pokes: report the actuators whose response (relative to the
    /// model's) is below this fraction of the median, in (0, 1).
    #[arg(long, value_name = "F", default_value_t = DEFAULT_DEAD_FRACTION, value_parser = crate::finite)]
    dead_fraction: f64,
    /// The calibration's name for `wtao ctl --name` (status and stop while it runs).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name, default_value = "wtao")]
    name: String,
    /// No frame for this long once started: the calibration fails, mirrors flat (ms, 1 to 600000).
    #[arg(long, value_name = "T", default_value_t = 5000, value_parser = clap::value_parser!(u64).range(1..=600_000))]
    timeout_ms: u64,
    /// Print the summary as one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn calibrate(args: &CalibrateArgs) -> Result<(), Failure> {
    let streams = &args.streams;
    let pixels = streams
        .camera_frames()?
        .map(|[dark, flat]| CameraFrames { dark, flat });
    wtao::io::same_file::check_distinct(
        &[
            ("--design", Some(&args.design)),
            ("--dark", streams.dark.as_deref()),
            ("--flat", streams.flat.as_deref()),
        ],
        &[("--out", Some(&args.out))],
    )?;
    check_writable(&args.out, "--out")?;
    let target = Target::read(&args.design, pixels)?;
    let dir = shm_dir().to_path_buf();
    let options = Options {
        basis: match args.basis {
            BasisArg::Modes => Basis::Modes,
            BasisArg::Zonal => Basis::Zonal,
            BasisArg::Hadamard => Basis::Hadamard,
        },
        amplitude: [args.amplitude, args.amplitude_woofer.or(args.amplitude)],
        frames_per_poke: args.frames_per_poke as usize,
        settle: args.settle.map(|s| s as usize),
        dead_fraction: args.dead_fraction,
        socket: Some(socket_path(&dir, &args.name)),
        dir,
        wfs: args.streams.wfs.clone(),
        tweeter: args.streams.tweeter.clone(),
        woofer: args.streams.woofer.clone(),
        timeout: Duration::from_millis(args.timeout_ms),
    };
    // Refused before any stream is touched.
    let amplitude = wtao::calibrate::amplitudes(&target, &options)?;
    if !(args.dead_fraction > 0.0 && args.dead_fraction < 1.0) {
        return Err(Failure::Usage(format!(
            "--dead-fraction = {} is not allowed: must be in (0, 1)",
            args.dead_fraction
        )));
    }
    let stop = stop_flag();
    if !args.json {
        eprintln!(
            "wtao calibrate: {} pokes for {}: {} -> tweeter {}, woofer {} in {} (amplitudes \
             {:e} and {:e} m; ctl: --name {}); Ctrl-C stops",
            options.basis.name(),
            args.design.display(),
            args.streams.wfs,
            args.streams.tweeter,
            args.streams.woofer,
            options.dir.display(),
            amplitude[0],
            amplitude[1],
            args.name
        );
    }
    let bar = if args.json {
        ProgressBar::hidden()
    } else {
        // Drawn to stderr, and hidden by indicatif when stderr is not a terminal.
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar
    };
    let json = args.json;
    let mut events = |e: Event| match e {
        Event::Waiting(m) => bar.suspend(|| eprintln!("{m}")),
        Event::Settled {
            probes,
            settle,
            frames,
        } => {
            bar.set_length(frames);
            if json {
                return;
            }
            bar.suspend(|| match probes {
                Some(p) => {
                    for (k, name) in MIRRORS.into_iter().enumerate() {
                        eprintln!(
                            "{name}: test poke answered after {} frame(s), settled to {:.1e} \
                             after {} frame(s): {} frame(s) skipped after each change",
                            p[k].latency_frames, p[k].tolerance, p[k].settle_frames, settle[k]
                        );
                    }
                    eprintln!("{frames} frames in all");
                }
                None => eprintln!("--settle {}: {frames} frames in all", settle[0]),
            });
        }
        Event::Frame(k) => bar.set_position(k),
    };
    let result = wtao::calibrate::run(&target, &options, &stop, &mut events);
    bar.finish_and_clear();
    let Some(measurement) = result? else {
        return Err(Failure::Runtime(
            "interrupted: both mirrors flat, nothing written".into(),
        ));
    };
    if stop.load(Ordering::Relaxed) {
        return Err(Failure::Runtime(
            "interrupted: both mirrors flat, nothing written".into(),
        ));
    }
    measurement.write(&args.out)?;
    if args.json {
        let summary = measurement.summary(Some(&args.out));
        println!(
            "{}",
            serde_json::to_string_pretty(&summary).unwrap_or_default()
        );
    } else {
        print!("{}", text(&measurement, args.dead_fraction, &args.out));
    }
    Ok(())
}

fn text(m: &Measurement, fraction: f64, out: &std::path::Path) -> String {
    let mut s = format!(
        "calibrated: {} frames in {:.1} s ({} missed), {} per sign, reference over {}; median slope noise {:.2e} rad\n",
        m.frames,
        m.seconds,
        m.missed,
        m.frames_per_poke,
        m.reference_frames,
        wtao::design::median_and_max(&m.noise).0
    );
    for (k, name) in MIRRORS.into_iter().enumerate() {
        let snr = &m.snr[k];
        let mut order: Vec<usize> = (0..snr.len()).collect();
        order.sort_by(|&i, &j| snr[i].total_cmp(&snr[j]));
        let weakest: Vec<String> = order
            .iter()
            .take(3)
            .map(|&j| {
                if snr[j].is_finite() {
                    format!("mode {j} (SNR {:.1})", snr[j])
                } else {
                    format!("mode {j} (no noise measured)")
                }
            })
            .collect();
        s += &format!(
            "  {name}: {} patterns at {:e} m, settle {} frame(s); H differs from the design's by \
             {:.2}% (Frobenius); weakest: {}\n",
            m.patterns[k],
            m.amplitude[k],
            m.settle[k],
            100.0 * m.model_difference[k],
            weakest.join(", ")
        );
        if let Some(d) = &m.dead {
            if d[k].is_empty() {
                s += &format!(
                    "  {name}: no dead actuator (none below {:.0}% of the median)\n",
                    100.0 * fraction
                );
            } else {
                let list: Vec<String> = d[k]
                    .iter()
                    .map(|a| format!("{} ({:.0}%)", a.actuator, 100.0 * a.relative_response))
                    .collect();
                s += &format!(
                    "  {name}: {} dead actuator(s), below {:.0}% of the median response: {}\n",
                    d[k].len(),
                    100.0 * fraction,
                    list.join(", ")
                );
            }
        }
    }
    s += &format!("wrote {}\n", out.display());
    s
}
