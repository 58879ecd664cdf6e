//! Who may act through `wtao display`'s HTTP API: the rules every request passes before it is
//! served (issue 24, class 1). The server (`wtao display`) only maps HTTP onto these functions.
//!
//! - **Host.** Every request names `127.0.0.1`, `localhost` or `[::1]` with the display's own port
//!   in its `Host` header, and nothing else: a page of another site that rebinds its DNS name
//!   to 127.0.0.1 sends its own name, and is refused (421).
//! - **Origin.** A request that carries an `Origin` carries the display's own
//!   (`http://127.0.0.1:PORT`, `http://localhost:PORT`, `http://[::1]:PORT`); a
//!   `Sec-Fetch-Site: cross-site` request is refused as well (403). No CORS header is ever sent,
//!   so no other origin can read a reply.
//! - **Secret.** Every `/api/` request carries the run's secret ([`random_secret`], 128 random
//!   bits from the kernel, printed in the URL as `?token=…`, as Jupyter does) in the
//!   [`TOKEN_HEADER`] header; compared in constant time (401). The page and its assets hold no
//!   data and need none.
//! - **Body.** A `POST` has `Content-Type: application/json` (415) and at most [`MAX_BODY`]
//!   bytes; a form or `text/plain` body, which a foreign page can send without a preflight, is
//!   refused before it is read.
//! - **Confirmation.** A request that acts on the loop (open, close, zero, gain, leak) is carried
//!   out only with the single-use nonce the server issued for that exact request less than
//!   [`CONFIRM_TTL`] before ([`Confirmations`]): the first `POST /api/ctl` answers with the
//!   question and a nonce, the page asks the operator, and a second `POST` with `"confirm":
//!   NONCE` acts. A script that skips the page's dialog still needs two requests with the secret.

use std::time::{Duration, Instant};

use super::ctl::Request;

/// The header the page passes the run's secret in.
pub const TOKEN_HEADER: &str = "x-wtao-token";
/// Largest request body accepted (a ctl request is under 100 bytes).
pub const MAX_BODY: usize = 4096;
/// How long a confirmation nonce stays valid.
pub const CONFIRM_TTL: Duration = Duration::from_secs(120);
/// Confirmations waiting at once; the oldest is dropped beyond this.
pub const MAX_PENDING: usize = 16;

/// A request's head, as the guard sees it (header values as sent, `None` when absent).
#[derive(Clone, Copy, Debug, Default)]
pub struct Head<'a> {
    /// `GET`, `POST`, …
    pub method: &'a str,
    /// The path, without the query.
    pub path: &'a str,
    /// `Host`.
    pub host: Option<&'a str>,
    /// The authority of an absolute-form request target (`GET http://HOST/ …`), if any.
    pub authority: Option<&'a str>,
    /// `Origin`.
    pub origin: Option<&'a str>,
    /// `Sec-Fetch-Site`.
    pub fetch_site: Option<&'a str>,
    /// `Content-Type`.
    pub content_type: Option<&'a str>,
    /// [`TOKEN_HEADER`].
    pub token: Option<&'a str>,
}

/// Why a request is refused: the HTTP status and one sentence.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Refusal {
    /// 401, 403, 413, 415, 421.
    pub status: u16,
    /// What was wrong and what is accepted.
    pub message: String,
}

fn refuse(status: u16, message: impl Into<String>) -> Refusal {
    Refusal {
        status,
        message: message.into(),
    }
}

/// 16 bytes from the kernel's random source (`getrandom`), as 32 hex digits.
pub fn random_secret() -> std::io::Result<String> {
    let mut bytes = [0u8; 16];
    let mut filled = 0;
    while filled < bytes.len() {
        // SAFETY: writes at most the remaining length into the array, from `filled` on.
        let n = unsafe {
            libc::getrandom(bytes[filled..].as_mut_ptr().cast(), bytes.len() - filled, 0)
        };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() != std::io::ErrorKind::Interrupted {
                return Err(e);
            }
        } else {
            filled += n as usize;
        }
    }
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Equal bytes, in a time that depends only on the lengths.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The rules of the [module documentation](self) for one display.
#[derive(Clone, Debug)]
pub struct Guard {
    port: u16,
    secret: String,
}

impl Guard {
    /// The guard of a display listening on `port` with the run's `secret`.
    pub fn new(port: u16, secret: String) -> Guard {
        Guard { port, secret }
    }

    /// The run's secret (for the URL the display prints).
    pub fn secret(&self) -> &str {
        &self.secret
    }

    /// The hosts a request may name: the loopback names with the display's port.
    fn own_host(&self, host: &str) -> bool {
        ["127.0.0.1", "localhost", "[::1]"]
            .iter()
            .any(|h| host.eq_ignore_ascii_case(&format!("{h}:{}", self.port)))
    }

