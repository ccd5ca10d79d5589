//! AdamW (decoupled weight decay) whose moments and step can be checkpointed: candle-nn's
//! AdamW keeps them private, so a resumed run could not continue exactly.

use candle_core::{DType, Result, Tensor, Var, backprop::GradStore};
use candle_nn::VarMap;
use std::collections::HashMap;

#[derive(Clone, Copy, Debug)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// paper: 0.01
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

pub struct AdamW {
    slots: Vec<Slot>,
    step: u64,
    cfg: AdamWConfig,
}

fn is_running_stat(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}

impl AdamW {
    /// Over every trainable variable of `varmap` (running estimates excluded), in name order.
    pub fn new(varmap: &VarMap, cfg: AdamWConfig) -> Result<Self> {
        let data = varmap.data().lock().expect("VarMap mutex");
        let mut names: Vec<&String> = data.keys().filter(|n| !is_running_stat(n)).collect();
        names.sort();
        let slots = names
            .into_iter()
            .map(|n| {
                let var = data[n].clone();
                Ok(Slot {
                    name: n.clone(),
                    m: var.zeros_like()?,
                    v: var.zeros_like()?,
                    var,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            slots,
            step: 0,
            cfg,
        })
    }

    /// Counts a step whose update was skipped, so the step stays aligned with the data.
    pub fn skip_step(&mut self) {
        self.step += 1;
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// Names of optimised variables that got no gradient from `grads`.
    pub fn without_gradient(&self, grads: &GradStore) -> Vec<String> {
        self.slots
            .iter()
            .filter(|s| grads.get(s.var.as_tensor()).is_none())
            .map(|s| s.name.clone())
            .collect()
    }

    /// Global gradient norm before clipping; the update is skipped (and an error returned) on a
    /// non-finite norm.
    pub fn step(&mut self, grads: &GradStore, lr: f64, clip: Option<f64>) -> Result<f64> {
        let mut sq = 0f64;
        for s in &self.slots {
            if let Some(g) = grads.get(s.var.as_tensor()) {
                sq += g
                    .to_dtype(DType::F64)?
                    .sqr()?
                    .sum_all()?
                    .to_scalar::<f64>()?;
            }
        }
        let norm = sq.sqrt();
        if !norm.is_finite() {
            candle_core::bail!("gradient norm is {norm} at step {}", self.step);
        }
        let scale = match clip {
            Some(c) if norm > c => c / norm,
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
        let c1 = 1.0 - beta1.powi(t);
        let c2 = 1.0 - beta2.powi(t);
        for s in &mut self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            let g = (g * scale)?;
            s.m = ((&s.m * beta1)? + (&g * (1.0 - beta1))?)?;
            s.v = ((&s.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let mhat = (&s.m / c1)?;
            let vhat = (&s.v / c2)?;
            let upd = (mhat / (vhat.sqrt()? + eps)?)?;
            let decayed = (s.var.as_tensor() * (1.0 - lr * weight_decay))?;
            s.var.set(&(decayed - (upd * lr)?)?)?;
        }
        Ok(norm)
    }

    /// Moments as named tensors (`adam.m.<var>`, `adam.v.<var>`) for a checkpoint.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        self.slots
            .iter()
            .flat_map(|s| {
                [
                    (format!("adam.m.{}", s.name), s.m.clone()),
                    (format!("adam.v.{}", s.name), s.v.clone()),
                ]
            })
            .collect()
    }

    /// Restores moments and step; every slot must be present with its variable's shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        for s in &mut self.slots {
            for (key, dst) in [("m", &mut s.m), ("v", &mut s.v)] {
                let name = format!("adam.{key}.{}", s.name);
                let t = state
                    .get(&name)
                    .ok_or_else(|| candle_core::Error::Msg(format!("checkpoint lacks `{name}`")))?;
                if t.dims() != s.var.dims() {
                    candle_core::bail!("checkpoint `{name}` has shape {:?}", t.dims());
                }
                *dst = t.to_dtype(s.var.dtype())?;
            }
        }
        self.step = step;
        Ok(())
    }
}
