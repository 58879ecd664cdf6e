//! PNG plots with plotters and an embedded font (no system fonts needed).

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;
use wtao::control::response::{self, Disturbance, Frame, FrequencyPoint};
use wtao::control::stability::LoopParams;
use wtao::control::stability_map::StabilityMap;
use wtao::io::output::Temp;
use wtao::modes::ModeBasis;
use wtao::optics::pupil::Pupil;

use crate::Failure;

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
pub(crate) const TWEETER: RGBColor = RGBColor(31, 119, 180);
pub(crate) const WOOFER: RGBColor = RGBColor(214, 39, 40);
pub(crate) const RESIDUAL: RGBColor = RGBColor(30, 30, 30);
pub(crate) const DISTURBANCE: RGBColor = RGBColor(170, 170, 170);

/// Registers the embedded DejaVu Sans as "sans-serif".
pub fn register_font() {
    // The font is compiled in; registering it can only fail if the bytes were not a font.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
}

pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
/// One line of Figure 3: what to draw, its colour, width and legend.
type Curve = (fn(&Frame) -> f64, RGBColor, u32, &'static str);
pub(crate) type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Draws into a temporary PNG beside `path` and renames it into place only when drawing succeeded.
/// A dashed vertical line at the crossover frequency `fx` from `lo` to `hi`, with its legend.
pub(crate) fn crossover_marker<'a, X, Y>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<X, Y>>,
    fx: f64,
    lo: f64,
    hi: f64,
    what: &str,
) -> DrawResult
where
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    chart
        .draw_series(DashedLineSeries::new(
            [(fx, lo), (fx, hi)],
            6,
            4,
            BLACK.stroke_width(1),
        ))?
        .label(format!("{what} {fx:.1} Hz"))
        .legend(|(x, y)| PathElement::new([(x, y), (x + 24, y)], BLACK.stroke_width(1)));
    Ok(())
}

/// The legend box every plot uses, at `position`.
pub(crate) fn legend<'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
    position: SeriesLabelPosition,
) -> DrawResult {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .draw()?;
    Ok(())
}

/// The three curves of a shared mode's transfer-function chart: the value in dB, colour, label.
pub(crate) type ShareCurve = (fn(&FrequencyPoint) -> f64, RGBColor, &'static str);
pub(crate) const SHARE_CURVES: [ShareCurve; 3] = [
    (|p| response::db(p.rejection), RESIDUAL, "rejection e/d"),
    (|p| response::db(p.woofer), WOOFER, "woofer share cbar_w/d"),
    (|p| response::db(p.tweeter), TWEETER, "tweeter share c_t/d"),
];

/// A chart of dB against log frequency.
pub(crate) type DbChart<'a> = ChartContext<
    'a,
    BitMapBackend<'a>,
    Cartesian2d<
        plotters::coord::combinators::WithKeyPoints<LogCoord<f64>>,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// A chart of magnitude (dB, `lo..hi`) against log frequency (Hz, `f0..f1`) with its caption
/// and mesh drawn: the transfer-function charts of `wtao transfer` and `wtao identify`.
pub(crate) fn db_chart<'a>(
    root: &Area<'a>,
    caption: String,
    caption_size: u32,
    (f0, f1): (f64, f64),
    (lo, hi): (f64, f64),
) -> Result<DbChart<'a>, Box<dyn std::error::Error>> {
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", caption_size))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(64)
        .build_cartesian_2d(
            (f0..f1).log_scale().with_key_points(ticks_125(f0, f1)),
            lo..hi,
        )?;
    chart
        .configure_mesh()
        .x_desc("frequency (Hz)")
        .y_desc("magnitude (dB)")
        .x_label_formatter(&tick_label)
        .y_label_formatter(&tick_label)
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()?;
    Ok(chart)
}

pub(crate) fn render(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&Area) -> DrawResult,
) -> Result<(), Failure> {
    // Made exclusively (never through a planted link); removed when dropped unless committed.
    let (tmp, file) = Temp::beside(path, "")?;
    drop(file);
    let result = (|| -> DrawResult {
        let root = BitMapBackend::new(tmp.path(), size).into_drawing_area();
        root.fill(&WHITE)?;
        draw(&root)?;
        root.present()?;
        Ok(())
    })();
    match result {
        Ok(()) => tmp.commit().map_err(Failure::from),
        Err(e) => {
            drop(tmp);
            Err(Failure::Runtime(format!(
                "{}: could not draw the plot: {e}",
                path.display()
            )))
        }
    }
}

