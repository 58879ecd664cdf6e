//! ImageStreamIO 2.00 shared-memory streams, the way AO benches (milk/CACAO, MagAO-X, SCExAO,
//! KalAO) pass camera frames and mirror commands between processes. wtao links no C library: it
//! lays the file out itself and drives the in-file semaphores through libc.
//!
//! **File.** A stream NAME is the file `NAME.im.shm` in the directory of [`shm_dir`]. It holds, in
//! this order, each region rounded up to a multiple of 8 bytes: the 384-byte metadata, the data
//! (type size × elements), 128-byte keywords, one 32-byte glibc `sem_t` per semaphore, the
//! (never initialised) semlog, semReadPID (i32 per semaphore), semWritePID, semctrl, semstatus,
//! 10 process traces of 64 bytes, the temporal arrays of a circular 3-D buffer, and the circular
//! buffer's frame metadata and data. [`Stream::open`] recomputes that chain from the metadata and
//! refuses a file whose size differs, whose version is not "2.00", or whose data are not on the
//! CPU, naming the stream and what differs.
//!
//! **Writer** ([`Stream::write`]): write flag = 1, the data copied in, cnt1 = 0, writetime = atime
//! = now, cnt0 += 1 (release), write flag = 0 (release), then every semaphore whose value is below
//! 10 is posted and its semWritePID set. The time stamps come from `CLOCK_TAI`, as
//! ImageStreamIO's `UpdateIm` takes them (equal to UTC where the kernel's TAI offset is unset).
//!
//! **Reader**: [`Stream::claim_semaphore`] takes a semaphore index as ImageStreamIO's
//! `getsemwaitindex` does (ours again, else the preferred one if free, else the first free; a slot
//! is free when it holds 0, −1 or a dead process) and releases it when the stream is dropped;
//! [`Stream::wait`] blocks in `sem_timedwait`, [`Stream::wait_spin`] spins on cnt0;
//! [`Stream::read`] copies a frame and returns its cnt0 only if the writer neither held the write
//! flag nor advanced cnt0 during the copy (our own check: the library makes none). A stream whose
//! file was re-created at the same path (a new inode) is seen by [`Stream::recreated`] and
//! re-mapped by [`Stream::reopen`].

use std::fs::{File, OpenOptions};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicI32, AtomicU8, AtomicU64, Ordering, fence};
use std::time::{Duration, Instant};

use crate::{Error, Result};

/// The version string this module reads and writes.
pub const VERSION: &str = "2.00";
/// Semaphores created per stream (ImageStreamIO's IMAGE_NB_SEMAPHORE).
pub const SEMAPHORES: usize = 10;
/// A writer posts a semaphore only while its value is below this (SEMAPHORE_MAXVAL).
pub const SEMAPHORE_MAX: i32 = 10;
/// Longest stream name (the metadata's name field is 80 bytes with its terminator).
pub const MAX_NAME: usize = 79;

const METADATA: usize = 384;
const KEYWORD: usize = 128;
const SEM_T: usize = 32;
const PROC_TRACES: usize = 10;
const PROC_TRACE: usize = 64;
const CB_FRAME_MD: usize = 48;
/// imagetype MATH_DATA, the value ImageStreamIO's createIm uses.
const MATH_DATA: u64 = 0x2;

// Offsets in IMAGE_METADATA (x86-64, little-endian).
mod md {
    pub const VERSION: usize = 0;
    pub const NAME: usize = 32;
    pub const NAXIS: usize = 112;
    pub const SIZE: usize = 116;
    pub const NELEMENT: usize = 128;
    pub const DATATYPE: usize = 136;
    pub const IMAGETYPE: usize = 144;
    pub const CREATIONTIME: usize = 152;
    pub const LASTACCESSTIME: usize = 168;
    pub const ATIME: usize = 184;
    pub const WRITETIME: usize = 200;
    pub const CREATOR_PID: usize = 216;
    pub const OWNER_PID: usize = 220;
    pub const SHARED: usize = 224;
    pub const INODE: usize = 232;
    pub const LOCATION: usize = 240;
    pub const SEM: usize = 258;
    pub const NB_PROC_TRACE: usize = 260;
    pub const CNT0: usize = 264;
    pub const CNT1: usize = 272;
    pub const WRITE: usize = 288;
    pub const NB_KW: usize = 290;
    pub const CB_SIZE: usize = 292;
    pub const CB_INDEX: usize = 296;
    pub const CB_CYCLE: usize = 304;
    pub const IMDATAMEMSIZE: usize = 312;
}

/// Element types of a stream (ImageStreamIO's datatype codes 1–10; complex, half and event
/// streams are refused).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Datatype {
    /// 1: uint8.
    U8,
    /// 2: int8.
    I8,
    /// 3: uint16 (most cameras).
    U16,
    /// 4: int16.
    I16,
    /// 5: uint32.
    U32,
    /// 6: int32.
    I32,
    /// 7: uint64.
    U64,
    /// 8: int64.
    I64,
    /// 9: float32 (slopes, mirror commands).
    F32,
    /// 10: float64.
    F64,
}

