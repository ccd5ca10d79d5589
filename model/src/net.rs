//! The RCP scene-flow network (paper section 3, sizes of the authors' release), one struct per
//! block. Weight names follow the module tree of the released PyTorch code, with 1x1 convolution
//! weights stored as `[out, in]` matrices.

use crate::blocks::{
    BatchNorm, Group, Interp, Linear, Mlp2, SetConv, points_tensor, tensor_points,
};
use crate::neighbors::{
    self, canonical_start, clamp_to_radius, farthest_point_sampling, gather_points,
};
use crate::{Mode, RcpConfig};
use candle_core::{DType, Device, Result, Tensor, bail};
use candle_nn::{Init, VarBuilder};

/// Fewest points per cloud the network accepts (1/32 of it must still be 2 points).
pub const MIN_POINTS: usize = 64;
/// Most points per cloud the network accepts.
pub const MAX_POINTS: usize = 32768;
/// Most refinement iterations.
pub const MAX_ITERATIONS: usize = 32;

/// Number of points of the level `1/div` of a cloud of `n` points.
fn level(n: usize, div: usize) -> usize {
    (n / div).max(2)
}

/// `kNN` grouping of `centres` into `known` with k clamped to the known point count.
fn group(known: &[[f32; 3]], centres: &[[f32; 3]], k: usize) -> Result<Group> {
    let k = k.min(known.len());
    let (idx, _) = neighbors::knn(known, centres, k);
    Group::new(idx, k, known.len())
}

/// The two levels of the shared feature extractor of one cloud (full, 1/2, 1/4) with their
/// groupings. Built from sampling indices so the warped source reuses the original sampling.
#[derive(Clone, Debug)]
pub struct Levels {
    pub p1: Vec<[f32; 3]>,
    pub t1: Tensor,
    pub p2: Vec<[f32; 3]>,
    pub t2: Tensor,
    pub p4: Vec<[f32; 3]>,
    pub t4: Tensor,
    /// 1/2 centres into the full cloud, k = 32
    pub g12: Group,
    /// 1/4 centres into the 1/2 level, k = 32
    pub g24: Group,
}

impl Levels {
    pub fn new(p1: Vec<[f32; 3]>, fps2: &[u32], fps4: &[u32], dtype: DType) -> Result<Self> {
        let p2 = gather_points(&p1, fps2);
        let p4 = gather_points(&p2, fps4);
        let g12 = group(&p1, &p2, 32)?;
        let g24 = group(&p2, &p4, 32)?;
        Ok(Self {
            t1: points_tensor(&p1, dtype)?,
            t2: points_tensor(&p2, dtype)?,
            t4: points_tensor(&p4, dtype)?,
            p1,
            p2,
            p4,
            g12,
            g24,
        })
    }
}

/// Everything about one cloud that does not depend on the weights: sampling, groupings and the
/// global levels (1/8, 1/16, 1/32) used by the feature matching.
#[derive(Clone, Debug)]
pub struct Pyramid {
    pub fps2: Vec<u32>,
    pub fps4: Vec<u32>,
    pub levels: Levels,
    pub p8: Vec<[f32; 3]>,
    pub t8: Tensor,
    pub p16: Vec<[f32; 3]>,
    pub t16: Tensor,
    pub p32: Vec<[f32; 3]>,
    pub t32: Tensor,
    pub g48: Group,
    pub g816: Group,
    pub g1632: Group,
}

fn fps(points: &[[f32; 3]], m: usize) -> Vec<u32> {
    farthest_point_sampling(points, m, canonical_start(points))
}

impl Pyramid {
    pub fn new(points: &[[f32; 3]], dtype: DType) -> Result<Self> {
        let n = points.len();
        let fps2 = fps(points, level(n, 2));
        let p2 = gather_points(points, &fps2);
        let fps4 = fps(&p2, level(n, 4));
        let levels = Levels::new(points.to_vec(), &fps2, &fps4, dtype)?;
        let p8 = gather_points(&levels.p4, &fps(&levels.p4, level(n, 8)));
        let p16 = gather_points(&p8, &fps(&p8, level(n, 16)));
        let p32 = gather_points(&p16, &fps(&p16, level(n, 32)));
        Ok(Self {
            g48: group(&levels.p4, &p8, 32)?,
            g816: group(&p8, &p16, 24)?,
            g1632: group(&p16, &p32, 16)?,
            t8: points_tensor(&p8, dtype)?,
            t16: points_tensor(&p16, dtype)?,
            t32: points_tensor(&p32, dtype)?,
            fps2,
            fps4,
            levels,
            p8,
            p16,
            p32,
        })
    }
}

/// Source-only structure: self-neighbourhoods for the graph convolutions (N -> N set_convs) and
/// the interpolation weights between levels. Built once per forward and reused by every
/// iteration (the flow head, GRU and flow encoder work on the original source positions).
#[derive(Clone, Debug)]
pub struct SourceContext {
    /// 1/4 level self-kNN: 32 (flow head), 16 (flow encoder), 8 (hidden init, flow encoder), 4 (GRU)
    pub g4_32: Group,
    pub g4_16: Group,
    pub g4_8: Group,
    pub g4_4: Group,
    pub g8_16: Group,
    pub g16_16: Group,
    pub i32_16: Interp,
    pub i16_8: Interp,
    pub i8_4: Interp,
    pub i32_1: Interp,
    pub i32_4: Interp,
    pub i4_1: Interp,
    /// curvature of the original 1/4 level, `[n4, 3]`
    pub curvature: Tensor,
}

