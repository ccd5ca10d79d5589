//! Piecewise-rigid refinement of a scene flow: scenes are made of rigid things, so a flow that
//! is right to within a few decimetres can be pulled onto the target surface patch by patch.
//!
//! The source is covered by patches (the nearest points of farthest-point-sampled seeds). Each
//! patch starts from the rigid motion that best explains its flow (Kabsch), runs a few trimmed
//! point-to-point ICP alternations against the whole target, and keeps the result only if it
//! lies closer to the target than the flow it started from. Every point then moves by its
//! nearest patches' motions, blended by inverse distance to their seeds.

use rayon::prelude::*;

use crate::{
    GeomError, KnnIndex, RigidTransform, canonical_start, farthest_point_sampling, gather_points,
    kabsch, three_nn_weights,
};

/// Settings of [`refine_flow_by_patches`].
#[derive(Debug, Clone, PartialEq)]
pub struct PatchRefineParams {
    /// Number of patches (seeds); at most the number of source points.
    pub patches: usize,
    /// Points in each patch (nearest source points of its seed).
    pub patch_points: usize,
    /// ICP alternations per patch.
    pub iterations: usize,
    /// Share of a patch's matches, the nearest ones, that each alternation fits: the rest may
    /// have no counterpart (occlusion, the edge of the view).
    pub keep: f64,
    /// Refinement rounds, each starting from the last one's flow (the patches re-fit to the
    /// blended flow).
    pub passes: usize,
    /// Where several patches cover a point, each patch's motion is weighted by its inverse
    /// seed distance over (this floor + the moved point's distance to the target), in metres:
    /// the patch that lands the point on the target wins at an object's border.
    pub residual_floor: f32,
}

impl Default for PatchRefineParams {
    fn default() -> Self {
        Self {
            patches: 256,
            patch_points: 256,
            iterations: 5,
            keep: 0.8,
            passes: 2,
            residual_floor: 0.01,
        }
    }
}

impl PatchRefineParams {
    fn check(&self) -> Result<(), GeomError> {
        if self.patches == 0 || self.patch_points < 3 {
            return Err(GeomError::Degenerate(format!(
                "patch refinement needs at least 1 patch of 3 points, got {} of {}",
                self.patches, self.patch_points
            )));
        }
        if !(self.residual_floor > 0.0 && self.residual_floor.is_finite()) {
            return Err(GeomError::Degenerate(format!(
                "patch refinement residual floor {} is not a positive distance",
                self.residual_floor
            )));
        }
        if !(self.keep > 0.0 && self.keep <= 1.0) {
            return Err(GeomError::Degenerate(format!(
                "patch refinement keep share {} is not in (0, 1]",
                self.keep
            )));
        }
        Ok(())
    }
}

/// Mean of the nearest `keep` share of `d` (sorted in place).
fn trimmed_mean(d: &mut [f32], keep: f64) -> f32 {
    d.sort_by(f32::total_cmp);
    let n = ((d.len() as f64 * keep).ceil() as usize).clamp(1, d.len());
    d[..n].iter().sum::<f32>() / n as f32
}

/// Distance of each point to the nearest target point.
fn distances(points: &[[f32; 3]], tgt: &KnnIndex) -> Vec<f32> {
    points.iter().map(|p| tgt.nearest(*p).1.sqrt()).collect()
}

