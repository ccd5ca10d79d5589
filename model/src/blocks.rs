//! Generic building blocks: point-wise linear layers, batch normalisation over rows and the
//! PointNet++ set_conv. All tensors are channels-last: `[points, channels]`.

use crate::Mode;
use crate::fused::{
    BiasAdd, BnAct, GatherSub, InferenceLayer, InverseIndex, column_stats, set_conv_inference,
};
use crate::ops::{gather_max, group_max};
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{Init, VarBuilder};
use std::sync::Arc;

/// A 1x1 convolution of the released code as a matrix: weight `[out, in]`, optional bias `[out]`.
/// Initialised like PyTorch's default (uniform within ±1/sqrt(in)).
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        let bound = 1.0 / (in_dim as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", init)?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn in_dim(&self) -> usize {
        self.weight.dims()[1]
    }

    pub fn out_dim(&self) -> usize {
        self.weight.dims()[0]
    }

    /// `x [R, in] -> [R, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.matmul(&self.weight.t()?)?;
        match &self.bias {
            Some(b) => y.apply_op2(b, BiasAdd { relu: false }),
            None => Ok(y),
        }
    }

    /// Number of floating-point operations of `forward` on `rows` rows.
    pub fn flops(&self, rows: usize) -> u64 {
        2 * rows as u64 * self.in_dim() as u64 * self.out_dim() as u64
    }
}

/// Batch normalisation over all rows of a `[R, C]` tensor (PyTorch's BatchNorm1d/2d semantics:
/// biased variance to normalise, unbiased variance into the running estimate, momentum 0.1,
/// eps 1e-5). Mode::Train uses the batch statistics and updates the running ones.
#[derive(Clone, Debug)]
pub struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
}

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

impl BatchNorm {
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        let running_mean =
            Var::from_tensor(&vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?)?;
        let running_var =
            Var::from_tensor(&vb.get_with_hints(channels, "running_var", Init::Const(1.0))?)?;
        Ok(Self {
            weight,
            bias,
            running_mean,
            running_var,
        })
    }

    /// The running estimates `(mean, variance)` (what Mode::Eval normalises with), in f64.
    pub fn running_stats(&self) -> Result<(Vec<f64>, Vec<f64>)> {
        let read = |v: &Var| v.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>();
        Ok((read(&self.running_mean)?, read(&self.running_var)?))
    }

    /// Batch norm followed (with `relu`) by a ReLU, as one fused op.
    pub fn forward_act(&self, x: &Tensor, mode: Mode, relu: bool) -> Result<Tensor> {
        let x = x.contiguous()?;
        let (mean, inv, batch_stats) = match mode {
            Mode::Eval => {
                let (rm, rv) = self.running_stats()?;
                (
                    rm,
                    rv.iter().map(|v| 1.0 / (v + BN_EPS).sqrt()).collect(),
                    false,
                )
            }
            Mode::EvalInputStats => {
                let (mean, var) = column_stats(&x)?;
                let inv = var.iter().map(|v| 1.0 / (v + BN_EPS).sqrt()).collect();
                (mean, inv, true)
            }
            Mode::Train => {
                let (mean, var) = column_stats(&x)?;
                let r = x.dim(0)?;
                // Running estimates (outside the graph): unbiased variance, momentum 0.1.
                let unbiased = if r > 1 {
                    r as f64 / (r as f64 - 1.0)
                } else {
                    1.0
                };
                let dt = self.running_mean.dtype();
                let c = mean.len();
                let m_t = Tensor::from_slice(&mean, c, &Device::Cpu)?.to_dtype(dt)?;
                let v_t = Tensor::from_slice(&var, c, &Device::Cpu)?.to_dtype(dt)?;
                let rm = ((self.running_mean.as_tensor() * (1.0 - BN_MOMENTUM))?
                    + (m_t * BN_MOMENTUM)?)?;
                let rv = ((self.running_var.as_tensor() * (1.0 - BN_MOMENTUM))?
                    + (v_t * (BN_MOMENTUM * unbiased))?)?;
                self.running_mean.set(&rm)?;
                self.running_var.set(&rv)?;
                let inv = var.iter().map(|v| 1.0 / (v + BN_EPS).sqrt()).collect();
                (mean, inv, true)
            }
        };
        let op = BnAct {
            mean: Arc::new(mean),
            inv: Arc::new(inv),
            relu,
            batch_stats,
        };
        x.apply_op3(&self.weight, &self.bias, op)
    }

    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        self.forward_act(x, mode, false)
    }
}

