//! Output files that are never half-written and never replace what they should write through.
//!
//! - A regular file (or a new name) is written to a temporary file beside it and renamed over it
//!   only when complete ([`write_atomic`], or [`Temp::beside`] then [`Temp::commit`]). Behind a
//!   symbolic link, the file the link points to is the one replaced; the link stays.
//! - Every temporary file is created exclusively (`O_CREAT | O_EXCL`, mode 0600, a random name
//!   `.tmp-PID-RANDOM-NAME`, by the `tempfile` crate), so a link planted at a predictable name is
//!   never followed; the ones a killed run left beside the target (its process gone, owned by
//!   this user, a regular file) are removed when the next temporary of that target is made.
//! - A device, a FIFO or a `/dev/stdout`-style link to one is written *through*: the output is
//!   still made whole in a temporary file first (in the system's temporary folder), then copied
//!   into the device, which is never replaced.
//! - A report folder ([`StagedFolder`]) is written in a hidden folder beside it and swapped into
//!   place whole, or not at all.
//!
//! [`check_writable`] refuses, before any work, a target that cannot be written: a missing or
//! read-only folder, a folder given as a file, a socket.

use std::fs;
use std::io::{self, BufWriter, Write};
use std::os::unix::fs::FileTypeExt;
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// What an output path is once links are followed.
enum Target {
    /// A regular file, or a name to create: replaced atomically at this (resolved) path.
    Regular(PathBuf),
    /// A device or FIFO: written through the path as given.
    Special(PathBuf),
}

/// Follows `path` to what a write would reach. Errors are for the caller to name.
fn target_of(path: &Path) -> std::result::Result<Target, String> {
    match fs::metadata(path) {
        Ok(m) if m.is_dir() => Err("is a folder; give a file name".into()),
        Ok(m) if m.is_file() => fs::canonicalize(path)
            .map(Target::Regular)
            .map_err(|e| format!("cannot resolve the path: {e}")),
        Ok(m) if m.file_type().is_socket() => Err("is a socket, which cannot be written".into()),
        Ok(_) => Ok(Target::Special(path.to_path_buf())),
        Err(e) if e.kind() == io::ErrorKind::NotFound => dangling(path).map(Target::Regular),
        Err(e) => Err(format!("cannot be reached: {e}")),
    }
}

/// Where a write creates a file that does not exist yet: the end of a chain of dangling links,
/// or `path` itself.
fn dangling(path: &Path) -> std::result::Result<PathBuf, String> {
    let mut p = path.to_path_buf();
    for _ in 0..40 {
        match fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => {
                let to = fs::read_link(&p).map_err(|e| format!("cannot read the link: {e}"))?;
                p = if to.is_absolute() {
                    to
                } else {
                    parent_dir(&p).join(to)
                };
            }
            _ => return Ok(p),
        }
    }
    Err("is a chain of more than 40 symbolic links".into())
}

/// Checks, before any work is done, that `path` can be written: its folder exists and takes a
/// new file (tried), it is not a folder or a socket, a device opens for writing.
///
/// `flag` names the option or key that gave the path, for the error message.
pub fn check_writable(path: &Path, flag: &str) -> Result<()> {
    let refuse = |why: String| Error::invalid(flag, path.display(), why);
    match target_of(path).map_err(refuse)? {
        Target::Regular(file) => {
            let parent = parent_dir(&file);
            if !parent.is_dir() {
                return Err(refuse(format!(
                    "the folder {} does not exist",
                    parent.display()
                )));
            }
            // An exclusive probe with a random name, removed when dropped.
            tempfile::Builder::new()
                .prefix(".tmp-probe-")
                .tempfile_in(parent)
                .map_err(|e| {
                    refuse(format!(
                        "cannot write in the folder {}: {e}",
                        parent.display()
                    ))
                })?;
        }
        Target::Special(device) => {
            // A FIFO may get its reader later; opening it now could block, so only devices
            // are tried.
            let fifo = fs::metadata(&device).is_ok_and(|m| m.file_type().is_fifo());
            if !fifo {
                fs::OpenOptions::new()
                    .write(true)
                    .open(&device)
                    .map_err(|e| refuse(format!("cannot be opened for writing: {e}")))?;
            }
        }
    }
    Ok(())
}