impl SourceContext {
    pub fn new(p: &Pyramid, dtype: DType) -> Result<Self> {
        let l = &p.levels;
        let g4_32 = group(&l.p4, &l.p4, 32)?;
        Ok(Self {
            g4_16: g4_32.prefix(16)?,
            g4_8: g4_32.prefix(8)?,
            g4_4: g4_32.prefix(4)?,
            g4_32,
            g8_16: group(&p.p8, &p.p8, 16)?,
            g16_16: group(&p.p16, &p.p16, 16)?,
            i32_16: Interp::new(&p.p32, &p.p16, dtype)?,
            i16_8: Interp::new(&p.p16, &p.p8, dtype)?,
            i8_4: Interp::new(&p.p8, &l.p4, dtype)?,
            i32_1: Interp::new(&p.p32, &l.p1, dtype)?,
            i32_4: Interp::new(&p.p32, &l.p4, dtype)?,
            i4_1: Interp::new(&l.p4, &l.p1, dtype)?,
            curvature: points_tensor(&neighbors::curvature(&l.p4), dtype)?,
        })
    }
}

/// Shared PointNet++ feature extractor: full -> 1/2 (k 32, [32,32,32]) -> 1/4 (k 32, [64,64,64]).
/// The input features are the coordinates themselves.
#[derive(Clone, Debug)]
pub struct FeatureExtraction {
    sa1: SetConv,
    sa2: SetConv,
}

impl FeatureExtraction {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            sa1: SetConv::new(vb.pp("sa1"), 3, &[32, 32, 32], true)?,
            sa2: SetConv::new(vb.pp("sa2"), 32, &[64, 64, 64], true)?,
        })
    }

    /// Features `[n4, 64]` at the 1/4 level.
    pub fn forward(&self, l: &Levels, mode: Mode) -> Result<Tensor> {
        let f2 = self.sa1.forward(&l.t1, &l.t1, &l.t2, &l.g12, mode)?;
        self.sa2.forward(&l.t2, &f2, &l.t4, &l.g24, mode)
    }

    pub fn flops(&self, l: &Levels) -> u64 {
        self.sa1.flops(l.p1.len(), l.g12.m, l.g12.k) + self.sa2.flops(l.p2.len(), l.g24.m, l.g24.k)
    }
}

/// Global extractor of the feature matching: 1/4 -> 1/8 (k 32, [128]x3) -> 1/16 (k 24, [128]x3)
/// -> 1/32 (k 16, [256]x3).
#[derive(Clone, Debug)]
pub struct FeatureExtractionGlobal {
    sa1: SetConv,
    sa2: SetConv,
    sa3: SetConv,
}

impl FeatureExtractionGlobal {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            sa1: SetConv::new(vb.pp("sa1"), 64, &[128, 128, 128], true)?,
            sa2: SetConv::new(vb.pp("sa2"), 128, &[128, 128, 128], true)?,
            sa3: SetConv::new(vb.pp("sa3"), 128, &[256, 256, 256], true)?,
        })
    }

    pub fn forward(&self, p: &Pyramid, f4: &Tensor, mode: Mode) -> Result<Tensor> {
        let f8 = self.sa1.forward(&p.levels.t4, f4, &p.t8, &p.g48, mode)?;
        let f16 = self.sa2.forward(&p.t8, &f8, &p.t16, &p.g816, mode)?;
        self.sa3.forward(&p.t16, &f16, &p.t32, &p.g1632, mode)
    }

    pub fn flops(&self, p: &Pyramid) -> u64 {
        self.sa1.flops(p.levels.p4.len(), p.g48.m, p.g48.k)
            + self.sa2.flops(p.p8.len(), p.g816.m, p.g816.k)
            + self.sa3.flops(p.p16.len(), p.g1632.m, p.g1632.k)
    }
}

/// Flow head ("transformation predictor"): two graph set_convs (k 32, [128,128]) and an FC
/// 128 -> 128 -> 3 giving a flow (change) at the 1/4 level.
#[derive(Clone, Debug)]
pub struct FlowRegressor {
    sa1: SetConv,
    sa2: SetConv,
    fc: Mlp2,
}

impl FlowRegressor {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            sa1: SetConv::new(vb.pp("sa1"), 128, &[128, 128], true)?,
            sa2: SetConv::new(vb.pp("sa2"), 128, &[128, 128], true)?,
            fc: Mlp2::new(vb.pp("fc"), [128, 128, 3])?,
        })
    }

    pub fn forward(&self, t4: &Tensor, feats: &Tensor, g: &Group, mode: Mode) -> Result<Tensor> {
        let x = self.sa1.forward(t4, feats, t4, g, mode)?;
        let x = self.sa2.forward(t4, &x, t4, g, mode)?;
        self.fc.forward(&x)
    }

    pub fn flops(&self, n4: usize, k: usize) -> u64 {
        self.sa1.flops(n4, n4, k) + self.sa2.flops(n4, n4, k) + self.fc.flops(n4)
    }
}

