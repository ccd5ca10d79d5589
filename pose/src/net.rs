//! The registration variant of RCP (paper section 3), built from rcp-model's blocks.
//!
//! - Features of both clouds (shared PointNet++), initial flow by feature matching, initial
//!   pose = weighted Kabsch of that flow at the 1/4 level (uniform weights) with a learnt
//!   prior toward the identity rotation (an untrained matching sends every point to about the
//!   target's centroid, whose Kabsch rotation is arbitrary; the prior makes it identity +
//!   centroid shift, ICP's start, until the matching carries information).
//! - Per iteration, with the current pose X (detached, as the flow network detaches its warped
//!   points): the pose's per-point flow; features re-extracted at the moved source; the
//!   point-wise optimisation gives auxiliary flows and a cost; per-point confidences from the
//!   cost weight a Kabsch fit of the auxiliary flows: the auxiliary pose Z; the GRU updates its
//!   hidden state; max-pooled over the points, a head predicts a residual motion dZ (unit
//!   quaternion from `1 + a, b, c, d` normalised, and a translation) and `X = dZ ∘ Z`.
//!
//! Internal resolution: the 1/4 level of the input, as in the flow network (512 points for a
//! 2048-point cloud, 358 for the 1434 points a 70 % crop keeps). See README for the measured
//! cost that led to it.

use crate::kabsch::{PoseTensors, weighted_kabsch, weighted_kabsch_with_prior};
use candle_core::{D, DType, Device, Result, Tensor, bail};
use candle_nn::VarBuilder;
use rcp_geom::GridIndex;
use rcp_model::blocks::{Group, Linear, points_tensor, tensor_points};
use rcp_model::neighbors;
use rcp_model::net::{
    FeatureExtraction, FeatureMatching, GruReg, HIDDEN, Levels, PointWiseOptimLayer, Pyramid,
    SourceContext, TargetContext, check_points,
};
use rcp_model::{MAX_ITERATIONS, Mode, RcpConfig};

/// Network hyper-parameters that are not weight shapes.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseConfig {
    /// Configuration of the shared blocks. The auxiliary step defaults to 1.0 here (a full
    /// soft closest-point step before the rigid fit), not the flow network's 0.1.
    pub blocks: RcpConfig,
    /// Scale of the residual head's outputs (keeps the first updates small).
    pub residual_scale: f64,
    /// Internal resolution = input points / this (4: the flow network's 1/4 level; 2: twice
    /// as many points, the first set_conv then runs on every input point).
    pub internal_divisor: usize,
    /// The residual head's hidden layer is a leaky ReLU (slope 0.1) instead of a ReLU. With a
    /// ReLU and one pooled vector per step, every unit can switch off for every input (measured
    /// in session 4: pose_head.0 and the whole GRU got exactly zero gradient from step ~150
    /// on), leaving dZ a learnt constant; a leaky unit always passes gradient.
    pub leaky_head: bool,
    /// The residual rotation turns the cloud about the centroid of the source moved by Z
    /// (`x -> dR (x - c) + c + dt`) instead of about the origin, so a rotation correction does
    /// not also shift the cloud by `(I - dR) c` (|c| reaches 0.87 under the protocol's
    /// translations) that the head would have to cancel.
    pub residual_about_centroid: bool,
    /// Inference normalises the batch norms with each cloud's own statistics
    /// ([`Mode::EvalInputStats`]), what batch-1 training saw; the running estimates mix clouds
    /// at other positions and measured much worse (session 4, 10-degree pairs: Error(t) 0.31
    /// with the running estimates vs 0.025 with the cloud's own). Read by the estimator and the
    /// trainer's validation; stored in the weights.
    pub inference_input_stats: bool,
    /// Robust kernel on the Kabsch confidences, as trimmed ICP drops far pairs: each
    /// confidence is multiplied by `exp(-(d / (c m))^2)`, where `d` is the distance from the
    /// warped point to the nearest target point, `m` the median of those distances and `c`
    /// this value. 0 = off (weights without the key). Partial overlap is what biases the fit
    /// (see [`crate::overlap`]); the learnt confidences alone did not pick it up (session 6).
    pub distance_kernel: f32,
    /// The auxiliary pose fits the auxiliary flows point-to-plane (one Gauss-Newton step from
    /// the current pose along the target's normals, [`rcp_geom::point_to_plane_step`]) instead of
    /// point-to-point. The Kabsch fit stays in the graph: its gradient passes to the
    /// confidences and flows, its value is replaced (a straight-through estimate). Off for
    /// weights without the key.
    pub point_to_plane: bool,
    /// Inference (not [`RcpPoseNet::forward_from`]) runs the iterations twice, from the
    /// network's initial pose and from ICP's start (identity rotation, centroids matched), and
    /// keeps the final pose with the lower [`trimmed_alignment_cost`]. Training runs the
    /// network's start only. Off for weights without the key. A wrong initial rotation ends in a wrong basin that the iterations do
    /// not leave; session 6 measured what a second start recovers (pose/README).
    pub second_start: bool,
}

impl Default for PoseConfig {
    fn default() -> Self {
        Self {
            blocks: RcpConfig {
                auxiliary_step: 1.0,
                neighbourhood_radius: 1.0,
                support_radius: 10.0,
                ..RcpConfig::default()
            },
            residual_scale: 0.1,
            internal_divisor: 4,
            leaky_head: false,
            residual_about_centroid: false,
            inference_input_stats: false,
            distance_kernel: 0.0,
            point_to_plane: false,
            second_start: false,
        }
    }
}

/// How a forward departs from the served one ([`Variant::SERVED`]).
#[derive(Clone, Copy)]
struct Variant<'a> {
    /// `false` keeps the differentiable candle path of the point-wise attention in every mode.
    fused_attention: bool,
    /// Kabsch confidences of every iteration given instead of the network's.
    confidences: Option<ConfidenceOverride<'a>>,
    /// The iterations' start instead of the network's initial pose.
    start: Option<&'a rcp_geom::RigidTransform>,
    /// Also a run of the iterations from each of these starts, on the same features; the
    /// cheapest run is the answer ([`RcpPoseNet::forward_or_from`]).
    also_from: &'a [rcp_geom::RigidTransform],
}

