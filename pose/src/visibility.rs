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
    static DIRECTIONS: LazyLock<Vec<Vector3<f32>>> =
        LazyLock::new(|| sphere_directions(HULL_DIRECTIONS));
    &DIRECTIONS
}

/// Directions that the second search's [`Hulls::uncut`] tries as the normal of the other
/// crop's cut. A cut tilted by the spacing of the directions (about 9 degrees here) misplaces the points
/// far along it, which adds a few thousandths to every pose alike: enough to rank poses by.
pub const CUT_DIRECTIONS: usize = 512;

/// Directions of the one [`Hulls::uncut`] that decides whether the first search's answer is doubted
/// ([`crate::estimator::CUT_DOUBT`]): about 4.5 degrees apart. Session 12, 20 training pairs
/// (seeds 600-619) answered right from the identity: 512 directions gave up to 0.0091 (7 over
/// the doubt), 1024 up to 0.0014 and 4096 0 on every pair.
pub const CUT_CHECK_DIRECTIONS: usize = 2048;

/// [`CUT_DIRECTIONS`] directions spread evenly over the sphere, built once.
pub fn cut_directions() -> &'static [Vector3<f32>] {
    static DIRECTIONS: LazyLock<Vec<Vector3<f32>>> =
        LazyLock::new(|| sphere_directions(CUT_DIRECTIONS));
    &DIRECTIONS
}

/// [`CUT_CHECK_DIRECTIONS`] directions spread evenly over the sphere, built once.
pub fn cut_check_directions() -> &'static [Vector3<f32>] {
    static DIRECTIONS: LazyLock<Vec<Vector3<f32>>> =
        LazyLock::new(|| sphere_directions(CUT_CHECK_DIRECTIONS));
    &DIRECTIONS
}

/// `n` directions spread evenly over the sphere (a Fibonacci lattice).
fn sphere_directions(n: usize) -> Vec<Vector3<f32>> {
    rcp_geom::fibonacci_sphere(n)
        .into_iter()
        .map(Vector3::from)
        .collect()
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
    pub fn unexplained_share(&self, points: &[[f32; 3]]) -> f32 {
        let n = points.len().max(1);
        let far = UNEXPLAINED_DISTANCE * UNEXPLAINED_DISTANCE;
        let bad = points
            .iter()
            .filter(|p| self.depth(**p) > HULL_MARGIN && self.index.nearest(**p).1 > far)
            .count();
        bad as f32 / n as f32
    }

    /// Share of `points` that lie farther than [`UNEXPLAINED_DISTANCE`] from every point of the
    /// hull's cloud and not beyond one support plane of the hull (by more than `-CUT_MARGIN`),
    /// the plane chosen to leave the fewest such points: at the true pose the points of one
    /// crop that the other lacks all lie beyond the other's single cut.
    pub fn uncut_share(&self, points: &[[f32; 3]]) -> f32 {
        let n = points.len().max(1);
        let far = UNEXPLAINED_DISTANCE * UNEXPLAINED_DISTANCE;
        let unmatched: Vec<&[f32; 3]> = points
            .iter()
            .filter(|p| self.index.nearest(**p).1 > far)
            .collect();
        if unmatched.is_empty() {
            return 0.0;
        }
        let beyond = self
            .directions
            .iter()
            .zip(&self.support)
            .map(|(d, h)| {
                unmatched
                    .iter()
                    .filter(|p| d.x * p[0] + d.y * p[1] + d.z * p[2] > h - CUT_MARGIN)
                    .count()
            })
            .max()
            .unwrap_or(0);
        (unmatched.len() - beyond) as f32 / n as f32
    }
}

/// How far inside a cloud's support plane a point of the other crop may lie and still count as
/// cut off by it.
pub const CUT_MARGIN: f32 = 0.05;

/// Both clouds of a pair with their hulls along the same directions, for the costs that judge
/// a pose by each cloud against the other.
pub struct Hulls<'a> {
    src: &'a [[f32; 3]],
    src_hull: Hull<'a>,
    tgt: &'a [[f32; 3]],
    tgt_hull: Hull<'a>,
}

