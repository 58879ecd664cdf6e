//! Any bytes as a design file: read by the real-time loader (every HDU it needs, the header
//! keys, the shapes), an error naming the file or a design, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let path = wtao_fuzz_file(bytes);
    let _ = wtao::rtc::RtDesign::read(&path);
    let _ = wtao::io::fits::read(&path);
});

/// The bytes in a file of this process in /dev/shm (the readers take paths).
fn wtao_fuzz_file(bytes: &[u8]) -> std::path::PathBuf {
    let path = std::env::temp_dir().join(format!("wtao-fuzz-design-{}.fits", std::process::id()));
    std::fs::write(&path, bytes).unwrap();
    path
}
