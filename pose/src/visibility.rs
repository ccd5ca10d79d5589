//! A visibility cost for partial clouds: each cloud of the protocol is a planar crop of the
//! shape, so at the true pose every moved-source point that lies inside the target's hull has
//! a target point next to it, and every target point inside the moved source's hull has a
//! source point next to it. A pose slid one step along a repeating shape (stairs, shelves) or
//! turned onto a near symmetry fits the overlap as well but leaves points inside the other
//! cloud's hull with nothing there, which the trimmed cost cannot see: it averages only the
//! nearest matches.

use rcp_geom::nalgebra::Vector3;
use rcp_geom::{KnnIndex, RigidTransform};
use std::sync::LazyLock;

/// Directions of the support polytope that stands for a cloud's hull.
const HULL_DIRECTIONS: usize = 256;

/// How deep inside the other cloud's hull a point must lie to count. The protocol's noise
/// (sigma 0.01, clipped at 0.05) pushes the hull's planes out, so a crop's edge lies about
/// that much inside them; the end face of a slid shape lies right at the edge. Session 11
/// (four selection splits, 210 pairs, with [`crate::estimator::VISIBILITY_WEIGHT`] 1.0):
/// 0.05 gave Error(t) 0.0154, 0.02 0.0130 (Error(R) 2.09 deg both).
pub const HULL_MARGIN: f32 = 0.02;

/// How far from every point of the other cloud a point inside its hull must lie to count as
/// unexplained: about twice the spacing of 2048 points on a unit-sized shape plus noise.
pub const UNEXPLAINED_DISTANCE: f32 = 0.08;

/// A cloud's hull, as the polytope bounded by its support planes along fixed directions (an
/// outer approximation of the convex hull), and the cloud's index.
pub struct Hull<'a> {
    directions: &'a [Vector3<f32>],
    support: Vec<f32>,
    index: &'a KnnIndex,
}

/// [`HULL_DIRECTIONS`] directions spread evenly over the sphere (a Fibonacci lattice), built
/// once: every refinement probes its hulls along the same directions.
pub fn hull_directions() -> &'static [Vector3<f32>] {
    static DIRECTIONS: LazyLock<Vec<Vector3<f32>>> = LazyLock::new(|| {
        rcp_geom::fibonacci_sphere(HULL_DIRECTIONS)
            .into_iter()
            .map(Vector3::from)
            .collect()
    });
    &DIRECTIONS
}

impl<'a> Hull<'a> {
    /// The hull of `points` (indexed by `index`) along `directions`.
    pub fn new(points: &[[f32; 3]], index: &'a KnnIndex, directions: &'a [Vector3<f32>]) -> Self {
        let support = directions
            .iter()
            .map(|d| {
                points
                    .iter()
                    .map(|p| d.x * p[0] + d.y * p[1] + d.z * p[2])
                    .fold(f32::MIN, f32::max)
            })
            .collect();
        Self {
            directions,
            support,
            index,
        }
    }

    /// How deep `p` lies inside the hull (negative outside).
    pub fn depth(&self, p: [f32; 3]) -> f32 {
        self.directions
            .iter()
            .zip(&self.support)
            .map(|(d, h)| h - (d.x * p[0] + d.y * p[1] + d.z * p[2]))
            .fold(f32::MAX, f32::min)
    }

    /// Share of `points` that lie [`HULL_MARGIN`] inside the hull and farther than
    /// [`UNEXPLAINED_DISTANCE`] from every point of the hull's cloud.
    pub fn unexplained_share(&self, points: impl ExactSizeIterator<Item = [f32; 3]>) -> f32 {
        let n = points.len().max(1);
        let far = UNEXPLAINED_DISTANCE * UNEXPLAINED_DISTANCE;
        let bad = points
            .filter(|p| self.depth(*p) > HULL_MARGIN && self.index.nearest(*p).1 > far)
            .count();
        bad as f32 / n as f32
    }
}

/// The visibility cost of `pose` (source onto target): the share of moved-source points
/// unexplained by the target's hull plus the share of target points unexplained by the moved
/// source's hull (measured in the source's frame).
pub fn unexplained(
    src: &[[f32; 3]],
    src_hull: &Hull,
    tgt: &[[f32; 3]],
    tgt_hull: &Hull,
    pose: &RigidTransform,
) -> f32 {
    let back = pose.inverse();
    tgt_hull.unexplained_share(src.iter().map(|p| pose.apply(*p)))
        + src_hull.unexplained_share(tgt.iter().map(|q| back.apply(*q)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rcp_geom::nalgebra::UnitQuaternion;

    /// A box's surface, `n` points per face side.
    fn box_surface(size: [f32; 3], n: usize) -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        let t = |i: usize| i as f32 / (n - 1) as f32;
        for i in 0..n {
            for j in 0..n {
                let (a, b) = (t(i), t(j));
                for side in [0.0, 1.0] {
                    pts.push([side * size[0], a * size[1], b * size[2]]);
                    pts.push([a * size[0], side * size[1], b * size[2]]);
                    pts.push([a * size[0], b * size[1], side * size[2]]);
                }
            }
        }
        pts
    }

    #[test]
    fn depth_is_positive_inside_and_negative_outside() {
        let cloud = box_surface([1.0, 1.0, 1.0], 12);
        let index = KnnIndex::new(&cloud);
        let dirs = hull_directions();
        let hull = Hull::new(&cloud, &index, dirs);
        // the polytope holds the cube, a little larger: no direction is exactly an axis
        let centre = hull.depth([0.5, 0.5, 0.5]);
        assert!((0.5..0.55).contains(&centre), "{centre}");
        assert!(hull.depth([1.3, 0.5, 0.5]) < -0.2);
    }

    /// Two crops of a long box, overlapping in the middle, the target's cut slanted: at the
    /// true pose nothing is unexplained; slid along the box (which the trimmed cost does not
    /// mind: walls match walls), the source's end face lands partly inside the target's hull
    /// with nothing there.
    #[test]
    fn a_pose_slid_along_a_long_box_leaves_points_unexplained() {
        let shape = box_surface([3.0, 0.6, 0.6], 40);
        let src: Vec<[f32; 3]> = shape.iter().copied().filter(|p| p[0] <= 2.0).collect();
        let tgt: Vec<[f32; 3]> = shape
            .iter()
            .copied()
            .filter(|p| p[0] - 0.5 * p[1] >= 1.0)
            .collect();
        let (si, ti) = (KnnIndex::new(&src), KnnIndex::new(&tgt));
        let dirs = hull_directions();
        let (sh, th) = (Hull::new(&src, &si, dirs), Hull::new(&tgt, &ti, dirs));
        let truth = RigidTransform::identity();
        let at_truth = unexplained(&src, &sh, &tgt, &th, &truth);
        assert!(at_truth < 0.005, "{at_truth}");
        let slid = RigidTransform::new(UnitQuaternion::identity(), Vector3::new(1.2, 0.0, 0.0));
        let at_slid = unexplained(&src, &sh, &tgt, &th, &slid);
        assert!(at_slid > 0.03, "{at_slid}");
    }
}
