//! `wtao._native`: the wtao library for Python, on numpy arrays. Thin: every call goes to the
//! library function the `wtao` command runs; this crate only converts arguments and results,
//! releases the GIL while the library works, and turns Ctrl-C into the library's stop flag.
//! Errors are `wtao.WtaoError` (a `ValueError`) carrying the library's message.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::Duration;

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use wtao::config::{SystemConfig, presets};
use wtao::control::law::{Gains, Strategy};
use wtao::control::stability::{LoopParams, ModalStability};
use wtao::design::Design as LibDesign;
use wtao::io::output::{StagedFolder, check_writable};
use wtao::rtc::RtController;
use wtao::simulation::report::frame_columns;
use wtao::simulation::run::{Overrides, Plan, Recording, run};
use wtao_cli::Failure;

create_exception!(
    wtao,
    WtaoError,
    PyValueError,
    "Bad input or a failure inside wtao."
);

fn err(e: wtao::Error) -> PyErr {
    WtaoError::new_err(e.to_string())
}

/// A JSON text as the Python object `json.loads` makes of it.
fn json<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

/// Runs `work` on its own thread with the GIL released, checking for Ctrl-C every 50 ms: on
/// KeyboardInterrupt it sets the stop flag `work` was given, waits for it to return (a run stops
/// at its current frame; a design build finishes first) and raises the interrupt.
fn interruptible<T: Send + 'static, E: Into<Failure> + Send + 'static>(
    py: Python<'_>,
    work: impl FnOnce(&AtomicBool) -> Result<T, E> + Send + 'static,
) -> PyResult<T> {
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = mpsc::channel();
    let flag = stop.clone();
    std::thread::Builder::new()
        .name("wtao-python-call".into())
        .spawn(move || {
            let _ = tx.send(work(&flag));
        })
        .map_err(|e| WtaoError::new_err(format!("could not start a thread: {e}")))?;
    let mut interrupt = None;
    let mut rx = rx;
    loop {
        let (got, back) = py.detach(move || (rx.recv_timeout(Duration::from_millis(50)), rx));
        rx = back;
        match got {
            Ok(result) => {
                return match interrupt {
                    Some(e) => Err(e),
                    None => result.map_err(|e| WtaoError::new_err(e.into().message().to_string())),
                };
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {
                if interrupt.is_none()
                    && let Err(e) = py.check_signals()
                {
                    stop.store(true, Ordering::Relaxed);
                    interrupt = Some(e);
                }
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                return Err(WtaoError::new_err("wtao's worker thread panicked"));
            }
        }
    }
}

/// The built-in presets' names.
#[pyfunction(name = "presets")]
fn presets_() -> Vec<&'static str> {
    presets::names()
}

/// A preset's TOML text, comments and citations included.
#[pyfunction]
fn preset_toml(name: &str) -> PyResult<&'static str> {
    presets::toml(name).map_err(err)
}

/// The system named by `preset` or `config` (a TOML file), with its label; shaneao when neither.
fn load(preset: Option<&str>, config: Option<PathBuf>) -> PyResult<(SystemConfig, String)> {
    match (preset, config) {
        (Some(_), Some(c)) => Err(WtaoError::new_err(format!(
            "config = {} is not allowed with preset: give one of them",
            c.display()
        ))),
        (_, Some(path)) => Ok((
            SystemConfig::load(&path).map_err(err)?,
            path.display().to_string(),
        )),
        (name, None) => {
            let name = name.unwrap_or("shaneao");
            Ok((presets::get(name).map_err(err)?, format!("preset {name}")))
        }
    }
}

fn matrix<'py>(py: Python<'py>, m: faer::MatRef<'_, f64>) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((m.nrows(), m.ncols()), |(i, j)| m[(i, j)]).into_pyarray(py)
}