    /// Checks one request's head; see the [module documentation](self).
    pub fn check(&self, head: &Head<'_>) -> Result<(), Refusal> {
        let host = head.host.unwrap_or("");
        if !self.own_host(host) || head.authority.is_some_and(|a| !self.own_host(a)) {
            return Err(refuse(
                421,
                format!(
                    "Host {host:?} is not this display's: it answers 127.0.0.1:{p}, localhost:{p} \
                     and [::1]:{p} only",
                    p = self.port
                ),
            ));
        }
        if let Some(origin) = head.origin {
            let own = origin
                .strip_prefix("http://")
                .is_some_and(|h| self.own_host(h));
            if !own {
                return Err(refuse(
                    403,
                    format!("Origin {origin:?} is not this display's page"),
                ));
            }
        }
        if head
            .fetch_site
            .is_some_and(|s| s.eq_ignore_ascii_case("cross-site"))
        {
            return Err(refuse(403, "a request from another site is refused"));
        }
        if !head.path.starts_with("/api/") {
            return Ok(());
        }
        let token = head.token.unwrap_or("").as_bytes();
        if !same_secret(token, self.secret.as_bytes()) {
            return Err(refuse(
                401,
                format!(
                    "the {TOKEN_HEADER} header must hold this run's secret (the token in the URL \
                     wtao display printed)"
                ),
            ));
        }
        if head.method.eq_ignore_ascii_case("POST") {
            let json = head.content_type.is_some_and(|c| {
                c.split(';')
                    .next()
                    .is_some_and(|t| t.trim().eq_ignore_ascii_case("application/json"))
            });
            if !json {
                return Err(refuse(
                    415,
                    format!(
                        "Content-Type {:?}: a POST must be application/json",
                        head.content_type.unwrap_or("")
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// A `POST /api/ctl` body: a [`Request`] and, on the second step, the nonce of its confirmation.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
pub struct CtlPost {
    /// What the page asks the loop.
    #[serde(flatten)]
    pub request: Request,
    /// The nonce [`Confirmations::ask`] gave for this request.
    #[serde(default)]
    pub confirm: Option<String>,
}

/// Parses a `POST /api/ctl` body (at most [`MAX_BODY`] bytes, one JSON object) and checks that
/// the page may send it: open, close, gain, leak, zero or status.
pub fn parse_ctl(body: &[u8]) -> Result<CtlPost, Refusal> {
    if body.len() > MAX_BODY {
        return Err(refuse(
            413,
            format!("a body of {} bytes: at most {MAX_BODY}", body.len()),
        ));
    }
    let post: CtlPost =
        serde_json::from_slice(body).map_err(|e| refuse(400, format!("not a ctl request: {e}")))?;
    let allowed = matches!(
        post.request,
        Request::Open
            | Request::Close
            | Request::Gain { .. }
            | Request::Leak { .. }
            | Request::Zero
            | Request::Status
    );
    if !allowed {
        return Err(refuse(
            400,
            "the page sends open, close, gain, leak, zero and status only (use wtao ctl for the \
             rest)",
        ));
    }
    Ok(post)
}

/// Whether `request` acts on the loop (and so needs a confirmation).
pub fn acts(request: &Request) -> bool {
    !matches!(request, Request::Status)
}

/// The question the operator confirms before `request` is carried out.
pub fn question(request: &Request) -> String {
    let both = |t: f64, w: Option<f64>| match w {
        None => format!("{t} on both mirrors"),
        Some(w) => format!("{t}, woofer {w}"),
    };
    match request {
        Request::Open => "Open the loop? The mirrors hold their commands.".into(),
        Request::Close => "Close the loop?".into(),
        Request::Zero => "Flatten both mirrors (the controller's state to zero)?".into(),
        Request::Gain { tweeter, woofer } => format!(
            "Set the gain to {}? The loop checks its stability first and refuses an unstable \
             gain.",
            both(*tweeter, *woofer)
        ),
        Request::Leak { tweeter, woofer } => format!(
            "Set the leak to {}? The loop checks its stability first.",
            both(*tweeter, *woofer)
        ),
        other => format!("Send {other:?} to the loop?"),
    }
}

/// Confirmations issued and not yet redeemed: each a nonce bound to one exact request, valid once
/// and for [`CONFIRM_TTL`].
#[derive(Debug, Default)]
pub struct Confirmations {
    pending: Vec<(String, Request, Instant)>,
}

impl Confirmations {
    /// A new nonce for `request` (the oldest pending one is dropped beyond [`MAX_PENDING`]).
    pub fn ask(&mut self, request: &Request) -> std::io::Result<String> {
        let nonce = random_secret()?;
        self.pending.retain(|(_, _, t)| t.elapsed() < CONFIRM_TTL);
        if self.pending.len() >= MAX_PENDING {
            self.pending.remove(0);
        }
        self.pending
            .push((nonce.clone(), request.clone(), Instant::now()));
        Ok(nonce)
    }

    /// Takes the confirmation `nonce` of `request`: it must have been issued for this very
    /// request, less than [`CONFIRM_TTL`] ago, and not used before.
    pub fn redeem(&mut self, nonce: &str, request: &Request) -> Result<(), Refusal> {
        self.pending.retain(|(_, _, t)| t.elapsed() < CONFIRM_TTL);
        let at = self
            .pending
            .iter()
            .position(|(n, r, _)| same_secret(n.as_bytes(), nonce.as_bytes()) && r == request);
        match at {
            Some(k) => {
                self.pending.remove(k);
                Ok(())
            }
            None => Err(refuse(
                403,
                "the confirmation is unknown, used, expired or for another request: ask again",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn guard() -> Guard {
        Guard::new(4000, "s".repeat(32))
    }

    fn api<'a>(token: &'a str) -> Head<'a> {
        Head {
            method: "GET",
            path: "/api/info",
            host: Some("127.0.0.1:4000"),
            token: Some(token),
            ..Head::default()
        }
    }

    #[test]
    fn a_request_of_the_page_passes() {
        let t = "s".repeat(32);
        assert_eq!(guard().check(&api(&t)), Ok(()));
        let post = Head {
            method: "POST",
            path: "/api/ctl",
            origin: Some("http://localhost:4000"),
            host: Some("localhost:4000"),
            content_type: Some("application/json; charset=utf-8"),
            ..api(&t)
        };
        assert_eq!(guard().check(&post), Ok(()));
        // The page itself needs no secret, only the right Host.
        let page = Head {
            path: "/",
            token: None,
            ..api(&t)
        };
        assert_eq!(guard().check(&page), Ok(()));
    }

    #[test]
    fn foreign_hosts_origins_secrets_and_bodies_are_refused() {
        let t = "s".repeat(32);
        let g = guard();
        let status = |h: Head<'_>| g.check(&h).unwrap_err().status;
        for host in [
            None,
            Some("evil.example:4000"),
            Some("127.0.0.1:4001"),
            Some("127.0.0.1"),
            Some("127.0.0.1:4000.evil"),
        ] {
            assert_eq!(status(Head { host, ..api(&t) }), 421, "{host:?}");
        }
        let h = Head {
            authority: Some("evil.example:4000"),
            ..api(&t)
        };
        assert_eq!(status(h), 421);
        for origin in [
            "http://evil.example",
            "null",
            "https://127.0.0.1:4000",
            "http://127.0.0.1:4001",
        ] {
            let h = Head {
                origin: Some(origin),
                ..api(&t)
            };
            assert_eq!(status(h), 403, "{origin}");
        }
        let h = Head {
            fetch_site: Some("cross-site"),
            ..api(&t)
        };
        assert_eq!(status(h), 403);
        for token in [None, Some(""), Some("s"), Some(&*"x".repeat(32))] {
            assert_eq!(status(Head { token, ..api(&t) }), 401);
        }
        for content_type in [
            None,
            Some("text/plain"),
            Some("application/x-www-form-urlencoded"),
            Some("multipart/form-data; boundary=x"),
            Some("application/jsonx"),
        ] {
            let h = Head {
                method: "POST",
                path: "/api/ctl",
                content_type,
                ..api(&t)
            };
            assert_eq!(status(h), 415, "{content_type:?}");
        }
    }

    #[test]
    fn secrets_are_random_and_128_bits() {
        let (a, b) = (random_secret().unwrap(), random_secret().unwrap());
        assert_eq!(a.len(), 32);
        assert_ne!(a, b);
    }

    #[test]
    fn a_confirmation_is_single_use_and_bound_to_its_request() {
        let mut c = Confirmations::default();
        let gain = Request::Gain {
            tweeter: 0.3,
            woofer: None,
        };
        let nonce = c.ask(&gain).unwrap();
        let other = Request::Gain {
            tweeter: 3.9,
            woofer: None,
        };
        assert_eq!(c.redeem(&nonce, &other).unwrap_err().status, 403);
        assert_eq!(c.redeem("", &gain).unwrap_err().status, 403);
        assert_eq!(c.redeem(&nonce, &gain), Ok(()));
        assert_eq!(c.redeem(&nonce, &gain).unwrap_err().status, 403);
        for _ in 0..=MAX_PENDING {
            c.ask(&Request::Open).unwrap();
        }
        assert_eq!(c.pending.len(), MAX_PENDING);
    }

    #[test]
    fn the_page_sends_only_its_requests_as_json() {
        assert_eq!(
            parse_ctl(br#"{"cmd":"open"}"#).unwrap().request,
            Request::Open
        );
        let p = parse_ctl(br#"{"cmd":"zero","confirm":"abc"}"#).unwrap();
        assert_eq!(p.confirm.as_deref(), Some("abc"));
        for bad in [
            &br#"{"cmd":"stop"}"#[..],
            br#"{"cmd":"reference","frames":10}"#,
            b"cmd=open",
            b"",
        ] {
            assert_eq!(parse_ctl(bad).unwrap_err().status, 400);
        }
        assert_eq!(
            parse_ctl(&vec![b' '; MAX_BODY + 1]).unwrap_err().status,
            413
        );
    }
}
