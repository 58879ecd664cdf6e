//! One function per subcommand: validate everything, compute with the library, then print and write.

use std::path::Path;

use wtao::control::krylov::{ClosedLoop, KrylovOptions, SpectrumMethod};
use wtao::control::response::{self, Disturbance, Frame};
use wtao::control::stability::{
    LoopParams, ModalStability, Spectrum, is_stable_radius, response_time,
};
use wtao::control::stability_map::{Axis, StabilityMap};
use wtao::io::output::{check_writable, write_atomic};
use wtao::io::same_file::check_distinct;

use wtao::config::SystemConfig;
use wtao::config::presets;
use wtao::control::config::LoopOverrides;
use wtao::design::{Design, Which, mirror_basis, write_modes};
use wtao::modes::Basis;

use crate::{BasisArg, Command, Failure, MethodArg, MirrorArg, SystemArgs, plot};

pub fn run(command: Command) -> Result<(), Failure> {
    match command {
        Command::Presets { show } => {
            print!("{}", crate::presets_cmd::run(show.as_deref())?);
            Ok(())
        }
        Command::Stability {
            params,
            system,
            json,
            method,
            krylov_dim,
        } => {
            if system.config.is_some() || system.preset.is_some() {
                let method = match method {
                    MethodArg::Dense => SpectrumMethod::Dense,
                    MethodArg::Krylov => SpectrumMethod::Krylov,
                    MethodArg::Auto => SpectrumMethod::Auto,
                };
                let mut opts = KrylovOptions::default();
                if let Some(m) = krylov_dim {
                    opts.max_dim = m;
                }
                design_stability(&system, &params.overrides(), json, method, &opts)
            } else if method != MethodArg::Auto || krylov_dim.is_some() {
                Err(Failure::Usage(
                    "--method and --krylov-dim need --config or --preset: without a system the \
                     loop is the modal form's few states, always analysed densely"
                        .into(),
                ))
            } else {
                stability(&params.params(), json)
            }
        }
        Command::Design {
            system,
            out,
            plot_modes,
        } => design(&system, &out, plot_modes.as_deref()),
        Command::Modes {
            basis,
            mirror,
            count,
            grid,
            system,
            out,
        } => modes(basis, mirror, count, grid, &system, &out),
        Command::Simulate(args) => crate::simulate_cmd::simulate(&args),
        Command::Run(args) => crate::live_cmd::run(&args),
        Command::Ctl(args) => crate::live_cmd::ctl(&args),
        Command::Calibrate(args) => crate::calibrate_cmd::calibrate(&args),
        Command::Identify(args) => crate::identify_cmd::identify(&args),
        Command::Display(args) => crate::display_cmd::display(&args),
        Command::PhaseScreen(args) => crate::simulate_cmd::phase_screen(&args),
        Command::StepResponse {
            params,
            frames,
            step,
            sine_amp,
            sine_hz,
            noise_rms,
            seed,
            csv,
            plot,
        } => {
            let disturbance = Disturbance {
                step,
                sine_amp,
                sine_hz,
            };
            step_response(
                &params.params(),
                disturbance,
                frames,
                noise_rms,
                seed,
                &csv,
                plot.as_deref(),
            )
        }
        Command::Transfer {
            params,
            points,
            csv,
            plot,
        } => transfer(&params.params(), points, &csv, plot.as_deref()),
        Command::StabilityMap {
            x,
            y,
            params,
            csv,
            plot,
        } => stability_map(&params.params(), &x, &y, &csv, plot.as_deref()),
    }
}

/// Checks every output path before any work, so a bad path costs nothing.
fn check_outputs(csv: &Path, plot_path: Option<&Path>) -> Result<(), Failure> {
    check_distinct(&[], &[("--csv", Some(csv)), ("--plot", plot_path)])?;
    check_writable(csv, "--csv")?;
    if let Some(p) = plot_path {
        check_writable(p, "--plot")?;
        if p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.eq_ignore_ascii_case("png"))
            != Some(true)
        {
            return Err(Failure::Usage(format!(
                "--plot = {} is not allowed: must be a .png file",
                p.display()
            )));
        }
    }
    Ok(())
}

