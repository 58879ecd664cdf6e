//! What the command-line tests share: running the binary, reading its output, the small system.
#![allow(dead_code)] // each test binary uses its own part

use std::path::Path;
use std::process::{Command, Output};

/// The small woofer-tweeter system the tests build.
pub const SMALL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/small.toml");

/// `wtao ARGS`, run to the end.
pub fn wtao(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wtao"))
        .args(args)
        .output()
        .expect("run wtao")
}

/// A `wtao` command whose streams live in `dir` (MILK_SHM_DIR).
pub fn wtao_in(dir: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_wtao"));
    c.env("MILK_SHM_DIR", dir);
    c
}

/// The run's stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The one JSON object a successful run printed.
pub fn json(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "{}", stderr(o));
    serde_json::from_slice(&o.stdout).expect("one JSON object")
}
