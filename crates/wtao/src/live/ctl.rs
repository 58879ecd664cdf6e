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
//! Each client is served on its own thread (at most [`MAX_CLIENTS`] at once; more are told the
//! loop is busy), so no client delays another's `status` or `stop`; none blocks the loop:
//! requests reach the loop thread through a channel that it reads between frames (and while it
//! waits for frames), so they take effect on a frame boundary. A gain or leak change is checked
//! for closed-loop stability and folded into a new controller on the client's thread; the loop
//! then swaps it in between two frames, keeping its state (no bump). An unstable one is refused
//! with the spectral radius that says so.
//!
//! **Bounds** (issue 24, class 6): a client has [`REQUEST_DEADLINE`] to send its whole request
//! line of at most [`MAX_LINE`] bytes, else it is disconnected; a `reference` asks for 1 to
//! [`MAX_REFERENCE_FRAMES`] frames ([`parse_request`]); [`send`] buffers at most [`MAX_REPLY`]
//! bytes of reply.
//!
//! **Who may ask.** The socket is made 0600, and a client whose process runs as another user
//! than the loop's (root excepted) is refused (its `SO_PEERCRED` uid); the loop removes its
//! socket when it ends only if the path still holds the socket it made.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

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
    /// New per-mode gains from a FITS file with `GAIN_MODES_T` and `GAIN_MODES_W` (a design
    /// file of `wtao identify --apply`, say): swapped in between two frames after the design's
    /// stability check, the common gains kept for `gain` to scale them by.
    Gains {
        /// The file, as the loop's process sees it (an absolute path).
        file: PathBuf,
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

    pub(crate) fn refused(message: impl Into<String>) -> Reply {
        Reply {
            ok: false,
            message: message.into(),
            status: None,
        }
    }
}

/// Longest request line a client may send, its newline included (a request is under 100 bytes).
pub const MAX_LINE: usize = 4096;
/// Longest reply [`send`] buffers (a status is about 1 KiB).
pub const MAX_REPLY: usize = 1 << 16;
/// Most frames one `reference` request may average (100 s at 1 kHz).
pub const MAX_REFERENCE_FRAMES: usize = 100_000;
/// Clients served at once; one more is answered that the loop is busy.
pub const MAX_CLIENTS: usize = 16;
/// How long a client has to send its whole request line.
pub const REQUEST_DEADLINE: Duration = Duration::from_millis(500);

/// The socket of loop `name` in the stream directory `dir` (`name` is checked by
/// [`crate::io::stream::check_name`] where it is given).
pub fn socket_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.ctl.sock"))
}

/// One request line (at most [`MAX_LINE`] bytes, JSON, trailing newline optional), with its
/// counts in bounds: a `reference` of 1 to [`MAX_REFERENCE_FRAMES`] frames.
pub fn parse_request(line: &[u8]) -> std::result::Result<Request, String> {
    if line.len() > MAX_LINE {
        return Err(format!(
            "a request line of {} bytes or more: at most {MAX_LINE}",
            line.len()
        ));
    }
    let request: Request =
        serde_json::from_slice(line).map_err(|e| format!("not a wtao ctl request: {e}"))?;
    if let Request::Reference { frames } = request
        && !(1..=MAX_REFERENCE_FRAMES).contains(&frames)
    {
        return Err(format!(
            "reference frames = {frames}: must be 1 to {MAX_REFERENCE_FRAMES}"
        ));
    }
    Ok(request)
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
    s.set_write_timeout(Some(timeout)).map_err(io)?;
    let line = serde_json::to_string(request).map_err(|e| Error::Thread(e.to_string()))?;
    writeln!(s, "{line}").map_err(io)?;
    let mut reply = String::new();
    BufReader::new(s.take(MAX_REPLY as u64))
        .read_line(&mut reply)
        .map_err(io)?;
    if !reply.ends_with('\n') && reply.len() >= MAX_REPLY {
        return Err(Error::Thread(format!(
            "the loop's reply is longer than {MAX_REPLY} bytes: not a wtao ctl reply"
        )));
    }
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

/// What a re-tune needs; shared by the clients' threads (a re-tune holds it while it builds).
pub(super) struct Server {
    pub design: RtDesign,
    pub strokes: Strokes,
    pub options: RtOptions,
    pub gains: Gains,
    /// The loop thread's frame time-out: how long a request may wait for a frame boundary.
    pub patience: Duration,
}

/// The uid of the process at the other end of `conn` (`SO_PEERCRED`).
fn peer_uid(conn: &UnixStream) -> Option<u32> {
    // SAFETY: ucred is plain data; zero is a valid value.
    let mut cred: libc::ucred = unsafe { std::mem::zeroed() };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: getsockopt writes at most `len` bytes into `cred`, a live local.
    let r = unsafe {
        libc::getsockopt(
            conn.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&mut cred as *mut libc::ucred).cast(),
            &mut len,
        )
    };
    (r == 0).then_some(cred.uid)
}

