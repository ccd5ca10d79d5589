//! Training losses on the network's list of flow predictions.
//!
//! * Supervised (paper section 4.1): L1 on the flow (mean over all components), summed over the
//!   predictions with the weights of the released code (initial flow `weight_first`, every later
//!   prediction `weight_rest`), plus a small kNN smoothness term.
//! * Self-supervised (section 4.2, after PointPWC): Chamfer distance in both directions between
//!   the moved source and the target, kNN smoothness (16 neighbours) and a Laplacian term that
//!   asks the moved source to keep the local shape of the target.
//!
//! Neighbour lists and nearest points are computed outside the graph (they are piecewise
//! constant); gradients flow through the gathered coordinates. Sums of the paper become means so
//! that the weights do not depend on the point count.

use candle_core::{D, DType, Device, Tensor};
use rcp_geom::{KnnIndex, interpolate, three_nn_weights};
use serde::{Deserialize, Serialize};

use crate::TrainError;

/// Which loss trains the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum LossKind {
    /// L1 against the true flow (needs labelled data).
    Supervised,
    /// Chamfer + smoothness + Laplacian (no labels needed).
    #[value(name = "self")]
    SelfSupervised,
}

/// Weights of the loss terms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossConfig {
    pub kind: LossKind,
    /// Weight of prediction 0 (initial flow) in the sum over predictions.
    pub weight_first: f64,
    /// Weight of each later prediction.
    pub weight_rest: f64,
    /// Weight of the kNN smoothness term (applied to every prediction).
    pub smooth_weight: f64,
    /// Neighbours of the smoothness term.
    pub smooth_k: usize,
    /// Self-supervised only: weight of the Chamfer term.
    pub chamfer_weight: f64,
    /// Self-supervised only: weight of the Laplacian term.
    pub laplacian_weight: f64,
    /// Neighbours that define the Laplacian coordinates.
    pub laplacian_k: usize,
    /// Supervised only: weight of the L1 loss on the matched flow alone (before the gate of
    /// `RcpConfig::gated_matching`), which trains the matching features directly. 0 in
    /// checkpoints written before this term existed.
    #[serde(default)]
    pub matching_weight: f64,
}

impl LossConfig {
    pub fn supervised(weight_first: f64, weight_rest: f64) -> Self {
        Self {
            kind: LossKind::Supervised,
            weight_first,
            weight_rest,
            smooth_weight: 0.05,
            smooth_k: 16,
            chamfer_weight: 1.0,
            laplacian_weight: 0.3,
            laplacian_k: 10,
            matching_weight: 0.3,
        }
    }

    pub fn self_supervised(weight_first: f64, weight_rest: f64) -> Self {
        Self {
            kind: LossKind::SelfSupervised,
            smooth_weight: 1.0,
            matching_weight: 0.0,
            ..Self::supervised(weight_first, weight_rest)
        }
    }

    fn prediction_weight(&self, k: usize) -> f64 {
        if k == 0 {
            self.weight_first
        } else {
            self.weight_rest
        }
    }
}

/// Neighbourhoods of one training sample, computed once and shared by all predictions.
pub struct SampleGeometry {
    n: usize,
    /// `[N * smooth_k]` neighbours of each source point in the source (self excluded).
    smooth_nbrs: Tensor,
    smooth_k: usize,
    /// `[N * laplacian_k]` neighbours for the Laplacian (self excluded).
    lap_nbrs: Tensor,
    lap_k: usize,
    tgt: Vec<[f32; 3]>,
    tgt_tensor: Tensor,
    tgt_index: KnnIndex,
    /// Laplacian coordinate of every target point.
    tgt_laplacian: Vec<[f32; 3]>,
}

