//! In-process inference for the daemon: load weights once, estimate rigid poses.

use crate::frame::InputFrame;
use crate::net::{PoseConfig, RcpPoseNet};
use crate::visibility;
use crate::weights::{PoseError, read_file, read_pose_weights};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use rayon::prelude::*;
use rcp_geom::RigidTransform;
use rcp_geom::nalgebra::{UnitQuaternion, Vector3};
use rcp_model::Mode;
use std::path::Path;

/// The pose network with frozen weights (plain tensors, no gradient tracking). Batch norms use
/// what the weights ask for ([`PoseConfig::inference_input_stats`]: each cloud's own
/// statistics, else the running estimates) unless [`RcpPoseEstimator::set_norm_from_input`].
pub struct RcpPoseEstimator {
    net: RcpPoseNet,
    mode: Mode,
    /// Per-axis rotation range of [`RcpPoseEstimator::pose_refined_by_plane_icp`]'s answers.
    rotation_range_deg: f64,
    /// [`RcpPoseEstimator::set_search_stride`], [`RcpPoseEstimator::set_early_accept`],
    /// [`RcpPoseEstimator::set_far_slides`] and [`RcpPoseEstimator::set_feature_search`].
    search: SearchOptions,
    /// [`RcpPoseEstimator::set_feature_start`].
    feature_start: bool,
    /// [`RcpPoseEstimator::set_feature_start_count`].
    feature_start_count: usize,
}

impl RcpPoseEstimator {
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PoseError> {
        let w = read_pose_weights(bytes, false)?;
        let vb = VarBuilder::from_tensors(w.tensors, DType::F32, &Device::Cpu);
        Ok(Self {
            net: RcpPoseNet::new(vb, &w.config)?,
            mode: w.config.inference_mode(),
            rotation_range_deg: default_rotation_range_deg(),
            search: SearchOptions::SERVED,
            feature_start: false,
            feature_start_count: 1,
        })
    }

    pub fn from_safetensors(path: &Path) -> Result<Self, PoseError> {
        Self::from_bytes(&read_file(path)?)
    }

    /// Untrained network with seeded weights (tests, benchmarks).
    pub fn with_seed(seed: u64, cfg: &PoseConfig) -> Result<Self, PoseError> {
        let (_, vm) = crate::weights::new_trainable(cfg, seed, DType::F32)?;
        let tensors = crate::weights::varmap_tensors(&vm).into_iter().collect();
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        Ok(Self {
            net: RcpPoseNet::new(vb, cfg)?,
            mode: cfg.inference_mode(),
            rotation_range_deg: default_rotation_range_deg(),
            search: SearchOptions::SERVED,
            feature_start: false,
            feature_start_count: 1,
        })
    }

    pub fn net(&self) -> &RcpPoseNet {
        &self.net
    }

