//! Interaction matrices measured the way a bench measures them: push-pull pokes through the system.
//!
//! For a command matrix A (actuators × modes; the identity for a zonal calibration) and a poke
//! amplitude a (surface metres at the actuator peak, per unit column entry), column i of the
//! interaction matrix H (slopes × modes, paper: s = H c) is
//!
//! ```text
//! H[:, i] = (s(+a·A_i) − s(−a·A_i)) / (2a),
//! ```
//!
//! where s(·) is whatever the [`Bench`] returns for a command vector: a simulated mirror and sensor
//! ([`SimulatedBench`]), or a real one behind any type that implements the trait (or a closure in an
//! [`FnBench`]). The difference cancels the bench's static aberration and, to first order, its
//! non-linearity. With independent slope noise of σ radians on each reading, each entry of H carries
//! noise of σ / (a √2).
//!
//! For a noise-free geometric model the result equals G·R_opd·A (sensor operator times the mirror's
//! OPD influence matrix times A), which [`model_interaction_matrix`] computes directly with sparse
//! products.
//!
//! ```
//! use faer::Mat;
//! use wtao::sensing::calibration::{PushPull, SimulatedBench, model_interaction_matrix, push_pull};
//! use wtao::optics::mirror::{DEFAULT_CUTOFF, Influence, Layout, Mirror, Stroke};
//! use wtao::optics::pupil::Pupil;
//! use wtao::sensing::shack_hartmann::ShackHartmann;
//! let pupil = Pupil::new(64, 3.0, 0.27, None).unwrap();
//! let woofer = Mirror::new(
//!     &pupil,
//!     &Layout::SquareMinusCorners { n: 8, per_corner: 3 },
//!     3.0 / 7.0,
//!     Influence::Gaussian { coupling: 0.3, cutoff: DEFAULT_CUTOFF },
//!     &Stroke::Uniform(25e-6),
//! )
//! .unwrap();
//! let wfs = ShackHartmann::new(&pupil, 8, 0.5).unwrap();
//! let zonal = Mat::<f64>::identity(52, 52);
//! let mut bench = SimulatedBench::new(&woofer, &wfs).unwrap();
//! let h = push_pull(&mut bench, zonal.as_ref(), &PushPull { amplitude: 1e-7, noise_rms: 0.0, seed: 0 }).unwrap();
//! let model = model_interaction_matrix(&woofer, &wfs, zonal.as_ref()).unwrap();
//! assert!((&h - &model).norm_max() < 1e-12 * model.norm_max());
//! ```

use faer::sparse::linalg::matmul::{sparse_dense_matmul, sparse_sparse_matmul};
use faer::{Accum, Mat, MatRef, Par};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::{Check, shape_text};
use crate::optics::mirror::Mirror;
use crate::sensing::shack_hartmann::{ShackHartmann, add_gaussian_noise};
use crate::{Error, Result};

/// Anything that turns actuator commands into slopes: a simulated system or a real bench.
pub trait Bench {
    /// Length of a command vector.
    fn n_actuators(&self) -> usize;
    /// Length of a slope vector.
    fn n_slopes(&self) -> usize;
    /// Applies `commands` (surface metres) and writes the resulting slopes (radians) into `slopes`.
    fn measure(&mut self, commands: &[f64], slopes: &mut [f64]) -> Result<()>;
}

/// A noise-free simulated bench: one mirror seen by a geometric Shack-Hartmann on the same pupil.
///
/// It refuses (with an error) a command beyond the mirror's stroke, since a real mirror would clip it
/// and the measured column would be wrong: lower the poke amplitude.
#[derive(Debug)]
pub struct SimulatedBench<'a> {
    mirror: &'a Mirror,
    sensor: &'a ShackHartmann,
    opd: Vec<f64>,
}

impl<'a> SimulatedBench<'a> {
    /// Pairs a mirror and a sensor built on the same pupil (checked by its number of points).
    pub fn new(mirror: &'a Mirror, sensor: &'a ShackHartmann) -> Result<SimulatedBench<'a>> {
        if mirror.n_points() != sensor.n_points() {
            return Err(Error::shape(
                "mirror and sensor pupil points",
                mirror.n_points(),
                sensor.n_points(),
            ));
        }
        Ok(SimulatedBench {
            mirror,
            sensor,
            opd: vec![0.0; mirror.n_points()],
        })
    }
}

