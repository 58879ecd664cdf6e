//! Telemetry without stalls: every frame's slopes, commands, latency and frame counter, kept by
//! the real-time loop in a bounded ring and drained to a file by a writer thread of its own.
//!
//! The ring is preallocated ([`Telemetry::start`]: `capacity` records of fixed size) with a single
//! producer (the loop, [`Telemetry::record`]) and a single consumer (the writer thread). The
//! producer copies one record into the slot at the tail and publishes it; it never waits on the
//! writer and never allocates: when the ring is full (the writer has fallen behind, e.g. a slow
//! disk) the record is **dropped and counted** ([`Telemetry::dropped`]). Each slot sits behind its
//! own `Mutex`, which is never contended: the producer only touches the slot at the tail, the
//! writer only slots between head and tail.
//!
//! The writer hands records to a [`TelemetrySink`], both written under a temporary name and
//! renamed when finished, so an interrupted run never leaves a file that looks whole:
//! - [`FitsSink`]: a FITS binary table `TELEMETRY`, one row per frame (FRAME 1K, LATENCY 1K in ns,
//!   FLAGS 1J, SLOPES nE, TWEETER nE, WOOFER nE), read by astropy or by [`read_fits`];
//! - [`BinarySink`]: a plain little-endian file, read back by [`read_binary`].

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::{Error, Result};

/// The sizes of one record's vectors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecordLayout {
    /// Slopes per frame.
    pub slopes: usize,
    /// Tweeter commands per frame.
    pub tweeter: usize,
    /// Woofer commands per frame.
    pub woofer: usize,
}

impl RecordLayout {
    /// f32 values per record.
    pub fn values(&self) -> usize {
        self.slopes + self.tweeter + self.woofer
    }
}

/// Record flag: the controller rejected this frame (commands held).
pub const FLAG_REJECTED: u32 = 1;

/// Record flag: the frame repeated the previous one bit for bit (a stuck camera or pipeline):
/// not applied again, commands held.
pub const FLAG_REPEATED: u32 = 2;

/// One frame of telemetry, borrowed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Record<'a> {
    /// The frame counter.
    pub frame: u64,
    /// The step's latency in nanoseconds.
    pub latency_ns: u32,
    /// Flags ([`FLAG_REJECTED`]).
    pub flags: u32,
    /// The frame's slopes.
    pub slopes: &'a [f32],
    /// The tweeter commands after the step.
    pub tweeter: &'a [f32],
    /// The woofer commands after the step.
    pub woofer: &'a [f32],
}

/// Where the writer thread puts records: a file format.
pub trait TelemetrySink: Send {
    /// Called once, before the first record.
    fn begin(&mut self, layout: &RecordLayout) -> Result<()>;
    /// Called for each record, in frame order.
    fn write(&mut self, record: &Record<'_>) -> Result<()>;
    /// Called once after the last record; `dropped` records never reached the sink.
    fn finish(&mut self, dropped: u64) -> Result<()>;
}

/// Several sinks fed the same records in order (`telemetry.fits` and an AOT file, say); every
/// sink is finished even if one fails, and the first error is returned.
pub struct Tee(pub Vec<Box<dyn TelemetrySink>>);

impl TelemetrySink for Tee {
    fn begin(&mut self, layout: &RecordLayout) -> Result<()> {
        self.0.iter_mut().try_for_each(|s| s.begin(layout))
    }

    fn write(&mut self, record: &Record<'_>) -> Result<()> {
        self.0.iter_mut().try_for_each(|s| s.write(record))
    }

    fn finish(&mut self, dropped: u64) -> Result<()> {
        let results: Vec<Result<()>> = self.0.iter_mut().map(|s| s.finish(dropped)).collect();
        results.into_iter().collect()
    }
}

/// What the writer did, returned by [`Telemetry::finish`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TelemetrySummary {
    /// Records offered by the loop.
    pub recorded: u64,
    /// Records the sink wrote.
    pub written: u64,
    /// Records dropped because the ring was full.
    pub dropped: u64,
}

struct Slot {
    frame: u64,
    latency_ns: u32,
    flags: u32,
    values: Vec<f32>,
}

struct Ring {
    slots: Vec<Mutex<Slot>>,
    /// Next record the writer takes.
    head: AtomicU64,
    /// Next record the producer writes.
    tail: AtomicU64,
    dropped: AtomicU64,
    closed: AtomicBool,
}

/// The producer's handle: owns the ring and the writer thread; see the [module documentation](self).
pub struct Telemetry {
    ring: Arc<Ring>,
    layout: RecordLayout,
    tail: u64,
    writer: Option<JoinHandle<Result<u64>>>,
}

impl std::fmt::Debug for Telemetry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Telemetry")
            .field("layout", &self.layout)
            .field("capacity", &self.ring.slots.len())
            .field("recorded", &self.tail)
            .field("dropped", &self.dropped())
            .finish()
    }
}

