//! `wtao display`: the operator's page on 127.0.0.1, live from a running loop's streams (and its
//! ctl socket) or replaying a telemetry file. The figures are the library's
//! (`wtao::live::display`); this file serves them as JSON next to the page's embedded assets.
//!
//! Endpoints: `GET /` (the page), `GET /assets/NAME`, `GET /api/info` (mode, geometry, frame
//! count), `GET /api/update[?index=K]` (one [`Update`] and, live, the loop's status), `POST
//! /api/ctl` (a `wtao ctl` request: open, close, gain, leak or zero; the loop's reply).
//!
//! Every request first passes [`wtao::live::web::Guard`] (Host, Origin, the run's secret for
//! `/api/`, JSON bodies only); a request that acts on the loop is carried out only on its second
//! `POST`, with the nonce of the confirmation the first one returned
//! ([`wtao::live::web::Confirmations`]).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Query, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use clap::{Args, ValueEnum};
use wtao::io::stream::shm_dir;
use wtao::live::Status;
use wtao::live::ctl::{Reply, Request, send, socket_path};
use wtao::live::display::{
    DisplayDesign, Frame, Geometry, LIVE_FRAMES, LiveStreams, Replay, Trace, Update,
};
use wtao::live::web::{
    Confirmations, Guard, Head, MAX_BODY, Refusal, TOKEN_HEADER, acts, parse_ctl, question,
};

use crate::Failure;

/// What the WFS stream carries (as `wtao run --input`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum InputArg {
    /// float32 slopes in the design's order.
    Slopes,
    /// Camera frames of the design's lenslet array: the page shows the image too.
    Pixels,
}

/// Flags of `wtao display`.
#[derive(Args, Debug, Clone)]
pub struct DisplayArgs {
    /// Design file of the loop (`wtao design --out`): lattices, strokes, crossover.
    #[arg(long, value_name = "FILE.fits")]
    design: PathBuf,
    /// Replay this telemetry file (`wtao simulate`'s telemetry.fits, `wtao run --telemetry`);
    /// the residual RMS comes from a frames.csv beside it. Without it: live, from the streams.
    #[arg(long, value_name = "FILE.fits")]
    telemetry: Option<PathBuf>,
    /// Live: the loop's WFS stream (as `wtao run --wfs`).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name)]
    wfs: Option<String>,
    /// Live: the loop's tweeter command stream (as `wtao run --tweeter`).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name)]
    tweeter: Option<String>,
    /// Live: the loop's woofer command stream (as `wtao run --woofer`).
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name)]
    woofer: Option<String>,
    /// Live: what the WFS stream carries (as `wtao run --input`).
    #[arg(long, value_enum, default_value = "slopes")]
    input: InputArg,
    /// Live: the loop's name (`wtao run --name`) for its state and the buttons.
    #[arg(long, value_name = "NAME", value_parser = crate::stream_name, default_value = "wtao")]
    name: String,
    /// Port on 127.0.0.1 (0: one the system picks; the URL is printed).
    #[arg(long, default_value_t = 0)]
    port: u16,
}

/// The page's assets, embedded in the binary: (name, content type, bytes).
const ASSETS: [(&str, &str, &[u8]); 5] = [
    (
        "display.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../assets/display/display.js"),
    ),
    (
        "display.css",
        "text/css; charset=utf-8",
        include_bytes!("../assets/display/display.css"),
    ),
    (
        "uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../assets/display/uPlot.iife.min.js"),
    ),
    (
        "uPlot.min.css",
        "text/css; charset=utf-8",
        include_bytes!("../assets/display/uPlot.min.css"),
    ),
    (
        "LICENSE-uPlot.txt",
        "text/plain; charset=utf-8",
        include_bytes!("../assets/display/LICENSE-uPlot.txt"),
    ),
];
const INDEX: &str = include_str!("../assets/display/index.html");

