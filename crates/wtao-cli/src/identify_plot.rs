//! The figures of `wtao identify`: measured against predicted transfer functions, the
//! pseudo-open-loop PSDs, the Gendron–Léna gains and the identification criterion.

use std::path::{Path, PathBuf};

use plotters::prelude::*;
use wtao::control::response::FrequencyPoint;
use wtao::identify::Identification;

use crate::Failure;
use crate::plot::{
    DrawResult, RESIDUAL, SHARE_CURVES, TWEETER, WOOFER, crossover_marker, db_chart, legend, render,
};

const MODEL: RGBColor = RGBColor(120, 120, 120);

/// The files [`identify_plots`] writes into its folder.
pub const PLOT_FILES: [&str; 4] = ["transfer.png", "pol_psd.png", "gains.png", "plant.png"];

/// Writes `transfer.png`, `pol_psd.png`, `gains.png` and `plant.png` into `dir`; returns their paths.
pub fn identify_plots(dir: &Path, id: &Identification) -> Result<Vec<PathBuf>, Failure> {
    let paths: Vec<PathBuf> = PLOT_FILES.iter().map(|n| dir.join(n)).collect();
    transfer(&paths[0], id)?;
    pol_psd(&paths[1], id)?;
    gains(&paths[2], id)?;
    plant(&paths[3], id)?;
    Ok(paths)
}

fn transfer(path: &Path, id: &Identification) -> Result<(), Failure> {
    let t = &id.transfer;
    render(path, (1100, 720), |root| {
        let (f0, f1) = (id.psd_freqs_hz[0], *id.psd_freqs_hz.last().unwrap_or(&1.0));
        let (lo, hi) = (-50.0, 12.0);
        let mut chart = db_chart(
            root,
            format!(
                "Shared modes: measured (solid) against the design (dashed); identified β = {:.3}, D = {:.2} frames",
                id.plant.beta, id.plant.delay_frames
            ),
            20,
            (f0, f1),
            (lo, hi),
        )?;
        for (get, color, label) in SHARE_CURVES {
            let pts = |v: &[FrequencyPoint]| -> Vec<(f64, f64)> {
                v.iter()
                    .map(|p| (p.freq_hz, get(p).clamp(lo, hi)))
                    .collect()
            };
            chart
                .draw_series(LineSeries::new(pts(&t.measured), color.stroke_width(2)))?
                .label(format!("{label}, measured"))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], color.stroke_width(2))
                });
            chart
                .draw_series(DashedLineSeries::new(
                    pts(&t.design),
                    6,
                    4,
                    color.mix(0.7).stroke_width(2),
                ))?
                .label(format!("{label}, design"))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], color.mix(0.5).stroke_width(1))
                });
        }
        if let Some(fx) = id.crossover_measured_hz {
            crossover_marker(&mut chart, fx, lo, hi, "crossover measured")?;
        }
        if let Some(fx) = id.crossover_design_hz {
            chart
                .draw_series(DashedLineSeries::new(
                    [(fx, lo), (fx, hi)],
                    2,
                    4,
                    MODEL.stroke_width(1),
                ))?
                .label(format!("crossover design {fx:.1} Hz"))
                .legend(|(x, y)| PathElement::new([(x, y), (x + 24, y)], MODEL.stroke_width(1)));
        }
        legend(&mut chart, SeriesLabelPosition::LowerRight)
    })
}

fn pol_psd(path: &Path, id: &Identification) -> Result<(), Failure> {
    let n_shared = id.shared_modes;
    let mut picks: Vec<usize> = vec![0, n_shared / 2, n_shared.saturating_sub(1)];
    if id.isolated_modes > 0 {
        picks.push(n_shared + id.isolated_modes / 2);
    }
    picks.dedup();
    let colors = [
        WOOFER,
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        TWEETER,
    ];
    let f = &id.psd_freqs_hz;
    let rate = id.rate_hz;
    render(path, (1100, 720), |root| {
        let vals = picks
            .iter()
            .flat_map(|&j| id.modes[j].pol_psd.iter().copied());
        let (lo, hi) = vals
            .filter(|v| *v > 0.0)
            .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo < hi {
            (lo / 2.0, hi * 2.0)
        } else {
            (1e-30, 1.0)
        };
        let mut chart = ChartBuilder::on(root)
            .caption(
                "Pseudo-open-loop PSDs (solid) and measurement-noise level (dashed) per mode",
                ("sans-serif", 20),
            )
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(84)
            .build_cartesian_2d(
                (f[0]..*f.last().unwrap_or(&1.0))
                    .log_scale()
                    .with_key_points(crate::plot::ticks_125(f[0], *f.last().unwrap_or(&1.0))),
                (lo..hi)
                    .log_scale()
                    .with_key_points(crate::plot::ticks_decades(lo, hi)),
            )?;
        chart
            .configure_mesh()
            .x_desc("frequency (Hz)")
            .y_desc("PSD (m² per Hz)")
            .x_label_formatter(&crate::plot::tick_label)
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        for (&j, &color) in picks.iter().zip(colors.iter().cycle()) {
            let m = &id.modes[j];
            let kind = if m.shared { "shared" } else { "tweeter" };
            chart
                .draw_series(LineSeries::new(
                    f.iter().zip(&m.pol_psd).map(|(&x, &y)| (x, y.max(lo))),
                    color.stroke_width(2),
                ))?
                .label(format!(
                    "{kind} mode {}: gain {:.3}",
                    m.index, m.optimal_gain
                ))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], color.stroke_width(2))
                });
            let noise = (2.0 * m.noise_variance / rate).max(lo);
            chart.draw_series(DashedLineSeries::new(
                [(f[0], noise), (*f.last().unwrap_or(&1.0), noise)],
                6,
                4,
                color.stroke_width(1),
            ))?;
        }
        legend(&mut chart, SeriesLabelPosition::LowerLeft)
    })
}