impl<'a> Hulls<'a> {
    /// The hulls of `src` and `tgt` (indexed by `src_index`, `tgt_index`) along `directions`.
    pub fn new(
        src: &'a [[f32; 3]],
        src_index: &'a KnnIndex,
        tgt: &'a [[f32; 3]],
        tgt_index: &'a KnnIndex,
        directions: &'a [Vector3<f32>],
    ) -> Self {
        Self {
            src,
            src_hull: Hull::new(src, src_index, directions),
            tgt,
            tgt_hull: Hull::new(tgt, tgt_index, directions),
        }
    }

    /// The visibility cost of `pose` (source onto target): the share of moved-source points
    /// unexplained by the target's hull plus the share of target points unexplained by the
    /// moved source's hull.
    pub fn unexplained(&self, pose: &RigidTransform) -> f32 {
        self.both_ways(pose, Hull::unexplained_share)
    }

    /// The cut cost of `pose`: [`Hull::uncut_share`] of the moved source against the target's
    /// hull plus that of the target against the moved source's hull.
    pub fn uncut(&self, pose: &RigidTransform) -> f32 {
        self.both_ways(pose, Hull::uncut_share)
    }

    /// `share` of the moved source against the target's hull plus `share` of the target, moved
    /// back into the source's frame, against the source's hull.
    fn both_ways(&self, pose: &RigidTransform, share: fn(&Hull<'a>, &[[f32; 3]]) -> f32) -> f32 {
        share(&self.tgt_hull, &pose.apply_all(self.src))
            + share(&self.src_hull, &pose.inverse().apply_all(self.tgt))
    }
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
        let hulls = Hulls::new(&src, &si, &tgt, &ti, hull_directions());
        let truth = RigidTransform::identity();
        let at_truth = hulls.unexplained(&truth);
        assert!(at_truth < 0.005, "{at_truth}");
        let slid = RigidTransform::new(UnitQuaternion::identity(), Vector3::new(1.2, 0.0, 0.0));
        let at_slid = hulls.unexplained(&slid);
        assert!(at_slid > 0.03, "{at_slid}");
    }

    /// At the true pose the points of each crop that the other lacks lie beyond the other's
    /// single cut, and nothing is uncut; a target that lacks both ends of the source (no
    /// crop by one plane does that) leaves the smaller end uncut.
    #[test]
    fn points_missing_on_both_sides_of_the_other_crop_are_uncut() {
        let shape = box_surface([3.0, 0.6, 0.6], 40);
        let dirs = hull_directions();
        let crop = |keep: &dyn Fn(&[f32; 3]) -> bool| -> Vec<[f32; 3]> {
            shape.iter().copied().filter(|p| keep(p)).collect()
        };
        let src = crop(&|p| p[0] <= 2.0);
        let tgt = crop(&|p| p[0] - 0.5 * p[1] >= 1.0);
        let (si, ti) = (KnnIndex::new(&src), KnnIndex::new(&tgt));
        let truth = RigidTransform::identity();
        let at_truth = Hulls::new(&src, &si, &tgt, &ti, dirs).uncut(&truth);
        assert!(at_truth < 0.002, "{at_truth}");

        let long = crop(&|p| p[0] <= 2.7);
        let middle = crop(&|p| (1.0..=2.0).contains(&p[0]));
        let (li, mi) = (KnnIndex::new(&long), KnnIndex::new(&middle));
        let both_sides = Hulls::new(&long, &li, &middle, &mi, dirs).uncut(&truth);
        // the end beyond x = 2 (0.7 long) is the smaller of the two the middle lacks
        let smaller_end = long
            .iter()
            .filter(|p| p[0] > 2.0 + UNEXPLAINED_DISTANCE)
            .count();
        let expected = smaller_end as f32 / long.len() as f32;
        assert!(
            (both_sides - expected).abs() < 0.25 * expected,
            "{both_sides} against {expected}"
        );
    }
}
