//! The stream module's tests: the layout against the C library, round trips, refusals, names,
//! links and a file cut short.

use super::*;

#[test]
fn the_layout_matches_the_c_library_byte_for_byte() {
    // IMAGESTREAMIO.md, [run] with the C library: 288 float32, 10 semaphores.
    let l = Layout::new(288 * 4, 0, 10, 10, None, 0).unwrap();
    assert_eq!(
        (l.data, l.sems, l.semlog, l.read_pid, l.write_pid, l.total),
        (384, 1536, 1856, 1888, 1928, 2688)
    );
    assert_eq!(Layout::new(1152, 3, 10, 10, None, 0).unwrap().sems, 1920);
    assert_eq!(Layout::new(1152, 3, 10, 10, None, 0).unwrap().total, 3072);
    assert_eq!(Layout::new(1152, 4, 10, 10, None, 0).unwrap().total, 3200);
    let cb = Layout::new(1152, 0, 10, 10, None, 4).unwrap();
    assert_eq!((cb.cb_data, cb.total), (2880, 7488));
    let cube = Layout::new(288 * 4 * 4, 0, 10, 10, Some(4), 0).unwrap();
    assert_eq!(cube.total, 6304);
}

#[test]
fn a_created_stream_has_the_documented_header() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = Stream::create(dir.path(), "wfs", &[288, 1], Datatype::F32).unwrap();
    let bytes = std::fs::read(s.path()).unwrap();
    assert_eq!(bytes.len(), 2688);
    assert_eq!(&bytes[0..5], b"2.00\0");
    assert_eq!(&bytes[32..36], b"wfs\0");
    assert_eq!(bytes[112], 2); // naxis
    assert_eq!(u32::from_le_bytes(bytes[116..120].try_into().unwrap()), 288);
    assert_eq!(u32::from_le_bytes(bytes[120..124].try_into().unwrap()), 1);
    assert_eq!(u32::from_le_bytes(bytes[124..128].try_into().unwrap()), 0);
    assert_eq!(bytes[136], 9); // float32
    assert_eq!(bytes[240] as i8, -1); // CPU
    assert_eq!(u16::from_le_bytes(bytes[258..260].try_into().unwrap()), 10);
    // glibc's pshared marker in each sem_t, and semReadPID = -1.
    assert_eq!(
        u32::from_le_bytes(bytes[1544..1548].try_into().unwrap()),
        128
    );
    assert_eq!(
        i32::from_le_bytes(bytes[1888..1892].try_into().unwrap()),
        -1
    );
    let data: Vec<f32> = (0..288).map(|i| i as f32).collect();
    assert_eq!(s.write(&data).unwrap(), 1);
    let bytes = std::fs::read(s.path()).unwrap();
    assert_eq!(u64::from_le_bytes(bytes[264..272].try_into().unwrap()), 1);
    assert_eq!(f32::from_le_bytes(bytes[388..392].try_into().unwrap()), 1.0);
}

#[test]
fn every_type_round_trips_and_reads_as_f32() {
    let dir = tempfile::tempdir().unwrap();
    fn round<T: Element + PartialEq + std::fmt::Debug>(dir: &Path, v: [T; 3]) {
        let name = format!("t{}", T::DATATYPE.code());
        let mut w = Stream::create(dir, &name, &[3], T::DATATYPE).unwrap();
        w.write(&v).unwrap();
        let r = Stream::open(dir, &name).unwrap();
        assert_eq!(r.datatype(), T::DATATYPE);
        let mut out = [T::default(); 3];
        assert_eq!(r.read(&mut out).unwrap(), Some(1));
        assert_eq!(out, v);
        let mut f = [0f32; 3];
        r.read_f32(&mut f).unwrap();
        assert_eq!(f, v.map(|x| x.to_f32()));
    }
    round::<u8>(dir.path(), [0, 7, 255]);
    round::<i8>(dir.path(), [-128, 0, 127]);
    round::<u16>(dir.path(), [0, 1000, 65535]);
    round::<i16>(dir.path(), [-32768, 3, 32767]);
    round::<u32>(dir.path(), [0, 1, u32::MAX]);
    round::<i32>(dir.path(), [-5, 0, 5]);
    round::<u64>(dir.path(), [0, 1, 1 << 40]);
    round::<i64>(dir.path(), [-(1 << 40), 0, 9]);
    round::<f32>(dir.path(), [-1.5, 0.0, 3.25]);
    round::<f64>(dir.path(), [-1.5, 1e-300, 3.25]);
}

