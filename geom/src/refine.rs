//! Piecewise-rigid refinement of a scene flow: scenes are made of rigid things, so a flow that
//! is right to within a few decimetres can be pulled onto the target surface patch by patch.
//!
//! The source is covered by patches (the nearest points of farthest-point-sampled seeds). In
//! each pass, each patch starts from the rigid motion that best explains its flow (Kabsch) and
//! from the best placed of its neighbours' motions of the last pass, runs a few trimmed ICP
//! alternations against the whole target (point-to-plane by default), and keeps the result
//! only if it lies closer to the target than the flow it started from. Every point then moves
//! by its nearest patches' motions, blended by inverse seed distance and by how close each
//! lands it to the target. After the passes, adjacent patches that move alike are fitted as
//! one rigid body, whose motion a patch takes where it fits that patch about as well: on a
//! flat part of an object only the rest of the body says where along the surface it belongs.
//! By default two more rounds of one pass and one merge follow.
//!
//! A patch is a small piece of surface that fits as well on a wrong surface as on the right
//! one, so where the flow misses an object by more than ICP pulls in, the patches settle
//! wrongly. The object search ([`PatchRefineParams::object_search`], on by default) splits
//! the source into spatially separate pieces, fits each piece as a whole from a grid of
//! translations around the rigid fit of its flow, runs the refinement again from those fits,
//! and gives each piece whichever places it closer to the target: the two refined flows or
//! the whole-piece fit itself (patches slide along a wide flat piece such as a wall).
//! Validation split (`rcp-eval --sim things --count 8 --seed 100|200 --iters 7
//! --refine-object-search R`, session 8), EPE3D: none 0.052 and 0.029; R = 0.5 m (the
//! default) 0.041 and 0.025; 0.8 0.039 and 0.024; 1.0 0.039 and 0.023; 1.2 0.043 and 0.025;
//! on 30 more pairs (`--count 30 --seed 300`) 0.5 gave 0.031 and 1.0 0.032, which decided.
//! LiDAR sweeps (seed 100): 0.0012 with 0.5 and 1.0. Letting the whole-piece fits compete as
//! well took 0.041 / 0.025 / 0.031 (seeds 100 / 200 / 300) to 0.041 / 0.023 / 0.028 at no
//! cost. It about doubles the refinement time. Preferring the whole-piece fit wherever it is
//! within [`objects::RIGID_SLACK`] (6 %) of the best placed candidate took them to 0.040 /
//! 0.018 / 0.026 (session 9; LiDAR 0.0012 unchanged), again at no cost.
//!
//! Measured with the shipped flow weights on the validation split (`rcp-eval --sim things|lidar
//! --count 8 --seed 100 --iters 7`, session 7): things-like EPE3D 0.141 m for the network
//! alone, 0.060 with these defaults but no body merge, 0.057 with one merge round, 0.052 with
//! three (seed 200: 0.042, 0.034, 0.029); LiDAR 0.094 alone, 0.002 refined. The HPLFlowNet
//! convention draws both clouds from the same surface samples, which favours fitting onto
//! points; with 2 cm of independent noise on every target point (`--target-noise 0.02`, 30
//! held-out pairs) the defaults still took things-like scenes from 0.142 to 0.069 and LiDAR
//! from 0.126 to 0.016.

use rayon::prelude::*;

