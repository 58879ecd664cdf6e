//! The real-time step, its bare kernel, faer's product (`Par::Seq`) as the reference, and a
//! STREAM-like read of the same bytes, at ShaneAO's shape (288 slopes; 1024 + 52 actuators; 52
//! woofer modes) and an ELT-like shape (9000 slopes; 5000 + 400 actuators; 400 woofer modes).
//!
//! `cargo bench -p wtao --bench rtc` (add a filter such as `shaneao` to run a part). Compare
//! within one run: the machine's state moves the absolute numbers.

use std::time::Duration;

use divan::{Bencher, black_box};
use faer::linalg::matmul::matmul;
use faer::{Accum, Col, Mat, Par};
use wtao::control::law::Gains;
use wtao::rtc::bench::StreamRead;
use wtao::rtc::kernel::{PackedMatrix, Precision};
use wtao::rtc::{RtController, RtOptions, Shape, Strokes};

fn main() {
    divan::main();
}

fn controller(shape: Shape, threads: usize, precision: Precision) -> RtController {
    let mut o = RtOptions::new(0.82, 0);
    o.threads = threads;
    o.precision = precision;
    o.spin = Duration::from_millis(5);
    RtController::synthetic(
        shape,
        Gains::paper(0.82, 0.99, 0.4),
        Strokes::uniform(shape, 10.0, 10.0),
        o,
        1,
    )
    .unwrap()
}

fn slopes(n: usize) -> Vec<f32> {
    (0..n).map(|i| 0.1 * (i as f32 * 0.37).sin()).collect()
}

fn bench_step(b: Bencher, shape: Shape, threads: usize, precision: Precision) {
    let mut rt = controller(shape, threads, precision);
    let s = slopes(shape.slopes);
    b.counter(divan::counter::BytesCount::new(rt.matrix().bytes()))
        .bench_local(|| {
            rt.step(black_box(&s)).unwrap();
        });
}

fn bench_kernel(b: Bencher, shape: Shape, precision: Precision) {
    let rt = controller(shape, 1, precision);
    let m = rt.matrix();
    let x = vec![0.01f32; m.stride()];
    let mut y = vec![0.0f32; m.padded_rows()];
    b.counter(divan::counter::BytesCount::new(m.bytes()))
        .bench_local(|| m.mul_vec(black_box(&x), &mut y).unwrap());
}

fn bench_faer(b: Bencher, shape: Shape) {
    let (r, c) = (shape.rows(), shape.cols());
    let a = Mat::<f32>::from_fn(r, c, |i, j| ((i * 31 + j * 17) % 97) as f32 * 1e-3);
    let x = Col::<f32>::from_fn(c, |j| j as f32 * 1e-4);
    let mut y = Col::<f32>::zeros(r);
    b.counter(divan::counter::BytesCount::new(r * c * 4))
        .bench_local(|| {
            matmul(
                y.as_mat_mut(),
                Accum::Replace,
                a.as_ref(),
                black_box(x.as_mat()),
                1.0,
                Par::Seq,
            )
        });
}

fn bench_read(b: Bencher, bytes: usize, threads: usize) {
    let mut r = StreamRead::new(bytes, threads, Duration::from_millis(5)).unwrap();
    b.counter(divan::counter::BytesCount::new(r.bytes()))
        .bench_local(|| black_box(r.pass().unwrap()));
}

fn stacked_bytes(shape: Shape, precision: Precision) -> usize {
    PackedMatrix::from_fn(4, shape.cols(), precision, |_, _| 0.0)
        .unwrap()
        .stride()
        * shape.rows().div_ceil(4)
        * 4
        * precision.bytes()
}

mod shaneao {
    use super::*;

    #[divan::bench(consts = [1, 2])]
    fn step_f32<const T: usize>(b: Bencher) {
        bench_step(b, Shape::shaneao(), T, Precision::F32);
    }

    #[divan::bench]
    fn step_bf16(b: Bencher) {
        bench_step(b, Shape::shaneao(), 1, Precision::Bf16);
    }

    #[divan::bench(consts = [1, 2])]
    fn step_f16<const T: usize>(b: Bencher) {
        bench_step(b, Shape::shaneao(), T, Precision::F16);
    }

    #[divan::bench]
    fn kernel_f16(b: Bencher) {
        bench_kernel(b, Shape::shaneao(), Precision::F16);
    }

    #[divan::bench(consts = [1, 2])]
    fn step_i16<const T: usize>(b: Bencher) {
        bench_step(b, Shape::shaneao(), T, Precision::I16);
    }

    #[divan::bench]
    fn kernel_i16(b: Bencher) {
        bench_kernel(b, Shape::shaneao(), Precision::I16);
    }

    #[divan::bench]
    fn kernel_f32(b: Bencher) {
        bench_kernel(b, Shape::shaneao(), Precision::F32);
    }

    #[divan::bench]
    fn kernel_bf16(b: Bencher) {
        bench_kernel(b, Shape::shaneao(), Precision::Bf16);
    }

    #[divan::bench]
    fn faer_seq_f32(b: Bencher) {
        bench_faer(b, Shape::shaneao());
    }

    #[divan::bench]
    fn read_f32_bytes(b: Bencher) {
        bench_read(b, stacked_bytes(Shape::shaneao(), Precision::F32), 1);
    }
}

mod elt_like {
    use super::*;

    #[divan::bench(consts = [1, 2], sample_count = 30)]
    fn step_f32<const T: usize>(b: Bencher) {
        bench_step(b, Shape::elt_like(), T, Precision::F32);
    }

    #[divan::bench(consts = [1, 2], sample_count = 30)]
    fn step_bf16<const T: usize>(b: Bencher) {
        bench_step(b, Shape::elt_like(), T, Precision::Bf16);
    }

    #[divan::bench(consts = [1, 2], sample_count = 30)]
    fn step_f16<const T: usize>(b: Bencher) {
        bench_step(b, Shape::elt_like(), T, Precision::F16);
    }

    #[divan::bench(sample_count = 30)]
    fn kernel_f32(b: Bencher) {
        bench_kernel(b, Shape::elt_like(), Precision::F32);
    }

    #[divan::bench(sample_count = 30)]
    fn faer_seq_f32(b: Bencher) {
        bench_faer(b, Shape::elt_like());
    }

    #[divan::bench(consts = [1, 2], sample_count = 30)]
    fn read_f32_bytes<const T: usize>(b: Bencher) {
        bench_read(b, stacked_bytes(Shape::elt_like(), Precision::F32), T);
    }
}
