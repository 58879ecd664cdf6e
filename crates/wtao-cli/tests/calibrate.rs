//! `wtao calibrate` against `wtao simulate --live`, each in its own process, through real stream
//! files in a temporary directory (issue 23).

mod common;
use common::*;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use wtao::io::fits;
use wtao::io::stream::Stream;

/// The small system's design file in `dir`.
fn design_file(dir: &Path) -> PathBuf {
    let path = dir.join("design.fits");
    let o = wtao_in(dir)
        .args(["design", "--config", SMALL, "--out"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    path
}

/// A software bench of the small system in lockstep on the streams wfs, dmt, dmw of `dir`, the
/// atmosphere all but off (r0 = 1 km, as a lab calibrates on its internal source), with `extra`
/// flags; killed when dropped.
struct Bench(Child);

impl Bench {
    fn start(dir: &Path, extra: &[&str]) -> Bench {
        let child = wtao_in(dir)
            .args(["simulate", "--config", SMALL, "--live"])
            .args(["--wfs", "wfs", "--tweeter", "dmt", "--woofer", "dmw"])
            .args([
                "--r0",
                "1000",
                "--frames",
                "200000",
                "--threads",
                "1",
                "--json",
            ])
            .arg("--out")
            .arg(dir.join("report"))
            .args(["--timeout-ms", "60000"])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("bench.err")).unwrap())
            .spawn()
            .unwrap();
        Bench(child)
    }
}

impl Drop for Bench {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn calibrate(dir: &Path, design: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = wtao_in(dir);
    c.arg("calibrate")
        .arg("--design")
        .arg(design)
        .args([
            "--wfs",
            "wfs",
            "--tweeter",
            "dmt",
            "--woofer",
            "dmw",
            "--json",
        ])
        .arg("--out")
        .arg(out)
        .args(["--frames-per-poke", "1"])
        .args(extra);
    c
}

fn relative(a: &fits::Image, b: &fits::Image) -> f64 {
    assert_eq!(a.shape, b.shape, "{} against {}", a.name, b.name);
    let d: f64 = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).powi(2))
        .sum();
    let n: f64 = b.data.iter().map(|y| y * y).sum();
    (d / n).sqrt()
}

/// Calibrates the small system's bench (with `bench` flags) and returns the JSON summary, the
/// design and the measurement.
fn measure(
    bench: &[&str],
    extra: &[&str],
) -> (serde_json::Value, PathBuf, PathBuf, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let design = design_file(dir.path());
    let out = dir.path().join("measured.fits");
    let _bench = Bench::start(dir.path(), bench);
    let o = calibrate(dir.path(), &design, &out, extra)
        .output()
        .unwrap();
    let bench_err = std::fs::read_to_string(dir.path().join("bench.err")).unwrap_or_default();
    assert!(o.status.success(), "{}\nbench: {bench_err}", stderr(&o));
    (json(&o), design, out, dir)
}

#[test]
fn a_matched_bench_gives_the_designs_interaction_matrices_and_a_design_reads_them() {
    let (summary, design, out, dir) = measure(&[], &[]);
    for (mirror, hdu) in [("tweeter", "H_T"), ("woofer", "H_W")] {
        let e = relative(
            &fits::read_image(&out, hdu).unwrap(),
            &fits::read_image(&design, hdu).unwrap(),
        );
        assert!(e < 0.02, "{mirror}: {e}: {summary}");
        assert!(
            (summary[mirror]["model_difference"].as_f64().unwrap() - e).abs() < 1e-9,
            "{summary}"
        );
    }
    // The woofer (τ = 5 ms at 1 kHz) was waited for, the tweeter was not.
    assert!(summary["settle_measured"] == true, "{summary}");
    assert!(
        summary["woofer"]["settle_frames"].as_u64().unwrap() > 20,
        "{summary}"
    );
    assert!(
        summary["tweeter"]["settle_frames"].as_u64().unwrap() < 3,
        "{summary}"
    );
    let reference = fits::read_image(&out, "REFERENCE").unwrap();
    assert_eq!(reference.shape.len(), 1);
    let noise = fits::read_image(&out, "NOISE").unwrap();
    assert_eq!(noise.shape, reference.shape);
    // `[sensor.calibration] kind = "measured"` reads the file.
    let toml = std::fs::read_to_string(SMALL).unwrap();
    let cfg = dir.path().join("measured.toml");
    std::fs::write(
        &cfg,
        format!(
            "{toml}\n[sensor.calibration]\nkind = \"measured\"\nfile = \"{}\"\n",
            out.display()
        ),
    )
    .unwrap();
    let o = wtao_in(dir.path())
        .args(["design", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("d2.fits"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn a_misregistered_bench_gives_an_interaction_matrix_unlike_the_model() {
    let (summary, _, _, _dir) =
        measure(&["--misregister", "tweeter:0.5:0:2:1"], &["--settle", "40"]);
    assert!(
        summary["tweeter"]["model_difference"].as_f64().unwrap() > 0.1,
        "{summary}"
    );
    assert!(
        summary["woofer"]["model_difference"].as_f64().unwrap() < 0.02,
        "{summary}"
    );
    assert!(summary["settle_measured"] == false, "{summary}");
}

#[test]
fn ctrl_c_during_a_calibration_leaves_both_mirrors_flat_and_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let design = design_file(dir.path());
    let out = dir.path().join("measured.fits");
    let _bench = Bench::start(dir.path(), &[]);
    let child = calibrate(dir.path(), &design, &out, &["--name", "cal"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Interrupted mid-measurement (past the test pokes: the mirrors are being poked).
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let o = wtao_in(dir.path())
            .args(["ctl", "--name", "cal", "status", "--json"])
            .output()
            .unwrap();
        if o.status.success() {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            if v["status"]["frames"].as_u64().unwrap() > 900 {
                break;
            }
        }
        assert!(Instant::now() < deadline, "the calibration never got going");
        std::thread::sleep(Duration::from_millis(20));
    }
    let k = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("interrupted"), "{}", stderr(&o));
    assert!(!out.exists());
    for name in ["dmt", "dmw"] {
        let s = Stream::open(dir.path(), name).unwrap();
        let mut v = vec![0f32; s.len()];
        while s.read(&mut v).unwrap().is_none() {}
        assert!(v.iter().all(|&x| x == 0.0), "{name} is not flat");
    }
}

#[test]
fn bad_flags_are_refused_naming_the_flag_and_what_is_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let design = design_file(dir.path());
    let out = dir.path().join("m.fits");
    for (extra, says) in [
        (&["--amplitude", "1"][..], "--amplitude = 1 is not allowed"),
        (&["--amplitude-woofer", "-1e-7"][..], "--amplitude-woofer"),
        (&["--basis", "fourier"][..], "fourier"),
        (&["--dark", "d.fits"][..], "--dark applies to camera frames"),
        (
            &["--dead-fraction", "2"][..],
            "--dead-fraction = 2 is not allowed",
        ),
    ] {
        let o = calibrate(dir.path(), &design, &out, extra)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(e.starts_with("error:") && e.lines().count() == 1, "{e}");
        assert!(e.contains(says), "{extra:?}: {e}");
        assert!(!out.exists());
    }
    for (extra, says) in [
        (&["--misregister", "tweeter:0.5:0:2"][..], "--misregister"),
        (
            &["--dead", "woofer:25"][..],
            "actuator 25 is out of range: the woofer has 25",
        ),
    ] {
        let o = wtao_in(dir.path())
            .args(["simulate", "--config", SMALL, "--frames", "10"])
            .args(extra)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(says), "{}", stderr(&o));
    }
}