impl Bench for SimulatedBench<'_> {
    fn n_actuators(&self) -> usize {
        self.mirror.n_actuators()
    }

    fn n_slopes(&self) -> usize {
        self.sensor.n_slopes()
    }

    fn measure(&mut self, commands: &[f64], slopes: &mut [f64]) -> Result<()> {
        if let Some((i, a)) = commands
            .iter()
            .zip(self.mirror.stroke())
            .enumerate()
            .find(|(_, (a, s))| a.abs() > **s)
        {
            return Err(Error::invalid(
                format!("poke command on actuator {i}"),
                a.0,
                format!(
                    "must be within the stroke ±{}; lower the poke amplitude",
                    a.1
                ),
            ));
        }
        self.mirror.opd(commands, &mut self.opd)?;
        self.sensor.measure(&self.opd, slopes)
    }
}

/// A [`Bench`] from a closure `(commands, slopes) -> Result<()>` and the two vector lengths.
pub struct FnBench<F> {
    n_actuators: usize,
    n_slopes: usize,
    f: F,
}

impl<F: FnMut(&[f64], &mut [f64]) -> Result<()>> FnBench<F> {
    /// Wraps `f`, which maps `n_actuators` commands to `n_slopes` slopes.
    pub fn new(n_actuators: usize, n_slopes: usize, f: F) -> FnBench<F> {
        FnBench {
            n_actuators,
            n_slopes,
            f,
        }
    }
}

impl<F: FnMut(&[f64], &mut [f64]) -> Result<()>> Bench for FnBench<F> {
    fn n_actuators(&self) -> usize {
        self.n_actuators
    }

    fn n_slopes(&self) -> usize {
        self.n_slopes
    }

    fn measure(&mut self, commands: &[f64], slopes: &mut [f64]) -> Result<()> {
        (self.f)(commands, slopes)
    }
}

/// How to poke: amplitude, and optional simulated slope noise from a seeded stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PushPull {
    /// Poke amplitude a in surface metres per unit entry of a command column (finite, > 0).
    pub amplitude: f64,
    /// RMS in radians of independent Gaussian noise added to every slope reading (0 for none).
    pub noise_rms: f64,
    /// Seed of the ChaCha8 noise stream (unused when `noise_rms` is 0).
    pub seed: u64,
}

/// Measures H (slopes × columns of `commands`) by push-pull pokes of each column through `bench`.
///
/// Errors if the amplitude or noise is out of range, if `commands` does not have one row per actuator
/// of the bench, or if the bench fails (e.g. a poke beyond stroke in a [`SimulatedBench`]).
pub fn push_pull<B: Bench + ?Sized>(
    bench: &mut B,
    commands: MatRef<'_, f64>,
    how: &PushPull,
) -> Result<Mat<f64>> {
    let a = how.amplitude;
    if !(a.is_finite() && a > 0.0) {
        return Err(Error::invalid(
            "poke amplitude",
            a,
            "must be finite and > 0 surface metres",
        ));
    }
    if !(how.noise_rms.is_finite() && how.noise_rms >= 0.0) {
        return Err(Error::invalid(
            "calibration slope noise rms",
            how.noise_rms,
            "must be finite and >= 0 radians",
        ));
    }
    let n_act = bench.n_actuators();
    if commands.nrows() != n_act {
        return Err(Error::shape(
            "calibration command matrix (actuators x modes)",
            format!("{n_act} rows"),
            format!("{} x {}", commands.nrows(), commands.ncols()),
        ));
    }
    let mut h = Mat::<f64>::zeros(bench.n_slopes(), commands.ncols());
    push_pull_into(bench, commands, how, h.as_mut())?;
    Ok(h)
}

/// The loop of [`push_pull`] (arguments checked), writing H into `h`.
fn push_pull_into<B: Bench + ?Sized>(
    bench: &mut B,
    commands: MatRef<'_, f64>,
    how: &PushPull,
    mut h: faer::MatMut<'_, f64>,
) -> Result<()> {
    let a = how.amplitude;
    let n_act = bench.n_actuators();
    let n_s = bench.n_slopes();
    let mut rng = ChaCha8Rng::seed_from_u64(how.seed);
    let mut cmd = vec![0.0; n_act];
    let (mut plus, mut minus) = (vec![0.0; n_s], vec![0.0; n_s]);
    for i in 0..commands.ncols() {
        for (sign, out) in [(1.0, &mut plus), (-1.0, &mut minus)] {
            for (c, &v) in cmd.iter_mut().zip(commands.col(i).iter()) {
                *c = sign * a * v;
            }
            bench.measure(&cmd, out)?;
            add_gaussian_noise(out, how.noise_rms, &mut rng)?;
        }
        for (r, (p, m)) in plus.iter().zip(&minus).enumerate() {
            h[(r, i)] = (p - m) / (2.0 * a);
        }
    }
    Ok(())
}

