//! rcp-pose: the registration variant of RCP (paper section 3), its training and evaluation.
//!
//! - [`net::RcpPoseNet`]: rcp-model's blocks (features, feature matching, point-wise
//!   optimisation, GRU) with a differentiable weighted Kabsch ([`kabsch`]) and a residual SE(3)
//!   head.
//! - Data: ModelNet40-like pairs from `rcp_sim::generate_pose_pair` (split by shape family).
//! - [`optim`]: rcp-model's checkpointable AdamW; [`weights`]: safetensors files and checkpoints.
//! - [`eval`]: metrics of the model and of rigid ICP from identity on pair folders or simulated
//!   pairs; [`estimator::RcpPoseEstimator`] for the daemon.
//! - [`frame`]: clients' clouds (any place, any size) brought into the trained frame.

pub mod estimator;
pub mod eval;
pub mod frame;
pub mod kabsch;
pub mod metrics;
pub mod net;
pub mod optim;
pub mod overlap;
pub mod pictures;
pub mod train;
pub mod visibility;
pub mod weights;

pub use estimator::RcpPoseEstimator;
pub use net::{PoseConfig, RcpPoseNet};
pub use weights::PoseError;

pub use rcp_sim::{ShapeSplit, generate_pose_pair};