fn caption(p: &LoopParams) -> String {
    let g = &p.gains;
    let mut s = format!(
        "α = {}, β = {}, γ = {}, g = {}",
        g.alpha, p.beta, g.gamma_tweeter, g.gain_tweeter
    );
    if g.gamma_woofer != g.gamma_tweeter || g.gain_woofer != g.gain_tweeter {
        s += &format!(" (woofer γ = {}, g = {})", g.gamma_woofer, g.gain_woofer);
    }
    if p.delay > 0 {
        s += &format!(", d = {}", p.delay);
    }
    s
}

/// The paper's Figure 3: c_t∈w, c̄_w and the residual for a noise-free and a noisy run.
pub fn figure3(
    path: &Path,
    p: &LoopParams,
    d: Disturbance,
    noise_rms: f64,
    clean: &[Frame],
    noisy: &[Frame],
) -> Result<(), Failure> {
    render(path, (1600, 640), |root| {
        let title = format!(
            "Shared mode: step {} + {} sine at {} Hz;  {}",
            d.step,
            d.sine_amp,
            d.sine_hz,
            caption(p)
        );
        let root = root.titled(&title, ("sans-serif", 26))?;
        let panels = root.split_evenly((1, 2));
        let all = clean.iter().chain(noisy);
        let vals = all.flat_map(|f| [f.c_t, f.cbar_w, f.residual, f.disturbance]);
        let (lo, hi) = vals.fold((0.0f64, 0.0f64), |(a, b), x| (a.min(x), b.max(x)));
        let pad = 0.05 * (hi - lo).max(1e-9);
        let t_end = clean.last().map_or(1.0, |f| f.t_s * 1e3);
        for (area, run, label) in [
            (&panels[0], clean, "no measurement noise".to_string()),
            (
                &panels[1],
                noisy,
                format!("{noise_rms} rms measurement noise"),
            ),
        ] {
            let mut chart = ChartBuilder::on(area)
                .caption(label, ("sans-serif", 22))
                .margin(16)
                .x_label_area_size(48)
                .y_label_area_size(64)
                .build_cartesian_2d(0.0..t_end, (lo - pad)..(hi + 8.0 * pad))?;
            chart
                .configure_mesh()
                .x_desc("time (ms)")
                .y_desc("mode coefficient")
                .x_label_formatter(&tick_label)
                .y_label_formatter(&tick_label)
                .label_style(("sans-serif", 16))
                .axis_desc_style(("sans-serif", 18))
                .draw()?;
            let curves: [Curve; 4] = [
                (|f| f.disturbance, DISTURBANCE, 1, "disturbance d"),
                (|f| f.c_t, TWEETER, 2, "tweeter c_t∈w"),
                (|f| f.cbar_w, WOOFER, 2, "woofer actual cbar_w"),
                (|f| f.residual, RESIDUAL, 1, "residual e"),
            ];
            for (get, color, width, label) in curves {
                let points = run.iter().map(move |f| (f.t_s * 1e3, get(f)));
                chart
                    .draw_series(LineSeries::new(points, color.stroke_width(width)))?
                    .label(label)
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 24, y)], color.stroke_width(2))
                    });
            }
            legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        }
        Ok(())
    })
}

/// Bode magnitude of the rejection e/d and of the woofer and tweeter shares.
pub fn transfer(
    path: &Path,
    p: &LoopParams,
    fr: &[FrequencyPoint],
    crossover: Option<f64>,
) -> Result<(), Failure> {
    render(path, (1000, 680), |root| {
        let (f0, f1) = (fr[0].freq_hz, fr[fr.len() - 1].freq_hz);
        let dbs = fr.iter().flat_map(|pt| {
            [
                response::db(pt.rejection),
                response::db(pt.woofer),
                response::db(pt.tweeter),
            ]
        });
        let (lo, hi) = dbs
            .filter(|x| x.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                (a.min(x), b.max(x))
            });
        let (lo, hi) = (lo.max(-80.0) - 3.0, hi + 3.0);
        let mut chart = db_chart(
            root,
            format!("Shared mode transfer functions;  {}", caption(p)),
            22,
            (f0, f1),
            (lo, hi),
        )?;
        for (get, color, label) in SHARE_CURVES {
            let line = fr.iter().map(|pt| (pt.freq_hz, get(pt).max(lo)));
            chart
                .draw_series(LineSeries::new(line, color.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], color.stroke_width(2))
                });
        }
        chart.draw_series(LineSeries::new(
            [(f0, 0.0), (f1, 0.0)],
            BLACK.mix(0.4).stroke_width(1),
        ))?;
        if let Some(fx) = crossover {
            crossover_marker(&mut chart, fx, lo, hi, "crossover")?;
        }
        legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        Ok(())
    })
}