impl SampleGeometry {
    pub fn new(src: &[[f32; 3]], tgt: &[[f32; 3]], cfg: &LossConfig) -> Result<Self, TrainError> {
        let n = src.len();
        let smooth_k = cfg.smooth_k.min(n.saturating_sub(1)).max(1);
        let lap_k = cfg.laplacian_k.min(n.saturating_sub(1)).max(1);
        let kmax = smooth_k.max(lap_k);
        let src_index = KnnIndex::new(src);
        let nbrs = neighbours_without_self(&src_index, src, kmax);
        let pick = |k: usize| -> Vec<u32> {
            nbrs.chunks(kmax)
                .flat_map(|row| row[..k].iter().copied())
                .collect()
        };
        let smooth_nbrs = Tensor::from_vec(pick(smooth_k), n * smooth_k, &Device::Cpu)?;
        let lap_nbrs = Tensor::from_vec(pick(lap_k), n * lap_k, &Device::Cpu)?;
        let tgt_index = KnnIndex::new(tgt);
        let tgt_lap_k = lap_k.min(tgt.len().saturating_sub(1)).max(1);
        let tgt_nbrs = neighbours_without_self(&tgt_index, tgt, tgt_lap_k);
        let tgt_laplacian = laplacian(tgt, &tgt_nbrs, tgt_lap_k);
        let flat: Vec<f32> = tgt.iter().flatten().copied().collect();
        let tgt_tensor = Tensor::from_vec(flat, (tgt.len(), 3), &Device::Cpu)?;
        Ok(Self {
            n,
            smooth_nbrs,
            smooth_k,
            lap_nbrs,
            lap_k,
            tgt: tgt.to_vec(),
            tgt_tensor,
            tgt_index,
            tgt_laplacian,
        })
    }
}

/// k neighbours of every point of `cloud` in its own index, dropping the point itself.
fn neighbours_without_self(index: &KnnIndex, cloud: &[[f32; 3]], k: usize) -> Vec<u32> {
    let (idx, _) = index.knn(cloud, k + 1);
    let mut out = Vec::with_capacity(cloud.len() * k);
    for (i, row) in idx.chunks(k + 1).enumerate() {
        let mut taken = 0;
        for &j in row {
            if j as usize == i || taken == k {
                continue;
            }
            out.push(j);
            taken += 1;
        }
        // The point itself was not among the k+1 (duplicates): the row is already full.
        while taken < k {
            out.push(row[taken]);
            taken += 1;
        }
    }
    out
}

/// Laplacian coordinate: mean of the neighbours minus the point.
fn laplacian(cloud: &[[f32; 3]], nbrs: &[u32], k: usize) -> Vec<[f32; 3]> {
    cloud
        .iter()
        .zip(nbrs.chunks(k))
        .map(|(p, row)| {
            let mut m = [0f32; 3];
            for &j in row {
                let q = cloud[j as usize];
                for c in 0..3 {
                    m[c] += q[c];
                }
            }
            [
                m[0] / k as f32 - p[0],
                m[1] / k as f32 - p[1],
                m[2] / k as f32 - p[2],
            ]
        })
        .collect()
}

/// The scalar loss and its parts (for the log).
pub struct LossValue {
    pub total: Tensor,
    /// Main term (L1 or Chamfer) of the last prediction.
    pub last_main: f64,
}

/// Mean over points of the mean squared difference between each row and its neighbours' rows.
fn knn_smoothness(
    values: &Tensor,
    nbrs: &Tensor,
    n: usize,
    k: usize,
) -> candle_core::Result<Tensor> {
    let grouped = values.index_select(nbrs, 0)?.reshape((n, k, 3))?;
    let diff = grouped.broadcast_sub(&values.unsqueeze(1)?)?;
    diff.sqr()?.sum(D::Minus1)?.mean_all()
}

/// Laplacian coordinates of `points` over fixed neighbour lists, as a tensor `[N, 3]`.
fn laplacian_tensor(
    points: &Tensor,
    nbrs: &Tensor,
    n: usize,
    k: usize,
) -> candle_core::Result<Tensor> {
    let grouped = points.index_select(nbrs, 0)?.reshape((n, k, 3))?;
    grouped.mean(1)? - points
}

fn to_points(t: &Tensor) -> candle_core::Result<Vec<[f32; 3]>> {
    Ok(t.to_vec2::<f32>()?
        .into_iter()
        .map(|r| [r[0], r[1], r[2]])
        .collect())
}

fn idx_tensor(idx: Vec<u32>) -> candle_core::Result<Tensor> {
    let n = idx.len();
    Tensor::from_vec(idx, n, &Device::Cpu)
}

