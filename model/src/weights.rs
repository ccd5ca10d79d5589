//! Weights in safetensors: saving with a format version and the configuration in the metadata,
//! strict loading (a missing, unexpected or wrongly shaped tensor is an error naming it), seeded
//! initialisation and the list of trainable variables.

use crate::{RcpConfig, SceneFlowNet};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Version of the weight file layout written into the metadata under `format_version`.
pub const FORMAT_VERSION: &str = "1";
/// Metadata key (`true`/`false`, default false): the estimator normalises with each cloud's own
/// statistics ([`crate::Mode::EvalInputStats`]) instead of the running estimates.
pub const NORM_FROM_INPUT_KEY: &str = "norm_from_input";
/// Value of the metadata key `format`.
pub const FORMAT_NAME: &str = "rcp-scene-flow";

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("weights file {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("weights: not a valid safetensors file: {0}")]
    Safetensors(String),
    #[error("weights: metadata key `{key}`: {problem}")]
    Metadata { key: String, problem: String },
    #[error("weights: tensor `{0}` is missing")]
    MissingTensor(String),
    #[error("weights: tensor `{name}` has shape {found:?}, the network needs {expected:?}")]
    WrongShape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("weights: tensor `{name}` has dtype {found}, expected F32")]
    WrongDtype { name: String, found: String },
    #[error("weights: tensor `{0}` is not part of the network")]
    UnexpectedTensor(String),
    #[error("model: {0}")]
    Candle(#[from] candle_core::Error),
}

fn is_running_stat(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}

/// Trainable variables, sorted by name (the batch norms' running estimates excluded).
pub fn trainable_vars(varmap: &VarMap) -> Vec<Var> {
    let data = varmap.data().lock().unwrap();
    let mut named: Vec<(&String, &Var)> =
        data.iter().filter(|(n, _)| !is_running_stat(n)).collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    named.into_iter().map(|(_, v)| v.clone()).collect()
}

/// Number of trainable parameters.
pub fn parameter_count(varmap: &VarMap) -> usize {
    trainable_vars(varmap).iter().map(|v| v.elem_count()).sum()
}

/// Re-initialises every variable deterministically from `seed` (candle's own initialisers use an
/// unseeded generator): linear weights and biases uniform within ±1/sqrt(fan_in) like PyTorch,
/// batch norms at identity, running estimates at (0, 1), scalars at 0.
pub fn seeded_init(varmap: &VarMap, seed: u64) -> candle_core::Result<()> {
    let data = varmap.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let is_bn = name.contains(".mlp_bns.");
        let values: Vec<f64> =
            if name.ends_with(".running_var") || (is_bn && name.ends_with(".weight")) {
                vec![1.0; n]
            } else if name.ends_with(".running_mean")
                || is_bn
                || dims.len() == 1 && !name.ends_with(".bias")
            {
                vec![0.0; n]
            } else {
                let fan_in = if dims.len() == 2 {
                    dims[1]
                } else {
                    let w = name.trim_end_matches(".bias").to_string() + ".weight";
                    data.get(&w).map(|v| v.dims()[1]).unwrap_or(1)
                };
                let b = 1.0 / (fan_in as f64).sqrt();
                (0..n).map(|_| rng.random_range(-b..b)).collect()
            };
        let t = Tensor::from_vec(values, dims, &Device::Cpu)?.to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}

/// Matching temperature `eps = exp(epsilon) + 0.03` at the start of training: 0.1 (the release
/// starts at 1.03, a nearly uniform kernel whose flows are the target's centroid minus the point).
pub const TRAINING_INIT_EPSILON: f64 = -2.659_260_036; // ln(0.07)

