//! `wtao run` and `wtao ctl` in their own processes, through real stream files in a temporary
//! directory; the bench side is this test process (the library's streams and simulation).

mod common;
use common::*;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use wtao::config::SystemConfig;
use wtao::design::Design;
use wtao::io::stream::{Datatype, Stream};
use wtao::simulation::live::{Clock, LiveBench};
use wtao::simulation::{Options, Simulation};

/// The small system's design file in `dir`.
fn design_file(dir: &Path) -> PathBuf {
    let path = dir.join("design.fits");
    let o = wtao_in(dir)
        .args(["design", "--config", SMALL, "--out"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    path
}

/// A `wtao run` on the streams wfs, dmt, dmw of `dir`, its stderr to `dir/run.err`.
struct Loop {
    child: Option<Child>,
    err: PathBuf,
    dir: PathBuf,
}

impl Loop {
    fn start(dir: &Path, extra: &[&str]) -> Loop {
        Self::start_with(dir, &design_file(dir), extra)
    }

    fn start_with(dir: &Path, design: &Path, extra: &[&str]) -> Loop {
        let err = dir.join("run.err");
        let child = wtao_in(dir)
            .args(["run", "--design"])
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
            // Tests run side by side on few cores: no spinning loops.
            .args(["--wait", "semaphore"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&err).unwrap())
            .spawn()
            .unwrap();
        let l = Loop {
            child: Some(child),
            err,
            dir: dir.to_path_buf(),
        };
        // Ready once its mirror streams and its socket exist.
        let deadline = Instant::now() + Duration::from_secs(60);
        while !(dir.join("dmw.im.shm").exists() && dir.join("wtao.ctl.sock").exists()) {
            assert!(
                Instant::now() < deadline,
                "wtao run did not start: {}",
                l.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        l
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }

    fn ctl(&self, args: &[&str]) -> Output {
        wtao_in(&self.dir).arg("ctl").args(args).output().unwrap()
    }

    fn status(&self) -> serde_json::Value {
        let o = self.ctl(&["status", "--json"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["status"].clone()
    }

    /// Waits until the loop has attached the WFS stream.
    fn wait_attached(&self) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.status()["attached"] != true {
            assert!(
                Instant::now() < deadline,
                "never attached: {}",
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits until the loop has processed `frames` frames.
    fn wait_frames(&self, frames: u64) -> serde_json::Value {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let s = self.status();
            if s["frames"].as_u64().unwrap() >= frames {
                return s;
            }
            assert!(Instant::now() < deadline, "stuck at {s}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Stops the loop and returns its summary.
    fn stop(mut self) -> serde_json::Value {
        let o = self.ctl(&["stop"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let out = self.child.take().unwrap().wait_with_output().unwrap();
        assert!(out.status.success(), "{}", self.stderr());
        serde_json::from_slice(&out.stdout).unwrap()
    }
}

impl Drop for Loop {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The WFS stream of the small system, and one frame of slopes.
fn wfs(dir: &Path) -> (Stream, usize) {
    let cfg = SystemConfig::load(Path::new(SMALL)).unwrap();
    let slopes = Design::build(&cfg).unwrap().matrices.recon.ncols();
    (
        Stream::open_or_create(dir, "wfs", &[slopes, 1], Datatype::F32).unwrap(),
        slopes,
    )
}

fn mirror(dir: &Path, name: &str) -> Vec<f32> {
    let s = Stream::open(dir, name).unwrap();
    let mut v = vec![0f32; s.len()];
    while s.read(&mut v).unwrap().is_none() {}
    v
}

/// Runs `cfg` for `frames` frames in process and in lockstep through a `wtao run` of the same
/// design (on camera frames of the diffractive sensor if `pixels`); returns the largest relative
/// difference of the residual series.
fn lockstep_against_in_process(dir: &Path, cfg: &SystemConfig, frames: usize, pixels: bool) -> f64 {
    let design = Design::build(cfg).unwrap();
    design.write_fits(&dir.join("design.fits")).unwrap();
    let input: &[&str] = if pixels { &["--input", "pixels"] } else { &[] };
    let l = Loop::start_with(dir, &dir.join("design.fits"), input);
    let mut options = Options::new(frames);
    if pixels {
        options.lenslets = Some(wtao::simulation::lenslets(&Default::default(), &design).unwrap());
    }
    let atmosphere = cfg.atmosphere.clone().unwrap_or_default();
    let inproc = Simulation::new(&design, &atmosphere, options)
        .unwrap()
        .run(|_| ControlFlow::Continue(()))
        .unwrap();
    let stop = AtomicBool::new(false);
    let names = ["wfs", "dmt", "dmw"];
    let mut bench = LiveBench::open(
        dir,
        names,
        &design,
        pixels,
        Clock::Lockstep,
        Duration::from_secs(30),
        &stop,
    )
    .unwrap();
    let live = Simulation::new(&design, &atmosphere, options)
        .unwrap()
        .run_with(&mut bench, |_| ControlFlow::Continue(()))
        .unwrap();
    if pixels {
        let cam = Stream::open(dir, "wfs").unwrap();
        assert_eq!(cam.size()[0], cam.size()[1]);
    }
    let summary = l.stop();
    assert_eq!(summary["frames"], frames, "{summary}");
    assert_eq!(summary["missed"], 0, "{summary}");
    assert_eq!(inproc.frames.len(), live.frames.len());
    // The loop really closed: the residual fell well below the open loop.
    assert!(live.summary.residual_rms_nm < 0.5 * live.summary.open_loop_rms_nm);
    let worst = inproc
        .frames
        .iter()
        .zip(&live.frames)
        .map(|(a, b)| (a.residual_rms_m - b.residual_rms_m).abs() / a.residual_rms_m)
        .fold(0.0, f64::max);
    eprintln!(
        "lockstep: {frames} frames, residual {:.4} nm in process, {:.4} nm through streams, \
         largest relative difference per frame {worst:e}",
        inproc.summary.residual_rms_nm, live.summary.residual_rms_nm
    );
    worst
}

#[test]
fn lockstep_through_streams_reproduces_the_in_process_loop_frame_for_frame() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SystemConfig::load(Path::new(SMALL)).unwrap();
    let worst = lockstep_against_in_process(dir.path(), &cfg, 300, false);
    assert!(
        worst < 1e-6,
        "largest relative residual difference {worst:e}"
    );
}

#[test]
#[ignore = "shaneao, 2000 frames (about a minute in release): cargo test --release -p wtao-cli --test live -- --ignored"]
fn lockstep_on_shaneao_reproduces_the_in_process_loop() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = wtao::config::presets::get("shaneao").unwrap();
    let worst = lockstep_against_in_process(dir.path(), &cfg, 2000, false);
    assert!(
        worst < 1e-6,
        "largest relative residual difference {worst:e}"
    );
}

#[test]
fn nan_frames_are_rejected_and_the_mirrors_hold() {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &[]);
    let (mut w, n) = wfs(dir.path());
    l.wait_attached();
    w.write(&vec![1e-7f32; n]).unwrap();
    l.wait_frames(1);
    let before = (mirror(dir.path(), "dmt"), mirror(dir.path(), "dmw"));
    assert!(before.0.iter().any(|&v| v != 0.0));
    let mut bad = vec![1e-7f32; n];
    bad[3] = f32::NAN;
    for k in 0..5 {
        bad[4] = if k % 2 == 0 { f32::INFINITY } else { 0.0 };
        w.write(&bad).unwrap();
        l.wait_frames(2 + k);
    }
    let s = l.status();
    assert_eq!(s["rejected"], 5, "{s}");
    assert_eq!(
        (mirror(dir.path(), "dmt"), mirror(dir.path(), "dmw")),
        before
    );
    // The mirror streams were still written (held), so a lockstep bench moves on.
    assert!(Stream::open(dir.path(), "dmt").unwrap().cnt0() >= 6);
    l.stop();
}

#[test]
fn a_diverging_loop_is_opened_by_its_guard() {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &["--guard-frames", "5"]);
    let (mut w, n) = wfs(dir.path());
    l.wait_attached();
    // A large slope drives the integrators into their stroke (a little different each frame:
    // a frame repeated bit for bit is a stuck camera, held and not integrated).
    for k in 0..200u64 {
        w.write(&vec![1e-3f32 * (1.0 + k as f32 * 1e-4); n])
            .unwrap();
        let s = l.wait_frames(k + 1);
        if s["closed"] == false {
            break;
        }
    }
    let s = l.status();
    assert_eq!(s["closed"], false, "{s}");
    assert!(s["guard"].as_str().unwrap().contains("clipped"), "{s}");
    assert!(l.stderr().contains("opened by its guard"), "{}", l.stderr());
    // Held: more frames do not move the mirrors.
    let held = mirror(dir.path(), "dmt");
    w.write(&vec![-1e-3f32; n]).unwrap();
    l.wait_frames(s["frames"].as_u64().unwrap() + 1);
    assert_eq!(mirror(dir.path(), "dmt"), held);
    l.stop();
}

#[test]
fn a_camera_that_stops_and_is_recreated_is_held_then_followed() {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &["--timeout-ms", "100"]);
    let (mut w, n) = wfs(dir.path());
    l.wait_attached();
    w.write(&vec![1e-7f32; n]).unwrap();
    l.wait_frames(1);
    std::thread::sleep(Duration::from_millis(400));
    // At least one time-out (more if the machine is slow to wake the loop).
    assert!(l.status()["timeouts"].as_u64().unwrap() >= 1);
    drop(w);
    let mut w = Stream::create(dir.path(), "wfs", &[n, 1], Datatype::F32).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !l.stderr().contains("re-created") {
        assert!(Instant::now() < deadline, "{}", l.stderr());
        std::thread::sleep(Duration::from_millis(20));
    }
    for k in 0..3 {
        w.write(&vec![1e-7f32; n]).unwrap();
        l.wait_frames(2 + k);
    }
    let err = l.stderr();
    assert!(
        err.contains("no frame for 100 ms") && err.contains("resumed"),
        "{err}"
    );
    let s = l.stop();
    assert_eq!(s["frames"], 4, "{s}");
}

#[test]
fn ctl_changes_gains_and_refuses_an_unstable_one() {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &[]);
    let o = l.ctl(&["gain", "0.3", "--woofer", "0.2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = l.status();
    assert_eq!(
        (
            s["gains"]["gain"].as_f64(),
            s["gains"]["gain_woofer"].as_f64()
        ),
        (Some(0.3), Some(0.2))
    );
    let o = l.ctl(&["gain", "3.9"]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("spectral radius"), "{err}");
    assert_eq!(l.status()["gains"]["gain"].as_f64(), Some(0.3));
    let o = l.ctl(&["leak", "0.95"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(l.status()["gains"]["leak"].as_f64(), Some(0.95));
    // Open, reference (refused while closed), zero.
    assert_eq!(l.ctl(&["reference"]).status.code(), Some(2));
    assert!(l.ctl(&["open"]).status.success());
    assert_eq!(l.status()["closed"], false);
    assert!(l.ctl(&["zero"]).status.success());
    assert!(mirror(dir.path(), "dmt").iter().all(|&v| v == 0.0));
    let o = l.ctl(&["gain", "-1"]);
    assert_eq!(o.status.code(), Some(2));
    l.stop();
}

/// A copy of `design` whose per-mode gains are all `gain` (tweeter) and `gain` × 0.8 (woofer).
fn with_modal_gains(design: &Path, out: &Path, gain: f64) {
    let d = wtao::rtc::RtDesign::read(design).unwrap();
    let dims = d.matrices.dims().unwrap();
    let modal = wtao::control::law::ModalGains {
        tweeter: (0..dims.tweeter_modes)
            .map(|i| gain * (1.0 - 0.2 * (i % 3) as f64))
            .collect(),
        woofer: vec![0.8 * gain; dims.woofer_modes],
    };
    let retune = wtao::io::design_file::Retune {
        gains: d.gains,
        identified_beta: d.beta,
        identified_delay: 1.0,
        gain_before: d.gains.gain_tweeter,
        modal_gains: Some(&modal),
    };
    wtao::io::design_file::write_retuned(design, out, &retune).unwrap();
}

#[test]
fn ctl_swaps_per_mode_gains_from_a_file_and_refuses_unstable_ones() {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &[]);
    let design = dir.path().join("design.fits");
    let (good, wild) = (dir.path().join("good.fits"), dir.path().join("wild.fits"));
    with_modal_gains(&design, &good, 0.3);
    with_modal_gains(&design, &wild, 3.9);
    let o = l.ctl(&["gains", "--file", good.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        text.contains("per-mode gains") && text.contains("spectral radius"),
        "{text}"
    );
    // The status (what the display shows) gives their range: 0.3 × (1, 0.8, 0.6), woofer 0.24.
    let range = l.status()["gains"]["per_mode"].clone();
    let got: Vec<f64> = range
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let want = [0.18, 0.3, 0.24, 0.24];
    assert!(
        got.iter().zip(want).all(|(g, w)| (g - w).abs() < 1e-9),
        "{got:?}"
    );
    // Unstable, and a file without per-mode gains: refused, the loop unchanged.
    for (file, needle) in [(&wild, "spectral radius"), (&design, "no per-mode gains")] {
        let o = l.ctl(&["gains", "--file", file.to_str().unwrap()]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{e}");
        assert!(e.contains(needle), "{e}");
    }
    // A common gain now scales the swapped-in per-mode gains.
    let o = l.ctl(&["gain", "0.2"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && text.contains("per-mode gains scaled"),
        "{text}"
    );
    l.stop();
}

#[test]
fn camera_frames_in_lockstep_close_the_loop_as_the_in_process_diffractive_sensor_does() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SystemConfig::load(Path::new(SMALL)).unwrap();
    // The camera frames carry the spots in f32: the loops agree to that rounding, not exactly.
    let worst = lockstep_against_in_process(dir.path(), &cfg, 200, true);
    assert!(
        worst < 1e-3,
        "largest relative residual difference {worst:e}"
    );
}

/// Resident memory of a process, kB (VmRSS).
fn rss_kb(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

/// `frames` frames in lockstep with faults injected among ordinary slopes: NaN, +inf, −inf,
/// 1e30 and repeated (stuck) frames, ten of each per 500. Every mirror command must be finite,
/// every fault counted (rejected or repeated), and memory flat. Returns the loop's resident
/// memory (kB) after a tenth of the frames and at the end.
fn soak(frames: u64) -> (u64, u64) {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &[]);
    let pid = l.child.as_ref().unwrap().id();
    let (mut w, n) = wfs(dir.path());
    l.wait_attached();
    let dmt = Stream::open(dir.path(), "dmt").unwrap();
    let dmw = Stream::open(dir.path(), "dmw").unwrap();
    let (mut t, mut wo) = (vec![0f32; dmt.len()], vec![0f32; dmw.len()]);
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut uniform = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut rejected, mut repeated) = (0u64, 0u64);
    let mut frame = vec![0f32; n];
    let mut early = 0;
    for k in 0..frames {
        let fault = k % 50;
        if fault == 47 && k > 0 {
            repeated += 1; // the previous frame again, bit for bit
        } else {
            frame
                .iter_mut()
                .for_each(|s| *s = (1e-6 * (uniform() - 0.5)) as f32);
            let at = (uniform() * n as f64) as usize % n;
            match fault {
                7 => frame[at] = f32::NAN,
                17 => frame[at] = f32::INFINITY,
                27 => frame[at] = f32::NEG_INFINITY,
                37 => frame[at] = 1e30,
                _ => {}
            }
            rejected += u64::from(matches!(fault, 7 | 17 | 27 | 37));
        }
        let before = dmw.cnt0();
        w.write(&frame).unwrap();
        let deadline = Instant::now() + Duration::from_secs(30);
        while dmw.cnt0() == before {
            assert!(
                Instant::now() < deadline,
                "no answer to frame {k}: {}",
                l.stderr()
            );
            std::thread::yield_now();
        }
        while dmt.read(&mut t).unwrap().is_none() {}
        while dmw.read(&mut wo).unwrap().is_none() {}
        assert!(
            t.iter().chain(&wo).all(|v| v.is_finite()),
            "frame {k}: a non-finite command reached a mirror"
        );
        if k == frames / 10 {
            early = rss_kb(pid);
        }
    }
    let late = rss_kb(pid);
    let s = l.stop();
    assert_eq!(s["frames"], frames, "{s}");
    assert_eq!(
        s["rejected"], rejected,
        "every NaN, ±inf and 1e30 frame counted: {s}"
    );
    assert_eq!(s["repeated"], repeated, "every stuck frame counted: {s}");
    assert_eq!(s["missed"], 0, "{s}");
    (early, late)
}

#[test]
fn injected_faults_never_reach_a_mirror_and_are_all_counted() {
    let (early, late) = soak(5_000);
    assert!(
        late <= early + 2048,
        "memory grew from {early} kB to {late} kB"
    );
}

#[test]
#[ignore = "10^6 frames (minutes in release): cargo test --release -p wtao-cli --test live -- --ignored soak --nocapture"]
fn soak_a_million_frames_with_faults() {
    let (early, late) = soak(1_000_000);
    println!(
        "soak: 10^6 frames, resident memory {early} kB after 10^5 frames, {late} kB at the end"
    );
    assert!(
        late <= early + 2048,
        "memory grew from {early} kB to {late} kB"
    );
}

/// Issue 24, class 6: idle, slow and huge clients of the ctl socket delay no one; a huge count
/// and a huge line are refused; the loop stops promptly with them still connected.
#[test]
fn ctl_answers_status_and_stop_while_idle_slow_and_huge_clients_are_connected() {
    use std::io::{BufRead, BufReader, Write};
    use std::os::unix::net::UnixStream;
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &[]);
    let sock = dir.path().join("wtao.ctl.sock");
    let idle: Vec<UnixStream> = (0..5)
        .map(|_| UnixStream::connect(&sock).unwrap())
        .collect();
    let mut slow = UnixStream::connect(&sock).unwrap();
    let dribble = std::thread::spawn(move || {
        for _ in 0..20 {
            if slow.write_all(b" ").is_err() {
                break;
            }
            std::thread::sleep(Duration::from_millis(300));
        }
    });
    let mut huge = UnixStream::connect(&sock).unwrap();
    let flood = std::thread::spawn(move || {
        let chunk = vec![b'x'; 1 << 20];
        for _ in 0..64 {
            if huge.write_all(&chunk).is_err() {
                break;
            }
        }
        let mut reply = String::new();
        let _ = BufReader::new(&huge).read_line(&mut reply);
        reply
    });
    std::thread::sleep(Duration::from_millis(200));
    // Generous bounds for a loaded 2-core machine (the rule is 1 s; a `wtao ctl` process starts
    // in each).
    let t = Instant::now();
    assert_eq!(l.status()["closed"], true);
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    let reply = flood.join().unwrap();
    assert!(
        reply.is_empty() || reply.contains("at most 4096"),
        "{reply}"
    );
    // A reference of 10^12 frames is refused at once.
    let mut c = UnixStream::connect(&sock).unwrap();
    c.write_all(b"{\"cmd\":\"reference\",\"frames\":1000000000000}\n")
        .unwrap();
    let mut reply = String::new();
    BufReader::new(&c).read_line(&mut reply).unwrap();
    assert!(
        reply.contains("\"ok\":false") && reply.contains("must be 1 to 100000"),
        "{reply}"
    );
    let t = Instant::now();
    l.stop();
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    drop(idle);
    dribble.join().unwrap();
}

/// Issue 24, class 6: closing the loop during a long reference recording cancels it, so a loop
/// that says it is closed steps again.
#[test]
fn closing_during_a_reference_recording_cancels_it() {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &[]);
    assert!(l.ctl(&["open"]).status.success());
    let recorder = wtao_in(dir.path())
        .args(["ctl", "reference", "--frames", "100000"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert!(l.ctl(&["close"]).status.success());
    let o = recorder.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("cancelled"), "{}", stderr(&o));
    assert_eq!(l.status()["closed"], true);
    l.stop();
}

/// Issue 24, class 7: a non-finite frame during a reference recording is left out and counted,
/// so the reference stays finite and the closed loop steps on later frames.
#[test]
fn a_non_finite_frame_does_not_poison_a_reference_recording() {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &[]);
    let (mut w, n) = wfs(dir.path());
    l.wait_attached();
    assert!(l.ctl(&["open"]).status.success());
    let recorder = wtao_in(dir.path())
        .args(["ctl", "reference", "--frames", "3"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let mut frame = vec![1e-7f32; n];
    for k in 0..4 {
        frame[0] = 1e-7 * (k + 1) as f32;
        frame[1] = if k == 1 { f32::NAN } else { 0.0 };
        w.write(&frame).unwrap();
        l.wait_frames(k as u64 + 1);
    }
    let o = recorder.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let s = l.status();
    assert_eq!(s["reference_rejected"], 1, "{s}");
    assert_eq!(s["reference"], true, "{s}");
    assert!(l.ctl(&["close"]).status.success());
    frame[0] = 3e-7;
    frame[1] = 1e-8;
    w.write(&frame).unwrap();
    let s = l.wait_frames(5);
    assert_eq!(
        s["rejected"], 0,
        "a poisoned reference rejects every frame: {s}"
    );
    l.stop();
}

/// Issue 24, class 5: a second loop on the same mirror streams is refused, naming the first's
/// PID; the first goes on.
#[test]
fn a_second_loop_on_the_same_mirrors_is_refused_naming_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let l = Loop::start(dir.path(), &[]);
    let first = l.child.as_ref().unwrap().id();
    let o = wtao_in(dir.path())
        .args(["run", "--design"])
        .arg(dir.path().join("design.fits"))
        .args(["--wfs", "wfs2", "--tweeter", "dmt", "--woofer", "dmw"])
        .args(["--name", "second", "--wait", "semaphore"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("--tweeter") && err.contains(&format!("PID {first}")),
        "{err}"
    );
    assert!(!dir.path().join("second.ctl.sock").exists());
    let o = wtao_in(dir.path())
        .args(["run", "--design"])
        .arg(dir.path().join("design.fits"))
        .args([
            "--wfs",
            "w3",
            "--tweeter",
            "t3",
            "--woofer",
            "t3",
            "--name",
            "third",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--woofer"), "{}", stderr(&o));
    assert_eq!(l.status()["closed"], true);
    l.stop();
}

/// Issue 24, class 5: another process cutting a mirror stream's file short does not kill the
/// loop by SIGBUS: it stops with its summary, readable telemetry, and its socket removed.
#[test]
fn a_mirror_stream_cut_short_stops_the_loop_with_its_summary() {
    let dir = tempfile::tempdir().unwrap();
    let telemetry = dir.path().join("t.fits");
    let mut l = Loop::start(dir.path(), &["--telemetry", telemetry.to_str().unwrap()]);
    let (mut w, n) = wfs(dir.path());
    l.wait_attached();
    w.write(&vec![1e-7f32; n]).unwrap();
    l.wait_frames(1);
    std::fs::OpenOptions::new()
        .write(true)
        .open(dir.path().join("dmw.im.shm"))
        .unwrap()
        .set_len(0)
        .unwrap();
    let mut frame = vec![1e-7f32; n];
    frame[0] = 2e-7;
    w.write(&frame).unwrap();
    let out = l.child.take().unwrap().wait_with_output().unwrap();
    let err = l.stderr();
    assert!(out.status.success(), "{err}");
    assert!(err.contains("dmw") && err.contains("cut short"), "{err}");
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(summary["frames"].as_u64().unwrap() >= 1, "{summary}");
    let mut rows = 0;
    wtao::io::telemetry::read_fits(&telemetry, |_| rows += 1).unwrap();
    assert!(rows >= 1);
    assert!(!dir.path().join("wtao.ctl.sock").exists());
}
