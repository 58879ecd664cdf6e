use faer::Mat;
use faer::linalg::matmul::matmul;
use faer::{Accum, ColRef, Par};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::*;
use crate::control::law::Controller;
use crate::control::plant::Plant;

fn gaussian(rows: usize, cols: usize, rng: &mut ChaCha8Rng) -> Mat<f64> {
    Mat::from_fn(rows, cols, |_, _| StandardNormal.sample(rng))
}

/// A random but realistic design: modes sampled on `npix` pupil points, the woofer's modes
/// mostly inside the tweeter's span, a random linear sensor, the least-squares reconstructor.
struct Design {
    m: Matrices,
    /// Slopes per tweeter / woofer actuator: H A†.
    z_t: Mat<f64>,
    z_w: Mat<f64>,
}

fn design(ns: usize, nt: usize, nw: usize, nat: usize, naw: usize, seed: u64) -> Design {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let npix = 3 * nt;
    let b_t = gaussian(npix, nt, &mut rng);
    let b_w = &b_t * gaussian(nt, nw, &mut rng) * (1.0 / (nt as f64).sqrt())
        + gaussian(npix, nw, &mut rng) * 0.05;
    let w = 1.0 / npix as f64; // ∫ over the pupil as a mean
    let inv = |g: Mat<f64>| g.thin_svd().unwrap().pseudoinverse();
    let m_t = inv(b_t.transpose() * &b_t * w);
    let m_w = inv(b_w.transpose() * &b_w * w);
    let c_wt = b_w.transpose() * &b_t * w;
    let sensor = gaussian(ns, npix, &mut rng) * (1.0 / (npix as f64).sqrt());
    let h_t = &sensor * &b_t;
    let h_w = &sensor * &b_w;
    let recon = inv(h_t.clone());
    let a_t = gaussian(nat, nt, &mut rng) * 1e-7;
    let a_w = gaussian(naw, nw, &mut rng) * 1e-7;
    let z_t = &h_t * inv(a_t.clone());
    let z_w = &h_w * inv(a_w.clone());
    Design {
        m: Matrices {
            a_t,
            a_w,
            h_t,
            h_w,
            recon,
            m_t,
            m_w,
            c_wt,
        },
        z_t,
        z_w,
    }
}

fn mv_into(y: &mut [f64], a: &Mat<f64>, x: &[f64], accum: Accum) {
    matmul(
        faer::ColMut::from_slice_mut(y).as_mat_mut(),
        accum,
        a.as_ref(),
        ColRef::from_slice(x).as_mat(),
        1.0,
        Par::Seq,
    );
}

/// ±1 m on every actuator of `m`'s mirrors: far beyond any command (no clipping).
fn big(m: &Matrices) -> Strokes {
    uniform(m, 1.0, 1.0)
}

fn uniform(m: &Matrices, tweeter: f64, woofer: f64) -> Strokes {
    Strokes::uniform(Shape::of(m.dims().unwrap()), tweeter, woofer)
}