    /// Batch norms from each cloud's own statistics (Mode::EvalInputStats, what batch-1
    /// training sees) instead of the running estimates.
    pub fn set_norm_from_input(&mut self, on: bool) {
        self.mode = if on { Mode::EvalInputStats } else { Mode::Eval };
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Overrides the weights' [`PoseConfig::distance_kernel`] (0 = off).
    pub fn set_distance_kernel(&mut self, c: f32) -> Result<(), PoseError> {
        self.net
            .set_distance_kernel(c)
            .map_err(|e| PoseError::Input(e.to_string()))
    }

    /// Overrides the weights' [`PoseConfig::residual_scale`] (0 = the residual head unused).
    pub fn set_residual_scale(&mut self, scale: f64) -> Result<(), PoseError> {
        self.net
            .set_residual_scale(scale)
            .map_err(|e| PoseError::Input(e.to_string()))
    }

    /// Overrides the weights' [`PoseConfig::point_to_plane`].
    pub fn set_point_to_plane(&mut self, on: bool) {
        self.net.set_point_to_plane(on);
    }

    /// Overrides the weights' [`PoseConfig::internal_divisor`]: the network works on 1/2 (2)
    /// or 1/4 (4) of the input points ([`RcpPoseNet::set_internal_divisor`]).
    pub fn set_internal_divisor(&mut self, divisor: usize) -> Result<(), PoseError> {
        self.net
            .set_internal_divisor(divisor)
            .map_err(|e| PoseError::Input(e.to_string()))
    }

    /// Overrides the weights' [`PoseConfig::second_start`].
    pub fn set_second_start(&mut self, on: bool) {
        self.net.set_second_start(on);
    }

    /// The per-axis rotation range (degrees) within which
    /// [`RcpPoseEstimator::pose_refined_by_plane_icp`] prefers its answer (see
    /// [`ROTATION_RANGE_SLACK_DEG`]); 180 or more turns the preference off. Refused unless
    /// positive and finite.
    pub fn set_rotation_range_deg(&mut self, deg: f64) -> Result<(), PoseError> {
        if !(deg.is_finite() && deg > 0.0) {
            return Err(PoseError::Input(format!(
                "rotation range {deg} deg: give a positive angle (180 = no range)"
            )));
        }
        self.rotation_range_deg = deg;
        Ok(())
    }

    pub fn rotation_range_deg(&self) -> f64 {
        self.rotation_range_deg
    }

    /// Runs the search ICPs of [`RcpPoseEstimator::pose_refined_by_plane_icp`] on every
    /// `stride`-th source point ([`refine_with_plane_icp_thinned_from`]): lower latency for
    /// some accuracy (see [`MAX_SEARCH_STRIDE`]). 1, the default, fits the whole source.
    /// Refused outside 1..=[`MAX_SEARCH_STRIDE`].
    pub fn set_search_stride(&mut self, stride: usize) -> Result<(), PoseError> {
        check_search_stride(stride)?;
        self.search.stride = stride;
        Ok(())
    }

    /// The stride of [`RcpPoseEstimator::set_search_stride`] (1: the whole source).
    pub fn search_stride(&self) -> usize {
        self.search.stride
    }

    /// The most points per cloud the search of
    /// [`RcpPoseEstimator::pose_refined_by_plane_icp`] works on ([`SearchOptions::max_points`],
    /// [`SEARCH_MAX_POINTS`] by default); 0 searches every point. Refused from 1 to below
    /// [`THINNED_SEARCH_MIN_POINTS`], too few for a fit to keep a shape's outline.
    pub fn set_search_max_points(&mut self, max_points: usize) -> Result<(), PoseError> {
        check_search_max_points(max_points)?;
        self.search.max_points = max_points;
        Ok(())
    }

    /// The cap of [`RcpPoseEstimator::set_search_max_points`] (0: none).
    pub fn search_max_points(&self) -> usize {
        self.search.max_points
    }

    /// Whether [`RcpPoseEstimator::pose_refined_by_plane_icp`] answers without its search when
    /// the network's start and ICP's agree and the probe does not object
    /// ([`SearchOptions::early_accept`], on by default).
    pub fn set_early_accept(&mut self, on: bool) {
        self.search.early_accept = on;
    }

    /// Whether [`RcpPoseEstimator::pose_refined_by_plane_icp`] slides the first search's
    /// answer farther when both searches' answers break the cut ([`SearchOptions::far_slides`],
    /// on by default).
    pub fn set_far_slides(&mut self, on: bool) {
        self.search.far_slides = on;
    }

    /// Whether [`RcpPoseEstimator::pose_refined_by_plane_icp`] matches FPFH features when no
    /// search's answer keeps the cut ([`SearchOptions::feature_search`], on by default).
    pub fn set_feature_search(&mut self, on: bool) {
        self.search.feature_search = on;
    }

    /// The network also iterates from the pose matched FPFH features give
    /// ([`feature_hypotheses`], the most inliers, within the rotation range) and keeps the run
    /// whose final pose has the lower [`crate::net::trimmed_alignment_cost`] (with 0
    /// iterations: the cheaper of its initial pose and the hypothesis). That start does not
    /// depend on how far the pair is turned, where the network's own initial pose does. Off by
    /// default: the paper's network starts from its own feature matching. Session 18, selection
    /// split 9000000-9000099 (7 iterations, `SERVED=1 pose_feature_start`): the network alone
    /// from 20.81 and 16.61 deg to 7.59 and 8.20 (two halves of 50 pairs), for about 0.25 s more
    /// on one thread (criterion `model/pose`: 0.47 s against 0.22 s; both runs share one pass,
    /// [`RcpPoseNet::forward_or_from`]); the served refinement's
    /// answers stay as good as they were (0.49 to 0.49 and 0.51 to 0.52 deg). Pairs whose
    /// features give no hypothesis, or whose run from it fails, run from the network's start
    /// alone. [`Self::set_feature_start_count`] lets more hypotheses start runs.
    pub fn set_feature_start(&mut self, on: bool) {
        self.feature_start = on;
    }

    /// Whether the network also iterates from matched features ([`Self::set_feature_start`]).
    pub fn feature_start(&self) -> bool {
        self.feature_start
    }

    /// With [`Self::set_feature_start`], how many of the [`feature_hypotheses`] (the most
    /// inliers first) each start a run of the network's iterations besides its own (1, the
    /// default, ..= [`FEATURE_RANSAC`]`.hypotheses`); the cheapest run is the answer. Each run
    /// costs about as much as the network's own iterations.
    pub fn set_feature_start_count(&mut self, count: usize) -> Result<(), PoseError> {
        if !(1..=FEATURE_RANSAC.hypotheses).contains(&count) {
            return Err(PoseError::Input(format!(
                "feature start count {count}: must be in 1..={}",
                FEATURE_RANSAC.hypotheses
            )));
        }
        self.feature_start_count = count;
        Ok(())
    }

    /// How many feature hypotheses start runs ([`Self::set_feature_start_count`]).
    pub fn feature_start_count(&self) -> usize {
        self.feature_start_count
    }

    /// How [`RcpPoseEstimator::pose_refined_by_plane_icp`] searches.
    pub fn search_options(&self) -> SearchOptions {
        self.search
    }

    /// The motion mapping `src` onto `tgt` after `iterations` iterations (0 = initial pose;
    /// with [`Self::set_feature_start`], the cheaper of it and the features' start).
    /// Clouds need 64..=32768 finite points; iterations at most 32. Clouds unlike the trained
    /// ones (far from the origin, or another size) are estimated in their [`InputFrame`].
    pub fn pose(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<RigidTransform, PoseError> {
        let (frame, s, t) = InputFrame::pair_in(src, tgt);
        Ok(frame.pose_out(&self.pose_in_frame(&s, &t, iterations)?))
    }

    /// [`Self::pose`] of clouds already in their frame.
    fn pose_in_frame(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<RigidTransform, PoseError> {
        self.forward_in_frame(src, tgt, iterations)?
            .poses
            .last()
            .expect("at least the initial pose")
            .to_rigid()
            .map_err(PoseError::Candle)
    }

    /// The network's run on clouds in their frame: from its own initial pose, and with
    /// [`Self::set_feature_start`] also from matched features, the run whose final pose costs
    /// less.
    fn forward_in_frame(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<crate::net::PoseOutput, PoseError> {
        let input = |e: candle_core::Error| PoseError::Input(e.to_string());
        let own_only = || {
            self.net
                .forward(src, tgt, iterations, self.mode)
                .map_err(input)
        };
        if !self.feature_start {
            return own_only();
        }
        let starts: Vec<RigidTransform> = feature_hypotheses(src, tgt, self.rotation_range_deg)
            .into_iter()
            .take(self.feature_start_count)
            .map(|(start, _)| start)
            .collect();
        if starts.is_empty() {
            return own_only();
        }
        // all runs in one pass; the others only ever add answers: where the pass fails, the
        // own run alone stands (or fails as it would without the option)
        self.net
            .forward_or_from(src, tgt, iterations, self.mode, &starts)
            .or_else(|_| own_only())
    }

    /// [`Self::poses`] with every iteration's Kabsch confidences replaced by the true overlap
    /// ([`crate::overlap::overlap_labels`] under `truth`): the ceiling that better confidences
    /// could reach with these weights. A diagnostic for evaluation, never for serving. Runs
    /// from the network's own start whatever [`Self::set_feature_start`] says.
    pub fn poses_with_true_overlap(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
        truth: &RigidTransform,
    ) -> Result<Vec<RigidTransform>, PoseError> {
        let (frame, src, tgt) = InputFrame::pair_in(src, tgt);
        let truth = frame.pose_in(truth);
        let labels = |points: &[[f32; 3]]| {
            crate::overlap::overlap_labels(points, &truth, &tgt, crate::overlap::OVERLAP_RADIUS)
        };
        let out = self
            .net
            .forward_with_confidences(&src, &tgt, iterations, self.mode, &labels)
            .map_err(|e| PoseError::Input(e.to_string()))?;
        rigid_poses(&out, &frame)
    }

    /// Poses after every iteration 0..=iterations (for ablation tables), in the pair's
    /// [`InputFrame`] as [`Self::pose`].
    pub fn poses(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<Vec<RigidTransform>, PoseError> {
        let (frame, src, tgt) = InputFrame::pair_in(src, tgt);
        let out = self.forward_in_frame(&src, &tgt, iterations)?;
        rigid_poses(&out, &frame)
    }
}

/// A forward's poses (initial pose first) in `frame`, as plain transforms of the caller's
/// clouds.
fn rigid_poses(
    out: &crate::net::PoseOutput,
    frame: &InputFrame,
) -> Result<Vec<RigidTransform>, PoseError> {
    out.poses
        .iter()
        .map(|p| Ok(frame.pose_out(&p.to_rigid().map_err(PoseError::Candle)?)))
        .collect()
}

/// Point-to-point ICP of `src` onto `tgt` (rcp-geom's, default parameters) started from
/// `start`, e.g. the network's pose: the "network + ICP" pipeline. Runs in the pair's
/// [`InputFrame`].
pub fn refine_with_icp(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    start: &RigidTransform,
) -> Result<RigidTransform, PoseError> {
    let (frame, src, tgt) = InputFrame::pair_in(src, tgt);
    Ok(frame.pose_out(&icp_from(&src, &tgt, frame.pose_in(start))?))
}

/// [`refine_with_icp`] of clouds already in their frame.
fn icp_from(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    start: RigidTransform,
) -> Result<RigidTransform, PoseError> {
    let params = rcp_geom::IcpParams {
        initial: start,
        ..rcp_geom::IcpParams::default()
    };
    rcp_geom::icp(src, tgt, &params)
        .map(|r| r.transform)
        .map_err(|e| PoseError::Input(format!("ICP refinement: {e}")))
}

/// Alternations of each start of [`refine_with_plane_icp`].
pub const PLANE_ICP_ITERATIONS: usize = 30;

/// The largest stride of [`refine_with_plane_icp_thinned_from`] (`rcpd --pose-search-stride`):
/// the largest measured. The search's ICPs are most of a refinement's cost, each mostly
/// nearest-neighbour queries, so fitting every `stride`-th source point (then
/// [`THINNED_SEARCH_FULL_ITERATIONS`] on the whole source) cuts the latency, at some cost in
/// accuracy. Session 14, selection set (seeds 3000000 and 5000000, 30 pairs each; 7000000, 50;
/// 9000000, 100; 7 iterations; Error(R) deg / Error(t), pairs under 2 deg and 0.02): stride 1
/// 0.76 / 0.0052, 202 of 210; stride 3 1.06 / 0.0108, 201; stride 4 0.77 / 0.0084, 204. On
/// the checks, the refinement's time and rcpd's throughput: the top-level README,
/// "Registration as served", step 7.
pub const MAX_SEARCH_STRIDE: usize = 4;

/// Refuses a search stride outside 1..=[`MAX_SEARCH_STRIDE`].
fn check_search_stride(stride: usize) -> Result<(), PoseError> {
    if (1..=MAX_SEARCH_STRIDE).contains(&stride) {
        Ok(())
    } else {
        Err(PoseError::Input(format!(
            "search stride {stride}: give 1 (the whole source) to {MAX_SEARCH_STRIDE}"
        )))
    }
}

/// [`SearchOptions::max_points`]: 0 (every point) or at least [`THINNED_SEARCH_MIN_POINTS`].
fn check_search_max_points(max_points: usize) -> Result<(), PoseError> {
    if (1..THINNED_SEARCH_MIN_POINTS).contains(&max_points) {
        Err(PoseError::Input(format!(
            "search max points {max_points}: give 0 (every point) or at least \
             {THINNED_SEARCH_MIN_POINTS}"
        )))
    } else {
        Ok(())
    }
}

/// Alternations on the whole source after each thinned search ICP
/// ([`refine_with_plane_icp_thinned_from`]): they bring each answer to where a whole fit
/// settles before the costs rank it (stride 3: 1.06 deg / 0.0108 with, 1.10 / 0.0110 without).
pub const THINNED_SEARCH_FULL_ITERATIONS: usize = 5;

/// The fewest points a thinned source keeps: the stride is lowered for smaller clouds (a
/// depth camera's views of a far object, 116-1020 points), so that a fit still has the
/// shape's outline; a protocol crop of 1434 points thinned by 4 keeps 359. Also the smallest
/// [`SearchOptions::max_points`] other than 0.
pub const THINNED_SEARCH_MIN_POINTS: usize = 256;

/// How far apart (degrees) the answers of the first two starts may turn for the refinement to
/// accept them without its search ([`SearchOptions::early_accept`]).
/// The network's pose and ICP's from identity mostly fall into different wrong basins when
/// they fail, so two answers that agree are mostly the search's answer (near a symmetry they
/// are not: [`PROBE_MARGIN`]). Session 15, selection set (seeds 3000000 and 5000000, 30 pairs
/// each; 7000000, 50; 9000000, 100; 7 iterations; Error(R) deg / Error(t), pairs under 2 deg
/// and 0.02), before the probe: served 0.758 / 0.0052, 202 of 210; with the two starts'
/// agreement 0.757 / 0.0051, 203, 91 pairs (43 %) answered without the search. 1 deg and
/// 0.01 accepted 45 %, 0.2 deg and 0.002 41 %, with the same figures. Two starts without the
/// network (ICP's and the centroids put together) agree less often (31 %) and once on a
/// symmetric pose 38 deg off. `pose/examples/pose_gate.rs`, `runs/eval-s15/gate/`; the
/// shipped gate's figures: the top-level README, "Registration as served", step 8.
pub const AGREEMENT_DEG: f64 = 0.5;

/// How much more than the agreed answer (a share of its trimmed cost) the probe of
/// [`SearchOptions::early_accept`] must cost when it lands elsewhere. Shapes near a symmetry
/// let the network's pose and ICP's settle together on a pose 30-45 deg off whose cost is
/// within 1 % of a third start's answer elsewhere, while the search finds a pose 8-15 %
/// cheaper: session 15, clean split 15000000-15000199 and split 17000000-17000199, two
/// agreeing starts alone accepted three such poses (15000112, 15000127, 17000092) of 400.
/// `runs/eval-s15/gate/gate2.py --probe M` replays it.
pub const PROBE_MARGIN: f32 = 0.1;

/// How far apart the translations of the first two starts' answers may lie for
/// [`SearchOptions::early_accept`] (with [`AGREEMENT_DEG`]).
pub const AGREEMENT_DISTANCE: f64 = 0.005;

/// How the plane refinement searches ([`refine_with_plane_icp_searched_from`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SearchOptions {
    /// The search ICPs fit every `stride`-th source point first ([`MAX_SEARCH_STRIDE`]); 1
    /// fits the whole source.
    pub stride: usize,
    /// When the first two starts, each fitted on the whole source (the subset of a cloud over
    /// [`SearchOptions::max_points`]) as the stride-1 search fits a
    /// start ([`Clouds::fit_whole`], whatever `stride`) and once more over the nearest
    /// [`POLISH_KEEP`] share, agree ([`AGREEMENT_DEG`],
    /// [`AGREEMENT_DISTANCE`], in the pair's [`InputFrame`]), lie within the rotation range
    /// and keep the one cut ([`CUT_DOUBT`]), and the probe does not land elsewhere as cheaply
    /// ([`PROBE_MARGIN`]), the lower-cost one is the answer and the search does not run.
    pub early_accept: bool,
    /// When the second search's answer breaks the cut too, the first search's answer is
    /// shifted by [`FAR_SLIDE_GRID`] and refined again (its answer kept only when it keeps
    /// the cut and costs no more, [`SearchPath::SlidFar`]). Crops not cut by one plane (a
    /// depth camera's views) break the cut even at the true pose and pay for it in vain.
    pub far_slides: bool,
    /// When no search's answer has kept the cut by then, the poses that matched FPFH features
    /// agree with most ([`FEATURE_RANSAC`]) are refined as the second search refines; their
    /// answer is kept only when it keeps the cut and costs no more than the first search's
    /// ([`SearchPath::FeatureMatched`]). It reaches poses turned far from every start of the
    /// grids. Depth-camera views pay for it in vain, as for the far slides.
    pub feature_search: bool,
    /// The search works on at most this many points of each cloud, a seeded random subset of
    /// a larger one ([`SEARCH_MAX_POINTS`]); the answer's last fit then uses every point. 0:
    /// the search uses every point, whatever the clouds' size.
    pub max_points: usize,
}

impl SearchOptions {
    /// What rcpd serves by default: every point of clouds up to [`SEARCH_MAX_POINTS`] (larger
    /// ones on random subsets of that size, the last fit on every point), two agreeing starts
    /// accepted.
    pub const SERVED: Self = Self {
        stride: 1,
        early_accept: true,
        far_slides: true,
        feature_search: true,
        max_points: SEARCH_MAX_POINTS,
    };

    /// The whole search, always, at stride 1 (clouds over [`SEARCH_MAX_POINTS`] searched on
    /// random subsets of that size, the last fit on every point), far slides and the feature
    /// search included.
    pub const FULL: Self = Self {
        stride: 1,
        early_accept: false,
        far_slides: true,
        feature_search: true,
        max_points: SEARCH_MAX_POINTS,
    };
}

/// The most points per cloud the plane refinement's search works on by default
/// ([`SearchOptions::max_points`]). Its settings (distances, shares, grids) were chosen on
/// protocol crops of about 1434 points, and its time grows with the points. On one thread,
/// network included, 20 selection pairs take 1.6 s per pair at 1434 points, and pairs of
/// 11469 points per cloud 21-79 s searched on every point against 5.0 s capped (session 20;
/// criterion `plane-dense-capped`: 2.97 s for the refinement of one such pair). A random
/// subset of a larger cloud is a protocol-like sample at that size. On 20 selection pairs
/// of 2867 points per cloud the cap gave 1.97 deg / 0.0036, 19 under 2 deg and 0.02, against
/// 0.31 / 0.0024, 20 on every point; of 11469 points, 0.28 / 0.0819, 18 (a cap of 4096:
/// 3.59 / 0.0479, 18). The top-level README, "Registration as served", step 11.
pub const SEARCH_MAX_POINTS: usize = 2048;

/// Seeds of the subsets of [`SearchOptions::max_points`] (source, target): fixed, so that a
/// request always gets the same answer.
const SEARCH_SUBSET_SEEDS: (u64, u64) = (0x5ea7c4, 0x7a26e7);

/// Which part of the plane refinement gave its answer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SearchPath {
    /// The first two starts agreed ([`SearchOptions::early_accept`]); no search ran.
    Agreed,
    /// The first search's answer kept the cut ([`CUT_DOUBT`]).
    Searched,
    /// The first search's answer was doubted, and the second search's answer, which keeps
    /// the cut, replaced it. (Until session 15 this also named the two cases below.)
    SearchedAgain,
    /// Both searches' answers broke the cut, and the answer of [`FAR_SLIDE_GRID`]'s shifts of
    /// the first one, which keeps the cut and costs no more, replaced it
    /// ([`SearchOptions::far_slides`]).
    SlidFar,
    /// Both searches' answers (and the far slides', when on) broke the cut, and the answer of
    /// the feature search ([`SearchOptions::feature_search`]), which keeps the cut and costs
    /// no more, replaced the first search's.
    FeatureMatched,
    /// Both searches ran (and the far slides and the feature search, when on), and no later
    /// answer replaced the first search's, which breaks the cut: what depth-camera views
    /// mostly get.
    StillDoubted,
}

/// A plane refinement's answer and how it was reached.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Refined {
    pub pose: RigidTransform,
    pub path: SearchPath,
}

impl Refined {
    /// The answer found in `frame`, mapped back to the caller's coordinates.
    fn out_of(self, frame: &InputFrame) -> Self {
        Self {
            pose: frame.pose_out(&self.pose),
            ..self
        }
    }
}

/// Angles (degrees) by which [`refine_with_plane_icp`] also turns its start, about each axis
/// through the source's centroid, both ways. Measured on 30 selection pairs (seed 3000000,
/// shipped weights, 7 iterations, before the grids of starts and the rotation range),
/// mean Error(R): no restarts 11.6 deg, 30 5.5, 40 2.4, 45 2.5, 30 and 45 2.07; with 80 added
/// the trimmed cost picks wrong, often symmetric, alignments (40 and 80: 19.6).
pub const RESTART_ANGLES_DEG: [f64; 2] = [30.0, 45.0];

/// Per-axis angles (degrees) of the grid of rotations Rx(a) Ry(b) Rz(c) (27 with the identity)
/// from which [`refine_with_plane_icp_from`] also starts, each moved to put the source's
/// centroid on the target's: the protocol turns each axis by at most 45 degrees, so every
/// true pose lies within about 26 degrees of a grid rotation whatever the network answers. On
/// the tail of pairs the network's pose is 60-90 degrees off, out of reach of turns about it.
/// Session 11, four selection splits pooled (seeds 3000000, 5000000, 30 pairs each; 7000000,
/// 50; 9000000, 100; 7 iterations; mean Error(R) deg / Error(t), pairs under 2 deg and 0.02):
/// the network's pose turned by the grid {-45, 0, 45} (session 8's `NEIGHBOURHOOD_GRID_DEG`,
/// 26 turns, the network's translation kept) gave 2.49 / 0.0244, 192 of 210 (with
/// [`NETWORK_SHIFTS`]); this grid instead 2.11 / 0.0188, 193 (five search failures of
/// 9000000 found, two bookshelves of 7000000 already off by a shelf turned); both 2.13 /
/// 0.0238. Reports in `runs/eval-s11/`.
pub const PROTOCOL_GRID_DEG: [f64; 3] = [-30.0, 0.0, 30.0];

/// The grid of shifts by which [`refine_with_plane_icp_from`] also moves the best of its
/// refined poses, refining again from the [`rcp_geom::ShiftGrid::starts`] best placed: shapes
/// that repeat along a direction (stairs, shelves, long sofas) let trimmed ICP settle one step
/// off, with the rotation right and the translation 0.15-0.45 away, and no rotation restart
/// reaches the right step. Step 0.1 to 0.5 (the protocol's translation range each way).
/// Measured on the selection splits (seeds 3000000 and 5000000, 30 pairs each, 7 iterations):
/// Error(t) 0.0224 and 0.0495 without, 0.0168 and 0.0212 with it (Error(R) 0.77 and 1.18 deg
/// against 0.78 and 1.14); radius 0.4 and 0.6 (step 0.1) gave the same, 10 starts instead of 5
/// 0.0322 and 0.0209 (a wrong step placed better). `cargo build --release -p rcp-pose
/// --example pose_slide`. Once [`VISIBILITY_WEIGHT`] and [`RANKING_KEEP`] judged the steps
/// (session 10; seeds 3000000, 5000000, 7000000; Error(R) deg / Error(t)), 5 starts gave
/// 0.87 / 0.0165, 1.15 / 0.0211, 2.47 / 0.0425; 10 gave 0.77 / 0.0064, 1.11 / 0.0210,
/// 2.62 / 0.0388; 20 gave 0.79 / 0.0064, 1.02 / 0.0198, 2.66 / 0.0312 (the rotation changes
/// are two bookshelves already 24 and 48 deg off). Reports in `runs/eval-s10/`.
pub const SLIDE_GRID: rcp_geom::ShiftGrid = rcp_geom::ShiftGrid {
    radius: 0.5,
    steps: 5,
    sample_points: 128,
    starts: 20,
};

/// The shifts by which [`refine_with_plane_icp_from`] also moves its first start (the
/// network's pose) before refining it: on real meshes the network's rotation is often within
/// 20 degrees while its translation is 0.4 off, and trimmed ICP from there turns into a wrong
/// basin before the shifts of [`SLIDE_GRID`], which move only the best refined answer, can
/// help. Session 11 (`pose/examples/pose_meshes.rs`, 40 pairs of seed 0 cut from the meshes
/// of `sim/fetch-meshes.sh`; Error(R) deg / Error(t), pairs under 2 deg and 0.02): without
/// 2.61 / 0.0247, 38 of 40; shifting the refined network pose instead 1.58 / 0.0136, 39; this
/// 0.46 / 0.0031, 40. Pooled selection splits (as for [`PROTOCOL_GRID_DEG`]): 2.73 / 0.0251,
/// 191 of 210 without, 2.49 / 0.0244, 192 with it.
pub const NETWORK_SHIFTS: rcp_geom::ShiftGrid = SLIDE_GRID;

/// Share of the matches that the last trimmed ICP, from the chosen answer, fits (the search
/// fits [`crate::net::ALIGNMENT_KEEP`], 0.7). Two independent 70 % crops often share less
/// than 70 % of the source, and the points the target lacks then pull a 70 % fit off by 1-2
/// degrees even from the true pose; 0.7 finds the basins, this settles in them. Selection
/// splits (seeds 3000000, 5000000, 7000000; 7 iterations; with 20 [`SLIDE_GRID`] starts;
/// Error(R) deg / Error(t)): no polish 0.79 / 0.0064, 1.02 / 0.0198, 2.66 / 0.0312; 30 more
/// alternations at 0.7 0.91 / 0.0064, 1.01 / 0.0203, 2.87 / 0.0294; 0.65 0.61 / 0.0038,
/// 0.69 / 0.0179, 2.60 / 0.0273; 0.6 0.39 / 0.0026, 0.57 / 0.0170, 2.32 / 0.0272; 0.55
/// 0.46 / 0.0028, 0.54 / 0.0173, 2.42 / 0.0277; 0.5 0.53 / 0.0030, 0.63 / 0.0176,
/// 2.59 / 0.0292; 0.4 0.70 / 0.0035, 0.77 / 0.0185, 2.70 / 0.0300. Fitting 0.6 in the whole
/// search instead gave 0.46 / 0.0025, 0.41 / 0.0169, 3.35 / 0.0324 (other basins).
pub const POLISH_KEEP: f64 = 0.6;

/// Weight of the visibility cost ([`visibility::Hulls::unexplained`], a share of points) added
/// to the trimmed alignment cost (a mean distance) when [`refine_with_plane_icp_from`] ranks the
/// candidates turned at most [`VISIBILITY_TURN_DEG`] from its best: the step of a repeating
/// shape that the trimmed cost cannot choose leaves points of one crop inside the other's hull
/// unmatched. Measured on three selection splits (seeds 3000000 and 5000000, 30 pairs each,
/// 7000000, 50 pairs; 7 iterations; Error(R) deg / Error(t)): with [`SLIDE_GRID`] alone
/// 0.78 / 0.0168, 1.14 / 0.0212, 5.05 / 0.0601; with this weight 0.76 / 0.0169,
/// 1.14 / 0.0210, 4.93 / 0.0435. Ranking all candidates with it instead moved rotations too:
/// weight 0.1 gave 0.76 / 0.0169, 1.25 / 0.0226, 2.87 / 0.0472; 0.3 gave 0.76 / 0.0169,
/// 1.25 / 0.0226, 4.28 / 0.0382 (with pairs turned to 26 and 58 deg); 1.0 gave
/// 0.76 / 0.0169, 1.33 / 0.0281, 4.01 / 0.0385. Reports in `runs/eval-s9/pose/`. Session 11,
/// four selection splits pooled (as for [`PROTOCOL_GRID_DEG`], 210 pairs; Error(R) deg /
/// Error(t), pairs under 2 deg and 0.02): 0.3 gave 2.11 / 0.0188, 193; 1.0 2.09 / 0.0154, 194;
/// 3.0 2.09 / 0.0160, 194; 1.0 with [`visibility::HULL_MARGIN`] 0.02 instead of 0.05
/// 2.09 / 0.0130, 194 (a bookshelf and a sofa slid 0.3-0.5 brought back or closer); the real
/// meshes of seed 0 the same with all four (`runs/eval-s11/sel-*-vw*`).
pub const VISIBILITY_WEIGHT: f32 = 1.0;

/// Share of the moved source whose nearest distances the cost that ranks the refined poses
/// averages (ICP itself fits [`crate::net::ALIGNMENT_KEEP`], 0.7): two independent 70 % crops
/// share less than 70 % of the source, so averaging the nearest 70 % charges the true pose for
/// points the target lacks and favours poses slid or turned to overlap more. Selection splits
/// (seeds 3000000, 5000000, 7000000; Error(R) deg / Error(t), with [`SLIDE_GRID`] and
/// [`VISIBILITY_WEIGHT`]): 0.7 gave 0.76 / 0.0169, 1.14 / 0.0210, 4.93 / 0.0435; 0.6 gave
/// 0.86 / 0.0165, 1.15 / 0.0210, 3.07 / 0.0403; 0.5 gave 0.87 / 0.0165, 1.15 / 0.0211,
/// 2.47 / 0.0425 (bookshelves turned 56 and 64 deg came back to 4 and 24).
pub const RANKING_KEEP: f64 = 0.5;

/// The cut cost ([`visibility::Hulls::uncut`], a share of points) above which the answer of the
/// first search is doubted and [`refine_with_plane_icp_from`] searches again. Each crop of the
/// protocol is cut by one plane, so at the true pose the points one cloud lacks lie beyond
/// one plane past the other; a pose slid along a repeating shape or turned onto a near
/// symmetry leaves them on two sides. Session 12, three selection splits (seeds 5000000,
/// 7000000 and 9000000, 180 pairs, the first search alone, 1024 directions): the true pose,
/// refined, scored 0 on 168 pairs and at most 0.0021; the 9 answers slid or turned off scored
/// 0.0021 to 0.21. The answer is measured along [`visibility::CUT_CHECK_DIRECTIONS`], which
/// tilts the planes less (`pose_diagnose` prints both poses' costs). The second search's
/// answer is kept only when it is under the doubt itself. Session 13: every answer it changed
/// on the selection splits (9 of 210 pairs) scored 0; on 30 pairs cut as a depth camera sees
/// them (`rcp-sim pose --crop view`) 26 were doubted, right answers scored 0.003-0.17, and
/// keeping the second search's answer regardless gave 4.97 deg / 0.104 against 4.55 / 0.100.
pub const CUT_DOUBT: f32 = 0.0015;

/// Weight of the cut cost added to the trimmed alignment cost ([`RANKING_KEEP`]) when the second
/// search ranks its candidates.
pub const CUT_WEIGHT: f32 = 1.0;

/// Share of the matches that the second search's ICP fits: from the true pose a 70 % fit
/// ([`crate::net::ALIGNMENT_KEEP`]) slides 0.03 along the shapes the first search fails on,
/// and from a start 0.1 off it slides back to the wrong step; 0.6 stays.
pub const SECOND_SEARCH_KEEP: f64 = 0.6;

/// The shifts of each [`PROTOCOL_GRID_DEG`] start that the second search shortlists by the
/// trimmed cost of a subsample (nearest [`RANKING_KEEP`]): the centroid-matched translation of
/// a grid start is often 0.2-0.4 off on partial crops, and ICP from there slides.
pub const SECOND_SEARCH_SHIFTS: rcp_geom::ShiftGrid = rcp_geom::ShiftGrid {
    radius: 0.5,
    steps: 4,
    sample_points: 64,
    starts: 8,
};

/// How many of each shortlist, ranked again by the full second-search cost (trimmed plus
/// [`CUT_WEIGHT`] times the cut cost), the second search refines.
pub const SECOND_SEARCH_REFINED_SHIFTS: usize = 3;

/// How many [`SLIDE_GRID`] shifts of the second search's best it shortlists by the subsample's
/// trimmed cost before ranking them by the full cost and refining the best
/// [`SLIDE_GRID`]`.starts`. Of the 1330 shifts of the slid answer of seed 9000032, the first
/// that a 60 % fit brings back to the right step ranks 49th by the subsample's 70 % trimmed
/// cost (the first search's ranking), 3rd at 50 %, and first by the full cost with the cut.
pub const SECOND_SEARCH_SLIDE_SHORTLIST: usize = 64;

/// The shifts of the first search's answer tried when both searches' answers break the cut
/// ([`CUT_DOUBT`], [`SearchOptions::far_slides`]): up to 1.0 each way, twice
/// [`SLIDE_GRID`]'s radius, at its step of 0.1. Along long shapes cut at both ends the
/// searches' answers keep the rotation within a few degrees but slide 0.25-0.85, and from the
/// true rotation a translation 0.22-0.46 off slides too (seeds 15000076, 17000026, 17000059,
/// 17000188: `pose/examples/pose_wide.rs`).
pub const FAR_SLIDE_GRID: rcp_geom::ShiftGrid = rcp_geom::ShiftGrid {
    radius: 1.0,
    steps: 10,
    sample_points: SLIDE_GRID.sample_points,
    starts: SECOND_SEARCH_SLIDE_SHORTLIST,
};

/// Radius (in the trained frame: the unit sphere) of the neighbourhoods that the feature search
/// ([`SearchOptions::feature_search`]) describes each point by. Of the 7 protocol pairs that
/// both searches and the far slides left doubted in session 16's reports (15000128, 17000006,
/// 17000084, 17000121, 17000191, 21000127, 7000005), 0.25 brought back 4 under 1 deg, 0.2 and
/// 0.3 three each (`pose/examples/pose_fpfh.rs`, `runs/eval-s17/diag/fpfh-*.log`).
pub const FEATURE_RADIUS: f32 = 0.25;

/// The most points of each cloud that the feature search describes (an even sample): the
/// protocol's crops whole, a bound on the time for denser clouds.
pub const FEATURE_POINTS: usize = 2048;

/// The RANSAC of the feature search: 20000 triples; inliers within 0.05 (five times the
/// protocol's noise); the 10 best hypotheses, 10 deg or 0.1 apart, are refined. On the 7
/// pairs of [`FEATURE_RADIUS`] the best 10 brought back 4, the best 5 three, 60000 triples
/// three, and hypotheses outside the rotation range admitted two. The draws differ with the
/// settings, and with 5-45 of 1434 matches right per pair, which pairs come back does too.
pub const FEATURE_RANSAC: rcp_geom::RansacParams = rcp_geom::RansacParams {
    triples: 20_000,
    inlier_distance: 0.05,
    min_edge: 0.05,
    edge_ratio: 0.9,
    hypotheses: 10,
    distinct_deg: 10.0,
    distinct_distance: 0.1,
    seed: 0x5eed_f9f8,
};

/// How far (degrees) a candidate's rotation may lie from the best one's for the visibility
/// cost to rank it ([`VISIBILITY_WEIGHT`]): it settles translations, not turns.
pub const VISIBILITY_TURN_DEG: f64 = 5.0;

/// How far (degrees) a refined pose's per-axis rotation angles may exceed the range the
/// shipped weights were trained on (rcp-sim's protocol: up to `max_angle_deg` = 45 about each
/// axis, Rx Ry Rz) and still compete: beyond it, a pose wins only when no candidate lies
/// within. A wider search finds symmetric alignments (often a half turn away) that the trimmed
/// cost prefers on partial clouds; they lie outside the range the network answers in. Slacks
/// of 5, 10 and 20 gave the same figures on both selection splits. A client's pair turned
/// beyond the range gets a pose inside it whenever one is found, unless the range is widened
/// ([`RcpPoseEstimator::set_rotation_range_deg`], `rcpd --pose-rotation-range`).
pub const ROTATION_RANGE_SLACK_DEG: f64 = 10.0;

/// The default of [`RcpPoseEstimator::set_rotation_range_deg`]: the protocol's range (rcp-sim's
/// `max_angle_deg`, 45) plus [`ROTATION_RANGE_SLACK_DEG`], 55 degrees.
pub fn default_rotation_range_deg() -> f64 {
    rcp_sim::PoseConfig::default().max_angle_deg + ROTATION_RANGE_SLACK_DEG
}

/// The largest per-axis angle (degrees) of `r` read as Rx(a) Ry(b) Rz(c), the composition of
/// rcp-sim's protocol.
pub fn largest_axis_angle_deg(r: &UnitQuaternion<f64>) -> f64 {
    // nalgebra reads R = Rz(yaw) Ry(pitch) Rx(roll); the inverse of Rx(a) Ry(b) Rz(c) is
    // Rz(-c) Ry(-b) Rx(-a)
    let (a, b, c) = r.inverse().euler_angles();
    a.abs().max(b.abs()).max(c.abs()).to_degrees()
}

/// Rx(a) Ry(b) Rz(c), angles in degrees: the composition of rcp-sim's protocol.
pub fn rxyz_deg(a: f64, b: f64, c: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), b.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), c.to_radians())
}