use crate::objects::{self, root};
use crate::{
    GeomError, GridIndex, KnnIndex, RigidTransform, canonical_start, farthest_point_sampling,
    gather_points, kabsch, normals, point_to_plane_step, three_nn_weights,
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
    /// Passes before the first body merge, each starting from the last one's flow (the
    /// patches re-fit to the blended flow).
    pub passes: usize,
    /// Where several patches cover a point, each patch's motion is weighted by its inverse
    /// seed distance over (this floor + the moved point's distance to the target), in metres:
    /// the patch that lands the point on the target wins at an object's border.
    pub residual_floor: f32,
    /// Fit each alternation along the target's normals (point-to-plane) instead of onto the
    /// matched points (Kabsch).
    pub point_to_plane: bool,
    /// From the second pass on, each patch also tries the best placed of its own and its
    /// this many nearest patches' motions of the last pass (0: its own flow only).
    pub borrow_from: usize,
    /// After the passes, adjacent patches whose motions differ by less than this (metres, mean
    /// over a patch) are fitted as one rigid body (0: no merge).
    pub merge_distance: f32,
    /// Body merges: the first after the passes, each later one after one more pass that starts
    /// from the merged motions (0: no merge).
    pub merge_rounds: usize,
    /// Object search (metres; 0: off): the source is split into spatially separate pieces;
    /// each piece of at least [`OBJECT_MIN_POINTS`] is also fitted as a whole from the
    /// translations of the rigid fit of its flow on a grid this far each way; the refinement
    /// runs again from those fits, and each piece keeps whichever of the two refined flows and
    /// its whole-piece fit places it closer to the target (the whole-piece fit where it is
    /// about as close, see [`objects::RIGID_SLACK`]).
    pub object_search: f32,
}

/// Neighbours of the target normals' covariance.
const NORMAL_NEIGHBOURS: usize = 10;

