//! Everything that runs every frame must not touch the allocator: the f64 control step and the
//! plant, the atmosphere's `phase_at` (new screen columns included), and the real-time step
//! (single- and multi-threaded, f32 and bf16, accepted and rejected frames) with its telemetry
//! record. The counter sees every thread, so the checks run one after another in one test.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use faer::Mat;
use wtao::atmosphere::{Atmosphere, Layer, VonKarman};
use wtao::control::law::{Controller, Gains, Matrices};
use wtao::control::plant::Plant;
use wtao::io::telemetry::{Record, RecordLayout, Telemetry, TelemetrySink};
use wtao::optics::pupil::Pupil;
use wtao::rtc::kernel::Precision;
use wtao::rtc::{RtController, RtOptions, Shape, Strokes};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is passed on unchanged to the system allocator, which upholds
// GlobalAlloc's contract; the counter has no effect on the memory.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: the caller's layout, as GlobalAlloc::alloc requires of it.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from System.alloc with this layout (alloc above).
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn per_frame_paths_do_not_allocate() {
    step_and_advance_do_not_allocate();
    phase_at_does_not_allocate();
    rtc_step_and_telemetry_record_do_not_allocate();
}

fn step_and_advance_do_not_allocate() {
    let (ns, nt, nw, nat, naw) = (288, 144, 52, 1024, 52);
    let m = |r, c, s: f64| Mat::from_fn(r, c, |i, j| ((i * 31 + j * 17) as f64 * s).sin() * 1e-2);
    let matrices = Matrices {
        a_t: m(nat, nt, 0.1),
        a_w: m(naw, nw, 0.2),
        h_t: m(ns, nt, 0.3),
        h_w: m(ns, nw, 0.4),
        recon: m(nt, ns, 0.5),
        m_t: Mat::identity(nt, nt),
        m_w: Mat::identity(nw, nw),
        c_wt: m(nw, nt, 0.6),
    };
    let mut controller = Controller::new(&matrices, Gains::paper(0.82, 0.99, 0.4)).unwrap();
    let mut plant = Plant::new(nat, naw, 0.82, 2).unwrap();
    let slopes: Vec<f64> = (0..ns).map(|i| (i as f64).cos()).collect();
    let mut t = vec![0.0; nat];
    let mut w = vec![0.0; naw];
    // Warm up once (faer may size internal scratch lazily), then count.
    controller.step(&slopes).unwrap();
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for _ in 0..100 {
        let out = controller.step(&slopes).unwrap();
        t.copy_from_slice(out.tweeter);
        w.copy_from_slice(out.woofer);
        plant.advance(&t, &w);
    }
    let after = ALLOCATIONS.load(Ordering::SeqCst);
    assert_eq!(after - before, 0, "allocations in 100 frames");
}

fn phase_at_does_not_allocate() {
    let pupil = Pupil::new(32, 3.0, 0.8 / 3.0, None).unwrap();
    let turbulence = VonKarman::new(0.12, 30.0).unwrap();
    let layers = [
        Layer {
            fraction: 0.7,
            speed: 10.0,
            direction: 0.4,
        },
        Layer {
            fraction: 0.3,
            speed: 25.0,
            direction: -2.0,
        },
    ];
    let mut atmosphere = Atmosphere::new(turbulence, &layers, &pupil, 9).unwrap();
    let mut out = vec![0.0; pupil.n_valid()];
    let newest = atmosphere.screen(1).unwrap().newest();
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for k in 0..500 {
        atmosphere
            .phase_at(k as f64 * 1e-3, &pupil, &mut out)
            .unwrap();
    }
    let after = ALLOCATIONS.load(Ordering::SeqCst);
    assert_eq!(after - before, 0, "allocations in 500 frames");
    // The frames did draw new columns (25 m/s for 0.5 s over 3/32 m pixels: about 130).
    assert!(atmosphere.screen(1).unwrap().newest() > newest + 100);
}

struct Discard;
impl TelemetrySink for Discard {
    fn begin(&mut self, _: &RecordLayout) -> wtao::Result<()> {
        Ok(())
    }
    fn write(&mut self, _: &Record<'_>) -> wtao::Result<()> {
        Ok(())
    }
    fn finish(&mut self, _: u64) -> wtao::Result<()> {
        Ok(())
    }
}

fn rtc_step_and_telemetry_record_do_not_allocate() {
    let shape = Shape {
        slopes: 288,
        tweeter_actuators: 300,
        woofer_actuators: 52,
        woofer_modes: 52,
    };
    let strokes = Strokes::uniform(shape, 1e-3, 1e-3);
    let gains = Gains::paper(0.82, 0.99, 0.4);
    let slopes: Vec<f32> = (0..shape.slopes).map(|i| (i as f32).cos()).collect();
    let mut bad = slopes.clone();
    bad[100] = f32::NAN;
    for (threads, precision) in [
        (1, Precision::F32),
        (2, Precision::F32),
        (1, Precision::Bf16),
        (2, Precision::I16),
    ] {
        let mut o = RtOptions::new(0.82, 0);
        o.threads = threads;
        o.precision = precision;
        let mut rt = RtController::synthetic(shape, gains, strokes.clone(), o, 3).unwrap();
        let layout = RecordLayout {
            slopes: shape.slopes,
            tweeter: shape.tweeter_actuators,
            woofer: shape.woofer_actuators,
        };
        let mut tel = Telemetry::start(layout, 256, Box::new(Discard)).unwrap();
        // Warm up: one frame through the workers and the writer, so that their threads' own
        // start-up (which allocates, asynchronously) is over before counting.
        rt.step(&slopes).unwrap();
        tel.record(u64::MAX, 0, 0, &slopes, rt.tweeter(), rt.woofer())
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(50));
        let before = ALLOCATIONS.load(Ordering::SeqCst);
        for k in 0..1000u64 {
            let s = if k % 10 == 3 { &bad } else { &slopes };
            rt.step(s).unwrap();
            tel.record(k, 0, 0, s, rt.tweeter(), rt.woofer()).unwrap();
        }
        let after = ALLOCATIONS.load(Ordering::SeqCst);
        assert_eq!(
            after - before,
            0,
            "{threads} threads, {precision:?}: allocations in 1000 frames"
        );
        assert_eq!(rt.counters().rejected, 100);
        tel.finish().unwrap();
    }
}