/// Colour for a spectral radius: blue → green → yellow inside the unit circle, orange → dark red outside.
fn radius_color(r: f64) -> RGBColor {
    let lerp = |a: (f64, f64, f64), b: (f64, f64, f64), t: f64| {
        let t = t.clamp(0.0, 1.0);
        RGBColor(
            (a.0 + (b.0 - a.0) * t) as u8,
            (a.1 + (b.1 - a.1) * t) as u8,
            (a.2 + (b.2 - a.2) * t) as u8,
        )
    };
    let stops = [
        (0.0, (48.0, 18.0, 59.0)),
        (0.5, (33.0, 145.0, 140.0)),
        (0.85, (94.0, 201.0, 98.0)),
        (1.0, (253.0, 231.0, 37.0)),
    ];
    if r < 1.0 {
        for w in stops.windows(2) {
            if r <= w[1].0 {
                return lerp(w[0].1, w[1].1, (r - w[0].0) / (w[1].0 - w[0].0));
            }
        }
    }
    lerp((250.0, 140.0, 40.0), (120.0, 0.0, 20.0), (r - 1.0) / 0.5)
}

/// Heat map of the controllable spectral radius with the |λ| = 1 contour.
pub fn stability_map(path: &Path, base: &LoopParams, map: &StabilityMap) -> Result<(), Failure> {
    render(path, (1000, 800), |root| {
        let (main, bar) = root.split_horizontally(880);
        let (x, y) = (map.x, map.y);
        let (dx, dy) = (
            (x.max - x.min) / (x.n - 1) as f64,
            (y.max - y.min) / (y.n - 1) as f64,
        );
        let mut chart = ChartBuilder::on(&main)
            .caption(
                format!("Controllable spectral radius;  {}", caption(base)),
                ("sans-serif", 20),
            )
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(
                (x.min - dx / 2.0)..(x.max + dx / 2.0),
                (y.min - dy / 2.0)..(y.max + dy / 2.0),
            )?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(x.param.name())
            .y_desc(y.param.name())
            .x_label_formatter(&tick_label)
            .y_label_formatter(&tick_label)
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        chart.draw_series((0..y.n).flat_map(|iy| {
            (0..x.n).map(move |ix| {
                let (cx, cy) = (x.value(ix), y.value(iy));
                Rectangle::new(
                    [
                        (cx - dx / 2.0, cy - dy / 2.0),
                        (cx + dx / 2.0, cy + dy / 2.0),
                    ],
                    radius_color(map.at(ix, iy)).filled(),
                )
            })
        }))?;
        let to_xy = |(i, j): (f64, f64)| (x.min + i * dx, y.min + j * dy);
        let segs = map.contour(1.0);
        let mut first = true;
        for s in segs {
            let series = chart.draw_series(LineSeries::new(s.map(to_xy), BLACK.stroke_width(3)))?;
            if first {
                series.label("|λ| = 1").legend(|(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], BLACK.stroke_width(3))
                });
                first = false;
            }
        }
        if !first {
            legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        }
        // Colour bar.
        let mut cb = ChartBuilder::on(&bar)
            .margin_top(60)
            .margin_bottom(64)
            .margin_right(8)
            .y_label_area_size(0)
            .right_y_label_area_size(56)
            .build_cartesian_2d(0.0..1.0, 0.0..1.5)?;
        cb.configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .label_style(("sans-serif", 14))
            .draw()?;
        cb.draw_series((0..150).map(|i| {
            let r = i as f64 / 100.0;
            Rectangle::new(
                [(0.0, r), (1.0, r + 0.01)],
                radius_color(r + 0.005).filled(),
            )
        }))?;
        Ok(())
    })
}

