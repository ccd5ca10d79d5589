//! The seam between the transport and the maths: every motion estimator the daemon can serve
//! implements [`Estimator`], and [`build`] is the one place that maps `--estimator` to an
//! implementation. Adding one = a file with the implementation plus one arm in [`build`].

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use rcp_geom::RigidTransform;

/// What an estimator reports besides its main output.
#[derive(Debug, Clone, Copy)]
pub struct Estimate {
    /// Rigid motion source -> target. Pose requests need it; flow estimators that find one
    /// (ICP does) report it too so the response header carries it.
    pub transform: Option<RigidTransform>,
    /// Iterations actually run.
    pub iterations: u32,
    /// Fit residual in metres, if the estimator has one.
    pub residual: Option<f64>,
    /// Time spent preparing the inputs (index building, sampling, tensor creation).
    pub preprocess: Duration,
    /// Time spent in the estimator proper.
    pub model: Duration,
    /// A refinement ran after the estimator's first answer.
    pub refined: bool,
    /// A pose's refinement answered from two agreeing starts, without its search
    /// (`rcp_proto::response_flags::STARTS_AGREED`).
    pub starts_agreed: bool,
    /// A pose's refinement answered with the first search's answer still over the cut doubt
    /// after every search (`rcp_proto::response_flags::CUT_DOUBTED`).
    pub cut_doubted: bool,
}

/// An estimator could not answer for this input; the message names the reason.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct EstimatorError(pub String);

/// A motion estimator shared by all worker threads (hence `Send + Sync`, `&self`).
///
/// Inputs are validated before they get here: both clouds non-empty, finite, within
/// `rcp_proto::MAX_ABS_COORDINATE` and the daemon's point limit, iterations within
/// `0..=rcp_proto::MAX_ITERATIONS`. The points stay in the client's shared memory, though, so a
/// hostile client can change them afterwards: an estimator must not rely on them for memory
/// safety. The daemon answers a panic, or a non-finite estimate, with `estimator_failed`.
pub trait Estimator: Send + Sync {
    /// Short name reported by `rcpctl ping` and in the ready line (`icp`, `rcp`).
    fn name(&self) -> &'static str;

    /// Points per cloud this estimator can take (inclusive), when narrower than what the
    /// daemon accepts: rcpd refuses to start with a `--max-points` above the upper end.
    fn point_range(&self) -> Option<(u32, u32)> {
        None
    }

    /// Scene flow: writes one vector per source point into `out` (`out.len() == source.len()`),
    /// which is the response buffer in shared memory. `refine: false` asks for the first
    /// estimate only (the request's `SKIP_REFINEMENT` flag); estimators without a refinement
    /// ignore it.
    fn flow(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        refine: bool,
        out: &mut [[f32; 3]],
    ) -> Result<Estimate, EstimatorError>;

    /// Rigid pose: the returned estimate's `transform` must be `Some`. `refine` as for
    /// [`Estimator::flow`].
    fn pose(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        refine: bool,
    ) -> Result<Estimate, EstimatorError>;

    /// Runs once before the daemon reports ready, so the first request does not pay for lazy
    /// initialisation (thread pools, allocator growth, kernel selection).
    fn warm_up(&self) -> Result<(), EstimatorError> {
        let (source, target) = warm_up_pair(2048);
        let mut out = vec![[0.0f32; 3]; source.len()];
        self.flow(
            &source,
            &target,
            rcp_proto::DEFAULT_FLOW_ITERATIONS,
            true,
            &mut out,
        )?;
        self.pose(&source, &target, rcp_proto::DEFAULT_FLOW_ITERATIONS, true)?;
        Ok(())
    }
}

/// A deterministic synthetic pair (a bumpy sphere and a slightly moved copy) for warm-up.
pub fn warm_up_pair(n: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    let source: Vec<[f32; 3]> = (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let r = (1.0 - y * y).sqrt();
            let theta = golden * i as f32;
            let bump = 1.0 + 0.2 * (3.0 * theta).sin() * y;
            [r * theta.cos() * bump, y * bump, r * theta.sin() * bump]
        })
        .collect();
    let target = source
        .iter()
        .map(|p| [p[0] + 0.05, p[1] - 0.02, p[2] + 0.03])
        .collect();
    (source, target)
}