/// One patch: its refined motion, or None where refinement did not bring it closer to the
/// target than the flow it started from.
fn refine_patch(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    tgt: &[[f32; 3]],
    index: &KnnIndex,
    params: &PatchRefineParams,
) -> Option<RigidTransform> {
    let start_cost = trimmed_mean(&mut distances(b, index), params.keep);
    let mut current = kabsch(a, b, None).ok()?;
    let mut order: Vec<usize> = Vec::with_capacity(a.len());
    for _ in 0..params.iterations {
        let moved = current.apply_all(a);
        let matches: Vec<(u32, f32)> = moved.iter().map(|p| index.nearest(*p)).collect();
        order.clear();
        order.extend(0..a.len());
        order.sort_by(|&i, &j| matches[i].1.total_cmp(&matches[j].1));
        let n = ((a.len() as f64 * params.keep).ceil() as usize).clamp(3, a.len());
        let from: Vec<[f32; 3]> = order[..n].iter().map(|&i| moved[i]).collect();
        let to: Vec<[f32; 3]> = order[..n]
            .iter()
            .map(|&i| tgt[matches[i].0 as usize])
            .collect();
        let Ok(update) = kabsch(&from, &to, None) else {
            break;
        };
        current = update.compose(&current);
    }
    let cost = trimmed_mean(&mut distances(&current.apply_all(a), index), params.keep);
    (cost < start_cost).then_some(current)
}

/// `flow` (one vector per `src` point) refined patch by patch against `tgt` (see the module
/// documentation). Points whose patches all kept their flow keep it unchanged.
pub fn refine_flow_by_patches(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    flow: &[[f32; 3]],
    params: &PatchRefineParams,
) -> Result<Vec<[f32; 3]>, GeomError> {
    params.check()?;
    if flow.len() != src.len() {
        return Err(GeomError::LengthMismatch {
            what: "flow",
            got: flow.len(),
            expected: src.len(),
        });
    }
    if src.len() < 3 || tgt.len() < 3 {
        return Err(GeomError::TooFewPoints {
            got: src.len().min(tgt.len()),
            needed: 3,
        });
    }
    let seeds_idx =
        farthest_point_sampling(src, params.patches.min(src.len()), canonical_start(src));
    let seeds = gather_points(src, &seeds_idx);
    let k = params.patch_points.min(src.len());
    let (patch_idx, _) = KnnIndex::new(src).knn(&seeds, k);
    let (near, w) = three_nn_weights(&KnnIndex::new(&seeds), src);
    let patches = Patches {
        members: &patch_idx,
        size: k,
        near: &near,
        weights: &w,
        tgt_index: KnnIndex::new(tgt),
    };
    let mut flow = flow.to_vec();
    for _ in 0..params.passes {
        flow = refine_pass(src, tgt, &flow, &patches, params);
    }
    Ok(flow)
}

/// The patch cover of the source, fixed over the passes.
struct Patches<'a> {
    /// `size` source indices per patch.
    members: &'a [u32],
    size: usize,
    /// Each source point's 3 nearest seeds and their inverse-distance weights.
    near: &'a [u32],
    weights: &'a [f32],
    tgt_index: KnnIndex,
}

