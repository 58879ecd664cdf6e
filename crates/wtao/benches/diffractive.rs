//! One frame of the diffractive Shack-Hartmann sensor on a ShaneAO-like geometry (16×16
//! subapertures on a 128-point 3-m pupil, 8×8 points each; λ = 0.7 µm, 500 photo-electrons per
//! subaperture, 3 e⁻ read noise, centre of gravity), noiseless and with photon and read noise, for
//! three detectors: 8×8 pixels at Nyquist (λ/2d), 6×6 at λ/d, and 16×16 at Nyquist.
//!
//! `cargo bench -p wtao --bench diffractive` (add a filter such as `noiseless` to run a part).
//! Compare within one run: the machine's state moves the absolute numbers.

use std::fmt;

use divan::{Bencher, black_box};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use wtao::optics::pupil::Pupil;
use wtao::sensing::diffractive::{Centroid, DiffractiveShackHartmann, Lenslets};
use wtao::sensing::shack_hartmann::ShackHartmann;

fn main() {
    divan::main();
}

const LAMBDA: f64 = 0.7e-6;

/// Detector pixels per subaperture side and pixel size in units of λ/d.
#[derive(Clone, Copy)]
struct Detector {
    pixels: usize,
    lambda_over_d: f64,
}

impl fmt::Display for Detector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{0}x{0} of {1} λ/d", self.pixels, self.lambda_over_d)
    }
}

const DETECTORS: [Detector; 3] = [
    Detector {
        pixels: 8,
        lambda_over_d: 0.5,
    },
    Detector {
        pixels: 6,
        lambda_over_d: 1.0,
    },
    Detector {
        pixels: 16,
        lambda_over_d: 0.5,
    },
];

/// The sensor with `detector` and a smooth aberration of 0.2 µm-scale OPD on its pupil.
fn setup(detector: Detector) -> (DiffractiveShackHartmann, Vec<f64>) {
    let pupil = Pupil::new(128, 3.0, 0.8 / 3.0, None).unwrap();
    let geometric = ShackHartmann::new(&pupil, 16, 0.5).unwrap();
    let d = geometric.subaperture_size();
    let lenslets = Lenslets {
        wavelength_m: LAMBDA,
        pixels_per_subaperture: detector.pixels,
        pixel_scale_rad: detector.lambda_over_d * LAMBDA / d,
        photons_per_subaperture: 500.0,
        read_noise_electrons: 3.0,
        centroid: Centroid::CenterOfGravity,
    };
    let wfs = DiffractiveShackHartmann::new(&geometric, &pupil, lenslets).unwrap();
    let opd = pupil
        .positions()
        .iter()
        .map(|q| 2e-7 * ((1.3 * q[0]).sin() + (2.1 * q[1]).cos() + 0.3 * (5.0 * q[0] * q[1]).sin()))
        .collect();
    (wfs, opd)
}

#[divan::bench(args = DETECTORS)]
fn noiseless_frame(b: Bencher, detector: Detector) {
    let (mut wfs, opd) = setup(detector);
    let mut slopes = vec![0.0; wfs.n_slopes()];
    b.bench_local(|| wfs.measure_noiseless(black_box(&opd), &mut slopes).unwrap());
}

#[divan::bench(args = DETECTORS)]
fn noisy_frame(b: Bencher, detector: Detector) {
    let (mut wfs, opd) = setup(detector);
    let mut slopes = vec![0.0; wfs.n_slopes()];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    b.bench_local(|| wfs.measure(black_box(&opd), &mut rng, &mut slopes).unwrap());
}