impl Datatype {
    const ALL: [Datatype; 10] = [
        Datatype::U8,
        Datatype::I8,
        Datatype::U16,
        Datatype::I16,
        Datatype::U32,
        Datatype::I32,
        Datatype::U64,
        Datatype::I64,
        Datatype::F32,
        Datatype::F64,
    ];

    /// ImageStreamIO's code (1 = uint8 … 9 = float32, 10 = float64).
    pub fn code(self) -> u8 {
        Self::ALL.iter().position(|&d| d == self).unwrap_or(0) as u8 + 1
    }

    /// The type of a code, if supported.
    pub fn from_code(code: u8) -> Option<Datatype> {
        (1..=10)
            .contains(&code)
            .then(|| Self::ALL[code as usize - 1])
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Datatype::U8 | Datatype::I8 => 1,
            Datatype::U16 | Datatype::I16 => 2,
            Datatype::U32 | Datatype::I32 | Datatype::F32 => 4,
            Datatype::U64 | Datatype::I64 | Datatype::F64 => 8,
        }
    }

    /// The C name (uint16, float32, …).
    pub fn name(self) -> &'static str {
        match self {
            Datatype::U8 => "uint8",
            Datatype::I8 => "int8",
            Datatype::U16 => "uint16",
            Datatype::I16 => "int16",
            Datatype::U32 => "uint32",
            Datatype::I32 => "int32",
            Datatype::U64 => "uint64",
            Datatype::I64 => "int64",
            Datatype::F32 => "float32",
            Datatype::F64 => "float64",
        }
    }

    /// The type named `text` (a [`Datatype::name`]); `flag` names the option in the error.
    pub fn parse(text: &str, flag: &str) -> Result<Datatype> {
        Self::ALL
            .into_iter()
            .find(|d| d.name() == text)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|d| d.name()).collect();
                Error::invalid(flag, text, format!("must be one of {}", names.join(", ")))
            })
    }
}

impl std::fmt::Display for Datatype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

mod sealed {
    pub trait Sealed {}
}

/// A Rust type a stream's elements can be read as or written from.
pub trait Element: Copy + Default + sealed::Sealed + 'static {
    /// The stream type of this Rust type.
    const DATATYPE: Datatype;
    /// The value as f32 (rounded).
    fn to_f32(self) -> f32;
}

macro_rules! element {
    ($($t:ty => $d:ident),*) => {$(
        impl sealed::Sealed for $t {}
        impl Element for $t {
            const DATATYPE: Datatype = Datatype::$d;
            #[inline]
            fn to_f32(self) -> f32 {
                self as f32
            }
        }
    )*};
}
element!(u8 => U8, i8 => I8, u16 => U16, i16 => I16, u32 => U32, i32 => I32, u64 => U64,
         i64 => I64, f32 => F32, f64 => F64);

/// The directory of stream files, resolved once per process as ImageStreamIO does:
/// `$MILK_SHM_DIR` if it is a directory, else `/milk/shm` if that is one, else `/tmp`.
pub fn shm_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let env = std::env::var_os("MILK_SHM_DIR").map(PathBuf::from);
        env.into_iter()
            .chain([PathBuf::from("/milk/shm")])
            .find(|p| p.is_dir())
            .unwrap_or_else(|| PathBuf::from("/tmp"))
    })
}

/// The file of stream `name` in `dir`.
pub fn stream_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.im.shm"))
}

/// Region offsets of a stream file, computed from its metadata.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Layout {
    data: usize,
    sems: usize,
    semlog: usize,
    read_pid: usize,
    write_pid: usize,
    cb_data: usize,
    total: usize,
}

fn r8(n: usize) -> usize {
    n.div_ceil(8) * 8
}

impl Layout {
    /// The region chain for `imdatamemsize` data bytes, `nbkw` keywords, `sem` semaphores,
    /// `nb_proc_trace` traces, a circular temporal cube of depth `size2` if `temporal`, and
    /// `cb_size` fast circular-buffer frames. None if it overflows.
    fn new(
        imdatamemsize: usize,
        nbkw: usize,
        sem: usize,
        nb_proc_trace: usize,
        temporal_depth: Option<usize>,
        cb_size: usize,
    ) -> Option<Layout> {
        let mut at = METADATA;
        let mut region = |bytes: Option<usize>| -> Option<usize> {
            let start = at;
            at = at.checked_add(r8(bytes?))?;
            Some(start)
        };
        let data = region(Some(imdatamemsize))?;
        region(KEYWORD.checked_mul(nbkw))?;
        let sems = region(SEM_T.checked_mul(sem))?;
        let semlog = region(Some(SEM_T))?;
        let read_pid = region(4usize.checked_mul(sem))?;
        let write_pid = region(4usize.checked_mul(sem))?;
        region(4usize.checked_mul(sem))?; // semctrl
        region(4usize.checked_mul(sem))?; // semstatus
        region(PROC_TRACE.checked_mul(nb_proc_trace))?;
        if let Some(depth) = temporal_depth {
            region(16usize.checked_mul(depth))?; // atimearray
            region(16usize.checked_mul(depth))?; // writetimearray
            region(8usize.checked_mul(depth))?; // cntarray
        }
        let mut cb_data = 0;
        if cb_size > 0 {
            region(CB_FRAME_MD.checked_mul(cb_size))?; // frame metadata, not filled by UpdateIm
            cb_data = region(imdatamemsize.checked_mul(cb_size))?;
        }
        Some(Layout {
            data,
            sems,
            semlog,
            read_pid,
            write_pid,
            cb_data,
            total: at,
        })
    }
}

