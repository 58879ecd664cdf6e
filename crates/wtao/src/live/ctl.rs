//! `wtao ctl`: talking to a running loop through a Unix socket.
//!
//! The socket is `<stream directory>/<loop name>.ctl.sock` ([`socket_path`]; the loop's name is
//! `wtao run --name`, "wtao" by default). A client connects, writes one JSON [`Request`] on one
//! line, and reads one JSON [`Reply`] line back:
//!
//! ```text
//! → {"cmd":"gain","tweeter":0.3,"woofer":null}
//! ← {"ok":true,"message":"gain 0.3, woofer 0.3 (closed-loop spectral radius 0.8412)","status":{…}}
//! ```
//!
//! The socket's thread serves one request at a time and never blocks the loop: requests reach
//! the loop thread through a channel that it reads between frames (and while it waits for
//! frames), so they take effect on a frame boundary. A gain or leak change is checked for
//! closed-loop stability and folded into a new controller on the socket's thread; the loop then
//! swaps it in between two frames, keeping its state (no bump). An unstable one is refused with
//! the spectral radius that says so.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;
use std::time::Duration;

use super::Status;
use crate::control::law::Gains;
use crate::rtc::{RtController, RtDesign, RtOptions, Strokes};
use crate::{Error, Result};

/// A request to a running loop.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "cmd", rename_all = "lowercase")]
pub enum Request {
    /// Counters, state, gains and latency.
    Status,
    /// Open the loop: the mirrors hold their commands.
    Open,
    /// Close the loop.
    Close,
    /// New gains: tweeter, and woofer (the tweeter's when absent).
    Gain {
        /// Tweeter gain g_t.
        tweeter: f64,
        /// Woofer gain g_w.
        woofer: Option<f64>,
    },
    /// New leaks: tweeter, and woofer (the tweeter's when absent).
    Leak {
        /// Tweeter leak γ_t.
        tweeter: f64,
        /// Woofer leak γ_w.
        woofer: Option<f64>,
    },
    /// Flatten both mirrors (the controller's state to zero).
    Zero,
    /// Record reference slopes over `frames` frames (loop open); subtracted from then on.
    Reference {
        /// Frames averaged.
        frames: usize,
    },
    /// Stop the loop, as SIGINT does.
    Stop,
}

/// The loop's answer.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Reply {
    /// Whether the request was carried out.
    pub ok: bool,
    /// What was done, or why not.
    pub message: String,
    /// The loop's status after the request.
    pub status: Option<Status>,
}

impl Reply {
    pub(super) fn done(message: impl Into<String>, status: Status) -> Reply {
        Reply {
            ok: true,
            message: message.into(),
            status: Some(status),
        }
    }

    pub(super) fn refused(message: impl Into<String>) -> Reply {
        Reply {
            ok: false,
            message: message.into(),
            status: None,
        }
    }
}

/// The socket of loop `name` in the stream directory `dir`.
pub fn socket_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.ctl.sock"))
}

/// Sends `request` to the loop at `socket` and waits up to `timeout` for its reply.
pub fn send(socket: &Path, request: &Request, timeout: Duration) -> Result<Reply> {
    let io = |e: std::io::Error| Error::Io {
        path: socket.to_path_buf(),
        source: e,
    };
    let mut s = UnixStream::connect(socket).map_err(|e| Error::Io {
        path: socket.to_path_buf(),
        source: std::io::Error::new(
            e.kind(),
            format!("{e}: no loop is listening (is `wtao run` running with this --name?)"),
        ),
    })?;
    s.set_read_timeout(Some(timeout)).map_err(io)?;
    let line = serde_json::to_string(request).map_err(|e| Error::Thread(e.to_string()))?;
    writeln!(s, "{line}").map_err(io)?;
    let mut reply = String::new();
    BufReader::new(s).read_line(&mut reply).map_err(io)?;
    serde_json::from_str(&reply).map_err(|e| {
        Error::Thread(format!(
            "the loop's reply {reply:?} is not a wtao ctl reply: {e}"
        ))
    })
}

/// What the loop thread is asked to do between frames.
pub(super) enum Action {
    Request(Request),
    /// A re-tuned controller to continue the loop with.
    Swap(Box<RtController>),
}

/// One message to the loop thread, with where its reply goes.
pub(super) struct Message {
    pub action: Action,
    pub reply: Sender<Reply>,
}

/// The socket's thread: owns what a re-tune needs.
pub(super) struct Server {
    pub design: RtDesign,
    pub strokes: Strokes,
    pub options: RtOptions,
    pub gains: Gains,
    /// The loop thread's frame time-out: how long a request may wait for a frame boundary.
    pub patience: Duration,
}