/// [`seeded_init`], then the start this project trains from: the last layer of every flow head
/// at zero, so that the refinement and each iteration begin as the identity instead of adding
/// a random flow of about half a metre, and the sharper matching temperature
/// [`TRAINING_INIT_EPSILON`]. Measured on one things-like pair (2048 points, 1 iteration,
/// 40 steps; the command is in the README, "The RCP network"): last-prediction L1 0.34 from the
/// released start, 0.03 from this one with `RcpConfig::gated_matching` (zero flow: 0.19).
pub fn training_init(varmap: &VarMap, seed: u64) -> candle_core::Result<()> {
    seeded_init(varmap, seed)?;
    let data = varmap.data().lock().unwrap();
    for (name, var) in data.iter() {
        if name.contains("flow_regressor.fc.2.") {
            var.set(&var.as_tensor().zeros_like()?)?;
        } else if name.ends_with("feature_matching.epsilon") {
            var.set(&(var.as_tensor().ones_like()? * TRAINING_INIT_EPSILON)?)?;
        }
    }
    Ok(())
}

fn config_metadata(cfg: &RcpConfig) -> Vec<(String, String)> {
    vec![
        (
            "sinkhorn_iterations".into(),
            cfg.sinkhorn_iterations.to_string(),
        ),
        ("support_radius".into(), cfg.support_radius.to_string()),
        ("neighbourhood".into(), cfg.neighbourhood.to_string()),
        (
            "neighbourhood_radius".into(),
            cfg.neighbourhood_radius.to_string(),
        ),
        ("auxiliary_step".into(), cfg.auxiliary_step.to_string()),
        ("gated_matching".into(), cfg.gated_matching.to_string()),
    ]
}

fn parse<T: std::str::FromStr>(
    md: &HashMap<String, String>,
    key: &str,
    default: T,
) -> Result<T, ModelError> {
    match md.get(key) {
        None => Ok(default),
        Some(v) => v.parse().map_err(|_| ModelError::Metadata {
            key: key.into(),
            problem: format!("cannot parse `{v}`"),
        }),
    }
}

fn config_from_metadata(md: &HashMap<String, String>) -> Result<RcpConfig, ModelError> {
    let d = RcpConfig::default();
    Ok(RcpConfig {
        sinkhorn_iterations: parse(md, "sinkhorn_iterations", d.sinkhorn_iterations)?,
        support_radius: parse(md, "support_radius", d.support_radius)?,
        neighbourhood: parse(md, "neighbourhood", d.neighbourhood)?,
        neighbourhood_radius: parse(md, "neighbourhood_radius", d.neighbourhood_radius)?,
        auxiliary_step: parse(md, "auxiliary_step", d.auxiliary_step)?,
        gated_matching: parse(md, "gated_matching", d.gated_matching)?,
    })
}

/// Writes every variable (running estimates included) as F32 with metadata: `format`,
/// `format_version`, the configuration, and the caller's extra keys (e.g. training step).
pub fn save_weights(
    varmap: &VarMap,
    cfg: &RcpConfig,
    path: &Path,
    extra: &HashMap<String, String>,
) -> Result<(), ModelError> {
    let data = varmap.data().lock().unwrap();
    let mut tensors: Vec<(String, Tensor)> = Vec::with_capacity(data.len());
    for (name, var) in data.iter() {
        tensors.push((
            name.clone(),
            var.as_tensor().to_dtype(DType::F32)?.contiguous()?,
        ));
    }
    drop(data);
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let mut md: HashMap<String, String> = extra.clone();
    md.insert("format".into(), FORMAT_NAME.into());
    md.insert("format_version".into(), FORMAT_VERSION.into());
    md.extend(config_metadata(cfg));
    safetensors::serialize_to_file(tensors.iter().map(|(n, t)| (n.as_str(), t)), Some(md), path)
        .map_err(|e| ModelError::Safetensors(format!("{}: {e}", path.display())))
}

