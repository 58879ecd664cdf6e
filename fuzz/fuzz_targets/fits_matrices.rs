//! Any bytes as a measured influence cube or interaction matrix (the files a bench calibration
//! gives), and as a telemetry table: an error or a value, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let path = std::env::temp_dir().join(format!("wtao-fuzz-matrix-{}.fits", std::process::id()));
    std::fs::write(&path, bytes).unwrap();
    let _ = wtao::io::fits::read_influence_cube(&path, None, 4, 8);
    let _ = wtao::io::fits::read_interaction_matrix(&path, "H_T", None, None);
    let _ = wtao::io::telemetry::read_fits(&path, |_| {});
});