/// Initial flow by feature matching (the paper's Sinkhorn step) and its refinement up to the
/// 1/4 level: prediction 0.
#[derive(Clone, Debug)]
pub struct FeatureMatching {
    /// entropic regularisation: eps = exp(epsilon) + 0.03
    epsilon: Tensor,
    /// mass regularisation of the unbalanced Sinkhorn (used only with iterations > 0)
    gamma: Tensor,
    /// learned weight of the matched flow (`RcpConfig::gated_matching`)
    gate: Option<Tensor>,
    extract_glob: FeatureExtractionGlobal,
    sa1: SetConv,
    sa2: SetConv,
    flow_regressor: FlowRegressor,
    sinkhorn_iterations: usize,
    support_radius: f32,
}

impl FeatureMatching {
    pub fn new(vb: VarBuilder, cfg: &RcpConfig) -> Result<Self> {
        Ok(Self {
            epsilon: vb.get_with_hints(1, "epsilon", Init::Const(0.0))?,
            gamma: vb.get_with_hints(1, "gamma", Init::Const(0.0))?,
            gate: if cfg.gated_matching {
                Some(vb.get_with_hints(1, "gate", Init::Const(0.0))?)
            } else {
                None
            },
            extract_glob: FeatureExtractionGlobal::new(vb.pp("extract_glob"))?,
            sa1: SetConv::new(vb.pp("sa1"), 3, &[32, 32, 64], true)?,
            sa2: SetConv::new(vb.pp("sa2"), 64, &[64, 64, 128], true)?,
            flow_regressor: FlowRegressor::new(vb.pp("flow_regressor"))?,
            sinkhorn_iterations: cfg.sinkhorn_iterations,
            support_radius: cfg.support_radius,
        })
    }

    /// Transport plan between the 1/32 levels: cosine kernel exp(-(1-cos)/eps), zero for pairs
    /// farther apart than the support radius, then `sinkhorn_iterations` unbalanced Sinkhorn
    /// steps (0 = the kernel itself; the flow divides by the row sums either way).
    pub fn transport(
        &self,
        p1: &[[f32; 3]],
        p2: &[[f32; 3]],
        f1: &Tensor,
        f2: &Tensor,
    ) -> Result<Tensor> {
        let eps = (self.epsilon.exp()? + 0.03)?; // [1]
        let norm = |f: &Tensor| -> Result<Tensor> {
            f.broadcast_div(&(f.sqr()?.sum_keepdim(1)? + 1e-6)?.sqrt()?)
        };
        let corr = norm(f1)?.matmul(&norm(f2)?.t()?)?; // [a, b]
        let r2 = self.support_radius * self.support_radius;
        let support: Vec<f32> = p1
            .iter()
            .flat_map(|a| {
                p2.iter().map(move |b| {
                    let d = (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2);
                    if d < r2 { 1.0 } else { 0.0 }
                })
            })
            .collect();
        let support = Tensor::from_vec(support, (p1.len(), p2.len()), &Device::Cpu)?
            .to_dtype(corr.dtype())?;
        let kernel = ((corr - 1.0)?.broadcast_div(&eps)?.exp()? * support)?;
        sinkhorn(&kernel, &eps, &self.gamma, self.sinkhorn_iterations)
    }

    /// Returns (flow at every source point, flow at the 1/4 level, the matched flow of the 1/32
    /// level before any gate: what the matching alone says).
    pub fn forward(
        &self,
        sp: &Pyramid,
        tp: &Pyramid,
        sx: &SourceContext,
        f_src: &Tensor,
        f_tgt: &Tensor,
        mode: Mode,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let g_src = self.extract_glob.forward(sp, f_src, mode)?;
        let g_tgt = self.extract_glob.forward(tp, f_tgt, mode)?;
        let plan = self.transport(&sp.p32, &tp.p32, &g_src, &g_tgt)?;
        let row_sum = plan.sum_keepdim(1)?;
        let matched = (plan.matmul(&tp.t32)?.broadcast_div(&(row_sum + 1e-6)?)? - &sp.t32)?;
        let flow32 = match &self.gate {
            Some(g) => matched.broadcast_mul(g)?,
            None => matched.clone(),
        };
        // refine up the source levels: 1/32 -> 1/16 -> 1/8 -> 1/4
        let x = sx.i32_16.forward(&flow32)?;
        let x = self.sa1.forward(&sp.t16, &x, &sp.t16, &sx.g16_16, mode)?;
        let x = sx.i16_8.forward(&x)?;
        let x = self.sa2.forward(&sp.t8, &x, &sp.t8, &sx.g8_16, mode)?;
        let x = sx.i8_4.forward(&x)?;
        let residual = self
            .flow_regressor
            .forward(&sp.levels.t4, &x, &sx.g4_32, mode)?;
        let flow = (sx.i4_1.forward(&residual)? + sx.i32_1.forward(&flow32)?)?;
        let flow_lr = (residual + sx.i32_4.forward(&flow32)?)?;
        Ok((flow, flow_lr, matched))
    }

