//! The RCP network as a daemon estimator: `rcp_model::RcpFlowEstimator` answers flow requests,
//! `rcp_pose::RcpPoseEstimator` (the paper's registration variant) answers pose requests. Both
//! keep their weights warm for the daemon's lifetime; the request chooses the iteration count.
//!
//! The shipped weights are compiled into the binary so `rcpd --estimator rcp` works from any
//! directory; `--weights` / `--pose-weights` replace them.

use std::path::{Path, PathBuf};

use rcp_geom::{PatchRefineParams, refine_flow_by_patches};
use rcp_model::RcpFlowEstimator;
use rcp_pose::RcpPoseEstimator;
use rcp_pose::estimator::SearchPath;

use crate::estimator::{Estimate, Estimator, EstimatorError, EstimatorOptions, PoseRefine, timed};

// The wire's limits and the network's are written twice (rcp-model knows nothing of the
// protocol); these keep them equal.
const _: () = assert!(rcp_model::MAX_ITERATIONS == rcp_proto::MAX_ITERATIONS as usize);
const _: () = assert!(rcp_model::MAX_POINTS == rcp_proto::DEFAULT_MAX_POINTS as usize);

/// `weights/rcp-flow.safetensors` as committed when this binary was built.
pub static SHIPPED_FLOW_WEIGHTS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../weights/rcp-flow.safetensors"
));

/// `weights/rcp-pose.safetensors` as committed when this binary was built.
pub static SHIPPED_POSE_WEIGHTS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../weights/rcp-pose.safetensors"
));

/// Why the RCP estimator could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum RcpLoadError {
    #[error("scene-flow weights ({origin}): {source}")]
    Flow {
        origin: String,
        source: rcp_model::ModelError,
    },
    #[error("pose weights ({origin}): {source}")]
    Pose {
        origin: String,
        source: rcp_pose::PoseError,
    },
}

pub struct RcpEstimator {
    flow: RcpFlowEstimator,
    pose: RcpPoseEstimator,
    /// The patch refinement after the flow network, if any.
    flow_refine: Option<PatchRefineParams>,
    pose_refine: PoseRefine,
}

fn origin(path: Option<&Path>) -> String {
    path.map_or_else(|| "shipped".to_string(), |p| p.display().to_string())
}

impl RcpEstimator {
    /// Loads the flow and pose networks from `options`' files, or the shipped weights, with
    /// `options`' refinements.
    pub fn load(options: &EstimatorOptions) -> Result<Self, RcpLoadError> {
        let flow_weights = options.weights.as_ref();
        let pose_weights = options.pose_weights.as_ref();
        let flow = match flow_weights {
            Some(p) => RcpFlowEstimator::from_safetensors(p),
            None => RcpFlowEstimator::from_bytes(SHIPPED_FLOW_WEIGHTS),
        }
        .map_err(|source| RcpLoadError::Flow {
            origin: origin(flow_weights.map(PathBuf::as_path)),
            source,
        })?;
        let mut pose = match pose_weights {
            Some(p) => RcpPoseEstimator::from_safetensors(p),
            None => RcpPoseEstimator::from_bytes(SHIPPED_POSE_WEIGHTS),
        }
        .map_err(|source| RcpLoadError::Pose {
            origin: origin(pose_weights.map(PathBuf::as_path)),
            source,
        })?;
        if let Some(on) = options.pose_second_start {
            pose.set_second_start(on);
        }
        if let Some(d) = options.pose_internal_divisor {
            pose.set_internal_divisor(d)
                .map_err(|source| RcpLoadError::Pose {
                    origin: "--pose-internal-divisor".to_string(),
                    source,
                })?;
        }
        pose.set_rotation_range_deg(options.pose_rotation_range_deg)
            .map_err(|source| RcpLoadError::Pose {
                origin: "--pose-rotation-range".to_string(),
                source,
            })?;
        pose.set_search_stride(options.pose_search_stride)
            .map_err(|source| RcpLoadError::Pose {
                origin: "--pose-search-stride".to_string(),
                source,
            })?;
        pose.set_search_max_points(options.pose_search_max_points)
            .map_err(|source| RcpLoadError::Pose {
                origin: "--pose-search-max-points".to_string(),
                source,
            })?;
        pose.set_early_accept(options.pose_early_accept);
        pose.set_far_slides(options.pose_far_slides);
        pose.set_feature_search(options.pose_feature_search);
        pose.set_feature_start(options.pose_feature_start);
        let count_problem = |source| RcpLoadError::Pose {
            origin: "--pose-feature-start-count".to_string(),
            source,
        };
        if !options.pose_feature_start && options.pose_feature_start_count != 1 {
            return Err(count_problem(rcp_pose::PoseError::Input(format!(
                "{} feature starts without --pose-feature-start true would never run",
                options.pose_feature_start_count
            ))));
        }
        pose.set_feature_start_count(options.pose_feature_start_count)
            .map_err(count_problem)?;
        Ok(Self {
            flow,
            pose,
            flow_refine: options.flow_refine_params(),
            pose_refine: options.pose_refine,
        })
    }
}

