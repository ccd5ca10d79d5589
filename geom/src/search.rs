//! A translation grid search for rigid fits: local ICP keeps a body in the basin it starts in,
//! and a body with repeating structure (stairs, shelves, coils) or one the network misplaced
//! by more than that basin settles on the wrong copy. Scoring a grid of shifts of a subsample
//! first finds the starts worth refining.

use crate::refine::{IcpTarget, trimmed_mean};
use crate::transform::RigidTransform;

/// How a [`best_shifts`] search samples its grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiftGrid {
    /// Largest shift along each axis.
    pub radius: f32,
    /// Cells each way along each axis: (2 steps + 1)^3 cells, the zero shift left out.
    pub steps: u16,
    /// Points of the body scored per cell (an even subsample).
    pub sample_points: usize,
    /// How many of the best cells come back.
    pub starts: usize,
}

/// The [`ShiftGrid::starts`] starts `start` followed by a grid shift that place a subsample of
/// `body` best on `target` (trimmed mean distance to the nearest target point, nearest `keep`
/// share), best first. Empty when the grid or the body is.
pub fn best_shifts(
    body: &[[f32; 3]],
    target: &IcpTarget,
    start: &RigidTransform,
    grid: &ShiftGrid,
    keep: f64,
) -> Vec<RigidTransform> {
    if body.is_empty() || grid.steps == 0 || grid.radius <= 0.0 || grid.starts == 0 {
        return Vec::new();
    }
    let stride = (body.len() / grid.sample_points.max(1)).max(1);
    let sample: Vec<[f32; 3]> = body
        .iter()
        .step_by(stride)
        .map(|p| start.apply(*p))
        .collect();
    let steps = i32::from(grid.steps);
    let step = grid.radius / steps as f32;
    let mut distances = Vec::with_capacity(sample.len());
    let mut scored: Vec<([f32; 3], f32)> = Vec::new();
    for i in -steps..=steps {
        for j in -steps..=steps {
            for k in -steps..=steps {
                if (i, j, k) == (0, 0, 0) {
                    continue;
                }
                let shift = [i as f32 * step, j as f32 * step, k as f32 * step];
                distances.clear();
                distances.extend(sample.iter().map(|p| {
                    let q = [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]];
                    target.index.nearest(q).1.sqrt()
                }));
                scored.push((shift, trimmed_mean(&mut distances, keep)));
            }
        }
    }
    scored.sort_by(|a, b| a.1.total_cmp(&b.1));
    scored
        .iter()
        .take(grid.starts)
        .map(|(s, _)| {
            let shift = RigidTransform::new(
                nalgebra::UnitQuaternion::identity(),
                nalgebra::Vector3::new(f64::from(s[0]), f64::from(s[1]), f64::from(s[2])),
            );
            shift.compose(start)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_shapes::bumpy_blob;

    fn blob(n: usize) -> Vec<[f32; 3]> {
        bumpy_blob(n, [0.0; 3], 1.0, [1.0, 0.8, 0.6], [0.2, 0.1])
    }

    const GRID: ShiftGrid = ShiftGrid {
        radius: 0.5,
        steps: 5,
        sample_points: 128,
        starts: 3,
    };

    #[test]
    fn the_best_shift_is_the_one_that_moved_the_body() {
        let body = blob(600);
        let moved: Vec<[f32; 3]> = body
            .iter()
            .map(|p| [p[0] + 0.3, p[1], p[2] - 0.2])
            .collect();
        let target = IcpTarget::new(&moved, false);
        let starts = best_shifts(&body, &target, &RigidTransform::identity(), &GRID, 0.7);
        assert_eq!(starts.len(), 3);
        let t = starts[0].translation;
        assert!(
            (t.x - 0.3).abs() < 1e-5 && t.y.abs() < 1e-5 && (t.z + 0.2).abs() < 1e-5,
            "{t:?}"
        );
    }

    #[test]
    fn shifts_compose_with_the_start() {
        let body = blob(400);
        let start = RigidTransform::new(
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 0.5),
            nalgebra::Vector3::new(1.0, 0.0, 0.0),
        );
        let target_points: Vec<[f32; 3]> = start
            .apply_all(&body)
            .into_iter()
            .map(|p| [p[0], p[1] - 0.4, p[2]])
            .collect();
        let target = IcpTarget::new(&target_points, false);
        let best = best_shifts(&body, &target, &start, &GRID, 0.7)[0];
        let error = best
            .apply_all(&body)
            .iter()
            .zip(&target_points)
            .map(|(a, b)| crate::squared_distance(*a, *b).sqrt())
            .fold(0f32, f32::max);
        assert!(error < 1e-4, "{error}");
    }

    #[test]
    fn an_empty_grid_or_body_gives_no_starts() {
        let body = blob(50);
        let target = IcpTarget::new(&body, false);
        let none = ShiftGrid { steps: 0, ..GRID };
        let id = RigidTransform::identity();
        assert!(best_shifts(&body, &target, &id, &none, 0.7).is_empty());
        assert!(best_shifts(&[], &target, &id, &GRID, 0.7).is_empty());
    }
}