    pub fn flops(&self, sp: &Pyramid, tp: &Pyramid, sx: &SourceContext) -> u64 {
        let (a, b) = (sp.p32.len() as u64, tp.p32.len() as u64);
        self.extract_glob.flops(sp)
            + self.extract_glob.flops(tp)
            + 2 * a * b * 256
            + 2 * a * b * 3
            + self.sa1.flops(sp.p16.len(), sp.p16.len(), sx.g16_16.k)
            + self.sa2.flops(sp.p8.len(), sp.p8.len(), sx.g8_16.k)
            + self.flow_regressor.flops(sp.levels.p4.len(), sx.g4_32.k)
    }
}

/// Unbalanced Sinkhorn of the released code (FLOT's): `power = gamma / (gamma + eps)`,
/// alternating `b = (1/m / K^T a)^power`, `a = (1/n / K b)^power`; returns `diag(a) K diag(b)`.
/// With 0 iterations the kernel is returned unchanged.
pub fn sinkhorn(
    kernel: &Tensor,
    eps: &Tensor,
    gamma: &Tensor,
    iterations: usize,
) -> Result<Tensor> {
    if iterations == 0 {
        return Ok(kernel.clone());
    }
    let (n, m) = kernel.dims2()?;
    let dt = kernel.dtype();
    let power = gamma.broadcast_div(&(gamma + eps)?)?; // [1]
    let prob1 = (Tensor::ones((n, 1), dt, &Device::Cpu)? / n as f64)?;
    let prob2 = (Tensor::ones((m, 1), dt, &Device::Cpu)? / m as f64)?;
    let pow = |x: &Tensor| -> Result<Tensor> { x.log()?.broadcast_mul(&power)?.exp() };
    let mut a = prob1.clone();
    let mut b = prob2.clone();
    for _ in 0..iterations {
        let kta = kernel.t()?.matmul(&a)?;
        b = pow(&(&prob2 / (kta + 1e-8)?)?)?;
        let kb = kernel.matmul(&b)?;
        a = pow(&(&prob1 / (kb + 1e-8)?)?)?;
    }
    kernel.broadcast_mul(&a)?.broadcast_mul(&b.t()?)
}

/// Per-channel attention between the warped source's 1/4 level and its 6 nearest target points:
/// the cost fed to the GRU and the soft closest-point step (the auxiliary flow).
#[derive(Clone, Debug)]
pub struct PointWiseOptimLayer {
    pos_embed: Mlp2,
    qk_net: Mlp2,
    curvate_net: Mlp2,
    mlp_conv: Linear,
    k: usize,
    radius: f32,
    step: f64,
}

/// Target-side tensors of the point-wise optimisation: constant over the iterations.
#[derive(Clone, Debug)]
pub struct TargetContext {
    pub g2: Tensor,
    pub curvature_raw: Tensor,
}

impl PointWiseOptimLayer {
    pub fn new(vb: VarBuilder, cfg: &RcpConfig) -> Result<Self> {
        Ok(Self {
            pos_embed: Mlp2::new(vb.pp("pos_embed"), [3, 32, 64])?,
            qk_net: Mlp2::new(vb.pp("qk_net"), [128, 128, 128])?,
            curvate_net: Mlp2::new(vb.pp("curvate_net"), [3, 32, 32])?,
            mlp_conv: Linear::new(vb.pp("mlp_conv"), 160, 128, true)?,
            k: cfg.neighbourhood,
            radius: cfg.neighbourhood_radius,
            step: cfg.auxiliary_step,
        })
    }

    fn query_key(&self, feats: &Tensor, xyz: &Tensor) -> Result<Tensor> {
        self.qk_net
            .forward(&Tensor::cat(&[feats, &self.pos_embed.forward(xyz)?], 1)?)
    }

    /// Computes the target's keys once, and the curvature code of the original source.
    pub fn context(
        &self,
        tgt: &Levels,
        f_tgt: &Tensor,
        src_curvature: &Tensor,
    ) -> Result<TargetContext> {
        Ok(TargetContext {
            g2: self.query_key(f_tgt, &tgt.t4)?,
            curvature_raw: self.curvate_net.forward(src_curvature)?,
        })
    }

    /// Attention weights `[n, k, C]` (softmax over the k neighbours, per channel) and the cost
    /// `[n, C]` of queries `g1 [n, C]` against grouped keys `g2 [n, k, C]`.
    pub fn attention(g1: &Tensor, g2: &Tensor) -> Result<(Tensor, Tensor)> {
        let c = g1.dim(1)?;
        let g1 = g1.unsqueeze(1)?;
        let score = candle_nn::ops::softmax(&(g1.broadcast_mul(g2)? / (c as f64).sqrt())?, 1)?;
        let cost = (&score * g1.broadcast_sub(g2)?.sqr()?)?.sum(1)?;
        Ok((score, cost))
    }

    /// Returns (auxiliary flow at the 1/4 level = flow + step * soft closest-point offset, cost).
    /// Differentiable (candle ops) whatever the mode; [`Self::forward_with_mode`] takes a fused
    /// path at inference.
    pub fn forward(
        &self,
        warped: &Levels,
        f_warped: &Tensor,
        tgt: &Levels,
        ctx: &TargetContext,
        flow_lr: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        self.forward_with_mode(warped, f_warped, tgt, ctx, flow_lr, Mode::Train)
    }