/// Neighbour lists of a grouping: `m` centres with `k` neighbours each (flat `[m*k]` indices into
/// the grouped cloud), kept both as a tensor (for `index_select`) and as a shared vector (for the
/// fused ops).
#[derive(Clone, Debug)]
pub struct Group {
    pub idx: Arc<Vec<u32>>,
    pub idx_t: Tensor,
    pub inverse: Arc<InverseIndex>,
    /// points of the grouped cloud
    pub n: usize,
    pub m: usize,
    pub k: usize,
}

impl Group {
    /// `idx`: `[m*k]` indices into a cloud of `n` points.
    pub fn new(idx: Vec<u32>, k: usize, n: usize) -> Result<Self> {
        let m = idx.len().checked_div(k).unwrap_or(0);
        let idx_t = Tensor::from_slice(&idx, idx.len(), &Device::Cpu)?;
        let inverse = Arc::new(InverseIndex::new(&idx, n));
        Ok(Self {
            idx: Arc::new(idx),
            idx_t,
            inverse,
            n,
            m,
            k,
        })
    }

    /// The first `k` neighbours of each centre (lists are sorted nearest first).
    pub fn prefix(&self, k: usize) -> Result<Self> {
        let k = k.min(self.k);
        Self::new(crate::neighbors::prefix(&self.idx, self.k, k), k, self.n)
    }
}

/// The first linear layer of a set_conv split as `W [x_j - c, f_j] = W [x_j, f_j] - W_xyz c`:
/// `(per point [N, C1], per-centre correction [M, C1])`.
fn first_layer(
    weight: &Tensor,
    xyz: &Tensor,
    feats: &Tensor,
    centres: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let per_point = Tensor::cat(&[xyz, feats], 1)?.matmul(&weight.t()?)?;
    let correction = centres.matmul(&weight.narrow(1, 0, 3)?.t()?)?;
    Ok((per_point, correction))
}

/// PointNet++ set abstraction with kNN grouping (the paper's set_conv): for every centre c and
/// each of its k neighbours j, a shared MLP on `[x_j - c, f_j]` (1x1 conv without bias,
/// BatchNorm, ReLU), then the maximum over the neighbours. Without activation (`act = false`:
/// the GRU gates) the MLP is a single linear layer with neither norm nor ReLU.
///
/// The first linear layer is applied per point before grouping:
/// `W [x_j - c, f_j] = W [x_j, f_j] - W_xyz c`, so it costs N rows instead of M*k; the per-centre
/// correction `W_xyz c` is subtracted from the gathered rows (exact, same outputs).
#[derive(Clone, Debug)]
pub struct SetConv {
    convs: Vec<Linear>,
    bns: Vec<BatchNorm>,
    act: bool,
}

impl SetConv {
    /// `in_features`: channels of the grouped features (the 3 relative coordinates come on top).
    pub fn new(vb: VarBuilder, in_features: usize, mlp: &[usize], act: bool) -> Result<Self> {
        assert!(!mlp.is_empty());
        assert!(
            act || mlp.len() == 1,
            "a set_conv without activation has one layer"
        );
        let mut convs = Vec::new();
        let mut bns = Vec::new();
        let mut last = in_features + 3;
        for (i, &out) in mlp.iter().enumerate() {
            convs.push(Linear::new(vb.pp("mlp_convs").pp(i), last, out, false)?);
            if act {
                bns.push(BatchNorm::new(vb.pp("mlp_bns").pp(i), out)?);
            }
            last = out;
        }
        Ok(Self { convs, bns, act })
    }