/// How often the loop's status is asked for (its socket serves between frames).
const STATUS_EVERY: Duration = Duration::from_millis(500);
/// How long the stream poller waits at most for the loop's next frame.
const POLL_WAIT: Duration = Duration::from_millis(100);
/// Frames the poller may hand over between two page updates before it drops them.
const HANDOVER: usize = 4096;

/// A live loop: the poller's frames, the trace they make, the loop's last status.
struct Live {
    frames: Mutex<LiveTrace>,
    status: Mutex<Result<Status, String>>,
    socket: PathBuf,
    /// Frames the page never asked for in time (the hand-over was full).
    overflow: AtomicU64,
    torn: AtomicU64,
    poll_error: Mutex<Option<String>>,
    streams: [String; 3],
}

struct LiveTrace {
    trace: Trace,
    last: Option<Frame>,
    rx: Receiver<Frame>,
}

enum Source {
    Replay { replay: Box<Replay>, path: PathBuf },
    Live(Arc<Live>),
}

struct App {
    design: Arc<DisplayDesign>,
    design_path: PathBuf,
    source: Source,
    /// Confirmations issued to the page and not yet redeemed.
    confirmations: Mutex<Confirmations>,
}

/// `GET /api/info`.
#[derive(serde::Serialize)]
struct Info<'a> {
    mode: &'static str,
    version: &'static str,
    design: String,
    /// The telemetry file, or the three stream names (wfs, tweeter, woofer) and the loop's name.
    source: String,
    /// Replay: frames in the file.
    frames: Option<usize>,
    /// Replay: rows the telemetry writer dropped.
    dropped: Option<u64>,
    /// Whether the residual RMS is known (replay with frames.csv).
    residual_known: bool,
    geometry: &'a Geometry,
}

/// `GET /api/update`: the library's update and, live, the loop's state.
#[derive(serde::Serialize)]
struct PageUpdate {
    #[serde(flatten)]
    update: Update,
    status: Option<Status>,
    status_error: Option<String>,
    /// Live: frames the display dropped (the page asked too slowly) and torn copies skipped.
    display_overflow: u64,
    display_torn: u64,
}

#[derive(serde::Deserialize)]
struct UpdateQuery {
    index: Option<usize>,
}

fn error(code: StatusCode, message: impl Into<String>) -> Response {
    (
        code,
        axum::Json(serde_json::json!({ "error": message.into() })),
    )
        .into_response()
}

async fn index() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        INDEX,
    )
        .into_response()
}

async fn asset(axum::extract::Path(name): axum::extract::Path<String>) -> Response {
    match ASSETS.iter().find(|(n, _, _)| *n == name) {
        Some((_, kind, bytes)) => ([(header::CONTENT_TYPE, *kind)], *bytes).into_response(),
        None => error(StatusCode::NOT_FOUND, format!("no asset {name}")),
    }
}

async fn info(State(app): State<Arc<App>>) -> Response {
    let (mode, source, frames, dropped, residual_known) = match &app.source {
        Source::Replay { replay, path } => (
            "replay",
            path.display().to_string(),
            Some(replay.len()),
            Some(replay.dropped),
            replay.residual_known,
        ),
        Source::Live(l) => (
            "live",
            format!(
                "streams {} (wfs), {} (tweeter), {} (woofer) in {}; loop {}",
                l.streams[0],
                l.streams[1],
                l.streams[2],
                shm_dir().display(),
                l.socket.display()
            ),
            None,
            None,
            false,
        ),
    };
    axum::Json(Info {
        mode,
        version: env!("CARGO_PKG_VERSION"),
        design: app.design_path.display().to_string(),
        source,
        frames,
        dropped,
        residual_known,
        geometry: app.design.geometry(),
    })
    .into_response()
}