fn print_spectrum(title: &str, s: &Spectrum, period_s: f64) {
    println!("{title}");
    println!("  {:>24}  {:>9}  controllable", "eigenvalue λ", "|λ|");
    for e in &s.eigenvalues {
        let v = e.value;
        let sign = if v.im < 0.0 { '-' } else { '+' };
        println!(
            "  {:>11.6} {sign} {:>9.6}i  {:>9.6}  {}",
            v.re,
            v.im.abs(),
            v.norm(),
            if e.controllable { "yes" } else { "no" }
        );
    }
    let ms = |r: f64| {
        response_time(r, period_s).map_or("none (|λ| >= 1)".to_string(), |t| {
            format!("{:.3} ms", t * 1e3)
        })
    };
    println!(
        "  spectral radius {:.6} over all modes (response time {}), {:.6} over the controllable ones (response time {})",
        s.spectral_radius(),
        ms(s.spectral_radius()),
        s.controllable_spectral_radius(),
        ms(s.controllable_spectral_radius())
    );
}

fn stability(p: &LoopParams, as_json: bool) -> Result<(), Failure> {
    let modal = ModalStability::new(p)?;
    let (shared, isolated, stable) = (&modal.shared, &modal.isolated, modal.stable());
    let period = p.period_s();
    if as_json {
        println!("{}", modal.report().to_json());
        return Ok(());
    }
    println!("wtao stability: {}", p);
    let delay_note = if p.delay > 0 {
        format!(" + {} delay state(s)", p.delay)
    } else {
        String::new()
    };
    print_spectrum(
        &format!("shared mode, state [c_t∈w, c_w, v, c̄_w]{delay_note}:"),
        shared,
        period,
    );
    print_spectrum(
        &format!("isolated tweeter mode, state [c_t∉w]{delay_note}:"),
        isolated,
        period,
    );
    let unc: Vec<String> = shared
        .uncontrollable()
        .map(|v| format!("{:.6}", v.re))
        .collect();
    if !unc.is_empty() {
        println!(
            "  uncontrollable shared-mode eigenvalue(s) {}: their left eigenvectors are orthogonal to the input [g, g, (1−α)g, 0], so no disturbance or noise excites them (the woofer-tweeter fighting mode sits at λ = γ).",
            unc.join(", ")
        );
    }
    println!(
        "stable: {}",
        if stable {
            "yes, every controllable eigenvalue is inside the unit circle"
        } else {
            "NO, a controllable eigenvalue is on or outside the unit circle"
        }
    );
    Ok(())
}

