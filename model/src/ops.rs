//! Custom candle ops for the grouped max of set_conv.
//!
//! candle's `max` over a middle dimension is slow on CPU and its backward gives the whole gradient
//! to every tied element; `gather` + `max` also materialises K copies of the features. These ops
//! take the maximum over groups of K rows in one pass and route the gradient to the *first*
//! maximum only (as PyTorch's `max` does).

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType, bail,
};
use rayon::prelude::*;
use std::sync::Arc;

use crate::fused::contiguous;

/// Writes the column-wise maximum of `rows` of `x` (`[_, c]`) into `out_val`; with `arg`, also
/// the row of the first maximum of every column.
#[inline]
fn first_max_rows<T: WithDType + PartialOrd>(
    x: &[T],
    c: usize,
    rows: impl Iterator<Item = usize>,
    out_val: &mut [T],
    mut arg: Option<&mut [u32]>,
) {
    let mut first = true;
    for r in rows {
        let row = &x[r * c..(r + 1) * c];
        if first {
            out_val.copy_from_slice(row);
            if let Some(a) = arg.as_deref_mut() {
                a.fill(r as u32);
            }
            first = false;
            continue;
        }
        match arg.as_deref_mut() {
            Some(a) => {
                for j in 0..c {
                    if row[j] > out_val[j] {
                        out_val[j] = row[j];
                        a[j] = r as u32;
                    }
                }
            }
            None => {
                // zipped (no bounds checks) and a branch-free select: vector max
                for (o, v) in out_val.iter_mut().zip(row) {
                    *o = if *v > *o { *v } else { *o };
                }
            }
        }
    }
}

/// Maximum over consecutive groups of `k` rows: `[M*k, C] -> [M, C]`.
#[derive(Clone, Copy, Debug)]
pub struct GroupMax {
    pub k: usize,
}

fn group_max_fwd<T: WithDType + PartialOrd>(x: &[T], c: usize, k: usize) -> Vec<T> {
    let m = x.len() / (c * k);
    let mut out = vec![T::zero(); m * c];
    out.par_chunks_mut(c)
        .enumerate()
        .with_min_len(16)
        .for_each(|(i, o)| first_max_rows(x, c, i * k..(i + 1) * k, o, None));
    out
}

fn group_max_argmax<T: WithDType + PartialOrd>(x: &[T], c: usize, k: usize) -> Vec<u32> {
    let m = x.len() / (c * k);
    let mut arg = vec![0u32; m * c];
    arg.par_chunks_mut(c)
        .enumerate()
        .with_min_len(16)
        .for_each(|(i, a)| {
            let mut v = vec![T::zero(); c];
            first_max_rows(x, c, i * k..(i + 1) * k, &mut v, Some(a));
        });
    arg
}

