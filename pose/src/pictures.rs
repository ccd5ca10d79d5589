//! One PNG per evaluated pair: front (x-y) and top (x-z) views of the source (green), the
//! target (blue) and the source moved by the predicted pose (red). A good registration shows
//! red lying on blue. No text is drawn (no font dependency at run time).

use crate::weights::PoseError;
use plotters::prelude::*;
use rcp_geom::RigidTransform;
use rcp_io::PosePair;
use std::path::Path;

fn plot_err(e: impl std::fmt::Display) -> PoseError {
    PoseError::Input(format!("drawing the picture: {e}"))
}

pub const SOURCE: RGBColor = RGBColor(40, 170, 60);
pub const TARGET: RGBColor = RGBColor(40, 80, 220);
pub const MOVED: RGBColor = RGBColor(220, 40, 40);

/// Draws `path` (PNG, 1200 x 600).
pub fn draw_pair(path: &Path, pair: &PosePair, pred: &RigidTransform) -> Result<(), PoseError> {
    let moved = pred.apply_all(&pair.src);
    let root = BitMapBackend::new(path, (1200, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let panels = root.split_evenly((1, 2));
    let clouds: [(&[[f32; 3]], RGBColor); 3] =
        [(&pair.src, SOURCE), (&pair.tgt, TARGET), (&moved, MOVED)];
    // one square range for both views: everything the protocol makes fits in +-2
    let mut r = 0f32;
    for (c, _) in &clouds {
        for p in c.iter() {
            r = r.max(p.iter().fold(0f32, |a, v| a.max(v.abs())));
        }
    }
    let r = r.clamp(0.1, 10.0) * 1.05;
    for (panel, (a, b)) in panels.iter().zip([(0usize, 1usize), (0, 2)]) {
        let mut chart = ChartBuilder::on(panel)
            .margin(10)
            .build_cartesian_2d(-r..r, -r..r)
            .map_err(plot_err)?;
        for (c, col) in &clouds {
            chart
                .draw_series(
                    c.iter()
                        .map(|p| Circle::new((p[a], p[b]), 2, col.mix(0.7).filled())),
                )
                .map_err(plot_err)?;
        }
        panel
            .draw(&Rectangle::new(
                [(0, 0), (599, 599)],
                ShapeStyle::from(&BLACK.mix(0.3)).stroke_width(1),
            ))
            .map_err(plot_err)?;
    }
    root.present().map_err(plot_err)?;
    Ok(())
}
