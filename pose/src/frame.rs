//! The frame of the clouds the network was trained on, and pairs brought into it.
//!
//! The pose network and the refinement's constants (the 0.08 cut distance, the ±0.5 shift
//! grids, the trimmed fits) belong to the protocol's clouds: objects in the unit sphere, the
//! source near the origin. A client's clouds are in its own units and places: a car crop of
//! radius 2.5 m at 30 m from the sensor, or a part of 5 cm. Measured without the frame on 30
//! validation pairs (seed 3000000, 7 iterations, served refinement) scaled about the origin,
//! Error(R) / Error(t) in the pair's units: as simulated 0.50 deg / 0.0026; x10 20.0 deg / 1.35
//! (median 0.46 deg); x0.1 0.60 deg / 0.0003 with the network alone at 75.5 deg (13.7
//! unscaled). In the frame both scaled sets give 0.50 deg (the network alone 13.5).
//!
//! The radius is the farthest point's, so a single outlier far from the object shrinks the
//! frame; the bounds are a step (a source of radius 1.49 stays, 1.51 is scaled to 1).
//!
//! [`InputFrame::for_source`] leaves a pair whose source looks like the protocol's untouched,
//! so those requests are computed exactly as before. Any other pair is moved so that the
//! source's centroid is at the origin and scaled so that the source's radius about it is
//! [`FRAME_RADIUS`]; the pose found there is mapped back ([`InputFrame::pose_out`]). Both
//! clouds get the same map, so the motion between them stays rigid and its rotation is the
//! same in both frames.

use rcp_geom::RigidTransform;
use rcp_geom::nalgebra::Vector3;
use std::borrow::Cow;

/// Sources whose centroid lies at most this far from the origin can be left as they are.
/// The protocol's sources (crops of shapes centred in the unit sphere) lie within 0.32 of it
/// (300 training pairs) and 0.38 (30 validation pairs).
pub const TRAINED_CENTROID_MAX: f64 = 0.5;

/// Radii of the source about its centroid (farthest point) that can be left as they are. The
/// protocol's sources span 0.75-1.28 (300 training pairs) and 0.35-1.37 (30 validation pairs).
pub const TRAINED_RADIUS_RANGE: (f64, f64) = (0.3, 1.5);

/// The source's radius about its centroid after a pair is moved into the frame: the median
/// of the protocol's (1.03 over 300 training pairs).
pub const FRAME_RADIUS: f64 = 1.0;

/// A source radius below this cannot be scaled: the pair is only moved.
const SMALLEST_SCALABLE_RADIUS: f64 = 1e-6;

/// A cloud in a frame: the caller's own points where the frame leaves them.
pub type Cloud<'a> = Cow<'a, [[f32; 3]]>;

/// The map x -> (x - centre) / scale that both clouds of a pair go through.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InputFrame {
    centre: Vector3<f64>,
    scale: f64,
}

impl InputFrame {
    /// The frame that leaves every point where it is.
    pub fn identity() -> Self {
        Self {
            centre: Vector3::zeros(),
            scale: 1.0,
        }
    }

    /// The identity for a source like the protocol's ([`TRAINED_CENTROID_MAX`],
    /// [`TRAINED_RADIUS_RANGE`]); otherwise the source's centroid moved to the origin and its
    /// radius scaled to [`FRAME_RADIUS`]. Empty or non-finite clouds get the identity, so that
    /// the estimator's own checks name the problem.
    pub fn for_source(src: &[[f32; 3]]) -> Self {
        if src.is_empty() {
            return Self::identity();
        }
        let centre = crate::estimator::mean_point(src);
        let radius = src
            .iter()
            .map(|p| (point(p) - centre).norm())
            .fold(0.0, f64::max);
        if !(centre.iter().all(|c| c.is_finite()) && radius.is_finite()) {
            return Self::identity();
        }
        let (lo, hi) = TRAINED_RADIUS_RANGE;
        if centre.norm() <= TRAINED_CENTROID_MAX && (lo..=hi).contains(&radius) {
            return Self::identity();
        }
        let scale = if radius < SMALLEST_SCALABLE_RADIUS {
            1.0
        } else {
            radius / FRAME_RADIUS
        };
        Self { centre, scale }
    }

    pub fn is_identity(&self) -> bool {
        *self == Self::identity()
    }

