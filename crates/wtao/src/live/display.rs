//! `wtao display`: what the operator's page shows, computed from a running loop's streams or from
//! a telemetry file, and the loop's design file. The HTTP server and the page are the CLI's; this
//! module is the data side.
//!
//! **Per frame** ([`Trace::push`], one [`Frame`]): the slope RMS; each mirror's peak stroke use
//! max_i |a_i| / s_i and its clipped actuators (|a_i| at its stroke s_i, to the f32 rounding of
//! the controller's clip), as `wtao simulate` counts them; the shared modes on each mirror,
//! c_w = A_w† a_w on the woofer and c_t∈w = M_w C_wt A_t† a_t on the tweeter (eqs. M, C), as
//! `wtao simulate` projects them for `shared_psd.png`.
//!
//! **Per update** ([`Trace::update`]): one frame's slopes as vectors over the valid
//! subapertures, both mirrors' commands as maps over their actuator lattices (`ACTMAP_T`,
//! `ACTMAP_W`, µm of surface) with the clipped sites listed, the time series of the last
//! [`SERIES_FRAMES`] frames binned to at most [`SERIES_POINTS`] points (the worst of each bin
//! for peaks and clips, the mean for RMS values), and the shared modes' temporal PSDs over the
//! last [`PSD_FRAMES`] frames on each mirror (the simulation's Welch estimate, summed over the
//! modes) with the design's crossover frequency.
//!
//! **Sources.** [`Replay`] holds a telemetry file (`wtao simulate`'s `telemetry.fits`, `wtao run
//! --telemetry`) and, where `frames.csv` lies beside it, each frame's residual RMS. [`LiveStreams`]
//! reads the three streams of a running loop: it never writes their data or counters;
//! [`LiveStreams::poll`] returns at once, with a new frame if the woofer's stream (the loop's
//! second write of a frame) has one, and [`LiveStreams::wait`] sleeps until the loop posts the
//! woofer stream's last free semaphore, which the display claims as any ImageStreamIO reader does
//! (its semReadPID set; polling every 0.2 ms if none is free). A torn copy is skipped, not
//! retried.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use faer::Mat;

use crate::control::response::design_crossover_hz;
use crate::control::stability::LoopParams;
use crate::io::stream::Stream;
use crate::io::telemetry::FLAG_REJECTED;
use crate::live::pixels::Camera;
use crate::live::{GainsView, UM_PER_M};
use crate::math::mat_vec;
use crate::optics::mirror::ActuatorGrid;
use crate::rtc::{RtDesign, Strokes};
use crate::simulation::stroke_use;
use crate::spectrum::{welch_frequencies, welch_sum};
use crate::{Error, Result};

/// Frames the shared-mode PSDs are estimated over (about 2 s at 1 kHz: 256-frame segments).
pub const PSD_FRAMES: usize = 2048;
/// Frames the time series cover.
pub const SERIES_FRAMES: usize = 5000;
/// Points per time series at most (frames are binned above it).
pub const SERIES_POINTS: usize = 500;
/// Frames a live trace keeps (its samples and shared modes; the vectors of the last frame only).
pub const LIVE_FRAMES: usize = 8192;
/// Fewest frames a PSD is estimated from.
const PSD_MIN_FRAMES: usize = 64;
/// Loop time, s, a live trace's PSDs are kept before they are estimated again (replay estimates
/// them at the frame asked for): a 2048-frame Welch estimate 20 times a second was a third of the
/// display's CPU.
pub const PSD_EVERY_S: f64 = 0.25;
/// A command within this fraction of its stroke is clipped: the controller clips to the f32
/// stroke, so a clipped command differs from the f64 stroke by its rounding only.
const CLIP_TOLERANCE: f64 = 1e-6;

/// A mirror's lattice and stroke, as the page draws it.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct MirrorGeometry {
    /// Sites per side.
    pub side: usize,
    /// Per site (row-major, y outer): the actuator there, or −1.
    pub sites: Vec<i32>,
    /// Actuators.
    pub actuators: usize,
    /// The largest actuator stroke, µm of surface (±).
    pub stroke_um: f64,
}

/// What the page needs to draw before any frame: the design's geometry and loop parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Geometry {
    /// Lenslets across the Shack-Hartmann.
    pub lenslets: usize,
    /// Per valid subaperture, in slope order: its lenslet (row-major, y outer).
    pub valid: Vec<usize>,
    /// Camera pixels across (lenslets × pixels per lenslet).
    pub camera_width: usize,
    /// The tweeter's lattice.
    pub tweeter: MirrorGeometry,
    /// The woofer's lattice.
    pub woofer: MirrorGeometry,
    /// Shared (woofer) modes.
    pub shared_modes: usize,
    /// Frame rate, Hz (the design's `RATE`).
    pub rate_hz: f64,
    /// The design's crossover frequency, Hz (where the woofer's and tweeter's shares of a shared
    /// mode are equal), if it has one.
    pub crossover_hz: Option<f64>,
    /// The design's gains and leaks.
    pub gains: GainsView,
    /// The woofer lag β.
    pub beta: f64,
    /// Extra frames of delay.
    pub delay: usize,
}

/// A design file as the display uses it: its [`Geometry`], strokes and shared-mode projections.
#[derive(Clone, Debug)]
pub struct DisplayDesign {
    geometry: Geometry,
    path: PathBuf,
    grids: [ActuatorGrid; 2],
    strokes: Strokes,
    /// A_w† (woofer modes × woofer actuators).
    woofer_pinv: Mat<f64>,
    /// M_w C_wt A_t† (woofer modes × tweeter actuators).
    tweeter_shared: Mat<f64>,
    camera: Camera,
}