/// Self-supervised terms of one prediction: (Chamfer, Laplacian).
fn self_terms(
    src: &Tensor,
    flow: &Tensor,
    geo: &SampleGeometry,
) -> candle_core::Result<(Tensor, Tensor)> {
    let warped = (src + flow)?;
    let warped_pts = to_points(&warped.detach())?;
    // Forward: every moved source point to its nearest target point.
    let (fwd_idx, _) = geo.tgt_index.knn(&warped_pts, 1);
    let nearest_tgt = geo.tgt_tensor.index_select(&idx_tensor(fwd_idx)?, 0)?;
    let forward = (&warped - nearest_tgt)?.sqr()?.sum(D::Minus1)?.mean_all()?;
    // Backward: every target point to its nearest moved source point.
    let warped_index = KnnIndex::new(&warped_pts);
    let (bwd_idx, _) = warped_index.knn(&geo.tgt, 1);
    let nearest_src = warped.index_select(&idx_tensor(bwd_idx)?, 0)?;
    let backward = (&geo.tgt_tensor - nearest_src)?
        .sqr()?
        .sum(D::Minus1)?
        .mean_all()?;
    let chamfer = (forward + backward)?;
    // Laplacian of the moved source against the target's, interpolated at the moved points.
    let lap_w = laplacian_tensor(&warped, &geo.lap_nbrs, geo.n, geo.lap_k)?;
    let (i3, w3) = three_nn_weights(&geo.tgt_index, &warped_pts);
    let lap_t = interpolate(&geo.tgt_laplacian, &i3, &w3);
    let lap_t: Vec<f32> = lap_t.into_iter().flatten().collect();
    let lap_t = Tensor::from_vec(lap_t, (geo.n, 3), &Device::Cpu)?;
    let lap = (lap_w - lap_t)?.sqr()?.sum(D::Minus1)?.mean_all()?;
    Ok((chamfer, lap))
}

/// Loss of one sample: `preds` from the network (each `[N, 3]`), `gt` the true flow `[N, 3]`
/// (required by the supervised loss), `src` the source points `[N, 3]`.
pub fn sample_loss(
    preds: &[Tensor],
    src: &Tensor,
    gt: Option<&Tensor>,
    geo: &SampleGeometry,
    cfg: &LossConfig,
) -> Result<LossValue, TrainError> {
    if preds.is_empty() {
        return Err(TrainError::Config(
            "the network returned no prediction".into(),
        ));
    }
    let mut total = Tensor::zeros((), DType::F32, &Device::Cpu)?;
    let mut last_main = 0.0;
    for (k, flow) in preds.iter().enumerate() {
        let main = match cfg.kind {
            LossKind::Supervised => {
                let gt = gt.ok_or_else(|| {
                    TrainError::Config("the supervised loss needs the true flow".into())
                })?;
                (flow - gt)?.abs()?.mean_all()?
            }
            LossKind::SelfSupervised => {
                let (chamfer, lap) = self_terms(src, flow, geo)?;
                ((chamfer * cfg.chamfer_weight)? + (lap * cfg.laplacian_weight)?)?
            }
        };
        if k + 1 == preds.len() {
            last_main = main.to_scalar::<f32>()? as f64;
        }
        let smooth = knn_smoothness(flow, &geo.smooth_nbrs, geo.n, geo.smooth_k)?;
        let term = (main + (smooth * cfg.smooth_weight)?)?;
        total = (total + (term * cfg.prediction_weight(k))?)?;
    }
    Ok(LossValue { total, last_main })
}

