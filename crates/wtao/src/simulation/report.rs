//! The files of a simulation report that are not plots: `summary.json` (the schema of
//! [`Summary`], also what `wtao simulate --json` prints), `frames.csv` (one row per frame) and
//! `psf.fits` (the long-exposure and diffraction-limited PSFs).

use std::path::Path;

use crate::io::fits::{self, Hdu, Key};
use crate::io::output::write_atomic;
use crate::simulation::Outcome;
#[cfg(doc)]
use crate::simulation::Summary;
use crate::{Error, Result};

/// The header of `frames.csv`; [`write_frames_csv`] writes one row per frame under it.
pub const FRAMES_CSV_HEADER: &str = "frame,time_s,residual_rms_nm,open_loop_rms_nm,\
tweeter_peak_fraction,woofer_peak_fraction,tweeter_rms_fraction,woofer_rms_fraction,\
tweeter_clipped,woofer_clipped,fighting_nm,rejected";

/// `frames.csv`: per frame, the residual and open-loop RMS, stroke use, clipped actuators,
/// fighting amplitude and whether the controller rejected it; frames `period_s` apart.
pub fn write_frames_csv(path: &Path, out: &Outcome, period_s: f64) -> Result<()> {
    write_atomic(path, |w| {
        writeln!(w, "{FRAMES_CSV_HEADER}")?;
        for (k, f) in out.frames.iter().enumerate() {
            writeln!(
                w,
                "{k},{:.6},{:.4},{:.4},{:.6},{:.6},{:.6},{:.6},{},{},{},{}",
                k as f64 * period_s,
                f.residual_rms_m * 1e9,
                f.open_loop_rms_m * 1e9,
                f.tweeter_peak_fraction,
                f.woofer_peak_fraction,
                f.tweeter_rms_fraction,
                f.woofer_rms_fraction,
                f.tweeter_clipped,
                f.woofer_clipped,
                // Empty where not measured (a loop closed by another process).
                if f.fighting_m.is_finite() {
                    format!("{:.5}", f.fighting_m * 1e9)
                } else {
                    String::new()
                },
                u8::from(f.rejected)
            )?;
        }
        Ok(())
    })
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
