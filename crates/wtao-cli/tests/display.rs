//! `wtao display` in its own process: its JSON endpoints over plain HTTP, then the page in a
//! headless browser (Debian's chromium, driven through chromedriver by fantoccini) against a
//! replayed `wtao simulate` telemetry file and against a live lockstep loop (`wtao run` +
//! `wtao simulate --live`). The numbers the page shows are compared with the telemetry's, the
//! stream's and the loop's status; each browser test saves a screenshot PNG into
//! `$CARGO_TARGET_TMPDIR` (and into `$WTAO_DISPLAY_SCREENSHOTS` when that is set).
//!
//! Without chromium and chromedriver the browser tests fail, saying what to install.

mod common;
use common::*;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use wtao::io::stream::Stream;
use wtao::io::telemetry::{FLAG_REJECTED, read_fits};
use wtao::optics::mirror::ActuatorGrid;
use wtao::rtc::RtDesign;

fn ok(c: &mut Command) -> std::process::Output {
    let o = c.output().unwrap();
    assert!(
        o.status.success(),
        "{c:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// The small system's design file and a 300-frame `wtao simulate` report folder of it.
fn simulated(dir: &Path) -> (PathBuf, PathBuf) {
    let design = dir.join("design.fits");
    ok(wtao_in(dir)
        .args(["design", "--config", SMALL, "--out"])
        .arg(&design));
    let report = dir.join("report");
    ok(wtao_in(dir)
        .args([
            "simulate",
            "--config",
            SMALL,
            "--frames",
            "300",
            "--threads",
            "1",
            "--out",
        ])
        .arg(&report));
    (design, report)
}

/// A child process killed when dropped.
struct Process(Child);

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `wtao display` with `args`, and its URL (the line it prints).
fn start_display(dir: &Path, args: &[&str]) -> (Process, String) {
    let mut child = wtao_in(dir)
        .arg("display")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let url = line
        .trim()
        .strip_prefix("wtao display: ")
        .unwrap_or_else(|| {
            let mut err = String::new();
            let _ = child.stderr.take().unwrap().read_to_string(&mut err);
            panic!("wtao display printed {line:?}: {err}")
        })
        .to_string();
    (Process(child), url)
}

/// `127.0.0.1:PORT` and the secret of the URL `wtao display` printed.
fn host_and_token(url: &str) -> (String, String) {
    let rest = url.trim_start_matches("http://");
    let (host, query) = rest.split_once("/?token=").expect("a URL with its token");
    (host.to_string(), query.to_string())
}

/// A one-shot HTTP/1.1 request as the page sends it (its Host, the run's secret, a JSON body);
/// the status code and the body.
fn http(url: &str, method: &str, path: &str, body: &str) -> (u16, String) {
    let (host, token) = host_and_token(url);
    raw(
        url,
        &format!(
            "{method} {path} HTTP/1.1\r\nHost: {host}\r\nX-Wtao-Token: {token}\r\nContent-Type: \
             application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        ),
    )
}

/// Sends `head_and_body` (a request without `Connection: close`, which is added) to the display
/// of `url`; the status code and the body.
fn raw(url: &str, head_and_body: &str) -> (u16, String) {
    let (host, _) = host_and_token(url);
    let mut s = TcpStream::connect(&host).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let text = head_and_body.replacen("\r\n", "\r\nConnection: close\r\n", 1);
    s.write_all(text.as_bytes()).unwrap();
    let mut reply = String::new();
    s.read_to_string(&mut reply).unwrap();
    let code = reply[9..12].parse().unwrap();
    let (head, rest) = reply.split_once("\r\n\r\n").unwrap();
    let body = if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        dechunk(rest)
    } else {
        rest.to_string()
    };
    (code, body)
}

fn dechunk(mut s: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = s.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 {
            break;
        }
        out.push_str(&rest[..n]);
        s = &rest[n + 2..];
    }
    out
}

fn json(url: &str, path: &str) -> serde_json::Value {
    let (code, body) = http(url, "GET", path, "");
    assert_eq!(code, 200, "GET {path}: {body}");
    serde_json::from_str(&body).unwrap()
}

/// Every row of a telemetry file: (frame, flags, tweeter commands).
fn telemetry_rows(path: &Path) -> Vec<(u64, u32, Vec<f32>)> {
    let mut rows = Vec::new();
    read_fits(path, |r| rows.push((r.frame, r.flags, r.tweeter.to_vec()))).unwrap();
    rows
}

/// max |a| / stroke, as a fraction.
fn peak(commands: &[f32], stroke: f64) -> f64 {
    commands
        .iter()
        .map(|&c| f64::from(c).abs() / stroke)
        .fold(0.0, f64::max)
}

/// The residual RMS column of frames.csv, per frame.
fn residuals(report: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(report.join("frames.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == "residual_rms_nm").unwrap();
    lines
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn display_serves_a_replay_as_json_and_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let (design, report) = simulated(dir.path());
    let telemetry = report.join("telemetry.fits");
    let (_display, url) = start_display(
        dir.path(),
        &[
            "--design",
            design.to_str().unwrap(),
            "--telemetry",
            telemetry.to_str().unwrap(),
        ],
    );
    let info = json(&url, "/api/info");
    assert_eq!(info["mode"], "replay");
    assert_eq!(info["frames"], 300);
    assert_eq!(info["residual_known"], true);
    let g = &info["geometry"];
    assert_eq!(g["lenslets"], 8);
    assert_eq!(g["tweeter"]["side"], 12);
    assert_eq!(g["woofer"]["side"], 5);
    let rt = RtDesign::read(&design).unwrap();
    assert_eq!(
        2 * g["valid"].as_array().unwrap().len(),
        rt.matrices.recon.ncols()
    );
    let crossover = g["crossover_hz"].as_f64().unwrap();
    assert!(crossover > 5.0 && crossover < 100.0, "{crossover}");

    // Frame 150: its figures against the telemetry, the design's stroke and frames.csv.
    let rows = telemetry_rows(&telemetry);
    let stroke_t = rt.strokes.as_ref().unwrap().tweeter[0];
    let u = json(&url, "/api/update?index=150");
    let s = &u["sample"];
    assert_eq!(s["frame"].as_u64().unwrap(), rows[150].0);
    let want = peak(&rows[150].2, stroke_t);
    let got = s["tweeter_peak"].as_f64().unwrap();
    assert!((got - want).abs() < 1e-12, "peak {got} against {want}");
    let residual = residuals(&report);
    let r = s["residual_rms_nm"].as_f64().unwrap();
    assert!(
        (r - residual[150]).abs() < 1e-9,
        "{r} against {}",
        residual[150]
    );
    assert_eq!(s["rejected"], rows[150].1 & FLAG_REJECTED != 0);
    let tweeter_map = u["tweeter"]["map_um"].as_array().unwrap();
    assert_eq!(tweeter_map.len(), 144);
    // The map is the commands on their lattice, in µm.
    let grid: &ActuatorGrid = &rt.grids.as_ref().unwrap()[0];
    for (site, &a) in grid.sites.iter().enumerate() {
        let v = tweeter_map[site].as_f64().unwrap();
        let want = if a >= 0 {
            f64::from(rows[150].2[a as usize] * 1e6)
        } else {
            0.0
        };
        assert!(
            (v - want).abs() <= 1e-6 * want.abs().max(1e-3),
            "site {site}"
        );
    }
    // 151 frames of series up to it, and a PSD over them with both mirrors' curves.
    assert_eq!(u["totals"]["frames"], 151);
    assert_eq!(u["series"]["frame"].as_array().unwrap().len(), 151);
    let psd = &u["psd"];
    assert_eq!(psd["frames"], 151);
    let f = psd["frequency_hz"].as_array().unwrap();
    assert!(!f.is_empty());
    assert!(
        psd["woofer_nm2_hz"]
            .as_array()
            .unwrap()
            .iter()
            .any(|v| v.as_f64().unwrap() > 0.0)
    );
    // The page and its assets are served from the binary.
    let (code, page) = http(&url, "GET", "/", "");
    assert_eq!(code, 200);
    assert!(page.contains("<title>wtao display</title>"));
    let (code, js) = http(&url, "GET", "/assets/uPlot.iife.min.js", "");
    assert_eq!(code, 200);
    assert!(js.starts_with("/*! https://github.com/leeoniya/uPlot (v1.6.32) */"));
    // Bad requests: a row past the end, a ctl request to a replay, an unknown asset.
    let (code, body) = http(&url, "GET", "/api/update?index=300", "");
    assert_eq!(code, 400, "{body}");
    assert!(body.contains("frame") && body.contains("300"), "{body}");
    let (code, body) = http(&url, "POST", "/api/ctl", r#"{"cmd":"open"}"#);
    assert_eq!(code, 400, "{body}");
    assert!(body.contains("replay"), "{body}");
    assert_eq!(http(&url, "GET", "/assets/nothing.js", "").0, 404);

    // Bad command lines: exit 2 with one line naming the flag.
    let d = design.to_str().unwrap();
    for (args, says) in [
        (vec!["--design", d], "--telemetry"),
        (
            vec![
                "--design",
                d,
                "--telemetry",
                telemetry.to_str().unwrap(),
                "--wfs",
                "x",
            ],
            "--wfs",
        ),
        (
            vec![
                "--design",
                d,
                "--wfs",
                "a",
                "--tweeter",
                "b",
                "--woofer",
                "c",
            ],
            "--wfs",
        ),
        (
            vec!["--design", telemetry.to_str().unwrap(), "--telemetry", d],
            "--design",
        ),
        (
            vec!["--design", d, "--telemetry", "/nonexistent/t.fits"],
            "--telemetry",
        ),
        (
            vec!["--design", "/nonexistent/d.fits", "--telemetry", d],
            "--design",
        ),
    ] {
        let o = wtao_in(dir.path())
            .arg("display")
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

// ---------- the browser ----------

fn find_program(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain([
            PathBuf::from("/usr/bin"),
            PathBuf::from("/usr/lib/chromium"),
        ])
        .flat_map(|d| names.iter().map(move |n| d.join(n)))
        .find(|p| p.is_file())
}

/// A headless chromium through chromedriver; both killed when dropped.
struct Browser {
    client: Option<Client>,
    _driver: Process,
    _profile: tempfile::TempDir,
}

impl Browser {
    async fn start() -> Browser {
        let missing = "the display's browser tests need Debian's chromium and chromedriver: \
                       apt-get install -y chromium chromium-driver (.ci/run does)";
        let chromium = find_program(&["chromium", "chromium-browser"]).expect(missing);
        let driver = find_program(&["chromedriver"]).expect(missing);
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = Command::new(&driver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let driver_process = Process(child);
        let profile = tempfile::tempdir().unwrap();
        let caps = serde_json::json!({
            "goog:chromeOptions": {
                "binary": chromium,
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync",
                    "--disable-dev-shm-usage", "--window-size=1540,1300",
                    "--hide-scrollbars",
                    format!("--user-data-dir={}", profile.path().display()),
                ],
            },
            "unhandledPromptBehavior": "ignore",
        });
        let caps = caps.as_object().unwrap().clone();
        let webdriver = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(60);
        let client = loop {
            let connector = hyper_util::client::legacy::connect::HttpConnector::new();
            match ClientBuilder::new(connector)
                .capabilities(caps.clone())
                .connect(&webdriver)
                .await
            {
                Ok(c) => break c,
                Err(e) => {
                    assert!(Instant::now() < deadline, "chromedriver: {e}");
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            }
        };
        Browser {
            client: Some(client),
            _driver: driver_process,
            _profile: profile,
        }
    }

    fn c(&self) -> &Client {
        self.client.as_ref().unwrap()
    }

    async fn text(&self, id: &str) -> String {
        self.c()
            .find(Locator::Id(id))
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }

    async fn number(&self, id: &str) -> f64 {
        let t = self.text(id).await;
        t.trim()
            .parse()
            .unwrap_or_else(|_| panic!("#{id} shows {t:?}, not a number"))
    }

    /// Waits until `ready` holds of the page (polled every 100 ms, up to 60 s).
    async fn wait_until(&self, what: &str, ready: &str) {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let v = self
                .c()
                .execute(&format!("return !!({ready});"), vec![])
                .await
                .unwrap();
            if v == serde_json::Value::Bool(true) {
                return;
            }
            assert!(Instant::now() < deadline, "the page never showed {what}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// The text of the confirmation dialog, once it shows (the page asks the server for its
    /// question first).
    async fn alert(&self) -> String {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            match self.c().get_alert_text().await {
                Ok(t) => return t,
                Err(e) => assert!(Instant::now() < deadline, "no confirmation dialog: {e}"),
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Saves a screenshot as `name` (a PNG) and returns its path.
    async fn screenshot(&self, name: &str) -> PathBuf {
        let png = self.c().screenshot().await.unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
        std::fs::write(&path, &png).unwrap();
        if let Some(d) = std::env::var_os("WTAO_DISPLAY_SCREENSHOTS") {
            std::fs::write(Path::new(&d).join(name), &png).unwrap();
        }
        path
    }

    async fn close(mut self) {
        if let Some(c) = self.client.take() {
            let _ = c.close().await;
        }
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

#[test]
fn display_page_replays_a_simulation_in_a_browser() {
    let dir = tempfile::tempdir().unwrap();
    let (design, report) = simulated(dir.path());
    let telemetry = report.join("telemetry.fits");
    let (_display, url) = start_display(
        dir.path(),
        &[
            "--design",
            design.to_str().unwrap(),
            "--telemetry",
            telemetry.to_str().unwrap(),
        ],
    );
    let rows = telemetry_rows(&telemetry);
    let rt = RtDesign::read(&design).unwrap();
    let strokes = rt.strokes.as_ref().unwrap();
    let residual = residuals(&report);
    runtime().block_on(async {
        let b = Browser::start().await;
        b.c().goto(&format!("{url}&index=240")).await.unwrap();
        let frame = rows[240].0;
        b.wait_until(
            "frame 240",
            &format!("document.body.dataset.rendered === '{frame}'"),
        )
        .await;
        assert_eq!(b.number("frame").await as u64, frame);
        assert_eq!(b.text("index").await, "row 240 of 300");
        let want = 100.0 * peak(&rows[240].2, strokes.tweeter[0]);
        let got = b.number("tweeter-peak").await;
        assert!(
            (got - want).abs() <= 0.005 + 1e-9,
            "tweeter peak {got} % against {want}"
        );
        let got = b.number("residual").await;
        assert!(
            (got - residual[240]).abs() <= 0.005 + 1e-9,
            "residual {got} against {}",
            residual[240]
        );
        // The design's gains (small.toml: g = 0.4, γ = 0.99).
        assert_eq!(b.number("gain").await, rt.gains.gain_tweeter);
        assert_eq!(b.number("leak").await, rt.gains.gamma_tweeter);
        // The charts are drawn (uPlot's canvases) and the PSD caption says over how many frames.
        b.wait_until(
            "the PSD",
            "document.getElementById('psd-caption').textContent.includes('241 frames')",
        )
        .await;
        let n = b
            .c()
            .execute(
                "return document.querySelectorAll('.uplot canvas').length;",
                vec![],
            )
            .await
            .unwrap();
        assert_eq!(n, 5);
        // Play moves on from row 240.
        b.c()
            .find(Locator::Id("btn-play"))
            .await
            .unwrap()
            .click()
            .await
            .unwrap();
        b.wait_until(
            "a later frame",
            &format!("Number(document.body.dataset.rendered) > {frame}"),
        )
        .await;
        b.c().goto(&format!("{url}&index=299")).await.unwrap();
        b.wait_until(
            "the last frame",
            &format!("document.body.dataset.rendered === '{}'", rows[299].0),
        )
        .await;
        b.wait_until(
            "the PSD",
            "document.getElementById('psd-caption').textContent.includes('300 frames')",
        )
        .await;
        let path = b.screenshot("display-replay.png").await;
        assert!(std::fs::metadata(path).unwrap().len() > 10_000);
        b.close().await;
    });
}

/// `wtao run` on the streams wfs, dmt, dmw of `dir` (semaphore wait: tests share few cores).
fn start_loop(dir: &Path, design: &Path) -> Process {
    let child = wtao_in(dir)
        .args(["run", "--design"])
        .arg(design)
        .args(["--wfs", "wfs", "--tweeter", "dmt", "--woofer", "dmw"])
        .args(["--wait", "semaphore"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while !(dir.join("dmw.im.shm").exists() && dir.join("wtao.ctl.sock").exists()) {
        assert!(Instant::now() < deadline, "wtao run did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    Process(child)
}

fn status(dir: &Path) -> serde_json::Value {
    let o = ok(wtao_in(dir).args(["ctl", "status", "--json"]));
    serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["status"].clone()
}

#[test]
fn display_page_shows_a_live_loop_and_drives_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let design = d.join("design.fits");
    ok(wtao_in(d)
        .args(["design", "--config", SMALL, "--out"])
        .arg(&design));
    let _loop = start_loop(d, &design);
    // The bench creates the WFS stream; the display attaches once all three exist.
    let mut bench = Process(
        wtao_in(d)
            .args([
                "simulate",
                "--config",
                SMALL,
                "--frames",
                "400",
                "--threads",
                "1",
            ])
            .args([
                "--live",
                "--wfs",
                "wfs",
                "--tweeter",
                "dmt",
                "--woofer",
                "dmw",
            ])
            .args(["--out"])
            .arg(d.join("bench"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    while !d.join("wfs.im.shm").exists() {
        assert!(Instant::now() < deadline, "the bench did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    let (_display, url) = start_display(
        d,
        &[
            "--design",
            design.to_str().unwrap(),
            "--wfs",
            "wfs",
            "--tweeter",
            "dmt",
            "--woofer",
            "dmw",
        ],
    );
    assert!(bench.0.wait().unwrap().success(), "the bench failed");
    let st = status(d);
    assert_eq!(st["frames"], 400, "{st}");
    // The loop is idle now: what the page shows must be the streams' last frame.
    let woofer = Stream::open(d, "dmw").unwrap();
    let tweeter = Stream::open(d, "dmt").unwrap();
    let mut map = vec![0.0f32; tweeter.len()];
    tweeter.read(&mut map).unwrap().expect("a quiet stream");
    let rt = RtDesign::read(&design).unwrap();
    let grid = &rt.grids.as_ref().unwrap()[0];
    let stroke_um = rt.strokes.as_ref().unwrap().tweeter[0] * 1e6;
    let want_peak = 100.0
        * grid
            .sites
            .iter()
            .zip(&map)
            .filter(|(k, _)| **k >= 0)
            .map(|(_, v)| f64::from(v.abs()) / stroke_um)
            .fold(0.0, f64::max);
    let info = json(&url, "/api/info");
    assert_eq!(info["mode"], "live");
    runtime().block_on(async {
        let b = Browser::start().await;
        b.c().goto(&url).await.unwrap();
        b.wait_until(
            "the loop's last frame",
            &format!("document.body.dataset.rendered === '{}'", woofer.cnt0()),
        )
        .await;
        b.wait_until(
            "the loop's status",
            "document.getElementById('loop-state').textContent === 'closed'",
        )
        .await;
        assert_eq!(b.number("frame").await as u64, woofer.cnt0());
        let got = b.number("tweeter-peak").await;
        assert!(
            (got - want_peak).abs() <= 0.005 + 1e-9,
            "{got} against {want_peak}"
        );
        assert_eq!(
            b.number("gain").await,
            st["gains"]["gain"].as_f64().unwrap()
        );
        assert_eq!(
            b.number("leak").await,
            st["gains"]["leak"].as_f64().unwrap()
        );
        assert_eq!(b.number("missed").await, st["missed"].as_f64().unwrap());
        assert_eq!(b.number("rejected").await, st["rejected"].as_f64().unwrap());
        assert_eq!(b.number("loop-frames").await, 400.0);

        // A stable gain: confirmed, carried out, shown.
        let br = &b;
        let set_gain = |g: &'static str| async move {
            let b = br;
            let input = b.c().find(Locator::Id("gain-input")).await.unwrap();
            input.clear().await.unwrap();
            input.send_keys(g).await.unwrap();
            b.c()
                .find(Locator::Id("btn-gain"))
                .await
                .unwrap()
                .click()
                .await
                .unwrap();
            let question = b.alert().await;
            assert!(
                question.contains(&format!("Set the gain to {g}")),
                "{question}"
            );
            b.c().accept_alert().await.unwrap();
        };
        set_gain("0.3").await;
        b.wait_until(
            "the gain's reply",
            "document.getElementById('ctl-message').className === 'ok'",
        )
        .await;
        assert!(b.text("ctl-message").await.contains("gain 0.3"));
        b.wait_until(
            "the new gain",
            "document.getElementById('gain').textContent === '0.300'",
        )
        .await;
        assert_eq!(status(d)["gains"]["gain"], 0.3);
        // An unstable one: refused by the loop, and the refusal shown.
        set_gain("3.9").await;
        b.wait_until(
            "the refusal",
            "document.getElementById('ctl-message').className === 'refused'",
        )
        .await;
        let refusal = b.text("ctl-message").await;
        assert!(refusal.starts_with("refused"), "{refusal}");
        assert_eq!(status(d)["gains"]["gain"], 0.3);
        // Open, with its confirmation; then the page says so.
        b.c()
            .find(Locator::Id("btn-open"))
            .await
            .unwrap()
            .click()
            .await
            .unwrap();
        b.alert().await;
        b.c().accept_alert().await.unwrap();
        b.wait_until(
            "the open loop",
            "document.getElementById('loop-state').textContent === 'open'",
        )
        .await;
        assert_eq!(status(d)["closed"], false);
        b.c()
            .find(Locator::Id("btn-close"))
            .await
            .unwrap()
            .click()
            .await
            .unwrap();
        b.alert().await;
        b.c().accept_alert().await.unwrap();
        b.wait_until(
            "the closed loop",
            "document.getElementById('loop-state').textContent === 'closed'",
        )
        .await;
        b.c()
            .execute(
                "document.getElementById('ctl-message').className = '';",
                vec![],
            )
            .await
            .unwrap();
        set_gain("0.4").await;
        b.wait_until(
            "the gain's reply",
            "document.getElementById('ctl-message').className === 'ok'",
        )
        .await;
        b.screenshot("display-live.png").await;
        b.close().await;
    });
}

/// The attacks of issue 24 (class 1) on a live loop, through a real HTTP client: a foreign page
/// (cross-origin, form or text body, no secret), DNS rebinding (a foreign Host), a script with
/// the secret that skips the confirmation or forges it. The loop stays closed through all of
/// them; the page's own two-step request opens it.
#[test]
fn display_acts_only_for_its_own_page_with_the_secret_and_a_confirmation() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let design = d.join("design.fits");
    ok(wtao_in(d)
        .args(["design", "--config", SMALL, "--out"])
        .arg(&design));
    let _loop = start_loop(d, &design);
    let slopes = RtDesign::read(&design).unwrap().matrices.recon.ncols();
    let _wfs = Stream::create(d, "wfs", &[slopes, 1], wtao::io::stream::Datatype::F32).unwrap();
    let (_display, url) = start_display(
        d,
        &[
            "--design",
            design.to_str().unwrap(),
            "--wfs",
            "wfs",
            "--tweeter",
            "dmt",
            "--woofer",
            "dmw",
        ],
    );
    let (host, token) = host_and_token(&url);
    assert_eq!(token.len(), 32, "{url}");
    let open = r#"{"cmd":"open"}"#;
    let post = |headers: &str, body: &str| {
        raw(
            &url,
            &format!(
                "POST /api/ctl HTTP/1.1\r\n{headers}Content-Length: {}\r\n\r\n{body}",
                body.len()
            ),
        )
    };
    let attacks = [
        // A foreign page's simple requests: no preflight, no secret.
        (
            format!("Host: {host}\r\nOrigin: http://evil.example\r\nContent-Type: text/plain\r\n"),
            open.to_string(),
            403,
        ),
        (
            format!("Host: {host}\r\nContent-Type: application/x-www-form-urlencoded\r\n"),
            "cmd=open".into(),
            401,
        ),
        (
            format!("Host: {host}\r\nContent-Type: application/json\r\n"),
            open.into(),
            401,
        ),
        // DNS rebinding: the attacker's name in Host, even with the secret.
        (
            format!(
                "Host: evil.example:{}\r\nX-Wtao-Token: {token}\r\nContent-Type: \
                 application/json\r\n",
                host.rsplit(':').next().unwrap()
            ),
            open.into(),
            421,
        ),
        // The secret but a text body.
        (
            format!("Host: {host}\r\nX-Wtao-Token: {token}\r\nContent-Type: text/plain\r\n"),
            open.into(),
            415,
        ),
        // The secret and JSON but a forged confirmation.
        (
            format!("Host: {host}\r\nX-Wtao-Token: {token}\r\nContent-Type: application/json\r\n"),
            r#"{"cmd":"open","confirm":"00000000000000000000000000000000"}"#.into(),
            403,
        ),
    ];
    for (headers, body, code) in &attacks {
        let (got, reply) = post(headers, body);
        assert_eq!(got, *code, "{headers}{body}: {reply}");
        assert!(!reply.contains("\"ok\":true"), "{reply}");
        assert_eq!(status(d)["closed"], true, "{headers}{body} opened the loop");
    }
    // Reads need the secret and the right Host too; the page itself only the Host.
    let get =
        |path: &str, headers: &str| raw(&url, &format!("GET {path} HTTP/1.1\r\n{headers}\r\n")).0;
    assert_eq!(get("/api/info", &format!("Host: {host}\r\n")), 401);
    assert_eq!(get("/api/update", &format!("Host: {host}\r\n")), 401);
    assert_eq!(
        get(
            "/api/info",
            &format!("Host: evil.example\r\nX-Wtao-Token: {token}\r\n")
        ),
        421
    );
    assert_eq!(get("/", "Host: evil.example\r\n"), 421);
    assert_eq!(get("/", &format!("Host: {host}\r\n")), 200);
    // No CORS: a preflight gets no Access-Control header (and no route).
    let (host2, _) = host_and_token(&url);
    let mut s = TcpStream::connect(&host2).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    write!(
        s,
        "OPTIONS /api/ctl HTTP/1.1\r\nHost: {host}\r\nOrigin: http://{host}\r\nConnection: \
         close\r\nAccess-Control-Request-Method: POST\r\n\r\n"
    )
    .unwrap();
    let mut reply = String::new();
    s.read_to_string(&mut reply).unwrap();
    assert!(
        !reply.to_ascii_lowercase().contains("access-control-allow"),
        "{reply}"
    );

    // The page's own request: asked, confirmed with the nonce once; the nonce is then spent.
    let (code, body) = http(&url, "POST", "/api/ctl", open);
    assert_eq!(code, 200, "{body}");
    let first: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(first["ok"], false);
    assert!(
        first["question"]
            .as_str()
            .unwrap()
            .contains("Open the loop")
    );
    assert_eq!(status(d)["closed"], true, "asking alone opened the loop");
    let nonce = first["nonce"].as_str().unwrap();
    let wrong = format!(r#"{{"cmd":"zero","confirm":"{nonce}"}}"#);
    assert_eq!(http(&url, "POST", "/api/ctl", &wrong).0, 403);
    let confirmed = format!(r#"{{"cmd":"open","confirm":"{nonce}"}}"#);
    let (code, body) = http(&url, "POST", "/api/ctl", &confirmed);
    assert_eq!(code, 200, "{body}");
    assert!(body.contains("\"ok\":true"), "{body}");
    assert_eq!(status(d)["closed"], false);
    let close = r#"{"cmd":"close"}"#;
    let first: serde_json::Value =
        serde_json::from_str(&http(&url, "POST", "/api/ctl", close).1).unwrap();
    let reused = format!(
        r#"{{"cmd":"close","confirm":"{}"}}"#,
        first["nonce"].as_str().unwrap()
    );
    assert_eq!(http(&url, "POST", "/api/ctl", &reused).0, 200);
    assert_eq!(http(&url, "POST", "/api/ctl", &reused).0, 403);
    assert_eq!(status(d)["closed"], true);
}