/// `--estimator` choices.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EstimatorKind {
    /// The RCP networks: scene flow, and the registration variant for poses.
    Rcp,
    /// Rigid point-to-point ICP; flow = the rigid motion applied to every source point.
    Icp,
}

/// `--pose-refine` choices: what the rcp estimator does after the registration network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PoseRefine {
    /// Trimmed point-to-plane ICP from the network's pose, from point-to-point ICP's, from 12
    /// single-axis turns of each and 27 rotations over the trained range, then from shifts of
    /// the best and of the network's pose, keeping the best-aligned result within the
    /// rotation range and fitting it once more over the nearest 60 % of the points; searched
    /// again, and slid farther, when the answer breaks the crops' one cut
    /// (`rcp_pose::RcpPoseEstimator::pose_refined_by_plane_icp`, README "Registration as
    /// served").
    Plane,
    /// The network's pose as it is.
    None,
    /// Point-to-point ICP started from the network's pose.
    Icp,
}

/// `--flow-refine` choices: what the rcp estimator does after the scene-flow network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FlowRefine {
    /// Piecewise-rigid refinement: patches of the source, moved by the network's flow, are
    /// fitted onto the target by a few trimmed ICP alternations each
    /// (`rcp_geom::refine_flow_by_patches` with its default settings).
    Patches,
    /// The network's flow as it is.
    None,
}

/// Everything an estimator may need from the command line.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorOptions {
    /// Scene-flow weights for `rcp` (default: the shipped ones compiled into the binary).
    pub weights: Option<PathBuf>,
    /// Registration weights for `rcp` pose requests (default: the shipped ones).
    pub pose_weights: Option<PathBuf>,
    /// What follows the scene-flow network for `rcp` flow requests.
    pub flow_refine: FlowRefine,
    /// Body-merge rounds of the patch refinement (0: none, the cheapest).
    pub flow_refine_merge_rounds: usize,
    /// Object-search radius of the patch refinement, metres (0: none).
    pub flow_refine_object_search: f32,
    /// What follows the registration network for `rcp` pose requests.
    pub pose_refine: PoseRefine,
    /// Per-axis rotation range (degrees) the plane refinement prefers its answer in.
    pub pose_rotation_range_deg: f64,
    /// The plane refinement's search fits every N-th source point first (1: the whole
    /// source; `rcp_pose::estimator::MAX_SEARCH_STRIDE`).
    pub pose_search_stride: usize,
    /// The plane refinement answers without its search when the network's start and ICP's
    /// agree and its probe does not object (`rcp_pose::estimator::SearchOptions::early_accept`).
    pub pose_early_accept: bool,
    /// The plane refinement slides the first search's answer farther when both searches'
    /// answers break the crops' cut (`rcp_pose::estimator::SearchOptions::far_slides`).
    pub pose_far_slides: bool,
    /// The plane refinement matches FPFH features when every search's answer breaks the
    /// crops' cut (`rcp_pose::estimator::SearchOptions::feature_search`).
    pub pose_feature_search: bool,
    /// The registration network also iterates from matched FPFH features and keeps the
    /// cheaper run (`rcp_pose::RcpPoseEstimator::set_feature_start`).
    pub pose_feature_start: bool,
    /// How many feature hypotheses start such runs
    /// (`rcp_pose::RcpPoseEstimator::set_feature_start_count`).
    pub pose_feature_start_count: usize,
    /// Whether the registration network also iterates from ICP's start and keeps the
    /// better-aligned pose; `None` = what the weights' metadata says.
    pub pose_second_start: Option<bool>,
    /// The registration network works on 1/N of the input points (2 or 4; `None` = what the
    /// weights' metadata says, 4 for the shipped ones;
    /// `rcp_pose::RcpPoseEstimator::set_internal_divisor`).
    pub pose_internal_divisor: Option<usize>,
    /// The plane refinement searches larger clouds on random subsets of this many points and
    /// fits its answer on every point (0: every point;
    /// `rcp_pose::estimator::SearchOptions::max_points`).
    pub pose_search_max_points: usize,
    pub icp: crate::icp::IcpSettings,
}

