//! The command line as a user meets it: outputs, JSON fields and every refused input.

mod common;
use common::*;

use std::path::Path;

#[test]
fn stability_json_has_the_contract_fields_for_figure3() {
    let v = json(&wtao(&["stability", "--json"]));
    for part in ["shared", "isolated"] {
        for key in [
            "eigenvalues",
            "spectral_radius",
            "controllable_spectral_radius",
            "response_time_s",
        ] {
            assert!(v[part].get(key).is_some(), "{part}.{key} missing in {v}");
        }
    }
    assert_eq!(v["stable"], true);
    assert_eq!(v["shared"]["eigenvalues"].as_array().unwrap().len(), 4);
    assert!((v["shared"]["spectral_radius"].as_f64().unwrap() - 1.0).abs() < 1e-12);
    assert!(
        (v["shared"]["controllable_spectral_radius"]
            .as_f64()
            .unwrap()
            - 0.82)
            .abs()
            < 1e-9
    );
    // τ_r = −T/ln 0.82 ≈ 5.04 ms; the isolated mode γ − g = 0 is dead-beat.
    assert!(
        (v["shared"]["response_time_s"].as_f64().unwrap() - (-1e-3 / 0.82f64.ln())).abs() < 1e-9
    );
    assert_eq!(v["isolated"]["response_time_s"].as_f64(), Some(0.0));
    assert!(v["shared"]["response_time_all_s"].is_null());
}

#[test]
fn delayed_high_gain_loop_is_reported_unstable() {
    let v = json(&wtao(&[
        "stability",
        "--json",
        "--delay",
        "1",
        "--gamma",
        "0.99",
        "--gain",
        "1.2",
    ]));
    assert_eq!(v["stable"], false);
    assert!(v["isolated"]["response_time_s"].is_null());
    assert_eq!(v["shared"]["eigenvalues"].as_array().unwrap().len(), 5);
    let v = json(&wtao(&[
        "stability",
        "--json",
        "--gamma",
        "0.9",
        "--gamma-woofer",
        "0.995",
        "--gain",
        "0.3",
    ]));
    assert_eq!(v["parameters"]["gamma_woofer"], 0.995);
    assert_eq!(v["stable"], true);
}

#[test]
fn step_response_writes_the_contract_csv_and_the_figure() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("fig3.csv");
    let png = dir.path().join("fig3.png");
    let o = wtao(&[
        "step-response",
        "--csv",
        csv.to_str().unwrap(),
        "--plot",
        png.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("k,t_s,disturbance,noise,c_t,c_w,v,cbar_w,residual")
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 200);
    // Frame 0: nothing applied yet, so the residual is the disturbance d_0 = 1.
    assert_eq!(rows[0][0], 0.0);
    assert_eq!(rows[0][8], rows[0][2]);
    // Default noise 0.07 rms is in the CSV.
    let n_rms = (rows.iter().map(|r| r[3] * r[3]).sum::<f64>() / 200.0).sqrt();
    assert!((n_rms - 0.07).abs() < 0.015, "{n_rms}");
    // With γ = 1, v_k = (1 − α) c_t,k on every row.
    for r in &rows {
        assert!((r[6] - 0.18 * r[4]).abs() < 1e-9);
    }
    let png_bytes = std::fs::read(&png).unwrap();
    assert_eq!(&png_bytes[1..4], b"PNG");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        2,
        "no temporary files left"
    );
}