/// [`push_pull`] through a [`SimulatedBench`] of `mirror` and `sensor`. Without noise the
/// columns are independent: they are measured on the threads of [`crate::set_threads`] (one
/// bench each), every column by the same operations as [`push_pull`], so the matrix is the same
/// to the last bit; with noise (one seeded stream through all columns) it is [`push_pull`].
pub fn push_pull_simulated(
    mirror: &Mirror,
    sensor: &ShackHartmann,
    commands: MatRef<'_, f64>,
    how: &PushPull,
) -> Result<Mat<f64>> {
    let threads = match faer::get_global_parallelism() {
        Par::Rayon(n) => n.get(),
        _ => 1,
    };
    push_pull_on(mirror, sensor, commands, how, threads)
}

/// [`push_pull_simulated`] on `threads` threads.
fn push_pull_on(
    mirror: &Mirror,
    sensor: &ShackHartmann,
    commands: MatRef<'_, f64>,
    how: &PushPull,
    threads: usize,
) -> Result<Mat<f64>> {
    let n_cols = commands.ncols();
    if how.noise_rms != 0.0 || threads < 2 || n_cols < 2 * threads {
        return push_pull(&mut SimulatedBench::new(mirror, sensor)?, commands, how);
    }
    // Argument checks and the first column on this thread, as push_pull does.
    let first = push_pull(
        &mut SimulatedBench::new(mirror, sensor)?,
        commands.subcols(0, 1),
        how,
    )?;
    let mut h = Mat::<f64>::zeros(first.nrows(), n_cols);
    h.col_mut(0).copy_from(first.col(0));
    // Each thread fills its own block of columns of h (no copy of H is made).
    let per = (n_cols - 1).div_ceil(threads);
    let mut blocks = Vec::with_capacity(threads);
    let mut rest = h.as_mut().subcols_mut(1, n_cols - 1);
    let mut start = 1;
    while start < n_cols {
        let w = per.min(n_cols - start);
        let (block, tail) = rest.split_at_col_mut(w);
        blocks.push((start, block));
        rest = tail;
        start += w;
    }
    let results: Vec<Result<()>> = {
        use rayon::prelude::*;
        blocks
            .into_par_iter()
            .map(|(start, block)| {
                let w = block.ncols();
                push_pull_into(
                    &mut SimulatedBench::new(mirror, sensor)?,
                    commands.subcols(start, w),
                    how,
                    block,
                )
            })
            .collect()
    };
    // The first failing block's error is the first failing column's.
    for r in results {
        r?;
    }
    Ok(h)
}

/// The model interaction matrix G · R_opd · A (slopes × columns of `commands`) of a mirror and a
/// geometric sensor on the same pupil, by sparse products.
pub fn model_interaction_matrix(
    mirror: &Mirror,
    sensor: &ShackHartmann,
    commands: MatRef<'_, f64>,
) -> Result<Mat<f64>> {
    if mirror.n_points() != sensor.n_points() {
        return Err(Error::shape(
            "mirror and sensor pupil points",
            mirror.n_points(),
            sensor.n_points(),
        ));
    }
    if commands.nrows() != mirror.n_actuators() {
        return Err(Error::shape(
            "command matrix (actuators x modes)",
            format!("{} rows", mirror.n_actuators()),
            format!("{} x {}", commands.nrows(), commands.ncols()),
        ));
    }
    let gr = sparse_sparse_matmul(
        sensor.gradient_operator().as_ref(),
        mirror.opd_influence().as_ref(),
        1.0,
        Par::Seq,
    )
    .map_err(|e| Error::Numerical(format!("sparse product G·R: {e:?}")))?;
    let mut h = Mat::<f64>::zeros(sensor.n_slopes(), commands.ncols());
    sparse_dense_matmul(
        h.as_mut(),
        Accum::Replace,
        gr.as_ref(),
        commands,
        1.0,
        Par::Seq,
    );
    Ok(h)
}