/// What rcpd runs with no flags (its test checks the command line's defaults against this).
impl Default for EstimatorOptions {
    fn default() -> Self {
        let patches = rcp_geom::PatchRefineParams::default();
        Self {
            weights: None,
            pose_weights: None,
            flow_refine: FlowRefine::Patches,
            flow_refine_merge_rounds: patches.merge_rounds,
            flow_refine_object_search: patches.object_search,
            pose_refine: PoseRefine::Plane,
            pose_rotation_range_deg: rcp_pose::estimator::default_rotation_range_deg(),
            pose_search_stride: rcp_pose::estimator::SearchOptions::SERVED.stride,
            pose_early_accept: rcp_pose::estimator::SearchOptions::SERVED.early_accept,
            pose_far_slides: rcp_pose::estimator::SearchOptions::SERVED.far_slides,
            pose_feature_search: rcp_pose::estimator::SearchOptions::SERVED.feature_search,
            pose_feature_start: false,
            pose_feature_start_count: 1,
            pose_second_start: None,
            pose_internal_divisor: None,
            pose_search_max_points: rcp_pose::estimator::SearchOptions::SERVED.max_points,
            icp: crate::icp::IcpSettings::default(),
        }
    }
}

impl EstimatorOptions {
    /// The patch refinement's settings, None when flow is served unrefined.
    pub fn flow_refine_params(&self) -> Option<rcp_geom::PatchRefineParams> {
        (self.flow_refine == FlowRefine::Patches).then(|| rcp_geom::PatchRefineParams {
            merge_rounds: self.flow_refine_merge_rounds,
            object_search: self.flow_refine_object_search,
            ..rcp_geom::PatchRefineParams::default()
        })
    }
}

/// Why no estimator could be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("could not load the rcp estimator: {0}")]
    Rcp(#[from] crate::rcp::RcpLoadError),
    #[error("estimator warm-up failed: {0}")]
    WarmUp(EstimatorError),
}

/// Builds the estimator `kind`. The registration point for new estimators.
pub fn build(
    kind: EstimatorKind,
    options: &EstimatorOptions,
) -> Result<Arc<dyn Estimator>, BuildError> {
    match kind {
        EstimatorKind::Icp => Ok(Arc::new(crate::icp::IcpEstimator::new(options.icp))),
        EstimatorKind::Rcp => Ok(Arc::new(crate::rcp::RcpEstimator::load(options)?)),
    }
}

/// Times a closure.
pub(crate) fn timed<T>(f: impl FnOnce() -> T) -> (T, Duration) {
    let start = Instant::now();
    let value = f();
    (value, start.elapsed())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(flow_refine: FlowRefine, rounds: usize) -> EstimatorOptions {
        EstimatorOptions {
            flow_refine,
            flow_refine_merge_rounds: rounds,
            ..EstimatorOptions::default()
        }
    }

    #[test]
    fn flow_refine_flags_map_to_the_patch_settings() {
        assert_eq!(options(FlowRefine::None, 3).flow_refine_params(), None);
        let defaults = rcp_geom::PatchRefineParams::default();
        assert_eq!(
            options(FlowRefine::Patches, defaults.merge_rounds).flow_refine_params(),
            Some(defaults.clone())
        );
        // 0 rounds: no body merge (rcp_geom's `merge_rounds`; the refine tests check that it
        // gives the same flow as no merge distance)
        let cheapest = options(FlowRefine::Patches, 0)
            .flow_refine_params()
            .unwrap();
        assert_eq!(cheapest.merge_rounds, 0);
        let one = options(FlowRefine::Patches, 1)
            .flow_refine_params()
            .unwrap();
        assert_eq!(
            (one.merge_rounds, one.merge_distance),
            (1, defaults.merge_distance)
        );
    }
}