/// Diverging colour for a value in [−1, 1]: blue, white, red.
pub(crate) fn diverging(v: f64) -> RGBColor {
    let t = v.clamp(-1.0, 1.0);
    let (a, b) = if t < 0.0 {
        ((59.0, 76.0, 192.0), -t)
    } else {
        ((180.0, 4.0, 38.0), t)
    };
    let mix = |c: f64| (247.0 + (c - 247.0) * b) as u8;
    RGBColor(mix(a.0), mix(a.1), mix(a.2))
}

/// The first `count` modes of a basis as maps on the pupil, each scaled to its own peak (blue
/// negative, red positive), like the paper's Figure 1.
pub fn mode_maps(
    path: &Path,
    title: &str,
    pupil: &Pupil,
    basis: &ModeBasis,
    count: usize,
) -> Result<(), Failure> {
    let count = count.min(basis.n_modes());
    let cols = 4usize;
    let rows = count.div_ceil(cols).max(1);
    let cell = 240u32;
    render(
        path,
        (cols as u32 * cell, rows as u32 * cell + 50),
        |root| {
            let root = root.titled(title, ("sans-serif", 24))?;
            let areas = root.split_evenly((rows, cols));
            let n = pupil.grid_size();
            for (k, area) in areas.iter().enumerate().take(count) {
                let values: Vec<f64> = basis.modes().col(k).iter().copied().collect();
                let peak = values
                    .iter()
                    .fold(0.0f64, |m, v| m.max(v.abs()))
                    .max(f64::MIN_POSITIVE);
                let grid = pupil.to_grid(&values, f64::NAN)?;
                let mut chart = ChartBuilder::on(area)
                    .caption(format!("mode {k}"), ("sans-serif", 16))
                    .margin(6)
                    .build_cartesian_2d(0..n, 0..n)?;
                chart.draw_series((0..n * n).filter(|&i| grid[i].is_finite()).map(|i| {
                    let (x, y) = (i % n, n - 1 - i / n);
                    Rectangle::new([(x, y), (x + 1, y + 1)], diverging(grid[i] / peak).filled())
                }))?;
            }
            Ok(())
        },
    )
}

/// An axis label as a reader writes the number: `500`, `1000`, `0.25`, `2.5e-7` (no trailing
/// `.0`, no `-0`): up to three decimals from 0.001 to a million, else one in scientific notation.
pub(crate) fn tick_label(v: &f64) -> String {
    let a = v.abs();
    if !v.is_finite() || a < 1e-12 {
        return if v.is_finite() {
            "0".into()
        } else {
            v.to_string()
        };
    }
    let text = if (1e-3..1e6).contains(&a) {
        format!("{v:.3}")
    } else {
        format!("{v:.1e}")
    };
    let (mantissa, exponent) = text.split_once('e').unwrap_or((&text, ""));
    let mantissa = if mantissa.contains('.') {
        mantissa.trim_end_matches('0').trim_end_matches('.')
    } else {
        mantissa
    };
    if exponent.is_empty() {
        mantissa.to_string()
    } else {
        format!("{mantissa}e{exponent}")
    }
}

/// The powers of ten within [lo, hi] (every other one past eight decades), for labels on a log
/// axis spanning decades; the 1-2-5 sequence where fewer than two powers fit.
pub(crate) fn ticks_decades(lo: f64, hi: f64) -> Vec<f64> {
    if !(lo > 0.0 && hi > lo && hi.is_finite()) {
        return vec![];
    }
    let (a, b) = (lo.log10().ceil() as i32, hi.log10().floor() as i32);
    if b - a < 1 {
        return ticks_125(lo, hi);
    }
    let step = if b - a > 8 { 2 } else { 1 };
    (a..=b).step_by(step).map(|k| 10f64.powi(k)).collect()
}

/// The 1-2-5 sequence (…, 10, 20, 50, 100, …) within [lo, hi], for labels on a log axis.
pub(crate) fn ticks_125(lo: f64, hi: f64) -> Vec<f64> {
    let mut out = vec![];
    if !(lo > 0.0 && hi > lo && hi.is_finite()) {
        return out;
    }
    let mut decade = 10f64.powf(lo.log10().floor());
    while decade <= hi {
        for m in [1.0, 2.0, 5.0] {
            let t = m * decade;
            if t >= lo && t <= hi {
                out.push(t);
            }
        }
        decade *= 10.0;
    }
    out
}

