//! The design's stages through the public API, on the geometry of the `shaneao` preset (3.048-m
//! pupil of 128 points, 32×32 tweeter, 52-actuator woofer, 16×16 Shack-Hartmann) and of the
//! `elt-like` preset (39-m pupil of 240 points, 80×80 tweeter, 20×20 woofer, 80×80 sensor):
//! building the mirrors and the sensor, one mirror OPD and one sensor reading, a zonal push-pull
//! calibration and the model G·R·A it must equal, the natural modes, KL modes, Gram–Schmidt shared
//! modes, the modal covariance, the least-squares and minimum-variance reconstructors, and (ShaneAO
//! only) the whole `Design::build`.
//!
//! `cargo bench -p wtao --bench design_stages shaneao` runs the ShaneAO-size part (seconds);
//! `cargo bench -p wtao --bench design_stages elt` the ELT-size part, one sample each, which takes
//! minutes: its fixtures include the 6400² eigenproblem of the tweeter's natural modes. Compare
//! within one run: the machine's state moves the absolute numbers.

use std::sync::LazyLock;

use divan::{Bencher, black_box};
use faer::Mat;
use wtao::atmosphere::VonKarman;
use wtao::config::SystemConfig;
use wtao::config::presets;
use wtao::design::{Design, MODE_SPACE_THRESHOLD};
use wtao::modes::{self, ModeBasis, Truncation};
use wtao::optics::mirror::{DEFAULT_CUTOFF, Influence, InfluenceConfig, Mirror, Stroke};
use wtao::optics::pupil::Pupil;
use wtao::sensing::calibration::{PushPull, SimulatedBench, model_interaction_matrix, push_pull};
use wtao::sensing::reconstructor::{self, Method};
use wtao::sensing::shack_hartmann::ShackHartmann;

fn main() {
    divan::main();
}

fn preset(name: &str) -> SystemConfig {
    presets::get(name).unwrap()
}

fn pupil(cfg: &SystemConfig) -> Pupil {
    let t = &cfg.telescope;
    Pupil::new(
        cfg.pupil.grid,
        t.diameter_m,
        t.obstruction_m / t.diameter_m,
        None,
    )
    .unwrap()
}

/// The tweeter (`woofer = false`) or woofer of `cfg` on `pupil`, Gaussian influence functions.
fn mirror(cfg: &SystemConfig, pupil: &Pupil, woofer: bool) -> Mirror {
    let m = if woofer { &cfg.woofer } else { &cfg.tweeter };
    let &InfluenceConfig::Gaussian { coupling } = &m.influence else {
        panic!("the presets' influence functions are Gaussian");
    };
    Mirror::new(
        pupil,
        &m.layout,
        m.pitch_m,
        Influence::Gaussian {
            coupling,
            cutoff: DEFAULT_CUTOFF,
        },
        &Stroke::Uniform(m.stroke_m),
    )
    .unwrap()
}

fn sensor(cfg: &SystemConfig, pupil: &Pupil) -> ShackHartmann {
    ShackHartmann::new(
        pupil,
        cfg.sensor.subapertures_across,
        cfg.sensor.valid_fraction,
    )
    .unwrap()
}

/// Pupil, mirrors and sensor of a preset.
struct System {
    cfg: SystemConfig,
    pupil: Pupil,
    points: Vec<(f64, f64)>,
    tweeter: Mirror,
    woofer: Mirror,
    sensor: ShackHartmann,
}

impl System {
    fn new(name: &str) -> System {
        let cfg = preset(name);
        let pupil = pupil(&cfg);
        let points = pupil.positions().iter().map(|p| (p[0], p[1])).collect();
        System {
            tweeter: mirror(&cfg, &pupil, false),
            woofer: mirror(&cfg, &pupil, true),
            sensor: sensor(&cfg, &pupil),
            points,
            pupil,
            cfg,
        }
    }

    fn natural_modes(&self, m: &Mirror) -> ModeBasis {
        modes::natural_modes(
            &m.opd_influence().as_ref(),
            self.pupil.weights(),
            Truncation::All,
        )
        .unwrap()
    }
}

/// Modes, the tweeter's interaction matrix and the modal covariance built on a [`System`].
struct Modes {
    /// The tweeter's natural modes above [`MODE_SPACE_THRESHOLD`].
    t_space: ModeBasis,
    /// The woofer's natural modes above [`MODE_SPACE_THRESHOLD`].
    w_space: ModeBasis,
    /// The woofer's modes without its piston-like first mode.
    woofer: ModeBasis,
    /// The tweeter modes of the Gram–Schmidt: half the valid slopes, as the presets' default.
    n_tweeter: usize,
    /// Shared tweeter modes.
    tweeter: ModeBasis,
    /// G·R·A of the shared tweeter modes (slopes × modes).
    h: Mat<f64>,
}