    /// [`Self::forward`]; outside `Mode::Train` (f32) the attention, the cost and the offset
    /// run as one fused pass per point ([`attention_offset_inference`]) instead of a dozen
    /// candle ops over `[n, k, C]` temporaries, several of them broadcasts.
    pub fn forward_with_mode(
        &self,
        warped: &Levels,
        f_warped: &Tensor,
        tgt: &Levels,
        ctx: &TargetContext,
        flow_lr: &Tensor,
        mode: Mode,
    ) -> Result<(Tensor, Tensor)> {
        let n = warped.p4.len();
        let k = self.k.min(tgt.p4.len());
        let (idx, d2) = neighbors::knn(&tgt.p4, &warped.p4, k);
        let r2 = self.radius * self.radius;
        let mask: Vec<f32> = d2
            .chunks(k)
            .map(|r| if r.iter().all(|&d| d > r2) { 0.0 } else { 1.0 })
            .collect();
        let idx = clamp_to_radius(&idx, &d2, k, self.radius);
        let idx_t = Tensor::from_vec(idx, n * k, &Device::Cpu)?;
        let dt = f_warped.dtype();
        let mask = Tensor::from_vec(mask, (n, 1), &Device::Cpu)?.to_dtype(dt)?;

        let g1 = self.query_key(f_warped, &warped.t4)?;
        let c = g1.dim(1)?;
        let (cost, offset) = if mode != Mode::Train && dt == DType::F32 {
            attention_offset_inference(&g1, &ctx.g2, &idx_t, k, &mask, &tgt.p4, &warped.p4)?
        } else {
            let g2 = ctx.g2.index_select(&idx_t, 0)?.reshape((n, k, c))?;
            let (score, cost) = Self::attention(&g1, &g2)?;
            let q = tgt.t4.index_select(&idx_t, 0)?.reshape((n, k, 3))?;
            let w = score.mean(2)?.broadcast_mul(&mask)?; // [n, k]
            let offset = q
                .broadcast_sub(&warped.t4.unsqueeze(1)?)?
                .broadcast_mul(&w.unsqueeze(2)?)?
                .sum(1)?;
            (cost, offset)
        };
        let curv = points_tensor(&neighbors::curvature(&warped.p4), dt)?;
        let curv_cost = (&ctx.curvature_raw - self.curvate_net.forward(&curv)?)?.sqr()?;
        let cost = self
            .mlp_conv
            .forward(&Tensor::cat(&[&cost, &curv_cost], 1)?)?;
        Ok(((flow_lr + (offset * self.step)?)?, cost))
    }

    pub fn flops(&self, n: usize, nt: usize) -> u64 {
        let c = 128u64;
        let k = self.k as u64;
        self.pos_embed.flops(n)
            + self.qk_net.flops(n)
            + self.pos_embed.flops(nt)
            + self.qk_net.flops(nt)
            + self.curvate_net.flops(n)
            + self.mlp_conv.flops(n)
            + 6 * n as u64 * k * c
    }
}

/// Inference form of [`PointWiseOptimLayer::attention`] followed by the soft closest-point
/// offset, one point at a time (its `k x C` scores stay in cache): for query `i` with keys
/// `g2[idx[i, j]]`, score = softmax over j of `g1[i] * key / sqrt(C)` per channel, cost =
/// sum over j of score * (g1[i] - key)^2, and offset = sum over j of the channel mean of
/// score, times mask[i], times (target[idx[i, j]] - warped[i]). The same operations in the same
/// order as the candle path, so the two agree to rounding. Returns (cost `[n, C]`, offset
/// `[n, 3]`).
#[allow(clippy::too_many_arguments)]
pub fn attention_offset_inference(
    g1: &Tensor,
    g2_all: &Tensor,
    idx: &Tensor,
    k: usize,
    mask: &Tensor,
    target: &[[f32; 3]],
    warped: &[[f32; 3]],
) -> Result<(Tensor, Tensor)> {
    use rayon::prelude::*;
    let (n, c) = g1.dims2()?;
    let idx = idx.to_vec1::<u32>()?;
    let mask = mask.flatten_all()?.to_vec1::<f32>()?;
    if idx.len() != n * k || mask.len() != n || warped.len() != n || k == 0 {
        bail!("attention_offset_inference: inconsistent shapes");
    }
    let inv_sqrt_c = (1.0 / (c as f64).sqrt()) as f32;
    let mut cost = vec![0f32; n * c];
    let mut offset = vec![[0f32; 3]; n];
    crate::fused::with_data::<f32, Result<()>>(g1, |q_all| {
        crate::fused::with_data::<f32, Result<()>>(g2_all, |keys_all| {
            cost.par_chunks_mut(c)
                .zip(offset.par_iter_mut())
                .enumerate()
                .for_each_init(
                    // per-thread scratch: scores [k, C], channel maxima and softmax sums [C]
                    || (vec![0f32; k * c], vec![0f32; c], vec![0f32; c]),
                    |(score, max, den), (i, (cost_i, off_i))| {
                        let q = &q_all[i * c..(i + 1) * c];
                        let ids = &idx[i * k..(i + 1) * k];
                        let key = |j: usize| {
                            let r = ids[j] as usize;
                            &keys_all[r * c..(r + 1) * c]
                        };
                        // softmax over the neighbours, per channel
                        max.fill(f32::NEG_INFINITY);
                        for j in 0..k {
                            let (kj, sj) = (key(j), &mut score[j * c..(j + 1) * c]);
                            for ch in 0..c {
                                sj[ch] = q[ch] * kj[ch] * inv_sqrt_c;
                                max[ch] = max[ch].max(sj[ch]);
                            }
                        }
                        den.fill(0.0);
                        for j in 0..k {
                            let sj = &mut score[j * c..(j + 1) * c];
                            for ch in 0..c {
                                sj[ch] = (sj[ch] - max[ch]).exp();
                                den[ch] += sj[ch];
                            }
                        }
                        cost_i.fill(0.0);
                        let mut w = [0f32; 3];
                        for j in 0..k {
                            let (kj, sj) = (key(j), &mut score[j * c..(j + 1) * c]);
                            let mut sum = 0f32;
                            for ch in 0..c {
                                sj[ch] /= den[ch];
                                let d = q[ch] - kj[ch];
                                cost_i[ch] += sj[ch] * (d * d);
                                sum += sj[ch];
                            }
                            let wj = sum / c as f32 * mask[i];
                            let t = target[ids[j] as usize];
                            for a in 0..3 {
                                w[a] += (t[a] - warped[i][a]) * wj;
                            }
                        }
                        *off_i = w;
                    },
                );
            Ok(())
        })?
    })??;
    let dev = Device::Cpu;
    Ok((
        Tensor::from_vec(cost, (n, c), &dev)?,
        Tensor::from_vec(
            offset.into_iter().flatten().collect::<Vec<f32>>(),
            (n, 3),
            &dev,
        )?,
    ))
}

