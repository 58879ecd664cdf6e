//! What wtao refuses, one test per class of issue 12 (README "What wtao refuses"): outputs that
//! must be written through or refused up front, report folders replaced whole, flags that must
//! not be ignored, bounded counts, inputs that would give non-finite numbers, and errors that
//! name the right thing with the right exit code (2: the input is wrong; 1: the run failed).

mod common;
use common::*;

use std::os::unix::fs::FileTypeExt;
use std::path::Path;
use std::process::Output;

/// Exit 2, one `error:` line naming each of `names`, no panic.
fn assert_refused(o: &Output, names: &[&str]) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(err.matches("error:").count(), 1, "{err}");
    for n in names {
        assert!(err.contains(n), "{n} not named: {err}");
    }
}

fn small() -> String {
    format!("{}/tests/data/small.toml", env!("CARGO_MANIFEST_DIR"))
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

const STEP: [&str; 3] = ["step-response", "--frames", "20"];

#[test]
fn outputs_are_written_through_links_and_devices_or_refused_up_front() {
    let dir = tempfile::tempdir().unwrap();
    let (real, link) = (dir.path().join("real.csv"), dir.path().join("link.csv"));
    std::os::unix::fs::symlink("real.csv", &link).unwrap();
    let o = wtao(&[&STEP[..], &["--csv", p(&link)]].concat());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    assert!(std::fs::read_to_string(&real).unwrap().starts_with("k,"));
    // A link to a device is written through; the device stays one.
    let null = dir.path().join("null");
    std::os::unix::fs::symlink("/dev/null", &null).unwrap();
    assert!(
        wtao(&[&STEP[..], &["--csv", p(&null)]].concat())
            .status
            .success()
    );
    assert!(
        std::fs::metadata("/dev/null")
            .unwrap()
            .file_type()
            .is_char_device()
    );
    // A folder that takes no file is refused before any work: the CSV is not written either.
    let csv = dir.path().join("a.csv");
    let o = wtao(&[&STEP[..], &["--csv", p(&csv), "--plot", "/proc/wtao.png"]].concat());
    assert_refused(&o, &["--plot", "cannot write"]);
    assert!(!csv.exists());
}

#[test]
fn a_report_folder_is_replaced_whole_and_a_folder_of_other_files_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r");
    let run = |seed: &str| {
        wtao(&[
            "simulate",
            "--config",
            &small(),
            "--frames",
            "300",
            "--seed",
            seed,
            "--json",
            "--out",
            p(&out),
        ])
    };
    assert!(run("1").status.success());
    std::fs::write(out.join("stale.png"), "").unwrap();
    let o = run("2");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        !out.join("stale.png").exists(),
        "a file of the first run left"
    );
    let entries: Vec<_> = std::fs::read_dir(dir.path()).unwrap().flatten().collect();
    assert_eq!(entries.len(), 1, "a staging folder left beside the report");
    // Other files in the folder: refused, nothing deleted.
    std::fs::write(out.join("notes.txt"), "keep").unwrap();
    assert_refused(&run("3"), &["--out", "notes.txt"]);
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "keep"
    );
}

