//! AdamW with decoupled weight decay whose whole state (moments and step) can be saved and loaded.
//!
//! candle-nn's `AdamW` keeps its moments private, so a run that stops cannot continue exactly; this
//! one stores `m.<name>`, `v.<name>` and `step` in a safetensors file next to the weights.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var, backprop::GradStore};
use candle_nn::VarMap;

use crate::TrainError;

/// Hyper-parameters of AdamW (defaults: the paper's weight decay 0.01, betas 0.9 / 0.999).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// AdamW over every variable of a `VarMap`, in name order (so the update order is reproducible).
pub struct AdamW {
    slots: Vec<Slot>,
    step: u64,
    cfg: AdamWConfig,
}

/// What one optimiser step did: the global gradient norm before clipping and the variables
/// that received no gradient (BatchNorm running statistics, or a bug in the model).
#[derive(Debug, Clone)]
pub struct StepReport {
    pub grad_norm: f64,
    pub without_gradient: Vec<String>,
}

impl AdamW {
    /// Optimiser for every variable currently in `varmap` (build the model first).
    pub fn new(varmap: &VarMap, cfg: AdamWConfig) -> Result<Self, TrainError> {
        let data = varmap.data().lock().expect("VarMap mutex poisoned");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let mut slots = Vec::with_capacity(names.len());
        for name in names {
            let var = data[name].clone();
            if var.dtype() != DType::F32 && var.dtype() != DType::F64 {
                continue;
            }
            let m = var.zeros_like()?;
            let v = var.zeros_like()?;
            slots.push(Slot {
                name: name.clone(),
                var,
                m,
                v,
            });
        }
        Ok(Self {
            slots,
            step: 0,
            cfg,
        })
    }

    /// Optimiser over the given variables of `varmap` (their names come from the map).
    pub fn for_vars(varmap: &VarMap, vars: &[Var], cfg: AdamWConfig) -> Result<Self, TrainError> {
        let ids: std::collections::HashSet<_> = vars.iter().map(|v| v.as_tensor().id()).collect();
        let mut opt = Self::new(varmap, cfg)?;
        opt.slots.retain(|s| ids.contains(&s.var.as_tensor().id()));
        if opt.slots.len() != ids.len() {
            return Err(TrainError::Config(format!(
                "{} variables to optimise, {} of them found in the VarMap",
                ids.len(),
                opt.slots.len()
            )));
        }
        Ok(opt)
    }

    /// Counts a step whose update was skipped (non-finite loss), so the step stays aligned with
    /// the training step.
    pub fn skip_step(&mut self) {
        self.step += 1;
    }

