//! AdamW (decoupled weight decay, bias correction, global-norm clipping) whose whole state can
//! be checkpointed, shared by the scene-flow trainer (rcp-train) and the pose trainer (rcp-pose).
//!
//! candle-nn's `AdamW` keeps its moments private, so a run that stops could not continue
//! exactly. Here the moments are handed out as named tensors ([`AdamW::moments`]) under a
//! prefix the caller picks, and [`AdamW::load_moments`] puts them back with the step; each
//! caller keeps its own file layout around them.

use std::collections::{HashMap, HashSet};

use candle_core::{Tensor, Var, backprop::GradStore};
use candle_nn::VarMap;

/// Hyper-parameters of AdamW (defaults: the paper's weight decay 0.01, betas 0.9 / 0.999).
/// Serialised by rcp-train into its `state.json`: the field names are part of that format.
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

/// Why the optimiser could not be built, step or restore its state.
#[derive(Debug, thiserror::Error)]
pub enum OptimError {
    /// The update is skipped: a non-finite norm would poison every weight.
    #[error("gradient norm is {norm} at step {step}")]
    NonFinite { norm: f64, step: u64 },
    /// The variables to optimise are not what the optimiser can work with.
    #[error("cannot optimise these variables: {0}")]
    Variables(String),
    /// A saved moment is absent.
    #[error("optimiser state lacks `{0}`")]
    MissingMoment(String),
    /// A saved moment does not have its variable's shape.
    #[error("optimiser state `{name}` has shape {found:?}, the variable has {expected:?}")]
    MomentShape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// What one optimiser step did: the global gradient norm before clipping and the variables
/// that received no gradient (a path the loss does not reach, or a bug in the model).
#[derive(Debug, Clone)]
pub struct StepReport {
    pub grad_norm: f64,
    pub without_gradient: Vec<String>,
}

struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// AdamW over named variables in name order (so the update order and the float sum of the
/// gradient norm are reproducible).
pub struct AdamW {
    slots: Vec<Slot>,
    step: u64,
    cfg: AdamWConfig,
}

impl AdamW {
    /// Over every trainable variable of `varmap` (the batch norms' running estimates
    /// excluded, see [`crate::trainable_vars`]); build the model first.
    pub fn new(varmap: &VarMap, cfg: AdamWConfig) -> Result<Self, OptimError> {
        Self::for_vars(varmap, &crate::trainable_vars(varmap), cfg)
    }

    /// Over the given variables of `varmap`, which must all be floating-point variables of
    /// that map (their names, for the checkpoint, come from it).
    pub fn for_vars(varmap: &VarMap, vars: &[Var], cfg: AdamWConfig) -> Result<Self, OptimError> {
        let ids: HashSet<_> = vars.iter().map(|v| v.as_tensor().id()).collect();
        let data = varmap.data().lock().expect("VarMap mutex poisoned");
        let mut named: Vec<(&String, &Var)> = data
            .iter()
            .filter(|(_, var)| ids.contains(&var.as_tensor().id()))
            .collect();
        if named.len() != ids.len() {
            return Err(OptimError::Variables(format!(
                "{} variables to optimise, {} of them found in the VarMap",
                ids.len(),
                named.len()
            )));
        }
        named.sort_by(|a, b| a.0.cmp(b.0));
        let mut slots = Vec::with_capacity(named.len());
        for (name, var) in named {
            if !var.dtype().is_float() {
                return Err(OptimError::Variables(format!(
                    "`{name}` has dtype {:?}, only floating-point variables can be optimised",
                    var.dtype()
                )));
            }
            slots.push(Slot {
                name: name.clone(),
                m: var.zeros_like()?,
                v: var.zeros_like()?,
                var: var.clone(),
            });
        }
        Ok(Self {
            slots,
            step: 0,
            cfg,
        })
    }

    /// Counts a step whose update was skipped (non-finite loss or gradient), so the step stays
    /// aligned with the training step.
    pub fn skip_step(&mut self) {
        self.step += 1;
    }

    /// Number of steps taken or skipped so far (bias correction uses it).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn config(&self) -> AdamWConfig {
        self.cfg
    }