    pub fn out_dim(&self) -> usize {
        self.convs.last().map(|c| c.out_dim()).unwrap_or(0)
    }

    /// `xyz [N, 3]` and `feats [N, C]` of the grouped cloud, `centres [M, 3]`, neighbour lists
    /// into the grouped cloud. Returns `[M, out]`.
    pub fn forward(
        &self,
        xyz: &Tensor,
        feats: &Tensor,
        centres: &Tensor,
        group: &Group,
        mode: Mode,
    ) -> Result<Tensor> {
        match mode {
            Mode::Eval | Mode::EvalInputStats if self.act => {
                self.forward_inference(xyz, feats, centres, group, mode)
            }
            // Without activation there is no batch norm: the generic path is already
            // gather + max fused and the same in every mode.
            _ => self.forward_generic(xyz, feats, centres, group, mode),
        }
    }

    /// The differentiable path (used for training; in Mode::Eval and Mode::EvalInputStats the
    /// reference of the inference paths).
    pub fn forward_generic(
        &self,
        xyz: &Tensor,
        feats: &Tensor,
        centres: &Tensor,
        group: &Group,
        mode: Mode,
    ) -> Result<Tensor> {
        let first = &self.convs[0];
        let (per_point, correction) = first_layer(first.weight(), xyz, feats, centres)?;
        let (m, k) = (group.m, group.k);
        if !self.act {
            // max_j (P_j - corr) = max_j P_j - corr: gather and max fused, no K copies.
            return gather_max(&per_point, &group.idx, k)?.sub(&correction);
        }
        let c1 = first.out_dim();
        let op = GatherSub {
            idx: group.idx.clone(),
            inverse: group.inverse.clone(),
            k,
        };
        let grouped = per_point
            .contiguous()?
            .apply_op2(&correction.contiguous()?, op)?;
        debug_assert_eq!(grouped.dims(), &[m * k, c1]);
        let mut x = self.bns[0].forward_act(&grouped, mode, true)?;
        for (conv, bn) in self.convs.iter().zip(&self.bns).skip(1) {
            x = bn.forward_act(&conv.forward(&x)?, mode, true)?;
        }
        group_max(&x, k)
    }

    /// Inference paths of Mode::Eval and Mode::EvalInputStats (no gradient), see
    /// [`set_conv_inference`]: chunks of centres whose grouped rows stay in cache, one matmul per
    /// chunk and layer, batch norm + ReLU fused into the gather and into the next layer's input,
    /// the maximum over the neighbours taken before the last normalisation (from the maximum
    /// or the minimum, by the sign of the scale). The batch statistics of EvalInputStats need a
    /// whole layer before it can be normalised: the first layer is gathered twice (statistics,
    /// then the normalised rows), middle layers are written once, the last layer's statistics
    /// are taken with its extremes. The first layer is applied per point as in
    /// [`Self::forward_generic`], with the same floats.
    fn forward_inference(
        &self,
        xyz: &Tensor,
        feats: &Tensor,
        centres: &Tensor,
        group: &Group,
        mode: Mode,
    ) -> Result<Tensor> {
        let (per_point, correction) = first_layer(
            &self.convs[0].weight().detach(),
            &xyz.detach(),
            &feats.detach(),
            &centres.detach(),
        )?;
        let detached: Vec<(Tensor, Tensor, Tensor)> = self
            .convs
            .iter()
            .zip(&self.bns)
            .map(|(conv, bn)| (conv.weight().detach(), bn.weight.detach(), bn.bias.detach()))
            .collect();
        let layers = detached
            .iter()
            .zip(&self.bns)
            .map(|((weight, gamma, beta), bn)| {
                Ok(InferenceLayer {
                    weight,
                    gamma,
                    beta,
                    running: match mode {
                        Mode::Eval => Some(bn.running_stats()?),
                        _ => None,
                    },
                })
            })
            .collect::<Result<Vec<_>>>()?;
        set_conv_inference(
            &per_point,
            &correction,
            &group.idx,
            group.k,
            &layers,
            BN_EPS,
        )
    }