/// The mean of `points` (a cloud's centroid).
pub fn mean_point(points: &[[f32; 3]]) -> Vector3<f64> {
    points
        .iter()
        .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .sum::<Vector3<f64>>()
        / points.len() as f64
}

/// Whether `pose` turns at most `range_deg` about each axis ([`largest_axis_angle_deg`]).
fn within_range(pose: &RigidTransform, range_deg: f64) -> bool {
    largest_axis_angle_deg(&pose.rotation) <= range_deg
}

/// Index of the lowest cost among `candidates` (pose, cost) whose rotation lies within
/// `range_deg` per axis ([`largest_axis_angle_deg`]); of the lowest overall when none does.
/// None when empty.
fn lowest_cost_in_range(candidates: &[(RigidTransform, f32)], range_deg: f64) -> Option<usize> {
    let inside = |i: &usize| within_range(&candidates[*i].0, range_deg);
    let lowest = |ok: &dyn Fn(&usize) -> bool| {
        (0..candidates.len())
            .filter(ok)
            .min_by(|&i, &j| candidates[i].1.total_cmp(&candidates[j].1))
    };
    lowest(&inside).or_else(|| lowest(&|_| true))
}

/// Trimmed point-to-plane ICP from the network's pose, with restarts around it.
///
/// Each alternation of `rcp_geom::trimmed_icp` fits the nearest [`crate::net::ALIGNMENT_KEEP`]
/// share of the matches along the target's normals, so the part of the source the target
/// lacks (the protocol keeps 70 % of each cloud) does not pull the pose, and the clouds can
/// slide along their surfaces. It runs from `start`, from `start` turned by each of
/// [`RESTART_ANGLES_DEG`] about each axis (12 starts) and from each rotation of
/// [`PROTOCOL_GRID_DEG`] with the centroids put together (27 starts), in parallel, then from
/// the best of those moved by the best shifts of [`SLIDE_GRID`] and from `start` itself moved
/// by those of [`NETWORK_SHIFTS`]. The best is the lowest trimmed alignment cost (nearest
/// [`RANKING_KEEP`] share), `start` itself included, among the answers whose rotation lies
/// within `range_deg` per axis
/// ([`largest_axis_angle_deg`]; [`default_rotation_range_deg`] is the trained range with
/// [`ROTATION_RANGE_SLACK_DEG`]), or among all when none does. Among the answers turned at most
/// [`VISIBILITY_TURN_DEG`] from it, the one of the lowest trimmed cost plus
/// [`VISIBILITY_WEIGHT`] times the visibility cost wins, and a last trimmed ICP over the
/// nearest [`POLISH_KEEP`] share settles it (unless that carries it out of the range). When
/// that answer leaves points of one crop that the other lacks on two sides of it (the cut
/// cost, [`visibility::Hulls::uncut`], over [`CUT_DOUBT`]), a second search ranks every pose
/// by the trimmed cost plus [`CUT_WEIGHT`] times the cut cost, and adds the protocol grid's
/// rotations with their best shifts ([`SECOND_SEARCH_SHIFTS`]) and the best one's slides;
/// its answer replaces the first only if it keeps the one cut (under [`CUT_DOUBT`]). When it
/// does not, the first answer's shifts of [`FAR_SLIDE_GRID`] (twice as far) are refined and
/// ranked alike, and their answer replaces the first when it keeps the cut at no higher
/// trimmed cost. When that does not hold either, the poses matched FPFH features agree with
/// ([`FEATURE_RANSAC`]) are refined alike, under the same rule. Clouds of more than
/// [`SEARCH_MAX_POINTS`] are searched on random subsets of that size, and the answer is then
/// fitted once more on every point ([`SearchOptions::max_points`]).
pub fn refine_with_plane_icp(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    start: &RigidTransform,
    range_deg: f64,
) -> Result<RigidTransform, PoseError> {
    refine_with_plane_icp_from(src, tgt, std::slice::from_ref(start), range_deg)
}