/// The network's own input range, checked before any tensor is built so the client gets a
/// message naming the limit rather than a tensor-shape error.
fn check_sizes(source: &[[f32; 3]], target: &[[f32; 3]]) -> Result<(), EstimatorError> {
    for (what, cloud) in [("source", source), ("target", target)] {
        if cloud.len() < rcp_model::MIN_POINTS {
            return Err(EstimatorError(format!(
                "the rcp estimator needs at least {} points per cloud; the {what} has {}",
                rcp_model::MIN_POINTS,
                cloud.len()
            )));
        }
        if cloud.len() > rcp_model::MAX_POINTS {
            return Err(EstimatorError(format!(
                "the rcp estimator takes at most {} points per cloud; the {what} has {}",
                rcp_model::MAX_POINTS,
                cloud.len()
            )));
        }
    }
    Ok(())
}

impl Estimator for RcpEstimator {
    fn name(&self) -> &'static str {
        "rcp"
    }

    fn point_range(&self) -> Option<(u32, u32)> {
        Some((rcp_model::MIN_POINTS as u32, rcp_model::MAX_POINTS as u32))
    }

    fn flow(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        refine: bool,
        out: &mut [[f32; 3]],
    ) -> Result<Estimate, EstimatorError> {
        check_sizes(source, target)?;
        let params = self.flow_refine.as_ref().filter(|_| refine);
        let (flow, model) = timed(|| -> Result<(), EstimatorError> {
            self.flow
                .flow_into(source, target, iterations as usize, out)
                .map_err(|e| EstimatorError(e.to_string()))?;
            if let Some(params) = params {
                let refined = refine_flow_by_patches(source, target, out, params)
                    .map_err(|e| EstimatorError(format!("flow refinement: {e}")))?;
                out.copy_from_slice(&refined);
            }
            Ok(())
        });
        flow?;
        Ok(Estimate {
            transform: None,
            iterations: iterations as u32,
            residual: None,
            preprocess: std::time::Duration::ZERO,
            model,
            refined: params.is_some(),
            starts_agreed: false,
            cut_doubted: false,
        })
    }

    fn pose(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        refine: bool,
    ) -> Result<Estimate, EstimatorError> {
        check_sizes(source, target)?;
        let iterations_net = iterations as usize;
        let how = if refine {
            self.pose_refine
        } else {
            PoseRefine::None
        };
        let (pose, model) = timed(|| match how {
            PoseRefine::None => self
                .pose
                .pose(source, target, iterations_net)
                .map(|p| (p, None)),
            PoseRefine::Plane => self
                .pose
                .pose_refined_by_plane_icp_explained(source, target, iterations_net)
                .map(|r| (r.pose, Some(r.path))),
            PoseRefine::Icp => self
                .pose
                .pose_refined_by_icp(source, target, iterations_net)
                .map(|p| (p, None)),
        });
        let (pose, path) = pose.map_err(|e| EstimatorError(e.to_string()))?;
        Ok(Estimate {
            transform: Some(pose),
            iterations: iterations as u32,
            residual: None,
            preprocess: std::time::Duration::ZERO,
            model,
            refined: how != PoseRefine::None,
            starts_agreed: path == Some(SearchPath::Agreed),
            cut_doubted: path == Some(SearchPath::StillDoubted),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_second_start_follows_the_flag_or_the_weights() {
        let shipped = RcpPoseEstimator::from_bytes(SHIPPED_POSE_WEIGHTS).unwrap();
        let from_weights = shipped.net().config().second_start;
        for (flag, want) in [
            (None, from_weights),
            (Some(true), true),
            (Some(false), false),
        ] {
            let est = RcpEstimator::load(&EstimatorOptions {
                flow_refine: crate::estimator::FlowRefine::None,
                flow_refine_merge_rounds: 0,
                flow_refine_object_search: 0.0,
                pose_refine: PoseRefine::None,
                pose_second_start: flag,
                ..EstimatorOptions::default()
            })
            .unwrap();
            assert_eq!(est.pose.net().config().second_start, want, "{flag:?}");
        }
    }

    #[test]
    fn pose_internal_divisor_follows_the_flag_or_the_weights_and_refuses_other_values() {
        let options = |d: Option<usize>| EstimatorOptions {
            flow_refine: crate::estimator::FlowRefine::None,
            pose_refine: PoseRefine::None,
            pose_internal_divisor: d,
            ..EstimatorOptions::default()
        };
        for (flag, want) in [(None, 4), (Some(2), 2), (Some(4), 4)] {
            let est = RcpEstimator::load(&options(flag)).unwrap();
            assert_eq!(est.pose.net().config().internal_divisor, want, "{flag:?}");
        }
        let e = RcpEstimator::load(&options(Some(3)))
            .err()
            .expect("3 refused");
        let text = format!("{e}");
        assert!(text.contains("--pose-internal-divisor"), "{text}");
    }

    #[test]
    fn the_feature_start_count_reaches_the_estimator_and_bad_ones_are_refused_naming_the_flag() {
        let options = |on, count| EstimatorOptions {
            flow_refine: crate::estimator::FlowRefine::None,
            pose_refine: PoseRefine::None,
            pose_feature_start: on,
            pose_feature_start_count: count,
            ..EstimatorOptions::default()
        };
        let est = RcpEstimator::load(&options(true, 3)).unwrap();
        assert!(est.pose.feature_start());
        assert_eq!(est.pose.feature_start_count(), 3);
        // out of the hypotheses' range, or a count that would never run
        for (on, bad) in [(true, 0), (true, 11), (false, 3)] {
            let e = RcpEstimator::load(&options(on, bad))
                .err()
                .expect("refused");
            let text = format!("{e}");
            assert!(text.contains("--pose-feature-start-count"), "{bad}: {text}");
        }
    }
}