/// Whether a client of uid `uid` may drive this loop: the loop's own user, or root.
/// Whether the client of `conn` may drive the loop (its own user or root); a refused one is told
/// why. Every socket that drives mirrors (the loop's, `wtao calibrate`'s) asks this first.
pub(crate) fn authorised(conn: &UnixStream) -> bool {
    let ok = may_drive(peer_uid(conn));
    if !ok {
        answer(
            conn,
            &Reply::refused("refused: this loop takes requests from its own user only"),
        );
    }
    ok
}

fn may_drive(uid: Option<u32>) -> bool {
    // SAFETY: geteuid has no preconditions.
    let own = unsafe { libc::geteuid() };
    uid.is_some_and(|u| u == own || u == 0)
}

/// Reads one request line from `conn` within [`REQUEST_DEADLINE`] and [`MAX_LINE`] bytes. `None`
/// when the client is too slow or closes first.
pub(crate) fn read_line(conn: &UnixStream) -> Option<Vec<u8>> {
    let deadline = Instant::now() + REQUEST_DEADLINE;
    let mut line = Vec::with_capacity(256);
    let mut chunk = [0u8; 512];
    loop {
        let left = deadline.checked_duration_since(Instant::now())?;
        conn.set_read_timeout(Some(left.max(Duration::from_millis(1))))
            .ok()?;
        let n = (&*conn).read(&mut chunk).ok()?;
        if n == 0 {
            return (!line.is_empty()).then_some(line);
        }
        let end = chunk[..n].iter().position(|&b| b == b'\n');
        line.extend_from_slice(&chunk[..end.map_or(n, |e| e + 1)]);
        if end.is_some() || line.len() > MAX_LINE {
            return Some(line);
        }
    }
}

pub(crate) fn answer(conn: &UnixStream, reply: &Reply) {
    let text = serde_json::to_string(reply).unwrap_or_default();
    let _ = conn.set_write_timeout(Some(REQUEST_DEADLINE));
    let _ = writeln!(&*conn, "{text}");
}

/// The socket this loop bound: removed at the end only if the path still holds it.
struct Bound {
    path: PathBuf,
    id: (u64, u64),
}

