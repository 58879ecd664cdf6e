//! The files of a simulation report that are not plots: `summary.json` (the schema of
//! [`Summary`], also what `wtao simulate --json` prints), `frames.csv` (one row per frame) and
//! `psf.fits` (the long-exposure and diffraction-limited PSFs).

use std::path::{Path, PathBuf};

use crate::control::law::Strategy;
use crate::io::fits::{self, Hdu, Key};
use crate::io::output::write_atomic;
#[cfg(doc)]
use crate::simulation::Summary;
use crate::simulation::{FrameStats, Outcome};
use crate::{Error, Result};

/// The header of `frames.csv`; [`write_frames_csv`] writes one row per frame under it.
pub const FRAMES_CSV_HEADER: &str = "frame,time_s,residual_rms_nm,open_loop_rms_nm,\
tweeter_peak_fraction,woofer_peak_fraction,tweeter_rms_fraction,woofer_rms_fraction,\
tweeter_clipped,woofer_clipped,fighting_nm,rejected";

/// Decimals of each `frames.csv` column (in the order of [`FRAMES_CSV_HEADER`]).
const FRAME_DECIMALS: [usize; 12] = [0, 6, 4, 4, 6, 6, 6, 6, 0, 0, 5, 0];

/// One frame's row of `frames.csv`, as numbers (nm for lengths, 0/1 for `rejected`).
fn frame_row(k: usize, f: &FrameStats, period_s: f64) -> [f64; 12] {
    [
        k as f64,
        k as f64 * period_s,
        f.residual_rms_m * 1e9,
        f.open_loop_rms_m * 1e9,
        f.tweeter_peak_fraction,
        f.woofer_peak_fraction,
        f.tweeter_rms_fraction,
        f.woofer_rms_fraction,
        f.tweeter_clipped as f64,
        f.woofer_clipped as f64,
        f.fighting_m * 1e9,
        f64::from(u8::from(f.rejected)),
    ]
}

/// The columns of `frames.csv` (names of [`FRAMES_CSV_HEADER`]) with every frame's value, full
/// precision: what Python's `simulate(...).frames` holds.
pub fn frame_columns(out: &Outcome, period_s: f64) -> Vec<(&'static str, Vec<f64>)> {
    let rows: Vec<[f64; 12]> = out
        .frames
        .iter()
        .enumerate()
        .map(|(k, f)| frame_row(k, f, period_s))
        .collect();
    FRAMES_CSV_HEADER
        .split(',')
        .enumerate()
        .map(|(j, name)| (name, rows.iter().map(|r| r[j]).collect()))
        .collect()
}

/// `frames.csv`: per frame, the residual and open-loop RMS, stroke use, clipped actuators,
/// fighting amplitude and whether the controller rejected it; frames `period_s` apart.
pub fn write_frames_csv(path: &Path, out: &Outcome, period_s: f64) -> Result<()> {
    write_atomic(path, |w| {
        writeln!(w, "{FRAMES_CSV_HEADER}")?;
        for (k, f) in out.frames.iter().enumerate() {
            let row = frame_row(k, f, period_s);
            for (j, (x, d)) in row.iter().zip(FRAME_DECIMALS).enumerate() {
                let sep = if j + 1 < row.len() { "," } else { "\n" };
                // Empty where not measured (NaN: a loop closed by another process).
                if x.is_finite() {
                    write!(w, "{x:.d$}{sep}")?;
                } else {
                    write!(w, "{sep}")?;
                }
            }
        }
        Ok(())
    })
}

/// Reads a `frames.csv` written by [`write_frames_csv`]: its columns (the names of its header)
/// with each row's value, NaN where a cell is empty (not measured). A file with another header
/// or a cell that is not a number is an error naming the file and the line.
pub fn read_frames_csv(path: &Path) -> Result<Vec<(String, Vec<f64>)>> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |line: usize, problem: String| Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("line {line}: {problem}"),
        ),
    };
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    if header != FRAMES_CSV_HEADER {
        return Err(bad(
            1,
            format!("header {header:?} is not that of a wtao frames.csv ({FRAMES_CSV_HEADER})"),
        ));
    }
    let mut columns: Vec<(String, Vec<f64>)> = header
        .split(',')
        .map(|n| (n.to_string(), Vec::new()))
        .collect();
    for (i, line) in lines.enumerate().filter(|(_, l)| !l.is_empty()) {
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() != columns.len() {
            return Err(bad(
                i + 2,
                format!("{} cells, the header has {}", cells.len(), columns.len()),
            ));
        }
        for ((_, column), cell) in columns.iter_mut().zip(cells) {
            let value = if cell.is_empty() {
                f64::NAN
            } else {
                cell.parse()
                    .map_err(|_| bad(i + 2, format!("{cell:?} is not a number")))?
            };
            column.push(value);
        }
    }
    Ok(columns)
}

