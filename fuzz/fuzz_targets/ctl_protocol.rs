//! Any bytes as a `wtao ctl` request line: parsed by the loop's own parser
//! (`wtao::live::ctl::parse_request`), never a panic; a line over the limit is refused; what
//! parses has its counts in bounds.
#![no_main]
use libfuzzer_sys::fuzz_target;
use wtao::live::ctl::{MAX_LINE, MAX_REFERENCE_FRAMES, Request, parse_request};

fuzz_target!(|bytes: &[u8]| {
    match parse_request(bytes) {
        Ok(request) => {
            assert!(bytes.len() <= MAX_LINE);
            if let Request::Reference { frames } = request {
                assert!((1..=MAX_REFERENCE_FRAMES).contains(&frames));
            }
        }
        Err(e) => assert!(!e.is_empty()),
    }
});