// ---------------------------------------------------------------------------------------------
// Configuration: `[sensor.calibration]`
// ---------------------------------------------------------------------------------------------

/// Default push-pull poke amplitude, surface m.
pub const DEFAULT_POKE_M: f64 = 1e-7;

/// What a push-pull calibration pokes (TOML `"modes"` or `"actuators"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Poke {
    /// Each mode in turn (gives H directly).
    #[default]
    Modes,
    /// Each actuator in turn (H = H_act · A).
    Actuators,
}

/// `[sensor.calibration]`: how the interaction matrices are obtained (TOML `kind = "push-pull"`, the
/// default, or `"measured"`; the other keys apply to one kind only).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "CalibrationToml", into = "CalibrationToml")]
pub enum CalibrationConfig {
    /// Poke each mode (or actuator) by ± `amplitude_m` through the sensor model ([`push_pull`]).
    PushPull {
        /// What is poked. Default modes.
        poke: Poke,
        /// Poke amplitude, surface m (> 0, within both strokes). Default [`DEFAULT_POKE_M`].
        amplitude_m: f64,
        /// Slope noise during calibration, RMS rad (≥ 0). Default 0.
        noise_rad: f64,
        /// Seed of the calibration noise. Default 1.
        seed: u64,
    },
    /// Load H_T and H_W (slopes × modes) from a FITS file measured on a bench.
    Measured {
        /// FITS file with image HDUs `H_T` and `H_W`.
        file: std::path::PathBuf,
    },
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig::PushPull {
            poke: Poke::Modes,
            amplitude_m: DEFAULT_POKE_M,
            noise_rad: 0.0,
            seed: 1,
        }
    }
}

/// The TOML form of [`CalibrationConfig`].
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationToml {
    #[serde(default = "push_pull_kind")]
    kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    poke: Option<Poke>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    amplitude_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    noise_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    file: Option<std::path::PathBuf>,
}

fn push_pull_kind() -> String {
    "push-pull".into()
}

impl TryFrom<CalibrationToml> for CalibrationConfig {
    type Error = String;

    fn try_from(t: CalibrationToml) -> std::result::Result<Self, String> {
        use crate::config::keyed_error;
        match t.kind.as_str() {
            "push-pull" => {
                if let Some(f) = &t.file {
                    return Err(keyed_error(
                        "file",
                        f.display(),
                        "only applies to kind = \"measured\"",
                    ));
                }
                Ok(CalibrationConfig::PushPull {
                    poke: t.poke.unwrap_or_default(),
                    amplitude_m: t.amplitude_m.unwrap_or(DEFAULT_POKE_M),
                    noise_rad: t.noise_rad.unwrap_or(0.0),
                    seed: t.seed.unwrap_or(1),
                })
            }
            "measured" => {
                for (k, set) in [
                    ("poke", t.poke.is_some()),
                    ("amplitude_m", t.amplitude_m.is_some()),
                    ("noise_rad", t.noise_rad.is_some()),
                    ("seed", t.seed.is_some()),
                ] {
                    if set {
                        return Err(keyed_error(
                            k,
                            "(set)",
                            "only applies to kind = \"push-pull\"",
                        ));
                    }
                }
                let Some(file) = t.file else {
                    return Err(keyed_error(
                        "file",
                        "(missing)",
                        "required for kind = \"measured\": a FITS file with HDUs H_T and H_W",
                    ));
                };
                Ok(CalibrationConfig::Measured { file })
            }
            other => Err(keyed_error(
                "kind",
                format!("\"{other}\""),
                "must be one of push-pull, measured",
            )),
        }
    }
}

impl From<CalibrationConfig> for CalibrationToml {
    fn from(c: CalibrationConfig) -> Self {
        match c {
            CalibrationConfig::PushPull {
                poke,
                amplitude_m,
                noise_rad,
                seed,
            } => CalibrationToml {
                kind: push_pull_kind(),
                poke: Some(poke),
                amplitude_m: Some(amplitude_m),
                noise_rad: Some(noise_rad),
                seed: Some(seed),
                file: None,
            },
            CalibrationConfig::Measured { file } => CalibrationToml {
                kind: "measured".into(),
                poke: None,
                amplitude_m: None,
                noise_rad: None,
                seed: None,
                file: Some(file),
            },
        }
    }
}