/// Runs the f64 reference law in closed loop with the plant, feeds the same slopes to the f32
/// controller, and returns the worst per-frame error of each mirror's commands relative to the
/// largest command of that frame, over frames `warmup..frames`.
fn compare(
    gains: Gains,
    frames: usize,
    precision: Precision,
    threads: usize,
) -> (f64, f64, RtController) {
    let (ns, nt, nw, nat, naw) = (240, 60, 8, 90, 12);
    let d = design(ns, nt, nw, nat, naw, 7);
    let beta = 0.82;
    let mut reference = Controller::new(&d.m, gains).unwrap();
    let mut options = RtOptions::new(beta, 0);
    options.precision = precision;
    options.threads = threads;
    options.spin = Duration::from_micros(100);
    let mut rt = RtController::new(&d.m, gains, big(&d.m), options).unwrap();
    assert!(matches!(rt.stability(), Stability::Stable { radius } if radius < 1.0));
    let mut plant = Plant::new(nat, naw, beta, 0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    // Disturbance: tweeter-mode coefficients as an AR(1) process (0.995 per frame), 100 nm scale.
    let mut c_d = vec![0.0f64; nt];
    let (mut s, mut s32) = (vec![0.0f64; ns], vec![0.0f32; ns]);
    let (mut worst_t, mut worst_w) = (0.0f64, 0.0f64);
    let rel = |a: &[f32], b: &[f64]| -> f64 {
        let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let err = a
            .iter()
            .zip(b)
            .fold(0.0f64, |m, (x, y)| m.max((f64::from(*x) - y).abs()));
        if scale > 0.0 { err / scale } else { err }
    };
    for k in 0..frames {
        for c in c_d.iter_mut() {
            let e: f64 = StandardNormal.sample(&mut rng);
            *c = 0.995 * *c + 0.1 * e;
        }
        // s_k = H_t A_t† a_t + H_w A_w† ā_w − H_t c_d + n
        mv_into(&mut s, &d.z_t, plant.applied_tweeter(), Accum::Replace);
        mv_into(&mut s, &d.z_w, plant.applied_woofer(), Accum::Add);
        matmul(
            faer::ColMut::from_slice_mut(&mut s).as_mat_mut(),
            Accum::Add,
            d.m.h_t.as_ref(),
            ColRef::from_slice(&c_d).as_mat(),
            -1.0,
            Par::Seq,
        );
        for (si, s32i) in s.iter_mut().zip(&mut s32) {
            let n: f64 = StandardNormal.sample(&mut rng);
            *si += 0.01 * n;
            *s32i = *si as f32;
        }
        let out = reference.step(&s).unwrap();
        let (t64, w64) = (out.tweeter.to_vec(), out.woofer.to_vec());
        plant.advance(&t64, &w64);
        let (t32, w32) = rt.step(&s32).unwrap();
        if k >= 100 {
            worst_t = worst_t.max(rel(t32, &t64));
            worst_w = worst_w.max(rel(w32, &w64));
        }
    }
    let c = rt.counters();
    assert_eq!((c.tweeter_clipped, c.woofer_clipped, c.rejected), (0, 0, 0));
    assert_eq!(c.frames, frames as u64);
    (worst_t, worst_w, rt)
}

#[test]
#[ignore = "10^5 frames: slow unoptimised; run with cargo test --release -p wtao rtc -- --ignored"]
fn rtc_matches_the_f64_law_over_1e5_frames_of_a_closed_loop() {
    matches_the_f64_law(100_000);
}

#[test]
fn rtc_matches_the_f64_law_over_2000_frames_of_a_closed_loop() {
    matches_the_f64_law(2000);
}

fn matches_the_f64_law(frames: usize) {
    // The measured operating point of DESIGN.md: g = 0.4, γ = 0.99, α = β = 0.82.
    let gains = Gains::paper(0.82, 0.99, 0.4);
    let (t, w, _) = compare(gains, frames, Precision::F32, 1);
    eprintln!("f32 vs f64, γ = 0.99, {frames} frames: tweeter {t:.2e}, woofer {w:.2e}");
    // f32 storage and accumulation: a few ε (6e-8) of the largest command, amplified by the
    // integrators' memory (1/(1−γ) = 100 frames); f64 accumulation is not needed.
    assert!(t < 3e-5 && w < 3e-5, "tweeter {t:e}, woofer {w:e}");
}

#[test]
#[ignore = "10^5 frames: slow unoptimised; run with cargo test --release -p wtao rtc -- --ignored"]
fn rtc_pure_integrators_stay_within_f32_precision_too() {
    // γ = 1: rounding errors are no longer forgotten; they random-walk in the shared modes.
    let gains = Gains::paper(0.82, 1.0, 0.4);
    let (t, w, _) = compare(gains, 100_000, Precision::F32, 1);
    eprintln!("f32 vs f64, γ = 1, 1e5 frames: tweeter {t:.2e}, woofer {w:.2e}");
    assert!(t < 3e-4 && w < 3e-4, "tweeter {t:e}, woofer {w:e}");
}

#[test]
fn rtc_two_threads_and_half_precisions_match_the_f64_law() {
    let gains = Gains::paper(0.82, 0.99, 0.4);
    let (t, w, rt) = compare(gains, 1000, Precision::F32, 2);
    assert_eq!(rt.threads(), 2);
    assert!(
        t < 1e-4 && w < 1e-4,
        "2 threads: tweeter {t:e}, woofer {w:e}"
    );
    let (t, w, _) = compare(gains, 1000, Precision::Bf16, 1);
    eprintln!("bf16 vs f64: tweeter {t:.2e}, woofer {w:.2e}");
    // bf16 entries carry 2⁻⁹ relative error; the commands a fraction of that.
    assert!(t < 1e-2 && w < 1e-2, "bf16: tweeter {t:e}, woofer {w:e}");
    // f16 (scaled into its range) carries 2⁻¹²: eight times less, on two threads too.
    let (t16, w16, rt) = compare(gains, 1000, Precision::F16, 2);
    eprintln!("f16 vs f64: tweeter {t16:.2e}, woofer {w16:.2e}");
    assert_eq!(rt.threads(), 2);
    assert!(
        t16 < 2e-3 && w16 < 2e-3 && t16 < t && w16 < w,
        "f16: tweeter {t16:e}, woofer {w16:e} (bf16 {t:e}, {w:e})"
    );
    // i16: 2⁻¹⁵ of each line's largest entry, of the matrix and of x: below f16, on two threads.
    let (ti, wi, rt) = compare(gains, 1000, Precision::I16, 2);
    eprintln!("i16 vs f64: tweeter {ti:.2e}, woofer {wi:.2e}");
    assert_eq!(rt.threads(), 2);
    assert!(
        ti < t16 && wi < w16,
        "i16: tweeter {ti:e}, woofer {wi:e} (f16 {t16:e}, {w16:e})"
    );
}

fn small() -> (Matrices, Gains) {
    (design(40, 12, 3, 16, 5, 3).m, Gains::paper(0.82, 0.99, 0.4))
}

#[test]
fn rtc_non_finite_slopes_are_rejected_and_commands_held() {
    let (m, gains) = small();
    let mut rt = RtController::new(&m, gains, big(&m), RtOptions::new(0.82, 0)).unwrap();
    let s: Vec<f32> = (0..40).map(|i| (i as f32 * 0.37).sin()).collect();
    let (t, w) = rt.step(&s).unwrap();
    let (t, w) = (t.to_vec(), w.to_vec());
    let v = rt.filter().to_vec();
    assert!(t.iter().any(|&x| x != 0.0));
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        for at in [0, 17, 39] {
            let mut b = s.clone();
            b[at] = bad;
            let (t2, w2) = rt.step(&b).unwrap();
            assert_eq!((t2, w2), (&t[..], &w[..]), "{bad} at {at}: commands held");
            assert_eq!(rt.filter(), &v[..]);
            assert!(rt.counters().last_rejected);
        }
    }
    let c = rt.counters();
    assert_eq!((c.frames, c.rejected), (10, 9));
    // Finite but absurd slopes: either the product overflows and the frame is rejected, or the
    // commands are clipped; never a non-finite command.
    let huge: Vec<f32> = (0..40)
        .map(|i| if i % 3 == 0 { -f32::MAX } else { f32::MAX })
        .collect();
    rt.step(&huge).unwrap();
    assert!(
        rt.tweeter()
            .iter()
            .chain(rt.woofer())
            .chain(rt.filter())
            .all(|x| x.is_finite())
    );
    let rejected = rt.counters().rejected;
    // The next good frame is accepted.
    rt.step(&s).unwrap();
    assert!(!rt.counters().last_rejected);
    assert_eq!(rt.counters().rejected, rejected);
}