/// `matching_weight` times the L1 (mean over components) of the matched flow against the true
/// flow; `None` when the term is off or the loss is self-supervised.
pub fn matching_loss(
    matched: &Tensor,
    gt: Option<&Tensor>,
    cfg: &LossConfig,
) -> Result<Option<Tensor>, TrainError> {
    match (cfg.kind, gt) {
        (LossKind::Supervised, Some(gt)) if cfg.matching_weight > 0.0 => Ok(Some(
            ((matched - gt)?.abs()?.mean_all()? * cfg.matching_weight)?,
        )),
        _ => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensor(points: &[[f32; 3]]) -> Tensor {
        let flat: Vec<f32> = points.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (points.len(), 3), &Device::Cpu).unwrap()
    }

    fn grid(n: usize) -> Vec<[f32; 3]> {
        (0..n * n)
            .map(|i| [(i % n) as f32 * 0.1, (i / n) as f32 * 0.1, 0.0])
            .collect()
    }

    #[test]
    fn matching_term_by_hand() {
        let cfg = LossConfig::supervised(0.7, 0.4);
        let gt = tensor(&[[1.0, 0.0, 0.0]; 4]);
        let matched = tensor(&[[0.0, 0.0, 0.0]; 4]);
        let v = matching_loss(&matched, Some(&gt), &cfg).unwrap().unwrap();
        // L1 over components 1/3, times the weight
        let expected = cfg.matching_weight / 3.0;
        assert!((v.to_scalar::<f32>().unwrap() as f64 - expected).abs() < 1e-6);
        let ss = LossConfig::self_supervised(0.7, 0.4);
        assert!(matching_loss(&matched, Some(&gt), &ss).unwrap().is_none());
    }

    #[test]
    fn supervised_l1_by_hand() {
        let src = grid(5);
        let geo = SampleGeometry::new(&src, &src, &LossConfig::supervised(0.7, 0.4)).unwrap();
        let gt = tensor(&vec![[1.0, 0.0, 0.0]; 25]);
        // A constant flow has zero smoothness; L1 mean over components: |0.5-1|/3 = 1/6.
        let p0 = tensor(&vec![[0.5, 0.0, 0.0]; 25]);
        let p1 = tensor(&vec![[1.0, 0.3, 0.0]; 25]);
        let cfg = LossConfig::supervised(0.7, 0.4);
        let v = sample_loss(&[p0, p1], &tensor(&src), Some(&gt), &geo, &cfg).unwrap();
        let total = v.total.to_scalar::<f32>().unwrap() as f64;
        let expect = 0.7 * 0.5 / 3.0 + 0.4 * 0.3 / 3.0;
        assert!((total - expect).abs() < 1e-6, "{total} vs {expect}");
        assert!((v.last_main - 0.1).abs() < 1e-6);
    }

    #[test]
    fn smoothness_penalises_a_single_outlier() {
        let src = grid(4);
        let mut cfg = LossConfig::supervised(1.0, 1.0);
        cfg.smooth_k = 3;
        cfg.smooth_weight = 1.0;
        let geo = SampleGeometry::new(&src, &src, &cfg).unwrap();
        let mut flow = vec![[0.0f32; 3]; 16];
        let zero = tensor(&flow);
        let flat = sample_loss(
            std::slice::from_ref(&zero),
            &tensor(&src),
            Some(&zero),
            &geo,
            &cfg,
        )
        .unwrap();
        assert_eq!(flat.total.to_scalar::<f32>().unwrap(), 0.0);
        flow[5] = [0.0, 0.0, 1.0];
        let bumpy = sample_loss(&[tensor(&flow)], &tensor(&src), Some(&zero), &geo, &cfg).unwrap();
        assert!(bumpy.total.to_scalar::<f32>().unwrap() > 1.0 / 48.0);
    }

    /// Deterministic jittered cloud (no distance ties, unlike a grid).
    fn jittered(n: usize) -> Vec<[f32; 3]> {
        let mut state = 12345u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32) / (1u64 << 24) as f32
        };
        (0..n).map(|_| [next(), next(), next() * 0.2]).collect()
    }

    #[test]
    fn chamfer_is_zero_for_the_true_motion_and_has_gradient() {
        let src = jittered(36);
        let shift = [0.3f32, -0.2, 0.05];
        let tgt: Vec<[f32; 3]> = src
            .iter()
            .map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]])
            .collect();
        let cfg = LossConfig::self_supervised(1.0, 1.0);
        let geo = SampleGeometry::new(&src, &tgt, &cfg).unwrap();
        let exact = tensor(&vec![shift; 36]);
        let v = sample_loss(&[exact], &tensor(&src), None, &geo, &cfg).unwrap();
        assert!(v.total.to_scalar::<f32>().unwrap().abs() < 1e-6);

        let var = candle_core::Var::from_tensor(&tensor(&vec![[0.0, 0.0, 0.0]; 36])).unwrap();
        let v = sample_loss(&[var.as_tensor().clone()], &tensor(&src), None, &geo, &cfg).unwrap();
        assert!(v.total.to_scalar::<f32>().unwrap() > 0.0);
        let grads = v.total.backward().unwrap();
        let g = grads.get(var.as_tensor()).expect("flow has a gradient");
        // Gradient descent must move the flow towards the shift: the mean gradient has the
        // opposite sign of the shift in x and y.
        let mean = g.mean(0).unwrap().to_vec1::<f32>().unwrap();
        assert!(mean[0] < 0.0 && mean[1] > 0.0, "{mean:?}");
    }

    #[test]
    fn laplacian_of_a_regular_grid_interior_point_is_zero() {
        let cloud: Vec<[f32; 3]> = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0],
        ];
        let index = KnnIndex::new(&cloud);
        let nbrs = neighbours_without_self(&index, &cloud, 4);
        assert!(!nbrs[..4].contains(&0));
        let lap = laplacian(&cloud, &nbrs, 4);
        assert!(lap[0].iter().all(|c| c.abs() < 1e-6), "{:?}", lap[0]);
    }
}