impl Variant<'_> {
    const SERVED: Self = Self {
        fused_attention: true,
        confidences: None,
        start: None,
        also_from: &[],
    };
}

/// A flow at some of the source's points, both `[n, 3]`.
#[derive(Clone, Debug)]
pub struct FlowAtPoints {
    pub points: Tensor,
    pub flow: Tensor,
}

impl PoseConfig {
    /// The start of new training runs: gated matching (the matched flow enters through a
    /// learned gate that starts at 0) with the flow network's training initialisation, see
    /// [`crate::weights::new_trainable`], a leaky residual head turning about the moved
    /// cloud's centroid, and inference with each cloud's own batch-norm statistics.
    /// [`PoseConfig::default`] is the released-style start (and what weights without these
    /// keys in their metadata mean).
    pub fn training_start() -> Self {
        let mut cfg = Self::default();
        cfg.blocks.gated_matching = true;
        cfg.leaky_head = true;
        cfg.residual_about_centroid = true;
        cfg.inference_input_stats = true;
        cfg
    }

    /// The batch-norm mode of inference with these weights.
    pub fn inference_mode(&self) -> Mode {
        if self.inference_input_stats {
            Mode::EvalInputStats
        } else {
            Mode::Eval
        }
    }
}

/// Poses after every stage: index 0 = initial pose, then one per iteration.
#[derive(Clone, Debug)]
pub struct PoseOutput {
    pub poses: Vec<PoseTensors>,
    /// the auxiliary (Kabsch) pose of each iteration, before the residual
    pub auxiliary: Vec<PoseTensors>,
    /// what the feature matching alone says, at the 1/32 level (before any gate)
    pub matched: FlowAtPoints,
    /// the initial flow at the internal level, whose Kabsch fit is the initial pose
    pub initial_flow: FlowAtPoints,
    /// per iteration, the logits `[n, 1]` of the Kabsch confidences at the internal level's
    /// source points (`initial_flow.points`; sigmoid = the weights)
    pub confidence_logits: Vec<Tensor>,
}

/// Replaces the network's Kabsch confidences: given the internal level's source points, their
/// weights (one per point). A diagnostic: with the true overlap it measures how far better
/// confidences could take the network ([`crate::overlap`]).
pub type ConfidenceOverride<'a> = &'a dyn Fn(&[[f32; 3]]) -> Vec<f32>;

/// What the iterations of one forward share, whatever their start.
struct Run<'a> {
    source: &'a Pyramid,
    target: &'a Pyramid,
    sx: &'a SourceContext,
    f_src: &'a Tensor,
    context: &'a TargetContext,
    /// index of the full-resolution target: distance kernel, normals, point-to-plane matches
    target_index: GridIndex,
    target_normals: Option<Vec<[f32; 3]>>,
    given_weights: Option<Tensor>,
    mode: Mode,
    fused_attention: bool,
}

/// The poses of the iterations from one start (index 0 = the start), their auxiliary poses
/// and confidence logits.
struct Track {
    poses: Vec<PoseTensors>,
    auxiliary: Vec<PoseTensors>,
    confidence_logits: Vec<Tensor>,
}

#[derive(Clone, Debug)]
pub struct RcpPoseNet {
    dtype: DType,
    cfg: PoseConfig,
    feature_extraction: FeatureExtraction,
    feature_matching: FeatureMatching,
    pointwise_optim_layer: PointWiseOptimLayer,
    gru: GruReg,
    confidence: Linear,
    /// softplus of this is the weight of the identity prior of the initial pose's Kabsch
    init_prior_logit: Tensor,
    head0: Linear,
    head1: Linear,
}

/// Neighbours of the target normals' covariance (point-to-plane auxiliary pose).
const NORMAL_NEIGHBOURS: usize = 10;

fn level(n: usize, div: usize) -> usize {
    (n / div).max(2)
}

fn group(known: &[[f32; 3]], centres: &[[f32; 3]], k: usize) -> Result<Group> {
    let k = k.min(known.len());
    let (idx, _) = neighbors::knn(known, centres, k);
    Group::new(idx, k, known.len())
}

fn fps(points: &[[f32; 3]], m: usize) -> Vec<u32> {
    neighbors::farthest_point_sampling(points, m, neighbors::canonical_start(points))
}

/// The flow network's pyramid for divisor 4; for divisor 2 the "1/2" level is the full cloud
/// and every coarser level holds twice the points (same neighbourhood sizes).
fn pyramid(points: &[[f32; 3]], div: usize, dt: DType) -> Result<Pyramid> {
    match div {
        4 => Pyramid::new(points, dt),
        2 => {
            let n = points.len();
            let fps2: Vec<u32> = (0..n as u32).collect();
            let fps4 = fps(points, level(n, 2));
            let levels = Levels::new(points.to_vec(), &fps2, &fps4, dt)?;
            let p8 = neighbors::gather_points(&levels.p4, &fps(&levels.p4, level(n, 4)));
            let p16 = neighbors::gather_points(&p8, &fps(&p8, level(n, 8)));
            let p32 = neighbors::gather_points(&p16, &fps(&p16, level(n, 16)));
            Ok(Pyramid {
                g48: group(&levels.p4, &p8, 32)?,
                g816: group(&p8, &p16, 24)?,
                g1632: group(&p16, &p32, 16)?,
                t8: points_tensor(&p8, dt)?,
                t16: points_tensor(&p16, dt)?,
                t32: points_tensor(&p32, dt)?,
                fps2,
                fps4,
                levels,
                p8,
                p16,
                p32,
            })
        }
        other => bail!("{}", divisor_problem(other)),
    }
}