/// Parsed and checked weight file: configuration and tensors by name.
pub struct CheckedWeights {
    pub config: RcpConfig,
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

impl CheckedWeights {
    /// The file's [`NORM_FROM_INPUT_KEY`] (absent = false); any value but true/false is an error.
    pub fn norm_from_input(&self) -> Result<bool, ModelError> {
        match self.metadata.get(NORM_FROM_INPUT_KEY).map(String::as_str) {
            None | Some("false") => Ok(false),
            Some("true") => Ok(true),
            Some(other) => Err(ModelError::Metadata {
                key: NORM_FROM_INPUT_KEY.into(),
                problem: format!("expected true or false, found `{other}`"),
            }),
        }
    }
}

/// Reads and validates a weight file's bytes against the network's variables.
pub fn check_weights(bytes: &[u8]) -> Result<CheckedWeights, ModelError> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| ModelError::Safetensors(e.to_string()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| ModelError::Safetensors(e.to_string()))?;
    let md = meta.metadata().clone().unwrap_or_default();
    match md.get("format").map(String::as_str) {
        Some(FORMAT_NAME) => {}
        other => {
            return Err(ModelError::Metadata {
                key: "format".into(),
                problem: format!("expected `{FORMAT_NAME}`, found {other:?}"),
            });
        }
    }
    match md.get("format_version").map(String::as_str) {
        Some(FORMAT_VERSION) => {}
        other => {
            return Err(ModelError::Metadata {
                key: "format_version".into(),
                problem: format!("this build reads version {FORMAT_VERSION}, found {other:?}"),
            });
        }
    }
    let config = config_from_metadata(&md)?;
    // The expected variables: build the network on a scratch map.
    let scratch = VarMap::new();
    SceneFlowNet::new(
        VarBuilder::from_varmap(&scratch, DType::F32, &Device::Cpu),
        &config,
    )?;
    let expected: HashMap<String, Vec<usize>> = scratch
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(n, v)| (n.clone(), v.dims().to_vec()))
        .collect();
    let mut names: Vec<&String> = expected.keys().collect();
    names.sort();
    let mut tensors = HashMap::new();
    for name in names {
        let view = st
            .tensor(name)
            .map_err(|_| ModelError::MissingTensor(name.clone()))?;
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(ModelError::WrongDtype {
                name: name.clone(),
                found: format!("{:?}", view.dtype()),
            });
        }
        if view.shape() != expected[name].as_slice() {
            return Err(ModelError::WrongShape {
                name: name.clone(),
                expected: expected[name].clone(),
                found: view.shape().to_vec(),
            });
        }
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        tensors.insert(
            name.clone(),
            Tensor::from_vec(values, view.shape(), &Device::Cpu)?,
        );
    }
    let mut extra: Vec<String> = st
        .names()
        .into_iter()
        .filter(|n| !expected.contains_key(*n))
        .map(String::from)
        .collect();
    extra.sort();
    if let Some(n) = extra.into_iter().next() {
        return Err(ModelError::UnexpectedTensor(n));
    }
    Ok(CheckedWeights {
        config,
        tensors,
        metadata: md,
    })
}

/// Loads a trainable network (its variables in a fresh `VarMap`) from weight bytes.
pub fn load_scene_flow_bytes(
    bytes: &[u8],
    dtype: DType,
) -> Result<(SceneFlowNet, VarMap, RcpConfig), ModelError> {
    let w = check_weights(bytes)?;
    let varmap = VarMap::new();
    let net = SceneFlowNet::new(
        VarBuilder::from_varmap(&varmap, dtype, &Device::Cpu),
        &w.config,
    )?;
    {
        let data = varmap.data().lock().unwrap();
        for (name, var) in data.iter() {
            var.set(&w.tensors[name].to_dtype(dtype)?)?;
        }
    }
    Ok((net, varmap, w.config))
}

/// Loads a trainable network from a weight file.
pub fn load_scene_flow(
    path: &Path,
    dtype: DType,
) -> Result<(SceneFlowNet, VarMap, RcpConfig), ModelError> {
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    load_scene_flow_bytes(&bytes, dtype)
}
