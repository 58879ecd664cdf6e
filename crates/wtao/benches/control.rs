//! Baseline of the f64 reference control law at ShaneAO's size: 288 slopes, 1024 tweeter and
//! 52 woofer actuators, 144 tweeter modes (half the slopes), 52 woofer modes.
//!
//! Run with `cargo bench -p wtao --bench control`.

use faer::Mat;
use wtao::control::law::{Controller, Gains, Matrices};

fn main() {
    divan::main();
}

fn random(rows: usize, cols: usize, seed: u64) -> Mat<f64> {
    let mut state = seed.wrapping_add(0x9E3779B97F4A7C15);
    Mat::from_fn(rows, cols, |_, _| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    })
}

fn shaneao_sized() -> Matrices {
    let (ns, nt, nw, nat, naw) = (288, 144, 52, 1024, 52);
    Matrices {
        a_t: random(nat, nt, 1),
        a_w: random(naw, nw, 2),
        h_t: random(ns, nt, 3),
        h_w: random(ns, nw, 4),
        recon: random(nt, ns, 5),
        m_t: Mat::identity(nt, nt),
        m_w: Mat::identity(nw, nw),
        c_wt: random(nw, nt, 8),
    }
}

#[divan::bench]
fn step_shaneao_f64(bencher: divan::Bencher) {
    let mut c = Controller::new(&shaneao_sized(), Gains::paper(0.82, 0.99, 0.4)).unwrap();
    let slopes: Vec<f64> = (0..288)
        .map(|i| 1e-7 * ((i * 37 % 101) as f64 - 50.0))
        .collect();
    bencher.bench_local(|| {
        let out = c.step(divan::black_box(&slopes)).unwrap();
        divan::black_box(out.tweeter[0]);
    });
}

/// The comparison measured in the same run: faer's bare product of the stacked law's shape
/// (1024 + 52 + 52 rows × 288 slopes, f64), which the whole step cannot beat.
#[divan::bench]
fn bare_product_1128x288_f64(bencher: divan::Bencher) {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, Par};
    let a = random(1128, 288, 9);
    let x = random(288, 1, 10);
    let mut y = Mat::<f64>::zeros(1128, 1);
    bencher.bench_local(|| {
        matmul(
            y.as_mut(),
            Accum::Replace,
            a.as_ref(),
            divan::black_box(x.as_ref()),
            1.0,
            Par::Seq,
        );
        divan::black_box(y[(0, 0)]);
    });
}