/// Recurrent regularisation: a GRU (hidden 128) whose gates are set_convs (k 4, one linear
/// layer 342 -> 128), fed with the warped source's features, the cost, a flow encoding and the
/// auxiliary flow.
#[derive(Clone, Debug)]
pub struct GruReg {
    flow_proj0: SetConv,
    flow_proj1: SetConv,
    hidden_sa1: SetConv,
    hidden_sa2: SetConv,
    gate_z: SetConv,
    gate_r: SetConv,
    gate_q: SetConv,
}

pub const HIDDEN: usize = 128;
const GRU_INPUT: usize = 64 + 128 + 16 + 3;

impl GruReg {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let fp = vb.pp("flow_proj");
        let hi = vb.pp("hidden_init_net");
        let gl = vb.pp("gru_layers");
        let in_ch = HIDDEN + GRU_INPUT;
        Ok(Self {
            flow_proj0: SetConv::new(fp.pp("0"), 3, &[32, 32, 32], true)?,
            flow_proj1: SetConv::new(fp.pp("1"), 32, &[16, 16, 16], true)?,
            hidden_sa1: SetConv::new(hi.pp("sa1"), 64, &[128, 128, 128], true)?,
            hidden_sa2: SetConv::new(hi.pp("sa2"), 128, &[HIDDEN], false)?,
            gate_z: SetConv::new(gl.pp("0"), in_ch, &[HIDDEN], false)?,
            gate_r: SetConv::new(gl.pp("1"), in_ch, &[HIDDEN], false)?,
            gate_q: SetConv::new(gl.pp("2"), in_ch, &[HIDDEN], false)?,
        })
    }

    /// Initial hidden state from the source features: two graph set_convs (k 8) and tanh.
    pub fn hidden_init(
        &self,
        t4: &Tensor,
        f_src: &Tensor,
        sx: &SourceContext,
        mode: Mode,
    ) -> Result<Tensor> {
        let x = self.hidden_sa1.forward(t4, f_src, t4, &sx.g4_8, mode)?;
        self.hidden_sa2.forward(t4, &x, t4, &sx.g4_8, mode)?.tanh()
    }

    /// One GRU step on the original source's 1/4 level.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        h: &Tensor,
        t4: &Tensor,
        f_warped: &Tensor,
        cost: &Tensor,
        flow_lr: &Tensor,
        sx: &SourceContext,
        mode: Mode,
    ) -> Result<Tensor> {
        let ff = self.flow_proj0.forward(t4, flow_lr, t4, &sx.g4_16, mode)?;
        let ff = self.flow_proj1.forward(t4, &ff, t4, &sx.g4_8, mode)?;
        let inp = Tensor::cat(&[f_warped, cost, &ff, flow_lr], 1)?;
        let hx = Tensor::cat(&[h, &inp], 1)?;
        let z = candle_nn::ops::sigmoid(&self.gate_z.forward(t4, &hx, t4, &sx.g4_4, mode)?)?;
        let r = candle_nn::ops::sigmoid(&self.gate_r.forward(t4, &hx, t4, &sx.g4_4, mode)?)?;
        let rh = Tensor::cat(&[&(&r * h)?, &inp], 1)?;
        let q = self.gate_q.forward(t4, &rh, t4, &sx.g4_4, mode)?.tanh()?;
        // h' = (1 - z) h + z q
        h + (z * (q - h)?)?
    }

    pub fn hidden_flops(&self, n4: usize, sx: &SourceContext) -> u64 {
        self.hidden_sa1.flops(n4, n4, sx.g4_8.k) + self.hidden_sa2.flops(n4, n4, sx.g4_8.k)
    }

    pub fn flops(&self, n4: usize, sx: &SourceContext) -> u64 {
        self.flow_proj0.flops(n4, n4, sx.g4_16.k)
            + self.flow_proj1.flops(n4, n4, sx.g4_8.k)
            + 3 * self.gate_z.flops(n4, n4, sx.g4_4.k)
    }
}