/// A built system: its matrices (numpy, shaped as in `design.fits`), what `wtao design` prints
/// (`report`), its closed-loop stability, and its design file.
#[pyclass(frozen, module = "wtao")]
struct Design {
    inner: Arc<LibDesign>,
    label: String,
}

impl Design {
    fn build(py: Python<'_>, cfg: SystemConfig, label: String) -> PyResult<Design> {
        let inner = interruptible(py, move |_| LibDesign::build(&cfg))?;
        Ok(Design {
            inner: Arc::new(inner),
            label,
        })
    }
}

#[pymethods]
impl Design {
    /// Builds a built-in preset (`wtao.presets()` lists them).
    #[staticmethod]
    fn from_preset(py: Python<'_>, name: &str) -> PyResult<Design> {
        let cfg = presets::get(name).map_err(err)?;
        Design::build(py, cfg, format!("preset {name}"))
    }

    /// Builds a system from TOML text; `name` stands for the file in error messages.
    #[staticmethod]
    #[pyo3(signature = (text, name = "<toml>"))]
    fn from_toml(py: Python<'_>, text: &str, name: &str) -> PyResult<Design> {
        let cfg = SystemConfig::from_toml_str(text, name).map_err(err)?;
        Design::build(py, cfg, name.to_string())
    }

    /// Builds a system from a TOML file (its relative paths resolved against its folder).
    #[staticmethod]
    fn from_file(py: Python<'_>, path: PathBuf) -> PyResult<Design> {
        let cfg = SystemConfig::load(&path).map_err(err)?;
        Design::build(py, cfg, path.display().to_string())
    }

    /// What the system is called (the preset, the file).
    #[getter]
    fn label(&self) -> &str {
        &self.label
    }

    /// The system's TOML, resolved (what was built).
    #[getter]
    fn toml(&self) -> PyResult<String> {
        self.inner.config.to_toml().map_err(err)
    }

    /// H_t: slopes × tweeter modes (rad per m).
    #[getter]
    fn h_t<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.inner.matrices.h_t.as_ref())
    }
    /// H_w: slopes × woofer modes (rad per m).
    #[getter]
    fn h_w<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.inner.matrices.h_w.as_ref())
    }
    /// A_t: tweeter actuators × tweeter modes (m per m).
    #[getter]
    fn a_t<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.inner.matrices.a_t.as_ref())
    }
    /// A_w: woofer actuators × woofer modes (m per m).
    #[getter]
    fn a_w<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.inner.matrices.a_w.as_ref())
    }
    /// M_t: tweeter modes × tweeter modes.
    #[getter]
    fn m_t<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.inner.matrices.m_t.as_ref())
    }
    /// M_w: woofer modes × woofer modes.
    #[getter]
    fn m_w<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.inner.matrices.m_w.as_ref())
    }
    /// C_wt: woofer modes × tweeter modes.
    #[getter]
    fn c_wt<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.inner.matrices.c_wt.as_ref())
    }
    /// H_t†: tweeter modes × slopes (m per rad).
    #[getter]
    fn recon<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, self.inner.matrices.recon.as_ref())
    }

    /// What `wtao design` prints, as a dict (the full closed loop analysed when affordable).
    #[getter]
    fn report<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let d = self.inner.clone();
        let text = interruptible(py, move |_| -> wtao::Result<String> {
            let closed_loop = d.closed_loop(
                wtao::control::krylov::SpectrumMethod::Auto,
                &wtao::control::krylov::KrylovOptions::default(),
            )?;
            Ok(serde_json::to_string(&d.summary(Some(&closed_loop))).unwrap_or_default())
        })?;
        json(py, &text)
    }

    /// The dict of `wtao stability --preset/--config … --json`.
    fn stability<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let (d, label) = (self.inner.clone(), self.label.clone());
        let text = interruptible(py, move |_| -> wtao::Result<String> {
            Ok(d.stability_report(&label)?.to_json())
        })?;
        json(py, &text)
    }

    /// Writes the design file (`wtao design --out`); returns the notes on HDUs left out.
    fn write_fits(&self, py: Python<'_>, path: PathBuf) -> PyResult<Vec<String>> {
        check_writable(&path, "path").map_err(err)?;
        let d = self.inner.clone();
        interruptible(py, move |_| d.write_fits(&path))
    }

    fn __repr__(&self) -> String {
        let d = self.inner.matrices.dims();
        match d {
            Ok(d) => format!(
                "<wtao.Design {}: {} slopes, {} tweeter / {} woofer actuators, {} / {} modes>",
                self.label,
                d.slopes,
                d.tweeter_actuators,
                d.woofer_actuators,
                d.tweeter_modes,
                d.woofer_modes
            ),
            Err(_) => format!("<wtao.Design {}>", self.label),
        }
    }
}