/// `psf.fits`: the long-exposure PSF (HDU `PSF`, peak of the diffraction-limited PSF = 1) and
/// the diffraction-limited one (`PSF_DL`), with the strategy, wavelength, pixel and Strehl in
/// the primary header.
pub fn write_psf_fits(path: &Path, out: &Outcome) -> Result<()> {
    let s = &out.summary;
    let m = out.psf.len().isqrt();
    let pixel_arcsec = out.psf_pixel_rad.to_degrees() * 3600.0;
    fits::write(
        path,
        &[
            Key::str("STRATEGY", s.strategy.name(), "control strategy"),
            Key::float("WAVELEN", s.strehl.wavelength_m, "[m] science wavelength"),
            Key::float("PIXSCALE", pixel_arcsec, "[arcsec] image pixel"),
            Key::float(
                "STREHL",
                s.strehl.psf,
                "long-exposure peak / diffraction peak",
            ),
        ],
        &[
            Hdu::array("PSF", &[m, m], &out.psf, "")?
                .comment("long-exposure PSF, peak of the diffraction-limited PSF = 1"),
            Hdu::array("PSF_DL", &[m, m], &out.psf_diffraction, "")?
                .comment("diffraction-limited PSF of the same pupil"),
        ],
    )
}

/// Writes `summary.json`, `frames.csv` and `psf.fits` of `out` into `dir` (each atomically).
pub fn write_files(dir: &Path, out: &Outcome, period_s: f64) -> Result<()> {
    let text = out.summary.to_json();
    write_atomic(&dir.join("summary.json"), |w| writeln!(w, "{text}"))?;
    write_frames_csv(&dir.join("frames.csv"), out, period_s)?;
    write_psf_fits(&dir.join("psf.fits"), out)
}

/// Creates the report folder `dir` if needed; refuses a path that is a file. `flag` names the
/// option that gave it.
pub fn prepare_folder(dir: &Path, flag: &str) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        return Err(Error::invalid(
            flag,
            dir.display(),
            "it is a file, not a folder",
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| {
        Error::invalid(
            flag,
            dir.display(),
            format!("cannot create the folder: {e}"),
        )
    })
}

/// The folder of one strategy's report under `out`: `out` itself for a single run, `out/<name>`
/// (created) when several strategies ran side by side. `flag` names the option that gave `out`.
pub fn strategy_folder(
    out: &Path,
    single: bool,
    strategy: Strategy,
    flag: &str,
) -> Result<PathBuf> {
    if single {
        return Ok(out.to_path_buf());
    }
    let dir = out.join(strategy.name());
    prepare_folder(&dir, flag)?;
    Ok(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_csv_reads_back_its_columns_with_empty_cells_as_nan() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frames.csv");
        std::fs::write(
            &path,
            format!(
                "{FRAMES_CSV_HEADER}\n0,0.000000,81.5000,900.0,0.25,0.1,0.1,0.05,0,0,,0\n\
                 1,0.001000,79.2500,901.0,0.26,0.1,0.1,0.05,3,0,0.00000,1\n"
            ),
        )
        .unwrap();
        let columns = read_frames_csv(&path).unwrap();
        let col = |n: &str| &columns.iter().find(|(c, _)| c == n).unwrap().1;
        assert_eq!(col("residual_rms_nm"), &vec![81.5, 79.25]);
        assert_eq!(col("tweeter_clipped"), &vec![0.0, 3.0]);
        assert!(col("fighting_nm")[0].is_nan());
        std::fs::write(&path, "frame,x\n0,1\n").unwrap();
        let e = read_frames_csv(&path).unwrap_err().to_string();
        assert!(e.contains("frames.csv") && e.contains("header"), "{e}");
        std::fs::write(
            &path,
            format!("{FRAMES_CSV_HEADER}\n0,a,1,1,1,1,1,1,1,1,1,1\n"),
        )
        .unwrap();
        let e = read_frames_csv(&path).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("\"a\""), "{e}");
    }
}