/// The RCP scene-flow network.
#[derive(Clone, Debug)]
pub struct SceneFlowNet {
    dtype: DType,
    feature_extraction: FeatureExtraction,
    feature_matching: FeatureMatching,
    pointwise_optim_layer: PointWiseOptimLayer,
    gru: GruReg,
    flow_regressor: FlowRegressor,
}

/// Everything computed once per (source, target) pair before the iterations.
#[derive(Clone, Debug)]
pub struct PairState {
    pub src: Pyramid,
    pub tgt: Pyramid,
    pub sx: SourceContext,
    pub f_src: Tensor,
    pub f_tgt: Tensor,
}

/// The running state of the iterations.
#[derive(Clone, Debug)]
pub struct IterState {
    pub hidden: Tensor,
    pub ctx: TargetContext,
    /// warped source, every point `[n, 3]`
    pub warped: Tensor,
    /// warped source at the 1/4 level `[n4, 3]`
    pub warped_lr: Tensor,
}

fn check_cloud(t: &Tensor, what: &str) -> Result<Vec<[f32; 3]>> {
    let dims = t.dims();
    if dims.len() != 2 || dims[1] != 3 {
        bail!("{what}: expected shape [N, 3], got {dims:?}");
    }
    let pts = tensor_points(t)?;
    check_points(&pts, what)?;
    Ok(pts)
}

/// A cloud the networks accept: MIN_POINTS..=MAX_POINTS points, all finite (`what` names it
/// in the error).
pub fn check_points(pts: &[[f32; 3]], what: &str) -> Result<()> {
    if pts.len() < MIN_POINTS || pts.len() > MAX_POINTS {
        bail!(
            "{what}: {} points, the network takes {MIN_POINTS}..={MAX_POINTS}",
            pts.len()
        );
    }
    if let Some(i) = pts.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        bail!("{what}: point {i} is not finite");
    }
    Ok(())
}