impl DisplayDesign {
    /// Reads a design file written by `wtao design --out`; one without actuator maps, strokes or
    /// the camera's tables is refused, naming what is missing.
    pub fn read(path: &Path) -> Result<DisplayDesign> {
        let d = RtDesign::read(path)?;
        let camera = Camera::from_design_file(path)?;
        let missing = |hdu: &str, what: &str| Error::Fits {
            path: path.to_path_buf(),
            hdu: hdu.into(),
            problem: format!("{what}: write the design again with `wtao design --out`"),
        };
        let [grid_t, grid_w] = d
            .grids
            .clone()
            .ok_or_else(|| missing("ACTMAP_T", "no actuator maps ACTMAP_T/ACTMAP_W"))?;
        let strokes = d
            .strokes
            .clone()
            .ok_or_else(|| missing("PRIMARY", "no header keys STROKE_T and STROKE_W"))?;
        let m = &d.matrices;
        let woofer_pinv = crate::modes::left_inverse(m.a_w.as_ref())?;
        let tweeter_shared = &m.m_w * &m.c_wt * crate::modes::left_inverse(m.a_t.as_ref())?;
        let rate_hz = d.rate_hz.unwrap_or(1000.0);
        let params = LoopParams {
            gains: d.gains,
            beta: d.beta,
            delay: d.delay,
            rate_hz,
        };
        let mirror = |g: &ActuatorGrid, s: &[f64]| MirrorGeometry {
            side: g.side,
            sites: g.sites.clone(),
            actuators: s.len(),
            stroke_um: s.iter().fold(0.0f64, |a, &b| a.max(b)) * f64::from(UM_PER_M),
        };
        let tables = camera.tables();
        let geometry = Geometry {
            lenslets: tables.lenslets,
            valid: tables.valid,
            camera_width: camera.width(),
            tweeter: mirror(&grid_t, &strokes.tweeter),
            woofer: mirror(&grid_w, &strokes.woofer),
            shared_modes: woofer_pinv.nrows(),
            rate_hz,
            crossover_hz: design_crossover_hz(&params),
            gains: GainsView::with_modal(d.gains, d.modal_gains.as_ref()),
            beta: d.beta,
            delay: d.delay,
        };
        if 2 * geometry.valid.len() != m.recon.ncols() {
            return Err(Error::shape(
                "the design's valid subapertures (WFS_SUBAPS) against its slopes (RECON)",
                m.recon.ncols(),
                2 * geometry.valid.len(),
            ));
        }
        Ok(DisplayDesign {
            geometry,
            path: path.to_path_buf(),
            grids: [grid_t, grid_w],
            strokes,
            woofer_pinv,
            tweeter_shared,
            camera,
        })
    }

    /// The geometry the page draws.
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// Slopes per frame.
    pub fn slopes(&self) -> usize {
        2 * self.geometry.valid.len()
    }

    /// The design's camera (`--input pixels`: its frames become slopes through it).
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Stroke use and clipped actuators of one mirror's commands (surface m).
    fn stroke(&self, commands: &[f32], mirror: usize) -> (f64, u32, Vec<usize>) {
        let strokes = if mirror == 0 {
            &self.strokes.tweeter
        } else {
            &self.strokes.woofer
        };
        let wide: Vec<f64> = commands.iter().map(|&c| f64::from(c)).collect();
        let (peak, _) = stroke_use(&wide, strokes);
        let clipped: Vec<usize> = wide
            .iter()
            .zip(strokes)
            .enumerate()
            .filter(|(_, (c, s))| c.abs() >= **s * (1.0 - CLIP_TOLERANCE))
            .map(|(k, _)| k)
            .collect();
        (peak, clipped.len() as u32, clipped)
    }
}

/// One frame as a source gives it.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// The frame counter (telemetry's FRAME; live: the woofer stream's cnt0).
    pub frame: u64,
    /// Its time, seconds (replay: frame / rate; live: the woofer stream's write time).
    pub time_s: f64,
    /// Slopes, rad, in the design's order.
    pub slopes: Vec<f32>,
    /// Tweeter commands, surface m, actuator order.
    pub tweeter: Vec<f32>,
    /// Woofer commands, surface m.
    pub woofer: Vec<f32>,
    /// The controller rejected the frame (commands held); live streams do not say (false).
    pub rejected: bool,
    /// Residual RMS, nm, where known (a simulation's frames.csv); NaN elsewhere.
    pub residual_rms_nm: f64,
    /// The loop's latency for this frame, µs, where known (`wtao run --telemetry`); NaN elsewhere.
    pub latency_us: f64,
    /// The camera frame the slopes came from (`--input pixels`), row-major.
    pub camera: Option<Vec<f32>>,
}

/// One frame's figures: a point of each time series.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Sample {
    /// The frame counter.
    pub frame: u64,
    /// Its time, seconds.
    pub time_s: f64,
    /// Slope RMS over all slopes, µrad.
    pub slope_rms_urad: f64,
    /// Residual RMS, nm (NaN, as JSON null, where not known).
    pub residual_rms_nm: f64,
    /// Peak tweeter stroke use, fraction of its stroke.
    pub tweeter_peak: f64,
    /// Peak woofer stroke use.
    pub woofer_peak: f64,
    /// Tweeter actuators clipped.
    pub tweeter_clipped: u32,
    /// Woofer actuators clipped.
    pub woofer_clipped: u32,
    /// The controller rejected the frame.
    pub rejected: bool,
    /// Frames missing just before this one (frame-counter gap: dropped telemetry records, or
    /// loop frames the display did not see).
    pub gap: u64,
    /// Latency, µs (NaN where not known).
    pub latency_us: f64,
}

/// A mirror's commands as the page draws them.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct MirrorFrame {
    /// Per lattice site (row-major), µm of surface; 0 where no actuator.
    pub map_um: Vec<f32>,
    /// Lattice sites of the clipped actuators.
    pub saturated: Vec<usize>,
}

/// The time series, oldest first; one point per bin of frames.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Series {
    /// Time of each bin's last frame, seconds before the update's frame (≤ 0).
    pub time_s: Vec<f64>,
    /// Each bin's last frame.
    pub frame: Vec<u64>,
    /// Residual RMS, nm (bin mean; null where not known).
    pub residual_rms_nm: Vec<f64>,
    /// Slope RMS, µrad (bin mean).
    pub slope_rms_urad: Vec<f64>,
    /// Peak tweeter stroke, % (bin max).
    pub tweeter_peak_pct: Vec<f64>,
    /// Peak woofer stroke, % (bin max).
    pub woofer_peak_pct: Vec<f64>,
    /// Tweeter actuators clipped (bin max).
    pub tweeter_clipped: Vec<u32>,
    /// Woofer actuators clipped (bin max).
    pub woofer_clipped: Vec<u32>,
    /// Rejected frames since the start of the trace (cumulative).
    pub rejected: Vec<u64>,
    /// Missing frames since the start of the trace (cumulative).
    pub missing: Vec<u64>,
    /// Latency, µs (bin max; null where not known).
    pub latency_us: Vec<f64>,
}

/// The shared modes' temporal PSDs on each mirror, summed over the modes.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SharedPsd {
    /// Frames estimated from.
    pub frames: usize,
    /// The loop's frame counter at the last of them.
    pub end_frame: u64,
    /// The loop's time at the last of them, s.
    #[serde(skip)]
    end_time_s: f64,
    /// Frequencies, Hz.
    pub frequency_hz: Vec<f64>,
    /// Woofer, nm²/Hz.
    pub woofer_nm2_hz: Vec<f64>,
    /// Tweeter (its part in the woofer's modes), nm²/Hz.
    pub tweeter_nm2_hz: Vec<f64>,
    /// The woofer's share of the shared modes' variance over these frames.
    pub woofer_share: f64,
}