impl CustomOp1 for GroupMax {
    fn name(&self) -> &'static str {
        "group-max"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (r, c) = l.shape().dims2()?;
        if self.k == 0 || !r.is_multiple_of(self.k) {
            bail!("group-max: {r} rows are not a multiple of k={}", self.k);
        }
        let m = r / self.k;
        let out = match s {
            CpuStorage::F32(_) => CpuStorage::F32(group_max_fwd(
                contiguous::<f32>(s, l, "group-max")?,
                c,
                self.k,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(group_max_fwd(
                contiguous::<f64>(s, l, "group-max")?,
                c,
                self.k,
            )),
            _ => bail!("group-max: only f32 and f64 are supported"),
        };
        Ok((out, Shape::from((m, c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g = arg.apply_op2_no_bwd(&grad_res.contiguous()?, &GroupMaxBwd { k: self.k })?;
        Ok(Some(g))
    }
}

/// Backward of [`GroupMax`]: `(x [M*k, C], grad [M, C]) -> grad_x` with the gradient at the first
/// maximum of each group and column.
struct GroupMaxBwd {
    k: usize,
}

fn group_max_bwd<T: WithDType + PartialOrd>(x: &[T], g: &[T], c: usize, k: usize) -> Vec<T> {
    let arg = group_max_argmax(x, c, k);
    let mut out = vec![T::zero(); x.len()];
    // Each group owns k consecutive rows: scatter group by group in parallel.
    out.par_chunks_mut(k * c)
        .enumerate()
        .with_min_len(16)
        .for_each(|(i, o)| {
            for j in 0..c {
                let r = arg[i * c + j] as usize - i * k;
                o[r * c + j] = g[i * c + j];
            }
        });
    out
}

impl CustomOp2 for GroupMaxBwd {
    fn name(&self) -> &'static str {
        "group-max-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c) = l1.shape().dims2()?;
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(group_max_bwd(
                contiguous::<f32>(s1, l1, "group-max-bwd")?,
                contiguous::<f32>(s2, l2, "group-max-bwd")?,
                c,
                self.k,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(group_max_bwd(
                contiguous::<f64>(s1, l1, "group-max-bwd")?,
                contiguous::<f64>(s2, l2, "group-max-bwd")?,
                c,
                self.k,
            )),
            _ => bail!("group-max-bwd: only f32 and f64 are supported"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// Fused gather + max: `out[m, c] = max_j x[idx[m*k + j], c]` for `x [N, C]`: the max of a
/// set_conv whose only layer was applied per point before grouping, without K copies.
#[derive(Clone, Debug)]
pub struct GatherMax {
    pub idx: Arc<Vec<u32>>,
    pub k: usize,
}

fn gather_max_fwd<T: WithDType + PartialOrd>(x: &[T], c: usize, idx: &[u32], k: usize) -> Vec<T> {
    let m = idx.len() / k;
    let mut out = vec![T::zero(); m * c];
    out.par_chunks_mut(c)
        .enumerate()
        .with_min_len(16)
        .for_each(|(i, o)| {
            first_max_rows(
                x,
                c,
                idx[i * k..(i + 1) * k].iter().map(|&r| r as usize),
                o,
                None,
            )
        });
    out
}

fn gather_max_bwd<T: WithDType + PartialOrd>(
    x: &[T],
    g: &[T],
    c: usize,
    idx: &[u32],
    k: usize,
) -> Vec<T> {
    let m = idx.len() / k;
    let mut arg = vec![0u32; m * c];
    arg.par_chunks_mut(c)
        .enumerate()
        .with_min_len(16)
        .for_each(|(i, a)| {
            let mut v = vec![T::zero(); c];
            first_max_rows(
                x,
                c,
                idx[i * k..(i + 1) * k].iter().map(|&r| r as usize),
                &mut v,
                Some(a),
            );
        });
    let mut out = vec![T::zero(); x.len()];
    // Scatter-add by column blocks so that threads never write the same element.
    let n = x.len() / c.max(1);
    let threads = rayon::current_num_threads().max(1);
    let block = c.div_ceil(threads).max(1);
    let col_blocks: Vec<(usize, usize)> = (0..c)
        .step_by(block)
        .map(|s| (s, (s + block).min(c)))
        .collect();
    let parts: Vec<Vec<T>> = col_blocks
        .par_iter()
        .map(|&(s, e)| {
            let w = e - s;
            let mut part = vec![T::zero(); n * w];
            for i in 0..m {
                for j in s..e {
                    let r = arg[i * c + j] as usize;
                    part[r * w + (j - s)] += g[i * c + j];
                }
            }
            part
        })
        .collect();
    for (&(s, e), part) in col_blocks.iter().zip(parts) {
        let w = e - s;
        for r in 0..n {
            out[r * c + s..r * c + e].copy_from_slice(&part[r * w..(r + 1) * w]);
        }
    }
    out
}

impl CustomOp1 for GatherMax {
    fn name(&self) -> &'static str {
        "gather-max"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c) = l.shape().dims2()?;
        if self.k == 0 || !self.idx.len().is_multiple_of(self.k) {
            bail!(
                "gather-max: {} indices are not a multiple of k={}",
                self.idx.len(),
                self.k
            );
        }
        if let Some(bad) = self.idx.iter().find(|&&i| i as usize >= n) {
            bail!("gather-max: index {bad} out of range for {n} rows");
        }
        let m = self.idx.len() / self.k;
        let out = match s {
            CpuStorage::F32(_) => CpuStorage::F32(gather_max_fwd(
                contiguous::<f32>(s, l, "gather-max")?,
                c,
                &self.idx,
                self.k,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(gather_max_fwd(
                contiguous::<f64>(s, l, "gather-max")?,
                c,
                &self.idx,
                self.k,
            )),
            _ => bail!("gather-max: only f32 and f64 are supported"),
        };
        Ok((out, Shape::from((m, c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let op = GatherMaxBwd {
            idx: self.idx.clone(),
            k: self.k,
        };
        Ok(Some(arg.apply_op2_no_bwd(&grad_res.contiguous()?, &op)?))
    }
}

struct GatherMaxBwd {
    idx: Arc<Vec<u32>>,
    k: usize,
}

impl CustomOp2 for GatherMaxBwd {
    fn name(&self) -> &'static str {
        "gather-max-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c) = l1.shape().dims2()?;
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(gather_max_bwd(
                contiguous::<f32>(s1, l1, "gather-max-bwd")?,
                contiguous::<f32>(s2, l2, "gather-max-bwd")?,
                c,
                &self.idx,
                self.k,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(gather_max_bwd(
                contiguous::<f64>(s1, l1, "gather-max-bwd")?,
                contiguous::<f64>(s2, l2, "gather-max-bwd")?,
                c,
                &self.idx,
                self.k,
            )),
            _ => bail!("gather-max-bwd: only f32 and f64 are supported"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// `x [M*k, C] -> [M, C]`, maximum over each group of k rows (first maximum gets the gradient).
pub fn group_max(x: &Tensor, k: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(GroupMax { k })
}

/// `x [N, C]`, `idx` of `M*k` rows -> `[M, C]`, maximum over each group of gathered rows.
pub fn gather_max(x: &Tensor, idx: &Arc<Vec<u32>>, k: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(GatherMax {
        idx: idx.clone(),
        k,
    })
}

/// Column sums of a `[R, C]` matrix as `[1, C]` via a matmul with ones: candle's sum over the
/// first dimension is several times slower on CPU.
pub fn col_sum(x: &Tensor) -> Result<Tensor> {
    let r = x.dim(0)?;
    let ones = Tensor::ones((1, r), x.dtype(), x.device())?;
    ones.matmul(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn group_max_forward_and_first_max_gradient() -> Result<()> {
        let x = Var::from_vec(vec![1f64, 5., 3., 5., 2., 0., 7., 7.], (4, 2), &Device::Cpu)?;
        let y = group_max(x.as_tensor(), 2)?;
        assert_eq!(y.to_vec2::<f64>()?, vec![vec![3., 5.], vec![7., 7.]]);
        let grads = (y * Tensor::new(&[[1f64, 2.], [3., 4.]], &Device::Cpu)?)?
            .sum_all()?
            .backward()?;
        let g = grads.get(x.as_tensor()).unwrap().to_vec2::<f64>()?;
        // ties (5, 5) and (7 vs 0 / 7): only the first maximum receives the gradient
        assert_eq!(
            g,
            vec![vec![0., 2.], vec![1., 0.], vec![0., 0.], vec![3., 4.]]
        );
        Ok(())
    }

    #[test]
    fn gather_max_matches_index_select_max() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_vec(
            (0..30).map(|i| ((i * 7919) % 31) as f64).collect(),
            (10, 3),
            &dev,
        )?;
        let idx = Arc::new(vec![0u32, 3, 3, 9, 1, 2, 5, 5, 7, 8, 6, 4]);
        let y = gather_max(x.as_tensor(), &idx, 4)?;
        let it = Tensor::from_vec(idx.to_vec(), 12, &dev)?;
        let reference = x
            .as_tensor()
            .index_select(&it, 0)?
            .reshape((3, 4, 3))?
            .max(1)?;
        assert_eq!(y.to_vec2::<f64>()?, reference.to_vec2::<f64>()?);
        // gradient: sum of outputs -> each group's first maximum row gets 1 per column
        let grads = y.sum_all()?.backward()?;
        let g = grads.get(x.as_tensor()).unwrap();
        assert_eq!(g.sum_all()?.to_scalar::<f64>()?, 9.0);
        let grads_ref = group_max(&x.as_tensor().index_select(&it, 0)?, 4)?
            .sum_all()?
            .backward()?;
        assert_eq!(
            g.to_vec2::<f64>()?,
            grads_ref.get(x.as_tensor()).unwrap().to_vec2::<f64>()?
        );
        Ok(())
    }

    #[test]
    fn col_sum_is_sum_over_rows() -> Result<()> {
        let x = Tensor::new(&[[1f32, 2.], [3., 4.], [5., 6.]], &Device::Cpu)?;
        assert_eq!(col_sum(&x)?.to_vec2::<f32>()?, vec![vec![9., 12.]]);
        Ok(())
    }
}
