//! ImageStreamIO streams between two processes: this test binary runs itself again as the other
//! process (the `child_*` tests, which do nothing unless `WTAO_STREAM_CHILD` names a directory).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use wtao::io::stream::{Datatype, Element, Stream};

const CHILD: &str = "WTAO_STREAM_CHILD";

fn child(test: &str, dir: &Path) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", test, "--ignored", "--test-threads=1", "--quiet"])
        .env(CHILD, dir)
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

fn child_dir() -> Option<PathBuf> {
    std::env::var_os(CHILD).map(PathBuf::from)
}

fn values<T: Element>(k: u8) -> Vec<T> {
    // Small integers every type holds exactly, and one per type that differs.
    (0..6u8).map(|i| cast::<T>(f64::from(i * 7 + k))).collect()
}

fn cast<T: Element>(v: f64) -> T {
    // Through the stream itself would be circular: build the value from its bytes.
    match T::DATATYPE {
        Datatype::U8 => unsafe_cast(v as u8),
        Datatype::I8 => unsafe_cast(v as i8),
        Datatype::U16 => unsafe_cast(v as u16),
        Datatype::I16 => unsafe_cast(-(v as i16)),
        Datatype::U32 => unsafe_cast(v as u32),
        Datatype::I32 => unsafe_cast(-(v as i32)),
        Datatype::U64 => unsafe_cast(v as u64),
        Datatype::I64 => unsafe_cast(-(v as i64)),
        Datatype::F32 => unsafe_cast(v as f32 / 4.0),
        Datatype::F64 => unsafe_cast(v / 8.0),
    }
}

fn unsafe_cast<A: Copy + 'static, B: Copy + 'static>(a: A) -> B {
    assert_eq!(std::mem::size_of::<A>(), std::mem::size_of::<B>());
    // SAFETY: same size, plain numeric types.
    unsafe { std::mem::transmute_copy(&a) }
}

macro_rules! each_type {
    ($f:ident, $($arg:expr),*) => {{
        $f::<u8>(Datatype::U8, $($arg),*);
        $f::<i8>(Datatype::I8, $($arg),*);
        $f::<u16>(Datatype::U16, $($arg),*);
        $f::<i16>(Datatype::I16, $($arg),*);
        $f::<u32>(Datatype::U32, $($arg),*);
        $f::<i32>(Datatype::I32, $($arg),*);
        $f::<u64>(Datatype::U64, $($arg),*);
        $f::<i64>(Datatype::I64, $($arg),*);
        $f::<f32>(Datatype::F32, $($arg),*);
        $f::<f64>(Datatype::F64, $($arg),*);
    }};
}

fn write_one<T: Element>(d: Datatype, dir: &Path, k: u8) {
    let mut s = Stream::create(dir, &format!("type{}", d.code()), &[3, 2], d).unwrap();
    s.write(&values::<T>(k)).unwrap();
}

fn check_one<T: Element + PartialEq + std::fmt::Debug>(d: Datatype, dir: &Path, k: u8) {
    let s = Stream::open(dir, &format!("type{}", d.code())).unwrap();
    assert_eq!((s.datatype(), s.size()), (d, &[3usize, 2][..]));
    let mut out = vec![T::default(); 6];
    assert_eq!(s.read(&mut out).unwrap(), Some(1), "{d}");
    assert_eq!(out, values::<T>(k), "{d}");
}

#[test]
#[ignore = "run by every_type_round_trips_between_processes"]
fn child_writes_every_type() {
    if let Some(dir) = child_dir() {
        each_type!(write_one, &dir, 1);
    }
}

#[test]
#[ignore = "run by every_type_round_trips_between_processes"]
fn child_checks_every_type() {
    if let Some(dir) = child_dir() {
        each_type!(check_one, &dir, 2);
    }
}

#[test]
fn every_type_round_trips_between_processes() {
    let dir = tempfile::tempdir().unwrap();
    assert!(
        child("child_writes_every_type", dir.path())
            .wait()
            .unwrap()
            .success()
    );
    each_type!(check_one, dir.path(), 1);
    each_type!(write_one, dir.path(), 2);
    assert!(
        child("child_checks_every_type", dir.path())
            .wait()
            .unwrap()
            .success()
    );
}

#[test]
#[ignore = "run by a_reader_is_woken_by_a_writer_in_another_process"]
fn child_writes_after_a_pause() {
    if let Some(dir) = child_dir() {
        let mut s = Stream::open(&dir, "wake").unwrap();
        std::thread::sleep(Duration::from_millis(200));
        s.write(&[1.5f32, 2.5, 3.5, 4.5]).unwrap();
    }
}

#[test]
fn a_reader_is_woken_by_a_writer_in_another_process() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = Stream::create(dir.path(), "wake", &[4], Datatype::F32).unwrap();
    s.claim_semaphore(4).unwrap();
    let mut writer = child("child_writes_after_a_pause", dir.path());
    let start = Instant::now();
    assert!(s.wait(Duration::from_secs(20)).unwrap(), "not woken");
    let waited = start.elapsed();
    let mut out = [0f32; 4];
    assert_eq!(s.read(&mut out).unwrap(), Some(1));
    assert_eq!(out, [1.5, 2.5, 3.5, 4.5]);
    // It slept in the wait (the writer paused 200 ms before writing), it did not poll past it.
    assert!(waited >= Duration::from_millis(150), "{waited:?}");
    assert!(writer.wait().unwrap().success());
}

#[test]
#[ignore = "run by a_truncated_or_wrong_version_file_from_another_process_is_refused"]
fn child_damages_the_stream() {
    if let Some(dir) = child_dir() {
        let s = Stream::create(&dir, "bad", &[16, 16], Datatype::U16).unwrap();
        let path = s.path().to_path_buf();
        drop(s);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(dir.join("cut.im.shm"), &bytes[..bytes.len() - 64]).unwrap();
        let mut old = bytes.clone();
        old[..4].copy_from_slice(b"1.04");
        std::fs::write(dir.join("old.im.shm"), old).unwrap();
    }
}

#[test]
fn a_truncated_or_wrong_version_file_from_another_process_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    assert!(
        child("child_damages_the_stream", dir.path())
            .wait()
            .unwrap()
            .success()
    );
    assert!(Stream::open(dir.path(), "bad").is_ok());
    let e = Stream::open(dir.path(), "cut").unwrap_err().to_string();
    assert!(e.contains("stream cut") && e.contains("bytes"), "{e}");
    let e = Stream::open(dir.path(), "old").unwrap_err().to_string();
    assert!(e.contains("stream old") && e.contains("1.04"), "{e}");
}
