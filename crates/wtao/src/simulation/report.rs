//! The files of a simulation report that are not plots: `summary.json` (the schema of
//! [`SummaryFile`], also what `wtao simulate --json` prints), `frames.csv` (one row per frame)
//! and `psf.fits` (the long-exposure and diffraction-limited PSFs).

use std::path::Path;

use serde::Serialize;

use crate::atmosphere::AtmosphereConfig;
use crate::control::law::Strategy;
use crate::io::fits::{self, Hdu, Key};
use crate::io::output::write_atomic;
use crate::simulation::{Outcome, Summary};
use crate::{Error, Result};

/// `summary.json`: a run's figures over the settled frames, units in the names.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SummaryFile {
    /// Strategy run.
    pub strategy: Strategy,
    /// Frames run.
    pub frames: usize,
    /// Frames left out of the statistics while the loop closed.
    pub settle_frames: usize,
    /// Fried parameter of the run at 500 nm, m.
    pub r0_m: f64,
    /// Quadratic mean of the residual RMS (piston removed), nm.
    pub residual_rms_nm: f64,
    /// Quadratic mean of the uncorrected RMS, nm.
    pub open_loop_rms_nm: f64,
    /// Strehl ratio at the science wavelength.
    pub strehl: Strehl,
    /// FWHM of the long-exposure PSF, arcsec.
    pub psf_fwhm_arcsec: f64,
    /// Peak woofer stroke used, fraction of its limit.
    pub woofer_stroke_peak_fraction: f64,
    /// RMS woofer stroke used, fraction of its limit.
    pub woofer_stroke_rms_fraction: f64,
    /// Peak tweeter stroke used, fraction of its limit.
    pub tweeter_stroke_peak_fraction: f64,
    /// RMS tweeter stroke used, fraction of its limit.
    pub tweeter_stroke_rms_fraction: f64,
    /// Clipped tweeter actuator-frames over all tweeter actuator-frames.
    pub tweeter_clipped_fraction: f64,
    /// Clipped woofer actuator-frames over all woofer actuator-frames.
    pub woofer_clipped_fraction: f64,
    /// Woofer's fraction of the shared modes' variance.
    pub woofer_shared_variance_fraction: f64,
    /// RMS fighting amplitude on the shared modes, nm.
    pub fighting_rms_nm: f64,
    /// Largest fighting amplitude, nm.
    pub fighting_peak_nm: f64,
    /// Frames the controller rejected (non-finite slopes or result), over the whole run.
    pub rejected_frames: usize,
    /// Frames per second of the loop, wall clock.
    pub frames_per_second: f64,
    /// Mean time per frame of each stage, µs.
    pub stage_us_per_frame: Stages,
    /// Whether the run was stopped (Ctrl-C) before its last frame.
    pub interrupted: bool,
}

/// The Strehl ratio two ways.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Strehl {
    /// Science wavelength, m.
    pub wavelength_m: f64,
    /// Long-exposure PSF peak over the diffraction-limited peak.
    pub psf: f64,
    /// Maréchal, exp(−(2π σ/λ)²).
    pub marechal: f64,
}

/// Mean µs per frame by stage.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Stages {
    /// Turbulence on the pupil and the two mirrors' surfaces.
    pub atmosphere_and_mirrors: f64,
    /// The wavefront sensor.
    pub sensor: f64,
    /// The control law, the clip and the plant.
    pub control: f64,
    /// Stroke use, shared modes, fighting and the PSF.
    pub metrics_and_psf: f64,
}

impl SummaryFile {
    /// The file of `s`, a run through `atmosphere`.
    pub fn new(s: &Summary, atmosphere: &AtmosphereConfig, interrupted: bool) -> SummaryFile {
        SummaryFile {
            strategy: s.strategy,
            frames: s.frames,
            settle_frames: s.settle_frames,
            r0_m: atmosphere.r0_m,
            residual_rms_nm: s.residual_rms_nm,
            open_loop_rms_nm: s.open_loop_rms_nm,
            strehl: Strehl {
                wavelength_m: s.science_wavelength_m,
                psf: s.strehl_psf,
                marechal: s.strehl_marechal,
            },
            psf_fwhm_arcsec: s.psf_fwhm_rad.to_degrees() * 3600.0,
            woofer_stroke_peak_fraction: s.woofer_stroke_peak_fraction,
            woofer_stroke_rms_fraction: s.woofer_stroke_rms_fraction,
            tweeter_stroke_peak_fraction: s.tweeter_stroke_peak_fraction,
            tweeter_stroke_rms_fraction: s.tweeter_stroke_rms_fraction,
            tweeter_clipped_fraction: s.tweeter_clipped_fraction,
            woofer_clipped_fraction: s.woofer_clipped_fraction,
            woofer_shared_variance_fraction: s.woofer_shared_variance_fraction,
            fighting_rms_nm: s.fighting_rms_nm,
            fighting_peak_nm: s.fighting_peak_nm,
            rejected_frames: s.rejected_frames,
            frames_per_second: s.frames_per_second,
            stage_us_per_frame: Stages {
                atmosphere_and_mirrors: s.stage_us.atmosphere_and_mirrors,
                sensor: s.stage_us.sensor,
                control: s.stage_us.control,
                metrics_and_psf: s.stage_us.metrics,
            },
            interrupted,
        }
    }

    /// Pretty JSON, as written to `summary.json`.
    pub fn to_json(&self) -> String {
        // A struct of numbers, strings and booleans always serialises.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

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
                "{k},{:.6},{:.4},{:.4},{:.6},{:.6},{:.6},{:.6},{},{},{:.5},{}",
                k as f64 * period_s,
                f.residual_rms_m * 1e9,
                f.open_loop_rms_m * 1e9,
                f.tweeter_peak_fraction,
                f.woofer_peak_fraction,
                f.tweeter_rms_fraction,
                f.woofer_rms_fraction,
                f.tweeter_clipped,
                f.woofer_clipped,
                f.fighting_m * 1e9,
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
            Key::float("WAVELEN", s.science_wavelength_m, "[m] science wavelength"),
            Key::float("PIXSCALE", pixel_arcsec, "[arcsec] image pixel"),
            Key::float(
                "STREHL",
                s.strehl_psf,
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
pub fn write_files(
    dir: &Path,
    out: &Outcome,
    atmosphere: &AtmosphereConfig,
    period_s: f64,
    interrupted: bool,
) -> Result<()> {
    let text = SummaryFile::new(&out.summary, atmosphere, interrupted).to_json();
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
