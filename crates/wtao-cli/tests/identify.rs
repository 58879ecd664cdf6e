//! `wtao identify` end to end: `wtao simulate` telemetry of a known plant, identified, tuned and
//! run again; noisy telemetry; the tuned design file; bad input.

mod common;
use common::*;

use std::path::{Path, PathBuf};

/// The small test system with `edits` applied: (line start to replace, new line).
fn system(dir: &Path, name: &str, edits: &[(&str, &str)]) -> PathBuf {
    let base = std::fs::read_to_string(format!(
        "{}/tests/data/small.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let text: String = base
        .lines()
        .map(|l| {
            edits
                .iter()
                .find(|(from, _)| l.starts_with(from))
                .map_or(l.to_string(), |(_, to)| to.to_string())
        })
        .collect::<Vec<_>>()
        .join("\n");
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// `wtao simulate` of `cfg` for 2000 frames at `gain` (None: the TOML's) into `out`; its residual.
fn simulate(cfg: &Path, out: &Path, gain: Option<f64>) -> f64 {
    let g = gain.map(|g| g.to_string());
    let mut args = vec![
        "simulate",
        "--config",
        cfg.to_str().unwrap(),
        "--frames",
        "2000",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ];
    if let Some(g) = &g {
        args.extend(["--gain", g]);
    }
    json(&wtao(&args))["residual_rms_nm"].as_f64().unwrap()
}

fn identify(telemetry: &Path, cfg: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "identify",
        telemetry.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--json",
    ];
    args.extend(extra);
    json(&wtao(&args))
}

#[test]
fn identify_recovers_tau_and_delay_and_its_gains_lower_the_residual() {
    let dir = tempfile::tempdir().unwrap();
    for (tau_s, delay) in [(0.005, 0u64), (0.002, 1)] {
        let cfg = system(
            dir.path(),
            &format!("tau{tau_s}-d{delay}.toml"),
            &[
                ("time_constant_s", &format!("time_constant_s = {tau_s}")),
                (
                    "rate_hz",
                    &format!("rate_hz = 1000.0\ndelay_frames = {delay}"),
                ),
            ],
        );
        let run = dir.path().join(format!("run-{delay}"));
        let before = simulate(&cfg, &run, None);
        let plots = dir.path().join(format!("plots-{delay}"));
        std::fs::create_dir(&plots).unwrap();
        let v = identify(
            &run.join("telemetry.fits"),
            &cfg,
            &["--plots", plots.to_str().unwrap()],
        );
        let p = &v["plant"];
        let tau = p["tau_s"].as_f64().unwrap();
        let d = p["delay_frames"].as_f64().unwrap();
        assert!(
            (tau - tau_s).abs() < 0.05 * tau_s,
            "τ {tau} for {tau_s}: {p}"
        );
        let want = 1.0 + delay as f64;
        assert!((d - want).abs() < 0.05 * want, "D {d} for {want}: {p}");
        assert_eq!(p["extra_delay_frames"], delay);
        assert_eq!(p["method"], "transient");
        assert!(p["tau_sigma_s"].as_f64().unwrap() > 0.0);
        // Measured crossover near the design's, and the model predicts what the sensor saw.
        let (xm, xd) = (
            v["crossover_measured_hz"].as_f64().unwrap(),
            v["crossover_design_hz"].as_f64().unwrap(),
        );
        assert!((xm - xd).abs() < 0.15 * xd, "crossover {xm} vs {xd}");
        let g = &v["gains"];
        let (m, pr) = (
            g["sensor_residual_measured_nm"].as_f64().unwrap(),
            g["sensor_residual_predicted_nm"].as_f64().unwrap(),
        );
        assert!(
            (m - pr).abs() < 0.1 * m,
            "sensor residual {m} vs model {pr}"
        );
        assert!(
            g["residual_suggested_nm"].as_f64().unwrap()
                < g["residual_current_nm"].as_f64().unwrap()
        );
        for f in ["transfer.png", "pol_psd.png", "gains.png", "plant.png"] {
            let bytes = std::fs::read(plots.join(f)).unwrap();
            assert_eq!(&bytes[1..4], b"PNG", "{f}");
        }
        // Running again with the suggested gain lowers the residual wavefront.
        let suggested = g["suggested"][0].as_f64().unwrap();
        let after = simulate(
            &cfg,
            &dir.path().join(format!("again-{delay}")),
            Some(suggested),
        );
        assert!(
            after < before,
            "τ {tau_s}, d {delay}: {before} nm at the TOML's gain, {after} nm at {suggested}"
        );
    }
}

#[test]
fn noisy_faint_star_telemetry_gets_lower_gains() {
    let dir = tempfile::tempdir().unwrap();
    let mut suggested = vec![];
    for (name, noise) in [("bright", 0.0), ("faint", 1e-6)] {
        let cfg = system(
            dir.path(),
            &format!("{name}.toml"),
            &[(
                "subapertures_across",
                &format!("subapertures_across = 8\nslope_noise_rad = {noise:e}"),
            )],
        );
        let run = dir.path().join(name);
        simulate(&cfg, &run, None);
        let v = identify(&run.join("telemetry.fits"), &cfg, &[]);
        let noise_var: f64 = v["modes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m["noise_variance"].as_f64().unwrap())
            .sum();
        suggested.push((v["gains"]["suggested"][0].as_f64().unwrap(), noise_var));
    }
    let (bright, faint) = (suggested[0], suggested[1]);
    assert!(faint.1 > 10.0 * bright.1, "noise {faint:?} vs {bright:?}");
    assert!(
        faint.0 < bright.0,
        "gains: faint {faint:?}, bright {bright:?}"
    );
    assert!(
        faint.0 < 0.4,
        "the faint star's gain is below the TOML's 0.4: {faint:?}"
    );
}

#[test]
fn apply_writes_the_tuned_design_and_refuses_an_unstable_one() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = system(dir.path(), "small.toml", &[]);
    let run = dir.path().join("run");
    simulate(&cfg, &run, None);
    let design = dir.path().join("small.fits");
    let o = wtao(&[
        "design",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        design.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let tuned = dir.path().join("tuned.fits");
    let tel = run.join("telemetry.fits");
    let v = json(&wtao(&[
        "identify",
        tel.to_str().unwrap(),
        "--design",
        design.to_str().unwrap(),
        "--apply",
        design.to_str().unwrap(),
        "--out",
        tuned.to_str().unwrap(),
        "--json",
    ]));
    let g = v["gains"]["suggested"][0].as_f64().unwrap();
    // Telemetry that does not start at rest is flagged: the steady-state priors only.
    let mid = json(&wtao(&[
        "identify",
        tel.to_str().unwrap(),
        "--design",
        design.to_str().unwrap(),
        "--skip",
        "200",
        "--json",
    ]));
    assert_eq!(mid["plant"]["method"], "steady-state");
    assert!(mid["first_frame"].as_u64().unwrap() >= 200);
    let read = wtao::rtc::RtDesign::read(&tuned).unwrap();
    assert!((read.gains.gain_tweeter - g).abs() < 1e-12);
    assert!((read.gains.gain_woofer - g).abs() < 1e-12);
    let before = wtao::rtc::RtDesign::read(&design).unwrap();
    assert_eq!(read.matrices.recon, before.matrices.recon);
    // The per-mode optima are applied: the law of the tuned file runs them.
    let modal = read.modal_gains.as_ref().expect("per-mode gains applied");
    assert_eq!(
        modal.tweeter.len(),
        read.matrices.dims().unwrap().tweeter_modes
    );
    for m in v["modes"].as_array().unwrap() {
        let i = m["index"].as_u64().unwrap() as usize;
        // (JSON's text round trip is within an ulp.)
        let want = m["optimal_gain"].as_f64().unwrap();
        assert!((modal.tweeter[i] - want).abs() < 1e-12, "mode {i}");
    }
    // simulate runs them and says so.
    let (t, c) = (tuned.to_str().unwrap(), cfg.to_str().unwrap());
    let out = dir.path().join("modal");
    let per_mode = [
        "simulate",
        "--config",
        c,
        "--frames",
        "300",
        "--out",
        out.to_str().unwrap(),
    ];
    let o = wtao(&[&per_mode[..], &["--modal-gains", t]].concat());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && text.contains("per-mode gains"),
        "{text}"
    );
    // A file without them, and one for another system's modes: refused by name, exit 2.
    let other = system(
        dir.path(),
        "other.toml",
        &[("subapertures_across", "subapertures_across = 6")],
    );
    let no_gains = [&per_mode[..], &["--modal-gains", design.to_str().unwrap()]].concat();
    let other_modes = [
        "simulate",
        "--config",
        other.to_str().unwrap(),
        "--modal-gains",
        t,
    ];
    for (args, needle) in [
        (&no_gains[..], "modal-gains"),
        (&other_modes[..], "control.modal_gains"),
    ] {
        let o = wtao(args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {e}");
        assert!(
            e.contains(needle) && !e.contains("panicked"),
            "{args:?}: {e}"
        );
    }
    // The same gain on a design with four extra frames of delay is unstable: refused, exit 2,
    // nothing written.
    let slow = system(
        dir.path(),
        "slow.toml",
        &[("rate_hz", "rate_hz = 1000.0\ndelay_frames = 4")],
    );
    let slow_fits = dir.path().join("slow.fits");
    assert!(
        wtao(&[
            "design",
            "--config",
            slow.to_str().unwrap(),
            "--out",
            slow_fits.to_str().unwrap()
        ])
        .status
        .success()
    );
    let refused = dir.path().join("refused.fits");
    let o = wtao(&[
        "identify",
        tel.to_str().unwrap(),
        "--design",
        design.to_str().unwrap(),
        "--apply",
        slow_fits.to_str().unwrap(),
        "--out",
        refused.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("--apply") && e.contains("stability"), "{e}");
    assert!(!refused.exists());
}

#[test]
fn bad_input_is_refused_by_name_with_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = system(dir.path(), "small.toml", &[]);
    let other = system(
        dir.path(),
        "other.toml",
        &[("subapertures_across", "subapertures_across = 6")],
    );
    let run = dir.path().join("run");
    simulate(&cfg, &run, None);
    let tel = run.join("telemetry.fits");
    let (t, c, o) = (
        tel.to_str().unwrap(),
        cfg.to_str().unwrap(),
        other.to_str().unwrap(),
    );
    let missing = dir.path().join("missing.fits");
    for (args, needle) in [
        (
            vec!["identify", missing.to_str().unwrap(), "--config", c],
            "TELEMETRY",
        ),
        (vec!["identify", t, "--config", o], "against the design"),
        (
            vec!["identify", t, "--config", c, "--plots", "/nonexistent/dir"],
            "--plots",
        ),
        (
            vec!["identify", t, "--config", c, "--out", "x.fits"],
            "--apply",
        ),
        (
            vec!["identify", t, "--config", c, "--max-delay", "99"],
            "--max-delay",
        ),
        (vec!["identify", c, "--config", c], "TELEMETRY"),
    ] {
        let out = wtao(&args);
        let e = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {e}");
        assert!(e.contains(needle), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{e}");
    }
}