/// Checks that the file system of `path` has room for `bytes` more (a run's telemetry, say);
/// the error names `flag` and its `value`. Where the free space cannot be read, nothing is
/// refused.
pub fn check_space(
    path: &Path,
    bytes: u64,
    flag: &str,
    value: impl std::fmt::Display,
) -> Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let dir = match target_of(path) {
        Ok(Target::Regular(file)) => parent_dir(&file).to_path_buf(),
        _ => return Ok(()),
    };
    let Ok(c) = std::ffi::CString::new(dir.as_os_str().as_bytes()) else {
        return Ok(());
    };
    // SAFETY: statvfs is plain data, for which all-zero bytes are a valid value.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a NUL-terminated path and a statvfs the call fills; neither outlives the call.
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return Ok(());
    }
    let free = st.f_bavail as u64 * st.f_frsize as u64;
    if bytes > free {
        let size = |b: u64| {
            if b >= 1_000_000_000 {
                format!("{:.1} GB", b as f64 / 1e9)
            } else {
                format!("{:.1} MB", b as f64 / 1e6)
            }
        };
        return Err(Error::invalid(
            flag,
            value,
            format!(
                "its recording ({}) needs {} and the disk of {} has {} free",
                file_name(path),
                size(bytes),
                dir.display(),
                size(free)
            ),
        ));
    }
    Ok(())
}

/// Writes `path` whole or not at all (see the [module documentation](self)): `fill` writes into a
/// temporary file, which becomes `path` only when `fill` succeeds. On any error the temporary
/// file is removed and `path` is untouched.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> io::Result<()>,
{
    let (tmp, file) = Temp::beside(path, "")?;
    let result = (|| {
        let mut w = BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()
    })();
    match result {
        Ok(()) => tmp.commit(),
        Err(source) => Err(Error::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

/// A temporary file for an output (see the [module documentation](self)): made exclusively,
/// removed when dropped unless [`Temp::commit`] put it in place.
#[derive(Debug)]
pub struct Temp {
    path: PathBuf,
    target: PathBuf,
    committed: bool,
}

impl Temp {
    /// A new temporary file for the output `target` (named `.tmp-PID-RANDOM-NAME` then `suffix`):
    /// beside the file a write reaches, or in the system's temporary folder for a device. Stale
    /// temporaries of `target` are removed first.
    pub fn beside(target: &Path, suffix: &str) -> Result<(Temp, fs::File)> {
        let name = file_name(target);
        let dir = match target_of(target) {
            Ok(Target::Regular(file)) => parent_dir(&file).to_path_buf(),
            // A device, or a path that cannot be written (the commit then fails, naming it).
            _ => std::env::temp_dir(),
        };
        remove_stale_temps(&dir, &name);
        let made = tempfile::Builder::new()
            .prefix(&format!(".tmp-{}-", std::process::id()))
            // The extension stays last so writers that pick a format from it (PNG, FITS) work.
            .suffix(&format!("-{name}{suffix}"))
            .rand_bytes(8)
            .tempfile_in(&dir)
            .map_err(|source| Error::Io {
                path: dir.join(format!(".tmp-*-{name}{suffix}")),
                source,
            })?;
        let (file, path) = made.keep().map_err(|e| Error::Io {
            path: e.file.path().to_path_buf(),
            source: e.error,
        })?;
        let temp = Temp {
            path,
            target: target.to_path_buf(),
            committed: false,
        };
        Ok((temp, file))
    }

    /// The temporary file, for writers that need a path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Puts the finished temporary file in place: renamed over a regular file, copied into a
    /// device. The temporary file is gone afterwards either way.
    pub fn commit(mut self) -> Result<()> {
        let io_err = |source| Error::Io {
            path: self.target.clone(),
            source,
        };
        let result = match target_of(&self.target) {
            Ok(Target::Regular(file)) => fs::rename(&self.path, file),
            Ok(Target::Special(device)) => (|| {
                let mut from = fs::File::open(&self.path)?;
                let mut to = fs::OpenOptions::new().write(true).open(device)?;
                io::copy(&mut from, &mut to)?;
                to.flush()
            })(),
            Err(why) => Err(io::Error::other(why)),
        };
        if result.is_ok() {
            self.committed = true;
        }
        result.map_err(io_err)
    }
}

impl Drop for Temp {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_file(&self.path);
        }
    }
}

/// Removes from `dir` the temporaries of the output `name` (`.tmp-PID-…-NAME`, `….spool`, and the
/// older `.tmp-PID-NAME`) that a killed run left: only regular files of this user whose process
/// is gone; a link is never followed (it is not a regular file to `lstat`).
fn remove_stale_temps(dir: &Path, name: &str) {
    use std::os::unix::fs::MetadataExt;
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = file.strip_prefix(".tmp-") else {
            continue;
        };
        let Some((pid, rest)) = rest.split_once('-') else {
            continue;
        };
        let rest = rest.strip_suffix(".spool").unwrap_or(rest);
        let ours = rest == name || rest.ends_with(&format!("-{name}"));
        let Ok(pid) = pid.parse::<libc::pid_t>() else {
            continue;
        };
        let safe = ours
            && pid > 0
            && process_gone(pid)
            && fs::symlink_metadata(e.path()).is_ok_and(|m| m.is_file() && m.uid() == me);
        if safe {
            let _ = fs::remove_file(e.path());
        }
    }
}