/// The loop analysis of `wtao stability --json` for these parameters (defaults: the paper's
/// Figure 3).
#[pyfunction]
#[pyo3(signature = (alpha = 0.82, beta = 0.82, gamma = 1.0, gain = 1.0, gamma_woofer = None,
    gain_woofer = None, delay = 0, rate = 1000.0))]
#[allow(clippy::too_many_arguments)]
fn stability<'py>(
    py: Python<'py>,
    alpha: f64,
    beta: f64,
    gamma: f64,
    gain: f64,
    gamma_woofer: Option<f64>,
    gain_woofer: Option<f64>,
    delay: usize,
    rate: f64,
) -> PyResult<Bound<'py, PyAny>> {
    let p = LoopParams {
        gains: Gains {
            alpha,
            gamma_tweeter: gamma,
            gamma_woofer: gamma_woofer.unwrap_or(gamma),
            gain_tweeter: gain,
            gain_woofer: gain_woofer.unwrap_or(gain),
        },
        beta,
        delay,
        rate_hz: rate,
    };
    p.validate().map_err(err)?;
    let text = interruptible(py, move |_| -> wtao::Result<String> {
        Ok(ModalStability::new(&p)?.report().to_json())
    })?;
    json(py, &text)
}

/// The f32 real-time controller of a design (what simulation and a bench run): `step(slopes)`
/// returns the tweeter's and the woofer's commands (surface m) as float32 arrays.
#[pyclass(module = "wtao")]
struct Controller {
    rt: RtController,
}

/// The (tweeter, woofer) commands of one step.
type Commands<'py> = (Bound<'py, PyArray1<f32>>, Bound<'py, PyArray1<f32>>);

#[pymethods]
impl Controller {
    #[new]
    #[pyo3(signature = (design, strategy = "woofer-tweeter"))]
    fn new(py: Python<'_>, design: &Design, strategy: &str) -> PyResult<Controller> {
        let strategy = Strategy::parse("strategy", strategy).map_err(err)?;
        let d = design.inner.clone();
        let rt = interruptible(py, move |_| {
            d.rt_controller(strategy, faer::Par::Seq, wtao::rtc::kernel::Precision::F32)
        })?;
        Ok(Controller { rt })
    }