impl CalibrationConfig {
    /// Checks `[sensor.calibration]`: a poke within both mirrors' `strokes` (surface m, tweeter then
    /// woofer), or a measured file whose H_T and H_W fit the mode counts `counts` (where given).
    pub(crate) fn validate(
        &self,
        v: &Check,
        strokes: [f64; 2],
        counts: [Option<usize>; 2],
    ) -> Result<()> {
        match self {
            CalibrationConfig::PushPull {
                amplitude_m: a,
                noise_rad,
                ..
            } => {
                v.positive("sensor.calibration.amplitude_m", *a)?;
                let limit = strokes[0].min(strokes[1]);
                if *a > limit {
                    return Err(v.err(
                        "sensor.calibration.amplitude_m",
                        a,
                        format!(
                            "must be within both strokes (tweeter.stroke_m = {}, woofer.stroke_m = {})",
                            strokes[0], strokes[1]
                        ),
                    ));
                }
                v.at_least("sensor.calibration.noise_rad", *noise_rad, 0.0)
            }
            CalibrationConfig::Measured { file: f } => {
                if !f.is_file() {
                    return Err(v.err("sensor.calibration.file", f.display(), "no such file"));
                }
                check_interaction_file(v, f, counts)
            }
        }
    }
}

/// A measured calibration file must hold 2-D `H_T` and `H_W` with as many slopes each, and as many
/// columns as the configured mode counts (tweeter, woofer; where given).
fn check_interaction_file(
    v: &Check,
    f: &std::path::Path,
    counts: [Option<usize>; 2],
) -> Result<()> {
    let key = "sensor.calibration.file";
    let shapes = crate::io::fits::image_shapes(f)
        .map_err(|e| v.err(key, f.display(), format!("cannot be read: {e}")))?;
    let mut rows = None;
    for (hdu, count) in [("H_T", counts[0]), ("H_W", counts[1])] {
        let Some((_, s)) = shapes.iter().find(|(n, _)| n.eq_ignore_ascii_case(hdu)) else {
            return Err(v.err(
                key,
                f.display(),
                format!("has no HDU {hdu} (slopes × modes)"),
            ));
        };
        let &[r, c] = &s[..] else {
            return Err(v.err(
                key,
                f.display(),
                format!("HDU {hdu} is {}, not slopes × modes", shape_text(s)),
            ));
        };
        if let Some(n) = count
            && n != c
        {
            let mirror = if hdu == "H_T" { "tweeter" } else { "woofer" };
            return Err(v.err(
                key,
                f.display(),
                format!("HDU {hdu} is {r} × {c}: {c} modes, but modes.{mirror}.count = {n}"),
            ));
        }
        match rows {
            Some(r0) if r0 != r => {
                return Err(v.err(
                    key,
                    f.display(),
                    format!("H_T has {r0} slopes but H_W has {r}: they must be measured on the same sensor"),
                ));
            }
            _ => rows = Some(r),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::mirror::{DEFAULT_CUTOFF, Influence, Layout, Stroke};
    use crate::optics::pupil::Pupil;

    fn system() -> (Pupil, Mirror, ShackHartmann) {
        let pupil = Pupil::new(96, 3.0, 0.27, None).unwrap();
        let m = Mirror::new(
            &pupil,
            &Layout::Square { n: 13 },
            3.0 / 12.0,
            Influence::Gaussian {
                coupling: 0.15,
                cutoff: DEFAULT_CUTOFF,
            },
            &Stroke::Uniform(1.5e-6),
        )
        .unwrap();
        let wfs = ShackHartmann::new(&pupil, 12, 0.5).unwrap();
        (pupil, m, wfs)
    }

    /// The threaded noise-free push-pull is the sequential one to the last bit, and reports
    /// the same first error (a poke beyond stroke).
    #[test]
    fn threaded_push_pull_equals_the_sequential_one() {
        let (_, m, wfs) = system();
        let a = modes(&m, 23);
        let how = PushPull {
            amplitude: 1e-7,
            noise_rms: 0.0,
            seed: 4,
        };
        let seq = push_pull(
            &mut SimulatedBench::new(&m, &wfs).unwrap(),
            a.as_ref(),
            &how,
        )
        .unwrap();
        for threads in [1, 2, 3, 8] {
            let par = push_pull_on(&m, &wfs, a.as_ref(), &how, threads).unwrap();
            assert_eq!(par, seq, "{threads} threads");
        }
        let mut big = a.clone();
        big[(5, 10)] = 100.0;
        big[(6, 20)] = 200.0;
        let e_seq = push_pull(
            &mut SimulatedBench::new(&m, &wfs).unwrap(),
            big.as_ref(),
            &how,
        )
        .unwrap_err()
        .to_string();
        let e_par = push_pull_on(&m, &wfs, big.as_ref(), &how, 3)
            .unwrap_err()
            .to_string();
        assert_eq!(e_par, e_seq);
        // With noise, one stream through every column: the sequential measurement itself.
        let noisy = PushPull {
            noise_rms: 1e-3,
            ..how
        };
        let seq = push_pull(
            &mut SimulatedBench::new(&m, &wfs).unwrap(),
            a.as_ref(),
            &noisy,
        )
        .unwrap();
        assert_eq!(push_pull_on(&m, &wfs, a.as_ref(), &noisy, 2).unwrap(), seq);
    }

    /// A modal command matrix: smooth, non-trivial columns (cosines across the actuator grid).
    fn modes(m: &Mirror, n_modes: usize) -> Mat<f64> {
        Mat::from_fn(m.n_actuators(), n_modes, |i, j| {
            let [x, y] = m.positions()[i];
            ((j + 1) as f64 * 0.7 * x + (j % 3) as f64 * y).cos() * 0.5
        })
    }

    #[test]
    fn noise_free_push_pull_equals_g_r_a() {
        let (pupil, m, wfs) = system();
        let mut bench = SimulatedBench::new(&m, &wfs).unwrap();
        for a in [
            Mat::<f64>::identity(m.n_actuators(), m.n_actuators()),
            modes(&m, 20),
        ] {
            let h = push_pull(
                &mut bench,
                a.as_ref(),
                &PushPull {
                    amplitude: 5e-7,
                    noise_rms: 0.0,
                    seed: 1,
                },
            )
            .unwrap();
            let model = model_interaction_matrix(&m, &wfs, a.as_ref()).unwrap();
            assert_eq!((h.nrows(), h.ncols()), (wfs.n_slopes(), a.ncols()));
            let err = (&h - &model).norm_max();
            assert!(
                err < 1e-12 * model.norm_max(),
                "err {err} vs scale {}",
                model.norm_max()
            );
            // And G·R·A by dense products agrees with the sparse path.
            let g = wfs.gradient_operator().to_dense();
            let r = m.opd_influence_dense().unwrap();
            let dense = &g * &r * &a;
            assert!((&dense - &model).norm_max() < 1e-12 * model.norm_max());
        }
        assert_eq!(pupil.n_valid(), m.n_points());
    }

    #[test]
    fn noise_in_h_has_rms_sigma_over_a_root_two() {
        let (_, m, wfs) = system();
        let a = modes(&m, 30);
        let model = model_interaction_matrix(&m, &wfs, a.as_ref()).unwrap();
        let mut bench = SimulatedBench::new(&m, &wfs).unwrap();
        let (sigma, amp) = (0.02, 2e-7);
        let h = push_pull(
            &mut bench,
            a.as_ref(),
            &PushPull {
                amplitude: amp,
                noise_rms: sigma,
                seed: 42,
            },
        )
        .unwrap();
        let d = &h - &model;
        let n = (d.nrows() * d.ncols()) as f64;
        let rms = (d.squared_norm_l2() / n).sqrt();
        let expected = sigma / (amp * 2f64.sqrt());
        assert!(
            (rms / expected - 1.0).abs() < 0.1,
            "rms {rms}, expected {expected} over {n} entries"
        );
        // Same seed, same matrix; another seed, another one.
        let h2 = push_pull(
            &mut bench,
            a.as_ref(),
            &PushPull {
                amplitude: amp,
                noise_rms: sigma,
                seed: 42,
            },
        )
        .unwrap();
        assert_eq!(h, h2);
        let h3 = push_pull(
            &mut bench,
            a.as_ref(),
            &PushPull {
                amplitude: amp,
                noise_rms: sigma,
                seed: 43,
            },
        )
        .unwrap();
        assert!(h != h3);
    }

    #[test]
    fn push_pull_cancels_a_static_offset_and_a_quadratic_non_linearity() {
        // A bench with a static slope offset and an even (quadratic) response: push-pull removes both.
        let h_true = Mat::<f64>::from_fn(6, 3, |i, j| (i + 2 * j) as f64 - 3.0);
        let mut bench = FnBench::new(3, 6, |c: &[f64], s: &mut [f64]| {
            for (i, out) in s.iter_mut().enumerate() {
                let lin: f64 = (0..3).map(|j| h_true[(i, j)] * c[j]).sum();
                *out = 0.3 + lin + 5.0 * lin * lin;
            }
            Ok(())
        });
        let eye = Mat::<f64>::identity(3, 3);
        let h = push_pull(
            &mut bench,
            eye.as_ref(),
            &PushPull {
                amplitude: 1e-3,
                noise_rms: 0.0,
                seed: 0,
            },
        )
        .unwrap();
        assert!((&h - &h_true).norm_max() < 1e-10);
    }

    #[test]
    fn bad_input_is_an_error_naming_it() {
        let (pupil, m, wfs) = system();
        let mut bench = SimulatedBench::new(&m, &wfs).unwrap();
        let eye = Mat::<f64>::identity(m.n_actuators(), m.n_actuators());
        let run = |bench: &mut SimulatedBench, a: MatRef<f64>, amplitude, noise_rms| {
            push_pull(
                bench,
                a,
                &PushPull {
                    amplitude,
                    noise_rms,
                    seed: 0,
                },
            )
            .unwrap_err()
            .to_string()
        };
        assert!(run(&mut bench, eye.as_ref(), 0.0, 0.0).contains("poke amplitude = 0"));
        assert!(run(&mut bench, eye.as_ref(), 1e-7, -0.1).contains("noise rms = -0.1"));
        let wrong = Mat::<f64>::identity(5, 5);
        assert!(run(&mut bench, wrong.as_ref(), 1e-7, 0.0).contains("169 rows"));
        // A poke beyond the 1.5 µm stroke is refused, naming the actuator.
        let e = run(&mut bench, eye.as_ref(), 2e-6, 0.0);
        assert!(e.contains("poke command on actuator 0 = 0.000002"), "{e}");
        // Mirror and sensor on different pupils.
        let other = Pupil::new(64, 3.0, 0.27, None).unwrap();
        let wfs2 = ShackHartmann::new(&other, 8, 0.5).unwrap();
        assert!(SimulatedBench::new(&m, &wfs2).is_err());
        assert!(model_interaction_matrix(&m, &wfs2, eye.as_ref()).is_err());
        assert!(model_interaction_matrix(&m, &wfs, wrong.as_ref()).is_err());
        assert!(pupil.n_valid() > 0);
    }

    /// A zonal push-pull calibration of a ShaneAO-like tweeter (32×32, 128-point pupil, 16×16
    /// sensor: 2048 pokes) equals the model G·R·A to 1e-12 of its largest entry, as the small
    /// systems above do. Its cost is in `cargo bench -p wtao --bench design_stages zonal`.
    #[test]
    fn shaneao_like_zonal_push_pull_equals_the_model() {
        let pupil = Pupil::new(128, 3.0, 0.8 / 3.0, None).unwrap();
        let m = Mirror::new(
            &pupil,
            &Layout::Square { n: 32 },
            3.0 / 30.0,
            Influence::Gaussian {
                coupling: 0.15,
                cutoff: DEFAULT_CUTOFF,
            },
            &Stroke::Uniform(1.5e-6),
        )
        .unwrap();
        let wfs = ShackHartmann::new(&pupil, 16, 0.5).unwrap();
        let eye = Mat::<f64>::identity(1024, 1024);
        let mut bench = SimulatedBench::new(&m, &wfs).unwrap();
        let how = PushPull {
            amplitude: 1e-7,
            noise_rms: 0.0,
            seed: 0,
        };
        let h = push_pull(&mut bench, eye.as_ref(), &how).unwrap();
        let model = model_interaction_matrix(&m, &wfs, eye.as_ref()).unwrap();
        assert_eq!((h.nrows(), h.ncols()), (wfs.n_slopes(), 1024));
        assert!(model.norm_max() > 0.0);
        assert!((&h - &model).norm_max() < 1e-12 * model.norm_max());
    }
}
