//! The calibration closed through the in-process simulation (no streams): the schedule, the
//! patterns and the simulated bench together.

use std::cell::Cell;
use std::ops::ControlFlow;
use std::rc::Rc;

use super::*;
use crate::atmosphere::AtmosphereConfig;
use crate::design::Design;
use crate::optics::misregistration::{BenchFaults, Misregistration};
use crate::simulation::{Corrector, Options as SimOptions, Sensed, Simulation};

/// The calibrator as a simulation's corrector.
struct Through<'c> {
    calibrator: &'c mut Calibrator,
    done: Rc<Cell<bool>>,
}

impl Corrector for Through<'_> {
    fn correct(
        &mut self,
        sensed: Sensed<'_>,
        tweeter: &mut [f32],
        woofer: &mut [f32],
    ) -> Result<()> {
        let done = self.calibrator.on_frame(sensed.slopes)?;
        let [t, w] = self.calibrator.commands();
        tweeter.copy_from_slice(t);
        woofer.copy_from_slice(w);
        self.done.set(done);
        Ok(())
    }
}

fn target(design: &Design, dir: &Path) -> Target {
    let path = dir.join("design.fits");
    design.write_fits(&path).unwrap();
    Target::read(&path, None).unwrap()
}

/// Calibrates `design`'s bench (under `faults`) in process, with the atmosphere all but off
/// (r0 = 1 km); the H_T and H_W measured.
fn calibrate(
    design: &Design,
    faults: &BenchFaults,
    basis: Basis,
) -> (Target, [Mat<f64>; 2], Calibrator) {
    let dir = tempfile::tempdir().unwrap();
    let t = target(design, dir.path());
    let options = Options {
        basis,
        amplitude: [None, None],
        frames_per_poke: 1,
        settle: None,
        dead_fraction: DEFAULT_DEAD_FRACTION,
        dir: dir.path().to_path_buf(),
        wfs: String::new(),
        tweeter: String::new(),
        woofer: String::new(),
        socket: None,
        timeout: Duration::from_secs(1),
    };
    let amplitude = amplitudes(&t, &options).unwrap();
    let m = &t.design.matrices;
    let a = [&m.a_t, &m.a_w];
    let plan = |k: usize| MirrorPlan {
        patterns: patterns::Patterns::new(basis, a[k].as_ref()).unwrap(),
        probe: schedule::first_mode(a[k].as_ref()),
        amplitude: amplitude[k],
        actuators: a[k].nrows(),
    };
    let mut c = Calibrator::new([plan(0), plan(1)], m.recon.ncols(), 1, None).unwrap();
    let atmosphere = AtmosphereConfig {
        r0_m: 1000.0,
        ..design.config.atmosphere.clone().unwrap()
    };
    let mut o = SimOptions::new(100_000);
    o.settle_frames = 0;
    let done = Rc::new(Cell::new(false));
    let mut through = Through {
        calibrator: &mut c,
        done: done.clone(),
    };
    Simulation::new(design, &atmosphere, o)
        .unwrap()
        .with_faults(faults)
        .unwrap()
        .run_with(&mut through, |_| {
            if done.get() {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap();
    assert!(c.done());
    let h = [0, 1].map(|k| &c.responses[k] * c.mirrors()[k].patterns.mode_weights(a[k].as_ref()));
    (t, h, c)
}

fn relative(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    (a - b).norm_l2() / b.norm_l2()
}

#[test]
fn a_matched_bench_gives_the_designs_interaction_matrices() {
    let (design, _) = crate::simulation::tests::small(1e-5, 0.99);
    let (t, h, c) = calibrate(&design, &BenchFaults::default(), Basis::Modes);
    let m = &t.design.matrices;
    for (k, model) in [&m.h_t, &m.h_w].into_iter().enumerate() {
        let e = relative(&h[k], model);
        assert!(e < 0.02, "{}: {e}", MIRRORS[k]);
    }
    // The small system's woofer lags 5 ms at 1 kHz: it settles far later than the tweeter.
    let p = c.probes().unwrap();
    assert_eq!(p[0].latency_frames, 0);
    assert!(p[1].settle_frames > 20 && p[0].settle_frames < 3, "{p:?}");
}

#[test]
fn a_misregistered_bench_and_dead_actuators_are_seen() {
    let (design, _) = crate::simulation::tests::small(1e-5, 0.99);
    let faults = BenchFaults {
        tweeter: crate::optics::misregistration::MirrorFaults {
            misregistration: Misregistration {
                dx: 0.5,
                rotation_deg: 2.0,
                ..Misregistration::NONE
            },
            dead: vec![],
        },
        ..BenchFaults::default()
    };
    let (t, h, _) = calibrate(&design, &faults, Basis::Modes);
    let m = &t.design.matrices;
    assert!(relative(&h[0], &m.h_t) > 0.1, "{}", relative(&h[0], &m.h_t));
    assert!(relative(&h[1], &m.h_w) < 0.02);
    // What was measured is the misregistered mirror's H = G R_bench A_T.
    let bench = design
        .tweeter
        .on_bench(&design.pupil, &faults.tweeter.misregistration, &[])
        .unwrap();
    let want = crate::sensing::calibration::model_interaction_matrix(
        &bench,
        &design.sensor,
        m.a_t.as_ref(),
    )
    .unwrap();
    assert!(relative(&h[0], &want) < 0.02, "{}", relative(&h[0], &want));
    // Dead tweeter actuators inside the pupil, found by a Hadamard calibration.
    let dead = vec![41, 54, 66, 77, 90];
    let faults = BenchFaults {
        tweeter: crate::optics::misregistration::MirrorFaults {
            misregistration: Misregistration::NONE,
            dead: dead.clone(),
        },
        ..BenchFaults::default()
    };
    let (t, _, c) = calibrate(&design, &faults, Basis::Hadamard);
    let act = c.mirrors()[0]
        .patterns
        .actuator_responses(c.responses[0].as_ref())
        .unwrap();
    let found = patterns::dead_actuators(
        act.as_ref(),
        t.design.matrices.h_t.as_ref(),
        t.design.matrices.a_t.as_ref(),
        DEFAULT_DEAD_FRACTION,
    )
    .unwrap();
    let found: Vec<usize> = found.iter().map(|d| d.actuator).collect();
    assert_eq!(found, dead);
}
