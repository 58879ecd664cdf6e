//! Any bytes as an HTTP request to `wtao display`: the head (request line, then `Name: value`
//! lines up to a blank line) through the display's guard (`wtao::live::web::Guard::check`), the
//! body through its ctl parser, and any `confirm` nonce through its confirmations. Never a panic;
//! an `/api/` request passes only with the run's secret and the display's own Host; no nonce the
//! server did not issue is ever accepted.
#![no_main]
use libfuzzer_sys::fuzz_target;
use wtao::live::web::{Confirmations, Guard, Head, parse_ctl};

const SECRET: &str = "0123456789abcdef0123456789abcdef";

fuzz_target!(|bytes: &[u8]| {
    let text = String::from_utf8_lossy(bytes);
    let (head_text, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let mut lines = head_text.split("\r\n");
    let mut first = lines.next().unwrap_or("").split(' ');
    let method = first.next().unwrap_or("");
    let target = first.next().unwrap_or("");
    let path = target.split('?').next().unwrap_or("");
    let mut head = Head {
        method,
        path,
        ..Head::default()
    };
    for line in lines {
        let Some((name, value)) = line.split_once(':') else {
            continue;
        };
        let value = value.trim();
        match name.to_ascii_lowercase().as_str() {
            "host" => head.host = Some(value),
            "origin" => head.origin = Some(value),
            "sec-fetch-site" => head.fetch_site = Some(value),
            "content-type" => head.content_type = Some(value),
            "x-wtao-token" => head.token = Some(value),
            _ => {}
        }
    }
    let guard = Guard::new(4000, SECRET.into());
    if guard.check(&head).is_ok() {
        let host = head.host.unwrap_or("").to_ascii_lowercase();
        assert!(["127.0.0.1:4000", "localhost:4000", "[::1]:4000"].contains(&host.as_str()));
        if path.starts_with("/api/") {
            assert_eq!(head.token, Some(SECRET));
        }
    }
    if let Ok(post) = parse_ctl(body.as_bytes()) {
        let mut pending = Confirmations::default();
        if let Some(nonce) = &post.confirm {
            assert!(pending.redeem(nonce, &post.request).is_err());
        }
        let nonce = pending.ask(&post.request).unwrap();
        assert!(pending.redeem(&nonce, &post.request).is_ok());
        assert!(pending.redeem(&nonce, &post.request).is_err());
    }
});