/// [`refine_with_plane_icp`] from several starts, each with its [`RESTART_ANGLES_DEG`] turns,
/// and from the [`PROTOCOL_GRID_DEG`] rotations (2 starts: 53 refinements); then the best of
/// those with its [`SLIDE_GRID`] shifts and the first start with its [`NETWORK_SHIFTS`]; the
/// lowest trimmed alignment cost within `range_deg` (the first start, unrefined, included)
/// and the visibility cost among the answers near it decide, and the [`POLISH_KEEP`] fit
/// settles the winner; a doubted winner ([`CUT_DOUBT`]) is searched again, then slid farther
/// when that search's answer is doubted too, and replaced by the second search's answer when
/// it keeps the cut, else by the far slides' and then by the feature search's when it keeps
/// the cut at no higher trimmed cost ([`SearchPath`]). Runs in the pair's
/// [`InputFrame`], where its distances and shifts are the protocol's.
pub fn refine_with_plane_icp_from(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    given: &[RigidTransform],
    range_deg: f64,
) -> Result<RigidTransform, PoseError> {
    refine_with_plane_icp_thinned_from(src, tgt, given, range_deg, 1)
}

/// [`refine_with_plane_icp_from`] whose search ICPs fit every `stride`-th source point first
/// ([`MAX_SEARCH_STRIDE`], [`THINNED_SEARCH_FULL_ITERATIONS`], [`THINNED_SEARCH_MIN_POINTS`]);
/// the last fit uses the whole source. Stride 1 is [`refine_with_plane_icp_from`]; a stride
/// outside 1..=[`MAX_SEARCH_STRIDE`] is refused.
pub fn refine_with_plane_icp_thinned_from(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    given: &[RigidTransform],
    range_deg: f64,
    stride: usize,
) -> Result<RigidTransform, PoseError> {
    let search = SearchOptions {
        stride,
        ..SearchOptions::FULL
    };
    Ok(refine_with_plane_icp_searched_from(src, tgt, given, range_deg, search)?.pose)
}

/// [`refine_with_plane_icp_from`] as `search` says ([`SearchOptions`]: the stride of the
/// search ICPs, whether two agreeing starts are accepted without the search, whether
/// twice-doubted answers are slid farther and features matched after that, and the most
/// points per cloud it searches), with the part of the refinement that answered. A stride
/// outside 1..=[`MAX_SEARCH_STRIDE`] is refused, and so is a cap from 1 to below
/// [`THINNED_SEARCH_MIN_POINTS`].
pub fn refine_with_plane_icp_searched_from(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    given: &[RigidTransform],
    range_deg: f64,
    search: SearchOptions,
) -> Result<Refined, PoseError> {
    check_search_stride(search.stride)?;
    check_search_max_points(search.max_points)?;
    let (frame, src, tgt) = InputFrame::pair_in(src, tgt);
    let given: Vec<RigidTransform> = given.iter().map(|g| frame.pose_in(g)).collect();
    let target = rcp_geom::IcpTarget::new(&tgt, true);
    Ok(refine_onto(&src, &target, &given, range_deg, search)?.out_of(&frame))
}

/// [`refine_with_plane_icp_searched_from`] onto an indexed target (with normals). Clouds
/// over [`SearchOptions::max_points`] are searched on random subsets of that size, and the
/// answer is then fitted once more ([`POLISH_KEEP`]) with every point.
fn refine_onto(
    src: &[[f32; 3]],
    target: &rcp_geom::IcpTarget,
    given: &[RigidTransform],
    range_deg: f64,
    search: SearchOptions,
) -> Result<Refined, PoseError> {
    let over = |n: usize| search.max_points != 0 && n > search.max_points;
    if !over(src.len()) && !over(target.points.len()) {
        return search_onto(src, target, given, range_deg, search);
    }
    // sizes are checked on the clouds as given, before any subset
    check_cloud_sizes(src, target.points)?;
    let (src_seed, tgt_seed) = SEARCH_SUBSET_SEEDS;
    let subset = |points: &[[f32; 3]], seed| {
        over(points.len()).then(|| rcp_geom::random_subset(points, search.max_points, seed))
    };
    let src_subset = subset(src, src_seed);
    let tgt_subset = subset(target.points, tgt_seed);
    let subset_target = tgt_subset
        .as_deref()
        .map(|points| rcp_geom::IcpTarget::new(points, true));
    let found = search_onto(
        src_subset.as_deref().unwrap_or(src),
        subset_target.as_ref().unwrap_or(target),
        given,
        range_deg,
        search,
    )?;
    // the search's last fit had the subsets' precision; every point gives the clouds' own
    let polished = polish_on(src, target, &found.pose);
    Ok(Refined {
        pose: unless_out_of_range(&found.pose, polished, range_deg),
        ..found
    })
}

/// [`refine_onto`] on clouds as they are.
fn search_onto(
    src: &[[f32; 3]],
    target: &rcp_geom::IcpTarget,
    given: &[RigidTransform],
    range_deg: f64,
    search: SearchOptions,
) -> Result<Refined, PoseError> {
    let clouds = Clouds::new(src, target, search.stride)?;
    // the search's first candidates; on the whole source also the gate's fits
    let whole_refined = clouds.thinned.is_none().then(|| clouds.refine_all(given));
    let check = clouds.check_hulls();
    if search.early_accept {
        // the gate judges fits of the whole source whatever the search's stride: its rule was
        // measured so, and with stride 4 thinned fits let a pose 32 deg off through (1000024)
        let fitted: Vec<RigidTransform> = match &whole_refined {
            Some(refined) => refined.iter().take(2).map(|r| r.0).collect(),
            None => given
                .par_iter()
                .take(2)
                .map(|s| clouds.fit_whole(s, crate::net::ALIGNMENT_KEEP))
                .collect(),
        };
        if let Some(pose) = agreed_answer(&clouds, &check, &fitted, range_deg) {
            return Ok(Refined {
                pose,
                path: SearchPath::Agreed,
            });
        }
    }
    let given_refined = whole_refined.unwrap_or_else(|| clouds.refine_all(given));
    let hulls = clouds.hulls(visibility::hull_directions());
    let first = first_search(&clouds, &hulls, given, given_refined, range_deg)?;
    if check.uncut(&first.answer) <= CUT_DOUBT {
        return Ok(Refined {
            pose: first.answer,
            path: SearchPath::Searched,
        });
    }
    // Clouds not cut by one plane each (a range sensor's views) leave even the true pose over
    // the doubt, and the cut cost then misleads: only an answer that keeps the one cut
    // replaces the first search's.
    let ranking = CutRanking::new(&clouds);
    let second = second_search(&clouds, &hulls, &ranking, &first, range_deg);
    if check.uncut(&second) <= CUT_DOUBT {
        return Ok(Refined {
            pose: second,
            path: SearchPath::SearchedAgain,
        });
    }
    if search.far_slides {
        let far = far_slide_search(&clouds, &hulls, &ranking, &first.answer, range_deg);
        if later_answer_holds(&clouds, &check, &far, &first.answer) {
            return Ok(Refined {
                pose: far,
                path: SearchPath::SlidFar,
            });
        }
    }
    if search.feature_search
        && let Some(matched) = feature_search(&clouds, &hulls, &ranking, range_deg)
        && later_answer_holds(&clouds, &check, &matched, &first.answer)
    {
        return Ok(Refined {
            pose: matched,
            path: SearchPath::FeatureMatched,
        });
    }
    Ok(Refined {
        pose: first.answer,
        path: SearchPath::StillDoubted,
    })
}

/// The answer of the first two of `fitted` (starts fitted by [`Clouds::fit_whole`]) when they
/// agree ([`SearchOptions::early_accept`]): each polished ([`Clouds::polish`]), both within
/// [`AGREEMENT_DEG`] and [`AGREEMENT_DISTANCE`] of each other, within `range_deg` and keeping
/// the one cut (`check`, [`CUT_DOUBT`]); and the probe, identity with the centroids put
/// together fitted and polished alike, either lands with the first start's answer or costs
/// more than [`PROBE_MARGIN`] over theirs. The one of the lower trimmed cost is the answer;
/// None otherwise. The probe runs only for starts that agree, so a pair that goes on to the
/// search pays two polishes more than the search itself (and, with a search stride over 1,
/// two fits of the whole source; one fit and polish more where the probe refuses).
fn agreed_answer(
    clouds: &Clouds,
    check: &visibility::Hulls,
    fitted: &[RigidTransform],
    range_deg: f64,
) -> Option<RigidTransform> {
    let [first, second, ..] = fitted else {
        return None;
    };
    let (first, second) = rayon::join(|| clouds.polish(first), || clouds.polish(second));
    let kept = |t: &RigidTransform| within_range(t, range_deg) && check.uncut(t) <= CUT_DOUBT;
    if !(together(&first, &second) && kept(&first) && kept(&second)) {
        return None;
    }
    let probe = clouds.fit_whole(&centroids_start(clouds), crate::net::ALIGNMENT_KEEP);
    let probe = clouds.polish(&probe);
    let (first_cost, second_cost) = (clouds.cost(&first), clouds.cost(&second));
    let (answer, cost) = if second_cost < first_cost {
        (second, second_cost)
    } else {
        (first, first_cost)
    };
    // a probe of NaN cost (degenerate clouds) vetoes nothing; NaN poses never agree
    let probe_elsewhere_as_cheap =
        !together(&first, &probe) && clouds.cost(&probe) <= (1.0 + PROBE_MARGIN) * cost;
    (!probe_elsewhere_as_cheap).then_some(answer)
}

/// Whether two answers lie within [`AGREEMENT_DEG`] and [`AGREEMENT_DISTANCE`] of each other.
fn together(a: &RigidTransform, b: &RigidTransform) -> bool {
    let apart = a.inverse().compose(b);
    apart.angle_degrees() <= AGREEMENT_DEG && apart.translation.norm() <= AGREEMENT_DISTANCE
}

/// Identity with the source's centroid put on the target's: the probe of [`agreed_answer`],
/// and the identity cell of the first search's [`PROTOCOL_GRID_DEG`] starts.
fn centroids_start(clouds: &Clouds) -> RigidTransform {
    RigidTransform::new(
        UnitQuaternion::identity(),
        mean_point(clouds.target.points) - mean_point(clouds.src),
    )
}

/// The clouds a plane refinement can fit: at least 3 points each.
fn check_cloud_sizes(src: &[[f32; 3]], tgt: &[[f32; 3]]) -> Result<(), PoseError> {
    if src.len() < 3 || tgt.len() < 3 {
        return Err(PoseError::Input(format!(
            "plane ICP refinement needs 3 points per cloud, got {} and {}",
            src.len(),
            tgt.len()
        )));
    }
    Ok(())
}

/// The last fit of an answer ([`Clouds::polish`]): [`PLANE_ICP_ITERATIONS`] alternations of
/// every point of `src` over the nearest [`POLISH_KEEP`] share.
fn polish_on(src: &[[f32; 3]], target: &rcp_geom::IcpTarget, t: &RigidTransform) -> RigidTransform {
    rcp_geom::trimmed_icp(src, target, *t, PLANE_ICP_ITERATIONS, POLISH_KEEP)
}

/// Both clouds of a refinement, indexed, and the source the search's ICPs fit first.
struct Clouds<'a> {
    src: &'a [[f32; 3]],
    /// Every [`Clouds::thinning_stride`]-th source point, or None to fit the whole source.
    thinned: Option<Vec<[f32; 3]>>,
    src_index: rcp_geom::KnnIndex,
    target: &'a rcp_geom::IcpTarget<'a>,
}

impl<'a> Clouds<'a> {
    fn new(
        src: &'a [[f32; 3]],
        target: &'a rcp_geom::IcpTarget<'a>,
        stride: usize,
    ) -> Result<Self, PoseError> {
        check_cloud_sizes(src, target.points)?;
        let stride = Self::thinning_stride(src.len(), stride);
        Ok(Self {
            src,
            thinned: (stride > 1).then(|| src.iter().step_by(stride).copied().collect()),
            src_index: rcp_geom::KnnIndex::new(src),
            target,
        })
    }

    /// `stride`, lowered so that the thinned source of `len` points keeps at least
    /// [`THINNED_SEARCH_MIN_POINTS`] (1 where it cannot).
    fn thinning_stride(len: usize, stride: usize) -> usize {
        (len / THINNED_SEARCH_MIN_POINTS).clamp(1, stride.max(1))
    }

    /// A search ICP from `start` fitting the nearest `keep` share: [`PLANE_ICP_ITERATIONS`]
    /// on the whole source, or on the thinned one and then
    /// [`THINNED_SEARCH_FULL_ITERATIONS`] on the whole.
    fn search_icp(&self, start: RigidTransform, keep: f64) -> RigidTransform {
        let Some(thinned) = &self.thinned else {
            return self.fit_whole(&start, keep);
        };
        let coarse = rcp_geom::trimmed_icp(thinned, self.target, start, PLANE_ICP_ITERATIONS, keep);
        rcp_geom::trimmed_icp(
            self.src,
            self.target,
            coarse,
            THINNED_SEARCH_FULL_ITERATIONS,
            keep,
        )
    }