#[test]
fn transfer_and_map_write_their_csvs() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("tf.csv");
    let o = wtao(&["transfer", "--points", "50", "--csv", csv.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with("freq_hz,rejection_db,woofer_db,tweeter_db\n"));
    assert_eq!(text.lines().count(), 51);
    let last: Vec<f64> = text
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    assert!((last[0] - 500.0).abs() < 1e-9, "ends at Nyquist");
    assert!(String::from_utf8_lossy(&o.stdout).contains("crossover"));

    let map = dir.path().join("map.csv");
    let png = dir.path().join("map.png");
    let o = wtao(&[
        "stability-map",
        "--x",
        "gain:0.1:2.5:5",
        "--y",
        "delay:0:2:3",
        "--gamma",
        "0.99",
        "--csv",
        map.to_str().unwrap(),
        "--plot",
        png.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&map).unwrap();
    assert!(text.starts_with("gain,delay,controllable_spectral_radius,stable\n"));
    assert_eq!(text.lines().count(), 16);
    assert!(text.contains(",true") && text.contains(",false"));
    assert!(png.exists());
}

/// Each refused input: exit 2, one line naming the flag and what is allowed, no output file.
#[test]
fn bad_input_is_refused_with_the_flag_and_range() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("out.csv");
    let c = csv.to_str().unwrap();
    let cases: &[(&[&str], &[&str])] = &[
        (&["stability", "--alpha", "NaN"], &["--alpha", "[0, 1)"]),
        (&["stability", "--alpha", "1"], &["--alpha", "[0, 1)"]),
        (&["stability", "--beta", "-0.1"], &["--beta", "[0, 1)"]),
        (&["stability", "--beta", "1.5"], &["--beta", "[0, 1)"]),
        (&["stability", "--gamma", "1.2"], &["--gamma", "[0, 1]"]),
        (&["stability", "--gain", "-1"], &["--gain", "[0, 4]"]),
        (&["stability", "--rate", "-1000"], &["--rate", "> 0"]),
        (&["stability", "--rate", "0"], &["--rate", "> 0"]),
        (&["stability", "--delay", "65"], &["--delay", "0..=64"]),
        (
            &["stability", "--alpha", "abc"],
            &["--alpha", "not a number"],
        ),
        (
            &["step-response", "--csv", c, "--frames", "0"],
            &["--frames", "from 1 to 1000000"],
        ),
        (
            &["step-response", "--csv", c, "--noise-rms", "-0.1"],
            &["--noise-rms"],
        ),
        (
            &["step-response", "--csv", c, "--sine-hz", "700"],
            &["sine-hz", "Nyquist"],
        ),
        (
            &["step-response", "--csv", c, "--step", "inf"],
            &["--step", "finite"],
        ),
        (&["step-response"], &["--csv"]),
        (
            &["transfer", "--csv", c, "--points", "1"],
            &["--points", "from 2 to 100000"],
        ),
        (
            &[
                "stability-map",
                "--x",
                "gain:0:1:1",
                "--y",
                "alpha:0:0.9:3",
                "--csv",
                c,
            ],
            &["--x N", "from 2 to 2000"],
        ),
        (
            &[
                "stability-map",
                "--x",
                "gain:0:1:4",
                "--y",
                "alpha:0:1:3",
                "--csv",
                c,
            ],
            &["--y alpha", "[0, 1)"],
        ),
        (
            &[
                "stability-map",
                "--x",
                "wind:0:1:4",
                "--y",
                "alpha:0:0.9:3",
                "--csv",
                c,
            ],
            &["--x", "NAME:MIN:MAX:N"],
        ),
        (
            &["step-response", "--csv", "/no/such/dir/out.csv"],
            &["--csv", "does not exist"],
        ),
        (
            &["step-response", "--csv", c, "--plot", "/no/such/dir/p.png"],
            &["--plot", "does not exist"],
        ),
        (
            &["step-response", "--csv", c, "--plot", "fig.jpg"],
            &["--plot", ".png"],
        ),
    ];
    for (args, needles) in cases {
        let o = wtao(args);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(
            err.trim_end().lines().count(),
            1,
            "{args:?}: one line, got {err}"
        );
        for n in *needles {
            assert!(err.contains(n), "{args:?}: {err} lacks {n}");
        }
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(!Path::new(&csv).exists(), "{args:?} left {c}");
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn help_exits_zero() {
    let o = wtao(&["--help"]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("step-response"));
}

#[test]
fn presets_list_and_show() {
    let o = wtao(&["presets"]);
    assert!(o.status.success());
    let out = String::from_utf8_lossy(&o.stdout);
    for name in ["shaneao", "shaneao-8x", "elt-like"] {
        assert!(out.lines().any(|l| l.starts_with(name)), "{out}");
    }
    let o = wtao(&["presets", "--show", "shaneao"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("[tweeter]"));
    let o = wtao(&["presets", "--show", "nope"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("shaneao"), "{}", stderr(&o));
}

#[test]
fn design_writes_the_fits_and_stability_reports_the_full_t() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("design.fits");
    let o = wtao(&[
        "design",
        "--preset",
        "shaneao-8x",
        "--out",
        out.to_str().unwrap(),
        "--plot-modes",
        dir.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    for needle in [
        "valid",
        "fit error",
        "C_wt = [I 0]",
        "condition number",
        "full T",
        "stable",
    ] {
        assert!(text.contains(needle), "{needle} missing in {text}");
    }
    assert!(
        out.exists()
            && dir.path().join("tweeter_modes.png").exists()
            && dir.path().join("woofer_modes.png").exists()
    );
    let v = json(&wtao(&["stability", "--preset", "shaneao-8x", "--json"]));
    for key in [
        "eigenvalues",
        "spectral_radius",
        "controllable_spectral_radius",
        "response_time_s",
    ] {
        assert!(v["full"].get(key).is_some(), "full.{key} missing");
    }
    assert_eq!(v["stable"], true);
    let modes = dir.path().join("modes.fits");
    let o = wtao(&[
        "modes",
        "--basis",
        "natural",
        "--mirror",
        "woofer",
        "--count",
        "10",
        "--grid",
        "32",
        "--out",
        modes.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(modes.exists());
}

#[test]
fn bad_system_descriptions_are_refused_by_key() {
    let dir = tempfile::tempdir().unwrap();
    let shown = wtao(&["presets", "--show", "shaneao"]).stdout;
    let text = String::from_utf8(shown).unwrap();
    let out = dir.path().join("d.fits");
    let cases = [
        (
            text.replacen("diameter_m = 3.048", "diamter_m = 3.048", 1),
            "telescope.diamter_m",
        ),
        (
            text.replacen(
                "subapertures_across = 16",
                "subapertures_across = \"16\"",
                1,
            ),
            "sensor.subapertures_across",
        ),
        (
            text.replacen("obstruction_m = 0.787", "obstruction_m = 4.0", 1),
            "telescope.obstruction_m",
        ),
    ];
    for (toml, key) in cases {
        let cfg = dir.path().join("bad.toml");
        std::fs::write(&cfg, toml).unwrap();
        let o = wtao(&[
            "design",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{key}: {err}");
        assert!(
            err.contains(key) && err.contains("bad.toml"),
            "{key}: {err}"
        );
        assert!(!out.exists());
    }
    let o = wtao(&["design", "--preset", "nope", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("elt-like"), "{}", stderr(&o));
}

#[test]
fn bench_rtc_json_has_the_contract_fields_and_writes_telemetry_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let tlm = dir.path().join("loop.fits");
    let png = dir.path().join("latency.png");
    let v = json(&wtao(&[
        "bench",
        "rtc",
        "--preset",
        "shaneao",
        "--frames",
        "500",
        "--json",
        "--telemetry",
        tlm.to_str().unwrap(),
        "--plot",
        png.to_str().unwrap(),
    ]));
    let num = |k: &str| {
        v[k].as_f64()
            .unwrap_or_else(|| panic!("{k} missing in {v}"))
    };
    let (med, p99, p999, max) = (
        num("median_us"),
        num("p99_us"),
        num("p999_us"),
        num("max_us"),
    );
    assert!(0.0 < med && med <= p99 && p99 <= p999 && p999 <= max, "{v}");
    assert!(num("achieved_gbps") > 0.0 && num("memory_bandwidth_gbps") > 0.0);
    let ratio = num("achieved_gbps") / num("memory_bandwidth_gbps");
    assert!((num("bandwidth_ratio") - ratio).abs() < 1e-9 * ratio);
    assert_eq!(v["frames"], 500);
    assert_eq!(v["threads"], 1);
    assert_eq!(v["precision"], "f32");
    assert_eq!(v["rejected"], 0);
    assert_eq!(
        (v["slopes"].as_u64(), v["tweeter_actuators"].as_u64()),
        (Some(288), Some(1024))
    );
    assert_eq!(
        (v["woofer_actuators"].as_u64(), v["woofer_modes"].as_u64()),
        (Some(52), Some(52))
    );
    // 1128 rows × (288 + 52 → 352 padded) columns of f32.
    assert_eq!(v["matrix_bytes"], 1128 * 352 * 4);
    assert!(v["source"].as_str().unwrap().contains("synthetic"));
    // Every frame, the 50 warm-up frames included, is recorded; none dropped.
    assert_eq!(v["telemetry_written"], 550);
    assert_eq!(v["telemetry_dropped"], 0);
    let mut rows = 0u64;
    let t = wtao::io::telemetry::read_fits(&tlm, |r| {
        assert_eq!(r.frame, rows);
        rows += 1;
    })
    .unwrap();
    assert_eq!((rows, t.dropped), (550, 0), "rows counted in the file");
    assert_eq!(t.layout.slopes, 288);
    let head = std::fs::read(&png).unwrap();
    assert_eq!(&head[1..4], b"PNG");
    assert!(!Path::new(&format!("{}.tmp", png.display())).exists());
}

#[test]
fn bench_rtc_bf16_on_two_threads_and_text_output() {
    let v = json(&wtao(&[
        "bench",
        "rtc",
        "--frames",
        "300",
        "--threads",
        "2",
        "--precision",
        "bf16",
        "--json",
    ]));
    assert_eq!(v["threads"], 2);
    assert_eq!(v["precision"], "bf16");
    assert_eq!(v["matrix_bytes"], 1128 * 352 * 2, "half the bytes of f32");
    assert!(v["telemetry_written"].is_null());
    let o = wtao(&["bench", "rtc", "--frames", "200"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    for needle in [
        "median",
        "p99.9",
        "GB/s",
        "STREAM-like",
        "ratio",
        "synthetic",
    ] {
        assert!(text.contains(needle), "{needle} missing in {text}");
    }
}

#[test]
fn bench_rtc_bad_flags_are_refused_naming_flag_value_and_range() {
    let dir = tempfile::tempdir().unwrap();
    let txt = dir.path().join("t.txt");
    let svg = dir.path().join("h.svg");
    let cases: &[(&[&str], &[&str])] = &[
        (
            &["--precision", "f64"],
            &["--precision", "f64", "f32, f16, i16 or bf16"],
        ),
        (&["--threads", "0"], &["--threads", "0", "1..=64"]),
        (&["--threads", "65"], &["--threads", "65"]),
        (&["--frames", "0"], &["--frames", "0", "[1, 10000000]"]),
        (&["--frames", "many"], &["--frames", "many"]),
        (
            &["--preset", "vlt"],
            &["--preset", "vlt", "shaneao or elt-like"],
        ),
        (
            &["--telemetry", txt.to_str().unwrap()],
            &["--telemetry", "t.txt", ".fits"],
        ),
        (
            &["--telemetry", "/no/such/dir/t.fits"],
            &["--telemetry", "/no/such/dir"],
        ),
        (
            &["--plot", svg.to_str().unwrap()],
            &["--plot", "h.svg", ".png"],
        ),
        (
            &["--design", "/no/such/design.fits"],
            &["--design", "/no/such/design.fits", "no such file"],
        ),
        (
            &["--design", "d.fits", "--preset", "shaneao"],
            &["--design", "--preset"],
        ),
    ];
    for (args, needles) in cases {
        let mut all = vec!["bench", "rtc"];
        all.extend_from_slice(args);
        let o = wtao(&all);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {e}");
        assert_eq!(e.trim().lines().count(), 1, "{args:?}: one line: {e}");
        for n in *needles {
            assert!(e.contains(n), "{args:?}: {n} missing in {e}");
        }
    }
    assert!(!txt.exists() && !svg.exists());
}

#[test]
fn bench_rtc_runs_a_design_file_and_refuses_a_truncated_one() {
    let dir = tempfile::tempdir().unwrap();
    let design = dir.path().join("design.fits");
    let o = wtao(&[
        "design",
        "--preset",
        "shaneao-8x",
        "--out",
        design.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let tlm = dir.path().join("loop.tlm");
    let v = json(&wtao(&[
        "bench",
        "rtc",
        "--design",
        design.to_str().unwrap(),
        "--frames",
        "300",
        "--telemetry",
        tlm.to_str().unwrap(),
        "--json",
    ]));
    assert!(v["source"].as_str().unwrap().contains("design.fits"), "{v}");
    let shapes = wtao::io::fits::image_shapes(&design).unwrap();
    let shape = |n: &str| shapes.iter().find(|(h, _)| h == n).unwrap().1.clone();
    assert_eq!(v["slopes"].as_u64(), Some(shape("RECON")[1] as u64));
    assert_eq!(
        v["tweeter_actuators"].as_u64(),
        Some(shape("A_T")[0] as u64)
    );
    assert_eq!(v["woofer_modes"].as_u64(), Some(shape("M_W")[0] as u64));
    assert_eq!(v["telemetry_written"], 330);
    let mut n = 0;
    wtao::io::telemetry::read_binary(&tlm, |_| n += 1).unwrap();
    assert_eq!(n, 330);
    // Cut the file in the middle: refused at load, naming the HDU that is cut.
    let bytes = std::fs::read(&design).unwrap();
    let cut = dir.path().join("cut.fits");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let o = wtao(&["bench", "rtc", "--design", cut.to_str().unwrap()]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("cut.fits") && e.contains("truncated") && e.contains("HDU "),
        "{e}"
    );
}

fn small_system() -> String {
    format!("{}/tests/data/small.toml", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn simulate_json_has_the_contract_fields_and_writes_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    let cfg = small_system();
    let v = json(&wtao(&[
        "simulate",
        "--config",
        &cfg,
        "--json",
        "--out",
        out.to_str().unwrap(),
        "--aot",
        out.join("run.aot.fits").to_str().unwrap(),
    ]));
    for key in [
        "frames",
        "residual_rms_nm",
        "woofer_stroke_peak_fraction",
        "tweeter_stroke_peak_fraction",
        "tweeter_clipped_fraction",
        "woofer_shared_variance_fraction",
        "frames_per_second",
    ] {
        assert!(v.get(key).is_some(), "{key} missing in {v}");
    }
    assert_eq!(v["frames"], 400);
    assert!(v["strehl"]["wavelength_m"].as_f64().unwrap() > 0.0);
    assert!(v["strehl"]["psf"].as_f64().unwrap() > 0.5, "{v}");
    assert!(v["residual_rms_nm"].as_f64().unwrap() < 0.3 * v["open_loop_rms_nm"].as_f64().unwrap());
    assert!(v["woofer_shared_variance_fraction"].as_f64().unwrap() > 0.9);
    for f in [
        "summary.json",
        "frames.csv",
        "psf.fits",
        "residual.png",
        "stroke.png",
        "shared_psd.png",
        "psf.png",
        "fighting.png",
        "commands.png",
        "telemetry.fits",
        "run.aot.fits",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
    assert_eq!(csv.lines().count(), 401, "a header and one row per frame");
    // No temporary files left behind.
    for e in std::fs::read_dir(&out).unwrap() {
        let name = e.unwrap().file_name().into_string().unwrap();
        assert!(!name.starts_with(".tmp-"), "{name}");
    }
}

#[test]
fn simulate_compares_every_strategy_in_a_table() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_system();
    let o = wtao(&[
        "simulate",
        "--config",
        &cfg,
        "--strategy",
        "all",
        "--frames",
        "300",
        "--threads",
        "2",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    for s in [
        "woofer-tweeter",
        "tweeter-only",
        "naive-split",
        "static-split",
        "open-loop",
    ] {
        assert!(table.contains(s), "{s} missing in {table}");
        assert!(dir.path().join(s).join("summary.json").is_file());
    }
}

#[test]
fn simulate_and_phase_screen_refuse_bad_input_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_system();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let report = dir.path().join("report").to_str().unwrap().to_string();
    for (args, needle) in [
        (vec!["--strategy", "fast"], "--strategy = \"fast\""),
        (vec!["--r0", "-1"], "--r0"),
        (vec!["--frames", "0"], "--frames"),
        (vec!["--gain", "5"], "--gain"),
        (vec!["--out", file.to_str().unwrap()], "--out"),
        (
            vec!["--strategy", "all", "--aot", "a.fits"],
            "--aot = a.fits",
        ),
        (
            vec!["--aot", "/no/such/folder/a.fits", "--out", report.as_str()],
            "--aot",
        ),
    ] {
        let mut a = vec!["simulate", "--config", cfg.as_str()];
        a.extend(args.iter().copied());
        let o = wtao(&a);
        assert_eq!(o.status.code(), Some(2), "{a:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{a:?}: {}", stderr(&o));
        assert_eq!(stderr(&o).trim().lines().count(), 1, "{}", stderr(&o));
    }
    let screen = dir.path().join("screen.fits");
    let o = wtao(&[
        "phase-screen",
        "--size",
        "64",
        "--pixel-scale",
        "0.02",
        "--r0",
        "0.1",
        "--out",
        screen.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(screen.is_file());
    let o = wtao(&[
        "phase-screen",
        "--size",
        "64",
        "--pixel-scale",
        "0",
        "--r0",
        "0.1",
        "--out",
        screen.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--pixel-scale"), "{}", stderr(&o));
}

/// A reader that stops early (`| head`) ends the command quietly, as for other Unix tools.
#[test]
fn a_closed_output_pipe_ends_the_command_without_a_panic() {
    use std::io::{BufRead, BufReader};
    use std::os::unix::process::ExitStatusExt;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_wtao"))
        .args(["transfer", "--points", "100000", "--csv", "/dev/stdout"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    assert!(first.starts_with("freq_hz"), "{first}");
    // The reader is gone: the rest of the 100 000 rows meet a closed pipe.
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(
        out.status.signal(),
        Some(13),
        "SIGPIPE: {:?} {err}",
        out.status
    );
}

#[test]
fn stability_says_which_method_ran_and_krylov_agrees_with_dense() {
    let dense = json(&wtao(&[
        "stability",
        "--preset",
        "shaneao-8x",
        "--delay",
        "1",
        "--json",
    ]));
    assert_eq!(dense["method"], "dense");
    assert!(dense.get("krylov").is_none());
    let k = json(&wtao(&[
        "stability",
        "--preset",
        "shaneao-8x",
        "--delay",
        "1",
        "--method",
        "krylov",
        "--json",
    ]));
    assert_eq!(k["method"], "krylov");
    assert!(k.get("full").is_none());
    assert_eq!(k["full_states"], dense["full_states"]);
    for key in [
        "subspace_dim",
        "block",
        "matvecs",
        "exhausted",
        "max_ritz_residual",
        "eigenvalues",
    ] {
        assert!(
            k["krylov"].get(key).is_some(),
            "krylov.{key} missing in {k}"
        );
    }
    let (rd, rk) = (
        dense["full"]["controllable_spectral_radius"]
            .as_f64()
            .unwrap(),
        k["krylov"]["controllable_spectral_radius"]
            .as_f64()
            .unwrap(),
    );
    assert!((rd - rk).abs() < 1e-6 * rd, "{rd} vs {rk}");
    assert_eq!(k["stable"], dense["stable"]);
    let text = String::from_utf8_lossy(
        &wtao(&["stability", "--preset", "shaneao-8x", "--method", "krylov"]).stdout,
    )
    .to_string();
    assert!(
        text.contains("krylov") && text.contains("Ritz residual"),
        "{text}"
    );
}
