//! A `wtao simulate` report folder: every strategy's files and PNG plots, written whole.

use std::path::Path;

use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use wtao::control::law::Strategy;
use wtao::control::response::design_crossover_hz;
use wtao::design::Design;
use wtao::io::output::StagedFolder;
use wtao::optics::mirror::Mirror;
use wtao::optics::psf::radial_profile;
use wtao::simulation::report::{strategy_folder, write_files};
use wtao::simulation::{FrameStats, Outcome};

use crate::Failure;
use crate::plot::{
    Area, DISTURBANCE, DrawResult, RESIDUAL, TWEETER, WOOFER, crossover_marker, diverging, legend,
    render,
};

/// Writes the report of `outcomes` into the staged folder and swaps it into place: for one run
/// its files directly, for several one folder per strategy. The telemetry, when recorded, is
/// already in the staged folder. Used by `wtao simulate` and by Python's `wtao.simulate(out=…)`.
pub fn folder(staged: StagedFolder, design: &Design, outcomes: &[Outcome]) -> Result<(), Failure> {
    let single = outcomes.len() == 1;
    let crossover = design_crossover_hz(&design.params);
    let period = 1.0 / design.params.rate_hz;
    for out in outcomes {
        let dir = strategy_folder(staged.path(), single, out.summary.strategy, "--out")?;
        write_files(&dir, out, period)?;
        plots(&dir, design, out, crossover)?;
    }
    staged.commit()?;
    Ok(())
}

/// Writes residual.png, stroke.png, shared_psd.png, psf.png, fighting.png and commands.png.
pub fn plots(
    dir: &Path,
    design: &Design,
    out: &Outcome,
    crossover: Option<f64>,
) -> Result<(), Failure> {
    let s = &out.summary;
    let period_ms = 1e3 / design.params.rate_hz;
    let title = |what: &str| format!("{what}: {}", s.strategy);
    let settle_ms = s.settle_frames as f64 * period_ms;
    time_series(
        &dir.join("residual.png"),
        &title("Residual wavefront (piston removed)"),
        "RMS (nm)",
        out.frames.len(),
        period_ms,
        settle_ms,
        true,
        &[
            (
                &|f: &FrameStats| f.open_loop_rms_m * 1e9,
                DISTURBANCE,
                format!("open loop, mean {:.0} nm", s.open_loop_rms_nm),
            ),
            (
                &|f: &FrameStats| f.residual_rms_m * 1e9,
                RESIDUAL,
                format!(
                    "residual, mean {:.1} nm (Strehl {:.3} at {:.2} µm)",
                    s.residual_rms_nm,
                    s.strehl.psf,
                    s.strehl.wavelength_m * 1e6
                ),
            ),
        ],
        &out.frames,
    )?;
    psf(&dir.join("psf.png"), design, out)?;
    if s.strategy == Strategy::OpenLoop {
        return Ok(()); // the mirrors stay flat: nothing else to show
    }
    time_series(
        &dir.join("stroke.png"),
        &title("Stroke used (fraction of each mirror's limit)"),
        "|command| / stroke",
        out.frames.len(),
        period_ms,
        settle_ms,
        false,
        &[
            (
                &|f: &FrameStats| f.tweeter_peak_fraction,
                TWEETER,
                format!(
                    "tweeter peak (max {:.1}% after settling, clipped {:.1e})",
                    100.0 * s.tweeter_stroke_peak_fraction,
                    s.tweeter_clipped_fraction
                ),
            ),
            (
                &|f: &FrameStats| f.tweeter_rms_fraction,
                RGBColor(140, 185, 220),
                "tweeter RMS".into(),
            ),
            (
                &|f: &FrameStats| f.woofer_peak_fraction,
                WOOFER,
                format!(
                    "woofer peak (max {:.1}% after settling)",
                    100.0 * s.woofer_stroke_peak_fraction
                ),
            ),
            (
                &|f: &FrameStats| f.woofer_rms_fraction,
                RGBColor(235, 150, 150),
                "woofer RMS".into(),
            ),
        ],
        &out.frames,
    )?;
    // A loop closed by another process has no fighting figure to plot.
    if s.fighting_rms_nm.is_finite() {
        time_series(
            &dir.join("fighting.png"),
            &title("Fighting on the shared modes (woofer and tweeter parts that cancel)"),
            "amplitude (nm RMS)",
            out.frames.len(),
            period_ms,
            settle_ms,
            false,
            &[(
                &|f: &FrameStats| f.fighting_m * 1e9,
                RESIDUAL,
                format!(
                    "fighting, RMS {:.2} nm, peak {:.2} nm",
                    s.fighting_rms_nm, s.fighting_peak_nm
                ),
            )],
            &out.frames,
        )?;
    }
    shared_psd(&dir.join("shared_psd.png"), out, crossover)?;
    commands(&dir.join("commands.png"), design, out)
}