impl Drop for Bound {
    fn drop(&mut self) {
        let ours =
            std::fs::symlink_metadata(&self.path).is_ok_and(|m| (m.dev(), m.ino()) == self.id);
        if ours {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

impl Server {
    /// Binds `path` (removing a stale socket nobody listens on; anything else there is refused)
    /// and serves until `stop`.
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
        if let Ok(m) = std::fs::symlink_metadata(path) {
            if !m.file_type().is_socket() {
                return Err(Error::invalid(
                    "--name",
                    path.display(),
                    "is not a socket (a file or link is there): remove it or give this loop \
                     another name",
                ));
            }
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
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).map_err(io)?;
        let m = std::fs::symlink_metadata(path).map_err(io)?;
        let bound = Bound {
            path: path.to_path_buf(),
            id: (m.dev(), m.ino()),
        };
        listener.set_nonblocking(true).map_err(io)?;
        let patience = self.patience;
        let shared = Arc::new(Mutex::new(self));
        std::thread::Builder::new()
            .name("wtao-ctl".into())
            .spawn(move || {
                let _bound = bound;
                let clients = Arc::new(AtomicUsize::new(0));
                while !stop.load(Ordering::Relaxed) {
                    match listener.accept() {
                        Ok((conn, _)) => accept(conn, &shared, &to_loop, &clients, patience),
                        Err(_) => std::thread::sleep(Duration::from_millis(10)),
                    }
                }
            })
            .map_err(|e| Error::Thread(format!("could not start the ctl socket's thread: {e}")))
    }
}

/// Serves one client on a thread of its own, or refuses it (another user; too many clients).
fn accept(
    conn: UnixStream,
    shared: &Arc<Mutex<Server>>,
    to_loop: &Sender<Message>,
    clients: &Arc<AtomicUsize>,
    patience: Duration,
) {
    let _ = conn.set_nonblocking(false);
    if !authorised(&conn) {
        return;
    }
    if clients.fetch_add(1, Ordering::AcqRel) >= MAX_CLIENTS {
        clients.fetch_sub(1, Ordering::AcqRel);
        answer(
            &conn,
            &Reply::refused(format!(
                "busy: {MAX_CLIENTS} clients are connected; try again"
            )),
        );
        return;
    }
    let (shared, to_loop, done) = (shared.clone(), to_loop.clone(), clients.clone());
    let spawned = std::thread::Builder::new()
        .name("wtao-ctl-client".into())
        .spawn(move || {
            serve(&conn, &shared, &to_loop, patience);
            done.fetch_sub(1, Ordering::AcqRel);
        });
    if spawned.is_err() {
        clients.fetch_sub(1, Ordering::AcqRel);
    }
}

/// One client's request and reply; only a re-tune takes the shared state, so a `status` or
/// `stop` never waits for another client's re-tune.
fn serve(conn: &UnixStream, shared: &Mutex<Server>, to_loop: &Sender<Message>, patience: Duration) {
    let Some(line) = read_line(conn) else {
        return;
    };
    let reply = match parse_request(&line) {
        Err(e) => Reply::refused(e),
        Ok(req @ (Request::Gain { .. } | Request::Leak { .. } | Request::Gains { .. })) => shared
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .handle(req, to_loop),
        Ok(req) => ask(Action::Request(req), to_loop, patience),
    };
    answer(conn, &reply);
}

impl Server {
    fn handle(&mut self, req: Request, to_loop: &Sender<Message>) -> Reply {
        if let Request::Gains { file } = &req {
            return self.swap_modal_gains(file, to_loop);
        }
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
            return ask(Action::Request(req), to_loop, self.patience);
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
                let reply = ask(Action::Swap(Box::new(c)), to_loop, self.patience);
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
}

impl Server {
    /// `gains --file`: the per-mode gains of `file`, checked with the design's matrices, β and
    /// delay at the current leaks and α, swapped in; refused (the loop unchanged) when the file
    /// has none, they do not fit the design's modes, or the loop would be unstable.
    fn swap_modal_gains(&mut self, file: &Path, to_loop: &Sender<Message>) -> Reply {
        let modal = match crate::io::design_file::read_modal_gains(file) {
            Ok(Some(g)) => g,
            Ok(None) => {
                return Reply::refused(format!(
                    "refused: {} has no per-mode gains (GAIN_MODES_T, GAIN_MODES_W)",
                    file.display()
                ));
            }
            Err(e) => return Reply::refused(format!("refused: {e}")),
        };
        let built = RtController::with_modal_gains(
            &self.design.matrices,
            self.gains,
            Some(&modal),
            self.strokes.clone(),
            self.options,
        );
        let c = match built {
            Ok(c) => c,
            Err(e) => return Reply::refused(format!("refused: {e}")),
        };
        let radius = match c.stability() {
            crate::rtc::Stability::Stable { radius } => format!("{radius:.6}"),
            _ => "not analysed".into(),
        };
        let reply = ask(Action::Swap(Box::new(c)), to_loop, self.patience);
        if !reply.ok {
            return reply;
        }
        let message = format!(
            "per-mode gains of {}: {} (closed-loop spectral radius {radius})",
            file.display(),
            modal.describe()
        );
        // A later `gain` scales these, relative to the common gains they came in with.
        self.design.modal_gains = Some(modal);
        self.design.gains = self.gains;
        Reply { message, ..reply }
    }
}

/// Hands `action` to the loop thread and waits for its reply (the loop drops the reply's channel
/// when it stops, which ends the wait at once).
fn ask(action: Action, to_loop: &Sender<Message>, patience: Duration) -> Reply {
    // A reference recording takes its frames: wait for them too.
    let frames = match &action {
        Action::Request(Request::Reference { frames }) => *frames as u32,
        _ => 0,
    };
    let wait = patience.saturating_mul(frames.saturating_add(1)) + Duration::from_secs(60);
    let (tx, rx): (Sender<Reply>, Receiver<Reply>) = channel();
    if to_loop.send(Message { action, reply: tx }).is_err() {
        return Reply::refused("the loop has stopped");
    }
    rx.recv_timeout(wait)
        .unwrap_or_else(|_| Reply::refused("the loop did not answer"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_are_bounded_in_size_and_counts() {
        assert_eq!(parse_request(b"{\"cmd\":\"stop\"}\n"), Ok(Request::Stop));
        let e = parse_request(&[b' '; MAX_LINE + 1]).unwrap_err();
        assert!(e.contains("at most 4096"), "{e}");
        for frames in [0u64, MAX_REFERENCE_FRAMES as u64 + 1, 1_000_000_000_000] {
            let line = format!("{{\"cmd\":\"reference\",\"frames\":{frames}}}");
            let e = parse_request(line.as_bytes()).unwrap_err();
            assert!(e.contains("must be 1 to 100000"), "{frames}: {e}");
        }
        assert!(parse_request(b"{\"cmd\":\"gain\",\"tweeter\":1e999}").is_err());
        assert!(parse_request(b"\xff\xfe").is_err());
    }

    #[test]
    fn the_client_buffers_a_bounded_reply() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fake.ctl.sock");
        let listener = UnixListener::bind(&path).unwrap();
        let server = std::thread::spawn(move || {
            let (mut c, _) = listener.accept().unwrap();
            let mut line = String::new();
            BufReader::new(&c).read_line(&mut line).unwrap();
            // Far more than a reply, without a newline, until the client hangs up.
            let chunk = vec![b'x'; 1 << 16];
            for _ in 0..256 {
                if c.write_all(&chunk).is_err() {
                    break;
                }
            }
        });
        let e = send(&path, &Request::Status, Duration::from_secs(30))
            .unwrap_err()
            .to_string();
        assert!(e.contains("longer than"), "{e}");
        server.join().unwrap();
    }

    #[test]
    fn a_slow_client_is_cut_off_at_the_deadline() {
        let (a, mut b) = UnixStream::pair().unwrap();
        b.write_all(b"{\"cmd\":").unwrap();
        let t = Instant::now();
        assert_eq!(read_line(&a), None);
        assert!(t.elapsed() < REQUEST_DEADLINE * 10);
        b.write_all(b"\"stop\"}\nrest").unwrap();
        assert_eq!(read_line(&a).as_deref(), Some(&b"\"stop\"}\n"[..]));
    }
}