/// What is wrong with an internal divisor other than 2 and 4.
fn divisor_problem(divisor: usize) -> String {
    format!("internal divisor {divisor}: supported values are 2 and 4")
}

/// `[1, 6]` head output -> residual pose (rotation from the normalised quaternion
/// `(1 + a, b, c, d)`, translation `(e, f, g)`).
fn residual_pose(x: &Tensor) -> Result<PoseTensors> {
    let dt = x.dtype();
    let x = x.flatten_all()?;
    let one = Tensor::from_vec(vec![1.0f32, 0.0, 0.0, 0.0], 4, &Device::Cpu)?.to_dtype(dt)?;
    let q = (x.narrow(0, 0, 4)? + one)?;
    let q = q.broadcast_div(&q.sqr()?.sum_all()?.sqrt()?)?;
    Ok(PoseTensors {
        rotation: crate::kabsch::quaternion_to_matrix(&q)?,
        translation: x.narrow(0, 4, 3)?.reshape((1, 3))?,
    })
}

/// Whether `c` is a usable [`PoseConfig::distance_kernel`].
pub(crate) fn valid_distance_kernel(c: f32) -> bool {
    c.is_finite() && c >= 0.0
}

/// `exp(-(d / (c m))^2)` per point of `points`: `d` its distance to the nearest point of the
/// target indexed by `tgt`, `m` the median of those distances (floored at 1e-6), `c` = `scale`.
pub fn distance_kernel(tgt: &GridIndex, points: &[[f32; 3]], scale: f32) -> Vec<f32> {
    let (_, d2) = tgt.knn(points, 1);
    let d: Vec<f32> = d2.iter().map(|x| x.sqrt()).collect();
    let mut scratch = d.clone();
    let m = match scratch.len() {
        0 => 0.0,
        n => *scratch.select_nth_unstable_by(n / 2, f32::total_cmp).1,
    }
    .max(1e-6);
    d.iter()
        .map(|x| (-(x / (scale * m)).powi(2)).exp())
        .collect()
}

/// Share of the moved source that [`trimmed_alignment_cost`] averages: the protocol keeps 70 %
/// of each cloud, so about that much of the source has a counterpart.
pub const ALIGNMENT_KEEP: f64 = 0.7;

/// Mean distance from the nearest [`ALIGNMENT_KEEP`] share of `moved` to the target indexed by
/// `tgt` (trimmed, so the part of the source the target lacks does not count).
pub fn trimmed_alignment_cost(moved: &[[f32; 3]], tgt: &GridIndex) -> f32 {
    let (_, d2) = tgt.knn(moved, 1);
    let mut d: Vec<f32> = d2.iter().map(|x| x.sqrt()).collect();
    rcp_geom::trimmed_mean(&mut d, ALIGNMENT_KEEP)
}

/// `x -> R (x - c) + c + t`: the motion `(R, t)` with its rotation about `c [1, 3]`.
fn about_centre(p: &PoseTensors, c: &Tensor) -> Result<PoseTensors> {
    let rc = c.matmul(&p.rotation.t()?)?;
    Ok(PoseTensors {
        rotation: p.rotation.clone(),
        translation: ((&p.translation + c)? - rc)?,
    })
}

impl RcpPoseNet {
    pub fn new(vb: VarBuilder, cfg: &PoseConfig) -> Result<Self> {
        let head1 = Linear::new(vb.pp("pose_head.1"), HIDDEN, 7, true)?;
        Ok(Self {
            dtype: vb.dtype(),
            cfg: cfg.clone(),
            feature_extraction: FeatureExtraction::new(vb.pp("feature_extraction"))?,
            feature_matching: FeatureMatching::new(vb.pp("feature_matching"), &cfg.blocks)?,
            pointwise_optim_layer: PointWiseOptimLayer::new(
                vb.pp("pointwise_optim_layer"),
                &cfg.blocks,
            )?,
            gru: GruReg::new(vb.pp("gru"))?,
            confidence: Linear::new(vb.pp("confidence"), HIDDEN, 1, true)?,
            init_prior_logit: vb.get_with_hints(
                1,
                "initial_pose.prior_logit",
                candle_nn::Init::Const(0.0),
            )?,
            head0: Linear::new(vb.pp("pose_head.0"), HIDDEN, HIDDEN, true)?,
            head1,
        })
    }

    pub fn config(&self) -> &PoseConfig {
        &self.cfg
    }

    /// Sets [`PoseConfig::distance_kernel`] (finite, >= 0; 0 = off): it has no weights, so
    /// an evaluation or a run started from other weights may change it.
    pub fn set_distance_kernel(&mut self, c: f32) -> Result<()> {
        if !valid_distance_kernel(c) {
            bail!("distance kernel {c}: must be finite and >= 0");
        }
        self.cfg.distance_kernel = c;
        Ok(())
    }

    /// Sets [`PoseConfig::point_to_plane`] (no weights of its own either).
    pub fn set_point_to_plane(&mut self, on: bool) {
        self.cfg.point_to_plane = on;
    }

    /// Sets [`PoseConfig::residual_scale`] (finite, >= 0; 0 = every pose is the auxiliary pose,
    /// the residual head unused).
    pub fn set_residual_scale(&mut self, scale: f64) -> Result<()> {
        if !(scale.is_finite() && scale >= 0.0) {
            bail!("residual scale {scale}: give a finite value >= 0");
        }
        self.cfg.residual_scale = scale;
        Ok(())
    }

    /// Sets [`PoseConfig::internal_divisor`] (2 or 4). No weight shape depends on it, so the
    /// same weights run at 1/4 of the input points (as the shipped ones were trained) or at 1/2,
    /// where their steps end nearer the truth (session 19, pose/README).
    pub fn set_internal_divisor(&mut self, divisor: usize) -> Result<()> {
        if !matches!(divisor, 2 | 4) {
            bail!("{}", divisor_problem(divisor));
        }
        self.cfg.internal_divisor = divisor;
        Ok(())
    }