fn gains(path: &Path, id: &Identification) -> Result<(), Failure> {
    let g = &id.gains;
    render(path, (1400, 620), |root| {
        let panels = root.split_evenly((1, 2));
        let curve = &g.curve;
        let gmax = curve.last().map_or(1.0, |c| c.0).max(g.current[0]) * 1.05;
        let (rlo, rhi) = curve
            .iter()
            .map(|c| c.1)
            .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
        let rhi = rhi.min(4.0 * rlo).max(g.residual_current_nm) * 1.05;
        let mut chart = ChartBuilder::on(&panels[0])
            .caption(
                "Predicted residual of the controlled modes (Gendron & Léna)",
                ("sans-serif", 18),
            )
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..gmax, (rlo * 0.95)..rhi)?;
        chart
            .configure_mesh()
            .x_label_formatter(&crate::plot::tick_label)
            .y_label_formatter(&crate::plot::tick_label)
            .x_desc("common tweeter gain g")
            .y_desc("residual (nm RMS)")
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        chart
            .draw_series(LineSeries::new(
                curve.iter().map(|&(x, y)| (x, y.min(rhi))),
                RESIDUAL.stroke_width(2),
            ))?
            .label("predicted residual")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 24, y)], RESIDUAL.stroke_width(2)));
        for (x, y, color, label) in [
            (g.current[0], g.residual_current_nm, WOOFER, "current"),
            (
                g.suggested[0],
                g.residual_suggested_nm,
                TWEETER,
                "suggested",
            ),
        ] {
            chart
                .draw_series([Circle::new((x, y.min(rhi)), 7, color.filled())])?
                .label(format!("{label}: g = {x:.3}, {y:.1} nm"))
                .legend(move |(x, y)| Circle::new((x + 12, y), 5, color.filled()));
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;

        let n = id.modes.len();
        let top = id
            .modes
            .iter()
            .map(|m| m.optimal_gain)
            .fold(g.current[0], f64::max)
            * 1.1;
        let mut chart = ChartBuilder::on(&panels[1])
            .caption("Optimal gain per mode", ("sans-serif", 18))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..n as f64, 0.0..top)?;
        chart
            .configure_mesh()
            .x_label_formatter(&crate::plot::tick_label)
            .y_label_formatter(&crate::plot::tick_label)
            .x_desc("mode (shared modes first)")
            .y_desc("tweeter gain")
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        for (shared, color, label) in [
            (true, WOOFER, "shared modes"),
            (false, TWEETER, "tweeter modes"),
        ] {
            chart
                .draw_series(
                    id.modes
                        .iter()
                        .enumerate()
                        .filter(|(_, m)| m.shared == shared)
                        .map(|(i, m)| {
                            Circle::new((i as f64 + 0.5, m.optimal_gain), 3, color.filled())
                        }),
                )?
                .label(label)
                .legend(move |(x, y)| Circle::new((x + 12, y), 4, color.filled()));
        }
        for (v, color, label) in [
            (g.current[0], WOOFER, "current"),
            (g.suggested[0], TWEETER, "suggested common"),
        ] {
            chart
                .draw_series(DashedLineSeries::new(
                    [(0.0, v), (n as f64, v)],
                    6,
                    4,
                    color.stroke_width(1),
                ))?
                .label(format!("{label} {v:.3}"))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], color.stroke_width(1))
                });
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)
    })
}

fn plant(path: &Path, id: &Identification) -> Result<(), Failure> {
    let p = &id.plant;
    render(path, (1400, 560), |root| {
        let panels = root.split_evenly((1, 2));
        let draw = |area: &crate::plot::Area,
                    data: &[(f64, f64)],
                    x_desc: &str,
                    est: f64,
                    sigma: f64,
                    design: f64|
         -> DrawResult {
            let (x0, x1) = (data[0].0, data[data.len() - 1].0.max(data[0].0 + 1e-9));
            let (lo, hi) = data
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &(_, v)| {
                    (a.min(v), b.max(v))
                });
            let pad = 0.05 * (hi - lo).max(1e-9);
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!("criterion: {x_desc} = {est:.4} ± {sigma:.4} (design {design:.4})"),
                    ("sans-serif", 18),
                )
                .margin(16)
                .x_label_area_size(48)
                .y_label_area_size(64)
                .build_cartesian_2d(x0..x1, (lo - pad)..(hi + pad))?;
            chart
                .configure_mesh()
                .x_label_formatter(&crate::plot::tick_label)
                .y_label_formatter(&crate::plot::tick_label)
                .x_desc(x_desc)
                .y_desc("criterion (Σ_j ln variance)")
                .label_style(("sans-serif", 16))
                .axis_desc_style(("sans-serif", 18))
                .draw()?;
            chart.draw_series(LineSeries::new(
                data.iter().copied(),
                RESIDUAL.stroke_width(2),
            ))?;
            for (x, color) in [(est, TWEETER), (design, WOOFER)] {
                chart.draw_series(DashedLineSeries::new(
                    [(x, lo - pad), (x, hi + pad)],
                    6,
                    4,
                    color.stroke_width(2),
                ))?;
            }
            Ok(())
        };
        draw(
            &panels[0],
            &id.criterion_slices[0],
            "woofer lag β",
            p.beta,
            p.beta_sigma,
            p.design_beta,
        )?;
        draw(
            &panels[1],
            &id.criterion_slices[1],
            "delay D (frames)",
            p.delay_frames,
            p.delay_sigma_frames,
            1.0 + p.design_extra_delay_frames as f64,
        )
    })
}
