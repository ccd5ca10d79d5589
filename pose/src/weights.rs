//! Pose-network weights in safetensors (format `rcp-pose`), strict loading, and the
//! resumable training checkpoint (weights + optimiser moments + step in one file).

use crate::net::{PoseConfig, RcpPoseNet};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub const FORMAT_NAME: &str = "rcp-pose";
pub const FORMAT_VERSION: &str = "1";

#[derive(Debug, thiserror::Error)]
pub enum PoseError {
    #[error("file {path}: {source}")]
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
    #[error("weights: tensor `{0}` is not part of the pose network")]
    UnexpectedTensor(String),
    #[error("input: {0}")]
    Input(String),
    #[error("model: {0}")]
    Candle(#[from] candle_core::Error),
}

fn config_metadata(cfg: &PoseConfig) -> Vec<(String, String)> {
    let b = &cfg.blocks;
    vec![
        (
            "sinkhorn_iterations".into(),
            b.sinkhorn_iterations.to_string(),
        ),
        ("support_radius".into(), b.support_radius.to_string()),
        ("neighbourhood".into(), b.neighbourhood.to_string()),
        (
            "neighbourhood_radius".into(),
            b.neighbourhood_radius.to_string(),
        ),
        ("auxiliary_step".into(), b.auxiliary_step.to_string()),
        ("gated_matching".into(), b.gated_matching.to_string()),
        ("residual_scale".into(), cfg.residual_scale.to_string()),
        ("internal_divisor".into(), cfg.internal_divisor.to_string()),
        ("leaky_head".into(), cfg.leaky_head.to_string()),
        (
            "residual_about_centroid".into(),
            cfg.residual_about_centroid.to_string(),
        ),
        (
            "inference_input_stats".into(),
            cfg.inference_input_stats.to_string(),
        ),
        ("distance_kernel".into(), cfg.distance_kernel.to_string()),
        ("point_to_plane".into(), cfg.point_to_plane.to_string()),
        ("second_start".into(), cfg.second_start.to_string()),
    ]
}

/// A metadata value parsed as `T`; an absent key gives `default`.
pub(crate) fn parse<T: std::str::FromStr>(
    md: &HashMap<String, String>,
    key: &str,
    default: T,
) -> Result<T, PoseError> {
    match md.get(key) {
        None => Ok(default),
        Some(v) => v.parse().map_err(|_| PoseError::Metadata {
            key: key.into(),
            problem: format!("cannot parse `{v}`"),
        }),
    }
}

fn config_from_metadata(md: &HashMap<String, String>) -> Result<PoseConfig, PoseError> {
    let d = PoseConfig::default();
    let b = &d.blocks;
    Ok(PoseConfig {
        blocks: rcp_model::RcpConfig {
            sinkhorn_iterations: parse(md, "sinkhorn_iterations", b.sinkhorn_iterations)?,
            support_radius: parse(md, "support_radius", b.support_radius)?,
            neighbourhood: parse(md, "neighbourhood", b.neighbourhood)?,
            neighbourhood_radius: parse(md, "neighbourhood_radius", b.neighbourhood_radius)?,
            auxiliary_step: parse(md, "auxiliary_step", b.auxiliary_step)?,
            gated_matching: parse(md, "gated_matching", b.gated_matching)?,
        },
        residual_scale: parse(md, "residual_scale", d.residual_scale)?,
        internal_divisor: parse(md, "internal_divisor", d.internal_divisor)?,
        leaky_head: parse(md, "leaky_head", d.leaky_head)?,
        residual_about_centroid: parse(md, "residual_about_centroid", d.residual_about_centroid)?,
        inference_input_stats: parse(md, "inference_input_stats", d.inference_input_stats)?,
        distance_kernel: {
            let c: f32 = parse(md, "distance_kernel", d.distance_kernel)?;
            if !crate::net::valid_distance_kernel(c) {
                return Err(PoseError::Metadata {
                    key: "distance_kernel".into(),
                    problem: format!("{c}: must be finite and >= 0"),
                });
            }
            c
        },
        point_to_plane: parse(md, "point_to_plane", d.point_to_plane)?,
        second_start: parse(md, "second_start", d.second_start)?,
    })
}

/// Writes `tensors` (sorted by name, F32) with the format, version, configuration and `extra`.
pub fn save_tensors(
    tensors: Vec<(String, Tensor)>,
    cfg: &PoseConfig,
    path: &Path,
    extra: &HashMap<String, String>,
) -> Result<(), PoseError> {
    let mut tensors: Vec<(String, Tensor)> = tensors
        .into_iter()
        .map(|(n, t)| {
            // bf16 is kept (checkpointed optimiser moments); everything else is stored as F32
            let dt = if t.dtype() == DType::BF16 {
                DType::BF16
            } else {
                DType::F32
            };
            Ok((n, t.to_dtype(dt)?.contiguous()?))
        })
        .collect::<Result<_, candle_core::Error>>()?;
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let mut md = extra.clone();
    md.insert("format".into(), FORMAT_NAME.into());
    md.insert("format_version".into(), FORMAT_VERSION.into());
    md.extend(config_metadata(cfg));
    // write next to the target and rename, so a crash never leaves a half-written file
    let tmp = path.with_extension("safetensors.tmp");
    safetensors::serialize_to_file(tensors.iter().map(|(n, t)| (n.as_str(), t)), Some(md), &tmp)
        .map_err(|e| PoseError::Safetensors(format!("{}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|source| PoseError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Every variable of the network (batch-norm running estimates included).
pub fn varmap_tensors(varmap: &VarMap) -> Vec<(String, Tensor)> {
    varmap
        .data()
        .lock()
        .expect("VarMap mutex")
        .iter()
        .map(|(n, v)| (n.clone(), v.as_tensor().detach()))
        .collect()
}

pub fn save_pose_weights(
    varmap: &VarMap,
    cfg: &PoseConfig,
    path: &Path,
    extra: &HashMap<String, String>,
) -> Result<(), PoseError> {
    save_tensors(varmap_tensors(varmap), cfg, path, extra)
}

/// A parsed weight file: configuration, the network's tensors, other tensors (optimiser
/// state in checkpoints) and the metadata.
pub struct PoseWeights {
    pub config: PoseConfig,
    pub tensors: HashMap<String, Tensor>,
    pub others: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

fn to_tensor(view: &safetensors::tensor::TensorView<'_>, name: &str) -> Result<Tensor, PoseError> {
    if view.dtype() != safetensors::Dtype::F32 {
        return Err(PoseError::WrongDtype {
            name: name.into(),
            found: format!("{:?}", view.dtype()),
        });
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(Tensor::from_vec(values, view.shape(), &Device::Cpu)?)
}

/// Parses and checks weight bytes; with `allow_others` extra tensors (a checkpoint's
/// optimiser state) are returned instead of being an error.
pub fn read_pose_weights(bytes: &[u8], allow_others: bool) -> Result<PoseWeights, PoseError> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| PoseError::Safetensors(e.to_string()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| PoseError::Safetensors(e.to_string()))?;
    let md = meta.metadata().clone().unwrap_or_default();
    for (key, want) in [("format", FORMAT_NAME), ("format_version", FORMAT_VERSION)] {
        match md.get(key).map(String::as_str) {
            Some(v) if v == want => {}
            other => {
                return Err(PoseError::Metadata {
                    key: key.into(),
                    problem: format!("expected `{want}`, found {other:?}"),
                });
            }
        }
    }
    let config = config_from_metadata(&md)?;
    let scratch = VarMap::new();
    RcpPoseNet::new(
        VarBuilder::from_varmap(&scratch, DType::F32, &Device::Cpu),
        &config,
    )?;
    let expected: HashMap<String, Vec<usize>> = scratch
        .data()
        .lock()
        .expect("VarMap mutex")
        .iter()
        .map(|(n, v)| (n.clone(), v.dims().to_vec()))
        .collect();
    let mut names: Vec<&String> = expected.keys().collect();
    names.sort();
    let mut tensors = HashMap::new();
    for name in names {
        let view = st
            .tensor(name)
            .map_err(|_| PoseError::MissingTensor(name.clone()))?;
        if view.shape() != expected[name].as_slice() {
            return Err(PoseError::WrongShape {
                name: name.clone(),
                expected: expected[name].clone(),
                found: view.shape().to_vec(),
            });
        }
        tensors.insert(name.clone(), to_tensor(&view, name)?);
    }
    let mut others = HashMap::new();
    let mut extra: Vec<String> = st
        .names()
        .into_iter()
        .filter(|n| !expected.contains_key(*n))
        .map(String::from)
        .collect();
    extra.sort();
    if let Some(n) = extra.first().filter(|_| !allow_others) {
        return Err(PoseError::UnexpectedTensor(n.clone()));
    }
    if !extra.is_empty() {
        // optimiser moments may be stored in bf16 (checkpoint size); read them in any dtype
        let mut all = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
        for n in extra {
            if let Some(t) = all.remove(&n) {
                others.insert(n, t.to_dtype(DType::F32)?);
            }
        }
    }
    Ok(PoseWeights {
        config,
        tensors,
        others,
        metadata: md,
    })
}

pub fn read_file(path: &Path) -> Result<Vec<u8>, PoseError> {
    std::fs::read(path).map_err(|source| PoseError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// A trainable network whose variables hold the file's weights.
pub fn load_trainable(w: &PoseWeights, dtype: DType) -> Result<(RcpPoseNet, VarMap), PoseError> {
    let varmap = VarMap::new();
    let net = RcpPoseNet::new(
        VarBuilder::from_varmap(&varmap, dtype, &Device::Cpu),
        &w.config,
    )?;
    {
        let data = varmap.data().lock().expect("VarMap mutex");
        for (name, var) in data.iter() {
            var.set(&w.tensors[name].to_dtype(dtype)?)?;
        }
    }
    Ok((net, varmap))
}

/// A fresh trainable network, seeded, with the residual head's last layer at zero (so the
/// first poses are exactly the auxiliary Kabsch poses). With `gated_matching` (the training
/// start of [`PoseConfig::training_start`]) the shared blocks start as the flow network's
/// training start (`rcp_model::training_init`: flow-head last layers at zero, matching
/// temperature 0.1); without it, as the released code's seeded initialisation.
pub fn new_trainable(
    cfg: &PoseConfig,
    seed: u64,
    dtype: DType,
) -> Result<(RcpPoseNet, VarMap), PoseError> {
    let varmap = VarMap::new();
    let net = RcpPoseNet::new(VarBuilder::from_varmap(&varmap, dtype, &Device::Cpu), cfg)?;
    if cfg.blocks.gated_matching {
        rcp_model::training_init(&varmap, seed)?;
    } else {
        rcp_model::seeded_init(&varmap, seed)?;
    }
    {
        let data = varmap.data().lock().expect("VarMap mutex");
        for (name, var) in data.iter() {
            if name.starts_with("pose_head.1.") {
                var.set(&var.zeros_like()?)?;
            }
        }
    }
    Ok((net, varmap))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_start_options_round_trip_and_choose_the_inference_mode() {
        let dir = tempfile::tempdir().unwrap();
        for (cfg, mode) in [
            (
                PoseConfig::training_start(),
                rcp_model::Mode::EvalInputStats,
            ),
            (PoseConfig::default(), rcp_model::Mode::Eval),
            (
                PoseConfig {
                    distance_kernel: 3.0,
                    point_to_plane: true,
                    second_start: true,
                    ..PoseConfig::training_start()
                },
                rcp_model::Mode::EvalInputStats,
            ),
        ] {
            let (_, vm) = new_trainable(&cfg, 5, DType::F32).unwrap();
            let path = dir.path().join("w.safetensors");
            save_pose_weights(&vm, &cfg, &path, &HashMap::new()).unwrap();
            let w = read_pose_weights(&read_file(&path).unwrap(), false).unwrap();
            assert_eq!(w.config, cfg);
            let est = crate::RcpPoseEstimator::from_safetensors(&path).unwrap();
            assert_eq!(est.mode(), mode);
        }
    }

    #[test]
    fn a_bad_distance_kernel_in_the_metadata_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        for bad in [-1.0, f32::NAN, f32::INFINITY] {
            let cfg = PoseConfig {
                distance_kernel: bad,
                ..PoseConfig::default()
            };
            let (_, vm) = new_trainable(&cfg, 5, DType::F32).unwrap();
            save_pose_weights(&vm, &cfg, &path, &HashMap::new()).unwrap();
            match read_pose_weights(&read_file(&path).unwrap(), false) {
                Err(PoseError::Metadata { key, .. }) => assert_eq!(key, "distance_kernel"),
                Err(e) => panic!("{bad}: {e}"),
                Ok(_) => panic!("{bad}: accepted"),
            }
        }
    }

    #[test]
    fn weights_round_trip_bit_exact() {
        let cfg = PoseConfig::default();
        let (_, vm) = new_trainable(&cfg, 5, DType::F32).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        let extra = HashMap::from([("step".to_string(), "17".to_string())]);
        save_pose_weights(&vm, &cfg, &path, &extra).unwrap();
        let w = read_pose_weights(&read_file(&path).unwrap(), false).unwrap();
        assert_eq!(w.config, cfg);
        assert_eq!(w.metadata["step"], "17");
        let (_, vm2) = load_trainable(&w, DType::F32).unwrap();
        let a = vm.data().lock().unwrap();
        let b = vm2.data().lock().unwrap();
        assert_eq!(a.len(), b.len());
        for (n, v) in a.iter() {
            let x: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let y: Vec<f32> = b[n].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(x, y, "{n}");
        }
    }

    #[test]
    fn rejects_flow_weights_and_extra_tensors() {
        let cfg = PoseConfig::default();
        let (_, vm) = new_trainable(&cfg, 5, DType::F32).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        let mut t = varmap_tensors(&vm);
        t.push((
            "m.extra".into(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        ));
        save_tensors(t, &cfg, &path, &HashMap::new()).unwrap();
        let bytes = read_file(&path).unwrap();
        assert!(matches!(
            read_pose_weights(&bytes, false),
            Err(PoseError::UnexpectedTensor(n)) if n == "m.extra"
        ));
        assert_eq!(read_pose_weights(&bytes, true).unwrap().others.len(), 1);
        assert!(matches!(
            read_pose_weights(b"not a file", false),
            Err(PoseError::Safetensors(_))
        ));
    }
}
