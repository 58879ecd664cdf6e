//! Headline figures of each preset, held to 3%: a refactor that changes the physics fails here.
//!
//! The expected values are what `wtao simulate --preset NAME` and `wtao design --preset NAME`
//! print (README, BENCHMARKS.md), measured on 2026-12-17 with the f32 controller. elt-like takes
//! minutes (its design and its 7579-state spectrum), so it is ignored by default:
//!
//! ```sh
//! cargo test --release -p wtao --test regression -- --ignored
//! ```

use std::sync::atomic::AtomicBool;

use wtao::config::presets;
use wtao::design::Design;
use wtao::simulation::run::{Overrides, Plan, run};

/// The figures held.
struct Headline {
    residual_rms_nm: f64,
    strehl_psf: f64,
    woofer_shared_variance_fraction: f64,
    tweeter_stroke_peak_fraction: f64,
    controllable_radius: f64,
}

fn close(name: &str, what: &str, got: f64, want: f64) {
    assert!(
        (got / want - 1.0).abs() < 0.03,
        "{name}: {what} = {got}, expected {want} within 3%"
    );
}

fn check(name: &str, frames: Option<usize>, want: Headline) {
    wtao::set_threads(2);
    let cfg = presets::get(name).unwrap();
    let overrides = Overrides {
        frames,
        ..Overrides::default()
    };
    let plan = Plan::new(cfg, &overrides, "the test").unwrap();
    let design = Design::build(&plan.config).unwrap();
    let radius = design.spectrum().unwrap().controllable_spectral_radius();
    let runs = run(
        &plan,
        &design,
        1,
        &AtomicBool::new(false),
        &Default::default(),
        &|_| {},
    )
    .unwrap();
    let s = &runs.outcomes[0].summary;
    close(
        name,
        "residual (nm)",
        s.residual_rms_nm,
        want.residual_rms_nm,
    );
    close(name, "Strehl (PSF)", s.strehl.psf, want.strehl_psf);
    close(
        name,
        "woofer share of the shared modes",
        s.woofer_shared_variance_fraction,
        want.woofer_shared_variance_fraction,
    );
    close(
        name,
        "tweeter peak stroke",
        s.tweeter_stroke_peak_fraction,
        want.tweeter_stroke_peak_fraction,
    );
    close(
        name,
        "controllable spectral radius",
        radius,
        want.controllable_radius,
    );
}

#[test]
fn shaneao_headline_figures() {
    check(
        "shaneao",
        None,
        Headline {
            residual_rms_nm: 79.29,
            strehl_psf: 0.913,
            woofer_shared_variance_fraction: 0.9973,
            tweeter_stroke_peak_fraction: 0.2800,
            controllable_radius: 0.838171,
        },
    );
}

#[test]
fn shaneao_8x_headline_figures() {
    check("shaneao-8x", None, SHANEAO_8X);
}

const SHANEAO_8X: Headline = Headline {
    residual_rms_nm: 136.01,
    strehl_psf: 0.7658,
    woofer_shared_variance_fraction: 0.9975,
    tweeter_stroke_peak_fraction: 0.3431,
    controllable_radius: 0.838139,
};

#[test]
#[ignore = "minutes: run with --release -- --ignored"]
fn elt_like_headline_figures() {
    check("elt-like", Some(300), ELT_LIKE);
}

/// 300 frames of `wtao simulate --preset elt-like --frames 300`; the radius from
/// `wtao design --preset elt-like` (BENCHMARKS.md).
const ELT_LIKE: Headline = Headline {
    residual_rms_nm: 280.52,
    strehl_psf: 0.3680,
    woofer_shared_variance_fraction: 0.9970,
    tweeter_stroke_peak_fraction: 0.5385,
    controllable_radius: 0.867,
};