    /// Number of update steps taken so far (bias correction uses it).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn config(&self) -> AdamWConfig {
        self.cfg
    }

    /// Global L2 norm of the gradients of the optimised variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64, TrainError> {
        let mut sq = 0f64;
        for slot in &self.slots {
            if let Some(g) = grads.get(slot.var.as_tensor()) {
                sq += g
                    .to_dtype(DType::F64)?
                    .sqr()?
                    .sum_all()?
                    .to_scalar::<f64>()?;
            }
        }
        Ok(sq.sqrt())
    }

    /// One AdamW update at learning rate `lr`. Gradients are scaled so their global norm is at
    /// most `clip_norm` when it is given. Variables without a gradient are left untouched.
    pub fn step(
        &mut self,
        grads: &GradStore,
        lr: f64,
        clip_norm: Option<f64>,
    ) -> Result<StepReport, TrainError> {
        let grad_norm = self.grad_norm(grads)?;
        if !grad_norm.is_finite() {
            return Err(TrainError::NonFinite(format!(
                "gradient norm is {grad_norm} at step {}",
                self.step
            )));
        }
        let scale = match clip_norm {
            Some(c) if grad_norm > c && c > 0.0 => c / grad_norm,
            _ => 1.0,
        };
        self.step += 1;
        let t = self.step as i32;
        let AdamWConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.cfg;
        let bias1 = 1.0 - beta1.powi(t);
        let bias2 = 1.0 - beta2.powi(t);
        let mut without_gradient = Vec::new();
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                without_gradient.push(slot.name.clone());
                continue;
            };
            let g = if scale != 1.0 {
                (g * scale)?
            } else {
                g.clone()
            };
            let m = ((&slot.m * beta1)? + (&g * (1.0 - beta1))?)?;
            let v = ((&slot.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&m / bias1)?;
            let v_hat = (&v / bias2)?;
            let update = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let theta = slot.var.as_tensor();
            let next = ((theta * (1.0 - lr * weight_decay))? - (update * lr)?)?;
            slot.var.set(&next)?;
            slot.m = m;
            slot.v = v;
        }
        Ok(StepReport {
            grad_norm,
            without_gradient,
        })
    }

    /// Writes moments and step to a safetensors file.
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for slot in &self.slots {
            map.insert(format!("m.{}", slot.name), slot.m.clone());
            map.insert(format!("v.{}", slot.name), slot.v.clone());
        }
        map.insert(
            "step".to_string(),
            Tensor::new(&[self.step as i64], &Device::Cpu)?,
        );
        candle_core::safetensors::save(&map, path)
            .map_err(|e| TrainError::Checkpoint(format!("writing {}: {e}", path.display())))?;
        Ok(())
    }

    /// Restores moments and step saved by [`AdamW::save`]; every variable must have both moments
    /// with its own shape.
    pub fn load(&mut self, path: &Path) -> Result<(), TrainError> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| TrainError::Checkpoint(format!("reading {}: {e}", path.display())))?;
        let step = map
            .get("step")
            .ok_or_else(|| TrainError::Checkpoint(format!("{}: no `step` tensor", path.display())))?
            .to_vec1::<i64>()?;
        for slot in &mut self.slots {
            for (prefix, target) in [("m", &mut slot.m), ("v", &mut slot.v)] {
                let key = format!("{prefix}.{}", slot.name);
                let t = map.get(&key).ok_or_else(|| {
                    TrainError::Checkpoint(format!("{}: missing `{key}`", path.display()))
                })?;
                if t.dims() != slot.var.dims() {
                    return Err(TrainError::Checkpoint(format!(
                        "{}: `{key}` has shape {:?}, the variable has {:?}",
                        path.display(),
                        t.dims(),
                        slot.var.dims()
                    )));
                }
                *target = t.to_dtype(slot.var.dtype())?;
            }
        }
        self.step = step.first().copied().unwrap_or(0).max(0) as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Init;

    fn quadratic_setup() -> (VarMap, Var) {
        let varmap = VarMap::new();
        let w = varmap
            .get((3,), "w", Init::Const(1.0), DType::F32, &Device::Cpu)
            .unwrap();
        let var = varmap.data().lock().unwrap()["w"].clone();
        assert_eq!(w.dims(), &[3]);
        (varmap, var)
    }

    fn loss_and_step(opt: &mut AdamW, var: &Var, lr: f64) -> f32 {
        let target = Tensor::new(&[0.5f32, -1.0, 2.0], &Device::Cpu).unwrap();
        let loss = (var.as_tensor() - &target)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        opt.step(&grads, lr, None).unwrap();
        loss.to_scalar::<f32>().unwrap()
    }

    #[test]
    fn first_step_matches_hand_computation() {
        let (varmap, var) = quadratic_setup();
        let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        loss_and_step(&mut opt, &var, 0.1);
        // Step 1: m_hat = g, v_hat = g^2, so the Adam part is lr * sign(g) (up to eps);
        // w = 1 * (1 - 0.1 * 0.01) - 0.1 * sign(2 * (1 - target)).
        let got = var.as_tensor().to_vec1::<f32>().unwrap();
        let expect = [0.999 - 0.1, 0.999 - 0.1, 0.999 + 0.1];
        for (g, e) in got.iter().zip(expect) {
            assert!((g - e).abs() < 1e-6, "{got:?} vs {expect:?}");
        }
    }

    #[test]
    fn loss_falls_and_state_round_trips() {
        let (varmap, var) = quadratic_setup();
        let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        let first = loss_and_step(&mut opt, &var, 0.05);
        for _ in 0..5 {
            loss_and_step(&mut opt, &var, 0.05);
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opt.safetensors");
        opt.save(&path).unwrap();
        let saved_w = var.as_tensor().to_vec1::<f32>().unwrap();

        // Continue straight.
        for _ in 0..5 {
            loss_and_step(&mut opt, &var, 0.05);
        }
        let straight = var.as_tensor().to_vec1::<f32>().unwrap();
        let last = loss_and_step(&mut opt, &var, 0.05);
        assert!(last < first * 0.5, "loss {first} -> {last}");

        // Fresh optimiser, restored state, same weights: identical continuation.
        let (varmap2, var2) = quadratic_setup();
        var2.set(&Tensor::new(saved_w.as_slice(), &Device::Cpu).unwrap())
            .unwrap();
        let mut opt2 = AdamW::new(&varmap2, AdamWConfig::default()).unwrap();
        opt2.load(&path).unwrap();
        assert_eq!(opt2.step_count(), 6);
        for _ in 0..5 {
            loss_and_step(&mut opt2, &var2, 0.05);
        }
        assert_eq!(var2.as_tensor().to_vec1::<f32>().unwrap(), straight);
    }

    #[test]
    fn load_rejects_wrong_shape() {
        let (varmap, _) = quadratic_setup();
        let opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opt.safetensors");
        opt.save(&path).unwrap();
        let other = VarMap::new();
        other
            .get((4,), "w", Init::Const(0.0), DType::F32, &Device::Cpu)
            .unwrap();
        let mut opt_other = AdamW::new(&other, AdamWConfig::default()).unwrap();
        let err = opt_other.load(&path).unwrap_err().to_string();
        assert!(err.contains("shape"), "{err}");
    }
}