/// A camera frame scaled to 0–255 for drawing.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CameraImage {
    /// Pixels across.
    pub width: usize,
    /// The frame's largest value (what 255 is).
    pub max: f32,
    /// Row-major pixels, 0 … 255 (negative values at 0).
    pub pixels: Vec<u8>,
}

/// Counts over the whole trace up to the update's frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Totals {
    /// Frames in the trace up to here.
    pub frames: usize,
    /// Rejected frames.
    pub rejected: u64,
    /// Missing frames (counter gaps).
    pub missing: u64,
    /// Tweeter actuator-frames clipped.
    pub tweeter_clipped: u64,
    /// Woofer actuator-frames clipped.
    pub woofer_clipped: u64,
    /// Frame rate over the series' frames, Hz (from their times), if two or more.
    pub rate_hz: Option<f64>,
}

/// What the page shows at one frame.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Update {
    /// The frame's position in the trace (replay: its row in the file).
    pub index: usize,
    /// Frames in the trace.
    pub length: usize,
    /// The frame's figures.
    pub sample: Sample,
    /// x slopes, µrad, per valid subaperture.
    pub slopes_x_urad: Vec<f32>,
    /// y slopes, µrad.
    pub slopes_y_urad: Vec<f32>,
    /// The tweeter's commands.
    pub tweeter: MirrorFrame,
    /// The woofer's commands.
    pub woofer: MirrorFrame,
    /// The time series up to the frame.
    pub series: Series,
    /// The shared-mode PSDs up to the frame (none with fewer than 64 frames).
    pub psd: Option<SharedPsd>,
    /// The camera image, when the slopes came from one.
    pub camera: Option<CameraImage>,
    /// Counts up to the frame.
    pub totals: Totals,
}

/// The frames seen so far, as figures and shared-mode coefficients; see the
/// [module documentation](self).
#[derive(Debug)]
pub struct Trace {
    design: Arc<DisplayDesign>,
    samples: Vec<Sample>,
    /// Shared-mode coefficients per frame (modes each), woofer then tweeter, m.
    shared_w: Vec<f64>,
    shared_t: Vec<f64>,
    /// Frames kept (live); older ones are let go in halves.
    keep: Option<usize>,
    /// Counts of the frames let go.
    dropped: Totals,
    last_frame: Option<u64>,
    scratch: (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>),
    /// A live trace's last PSDs (see [`PSD_EVERY_S`]).
    psd_cache: std::sync::Mutex<Option<SharedPsd>>,
}

impl Trace {
    /// An empty trace; `keep`: at most that many frames (live), `None`: all (replay).
    pub fn new(design: Arc<DisplayDesign>, keep: Option<usize>) -> Trace {
        let n = design.geometry.shared_modes;
        let (at, aw) = (
            design.geometry.tweeter.actuators,
            design.geometry.woofer.actuators,
        );
        Trace {
            design,
            samples: Vec::new(),
            shared_w: Vec::new(),
            shared_t: Vec::new(),
            keep,
            dropped: Totals::default(),
            last_frame: None,
            scratch: (vec![0.0; at], vec![0.0; aw], vec![0.0; n], vec![0.0; n]),
            psd_cache: std::sync::Mutex::new(None),
        }
    }

    /// Frames in the trace.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether no frame has been pushed.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The figures of frame `index`.
    pub fn sample(&self, index: usize) -> Option<&Sample> {
        self.samples.get(index)
    }

    /// Adds a frame; a frame whose vectors do not match the design is refused, naming them.
    pub fn push(&mut self, f: &Frame) -> Result<()> {
        let g = &self.design.geometry;
        for (what, want, got) in [
            ("slopes", self.design.slopes(), f.slopes.len()),
            ("tweeter commands", g.tweeter.actuators, f.tweeter.len()),
            ("woofer commands", g.woofer.actuators, f.woofer.len()),
        ] {
            if want != got {
                return Err(Error::shape(
                    format!("{what} of frame {} against the design", f.frame),
                    want,
                    got,
                ));
            }
        }
        let (tweeter_peak, tweeter_clipped, _) = self.design.stroke(&f.tweeter, 0);
        let (woofer_peak, woofer_clipped, _) = self.design.stroke(&f.woofer, 1);
        let ss: f64 = f.slopes.iter().map(|&s| f64::from(s).powi(2)).sum();
        let gap = match self.last_frame {
            Some(last) if f.frame > last => f.frame - last - 1,
            _ => 0,
        };
        self.last_frame = Some(f.frame);
        self.samples.push(Sample {
            frame: f.frame,
            time_s: f.time_s,
            slope_rms_urad: (ss / f.slopes.len().max(1) as f64).sqrt() * 1e6,
            residual_rms_nm: f.residual_rms_nm,
            tweeter_peak,
            woofer_peak,
            tweeter_clipped,
            woofer_clipped,
            rejected: f.rejected,
            gap,
            latency_us: f.latency_us,
        });
        let (t, w, ct, cw) = &mut self.scratch;
        t.iter_mut()
            .zip(&f.tweeter)
            .for_each(|(d, &s)| *d = f64::from(s));
        w.iter_mut()
            .zip(&f.woofer)
            .for_each(|(d, &s)| *d = f64::from(s));
        mat_vec(cw, self.design.woofer_pinv.as_ref(), w, 1.0, false);
        mat_vec(ct, self.design.tweeter_shared.as_ref(), t, 1.0, false);
        self.shared_w.extend_from_slice(cw);
        self.shared_t.extend_from_slice(ct);
        if let Some(keep) = self.keep
            && self.samples.len() > keep
        {
            let cut = self.samples.len() - keep / 2;
            let totals = totals(&self.samples[..cut], None);
            self.dropped = add(self.dropped, totals);
            self.samples.drain(..cut);
            let n = self.design.geometry.shared_modes;
            self.shared_w.drain(..cut * n);
            self.shared_t.drain(..cut * n);
        }
        Ok(())
    }

