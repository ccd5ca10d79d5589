//! The PNG: latency distribution (log-binned histogram with the percentiles marked) above
//! latency over time (one dot per request, coloured by client, errors in red).

use std::error::Error;
use std::path::Path;

use plotters::prelude::*;

use crate::report::Report;
use crate::runner::Sample;

/// Dot colours per client; no red, which marks errors.
const CLIENT_COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(188, 189, 34),
    RGBColor(127, 127, 127),
];

/// Histogram bins per decade of latency.
const BINS_PER_DECADE: f64 = 20.0;

pub fn draw(path: &Path, title: &str, report: &Report, samples: &[Sample]) -> Result<(), String> {
    draw_inner(path, title, report, samples).map_err(|e| format!("{}: {e}", path.display()))
}

fn draw_inner(
    path: &Path,
    title: &str,
    report: &Report,
    samples: &[Sample],
) -> Result<(), Box<dyn Error>> {
    let ok: Vec<f64> = samples
        .iter()
        .filter(|s| s.ok)
        .map(|s| (s.latency_us as f64).max(0.1))
        .collect();
    let all_lat = samples.iter().map(|s| (s.latency_us as f64).max(0.1));
    let lo_all = all_lat.clone().fold(f64::INFINITY, f64::min);
    let hi_all = all_lat.fold(0.0f64, f64::max);
    if !lo_all.is_finite() {
        return Err("no requests in the measured window, nothing to plot".into());
    }
    let decade_lo = lo_all.log10().floor();
    let decade_hi = (hi_all.log10().ceil()).max(decade_lo + 1.0);
    let (x_lo, x_hi) = (10f64.powf(decade_lo), 10f64.powf(decade_hi));

    let root = BitMapBackend::new(path, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let (top, bottom) = root.split_vertically(480);

    // Distribution.
    let nbins = ((decade_hi - decade_lo) * BINS_PER_DECADE).round() as usize;
    let mut counts = vec![0u64; nbins.max(1)];
    for &v in &ok {
        let pos = ((v.log10() - decade_lo) * BINS_PER_DECADE).floor();
        let i = (pos.max(0.0) as usize).min(counts.len() - 1);
        counts[i] += 1;
    }
    let max_count = counts.iter().copied().max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(&top)
        .caption(
            format!("{title}: latency distribution ({} ok plotted)", ok.len()),
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(
            (x_lo..x_hi).log_scale(),
            0u64..(max_count + max_count / 8 + 1),
        )?;
    chart
        .configure_mesh()
        .x_desc("latency from intended send (us, log scale)")
        .y_desc("requests")
        .draw()?;
    chart.draw_series(counts.iter().enumerate().map(|(i, &c)| {
        let a = 10f64.powf(decade_lo + i as f64 / BINS_PER_DECADE);
        let b = 10f64.powf(decade_lo + (i + 1) as f64 / BINS_PER_DECADE);
        Rectangle::new([(a, 0), (b, c)], BLUE.mix(0.6).filled())
    }))?;
    let h = &report.hists.latency;
    if !h.is_empty() {
        let marks = [
            ("p50", 0.5, GREEN),
            ("p99", 0.99, RGBColor(230, 140, 0)),
            ("p99.9", 0.999, RED),
        ];
        for (name, q, color) in marks {
            let v = (h.value_at_quantile(q) as f64 / 1e3).clamp(x_lo, x_hi);
            chart
                .draw_series(LineSeries::new(
                    [(v, 0), (v, max_count)],
                    color.stroke_width(2),
                ))?
                .label(format!("{name} {v:.1} us"))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }

    // Over time.
    let t_max = samples
        .iter()
        .map(|s| s.at_s)
        .fold(0.0f32, f32::max)
        .max(report.window_s as f32);
    let mut chart = ChartBuilder::on(&bottom)
        .caption(
            "latency over time (dot = request, colour = client, red x = error)",
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(0f32..t_max, (x_lo..x_hi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("intended send time (s into the measured window)")
        .y_desc("latency (us, log)")
        .draw()?;
    // Thin a huge run to 200k dots: the picture is the same, the PNG stays quick.
    let stride = (samples.len() / 200_000).max(1);
    chart.draw_series(samples.iter().step_by(stride).filter(|s| s.ok).map(|s| {
        let color = CLIENT_COLORS[s.client as usize % CLIENT_COLORS.len()].mix(0.7);
        Circle::new((s.at_s, (s.latency_us as f64).max(x_lo)), 1, color.filled())
    }))?;
    chart.draw_series(
        samples
            .iter()
            .step_by(stride)
            .filter(|s| !s.ok)
            .map(|s| Cross::new((s.at_s, (s.latency_us as f64).max(x_lo)), 3, RED)),
    )?;
    root.present()?;
    Ok(())
}