#[test]
fn loop_flags_apply_over_a_system_and_unstable_loops_are_told() {
    let cfg = small();
    let v = |gain: Option<&str>| -> serde_json::Value {
        let mut args = vec!["stability", "--config", &cfg, "--json"];
        if let Some(g) = gain {
            args.extend(["--gain", g]);
        }
        let o = wtao(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    assert_eq!(v(None)["stable"], true);
    assert_eq!(
        v(Some("3"))["stable"],
        false,
        "--gain ignored over the system"
    );
    let dir = tempfile::tempdir().unwrap();
    let o = wtao(&[
        "transfer",
        "--gain",
        "3.5",
        "--csv",
        p(&dir.path().join("t.csv")),
    ]);
    assert!(o.status.success());
    assert!(stderr(&o).contains("unstable"), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("rejection bandwidth: none"));
    // More modes than slopes: no least-squares reconstructor; the key is named.
    let cfg = dir.path().join("modes.toml");
    let text = std::fs::read_to_string(small()).unwrap() + "\n[modes.tweeter]\ncount = 110\n";
    std::fs::write(&cfg, text).unwrap();
    let o = wtao(&[
        "design",
        "--config",
        p(&cfg),
        "--out",
        p(&dir.path().join("d.fits")),
    ]);
    assert_refused(&o, &["modes.tweeter.count", "96 valid slopes"]);
}

#[test]
fn counts_are_bounded_before_any_work() {
    let o = wtao(&["stability", "--preset", "shaneao-8x", "--krylov-dim", "0"]);
    assert_refused(&o, &["--krylov-dim"]);
    let o = wtao(&["stability", "--method", "krylov"]);
    assert_refused(&o, &["--method"]);
    let o = wtao(&["stability", "--preset", "shaneao-8x", "--method", "qr"]);
    assert_refused(&o, &["--method"]);
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("x.csv");
    let fits = dir.path().join("x.fits");
    let cfg = small();
    for (args, flag) in [
        (
            vec![
                "step-response",
                "--frames",
                "1000000000000000",
                "--csv",
                p(&csv),
            ],
            "--frames",
        ),
        (
            vec!["transfer", "--points", "1000000000000", "--csv", p(&csv)],
            "--points",
        ),
        (
            vec![
                "stability-map",
                "--x",
                "gain:0:1:2000",
                "--y",
                "alpha:0:0.9:2000",
                "--csv",
                p(&csv),
            ],
            "--x",
        ),
        (
            vec![
                "modes",
                "--basis",
                "kl",
                "--mirror",
                "tweeter",
                "--config",
                &cfg,
                "--count",
                "100000",
                "--out",
                p(&fits),
            ],
            "--count",
        ),
        (
            vec![
                "simulate",
                "--config",
                &cfg,
                "--frames",
                "1000000000000",
                "--out",
                p(&dir.path().join("r")),
            ],
            "frames",
        ),
    ] {
        assert_refused(&wtao(&args), &[flag]);
    }
    assert!(!csv.exists() && !fits.exists());
    let big = dir.path().join("big.toml");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(2 << 30)
        .unwrap();
    assert_refused(
        &wtao(&["stability", "--config", p(&big)]),
        &["big.toml", "bytes"],
    );
}

#[test]
fn inputs_that_would_give_non_finite_numbers_are_refused_and_divergence_is_told() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r");
    for (flag, value) in [
        ("--r0", "1e-300"),
        ("--wind", "1e300"),
        ("--magnitude", "80"),
    ] {
        let o = wtao(&[
            "simulate",
            "--config",
            &small(),
            "--frames",
            "300",
            flag,
            value,
            "--out",
            p(&out),
        ]);
        assert_refused(&o, &[flag.trim_start_matches('-')]);
    }
    // An unstable loop runs away; the run says so on the terminal and in summary.json.
    let o = wtao(&[
        "simulate",
        "--config",
        &small(),
        "--frames",
        "400",
        "--gain",
        "2.5",
        "--out",
        p(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("diverged"), "{}", stderr(&o));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert!(s["diverged"]["frame"].as_u64().unwrap() < 400, "{s}");
    // A stable one does not.
    let o = wtao(&[
        "simulate",
        "--config",
        &small(),
        "--frames",
        "300",
        "--out",
        p(&out),
    ]);
    assert!(!stderr(&o).contains("diverged"));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert!(s["diverged"].is_null(), "{s}");
}

#[test]
fn errors_name_the_file_the_hdu_the_key_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    assert_refused(
        &wtao(&["stability", "--config", p(&dir.path().join("none.toml"))]),
        &["none.toml"],
    );
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read(small()).unwrap();
    let at = text.windows(5).position(|w| w == b"small").unwrap();
    let mut text = text.clone();
    text[at] = 0xff;
    std::fs::write(&bad, &text).unwrap();
    assert_refused(
        &wtao(&["stability", "--config", p(&bad)]),
        &["UTF-8", "line ", "column "],
    );
    let o = wtao(&["stability", "--gain", "-inf"]);
    assert_refused(&o, &["--gain"]);
    assert!(!stderr(&o).contains("unexpected argument"));
    // A design file: a corrupt card is located, a NaN named with its HDU, a missing file is 2.
    let design = dir.path().join("d.fits");
    assert!(
        wtao(&["design", "--config", &small(), "--out", p(&design)])
            .status
            .success()
    );
    let bytes = std::fs::read(&design).unwrap();
    let live = [
        "--wfs",
        "t-wfs",
        "--tweeter",
        "t-tw",
        "--woofer",
        "t-wo",
        "--frames",
        "1",
        "--timeout-ms",
        "10",
    ];
    let run = |path: &Path| wtao(&[&["run", "--design", p(path)][..], &live[..]].concat());
    let mut corrupt = bytes.clone();
    let card = corrupt
        .windows(9)
        .skip(2880)
        .position(|w| w == b"NAXIS1  =")
        .unwrap()
        + 2880;
    corrupt[card + 10..card + 30].copy_from_slice(b"  'garbage'  ()()() ");
    let cut = dir.path().join("corrupt.fits");
    std::fs::write(&cut, &corrupt).unwrap();
    let o = run(&cut);
    assert_refused(&o, &["corrupt.fits", "corrupt", "NAXIS1"]);
    assert!(!stderr(&o).contains("truncated"));
    let mut nan = bytes.clone();
    let hdu = nan
        .windows(16)
        .position(|w| w == b"EXTNAME = 'RECON")
        .unwrap();
    let mut data = (hdu / 2880 + 1) * 2880;
    while !nan[data - 2880..data].windows(8).any(|w| w == b"END     ") {
        data += 2880;
    }
    nan[data..data + 8].copy_from_slice(&f64::NAN.to_be_bytes());
    let nan_file = dir.path().join("nan.fits");
    std::fs::write(&nan_file, &nan).unwrap();
    assert_refused(&run(&nan_file), &["nan.fits", "RECON", "[0, 0]"]);
    assert_refused(&run(&dir.path().join("none.fits")), &["none.fits"]);
}

#[test]
fn a_designs_own_influence_cube_reads_back_as_a_measured_influence() {
    let dir = tempfile::tempdir().unwrap();
    let design = dir.path().join("d.fits");
    assert!(
        wtao(&["design", "--config", &small(), "--out", p(&design)])
            .status
            .success()
    );
    let text = std::fs::read_to_string(small()).unwrap().replace(
        "[tweeter.influence]\nkind = \"gaussian\"\ncoupling = 0.15",
        &format!(
            "[tweeter.influence]\nkind = \"measured\"\nfile = \"{}\"",
            p(&design)
        ),
    );
    assert!(text.contains("measured"));
    let cfg = dir.path().join("measured.toml");
    std::fs::write(&cfg, text).unwrap();
    let again = dir.path().join("again.fits");
    let o = wtao(&["design", "--config", p(&cfg), "--out", p(&again)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let h = |f: &Path| wtao::io::fits::read_image(f, "H_T").unwrap().data;
    assert_eq!(
        h(&design),
        h(&again),
        "the measured cube gives the model's H_t"
    );
}

// ---------- issue 24: a shared lab machine ----------

/// Issue 24, class 2: every stream and loop name flag refuses a name that would leave the stream
/// folder (or wait forever), exit 2 naming the flag, and nothing is made outside the folder.
#[test]
fn stream_and_loop_names_that_leave_the_stream_folder_are_refused_naming_the_flag() {
    let root = tempfile::tempdir().unwrap();
    let shm = root.path().join("shm");
    std::fs::create_dir(&shm).unwrap();
    let long = "x".repeat(300);
    let live = |wfs: &str, tweeter: &str, woofer: &str, name: &str| {
        let mut v = vec![
            "run",
            "--design",
            "none.fits",
            "--wfs",
            wfs,
            "--tweeter",
            tweeter,
        ];
        v.extend(["--woofer", woofer, "--name", name, "--frames", "1"]);
        v.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let cases: Vec<(Vec<String>, &str)> = vec![
        (live("w", "t", "x", "../x"), "--name"),
        (live("", "t", "x", "n"), "--wfs"),
        (live("w", "a/b", "x", "n"), "--tweeter"),
        (live("w", "t", &long, "n"), "--woofer"),
        (live("w", "t", "x", "a..b"), "--name"),
        (
            ["ctl", "--name", "../x", "status"]
                .map(String::from)
                .to_vec(),
            "--name",
        ),
        (
            [
                "display",
                "--design",
                "d.fits",
                "--wfs",
                "..",
                "--tweeter",
                "t",
                "--woofer",
                "x",
            ]
            .map(String::from)
            .to_vec(),
            "--wfs",
        ),
        (
            [
                "simulate",
                "--live",
                "--wfs",
                "w",
                "--tweeter",
                "/etc/t",
                "--woofer",
                "x",
            ]
            .map(String::from)
            .to_vec(),
            "--tweeter",
        ),
        (
            [
                "bench", "camera", "--wfs", ".w", "--design", "d.fits", "--rate", "10",
            ]
            .map(String::from)
            .to_vec(),
            "--wfs",
        ),
    ];
    for (args, flag) in cases {
        let o = wtao_in(&shm).args(&args).output().unwrap();
        assert_refused(&o, &[flag]);
    }
    let outside: Vec<_> = std::fs::read_dir(root.path()).unwrap().flatten().collect();
    assert_eq!(outside.len(), 1, "{outside:?}");
}

/// The PIDs the next processes will likely get.
fn next_pids(n: u32) -> std::ops::Range<u32> {
    let last: u32 = std::fs::read_to_string("/proc/sys/kernel/ns_last_pid")
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    last + 1..last + 1 + n
}

/// Issue 24, class 3: links planted at the temporary names earlier versions used (`.tmp-PID-NAME`
/// beside the output) are never followed; a killed run's temporaries are removed, a live one's
/// kept.
#[test]
fn temporaries_never_follow_planted_links_and_stale_ones_are_removed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let victim = d.join("victim.txt");
    std::fs::write(&victim, "keep").unwrap();
    for pid in next_pids(300) {
        std::os::unix::fs::symlink(&victim, d.join(format!(".tmp-{pid}-out.csv"))).unwrap();
    }
    let dead = {
        let mut c = std::process::Command::new("true").spawn().unwrap();
        c.wait().unwrap();
        c.id()
    };
    let stale = d.join(format!(".tmp-{dead}-out.csv"));
    let _ = std::fs::remove_file(&stale);
    std::fs::write(&stale, "half").unwrap();
    let alive = d.join(format!(".tmp-{}-out.csv", std::process::id()));
    let _ = std::fs::remove_file(&alive);
    std::fs::write(&alive, "mine").unwrap();
    let o = wtao(&[&STEP[..], &["--csv", p(&d.join("out.csv"))]].concat());
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "keep");
    assert!(!stale.exists(), "a killed run's temporary stayed");
    assert!(alive.exists(), "a live process's temporary was removed");
    let leftovers = std::fs::read_dir(d)
        .unwrap()
        .flatten()
        .filter(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.starts_with(".tmp-") && !e.file_type().unwrap().is_symlink() && e.path() != alive
        })
        .count();
    assert_eq!(leftovers, 0);
}

/// Issue 24, class 4: an output that is an input of the same command, or another of its
/// outputs, by name, hard link or symbolic link, is refused before any work.
#[test]
fn outputs_that_are_inputs_or_other_outputs_are_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = d.join("c.toml");
    std::fs::copy(small(), &cfg).unwrap();
    let text = std::fs::read_to_string(&cfg).unwrap();
    let hard = d.join("hard.fits");
    std::fs::hard_link(&cfg, &hard).unwrap();
    let soft = d.join("soft.fits");
    std::os::unix::fs::symlink("c.toml", &soft).unwrap();
    for out in [&cfg, &hard, &soft] {
        let o = wtao(&["design", "--config", p(&cfg), "--out", p(out)]);
        assert_refused(&o, &["--out", "--config"]);
    }
    assert_eq!(std::fs::read_to_string(&cfg).unwrap(), text);
    let png = d.join("a.png");
    assert_refused(
        &wtao(&[&STEP[..], &["--csv", p(&png), "--plot", p(&png)]].concat()),
        &["--plot", "--csv"],
    );
    let report = d.join("r");
    for name in ["telemetry.fits", "summary.json"] {
        let aot = report.join(".").join(name);
        let o = wtao(&[
            "simulate",
            "--config",
            p(&cfg),
            "--frames",
            "5",
            "--out",
            p(&report),
            "--aot",
            p(&aot),
        ]);
        assert_refused(&o, &["--aot", name]);
        assert!(!report.exists());
    }
    // run's telemetry onto its design, identify's tuned design onto its telemetry: refused
    // before either file is read.
    let o = wtao_in(d)
        .args(["run", "--design", p(&hard), "--wfs", "w", "--tweeter", "t"])
        .args(["--woofer", "x", "--telemetry", p(&cfg)])
        .output()
        .unwrap();
    assert_refused(&o, &["--telemetry", "--design"]);
    let o = wtao(&[
        "identify",
        p(&soft),
        "--config",
        p(&cfg),
        "--apply",
        p(&hard),
        "--out",
        p(&cfg),
    ]);
    assert_refused(&o, &["--out"]);
    assert_eq!(std::fs::read_to_string(&cfg).unwrap(), text);
}