/// A shared-memory mapping of a whole stream file, guarded against the file being cut short
/// ([`crate::io::mapping_guard`]).
struct Mapping {
    ptr: *mut u8,
    len: usize,
    guard: Option<usize>,
}

impl Mapping {
    fn new(file: &File, len: usize, path: &Path) -> Result<Mapping> {
        // SAFETY: a fresh shared mapping of `len` bytes of an open file; checked for failure.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(io_error(path, std::io::Error::last_os_error()));
        }
        Ok(Mapping {
            ptr: ptr.cast(),
            len,
            guard: crate::io::mapping_guard::register(ptr.cast(), len),
        })
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        if let Some(k) = self.guard {
            crate::io::mapping_guard::unregister(k);
        }
        // SAFETY: the mapping was made by `new` with this length and is unmapped once.
        unsafe {
            libc::munmap(self.ptr.cast(), self.len);
        }
    }
}

/// An open ImageStreamIO stream; see the [module documentation](self).
pub struct Stream {
    name: String,
    path: PathBuf,
    map: Mapping,
    layout: Layout,
    inode: u64,
    datatype: Datatype,
    size: Vec<usize>,
    nelement: usize,
    sem: usize,
    cb_size: usize,
    /// The semaphore this process waits on, claimed in semReadPID.
    claimed: Option<usize>,
    /// The file holding this process's writer lock ([`Stream::claim_writer`]).
    writer: Option<File>,
}

// SAFETY: the mapping is owned by the stream; shared fields are accessed through atomics or by
// the single writer the ImageStreamIO protocol assumes.
unsafe impl Send for Stream {}

impl std::fmt::Debug for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stream")
            .field("name", &self.name)
            .field("path", &self.path)
            .field("datatype", &self.datatype)
            .field("size", &self.size)
            .field("cnt0", &self.cnt0())
            .finish()
    }
}

fn io_error(path: &Path, source: std::io::Error) -> Error {
    Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What a stream or loop name may be, in words (for [`check_name`]'s errors).
pub const NAME_RULE: &str = "must be 1 to 79 characters of letters, digits, '_', '-' or '.', not \
                             starting with '.' and without '..' (no '/', no NUL: a name stays \
                             inside the stream folder)";

/// The one rule for every stream and loop name (`--wfs`, `--tweeter`, `--woofer`, `--name`, …):
/// 1 to [`MAX_NAME`] characters of ASCII letters, digits, `_`, `-` and `.`, not starting with
/// `.` and holding no `..`, so that `NAME.im.shm` and `NAME.ctl.sock` are files of the stream
/// folder itself. `flag` names the option in the error.
pub fn check_name(flag: &str, name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= MAX_NAME
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        && !name.starts_with('.')
        && !name.contains("..");
    if ok {
        Ok(())
    } else {
        Err(Error::invalid(flag, format!("{name:?}"), NAME_RULE))
    }
}

/// Where [`Stream::create`] makes the file of stream `name` (at `path`): `path` itself, unless
/// it is a symbolic link to an existing stream, which is then replaced where it lies. A link to
/// anything else (or to nothing) is refused: following it would create or replace a file outside
/// the stream folder.
fn creation_target(name: &str, path: &Path) -> Result<PathBuf> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => {
            let refuse = |why: &str| {
                Error::invalid(
                    format!("stream {name}"),
                    path.display(),
                    format!(
                        "is a symbolic link {why}; wtao creates a stream only as a new file or \
                         over an existing stream: remove the link or point it at a stream"
                    ),
                )
            };
            let real = std::fs::canonicalize(path).map_err(|_| refuse("to nothing"))?;
            let (Some(parent), Some(file)) = (real.parent(), real.file_name()) else {
                return Err(refuse("to a folder"));
            };
            let target_name = file
                .to_str()
                .and_then(|f| f.strip_suffix(".im.shm"))
                .ok_or_else(|| refuse("to a file that is not NAME.im.shm"))?;
            let is_stream = std::fs::symlink_metadata(&real).is_ok_and(|m| m.is_file())
                && Stream::open(parent, target_name).is_ok();
            if !is_stream {
                return Err(refuse("to a file that is not an ImageStreamIO stream"));
            }
            Ok(real)
        }
        Ok(m) if !m.is_file() => Err(Error::invalid(
            format!("stream {name}"),
            path.display(),
            "is not a regular file (a folder, socket or device): remove it or give another name",
        )),
        _ => Ok(path.to_path_buf()),
    }
}

/// A timespec stamp of `clock`.
fn now(clock: libc::clockid_t) -> (i64, i64) {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    (ts.tv_sec, ts.tv_nsec)
}

/// Now on the streams' clock (`CLOCK_TAI`), in nanoseconds: the clock of [`Stream::write_time_ns`].
pub fn stream_clock_ns() -> u64 {
    let (s, ns) = now(libc::CLOCK_TAI);
    s as u64 * 1_000_000_000 + ns as u64
}