impl Telemetry {
    /// Preallocates `capacity` records of `layout` and starts the writer thread on `sink`.
    pub fn start(
        layout: RecordLayout,
        capacity: usize,
        mut sink: Box<dyn TelemetrySink>,
    ) -> Result<Telemetry> {
        if capacity == 0 {
            return Err(Error::invalid(
                "telemetry capacity",
                capacity,
                "must be at least 1 record",
            ));
        }
        let ring = Arc::new(Ring {
            slots: (0..capacity)
                .map(|_| {
                    Mutex::new(Slot {
                        frame: 0,
                        latency_ns: 0,
                        flags: 0,
                        values: vec![0.0; layout.values()],
                    })
                })
                .collect(),
            head: AtomicU64::new(0),
            tail: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            closed: AtomicBool::new(false),
        });
        sink.begin(&layout)?;
        let r = ring.clone();
        let writer = std::thread::Builder::new()
            .name("wtao-telemetry".into())
            .spawn(move || drain(&r, layout, sink))
            .map_err(|e| Error::Thread(format!("could not start the telemetry writer: {e}")))?;
        Ok(Telemetry {
            ring,
            layout,
            tail: 0,
            writer: Some(writer),
        })
    }

    /// Offers one frame; never blocks and never allocates. Returns false if the ring was full and
    /// the record was dropped (and counted). Vectors of the wrong length are an error.
    pub fn record(
        &mut self,
        frame: u64,
        latency_ns: u32,
        flags: u32,
        slopes: &[f32],
        tweeter: &[f32],
        woofer: &[f32],
    ) -> Result<bool> {
        let l = self.layout;
        if slopes.len() != l.slopes || tweeter.len() != l.tweeter || woofer.len() != l.woofer {
            return Err(Error::shape(
                "telemetry record (slopes, tweeter, woofer)",
                format!("({}, {}, {})", l.slopes, l.tweeter, l.woofer),
                format!("({}, {}, {})", slopes.len(), tweeter.len(), woofer.len()),
            ));
        }
        let cap = self.ring.slots.len() as u64;
        if self.tail - self.ring.head.load(Ordering::Acquire) >= cap {
            self.ring.dropped.fetch_add(1, Ordering::Relaxed);
            return Ok(false);
        }
        {
            let mut slot = self.ring.slots[(self.tail % cap) as usize]
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            slot.frame = frame;
            slot.latency_ns = latency_ns;
            slot.flags = flags;
            let (s, rest) = slot.values.split_at_mut(l.slopes);
            let (t, w) = rest.split_at_mut(l.tweeter);
            s.copy_from_slice(slopes);
            t.copy_from_slice(tweeter);
            w.copy_from_slice(woofer);
        }
        self.tail += 1;
        self.ring.tail.store(self.tail, Ordering::Release);
        Ok(true)
    }

    /// Records dropped so far because the writer had fallen behind.
    pub fn dropped(&self) -> u64 {
        self.ring.dropped.load(Ordering::Relaxed)
    }

    /// Records offered so far (written, waiting or dropped).
    pub fn recorded(&self) -> u64 {
        self.tail + self.dropped()
    }

    /// The ring's capacity in records.
    pub fn capacity(&self) -> usize {
        self.ring.slots.len()
    }

    /// Bytes held by the ring: fixed at [`start`](Self::start), whatever the writer does.
    pub fn ring_bytes(&self) -> usize {
        self.ring.slots.len() * (self.layout.values() * 4 + std::mem::size_of::<Mutex<Slot>>())
    }

    /// Stops accepting records, lets the writer drain what is in the ring, finishes the sink and
    /// returns the counts; the sink's error, if it failed, is returned here.
    pub fn finish(mut self) -> Result<TelemetrySummary> {
        self.close()
    }

    fn close(&mut self) -> Result<TelemetrySummary> {
        self.ring.closed.store(true, Ordering::Release);
        let written = match self.writer.take() {
            Some(h) => h
                .join()
                .map_err(|_| Error::Thread("the telemetry writer panicked".into()))??,
            None => 0,
        };
        Ok(TelemetrySummary {
            recorded: self.recorded(),
            written,
            dropped: self.dropped(),
        })
    }
}

impl Drop for Telemetry {
    fn drop(&mut self) {
        if self.writer.is_some() {
            let _ = self.close();
        }
    }
}

/// The writer thread: takes records from head to tail, polling every 100 µs when idle.
fn drain(ring: &Ring, layout: RecordLayout, mut sink: Box<dyn TelemetrySink>) -> Result<u64> {
    let cap = ring.slots.len() as u64;
    let mut head = 0u64;
    let mut written = 0u64;
    let mut failed: Option<Error> = None;
    loop {
        let closed = ring.closed.load(Ordering::Acquire);
        let tail = ring.tail.load(Ordering::Acquire);
        if head == tail {
            if closed {
                break;
            }
            std::thread::sleep(Duration::from_micros(100));
            continue;
        }
        while head < tail {
            if failed.is_none() {
                let slot = ring.slots[(head % cap) as usize]
                    .lock()
                    .unwrap_or_else(|e| e.into_inner());
                let (s, rest) = slot.values.split_at(layout.slopes);
                let (t, w) = rest.split_at(layout.tweeter);
                let r = Record {
                    frame: slot.frame,
                    latency_ns: slot.latency_ns,
                    flags: slot.flags,
                    slopes: s,
                    tweeter: t,
                    woofer: w,
                };
                match sink.write(&r) {
                    Ok(()) => written += 1,
                    Err(e) => failed = Some(e),
                }
            }
            head += 1;
            ring.head.store(head, Ordering::Release);
        }
    }
    if let Some(e) = failed {
        return Err(e);
    }
    sink.finish(ring.dropped.load(Ordering::Relaxed))?;
    Ok(written)
}