/// A mode space as the design keeps it: natural modes down to [`MODE_SPACE_THRESHOLD`] of the
/// first.
fn mode_space(full: ModeBasis) -> ModeBasis {
    let l = full.values();
    let above = l
        .iter()
        .take_while(|&&v| v >= MODE_SPACE_THRESHOLD * l[0])
        .count();
    full.truncated(Truncation::Count(above)).unwrap()
}

fn piston(s: &System) -> Mat<f64> {
    Mat::from_fn(s.pupil.n_valid(), 1, |_, _| 1.0)
}

impl Modes {
    fn new(s: &System) -> Modes {
        let t_space = mode_space(s.natural_modes(&s.tweeter));
        let w_space = mode_space(s.natural_modes(&s.woofer));
        let woofer = w_space.subset(1, w_space.n_modes() - 1).unwrap();
        let n_tweeter = s
            .cfg
            .default_tweeter_modes(s.sensor.n_slopes())
            .min(t_space.n_modes() - 1)
            .max(woofer.n_modes());
        let p = piston(s);
        let shared =
            modes::shared_modes(&woofer, &w_space, &t_space, n_tweeter, Some(p.as_ref())).unwrap();
        let h = model_interaction_matrix(&s.tweeter, &s.sensor, shared.tweeter.a()).unwrap();
        Modes {
            t_space,
            w_space,
            woofer,
            n_tweeter,
            tweeter: shared.tweeter,
            h,
        }
    }
}

fn turbulence() -> VonKarman {
    VonKarman::new(0.12, 30.0).unwrap()
}

fn bench_mirror_build(b: Bencher, cfg: &SystemConfig, woofer: bool) {
    let p = pupil(cfg);
    b.bench_local(|| mirror(cfg, &p, woofer));
}

fn bench_opd(b: Bencher, s: &System) {
    let m = &s.tweeter;
    let cmd = vec![1e-7; m.n_actuators()];
    let mut out = vec![0.0; s.pupil.n_valid()];
    b.bench_local(|| m.opd(black_box(&cmd), &mut out).unwrap());
}

fn bench_sensor_build(b: Bencher, cfg: &SystemConfig) {
    let p = pupil(cfg);
    b.bench_local(|| sensor(cfg, &p));
}

fn bench_measure(b: Bencher, s: &System) {
    let phase = vec![1e-7; s.pupil.n_valid()];
    let mut out = vec![0.0; s.sensor.n_slopes()];
    b.bench_local(|| s.sensor.measure(black_box(&phase), &mut out).unwrap());
}

fn bench_natural_modes(b: Bencher, s: &System, woofer: bool) {
    let m = if woofer { &s.woofer } else { &s.tweeter };
    b.bench_local(|| s.natural_modes(m));
}

fn bench_shared_modes(b: Bencher, s: &System, m: &Modes) {
    let p = piston(s);
    b.bench_local(|| {
        modes::shared_modes(
            &m.woofer,
            &m.w_space,
            &m.t_space,
            m.n_tweeter,
            Some(p.as_ref()),
        )
        .unwrap()
    });
}

fn bench_least_squares(b: Bencher, m: &Modes) {
    b.bench_local(|| reconstructor::build(m.h.as_ref(), &Method::LeastSquares).unwrap());
}

mod shaneao {
    use super::*;

    static SYSTEM: LazyLock<System> = LazyLock::new(|| System::new("shaneao"));
    static MODES: LazyLock<Modes> = LazyLock::new(|| Modes::new(&SYSTEM));

    #[divan::bench(sample_count = 10, sample_size = 1)]
    fn tweeter_build(b: Bencher) {
        bench_mirror_build(b, &SYSTEM.cfg, false);
    }

    #[divan::bench(sample_count = 10, sample_size = 1)]
    fn woofer_build(b: Bencher) {
        bench_mirror_build(b, &SYSTEM.cfg, true);
    }

    #[divan::bench]
    fn tweeter_opd(b: Bencher) {
        bench_opd(b, &SYSTEM);
    }

    #[divan::bench(sample_count = 10, sample_size = 1)]
    fn sensor_build(b: Bencher) {
        bench_sensor_build(b, &SYSTEM.cfg);
    }

    #[divan::bench]
    fn sensor_measure(b: Bencher) {
        bench_measure(b, &SYSTEM);
    }

    /// Push-pull pokes of every tweeter actuator (2048 sensor readings) through a simulated bench.
    #[divan::bench(sample_count = 5, sample_size = 1)]
    fn zonal_push_pull(b: Bencher) {
        let s = &*SYSTEM;
        let n = s.tweeter.n_actuators();
        let eye = Mat::<f64>::identity(n, n);
        let how = PushPull {
            amplitude: 1e-7,
            noise_rms: 0.0,
            seed: 0,
        };
        b.bench_local(|| {
            let mut bench = SimulatedBench::new(&s.tweeter, &s.sensor).unwrap();
            push_pull(&mut bench, eye.as_ref(), &how).unwrap()
        });
    }