impl Stream {
    /// Creates stream `name` in `dir` with axes `size` (1 to 3 of them, x first) of `datatype`,
    /// replacing any stream of that name, with [`SEMAPHORES`] semaphores, no keywords and no
    /// circular buffer; cnt0 = 0 and the data zero. The version is written last.
    ///
    /// The file is made with `O_CREAT | O_EXCL | O_NOFOLLOW`, mode 0660 (the owner and the
    /// bench's group attach; no other user can write it), so no link is ever followed to create
    /// a file. A name that is a symbolic link to an existing stream (CACAO's `aol0_dmC` →
    /// `dm00disp03`) stays one and that stream is replaced where it lies; a link to anything
    /// else, or to nothing, is refused, naming it.
    pub fn create(dir: &Path, name: &str, size: &[usize], datatype: Datatype) -> Result<Stream> {
        check_name("stream name", name)?;
        if !(1..=3).contains(&size.len()) || size.iter().any(|&n| n == 0 || n > u32::MAX as usize) {
            return Err(Error::invalid(
                format!("stream {name} size"),
                format!("{size:?}"),
                "must have 1 to 3 axes, each from 1 to 2^32 - 1",
            ));
        }
        let nelement = size
            .iter()
            .try_fold(1usize, |a, &n| a.checked_mul(n))
            .filter(|&n| n.checked_mul(datatype.size()).is_some());
        let too_large = || {
            Error::invalid(
                format!("stream {name} size"),
                format!("{size:?}"),
                "is too large",
            )
        };
        let nelement = nelement.ok_or_else(too_large)?;
        let bytes = nelement * datatype.size();
        let layout =
            Layout::new(bytes, 0, SEMAPHORES, PROC_TRACES, None, 0).ok_or_else(too_large)?;
        let path = stream_path(dir, name);
        let target = creation_target(name, &path)?;
        let open = || {
            OpenOptions::new()
                .read(true)
                .write(true)
                .create_new(true)
                .custom_flags(libc::O_NOFOLLOW)
                .mode(0o660)
                .open(&target)
        };
        let file = match open() {
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                // What is there was checked to be a stream (or a stale regular file): replaced,
                // as ImageStreamIO's createIm unlinks and retries. A link planted meanwhile is
                // removed, never followed.
                std::fs::remove_file(&target).map_err(|e| io_error(&target, e))?;
                open()
            }
            r => r,
        }
        .map_err(|e| io_error(&target, e))?;
        // 0660 whatever the umask: the bench's group attaches, no other user writes.
        let _ = file.set_permissions(std::fs::Permissions::from_mode(0o660));
        file.set_len(layout.total as u64)
            .map_err(|e| io_error(&path, e))?;
        let inode = file.metadata().map_err(|e| io_error(&path, e))?.ino();
        let map = Mapping::new(&file, layout.total, &path)?;
        let s = Stream {
            name: name.to_string(),
            path,
            map,
            layout,
            inode,
            datatype,
            size: size.to_vec(),
            nelement,
            sem: SEMAPHORES,
            cb_size: 0,
            claimed: None,
            writer: None,
        };
        s.put_bytes(md::NAME, name.as_bytes());
        s.put(md::NAXIS, size.len() as u8);
        for (k, &n) in size.iter().enumerate() {
            s.put(md::SIZE + 4 * k, n as u32);
        }
        s.put(md::NELEMENT, nelement as u64);
        s.put(md::DATATYPE, datatype.code());
        s.put(md::IMAGETYPE, MATH_DATA);
        let (sec, nsec) = now(libc::CLOCK_REALTIME);
        for at in [md::CREATIONTIME, md::LASTACCESSTIME] {
            s.put(at, sec);
            s.put(at + 8, nsec);
        }
        let pid = std::process::id() as i32;
        s.put(md::CREATOR_PID, pid);
        s.put(md::OWNER_PID, pid);
        s.put(md::SHARED, 1u8);
        s.put(md::INODE, inode);
        s.put(md::LOCATION, -1i8);
        s.put(md::SEM, SEMAPHORES as u16);
        s.put(md::NB_PROC_TRACE, PROC_TRACES as u16);
        s.put(md::IMDATAMEMSIZE, bytes as u64);
        for i in 0..SEMAPHORES {
            // SAFETY: a 32-byte slot inside the mapping, initialised once before publication.
            if unsafe { libc::sem_init(s.sem_ptr(i), 1, 0) } != 0 {
                return Err(io_error(&s.path, std::io::Error::last_os_error()));
            }
            s.pid_slot(layout.read_pid, i).store(-1, Ordering::Relaxed);
            s.pid_slot(layout.write_pid, i).store(-1, Ordering::Relaxed);
        }
        fence(Ordering::Release);
        s.put_bytes(md::VERSION, VERSION.as_bytes());
        Ok(s)
    }

    /// Opens stream `name` in `dir`, checking its version, location, layout and size.
    pub fn open(dir: &Path, name: &str) -> Result<Stream> {
        check_name("stream name", name)?;
        let path = stream_path(dir, name);
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(&path)
            .map_err(|e| io_error(&path, e))?;
        let meta = file.metadata().map_err(|e| io_error(&path, e))?;
        let refuse = |what: String| Error::Fits {
            path: path.clone(),
            hdu: format!("stream {name}"),
            problem: what,
        };
        let len = meta.len() as usize;
        if len < METADATA {
            return Err(refuse(format!(
                "{len} bytes, shorter than the {METADATA}-byte metadata: not an ImageStreamIO \
                 stream (or cut short)"
            )));
        }
        let map = Mapping::new(&file, len, &path)?;
        let mut s = Stream {
            name: name.to_string(),
            path: path.clone(),
            map,
            layout: Layout::new(0, 0, 0, 0, None, 0).expect("an empty layout fits"),
            inode: meta.ino(),
            datatype: Datatype::F32,
            size: vec![],
            nelement: 0,
            sem: 0,
            cb_size: 0,
            claimed: None,
            writer: None,
        };
        let version = s.c_string(md::VERSION, 32);
        if version != VERSION {
            return Err(refuse(format!(
                "version {version:?}, this reads {VERSION:?} (1.x streams use named semaphores; a \
                 stream still being created has no version yet)"
            )));
        }
        let location: i8 = s.get(md::LOCATION);
        if location != -1 {
            return Err(refuse(format!(
                "location {location}: data on a GPU, this reads CPU streams (-1)"
            )));
        }
        let code: u8 = s.get(md::DATATYPE);
        s.datatype = Datatype::from_code(code).ok_or_else(|| {
            refuse(format!(
                "datatype {code}: this reads codes 1 to 10 (uint8 … float64)"
            ))
        })?;
        let naxis = s.get::<u8>(md::NAXIS) as usize;
        if !(1..=3).contains(&naxis) {
            return Err(refuse(format!("naxis {naxis}: must be 1 to 3")));
        }
        s.size = (0..naxis)
            .map(|k| s.get::<u32>(md::SIZE + 4 * k) as usize)
            .collect();
        let nelement = s.get::<u64>(md::NELEMENT) as usize;
        if s.size.iter().product::<usize>() != nelement {
            return Err(refuse(format!(
                "nelement {nelement} is not the product of size {:?}",
                s.size
            )));
        }
        s.nelement = nelement;
        let imdatamemsize = s.get::<u64>(md::IMDATAMEMSIZE) as usize;
        if nelement.checked_mul(s.datatype.size()) != Some(imdatamemsize) {
            return Err(refuse(format!(
                "imdatamemsize {imdatamemsize} is not {nelement} {} elements",
                s.datatype
            )));
        }
        s.sem = s.get::<u16>(md::SEM) as usize;
        s.cb_size = s.get::<u32>(md::CB_SIZE) as usize;
        let imagetype: u64 = s.get(md::IMAGETYPE);
        let temporal =
            (imagetype & 0xF000F == 0x20001).then(|| s.size.get(2).copied().unwrap_or(0));
        let layout = Layout::new(
            imdatamemsize,
            s.get::<u16>(md::NB_KW) as usize,
            s.sem,
            s.get::<u16>(md::NB_PROC_TRACE) as usize,
            temporal,
            s.cb_size,
        );
        match layout {
            Some(l) if l.total == len => s.layout = l,
            Some(l) => {
                return Err(refuse(format!(
                    "{len} bytes, but its metadata ({} {:?}, {} keywords, {} semaphores) lays out \
                     {} bytes: cut short, or another build of ImageStreamIO (DAO_COMPAT)",
                    s.datatype,
                    s.size,
                    s.get::<u16>(md::NB_KW),
                    s.sem,
                    l.total
                )));
            }
            None => return Err(refuse("its metadata lays out an impossible size".into())),
        }
        Ok(s)
    }

    /// Opens stream `name` if it exists with `size` and `datatype`, else creates it; a stream of
    /// another shape or type is refused, naming it and both shapes.
    pub fn open_or_create(
        dir: &Path,
        name: &str,
        size: &[usize],
        datatype: Datatype,
    ) -> Result<Stream> {
        if !stream_path(dir, name).exists() {
            return Stream::create(dir, name, size, datatype);
        }
        let s = Stream::open(dir, name)?;
        if s.size != size || s.datatype != datatype {
            return Err(Error::invalid(
                format!("stream {name}"),
                format!("{} {:?}", s.datatype, s.size),
                format!(
                    "must be {datatype} {size:?} (x first) to take these commands; remove {} or \
                     give another name",
                    s.path.display()
                ),
            ));
        }
        Ok(s)
    }

    /// Whether another process cut the stream's file short while it was mapped: the pages past
    /// the cut now read zero (no `SIGBUS`), and the stream must not be used any more.
    pub fn truncated(&self) -> bool {
        self.map
            .guard
            .is_some_and(crate::io::mapping_guard::faulted)
    }

    /// The stream's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The stream's file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Axis lengths, x first.
    pub fn size(&self) -> &[usize] {
        &self.size
    }

    /// Elements per frame.
    pub fn len(&self) -> usize {
        self.nelement
    }

    /// Whether a frame has no elements (never, for a valid stream).
    pub fn is_empty(&self) -> bool {
        self.nelement == 0
    }

    /// The element type.
    pub fn datatype(&self) -> Datatype {
        self.datatype
    }

    /// The frame counter cnt0 (acquire).
    pub fn cnt0(&self) -> u64 {
        self.atomic_u64(md::CNT0).load(Ordering::Acquire)
    }

    /// The last write's time stamp (writetime), in nanoseconds of its writer's clock.
    pub fn write_time_ns(&self) -> u64 {
        let (s, ns): (i64, i64) = (self.get(md::WRITETIME), self.get(md::WRITETIME + 8));
        (s as u64)
            .wrapping_mul(1_000_000_000)
            .wrapping_add(ns as u64)
    }

    /// Publishes one frame: see the [module documentation](self). Returns the new cnt0.
    pub fn write<T: Element>(&mut self, data: &[T]) -> Result<u64> {
        self.write_with(|buf: &mut [T]| buf.copy_from_slice(data), data.len())
    }

    /// Publishes one frame filled in place by `fill` (which must fill all of it); `len` is
    /// checked against the stream's element count first.
    pub fn write_with<T: Element>(
        &mut self,
        fill: impl FnOnce(&mut [T]),
        len: usize,
    ) -> Result<u64> {
        self.check_type::<T>(len)?;
        let flag = self.atomic_u8(md::WRITE);
        flag.store(1, Ordering::Release);
        fill(self.data_mut::<T>());
        self.put(md::CNT1, 0u64);
        if self.cb_size > 0 {
            self.copy_to_circular_buffer();
        }
        let (sec, nsec) = now(libc::CLOCK_TAI);
        for at in [md::WRITETIME, md::ATIME] {
            self.put(at, sec);
            self.put(at + 8, nsec);
        }
        let cnt0 = self.atomic_u64(md::CNT0).fetch_add(1, Ordering::Release) + 1;
        self.atomic_u8(md::WRITE).store(0, Ordering::Release);
        self.post_all();
        Ok(cnt0)
    }

    /// Copies the frame into the next slot of the fast circular buffer (CBindex + 1, wrapping
    /// with CBcycle + 1), as `UpdateIm` does.
    fn copy_to_circular_buffer(&mut self) {
        let index: u32 = self.get(md::CB_INDEX);
        let mut next = index as usize + 1;
        if next >= self.cb_size {
            next = 0;
            let cycle: u64 = self.get(md::CB_CYCLE);
            self.put(md::CB_CYCLE, cycle + 1);
        }
        let bytes = self.nelement * self.datatype.size();
        // SAFETY: the data region and the CB slot are disjoint, in the mapping (layout checked).
        unsafe {
            std::ptr::copy_nonoverlapping(
                self.map.ptr.add(self.layout.data),
                self.map.ptr.add(self.layout.cb_data + next * bytes),
                bytes,
            );
        }
        self.put(md::CB_INDEX, next as u32);
    }

    /// Posts every semaphore whose value is below [`SEMAPHORE_MAX`] (setting its semWritePID),
    /// then the semlog.
    fn post_all(&self) {
        let pid = std::process::id() as i32;
        for i in 0..self.sem {
            let sem = self.sem_ptr(i);
            let mut value = 0;
            // SAFETY: sem points at an initialised pshared sem_t in the mapping.
            unsafe { libc::sem_getvalue(sem, &mut value) };
            if value < SEMAPHORE_MAX {
                // SAFETY: as above.
                unsafe { libc::sem_post(sem) };
                self.pid_slot(self.layout.write_pid, i)
                    .store(pid, Ordering::Relaxed);
            }
        }
        let semlog = self.ptr(self.layout.semlog).cast::<libc::sem_t>();
        let mut value = 0;
        // SAFETY: the semlog slot is 32 zero (or posted) bytes, a valid private sem_t.
        unsafe {
            libc::sem_getvalue(semlog, &mut value);
            if value < SEMAPHORE_MAX {
                libc::sem_post(semlog);
            }
        }
    }

    /// Copies the current frame into `out` and returns its cnt0, or None if the writer held the
    /// write flag or published another frame during the copy (read again).
    pub fn read<T: Element>(&self, out: &mut [T]) -> Result<Option<u64>> {
        self.check_type::<T>(out.len())?;
        Ok(self.read_consistent(|| out.copy_from_slice(self.data::<T>())))
    }

    /// As [`Stream::read`], converting any element type to f32 (a uint16 camera, a float64
    /// stream); `out` must have [`Stream::len`] elements.
    pub fn read_f32(&self, out: &mut [f32]) -> Result<Option<u64>> {
        if out.len() != self.nelement {
            return Err(self.len_error(out.len()));
        }
        fn widen<T: Element>(s: &Stream, out: &mut [f32]) {
            for (o, &v) in out.iter_mut().zip(s.data::<T>()) {
                *o = v.to_f32();
            }
        }
        let copy = || match self.datatype {
            Datatype::U8 => widen::<u8>(self, out),
            Datatype::I8 => widen::<i8>(self, out),
            Datatype::U16 => widen::<u16>(self, out),
            Datatype::I16 => widen::<i16>(self, out),
            Datatype::U32 => widen::<u32>(self, out),
            Datatype::I32 => widen::<i32>(self, out),
            Datatype::U64 => widen::<u64>(self, out),
            Datatype::I64 => widen::<i64>(self, out),
            Datatype::F32 => out.copy_from_slice(self.data::<f32>()),
            Datatype::F64 => widen::<f64>(self, out),
        };
        Ok(self.read_consistent(copy))
    }

    fn read_consistent(&self, copy: impl FnOnce()) -> Option<u64> {
        let before = self.cnt0();
        if self.atomic_u8(md::WRITE).load(Ordering::Acquire) != 0 {
            return None;
        }
        copy();
        fence(Ordering::Acquire);
        let clean = self.atomic_u8(md::WRITE).load(Ordering::Acquire) == 0;
        (clean && self.cnt0() == before).then_some(before)
    }

    /// The stream's semaphores (md.sem).
    pub fn semaphores(&self) -> usize {
        self.sem
    }

    /// Claims a semaphore to wait on (see the [module documentation](self)), preferring
    /// `preferred`; flushes its stale posts. Errors if every semaphore is taken by a live process.
    pub fn claim_semaphore(&mut self, preferred: usize) -> Result<usize> {
        let pid = std::process::id() as i32;
        let slot = |i: usize| {
            self.pid_slot(self.layout.read_pid, i)
                .load(Ordering::Relaxed)
        };
        let free = |i: usize| {
            let p = slot(i);
            // SAFETY: getpgid only queries the process table.
            p <= 0 || unsafe { libc::getpgid(p) } < 0
        };
        let index = (0..self.sem)
            .find(|&i| slot(i) == pid)
            .or_else(|| (preferred < self.sem && free(preferred)).then_some(preferred))
            .or_else(|| (0..self.sem).find(|&i| free(i)))
            .ok_or_else(|| {
                Error::invalid(
                    format!("stream {} semaphores", self.name),
                    self.sem,
                    "are all taken by live readers",
                )
            })?;
        self.pid_slot(self.layout.read_pid, index)
            .store(pid, Ordering::Relaxed);
        self.claimed = Some(index);
        self.flush();
        Ok(index)
    }

    /// Takes every pending post off the claimed semaphore.
    pub fn flush(&self) {
        if let Some(i) = self.claimed {
            // SAFETY: an initialised pshared sem_t in the mapping.
            while unsafe { libc::sem_trywait(self.sem_ptr(i)) } == 0 {}
        }
    }

    /// Waits on the claimed semaphore (claiming one first, preferring index 1, if none is) for at most
    /// `timeout`; true if it was posted, false on time-out.
    pub fn wait(&mut self, timeout: Duration) -> Result<bool> {
        let i = match self.claimed {
            Some(i) => i,
            None => self.claim_semaphore(1)?,
        };
        let (sec, nsec) = now(libc::CLOCK_REALTIME);
        let total = nsec as u64 + timeout.subsec_nanos() as u64;
        let deadline = libc::timespec {
            tv_sec: sec + timeout.as_secs() as i64 + (total / 1_000_000_000) as i64,
            tv_nsec: (total % 1_000_000_000) as i64,
        };
        loop {
            // SAFETY: an initialised pshared sem_t in the mapping; deadline is a valid timespec.
            if unsafe { libc::sem_timedwait(self.sem_ptr(i), &deadline) } == 0 {
                return Ok(true);
            }
            match std::io::Error::last_os_error().raw_os_error() {
                Some(libc::EINTR) => continue,
                Some(libc::ETIMEDOUT) => return Ok(false),
                _ => return Err(io_error(&self.path, std::io::Error::last_os_error())),
            }
        }
    }

    /// Spins until cnt0 differs from `last` or `timeout` passes; true if it changed.
    pub fn wait_spin(&self, last: u64, timeout: Duration) -> bool {
        let cnt0 = self.atomic_u64(md::CNT0);
        let start = Instant::now();
        loop {
            for _ in 0..256 {
                if cnt0.load(Ordering::Acquire) != last {
                    return true;
                }
                std::hint::spin_loop();
            }
            if start.elapsed() >= timeout {
                return false;
            }
        }
    }

    /// Whether the file at the stream's path is gone or another file (a new inode): the writer
    /// re-created the stream.
    pub fn recreated(&self) -> bool {
        std::fs::metadata(&self.path).map_or(true, |m| m.ino() != self.inode)
    }

    /// Maps the stream anew from its path (after [`Stream::recreated`]), re-claiming the
    /// semaphore if one was claimed; refused, keeping the old mapping, if the new file has
    /// another type or shape.
    pub fn reopen(&mut self) -> Result<()> {
        let mut new = Stream::open(self.path.parent().unwrap_or(Path::new(".")), &self.name)?;
        if new.size != self.size || new.datatype != self.datatype {
            return Err(Error::invalid(
                format!("stream {} (re-created)", self.name),
                format!("{} {:?}", new.datatype, new.size),
                format!("must stay {} {:?}", self.datatype, self.size),
            ));
        }
        if let Some(i) = self.claimed {
            new.claim_semaphore(i)?;
        }
        self.release();
        *self = new;
        Ok(())
    }

    /// Takes this stream as the one wtao loop writing it: an advisory POSIX write lock on its file
    /// (`fcntl(F_SETLK)`), held while the stream is open and dropped by the kernel when the
    /// process ends, however it ends. A stream another process holds is refused, naming its PID,
    /// so two loops cannot drive one mirror. (Other ImageStreamIO writers take no such lock; it
    /// keeps wtao loops apart.) `flag` names the option that gave the stream.
    pub fn claim_writer(&mut self, flag: &str) -> Result<()> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(&self.path)
            .map_err(|e| io_error(&self.path, e))?;
        // SAFETY: flock is plain data; zero is a valid value.
        let mut lock: libc::flock = unsafe { std::mem::zeroed() };
        lock.l_type = libc::F_WRLCK as libc::c_short;
        lock.l_whence = libc::SEEK_SET as libc::c_short;
        // SAFETY: fcntl on an open descriptor with a live flock (l_len 0: the whole file).
        if unsafe { libc::fcntl(file.as_raw_fd(), libc::F_SETLK, &lock) } == 0 {
            self.writer = Some(file);
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if !matches!(e.raw_os_error(), Some(libc::EACCES) | Some(libc::EAGAIN)) {
            return Err(io_error(&self.path, e));
        }
        // SAFETY: as above; F_GETLK fills `lock` with the holder's lock.
        unsafe { libc::fcntl(file.as_raw_fd(), libc::F_GETLK, &mut lock) };
        Err(Error::invalid(
            flag,
            &self.name,
            format!(
                "stream {} is written by another process (PID {}, a wtao run?): stop it, or give \
                 this loop other mirror streams",
                self.path.display(),
                lock.l_pid
            ),
        ))
    }

    fn release(&mut self) {
        if let Some(i) = self.claimed.take() {
            let slot = self.pid_slot(self.layout.read_pid, i);
            let _ = slot.compare_exchange(
                std::process::id() as i32,
                0,
                Ordering::Relaxed,
                Ordering::Relaxed,
            );
        }
    }

    fn check_type<T: Element>(&self, len: usize) -> Result<()> {
        if T::DATATYPE != self.datatype {
            return Err(Error::invalid(
                format!("stream {} datatype", self.name),
                self.datatype,
                format!("is read or written here as {}", T::DATATYPE),
            ));
        }
        if len != self.nelement {
            return Err(self.len_error(len));
        }
        Ok(())
    }

    fn len_error(&self, len: usize) -> Error {
        Error::shape(
            format!("frame of stream {} ({:?})", self.name, self.size),
            self.nelement,
            len,
        )
    }

    fn ptr(&self, offset: usize) -> *mut u8 {
        debug_assert!(offset < self.map.len);
        // SAFETY: offsets come from the checked layout, inside the mapping.
        unsafe { self.map.ptr.add(offset) }
    }

    fn sem_ptr(&self, i: usize) -> *mut libc::sem_t {
        self.ptr(self.layout.sems + SEM_T * i).cast()
    }

    fn pid_slot(&self, region: usize, i: usize) -> &AtomicI32 {
        // SAFETY: 4-aligned i32 slots inside the mapping (regions start at multiples of 8).
        unsafe { AtomicI32::from_ptr(self.ptr(region + 4 * i).cast()) }
    }

    fn atomic_u64(&self, offset: usize) -> &AtomicU64 {
        // SAFETY: an 8-aligned u64 field of the metadata, at a page-aligned mapping's start.
        unsafe { AtomicU64::from_ptr(self.ptr(offset).cast()) }
    }

    fn atomic_u8(&self, offset: usize) -> &AtomicU8 {
        // SAFETY: a u8 field of the metadata.
        unsafe { AtomicU8::from_ptr(self.ptr(offset)) }
    }

    fn data<T: Element>(&self) -> &[T] {
        // SAFETY: the data region holds nelement Ts (type checked by the caller), 8-aligned.
        unsafe { std::slice::from_raw_parts(self.ptr(self.layout.data).cast(), self.nelement) }
    }

    fn data_mut<T: Element>(&mut self) -> &mut [T] {
        // SAFETY: as `data`; this process is the stream's writer.
        unsafe { std::slice::from_raw_parts_mut(self.ptr(self.layout.data).cast(), self.nelement) }
    }

    fn get<T: Copy>(&self, offset: usize) -> T {
        // SAFETY: a metadata field inside the mapping; unaligned-safe read.
        unsafe { self.ptr(offset).cast::<T>().read_unaligned() }
    }

    fn put<T: Copy>(&self, offset: usize, value: T) {
        // SAFETY: a metadata field inside the mapping; unaligned-safe write.
        unsafe { self.ptr(offset).cast::<T>().write_unaligned(value) }
    }

    fn put_bytes(&self, offset: usize, bytes: &[u8]) {
        // SAFETY: callers write at most the field's length (name ≤ 79, version 4 bytes).
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), self.ptr(offset), bytes.len()) }
    }

    fn c_string(&self, offset: usize, max: usize) -> String {
        // SAFETY: a fixed-size char field inside the metadata.
        let bytes = unsafe { std::slice::from_raw_parts(self.ptr(offset), max) };
        let end = bytes.iter().position(|&b| b == 0).unwrap_or(max);
        String::from_utf8_lossy(&bytes[..end]).into_owned()
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        self.release();
    }
}

/// Removes stream `name` from `dir` (its file); missing is not an error.
pub fn remove(dir: &Path, name: &str) -> Result<()> {
    let path = stream_path(dir, name);
    match std::fs::remove_file(&path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io_error(&path, e)),
        _ => Ok(()),
    }
}

#[cfg(test)]
#[path = "stream_tests.rs"]
mod tests;