#[test]
fn rtc_wrong_slope_length_is_an_error_not_a_panic() {
    let (m, gains) = small();
    let mut rt = RtController::new(&m, gains, big(&m), RtOptions::new(0.82, 0)).unwrap();
    let e = rt.step(&[0.0; 39]).unwrap_err().to_string();
    assert!(e.contains("40") && e.contains("39"), "{e}");
    assert_eq!(rt.counters().frames, 0);
}

#[test]
fn rtc_clips_to_stroke_in_the_state_and_counts_per_mirror() {
    let (m, gains) = small();
    let strokes = uniform(&m, 1e-9, 1e-3);
    let mut rt = RtController::new(&m, gains, strokes, RtOptions::new(0.82, 0)).unwrap();
    let s = vec![0.5f32; 40];
    for _ in 0..50 {
        rt.step(&s).unwrap();
    }
    let c = rt.counters();
    assert!(c.last_tweeter_clipped > 0 && c.tweeter_clipped >= u64::from(c.last_tweeter_clipped));
    assert_eq!(c.woofer_clipped, 0);
    assert!(rt.tweeter().iter().all(|x| x.abs() <= 1e-9));
    // Anti-windup: the state is the clipped command, so a reversed input leaves the limit at once.
    let at_limit: Vec<usize> = (0..16)
        .filter(|&i| rt.tweeter()[i].abs() as f64 >= 1e-9 * 0.999)
        .collect();
    assert!(!at_limit.is_empty());
    let before = rt.tweeter().to_vec();
    let neg: Vec<f32> = s.iter().map(|x| -x).collect();
    rt.step(&neg).unwrap();
    assert!(
        at_limit
            .iter()
            .any(|&i| rt.tweeter()[i].abs() < before[i].abs())
    );
}

