//! Where the served flow's error lies, object by object, on things-like validation pairs:
//! per object, the EPE3D of the network, of the served flow (network + patch refinement), of
//! one trimmed ICP of the whole object from the rigid fit of the network's flow (the true
//! segmentation given), and of the patch refinement started from the true flow.
//!
//! cargo run --release -p rcp-train --example flow_diagnose -- COUNT SEED [MOTION_SCALE]
//!
//! Session 8, shipped weights, 8 pairs of seed 100, before the object search
//! (`PatchRefineParams::object_search` 0): network 0.141, served 0.052, refinement from the
//! true flow 0.002 (the refinement's cost has its minimum at the truth), whole objects fitted
//! from the network's flow 0.039 (the network's start is outside ICP's basin for some near
//! objects even with the true segmentation); with a grid of translations searched per true
//! object, 0.023. That led to the object search, which finds the objects without the truth.
//!
//! Each object's line is followed by the pieces of the object search that hold it (the
//! largest one's objects as id:points). Session 9, seed 100, before the rigid slack
//! (`runs/eval-s9/flow-val/diag-pieces-100.log`): most of the served error left is in pieces
//! that hold several objects of comparable size (a wall and the things touching it), where
//! neither the whole-piece fit nor the patches are right for every object.
use std::collections::BTreeMap;

use candle_core::DType;
use rcp_geom::{
    IcpTarget, KnnIndex, PatchRefineParams, RigidTransform, kabsch, refine_flow_by_patches,
    trimmed_icp,
};
use rcp_model::Mode;
use rcp_train::data::{draw_pair, held_out_seed, mix};
use rcp_train::eval::{default_weights, predict};

fn epe(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(f, g)| {
            (((f[0] - g[0]).powi(2) + (f[1] - g[1]).powi(2) + (f[2] - g[2]).powi(2)) as f64).sqrt()
        })
        .sum::<f64>()
        / a.len().max(1) as f64
}

