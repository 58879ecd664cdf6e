//! Outputs never replace inputs (issue 24, class 4): the one rule every command checks before
//! any work, [`check_distinct`].
//!
//! Two paths are the same file when both exist and have the same device and inode (a hard link,
//! a symbolic link, `./x` and `x` alike), or when they resolve to the same place (the longest
//! existing ancestor canonicalised, links followed, then the rest of the path). An output that
//! is the same file as an input of the same command, or as another of its outputs, is refused
//! with both flags named. Devices and FIFOs (`/dev/null`, `/dev/stdout`) are written through,
//! never replaced, so they are not compared.

use std::fs;
use std::os::unix::fs::MetadataExt;
use std::path::{Component, Path, PathBuf};

use crate::{Error, Result};

/// What a path is, for comparing: an existing file's (device, inode), else where it resolves.
#[derive(Clone, Debug, PartialEq, Eq)]
enum Identity {
    Inode(u64, u64),
    Place(PathBuf),
}

/// Where `path` lands: its longest existing ancestor canonicalised (links followed), then the
/// remaining components (`.` dropped, `..` applied).
fn place(path: &Path) -> PathBuf {
    let absolute = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().unwrap_or_default().join(path)
    };
    let parts: Vec<Component> = absolute.components().collect();
    let (mut out, rest) = (1..=parts.len())
        .rev()
        .find_map(|k| {
            let prefix: PathBuf = parts[..k].iter().collect();
            fs::canonicalize(prefix).ok().map(|r| (r, &parts[k..]))
        })
        .unwrap_or_else(|| (PathBuf::from("/"), &parts[..]));
    for c in rest {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::Normal(name) => out.push(name),
            _ => {}
        }
    }
    out
}

/// The identity of `path`, or `None` for a device or FIFO (written through, never replaced). A
/// path the kernel cannot resolve (`new/../x`) is resolved by [`place`] first.
fn identity(path: &Path) -> Option<Identity> {
    let resolved;
    let meta = match fs::metadata(path) {
        Ok(m) => m,
        Err(_) => {
            resolved = place(path);
            match fs::metadata(&resolved) {
                Ok(m) => m,
                Err(_) => return Some(Identity::Place(resolved)),
            }
        }
    };
    (meta.is_file() || meta.is_dir()).then(|| Identity::Inode(meta.dev(), meta.ino()))
}

/// Refuses, before any work, an output of `outputs` that is the same file as an input of
/// `inputs` or as another output (each `(flag, path)`, `None` for a flag not given; see the
/// [module documentation](self)). The error names both flags and the path.
pub fn check_distinct(
    inputs: &[(&str, Option<&Path>)],
    outputs: &[(&str, Option<&Path>)],
) -> Result<()> {
    let given = |list: &[(&str, Option<&Path>)], input: bool| -> Vec<_> {
        list.iter()
            .filter_map(|&(flag, path)| path.map(|p| (flag.to_string(), p.to_path_buf(), input)))
            .collect()
    };
    let known: Vec<_> = given(inputs, true)
        .into_iter()
        .chain(given(outputs, false))
        .filter_map(|(flag, path, input)| identity(&path).map(|id| (flag, path, input, id)))
        .collect();
    for (k, (flag, path, input, id)) in known.iter().enumerate() {
        if *input {
            continue;
        }
        // Against every input, and against the outputs before it.
        let clash = known
            .iter()
            .enumerate()
            .find(|(j, (_, _, other_input, other))| {
                (*other_input || *j < k) && *j != k && other == id
            });
        if let Some((_, (other_flag, other_path, other_input, _))) = clash {
            let what = if *other_input { "input" } else { "output" };
            return Err(Error::invalid(
                flag.as_str(),
                path.display(),
                format!(
                    "is the same file as the {what} {other_flag} ({}): writing it would replace \
                     that {what}; give another path",
                    other_path.display()
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_onto_an_input_is_refused_by_inode_link_or_name() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let input = d.join("design.fits");
        fs::write(&input, "x").unwrap();
        let hard = d.join("hard.fits");
        fs::hard_link(&input, &hard).unwrap();
        let soft = d.join("soft.fits");
        std::os::unix::fs::symlink("design.fits", &soft).unwrap();
        let dotted = d.join(".").join("sub").join("..").join("design.fits");
        for out in [&input, &hard, &soft, &dotted] {
            let e = check_distinct(&[("--design", Some(&input))], &[("--out", Some(out))])
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("--out = ") && e.contains("input --design"),
                "{out:?}: {e}"
            );
        }
        check_distinct(
            &[("--design", Some(&input))],
            &[("--out", Some(&d.join("new.fits")))],
        )
        .unwrap();
        check_distinct(
            &[("--design", Some(&input))],
            &[("--out", Some(Path::new("/dev/null")))],
        )
        .unwrap();
    }

    #[test]
    fn two_outputs_onto_one_file_are_refused_even_before_they_exist() {
        let dir = tempfile::tempdir().unwrap();
        let report = dir.path().join("report");
        let aot = dir.path().join("report/./telemetry.fits");
        let e = check_distinct(
            &[],
            &[
                ("--out", Some(&report.join("telemetry.fits"))),
                ("--aot", Some(&aot)),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with("--aot = ") && e.contains("output --out"),
            "{e}"
        );
        check_distinct(
            &[],
            &[
                ("--out", Some(&report.join("telemetry.fits"))),
                ("--aot", Some(&report.join("run.aot.fits"))),
            ],
        )
        .unwrap();
    }
}