impl SceneFlowNet {
    pub fn new(vb: VarBuilder, cfg: &RcpConfig) -> Result<Self> {
        Ok(Self {
            dtype: vb.dtype(),
            feature_extraction: FeatureExtraction::new(vb.pp("feature_extraction"))?,
            feature_matching: FeatureMatching::new(vb.pp("feature_matching"), cfg)?,
            pointwise_optim_layer: PointWiseOptimLayer::new(vb.pp("pointwise_optim_layer"), cfg)?,
            gru: GruReg::new(vb.pp("gru"))?,
            flow_regressor: FlowRegressor::new(vb.pp("flow_regressor"))?,
        })
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Sampling, neighbourhoods and features of both clouds (stage "features").
    pub fn prepare(&self, src: &[[f32; 3]], tgt: &[[f32; 3]], mode: Mode) -> Result<PairState> {
        let (sp, tp) = rayon::join(
            || Pyramid::new(src, self.dtype),
            || Pyramid::new(tgt, self.dtype),
        );
        let (sp, tp) = (sp?, tp?);
        let sx = SourceContext::new(&sp, self.dtype)?;
        let f_src = self.feature_extraction.forward(&sp.levels, mode)?;
        let f_tgt = self.feature_extraction.forward(&tp.levels, mode)?;
        Ok(PairState {
            src: sp,
            tgt: tp,
            sx,
            f_src,
            f_tgt,
        })
    }

    /// Prediction 0 (stage "initial flow"): flow at every source point, and the iteration state.
    pub fn initial_flow(
        &self,
        s: &PairState,
        mode: Mode,
        with_state: bool,
    ) -> Result<(Tensor, Option<IterState>)> {
        let (flow, state, _) = self.initial_flow_and_matching(s, mode, with_state)?;
        Ok((flow, state))
    }

    /// [`Self::initial_flow`] and the matched flow alone at the 1/32 level of the source (see
    /// [`FeatureMatching::forward`]).
    pub fn initial_flow_and_matching(
        &self,
        s: &PairState,
        mode: Mode,
        with_state: bool,
    ) -> Result<(Tensor, Option<IterState>, Tensor)> {
        let (flow, flow_lr, matched) = self
            .feature_matching
            .forward(&s.src, &s.tgt, &s.sx, &s.f_src, &s.f_tgt, mode)?;
        if !with_state {
            return Ok((flow, None, matched));
        }
        let l = &s.src.levels;
        let hidden = self.gru.hidden_init(&l.t4, &s.f_src, &s.sx, mode)?;
        let ctx = self
            .pointwise_optim_layer
            .context(&s.tgt.levels, &s.f_tgt, &s.sx.curvature)?;
        let warped = (&l.t1 + &flow)?;
        let warped_lr = (&l.t4 + flow_lr)?;
        Ok((
            flow,
            Some(IterState {
                hidden,
                ctx,
                warped,
                warped_lr,
            }),
            matched,
        ))
    }

    /// One alternation of point-wise optimisation and recurrent regularisation (stage
    /// "iteration"). Returns the flow at every source point.
    pub fn iteration(&self, s: &PairState, st: &mut IterState, mode: Mode) -> Result<Tensor> {
        let l = &s.src.levels;
        let warped = st.warped.detach();
        let warped_lr = st.warped_lr.detach();
        let flow_lr = (&warped_lr - &l.t4)?;
        let wl = Levels::new(
            tensor_points(&warped)?,
            &s.src.fps2,
            &s.src.fps4,
            self.dtype,
        )?;
        let wl = Levels {
            t1: warped.clone(),
            ..wl
        };
        let f_w = self.feature_extraction.forward(&wl, mode)?;
        let (aux_flow, cost) = self.pointwise_optim_layer.forward_with_mode(
            &wl,
            &f_w,
            &s.tgt.levels,
            &st.ctx,
            &flow_lr,
            mode,
        )?;
        st.hidden = self
            .gru
            .forward(&st.hidden, &l.t4, &f_w, &cost, &aux_flow, &s.sx, mode)?;
        let delta_lr = self
            .flow_regressor
            .forward(&l.t4, &st.hidden, &s.sx.g4_32, mode)?;
        let delta = s.sx.i4_1.forward(&delta_lr)?;
        st.warped = (warped + delta)?;
        st.warped_lr = (warped_lr + delta_lr)?;
        &st.warped - &l.t1
    }

    /// src `[N, 3]`, tgt `[M, 3]`. Flow predictions at every source point: index 0 = initial
    /// flow, then one per iteration (`iterations + 1` tensors of `[N, 3]`).
    pub fn forward(
        &self,
        src: &Tensor,
        tgt: &Tensor,
        iterations: usize,
        mode: Mode,
    ) -> Result<Vec<Tensor>> {
        Ok(self.forward_with_matching(src, tgt, iterations, mode)?.0)
    }

    /// [`Self::forward`] and the matched flow alone interpolated to every source point, which
    /// the trainer supervises directly.
    pub fn forward_with_matching(
        &self,
        src: &Tensor,
        tgt: &Tensor,
        iterations: usize,
        mode: Mode,
    ) -> Result<(Vec<Tensor>, Tensor)> {
        let src_pts = check_cloud(src, "source cloud")?;
        let tgt_pts = check_cloud(tgt, "target cloud")?;
        self.run(&src_pts, &tgt_pts, iterations, mode)
    }

    /// [`Self::forward`] on point slices (the daemon's request buffers), without building input
    /// tensors first.
    pub fn forward_points(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
        mode: Mode,
    ) -> Result<Vec<Tensor>> {
        check_points(src, "source cloud")?;
        check_points(tgt, "target cloud")?;
        Ok(self.run(src, tgt, iterations, mode)?.0)
    }

    /// Predictions and the matched flow at every source point, for checked clouds.
    fn run(
        &self,
        src_pts: &[[f32; 3]],
        tgt_pts: &[[f32; 3]],
        iterations: usize,
        mode: Mode,
    ) -> Result<(Vec<Tensor>, Tensor)> {
        if iterations > MAX_ITERATIONS {
            bail!("iterations: {iterations} requested, at most {MAX_ITERATIONS}");
        }
        let s = self.prepare(src_pts, tgt_pts, mode)?;
        let (flow0, st, matched) = self.initial_flow_and_matching(&s, mode, iterations > 0)?;
        let mut out = vec![flow0];
        if let Some(mut st) = st {
            for _ in 0..iterations {
                out.push(self.iteration(&s, &mut st, mode)?);
            }
        }
        Ok((out, s.sx.i32_1.forward(&matched)?))
    }

    /// GFLOP counts (linear layers, attention, matching) per stage for a pair already prepared:
    /// (features of both clouds, initial flow incl. hidden init, one iteration).
    pub fn flops(&self, s: &PairState) -> (u64, u64, u64) {
        let n4 = s.src.levels.p4.len();
        let features = self.feature_extraction.flops(&s.src.levels)
            + self.feature_extraction.flops(&s.tgt.levels);
        let init = self.feature_matching.flops(&s.src, &s.tgt, &s.sx)
            + self.gru.hidden_flops(n4, &s.sx)
            + self
                .pointwise_optim_layer
                .qk_net
                .flops(s.tgt.levels.p4.len());
        let iter = self.feature_extraction.flops(&s.src.levels)
            + self.pointwise_optim_layer.flops(n4, 0)
            + self.gru.flops(n4, &s.sx)
            + self.flow_regressor.flops(n4, s.sx.g4_32.k);
        (features, init, iter)
    }
}

/// Accessor used by tests: the batch norms are part of the set_convs.
#[allow(dead_code)]
fn _assert_send_sync() {
    fn is<T: Send + Sync>() {}
    is::<SceneFlowNet>();
    is::<BatchNorm>();
}