/// The source's pieces as the object search splits it (a copy of `rcp_geom`'s private
/// `separate_pieces`: 8 neighbours, links under 2.5 times the point's median distance), as
/// one piece id per point.
fn piece_ids(points: &[[f32; 3]]) -> Vec<usize> {
    let k = 9.min(points.len());
    let (idx, d2) = KnnIndex::new(points).knn(points, k);
    let mut parent: Vec<usize> = (0..points.len()).collect();
    fn root(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    for i in 0..points.len() {
        let row = i * k..(i + 1) * k;
        let mut sorted = d2[row.start + 1..row.end].to_vec();
        sorted.sort_by(f32::total_cmp);
        let limit = 2.5 * 2.5 * sorted[sorted.len() / 2];
        for (&j, &d) in idx[row.clone()].iter().zip(&d2[row]).skip(1) {
            if d <= limit {
                let (a, b) = (root(&mut parent, i), root(&mut parent, j as usize));
                parent[a] = b;
            }
        }
    }
    (0..points.len()).map(|i| root(&mut parent, i)).collect()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let count: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(8);
    let seed: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(100);
    let scale: f32 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(1.0);
    let bytes = std::fs::read(default_weights())?;
    let w = rcp_model::weights::check_weights(&bytes)?;
    let mode = if w.norm_from_input()? {
        Mode::EvalInputStats
    } else {
        Mode::Eval
    };
    let vb = candle_nn::VarBuilder::from_tensors(w.tensors, DType::F32, &candle_core::Device::Cpu);
    let net = rcp_model::SceneFlowNet::new(vb, &w.config)?;
    let params = PatchRefineParams::default();
    let mut refine_time = 0.0;
    let (mut s_net, mut s_srv, mut s_gt, mut s_obj) = (0.0, 0.0, 0.0, 0.0);
    for i in 0..count {
        let s = held_out_seed(seed, i as u64);
        let cfg = rcp_sim::SimConfig::default().with_motion_scale(scale);
        let detail = rcp_sim::generate_flow_detail(rcp_sim::SceneKind::Things, s, &cfg);
        let pair = draw_pair(&detail.sample, 8192, s);
        let i1 = rcp_sim::sample_points(&detail.sample.pc1, 8192, mix(s ^ 0x1111));
        let obj: Vec<u32> = i1.iter().map(|&k| detail.object[k as usize]).collect();
        let flow = predict(&net, &pair.src, &pair.tgt, 7, mode)?;
        let t0 = std::time::Instant::now();
        let served = refine_flow_by_patches(&pair.src, &pair.tgt, &flow, &params)?;
        refine_time += t0.elapsed().as_secs_f64();
        let from_gt = refine_flow_by_patches(&pair.src, &pair.tgt, &pair.gt, &params)?;
        // oracle segmentation: each object fitted as one body from the Kabsch fit of its flow
        let target = IcpTarget::new(&pair.tgt, true);
        let mut oracle = served.clone();
        let mut groups: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
        for (k, &o) in obj.iter().enumerate() {
            groups.entry(o).or_default().push(k);
        }
        let (e_net, e_srv, e_gt) = (
            epe(&flow, &pair.gt),
            epe(&served, &pair.gt),
            epe(&from_gt, &pair.gt),
        );
        println!(
            "pair {i}: net {e_net:.4} served {e_srv:.4} from-gt {e_gt:.4} objects {}",
            groups.len()
        );
        let piece = piece_ids(&pair.src);
        let mut piece_objects: BTreeMap<usize, BTreeMap<u32, usize>> = BTreeMap::new();
        for (k, &o) in obj.iter().enumerate() {
            *piece_objects
                .entry(piece[k])
                .or_default()
                .entry(o)
                .or_default() += 1;
        }
        for (o, idx) in &groups {
            let a: Vec<[f32; 3]> = idx.iter().map(|&k| pair.src[k]).collect();
            let b: Vec<[f32; 3]> = idx
                .iter()
                .map(|&k| {
                    let (p, f) = (pair.src[k], flow[k]);
                    [p[0] + f[0], p[1] + f[1], p[2] + f[2]]
                })
                .collect();
            let start = kabsch(&a, &b, None).unwrap_or(RigidTransform::identity());
            let t = trimmed_icp(&a, &target, start, 30, params.keep);
            for (j, &k) in idx.iter().enumerate() {
                let q = t.apply(a[j]);
                oracle[k] = [q[0] - a[j][0], q[1] - a[j][1], q[2] - a[j][2]];
            }
            let g: Vec<[f32; 3]> = idx.iter().map(|&k| pair.gt[k]).collect();
            let sub = |f: &[[f32; 3]]| -> Vec<[f32; 3]> { idx.iter().map(|&k| f[k]).collect() };
            let mean_motion = g
                .iter()
                .map(|v| ((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) as f64).sqrt())
                .sum::<f64>()
                / g.len() as f64;
            let extent = {
                let c = a
                    .iter()
                    .fold([0.0f32; 3], |s, p| [s[0] + p[0], s[1] + p[1], s[2] + p[2]]);
                let c = [
                    c[0] / a.len() as f32,
                    c[1] / a.len() as f32,
                    c[2] / a.len() as f32,
                ];
                a.iter()
                    .map(|p| rcp_geom::squared_distance(*p, c).sqrt())
                    .fold(0.0f32, f32::max)
            };
            let es = epe(&sub(&served), &g);
            // the largest piece holding this object, and the objects in it (id:points)
            let mut in_piece: BTreeMap<usize, usize> = BTreeMap::new();
            for &k in idx {
                *in_piece.entry(piece[k]).or_default() += 1;
            }
            let (main_piece, share) = in_piece
                .iter()
                .max_by_key(|(_, n)| **n)
                .map(|(p, n)| (*p, *n))
                .unwrap_or((0, 0));
            let mates: Vec<String> = piece_objects[&main_piece]
                .iter()
                .map(|(o, n)| format!("{o}:{n}"))
                .collect();
            println!(
                "  obj {o:2} pts {:5} motion {mean_motion:.3} radius {extent:.2} depth {:.1}  net {:.4} served {es:.4} (share {:.3}) oracle-body {:.4} from-gt {:.4}",
                idx.len(),
                a.iter().map(|p| p[2]).sum::<f32>() / a.len() as f32,
                epe(&sub(&flow), &g),
                es * idx.len() as f64 / pair.src.len() as f64,
                epe(&sub(&oracle), &g),
                epe(&sub(&from_gt), &g),
            );
            println!(
                "      in {} pieces, {share} in one holding [{}]",
                in_piece.len(),
                mates.join(" ")
            );
        }
        let e_obj = epe(&oracle, &pair.gt);
        println!("  oracle-body total {e_obj:.4}");
        s_net += e_net;
        s_srv += e_srv;
        s_gt += e_gt;
        s_obj += e_obj;
    }
    let n = count as f64;
    println!("refine seconds per pair {:.2}", refine_time / n);
    println!(
        "MEAN net {:.4} served {:.4} from-gt {:.4} oracle-body {:.4}",
        s_net / n,
        s_srv / n,
        s_gt / n,
        s_obj / n
    );
    Ok(())
}