    /// [`PLANE_ICP_ITERATIONS`] alternations from `start` over the nearest `keep` share of
    /// the whole source, whatever the stride: [`Clouds::search_icp`] at stride 1, the gate's
    /// fits ([`crate::net::ALIGNMENT_KEEP`]) and the polish ([`POLISH_KEEP`]).
    fn fit_whole(&self, start: &RigidTransform, keep: f64) -> RigidTransform {
        rcp_geom::trimmed_icp(self.src, self.target, *start, PLANE_ICP_ITERATIONS, keep)
    }

    /// The last fit of an answer: [`PLANE_ICP_ITERATIONS`] alternations over the nearest
    /// [`POLISH_KEEP`] share of the whole source.
    fn polish(&self, t: &RigidTransform) -> RigidTransform {
        polish_on(self.src, self.target, t)
    }

    /// A search ICP from `start` ([`Clouds::search_icp`]) and its trimmed cost.
    fn refine(&self, start: &RigidTransform, keep: f64) -> (RigidTransform, f32) {
        let r = self.search_icp(*start, keep);
        (r, self.cost(&r))
    }

    /// Every start refined as the search refines it ([`Clouds::refine`] with the search's
    /// [`crate::net::ALIGNMENT_KEEP`]).
    fn refine_all(&self, starts: &[RigidTransform]) -> Vec<(RigidTransform, f32)> {
        starts
            .par_iter()
            .map(|s| self.refine(s, crate::net::ALIGNMENT_KEEP))
            .collect()
    }

    /// Both clouds' hulls along `directions`.
    fn hulls(&self, directions: &'static [Vector3<f32>]) -> visibility::Hulls<'_> {
        visibility::Hulls::new(
            self.src,
            &self.src_index,
            self.target.points,
            &self.target.index,
            directions,
        )
    }

    /// The trimmed alignment cost of `pose` (nearest [`RANKING_KEEP`] share).
    fn cost(&self, pose: &RigidTransform) -> f32 {
        self.target
            .trimmed_cost(&pose.apply_all(self.src), RANKING_KEEP)
    }

    /// Both clouds' hulls along [`visibility::cut_check_directions`]: their cut cost of the
    /// first search's answer decides whether the second search runs, and of its answer
    /// whether that is kept.
    fn check_hulls(&self) -> visibility::Hulls<'_> {
        self.hulls(visibility::cut_check_directions())
    }
}

/// What the first search leaves: its answer, every candidate with its cost, and the
/// [`PROTOCOL_GRID_DEG`] starts.
struct FirstSearch {
    answer: RigidTransform,
    candidates: Vec<(RigidTransform, f32)>,
    protocol_grid: Vec<RigidTransform>,
}

/// The search of [`refine_with_plane_icp_from`] before any doubt: the given starts, their
/// [`RESTART_ANGLES_DEG`] turns and the [`PROTOCOL_GRID_DEG`] rotations refined, then the
/// [`SLIDE_GRID`] shifts of the best and the [`NETWORK_SHIFTS`] of the first start, ranked
/// by the trimmed cost and settled ([`settle`]). `given_refined`: the given starts already
/// refined ([`Clouds::refine`]).
fn first_search(
    clouds: &Clouds,
    hulls: &visibility::Hulls,
    given: &[RigidTransform],
    given_refined: Vec<(RigidTransform, f32)>,
    range_deg: f64,
) -> Result<FirstSearch, PoseError> {
    let Some(start) = given.first() else {
        return Err(PoseError::Input(
            "plane ICP refinement needs a start".to_string(),
        ));
    };
    let (src, target) = (clouds.src, clouds.target);
    let keep = crate::net::ALIGNMENT_KEEP;
    let centroid = mean_point(src);
    // the source turned about its centroid, then moved by the start
    let turned = |g: &RigidTransform, turn: UnitQuaternion<f64>| {
        g.compose(&RigidTransform::new(turn, centroid - turn * centroid))
    };
    let mut starts = Vec::new();
    // the protocol's range of rotations, whatever the network's pose, with the centroids put
    // together
    let target_centroid = mean_point(target.points);
    let mut protocol_grid = Vec::new();
    for a in PROTOCOL_GRID_DEG {
        for b in PROTOCOL_GRID_DEG {
            for c in PROTOCOL_GRID_DEG {
                let r = rxyz_deg(a, b, c);
                protocol_grid.push(RigidTransform::new(r, target_centroid - r * centroid));
            }
        }
    }
    starts.extend(&protocol_grid);
    for g in given {
        for angle in RESTART_ANGLES_DEG {
            for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
                for sign in [-1.0, 1.0] {
                    let turn = UnitQuaternion::from_scaled_axis(axis * (sign * angle.to_radians()));
                    starts.push(turned(g, turn));
                }
            }
        }
    }
    let refine = |s: &RigidTransform| clouds.refine(s, keep);
    let mut candidates = vec![(*start, clouds.cost(start))];
    candidates.extend(given_refined);
    candidates.par_extend(starts.par_iter().map(refine));
    let best = lowest_cost_in_range(&candidates, range_deg).expect("the start is a candidate");
    let mut slides = rcp_geom::best_shifts(src, target, &candidates[best].0, &SLIDE_GRID, keep);
    slides.extend(rcp_geom::best_shifts(
        src,
        target,
        start,
        &NETWORK_SHIFTS,
        keep,
    ));
    candidates.par_extend(slides.par_iter().map(refine));
    let answer = settle(clouds, hulls, &candidates, range_deg);
    Ok(FirstSearch {
        answer,
        candidates,
        protocol_grid,
    })
}

/// The cost by which the searches after a doubted answer ([`CUT_DOUBT`]) rank poses: the
/// trimmed cost plus [`CUT_WEIGHT`] times the cut cost along [`visibility::cut_directions`].
struct CutRanking<'c, 'a> {
    clouds: &'c Clouds<'a>,
    cut_hulls: visibility::Hulls<'c>,
}

impl<'c, 'a> CutRanking<'c, 'a> {
    fn new(clouds: &'c Clouds<'a>) -> Self {
        Self {
            clouds,
            cut_hulls: clouds.hulls(visibility::cut_directions()),
        }
    }

    fn cost(&self, t: &RigidTransform) -> f32 {
        self.clouds.cost(t) + CUT_WEIGHT * self.cut_hulls.uncut(t)
    }

    /// A search ICP fitting the nearest [`SECOND_SEARCH_KEEP`] share, and its cost.
    fn refine(&self, start: &RigidTransform) -> (RigidTransform, f32) {
        let r = self.clouds.search_icp(*start, SECOND_SEARCH_KEEP);
        (r, self.cost(&r))
    }

    /// The `count` shifts of `pose` by `grid` that place the source best: first by the
    /// trimmed cost of a subsample (the grid's shortlist), then by this cost.
    fn shifts(
        &self,
        pose: &RigidTransform,
        grid: &rcp_geom::ShiftGrid,
        count: usize,
    ) -> impl Iterator<Item = RigidTransform> + use<> {
        let clouds = self.clouds;
        let mut shortlist: Vec<(RigidTransform, f32)> =
            rcp_geom::best_shifts(clouds.src, clouds.target, pose, grid, RANKING_KEEP)
                .into_iter()
                .map(|t| (t, self.cost(&t)))
                .collect();
        shortlist.sort_by(|a, b| a.1.total_cmp(&b.1));
        shortlist.truncate(count);
        shortlist.into_iter().map(|(t, _)| t)
    }

    /// [`CutRanking::shifts`] of `pose` from a shortlist of [`SECOND_SEARCH_SLIDE_SHORTLIST`]
    /// cells of `grid`, the [`SLIDE_GRID`]`.starts` best each refined ([`CutRanking::refine`]):
    /// the slides of both searches after a doubt.
    fn refined_slides(
        &self,
        pose: &RigidTransform,
        grid: &rcp_geom::ShiftGrid,
    ) -> Vec<(RigidTransform, f32)> {
        let shortlist = rcp_geom::ShiftGrid {
            starts: SECOND_SEARCH_SLIDE_SHORTLIST,
            ..*grid
        };
        let slides: Vec<RigidTransform> =
            self.shifts(pose, &shortlist, SLIDE_GRID.starts).collect();
        slides.par_iter().map(|s| self.refine(s)).collect()
    }
}

/// The search that follows a doubted answer ([`CUT_DOUBT`]): every candidate of the first
/// search and its answer ranked again by [`CutRanking`]; each [`PROTOCOL_GRID_DEG`] start and
/// its best [`SECOND_SEARCH_SHIFTS`] refined by a [`SECOND_SEARCH_KEEP`] fit; the best of all
/// with its best [`SLIDE_GRID`] shifts (from a shortlist of [`SECOND_SEARCH_SLIDE_SHORTLIST`]);
/// settled ([`settle`]).
fn second_search(
    clouds: &Clouds,
    hulls: &visibility::Hulls,
    ranking: &CutRanking,
    first: &FirstSearch,
    range_deg: f64,
) -> RigidTransform {
    let mut candidates: Vec<(RigidTransform, f32)> = first
        .candidates
        .par_iter()
        .map(|(t, _)| *t)
        .chain(rayon::iter::once(first.answer))
        .map(|t| (t, ranking.cost(&t)))
        .collect();
    let grid_starts: Vec<RigidTransform> = first
        .protocol_grid
        .par_iter()
        .flat_map_iter(|s| {
            ranking
                .shifts(s, &SECOND_SEARCH_SHIFTS, SECOND_SEARCH_REFINED_SHIFTS)
                .chain(std::iter::once(*s))
        })
        .collect();
    candidates.par_extend(grid_starts.par_iter().map(|s| ranking.refine(s)));
    let best = lowest_cost_in_range(&candidates, range_deg).expect("the answer is a candidate");
    let slides = ranking.refined_slides(&candidates[best].0, &SLIDE_GRID);
    candidates.extend(slides);
    settle(clouds, hulls, &candidates, range_deg)
}

/// The search that follows when the second search's answer breaks the cut too: the first
/// search's `answer` and its best [`FAR_SLIDE_GRID`] shifts ([`CutRanking::refined_slides`],
/// as the second search slides its best), settled ([`settle`]).
fn far_slide_search(
    clouds: &Clouds,
    hulls: &visibility::Hulls,
    ranking: &CutRanking,
    answer: &RigidTransform,
    range_deg: f64,
) -> RigidTransform {
    let mut candidates = vec![(*answer, ranking.cost(answer))];
    candidates.extend(ranking.refined_slides(answer, &FAR_SLIDE_GRID));
    settle(clouds, hulls, &candidates, range_deg)
}

/// Whether the answer of a search after both doubted ones (the far slides, the feature
/// search), `later`, replaces the first search's `first`: it keeps the one cut (`check`,
/// [`CUT_DOUBT`]) and its trimmed cost ([`RANKING_KEEP`]) is no higher. The failures these
/// searches are for are search failures, whose true pose costs less than the first answer; a
/// far answer that keeps the cut only by costing more traded a slide for a turn (15000128:
/// 2.29 deg / 0.196 became 5.39 deg / 0.047 without the cost condition).
fn later_answer_holds(
    clouds: &Clouds,
    check: &visibility::Hulls,
    later: &RigidTransform,
    first: &RigidTransform,
) -> bool {
    check.uncut(later) <= CUT_DOUBT && clouds.cost(later) <= clouds.cost(first)
}

/// The search that follows when the far slides' answer does not hold either
/// ([`SearchOptions::feature_search`]): FPFH descriptors ([`FEATURE_RADIUS`]) of at most
/// [`FEATURE_POINTS`] points of each cloud, each source point matched to the nearest target
/// descriptor, the [`FEATURE_RANSAC`] hypotheses within `range_deg` refined by
/// [`CutRanking::refine`] and settled ([`settle`]). None when no hypothesis is found.
fn feature_search(
    clouds: &Clouds,
    hulls: &visibility::Hulls,
    ranking: &CutRanking,
    range_deg: f64,
) -> Option<RigidTransform> {
    let hypotheses = feature_hypotheses(clouds.src, clouds.target.points, range_deg);
    if hypotheses.is_empty() {
        return None;
    }
    let candidates: Vec<(RigidTransform, f32)> = hypotheses
        .par_iter()
        .map(|(h, _)| ranking.refine(h))
        .collect();
    Some(settle(clouds, hulls, &candidates, range_deg))
}

/// The [`FEATURE_RANSAC`] hypotheses (motion, inliers; the most inliers first) of FPFH
/// features matched between even samples of at most [`FEATURE_POINTS`] points of `src` and
/// `tgt` (clouds in the trained frame), turned at most `range_deg` about each axis.
/// Rotation-invariant: they do not depend on how far the pair is turned.
pub fn feature_hypotheses(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    range_deg: f64,
) -> Vec<(RigidTransform, usize)> {
    let sample = |points: &[[f32; 3]]| -> Vec<[f32; 3]> {
        let stride = points.len().div_ceil(FEATURE_POINTS).max(1);
        points.iter().step_by(stride).copied().collect()
    };
    let (src, tgt) = (sample(src), sample(tgt));
    let describe = |points: &[[f32; 3]]| {
        rcp_geom::fpfh(points, &rcp_geom::outward_normals(points), FEATURE_RADIUS)
    };
    let (src_features, tgt_features) = rayon::join(|| describe(&src), || describe(&tgt));
    let matches = rcp_geom::feature_matches(&src_features, &tgt_features);
    rcp_geom::ransac_poses(&src, &tgt, &matches, &FEATURE_RANSAC, &|t| {
        within_range(t, range_deg)
    })
}

/// The answer among `candidates` (pose, cost): the lowest cost within `range_deg`
/// ([`lowest_cost_in_range`]); among the candidates turned at most [`VISIBILITY_TURN_DEG`]
/// from it, the lowest cost plus [`VISIBILITY_WEIGHT`] times the visibility cost (`hulls`,
/// along [`visibility::hull_directions`]); settled by a trimmed ICP over the nearest
/// [`POLISH_KEEP`] share, unless that carries it out of the range.
fn settle(
    clouds: &Clouds,
    hulls: &visibility::Hulls,
    candidates: &[(RigidTransform, f32)],
    range_deg: f64,
) -> RigidTransform {
    let best = lowest_cost_in_range(candidates, range_deg).expect("the start is a candidate");
    let chosen = candidates[best].0;
    let near: Vec<(RigidTransform, f32)> = candidates
        .par_iter()
        .filter(|(t, _)| t.rotation.angle_to(&chosen.rotation) <= VISIBILITY_TURN_DEG.to_radians())
        .map(|(t, c)| (*t, c + VISIBILITY_WEIGHT * hulls.unexplained(t)))
        .collect();
    let best = near
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .expect("the best is near itself");
    unless_out_of_range(&best.0, clouds.polish(&best.0), range_deg)
}

