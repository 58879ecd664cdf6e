//! Turbulence costs: FFT screen generation, one Assémat column, and `Atmosphere::phase_at` per
//! frame on ShaneAO-like (128 points across 3 m) and ELT-like (240 across 39 m) pupils.
//!
//! `cargo bench -p wtao --bench atmosphere`

use std::cell::Cell;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use wtao::atmosphere::{Atmosphere, InfiniteScreen, Layer, ScreenGenerator, Stencil, VonKarman};
use wtao::optics::pupil::Pupil;

fn main() {
    divan::main();
}

/// Two independent N×N screens per call (the real and imaginary parts of one complex FFT).
#[divan::bench(args = [256, 512])]
fn fft_screen_pair(bencher: divan::Bencher, n: usize) {
    let turbulence = VonKarman::new(0.12, 30.0).unwrap();
    let mut generator = ScreenGenerator::new(n, 3.0 / 128.0, turbulence).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (mut a, mut b) = (vec![0.0; n * n], vec![0.0; n * n]);
    bencher.bench_local(|| generator.next_pair(&mut rng, &mut a, &mut b).unwrap());
}

/// One new column of an infinite screen W points across (default stencil: 2 columns and far points).
#[divan::bench(args = [131, 243, 256])]
fn infinite_screen_column(bencher: divan::Bencher, width: usize) {
    let turbulence = VonKarman::new(0.12, 30.0).unwrap();
    let rng = ChaCha8Rng::seed_from_u64(2);
    let mut screen = InfiniteScreen::new(
        width,
        width + 6,
        Stencil::default(),
        3.0 / 128.0,
        turbulence,
        rng,
    )
    .unwrap();
    bencher.bench_local(|| screen.add_column());
}

/// Building an infinite screen W across (covariances and two eigendecompositions), once per layer.
#[divan::bench(args = [131, 243], sample_count = 3, sample_size = 1)]
fn infinite_screen_build(bencher: divan::Bencher, width: usize) {
    let turbulence = VonKarman::new(0.12, 30.0).unwrap();
    bencher.bench_local(|| {
        let rng = ChaCha8Rng::seed_from_u64(3);
        InfiniteScreen::new(
            width,
            width + 6,
            Stencil::default(),
            3.0 / 128.0,
            turbulence,
            rng,
        )
        .unwrap()
    });
}

fn layers(count: usize, speed: f64) -> Vec<Layer> {
    let all = [
        Layer {
            fraction: 0.6,
            speed,
            direction: 0.3,
        },
        Layer {
            fraction: 0.3,
            speed: speed * 1.5,
            direction: 2.0,
        },
        Layer {
            fraction: 0.1,
            speed: speed * 2.0,
            direction: -1.0,
        },
    ];
    if count == 1 {
        vec![Layer {
            fraction: 1.0,
            ..all[0]
        }]
    } else {
        all[..count].to_vec()
    }
}

fn frame(bencher: divan::Bencher, pupil: &Pupil, count: usize, speed: f64) {
    let turbulence = VonKarman::new(0.12, 30.0).unwrap();
    let mut atm = Atmosphere::new(turbulence, &layers(count, speed), pupil, 4).unwrap();
    let mut out = vec![0.0; pupil.n_valid()];
    let k = Cell::new(0u64);
    bencher.bench_local(|| {
        k.set(k.get() + 1);
        atm.phase_at(k.get() as f64 * 1e-3, pupil, &mut out)
            .unwrap();
    });
}

/// ShaneAO-like pupil (3 m, 0.8 m obstruction, 128 across), 1 kHz frames, 10 m/s (new columns
/// included: 0.43 per frame per layer at 10 m/s).
#[divan::bench(args = [1, 3])]
fn phase_at_shaneao(bencher: divan::Bencher, layers: usize) {
    let pupil = Pupil::new(128, 3.0, 0.8 / 3.0, None).unwrap();
    frame(bencher, &pupil, layers, 10.0);
}

/// As above with no wind: interpolation only.
#[divan::bench(args = [1, 3])]
fn phase_at_shaneao_still(bencher: divan::Bencher, layers: usize) {
    let pupil = Pupil::new(128, 3.0, 0.8 / 3.0, None).unwrap();
    frame(bencher, &pupil, layers, 0.0);
}

/// ELT-like pupil (39 m, 0.28 obstruction, 240 across), 1 kHz frames, 10 m/s.
#[divan::bench(args = [1, 3])]
fn phase_at_elt(bencher: divan::Bencher, layers: usize) {
    let pupil = Pupil::new(240, 39.0, 0.28, None).unwrap();
    frame(bencher, &pupil, layers, 10.0);
}
