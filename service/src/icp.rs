//! The classical estimator: rigid point-to-point ICP (rcp-geom: kiddo matching + Kabsch).
//! Flow is the rigid motion applied to every source point, so it is exact for rigid scenes and a
//! baseline otherwise.
//!
//! The request's iteration count keeps the protocol's meaning: 0 = initial estimate only (here
//! the centroid alignment), anything else = refine until ICP converges or reaches
//! `max_iterations` (the RCP refinement count does not translate into ICP steps).

use std::time::Duration;

use rcp_geom::nalgebra::{UnitQuaternion, Vector3};
use rcp_geom::{IcpParams, KnnIndex, RigidTransform, icp_with_index};

use crate::estimator::{Estimate, Estimator, EstimatorError, timed};

/// Operator settings of the ICP estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpSettings {
    /// Upper bound on ICP alternations per request.
    pub max_iterations: usize,
    /// Convergence threshold (metres of motion per update).
    pub tolerance: f64,
    /// Pairs farther apart than this are ignored (metres); infinity uses all.
    pub max_correspondence_distance: f32,
}

impl Default for IcpSettings {
    fn default() -> Self {
        IcpSettings {
            max_iterations: 50,
            tolerance: 1e-6,
            max_correspondence_distance: f32::INFINITY,
        }
    }
}

pub struct IcpEstimator {
    settings: IcpSettings,
}

impl IcpEstimator {
    pub fn new(settings: IcpSettings) -> Self {
        IcpEstimator { settings }
    }

    fn register(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
    ) -> Result<Estimate, EstimatorError> {
        let (prepared, preprocess) = timed(|| {
            let initial = centroid_alignment(source, target);
            let index = (iterations > 0).then(|| KnnIndex::new(target));
            (initial, index)
        });
        let (initial, index) = prepared;
        let Some(index) = index else {
            return Ok(Estimate {
                transform: Some(initial),
                iterations: 0,
                residual: None,
                preprocess,
                model: Duration::ZERO,
                refined: false,
                starts_agreed: false,
                cut_doubted: false,
            });
        };
        let params = IcpParams {
            max_iterations: self.settings.max_iterations,
            tolerance: self.settings.tolerance,
            max_correspondence_distance: self.settings.max_correspondence_distance,
            initial,
        };
        let (result, model) = timed(|| icp_with_index(source, &index, target, &params));
        let result = result.map_err(|e| EstimatorError(format!("ICP failed: {e}")))?;
        Ok(Estimate {
            transform: Some(result.transform),
            iterations: result.iterations as u32,
            residual: Some(result.rmse),
            preprocess,
            model,
            refined: false,
            starts_agreed: false,
            cut_doubted: false,
        })
    }
}

/// Pure translation moving the source centroid onto the target centroid.
fn centroid_alignment(source: &[[f32; 3]], target: &[[f32; 3]]) -> RigidTransform {
    let centroid = |points: &[[f32; 3]]| {
        let sum = points.iter().fold(Vector3::zeros(), |acc, p| {
            acc + Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
        });
        sum / points.len().max(1) as f64
    };
    RigidTransform::new(
        UnitQuaternion::identity(),
        centroid(target) - centroid(source),
    )
}

impl Estimator for IcpEstimator {
    fn name(&self) -> &'static str {
        "icp"
    }

    fn flow(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        _refine: bool,
        out: &mut [[f32; 3]],
    ) -> Result<Estimate, EstimatorError> {
        let mut estimate = self.register(source, target, iterations)?;
        let transform = estimate.transform.expect("ICP always yields a transform");
        let (_, apply) = timed(|| {
            for (o, s) in out.iter_mut().zip(source) {
                let m = transform.apply(*s);
                *o = [m[0] - s[0], m[1] - s[1], m[2] - s[2]];
            }
        });
        estimate.model += apply;
        Ok(estimate)
    }

    fn pose(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        _refine: bool,
    ) -> Result<Estimate, EstimatorError> {
        self.register(source, target, iterations)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::warm_up_pair;

    fn moved(points: &[[f32; 3]], t: &RigidTransform) -> Vec<[f32; 3]> {
        points.iter().map(|p| t.apply(*p)).collect()
    }

    fn truth() -> RigidTransform {
        RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.04, -0.03, 0.05),
            Vector3::new(0.2, -0.1, 0.15),
        )
    }

    #[test]
    fn recovers_a_known_rigid_motion_and_its_flow() {
        // Stretched so the shape has no rotational symmetry for ICP to slide along.
        let source: Vec<[f32; 3]> = warm_up_pair(1024)
            .0
            .iter()
            .map(|p| [1.6 * p[0], p[1], 0.7 * p[2] + 0.2 * p[1] * p[1]])
            .collect();
        let truth = truth();
        let target = moved(&source, &truth);
        let est = IcpEstimator::new(IcpSettings::default());
        let mut flow = vec![[0.0; 3]; source.len()];
        let e = est.flow(&source, &target, 7, true, &mut flow).unwrap();
        let t = e.transform.unwrap();
        assert!(t.rotation.angle_to(&truth.rotation).to_degrees() < 0.1);
        assert!((t.translation - truth.translation).norm() < 1e-3);
        let worst = source
            .iter()
            .zip(&flow)
            .map(|(s, f)| {
                let m = truth.apply(*s);
                ((s[0] + f[0] - m[0]).powi(2)
                    + (s[1] + f[1] - m[1]).powi(2)
                    + (s[2] + f[2] - m[2]).powi(2))
                .sqrt()
            })
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "worst end-point error {worst}");
    }

    #[test]
    fn zero_iterations_is_the_centroid_alignment() {
        let source = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let target: Vec<[f32; 3]> = source.iter().map(|p| [p[0] + 2.0, p[1], p[2]]).collect();
        let e = IcpEstimator::new(IcpSettings::default())
            .pose(&source, &target, 0, true)
            .unwrap();
        assert_eq!(e.iterations, 0);
        assert!((e.transform.unwrap().translation - Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn too_few_points_is_an_error_not_a_panic() {
        let e = IcpEstimator::new(IcpSettings::default())
            .pose(&[[0.0; 3]], &[[1.0; 3]], 7, true)
            .unwrap_err();
        assert!(e.0.contains("too few points"), "{e}");
    }
}