/// One curve of a time series: the value per frame, its colour and legend.
type Series<'a> = (&'a dyn Fn(&FrameStats) -> f64, RGBColor, String);

#[allow(clippy::too_many_arguments)]
fn time_series(
    path: &Path,
    title: &str,
    y_desc: &str,
    n: usize,
    period_ms: f64,
    settle_ms: f64,
    log_y: bool,
    series: &[Series<'_>],
    frames: &[FrameStats],
) -> Result<(), Failure> {
    render(path, (1200, 600), |root| {
        let t_end = n as f64 * period_ms;
        let values = || series.iter().flat_map(|(get, _, _)| frames.iter().map(get));
        let hi = values().fold(0.0f64, f64::max).max(1e-12) * 1.15;
        let lo_pos = values()
            .filter(|v| *v > 0.0)
            .fold(f64::INFINITY, f64::min)
            .min(hi / 10.0);
        let t = |k: usize| k as f64 * period_ms;
        let view = TimeView {
            series,
            frames,
            t: &t,
            settle_ms,
        };
        if log_y {
            let (lo, top) = (lo_pos * 0.8, hi * 1.5);
            let y = (lo..top)
                .log_scale()
                .with_key_points(crate::plot::ticks_125(lo, top));
            let mut chart = base(root, title).build_cartesian_2d(0.0..t_end, y)?;
            mesh(&mut chart, y_desc)?;
            view.draw(&mut chart, lo, top)?;
        } else {
            let mut chart = base(root, title).build_cartesian_2d(0.0..t_end, 0.0..hi)?;
            mesh(&mut chart, y_desc)?;
            view.draw(&mut chart, 0.0, hi)?;
        }
        Ok(())
    })
}

/// The curves of a time series, the settling marker and the legend, on linear or log axes.
struct TimeView<'a> {
    series: &'a [Series<'a>],
    frames: &'a [FrameStats],
    t: &'a dyn Fn(usize) -> f64,
    settle_ms: f64,
}

impl TimeView<'_> {
    fn draw<'c, Y>(
        &self,
        chart: &mut ChartContext<'c, BitMapBackend<'c>, Cartesian2d<RangedCoordf64, Y>>,
        lo: f64,
        top: f64,
    ) -> DrawResult
    where
        Y: Ranged<ValueType = f64>,
    {
        for (get, color, label) in self.series {
            let c = *color;
            chart
                .draw_series(LineSeries::new(
                    self.frames
                        .iter()
                        .enumerate()
                        .map(|(k, f)| ((self.t)(k), get(f).max(lo))),
                    c.stroke_width(1),
                ))?
                .label(label.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 24, y)], c.stroke_width(2)));
        }
        chart.draw_series(DashedLineSeries::new(
            [(self.settle_ms, lo), (self.settle_ms, top)],
            5,
            4,
            BLACK.mix(0.5).stroke_width(1),
        ))?;
        legend(chart, SeriesLabelPosition::UpperRight)
    }
}

fn base<'a, 'b>(root: &'a Area<'b>, title: &str) -> ChartBuilder<'a, 'b, BitMapBackend<'b>> {
    let mut b = ChartBuilder::on(root);
    b.caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(72);
    b
}

fn mesh<X, Y>(
    chart: &mut ChartContext<'_, BitMapBackend<'_>, Cartesian2d<X, Y>>,
    y: &str,
) -> DrawResult
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    chart
        .configure_mesh()
        .x_desc("time (ms)")
        .y_desc(y)
        .x_label_formatter(&crate::plot::tick_label)
        .y_label_formatter(&crate::plot::tick_label)
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()?;
    Ok(())
}

/// The shared modes' temporal PSDs on each mirror, with the design's crossover frequency.
fn shared_psd(path: &Path, out: &Outcome, crossover: Option<f64>) -> Result<(), Failure> {
    let sp = &out.spectra;
    // Nothing to draw with fewer than two frequencies or with both mirrors flat (open loop).
    if sp.frequency_hz.len() < 2 || !sp.woofer.iter().chain(&sp.tweeter).any(|v| *v > 0.0) {
        return Ok(());
    }
    render(path, (1000, 680), |root| {
        let (f0, f1) = (
            sp.frequency_hz[0],
            sp.frequency_hz[sp.frequency_hz.len() - 1],
        );
        let positive = sp.woofer.iter().chain(&sp.tweeter).filter(|v| **v > 0.0);
        let hi = positive.clone().fold(0.0f64, |a, &b| a.max(b)).max(1e-30) * 3.0;
        let lo = positive
            .fold(f64::INFINITY, |a, &b| a.min(b))
            .max(hi * 1e-12)
            / 3.0;
        // m²/Hz → nm²/Hz for readable labels.
        let (lo, hi) = (lo * 1e18, hi * 1e18);
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!(
                    "Shared modes on each mirror (sum over {} modes): {}",
                    sp.modes, out.summary.strategy
                ),
                ("sans-serif", 22),
            )
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(80)
            .build_cartesian_2d(
                (f0..f1)
                    .log_scale()
                    .with_key_points(crate::plot::ticks_125(f0, f1)),
                (lo..hi)
                    .log_scale()
                    .with_key_points(crate::plot::ticks_decades(lo, hi)),
            )?;
        chart
            .configure_mesh()
            .x_desc("frequency (Hz)")
            .y_desc("PSD (nm² / Hz)")
            .x_label_formatter(&crate::plot::tick_label)
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        for (psd, color, label) in [
            (
                &sp.woofer,
                WOOFER,
                format!(
                    "woofer ({:.1}% of the variance)",
                    100.0 * out.summary.woofer_shared_variance_fraction
                ),
            ),
            (&sp.tweeter, TWEETER, "tweeter".to_string()),
        ] {
            chart
                .draw_series(LineSeries::new(
                    sp.frequency_hz
                        .iter()
                        .zip(psd)
                        .map(|(&f, &p)| (f, (p * 1e18).max(lo))),
                    color.stroke_width(2),
                ))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], color.stroke_width(2))
                });
        }
        if let Some(fx) = crossover {
            crossover_marker(&mut chart, fx, lo, hi, "design crossover")?;
        }
        legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
        Ok(())
    })
}

