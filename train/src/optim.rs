//! rcp-model's checkpointable AdamW ([`rcp_model::optim`], shared with the pose trainer) and
//! this trainer's file for its state: `optimizer.safetensors` next to the weights, holding
//! `m.<name>`, `v.<name>` and the step as a one-element i64 tensor `step`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

pub use rcp_model::optim::{AdamW, AdamWConfig, OptimError, StepReport};

use crate::TrainError;

/// Writes the moments and the step of `opt` to `path`.
pub fn save(opt: &AdamW, path: &Path) -> Result<(), TrainError> {
    let mut map: HashMap<String, Tensor> = opt.moments("").into_iter().collect();
    map.insert(
        "step".to_string(),
        Tensor::new(&[opt.step_count() as i64], &Device::Cpu)?,
    );
    candle_core::safetensors::save(&map, path)
        .map_err(|e| TrainError::Checkpoint(format!("writing {}: {e}", path.display())))
}

/// Restores into `opt` the state written by [`save`]; every variable must have both moments
/// with its own shape.
pub fn load(opt: &mut AdamW, path: &Path) -> Result<(), TrainError> {
    let map = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| TrainError::Checkpoint(format!("reading {}: {e}", path.display())))?;
    let step = map
        .get("step")
        .ok_or_else(|| TrainError::Checkpoint(format!("{}: no `step` tensor", path.display())))?
        .to_vec1::<i64>()?;
    let step = step.first().copied().unwrap_or(0).max(0) as u64;
    opt.load_moments(&map, "", step).map_err(|e| match e {
        OptimError::MissingMoment(_) | OptimError::MomentShape { .. } => {
            TrainError::Checkpoint(format!("{}: {e}", path.display()))
        }
        e => e.into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Var};
    use candle_nn::{Init, VarMap};

    fn optimiser(len: usize) -> (VarMap, Var, AdamW) {
        let varmap = VarMap::new();
        varmap
            .get(len, "w", Init::Const(1.0), DType::F32, &Device::Cpu)
            .unwrap();
        let var = varmap.data().lock().unwrap()["w"].clone();
        let opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        (varmap, var, opt)
    }

    #[test]
    fn file_round_trip_keeps_moments_and_step() {
        let (_vm, var, mut opt) = optimiser(3);
        for _ in 0..4 {
            let grads = var.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.step(&grads.backward().unwrap(), 0.05, None).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("optimizer.safetensors");
        save(&opt, &path).unwrap();
        let raw = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        let mut names: Vec<&String> = raw.keys().collect();
        names.sort();
        assert_eq!(names, ["m.w", "step", "v.w"], "the on-disk layout");
        assert_eq!(raw["step"].to_vec1::<i64>().unwrap(), [4]);

        let (_vm2, _, mut back) = optimiser(3);
        load(&mut back, &path).unwrap();
        assert_eq!(back.step_count(), 4);
        let a: HashMap<String, Tensor> = opt.moments("").into_iter().collect();
        for (name, t) in back.moments("") {
            assert_eq!(
                t.to_vec1::<f32>().unwrap(),
                a[&name].to_vec1::<f32>().unwrap(),
                "{name}"
            );
        }
    }

    #[test]
    fn load_names_the_file_and_the_misfit() {
        let (_vm, _, opt) = optimiser(3);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("optimizer.safetensors");
        save(&opt, &path).unwrap();
        let (_vm4, _, mut other) = optimiser(4);
        let err = load(&mut other, &path).unwrap_err();
        assert!(matches!(err, TrainError::Checkpoint(_)), "{err}");
        let text = err.to_string();
        assert!(text.contains("optimizer.safetensors"), "{text}");
        assert!(text.contains("`m.w` has shape [3]"), "{text}");

        let no_step = dir.path().join("no-step.safetensors");
        let moments: HashMap<String, Tensor> = opt.moments("").into_iter().collect();
        candle_core::safetensors::save(&moments, &no_step).unwrap();
        let err = load(&mut other, &no_step).unwrap_err().to_string();
        assert!(err.contains("no `step` tensor"), "{err}");
    }
}