    /// What the page shows at frame `index` of the trace, whose vectors are `f`.
    pub fn update(&self, index: usize, f: &Frame) -> Result<Update> {
        let Some(sample) = self.samples.get(index).copied() else {
            return Err(Error::invalid(
                "frame",
                index,
                format!("must be below the trace's {} frames", self.samples.len()),
            ));
        };
        let d = &*self.design;
        let n_valid = d.geometry.valid.len();
        let mirror = |commands: &[f32], k: usize| {
            let grid = &d.grids[k];
            let mut map_um = vec![0.0f32; grid.side * grid.side];
            grid.scatter(commands, UM_PER_M, &mut map_um);
            let (_, _, clipped) = d.stroke(commands, k);
            let mut site_of = vec![0usize; commands.len()];
            for (s, &a) in grid.sites.iter().enumerate() {
                if a >= 0 {
                    site_of[a as usize] = s;
                }
            }
            MirrorFrame {
                map_um,
                saturated: clipped.into_iter().map(|a| site_of[a]).collect(),
            }
        };
        let upto = &self.samples[..=index];
        let window = &upto[upto.len().saturating_sub(SERIES_FRAMES)..];
        let first = upto.len() - window.len();
        let before = add(self.dropped, totals(&upto[..first], None));
        let mut counts = add(self.dropped, totals(upto, None));
        counts.rate_hz = rate(window);
        Ok(Update {
            index,
            length: self.samples.len(),
            sample,
            slopes_x_urad: f.slopes[..n_valid].iter().map(|s| s * 1e6).collect(),
            slopes_y_urad: f.slopes[n_valid..].iter().map(|s| s * 1e6).collect(),
            tweeter: mirror(&f.tweeter, 0),
            woofer: mirror(&f.woofer, 1),
            series: series(window, before, sample.time_s),
            psd: self.psd(index),
            camera: f
                .camera
                .as_ref()
                .map(|c| camera_image(c, d.geometry.camera_width)),
            totals: counts,
        })
    }

    /// The shared-mode PSDs over the [`PSD_FRAMES`] frames up to `index`; a live trace gives its
    /// last ones again while they are less than [`PSD_EVERY_S`] older than the frame.
    fn psd(&self, index: usize) -> Option<SharedPsd> {
        let now = self.samples[index];
        if self.keep.is_none() {
            return self.estimate_psd(index);
        }
        let mut cache = self.psd_cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(c) = cache.as_ref()
            && c.end_frame <= now.frame
            && now.time_s - c.end_time_s < PSD_EVERY_S
        {
            return Some(c.clone());
        }
        *cache = self.estimate_psd(index);
        cache.clone()
    }

    fn estimate_psd(&self, index: usize) -> Option<SharedPsd> {
        let n = self.design.geometry.shared_modes;
        let end = index + 1;
        let start = end.saturating_sub(PSD_FRAMES);
        let frames = end - start;
        if frames < PSD_MIN_FRAMES || n == 0 {
            return None;
        }
        let per_mode = |flat: &[f64]| -> Vec<Vec<f64>> {
            (0..n)
                .map(|j| (start..end).map(|k| flat[k * n + j]).collect())
                .collect()
        };
        let (w, t) = (per_mode(&self.shared_w), per_mode(&self.shared_t));
        let var = |s: &[Vec<f64>]| s.iter().flatten().map(|c| c * c).sum::<f64>();
        let (vw, vt) = (var(&w), var(&t));
        let rate = self.design.geometry.rate_hz;
        let nm2 = |p: Vec<f64>| p.into_iter().map(|v| v * 1e18).collect();
        Some(SharedPsd {
            frames,
            end_frame: self.samples[index].frame,
            end_time_s: self.samples[index].time_s,
            frequency_hz: welch_frequencies(frames, rate),
            woofer_nm2_hz: nm2(welch_sum(&w, rate)),
            tweeter_nm2_hz: nm2(welch_sum(&t, rate)),
            woofer_share: if vw + vt > 0.0 { vw / (vw + vt) } else { 0.0 },
        })
    }
}

fn add(a: Totals, b: Totals) -> Totals {
    Totals {
        frames: a.frames + b.frames,
        rejected: a.rejected + b.rejected,
        missing: a.missing + b.missing,
        tweeter_clipped: a.tweeter_clipped + b.tweeter_clipped,
        woofer_clipped: a.woofer_clipped + b.woofer_clipped,
        rate_hz: b.rate_hz.or(a.rate_hz),
    }
}

fn totals(samples: &[Sample], rate_hz: Option<f64>) -> Totals {
    Totals {
        frames: samples.len(),
        rejected: samples.iter().filter(|s| s.rejected).count() as u64,
        missing: samples.iter().map(|s| s.gap).sum(),
        tweeter_clipped: samples.iter().map(|s| u64::from(s.tweeter_clipped)).sum(),
        woofer_clipped: samples.iter().map(|s| u64::from(s.woofer_clipped)).sum(),
        rate_hz,
    }
}

/// Frames per second over `samples`, from their counters and times.
fn rate(samples: &[Sample]) -> Option<f64> {
    let (a, b) = (samples.first()?, samples.last()?);
    let dt = b.time_s - a.time_s;
    (b.frame > a.frame && dt > 0.0).then(|| (b.frame - a.frame) as f64 / dt)
}

/// The time series of `window` (counts before it in `before`), binned; times relative to `now`.
fn series(window: &[Sample], before: Totals, now: f64) -> Series {
    let bin = window.len().div_ceil(SERIES_POINTS).max(1);
    let mut s = Series::default();
    let (mut rejected, mut missing) = (before.rejected, before.missing);
    for chunk in window.chunks(bin) {
        let last = chunk[chunk.len() - 1];
        let mean =
            |f: &dyn Fn(&Sample) -> f64| chunk.iter().map(f).sum::<f64>() / chunk.len() as f64;
        let max = |f: &dyn Fn(&Sample) -> f64| chunk.iter().map(f).fold(f64::NAN, f64::max);
        rejected += chunk.iter().filter(|x| x.rejected).count() as u64;
        missing += chunk.iter().map(|x| x.gap).sum::<u64>();
        s.time_s.push(last.time_s - now);
        s.frame.push(last.frame);
        s.residual_rms_nm.push(mean(&|x| x.residual_rms_nm));
        s.slope_rms_urad.push(mean(&|x| x.slope_rms_urad));
        s.tweeter_peak_pct.push(100.0 * max(&|x| x.tweeter_peak));
        s.woofer_peak_pct.push(100.0 * max(&|x| x.woofer_peak));
        s.tweeter_clipped
            .push(chunk.iter().map(|x| x.tweeter_clipped).max().unwrap_or(0));
        s.woofer_clipped
            .push(chunk.iter().map(|x| x.woofer_clipped).max().unwrap_or(0));
        s.rejected.push(rejected);
        s.missing.push(missing);
        s.latency_us.push(max(&|x| x.latency_us));
    }
    s
}