#[test]
fn rtc_unstable_design_is_refused_unless_forced() {
    let (m, _) = small();
    // Gain 2.5 puts the isolated tweeter modes at γ − g = −1.51: outside the unit circle.
    let gains = Gains::paper(0.82, 0.99, 2.5);
    let e = RtController::new(&m, gains, big(&m), RtOptions::new(0.82, 0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("spectral radius") && e.contains("force"), "{e}");
    let mut forced = RtOptions::new(0.82, 0);
    forced.stability = StabilityCheck::Force;
    let rt = RtController::new(&m, gains, big(&m), forced).unwrap();
    match rt.stability() {
        Stability::ForcedUnstable { radius } => assert!(radius > 1.4, "{radius}"),
        s => panic!("{s:?}"),
    }
    assert!(rt.stability().is_forced());
    // A delay of two frames makes the same design unstable at a gain that is stable without it.
    let gains = Gains::paper(0.82, 0.99, 0.9);
    let rt = RtController::new(&m, gains, big(&m), RtOptions::new(0.82, 0)).unwrap();
    assert!(!rt.stability().is_forced());
    let e = RtController::new(&m, gains, big(&m), RtOptions::new(0.82, 2));
    assert!(e.is_err(), "{:?}", e.map(|r| r.stability()));
    let mut skip = RtOptions::new(0.82, 2);
    skip.stability = StabilityCheck::Skip;
    let rt = RtController::new(&m, gains, big(&m), skip).unwrap();
    assert_eq!(rt.stability(), Stability::Unchecked);
}

#[test]
fn rtc_bad_options_are_named() {
    let (m, gains) = small();
    let mut o = RtOptions::new(0.82, 0);
    o.threads = 0;
    assert!(
        RtController::new(&m, gains, big(&m), o)
            .unwrap_err()
            .to_string()
            .starts_with("threads")
    );
    let s = uniform(&m, -1.0, 1.0);
    let e = RtController::new(&m, gains, s, RtOptions::new(0.82, 0))
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("tweeter stroke"), "{e}");
    let e = RtController::new(&m, gains, big(&m), RtOptions::new(1.0, 0))
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("beta"), "{e}");
}

#[test]
fn rtc_synthetic_controller_steps_on_several_threads() {
    let shape = Shape {
        slopes: 301,
        tweeter_actuators: 203,
        woofer_actuators: 13,
        woofer_modes: 9,
    };
    let gains = Gains::paper(0.82, 0.99, 0.4);
    let mut one = RtController::synthetic(
        shape,
        gains,
        Strokes::uniform(shape, 1.0, 1.0),
        RtOptions::new(0.82, 0),
        5,
    )
    .unwrap();
    let mut o = RtOptions::new(0.82, 0);
    o.threads = 3;
    let mut three =
        RtController::synthetic(shape, gains, Strokes::uniform(shape, 1.0, 1.0), o, 5).unwrap();
    assert_eq!(three.threads(), 3);
    for k in 0..200 {
        let s: Vec<f32> = (0..301)
            .map(|i| ((i * 7 + k) as f32 * 0.01).cos())
            .collect();
        let a = one.step(&s).unwrap();
        let (a0, a1) = (a.0.to_vec(), a.1.to_vec());
        let b = three.step(&s).unwrap();
        assert_eq!(
            (&a0[..], &a1[..]),
            b,
            "frame {k}: same rows, same arithmetic"
        );
    }
}

mod design_file {
    use super::*;
    use crate::control::stability::LoopParams;
    use crate::io::fits::{Hdu, Key};

    fn params(gains: Gains) -> LoopParams {
        LoopParams {
            gains,
            beta: 0.82,
            delay: 0,
            rate_hz: 1000.0,
        }
    }

