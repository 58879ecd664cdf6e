//! Output files that are never half-written: write to a temporary name beside the target, then rename.

use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// Checks, before any work is done, that `path` can be created: its parent folder exists and is a folder.
///
/// `flag` names the option or key that gave the path, for the error message.
pub fn check_writable(path: &Path, flag: &str) -> Result<()> {
    let parent = parent_dir(path);
    if !parent.is_dir() {
        return Err(Error::invalid(
            flag,
            path.display(),
            format!("the folder {} does not exist", parent.display()),
        ));
    }
    if path.is_dir() {
        return Err(Error::invalid(
            flag,
            path.display(),
            "is a folder; give a file name",
        ));
    }
    Ok(())
}

/// Writes `path` atomically: `fill` writes into a temporary file in the same folder, which is renamed over
/// `path` only when `fill` succeeds. On any error the temporary file is removed and `path` is untouched.
pub fn write_atomic<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> io::Result<()>,
{
    let tmp = temp_name(path);
    let io_err = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let result = (|| {
        let file = fs::File::create(&tmp)?;
        let mut w = BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.map_err(io_err)
}

/// Renames a finished temporary file into place (for writers that need a path, not a stream).
/// Returns the temporary path to write to; call [`commit_temp`] when done or [`discard_temp`] on failure.
pub fn temp_path(path: &Path) -> PathBuf {
    temp_name(path)
}

/// Moves a temporary file made for `path` by [`temp_path`] into place.
pub fn commit_temp(path: &Path) -> Result<()> {
    fs::rename(temp_name(path), path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Removes the temporary file made for `path` by [`temp_path`], if any.
pub fn discard_temp(path: &Path) {
    let _ = fs::remove_file(temp_name(path));
}

fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

fn temp_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // The extension stays last so writers that pick a format from it (PNG, FITS) still work.
    parent_dir(path).join(format!(".tmp-{}-{name}", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