fn camera_image(frame: &[f32], width: usize) -> CameraImage {
    let max = frame.iter().fold(0.0f32, |a, &b| a.max(b));
    let scale = if max > 0.0 { 255.0 / max } else { 0.0 };
    CameraImage {
        width,
        max,
        pixels: frame
            .iter()
            .map(|&v| (v.max(0.0) * scale).round().min(255.0) as u8)
            .collect(),
    }
}

/// A telemetry file held in memory, every frame pushed to its [`Trace`].
#[derive(Debug)]
pub struct Replay {
    trace: Trace,
    frames: Vec<Frame>,
    /// Rows the writer dropped (the file's `DROPPED`).
    pub dropped: u64,
    /// Whether each frame's residual RMS came from a `frames.csv` beside the file.
    pub residual_known: bool,
}

impl Replay {
    /// Reads `telemetry` (`wtao::io::telemetry::read_fits`), checked against `design`; the residual
    /// RMS comes from `frames_csv` (`wtao simulate`'s, matched by frame number) when given.
    pub fn read(
        telemetry: &Path,
        design: Arc<DisplayDesign>,
        frames_csv: Option<&Path>,
    ) -> Result<Replay> {
        let residual = match frames_csv {
            Some(p) => {
                let columns = crate::simulation::report::read_frames_csv(p)?;
                let col = |n: &str| {
                    columns
                        .iter()
                        .find(|(c, _)| c == n)
                        .map(|(_, v)| v.clone())
                        .unwrap_or_default()
                };
                let (frame, rms) = (col("frame"), col("residual_rms_nm"));
                Some(
                    frame
                        .into_iter()
                        .map(|f| f as u64)
                        .zip(rms)
                        .collect::<std::collections::HashMap<u64, f64>>(),
                )
            }
            None => None,
        };
        let rate = design.geometry.rate_hz;
        let mut frames = Vec::new();
        let info = crate::io::telemetry::read_fits(telemetry, |r| {
            frames.push(Frame {
                frame: r.frame,
                time_s: r.frame as f64 / rate,
                slopes: r.slopes.to_vec(),
                tweeter: r.tweeter.to_vec(),
                woofer: r.woofer.to_vec(),
                rejected: r.flags & FLAG_REJECTED != 0,
                residual_rms_nm: residual
                    .as_ref()
                    .and_then(|m| m.get(&r.frame).copied())
                    .unwrap_or(f64::NAN),
                // wtao simulate records no latency (0): not known.
                latency_us: if r.latency_ns > 0 {
                    f64::from(r.latency_ns) * 1e-3
                } else {
                    f64::NAN
                },
                camera: None,
            });
        })?;
        let g = &design.geometry;
        let l = info.layout;
        if (l.slopes, l.tweeter, l.woofer)
            != (2 * g.valid.len(), g.tweeter.actuators, g.woofer.actuators)
        {
            return Err(Error::invalid(
                "--telemetry",
                format!(
                    "{} ({} slopes, {} tweeter and {} woofer commands per frame)",
                    telemetry.display(),
                    l.slopes,
                    l.tweeter,
                    l.woofer
                ),
                format!(
                    "must be telemetry of the loop of --design {} ({} slopes, {} and {})",
                    design.path.display(),
                    2 * g.valid.len(),
                    g.tweeter.actuators,
                    g.woofer.actuators
                ),
            ));
        }
        if frames.is_empty() {
            return Err(Error::invalid(
                "--telemetry",
                telemetry.display(),
                "must hold at least one frame",
            ));
        }
        let mut trace = Trace::new(design, None);
        for f in &frames {
            trace.push(f)?;
        }
        Ok(Replay {
            trace,
            dropped: info.dropped,
            residual_known: residual.is_some(),
            frames,
        })
    }

    /// Frames in the file.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether the file has no frame (never: [`Replay::read`] refuses it).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// What the page shows at the file's row `index`.
    pub fn update(&self, index: usize) -> Result<Update> {
        let f = self.frames.get(index).ok_or_else(|| {
            Error::invalid(
                "frame",
                index,
                format!("must be below the file's {} frames", self.frames.len()),
            )
        })?;
        self.trace.update(index, f)
    }

    /// The file's row `index`.
    pub fn frame(&self, index: usize) -> Option<&Frame> {
        self.frames.get(index)
    }
}

/// The three streams of a running loop, read without writing or waiting; see the
/// [module documentation](self).
#[derive(Debug)]
pub struct LiveStreams {
    wfs: Stream,
    tweeter: Stream,
    woofer: Stream,
    grids: [ActuatorGrid; 2],
    camera: Option<Box<Camera>>,
    last: Option<u64>,
    buf_t: Vec<f32>,
    buf_w: Vec<f32>,
    buf_s: Vec<f32>,
    /// Torn copies skipped (the loop was writing).
    pub torn: u64,
    /// The woofer stream's semaphore claimed, if one was free.
    semaphore: Option<usize>,
}

/// How long [`LiveStreams::wait`] sleeps without a semaphore.
const POLL_SLEEP: std::time::Duration = std::time::Duration::from_micros(200);

impl LiveStreams {
    /// Attaches to the streams `wfs`, `tweeter` and `woofer` in `dir` (as `wtao run` names them);
    /// `camera`: the WFS stream carries camera frames (`--input pixels`) that the design's
    /// camera turns into slopes. A stream that is absent or of another shape is refused, naming
    /// its flag.
    pub fn attach(
        dir: &Path,
        [wfs, tweeter, woofer]: [&str; 3],
        design: &DisplayDesign,
        camera: Option<Camera>,
    ) -> Result<LiveStreams> {
        let open = |name: &str, flag: &str| {
            Stream::open(dir, name).map_err(|e| {
                Error::invalid(
                    flag,
                    name,
                    format!(
                        "must be a stream of a running loop in {}: {e}",
                        dir.display()
                    ),
                )
            })
        };
        let (wfs_s, t, w) = (
            open(wfs, "--wfs")?,
            open(tweeter, "--tweeter")?,
            open(woofer, "--woofer")?,
        );
        let g = &design.geometry;
        for (s, flag, side) in [
            (&t, "--tweeter", g.tweeter.side),
            (&w, "--woofer", g.woofer.side),
        ] {
            if s.size() != [side, side] || s.datatype() != crate::io::stream::Datatype::F32 {
                return Err(Error::invalid(
                    flag,
                    format!("{} ({} {:?})", s.name(), s.datatype(), s.size()),
                    format!("must be the float32 {side} x {side} map of the design's lattice"),
                ));
            }
        }
        let want = match &camera {
            Some(c) => c.width() * c.width(),
            None => design.slopes(),
        };
        if wfs_s.len() != want {
            return Err(Error::invalid(
                "--wfs",
                format!("{} ({} {:?})", wfs_s.name(), wfs_s.datatype(), wfs_s.size()),
                match &camera {
                    Some(c) => format!("must be a {0} x {0} camera frame", c.width()),
                    None => format!("must hold the design's {} slopes", design.slopes()),
                },
            ));
        }
        let mut w = w;
        let last = w.semaphores().checked_sub(1);
        let semaphore = last.and_then(|i| w.claim_semaphore(i).ok());
        Ok(LiveStreams {
            semaphore,
            buf_t: vec![0.0; t.len()],
            buf_w: vec![0.0; w.len()],
            buf_s: vec![0.0; design.slopes()],
            last: None,
            wfs: wfs_s,
            tweeter: t,
            woofer: w,
            grids: design.grids.clone(),
            camera: camera.map(Box::new),
            torn: 0,
        })
    }