/// Whether no process `pid` exists.
fn process_gone(pid: libc::pid_t) -> bool {
    // SAFETY: signal 0 only asks whether the process exists.
    let failed = unsafe { libc::kill(pid, 0) } == -1;
    failed && io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH)
}

fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// A report folder replaced whole or not at all: its files are written into a hidden folder
/// beside it ([`StagedFolder::path`]), which [`StagedFolder::commit`] swaps into place in one
/// rename (`renameat2` with `RENAME_EXCHANGE`); dropped without a commit, the hidden folder is
/// removed and the previous report stays as it was.
///
/// A folder is replaced only when it is new, empty, or holds nothing but a report's files
/// (`.json`, `.csv`, `.fits`, `.png`, in folders of the same), with a `summary.json`, so that
/// `--out ~` cannot delete a home folder.
#[derive(Debug)]
pub struct StagedFolder {
    target: PathBuf,
    staging: PathBuf,
    committed: bool,
}

impl StagedFolder {
    /// Stages a new content for the folder `target` (created, with its parents, on commit).
    /// `flag` names the option that gave it. Hidden folders left by runs that were killed are
    /// removed.
    pub fn begin(target: &Path, flag: &str) -> Result<StagedFolder> {
        let refuse = |why: String| Error::invalid(flag, target.display(), why);
        // Behind a link, the folder it points to is replaced and the link stays.
        let resolved = match fs::metadata(target) {
            Ok(m) if m.is_dir() => {
                let real = fs::canonicalize(target)
                    .map_err(|e| refuse(format!("cannot resolve the folder: {e}")))?;
                if let Some(other) = foreign_entry(&real) {
                    return Err(refuse(format!(
                        "the folder holds {}, which is not part of a wtao report; give a new or \
                         empty folder, or a previous report",
                        other.display()
                    )));
                }
                real
            }
            Ok(_) => return Err(refuse("it is a file, not a folder".into())),
            Err(e) if e.kind() == io::ErrorKind::NotFound => dangling(target).map_err(refuse)?,
            Err(e) => return Err(refuse(format!("cannot be reached: {e}"))),
        };
        let name = file_name(&resolved);
        if name.is_empty() || name == ".." {
            return Err(refuse("give the folder a name".into()));
        }
        let parent = parent_dir(&resolved).to_path_buf();
        fs::create_dir_all(&parent).map_err(|e| {
            refuse(format!(
                "cannot create the folder {}: {e}",
                parent.display()
            ))
        })?;
        remove_stale(&parent, &name);
        let staging = parent.join(format!(".{name}.partial-{}", std::process::id()));
        let _ = fs::remove_dir_all(&staging);
        fs::create_dir(&staging).map_err(|e| {
            refuse(format!(
                "cannot write in the folder {}: {e}",
                parent.display()
            ))
        })?;
        Ok(StagedFolder {
            target: resolved,
            staging,
            committed: false,
        })
    }

    /// Where the report's files go until the commit.
    pub fn path(&self) -> &Path {
        &self.staging
    }

    /// Where a file named for the finished folder goes now: `path` inside the target folder (an
    /// AOT file written into the report, say) moves into the staged one; others stay.
    pub fn place(&self, path: &Path, given: &Path) -> PathBuf {
        let parent = parent_dir(path);
        let inside = path
            .strip_prefix(given)
            .ok()
            .map(Path::to_path_buf)
            .or_else(|| {
                let real = fs::canonicalize(parent).ok()?;
                let rest = real.strip_prefix(&self.target).ok()?;
                Some(rest.join(path.file_name()?))
            });
        match inside {
            Some(rest) if !rest.as_os_str().is_empty() => self.staging.join(rest),
            _ => path.to_path_buf(),
        }
    }