impl Default for PatchRefineParams {
    fn default() -> Self {
        Self {
            patches: 256,
            patch_points: 256,
            iterations: 5,
            keep: 0.9,
            passes: 3,
            residual_floor: 0.01,
            point_to_plane: true,
            borrow_from: 8,
            merge_distance: 0.1,
            merge_rounds: 3,
            object_search: 0.5,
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
        if !(self.merge_distance >= 0.0 && self.merge_distance.is_finite()) {
            return Err(GeomError::Degenerate(format!(
                "patch refinement merge distance {} is not a distance",
                self.merge_distance
            )));
        }
        if !(self.object_search >= 0.0 && self.object_search.is_finite()) {
            return Err(GeomError::Degenerate(format!(
                "patch refinement object search {} is not a distance",
                self.object_search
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

/// Mean of the smallest `keep` share of the distances `d` (sorted in place; 0 when empty): a
/// trimmed alignment cost, blind to the part of a cloud the other one lacks.
pub fn trimmed_mean(d: &mut [f32], keep: f64) -> f32 {
    d.sort_by(f32::total_cmp);
    let n = ((d.len() as f64 * keep).ceil() as usize).clamp(1, d.len().max(1));
    d[..n.min(d.len())].iter().sum::<f32>() / n as f32
}

/// Distance of each point to the nearest target point.
fn distances(points: &[[f32; 3]], tgt: &KnnIndex) -> Vec<f32> {
    points.iter().map(|p| tgt.nearest(*p).1.sqrt()).collect()
}

/// The target of a trimmed ICP: its points, their index and, for point-to-plane fits, their
/// normals.
pub struct IcpTarget<'a> {
    pub points: &'a [[f32; 3]],
    pub index: KnnIndex,
    pub normals: Option<Vec<[f32; 3]>>,
}

impl<'a> IcpTarget<'a> {
    /// Indexes `points`; with `point_to_plane` also estimates their normals.
    pub fn new(points: &'a [[f32; 3]], point_to_plane: bool) -> Self {
        Self {
            points,
            index: KnnIndex::new(points),
            normals: point_to_plane
                .then(|| normals(points, &GridIndex::new(points), NORMAL_NEIGHBOURS)),
        }
    }

    /// Mean distance of the nearest `keep` share of `moved` to the target.
    pub fn trimmed_cost(&self, moved: &[[f32; 3]], keep: f64) -> f32 {
        trimmed_mean(&mut distances(moved, &self.index), keep)
    }
}

/// Trimmed ICP of the rigid body `src` onto `target` from `start`: each of `iterations`
/// alternations matches every moved point to its nearest target point and fits the nearest
/// `keep` share of the matches, along the target's normals when it has them (point-to-plane)
/// or onto the matched points (Kabsch). Stops early where a fit is degenerate or has
/// converged ([`CONVERGED_STEP`]).
pub fn trimmed_icp(
    src: &[[f32; 3]],
    target: &IcpTarget,
    start: RigidTransform,
    iterations: usize,
    keep: f64,
) -> RigidTransform {
    let mut current = start;
    let mut order: Vec<usize> = Vec::with_capacity(src.len());
    for _ in 0..iterations {
        let moved = current.apply_all(src);
        let matches: Vec<(u32, f32)> = moved.iter().map(|p| target.index.nearest(*p)).collect();
        order.clear();
        order.extend(0..src.len());
        let n = ((src.len() as f64 * keep).ceil() as usize).clamp(3.min(src.len()), src.len());
        if n < order.len() {
            // the n nearest matches, in no particular order
            order.select_nth_unstable_by(n - 1, |&i, &j| matches[i].1.total_cmp(&matches[j].1));
        }
        let kept = &order[..n];
        let from: Vec<[f32; 3]> = kept.iter().map(|&i| moved[i]).collect();
        let to: Vec<[f32; 3]> = kept
            .iter()
            .map(|&i| target.points[matches[i].0 as usize])
            .collect();
        let update = match &target.normals {
            Some(nrm) => {
                let n_to: Vec<[f32; 3]> =
                    kept.iter().map(|&i| nrm[matches[i].0 as usize]).collect();
                point_to_plane_step(&from, &to, &n_to, &vec![1.0; n])
            }
            None => kabsch(&from, &to, None).ok(),
        };
        let Some(update) = update else {
            break;
        };
        current = update.compose(&current);
        let largest_step = from
            .iter()
            .map(|p| crate::squared_distance(update.apply(*p), *p))
            .fold(0.0f32, f32::max)
            .sqrt();
        if largest_step < CONVERGED_STEP {
            break;
        }
    }
    current
}

/// [`trimmed_icp`] stops once an alternation moves no fitted point farther than this (in the
/// clouds' unit: metres for scenes).
const CONVERGED_STEP: f32 = 1e-5;

/// One patch (`a` moved to `b` by the flow): its refined motion, or None where refinement did
/// not bring it closer to the target than the flow it started from. Besides the motion that
/// explains its flow, the patch also tries the best placed of `borrowed` (its neighbours'
/// motions from the last pass), so that a motion found on one part of an object can spread
/// to the parts where the flow was too far off.
fn refine_patch(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    borrowed: &[RigidTransform],
    target: &IcpTarget,
    params: &PatchRefineParams,
) -> Option<RigidTransform> {
    let placed = |t: &RigidTransform| target.trimmed_cost(&t.apply_all(a), params.keep);
    let mut starts: Vec<RigidTransform> = kabsch(a, b, None).ok().into_iter().collect();
    if let Some(best) = borrowed
        .iter()
        .map(|t| (t, placed(t)))
        .min_by(|x, y| x.1.total_cmp(&y.1))
    {
        starts.push(*best.0);
    }
    let mut best: Option<(RigidTransform, f32)> = None;
    for start in starts {
        let refined = trimmed_icp(a, target, start, params.iterations, params.keep);
        let cost = placed(&refined);
        if best.is_none_or(|(_, c)| cost < c) {
            best = Some((refined, cost));
        }
    }
    let (refined, cost) = best?;
    (cost < target.trimmed_cost(b, params.keep)).then_some(refined)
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
    let patches = Patches::new(src, params);
    let target = IcpTarget::new(tgt, params.point_to_plane);
    let refined = refine_from(src, &target, flow, &patches, params);
    if params.object_search <= 0.0 {
        return Ok(refined);
    }
    let pieces = objects::separate_pieces(src, &patches.src_index);
    let Some(restarted) = objects::searched_starts(
        src,
        &target,
        flow,
        &pieces,
        OBJECT_MIN_POINTS,
        params.object_search,
        params.keep,
    ) else {
        return Ok(refined);
    };
    let alternative = refine_from(src, &target, &restarted, &patches, params);
    // the whole-piece fits themselves compete too: on a wide flat piece (a wall) the patches
    // slide along the surface, where only the whole piece says where it belongs
    Ok(objects::best_per_piece(
        src,
        &target,
        &[&refined, &alternative, &restarted],
        &pieces,
        params.keep,
    ))
}

/// Pieces of the source with fewer points than this keep the patches' flow without an object
/// search.
pub const OBJECT_MIN_POINTS: usize = 64;

/// The passes and body merges of [`refine_flow_by_patches`] from `flow`.
fn refine_from(
    src: &[[f32; 3]],
    target: &IcpTarget,
    flow: &[[f32; 3]],
    patches: &Patches,
    params: &PatchRefineParams,
) -> Vec<[f32; 3]> {
    let mut flow = flow.to_vec();
    let mut motions = vec![None; patches.count()];
    for _ in 0..params.passes {
        (flow, motions) = refine_pass(src, target, &flow, &motions, patches, params);
    }
    let merges = if params.merge_distance > 0.0 {
        params.merge_rounds
    } else {
        0
    };
    for round in 0..merges {
        // each merge after the first follows one more pass
        if round > 0 {
            (flow, motions) = refine_pass(src, target, &flow, &motions, patches, params);
        }
        let moved = moved_by(src, &flow);
        motions = consolidate(src, target, &moved, &motions, patches, params);
        flow = blend(src, target, &moved, &motions, patches, params);
    }
    flow
}

/// `src` moved by `flow`.
fn moved_by(src: &[[f32; 3]], flow: &[[f32; 3]]) -> Vec<[f32; 3]> {
    src.iter()
        .zip(flow)
        .map(|(p, f)| [p[0] + f[0], p[1] + f[1], p[2] + f[2]])
        .collect()
}

/// A patch may take its rigid body's motion where that places it at most this much worse
/// (relative, plus [`MERGE_TOLERANCE_M`]) than its own: on a flat patch every motion sliding
/// along the plane fits equally well, and only the rest of the body says which is right.
const MERGE_SLACK: f32 = 0.03;
const MERGE_TOLERANCE_M: f32 = 0.0005;

/// Rigid bodies from the patches: adjacent patches whose motions move the first one's points
/// to within `merge_distance` of each other (mean) join one body; each body of two or more
/// patches is fitted as a whole by trimmed ICP from the rigid fit of its current flow, and its
/// motion replaces a patch's own where it places that patch about as well (see
/// [`MERGE_SLACK`]).
fn consolidate(
    src: &[[f32; 3]],
    target: &IcpTarget,
    moved: &[[f32; 3]],
    motions: &[Option<RigidTransform>],
    patches: &Patches,
    params: &PatchRefineParams,
) -> Vec<Option<RigidTransform>> {
    let count = patches.count();
    // each patch's motion: its refined one, else the rigid fit of the flow it kept
    let own: Vec<Option<RigidTransform>> = (0..count)
        .into_par_iter()
        .map(|j| {
            motions[j].or_else(|| kabsch(patches.source(j), &patches.gather(j, moved), None).ok())
        })
        .collect();
    let mut parent: Vec<usize> = (0..count).collect();
    for (j, adjacent) in patches.neighbours.chunks(patches.adjacent).enumerate() {
        let Some(mj) = own[j] else { continue };
        let a = patches.source(j);
        for &i in adjacent {
            let i = i as usize;
            let Some(mi) = own[i] else { continue };
            if i == j {
                continue;
            }
            let gap = a
                .iter()
                .map(|p| crate::squared_distance(mj.apply(*p), mi.apply(*p)).sqrt())
                .sum::<f32>()
                / a.len() as f32;
            if gap < params.merge_distance {
                let (ri, rj) = (root(&mut parent, i), root(&mut parent, j));
                parent[ri] = rj;
            }
        }
    }
    let mut bodies: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for j in 0..count {
        let r = root(&mut parent, j);
        bodies.entry(r).or_default().push(j);
    }
    let mut out: Vec<Option<RigidTransform>> = motions.to_vec();
    let fitted: Vec<(Vec<usize>, Option<RigidTransform>)> = bodies
        .into_values()
        .filter(|b| b.len() > 1)
        .collect::<Vec<_>>()
        .into_par_iter()
        .map(|body| {
            let mut taken = vec![false; src.len()];
            let mut idx = Vec::new();
            for &j in &body {
                for &i in &patches.members[j * patches.size..(j + 1) * patches.size] {
                    if !std::mem::replace(&mut taken[i as usize], true) {
                        idx.push(i as usize);
                    }
                }
            }
            let a: Vec<[f32; 3]> = idx.iter().map(|&i| src[i]).collect();
            let b: Vec<[f32; 3]> = idx.iter().map(|&i| moved[i]).collect();
            let motion = kabsch(&a, &b, None)
                .ok()
                .map(|start| trimmed_icp(&a, target, start, 2 * params.iterations, params.keep));
            (body, motion)
        })
        .collect();
    for (body, motion) in fitted {
        let Some(m) = motion else { continue };
        for j in body {
            let a = patches.source(j);
            let cost = |t: &RigidTransform| target.trimmed_cost(&t.apply_all(a), params.keep);
            // a patch without a refined motion kept its flow: that is what the body must beat
            let own_cost = match motions[j] {
                Some(t) => cost(&t),
                None => target.trimmed_cost(&patches.gather(j, moved), params.keep),
            };
            if cost(&m) <= own_cost * (1.0 + MERGE_SLACK) + MERGE_TOLERANCE_M {
                out[j] = Some(m);
            }
        }
    }
    out
}

/// The patch cover of the source, fixed over the passes.
struct Patches {
    /// `size` source indices per patch.
    members: Vec<u32>,
    /// The source points of `members`, in the same order.
    points: Vec<[f32; 3]>,
    size: usize,
    /// Each seed's `adjacent` nearest seeds (itself first).
    neighbours: Vec<u32>,
    adjacent: usize,
    /// Each source point's 3 nearest seeds and their inverse-distance weights.
    near: Vec<u32>,
    weights: Vec<f32>,
    /// The source's index (also splits it into pieces for the object search).
    src_index: KnnIndex,
}

impl Patches {
    /// Seeds by farthest-point sampling, each with its `patch_points` nearest source points.
    fn new(src: &[[f32; 3]], params: &PatchRefineParams) -> Self {
        let seeds_idx =
            farthest_point_sampling(src, params.patches.min(src.len()), canonical_start(src));
        let seeds = gather_points(src, &seeds_idx);
        let size = params.patch_points.min(src.len());
        let src_index = KnnIndex::new(src);
        let (members, _) = src_index.knn(&seeds, size);
        let seed_index = KnnIndex::new(&seeds);
        let (near, weights) = three_nn_weights(&seed_index, src);
        let adjacent = (params.borrow_from + 1).min(seeds.len());
        let (neighbours, _) = seed_index.knn(&seeds, adjacent);
        Self {
            points: gather_points(src, &members),
            members,
            size,
            neighbours,
            adjacent,
            near,
            weights,
            src_index,
        }
    }

    fn count(&self) -> usize {
        self.members.len() / self.size
    }

    /// Patch `j`'s source points.
    fn source(&self, j: usize) -> &[[f32; 3]] {
        &self.points[j * self.size..(j + 1) * self.size]
    }

    /// Patch `j`'s points taken from `cloud` (one entry per source point).
    fn gather(&self, j: usize, cloud: &[[f32; 3]]) -> Vec<[f32; 3]> {
        self.members[j * self.size..(j + 1) * self.size]
            .iter()
            .map(|&i| cloud[i as usize])
            .collect()
    }
}

/// One pass of [`refine_flow_by_patches`].
fn refine_pass(
    src: &[[f32; 3]],
    target: &IcpTarget,
    flow: &[[f32; 3]],
    previous: &[Option<RigidTransform>],
    patches: &Patches,
    params: &PatchRefineParams,
) -> (Vec<[f32; 3]>, Vec<Option<RigidTransform>>) {
    let moved = moved_by(src, flow);
    let motions: Vec<Option<RigidTransform>> = (0..patches.count())
        .into_par_iter()
        .zip(patches.neighbours.par_chunks(patches.adjacent))
        .map(|(j, adjacent)| {
            let borrowed: Vec<RigidTransform> = adjacent
                .iter()
                .filter_map(|&i| previous[i as usize])
                .collect();
            let b = patches.gather(j, &moved);
            refine_patch(patches.source(j), &b, &borrowed, target, params)
        })
        .collect();
    let flow = blend(src, target, &moved, &motions, patches, params);
    (flow, motions)
}

/// Every point moved by its 3 nearest patches' motions (its current position where a patch
/// has none), each weighted by inverse seed distance over (floor + the moved point's distance
/// to the target).
fn blend(
    src: &[[f32; 3]],
    target: &IcpTarget,
    moved: &[[f32; 3]],
    motions: &[Option<RigidTransform>],
    patches: &Patches,
    params: &PatchRefineParams,
) -> Vec<[f32; 3]> {
    let (near, w) = (&patches.near, &patches.weights);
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
                let wj = wj / (target.index.nearest(q).1.sqrt() + params.residual_floor);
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
            let centre = [3.0 * o as f32, 0.0, 0.0];
            for p in crate::test_shapes::bumpy_blob(n, centre, 1.0, [1.2, 1.0, 0.8], [0.25, 0.15]) {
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
        for point_to_plane in [true, false] {
            let params = PatchRefineParams {
                patches: 64,
                point_to_plane,
                ..Default::default()
            };
            let refined = refine_flow_by_patches(&src, &tgt, &noisy, &params).unwrap();
            let before = epe(&noisy, &gt);
            let after = epe(&refined, &gt);
            assert!(before > 0.05, "noise too small to test: {before}");
            assert!(
                after < 0.25 * before,
                "point to plane {point_to_plane}: EPE {before} -> {after}"
            );
        }
    }

    /// Two objects whose flow is off by a third of a metre, one of them by more than ICP pulls
    /// in: with the object search every piece of the source ends at least as well placed as
    /// without it (each piece keeps the better of the two refined flows), and no worse overall.
    #[test]
    fn the_object_search_leaves_no_piece_worse_placed() {
        let (src, tgt, gt) = two_objects(1500);
        let off: Vec<[f32; 3]> = gt
            .iter()
            .enumerate()
            .map(|(i, g)| {
                let d = if i < 1500 { 0.05 } else { 0.35 };
                [g[0] + d, g[1] - d, g[2] + 0.5 * d]
            })
            .collect();
        let with = PatchRefineParams {
            patches: 64,
            ..Default::default()
        };
        let without = PatchRefineParams {
            object_search: 0.0,
            ..with.clone()
        };
        let a = refine_flow_by_patches(&src, &tgt, &off, &without).unwrap();
        let b = refine_flow_by_patches(&src, &tgt, &off, &with).unwrap();
        let target = IcpTarget::new(&tgt, true);
        let pieces = objects::separate_pieces(&src, &KnnIndex::new(&src));
        for piece in &pieces {
            let placed = |f: &[[f32; 3]]| {
                target.trimmed_cost(&objects::moved_rows(&src, f, piece), with.keep)
            };
            assert!(
                placed(&b) <= placed(&a),
                "a piece of {} points",
                piece.len()
            );
        }
        assert!(
            epe(&b, &gt) <= epe(&a, &gt) + 1e-4,
            "{} vs {}",
            epe(&b, &gt),
            epe(&a, &gt)
        );
    }

    /// A floor with a bump on it, one rigid body, and a flow whose floor part slides 5 cm along
    /// the floor. The target samples the surfaces elsewhere (no exact copies of source points),
    /// so the floor alone barely says where along it a patch belongs; the bump does.
    #[test]
    fn a_slide_along_a_flat_part_is_fixed_by_the_rest_of_the_body() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut scene = |jitter: f32, blob_points: usize| {
            let mut pts = Vec::new();
            for i in 0..48 {
                for j in 0..48 {
                    let (dx, dz) = if jitter > 0.0 {
                        (
                            rng.random_range(-jitter..jitter),
                            rng.random_range(-jitter..jitter),
                        )
                    } else {
                        (0.0, 0.0)
                    };
                    pts.push([i as f32 * 0.1 + dx, 0.0, j as f32 * 0.1 + dz]);
                }
            }
            let floor = pts.len();
            let (blob, _, _) = two_objects(blob_points);
            pts.extend(
                blob[..blob_points]
                    .iter()
                    .map(|p| [p[0] + 2.4, p[1] + 1.0, p[2] + 2.4]),
            );
            (pts, floor)
        };
        let motion = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.02, 0.03, -0.01),
            Vector3::new(0.1, 0.03, -0.05),
        );
        let (src, floor) = scene(0.0, 900);
        let tgt = motion.apply_all(&scene(0.05, 850).0);
        let gt: Vec<[f32; 3]> = src
            .iter()
            .map(|p| {
                let q = motion.apply(*p);
                [q[0] - p[0], q[1] - p[1], q[2] - p[2]]
            })
            .collect();
        let slid: Vec<[f32; 3]> = gt
            .iter()
            .enumerate()
            .map(|(i, g)| {
                if i < floor {
                    [g[0] + 0.05, g[1], g[2]]
                } else {
                    *g
                }
            })
            .collect();
        let floor_epe = |merge_distance: f32, object_search: f32| {
            let params = PatchRefineParams {
                patches: 64,
                merge_distance,
                object_search,
                ..Default::default()
            };
            let refined = refine_flow_by_patches(&src, &tgt, &slid, &params).unwrap();
            epe(&refined[..floor], &gt[..floor])
        };
        // the merge alone (the object search off: its whole-piece fit fixes the slide too)
        let (apart, merged) = (floor_epe(0.0, 0.0), floor_epe(0.1, 0.0));
        assert!(
            merged < 0.75 * apart,
            "floor EPE {apart} apart, {merged} merged"
        );
        // the defaults: the whole piece (floor and bump) fitted as one body keeps the floor
        // where it belongs
        let served = floor_epe(0.1, PatchRefineParams::default().object_search);
        assert!(
            served < 0.75 * apart,
            "floor EPE {apart} apart, {served} served"
        );
    }

    /// No merge round means no body merge, whatever the merge distance.
    #[test]
    fn zero_merge_rounds_is_no_merge() {
        let (src, tgt, gt) = two_objects(600);
        let off: Vec<[f32; 3]> = gt.iter().map(|g| [g[0] + 0.04, g[1], g[2]]).collect();
        let with = |merge_distance: f32, merge_rounds: usize| {
            let params = PatchRefineParams {
                patches: 32,
                merge_distance,
                merge_rounds,
                ..Default::default()
            };
            refine_flow_by_patches(&src, &tgt, &off, &params).unwrap()
        };
        assert_eq!(with(0.1, 0), with(0.0, 3));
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