    /// Floating-point operations of the linear layers of one forward (n points, m centres, k).
    pub fn flops(&self, n: usize, m: usize, k: usize) -> u64 {
        let mut f = self.convs[0].flops(n) + 2 * m as u64 * 3 * self.convs[0].out_dim() as u64;
        for c in &self.convs[1..] {
            f += c.flops(m * k);
        }
        f
    }
}

/// Two point-wise linear layers with a ReLU between them (positional encoding, query/key net,
/// curvature encoder of the point-wise optimisation; the flow head's FC). Names `0` and `2`
/// follow the released `nn.Sequential`.
#[derive(Clone, Debug)]
pub struct Mlp2 {
    l0: Linear,
    l2: Linear,
}

impl Mlp2 {
    pub fn new(vb: VarBuilder, dims: [usize; 3]) -> Result<Self> {
        Ok(Self {
            l0: Linear::new(vb.pp("0"), dims[0], dims[1], true)?,
            l2: Linear::new(vb.pp("2"), dims[1], dims[2], true)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l2.forward(&self.l0.forward(x)?.relu()?)
    }

    pub fn flops(&self, rows: usize) -> u64 {
        self.l0.flops(rows) + self.l2.flops(rows)
    }
}

/// Makes a `[N, 3]` tensor of `dtype` from points.
pub fn points_tensor(points: &[[f32; 3]], dtype: DType) -> Result<Tensor> {
    let flat: Vec<f32> = points.iter().flat_map(|p| p.iter().copied()).collect();
    Tensor::from_vec(flat, (points.len(), 3), &candle_core::Device::Cpu)?.to_dtype(dtype)
}

/// Reads a `[N, 3]` tensor back into points (f32).
pub fn tensor_points(t: &Tensor) -> Result<Vec<[f32; 3]>> {
    let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// Copies an `[n, 3]` f32 tensor into `out` (`n == out.len()`, e.g. a response buffer in shared
/// memory) straight from its storage, without an intermediate Vec.
pub fn write_points(t: &Tensor, out: &mut [[f32; 3]]) -> Result<()> {
    if t.dims() != [out.len(), 3] {
        candle_core::bail!(
            "flow has shape {:?}, the output buffer holds {} points",
            t.dims(),
            out.len()
        );
    }
    crate::fused::with_data::<f32, _>(t, |d| {
        for (o, v) in out.iter_mut().zip(d.chunks_exact(3)) {
            *o = [v[0], v[1], v[2]];
        }
    })
}

/// 3-NN interpolation as a graph op: `values [S, C]`, weights `[Q*3]` -> `[Q, C]`.
#[derive(Clone, Debug)]
pub struct Interp {
    idx_t: Tensor,
    w: Tensor,
    q: usize,
}

impl Interp {
    pub fn new(known: &[[f32; 3]], queries: &[[f32; 3]], dtype: DType) -> Result<Self> {
        let (idx, w) = crate::neighbors::three_nn_weights(known, queries);
        let n = idx.len();
        let idx_t = Tensor::from_vec(idx, n, &candle_core::Device::Cpu)?;
        let w = Tensor::from_vec(w, (queries.len(), 3, 1), &candle_core::Device::Cpu)?
            .to_dtype(dtype)?;
        Ok(Self {
            idx_t,
            w,
            q: queries.len(),
        })
    }

    pub fn forward(&self, values: &Tensor) -> Result<Tensor> {
        let c = values.dim(1)?;
        values
            .index_select(&self.idx_t, 0)?
            .reshape((self.q, 3, c))?
            .broadcast_mul(&self.w)?
            .sum(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A set_conv with random weights and non-trivial batch-norm parameters and running
    /// statistics: weights of both signs (negative scales) and one exact zero per batch norm.
    fn random_set_conv(
        dtype: DType,
        in_features: usize,
        mlp: &[usize],
        act: bool,
        r: &mut ChaCha8Rng,
    ) -> Result<SetConv> {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, dtype, &Device::Cpu);
        let conv = SetConv::new(vb.pp("sc"), in_features, mlp, act)?;
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let var = &data[name];
            let n = var.elem_count();
            let mut vals: Vec<f64> = (0..n)
                .map(|_| {
                    if name.ends_with("running_var") {
                        r.random_range(0.2..2.0)
                    } else {
                        r.random_range(-1.0..1.0)
                    }
                })
                .collect();
            if name.contains("mlp_bns") && name.ends_with(".weight") {
                vals[n / 2] = 0.0;
            }
            var.set(&Tensor::from_vec(vals, var.shape(), &Device::Cpu)?.to_dtype(dtype)?)?;
        }
        Ok(conv)
    }

    /// A cloud of `n` points around `offset` with `c` random features, every `stride`-th point
    /// as a centre, and its `k` nearest neighbours.
    struct Case {
        xyz: Tensor,
        feats: Tensor,
        centres: Tensor,
        group: Group,
    }

    fn random_case(
        dtype: DType,
        n: usize,
        c: usize,
        stride: usize,
        k: usize,
        offset: f32,
        r: &mut ChaCha8Rng,
    ) -> Result<Case> {
        let pts: Vec<[f32; 3]> = (0..n)
            .map(|_| {
                [
                    offset + r.random_range(-1.0..1.0),
                    r.random_range(-1.0..1.0),
                    offset + r.random_range(-1.0..1.0),
                ]
            })
            .collect();
        let centres: Vec<[f32; 3]> = pts.iter().step_by(stride).copied().collect();
        let (idx, _) = crate::neighbors::knn(&pts, &centres, k);
        let feats: Vec<f32> = (0..n * c).map(|_| r.random_range(-1f32..1.0)).collect();
        Ok(Case {
            xyz: points_tensor(&pts, dtype)?,
            feats: Tensor::from_vec(feats, (n, c), &Device::Cpu)?.to_dtype(dtype)?,
            centres: points_tensor(&centres, dtype)?,
            group: Group::new(idx, k, n)?,
        })
    }

    /// Largest absolute difference and largest magnitude of the reference.
    fn diff_and_scale(a: &Tensor, reference: &Tensor) -> Result<(f64, f64)> {
        let max = |t: Tensor| -> Result<f64> {
            t.abs()?
                .flatten_all()?
                .max(0)?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()
        };
        Ok((max((a - reference)?)?, max(reference.clone())?))
    }

    #[test]
    fn set_conv_inference_path_equals_the_differentiable_one() -> Result<()> {
        let mut r = ChaCha8Rng::seed_from_u64(1);
        let conv = random_set_conv(DType::F32, 5, &[16, 24, 8], true, &mut r)?;
        let c = random_case(DType::F32, 300, 5, 3, 12, 0.0, &mut r)?;
        let fast = conv.forward(&c.xyz, &c.feats, &c.centres, &c.group, Mode::Eval)?;
        let reference = conv.forward_generic(&c.xyz, &c.feats, &c.centres, &c.group, Mode::Eval)?;
        let (d, _) = diff_and_scale(&fast, &reference)?;
        assert!(d < 1e-5, "inference path differs by {d}");
        Ok(())
    }

    /// (grouped features, MLP widths, with activation, points, centre stride, k, offset of the
    /// cloud): the shapes of the network's set_convs in small, and the edge cases.
    type InferenceCase = (usize, &'static [usize], bool, usize, usize, usize, f32);

    const INFERENCE_CASES: &[InferenceCase] = &[
        (5, &[16, 24, 8], true, 300, 3, 12, 0.0),
        // feature extraction's first level: the features are the coordinates, far from 0
        (3, &[32, 32, 32], true, 512, 2, 32, 25.0),
        (64, &[128, 128, 128], true, 256, 4, 32, 0.0),
        // flow head: two layers, a graph convolution (every point a centre)
        (128, &[128, 128], true, 200, 1, 32, 0.0),
        (32, &[16, 16, 16], true, 150, 1, 8, 3.0),
        (7, &[20], true, 120, 2, 5, 0.0),
        (4, &[9, 6], true, 64, 1, 1, 0.0),
        // a single centre
        (6, &[10, 12, 5], true, 40, 40, 40, 0.0),
        // GRU gates and the hidden state's last set_conv: no batch norm, no activation
        (339, &[128], false, 100, 1, 4, 0.0),
        (128, &[128], false, 90, 1, 8, 0.0),
    ];

    /// Both inference paths against the generic (differentiable) one: Mode::Eval with the
    /// running estimates, Mode::EvalInputStats with the batch statistics (also the
    /// normalisation of Mode::Train, run last since it updates the running estimates).
    fn check_inference_paths(dtype: DType, tolerance: f64) -> Result<()> {
        let mut r = ChaCha8Rng::seed_from_u64(7);
        for &(cin, mlp, act, n, stride, k, offset) in INFERENCE_CASES {
            let conv = random_set_conv(dtype, cin, mlp, act, &mut r)?;
            let c = random_case(dtype, n, cin, stride, k, offset, &mut r)?;
            let forward = |mode| conv.forward(&c.xyz, &c.feats, &c.centres, &c.group, mode);
            let generic = |mode| conv.forward_generic(&c.xyz, &c.feats, &c.centres, &c.group, mode);
            let checks = [
                (Mode::Eval, Mode::Eval),
                (Mode::EvalInputStats, Mode::EvalInputStats),
                (Mode::EvalInputStats, Mode::Train),
            ];
            for (mode, reference_mode) in checks {
                let fast = forward(mode)?;
                // (without activation the generic path runs, on the graph of these variables)
                assert!(
                    !act || !fast.track_op(),
                    "the inference path builds a graph"
                );
                assert_eq!(fast.dims(), &[c.group.m, mlp[mlp.len() - 1]]);
                let reference = generic(reference_mode)?;
                let (d, scale) = diff_and_scale(&fast, &reference)?;
                assert!(
                    d <= tolerance * scale.max(1.0),
                    "{dtype:?} {mode:?} in {cin} mlp {mlp:?} act {act} n {n} k {k}: differs from {reference_mode:?} by {d} (magnitude {scale})"
                );
                assert!(scale > 0.0, "degenerate case {mlp:?}");
            }
        }
        Ok(())
    }

    #[test]
    fn set_conv_inference_paths_equal_the_differentiable_one_f32() -> Result<()> {
        check_inference_paths(DType::F32, 1e-4)
    }

    #[test]
    fn set_conv_inference_paths_equal_the_differentiable_one_f64() -> Result<()> {
        check_inference_paths(DType::F64, 1e-10)
    }

    #[test]
    fn set_conv_inference_paths_are_deterministic() -> Result<()> {
        let mut r = ChaCha8Rng::seed_from_u64(3);
        let conv = random_set_conv(DType::F32, 64, &[128, 128, 128], true, &mut r)?;
        let c = random_case(DType::F32, 600, 64, 2, 32, 0.0, &mut r)?;
        for mode in [Mode::Eval, Mode::EvalInputStats] {
            let run = || -> Result<Vec<f32>> {
                conv.forward(&c.xyz, &c.feats, &c.centres, &c.group, mode)?
                    .flatten_all()?
                    .to_vec1::<f32>()
            };
            let a = run()?;
            // a one-thread pool schedules the chunks differently: same bits
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap();
            let b = pool.install(run)?;
            assert_eq!(a, b, "{mode:?}");
        }
        Ok(())
    }
}
