//! Pictures of one evaluated pair, in the style of the paper's figures: a bird's-eye view (x-z)
//! and a front view (x-y) with the source in green, the target in blue and the source moved by
//! the prediction in red; below, the same two views of the moved source coloured by end-point
//! error (green = 0, yellow = 0.15 m, red >= 0.3 m, the outlier threshold).

use std::path::Path;

use plotters::prelude::*;

use crate::TrainError;

/// Error (metres) drawn fully red.
pub const ERROR_SATURATION: f32 = 0.3;

/// Green -> yellow -> red for `e` in [0, ERROR_SATURATION].
pub fn error_color(e: f32) -> [u8; 3] {
    let t = (e / ERROR_SATURATION).clamp(0.0, 1.0);
    if t < 0.5 {
        [(510.0 * t) as u8, 200, 0]
    } else {
        [255, (200.0 * (2.0 - 2.0 * t)) as u8, 0]
    }
}

fn plot_err(e: impl std::fmt::Display) -> TrainError {
    TrainError::Config(format!("drawing the picture: {e}"))
}

/// Axis ranges covering `clouds` in the two chosen coordinates, widened so that one metre has the
/// same length on both axes of a `w` x `h` pixel plot, except that a flat extent (a LiDAR sweep
/// seen from the front) is stretched up to 4x across so it stays readable.
fn ranges(clouds: &[&[[f32; 3]]], a: usize, b: usize, w: f32, h: f32) -> ((f32, f32), (f32, f32)) {
    let mut lo = [f32::INFINITY; 2];
    let mut hi = [f32::NEG_INFINITY; 2];
    for c in clouds {
        for p in c.iter() {
            for (k, axis) in [a, b].into_iter().enumerate() {
                if p[axis].is_finite() {
                    lo[k] = lo[k].min(p[axis]);
                    hi[k] = hi[k].max(p[axis]);
                }
            }
        }
    }
    if !lo[0].is_finite() {
        return ((-1.0, 1.0), (-1.0, 1.0));
    }
    let span = [(hi[0] - lo[0]).max(0.1), (hi[1] - lo[1]).max(0.1)];
    let (px, py) = (span[0] / w * 1.05, span[1] / h * 1.05);
    // Equal scale (both axes at the coarser metres-per-pixel), unless the other axis would then
    // fill less than a quarter of the panel: then it is stretched 4x.
    const MAX_STRETCH: f32 = 4.0;
    let coarse = px.max(py);
    let (px, py) = (
        if px * MAX_STRETCH < coarse {
            coarse / MAX_STRETCH
        } else {
            coarse
        },
        if py * MAX_STRETCH < coarse {
            coarse / MAX_STRETCH
        } else {
            coarse
        },
    );
    let centre = [(hi[0] + lo[0]) / 2.0, (hi[1] + lo[1]) / 2.0];
    let span = [px * w, py * h];
    (
        (centre[0] - span[0] / 2.0, centre[0] + span[0] / 2.0),
        (centre[1] - span[1] / 2.0, centre[1] + span[1] / 2.0),
    )
}

struct Layer<'a> {
    points: &'a [[f32; 3]],
    colors: Vec<RGBColor>,
}

/// One panel; its extent covers `extent` (source and target, so that all four panels show the
/// same region and a wildly wrong prediction does not shrink the clouds to a dot).
fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    layers: &[Layer<'_>],
    extent: &[&[[f32; 3]]],
    axes: (usize, usize),
    names: (&str, &str),
) -> Result<(), TrainError> {
    let (w, h) = area.dim_in_pixel();
    let (xr, yr) = ranges(extent, axes.0, axes.1, w as f32 - 70.0, h as f32 - 80.0);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(44)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc(names.0)
        .y_desc(names.1)
        .light_line_style(WHITE)
        .draw()
        .map_err(plot_err)?;
    for layer in layers {
        chart
            .draw_series(
                layer
                    .points
                    .iter()
                    .enumerate()
                    .filter(|(_, p)| {
                        (xr.0..=xr.1).contains(&p[axes.0]) && (yr.0..=yr.1).contains(&p[axes.1])
                    })
                    .map(|(i, p)| {
                        let c = layer.colors[i.min(layer.colors.len() - 1)];
                        Pixel::new((p[axes.0], p[axes.1]), c)
                    }),
            )
            .map_err(plot_err)?;
    }
    Ok(())
}

