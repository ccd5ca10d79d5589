//! rcp-model: the RCP scene-flow network (CVPR 2022) in candle, shared by the daemon, the trainer
//! and the evaluator. No IPC and no files except weights.
//!
//! Structure (paper section 3, sizes of the authors' release, 711,736 trainable parameters):
//! - [`net::FeatureExtraction`]: PointNet++ set_convs, full -> 1/2 -> 1/4 of the points. The
//!   internal resolution is a fixed fraction of the input: 1/4 of the source (8192 -> 2048), with
//!   the feature matching on 1/8, 1/16 and 1/32. Source and target counts may differ.
//! - [`net::FeatureMatching`]: initial flow from a cosine kernel between 1/32 levels (10 m
//!   support, learnable temperature) with [`RcpConfig::sinkhorn_iterations`] Sinkhorn steps,
//!   refined to the 1/4 level: prediction 0.
//! - per iteration: [`net::PointWiseOptimLayer`] (attention over the 6 nearest target points,
//!   cost, soft closest-point step), [`net::GruReg`] (GRU with set_conv gates) and
//!   [`net::FlowRegressor`], interpolated back to every source point.
//!
//! Deviations from the released code, on purpose: the N -> N set_convs are graph convolutions
//! on the points in their own order (the release runs farthest-point sampling of N out of N,
//! which only permutes the points and, as written, pairs features with the wrong positions);
//! farthest-point sampling starts at the lexicographically smallest point instead of index 0 so
//! that the output does not depend on the order of the target cloud; batch size is one pair.
//!
//! Tensors are channels-last (`[points, channels]`); 1x1 convolution weights are stored as
//! `[out, in]` matrices under the released module names (`feature_extraction.sa1.mlp_convs.0.weight`).

pub mod blocks;
pub mod estimator;
pub mod fused;
pub mod neighbors;
pub mod net;
pub mod ops;
pub mod optim;
pub mod synthetic;
pub mod weights;

#[cfg(test)]
mod tests;

pub use estimator::RcpFlowEstimator;
pub use net::{MAX_ITERATIONS, MAX_POINTS, MIN_POINTS, SceneFlowNet};
pub use weights::{
    FORMAT_VERSION, ModelError, load_scene_flow, load_scene_flow_bytes, parameter_count,
    save_weights, seeded_init, trainable_vars, training_init,
};

/// Hyper-parameters that are not weight shapes. `Default` = the released code.
#[derive(Clone, Debug, PartialEq)]
pub struct RcpConfig {
    /// Sinkhorn iterations of the initial feature matching. Default 0, as in the released code
    /// (the kernel is only row-normalised), kept after validation: with the shipped weights,
    /// 1, 3 or 10 iterations (gamma 1 or 0.1) moved the validation EPE3D by less than 2 % on
    /// average and 10 made things-like scenes 7 % worse (README "Sinkhorn iterations").
    pub sinkhorn_iterations: usize,
    /// Pairs of 1/32-level points farther apart than this (metres) never match. Default 10.
    pub support_radius: f32,
    /// Target neighbours of each warped source point in the point-wise optimisation. Default 6.
    pub neighbourhood: usize,
    /// Neighbours farther than this (metres) are replaced by the nearest one. Default 3.5.
    pub neighbourhood_radius: f32,
    /// Weight of the soft closest-point offset in the auxiliary flow. Default 0.1.
    pub auxiliary_step: f64,
    /// Multiply the matched flow of the 1/32 level by a learned scalar
    /// (`feature_matching.gate`, initialised to 0) before the refinement. Default false (the
    /// released code). With few training steps the matching of untrained features gives
    /// metre-sized, wrong flows that the refinement has to undo first; the gate lets the
    /// network open the matching path once the (directly supervised) matching is useful.
    pub gated_matching: bool,
}

impl Default for RcpConfig {
    fn default() -> Self {
        Self {
            sinkhorn_iterations: 0,
            support_radius: 10.0,
            neighbourhood: 6,
            neighbourhood_radius: 3.5,
            auxiliary_step: 0.1,
            gated_matching: false,
        }
    }
}

/// How the batch norms normalise.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Batch statistics of the input, running estimates updated; differentiable.
    Train,
    /// Running estimates, inference-only fast path in the set_convs (no backward).
    Eval,
    /// Inference with each cloud's own batch statistics (what training with batch 1 sees),
    /// running estimates untouched. Inference fast path as well (`fused::set_conv_inference`),
    /// about 10-20 % more CPU than Eval (one more pass for the statistics).
    EvalInputStats,
}