    /// Swaps the staged folder into place; the previous report is then removed.
    pub fn commit(mut self) -> Result<()> {
        let io_err = |source| Error::Io {
            path: self.target.clone(),
            source,
        };
        if fs::symlink_metadata(&self.target).is_ok() {
            exchange(&self.staging, &self.target).map_err(io_err)?;
            // The staging name now holds the previous report.
            let _ = fs::remove_dir_all(&self.staging);
        } else {
            fs::rename(&self.staging, &self.target).map_err(io_err)?;
        }
        self.committed = true;
        Ok(())
    }
}

impl Drop for StagedFolder {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_dir_all(&self.staging);
        }
    }
}

/// Swaps two paths in one step (Linux `renameat2(RENAME_EXCHANGE)`); where the file system
/// cannot, the previous folder is moved aside, the new one renamed in, the old one removed by
/// the caller.
fn exchange(a: &Path, b: &Path) -> io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        std::ffi::CString::new(p.as_os_str().as_bytes())
            .map_err(|_| io::Error::other("a path holds a NUL byte"))
    };
    let (ca, cb) = (c(a)?, c(b)?);
    // SAFETY: two NUL-terminated paths, valid for the call.
    let r = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if r == 0 {
        return Ok(());
    }
    let e = io::Error::last_os_error();
    if !matches!(e.raw_os_error(), Some(libc::EINVAL) | Some(libc::ENOSYS)) {
        return Err(e);
    }
    let aside = a.with_extension("old");
    fs::rename(b, &aside)?;
    if let Err(e) = fs::rename(a, b) {
        let _ = fs::rename(&aside, b);
        return Err(e);
    }
    fs::rename(&aside, a)
}

/// The first entry of `dir` that a report does not hold, if any (see [`StagedFolder`]).
fn foreign_entry(dir: &Path) -> Option<PathBuf> {
    fn walk(dir: &Path, depth: usize, summary: &mut bool) -> Option<PathBuf> {
        let Ok(entries) = fs::read_dir(dir) else {
            return Some(dir.to_path_buf());
        };
        for e in entries.flatten() {
            let p = e.path();
            let Ok(t) = e.file_type() else {
                return Some(p);
            };
            if t.is_dir() && depth == 0 {
                if let Some(f) = walk(&p, 1, summary) {
                    return Some(f);
                }
            } else if t.is_file() {
                let ext = p.extension().and_then(|x| x.to_str()).unwrap_or("");
                if !matches!(ext, "json" | "csv" | "fits" | "png") {
                    return Some(p);
                }
                *summary |= p.file_name().is_some_and(|n| n == "summary.json");
            } else {
                return Some(p);
            }
        }
        None
    }
    let mut summary = false;
    let empty = fs::read_dir(dir).is_ok_and(|mut d| d.next().is_none());
    match walk(dir, 0, &mut summary) {
        Some(p) => Some(p),
        None if empty || summary => None,
        None => Some(dir.join("(no summary.json)")),
    }
}