    /// One frame: slopes (all x, then all y; float32 or float64) in, (tweeter, woofer) out.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        slopes: &Bound<'py, PyAny>,
    ) -> PyResult<Commands<'py>> {
        let (t, w) = if let Ok(a) = slopes.cast::<numpy::PyArray1<f32>>() {
            let a = a.readonly();
            match a.as_slice() {
                Ok(s) => self.rt.step(s),
                Err(_) => self.rt.step(&a.as_array().to_vec()),
            }
        } else {
            let a: numpy::PyReadonlyArrayDyn<'py, f64> = slopes.extract().map_err(|_| {
                WtaoError::new_err(format!(
                    "slopes = {} is not allowed: must be a 1-D float32 or float64 array",
                    slopes.repr().map_or_else(|_| "?".into(), |r| r.to_string())
                ))
            })?;
            if a.ndim() != 1 {
                return Err(WtaoError::new_err(format!(
                    "slopes of shape {:?} is not allowed: must be 1-D",
                    a.shape()
                )));
            }
            let v: Vec<f32> = a.as_array().iter().map(|&x| x as f32).collect();
            self.rt.step(&v)
        }
        .map_err(err)?;
        Ok((PyArray1::from_slice(py, t), PyArray1::from_slice(py, w)))
    }

    /// Returns to rest (integrators and crossover at zero); the counters are kept.
    fn reset(&mut self) {
        self.rt.reset();
    }

    /// Frames, rejected frames and clipped actuator-frames so far, as a dict.
    #[getter]
    fn counters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = self.rt.counters();
        let d = PyDict::new(py);
        d.set_item("frames", c.frames)?;
        d.set_item("rejected", c.rejected)?;
        d.set_item("tweeter_clipped", c.tweeter_clipped)?;
        d.set_item("woofer_clipped", c.woofer_clipped)?;
        d.set_item("last_tweeter_clipped", c.last_tweeter_clipped)?;
        d.set_item("last_woofer_clipped", c.last_woofer_clipped)?;
        d.set_item("last_rejected", c.last_rejected)?;
        Ok(d)
    }

    /// (slopes, tweeter actuators, woofer actuators).
    #[getter]
    fn shape(&self) -> (usize, usize, usize) {
        let s = self.rt.shape();
        (s.slopes, s.tweeter_actuators, s.woofer_actuators)
    }
}

/// One strategy's run: `summary` (the dict of `summary.json`) and `frames` (the columns of
/// `frames.csv`, numpy float64 arrays).
#[pyclass(frozen, module = "wtao")]
struct Run {
    #[pyo3(get)]
    summary: Py<PyAny>,
    #[pyo3(get)]
    frames: Py<PyDict>,
}

#[pymethods]
impl Run {
    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let s = self.summary.bind(py);
        Ok(format!(
            "<wtao.Run {}: {} frames, residual {:.1} nm, Strehl {:.3}>",
            s.get_item("strategy")?,
            s.get_item("frames")?,
            s.get_item("residual_rms_nm")?.extract::<f64>()?,
            s.get_item("strehl")?.get_item("psf")?.extract::<f64>()?
        ))
    }
}

/// Closes the loop as `wtao simulate` does (same settings, same numbers); returns a `Run`, or a
/// list of them for `strategy="all"`. `out` writes the CLI's report folder there (summary.json,
/// frames.csv, psf.fits, telemetry.fits and the PNG plots); `aot` an ESO AOT file of one run.
#[pyfunction]
#[pyo3(signature = (preset = None, config = None, *, frames = None, strategy = None, r0 = None,
    wind = None, seed = None, gain = None, gamma = None, magnitude = None, burst = None,
    precision = None, out = None, aot = None, threads = None, modal_gains = None))]