    /// The woofer stream's frame counter when last read (none before the first frame).
    pub fn last_frame(&self) -> Option<u64> {
        self.last
    }

    /// Waits at most `timeout` for the loop's next write of the woofer stream: on the claimed
    /// semaphore, or 0.2 ms without one.
    pub fn wait(&mut self, timeout: std::time::Duration) -> Result<()> {
        match self.semaphore {
            Some(_) => self.woofer.wait(timeout).map(drop),
            None => {
                std::thread::sleep(POLL_SLEEP.min(timeout));
                Ok(())
            }
        }
    }

    /// The streams' current frame on the first call, then a new frame whenever the loop wrote
    /// one since the last call (the latest; frames in between show as a gap); returns at once.
    pub fn poll(&mut self) -> Result<Option<Frame>> {
        let cnt = self.woofer.cnt0();
        if cnt == 0 || Some(cnt) == self.last {
            return Ok(None);
        }
        let time_s = self.woofer.write_time_ns() as f64 * 1e-9;
        let torn = [
            self.woofer.read(&mut self.buf_w)?,
            self.tweeter.read(&mut self.buf_t)?,
        ]
        .iter()
        .any(Option::is_none);
        let wfs_ok = match &mut self.camera {
            Some(c) => {
                let ok = self.wfs.read_f32(c.frame_mut())?.is_some();
                if ok {
                    c.measure(&mut self.buf_s)?;
                }
                ok
            }
            None => self.wfs.read_f32(&mut self.buf_s)?.is_some(),
        };
        if torn || !wfs_ok {
            self.torn += 1;
            return Ok(None);
        }
        self.last = Some(cnt);
        let gather = |grid: &ActuatorGrid, map: &[f32], n: usize| {
            let mut c = vec![0.0f64; n];
            grid.gather(map, 1.0 / f64::from(UM_PER_M), &mut c);
            c.into_iter().map(|v| v as f32).collect::<Vec<f32>>()
        };
        let n_t = self.grids[0].sites.iter().filter(|&&k| k >= 0).count();
        let n_w = self.grids[1].sites.iter().filter(|&&k| k >= 0).count();
        Ok(Some(Frame {
            frame: cnt,
            time_s,
            slopes: self.buf_s.clone(),
            tweeter: gather(&self.grids[0], &self.buf_t, n_t),
            woofer: gather(&self.grids[1], &self.buf_w, n_w),
            rejected: false,
            residual_rms_nm: f64::NAN,
            latency_us: f64::NAN,
            camera: self.camera.as_mut().map(|c| c.frame_mut().to_vec()),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::stream::Datatype;

    /// The small test system's design file in `dir`, and the design.
    fn small(dir: &Path) -> (Arc<DisplayDesign>, crate::design::Design) {
        let (design, _) = crate::simulation::tests::small(1e-5, 0.99);
        let path = dir.join("design.fits");
        design.write_fits(&path).unwrap();
        (Arc::new(DisplayDesign::read(&path).unwrap()), design)
    }

    fn frame(d: &DisplayDesign, k: u64, tweeter: Vec<f32>, woofer: Vec<f32>) -> Frame {
        Frame {
            frame: k,
            time_s: k as f64 * 1e-3,
            slopes: (0..d.slopes()).map(|i| i as f32 * 1e-7).collect(),
            tweeter,
            woofer,
            rejected: false,
            residual_rms_nm: f64::NAN,
            latency_us: f64::NAN,
            camera: None,
        }
    }

    #[test]
    fn display_design_has_the_lattices_strokes_crossover_and_shared_projections() {
        let dir = tempfile::tempdir().unwrap();
        let (d, design) = small(dir.path());
        let g = d.geometry();
        assert_eq!((g.lenslets, g.tweeter.side, g.woofer.side), (8, 12, 5));
        assert_eq!(2 * g.valid.len(), design.sensor.n_slopes());
        assert_eq!(g.tweeter.stroke_um, 10.0);
        assert_eq!(g.crossover_hz, design_crossover_hz(&design.params));
        assert_eq!(g.shared_modes, design.woofer_modes.a().ncols());
        // A woofer mode pattern on the woofer projects back onto that mode (A_w† A_w = I); its
        // tweeter fit A_t C_wtᵀ-part on the tweeter onto M_w C_wt of it.
        let n = g.shared_modes;
        let mut c = vec![0.0; n];
        c[2] = 1e-7;
        let a_w = design.woofer_modes.a();
        let woofer: Vec<f32> = (0..a_w.nrows())
            .map(|i| (a_w[(i, 2)] * 1e-7) as f32)
            .collect();
        let a_t = design.tweeter_modes.a();
        let tweeter: Vec<f32> = (0..a_t.nrows())
            .map(|i| (a_t[(i, 2)] * 1e-7) as f32)
            .collect();
        let mut t = Trace::new(d.clone(), None);
        t.push(&frame(&d, 0, tweeter, woofer)).unwrap();
        for (j, (&w, &want)) in t.shared_w.iter().zip(&c).enumerate() {
            assert!((w - want).abs() < 1e-12, "woofer mode {j}: {w}");
        }
        let m = &design.matrices;
        let want_t: Vec<f64> = (0..n).map(|i| (&m.m_w * &m.c_wt)[(i, 2)] * 1e-7).collect();
        for (j, (&v, &want)) in t.shared_t.iter().zip(&want_t).enumerate() {
            assert!(
                (v - want).abs() < 1e-12,
                "tweeter's part of woofer mode {j}: {v}"
            );
        }
    }

    #[test]
    fn display_trace_counts_stroke_clips_gaps_and_rejections() {
        let dir = tempfile::tempdir().unwrap();
        let (d, _) = small(dir.path());
        let g = d.geometry().clone();
        let (at, aw) = (g.tweeter.actuators, g.woofer.actuators);
        let mut t = Trace::new(d.clone(), None);
        let mut tweeter = vec![0.0f32; at];
        tweeter[7] = 1e-5; // at its stroke, as the controller clips it (f32)
        tweeter[9] = -0.5e-5;
        let mut f = frame(&d, 10, tweeter.clone(), vec![0.25e-5; aw]);
        t.push(&f).unwrap();
        (f.frame, f.time_s) = (11, 0.011);
        f.rejected = true;
        t.push(&f).unwrap();
        (f.frame, f.time_s) = (14, 0.014); // 12 and 13 missing
        f.rejected = false;
        f.tweeter[7] = 0.999e-5;
        t.push(&f).unwrap();
        let s0 = t.sample(0).unwrap();
        assert!((s0.tweeter_peak - 1.0).abs() < 1e-7, "{}", s0.tweeter_peak);
        assert_eq!(s0.tweeter_clipped, 1);
        assert!((s0.woofer_peak - 0.25).abs() < 1e-6);
        assert_eq!(s0.woofer_clipped, 0);
        let u0 = t
            .update(0, &frame(&d, 10, tweeter, vec![0.25e-5; aw]))
            .unwrap();
        let site = g.tweeter.sites.iter().position(|&a| a == 7).unwrap();
        assert_eq!(u0.tweeter.saturated, vec![site]);
        assert_eq!(u0.tweeter.map_um[site], 10.0);
        let n_valid = g.valid.len();
        assert_eq!(u0.slopes_x_urad.len(), n_valid);
        assert!((u0.slopes_y_urad[0] - n_valid as f32 * 0.1).abs() < 1e-5);
        let u = t.update(2, &f).unwrap();
        assert_eq!(u.sample.gap, 2);
        assert_eq!(u.sample.tweeter_clipped, 0);
        assert_eq!(
            (
                u.totals.frames,
                u.totals.rejected,
                u.totals.missing,
                u.totals.tweeter_clipped
            ),
            (3, 1, 2, 2)
        );
        assert_eq!(u.series.rejected, vec![0, 1, 1]);
        assert_eq!(u.series.missing, vec![0, 0, 2]);
        for (t, want) in u.series.time_s.iter().zip([-0.004, -0.003, 0.0]) {
            assert!((t - want).abs() < 1e-12, "{t}");
        }
        assert!(u.psd.is_none(), "3 frames give no PSD");
        let e = t.update(3, &f).unwrap_err().to_string();
        assert!(e.contains("frame") && e.contains('3'), "{e}");
        // A frame of another system is refused.
        let e = t
            .push(&frame(&d, 15, vec![0.0; at + 1], vec![0.0; aw]))
            .unwrap_err();
        assert!(e.to_string().contains("tweeter commands"), "{e}");
    }

    #[test]
    fn display_series_bin_and_a_live_trace_keeps_its_counts() {
        let dir = tempfile::tempdir().unwrap();
        let (d, _) = small(dir.path());
        let (at, aw) = (
            d.geometry().tweeter.actuators,
            d.geometry().woofer.actuators,
        );
        let mut t = Trace::new(d.clone(), Some(1000));
        let mut last = None;
        for k in 0..2500u64 {
            let mut tweeter = vec![0.0f32; at];
            // Every 7th frame one actuator at 60 % of its stroke, else 10 %.
            tweeter[0] = if k % 7 == 0 { 0.6e-5 } else { 0.1e-5 };
            let mut f = frame(&d, 2 * k, tweeter, vec![0.0; aw]);
            f.rejected = k % 10 == 0;
            t.push(&f).unwrap();
            last = Some(f);
        }
        assert!(t.len() <= 1000 && t.len() >= 500, "{}", t.len());
        let u = t.update(t.len() - 1, last.as_ref().unwrap()).unwrap();
        // All 2500 frames counted, those let go included; every frame after the first is a gap
        // of one.
        assert_eq!(u.totals.frames, 2500);
        assert_eq!(u.totals.rejected, 250);
        assert_eq!(u.totals.missing, 2499);
        assert_eq!(*u.series.rejected.last().unwrap(), 250);
        assert!((u.totals.rate_hz.unwrap() - 1000.0).abs() < 1e-6);
        // Binned to SERIES_POINTS at most, the last point ending at the last frame.
        let bin = t.len().div_ceil(SERIES_POINTS);
        assert_eq!(u.series.frame.len(), t.len().div_ceil(bin));
        assert_eq!(*u.series.frame.last().unwrap(), 2 * 2499);
        // A replay trace of more than SERIES_POINTS frames: binned by 6, the worst kept.
        let mut r = Trace::new(d.clone(), None);
        for k in 0..3000u64 {
            let mut tweeter = vec![0.0f32; at];
            tweeter[0] = if k % 3 == 1 { 0.6e-5 } else { 0.1e-5 };
            r.push(&frame(&d, k, tweeter, vec![0.0; aw])).unwrap();
        }
        let u = r.update(2999, last.as_ref().unwrap()).unwrap();
        assert_eq!(u.series.frame.len(), SERIES_POINTS);
        assert!(
            u.series
                .tweeter_peak_pct
                .iter()
                .all(|&p| (p - 60.0).abs() < 1e-4)
        );
        assert_eq!(u.psd.as_ref().unwrap().frames, PSD_FRAMES);
    }

    #[test]
    fn display_psd_of_a_woofer_mode_at_50_hz_peaks_there() {
        let dir = tempfile::tempdir().unwrap();
        let (d, design) = small(dir.path());
        let a_w = design.woofer_modes.a();
        let at = d.geometry().tweeter.actuators;
        let mut t = Trace::new(d.clone(), None);
        let mut last = None;
        for k in 0..PSD_FRAMES as u64 {
            let x = 1e-7 * (2.0 * std::f64::consts::PI * 50.0 * k as f64 / 1000.0).sin();
            let woofer = (0..a_w.nrows()).map(|i| (a_w[(i, 0)] * x) as f32).collect();
            let f = frame(&d, k, vec![0.0; at], woofer);
            t.push(&f).unwrap();
            last = Some(f);
        }
        let u = t.update(PSD_FRAMES - 1, last.as_ref().unwrap()).unwrap();
        let p = u.psd.unwrap();
        let (k, _) = p
            .woofer_nm2_hz
            .iter()
            .enumerate()
            .fold((0, 0.0), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
        assert!(
            (p.frequency_hz[k] - 50.0).abs() <= 4.0,
            "peak at {} Hz",
            p.frequency_hz[k]
        );
        assert!(p.tweeter_nm2_hz.iter().all(|&v| v == 0.0));
        assert_eq!(p.woofer_share, 1.0);
        // ∫ PSD df is the mode's variance, (100 nm)²/2.
        let df = p.frequency_hz[1] - p.frequency_hz[0];
        let var: f64 = p.woofer_nm2_hz.iter().sum::<f64>() * df;
        assert!((var / 5000.0 - 1.0).abs() < 0.05, "variance {var} nm²");
    }

    #[test]
    fn display_a_live_trace_estimates_its_psd_every_quarter_second() {
        let dir = tempfile::tempdir().unwrap();
        let (d, _) = small(dir.path());
        let (at, aw) = (
            d.geometry().tweeter.actuators,
            d.geometry().woofer.actuators,
        );
        let mut live = Trace::new(d.clone(), Some(LIVE_FRAMES));
        let mut replay = Trace::new(d.clone(), None);
        // Pushes frames up to `upto` and gives both traces' PSDs at the last one.
        let mut upto = |end: u64| {
            for k in live.len() as u64..=end {
                let woofer = (0..aw)
                    .map(|i| ((i as u64 + k) % 5) as f32 * 1e-8)
                    .collect();
                let f = frame(&d, k, vec![1e-9; at], woofer);
                live.push(&f).unwrap();
                replay.push(&f).unwrap();
            }
            let f = frame(&d, end, vec![1e-9; at], vec![0.0; aw]);
            let psd = |t: &Trace| t.update(t.len() - 1, &f).unwrap().psd.unwrap();
            (psd(&live), psd(&replay))
        };
        let (first, _) = upto(99);
        assert_eq!((first.frames, first.end_frame), (100, 99));
        // 0.249 s later the live trace gives the same estimate; replay estimates at the frame.
        let (live_psd, replay_psd) = upto(348);
        assert_eq!(live_psd, first);
        assert_eq!((replay_psd.frames, replay_psd.end_frame), (349, 348));
        let (live_psd, replay_psd) = upto(350);
        assert_eq!(live_psd, replay_psd, "0.251 s on: estimated again");
        assert_eq!(live_psd.end_frame, 350);
    }

    #[test]
    fn display_live_streams_are_read_never_written() {
        let dir = tempfile::tempdir().unwrap();
        let (d, _) = small(dir.path());
        let g = d.geometry().clone();
        let (dt, dw) = (g.tweeter.side, g.woofer.side);
        let mut wfs = Stream::create(dir.path(), "wfs", &[d.slopes(), 1], Datatype::F32).unwrap();
        let mut tw = Stream::create(dir.path(), "dmt", &[dt, dt], Datatype::F32).unwrap();
        let mut wo = Stream::create(dir.path(), "dmw", &[dw, dw], Datatype::F32).unwrap();
        // Wrong shapes are refused, naming the flag.
        let e = LiveStreams::attach(dir.path(), ["wfs", "dmw", "dmw"], &d, None).unwrap_err();
        assert!(e.to_string().contains("--tweeter"), "{e}");
        let e = LiveStreams::attach(dir.path(), ["nope", "dmt", "dmw"], &d, None).unwrap_err();
        assert!(e.to_string().contains("--wfs"), "{e}");
        let mut live = LiveStreams::attach(dir.path(), ["wfs", "dmt", "dmw"], &d, None).unwrap();
        assert_eq!(live.poll().unwrap(), None, "nothing written yet");
        // It waits on the woofer stream's last semaphore, which the loop's write posts.
        assert_eq!(live.semaphore, Some(wo.semaphores() - 1));
        let slopes: Vec<f32> = (0..d.slopes()).map(|i| i as f32 * 1e-8).collect();
        let mut map_t = vec![0.0f32; dt * dt];
        let k = g.tweeter.sites.iter().position(|&a| a == 3).unwrap();
        map_t[k] = 2.5; // µm
        let map_w = vec![0.5f32; dw * dw];
        wfs.write(&slopes).unwrap();
        tw.write(&map_t).unwrap();
        wo.write(&map_w).unwrap();
        live.wait(std::time::Duration::from_secs(60)).unwrap();
        let f = live.poll().unwrap().expect("a frame");
        assert_eq!(f.frame, 1);
        assert_eq!(f.slopes, slopes);
        assert!((f.tweeter[3] - 2.5e-6).abs() < 1e-12);
        assert_eq!(f.tweeter.iter().filter(|&&v| v != 0.0).count(), 1);
        assert!(f.woofer.iter().all(|&v| (v - 0.5e-6).abs() < 1e-12));
        assert_eq!(live.poll().unwrap(), None, "no new frame");
        for _ in 0..3 {
            tw.write(&map_t).unwrap();
            wo.write(&map_w).unwrap();
        }
        assert_eq!(live.poll().unwrap().unwrap().frame, 4);
        // The display wrote nothing: each stream's counter is the writer's own.
        assert_eq!((wfs.cnt0(), tw.cnt0(), wo.cnt0()), (1, 4, 4));
        let mut t = Trace::new(d.clone(), Some(LIVE_FRAMES));
        t.push(&f).unwrap();
        assert_eq!(t.len(), 1);

        // Camera frames (`--input pixels`): the slopes come from the design's camera, and the
        // frame is kept for the page's image.
        let camera = d.camera().clone();
        let w = camera.width();
        let mut cam = Stream::create(dir.path(), "cam", &[w, w], Datatype::F32).unwrap();
        let e = LiveStreams::attach(dir.path(), ["wfs", "dmt", "dmw"], &d, Some(camera.clone()))
            .unwrap_err();
        assert!(e.to_string().contains("camera frame"), "{e}");
        let mut live =
            LiveStreams::attach(dir.path(), ["cam", "dmt", "dmw"], &d, Some(camera)).unwrap();
        let mut image = vec![0.0f32; w * w];
        image[w + 1] = 100.0;
        cam.write(&image).unwrap();
        let f = live.poll().unwrap().expect("the current frame");
        assert_eq!(f.camera.as_deref(), Some(&image[..]));
        assert_eq!(f.slopes.len(), d.slopes());
        t.push(&f).unwrap();
        let u = t.update(1, &f).unwrap();
        let c = u.camera.unwrap();
        assert_eq!(
            (c.width, c.max, c.pixels[w + 1], c.pixels[0]),
            (w, 100.0, 255, 0)
        );
    }
}