    /// The factor by which the frame shrinks the clouds (1 = none).
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// The frame of `src` ([`Self::for_source`]) with both clouds in it.
    pub fn pair_in<'a>(src: &'a [[f32; 3]], tgt: &'a [[f32; 3]]) -> (Self, Cloud<'a>, Cloud<'a>) {
        let frame = Self::for_source(src);
        let (src, tgt) = frame.clouds_in(src, tgt);
        (frame, src, tgt)
    }

    /// Both clouds in the frame; borrowed as they are when the frame is the identity.
    pub fn clouds_in<'a>(
        &self,
        src: &'a [[f32; 3]],
        tgt: &'a [[f32; 3]],
    ) -> (Cloud<'a>, Cloud<'a>) {
        if self.is_identity() {
            return (Cow::Borrowed(src), Cow::Borrowed(tgt));
        }
        (
            Cow::Owned(self.points_in(src)),
            Cow::Owned(self.points_in(tgt)),
        )
    }

    /// `points` in the frame.
    pub fn points_in(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        points
            .iter()
            .map(|p| {
                let q = (point(p) - self.centre) / self.scale;
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect()
    }

    /// A motion of the caller's clouds as the same motion of the clouds in the frame.
    pub fn pose_in(&self, pose: &RigidTransform) -> RigidTransform {
        if self.is_identity() {
            return *pose;
        }
        let r = pose.rotation;
        RigidTransform::new(
            r,
            (pose.translation + r * self.centre - self.centre) / self.scale,
        )
    }

    /// A motion of the clouds in the frame as the same motion of the caller's clouds.
    pub fn pose_out(&self, pose: &RigidTransform) -> RigidTransform {
        if self.is_identity() {
            return *pose;
        }
        let r = pose.rotation;
        RigidTransform::new(
            r,
            pose.translation * self.scale + self.centre - r * self.centre,
        )
    }
}

fn point(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rcp_geom::nalgebra::UnitQuaternion;

    fn close(a: [f32; 3], b: [f32; 3], tol: f32) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    fn sphere_points(n: usize, radius: f32, centre: [f32; 3]) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let phi = i as f32 * 2.399_963;
                let r = (1.0 - z * z).sqrt();
                [
                    centre[0] + radius * r * phi.cos(),
                    centre[1] + radius * r * phi.sin(),
                    centre[2] + radius * z,
                ]
            })
            .collect()
    }

    #[test]
    fn protocol_pairs_are_left_as_they_are() {
        for seed in 0..20 {
            let pair = crate::generate_pose_pair(rcp_sim::ShapeSplit::Validation, seed);
            assert!(
                InputFrame::for_source(&pair.src).is_identity(),
                "validation pair {seed}"
            );
        }
    }

    #[test]
    fn far_or_large_or_small_sources_are_centred_and_scaled_to_the_frame_radius() {
        for (radius, centre) in [
            (1.0, [30.0, -4.0, 1.0]),
            (2.5, [0.0; 3]),
            (0.05, [0.0, 0.01, 0.0]),
        ] {
            let src = sphere_points(500, radius, centre);
            let frame = InputFrame::for_source(&src);
            assert!(!frame.is_identity(), "radius {radius} at {centre:?}");
            let moved = frame.points_in(&src);
            let mean = moved
                .iter()
                .fold([0.0f32; 3], |a, p| [a[0] + p[0], a[1] + p[1], a[2] + p[2]]);
            let n = moved.len() as f32;
            assert!(close(mean.map(|m| m / n), [0.0; 3], 1e-4), "{mean:?}");
            let far = moved
                .iter()
                .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
                .fold(0.0, f32::max);
            assert!((far as f64 - FRAME_RADIUS).abs() < 1e-4, "radius {far}");
        }
    }

    #[test]
    fn a_pose_found_in_the_frame_moves_the_callers_clouds_the_same_way() {
        let src = sphere_points(200, 3.0, [12.0, 5.0, -2.0]);
        let frame = InputFrame::for_source(&src);
        let pose = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.3, -0.2, 0.5),
            Vector3::new(1.5, -0.7, 2.0),
        );
        // the frame of the moved source is the moved frame of the source
        let in_frame = frame.pose_in(&pose);
        let moved_in_frame = in_frame.apply_all(&frame.points_in(&src));
        let frame_of_moved = frame.points_in(&pose.apply_all(&src));
        for (a, b) in moved_in_frame.iter().zip(&frame_of_moved) {
            assert!(close(*a, *b, 1e-5), "{a:?} {b:?}");
        }
        let back = frame.pose_out(&in_frame);
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-12);
        assert!((back.translation - pose.translation).norm() < 1e-9);
    }

    #[test]
    fn a_single_repeated_point_is_moved_but_not_scaled() {
        let src = vec![[7.0, 7.0, 7.0]; 64];
        let frame = InputFrame::for_source(&src);
        assert_eq!(frame.scale(), 1.0);
        assert!(
            frame
                .points_in(&src)
                .iter()
                .all(|p| close(*p, [0.0; 3], 1e-6))
        );
    }

    #[test]
    fn non_finite_sources_are_left_to_the_estimators_checks() {
        let mut src = sphere_points(100, 4.0, [0.0; 3]);
        src[3][1] = f32::NAN;
        assert!(InputFrame::for_source(&src).is_identity());
        assert!(InputFrame::for_source(&[]).is_identity());
    }
}