/// Radial profiles of the long-exposure and diffraction-limited PSFs, in λ/D.
fn psf(path: &Path, design: &Design, out: &Outcome) -> Result<(), Failure> {
    let s = &out.summary;
    let lambda_d = s.strehl.wavelength_m / design.pupil.diameter();
    let to_ld = out.psf_pixel_rad / lambda_d;
    let le = radial_profile(&out.psf);
    let dl = radial_profile(&out.psf_diffraction);
    render(path, (1000, 680), |root| {
        let r_max = (le.len() as f64 * to_ld).min(30.0);
        let lo = 1e-6;
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!(
                    "Long-exposure PSF at {:.2} µm: Strehl {:.3}, FWHM {:.3}\" ({})",
                    s.strehl.wavelength_m * 1e6,
                    s.strehl.psf,
                    s.psf_fwhm_arcsec,
                    s.strategy
                ),
                ("sans-serif", 22),
            )
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(72)
            .build_cartesian_2d(
                0.0..r_max,
                (lo..1.5)
                    .log_scale()
                    .with_key_points(crate::plot::ticks_decades(lo, 1.5)),
            )?;
        chart
            .configure_mesh()
            .x_desc("radius (λ/D)")
            .y_desc("azimuthal mean (diffraction peak = 1)")
            .x_label_formatter(&crate::plot::tick_label)
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        for (profile, color, label) in [
            (&dl, DISTURBANCE, "diffraction limited"),
            (&le, RESIDUAL, "long exposure"),
        ] {
            chart
                .draw_series(LineSeries::new(
                    profile
                        .iter()
                        .map(|&(r, v)| (r * to_ld, v.max(lo)))
                        .take_while(|(r, _)| *r <= r_max),
                    color.stroke_width(2),
                ))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], color.stroke_width(2))
                });
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

/// Woofer and tweeter commands at the last frame, each on its actuator grid.
fn commands(path: &Path, design: &Design, out: &Outcome) -> Result<(), Failure> {
    render(path, (1300, 680), |root| {
        let root = root.titled(
            &format!(
                "Commands at the last frame (surface, fraction of stroke): {}",
                out.summary.strategy
            ),
            ("sans-serif", 22),
        )?;
        let panels = root.split_evenly((1, 2));
        actuator_map(&panels[0], "woofer", &design.woofer, &out.last_woofer)?;
        actuator_map(&panels[1], "tweeter", &design.tweeter, &out.last_tweeter)?;
        Ok(())
    })
}

fn actuator_map(area: &Area<'_>, name: &str, mirror: &Mirror, commands: &[f64]) -> DrawResult {
    let pos = mirror.positions();
    let pitch = mirror.pitch();
    let peak = commands
        .iter()
        .zip(mirror.stroke())
        .map(|(a, s)| (a / s).abs())
        .fold(0.0f64, f64::max);
    let scale = peak.max(1e-12);
    let ext = pos
        .iter()
        .map(|p| p[0].abs().max(p[1].abs()))
        .fold(0.0f64, f64::max)
        + pitch;
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!(
                "{name}: peak {:.1}% of stroke (colour scale ±peak)",
                100.0 * peak
            ),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(48)
        .build_cartesian_2d(-ext..ext, -ext..ext)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style(("sans-serif", 14))
        .draw()?;
    let h = 0.48 * pitch;
    chart.draw_series(
        pos.iter()
            .zip(commands)
            .zip(mirror.stroke())
            .map(|((p, a), s)| {
                Rectangle::new(
                    [(p[0] - h, p[1] - h), (p[0] + h, p[1] + h)],
                    diverging(a / s / scale).filled(),
                )
            }),
    )?;
    Ok(())
}