/// Magic bytes that open a [`BinarySink`] file.
pub const BINARY_MAGIC: &[u8; 8] = b"WTAOTLM1";

/// A plain binary telemetry file: [`BINARY_MAGIC`], then slopes, tweeter and woofer lengths as
/// u32, then per record frame u64, latency_ns u32, flags u32 and the f32 values, all
/// little-endian. Written to a temporary name and renamed over `path` by `finish`.
#[derive(Debug)]
pub struct BinarySink {
    path: PathBuf,
    /// The temporary file being written (removed when dropped, unless committed).
    tmp: Option<crate::io::output::Temp>,
    out: Option<BufWriter<File>>,
    scratch: Vec<u8>,
}

impl BinarySink {
    /// A sink that will write `path` (its folder must exist).
    pub fn new(path: &Path) -> Result<BinarySink> {
        crate::io::output::check_writable(path, "telemetry file")?;
        Ok(BinarySink {
            path: path.to_path_buf(),
            tmp: None,
            out: None,
            scratch: Vec::new(),
        })
    }

    fn io(&self, source: std::io::Error) -> Error {
        Error::Io {
            path: self.path.clone(),
            source,
        }
    }
}

impl TelemetrySink for BinarySink {
    fn begin(&mut self, layout: &RecordLayout) -> Result<()> {
        let (tmp, file) = crate::io::output::Temp::beside(&self.path, "")?;
        self.tmp = Some(tmp);
        let mut w = BufWriter::with_capacity(1 << 20, file);
        let mut head = BINARY_MAGIC.to_vec();
        for n in [layout.slopes, layout.tweeter, layout.woofer] {
            head.extend_from_slice(&(n as u32).to_le_bytes());
        }
        w.write_all(&head).map_err(|e| self.io(e))?;
        self.out = Some(w);
        Ok(())
    }

    fn write(&mut self, r: &Record<'_>) -> Result<()> {
        let Some(w) = self.out.as_mut() else {
            return Err(Error::Thread("telemetry sink written before begin".into()));
        };
        let b = &mut self.scratch;
        b.clear();
        b.extend_from_slice(&r.frame.to_le_bytes());
        b.extend_from_slice(&r.latency_ns.to_le_bytes());
        b.extend_from_slice(&r.flags.to_le_bytes());
        for v in [r.slopes, r.tweeter, r.woofer] {
            b.extend(v.iter().flat_map(|x| x.to_le_bytes()));
        }
        let res = w.write_all(b);
        res.map_err(|e| self.io(e))
    }

    fn finish(&mut self, _dropped: u64) -> Result<()> {
        if let Some(w) = self.out.take() {
            let file = w.into_inner().map_err(|e| self.io(e.into_error()))?;
            file.sync_all().map_err(|e| self.io(e))?;
            if let Some(t) = self.tmp.take() {
                t.commit()?;
            }
        }
        Ok(())
    }
}

/// Reads a [`BinarySink`] file, calling `f` for each record in order; returns the layout. A
/// wrong magic or a truncated record is an error naming the file.
pub fn read_binary(path: &Path, mut f: impl FnMut(Record<'_>)) -> Result<RecordLayout> {
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let bad = |what: String| Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, what),
    };
    let mut r = BufReader::with_capacity(1 << 20, File::open(path).map_err(io)?);
    let mut head = [0u8; 20];
    r.read_exact(&mut head)
        .map_err(|_| bad("shorter than the telemetry header".into()))?;
    if &head[..8] != BINARY_MAGIC {
        return Err(bad("not a wtao telemetry file (bad magic)".into()));
    }
    let n = |i: usize| u32::from_le_bytes(head[8 + 4 * i..12 + 4 * i].try_into().unwrap()) as usize;
    let layout = RecordLayout {
        slopes: n(0),
        tweeter: n(1),
        woofer: n(2),
    };
    let mut buf = vec![0u8; 16 + 4 * layout.values()];
    let mut values = vec![0.0f32; layout.values()];
    let mut count = 0u64;
    loop {
        match r.read(&mut buf[..1]).map_err(io)? {
            0 => break,
            _ => r
                .read_exact(&mut buf[1..])
                .map_err(|_| bad(format!("record {count} is truncated")))?,
        }
        for (v, b) in values.iter_mut().zip(buf[16..].chunks_exact(4)) {
            *v = f32::from_le_bytes(b.try_into().unwrap());
        }
        let (s, rest) = values.split_at(layout.slopes);
        let (t, w) = rest.split_at(layout.tweeter);
        f(Record {
            frame: u64::from_le_bytes(buf[..8].try_into().unwrap()),
            latency_ns: u32::from_le_bytes(buf[8..12].try_into().unwrap()),
            flags: u32::from_le_bytes(buf[12..16].try_into().unwrap()),
            slopes: s,
            tweeter: t,
            woofer: w,
        });
        count += 1;
    }
    Ok(layout)
}