fn step_response(
    p: &LoopParams,
    disturbance: Disturbance,
    frames: usize,
    noise_rms: f64,
    seed: u64,
    csv: &Path,
    plot_path: Option<&Path>,
) -> Result<(), Failure> {
    check_outputs(csv, plot_path)?;
    let noisy = response::shared_mode_time_response(p, disturbance, frames, noise_rms, seed)?;
    let clean = response::shared_mode_time_response(p, disturbance, frames, 0.0, seed)?;
    write_atomic(csv, |w| {
        writeln!(w, "k,t_s,disturbance,noise,c_t,c_w,v,cbar_w,residual")?;
        for f in &noisy {
            writeln!(
                w,
                "{},{},{},{},{},{},{},{},{}",
                f.k, f.t_s, f.disturbance, f.noise, f.c_t, f.c_w, f.v, f.cbar_w, f.residual
            )?;
        }
        Ok(())
    })?;
    println!("wtao step-response: {}", p);
    println!(
        "disturbance: step {} + {} sin(2π·{} Hz·t); {} frames; noise {} rms (seed {})",
        disturbance.step, disturbance.sine_amp, disturbance.sine_hz, frames, noise_rms, seed
    );
    let summary = |name: &str, run: &[Frame]| {
        let last = run[run.len() - 1];
        let tail = &run[run.len() / 2..];
        let rms =
            (tail.iter().map(|f| f.residual * f.residual).sum::<f64>() / tail.len() as f64).sqrt();
        println!(
            "  {name}: final state [c_t, c_w, v, c̄_w] = [{:.4}, {:.4}, {:.4}, {:.4}], residual rms over the second half {:.4}",
            last.c_t, last.c_w, last.v, last.cbar_w, rms
        );
    };
    summary("noise-free", &clean);
    summary("noisy     ", &noisy);
    println!("wrote {}", csv.display());
    if let Some(path) = plot_path {
        plot::figure3(path, p, disturbance, noise_rms, &clean, &noisy)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn transfer(
    p: &LoopParams,
    points: usize,
    csv: &Path,
    plot_path: Option<&Path>,
) -> Result<(), Failure> {
    check_outputs(csv, plot_path)?;
    // The responses of an unstable loop are a formula's, not the loop's: say so.
    let modal = ModalStability::new(p)?;
    let radius = modal.controllable_spectral_radius();
    let stable = modal.stable();
    if !stable {
        eprintln!(
            "warning: this loop is unstable (controllable spectral radius {radius:.4} ≥ 1, see \
             `wtao stability`): it never reaches the steady state these responses describe"
        );
    }
    let freqs = response::log_frequencies(p.rate_hz, points)?;
    let fr = response::shared_mode_frequency_response(p, &freqs)?;
    write_atomic(csv, |w| {
        writeln!(w, "freq_hz,rejection_db,woofer_db,tweeter_db")?;
        for pt in &fr {
            writeln!(
                w,
                "{},{},{},{}",
                pt.freq_hz,
                response::db(pt.rejection),
                response::db(pt.woofer),
                response::db(pt.tweeter)
            )?;
        }
        Ok(())
    })?;
    let crossover = response::crossover_hz(&fr);
    let bandwidth = response::rejection_bandwidth_hz(&fr);
    let hz = |x: Option<f64>| x.map_or("none".to_string(), |f| format!("{f:.2} Hz"));
    println!("wtao transfer: {}", p);
    println!(
        "  woofer-tweeter crossover (|c̄_w/d| = |c_t/d|): {}",
        hz(crossover)
    );
    if stable {
        println!("  rejection bandwidth (|e/d| = −3 dB): {}", hz(bandwidth));
    } else {
        println!("  rejection bandwidth: none, the loop is unstable (radius {radius:.4})");
    }
    let peak = fr
        .iter()
        .map(|pt| response::db(pt.rejection))
        .fold(f64::NEG_INFINITY, f64::max);
    println!("  peak of |e/d|: {peak:.2} dB");
    println!("wrote {}", csv.display());
    if let Some(path) = plot_path {
        plot::transfer(path, p, &fr, crossover)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn stability_map(
    base: &LoopParams,
    x: &str,
    y: &str,
    csv: &Path,
    plot_path: Option<&Path>,
) -> Result<(), Failure> {
    let x = Axis::parse("--x", x)?;
    let y = Axis::parse("--y", y)?;
    check_outputs(csv, plot_path)?;
    let map = StabilityMap::compute(base, x, y)?;
    write_atomic(csv, |w| {
        writeln!(
            w,
            "{},{},controllable_spectral_radius,stable",
            x.param.name(),
            y.param.name()
        )?;
        for iy in 0..y.n {
            for ix in 0..x.n {
                let r = map.at(ix, iy);
                writeln!(
                    w,
                    "{},{},{},{}",
                    x.value(ix),
                    y.value(iy),
                    r,
                    is_stable_radius(r)
                )?;
            }
        }
        Ok(())
    })?;
    let stable = map.radius.iter().filter(|&&r| is_stable_radius(r)).count();
    println!(
        "wtao stability-map: {} × {} around {}",
        x.param.name(),
        y.param.name(),
        base
    );
    println!(
        "  {} of {} grid points stable (controllable spectral radius < 1)",
        stable,
        map.radius.len()
    );
    println!("wrote {}", csv.display());
    if let Some(path) = plot_path {
        plot::stability_map(path, base, &map)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// The system named by `--config` or `--preset` (default: the `shaneao` preset), with its label.
pub(crate) fn load_system(system: &SystemArgs) -> Result<(SystemConfig, String), Failure> {
    match (&system.config, &system.preset) {
        (Some(path), _) => Ok((SystemConfig::load(path)?, path.display().to_string())),
        (None, Some(name)) => Ok((presets::get(name)?, format!("preset {name}"))),
        (None, None) => Ok((presets::get("shaneao")?, "preset shaneao".into())),
    }
}

fn design(system: &SystemArgs, out: &Path, plot_modes: Option<&Path>) -> Result<(), Failure> {
    let plots = plot_modes.map(|d| ["tweeter", "woofer"].map(|m| d.join(format!("{m}_modes.png"))));
    let [t, w] = plots
        .as_ref()
        .map(|[t, w]| [Some(t.as_path()), Some(w.as_path())])
        .unwrap_or_default();
    check_distinct(
        &[("--config", system.config.as_deref())],
        &[
            ("--out", Some(out)),
            ("--plot-modes", t),
            ("--plot-modes", w),
        ],
    )?;
    check_writable(out, "--out")?;
    if let Some(dir) = plot_modes
        && !dir.is_dir()
    {
        return Err(Failure::Usage(format!(
            "--plot-modes = {} is not allowed: the folder does not exist",
            dir.display()
        )));
    }
    let (cfg, label) = load_system(system)?;
    let d = Design::build(&cfg)?;
    let closed_loop = d.closed_loop(SpectrumMethod::Auto, &KrylovOptions::default())?;
    let s = d.summary(Some(&closed_loop));
    println!("wtao design: {label} ({})", s.description);
    println!(
        "  pupil: {0}×{0} points over {1} m, obstruction {2} m, {3} illuminated",
        s.pupil_grid, s.diameter_m, s.obstruction_m, s.pupil_points
    );
    println!(
        "  sensor: {0}×{0} subapertures, {1} valid (illuminated fraction ≥ {2}), {3} slopes",
        s.subapertures_across, s.valid_subapertures, s.valid_fraction, s.slopes
    );
    let (t, w) = (&s.tweeter, &s.woofer);
    println!(
        "  tweeter: {} actuators ({} reach the pupil), {} modes; woofer: {} actuators ({} reach the pupil), {} modes",
        t.actuators,
        t.illuminated_actuators,
        t.modes,
        w.actuators,
        w.illuminated_actuators,
        w.modes
    );
    if s.petals_excluded > 0 {
        println!(
            "  petals: the tweeter's own modes leave out the pistons of the {} segments between the spider vanes (modes.exclude_petals)",
            s.petals_excluded
        );
    }
    let [med, max] = s.woofer_fit_error;
    println!(
        "  woofer modes fitted by the tweeter: relative RMS fit error median {med:.4}, max {max:.4} ({:.1} / {:.1} nm RMS on a 1 µm RMS mode)",
        med * 1e3,
        max * 1e3
    );
    let [med, max] = s.woofer_sensed_error;
    println!(
        "  woofer modes as the sensor sees them through H_t† (against their tweeter fit): relative error median {med:.3}, max {max:.3} (mode {})",
        s.woofer_sensed_worst_mode
    );
    for w in &s.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(e) = s.c_wt_identity_error {
        println!("  Gram–Schmidt: C_wt = [I 0] to {e:.1e}");
    }
    println!(
        "  overlap identity M_t C_wtᵀ M_w C_wt c_t = c_t on the woofer space, as built: error {:.2e}",
        s.overlap_error
    );
    println!(
        "  H_t: condition number {:.1}; H_w: {:.1}; reconstructor {}: system condition {:.1}, noise propagation trace(H†H†ᵀ) = {:.4e} (m RMS per rad)²",
        s.condition_h_t, s.condition_h_w, s.reconstructor, s.condition_system, s.noise_propagation
    );
    let p = &d.params;
    if let Some(c) = &s.closed_loop {
        let how = match (c.krylov_dim, c.max_ritz_residual, c.spectral_radius) {
            (Some(m), Some(r), _) => format!(
                "controllable spectral radius {:.6} by Krylov (subspace {m}, largest Ritz residual {r:.1e})",
                c.controllable_spectral_radius
            ),
            (_, _, radius) => format!(
                "spectral radius {:.6}, controllable {:.6}",
                radius.unwrap_or(f64::NAN),
                c.controllable_spectral_radius
            ),
        };
        println!(
            "  closed loop ({}): full T of {} states: {how} → {}",
            p,
            c.states,
            if c.stable { "stable" } else { "NOT STABLE" }
        );
    }
    let skipped = d.write_fits(out)?;
    println!(
        "  built in {:.2} s ({}); wrote {}",
        s.build_seconds,
        s.stage_seconds
            .iter()
            .map(|(name, s)| format!("{name} {s:.2}"))
            .collect::<Vec<_>>()
            .join(", "),
        out.display()
    );
    for s in skipped {
        println!("  note: {s}");
    }
    if let Some(dir) = plot_modes {
        for (name, basis) in [("tweeter", &d.tweeter_modes), ("woofer", &d.woofer_modes)] {
            let path = dir.join(format!("{name}_modes.png"));
            plot::mode_maps(
                &path,
                &format!("{name}: first modes ({label})"),
                &d.pupil,
                basis,
                16,
            )?;
            println!("  wrote {}", path.display());
        }
    }
    Ok(())
}

fn design_stability(
    system: &SystemArgs,
    flags: &LoopOverrides,
    as_json: bool,
    method: SpectrumMethod,
    opts: &KrylovOptions,
) -> Result<(), Failure> {
    opts.validate()?;
    let (mut cfg, label) = load_system(system)?;
    // The loop flags given replace the system's [control] values.
    cfg.control.apply(flags);
    cfg.validate("the command line")?;
    let d = Design::build(&cfg)?;
    let started = std::time::Instant::now();
    let full = d.closed_loop(method, opts)?;
    let analysis_s = started.elapsed().as_secs_f64();
    if as_json {
        println!("{}", d.stability_report_of(&label, &full)?.to_json());
        return Ok(());
    }
    let p = &d.params;
    let period = p.period_s();
    let modal = ModalStability::new(p)?;
    println!("wtao stability: {label}: {}", p);
    let modal = modal.controllable_spectral_radius();
    let ms =
        |r: f64| response_time(r, period).map_or("none".into(), |t| format!("{:.3} ms", t * 1e3));
    let states = d.full_states()?;
    match &full {
        ClosedLoop::Dense(s) => {
            println!(
                "  full closed-loop T over [a_t, a_w, v, ā_w] ({states} states, dense): spectral radius {:.6}, controllable {:.6} (response time {})",
                s.spectral_radius(),
                s.controllable_spectral_radius(),
                ms(s.controllable_spectral_radius())
            );
        }
        ClosedLoop::Krylov(k) => {
            println!(
                "  full closed-loop T over [a_t, a_w, v, ā_w] ({states} states, krylov on the {}-state modal T): controllable spectral radius {:.6} (response time {})",
                k.states,
                k.controllable_spectral_radius(),
                ms(k.controllable_spectral_radius())
            );
            println!(
                "  krylov: subspace {} ({} start columns, {} products with T, {}), largest Ritz residual {:.2e} over the top {} eigenvalues:",
                k.dim,
                k.block,
                k.matvecs,
                if k.exhausted {
                    "exhausted: the whole reachable subspace"
                } else {
                    "converged"
                },
                k.max_residual(),
                k.eigenvalues.len()
            );
            for (v, r) in k.eigenvalues.iter().zip(&k.residuals) {
                let sign = if v.im < 0.0 { '-' } else { '+' };
                println!(
                    "    {:>11.6} {sign} {:>9.6}i  |λ| {:>9.6}  residual {r:.1e}",
                    v.re,
                    v.im.abs(),
                    v.norm()
                );
            }
        }
    }
    println!("  modal form (shared and isolated modes): controllable spectral radius {modal:.6}");
    if let ClosedLoop::Dense(s) = &full {
        println!(
            "  {} uncontrollable eigenvalues (actuator null spaces, the fighting modes)",
            s.uncontrollable().count()
        );
    }
    println!(
        "  design built in {:.1} s, full T analysed in {analysis_s:.1} s",
        d.report.build_seconds
    );
    println!("stable: {}", if full.stable() { "yes" } else { "NO" });
    Ok(())
}

fn modes(
    basis: BasisArg,
    mirror: MirrorArg,
    count: Option<usize>,
    grid: Option<u32>,
    system: &SystemArgs,
    out: &Path,
) -> Result<(), Failure> {
    check_distinct(
        &[("--config", system.config.as_deref())],
        &[("--out", Some(out))],
    )?;
    check_writable(out, "--out")?;
    let (mut cfg, label) = load_system(system)?;
    if let Some(g) = grid {
        cfg.pupil.grid = g as usize;
        cfg.validate("--grid")?;
    }
    let basis = match basis {
        BasisArg::Natural => Basis::Natural,
        BasisArg::Zernike => Basis::Zernike,
        BasisArg::Kl => Basis::Kl,
    };
    let which = match mirror {
        MirrorArg::Tweeter => Which::Tweeter,
        MirrorArg::Woofer => Which::Woofer,
    };
    let (pupil, b) = mirror_basis(&cfg, which, basis, count)?;
    let n = pupil.grid_size();
    write_modes(out, &pupil, &b)?;
    println!(
        "wtao modes: {} {:?} modes of the {:?} of {label} on a {n}×{n} grid; wrote {}",
        b.n_modes(),
        basis,
        which,
        out.display()
    );
    Ok(())
}