    /// Sets [`PoseConfig::second_start`] (inference only, no weights).
    pub fn set_second_start(&mut self, on: bool) {
        self.cfg.second_start = on;
    }

    /// Poses mapping `src` onto `tgt` after 0..=iterations iterations. Outside `Mode::Train`
    /// the point-wise attention takes rcp-model's fused inference pass, as the flow network does.
    pub fn forward(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
        mode: Mode,
    ) -> Result<PoseOutput> {
        self.forward_attention(src, tgt, iterations, mode, Variant::SERVED)
    }

    /// [`Self::forward`] with the iterations started from `start` (the first pose reported)
    /// instead of the pose the network's feature matching gives: e.g. a rotation-invariant
    /// start from matched geometric features. The matched and initial flows are still the
    /// network's own. Never runs the second start ([`PoseConfig::second_start`]).
    pub fn forward_from(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
        mode: Mode,
        start: &rcp_geom::RigidTransform,
    ) -> Result<PoseOutput> {
        let variant = Variant {
            start: Some(start),
            ..Variant::SERVED
        };
        self.forward_attention(src, tgt, iterations, mode, variant)
    }

    /// Of [`Self::forward`] and [`Self::forward_from`] each of `starts`, the run whose final
    /// pose has the lowest [`trimmed_alignment_cost`] (the earlier run on a tie, the own run
    /// first), as the second start is chosen. One pass: the runs share the pyramids, the
    /// features and their matching.
    pub fn forward_or_from(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
        mode: Mode,
        starts: &[rcp_geom::RigidTransform],
    ) -> Result<PoseOutput> {
        let variant = Variant {
            also_from: starts,
            ..Variant::SERVED
        };
        self.forward_attention(src, tgt, iterations, mode, variant)
    }

    /// [`Self::forward`] with the Kabsch confidences of every iteration taken from
    /// `confidences` instead of the network (its logits are still reported).
    pub fn forward_with_confidences(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
        mode: Mode,
        confidences: ConfidenceOverride,
    ) -> Result<PoseOutput> {
        let variant = Variant {
            confidences: Some(confidences),
            ..Variant::SERVED
        };
        self.forward_attention(src, tgt, iterations, mode, variant)
    }

    /// [`Self::forward`] as `variant` says (`fused_attention: false` is the reference the
    /// fused pass is tested against).
    fn forward_attention(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
        mode: Mode,
        variant: Variant,
    ) -> Result<PoseOutput> {
        let Variant {
            fused_attention,
            confidences,
            start,
            also_from,
        } = variant;
        if iterations > MAX_ITERATIONS {
            bail!("iterations: {iterations} requested, at most {MAX_ITERATIONS}");
        }
        check_points(src, "source cloud")?;
        check_points(tgt, "target cloud")?;
        let dt = self.dtype;
        let div = self.cfg.internal_divisor;
        let (sp, tp) = rayon::join(|| pyramid(src, div, dt), || pyramid(tgt, div, dt));
        let (sp, tp) = (sp?, tp?);
        let sx = SourceContext::new(&sp, dt)?;
        let f_src = self.feature_extraction.forward(&sp.levels, mode)?;
        let f_tgt = self.feature_extraction.forward(&tp.levels, mode)?;
        let (_, flow_lr, matched) = self
            .feature_matching
            .forward(&sp, &tp, &sx, &f_src, &f_tgt, mode)?;
        let l = &sp.levels;
        let matched = FlowAtPoints {
            points: sp.t32.clone(),
            flow: matched,
        };
        let initial_flow = FlowAtPoints {
            points: l.t4.clone(),
            flow: flow_lr.clone(),
        };
        let n4 = l.p4.len();
        let uniform = Tensor::ones((n4, 1), dt, &Device::Cpu)?;
        let prior = (self.init_prior_logit.exp()? + 1.0)?.log()?; // softplus, 0.69 at start
        let initial = match start {
            Some(t) => PoseTensors::from_rigid(t, dt)?,
            None => {
                weighted_kabsch_with_prior(&l.t4, &(&l.t4 + &flow_lr)?, &uniform, Some(&prior))?
            }
        };
        let also_starts = also_from
            .iter()
            .map(|t| PoseTensors::from_rigid(t, dt))
            .collect::<Result<Vec<_>>>()?;
        let output = |track: Track| PoseOutput {
            poses: track.poses,
            auxiliary: track.auxiliary,
            matched: matched.clone(),
            initial_flow: initial_flow.clone(),
            confidence_logits: track.confidence_logits,
        };
        // of two runs (the first with its cost), the one whose final pose costs less, with its
        // cost (the first on a tie or a NaN cost; a final pose that is no rotation costs
        // infinitely much)
        let cheaper = |target_index: &GridIndex,
                       (first, first_cost): (Track, Option<f32>),
                       second: Track|
         -> (Track, Option<f32>) {
            let cost = |track: &Track| {
                let last = track.poses.last().expect("at least the start");
                last.to_rigid().map_or(f32::INFINITY, |t| {
                    trimmed_alignment_cost(&t.apply_all(src), target_index)
                })
            };
            let first_cost = first_cost.unwrap_or_else(|| cost(&first));
            let second_cost = cost(&second);
            if second_cost < first_cost {
                (second, Some(second_cost))
            } else {
                (first, Some(first_cost))
            }
        };
        if iterations == 0 {
            let only = |pose: PoseTensors| Track {
                poses: vec![pose],
                auxiliary: Vec::new(),
                confidence_logits: Vec::new(),
            };
            let mut best = (only(initial), None);
            if !also_starts.is_empty() {
                let index = GridIndex::new(&tp.levels.p1);
                for other in also_starts {
                    best = cheaper(&index, best, only(other));
                }
            }
            return Ok(output(best.0));
        }
        let given_weights = match confidences {
            Some(f) => {
                let w = f(&l.p4);
                if w.len() != n4 {
                    bail!("confidence override: {} weights for {n4} points", w.len());
                }
                Some(Tensor::from_vec(w, (n4, 1), &Device::Cpu)?.to_dtype(dt)?)
            }
            None => None,
        };
        let ctx = self
            .pointwise_optim_layer
            .context(&tp.levels, &f_tgt, &sx.curvature)?;
        let target_index = GridIndex::new(&tp.levels.p1);
        let target_normals = self
            .cfg
            .point_to_plane
            .then(|| rcp_geom::normals(&tp.levels.p1, &target_index, NORMAL_NEIGHBOURS));
        let run = Run {
            source: &sp,
            target: &tp,
            sx: &sx,
            f_src: &f_src,
            context: &ctx,
            target_index,
            target_normals,
            given_weights,
            mode,
            fused_attention,
        };
        let mut best = (self.iterate(&run, initial, iterations)?, None);
        if self.cfg.second_start && mode != Mode::Train && start.is_none() {
            // ICP's start: identity rotation, centroid onto centroid
            let shift = (tp.levels.t1.mean_keepdim(0)? - l.t1.mean_keepdim(0)?)?;
            let icp_start = PoseTensors {
                rotation: Tensor::eye(3, dt, &Device::Cpu)?,
                translation: shift,
            };
            let other = self.iterate(&run, icp_start, iterations)?;
            best = cheaper(&run.target_index, best, other);
        }
        for other in also_starts {
            let other = self.iterate(&run, other, iterations)?;
            best = cheaper(&run.target_index, best, other);
        }
        Ok(output(best.0))
    }