    fn stroke_keys() -> [Key; 2] {
        [
            Key::float("STROKE_T", 1.75e-6, "tweeter stroke (m)"),
            Key::float("STROKE_W", 1e-5, "woofer stroke (m)"),
        ]
    }

    /// Writes `m` as a design file (the HDU order of `wtao design`), `c_wt` replaced if given.
    fn write(path: &Path, m: &Matrices, gains: Gains, keys: &[Key], c_wt: Option<&Mat<f64>>) {
        let hdus = [
            Hdu::matrix("H_T", m.h_t.as_ref(), "rad/m"),
            Hdu::matrix("H_W", m.h_w.as_ref(), "rad/m"),
            Hdu::matrix("A_T", m.a_t.as_ref(), "m/m"),
            Hdu::matrix("A_W", m.a_w.as_ref(), "m/m"),
            Hdu::matrix("M_T", m.m_t.as_ref(), ""),
            Hdu::matrix("M_W", m.m_w.as_ref(), ""),
            Hdu::matrix("C_WT", c_wt.unwrap_or(&m.c_wt).as_ref(), ""),
            Hdu::matrix("RECON", m.recon.as_ref(), "m/rad"),
        ];
        crate::io::design_file::write_hdus(path, &params(gains), keys, &hdus).unwrap();
    }