#[test]
fn wrong_versions_sizes_and_types_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let s = Stream::create(dir.path(), "cam", &[16, 16], Datatype::U16).unwrap();
    let path = s.path().to_path_buf();
    drop(s);
    let good = std::fs::read(&path).unwrap();
    let mut bad = good.clone();
    bad[0..4].copy_from_slice(b"1.05");
    std::fs::write(&path, &bad).unwrap();
    let e = Stream::open(dir.path(), "cam").unwrap_err().to_string();
    assert!(e.contains("stream cam") && e.contains("1.05"), "{e}");
    std::fs::write(&path, &good[..good.len() - 8]).unwrap();
    let e = Stream::open(dir.path(), "cam").unwrap_err().to_string();
    assert!(e.contains("stream cam") && e.contains("bytes"), "{e}");
    std::fs::write(&path, &good[..100]).unwrap();
    assert!(Stream::open(dir.path(), "cam").is_err());
    std::fs::write(&path, &good).unwrap();
    let e = Stream::open_or_create(dir.path(), "cam", &[32, 32], Datatype::F32)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("stream cam") && e.contains("uint16 [16, 16]"),
        "{e}"
    );
    let r = Stream::open(dir.path(), "cam").unwrap();
    assert!(r.read(&mut [0f32; 256]).is_err());
    assert!(Stream::create(dir.path(), "../x", &[1], Datatype::F32).is_err());
}

#[test]
fn semaphores_are_claimed_posted_and_released() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = Stream::create(dir.path(), "s", &[4], Datatype::F32).unwrap();
    let mut r = Stream::open(dir.path(), "s").unwrap();
    assert_eq!(r.claim_semaphore(5).unwrap(), 5);
    assert!(!r.wait(Duration::from_millis(5)).unwrap());
    w.write(&[1.0f32; 4]).unwrap();
    assert!(r.wait(Duration::from_millis(100)).unwrap());
    // Posts are capped at 10.
    for _ in 0..20 {
        w.write(&[2.0f32; 4]).unwrap();
    }
    let mut n = 0;
    while r.wait(Duration::ZERO).unwrap() {
        n += 1;
    }
    assert_eq!(n, 10);
    assert!(r.wait_spin(0, Duration::ZERO));
    assert!(!r.wait_spin(r.cnt0(), Duration::from_millis(1)));
    let (path, at) = (r.path().to_path_buf(), r.layout.read_pid + 4 * 5);
    let pid = |bytes: &[u8]| i32::from_le_bytes(bytes[at..at + 4].try_into().unwrap());
    assert_eq!(
        pid(&std::fs::read(&path).unwrap()),
        std::process::id() as i32
    );
    // A second reader of this process gets the same index; dropping releases it.
    let mut again = Stream::open(dir.path(), "s").unwrap();
    assert_eq!(again.claim_semaphore(0).unwrap(), 5);
    drop(again);
    drop(r);
    assert_eq!(pid(&std::fs::read(&path).unwrap()), 0);
}

#[test]
fn a_recreated_stream_is_seen_and_reopened() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = Stream::create(dir.path(), "c", &[2], Datatype::F32).unwrap();
    w.write(&[1.0f32, 2.0]).unwrap();
    let mut r = Stream::open(dir.path(), "c").unwrap();
    assert!(!r.recreated());
    drop(w);
    let mut w = Stream::create(dir.path(), "c", &[2], Datatype::F32).unwrap();
    assert!(r.recreated());
    r.reopen().unwrap();
    assert!(!r.recreated());
    assert_eq!(r.cnt0(), 0);
    w.write(&[3.0f32, 4.0]).unwrap();
    let mut out = [0f32; 2];
    assert_eq!(r.read(&mut out).unwrap(), Some(1));
    assert_eq!(out, [3.0, 4.0]);
    drop(w);
    Stream::create(dir.path(), "c", &[3], Datatype::F32).unwrap();
    assert!(r.reopen().is_err());
}

