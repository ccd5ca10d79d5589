//! Fused CPU ops with hand-written backward passes for the hot paths of set_conv:
//! batch norm + ReLU, gather + per-centre correction, and bias add.
//!
//! Written with candle's generic ops these cost a sum over the rows per broadcast in the
//! backward pass (slow on CPU: a reduction over a non-last dimension) and several temporary
//! tensors each; here each is one or two parallel passes. Column sums are accumulated in f64
//! per fixed chunk of rows and added in chunk order, so results do not depend on scheduling.

use candle_core::{
    CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor, WithDType, bail,
};
use rayon::prelude::*;
use std::sync::Arc;

const ROW_CHUNK: usize = 512;

/// An output buffer of `n` floats that the caller overwrites completely: skipping the zero fill
/// saves a full pass over memory (f32/f64 have no invalid bit patterns).
#[allow(clippy::uninit_vec)]
fn output<T: WithDType>(n: usize) -> Vec<T> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: every caller writes all n elements before the buffer is read.
    unsafe { v.set_len(n) };
    v
}

/// The data of a contiguous CPU storage with its layout (`what` names the op in the error).
pub(crate) fn contiguous<'a, T: WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
) -> Result<&'a [T]> {
    let data = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{what}: input must be contiguous"),
    }
}

/// Runs `f` on the contiguous data of a CPU tensor.
pub(crate) fn with_data<T: WithDType, R>(t: &Tensor, f: impl FnOnce(&[T]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (s, l) = t.storage_and_layout();
    match &*s {
        Storage::Cpu(cs) => Ok(f(contiguous::<T>(cs, l, "fused op")?)),
        _ => bail!("fused ops run on the CPU only"),
    }
}

/// Column sums over all rows of `f(row, acc)`: `f` adds row `r`'s contribution to `acc [c]`.
fn column_sums(rows: usize, c: usize, f: impl Fn(usize, &mut [f64]) + Sync) -> Vec<f64> {
    let chunks = rows.div_ceil(ROW_CHUNK);
    let parts: Vec<Vec<f64>> = (0..chunks)
        .into_par_iter()
        .map(|ch| {
            let mut acc = vec![0f64; c];
            for r in ch * ROW_CHUNK..((ch + 1) * ROW_CHUNK).min(rows) {
                f(r, &mut acc);
            }
            acc
        })
        .collect();
    let mut out = vec![0f64; c];
    for p in parts {
        for (o, v) in out.iter_mut().zip(p) {
            *o += v;
        }
    }
    out
}

/// Per-column mean and biased variance of a `[R, C]` tensor (f64).
pub fn column_stats(x: &Tensor) -> Result<(Vec<f64>, Vec<f64>)> {
    let (r, c) = x.dims2()?;
    let go = |mean_var: (Vec<f64>, Vec<f64>)| mean_var;
    macro_rules! stats {
        ($t:ty) => {
            with_data::<$t, _>(x, |d| {
                let s = column_sums(r, c, |row, acc| {
                    for (a, v) in acc.iter_mut().zip(&d[row * c..(row + 1) * c]) {
                        *a += v.to_f64();
                    }
                });
                let mean: Vec<f64> = s.iter().map(|v| v / r as f64).collect();
                let s2 = column_sums(r, c, |row, acc| {
                    for ((a, v), m) in acc.iter_mut().zip(&d[row * c..(row + 1) * c]).zip(&mean) {
                        let dv = v.to_f64() - m;
                        *a += dv * dv;
                    }
                });
                go((mean, s2.iter().map(|v| v / r as f64).collect()))
            })
        };
    }
    match x.dtype() {
        candle_core::DType::F32 => stats!(f32),
        candle_core::DType::F64 => stats!(f64),
        d => bail!("column_stats: unsupported dtype {d:?}"),
    }
}

/// `y = act((x - mean) * inv * gamma + beta)` over `[R, C]` with per-column `mean`, `inv`.
/// `batch_stats`: the statistics were computed from `x` itself (training), so the backward pass
/// goes through them; otherwise they are constants (running estimates).
#[derive(Clone, Debug)]
pub struct BnAct {
    pub mean: Arc<Vec<f64>>,
    pub inv: Arc<Vec<f64>>,
    pub relu: bool,
    pub batch_stats: bool,
}

fn bn_fwd<T: WithDType>(x: &[T], g: &[T], b: &[T], op: &BnAct) -> Vec<T> {
    let c = g.len();
    let scale: Vec<f64> = (0..c).map(|j| op.inv[j] * g[j].to_f64()).collect();
    let shift: Vec<f64> = (0..c)
        .map(|j| b[j].to_f64() - op.mean[j] * scale[j])
        .collect();
    let scale_t: Vec<T> = scale.iter().map(|&v| T::from_f64(v)).collect();
    let shift_t: Vec<T> = shift.iter().map(|&v| T::from_f64(v)).collect();
    let mut y = vec![T::zero(); x.len()];
    y.par_chunks_mut(c * 64)
        .zip(x.par_chunks(c * 64))
        .for_each(|(yo, xi)| {
            for (yr, xr) in yo.chunks_mut(c).zip(xi.chunks(c)) {
                for j in 0..c {
                    let v = xr[j] * scale_t[j] + shift_t[j];
                    yr[j] = if op.relu && v < T::zero() {
                        T::zero()
                    } else {
                        v
                    };
                }
            }
        });
    y
}

impl CustomOp3 for BnAct {
    fn name(&self) -> &'static str {
        "bn-act"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c) = l1.shape().dims2()?;
        if l2.shape().elem_count() != c || l3.shape().elem_count() != c || self.mean.len() != c {
            bail!(
                "bn-act: {c} channels but parameters of {} / {}",
                l2.shape().elem_count(),
                self.mean.len()
            );
        }
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(bn_fwd(
                contiguous::<f32>(s1, l1, "bn-act")?,
                contiguous::<f32>(s2, l2, "bn-act")?,
                contiguous::<f32>(s3, l3, "bn-act")?,
                self,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(bn_fwd(
                contiguous::<f64>(s1, l1, "bn-act")?,
                contiguous::<f64>(s2, l2, "bn-act")?,
                contiguous::<f64>(s3, l3, "bn-act")?,
                self,
            )),
            _ => bail!("bn-act: only f32 and f64 are supported"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (r, c) = x.dims2()?;
        let (x, res, grad, gamma) = (
            x.contiguous()?,
            res.contiguous()?,
            grad.contiguous()?,
            gamma.contiguous()?,
        );
        let (sx, lx) = x.storage_and_layout();
        let (sy, ly) = res.storage_and_layout();
        let (sg, lg) = grad.storage_and_layout();
        let (sgam, lgam) = gamma.storage_and_layout();
        let (Storage::Cpu(sx), Storage::Cpu(sy), Storage::Cpu(sg), Storage::Cpu(sgam)) =
            (&*sx, &*sy, &*sg, &*sgam)
        else {
            bail!("bn-act runs on the CPU only")
        };
        let dev = x.device();
        macro_rules! go {
            ($t:ty) => {{
                let (dx, dgamma, dbeta) = bn_bwd::<$t>(
                    contiguous(sx, lx, "bn-act")?,
                    contiguous(sy, ly, "bn-act")?,
                    contiguous(sg, lg, "bn-act")?,
                    contiguous(sgam, lgam, "bn-act")?,
                    self,
                );
                let cast = |v: Vec<f64>| v.into_iter().map(<$t>::from_f64).collect::<Vec<$t>>();
                Ok((
                    Some(Tensor::from_vec(dx, (r, c), dev)?),
                    Some(Tensor::from_vec(cast(dgamma), c, dev)?),
                    Some(Tensor::from_vec(cast(dbeta), c, dev)?),
                ))
            }};
        }
        match x.dtype() {
            candle_core::DType::F32 => go!(f32),
            candle_core::DType::F64 => go!(f64),
            d => bail!("bn-act bwd: unsupported dtype {d:?}"),
        }
    }
}

/// Backward of [`BnAct`]: returns (dx, dgamma, dbeta). With `g'` the gradient masked by the
/// ReLU and `xh = (x - mean) inv`: dbeta = sum g', dgamma = sum g' xh, and with batch
/// statistics dx = gamma inv (g' - dbeta/R - xh dgamma/R), which is `A g' + B x + C` per column.
fn bn_bwd<T: WithDType>(
    x: &[T],
    y: &[T],
    g: &[T],
    gamma: &[T],
    op: &BnAct,
) -> (Vec<T>, Vec<f64>, Vec<f64>) {
    let c = gamma.len();
    let r = x.len() / c;
    let relu = op.relu;
    let zero = T::zero();
    let masked = |i: usize| if relu && y[i] <= zero { zero } else { g[i] };
    // chunk-local sums in T (at most ROW_CHUNK rows), combined in f64
    let chunks = r.div_ceil(ROW_CHUNK);
    let parts: Vec<Vec<f64>> = (0..chunks)
        .into_par_iter()
        .map(|ch| {
            let mut sg = vec![zero; c];
            let mut sgx = vec![zero; c];
            for row in ch * ROW_CHUNK..((ch + 1) * ROW_CHUNK).min(r) {
                for j in 0..c {
                    let i = row * c + j;
                    let gm = masked(i);
                    sg[j] += gm;
                    sgx[j] += gm * x[i];
                }
            }
            sg.iter().chain(sgx.iter()).map(|v| v.to_f64()).collect()
        })
        .collect();
    let mut sums = vec![0f64; 2 * c];
    for p in parts {
        for (s, v) in sums.iter_mut().zip(p) {
            *s += v;
        }
    }
    let (sg, sgx_raw) = sums.split_at(c);
    let dbeta = sg.to_vec();
    let dgamma: Vec<f64> = (0..c)
        .map(|j| op.inv[j] * (sgx_raw[j] - op.mean[j] * sg[j]))
        .collect();
    let rf = r as f64;
    let mut a = vec![zero; c];
    let mut b = vec![zero; c];
    let mut cc = vec![zero; c];
    for j in 0..c {
        let k = gamma[j].to_f64() * op.inv[j];
        a[j] = T::from_f64(k);
        if op.batch_stats {
            let bj = -k * op.inv[j] * dgamma[j] / rf;
            b[j] = T::from_f64(bj);
            cc[j] = T::from_f64(-k * dbeta[j] / rf - bj * op.mean[j]);
        }
    }
    let mut dx = output::<T>(x.len());
    dx.par_chunks_mut(c * 64).enumerate().for_each(|(ci, out)| {
        let base = ci * 64 * c;
        for (o, i) in out.iter_mut().zip(base..) {
            let j = i % c;
            *o = a[j] * masked(i) + b[j] * x[i] + cc[j];
        }
    });
    (dx, dgamma, dbeta)
}

/// Inverse of a neighbour list: for every point of the grouped cloud, the flat positions
/// `m*k + j` that refer to it (CSR), so that scatter-adds become parallel gathers.
#[derive(Clone, Debug)]
pub struct InverseIndex {
    pub offsets: Vec<u32>,
    pub rows: Vec<u32>,
}

impl InverseIndex {
    pub fn new(idx: &[u32], n: usize) -> Self {
        let mut offsets = vec![0u32; n + 1];
        for &i in idx {
            offsets[i as usize + 1] += 1;
        }
        for i in 0..n {
            offsets[i + 1] += offsets[i];
        }
        let mut fill = offsets.clone();
        let mut rows = vec![0u32; idx.len()];
        for (pos, &i) in idx.iter().enumerate() {
            rows[fill[i as usize] as usize] = pos as u32;
            fill[i as usize] += 1;
        }
        Self { offsets, rows }
    }
}

/// `out[m*k + j] = x[idx[m*k + j]] - corr[m]`: `x [N, C]`, `corr [M, C]` -> `[M*k, C]`.
#[derive(Clone, Debug)]
pub struct GatherSub {
    pub idx: Arc<Vec<u32>>,
    pub inverse: Arc<InverseIndex>,
    pub k: usize,
}

fn gather_sub_fwd<T: WithDType>(x: &[T], corr: &[T], c: usize, idx: &[u32], k: usize) -> Vec<T> {
    gather_sub_relu_fwd(x, corr, c, idx, k, false)
}

fn gather_sub_relu_fwd<T: WithDType>(
    x: &[T],
    corr: &[T],
    c: usize,
    idx: &[u32],
    k: usize,
    relu: bool,
) -> Vec<T> {
    let zero = T::zero();
    let mut out = output::<T>(idx.len() * c);
    out.par_chunks_mut(k * c).enumerate().for_each(|(m, o)| {
        let cr = &corr[m * c..(m + 1) * c];
        for (j, orow) in o.chunks_mut(c).enumerate() {
            let src = idx[m * k + j] as usize;
            let xr = &x[src * c..(src + 1) * c];
            for q in 0..c {
                let v = xr[q] - cr[q];
                orow[q] = if relu && v < zero { zero } else { v };
            }
        }
    });
    out
}

impl CustomOp2 for GatherSub {
    fn name(&self) -> &'static str {
        "gather-sub"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c) = l1.shape().dims2()?;
        let (m, c2) = l2.shape().dims2()?;
        if c != c2 || m * self.k != self.idx.len() || self.inverse.offsets.len() != n + 1 {
            bail!(
                "gather-sub: shapes [{n},{c}] / [{m},{c2}] do not fit {} indices with k={}",
                self.idx.len(),
                self.k
            );
        }
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(gather_sub_fwd(
                contiguous::<f32>(s1, l1, "gather-sub")?,
                contiguous::<f32>(s2, l2, "gather-sub")?,
                c,
                &self.idx,
                self.k,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(gather_sub_fwd(
                contiguous::<f64>(s1, l1, "gather-sub")?,
                contiguous::<f64>(s2, l2, "gather-sub")?,
                c,
                &self.idx,
                self.k,
            )),
            _ => bail!("gather-sub: only f32 and f64 are supported"),
        };
        Ok((out, Shape::from((m * self.k, c))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        corr: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, c) = x.dims2()?;
        let m = corr.dim(0)?;
        let k = self.k;
        macro_rules! go {
            ($t:ty) => {{
                let (dx, dc) = with_data::<$t, _>(grad, |g| {
                    let mut dx = vec![(0.0 as $t); n * c];
                    let inv = &self.inverse;
                    dx.par_chunks_mut(c * 16).enumerate().for_each(|(ci, out)| {
                        for (rr, orow) in out.chunks_mut(c).enumerate() {
                            let p = ci * 16 + rr;
                            for &pos in
                                &inv.rows[inv.offsets[p] as usize..inv.offsets[p + 1] as usize]
                            {
                                let gr = &g[pos as usize * c..(pos as usize + 1) * c];
                                for q in 0..c {
                                    orow[q] += gr[q];
                                }
                            }
                        }
                    });
                    let mut dc = vec![(0.0 as $t); m * c];
                    dc.par_chunks_mut(c).enumerate().for_each(|(mi, orow)| {
                        for j in 0..k {
                            let gr = &g[(mi * k + j) * c..(mi * k + j + 1) * c];
                            for q in 0..c {
                                orow[q] -= gr[q];
                            }
                        }
                    });
                    (dx, dc)
                })?;
                Ok((
                    Some(Tensor::from_vec(dx, (n, c), x.device())?),
                    Some(Tensor::from_vec(dc, (m, c), x.device())?),
                ))
            }};
        }
        match x.dtype() {
            candle_core::DType::F32 => go!(f32),
            candle_core::DType::F64 => go!(f64),
            d => bail!("gather-sub bwd: unsupported dtype {d:?}"),
        }
    }
}

/// `y = x + b` (then a ReLU with `relu`) for `x [R, C]`, `b [C]`, with the bias gradient as a
/// parallel column sum.
#[derive(Clone, Copy, Debug)]
pub struct BiasAdd {
    pub relu: bool,
}

fn bias_fwd<T: WithDType>(x: &[T], b: &[T], relu: bool) -> Vec<T> {
    let c = b.len();
    let mut y = x.to_vec();
    let zero = T::zero();
    y.par_chunks_mut(c * 64).for_each(|o| {
        for row in o.chunks_mut(c) {
            for (v, bb) in row.iter_mut().zip(b) {
                let s = *v + *bb;
                *v = if relu && s < zero { zero } else { s };
            }
        }
    });
    y
}

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "bias-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c) = l1.shape().dims2()?;
        if l2.shape().elem_count() != c {
            bail!(
                "bias-add: {c} columns but a bias of {}",
                l2.shape().elem_count()
            );
        }
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(bias_fwd(
                contiguous::<f32>(s1, l1, "bias-add")?,
                contiguous::<f32>(s2, l2, "bias-add")?,
                self.relu,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(bias_fwd(
                contiguous::<f64>(s1, l1, "bias-add")?,
                contiguous::<f64>(s2, l2, "bias-add")?,
                self.relu,
            )),
            _ => bail!("bias-add: only f32 and f64 are supported"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if self.relu {
            bail!("bias-add with ReLU is an inference op (no backward)");
        }
        let (r, c) = grad.dims2()?;
        macro_rules! go {
            ($t:ty) => {{
                let s = with_data::<$t, _>(grad, |g| {
                    column_sums(r, c, |row, acc| {
                        for (a, v) in acc.iter_mut().zip(&g[row * c..(row + 1) * c]) {
                            *a += v.to_f64();
                        }
                    })
                })?;
                let db = Tensor::from_vec(
                    s.iter().map(|&v| <$t>::from_f64(v)).collect::<Vec<_>>(),
                    b.shape(),
                    b.device(),
                )?;
                Ok((Some(grad.clone()), Some(db)))
            }};
        }
        match grad.dtype() {
            candle_core::DType::F32 => go!(f32),
            candle_core::DType::F64 => go!(f64),
            d => bail!("bias-add bwd: unsupported dtype {d:?}"),
        }
    }
}

/// Calls `$avx512(args)` when the CPU has AVX-512F, else `$portable(args)`. The crate is built
/// for baseline x86-64, where the f64/f32 loops of the inference kernels get 2-4 SIMD lanes;
/// the AVX-512 copies are the same code (an `#[inline(always)]` body) compiled with 8-16
/// lanes. Per-column accumulators are vectorised across columns, so both give the same floats
/// (no fused multiply-add is formed: Rust does not contract float expressions).
macro_rules! x86_dispatch {
    ($portable:ident, $avx512:ident, ($($arg:expr),*)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports AVX-512F, the only feature the copy is built with.
                return unsafe { $avx512($($arg),*) };
            }
        }
        $portable($($arg),*)
    }};
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn moments_avx512<T: WithDType>(x: &[T], c: usize) -> Moments {
    moments_portable(x, c)
}

#[inline(always)]
fn moments_portable<T: WithDType>(x: &[T], c: usize) -> Moments {
    let rows = x.len() / c;
    let shift: Vec<f64> = x[..c].iter().map(|v| v.to_f64()).collect();
    let mut s1 = vec![0f64; c];
    let mut s2 = vec![0f64; c];
    for row in x.chunks_exact(c).skip(1) {
        for (((a, b), v), sh) in s1.iter_mut().zip(s2.iter_mut()).zip(row).zip(&shift) {
            let d = v.to_f64() - sh;
            *a += d;
            *b += d * d;
        }
    }
    let n = rows as f64;
    let mean = shift.iter().zip(&s1).map(|(sh, a)| sh + a / n).collect();
    let m2 = s1
        .iter()
        .zip(&s2)
        .map(|(a, b)| (b - a * a / n).max(0.0))
        .collect();
    Moments { n, mean, m2 }
}

/// Per-column count, mean and sum of squared deviations of a set of rows, taken per
/// cache-sized chunk (in f64, shifted by the chunk's first row) and merged chunk by chunk
/// (Chan et al.: no cancellation across chunks), in an order fixed by the chunk index.
#[derive(Clone, Debug)]
struct Moments {
    n: f64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl Moments {
    /// One pass of shifted sums (shift = the first row, so no cancellation for data far from
    /// 0): `mean = shift + S1/n`, `M2 = S2 - S1^2/n`.
    fn of_rows<T: WithDType>(x: &[T], c: usize) -> Self {
        x86_dispatch!(moments_portable, moments_avx512, (x, c))
    }

    fn merge(parts: Vec<Moments>) -> Self {
        let mut it = parts.into_iter();
        let mut acc = it.next().expect("at least one chunk");
        for p in it {
            let n = acc.n + p.n;
            for j in 0..acc.mean.len() {
                let d = p.mean[j] - acc.mean[j];
                acc.mean[j] += d * p.n / n;
                acc.m2[j] += p.m2[j] + d * d * acc.n * p.n / n;
            }
            acc.n = n;
        }
        acc
    }

    /// The batch norm of these statistics (biased variance) as `x * scale + shift`.
    fn scale_shift<T: WithDType>(&self, gamma: &[T], beta: &[T], eps: f64) -> (Vec<T>, Vec<T>) {
        let var: Vec<f64> = self.m2.iter().map(|v| v / self.n).collect();
        bn_affine(&self.mean, &var, gamma, beta, eps)
    }
}

/// A batch norm with statistics `mean`, `var` as `x * scale + shift`, computed exactly as
/// [`BnAct`] does (in f64, then cast) so that both give the same floats.
fn bn_affine<T: WithDType>(
    mean: &[f64],
    var: &[f64],
    gamma: &[T],
    beta: &[T],
    eps: f64,
) -> (Vec<T>, Vec<T>) {
    let mut scale = Vec::with_capacity(gamma.len());
    let mut shift = Vec::with_capacity(gamma.len());
    for j in 0..gamma.len() {
        let inv = 1.0 / (var[j] + eps).sqrt();
        let s = inv * gamma[j].to_f64();
        scale.push(T::from_f64(s));
        shift.push(T::from_f64(beta[j].to_f64() - mean[j] * s));
    }
    (scale, shift)
}

/// `dst [rows, out] = x [rows, in] W^T` for `w [out, in]` (row-major), on the calling thread:
/// the callers run many of these in parallel, one per chunk of rows.
fn matmul_wt<T: WithDType>(x: &[T], c_in: usize, w: &[T], c_out: usize, dst: &mut [T]) {
    let rows = x.len() / c_in;
    assert!(x.len() == rows * c_in && w.len() == c_out * c_in && dst.len() == rows * c_out);
    // SAFETY: the asserts above bound every access of the strided views; T is f32 or f64 (the
    // callers dispatch on the dtype), which gemm supports.
    unsafe {
        gemm::gemm(
            rows,
            c_out,
            c_in,
            dst.as_mut_ptr(),
            1,
            c_out as isize,
            false,
            x.as_ptr(),
            1,
            c_in as isize,
            w.as_ptr(),
            c_in as isize,
            1,
            T::from_f64(0.0),
            T::from_f64(1.0),
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// A scratch slice of `n` elements, grown (never shrunk) on demand; callers overwrite it.
fn scratch<T: WithDType>(v: &mut Vec<T>, n: usize) -> &mut [T] {
    if v.len() < n {
        v.resize(n, T::zero());
    }
    &mut v[..n]
}

/// The first layer of a set_conv applied per point (`x [N, c]`), its per-centre correction
/// (`corr [M, c]`) and the neighbour lists (`idx [M*k]`): `z1[m*k + j] = x[idx[m*k + j]] - corr[m]`.
#[derive(Clone, Copy)]
struct FirstLayer<'a, T> {
    x: &'a [T],
    corr: &'a [T],
    c: usize,
    idx: &'a [u32],
    k: usize,
}

impl<T: WithDType> FirstLayer<'_, T> {
    /// Writes `z1` of centres `m0..`, or with `affine` `relu(z1 * scale + shift)` (the batch
    /// norm + ReLU of [`BnAct`], same floats), into `out` (whole centres of `k * c`).
    fn gather(&self, m0: usize, affine: Option<(&[T], &[T])>, out: &mut [T]) {
        x86_dispatch!(gather_portable, gather_avx512, (*self, m0, affine, out))
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gather_avx512<T: WithDType>(
    first: FirstLayer<'_, T>,
    m0: usize,
    affine: Option<(&[T], &[T])>,
    out: &mut [T],
) {
    gather_portable(first, m0, affine, out)
}

#[inline(always)]
fn gather_portable<T: WithDType>(
    first: FirstLayer<'_, T>,
    m0: usize,
    affine: Option<(&[T], &[T])>,
    out: &mut [T],
) {
    let FirstLayer { x, corr, c, idx, k } = first;
    let zero = T::zero();
    for (mi, o) in out.chunks_mut(k * c).enumerate() {
        let m = m0 + mi;
        let cr = &corr[m * c..(m + 1) * c];
        for (j, orow) in o.chunks_mut(c).enumerate() {
            let src = idx[m * k + j] as usize;
            let xr = &x[src * c..(src + 1) * c];
            // zipped loops (no bounds checks, branch-free): vectorised
            match affine {
                None => {
                    for ((o, a), b) in orow.iter_mut().zip(xr).zip(cr) {
                        *o = *a - *b;
                    }
                }
                Some((s, t)) => {
                    let row = orow.iter_mut().zip(xr).zip(cr);
                    for (((o, a), b), (s, t)) in row.zip(s.iter().zip(t)) {
                        let v = (*a - *b) * *s + *t;
                        *o = if v < zero { zero } else { v };
                    }
                }
            }
        }
    }
}

/// `out = relu(z * scale + shift)` row by row (the batch norm + ReLU of [`BnAct`]).
fn affine_relu<T: WithDType>(z: &[T], scale: &[T], shift: &[T], out: &mut [T]) {
    x86_dispatch!(
        affine_relu_portable,
        affine_relu_avx512,
        (z, scale, shift, out)
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn affine_relu_avx512<T: WithDType>(z: &[T], scale: &[T], shift: &[T], out: &mut [T]) {
    affine_relu_portable(z, scale, shift, out)
}

#[inline(always)]
fn affine_relu_portable<T: WithDType>(z: &[T], scale: &[T], shift: &[T], out: &mut [T]) {
    let c = scale.len();
    let zero = T::zero();
    for (orow, zrow) in out.chunks_mut(c).zip(z.chunks(c)) {
        for (((o, v), s), t) in orow.iter_mut().zip(zrow).zip(scale).zip(shift) {
            let y = *v * *s + *t;
            *o = if y < zero { zero } else { y };
        }
    }
}

/// Per centre (groups of `k` rows of `z [.., c]`): the column maxima, then the column minima,
/// into `e` (`2c` per centre).
fn group_extremes<T: WithDType>(z: &[T], k: usize, c: usize, e: &mut [T]) {
    x86_dispatch!(group_extremes_portable, group_extremes_avx512, (z, k, c, e))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn group_extremes_avx512<T: WithDType>(z: &[T], k: usize, c: usize, e: &mut [T]) {
    group_extremes_portable(z, k, c, e)
}

#[inline(always)]
fn group_extremes_portable<T: WithDType>(z: &[T], k: usize, c: usize, e: &mut [T]) {
    for (grp, er) in z.chunks_exact(k * c).zip(e.chunks_exact_mut(2 * c)) {
        let (mx, mn) = er.split_at_mut(c);
        mx.copy_from_slice(&grp[..c]);
        mn.copy_from_slice(&grp[..c]);
        for row in grp.chunks_exact(c).skip(1) {
            // zipped (no bounds checks) and branch-free selects: vector max/min
            for ((v, hi), lo) in row.iter().zip(mx.iter_mut()).zip(mn.iter_mut()) {
                *hi = if *v > *hi { *v } else { *hi };
                *lo = if *v < *lo { *v } else { *lo };
            }
        }
    }
}

/// `out = relu(s * z + t)` at the maximum over the group's rows: `relu(s z + t)` is
/// non-decreasing in `z` for `s >= 0` and non-increasing for `s < 0`, so that is
/// `relu(s max z + t)` or `relu(s min z + t)`, exactly in floating point too.
fn finish_extremes<T: WithDType>(e: &[T], scale: &[T], shift: &[T], out: &mut [T]) {
    let c = scale.len();
    let zero = T::zero();
    for (o, er) in out.chunks_exact_mut(c).zip(e.chunks_exact(2 * c)) {
        let (mx, mn) = er.split_at(c);
        for q in 0..c {
            let z = if scale[q] >= zero { mx[q] } else { mn[q] };
            let v = z * scale[q] + shift[q];
            o[q] = if v < zero { zero } else { v };
        }
    }
}

/// One layer of a set_conv's MLP for [`set_conv_inference`]: 1x1 convolution weight
/// `[out, in]` (the first layer's is applied per point by the caller) and its batch norm.
pub struct InferenceLayer<'a> {
    pub weight: &'a Tensor,
    pub gamma: &'a Tensor,
    pub beta: &'a Tensor,
    /// Mode::Eval: the running `(mean, variance)`; `None` (Mode::EvalInputStats): the batch
    /// statistics of the layer's input.
    pub running: Option<(Vec<f64>, Vec<f64>)>,
}

/// Inference paths of a set_conv with batch norm + ReLU after every layer:
/// `max_j relu(bn_L(W_L ... relu(bn_1(x[idx_mj] - corr_m))))`, no autograd.
///
/// `per_point [N, C1]` is the first layer applied per point, `corr [M, C1]` its per-centre
/// correction. Work goes chunk by chunk (whole centres, rows that stay in a core's L2, one
/// single-threaded matmul per chunk and layer, chunks in parallel); no `[M*k, C]` tensor is
/// written for the first and the last layer, whose rows are reduced at once to the per-centre
/// maximum *and* minimum (see [`finish_extremes`]: exact whatever the sign of the batch-norm
/// weight).
/// - Running estimates (Mode::Eval): every normalisation is known up front, so each chunk goes
///   through all layers in one pass.
/// - Batch statistics (Mode::EvalInputStats): a layer must be complete before it can be
///   normalised. The first layer's statistics come from a gather pass that only reads; the
///   middle layers (3-layer MLPs) are written once in full, their statistics taken per chunk
///   while in cache; the last layer's statistics are gathered with its extremes.
///
/// Either all layers have running estimates or none. Chunks have a size fixed by the shapes
/// (not the thread count) and statistics are merged in chunk order, so the result does not
/// depend on the scheduling.
pub fn set_conv_inference(
    per_point: &Tensor,
    corr: &Tensor,
    idx: &[u32],
    k: usize,
    layers: &[InferenceLayer<'_>],
    eps: f64,
) -> Result<Tensor> {
    let (n, c1) = per_point.dims2()?;
    let (m, c1b) = corr.dims2()?;
    if c1 != c1b || k == 0 || m * k != idx.len() || layers.is_empty() {
        bail!(
            "set-conv-inference: shapes [{n},{c1}] / [{m},{c1b}] do not fit {} indices with k={k} and {} layers",
            idx.len(),
            layers.len()
        );
    }
    if let Some(bad) = idx.iter().find(|&&i| i as usize >= n) {
        bail!("set-conv-inference: index {bad} out of range for {n} points");
    }
    let mut c_in = c1;
    for (i, l) in layers.iter().enumerate() {
        let (o, ci) = l.weight.dims2()?;
        if i == 0 {
            if o != c1 {
                bail!("set-conv-inference: first layer has {o} outputs, per-point rows {c1}");
            }
        } else if ci != c_in {
            bail!(
                "set-conv-inference: layer {} takes {ci} channels, gets {c_in}",
                i + 1
            );
        }
        if l.gamma.elem_count() != o || l.beta.elem_count() != o {
            bail!(
                "set-conv-inference: layer {} has {o} channels but a batch norm of {}",
                i + 1,
                l.gamma.elem_count()
            );
        }
        if let Some((mean, var)) = &l.running
            && (mean.len() != o || var.len() != o)
        {
            bail!(
                "set-conv-inference: layer {} has {o} channels but running estimates of {}",
                i + 1,
                mean.len()
            );
        }
        c_in = o;
    }
    let running = layers.iter().filter(|l| l.running.is_some()).count();
    if running != 0 && running != layers.len() {
        bail!(
            "set-conv-inference: running estimates for {running} of {} layers",
            layers.len()
        );
    }
    let dev = per_point.device().clone();
    macro_rules! go {
        ($t:ty) => {{
            let vec = |t: &Tensor| -> Result<Vec<$t>> { t.flatten_all()?.to_vec1::<$t>() };
            let data = layers
                .iter()
                .map(|l| {
                    Ok(LayerData {
                        w: vec(l.weight)?,
                        c_out: l.weight.dim(0)?,
                        gamma: vec(l.gamma)?,
                        beta: vec(l.beta)?,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            let pp = per_point.contiguous()?;
            let cc = corr.contiguous()?;
            let (sp, lp) = pp.storage_and_layout();
            let (sc, lc) = cc.storage_and_layout();
            let (Storage::Cpu(sp), Storage::Cpu(sc)) = (&*sp, &*sc) else {
                bail!("set-conv-inference runs on the CPU only")
            };
            let first = FirstLayer {
                x: contiguous(sp, lp, "set-conv-inference")?,
                corr: contiguous(sc, lc, "set-conv-inference")?,
                c: c1,
                idx,
                k,
            };
            let out = if running == 0 {
                input_stats_impl::<$t>(first, &data, eps)
            } else {
                let affines: Vec<(Vec<$t>, Vec<$t>)> = layers
                    .iter()
                    .zip(&data)
                    .map(|(l, d)| {
                        let (mean, var) = l.running.as_ref().expect("checked above");
                        bn_affine(mean, var, &d.gamma, &d.beta, eps)
                    })
                    .collect();
                running_impl::<$t>(first, &data, &affines)
            };
            Tensor::from_vec(out, (m, c_in), &dev)
        }};
    }
    match per_point.dtype() {
        candle_core::DType::F32 => go!(f32),
        candle_core::DType::F64 => go!(f64),
        d => bail!("set-conv-inference: unsupported dtype {d:?}"),
    }
}

/// Elements of the widest layer per chunk of rows (256 KiB of f32: the chunk's input and output
/// stay in a core's L2 between the gather, the matmul and the statistics).
const CHUNK_ELEMS: usize = 1 << 16;

/// A layer's weight `[c_out * in]` (unused for the first) and batch-norm parameters.
struct LayerData<T> {
    w: Vec<T>,
    c_out: usize,
    gamma: Vec<T>,
    beta: Vec<T>,
}

/// Per-thread buffers of one chunk: a layer's input rows, its pre-activation rows and the
/// per-centre extremes.
struct Scratch<T> {
    a: Vec<T>,
    z: Vec<T>,
    e: Vec<T>,
}

impl<T> Scratch<T> {
    fn new() -> Self {
        Self {
            a: Vec::new(),
            z: Vec::new(),
            e: Vec::new(),
        }
    }
}

/// Centres per chunk: whole centres of about [`CHUNK_ELEMS`] of the widest layer, and at least
/// 8 chunks when there are enough centres.
fn centres_per_chunk<T>(m: usize, k: usize, layers: &[LayerData<T>]) -> usize {
    let widest = layers.iter().map(|l| l.c_out).max().unwrap_or(1);
    (CHUNK_ELEMS / (k * widest))
        .max(1)
        .min(m.div_ceil(8).max(1))
}

/// Mode::Eval: every chunk through all layers in one pass.
fn running_impl<T: WithDType>(
    first: FirstLayer<'_, T>,
    layers: &[LayerData<T>],
    affines: &[(Vec<T>, Vec<T>)],
) -> Vec<T> {
    let k = first.k;
    let m = first.idx.len() / k;
    let c_last = layers.last().map(|l| l.c_out).unwrap_or(0);
    let mut out = output::<T>(m * c_last);
    if m == 0 {
        return out;
    }
    let cm = centres_per_chunk(m, k, layers);
    let (s_last, t_last) = affines.last().expect("at least one layer");
    out.par_chunks_mut(cm * c_last)
        .enumerate()
        .for_each_init(Scratch::new, |scr, (ci, o)| {
            let (m0, mc) = (ci * cm, o.len() / c_last);
            let Scratch { a, z, e } = scr;
            if layers.len() == 1 {
                first.gather(m0, None, scratch(z, mc * k * c_last));
            } else {
                let mut c_in = first.c;
                first.gather(
                    m0,
                    Some((&affines[0].0, &affines[0].1)),
                    scratch(a, mc * k * c_in),
                );
                for (i, l) in layers.iter().enumerate().skip(1) {
                    let zc = scratch(z, mc * k * l.c_out);
                    matmul_wt(&a[..mc * k * c_in], c_in, &l.w, l.c_out, zc);
                    if i + 1 < layers.len() {
                        let (s, t) = &affines[i];
                        affine_relu(zc, s, t, scratch(a, mc * k * l.c_out));
                    }
                    c_in = l.c_out;
                }
            }
            let ec = scratch(e, mc * 2 * c_last);
            group_extremes(&z[..mc * k * c_last], k, c_last, ec);
            finish_extremes(ec, s_last, t_last, o);
        });
    out
}

/// Mode::EvalInputStats (see [`set_conv_inference`]).
fn input_stats_impl<T: WithDType>(
    first: FirstLayer<'_, T>,
    layers: &[LayerData<T>],
    eps: f64,
) -> Vec<T> {
    let (c1, k) = (first.c, first.k);
    let m = first.idx.len() / k;
    if m == 0 {
        return Vec::new();
    }
    let cm = centres_per_chunk(m, k, layers);
    let l1 = &layers[0];
    if layers.len() == 1 {
        // one layer: the statistics and the extremes of z1 in the same gather pass
        return last_layer(m, k, cm, c1, l1, eps, |m0, mc, z: &mut Vec<T>, _| {
            first.gather(m0, None, scratch(z, mc * k * c1));
        });
    }
    // statistics of the first layer: a gather pass that writes nothing outside its chunk
    let starts: Vec<usize> = (0..m).step_by(cm).collect();
    let parts: Vec<Moments> = starts
        .par_iter()
        .map_init(Vec::new, |buf, &m0| {
            let mc = cm.min(m - m0);
            let z = scratch(buf, mc * k * c1);
            first.gather(m0, None, z);
            Moments::of_rows(z, c1)
        })
        .collect();
    let mut affine = Moments::merge(parts).scale_shift(&l1.gamma, &l1.beta, eps);
    // the previous layer's pre-activation in full `[M*k, c]` (None: the first layer, gathered)
    let mut prev: Option<(Vec<T>, usize)> = None;
    // Writes the normalised input of the next layer for centres m0..m0+mc into `a`; returns
    // its channel count.
    fn input<T: WithDType>(
        prev: &Option<(Vec<T>, usize)>,
        first: FirstLayer<'_, T>,
        affine: &(Vec<T>, Vec<T>),
        m0: usize,
        mc: usize,
        a: &mut Vec<T>,
    ) -> usize {
        let (c1, k) = (first.c, first.k);
        match prev {
            None => {
                first.gather(m0, Some((&affine.0, &affine.1)), scratch(a, mc * k * c1));
                c1
            }
            Some((z, c)) => {
                let a = scratch(a, mc * k * c);
                affine_relu(&z[m0 * k * c..(m0 + mc) * k * c], &affine.0, &affine.1, a);
                *c
            }
        }
    }
    let (last, middle) = layers[1..].split_last().expect("two layers or more");
    for l in middle {
        let c_out = l.c_out;
        let mut z = output::<T>(m * k * c_out);
        let parts: Vec<Moments> = z
            .par_chunks_mut(cm * k * c_out)
            .enumerate()
            .map_init(Vec::new, |a, (ci, zc)| {
                let mc = zc.len() / (k * c_out);
                let c_in = input(&prev, first, &affine, ci * cm, mc, a);
                matmul_wt(&a[..mc * k * c_in], c_in, &l.w, c_out, zc);
                Moments::of_rows(zc, c_out)
            })
            .collect();
        affine = Moments::merge(parts).scale_shift(&l.gamma, &l.beta, eps);
        prev = Some((z, c_out));
    }
    let c_last = last.c_out;
    last_layer(
        m,
        k,
        cm,
        c_last,
        last,
        eps,
        |m0, mc, z: &mut Vec<T>, a: &mut Vec<T>| {
            let c_in = input(&prev, first, &affine, m0, mc, a);
            matmul_wt(
                &a[..mc * k * c_in],
                c_in,
                &last.w,
                c_last,
                scratch(z, mc * k * c_last),
            );
        },
    )
}

/// The last layer with batch statistics: `fill(m0, mc, z, a)` leaves the pre-activation of
/// centres `m0..m0+mc` in `z` (`a`: scratch for its input); each chunk is reduced to its column
/// statistics and per-centre extremes, then [`finish_extremes`].
fn last_layer<T: WithDType>(
    m: usize,
    k: usize,
    cm: usize,
    c: usize,
    layer: &LayerData<T>,
    eps: f64,
    fill: impl Fn(usize, usize, &mut Vec<T>, &mut Vec<T>) + Sync,
) -> Vec<T> {
    let mut ext = output::<T>(m * 2 * c);
    let parts: Vec<Moments> = ext
        .par_chunks_mut(cm * 2 * c)
        .enumerate()
        .map_init(Scratch::new, |scr, (ci, e)| {
            let mc = e.len() / (2 * c);
            fill(ci * cm, mc, &mut scr.z, &mut scr.a);
            let z = &scr.z[..mc * k * c];
            group_extremes(z, k, c, e);
            Moments::of_rows(z, c)
        })
        .collect();
    let (s, t) = Moments::merge(parts).scale_shift(&layer.gamma, &layer.beta, eps);
    let mut out = output::<T>(m * c);
    out.par_chunks_mut(64 * c)
        .zip(ext.par_chunks(64 * 2 * c))
        .for_each(|(o, e)| finish_extremes(e, &s, &t, o));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn num_grad(f: &dyn Fn(&Tensor) -> Result<f64>, x: &Tensor) -> Result<Vec<f64>> {
        let v = x.flatten_all()?.to_vec1::<f64>()?;
        let mut out = Vec::new();
        for i in 0..v.len() {
            let mut p = v.clone();
            p[i] += 1e-6;
            let mut m = v.clone();
            m[i] -= 1e-6;
            let fp = f(&Tensor::from_vec(p, x.shape(), &Device::Cpu)?)?;
            let fm = f(&Tensor::from_vec(m, x.shape(), &Device::Cpu)?)?;
            out.push((fp - fm) / 2e-6);
        }
        Ok(out)
    }

    #[test]
    fn bn_act_train_matches_unfused_and_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let xs: Vec<f64> = (0..40)
            .map(|i| ((i * 37 % 17) as f64 - 8.0) * 0.3)
            .collect();
        let x = Var::from_vec(xs, (10, 4), &dev)?;
        let gamma = Var::from_vec(vec![1.0, -0.5, 2.0, 0.7], 4, &dev)?;
        let beta = Var::from_vec(vec![0.1, 0.0, -0.3, 0.2], 4, &dev)?;
        let w = Tensor::from_vec(
            (0..40).map(|i| (i as f64 * 0.77).sin()).collect::<Vec<_>>(),
            (10, 4),
            &dev,
        )?;
        let fused = |x: &Tensor, g: &Tensor, b: &Tensor| -> Result<Tensor> {
            let (mean, var) = column_stats(x)?;
            let inv = var.iter().map(|v| 1.0 / (v + 1e-5).sqrt()).collect();
            x.apply_op3(
                g,
                b,
                BnAct {
                    mean: Arc::new(mean),
                    inv: Arc::new(inv),
                    relu: true,
                    batch_stats: true,
                },
            )
        };
        let unfused = |x: &Tensor| -> Result<Tensor> {
            let mean = x.mean_keepdim(0)?;
            let xc = x.broadcast_sub(&mean)?;
            let var = xc.sqr()?.mean_keepdim(0)?;
            xc.broadcast_div(&(var + 1e-5)?.sqrt()?)?
                .broadcast_mul(gamma.as_tensor())?
                .broadcast_add(beta.as_tensor())?
                .relu()
        };
        let y = fused(x.as_tensor(), gamma.as_tensor(), beta.as_tensor())?;
        let yr = unfused(x.as_tensor())?;
        let diff = (&y - &yr)?.abs()?.max_all()?.to_scalar::<f64>()?;
        assert!(diff < 1e-12, "forward differs by {diff}");
        let grads = (&y * &w)?.sum_all()?.backward()?;
        let loss = |xx: &Tensor| -> Result<f64> {
            (fused(xx, gamma.as_tensor(), beta.as_tensor())? * &w)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let ng = num_grad(&loss, x.as_tensor())?;
        let ag = grads
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()?
            .to_vec1::<f64>()?;
        for (a, n) in ag.iter().zip(&ng) {
            assert!((a - n).abs() < 1e-5, "dx {a} vs {n}");
        }
        let lg = |gg: &Tensor| -> Result<f64> {
            (fused(x.as_tensor(), gg, beta.as_tensor())? * &w)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let ng = num_grad(&lg, gamma.as_tensor())?;
        let ag = grads.get(gamma.as_tensor()).unwrap().to_vec1::<f64>()?;
        for (a, n) in ag.iter().zip(&ng) {
            assert!((a - n).abs() < 1e-5, "dgamma {a} vs {n}");
        }
        let lb = |bb: &Tensor| -> Result<f64> {
            (fused(x.as_tensor(), gamma.as_tensor(), bb)? * &w)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let ng = num_grad(&lb, beta.as_tensor())?;
        let ag = grads.get(beta.as_tensor()).unwrap().to_vec1::<f64>()?;
        for (a, n) in ag.iter().zip(&ng) {
            assert!((a - n).abs() < 1e-5, "dbeta {a} vs {n}");
        }
        Ok(())
    }

    #[test]
    fn gather_sub_and_bias_add_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_vec(
            (0..15).map(|i| i as f64 * 0.1).collect::<Vec<_>>(),
            (5, 3),
            &dev,
        )?;
        let corr = Var::from_vec(
            (0..6).map(|i| i as f64 * -0.2).collect::<Vec<_>>(),
            (2, 3),
            &dev,
        )?;
        let idx = vec![0u32, 4, 4, 1, 2, 0];
        let op = GatherSub {
            inverse: Arc::new(InverseIndex::new(&idx, 5)),
            idx: Arc::new(idx.clone()),
            k: 3,
        };
        let y = x.as_tensor().apply_op2(corr.as_tensor(), op)?;
        let it = Tensor::from_vec(idx, 6, &dev)?;
        let yr = x
            .as_tensor()
            .index_select(&it, 0)?
            .reshape((2, 3, 3))?
            .broadcast_sub(&corr.as_tensor().unsqueeze(1)?)?
            .reshape((6, 3))?;
        assert_eq!(y.to_vec2::<f64>()?, yr.to_vec2::<f64>()?);
        let w = Tensor::from_vec(
            (0..18).map(|i| (i as f64).cos()).collect::<Vec<_>>(),
            (6, 3),
            &dev,
        )?;
        let g1 = (&y * &w)?.sum_all()?.backward()?;
        let g2 = (&yr * &w)?.sum_all()?.backward()?;
        for v in [x.as_tensor(), corr.as_tensor()] {
            let a = g1.get(v).unwrap().to_vec2::<f64>()?;
            let b = g2.get(v).unwrap().to_vec2::<f64>()?;
            for (ra, rb) in a.iter().zip(&b) {
                for (p, q) in ra.iter().zip(rb) {
                    assert!((p - q).abs() < 1e-12);
                }
            }
        }
        let b = Var::from_vec(vec![1.0, 2.0, 3.0], 3, &dev)?;
        let y = x
            .as_tensor()
            .apply_op2(b.as_tensor(), BiasAdd { relu: false })?;
        assert_eq!(
            y.to_vec2::<f64>()?,
            x.as_tensor()
                .broadcast_add(b.as_tensor())?
                .to_vec2::<f64>()?
        );
        let g = (y * &w.narrow(0, 0, 5)?)?.sum_all()?.backward()?;
        let db = g.get(b.as_tensor()).unwrap().to_vec1::<f64>()?;
        let expect = w.narrow(0, 0, 5)?.sum(0)?.to_vec1::<f64>()?;
        for (p, q) in db.iter().zip(&expect) {
            assert!((p - q).abs() < 1e-12);
        }
        Ok(())
    }

    /// The AVX-512 copies (taken on this machine when it has AVX-512) and the portable code
    /// give the same floats.
    #[test]
    fn dispatched_kernels_equal_the_portable_ones() {
        let (n, c, k, m) = (50usize, 24usize, 5usize, 7usize);
        let val = |i: usize| ((i * 7919 % 1013) as f32 / 1013.0 - 0.4) * 3.0;
        let x: Vec<f32> = (0..n * c).map(val).collect();
        let corr: Vec<f32> = (0..m * c).map(|i| val(i + 77)).collect();
        let idx: Vec<u32> = (0..m * k).map(|i| (i * 31 % n) as u32).collect();
        let s: Vec<f32> = (0..c).map(|i| val(i + 5) - 0.3).collect();
        let t: Vec<f32> = (0..c).map(|i| val(i + 9)).collect();
        let first = FirstLayer {
            x: &x,
            corr: &corr,
            c,
            idx: &idx,
            k,
        };
        for affine in [None, Some((&s[..], &t[..]))] {
            let mut a = vec![0f32; m * k * c];
            let mut b = vec![0f32; m * k * c];
            first.gather(0, affine, &mut a);
            gather_portable(first, 0, affine, &mut b);
            assert_eq!(a, b);
        }
        let mut z = vec![0f32; m * k * c];
        first.gather(0, None, &mut z);
        let (ma, mb) = (Moments::of_rows(&z, c), moments_portable(&z, c));
        assert_eq!((ma.mean, ma.m2), (mb.mean, mb.m2));
        let (mut a, mut b) = (vec![0f32; z.len()], vec![0f32; z.len()]);
        affine_relu(&z, &s, &t, &mut a);
        affine_relu_portable(&z, &s, &t, &mut b);
        assert_eq!(a, b);
        let (mut a, mut b) = (vec![0f32; m * 2 * c], vec![0f32; m * 2 * c]);
        group_extremes(&z, k, c, &mut a);
        group_extremes_portable(&z, k, c, &mut b);
        assert_eq!(a, b);
        // and the extremes are the column maxima and minima
        for mi in 0..m {
            for q in 0..c {
                let col = (0..k).map(|j| z[(mi * k + j) * c + q]);
                assert_eq!(a[mi * 2 * c + q], col.clone().fold(f32::MIN, f32::max));
                assert_eq!(a[mi * 2 * c + c + q], col.fold(f32::MAX, f32::min));
            }
        }
    }
}