    /// The model G·R·A of the zonal calibration (what the push-pull must equal).
    #[divan::bench(sample_count = 5, sample_size = 1)]
    fn zonal_model(b: Bencher) {
        let s = &*SYSTEM;
        let n = s.tweeter.n_actuators();
        let eye = Mat::<f64>::identity(n, n);
        b.bench_local(|| model_interaction_matrix(&s.tweeter, &s.sensor, eye.as_ref()).unwrap());
    }

    #[divan::bench(sample_count = 5, sample_size = 1)]
    fn tweeter_natural_modes(b: Bencher) {
        bench_natural_modes(b, &SYSTEM, false);
    }

    #[divan::bench(sample_count = 10, sample_size = 1)]
    fn woofer_natural_modes(b: Bencher) {
        bench_natural_modes(b, &SYSTEM, true);
    }

    /// KL modes of the tweeter's mode space (FFT convolutions of each mode).
    #[divan::bench(sample_count = 3, sample_size = 1)]
    fn tweeter_kl_modes(b: Bencher) {
        let (s, m, turb) = (&*SYSTEM, &*MODES, turbulence());
        b.bench_local(|| modes::kl_modes(&m.t_space, &s.points, &turb, Truncation::All).unwrap());
    }

    #[divan::bench(sample_count = 5, sample_size = 1)]
    fn shared_modes(b: Bencher) {
        bench_shared_modes(b, &SYSTEM, &MODES);
    }

    #[divan::bench(sample_count = 5, sample_size = 1)]
    fn modal_covariance(b: Bencher) {
        let (s, m, turb) = (&*SYSTEM, &*MODES, turbulence());
        b.bench_local(|| modes::modal_covariance(&m.tweeter, &s.points, &turb).unwrap());
    }

    #[divan::bench(sample_count = 10, sample_size = 1)]
    fn least_squares_reconstructor(b: Bencher) {
        bench_least_squares(b, &MODES);
    }

    #[divan::bench(sample_count = 10, sample_size = 1)]
    fn minimum_variance_reconstructor(b: Bencher) {
        let (s, m) = (&*SYSTEM, &*MODES);
        let covariance = modes::modal_covariance(&m.tweeter, &s.points, &turbulence()).unwrap();
        b.bench_local(|| {
            let method = Method::MinimumVariance {
                noise_rms: 1e-7,
                covariance: covariance.clone(),
            };
            reconstructor::build(m.h.as_ref(), &method).unwrap()
        });
    }

    /// The whole design of the `shaneao` preset, every stage above in the library's order.
    #[divan::bench(sample_count = 3, sample_size = 1)]
    fn design_build(b: Bencher) {
        let cfg = preset("shaneao");
        b.bench_local(|| Design::build(&cfg).unwrap());
    }
}

mod elt_like {
    use super::*;

    static SYSTEM: LazyLock<System> = LazyLock::new(|| System::new("elt-like"));
    static MODES: LazyLock<Modes> = LazyLock::new(|| Modes::new(&SYSTEM));

    #[divan::bench(sample_count = 3, sample_size = 1)]
    fn tweeter_build(b: Bencher) {
        bench_mirror_build(b, &SYSTEM.cfg, false);
    }

    #[divan::bench(sample_count = 30)]
    fn tweeter_opd(b: Bencher) {
        bench_opd(b, &SYSTEM);
    }

    #[divan::bench(sample_count = 3, sample_size = 1)]
    fn sensor_build(b: Bencher) {
        bench_sensor_build(b, &SYSTEM.cfg);
    }

    #[divan::bench(sample_count = 30)]
    fn sensor_measure(b: Bencher) {
        bench_measure(b, &SYSTEM);
    }

    /// The 6400-actuator tweeter's natural modes: a 6400² eigenproblem.
    #[divan::bench(sample_count = 1, sample_size = 1)]
    fn tweeter_natural_modes(b: Bencher) {
        bench_natural_modes(b, &SYSTEM, false);
    }

    #[divan::bench(sample_count = 3, sample_size = 1)]
    fn woofer_natural_modes(b: Bencher) {
        bench_natural_modes(b, &SYSTEM, true);
    }

    #[divan::bench(sample_count = 1, sample_size = 1)]
    fn shared_modes(b: Bencher) {
        bench_shared_modes(b, &SYSTEM, &MODES);
    }

    #[divan::bench(sample_count = 1, sample_size = 1)]
    fn least_squares_reconstructor(b: Bencher) {
        bench_least_squares(b, &MODES);
    }
}