#[test]
fn a_stream_name_that_is_a_link_to_a_stream_stays_one() {
    let dir = tempfile::tempdir().unwrap();
    let elsewhere = tempfile::tempdir().unwrap();
    let target = elsewhere.path().join("wfs.im.shm");
    let link = stream_path(dir.path(), "wfs");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    // Dangling: refused, nothing made where it points.
    let e = Stream::create(dir.path(), "wfs", &[2], Datatype::F32).unwrap_err();
    assert!(e.to_string().contains("link to nothing"), "{e}");
    assert!(!target.exists());
    // To an existing stream: replaced where it lies, twice; the link stays.
    drop(Stream::create(elsewhere.path(), "wfs", &[2], Datatype::F32).unwrap());
    for k in 0..2 {
        let mut w = Stream::create(dir.path(), "wfs", &[2], Datatype::F32).unwrap();
        w.write(&[k as f32, 1.0]).unwrap();
        assert!(
            std::fs::symlink_metadata(&link)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert!(target.is_file());
        let r = Stream::open(dir.path(), "wfs").unwrap();
        let mut out = [0f32; 2];
        assert_eq!(r.read(&mut out).unwrap(), Some(1));
        assert_eq!(out, [k as f32, 1.0]);
    }
}

#[test]
fn a_link_to_another_file_is_refused_and_streams_are_not_world_writable() {
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim.txt");
    std::fs::write(&victim, "keep").unwrap();
    let link = stream_path(dir.path(), "dm");
    std::os::unix::fs::symlink(&victim, &link).unwrap();
    let e = Stream::open_or_create(dir.path(), "dm", &[4], Datatype::F32).unwrap_err();
    assert!(e.to_string().contains("stream dm"), "{e}");
    let e = Stream::create(dir.path(), "dm", &[4], Datatype::F32).unwrap_err();
    assert!(
        e.to_string().contains("is a symbolic link to a file"),
        "{e}"
    );
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "keep");
    let s = Stream::create(dir.path(), "fresh", &[4], Datatype::F32).unwrap();
    let mode = std::fs::metadata(s.path()).unwrap().permissions().mode();
    assert_eq!(mode & 0o777, 0o660, "{mode:o}");
}

#[test]
fn a_file_cut_short_by_another_process_reads_zero_instead_of_killing_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = Stream::create(dir.path(), "cut", &[4096], Datatype::F32).unwrap();
    w.write(&[1.0f32; 4096]).unwrap();
    let r = Stream::open(dir.path(), "cut").unwrap();
    assert!(!r.truncated());
    std::fs::OpenOptions::new()
        .write(true)
        .open(r.path())
        .unwrap()
        .set_len(0)
        .unwrap();
    // Without the guard this read is a SIGBUS.
    let mut out = [0f32; 4096];
    let _ = r.read(&mut out);
    assert!(r.truncated());
    assert_eq!(r.cnt0(), 0);
    w.write(&[2.0f32; 4096]).unwrap();
    assert!(w.truncated());
}

#[test]
fn names_that_leave_the_stream_folder_are_refused_naming_the_flag() {
    for bad in [
        "",
        "..",
        "../x",
        "a/b",
        "a\0b",
        ".hidden",
        "a..b",
        &"x".repeat(80),
    ] {
        let e = check_name("--wfs", bad).unwrap_err().to_string();
        assert!(e.starts_with("--wfs = "), "{bad:?}: {e}");
    }
    for good in ["wfs", "dm00disp03", "aol0_dmC", "a.b-c", &"x".repeat(79)] {
        check_name("--wfs", good).unwrap();
    }
}