/// Histogram of step latencies (log-spaced bins on a log axis, log counts) with the median, p99
/// and p99.9 marked, for `wtao bench rtc --plot`.
pub fn latency_histogram(
    path: &Path,
    title: &str,
    latencies_us: &[f64],
    stats: &wtao::rtc::bench::LatencyStats,
) -> Result<(), Failure> {
    const BINS: usize = 120;
    let finite = latencies_us
        .iter()
        .copied()
        .filter(|x| x.is_finite() && *x > 0.0);
    let (lo, hi) = finite
        .clone()
        .fold((f64::INFINITY, 0.0f64), |(a, b), x| (a.min(x), b.max(x)));
    let (lo, hi) = if lo.is_finite() {
        (lo / 1.05, (hi * 1.05).max(lo * 1.2))
    } else {
        (0.1, 10.0) // no latencies: an empty chart
    };
    let step = (hi / lo).ln() / BINS as f64;
    let edge = |i: usize| lo * (step * i as f64).exp();
    let mut counts = [0u64; BINS];
    for x in finite {
        let i = (((x / lo).ln() / step) as usize).min(BINS - 1);
        counts[i] += 1;
    }
    let top = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    render(path, (1000, 640), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 20))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(
                (lo..hi).log_scale().with_key_points(ticks_125(lo, hi)),
                (0.5..top * 3.0).log_scale(),
            )?;
        chart
            .configure_mesh()
            .x_desc("step latency (µs)")
            .y_desc("frames per bin")
            .x_label_formatter(&|v| {
                if *v >= 10.0 {
                    format!("{v:.0}")
                } else {
                    format!("{v:.2}")
                }
            })
            .y_label_formatter(&|v| format!("{v:.0}"))
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        chart.draw_series(
            counts
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > 0)
                .map(|(i, &c)| {
                    Rectangle::new([(edge(i), 0.5), (edge(i + 1), c as f64)], TWEETER.filled())
                }),
        )?;
        let marks = [
            ("median", stats.median_us, RGBColor(44, 160, 44)),
            ("p99", stats.p99_us, RGBColor(255, 127, 14)),
            ("p99.9", stats.p999_us, WOOFER),
        ];
        let mut marked = false;
        for (name, x, color) in marks {
            if !(x > lo && x < hi) {
                continue;
            }
            marked = true;
            chart
                .draw_series(DashedLineSeries::new(
                    [(x, 0.5), (x, top * 3.0)],
                    6,
                    4,
                    color.stroke_width(2),
                ))?
                .label(format!("{name} {x:.2} µs"))
                .legend(move |(px, py)| {
                    PathElement::new([(px, py), (px + 24, py)], color.stroke_width(2))
                });
        }
        if marked {
            legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_separate_stable_from_unstable() {
        assert_ne!(radius_color(0.99), radius_color(1.01));
        assert_eq!(radius_color(1.0).0, 250);
    }

    #[test]
    fn axis_labels_read_as_numbers_are_written() {
        let cases = [
            (500.0, "500"),
            (1000.0, "1000"),
            (0.25, "0.25"),
            (2.5e-7, "2.5e-7"),
            (1e-6, "1e-6"),
            (-0.0, "0"),
            (3e-17, "0"),
            (-20.0, "-20"),
            (1.5e6, "1.5e6"),
        ];
        for (v, want) in cases {
            assert_eq!(tick_label(&v), want, "{v}");
        }
        assert_eq!(
            ticks_125(80.0, 2500.0),
            [100.0, 200.0, 500.0, 1000.0, 2000.0]
        );
        let decades = ticks_decades(3e-19, 2e-14);
        let want = [1e-18, 1e-17, 1e-16, 1e-15, 1e-14];
        assert_eq!(decades.len(), want.len());
        for (got, want) in decades.iter().zip(want) {
            assert!((got / want - 1.0).abs() < 1e-12, "{got} vs {want}");
        }
        // Within one decade: the 1-2-5 sequence instead.
        assert_eq!(ticks_decades(30.0, 900.0), [50.0, 100.0, 200.0, 500.0]);
    }
}