/// The update at `index` (replay; default the last frame) or the latest (live).
fn page_update(app: &App, index: Option<usize>) -> Result<PageUpdate, Response> {
    match &app.source {
        Source::Replay { replay, .. } => {
            let k = index.unwrap_or(replay.len() - 1);
            let update = replay
                .update(k)
                .map_err(|e| error(StatusCode::BAD_REQUEST, e.to_string()))?;
            Ok(PageUpdate {
                update,
                status: None,
                status_error: None,
                display_overflow: 0,
                display_torn: 0,
            })
        }
        Source::Live(live) => {
            let mut guard = live.frames.lock().unwrap_or_else(|e| e.into_inner());
            let LiveTrace { trace, last, rx } = &mut *guard;
            while let Ok(f) = rx.try_recv() {
                trace
                    .push(&f)
                    .map_err(|e| error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
                *last = Some(f);
            }
            let Some(f) = last.as_ref() else {
                let why = live
                    .poll_error
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .clone()
                    .unwrap_or_else(|| "no frame from the loop yet".into());
                return Err(error(StatusCode::SERVICE_UNAVAILABLE, why));
            };
            let update = trace
                .update(trace.len() - 1, f)
                .map_err(|e| error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
            let (status, status_error) =
                match &*live.status.lock().unwrap_or_else(|e| e.into_inner()) {
                    Ok(s) => (Some(s.clone()), None),
                    Err(e) => (None, Some(e.clone())),
                };
            Ok(PageUpdate {
                update,
                status,
                status_error,
                display_overflow: live.overflow.load(Ordering::Relaxed),
                display_torn: live.torn.load(Ordering::Relaxed),
            })
        }
    }
}

async fn update(State(app): State<Arc<App>>, Query(q): Query<UpdateQuery>) -> Response {
    let result = tokio::task::spawn_blocking(move || page_update(&app, q.index)).await;
    match result {
        Ok(Ok(u)) => ([(header::CACHE_CONTROL, "no-store")], axum::Json(u)).into_response(),
        Ok(Err(r)) => r,
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

fn refusal(r: Refusal) -> Response {
    error(
        StatusCode::from_u16(r.status).unwrap_or(StatusCode::BAD_REQUEST),
        r.message,
    )
}

/// Checks every request against the display's [`Guard`] before it is served, and marks every
/// reply as not to be framed, sniffed or referred (the URL holds the secret).
async fn guarded(
    State(guard): State<Arc<Guard>>,
    request: axum::extract::Request,
    next: Next,
) -> Response {
    let headers = request.headers();
    // A header that is not text is kept as a value no rule accepts.
    let get = |name: &str| headers.get(name).map(|v| v.to_str().unwrap_or("\u{fffd}"));
    let head = Head {
        method: request.method().as_str(),
        path: request.uri().path(),
        host: get(header::HOST.as_str()),
        authority: request.uri().authority().map(|a| a.as_str()),
        origin: get(header::ORIGIN.as_str()),
        fetch_site: get("sec-fetch-site"),
        content_type: get(header::CONTENT_TYPE.as_str()),
        token: get(TOKEN_HEADER),
    };
    if let Err(r) = guard.check(&head) {
        return refusal(r);
    }
    let mut reply = next.run(request).await;
    let h = reply.headers_mut();
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static("frame-ancestors 'none'"),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    reply
}

/// `POST /api/ctl`: a request that acts on the loop is answered first with a confirmation
/// (`{"question", "nonce"}`) and carried out only when posted again with `"confirm": nonce`.
async fn ctl(State(app): State<Arc<App>>, body: Bytes) -> Response {
    let Source::Live(live) = &app.source else {
        return error(
            StatusCode::BAD_REQUEST,
            "a replay has no loop to control: start wtao display without --telemetry",
        );
    };
    let post = match parse_ctl(&body) {
        Ok(p) => p,
        Err(r) => return refusal(r),
    };
    if acts(&post.request) {
        let mut pending = app.confirmations.lock().unwrap_or_else(|e| e.into_inner());
        match &post.confirm {
            None => {
                return match pending.ask(&post.request) {
                    Ok(nonce) => axum::Json(serde_json::json!({
                        "ok": false,
                        "question": question(&post.request),
                        "nonce": nonce,
                    }))
                    .into_response(),
                    Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
                };
            }
            Some(nonce) => {
                if let Err(r) = pending.redeem(nonce, &post.request) {
                    return refusal(r);
                }
            }
        }
    }
    let request = post.request;
    let socket = live.socket.clone();
    let reply: Result<Reply, String> = tokio::task::spawn_blocking(move || {
        send(&socket, &request, Duration::from_secs(30)).map_err(|e| e.to_string())
    })
    .await
    .unwrap_or_else(|e| Err(e.to_string()));
    match reply {
        Ok(r) => {
            if let Some(s) = &r.status {
                *live.status.lock().unwrap_or_else(|e| e.into_inner()) = Ok(s.clone());
            }
            axum::Json(r).into_response()
        }
        Err(e) => error(StatusCode::BAD_GATEWAY, e),
    }
}

/// The router over `app`, every route behind `guard`; no CORS layer: no other origin reads a
/// reply.
fn router(app: Arc<App>, guard: Arc<Guard>) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/assets/{name}", get(asset))
        .route("/api/info", get(info))
        .route("/api/update", get(update))
        .route("/api/ctl", post(ctl))
        .layer(DefaultBodyLimit::max(MAX_BODY))
        .with_state(app)
        .layer(axum::middleware::from_fn_with_state(guard, guarded))
}

/// Reads the streams as the loop writes them and hands the frames over, until `stop`.
fn poll_streams(
    mut streams: LiveStreams,
    tx: SyncSender<Frame>,
    live: Arc<Live>,
    stop: &AtomicBool,
) {
    while !stop.load(Ordering::Relaxed) {
        match streams.poll() {
            Ok(Some(f)) => {
                if let Err(TrySendError::Full(_)) = tx.try_send(f) {
                    live.overflow.fetch_add(1, Ordering::Relaxed);
                }
                live.torn.store(streams.torn, Ordering::Relaxed);
            }
            Ok(None) => {
                if let Err(e) = streams.wait(POLL_WAIT) {
                    *live.poll_error.lock().unwrap_or_else(|e| e.into_inner()) =
                        Some(e.to_string());
                    std::thread::sleep(POLL_WAIT);
                }
            }
            Err(e) => {
                *live.poll_error.lock().unwrap_or_else(|e| e.into_inner()) = Some(e.to_string());
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

/// Asks the loop for its status every [`STATUS_EVERY`], until `stop`.
fn poll_status(live: Arc<Live>, stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        let s = send(&live.socket, &Request::Status, Duration::from_secs(2))
            .map_err(|e| e.to_string())
            .and_then(|r| r.status.ok_or(r.message));
        *live.status.lock().unwrap_or_else(|e| e.into_inner()) = s;
        std::thread::sleep(STATUS_EVERY);
    }
}

fn build(args: &DisplayArgs, stop: &Arc<AtomicBool>) -> Result<App, Failure> {
    for (flag, path) in [
        ("--design", Some(&args.design)),
        ("--telemetry", args.telemetry.as_ref()),
    ] {
        if let Some(p) = path.filter(|p| !p.is_file()) {
            return Err(Failure::Usage(format!(
                "{flag} {}: no such file (give a FITS file written by wtao)",
                p.display()
            )));
        }
    }
    let design = Arc::new(DisplayDesign::read(&args.design).map_err(|e| {
        let f = Failure::from(e);
        let text = format!("--design: {}", f.message());
        match f {
            Failure::Usage(_) => Failure::Usage(text),
            Failure::Runtime(_) => Failure::Runtime(text),
        }
    })?);
    let source = match &args.telemetry {
        Some(path) => {
            if let Some(flag) = [
                ("--wfs", args.wfs.is_some()),
                ("--tweeter", args.tweeter.is_some()),
                ("--woofer", args.woofer.is_some()),
            ]
            .into_iter()
            .find_map(|(f, given)| given.then_some(f))
            {
                return Err(Failure::Usage(format!(
                    "{flag} is for a live loop: give either --telemetry FILE or --wfs, --tweeter \
                     and --woofer"
                )));
            }
            let csv = path.with_file_name("frames.csv");
            let csv = csv.is_file().then_some(csv);
            Source::Replay {
                replay: Box::new(Replay::read(path, design.clone(), csv.as_deref())?),
                path: path.clone(),
            }
        }
        None => {
            let names = match (&args.wfs, &args.tweeter, &args.woofer) {
                (Some(a), Some(b), Some(c)) => [a.clone(), b.clone(), c.clone()],
                _ => {
                    return Err(Failure::Usage(
                        "give --telemetry FILE.fits to replay, or --wfs, --tweeter and --woofer \
                         (the streams of `wtao run`) to show a running loop"
                            .into(),
                    ));
                }
            };
            let camera = match args.input {
                InputArg::Slopes => None,
                InputArg::Pixels => Some(design.camera().clone()),
            };
            let streams = LiveStreams::attach(
                shm_dir(),
                [&names[0], &names[1], &names[2]],
                &design,
                camera,
            )?;
            let (tx, rx) = sync_channel(HANDOVER);
            let live = Arc::new(Live {
                frames: Mutex::new(LiveTrace {
                    trace: Trace::new(design.clone(), Some(LIVE_FRAMES)),
                    last: None,
                    rx,
                }),
                status: Mutex::new(Err("no status yet".into())),
                socket: socket_path(shm_dir(), &args.name),
                overflow: AtomicU64::new(0),
                torn: AtomicU64::new(0),
                poll_error: Mutex::new(None),
                streams: names,
            });
            let (l, s) = (live.clone(), stop.clone());
            spawn("wtao-display-streams", move || {
                poll_streams(streams, tx, l, &s)
            })?;
            let (l, s) = (live.clone(), stop.clone());
            spawn("wtao-display-status", move || poll_status(l, &s))?;
            Source::Live(live)
        }
    };
    Ok(App {
        design,
        design_path: args.design.clone(),
        source,
        confirmations: Mutex::new(Confirmations::default()),
    })
}

fn spawn(name: &str, f: impl FnOnce() + Send + 'static) -> Result<(), Failure> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map(|_| ())
        .map_err(|e| Failure::Runtime(format!("could not start a thread: {e}")))
}

pub fn display(args: &DisplayArgs) -> Result<(), Failure> {
    let stop = Arc::new(AtomicBool::new(false));
    let app = Arc::new(build(args, &stop)?);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Failure::Runtime(format!("could not start the server: {e}")))?;
    let result = runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(("127.0.0.1", args.port))
            .await
            .map_err(|e| {
                Failure::Usage(format!(
                    "--port {}: cannot listen on 127.0.0.1:{} ({e}); give another port, or 0 for \
                     one the system picks",
                    args.port, args.port
                ))
            })?;
        let addr = listener
            .local_addr()
            .map_err(|e| Failure::Runtime(e.to_string()))?;
        match &app.source {
            Source::Replay { replay, path } => eprintln!(
                "wtao display: replaying {} ({} frames){}",
                path.display(),
                replay.len(),
                if replay.residual_known {
                    ", residual RMS from the frames.csv beside it"
                } else {
                    ""
                }
            ),
            Source::Live(l) => eprintln!(
                "wtao display: live from {}, {}, {} in {} (loop {})",
                l.streams[0],
                l.streams[1],
                l.streams[2],
                shm_dir().display(),
                args.name
            ),
        }
        let secret = wtao::live::web::random_secret()
            .map_err(|e| Failure::Runtime(format!("no random secret from the kernel: {e}")))?;
        let guard = Arc::new(Guard::new(addr.port(), secret));
        // The secret is in the URL, as Jupyter prints it: only who reads this line (the
        // operator's terminal) can drive the loop through the page.
        println!("wtao display: http://{addr}/?token={}", guard.secret());
        use std::io::Write;
        let _ = std::io::stdout().flush();
        axum::serve(listener, router(app, guard))
            .await
            .map_err(|e| Failure::Runtime(format!("the server stopped: {e}")))
    });
    stop.store(true, Ordering::Relaxed);
    result
}