/// The sink a telemetry file's name asks for: `.fits` (also `.fit`, `.fts`) a FITS binary table
/// ([`FitsSink`]), `.tlm` the wtao binary format ([`BinarySink`]). The path is checked writable
/// first; `flag` names the option or key that gave it in errors.
pub fn sink_for_path(path: &Path, flag: &str) -> Result<Box<dyn TelemetrySink>> {
    crate::io::output::check_writable(path, flag)?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("fits" | "fit" | "fts") => Ok(Box::new(FitsSink::new(path)?)),
        Some("tlm") => Ok(Box::new(BinarySink::new(path)?)),
        _ => Err(Error::invalid(
            flag,
            path.display(),
            "must end in .fits (FITS binary table) or .tlm (wtao binary)",
        )),
    }
}

/// `EXTNAME` of the table a [`FitsSink`] writes.
pub const FITS_TABLE: &str = "TELEMETRY";

/// Bytes of a [`FitsSink`] row before its vectors: FRAME (8), LATENCY (8), FLAGS (4).
const FITS_ROW_HEAD: usize = 20;

/// A FITS telemetry file: an empty primary HDU, then a binary table [`FITS_TABLE`] with one row
/// per frame, in frame order:
///
/// | column | form | unit | what |
/// | --- | --- | --- | --- |
/// | `FRAME` | 1K | | the frame counter |
/// | `LATENCY` | 1K | ns | the step's latency |
/// | `FLAGS` | 1J | | [`FLAG_REJECTED`]: the controller rejected the frame (commands held); [`FLAG_REPEATED`]: a repeated frame, held |
/// | `SLOPES` | n_s E | | the frame's slopes |
/// | `TWEETER` | n_at E | m | tweeter commands after the step |
/// | `WOOFER` | n_aw E | m | woofer commands after the step |
///
/// The table's header also carries `DROPPED`, the records the writer thread dropped because it had
/// fallen behind (the rows of those frames are absent; FRAME shows the gaps). Rows are streamed to
/// a temporary file; `finish` writes the row count and `DROPPED` into the header, pads the data
/// to whole FITS blocks, syncs and renames the file over `path`.
#[derive(Debug)]
pub struct FitsSink {
    path: PathBuf,
    /// The temporary file being written (removed when dropped, unless committed).
    tmp: Option<crate::io::output::Temp>,
    out: Option<BufWriter<File>>,
    layout: RecordLayout,
    /// Where the table's header starts, to rewrite it at `finish`.
    table_at: u64,
    rows: u64,
    scratch: Vec<u8>,
}

impl FitsSink {
    /// A sink that will write `path` (its folder must exist).
    pub fn new(path: &Path) -> Result<FitsSink> {
        crate::io::output::check_writable(path, "telemetry file")?;
        Ok(FitsSink {
            path: path.to_path_buf(),
            tmp: None,
            out: None,
            layout: RecordLayout {
                slopes: 0,
                tweeter: 0,
                woofer: 0,
            },
            table_at: 0,
            rows: 0,
            scratch: Vec::new(),
        })
    }

    fn io(&self, source: std::io::Error) -> Error {
        Error::Io {
            path: self.path.clone(),
            source,
        }
    }

    fn fits(&self, e: fitsio_pure::Error) -> Error {
        self.io(std::io::Error::other(format!("FITS header: {e}")))
    }

    /// The table's header for `rows` rows and `dropped` dropped records; its length does not
    /// depend on the two numbers (fixed-format integer cards).
    fn table_header(&self, rows: u64, dropped: u64) -> Result<Vec<u8>> {
        use fitsio_pure::header::Card;
        use fitsio_pure::value::Value;
        let l = self.layout;
        let card = |k: &str, v: Value, comment: &str| -> Result<Card> {
            let mut c = Card::new(k, v).map_err(|e| self.fits(e))?;
            if !comment.is_empty() {
                c.comment = Some(comment.into());
            }
            Ok(c)
        };
        let int = |n: usize| Value::Integer(n as i64);
        let text = |s: &str| Value::String(s.into());
        let mut cards = vec![
            card("XTENSION", text("BINTABLE"), "binary table extension")?,
            card("BITPIX", Value::Integer(8), "")?,
            card("NAXIS", Value::Integer(2), "")?,
            card(
                "NAXIS1",
                int(FITS_ROW_HEAD + 4 * l.values()),
                "bytes per row",
            )?,
            card(
                "NAXIS2",
                Value::Integer(rows as i64),
                "rows (frames written)",
            )?,
            card("PCOUNT", Value::Integer(0), "")?,
            card("GCOUNT", Value::Integer(1), "")?,
            card("TFIELDS", Value::Integer(6), "columns")?,
        ];
        let columns = [
            ("FRAME", "1K".to_string(), "", "frame counter"),
            ("LATENCY", "1K".to_string(), "ns", "step latency"),
            (
                "FLAGS",
                "1J".to_string(),
                "",
                "1 = frame rejected, commands held",
            ),
            (
                "SLOPES",
                format!("{}E", l.slopes),
                "",
                "slopes of the frame",
            ),
            (
                "TWEETER",
                format!("{}E", l.tweeter),
                "m",
                "tweeter commands after the step",
            ),
            (
                "WOOFER",
                format!("{}E", l.woofer),
                "m",
                "woofer commands after the step",
            ),
        ];
        for (i, (name, form, unit, what)) in columns.into_iter().enumerate() {
            let n = i + 1;
            cards.push(card(&format!("TTYPE{n}"), text(name), what)?);
            cards.push(card(&format!("TFORM{n}"), text(&form), "")?);
            if !unit.is_empty() {
                cards.push(card(&format!("TUNIT{n}"), text(unit), "")?);
            }
        }
        cards.push(card(
            "EXTNAME",
            text(FITS_TABLE),
            "wtao real-time telemetry",
        )?);
        cards.push(card(
            "DROPPED",
            Value::Integer(dropped as i64),
            "records dropped: the writer fell behind",
        )?);
        fitsio_pure::header::serialize_header(&cards).map_err(|e| self.fits(e))
    }
}