    #[test]
    fn rtc_design_file_gives_the_controller_of_its_matrices() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("design.fits");
        let (m, _) = small();
        let gains = Gains {
            alpha: 0.8,
            gamma_tweeter: 0.99,
            gamma_woofer: 0.995,
            gain_tweeter: 0.4,
            gain_woofer: 0.3,
        };
        write(&path, &m, gains, &stroke_keys(), None);
        let d = RtDesign::read(&path).unwrap();
        assert_eq!((d.gains, d.beta, d.delay), (gains, 0.82, 0));
        assert_eq!(d.rate_hz, Some(1000.0));
        let strokes = uniform(&m, 1.75e-6, 1e-5);
        assert_eq!(d.strokes, Some(strokes.clone()));
        let mut from_file = RtController::from_design_file(&path, None).unwrap();
        assert!(matches!(from_file.stability(), Stability::Stable { .. }));
        let mut direct = RtController::new(&m, gains, strokes, RtOptions::new(0.82, 0)).unwrap();
        assert_eq!(from_file.shape(), direct.shape());
        for k in 0..300 {
            let s: Vec<f32> = (0..40).map(|i| ((i * 3 + k) as f32 * 0.1).sin()).collect();
            let a = from_file.step(&s).unwrap();
            let (a0, a1) = (a.0.to_vec(), a.1.to_vec());
            assert_eq!((&a0[..], &a1[..]), direct.step(&s).unwrap(), "frame {k}");
        }
        // Strokes given by the caller win over the header's.
        let big_strokes = RtController::from_design_file(&path, Some(big(&m))).unwrap();
        assert_eq!(big_strokes.strokes(), &big(&m));
    }

    #[test]
    fn rtc_design_file_per_mode_gains_run_in_the_controller() {
        let dir = tempfile::tempdir().unwrap();
        let (path, tuned) = (
            dir.path().join("design.fits"),
            dir.path().join("tuned.fits"),
        );
        let (m, _) = small();
        let gains = Gains::paper(0.8, 0.99, 0.4);
        write(&path, &m, gains, &stroke_keys(), None);
        let d = m.dims().unwrap();
        let modal = ModalGains {
            tweeter: (0..d.tweeter_modes)
                .map(|i| 0.1 + 0.05 * (i % 7) as f64)
                .collect(),
            woofer: (0..d.woofer_modes).map(|j| 0.3 - 0.02 * j as f64).collect(),
        };
        let retune = crate::io::design_file::Retune {
            gains,
            identified_beta: 0.82,
            identified_delay: 1.0,
            gain_before: 0.4,
            modal_gains: Some(&modal),
        };
        crate::io::design_file::write_retuned(&path, &tuned, &retune).unwrap();
        let read = RtDesign::read(&tuned).unwrap();
        assert_eq!(read.modal_gains.as_ref(), Some(&modal));
        let strokes = uniform(&m, 1.75e-6, 1e-5);
        let options = RtOptions::new(0.82, 0);
        let mut from_file = RtController::from_design_file(&tuned, None).unwrap();
        let mut direct =
            RtController::with_modal_gains(&m, gains, Some(&modal), strokes.clone(), options)
                .unwrap();
        let mut scalar = RtController::new(&m, gains, strokes, RtOptions::new(0.82, 0)).unwrap();
        let mut differs = false;
        for k in 0..100 {
            let s: Vec<f32> = (0..40).map(|i| ((i * 3 + k) as f32 * 0.1).sin()).collect();
            let a = from_file.step(&s).unwrap();
            let (a0, a1) = (a.0.to_vec(), a.1.to_vec());
            assert_eq!((&a0[..], &a1[..]), direct.step(&s).unwrap(), "frame {k}");
            differs |= scalar.step(&s).unwrap().0 != &a0[..];
        }
        assert!(differs, "the per-mode law is not the scalar one");
    }

    #[test]
    fn rtc_design_file_missing_or_truncated_is_refused_naming_the_hdu() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("none.fits");
        let e = RtDesign::read(&missing).unwrap_err();
        // A missing input is the input's fault (exit 2), named.
        assert!(matches!(e, Error::Fits { .. }), "{e}");
        assert!(e.to_string().contains("none.fits"), "{e}");

        let path = dir.path().join("design.fits");
        let (m, gains) = small();
        write(&path, &m, gains, &stroke_keys(), None);
        let bytes = std::fs::read(&path).unwrap();
        // RECON (12 × 40 f64, 3840 bytes) is the last HDU: cut 1000 bytes into its data.
        let at = bytes
            .windows(16)
            .position(|w| w == b"EXTNAME = 'RECON")
            .unwrap();
        let header = at / 2880 * 2880;
        let cut = dir.path().join("cut.fits");
        std::fs::write(&cut, &bytes[..header + 2880 + 1000]).unwrap();
        let e = RtDesign::read(&cut).unwrap_err().to_string();
        assert!(
            e.contains("cut.fits")
                && e.contains("truncated")
                && e.contains("HDU RECON (12 × 40)")
                && e.contains("3840 data bytes, the file holds 1000"),
            "{e}"
        );
        // Cut between two HDUs: the primary header's extension count gives it away.
        std::fs::write(&cut, &bytes[..header]).unwrap();
        let e = RtDesign::read(&cut).unwrap_err().to_string();
        assert!(e.contains("promises 8 extensions, the file holds 7"), "{e}");
        // Not even one FITS block.
        std::fs::write(&cut, &bytes[..100]).unwrap();
        let e = RtDesign::read(&cut).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }

    #[test]
    fn rtc_design_file_with_inconsistent_shapes_is_refused_naming_both_hdus() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("design.fits");
        let (m, gains) = small();
        // C_WT must be n_w × n_t = 3 × 12; give it 4 rows.
        let bad = Mat::from_fn(4, 12, |i, j| (i + j) as f64);
        write(&path, &m, gains, &stroke_keys(), Some(&bad));
        let e = RtDesign::read(&path).unwrap_err().to_string();
        assert!(
            e.contains("HDU C_WT") && e.contains("4 × 12") && e.contains("n_w = 3"),
            "{e}"
        );
        assert!(RtController::from_design_file(&path, None).is_err());
    }

    #[test]
    fn rtc_design_file_missing_hdu_or_key_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("design.fits");
        let (m, gains) = small();
        write(&path, &m, gains, &[], None);
        // No strokes in the header and none given.
        let e = RtController::from_design_file(&path, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("STROKE_T") && e.contains("PRIMARY"), "{e}");
        assert!(RtController::from_design_file(&path, Some(big(&m))).is_ok());
        // A gain out of range in the header.
        let mut p = params(gains);
        p.gains.gain_tweeter = 7.0;
        crate::io::design_file::write_hdus(
            &path,
            &p,
            &[],
            &[Hdu::matrix("RECON", m.recon.as_ref(), "")],
        )
        .unwrap();
        let e = RtDesign::read(&path).unwrap_err().to_string();
        assert!(e.contains("RECON") || e.contains("A_T"), "{e}");
        assert!(e.contains("no such HDU"), "{e}");
        write(
            &path,
            &m,
            Gains {
                gain_tweeter: 7.0,
                ..gains
            },
            &[],
            None,
        );
        let e = RtDesign::read(&path).unwrap_err().to_string();
        assert!(e.contains("PRIMARY") && e.contains("gain = 7"), "{e}");
    }
}
