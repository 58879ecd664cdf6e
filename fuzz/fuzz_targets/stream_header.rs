//! Any bytes as an ImageStreamIO stream file: opened and read as the live loop does, refused
//! with the stream's name or read, never a panic and never a read out of the mapping.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let dir = std::env::temp_dir().join(format!("wtao-fuzz-shm-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    std::fs::write(wtao::io::stream::stream_path(&dir, "fuzz"), bytes).unwrap();
    if let Ok(s) = wtao::io::stream::Stream::open(&dir, "fuzz") {
        let mut out = vec![0f32; s.len()];
        let _ = s.read_f32(&mut out);
        let _ = s.cnt0();
    }
});