    /// The iterations from `start` (see the module documentation).
    fn iterate(&self, r: &Run, start: PoseTensors, iterations: usize) -> Result<Track> {
        let mut poses = vec![start];
        let mut auxiliary = Vec::new();
        let mut confidence_logits = Vec::new();
        let mut hidden = self
            .gru
            .hidden_init(&r.source.levels.t4, r.f_src, r.sx, r.mode)?;
        for _ in 0..iterations {
            let current = poses.last().expect("initial pose").detach();
            let warped = current.apply(&r.source.levels.t1)?;
            let warped_lr = current.apply(&r.source.levels.t4)?;
            let flow_lr = (&warped_lr - &r.source.levels.t4)?;
            let wl = Levels::new(
                tensor_points(&warped)?,
                &r.source.fps2,
                &r.source.fps4,
                self.dtype,
            )?;
            let f_w = self.feature_extraction.forward(&wl, r.mode)?;
            let attention_mode = if r.fused_attention {
                r.mode
            } else {
                Mode::Train
            };
            let (aux_flow, cost) = self.pointwise_optim_layer.forward_with_mode(
                &wl,
                &f_w,
                &r.target.levels,
                r.context,
                &flow_lr,
                attention_mode,
            )?;
            let logits = self.confidence.forward(&cost)?;
            let w = match &r.given_weights {
                Some(w) => w.clone(),
                None if self.cfg.distance_kernel > 0.0 => {
                    let k = distance_kernel(&r.target_index, &wl.p4, self.cfg.distance_kernel);
                    let k = Tensor::from_vec(k, (r.source.levels.p4.len(), 1), &Device::Cpu)?
                        .to_dtype(self.dtype)?;
                    (candle_nn::ops::sigmoid(&logits)? * k)?
                }
                None => candle_nn::ops::sigmoid(&logits)?,
            };
            confidence_logits.push(logits);
            let aux_target = (&r.source.levels.t4 + &aux_flow)?;
            let z = weighted_kabsch(&r.source.levels.t4, &aux_target, &w)?;
            let z = self.point_to_plane(r, z, &current, &wl.p4, &aux_target, &w)?;
            hidden = self.gru.forward(
                &hidden,
                &r.source.levels.t4,
                &f_w,
                &cost,
                &aux_flow,
                r.sx,
                r.mode,
            )?;
            let pooled = hidden.max_keepdim(0)?; // [1, HIDDEN]
            let h = self.head0.forward(&pooled)?;
            let h = if self.cfg.leaky_head {
                candle_nn::ops::leaky_relu(&h, 0.1)?
            } else {
                h.relu()?
            };
            let residual = self
                .head1
                .forward(&h)?
                .affine(self.cfg.residual_scale, 0.0)?;
            let dz = residual_pose(&residual)?;
            let dz = if self.cfg.residual_about_centroid {
                let c = z.apply(&r.source.levels.t4)?.mean_keepdim(0)?.detach(); // [1, 3]
                about_centre(&dz, &c)?
            } else {
                dz
            };
            poses.push(dz.compose(&z)?);
            auxiliary.push(z);
        }
        Ok(Track {
            poses,
            auxiliary,
            confidence_logits,
        })
    }

    /// With [`PoseConfig::point_to_plane`], the auxiliary pose refitted point-to-plane: `D ∘ z`
    /// with the constant `D = P ∘ z⁻¹`, where `P` = one point-to-plane step from `current` onto
    /// the auxiliary targets (normal of the target point nearest to each). Same value as `P`,
    /// gradient of the Kabsch fit `z`. Without it, `z` itself.
    fn point_to_plane(
        &self,
        r: &Run,
        z: PoseTensors,
        current: &PoseTensors,
        warped: &[[f32; 3]],
        aux_target: &Tensor,
        w: &Tensor,
    ) -> Result<PoseTensors> {
        let Some(normals) = &r.target_normals else {
            return Ok(z);
        };
        let q = tensor_points(&aux_target.detach())?;
        let (nearest, _) = r.target_index.knn(&q, 1);
        let n: Vec<[f32; 3]> = nearest.iter().map(|&j| normals[j as usize]).collect();
        let weights: Vec<f32> = w.detach().to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let Some(step) = rcp_geom::point_to_plane_step(warped, &q, &n, &weights) else {
            return Ok(z);
        };
        let plane = step.compose(&current.to_rigid()?);
        let d = plane.compose(&z.to_rigid()?.inverse());
        PoseTensors::from_rigid(&d, self.dtype)?.compose(&z)
    }