/// One round of [`refine_flow_by_patches`].
fn refine_pass(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    flow: &[[f32; 3]],
    patches: &Patches,
    params: &PatchRefineParams,
) -> Vec<[f32; 3]> {
    let moved: Vec<[f32; 3]> = src
        .iter()
        .zip(flow)
        .map(|(p, f)| [p[0] + f[0], p[1] + f[1], p[2] + f[2]])
        .collect();
    let tgt_index = &patches.tgt_index;
    let (near, w) = (patches.near, patches.weights);
    let motions: Vec<Option<RigidTransform>> = patches
        .members
        .par_chunks(patches.size)
        .map(|members| {
            let a: Vec<[f32; 3]> = members.iter().map(|&i| src[i as usize]).collect();
            let b: Vec<[f32; 3]> = members.iter().map(|&i| moved[i as usize]).collect();
            refine_patch(&a, &b, tgt, tgt_index, params)
        })
        .collect();
    src.iter()
        .enumerate()
        .map(|(i, p)| {
            let mut out = [0.0f32; 3];
            let mut total = 0.0f32;
            for (&j, &wj) in near[3 * i..3 * i + 3].iter().zip(&w[3 * i..3 * i + 3]) {
                let q = match &motions[j as usize] {
                    Some(t) => t.apply(*p),
                    None => moved[i],
                };
                let wj = wj / (tgt_index.nearest(q).1.sqrt() + params.residual_floor);
                total += wj;
                for d in 0..3 {
                    out[d] += wj * (q[d] - p[d]);
                }
            }
            out.map(|v| v / total.max(1e-12))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Source, target and true flow.
    type Scene = (Vec<[f32; 3]>, Vec<[f32; 3]>, Vec<[f32; 3]>);

    /// Two bumpy blobs side by side, each moved by its own rigid motion.
    fn two_objects(n: usize) -> Scene {
        let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
        let motions = [
            RigidTransform::new(
                UnitQuaternion::from_euler_angles(0.05, -0.1, 0.08),
                Vector3::new(0.2, 0.0, -0.1),
            ),
            RigidTransform::new(
                UnitQuaternion::from_euler_angles(-0.07, 0.04, 0.0),
                Vector3::new(-0.1, 0.15, 0.05),
            ),
        ];
        let mut src = Vec::new();
        let mut tgt = Vec::new();
        let mut gt = Vec::new();
        for (o, motion) in motions.iter().enumerate() {
            let cx = 3.0 * o as f32;
            for i in 0..n {
                let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let r = (1.0 - y * y).sqrt();
                let th = golden * i as f32;
                let (x, z) = (r * th.cos(), r * th.sin());
                let s = 1.0 + 0.25 * (3.0 * x).sin() * (2.0 * y).cos() + 0.15 * z;
                let p = [cx + 1.2 * s * x, s * y, 0.8 * s * z];
                let q = motion.apply(p);
                src.push(p);
                tgt.push(q);
                gt.push([q[0] - p[0], q[1] - p[1], q[2] - p[2]]);
            }
        }
        (src, tgt, gt)
    }

    fn epe(a: &[[f32; 3]], b: &[[f32; 3]]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| crate::squared_distance(*x, *y).sqrt())
            .sum::<f32>()
            / a.len() as f32
    }

    #[test]
    fn a_noisy_flow_of_two_rigid_objects_comes_back_close_to_the_truth() {
        let (src, tgt, gt) = two_objects(1500);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let noisy: Vec<[f32; 3]> = gt
            .iter()
            .map(|g| {
                let mut f = *g;
                for v in &mut f {
                    *v += rng.random_range(-0.08..0.08);
                }
                f
            })
            .collect();
        let params = PatchRefineParams {
            patches: 64,
            ..Default::default()
        };
        let refined = refine_flow_by_patches(&src, &tgt, &noisy, &params).unwrap();
        let before = epe(&noisy, &gt);
        let after = epe(&refined, &gt);
        assert!(before > 0.05, "noise too small to test: {before}");
        assert!(after < 0.25 * before, "EPE {before} -> {after}");
    }

    #[test]
    fn an_exact_flow_stays_exact() {
        let (src, tgt, gt) = two_objects(800);
        let refined =
            refine_flow_by_patches(&src, &tgt, &gt, &PatchRefineParams::default()).unwrap();
        assert!(epe(&refined, &gt) < 1e-3, "{}", epe(&refined, &gt));
    }

    #[test]
    fn bad_settings_and_mismatched_inputs_are_named() {
        let (src, tgt, gt) = two_objects(100);
        let zero = PatchRefineParams {
            patches: 0,
            ..Default::default()
        };
        let e = refine_flow_by_patches(&src, &tgt, &gt, &zero).unwrap_err();
        assert!(e.to_string().contains("patch"), "{e}");
        let keep = PatchRefineParams {
            keep: 1.5,
            ..Default::default()
        };
        let e = refine_flow_by_patches(&src, &tgt, &gt, &keep).unwrap_err();
        assert!(e.to_string().contains("keep"), "{e}");
        let e = refine_flow_by_patches(&src, &tgt, &gt[..10], &PatchRefineParams::default())
            .unwrap_err();
        assert!(
            matches!(e, GeomError::LengthMismatch { what: "flow", .. }),
            "{e}"
        );
    }
}