impl TelemetrySink for FitsSink {
    fn begin(&mut self, layout: &RecordLayout) -> Result<()> {
        use fitsio_pure::header::Card;
        use fitsio_pure::value::Value;
        self.layout = *layout;
        let primary: Vec<Card> = [
            ("SIMPLE", Value::Logical(true)),
            ("BITPIX", Value::Integer(8)),
            ("NAXIS", Value::Integer(0)),
            ("EXTEND", Value::Logical(true)),
            ("ORIGIN", Value::String("wtao".into())),
        ]
        .into_iter()
        .map(|(k, v)| Card::new(k, v).map_err(|e| self.fits(e)))
        .collect::<Result<_>>()?;
        let head = fitsio_pure::header::serialize_header(&primary).map_err(|e| self.fits(e))?;
        let table = self.table_header(0, 0)?;
        let (tmp, file) = crate::io::output::Temp::beside(&self.path, "")?;
        self.tmp = Some(tmp);
        let mut w = BufWriter::with_capacity(1 << 20, file);
        w.write_all(&head).map_err(|e| self.io(e))?;
        w.write_all(&table).map_err(|e| self.io(e))?;
        self.table_at = head.len() as u64;
        self.scratch = Vec::with_capacity(FITS_ROW_HEAD + 4 * layout.values());
        self.out = Some(w);
        Ok(())
    }

    fn write(&mut self, r: &Record<'_>) -> Result<()> {
        let Some(w) = self.out.as_mut() else {
            return Err(Error::Thread("telemetry sink written before begin".into()));
        };
        // FITS is big-endian; LATENCY is a signed 64-bit column, FLAGS a signed 32-bit one.
        let b = &mut self.scratch;
        b.clear();
        b.extend_from_slice(&(r.frame as i64).to_be_bytes());
        b.extend_from_slice(&i64::from(r.latency_ns).to_be_bytes());
        b.extend_from_slice(&(r.flags as i32).to_be_bytes());
        for v in [r.slopes, r.tweeter, r.woofer] {
            b.extend(v.iter().flat_map(|x| x.to_be_bytes()));
        }
        let res = w.write_all(b);
        res.map_err(|e| self.io(e))?;
        self.rows += 1;
        Ok(())
    }

    fn finish(&mut self, dropped: u64) -> Result<()> {
        let Some(w) = self.out.take() else {
            return Ok(());
        };
        let tmp = self.tmp.take();
        (|| {
            let mut file = w.into_inner().map_err(|e| self.io(e.into_error()))?;
            let data = self.rows * (FITS_ROW_HEAD + 4 * self.layout.values()) as u64;
            let pad = (2880 - data % 2880) % 2880;
            file.write_all(&vec![0u8; pad as usize])
                .map_err(|e| self.io(e))?;
            let header = self.table_header(self.rows, dropped)?;
            file.seek(SeekFrom::Start(self.table_at))
                .and_then(|_| file.write_all(&header))
                .and_then(|_| file.sync_all())
                .map_err(|e| self.io(e))?;
            // Dropped unless committed: a failed finish leaves no temporary file.
            tmp.map_or(Ok(()), crate::io::output::Temp::commit)
        })()
    }
}

/// What [`read_fits`] found besides the records.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FitsTelemetry {
    /// The vectors' lengths, from the column formats.
    pub layout: RecordLayout,
    /// Rows in the table (`NAXIS2`).
    pub rows: u64,
    /// Records the writer dropped (`DROPPED`).
    pub dropped: u64,
}