    /// Global L2 norm of the gradients of the optimised variables (summed in f64).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64, OptimError> {
        let mut sq = 0f64;
        for slot in &self.slots {
            if let Some(g) = grads.get(slot.var.as_tensor()) {
                sq += g
                    .to_dtype(candle_core::DType::F64)?
                    .sqr()?
                    .sum_all()?
                    .to_scalar::<f64>()?;
            }
        }
        Ok(sq.sqrt())
    }

    /// Names of the optimised variables that get no gradient from `grads`.
    pub fn without_gradient(&self, grads: &GradStore) -> Vec<String> {
        self.slots
            .iter()
            .filter(|s| grads.get(s.var.as_tensor()).is_none())
            .map(|s| s.name.clone())
            .collect()
    }

    /// One AdamW update at learning rate `lr`. With `clip_norm` (> 0) the gradients are scaled
    /// so that their global norm is at most that value. Variables without a gradient are left
    /// untouched. A non-finite gradient norm changes nothing (not even the step) and is an error.
    pub fn step(
        &mut self,
        grads: &GradStore,
        lr: f64,
        clip_norm: Option<f64>,
    ) -> Result<StepReport, OptimError> {
        let grad_norm = self.grad_norm(grads)?;
        if !grad_norm.is_finite() {
            return Err(OptimError::NonFinite {
                norm: grad_norm,
                step: self.step,
            });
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

    /// The moments as `<prefix>m.<variable>` and `<prefix>v.<variable>`, in name order.
    pub fn moments(&self, prefix: &str) -> Vec<(String, Tensor)> {
        self.slots
            .iter()
            .flat_map(|s| {
                [
                    (format!("{prefix}m.{}", s.name), s.m.clone()),
                    (format!("{prefix}v.{}", s.name), s.v.clone()),
                ]
            })
            .collect()
    }

    /// Restores the moments written by [`AdamW::moments`] with the same `prefix` (any dtype,
    /// converted to the variable's) and the step. Every variable needs both moments with its
    /// own shape; on an error nothing is changed. Other tensors in `state` are ignored.
    pub fn load_moments(
        &mut self,
        state: &HashMap<String, Tensor>,
        prefix: &str,
        step: u64,
    ) -> Result<(), OptimError> {
        let mut restored = Vec::with_capacity(self.slots.len());
        for slot in &self.slots {
            let mut pair = Vec::with_capacity(2);
            for kind in ["m", "v"] {
                let name = format!("{prefix}{kind}.{}", slot.name);
                let t = state
                    .get(&name)
                    .ok_or_else(|| OptimError::MissingMoment(name.clone()))?;
                if t.dims() != slot.var.dims() {
                    return Err(OptimError::MomentShape {
                        name,
                        expected: slot.var.dims().to_vec(),
                        found: t.dims().to_vec(),
                    });
                }
                pair.push(t.to_dtype(slot.var.dtype())?);
            }
            restored.push(pair);
        }
        for (slot, pair) in self.slots.iter_mut().zip(restored) {
            let [m, v]: [Tensor; 2] = pair.try_into().expect("two moments per variable");
            slot.m = m;
            slot.v = v;
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::Init;

    const TARGET: [f32; 3] = [0.5, -1.0, 2.0];

    /// One variable `w` = [1, 1, 1] and a second, `unused`, that the loss does not touch.
    fn setup() -> (VarMap, Var) {
        let varmap = VarMap::new();
        varmap
            .get((3,), "w", Init::Const(1.0), DType::F32, &Device::Cpu)
            .unwrap();
        varmap
            .get((2,), "unused", Init::Const(3.0), DType::F32, &Device::Cpu)
            .unwrap();
        let var = varmap.data().lock().unwrap()["w"].clone();
        (varmap, var)
    }

    /// Gradients of sum((w - TARGET)^2), i.e. 2 (w - TARGET).
    fn grads_of(var: &Var) -> GradStore {
        let target = Tensor::new(&TARGET, &Device::Cpu).unwrap();
        let loss = (var.as_tensor() - &target)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        loss.backward().unwrap()
    }

    fn values(var: &Var) -> Vec<f32> {
        var.as_tensor().to_vec1::<f32>().unwrap()
    }

    fn close(got: &[f32], expect: &[f64], tol: f64) {
        for (g, e) in got.iter().zip(expect) {
            assert!((*g as f64 - e).abs() < tol, "{got:?} vs {expect:?}");
        }
    }

    #[test]
    fn two_steps_match_hand_computation() {
        let (varmap, var) = setup();
        let cfg = AdamWConfig::default();
        let mut opt = AdamW::new(&varmap, cfg).unwrap();
        let (lr, wd, b1, b2, eps) = (0.1, cfg.weight_decay, cfg.beta1, cfg.beta2, cfg.eps);

        // Step 1 at w = 1: g = 2 (1 - target) = [1, 4, -2], |g| = sqrt(21).
        let report = opt.step(&grads_of(&var), lr, None).unwrap();
        assert!((report.grad_norm - 21f64.sqrt()).abs() < 1e-12);
        assert_eq!(report.without_gradient, vec!["unused".to_string()]);
        let g1 = [1.0, 4.0, -2.0];
        let mut w = [0.0; 3];
        let mut m = [0.0; 3];
        let mut v = [0.0; 3];
        for i in 0..3 {
            m[i] = (1.0 - b1) * g1[i];
            v[i] = (1.0 - b2) * g1[i] * g1[i];
            let update = (m[i] / (1.0 - b1)) / ((v[i] / (1.0 - b2)).sqrt() + eps);
            w[i] = 1.0 * (1.0 - lr * wd) - lr * update;
        }
        close(&values(&var), &w, 1e-6);

        // Step 2 from there, with the second-step bias corrections.
        opt.step(&grads_of(&var), lr, None).unwrap();
        for i in 0..3 {
            let g = 2.0 * (w[i] - TARGET[i] as f64);
            m[i] = b1 * m[i] + (1.0 - b1) * g;
            v[i] = b2 * v[i] + (1.0 - b2) * g * g;
            let update = (m[i] / (1.0 - b1 * b1)) / ((v[i] / (1.0 - b2 * b2)).sqrt() + eps);
            w[i] = w[i] * (1.0 - lr * wd) - lr * update;
        }
        close(&values(&var), &w, 1e-5);
        assert_eq!(opt.step_count(), 2);
        // No gradient: neither moved nor decayed.
        let unused = varmap.data().lock().unwrap()["unused"].clone();
        assert_eq!(values(&unused), vec![3.0, 3.0]);
    }

    #[test]
    fn clipping_scales_the_gradient_to_the_limit() {
        // With a clipped gradient g' = g * c / |g| the first moment is 0.1 g'; the second
        // step's update depends on the ratio of the two steps' gradients, so compare the
        // moments (the first update is sign(g) whatever the scale).
        let (varmap, var) = setup();
        let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        let grads = grads_of(&var);
        let norm = opt.grad_norm(&grads).unwrap();
        let clip = 0.5;
        let report = opt.step(&grads, 0.01, Some(clip)).unwrap();
        assert_eq!(
            report.grad_norm, norm,
            "the report gives the norm before clipping"
        );
        let m: HashMap<String, Tensor> = opt.moments("").into_iter().collect();
        let m_w = m["m.w"].to_vec1::<f32>().unwrap();
        let expect: Vec<f64> = [1.0, 4.0, -2.0]
            .iter()
            .map(|g| 0.1 * g * clip / norm)
            .collect();
        close(&m_w, &expect, 1e-7);

        // A limit above the norm, or a non-positive one, leaves the gradient as it is.
        for clip in [Some(norm * 2.0), Some(0.0), Some(-1.0), None] {
            let (varmap, var) = setup();
            let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
            opt.step(&grads_of(&var), 0.01, clip).unwrap();
            let m: HashMap<String, Tensor> = opt.moments("").into_iter().collect();
            close(&m["m.w"].to_vec1::<f32>().unwrap(), &[0.1, 0.4, -0.2], 1e-7);
        }
    }

    #[test]
    fn non_finite_gradient_changes_nothing() {
        let (varmap, var) = setup();
        let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        var.set(&Tensor::new(&[f32::NAN, 1.0, 1.0], &Device::Cpu).unwrap())
            .unwrap();
        let err = opt.step(&grads_of(&var), 0.1, Some(1.0)).unwrap_err();
        assert!(
            matches!(err, OptimError::NonFinite { step: 0, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("gradient norm is NaN"), "{err}");
        assert_eq!(opt.step_count(), 0);
    }

    #[test]
    fn skip_step_advances_the_bias_correction() {
        // After a skip the first real update is step 2: its bias correction differs from a
        // fresh optimiser's first step, so the weights differ.
        let (varmap_a, var_a) = setup();
        let (varmap_b, var_b) = setup();
        let mut fresh = AdamW::new(&varmap_a, AdamWConfig::default()).unwrap();
        let mut skipped = AdamW::new(&varmap_b, AdamWConfig::default()).unwrap();
        skipped.skip_step();
        assert_eq!(skipped.step_count(), 1);
        fresh.step(&grads_of(&var_a), 0.1, None).unwrap();
        skipped.step(&grads_of(&var_b), 0.1, None).unwrap();
        assert_eq!(skipped.step_count(), 2);
        // Step 2 with zero moments: m_hat = 0.1 g / 0.19, v_hat = 0.001 g^2 / 0.001999.
        let b = [1.0f64, 4.0, -2.0];
        let expect: Vec<f64> = b
            .iter()
            .map(|g| {
                let m_hat = 0.1 * g / (1.0 - 0.81);
                let v_hat = 0.001 * g * g / (1.0 - 0.999f64.powi(2));
                0.999 - 0.1 * m_hat / (v_hat.sqrt() + 1e-8)
            })
            .collect();
        close(&values(&var_b), &expect, 1e-6);
        assert_ne!(values(&var_a), values(&var_b));
    }

    #[test]
    fn moments_round_trip_continues_identically() {
        let (varmap, var) = setup();
        let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        for _ in 0..3 {
            opt.step(&grads_of(&var), 0.05, None).unwrap();
        }
        let state: HashMap<String, Tensor> = opt.moments("adam.").into_iter().collect();
        let mut keys: Vec<&String> = state.keys().collect();
        keys.sort();
        assert_eq!(
            keys,
            ["adam.m.unused", "adam.m.w", "adam.v.unused", "adam.v.w"]
        );
        let saved_w = values(&var);
        for _ in 0..3 {
            opt.step(&grads_of(&var), 0.05, None).unwrap();
        }
        let straight = values(&var);

        let (varmap2, var2) = setup();
        var2.set(&Tensor::new(saved_w.as_slice(), &Device::Cpu).unwrap())
            .unwrap();
        let mut opt2 = AdamW::new(&varmap2, AdamWConfig::default()).unwrap();
        // Moments stored in another dtype (rcp-pose keeps bf16) are converted back.
        let f64_state: HashMap<String, Tensor> = state
            .iter()
            .map(|(k, t)| (k.clone(), t.to_dtype(DType::F64).unwrap()))
            .collect();
        opt2.load_moments(&f64_state, "adam.", 3).unwrap();
        assert_eq!(opt2.step_count(), 3);
        for _ in 0..3 {
            opt2.step(&grads_of(&var2), 0.05, None).unwrap();
        }
        assert_eq!(values(&var2), straight);
    }

    #[test]
    fn missing_or_misshapen_moment_is_named() {
        let (varmap, _) = setup();
        let mut opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        let full: HashMap<String, Tensor> = opt.moments("").into_iter().collect();

        let mut missing = full.clone();
        missing.remove("v.w");
        let err = opt.load_moments(&missing, "", 5).unwrap_err();
        assert!(
            matches!(&err, OptimError::MissingMoment(n) if n == "v.w"),
            "{err}"
        );
        assert!(err.to_string().contains("`v.w`"), "{err}");

        let err = opt.load_moments(&full, "adam.", 5).unwrap_err();
        assert!(err.to_string().contains("`adam.m.unused`"), "{err}");

        let mut misshapen = full.clone();
        misshapen.insert(
            "m.w".into(),
            Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap(),
        );
        let err = opt.load_moments(&misshapen, "", 5).unwrap_err();
        assert!(
            err.to_string()
                .contains("`m.w` has shape [4], the variable has [3]"),
            "{err}"
        );
        assert_eq!(opt.step_count(), 0, "a failed load changes nothing");
    }

    #[test]
    fn for_vars_optimises_only_the_given_variables() {
        let (varmap, var) = setup();
        let opt =
            AdamW::for_vars(&varmap, std::slice::from_ref(&var), AdamWConfig::default()).unwrap();
        let names: Vec<String> = opt.moments("").into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["m.w", "v.w"]);

        let stranger = Var::zeros(2, DType::F32, &Device::Cpu).unwrap();
        let err = AdamW::for_vars(&varmap, &[var, stranger], AdamWConfig::default())
            .err()
            .expect("a variable outside the map");
        assert!(
            err.to_string()
                .contains("2 variables to optimise, 1 of them"),
            "{err}"
        );
    }

    #[test]
    fn running_estimates_are_not_optimised() {
        let varmap = VarMap::new();
        for name in ["bn.weight", "bn.running_mean", "bn.running_var"] {
            varmap
                .get(2, name, Init::Const(1.0), DType::F32, &Device::Cpu)
                .unwrap();
        }
        let opt = AdamW::new(&varmap, AdamWConfig::default()).unwrap();
        let names: Vec<String> = opt.moments("").into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["m.bn.weight", "v.bn.weight"]);
    }

    #[test]
    fn config_serialises_with_the_state_json_field_names() {
        let json = serde_json::to_value(AdamWConfig::default()).unwrap();
        assert_eq!(
            json,
            serde_json::json!({"beta1": 0.9, "beta2": 0.999, "eps": 1e-8, "weight_decay": 0.01})
        );
    }
}
