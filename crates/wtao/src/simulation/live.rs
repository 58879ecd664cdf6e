//! The bench in software (`wtao simulate --live`): the simulation's atmosphere, mirrors and
//! sensor, closed by a controller in another process through ImageStreamIO streams.
//!
//! Each frame k the simulation senses its residual (mirror surfaces from what it last read on
//! the two mirror streams), writes the slopes to the WFS stream (float32, x then y), and reads
//! the commands the controller wrote back (float32 maps over each mirror's actuator lattice, µm
//! of surface), which the simulated mirrors apply from frame k+1: the in-process loop's timing
//! exactly. Two clocks:
//!
//! - [`Clock::Lockstep`]: frame k+1 is sensed only after both mirror streams have advanced past
//!   frame k (the controller answered it), so a run reproduces the in-process `wtao simulate`
//!   frame for frame, whatever the speed of either side. Until the controller answers for the
//!   first time the first frame is published again every [`FIRST_FRAME_RETRY`] (the controller
//!   only takes frames published after it attached).
//! - [`Clock::Rate`]: frame k is published at t₀ + k/rate (a frame the simulation makes late is
//!   published at once and counted in [`LiveBench::late`]), and the commands are read as soon
//!   as both mirrors have answered, or half a period after the frame, whichever is first:
//!   whatever the controller had written by then. Frames it misses show as cnt0 gaps on its
//!   side.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use super::{Corrector, Sensed};
use crate::design::Design;
use crate::io::stream::{Datatype, Stream, stream_path};
use crate::live::UM_PER_M;
use crate::live::camera::spin_until;
use crate::live::pixels::Camera;
use crate::optics::mirror::ActuatorGrid;
use crate::{Error, Result};

/// How often the first frame is published again in lockstep until the controller answers.
pub const FIRST_FRAME_RETRY: Duration = Duration::from_millis(200);

/// The bench's frame clock; see the [module documentation](self).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Clock {
    /// Each frame after the controller answered the last.
    Lockstep,
    /// Free-running at this many frames per second.
    Rate(f64),
}

/// A mirror's command stream as the bench reads it.
struct Input {
    stream: Stream,
    grid: ActuatorGrid,
    map: Vec<f32>,
}

impl Input {
    fn read(&mut self, commands: &mut [f32]) -> Result<()> {
        let start = Instant::now();
        while start.elapsed() < Duration::from_millis(100) {
            if self.stream.read(&mut self.map)?.is_some() {
                for (&k, &v) in self.grid.sites.iter().zip(&self.map) {
                    if k >= 0 {
                        commands[k as usize] = v / UM_PER_M;
                    }
                }
                return Ok(());
            }
            std::hint::spin_loop();
        }
        Err(Error::Thread(format!(
            "stream {}: every copy for 100 ms was torn by its writer",
            self.stream.name()
        )))
    }
}

/// The streams of a software bench, closing a [`super::Simulation`] through a controller in
/// another process; see the [module documentation](self).
pub struct LiveBench<'s> {
    wfs: Stream,
    /// The camera layout, when the WFS stream carries pixels.
    camera: Option<Camera>,
    mirrors: [Input; 2],
    clock: Clock,
    timeout: Duration,
    stop: &'s AtomicBool,
    start: Option<Instant>,
    answered: bool,
    late: u64,
}