    /// Convenience for tests and tools: the cloud as a tensor of this network's dtype.
    pub fn points(&self, p: &[[f32; 3]]) -> Result<Tensor> {
        points_tensor(p, self.dtype)
    }
}

/// Mean distance between the source moved by the predicted and by the true pose (paper 4.1),
/// for every prediction; the training loss is their sum.
pub fn pose_losses(src: &Tensor, out: &PoseOutput, truth: &PoseTensors) -> Result<Vec<Tensor>> {
    let want = truth.apply(src)?;
    out.poses
        .iter()
        .map(|p| mean_distance(&p.apply(src)?, &want))
        .collect()
}

/// Mean Euclidean distance between the rows of two `[n, 3]` tensors (a tiny floor under the
/// square root keeps the gradient finite where they coincide).
pub fn mean_distance(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    (a - b)?
        .sqr()?
        .sum(D::Minus1)?
        .affine(1.0, 1e-12)?
        .sqrt()?
        .mean_all()
}

/// Mean distance between the points moved by a flow and by the true pose: the direct
/// correspondence loss that teaches the features to match before any Kabsch fit.
pub fn flow_loss(f: &FlowAtPoints, truth: &PoseTensors) -> Result<Tensor> {
    mean_distance(&(&f.points + &f.flow)?, &truth.apply(&f.points)?)
}