impl Server {
    /// Binds `path` (removing a stale socket nobody listens on) and serves until `stop`.
    pub fn start(
        self,
        path: &Path,
        to_loop: Sender<Message>,
        stop: Arc<AtomicBool>,
    ) -> Result<JoinHandle<()>> {
        let io = |e: std::io::Error| Error::Io {
            path: path.to_path_buf(),
            source: e,
        };
        if path.exists() {
            if UnixStream::connect(path).is_ok() {
                return Err(Error::invalid(
                    "--name",
                    path.display(),
                    "is the socket of a loop that is running: give this loop another name",
                ));
            }
            std::fs::remove_file(path).map_err(io)?;
        }
        let listener = UnixListener::bind(path).map_err(io)?;
        listener.set_nonblocking(true).map_err(io)?;
        let path = path.to_path_buf();
        std::thread::Builder::new()
            .name("wtao-ctl".into())
            .spawn(move || {
                let mut server = self;
                while !stop.load(Ordering::Relaxed) {
                    match listener.accept() {
                        Ok((conn, _)) => server.serve(conn, &to_loop),
                        Err(_) => std::thread::sleep(Duration::from_millis(20)),
                    }
                }
                let _ = std::fs::remove_file(&path);
            })
            .map_err(|e| Error::Thread(format!("could not start the ctl socket's thread: {e}")))
    }

    fn serve(&mut self, conn: UnixStream, to_loop: &Sender<Message>) {
        let _ = conn.set_nonblocking(false);
        let _ = conn.set_read_timeout(Some(Duration::from_secs(5)));
        let mut line = String::new();
        let mut reader = BufReader::new(&conn);
        if reader.read_line(&mut line).is_err() {
            return;
        }
        let reply = match serde_json::from_str::<Request>(&line) {
            Err(e) => Reply::refused(format!("not a wtao ctl request: {e}")),
            Ok(req) => self.handle(req, to_loop),
        };
        let text = serde_json::to_string(&reply).unwrap_or_default();
        let _ = writeln!(&conn, "{text}");
    }

    fn handle(&mut self, req: Request, to_loop: &Sender<Message>) -> Reply {
        let retune = match req {
            Request::Gain { tweeter, woofer } => Some(Gains {
                gain_tweeter: tweeter,
                gain_woofer: woofer.unwrap_or(tweeter),
                ..self.gains
            }),
            Request::Leak { tweeter, woofer } => Some(Gains {
                gamma_tweeter: tweeter,
                gamma_woofer: woofer.unwrap_or(tweeter),
                ..self.gains
            }),
            _ => None,
        };
        let Some(gains) = retune else {
            return self.ask(Action::Request(req), to_loop, self.patience);
        };
        // A design's per-mode gains keep their shape: scaled by the common gains' change.
        let ratio = |new: f64, old: f64| if old > 0.0 { new / old } else { 1.0 };
        let d = self.design.gains;
        let modal = self.design.modal_gains.as_ref().map(|m| {
            m.scaled(
                ratio(gains.gain_tweeter, d.gain_tweeter),
                ratio(gains.gain_woofer, d.gain_woofer),
            )
        });
        let built = RtController::with_modal_gains(
            &self.design.matrices,
            gains,
            modal.as_ref(),
            self.strokes.clone(),
            self.options,
        );
        match built {
            Err(e) => Reply::refused(format!("refused: {e}")),
            Ok(c) => {
                let radius = match c.stability() {
                    crate::rtc::Stability::Stable { radius } => format!("{radius:.6}"),
                    _ => "not analysed".into(),
                };
                let reply = self.ask(Action::Swap(Box::new(c)), to_loop, self.patience);
                if reply.ok {
                    self.gains = gains;
                    let per_mode = if modal.is_some() {
                        " (the design's per-mode gains scaled with them)"
                    } else {
                        ""
                    };
                    Reply {
                        message: format!(
                            "gain {}, woofer {}{per_mode}; leak {}, woofer {} (closed-loop spectral radius {radius})",
                            gains.gain_tweeter,
                            gains.gain_woofer,
                            gains.gamma_tweeter,
                            gains.gamma_woofer
                        ),
                        ..reply
                    }
                } else {
                    reply
                }
            }
        }
    }

    fn ask(&self, action: Action, to_loop: &Sender<Message>, patience: Duration) -> Reply {
        let (tx, rx): (Sender<Reply>, Receiver<Reply>) = channel();
        if to_loop.send(Message { action, reply: tx }).is_err() {
            return Reply::refused("the loop has stopped");
        }
        // A reference recording takes its frames: wait for them too.
        rx.recv_timeout(patience + Duration::from_secs(60))
            .unwrap_or_else(|_| Reply::refused("the loop did not answer"))
    }
}