impl<'s> LiveBench<'s> {
    /// Creates the WFS stream `wfs` in `dir` (float32: slopes × 1, or with `pixels` the camera
    /// frame of the design's lenslet array, [`Camera`], in photo-electrons; the simulation must
    /// then run the diffractive sensor), waits for the controller's
    /// mirror streams `tweeter` and `woofer` (float32 maps over the design's actuator lattices)
    /// and checks their shapes. `timeout`: how long to wait for the controller, at start and
    /// for each frame in lockstep.
    pub fn open(
        dir: &Path,
        [wfs, tweeter, woofer]: [&str; 3],
        design: &Design,
        pixels: bool,
        clock: Clock,
        timeout: Duration,
        stop: &'s AtomicBool,
    ) -> Result<LiveBench<'s>> {
        if let Clock::Rate(hz) = clock
            && !(hz.is_finite() && hz > 0.0 && hz <= 1e5)
        {
            return Err(Error::invalid("--rate", hz, "must be in (0, 100000] Hz"));
        }
        let camera = pixels.then(|| Camera::of(design)).transpose()?;
        let size = match &camera {
            Some(c) => [c.width(), c.width()],
            None => [design.matrices.recon.ncols(), 1],
        };
        let wfs = Stream::open_or_create(dir, wfs, &size, Datatype::F32)?;
        let open = |name: &str, grid: ActuatorGrid| -> Result<Input> {
            let deadline = Instant::now() + timeout;
            while !stream_path(dir, name).exists() {
                if stop.load(Ordering::Relaxed) || Instant::now() > deadline {
                    return Err(Error::invalid(
                        "mirror stream",
                        name,
                        format!(
                            "did not appear in {} within {:.1} s: start `wtao run` with these \
                             stream names",
                            dir.display(),
                            timeout.as_secs_f64()
                        ),
                    ));
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let mut stream = Stream::open(dir, name)?;
            let n = grid.side;
            if stream.size() != [n, n] || stream.datatype() != Datatype::F32 {
                return Err(Error::invalid(
                    format!("stream {name}"),
                    format!("{} {:?}", stream.datatype(), stream.size()),
                    format!("must be float32 [{n}, {n}]: the design's actuator lattice"),
                ));
            }
            stream.claim_semaphore(crate::live::PREFERRED_SEMAPHORE + 1)?;
            Ok(Input {
                stream,
                map: vec![0.0; n * n],
                grid,
            })
        };
        let mirrors = [
            open(tweeter, ActuatorGrid::of(&design.tweeter))?,
            open(woofer, ActuatorGrid::of(&design.woofer))?,
        ];
        Ok(LiveBench {
            wfs,
            camera,
            mirrors,
            clock,
            timeout,
            stop,
            start: None,
            answered: false,
            late: 0,
        })
    }

    /// Frames published late in [`Clock::Rate`] (the simulation was slower than the rate).
    pub fn late(&self) -> u64 {
        self.late
    }

    /// Writes frame `sensed` to the WFS stream: its slopes, or its spots placed on the camera.
    fn publish(&mut self, sensed: &Sensed<'_>) -> Result<()> {
        match (&mut self.camera, sensed.spots) {
            (None, _) => self.wfs.write(sensed.slopes)?,
            (Some(camera), Some(spots)) => self.wfs.write(camera.place(spots))?,
            (Some(_), None) => {
                return Err(Error::invalid(
                    "--live with a camera stream",
                    "the geometric sensor",
                    "needs the diffractive sensor (--magnitude) to make camera frames",
                ));
            }
        };
        Ok(())
    }

    /// Waits until both mirror streams are past `before`; re-publishes the frame while the
    /// controller has never answered.
    fn await_answer(&mut self, before: [u64; 2], sensed: &Sensed<'_>) -> Result<()> {
        let start = Instant::now();
        let mut published = start;
        for (m, b) in [0, 1].into_iter().zip(before) {
            while self.mirrors[m].stream.cnt0() <= b {
                if self.stop.load(Ordering::Relaxed) {
                    return Ok(());
                }
                self.mirrors[m].stream.wait(Duration::from_millis(20))?;
                if !self.answered && published.elapsed() >= FIRST_FRAME_RETRY {
                    self.publish(sensed)?;
                    published = Instant::now();
                }
                if start.elapsed() > self.timeout {
                    return Err(Error::invalid(
                        "controller",
                        format!(
                            "no answer to frame {} on stream {}",
                            sensed.frame,
                            self.mirrors[m].stream.name()
                        ),
                        format!(
                            "must write both mirror streams within --timeout-ms ({} ms) of each \
                             frame in lockstep",
                            self.timeout.as_millis()
                        ),
                    ));
                }
            }
        }
        self.answered = true;
        Ok(())
    }
}

impl Corrector for LiveBench<'_> {
    fn correct(
        &mut self,
        sensed: Sensed<'_>,
        tweeter: &mut [f32],
        woofer: &mut [f32],
    ) -> Result<()> {
        match self.clock {
            Clock::Lockstep => {
                let before = [self.mirrors[0].stream.cnt0(), self.mirrors[1].stream.cnt0()];
                self.publish(&sensed)?;
                self.await_answer(before, &sensed)?;
            }
            Clock::Rate(hz) => {
                let start = *self.start.get_or_insert_with(Instant::now);
                let period = Duration::from_secs_f64(1.0 / hz);
                let tick = start + period.mul_f64(sensed.frame as f64);
                if Instant::now() > tick + period / 2 {
                    self.late += 1;
                }
                spin_until(tick);
                let before = [self.mirrors[0].stream.cnt0(), self.mirrors[1].stream.cnt0()];
                self.publish(&sensed)?;
                // The commands as they stand when both mirrors answered, or half a period on.
                let deadline = (tick + period / 2).max(Instant::now());
                for (m, b) in self.mirrors.iter().zip(before) {
                    let left = deadline.saturating_duration_since(Instant::now());
                    m.stream.wait_spin(b, left);
                }
            }
        }
        let [t, w] = &mut self.mirrors;
        t.read(tweeter)?;
        w.read(woofer)
    }
}