/// Removes hidden staging folders of `name` whose process is gone.
fn remove_stale(parent: &Path, name: &str) {
    let prefix = format!(".{name}.partial-");
    let Ok(entries) = fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = file
            .strip_prefix(&prefix)
            .and_then(|p| p.parse::<libc::pid_t>().ok())
        else {
            continue;
        };
        if process_gone(pid) {
            let _ = fs::remove_dir_all(e.path());
        }
    }
}
/// Restores the default action of SIGPIPE (Rust ignores it): a command whose standard output is a
/// pipe the reader has closed (`wtao transfer --csv /dev/stdout | head`) then ends quietly, as
/// other Unix tools do, instead of panicking on the failed print. Not for the live loop, which
/// must not die because a reader went away.
pub fn end_quietly_on_closed_pipe() {
    // SAFETY: setting a signal's disposition to SIG_DFL has no preconditions.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::FileTypeExt;

    #[test]
    fn failed_write_leaves_nothing() {
        let dir = std::env::temp_dir().join(format!("wtao-output-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let target = dir.join("a.csv");
        let err = write_atomic(&target, |w| {
            w.write_all(b"half")?;
            Err(io::Error::other("interrupted"))
        });
        assert!(err.is_err());
        assert!(!target.exists());
        assert_eq!(
            fs::read_dir(&dir).unwrap().count(),
            0,
            "temporary file left behind"
        );
        write_atomic(&target, |w| w.write_all(b"whole")).unwrap();
        assert_eq!(fs::read_to_string(&target).unwrap(), "whole");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_folder_is_refused_up_front() {
        let e = check_writable(Path::new("/no/such/folder/x.csv"), "--csv").unwrap_err();
        assert!(e.to_string().contains("--csv"), "{e}");
        assert!(e.to_string().contains("does not exist"), "{e}");
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("wtao-output-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_link_is_written_through_and_kept() {
        let dir = scratch("link");
        let real = dir.join("real.csv");
        fs::write(&real, "old").unwrap();
        let link = dir.join("link.csv");
        std::os::unix::fs::symlink("real.csv", &link).unwrap();
        check_writable(&link, "--csv").unwrap();
        write_atomic(&link, |w| w.write_all(b"new")).unwrap();
        assert!(
            fs::symlink_metadata(&link)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert_eq!(fs::read_to_string(&real).unwrap(), "new");
        // A dangling link makes the file it names.
        let dangling = dir.join("dangling.csv");
        std::os::unix::fs::symlink("made.csv", &dangling).unwrap();
        write_atomic(&dangling, |w| w.write_all(b"made")).unwrap();
        assert!(
            fs::symlink_metadata(&dangling)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert_eq!(fs::read_to_string(dir.join("made.csv")).unwrap(), "made");
        let names: Vec<_> = fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names.len(), 4, "no temporary file left: {names:?}");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_device_or_fifo_is_written_through_never_replaced() {
        let dir = scratch("device");
        let null = dir.join("null");
        std::os::unix::fs::symlink("/dev/null", &null).unwrap();
        check_writable(&null, "--csv").unwrap();
        write_atomic(&null, |w| w.write_all(b"gone")).unwrap();
        assert!(
            fs::metadata("/dev/null")
                .unwrap()
                .file_type()
                .is_char_device()
        );
        assert!(
            fs::symlink_metadata(&null)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        // A FIFO with a reader gets the bytes, and stays a FIFO.
        let fifo = dir.join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let reader = {
            let fifo = fifo.clone();
            std::thread::spawn(move || fs::read_to_string(fifo).unwrap())
        };
        write_atomic(&fifo, |w| w.write_all(b"through")).unwrap();
        assert_eq!(reader.join().unwrap(), "through");
        assert!(fs::metadata(&fifo).unwrap().file_type().is_fifo());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn unwritable_targets_are_refused_up_front() {
        for (path, why) in [
            ("/proc/wtao-no-such.csv", "cannot write in the folder"),
            ("/tmp", "is a folder"),
        ] {
            let e = check_writable(Path::new(path), "--csv")
                .unwrap_err()
                .to_string();
            assert!(e.contains("--csv") && e.contains(why), "{path}: {e}");
        }
    }

    #[test]
    fn a_staged_folder_replaces_the_report_whole_or_not_at_all() {
        let dir = scratch("staged");
        let out = dir.join("report");
        let write = |name: &str, text: &str| {
            let staged = StagedFolder::begin(&out, "--out").unwrap();
            fs::write(staged.path().join(name), text).unwrap();
            staged
        };
        write("summary.json", "1").commit().unwrap();
        assert_eq!(fs::read_to_string(out.join("summary.json")).unwrap(), "1");
        // Dropped (a failed or interrupted run): the previous report is intact.
        drop(write("summary.json", "2"));
        assert_eq!(fs::read_to_string(out.join("summary.json")).unwrap(), "1");
        // Committed: nothing of the previous report is left beside the new one.
        fs::write(out.join("old.png"), "").unwrap();
        write("summary.json", "3").commit().unwrap();
        assert_eq!(fs::read_to_string(out.join("summary.json")).unwrap(), "3");
        assert!(!out.join("old.png").exists());
        let hidden: Vec<_> = fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(hidden, ["report"], "no staging folder left");
        // A folder that holds other things is refused, and kept.
        fs::write(out.join("thesis.tex"), "").unwrap();
        let e = StagedFolder::begin(&out, "--out").unwrap_err().to_string();
        assert!(e.contains("--out") && e.contains("thesis.tex"), "{e}");
        assert!(out.join("summary.json").exists());
        // A staging folder left by a killed process is cleaned up.
        let stale = dir.join(".report.partial-999999999");
        fs::create_dir(&stale).unwrap();
        fs::remove_file(out.join("thesis.tex")).unwrap();
        drop(StagedFolder::begin(&out, "--out").unwrap());
        assert!(!stale.exists());
        fs::remove_dir_all(&dir).unwrap();
    }
}