/// Reads a [`FitsSink`] file, calling `f` for each row in order. A file that is not one (no
/// `TELEMETRY` table, other columns) or whose rows run past its end is an error naming the file.
pub fn read_fits(path: &Path, mut f: impl FnMut(Record<'_>)) -> Result<FitsTelemetry> {
    use fitsio_pure::value::Value;
    let bad = |what: String| Error::Fits {
        path: path.to_path_buf(),
        hdu: FITS_TABLE.into(),
        problem: what,
    };
    let len = std::fs::metadata(path)
        .map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?
        .len();
    let file = File::open(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut reader = fitsio_pure::stream::FitsReader::new(BufReader::with_capacity(1 << 20, file));
    let mut table = None;
    while let Some(h) = reader
        .next_hdu()
        .map_err(|e| bad(format!("not a readable FITS file: {e}")))?
    {
        let is_ours = h.cards.iter().any(|c| {
            c.keyword_str() == "EXTNAME"
                && matches!(&c.value, Some(Value::String(s)) if s.trim() == FITS_TABLE)
        });
        if is_ours {
            table = Some(h.clone());
            break;
        }
    }
    let Some(h) = table else {
        return Err(bad("no such binary table in the file".into()));
    };
    let int = |k: &str| {
        h.cards
            .iter()
            .find(|c| c.keyword_str() == k)
            .and_then(|c| match c.value {
                Some(Value::Integer(n)) => Some(n),
                _ => None,
            })
            .ok_or_else(|| bad(format!("no integer header key {k}")))
    };
    let form = |n: usize| {
        h.cards
            .iter()
            .find(|c| c.keyword_str() == format!("TFORM{n}"))
            .and_then(|c| match &c.value {
                Some(Value::String(s)) => Some(s.trim().to_string()),
                _ => None,
            })
            .unwrap_or_default()
    };
    let repeat = |n: usize| -> Result<usize> {
        let s = form(n);
        s.strip_suffix('E')
            .and_then(|r| r.parse().ok())
            .ok_or_else(|| bad(format!("column {n} has TFORM{n} = '{s}', not nE")))
    };
    if (form(1), form(2), form(3)) != ("1K".into(), "1K".into(), "1J".into()) {
        return Err(bad(
            "not a wtao telemetry table (FRAME, LATENCY, FLAGS)".into()
        ));
    }
    let layout = RecordLayout {
        slopes: repeat(4)?,
        tweeter: repeat(5)?,
        woofer: repeat(6)?,
    };
    let width = FITS_ROW_HEAD + 4 * layout.values();
    let rows = int("NAXIS2")?.max(0) as u64;
    if int("NAXIS1")? != width as i64 {
        return Err(bad(format!(
            "NAXIS1 = {}, its columns need {width} bytes per row",
            int("NAXIS1")?
        )));
    }
    let need = h.data_start as u64 + rows * width as u64;
    if need > len {
        return Err(bad(format!(
            "truncated: {rows} rows need {need} bytes, the file holds {len}"
        )));
    }
    let dropped = int("DROPPED").unwrap_or(0).max(0) as u64;
    let mut r = reader.into_inner();
    let mut buf = vec![0u8; width];
    let mut values = vec![0.0f32; layout.values()];
    for k in 0..rows {
        r.read_exact(&mut buf).map_err(|e| Error::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(e.kind(), format!("row {k}: {e}")),
        })?;
        for (v, b) in values.iter_mut().zip(buf[FITS_ROW_HEAD..].chunks_exact(4)) {
            *v = f32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        }
        let (s, rest) = values.split_at(layout.slopes);
        let (t, w) = rest.split_at(layout.tweeter);
        let be8 = |b: &[u8]| i64::from_be_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
        f(Record {
            frame: be8(&buf[..8]) as u64,
            latency_ns: be8(&buf[8..16]).clamp(0, i64::from(u32::MAX)) as u32,
            flags: i32::from_be_bytes([buf[16], buf[17], buf[18], buf[19]]) as u32,
            slopes: s,
            tweeter: t,
            woofer: w,
        });
    }
    Ok(FitsTelemetry {
        layout,
        rows,
        dropped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::law::Gains;
    use crate::rtc::{RtController, RtOptions, Shape, Strokes};

    fn controller() -> RtController {
        let shape = Shape {
            slopes: 96,
            tweeter_actuators: 60,
            woofer_actuators: 8,
            woofer_modes: 6,
        };
        let strokes = Strokes::uniform(shape, 1.0, 1.0);
        RtController::synthetic(
            shape,
            Gains::paper(0.8, 0.99, 0.4),
            strokes,
            RtOptions::new(0.8, 0),
            1,
        )
        .unwrap()
    }

    fn layout(rt: &RtController) -> RecordLayout {
        let s = rt.shape();
        RecordLayout {
            slopes: s.slopes,
            tweeter: s.tweeter_actuators,
            woofer: s.woofer_actuators,
        }
    }

    #[test]
    #[ignore = "10^5 frames: slow unoptimised; run with cargo test --release -p wtao rtc -- --ignored"]
    fn rtc_telemetry_keeps_every_record_of_1e5_frames_at_full_speed() {
        keeps_every_record(100_000);
    }

    #[test]
    fn rtc_telemetry_keeps_every_record_of_5000_frames_at_full_speed() {
        keeps_every_record(5000);
    }

    #[test]
    #[ignore = "10^5 frames to FITS (66 MB): run with cargo test --release -p wtao rtc -- --ignored"]
    fn rtc_fits_telemetry_keeps_every_record_of_1e5_frames_at_full_speed() {
        fits_keeps_every_record(100_000);
    }

    #[test]
    fn rtc_fits_telemetry_keeps_every_record_of_1e4_frames_at_full_speed() {
        fits_keeps_every_record(10_000);
    }

    /// The layout, the cycled slopes and the last frame's (tweeter, woofer) commands.
    type Recorded = (RecordLayout, Vec<Vec<f32>>, (Vec<f32>, Vec<f32>));

    /// Steps the controller `frames` times as fast as it goes, offering every frame to `sink`
    /// (flagged by `flag(k)`), runs `before_finish`, then finishes and checks nothing was dropped.
    /// Returns the cycled slopes (frame k used `slopes[k % 16]`) and the last frame's commands.
    fn record_every_frame(
        frames: u64,
        sink: Box<dyn TelemetrySink>,
        flag: impl Fn(u64) -> u32,
        before_finish: impl FnOnce(),
    ) -> Recorded {
        let mut rt = controller();
        let l = layout(&rt);
        let mut tel = Telemetry::start(l, 1 << 14, sink).unwrap();
        let slopes: Vec<Vec<f32>> = (0..16)
            .map(|k| {
                (0..l.slopes)
                    .map(|i| ((i * 5 + k) as f32 * 0.07).cos())
                    .collect()
            })
            .collect();
        let mut last = (vec![], vec![]);
        for k in 0..frames {
            let s = &slopes[(k % 16) as usize];
            let t0 = std::time::Instant::now();
            let (t, w) = rt.step(s).unwrap();
            let ns = t0.elapsed().as_nanos() as u32;
            tel.record(k, ns, flag(k), s, t, w).unwrap();
            if k == frames - 1 {
                last = (t.to_vec(), w.to_vec());
            }
        }
        before_finish();
        let sum = tel.finish().unwrap();
        assert_eq!(
            sum,
            TelemetrySummary {
                recorded: frames,
                written: frames,
                dropped: 0
            }
        );
        (l, slopes, last)
    }

    /// Every frame to a FITS sink; then counts the rows in the file and checks each against what
    /// was recorded.
    fn fits_keeps_every_record(frames: u64) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("loop.fits");
        let flag = |k: u64| if k % 1000 == 7 { FLAG_REJECTED } else { 0 };
        let (l, slopes, last) = record_every_frame(
            frames,
            Box::new(FitsSink::new(&path).unwrap()),
            flag,
            || assert!(!path.exists(), "the file appears only when finished"),
        );
        let mut next = 0u64;
        let got = read_fits(&path, |r| {
            assert_eq!(r.frame, next);
            assert_eq!(r.slopes, &slopes[(next % 16) as usize][..]);
            assert_eq!(r.flags, u32::from(next % 1000 == 7));
            if next == frames - 1 {
                assert_eq!((r.tweeter, r.woofer), (&last.0[..], &last.1[..]));
            }
            next += 1;
        })
        .unwrap();
        assert_eq!(
            got,
            FitsTelemetry {
                layout: l,
                rows: frames,
                dropped: 0
            }
        );
        assert_eq!(next, frames, "rows counted in the file");
        let bytes = std::fs::metadata(&path).unwrap().len();
        assert_eq!(bytes % 2880, 0, "whole FITS blocks");
        let left: Vec<_> = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(".tmp-"))
            .collect();
        assert!(left.is_empty(), "temporary files left: {left:?}");
    }

    /// A sink that blocks every write until the test opens the gate: a disk that has stopped.
    struct Gated<S> {
        open: Arc<AtomicBool>,
        inner: S,
    }
    impl<S: TelemetrySink> TelemetrySink for Gated<S> {
        fn begin(&mut self, l: &RecordLayout) -> Result<()> {
            self.inner.begin(l)
        }
        fn write(&mut self, r: &Record<'_>) -> Result<()> {
            while !self.open.load(Ordering::Acquire) {
                std::thread::sleep(Duration::from_micros(200));
            }
            self.inner.write(r)
        }
        fn finish(&mut self, dropped: u64) -> Result<()> {
            self.inner.finish(dropped)
        }
    }

    #[test]
    fn rtc_stalled_fits_sink_drops_with_a_counter_never_blocks_and_never_grows() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stalled.fits");
        let mut rt = controller();
        let l = layout(&rt);
        let open = Arc::new(AtomicBool::new(false));
        let sink = Gated {
            open: open.clone(),
            inner: FitsSink::new(&path).unwrap(),
        };
        let cap = 64u64;
        let mut tel = Telemetry::start(l, cap as usize, Box::new(sink)).unwrap();
        let bytes = tel.ring_bytes();
        let s = vec![0.1f32; l.slopes];
        let frames = 3000u64;
        let mut kept = vec![];
        // The writer is stuck on its first record for the whole loop: a step that waited on it
        // would never return, and a ring that grew would hold every frame.
        for k in 0..frames {
            let (t, w) = rt.step(&s).unwrap();
            if tel.record(k, 0, 0, &s, t, w).unwrap() {
                kept.push(k);
            }
        }
        assert_eq!(tel.ring_bytes(), bytes, "the ring never grows");
        assert_eq!(tel.dropped(), frames - cap);
        assert_eq!(
            kept,
            (0..cap).collect::<Vec<_>>(),
            "the first ring-full is kept"
        );
        open.store(true, Ordering::Release);
        let sum = tel.finish().unwrap();
        assert_eq!(
            sum,
            TelemetrySummary {
                recorded: frames,
                written: cap,
                dropped: frames - cap
            }
        );
        let mut rows = vec![];
        let got = read_fits(&path, |r| rows.push(r.frame)).unwrap();
        assert_eq!(rows, kept, "the file holds exactly the kept records");
        assert_eq!((got.rows, got.dropped), (cap, frames - cap));
    }

    #[test]
    fn rtc_fits_telemetry_refuses_truncated_and_foreign_files() {
        let l = RecordLayout {
            slopes: 3,
            tweeter: 2,
            woofer: 1,
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.fits");
        let mut tel = Telemetry::start(l, 8, Box::new(FitsSink::new(&path).unwrap())).unwrap();
        for k in 0..5 {
            tel.record(
                k,
                1000 + k as u32,
                0,
                &[1.0, 2.0, 3.0],
                &[4.0, 5.0],
                &[-6.0],
            )
            .unwrap();
        }
        tel.finish().unwrap();
        let mut n = 0;
        let got = read_fits(&path, |r| {
            assert_eq!((r.frame, r.latency_ns), (n, 1000 + n as u32));
            assert_eq!(
                (r.slopes, r.tweeter, r.woofer),
                (&[1.0, 2.0, 3.0][..], &[4.0, 5.0][..], &[-6.0][..])
            );
            n += 1;
        })
        .unwrap();
        assert_eq!((got.layout, got.rows, n), (l, 5, 5));
        // 5 rows of 44 bytes after two header blocks: cut inside the rows.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..2 * 2880 + 100]).unwrap();
        let e = read_fits(&path, |_| {}).unwrap_err().to_string();
        assert!(e.contains("truncated") && e.contains("TELEMETRY"), "{e}");
        // A design-style file without the table.
        let m = faer::Mat::from_fn(2, 2, |i, j| (i + j) as f64);
        crate::io::fits::write(
            &path,
            &[],
            &[crate::io::fits::Hdu::matrix("H_T", m.as_ref(), "")],
        )
        .unwrap();
        let e = read_fits(&path, |_| {}).unwrap_err().to_string();
        assert!(e.contains("no such binary table"), "{e}");
        assert!(matches!(
            read_fits(&dir.path().join("none.fits"), |_| {}),
            Err(Error::Io { .. })
        ));
    }

    fn keeps_every_record(frames: u64) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("loop.tlm");
        let (l, slopes, _) = record_every_frame(
            frames,
            Box::new(BinarySink::new(&path).unwrap()),
            |_| 0,
            || {},
        );
        let mut next = 0u64;
        let got = read_binary(&path, |r| {
            assert_eq!(r.frame, next);
            assert_eq!(r.slopes, &slopes[(next % 16) as usize][..]);
            next += 1;
        })
        .unwrap();
        assert_eq!(got, l);
        assert_eq!(next, frames, "records counted in the file");
    }

    /// A sink that takes 5 ms per record: a disk far slower than the loop.
    struct Slow(u64);
    impl TelemetrySink for Slow {
        fn begin(&mut self, _: &RecordLayout) -> Result<()> {
            Ok(())
        }
        fn write(&mut self, _: &Record<'_>) -> Result<()> {
            std::thread::sleep(Duration::from_millis(5));
            self.0 += 1;
            Ok(())
        }
        fn finish(&mut self, _: u64) -> Result<()> {
            Ok(())
        }
    }

    #[test]
    fn rtc_slow_sink_drops_with_a_counter_and_bounded_memory() {
        let mut rt = controller();
        let l = layout(&rt);
        let mut tel = Telemetry::start(l, 64, Box::new(Slow(0))).unwrap();
        let bytes = tel.ring_bytes();
        let s = vec![0.1f32; l.slopes];
        let mut kept = 0u64;
        let frames = 2000u64;
        for k in 0..frames {
            let (t, w) = rt.step(&s).unwrap();
            kept += u64::from(tel.record(k, 0, 0, &s, t, w).unwrap());
        }
        assert_eq!(tel.ring_bytes(), bytes, "the ring never grows");
        // The counters say the loop never waited: a record that waited for the 5 ms sink would
        // have been kept, and 2000 frames in a 64-slot ring would then drop none.
        assert!(tel.dropped() > 0 && kept < frames);
        let sum = tel.finish().unwrap();
        assert_eq!(sum.recorded, frames);
        assert_eq!(sum.written + sum.dropped, frames);
        assert_eq!(sum.written, kept);
    }

    #[test]
    fn rtc_telemetry_refuses_wrong_lengths_and_bad_files() {
        let l = RecordLayout {
            slopes: 3,
            tweeter: 2,
            woofer: 1,
        };
        let mut tel = Telemetry::start(l, 4, Box::new(Slow(0))).unwrap();
        let e = tel
            .record(0, 0, 0, &[0.0; 3], &[0.0; 3], &[0.0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("(3, 2, 1)") && e.contains("(3, 3, 1)"), "{e}");
        assert!(Telemetry::start(l, 0, Box::new(Slow(0))).is_err());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tlm");
        let mut tel = Telemetry::start(l, 4, Box::new(BinarySink::new(&path).unwrap())).unwrap();
        tel.record(7, 1, FLAG_REJECTED, &[1.0, 2.0, 3.0], &[4.0, 5.0], &[6.0])
            .unwrap();
        tel.finish().unwrap();
        let mut n = 0;
        read_binary(&path, |r| {
            assert_eq!((r.frame, r.latency_ns, r.flags), (7, 1, FLAG_REJECTED));
            assert_eq!(
                (r.slopes, r.tweeter, r.woofer),
                (&[1.0, 2.0, 3.0][..], &[4.0, 5.0][..], &[6.0][..])
            );
            n += 1;
        })
        .unwrap();
        assert_eq!(n, 1);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        let e = read_binary(&path, |_| {}).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        std::fs::write(&path, b"not telemetry at all").unwrap();
        assert!(
            read_binary(&path, |_| {})
                .unwrap_err()
                .to_string()
                .contains("magic")
        );
    }
}