/// The ground truth as tensors.
pub fn truth_tensors(m: &[[f64; 4]; 4], dtype: DType) -> Result<PoseTensors> {
    PoseTensors::from_rows(m, dtype)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::new_trainable;
    use candle_nn::VarMap;
    use rcp_sim::{ShapeSplit, generate_pose_pair};

    fn t(v: &[f64], shape: (usize, usize)) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn about_centre_keeps_the_centre_and_turns_about_it() {
        let q = Tensor::new(&[0.9f64, 0.3, -0.2, 0.1], &Device::Cpu).unwrap();
        let q = q
            .broadcast_div(&q.sqr().unwrap().sum_all().unwrap().sqrt().unwrap())
            .unwrap();
        let p = PoseTensors {
            rotation: crate::kabsch::quaternion_to_matrix(&q).unwrap(),
            translation: t(&[0.1, -0.2, 0.05], (1, 3)),
        };
        let c = t(&[0.4, 0.3, -0.5], (1, 3));
        let a = about_centre(&p, &c).unwrap();
        // the centre only moves by the translation
        let got: Vec<f64> = a
            .apply(&c)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (g, w) in got.iter().zip([0.5, 0.1, -0.45]) {
            assert!((g - w).abs() < 1e-12, "{got:?}");
        }
        // any point: R (x - c) + c + t
        let x = t(&[1.0, -0.5, 0.2, 0.0, 0.7, 0.3], (2, 3));
        let want = (p
            .apply(&x.broadcast_sub(&c).unwrap())
            .unwrap()
            .broadcast_add(&c)
            .unwrap()
            - a.apply(&x).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
        assert!(want < 1e-12, "{want}");
    }

    /// Gradient norms of the pose head's first layer and of the GRU when every unit of the
    /// head's hidden layer is switched off (bias -100) and the last layer is not zero.
    fn grads_with_a_switched_off_head(cfg: &PoseConfig) -> (f64, f64) {
        let (net, vm): (RcpPoseNet, VarMap) = new_trainable(cfg, 3, DType::F32).unwrap();
        {
            let data = vm.data().lock().unwrap();
            let b = &data["pose_head.0.bias"];
            b.set(&(b.ones_like().unwrap() * -100.0).unwrap()).unwrap();
            let w = &data["pose_head.1.weight"];
            w.set(&(w.ones_like().unwrap() * 0.01).unwrap()).unwrap();
        }
        let mut p = generate_pose_pair(ShapeSplit::Train, 5);
        p.src.truncate(256);
        p.tgt.truncate(256);
        let out = net.forward(&p.src, &p.tgt, 1, Mode::Train).unwrap();
        let truth = truth_tensors(&p.transform.unwrap(), DType::F32).unwrap();
        let src = net.points(&p.src).unwrap();
        let loss = pose_losses(&src, &out, &truth).unwrap().pop().unwrap();
        let g = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        let norm = |prefix: &str| -> f64 {
            data.iter()
                .filter(|(n, _)| n.starts_with(prefix))
                .filter_map(|(_, v)| g.get(v.as_tensor()))
                .map(|t| {
                    t.sqr()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap() as f64
                })
                .sum::<f64>()
                .sqrt()
        };
        (norm("pose_head.0."), norm("gru."))
    }

    #[test]
    fn leaky_head_passes_gradient_where_a_relu_head_is_dead() {
        let relu = PoseConfig {
            leaky_head: false,
            ..PoseConfig::training_start()
        };
        let (head, gru) = grads_with_a_switched_off_head(&relu);
        assert_eq!(
            (head, gru),
            (0.0, 0.0),
            "a dead ReLU layer blocks everything"
        );
        let (head, gru) = grads_with_a_switched_off_head(&PoseConfig::training_start());
        assert!(head > 0.0 && gru > 0.0, "leaky: head {head}, gru {gru}");
    }

    #[test]
    fn given_confidences_replace_the_networks_and_logits_are_reported() {
        let pair = generate_pose_pair(ShapeSplit::Validation, 6);
        let (net, _vm) = new_trainable(&PoseConfig::training_start(), 3, DType::F32).unwrap();
        let mode = Mode::EvalInputStats;
        let own = net.forward(&pair.src, &pair.tgt, 2, mode).unwrap();
        let n4 = own.initial_flow.points.dim(0).unwrap();
        assert_eq!(own.confidence_logits.len(), 2);
        assert!(own.confidence_logits.iter().all(|x| x.dims() == [n4, 1]));
        let pose = |o: &PoseOutput| -> Vec<f32> {
            o.poses[2]
                .translation
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        // trust only the points with x > 0: the fit changes
        let half = |p: &[[f32; 3]]| -> Vec<f32> {
            p.iter()
                .map(|q| if q[0] > 0.0 { 1.0 } else { 0.0 })
                .collect()
        };
        let given = net
            .forward_with_confidences(&pair.src, &pair.tgt, 2, mode, &half)
            .unwrap();
        assert_eq!(given.confidence_logits.len(), 2);
        let (a, b) = (pose(&own), pose(&given));
        assert!(
            a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-4),
            "{a:?} {b:?}"
        );
        // the initial pose does not use the confidences
        assert_eq!(
            own.poses[0].translation.to_vec2::<f32>().unwrap(),
            given.poses[0].translation.to_vec2::<f32>().unwrap()
        );
        let short = |p: &[[f32; 3]]| vec![1.0; p.len() - 1];
        assert!(
            net.forward_with_confidences(&pair.src, &pair.tgt, 1, mode, &short)
                .is_err()
        );
    }

    #[test]
    fn distance_kernel_keeps_near_points_and_drops_far_ones() {
        let tgt: Vec<[f32; 3]> = (0..50).map(|i| [i as f32 * 0.02, 0.0, 0.0]).collect();
        // distances 0.1 (x3) and 1.0: the median is 0.1
        let points = [
            [0.0, 0.1, 0.0],
            [0.5, 0.1, 0.0],
            [0.9, 0.0, 0.1],
            [0.4, 1.0, 0.0],
        ];
        let k = distance_kernel(&GridIndex::new(&tgt), &points, 2.0);
        for x in &k[..3] {
            assert!((x - (-0.25f32).exp()).abs() < 1e-4, "{k:?}");
        }
        assert!(k[3] < 1e-10, "{k:?}");
    }

    #[test]
    fn point_to_plane_changes_the_value_and_keeps_the_gradient() {
        let mut p = generate_pose_pair(ShapeSplit::Train, 8);
        p.src.truncate(512);
        p.tgt.truncate(512);
        let truth = truth_tensors(&p.transform.unwrap(), DType::F32).unwrap();
        let run = |plane: bool| {
            let cfg = PoseConfig {
                point_to_plane: plane,
                distance_kernel: 3.0,
                ..PoseConfig::training_start()
            };
            let (net, vm) = new_trainable(&cfg, 3, DType::F32).unwrap();
            let out = net.forward(&p.src, &p.tgt, 2, Mode::Train).unwrap();
            let src = net.points(&p.src).unwrap();
            let loss = pose_losses(&src, &out, &truth).unwrap().pop().unwrap();
            let g = loss.backward().unwrap();
            let data = vm.data().lock().unwrap();
            let confidence_grad: f32 = data
                .iter()
                .filter(|(n, _)| n.starts_with("confidence."))
                .filter_map(|(_, v)| g.get(v.as_tensor()))
                .map(|t| {
                    t.abs()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                })
                .sum();
            (loss.to_scalar::<f32>().unwrap(), confidence_grad)
        };
        let (kabsch, _) = run(false);
        let (plane, grad) = run(true);
        assert!((kabsch - plane).abs() > 1e-5, "{kabsch} {plane}");
        assert!(
            grad > 0.0,
            "the confidences still learn through the Kabsch fit"
        );
    }

    #[test]
    fn trimmed_cost_ignores_the_points_the_target_lacks() {
        let tgt: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        let index = GridIndex::new(&tgt);
        assert_eq!(trimmed_alignment_cost(&tgt, &index), 0.0);
        // 25 % of the source far away: outside the kept 70 %, no cost
        let mut src = tgt[..75].to_vec();
        src.extend((0..25).map(|i| [5.0, i as f32, 0.0]));
        assert_eq!(trimmed_alignment_cost(&src, &index), 0.0);
        // everything shifted by 0.1 off the line: cost 0.1
        let off: Vec<[f32; 3]> = tgt.iter().map(|p| [p[0], 0.1, 0.0]).collect();
        assert!((trimmed_alignment_cost(&off, &index) - 0.1).abs() < 1e-6);
    }

    #[test]
    fn second_start_keeps_the_better_aligned_run_and_training_ignores_it() {
        // the shipped weights, so that the network's start is a real, sometimes wrong, guess
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../weights/rcp-pose.safetensors"
        );
        let w = crate::weights::read_pose_weights(&std::fs::read(path).unwrap(), false).unwrap();
        let build = |second_start: bool| {
            let cfg = PoseConfig {
                point_to_plane: true,
                second_start,
                ..w.config.clone()
            };
            let vb = VarBuilder::from_tensors(w.tensors.clone(), DType::F32, &Device::Cpu);
            RcpPoseNet::new(vb, &cfg).unwrap()
        };
        let (net1, net2) = (build(false), build(true));
        let mode = w.config.inference_mode();
        let last = |o: &PoseOutput| o.poses.last().unwrap().to_rigid().unwrap();
        let mut switched = 0;
        for seed in 0..6 {
            let pair = generate_pose_pair(ShapeSplit::Validation, 2_000_000 + seed);
            let index = GridIndex::new(&pair.tgt);
            let cost =
                |o: &PoseOutput| trimmed_alignment_cost(&last(o).apply_all(&pair.src), &index);
            let a = net1.forward(&pair.src, &pair.tgt, 3, mode).unwrap();
            let b = net2.forward(&pair.src, &pair.tgt, 3, mode).unwrap();
            assert!(cost(&b) <= cost(&a), "{} > {}", cost(&b), cost(&a));
            if last(&a) != last(&b) {
                // the other run started at ICP's start: identity rotation
                assert!(b.poses[0].to_rigid().unwrap().angle_degrees() < 1e-3);
                assert!(cost(&b) < cost(&a));
                switched += 1;
            }
            if seed == 0 {
                let a = net1.forward(&pair.src, &pair.tgt, 1, Mode::Train).unwrap();
                let b = net2.forward(&pair.src, &pair.tgt, 1, Mode::Train).unwrap();
                assert_eq!(last(&a), last(&b), "training runs one start");
            }
        }
        assert!(switched > 0, "no pair took the second start");
    }

    #[test]
    fn fused_attention_gives_the_poses_of_the_candle_path() {
        let pair = generate_pose_pair(ShapeSplit::Validation, 5);
        for cfg in [PoseConfig::default(), PoseConfig::training_start()] {
            let (net, _vm) = new_trainable(&cfg, 9, DType::F32).unwrap();
            for mode in [Mode::Eval, Mode::EvalInputStats] {
                let fused = net.forward(&pair.src, &pair.tgt, 3, mode).unwrap();
                let reference = net
                    .forward_attention(
                        &pair.src,
                        &pair.tgt,
                        3,
                        mode,
                        Variant {
                            fused_attention: false,
                            ..Variant::SERVED
                        },
                    )
                    .unwrap();
                let all = |o: &PoseOutput| -> Vec<f32> {
                    o.poses
                        .iter()
                        .chain(&o.auxiliary)
                        .flat_map(|p| {
                            let v = |x: &Tensor| -> Vec<f32> {
                                x.to_dtype(DType::F32)
                                    .unwrap()
                                    .flatten_all()
                                    .unwrap()
                                    .to_vec1()
                                    .unwrap()
                            };
                            let (r, t) = (v(&p.rotation), v(&p.translation));
                            r.into_iter().chain(t)
                        })
                        .collect()
                };
                let (a, b) = (all(&fused), all(&reference));
                assert_eq!(a.len(), b.len());
                let d = a
                    .iter()
                    .zip(&b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max);
                assert!(d < 1e-5, "{mode:?}: max difference {d}");
                // the iterations moved the pose, so the attention was exercised
                let first = &a[..12];
                let last = &a[12 * 3..12 * 4];
                assert!(first.iter().zip(last).any(|(x, y)| (x - y).abs() > 1e-4));
            }
        }
    }

    /// A pose track as plain numbers: rotation then translation of every pose.
    fn track(poses: &[PoseTensors]) -> Vec<f32> {
        poses
            .iter()
            .flat_map(|p| {
                let r = p.to_rigid().unwrap();
                let m = r.rotation.to_rotation_matrix();
                let numbers: Vec<f32> = m
                    .matrix()
                    .iter()
                    .chain(r.translation.iter())
                    .map(|&x| x as f32)
                    .collect();
                numbers
            })
            .collect()
    }

    fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn iterations_from_a_given_start_begin_there_and_follow_the_same_steps_alone_or_together() {
        let pair = generate_pose_pair(ShapeSplit::Validation, 5);
        let (net, _vm) = new_trainable(&PoseConfig::training_start(), 9, DType::F32).unwrap();
        let own = net.forward(&pair.src, &pair.tgt, 2, Mode::Eval).unwrap();
        // from the network's own initial pose: the same track
        let start = own.poses[0].to_rigid().unwrap();
        let again = net
            .forward_from(&pair.src, &pair.tgt, 2, Mode::Eval, &start)
            .unwrap();
        let d = largest_difference(&track(&own.poses), &track(&again.poses));
        assert!(d < 1e-5, "max difference {d}");
        // from another start: that start first, and other poses after it
        let other = rcp_geom::RigidTransform::new(
            rcp_geom::nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.2, 0.1),
            rcp_geom::nalgebra::Vector3::new(0.1, 0.0, -0.2),
        );
        let moved = net
            .forward_from(&pair.src, &pair.tgt, 2, Mode::Eval, &other)
            .unwrap();
        let first = moved.poses[0].to_rigid().unwrap();
        assert!(first.rotation.angle_to(&other.rotation) < 1e-5);
        assert!((first.translation - other.translation).norm() < 1e-5);
        assert_eq!(moved.poses.len(), 3);
        // the iterations after it differ too
        let d = largest_difference(&track(&own.poses[1..]), &track(&moved.poses[1..]));
        assert!(d > 1e-3, "the iterations ignored the start ({d})");
        // one pass for both: the track of the cheaper of the two calls, at 0 iterations too;
        // from the true pose the given start's run is the cheaper one, so both branches count
        let index = GridIndex::new(&pair.tgt);
        let cost = |o: &PoseOutput| {
            let last = o.poses.last().unwrap().to_rigid().unwrap();
            trimmed_alignment_cost(&last.apply_all(&pair.src), &index)
        };
        let m = pair.transform.unwrap();
        let truth = truth_tensors(&m, DType::F64).unwrap().to_rigid().unwrap();
        for (start, from_wins) in [(other, None), (truth, Some(true))] {
            for iterations in [2, 0] {
                let both = net
                    .forward_or_from(
                        &pair.src,
                        &pair.tgt,
                        iterations,
                        Mode::Eval,
                        std::slice::from_ref(&start),
                    )
                    .unwrap();
                let own = net
                    .forward(&pair.src, &pair.tgt, iterations, Mode::Eval)
                    .unwrap();
                let from = net
                    .forward_from(&pair.src, &pair.tgt, iterations, Mode::Eval, &start)
                    .unwrap();
                let wins = cost(&from) < cost(&own);
                if let Some(w) = from_wins {
                    assert_eq!(wins, w, "{iterations} iterations from the truth");
                }
                let want = if wins { &from } else { &own };
                assert_eq!(both.poses.len(), iterations + 1);
                let d = largest_difference(&track(&both.poses), &track(&want.poses));
                assert!(d < 1e-5, "{iterations} iterations: max difference {d}");
            }
        }
    }
}
