//! Evaluation of the network and of three baselines on the same pairs: zero flow, nearest
//! neighbour (each source point moves onto its nearest target point) and rigid point-to-point
//! ICP (rcp-geom). Each pair is drawn to a fixed number of points per cloud, independently.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use rcp_geom::{IcpParams, KnnIndex, PatchRefineParams, icp, refine_flow_by_patches};
use rcp_model::{Mode, SceneFlowNet};
use serde::Serialize;

use crate::TrainError;
use crate::data::{Pair, SimKind, draw_pair, held_out_seed, mix, read_sample};
use crate::metrics::{FlowMetrics, MetricsMean, flow_metrics};
use crate::pictures::{draw_pair_picture, error_color};

/// The pairs to evaluate.
pub enum EvalSource {
    /// HPLFlowNet folders (sorted); pair `i` draws its points with seed `mix(seed + i)`.
    Folders { dirs: Vec<PathBuf>, seed: u64 },
    /// `count` simulated pairs with held-out seeds `held_out_seed(seed, i)`, their motions
    /// scaled by `motion_scale` (1: the default generator).
    Sim {
        kind: SimKind,
        count: usize,
        seed: u64,
        motion_scale: f32,
    },
}

impl EvalSource {
    pub fn len(&self) -> usize {
        match self {
            Self::Folders { dirs, .. } => dirs.len(),
            Self::Sim { count, .. } => *count,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Pair `i` with a display name.
    pub fn pair(&self, i: usize, points: usize) -> Result<(String, Pair), TrainError> {
        match self {
            Self::Folders { dirs, seed } => {
                let s = read_sample(&dirs[i])?;
                let name = dirs[i]
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| format!("{i:05}"));
                Ok((
                    name,
                    draw_pair(&s, points, mix(seed.wrapping_add(i as u64))),
                ))
            }
            Self::Sim {
                kind,
                seed,
                motion_scale,
                ..
            } => {
                let s = held_out_seed(*seed, i as u64);
                let cfg = rcp_sim::SimConfig::default().with_motion_scale(*motion_scale);
                let sample = rcp_sim::generate_flow_detail(kind.scene_kind(), s, &cfg).sample;
                Ok((
                    format!("{}-{i:04}", kind.name()),
                    draw_pair(&sample, points, s),
                ))
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub iterations: usize,
    /// Run the batch norms on each cloud's own statistics (Mode::Train) instead of the running
    /// estimates: a diagnostic for a train/eval gap (it also moves the in-memory running
    /// estimates, which evaluation never saves).
    pub batch_stats: bool,
    pub points: usize,
    pub icp: IcpParams,
    /// Also score the network's flow refined patch by patch onto the target (piecewise-rigid,
    /// what rcpd serves by default); pictures and PLY then show the refined flow.
    pub refine: Option<PatchRefineParams>,
    pub pictures: Option<PathBuf>,
    pub ply: Option<PathBuf>,
}

/// Per-pair metrics of every method.
#[derive(Debug, Clone, Serialize)]
pub struct PairResult {
    pub name: String,
    pub model: FlowMetrics,
    /// The network's flow after the patch refinement, when evaluated.
    pub refined: Option<FlowMetrics>,
    pub zero: FlowMetrics,
    pub nearest: FlowMetrics,
    pub icp: FlowMetrics,
    pub model_seconds: f64,
    pub icp_seconds: f64,
    pub refine_seconds: f64,
}

/// Means over the pairs.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSummary {
    pub count: usize,
    pub points: usize,
    pub iterations: usize,
    pub model: FlowMetrics,
    pub refined: Option<FlowMetrics>,
    pub zero: FlowMetrics,
    pub nearest: FlowMetrics,
    pub icp: FlowMetrics,
    pub mean_model_seconds: f64,
    pub mean_icp_seconds: f64,
    pub mean_refine_seconds: f64,
}

fn to_tensor(points: &[[f32; 3]]) -> Result<Tensor, TrainError> {
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (points.len(), 3), &Device::Cpu)?)
}

/// Final flow of the network at `iterations`.
pub fn predict(
    net: &SceneFlowNet,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    iterations: usize,
    mode: Mode,
) -> Result<Vec<[f32; 3]>, TrainError> {
    let preds = net.forward(&to_tensor(src)?, &to_tensor(tgt)?, iterations, mode)?;
    let preds: Vec<Tensor> = preds.into_iter().map(|t| t.detach()).collect();
    let last = preds
        .last()
        .expect("the network returns at least one prediction");
    Ok(last
        .to_vec2::<f32>()?
        .into_iter()
        .map(|r| [r[0], r[1], r[2]])
        .collect())
}

/// Nearest-neighbour baseline: flow onto the nearest target point.
pub fn nearest_flow(pair: &Pair) -> Vec<[f32; 3]> {
    let index = KnnIndex::new(&pair.tgt);
    pair.src
        .iter()
        .map(|p| {
            let q = pair.tgt[index.nearest(*p).0 as usize];
            [q[0] - p[0], q[1] - p[1], q[2] - p[2]]
        })
        .collect()
}

/// Rigid ICP baseline: flow of the estimated rigid motion (zero flow if ICP fails).
pub fn icp_flow(pair: &Pair, params: &IcpParams) -> Vec<[f32; 3]> {
    match icp(&pair.src, &pair.tgt, params) {
        Ok(r) => pair
            .src
            .iter()
            .map(|p| {
                let q = r.transform.apply(*p);
                [q[0] - p[0], q[1] - p[1], q[2] - p[2]]
            })
            .collect(),
        Err(_) => vec![[0.0; 3]; pair.src.len()],
    }
}

fn moved(src: &[[f32; 3]], flow: &[[f32; 3]]) -> Vec<[f32; 3]> {
    src.iter()
        .zip(flow)
        .map(|(p, f)| [p[0] + f[0], p[1] + f[1], p[2] + f[2]])
        .collect()
}

/// Evaluates one pair with every method, writing its picture and PLY where asked.
pub fn evaluate_pair(
    net: &SceneFlowNet,
    name: &str,
    pair: &Pair,
    opts: &EvalOptions,
) -> Result<PairResult, TrainError> {
    let t0 = Instant::now();
    let mode = if opts.batch_stats {
        Mode::EvalInputStats
    } else {
        Mode::Eval
    };
    let flow = predict(net, &pair.src, &pair.tgt, opts.iterations, mode)?;
    let model_seconds = t0.elapsed().as_secs_f64();
    let t_refine = Instant::now();
    let refined = match &opts.refine {
        Some(p) => Some(
            refine_flow_by_patches(&pair.src, &pair.tgt, &flow, p)
                .map_err(|e| TrainError::Config(format!("patch refinement: {e}")))?,
        ),
        None => None,
    };
    let refine_seconds = t_refine.elapsed().as_secs_f64();
    let model = flow_metrics(&flow, &pair.gt);
    let refined_metrics = refined.as_ref().map(|f| flow_metrics(f, &pair.gt));
    let flow = refined.unwrap_or(flow);
    let t1 = Instant::now();
    let icp = icp_flow(pair, &opts.icp);
    let icp_seconds = t1.elapsed().as_secs_f64();
    let zero = flow_metrics(&vec![[0.0; 3]; pair.src.len()], &pair.gt);
    let nearest = flow_metrics(&nearest_flow(pair), &pair.gt);
    let icp = flow_metrics(&icp, &pair.gt);
    if opts.pictures.is_some() || opts.ply.is_some() {
        let m = moved(&pair.src, &flow);
        let errors: Vec<f32> = flow
            .iter()
            .zip(&pair.gt)
            .map(|(f, g)| {
                ((f[0] - g[0]).powi(2) + (f[1] - g[1]).powi(2) + (f[2] - g[2]).powi(2)).sqrt()
            })
            .collect();
        if let Some(dir) = &opts.pictures {
            let title = format!(
                "{name}: {} points, {} iterations{}, EPE3D {:.3} m (ICP {:.3}, nearest {:.3}, zero {:.3})",
                pair.src.len(),
                opts.iterations,
                if refined_metrics.is_some() {
                    " + patches"
                } else {
                    ""
                },
                refined_metrics.unwrap_or(model).epe3d,
                icp.epe3d,
                nearest.epe3d,
                zero.epe3d
            );
            draw_pair_picture(
                &dir.join(format!("{name}.png")),
                &title,
                &pair.src,
                &pair.tgt,
                &m,
                &errors,
            )?;
        }
        if let Some(dir) = &opts.ply {
            let colors: Vec<[u8; 3]> = errors.iter().map(|&e| error_color(e)).collect();
            let path = dir.join(format!("{name}-moved.ply"));
            rcp_io::write_ply(&path, &m, Some(&colors))
                .map_err(|e| TrainError::Config(format!("writing {}: {e}", path.display())))?;
        }
    }
    Ok(PairResult {
        name: name.to_string(),
        model,
        refined: refined_metrics,
        zero,
        nearest,
        icp,
        model_seconds,
        icp_seconds,
        refine_seconds,
    })
}

/// Means of per-pair results.
pub fn summarize(results: &[PairResult], opts: &EvalOptions) -> EvalSummary {
    let mut acc = [
        MetricsMean::default(),
        MetricsMean::default(),
        MetricsMean::default(),
        MetricsMean::default(),
    ];
    for r in results {
        acc[0].add(&r.model);
        acc[1].add(&r.zero);
        acc[2].add(&r.nearest);
        acc[3].add(&r.icp);
    }
    let n = results.len().max(1) as f64;
    let refined = results
        .iter()
        .map(|r| r.refined)
        .collect::<Option<Vec<FlowMetrics>>>()
        .filter(|v| !v.is_empty())
        .map(|v| {
            let mut m = MetricsMean::default();
            v.iter().for_each(|x| m.add(x));
            m.mean()
        });
    EvalSummary {
        count: results.len(),
        points: opts.points,
        iterations: opts.iterations,
        model: acc[0].mean(),
        refined,
        zero: acc[1].mean(),
        nearest: acc[2].mean(),
        icp: acc[3].mean(),
        mean_model_seconds: results.iter().map(|r| r.model_seconds).sum::<f64>() / n,
        mean_icp_seconds: results.iter().map(|r| r.icp_seconds).sum::<f64>() / n,
        mean_refine_seconds: results.iter().map(|r| r.refine_seconds).sum::<f64>() / n,
    }
}

/// Markdown table of a summary.
pub fn table(title: &str, s: &EvalSummary) -> String {
    let mut out = format!(
        "{title} ({} pairs, {} points per cloud, {} iterations)\n\n| method | EPE3D (m) | Acc3DS | Acc3DR | Outliers3D |\n|---|---|---|---|---|\n",
        s.count, s.points, s.iterations
    );
    let refined = s
        .refined
        .iter()
        .map(|m| ("RCP + rigid patches (served)", m));
    for (name, m) in refined.chain([
        ("RCP network alone", &s.model),
        ("rigid ICP", &s.icp),
        ("nearest neighbour", &s.nearest),
        ("zero flow", &s.zero),
    ]) {
        out.push_str(&format!(
            "| {name} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
            m.epe3d, m.acc3ds, m.acc3dr, m.outliers3d
        ));
    }
    out
}

/// Creates an output folder if asked for one.
pub fn ensure_dir(dir: &Option<PathBuf>) -> Result<(), TrainError> {
    if let Some(d) = dir {
        std::fs::create_dir_all(d).map_err(|source| TrainError::Io {
            path: d.clone(),
            source,
        })?;
    }
    Ok(())
}

/// Default shipped weights: `weights/rcp-flow.safetensors` of the current directory when it
/// exists, else the repository's copy next to this crate.
pub fn default_weights() -> PathBuf {
    let local = Path::new("weights/rcp-flow.safetensors");
    if local.exists() {
        local.to_path_buf()
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/rcp-flow.safetensors")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rigid_pair() -> Pair {
        let mut state = 99u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32) / (1u64 << 24) as f32
        };
        let src: Vec<[f32; 3]> = (0..500)
            .map(|_| [next() * 4.0, next() * 2.0, 3.0 + next() * 4.0])
            .collect();
        let t = [0.05f32, 0.0, -0.03];
        let tgt: Vec<[f32; 3]> = src
            .iter()
            .map(|p| [p[0] + t[0], p[1] + t[1], p[2] + t[2]])
            .collect();
        Pair {
            gt: vec![t; src.len()],
            src,
            tgt,
        }
    }

    #[test]
    fn baselines_on_a_rigid_translation() {
        let pair = rigid_pair();
        let zero = flow_metrics(&vec![[0.0; 3]; pair.src.len()], &pair.gt);
        assert!((zero.epe3d - (0.05f64.powi(2) + 0.03f64.powi(2)).sqrt()).abs() < 1e-6);
        let icp = flow_metrics(&icp_flow(&pair, &IcpParams::default()), &pair.gt);
        assert!(icp.epe3d < 1e-3, "ICP EPE3D {}", icp.epe3d);
        assert_eq!(icp.acc3ds, 1.0);
        // Nearest neighbour moves each point onto its own moved copy when the motion is small
        // against the spacing, and never does worse than the motion itself here.
        let nn = flow_metrics(&nearest_flow(&pair), &pair.gt);
        assert!(nn.epe3d < zero.epe3d, "{} vs {}", nn.epe3d, zero.epe3d);
    }

    #[test]
    fn table_lists_every_method() {
        let pair = rigid_pair();
        let m = flow_metrics(&pair.gt, &pair.gt);
        let r = PairResult {
            name: "a".into(),
            model: m,
            refined: Some(m),
            zero: m,
            nearest: m,
            icp: m,
            model_seconds: 1.0,
            icp_seconds: 0.5,
            refine_seconds: 0.1,
        };
        let opts = EvalOptions {
            iterations: 7,
            batch_stats: false,
            points: 8192,
            icp: IcpParams::default(),
            refine: Some(PatchRefineParams::default()),
            pictures: None,
            ply: None,
        };
        let s = summarize(&[r.clone(), r], &opts);
        assert_eq!(s.count, 2);
        assert_eq!(s.mean_model_seconds, 1.0);
        let t = table("x", &s);
        for name in [
            "rigid patches",
            "network alone",
            "rigid ICP",
            "nearest neighbour",
            "zero flow",
        ] {
            assert!(t.contains(name), "{t}");
        }
    }
}
