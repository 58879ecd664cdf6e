//! `wtao ctl` while a calibration runs: the loop's socket protocol ([`crate::live::ctl`]: one
//! JSON [`Request`] line in, one [`Reply`] line out, at `<stream dir>/<name>.ctl.sock`), of
//! which a calibration answers `status` (its progress) and `stop` (as SIGINT: both mirrors
//! flat, nothing written); every other request is refused while it runs. As the loop's socket,
//! it is its owner's alone (mode 0600) and reads one line of at most
//! [`crate::live::ctl::MAX_LINE`] bytes ([`crate::live::ctl::parse_request`]).

use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::live::Status;
use crate::live::ctl::{self, Reply, Request, parse_request};
use crate::{Error, Result};

/// What the calibration shares with its socket's thread (atomics: the frame loop takes no lock).
#[derive(Debug, Default)]
pub(crate) struct Shared {
    pub frames: AtomicU64,
    pub total: AtomicU64,
    pub missed: AtomicU64,
    pub cnt0: AtomicU64,
    pub attached: AtomicBool,
    /// Set by `wtao ctl stop`.
    pub stop: AtomicBool,
    /// Set when the calibration ends: the thread removes the socket and returns.
    pub ended: AtomicBool,
}

impl Shared {
    fn reply(&self, request: Request) -> Reply {
        let frames = self.frames.load(Ordering::Relaxed);
        let total = self.total.load(Ordering::Relaxed);
        let status = Status {
            frames,
            missed: self.missed.load(Ordering::Relaxed),
            cnt0: self.cnt0.load(Ordering::Relaxed),
            attached: self.attached.load(Ordering::Relaxed),
            closed: false,
            ..Status::default()
        };
        let progress = if total > 0 {
            format!("calibrating: frame {frames} of {total}")
        } else {
            format!("calibrating: frame {frames} (measuring the settling time)")
        };
        match request {
            Request::Status => Reply {
                ok: true,
                message: progress,
                status: Some(status),
            },
            Request::Stop => {
                self.stop.store(true, Ordering::Relaxed);
                Reply {
                    ok: true,
                    message: "stopping the calibration: both mirrors flat, nothing written".into(),
                    status: Some(status),
                }
            }
            other => Reply {
                ok: false,
                message: format!(
                    "a calibration is running ({progress}): it answers status and stop only, \
                     not {}",
                    serde_json::to_string(&other).unwrap_or_default()
                ),
                status: None,
            },
        }
    }
}

/// Binds `path` (refusing one a running loop listens on, removing a stale one) and answers
/// until `shared.ended`.
pub(crate) fn start(path: &Path, shared: Arc<Shared>) -> Result<JoinHandle<()>> {
    let io = |e: std::io::Error| Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    if path.exists() {
        if UnixStream::connect(path).is_ok() {
            return Err(Error::invalid(
                "--name",
                path.display(),
                "is the socket of a loop that is running: give this calibration another name",
            ));
        }
        std::fs::remove_file(path).map_err(io)?;
    }
    let listener = UnixListener::bind(path).map_err(io)?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).map_err(io)?;
    listener.set_nonblocking(true).map_err(io)?;
    let path: PathBuf = path.to_path_buf();
    std::thread::Builder::new()
        .name("wtao-calibrate-ctl".into())
        .spawn(move || {
            while !shared.ended.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((conn, _)) => serve(&conn, &shared),
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
            let _ = std::fs::remove_file(&path);
        })
        .map_err(|e| Error::Thread(format!("could not start the ctl socket's thread: {e}")))
}

/// One client, as the loop's socket serves it: its own user or root only, one bounded line
/// within ctl's deadline (so no client holds a stop back by more than that), one reply.
fn serve(conn: &UnixStream, shared: &Shared) {
    let _ = conn.set_nonblocking(false);
    if !ctl::authorised(conn) {
        return;
    }
    let Some(line) = ctl::read_line(conn) else {
        return;
    };
    let reply = match parse_request(&line) {
        Err(e) => Reply::refused(e),
        Ok(req) => shared.reply(req),
    };
    ctl::answer(conn, &reply);
}