#[allow(clippy::too_many_arguments)]
fn simulate<'py>(
    py: Python<'py>,
    preset: Option<&str>,
    config: Option<PathBuf>,
    frames: Option<usize>,
    strategy: Option<String>,
    r0: Option<f64>,
    wind: Option<f64>,
    seed: Option<u64>,
    gain: Option<f64>,
    gamma: Option<f64>,
    magnitude: Option<f64>,
    burst: Option<String>,
    precision: Option<String>,
    out: Option<PathBuf>,
    aot: Option<PathBuf>,
    threads: Option<usize>,
    modal_gains: Option<PathBuf>,
) -> PyResult<Bound<'py, PyAny>> {
    let (cfg, label) = load(preset, config)?;
    let overrides = Overrides {
        frames,
        seed,
        strategy,
        r0_m: r0,
        wind_mps: wind,
        magnitude,
        gain,
        gamma,
        burst,
        precision,
        modal_gains,
        ..Default::default()
    };
    let plan = Plan::new(cfg, &overrides, "simulate()").map_err(err)?;
    let staged = out
        .as_deref()
        .map(|dir| StagedFolder::begin(dir, "out"))
        .transpose()
        .map_err(err)?;
    // An AOT file named inside the report folder is written with the report.
    let aot = match (&staged, &out, aot) {
        (Some(s), Some(dir), Some(p)) => Some(s.place(&p, dir)),
        (_, _, a) => a,
    };
    if let Some(path) = &aot {
        check_writable(path, "aot").map_err(err)?;
    }
    let threads = match threads {
        Some(0) => {
            return Err(WtaoError::new_err(
                "threads = 0 is not allowed: must be >= 1",
            ));
        }
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let results = interruptible(py, move |stop| -> Result<_, Failure> {
        wtao::set_threads(threads);
        let design = LibDesign::build(&plan.config)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| wtao::Error::Thread(format!("could not start {threads} threads: {e}")))?;
        let single = plan.strategies.len() == 1;
        let telemetry = staged.as_ref().map(|d| d.path().join("telemetry.fits"));
        let recording = Recording {
            fits: telemetry.as_deref().filter(|_| single),
            aot: aot.as_deref(),
            label: &label,
        };
        let runs = pool.install(|| run(&plan, &design, threads, stop, &recording, &|_| {}))?;
        let period = 1.0 / design.params.rate_hz;
        // An interrupted call writes no report: the folder is left as it was.
        if let (Some(staged), false) = (staged, stop.load(Ordering::Relaxed)) {
            wtao_cli::plot::register_font();
            wtao_cli::report::folder(staged, &design, &runs.outcomes)?;
        }
        Ok(runs
            .outcomes
            .iter()
            .map(|o| (o.summary.to_json(), frame_columns(o, period)))
            .collect::<Vec<_>>())
    })?;
    let runs = results
        .into_iter()
        .map(|(summary, columns)| -> PyResult<Run> {
            let frames = PyDict::new(py);
            for (name, v) in columns {
                frames.set_item(name, v.into_pyarray(py))?;
            }
            Ok(Run {
                summary: json(py, &summary)?.unbind(),
                frames: frames.unbind(),
            })
        })
        .collect::<PyResult<Vec<_>>>()?;
    if runs.len() == 1 {
        Ok(Bound::new(py, runs.into_iter().next().expect("one run"))?.into_any())
    } else {
        Ok(PyList::new(py, runs)?.into_any())
    }
}

/// The loop identified and tuned from its telemetry, as `wtao identify --json` prints it: the
/// woofer lag and delay with their standard errors, the measured crossover and bandwidth, per
/// mode the POL and noise variances and the Gendron–Léna gain, and the suggested gains with the
/// residuals they predict. `telemetry` is a `telemetry.fits` of `simulate(out=…)` or `wtao run`;
/// `design` the system it ran.
#[pyfunction]
#[pyo3(signature = (telemetry, design, *, max_delay = 4, skip = 0))]
fn identify<'py>(
    py: Python<'py>,
    telemetry: PathBuf,
    design: &Design,
    max_delay: usize,
    skip: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let d = design.inner.clone();
    let options = wtao::identify::Options {
        max_delay,
        skip_frames: skip,
    };
    let text = interruptible(py, move |_| -> Result<String, wtao::Error> {
        Ok(wtao::identify::identify(&telemetry, &d.matrices, &d.params, &options)?.to_json())
    })?;
    json(py, &text)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("WtaoError", m.py().get_type::<WtaoError>())?;
    m.add_function(wrap_pyfunction!(presets_, m)?)?;
    m.add_function(wrap_pyfunction!(preset_toml, m)?)?;
    m.add_function(wrap_pyfunction!(stability, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_function(wrap_pyfunction!(identify, m)?)?;
    m.add_class::<Design>()?;
    m.add_class::<Controller>()?;
    m.add_class::<Run>()?;
    Ok(())
}