/// `polished`, the last fit of `answer`, unless it carries an answer within the rotation
/// range out of it: then `answer` itself.
fn unless_out_of_range(
    answer: &RigidTransform,
    polished: RigidTransform,
    range_deg: f64,
) -> RigidTransform {
    if within_range(answer, range_deg) && !within_range(&polished, range_deg) {
        *answer
    } else {
        polished
    }
}

impl RcpPoseEstimator {
    /// [`RcpPoseEstimator::pose`] refined by [`refine_with_plane_icp_searched_from`] its pose
    /// and the pose of point-to-point ICP from identity (when ICP finds one), as
    /// [`RcpPoseEstimator::search_options`] say (stride, early answer, far slides, feature
    /// search, the most points searched). Measured on two selection splits of 30 pairs (seeds 3000000 and 5000000, 7
    /// iterations), mean Error(R) with the single-axis restarts only (session 7): from the
    /// network's pose alone 2.07 and
    /// 2.81 deg, from ICP's alone 7.08 and 8.50, from both 1.64 and 1.66 (Error(t) 0.043 and
    /// 0.044, 2 and 1 pairs over 5 deg); with session 8's grid turns of the network's pose and the
    /// rotation range ([`ROTATION_RANGE_SLACK_DEG`]) 0.77 and 1.18 (Error(t) 0.022 and 0.050,
    /// none over 5 deg; grids of 30, 60 and 5 levels to 45 gave 1.60 and 1.04, 0.92 and 1.13,
    /// 0.87 and 1.07). `cargo build --release -p rcp-pose --example pose_search`.
    pub fn pose_refined_by_plane_icp(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<RigidTransform, PoseError> {
        Ok(self
            .pose_refined_by_plane_icp_explained(src, tgt, iterations)?
            .pose)
    }

    /// [`RcpPoseEstimator::pose_refined_by_plane_icp`] with the part of the refinement that
    /// answered ([`SearchPath`]).
    pub fn pose_refined_by_plane_icp_explained(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<Refined, PoseError> {
        let (frame, src, tgt) = InputFrame::pair_in(src, tgt);
        let network = self.pose_in_frame(&src, &tgt, iterations)?;
        // one index of the target serves ICP and the refinement
        let target = rcp_geom::IcpTarget::new(&tgt, true);
        let mut starts = vec![network];
        let icp =
            rcp_geom::icp_with_index(&src, &target.index, &tgt, &rcp_geom::IcpParams::default());
        if let Ok(r) = icp {
            starts.push(r.transform);
        }
        let refined = refine_onto(&src, &target, &starts, self.rotation_range_deg, self.search)?;
        Ok(refined.out_of(&frame))
    }

    /// [`RcpPoseEstimator::pose`] refined by [`refine_with_icp`], both in the pair's frame.
    pub fn pose_refined_by_icp(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<RigidTransform, PoseError> {
        let (frame, src, tgt) = InputFrame::pair_in(src, tgt);
        let start = self.pose_in_frame(&src, &tgt, iterations)?;
        Ok(frame.pose_out(&icp_from(&src, &tgt, start)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rcp_sim::{ShapeSplit, generate_pose_pair};

    /// The shipped pose weights.
    fn shipped() -> RcpPoseEstimator {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../weights/rcp-pose.safetensors"
        );
        RcpPoseEstimator::from_safetensors(Path::new(path)).unwrap()
    }

    /// Asserts that `refined` lies under `max_deg` and 0.01 from `truth`.
    fn assert_lands_on(truth: &RigidTransform, refined: &RigidTransform, max_deg: f64) {
        let off = truth.inverse().compose(refined);
        assert!(
            off.angle_degrees() < max_deg && off.translation.norm() < 0.01,
            "{} deg, {} off",
            off.angle_degrees(),
            off.translation.norm()
        );
    }

    /// Validation pair `seed` as a client in metres might send it: `scale` times the size, 30 m
    /// away; with its true motion in that place.
    fn placed_far_and_large(
        seed: u64,
        scale: f64,
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, RigidTransform) {
        let pair = generate_pose_pair(ShapeSplit::Validation, seed);
        let away = Vector3::new(30.0, -4.0, 1.0);
        let place = |points: &[[f32; 3]]| -> Vec<[f32; 3]> {
            points
                .iter()
                .map(|p| {
                    let q = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) * scale + away;
                    [q.x as f32, q.y as f32, q.z as f32]
                })
                .collect()
        };
        let truth = crate::train::transform_of(&pair).unwrap();
        let r = truth.rotation;
        let placed_truth = RigidTransform::new(r, truth.translation * scale + away - r * away);
        (place(&pair.src), place(&pair.tgt), placed_truth)
    }

    /// Validation pair 3000000 as a client in metres might send it: ten times the size, 30 m
    /// away. Its refinement without the frame ended 69 deg off (at ten times the size about the
    /// origin); in the frame the served pose lands as on the simulated pair.
    #[test]
    fn a_pair_far_away_and_ten_times_the_size_is_registered_in_the_trained_frame() {
        let est = shipped();
        let scale = 10.0;
        let (src, tgt, placed_truth) = placed_far_and_large(3_000_000, scale);
        let served = est.pose_refined_by_plane_icp(&src, &tgt, 7).unwrap();
        // the translation of a motion about an origin 30 m away carries the rotation error
        // times 30 m: compare where both send the source's centre
        let centre = mean_point(&src);
        let send = |t: &RigidTransform| t.rotation * centre + t.translation;
        let off = send(&placed_truth) - send(&served);
        let turned = placed_truth
            .rotation
            .angle_to(&served.rotation)
            .to_degrees();
        assert!(
            turned < 2.0 && off.norm() < 0.02 * scale,
            "{turned} deg; the source's centre {} m off",
            off.norm()
        );
    }

    #[test]
    fn a_thinned_search_keeps_small_clouds_whole_and_stride_one_fits_every_point() {
        // a protocol crop (1434 points), a view of a far object, a small view, and stride 1
        for (len, stride, thinned) in [(1434, 4, 4), (700, 4, 2), (300, 4, 1), (1434, 1, 1)] {
            assert_eq!(
                Clouds::thinning_stride(len, stride),
                thinned,
                "{len} points"
            );
        }
        let src: Vec<[f32; 3]> = (0..1434).map(|i| [i as f32, 0.0, 0.0]).collect();
        let target = rcp_geom::IcpTarget::new(&src, true);
        let thinned = Clouds::new(&src, &target, 4).unwrap().thinned.unwrap();
        assert_eq!(thinned.len(), 359);
        assert_eq!((thinned[0], thinned[1]), (src[0], src[4]));
        assert!(Clouds::new(&src, &target, 1).unwrap().thinned.is_none());
        let mut est = RcpPoseEstimator::with_seed(0, &PoseConfig::default()).unwrap();
        assert_eq!(est.search_stride(), 1);
        let (src4, tgt4) = (&src[..64], &src[..64]);
        for bad in [0, MAX_SEARCH_STRIDE + 1] {
            let err = est.set_search_stride(bad).unwrap_err().to_string();
            assert!(err.contains("search stride"), "{err}");
            let free = refine_with_plane_icp_thinned_from(src4, tgt4, &[], 55.0, bad);
            assert!(free.unwrap_err().to_string().contains("search stride"));
        }
        est.set_search_stride(MAX_SEARCH_STRIDE).unwrap();
        assert_eq!(est.search_stride(), MAX_SEARCH_STRIDE);
    }

    /// Two starts that settle in one basin answer without the search, whatever the search's
    /// stride; starts that settle apart are searched.
    #[test]
    fn agreeing_starts_answer_without_the_search_and_others_are_searched() {
        let pair = generate_pose_pair(ShapeSplit::Validation, 3_000_002);
        let truth = crate::train::transform_of(&pair).unwrap();
        let icp = rcp_geom::icp(&pair.src, &pair.tgt, &rcp_geom::IcpParams::default())
            .unwrap()
            .transform;
        let turn = |deg: f64| {
            let r = UnitQuaternion::from_scaled_axis(Vector3::x() * deg.to_radians());
            RigidTransform::new(r, Vector3::zeros()).compose(&icp)
        };
        let range = default_rotation_range_deg();
        let refine = |starts: &[RigidTransform], search| {
            refine_with_plane_icp_searched_from(&pair.src, &pair.tgt, starts, range, search)
                .unwrap()
        };
        // ICP's pose and the same turned by 3 degrees settle together
        let near = [icp, turn(3.0)];
        let agreed = refine(&near, SearchOptions::SERVED);
        assert_eq!(agreed.path, SearchPath::Agreed);
        assert_lands_on(&truth, &agreed.pose, 2.0);
        let searched = refine(&near, SearchOptions::FULL);
        assert_eq!(searched.path, SearchPath::Searched);
        assert_lands_on(&truth, &searched.pose, 2.0);
        // turned by 90 degrees, the second start settles elsewhere: the search decides, and
        // its answer is the whole search's
        let apart = [icp, turn(90.0)];
        let gated = refine(&apart, SearchOptions::SERVED);
        assert_ne!(gated.path, SearchPath::Agreed);
        assert_lands_on(&truth, &gated.pose, 2.0);
        // with the search thinned, the gate still fits the whole source: the same answer
        let thinned = SearchOptions {
            stride: MAX_SEARCH_STRIDE,
            ..SearchOptions::SERVED
        };
        assert_eq!(refine(&near, thinned), agreed);
    }

    /// Validation pair 15000112, near a symmetry: the network's pose and ICP's settle together
    /// 43 degrees off, with the cut kept; the probe settles elsewhere at about their cost, so
    /// the search runs and finds the true pose.
    #[test]
    fn two_starts_agreeing_on_a_symmetric_pose_are_overruled_by_the_probe() {
        let est = shipped();
        let pair = generate_pose_pair(ShapeSplit::Validation, 15_000_112);
        let truth = crate::train::transform_of(&pair).unwrap();
        let icp = rcp_geom::icp(&pair.src, &pair.tgt, &rcp_geom::IcpParams::default())
            .unwrap()
            .transform;
        let starts = [est.pose(&pair.src, &pair.tgt, 7).unwrap(), icp];
        // the case: both starts, refined and polished, agree on a pose far off that keeps the cut
        let target = rcp_geom::IcpTarget::new(&pair.tgt, true);
        let clouds = Clouds::new(&pair.src, &target, 1).unwrap();
        let check = clouds.check_hulls();
        let range = default_rotation_range_deg();
        let settled: Vec<RigidTransform> = clouds
            .refine_all(&starts)
            .iter()
            .map(|(t, _)| clouds.polish(t))
            .collect();
        assert!(together(&settled[0], &settled[1]));
        for t in &settled {
            assert!(within_range(t, range) && check.uncut(t) <= CUT_DOUBT);
            let off = truth.inverse().compose(t).angle_degrees();
            assert!(
                off > 30.0,
                "the case needs starts agreeing off the truth: {off} deg"
            );
        }
        // the probe lands elsewhere, at most PROBE_MARGIN over their cost
        let probe = clouds.fit_whole(&centroids_start(&clouds), crate::net::ALIGNMENT_KEEP);
        let probe = clouds.polish(&probe);
        assert!(!together(&settled[0], &probe));
        let cost = clouds.cost(&settled[0]).min(clouds.cost(&settled[1]));
        assert!(clouds.cost(&probe) <= (1.0 + PROBE_MARGIN) * cost);
        let served = refine_with_plane_icp_searched_from(
            &pair.src,
            &pair.tgt,
            &starts,
            range,
            SearchOptions::SERVED,
        )
        .unwrap();
        assert_ne!(served.path, SearchPath::Agreed);
        assert_lands_on(&truth, &served.pose, 2.0);
    }

    /// The thinned search from ICP's pose on a validation pair fits other points than the
    /// whole-source search and still lands within 2 degrees and 0.01 of the truth.
    #[test]
    fn a_search_thinned_to_every_fourth_point_still_registers_a_protocol_pair() {
        let pair = generate_pose_pair(ShapeSplit::Validation, 3_000_001);
        let truth = crate::train::transform_of(&pair).unwrap();
        let icp = rcp_geom::icp(&pair.src, &pair.tgt, &rcp_geom::IcpParams::default())
            .unwrap()
            .transform;
        let range = default_rotation_range_deg();
        let whole = refine_with_plane_icp_from(&pair.src, &pair.tgt, &[icp], range).unwrap();
        assert_lands_on(&truth, &whole, 2.0);
        let four =
            refine_with_plane_icp_thinned_from(&pair.src, &pair.tgt, &[icp], range, 4).unwrap();
        assert_ne!(four, whole, "the thinned search fits other points");
        assert_lands_on(&truth, &four, 2.0);
    }

    /// A validation pair of the protocol with `points` sampled on the shape before the crops.
    fn dense_pair(seed: u64, points: usize) -> rcp_io::PosePair {
        let mut cfg = rcp_sim::SimConfig::default();
        cfg.pose.points = points;
        rcp_sim::generate_pose_detail(ShapeSplit::Validation, seed, &cfg).pair
    }

    #[test]
    fn clouds_over_the_cap_are_searched_on_subsets_and_clouds_under_it_whole() {
        let range = default_rotation_range_deg();
        let refine = |pair: &rcp_io::PosePair, max_points: usize| {
            let icp = rcp_geom::icp(&pair.src, &pair.tgt, &rcp_geom::IcpParams::default())
                .unwrap()
                .transform;
            let search = SearchOptions {
                max_points,
                ..SearchOptions::FULL
            };
            refine_with_plane_icp_searched_from(&pair.src, &pair.tgt, &[icp], range, search)
                .unwrap()
                .pose
        };
        // 4096 points per shape: crops of about 2867, over the cap
        let dense = dense_pair(3_000_001, 4096);
        assert!(dense.src.len() > SEARCH_MAX_POINTS && dense.tgt.len() > SEARCH_MAX_POINTS);
        let truth = crate::train::transform_of(&dense).unwrap();
        let capped = refine(&dense, SEARCH_MAX_POINTS);
        let every = refine(&dense, 0);
        assert_ne!(capped, every, "the capped search fits other points");
        assert_lands_on(&truth, &capped, 1.0);
        assert_lands_on(&truth, &every, 1.0);
        // the last fit used every point: fitting again from the answer on every point moves
        // it by no more than noise
        let (frame, src, tgt) = InputFrame::pair_in(&dense.src, &dense.tgt);
        let target_in = rcp_geom::IcpTarget::new(&tgt, true);
        let again = Clouds::new(&src, &target_in, 1)
            .unwrap()
            .polish(&frame.pose_in(&capped));
        let moved = frame.pose_in(&capped).inverse().compose(&again);
        assert!(
            moved.angle_degrees() < 0.02 && moved.translation.norm() < 2e-4,
            "another fit on every point moved the answer {:.4} deg, {:.6}",
            moved.angle_degrees(),
            moved.translation.norm()
        );
        // only the source over the cap: its subset is searched against the whole target
        let mut uneven = dense.clone();
        uneven.tgt = uneven.tgt.iter().step_by(2).copied().collect();
        assert!(uneven.tgt.len() <= SEARCH_MAX_POINTS);
        let uneven_capped = refine(&uneven, SEARCH_MAX_POINTS);
        assert_ne!(
            uneven_capped,
            refine(&uneven, 0),
            "the source alone is capped"
        );
        assert_lands_on(&truth, &uneven_capped, 1.0);
        // protocol crops (about 1434 points) are under the cap: searched whole, bit for bit
        let pair = generate_pose_pair(ShapeSplit::Validation, 3_000_001);
        assert!(pair.src.len() <= SEARCH_MAX_POINTS && pair.tgt.len() <= SEARCH_MAX_POINTS);
        assert_eq!(refine(&pair, SEARCH_MAX_POINTS), refine(&pair, 0));
    }

    #[test]
    fn the_search_cap_is_zero_or_enough_points_for_an_outline() {
        let mut est = RcpPoseEstimator::with_seed(0, &PoseConfig::default()).unwrap();
        assert_eq!(est.search_max_points(), SEARCH_MAX_POINTS);
        for bad in [1, THINNED_SEARCH_MIN_POINTS - 1] {
            let err = est.set_search_max_points(bad).unwrap_err().to_string();
            assert!(err.contains("search max points"), "{err}");
            let search = SearchOptions {
                max_points: bad,
                ..SearchOptions::FULL
            };
            let free = refine_with_plane_icp_searched_from(&[], &[], &[], 55.0, search);
            assert!(free.unwrap_err().to_string().contains("search max points"));
        }
        for good in [0, THINNED_SEARCH_MIN_POINTS, 32768] {
            est.set_search_max_points(good).unwrap();
            assert_eq!(est.search_max_points(), good);
        }
    }

    #[test]
    fn largest_axis_angle_reads_the_protocols_composition() {
        for (a, b, c) in [(10.0, -44.0, 30.0), (-50.0, 5.0, 20.0), (0.0, 0.0, -45.0)] {
            let want = f64::max(f64::abs(a), f64::max(f64::abs(b), f64::abs(c)));
            let got = largest_axis_angle_deg(&rxyz_deg(a, b, c));
            assert!((got - want).abs() < 1e-9, "{a} {b} {c}: {got}");
        }
        // a half turn is outside any range the protocol draws from
        assert!(largest_axis_angle_deg(&rxyz_deg(0.0, 0.0, 180.0)) > 170.0);
    }

    /// An exact copy turned 80 degrees about z, refined from a 40-degree start: within the
    /// default range the answer stays inside 55 degrees per axis; with the range opened to 180
    /// the grid turns reach the true pose.
    #[test]
    fn the_rotation_range_bounds_the_answer_and_180_lifts_it() {
        let src = generate_pose_pair(ShapeSplit::Validation, 11).src;
        let truth = RigidTransform::new(rxyz_deg(0.0, 0.0, 80.0), Vector3::new(0.1, 0.0, 0.0));
        let tgt = truth.apply_all(&src);
        let start = RigidTransform::new(rxyz_deg(0.0, 0.0, 40.0), Vector3::zeros());
        let bounded =
            refine_with_plane_icp(&src, &tgt, &start, default_rotation_range_deg()).unwrap();
        assert!(largest_axis_angle_deg(&bounded.rotation) <= default_rotation_range_deg());
        let open = refine_with_plane_icp(&src, &tgt, &start, 180.0).unwrap();
        let off = truth.inverse().compose(&open);
        assert!(
            off.angle_degrees() < 0.5 && off.translation.norm() < 0.01,
            "with no range the true pose is found: {} deg, {} off",
            off.angle_degrees(),
            off.translation.norm()
        );
    }

    /// A staircase of `steps` steps (tread and riser 0.3, 0.6 wide), 200 random points on each
    /// tread and riser: a regular lattice would match itself shifted by whole spacings.
    fn staircase(steps: usize) -> Vec<[f32; 3]> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (run, width) = (0.3f32, 0.6f32);
        let mut points = Vec::new();
        for i in 0..steps {
            let base = i as f32 * run;
            for _ in 0..200 {
                let (a, z) = (rng.random_range(0.0..run), rng.random_range(0.0..width));
                points.push([base + a, base + run, z]); // tread
                let (a, z) = (rng.random_range(0.0..run), rng.random_range(0.0..width));
                points.push([base, base + a, z]); // riser
            }
        }
        points
    }

    /// Started a step off, trimmed ICP keeps the staircase there (two of three steps match
    /// exactly) and no rotation restart reaches the right step; the shift grid does.
    #[test]
    fn a_repeating_shape_started_a_step_off_is_moved_back() {
        let src = staircase(3);
        let truth = RigidTransform::new(rxyz_deg(10.0, -5.0, 20.0), Vector3::new(0.1, -0.2, 0.05));
        let tgt = truth.apply_all(&src);
        let step = RigidTransform::new(UnitQuaternion::identity(), Vector3::new(0.3, 0.3, 0.0));
        let start = truth.compose(&step);
        let target = rcp_geom::IcpTarget::new(&tgt, true);
        let stuck = rcp_geom::trimmed_icp(&src, &target, start, PLANE_ICP_ITERATIONS, 0.7);
        assert!(
            truth.inverse().compose(&stuck).translation.norm() > 0.2,
            "the case needs the search: ICP alone found the right step"
        );
        let refined =
            refine_with_plane_icp(&src, &tgt, &start, default_rotation_range_deg()).unwrap();
        assert_lands_on(&truth, &refined, 0.5);
    }

    /// A training pair started with the rotation 73 degrees off (the translation right): the
    /// turns about the start end 23 degrees off, a [`PROTOCOL_GRID_DEG`] start finds the truth.
    #[test]
    fn a_start_turned_far_off_is_overruled_by_the_protocol_grid() {
        let p = generate_pose_pair(ShapeSplit::Train, 617);
        let truth = crate::train::transform_of(&p).unwrap();
        let turn = UnitQuaternion::from_scaled_axis(Vector3::new(0.9, -0.9, 0.0));
        let start = RigidTransform::new(turn * truth.rotation, truth.translation);
        let refined =
            refine_with_plane_icp(&p.src, &p.tgt, &start, default_rotation_range_deg()).unwrap();
        assert_lands_on(&truth, &refined, 1.0);
    }

    /// A training pair started with the rotation 10 degrees off and the translation 0.4 off:
    /// refined as it is, the start turns into a wrong basin 33 degrees away, and the best
    /// answer's shifts do not bring it back; the start's own shifts ([`NETWORK_SHIFTS`]) do.
    #[test]
    fn a_start_far_off_in_translation_is_shifted_before_it_is_refined() {
        let p = generate_pose_pair(ShapeSplit::Train, 500);
        let truth = crate::train::transform_of(&p).unwrap();
        let turn = UnitQuaternion::from_scaled_axis(Vector3::new(0.1, -0.1, 0.1));
        let start = RigidTransform::new(
            turn * truth.rotation,
            truth.translation + Vector3::new(0.0, 0.0, 0.4),
        );
        let refined =
            refine_with_plane_icp(&p.src, &p.tgt, &start, default_rotation_range_deg()).unwrap();
        assert_lands_on(&truth, &refined, 1.0);
    }

    /// Two 70 % crops of a training shape that share less than 70 % of the source: fitting
    /// the nearest 70 % pulls the true pose 2 degrees off, the served refinement (whose last
    /// fit keeps [`POLISH_KEEP`]) stays on it.
    #[test]
    fn crops_sharing_little_are_settled_by_the_polish() {
        let p = generate_pose_pair(ShapeSplit::Train, 510);
        let truth = crate::train::transform_of(&p).unwrap();
        let off = |t: &RigidTransform| truth.inverse().compose(t).angle_degrees();
        let target = rcp_geom::IcpTarget::new(&p.tgt, true);
        let at_70 = rcp_geom::trimmed_icp(&p.src, &target, truth, PLANE_ICP_ITERATIONS, 0.7);
        assert!(
            off(&at_70) > 1.5,
            "the case needs the polish: the 70 % fit stays {} deg from the truth",
            off(&at_70)
        );
        let refined =
            refine_with_plane_icp(&p.src, &p.tgt, &truth, default_rotation_range_deg()).unwrap();
        assert!(off(&refined) < 0.5, "{} deg", off(&refined));
    }

    #[test]
    fn a_cheaper_pose_outside_the_rotation_range_loses_unless_none_is_inside() {
        let pose = |r| RigidTransform::new(r, Vector3::zeros());
        let near = (pose(rxyz_deg(20.0, 0.0, 0.0)), 0.03);
        let flipped = (pose(rxyz_deg(0.0, 0.0, 170.0)), 0.02);
        let range = 55.0;
        assert_eq!(lowest_cost_in_range(&[flipped, near], range), Some(1));
        let also_near = (pose(rxyz_deg(0.0, -50.0, 10.0)), 0.025);
        assert_eq!(
            lowest_cost_in_range(&[flipped, near, also_near], range),
            Some(2)
        );
        let far = (pose(rxyz_deg(90.0, 0.0, 0.0)), 0.04);
        assert_eq!(lowest_cost_in_range(&[far, flipped], range), Some(1));
        assert_eq!(lowest_cost_in_range(&[], range), None);
    }

    #[test]
    fn batch_norm_mode_is_switchable_and_used() {
        let mut est = RcpPoseEstimator::with_seed(4, &PoseConfig::default()).unwrap();
        let mut p = generate_pose_pair(ShapeSplit::Validation, 3);
        p.src.truncate(256);
        p.tgt.truncate(256);
        assert_eq!(est.mode(), Mode::Eval);
        let running = est.pose(&p.src, &p.tgt, 1).unwrap();
        est.set_norm_from_input(true);
        assert_eq!(est.mode(), Mode::EvalInputStats);
        let own = est.pose(&p.src, &p.tgt, 1).unwrap();
        assert_ne!(running.translation, own.translation);
        est.set_norm_from_input(false);
        assert_eq!(
            est.pose(&p.src, &p.tgt, 1).unwrap().translation,
            running.translation
        );
    }

    /// Validation pair 3000021 cut as a depth camera sees it (`rcp-sim pose --crop view`):
    /// even the right answer leaves the points one view lacks around its outline, not beyond
    /// one plane, so it is doubted; the second search's answer, 19 deg off and still doubted,
    /// must not replace it, nor the far slides' answer, which breaks the cut too, nor the
    /// feature search's.
    #[test]
    fn a_second_answer_that_breaks_the_cut_too_does_not_replace_the_first() {
        let cfg = rcp_sim::SimConfig {
            pose: rcp_sim::PoseConfig {
                crop: rcp_sim::pose::Crop::View,
                ..Default::default()
            },
            ..Default::default()
        };
        let pair = rcp_sim::generate_pose_detail(ShapeSplit::Validation, 3_000_021, &cfg).pair;
        assert!(InputFrame::for_source(&pair.src).is_identity());
        let truth = crate::train::transform_of(&pair).unwrap();
        let icp = rcp_geom::icp(&pair.src, &pair.tgt, &rcp_geom::IcpParams::default())
            .unwrap()
            .transform;
        let target = rcp_geom::IcpTarget::new(&pair.tgt, true);
        let clouds = Clouds::new(&pair.src, &target, 1).unwrap();
        let hulls = clouds.hulls(visibility::hull_directions());
        let range = default_rotation_range_deg();
        let first =
            first_search(&clouds, &hulls, &[icp], clouds.refine_all(&[icp]), range).unwrap();
        assert!(clouds.check_hulls().uncut(&first.answer) > CUT_DOUBT);
        let ranking = CutRanking::new(&clouds);
        let second = second_search(&clouds, &hulls, &ranking, &first, range);
        assert!(clouds.check_hulls().uncut(&second) > CUT_DOUBT);
        assert!(truth.inverse().compose(&second).angle_degrees() > 10.0);
        let far = far_slide_search(&clouds, &hulls, &ranking, &first.answer, range);
        assert!(clouds.check_hulls().uncut(&far) > CUT_DOUBT);
        let matched = feature_search(&clouds, &hulls, &ranking, range).expect("hypotheses");
        assert!(!later_answer_holds(
            &clouds,
            &clouds.check_hulls(),
            &matched,
            &first.answer
        ));
        let served = refine_with_plane_icp_searched_from(
            &pair.src,
            &pair.tgt,
            &[icp],
            range,
            SearchOptions::FULL,
        )
        .unwrap();
        assert_eq!(served.path, SearchPath::StillDoubted);
        assert_eq!(served.pose, first.answer);
        assert!(truth.inverse().compose(&served.pose).angle_degrees() < 2.0);
    }

    /// Training pair 706 from the identity: the first search settles 0.32 along the shape,
    /// and its answer leaves points that the target lacks on two sides of it; the second
    /// search, ranking by the cut cost too, finds the true pose.
    #[test]
    fn an_answer_that_breaks_the_one_cut_is_searched_again() {
        let p = generate_pose_pair(ShapeSplit::Train, 706);
        let truth = crate::train::transform_of(&p).unwrap();
        let target = rcp_geom::IcpTarget::new(&p.tgt, true);
        let clouds = Clouds::new(&p.src, &target, 1).unwrap();
        let range = default_rotation_range_deg();
        let hulls = clouds.hulls(visibility::hull_directions());
        let identity = [RigidTransform::identity()];
        let first = first_search(
            &clouds,
            &hulls,
            &identity,
            clouds.refine_all(&identity),
            range,
        )
        .unwrap();
        let slid = truth.inverse().compose(&first.answer).translation.norm();
        assert!(slid > 0.1, "the case needs the second search: {slid} off");
        let doubt = clouds.check_hulls().uncut(&first.answer);
        assert!(doubt > CUT_DOUBT, "{doubt}");
        let ranking = CutRanking::new(&clouds);
        let second = second_search(&clouds, &hulls, &ranking, &first, range);
        assert_lands_on(&truth, &second, 1.0);
        // it keeps the one cut, so it replaces the first answer
        assert!(clouds.check_hulls().uncut(&second) <= CUT_DOUBT);
        let served = refine_with_plane_icp_searched_from(
            &p.src,
            &p.tgt,
            &identity,
            range,
            SearchOptions::FULL,
        )
        .unwrap();
        assert_eq!(served.path, SearchPath::SearchedAgain);
        assert_eq!(served.pose, second);
    }

    /// Validation pair 17000026 (of a split used for choices), from ICP's pose: the shape is
    /// turned 9 deg, and both searches end slid about 0.6 along it, breaking the one cut; the
    /// shifts of [`FAR_SLIDE_GRID`] reach the true pose.
    #[test]
    fn answers_slid_beyond_the_second_searchs_reach_are_brought_back_by_far_slides() {
        let p = generate_pose_pair(ShapeSplit::Validation, 17_000_026);
        assert!(InputFrame::for_source(&p.src).is_identity());
        let truth = crate::train::transform_of(&p).unwrap();
        let icp = rcp_geom::icp(&p.src, &p.tgt, &rcp_geom::IcpParams::default())
            .unwrap()
            .transform;
        let target = rcp_geom::IcpTarget::new(&p.tgt, true);
        let clouds = Clouds::new(&p.src, &target, 1).unwrap();
        let hulls = clouds.hulls(visibility::hull_directions());
        let range = default_rotation_range_deg();
        let first =
            first_search(&clouds, &hulls, &[icp], clouds.refine_all(&[icp]), range).unwrap();
        let slid = truth.inverse().compose(&first.answer).translation.norm();
        assert!(slid > 0.3, "the case needs far slides: {slid} off");
        assert!(clouds.check_hulls().uncut(&first.answer) > CUT_DOUBT);
        let ranking = CutRanking::new(&clouds);
        let second = second_search(&clouds, &hulls, &ranking, &first, range);
        assert!(clouds.check_hulls().uncut(&second) > CUT_DOUBT);
        let far = far_slide_search(&clouds, &hulls, &ranking, &first.answer, range);
        assert_lands_on(&truth, &far, 1.0);
        assert!(clouds.check_hulls().uncut(&far) <= CUT_DOUBT);
        let served =
            refine_with_plane_icp_searched_from(&p.src, &p.tgt, &[icp], range, SearchOptions::FULL)
                .unwrap();
        assert_eq!(served.path, SearchPath::SlidFar);
        assert_eq!(served.pose, far);
        let without = SearchOptions {
            far_slides: false,
            feature_search: false,
            ..SearchOptions::FULL
        };
        let served =
            refine_with_plane_icp_searched_from(&p.src, &p.tgt, &[icp], range, without).unwrap();
        assert_eq!(served.path, SearchPath::StillDoubted);
        assert_eq!(served.pose, first.answer);
    }

    /// Validation pair 15000128 (of a split used for choices) as served, from the network's
    /// pose and ICP's: both searches' answers break the cut; the far slides find one that
    /// keeps it but costs more (turned 5.4 deg from the truth instead of 2.3), so the first
    /// answer stands against it ([`later_answer_holds`]). The feature search then finds the
    /// true pose, which keeps the cut at a lower cost; without it the first answer is served.
    #[test]
    fn a_far_answer_that_costs_more_than_the_first_does_not_replace_it() {
        let est = shipped();
        assert!(est.search_options().far_slides, "on by default");
        assert!(est.search_options().feature_search, "on by default");
        let p = generate_pose_pair(ShapeSplit::Validation, 15_000_128);
        let truth = crate::train::transform_of(&p).unwrap();
        assert!(InputFrame::for_source(&p.src).is_identity());
        let starts = [
            est.pose(&p.src, &p.tgt, 7).unwrap(),
            rcp_geom::icp(&p.src, &p.tgt, &rcp_geom::IcpParams::default())
                .unwrap()
                .transform,
        ];
        let target = rcp_geom::IcpTarget::new(&p.tgt, true);
        let clouds = Clouds::new(&p.src, &target, 1).unwrap();
        let hulls = clouds.hulls(visibility::hull_directions());
        let check = clouds.check_hulls();
        let range = default_rotation_range_deg();
        let first =
            first_search(&clouds, &hulls, &starts, clouds.refine_all(&starts), range).unwrap();
        assert!(check.uncut(&first.answer) > CUT_DOUBT);
        let ranking = CutRanking::new(&clouds);
        let second = second_search(&clouds, &hulls, &ranking, &first, range);
        assert!(check.uncut(&second) > CUT_DOUBT);
        let far = far_slide_search(&clouds, &hulls, &ranking, &first.answer, range);
        assert!(
            check.uncut(&far) <= CUT_DOUBT,
            "the far answer keeps the cut"
        );
        assert!(clouds.cost(&far) > clouds.cost(&first.answer));
        assert!(!later_answer_holds(&clouds, &check, &far, &first.answer));
        let matched = feature_search(&clouds, &hulls, &ranking, range).expect("hypotheses");
        assert_lands_on(&truth, &matched, 1.0);
        assert!(later_answer_holds(&clouds, &check, &matched, &first.answer));
        let served = est
            .pose_refined_by_plane_icp_explained(&p.src, &p.tgt, 7)
            .unwrap();
        assert_eq!(served.path, SearchPath::FeatureMatched);
        assert_eq!(served.pose, matched);
        let mut without = est;
        without.set_feature_search(false);
        let served = without
            .pose_refined_by_plane_icp_explained(&p.src, &p.tgt, 7)
            .unwrap();
        assert_eq!(served.path, SearchPath::StillDoubted);
        assert_eq!(served.pose, first.answer);
    }

    /// Validation pair 17000084 (of a split used for choices) from ICP's pose: every search
    /// before the features ends 44 deg off, breaking the cut; no start of the grids lies in
    /// the truth's basin, and matched FPFH features do.
    #[test]
    fn a_pose_no_grid_start_reaches_is_found_by_matched_features() {
        let p = generate_pose_pair(ShapeSplit::Validation, 17_000_084);
        assert!(InputFrame::for_source(&p.src).is_identity());
        let truth = crate::train::transform_of(&p).unwrap();
        let icp = rcp_geom::icp(&p.src, &p.tgt, &rcp_geom::IcpParams::default())
            .unwrap()
            .transform;
        let without = SearchOptions {
            feature_search: false,
            ..SearchOptions::FULL
        };
        let range = default_rotation_range_deg();
        let before =
            refine_with_plane_icp_searched_from(&p.src, &p.tgt, &[icp], range, without).unwrap();
        assert_eq!(before.path, SearchPath::StillDoubted);
        let off = truth.inverse().compose(&before.pose).angle_degrees();
        assert!(off > 20.0, "the case needs the features: {off} deg off");
        let served =
            refine_with_plane_icp_searched_from(&p.src, &p.tgt, &[icp], range, SearchOptions::FULL)
                .unwrap();
        assert_eq!(served.path, SearchPath::FeatureMatched);
        assert_lands_on(&truth, &served.pose, 1.0);
    }

    /// 9000042 and 9000075 (selection split): the network from its own start ends 49 and 86 deg
    /// off; from the features' start it ends within 2.5 deg (1.7 and 0.2 measured), and that run
    /// costs less, so it is the answer.
    #[test]
    fn the_feature_start_brings_back_the_network_where_its_own_start_turns_it_away() {
        let mut est = shipped();
        assert!(!est.feature_start(), "off by default");
        for seed in [9_000_042, 9_000_075] {
            let p = generate_pose_pair(ShapeSplit::Validation, seed);
            let truth = crate::train::transform_of(&p).unwrap();
            est.set_feature_start(false);
            let own = est.pose(&p.src, &p.tgt, 7).unwrap();
            let off = truth.inverse().compose(&own).angle_degrees();
            assert!(
                off > 30.0,
                "{seed}: the case needs the feature start ({off} deg off)"
            );
            est.set_feature_start(true);
            let both = est.pose(&p.src, &p.tgt, 7).unwrap();
            let off = truth.inverse().compose(&both);
            assert!(
                off.angle_degrees() < 2.5 && off.translation.norm() < 0.05,
                "{seed}: {} deg, {} off",
                off.angle_degrees(),
                off.translation.norm()
            );
            // the per-iteration track ends on the same pose
            let track = est.poses(&p.src, &p.tgt, 7).unwrap();
            assert_eq!(track.len(), 8);
            let last = track.last().unwrap();
            assert!(last.inverse().compose(&both).angle_degrees() < 1e-6);
        }
        // in the caller's units and place (ten times the size, 30 m away) the features' start
        // is drawn in the trained frame and lands alike
        let scale = 10.0;
        let (src, tgt, placed_truth) = placed_far_and_large(9_000_075, scale);
        assert!(!InputFrame::for_source(&src).is_identity());
        let placed = est.pose(&src, &tgt, 7).unwrap();
        let centre = mean_point(&src);
        let send = |t: &RigidTransform| t.rotation * centre + t.translation;
        let off = (send(&placed_truth) - send(&placed)).norm();
        let turned = placed_truth
            .rotation
            .angle_to(&placed.rotation)
            .to_degrees();
        assert!(
            turned < 2.5 && off < 0.05 * scale,
            "placed: {turned} deg; the source's centre {off} m off"
        );
    }

    /// More feature starts add runs, and the answer is the cheapest: its trimmed alignment cost
    /// never rises with the count, and falls for some pairs; one start is the session-18 answer
    /// (the network's own run or the best hypothesis's). Counts outside 1..=10 are refused.
    #[test]
    fn more_feature_starts_never_give_a_costlier_answer() {
        let mut est = shipped();
        assert_eq!(est.feature_start_count(), 1);
        for bad in [0, FEATURE_RANSAC.hypotheses + 1] {
            let e = est.set_feature_start_count(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("feature start count {bad}")), "{e}");
        }
        est.set_feature_start(true);
        let mut fell = 0;
        for seed in [9_000_002, 9_000_008, 9_000_042, 9_000_071] {
            let p = generate_pose_pair(ShapeSplit::Validation, seed);
            let index = rcp_geom::GridIndex::new(&p.tgt);
            let cost_of = |t: &RigidTransform| {
                crate::net::trimmed_alignment_cost(&t.apply_all(&p.src), &index)
            };
            let best = feature_hypotheses(&p.src, &p.tgt, est.rotation_range_deg())[0].0;
            let one = est
                .net()
                .forward_or_from(&p.src, &p.tgt, 3, est.mode(), &[best])
                .unwrap();
            let one = one.poses.last().unwrap().to_rigid().unwrap();
            let mut costs = Vec::new();
            for count in [1, 3, 10] {
                est.set_feature_start_count(count).unwrap();
                let pose = est.pose(&p.src, &p.tgt, 3).unwrap();
                if count == 1 {
                    assert_eq!(pose, one, "{seed}: one start");
                }
                costs.push(cost_of(&pose));
            }
            assert!(
                costs[1] <= costs[0] && costs[2] <= costs[1],
                "{seed}: {costs:?}"
            );
            fell += usize::from(costs[2] < costs[0]);
        }
        assert!(fell > 0, "ten starts never found a cheaper run");
    }

    /// With the residual head's scale 0 every pose is its iteration's auxiliary pose; with the
    /// shipped scale the head moves it (0.91 deg from the truth before the head, 3.4 after, one
    /// iteration from the truth on the selection split 9000000, session 18). Bad scales are
    /// refused.
    #[test]
    fn a_zero_residual_scale_leaves_each_pose_the_auxiliary_pose() {
        let pair = generate_pose_pair(ShapeSplit::Validation, 5);
        let mut est = shipped();
        for bad in [f64::NAN, -0.1, f64::INFINITY] {
            assert!(est.set_residual_scale(bad).is_err(), "{bad} accepted");
        }
        let apart = |est: &RcpPoseEstimator| -> f64 {
            let out = est
                .net()
                .forward(&pair.src, &pair.tgt, 2, est.mode())
                .unwrap();
            out.poses[1..]
                .iter()
                .zip(&out.auxiliary)
                .map(|(p, a)| {
                    let (p, a) = (p.to_rigid().unwrap(), a.to_rigid().unwrap());
                    let d = p.inverse().compose(&a);
                    d.angle_degrees().max(d.translation.norm())
                })
                .fold(0.0, f64::max)
        };
        let d = apart(&est);
        assert!(d > 1e-3, "the head did not move the pose ({d})");
        est.set_residual_scale(0.0).unwrap();
        let d = apart(&est);
        assert!(d < 1e-4, "the head still moved the pose ({d})");
    }

    /// The same weights at 1/2 of the input points: from the true pose, the shipped network's 7
    /// iterations end nearer it than at the trained 1/4 (selection pairs 9000000-9000009: 2.52
    /// against 2.02 deg on average, session 19). Back at 1/4 the poses are the trained level's
    /// again, bit for bit; other divisors are refused.
    #[test]
    fn at_half_the_points_the_iterations_end_nearer_the_truth() {
        let mut est = shipped();
        for bad in [0, 1, 3, 8] {
            let e = est.set_internal_divisor(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("internal divisor {bad}")), "{e}");
        }
        let pairs: Vec<_> = (9_000_000..9_000_010)
            .map(|s| generate_pose_pair(ShapeSplit::Validation, s))
            .collect();
        let from_truth = |est: &RcpPoseEstimator| -> Vec<RigidTransform> {
            pairs
                .iter()
                .map(|p| {
                    let truth = crate::train::transform_of(p).unwrap();
                    let out = est
                        .net()
                        .forward_from(&p.src, &p.tgt, 7, est.mode(), &truth)
                        .unwrap();
                    out.poses.last().unwrap().to_rigid().unwrap()
                })
                .collect()
        };
        let mean_error = |poses: &[RigidTransform]| -> f64 {
            let sum: f64 = poses
                .iter()
                .zip(&pairs)
                .map(|(t, p)| {
                    crate::metrics::pair_errors(t, &crate::train::transform_of(p).unwrap())
                        .error_r_deg
                })
                .sum();
            sum / poses.len() as f64
        };
        let quarter = from_truth(&est);
        est.set_internal_divisor(2).unwrap();
        assert_eq!(est.net().config().internal_divisor, 2);
        let half = from_truth(&est);
        let (q, h) = (mean_error(&quarter), mean_error(&half));
        assert!(
            h < 0.9 * q,
            "from the truth: {h} deg at 1/2, {q} deg at 1/4"
        );
        est.set_internal_divisor(4).unwrap();
        assert_eq!(from_truth(&est), quarter);
    }
}
