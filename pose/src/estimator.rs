//! In-process inference for the daemon: load weights once, estimate rigid poses.

use crate::net::{PoseConfig, RcpPoseNet};
use crate::weights::{PoseError, read_file, read_pose_weights};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use rcp_geom::RigidTransform;
use rcp_model::Mode;
use std::path::Path;

/// The pose network with frozen weights (plain tensors, no gradient tracking), Mode::Eval.
pub struct RcpPoseEstimator {
    net: RcpPoseNet,
}

impl RcpPoseEstimator {
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PoseError> {
        let w = read_pose_weights(bytes, false)?;
        let vb = VarBuilder::from_tensors(w.tensors, DType::F32, &Device::Cpu);
        Ok(Self {
            net: RcpPoseNet::new(vb, &w.config)?,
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
        })
    }

    pub fn net(&self) -> &RcpPoseNet {
        &self.net
    }

    /// The motion mapping `src` onto `tgt` after `iterations` iterations (0 = initial pose).
    /// Clouds need 64..=32768 finite points; iterations at most 32.
    pub fn pose(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<RigidTransform, PoseError> {
        let out = self
            .net
            .forward(src, tgt, iterations, Mode::Eval)
            .map_err(|e| PoseError::Input(e.to_string()))?;
        out.poses
            .last()
            .expect("at least the initial pose")
            .to_rigid()
            .map_err(PoseError::Candle)
    }

    /// Poses after every iteration 0..=iterations (for ablation tables).
    pub fn poses(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<Vec<RigidTransform>, PoseError> {
        let out = self
            .net
            .forward(src, tgt, iterations, Mode::Eval)
            .map_err(|e| PoseError::Input(e.to_string()))?;
        out.poses
            .iter()
            .map(|p| p.to_rigid().map_err(PoseError::Candle))
            .collect()
    }
}