/// Writes the four-panel PNG for one pair.
pub fn draw_pair_picture(
    path: &Path,
    title: &str,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    moved: &[[f32; 3]],
    errors: &[f32],
) -> Result<(), TrainError> {
    let root = BitMapBackend::new(path, (1600, 1250)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let (head, body) = root.split_vertically(40);
    head.draw(&Text::new(
        title.to_string(),
        (10, 10),
        ("sans-serif", 20).into_font(),
    ))
    .map_err(plot_err)?;
    let panels = body.split_evenly((2, 2));
    let extent = [src, tgt];
    let green = RGBColor(0, 160, 0);
    let blue = RGBColor(0, 70, 230);
    let red = RGBColor(230, 0, 0);
    let clouds = [
        Layer {
            points: src,
            colors: vec![green],
        },
        Layer {
            points: tgt,
            colors: vec![blue],
        },
        Layer {
            points: moved,
            colors: vec![red],
        },
    ];
    let err_colors: Vec<RGBColor> = errors
        .iter()
        .map(|&e| {
            let [r, g, b] = error_color(e);
            RGBColor(r, g, b)
        })
        .collect();
    let errs = [Layer {
        points: moved,
        colors: err_colors,
    }];
    draw_panel(
        &panels[0],
        "bird's-eye: source green, target blue, source + flow red",
        &clouds,
        &extent,
        (0, 2),
        ("x (m)", "z (m, forward)"),
    )?;
    draw_panel(
        &panels[1],
        "front: source green, target blue, source + flow red",
        &clouds,
        &extent,
        (0, 1),
        ("x (m)", "y (m, up)"),
    )?;
    draw_panel(
        &panels[2],
        "bird's-eye: end-point error, green 0 / yellow 0.15 / red >= 0.3 m",
        &errs,
        &extent,
        (0, 2),
        ("x (m)", "z (m, forward)"),
    )?;
    draw_panel(
        &panels[3],
        "front: end-point error, green 0 / yellow 0.15 / red >= 0.3 m",
        &errs,
        &extent,
        (0, 1),
        ("x (m)", "y (m, up)"),
    )?;
    root.present().map_err(plot_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_colors_run_green_to_red() {
        assert_eq!(error_color(0.0), [0, 200, 0]);
        assert_eq!(error_color(1.0), [255, 0, 0]);
        let mid = error_color(0.15);
        assert!(mid[0] > 200 && mid[1] > 150);
    }

    #[test]
    fn ranges_have_equal_scale() {
        let c: Vec<[f32; 3]> = vec![[0.0, 0.0, 0.0], [10.0, 3.0, 2.0]];
        let ((x0, x1), (y0, y1)) = ranges(&[&c], 0, 1, 400.0, 200.0);
        assert!(((x1 - x0) / 400.0 - (y1 - y0) / 200.0).abs() < 1e-5);
        assert!(x0 <= 0.0 && x1 >= 10.0 && y0 <= 0.0 && y1 >= 1.0);
        // 10 m by 0.5 m in a square panel: the flat axis is stretched 4x, not to fill.
        let flat: Vec<[f32; 3]> = vec![[0.0, 0.0, 0.0], [10.0, 0.0, 0.5]];
        let ((x0, x1), (y0, y1)) = ranges(&[&flat], 0, 2, 300.0, 300.0);
        assert!(((x1 - x0) / (y1 - y0) - 4.0).abs() < 1e-4);
    }
}
