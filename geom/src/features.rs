//! A rotation-invariant global registration: Fast Point Feature Histograms (Rusu et al., ICRA
//! 2009) matched between two clouds, and RANSAC over triples of matches. Local ICP, and a
//! grid of starting rotations, keep a body in the basin it starts in; a feature match does
//! not depend on where the body starts, so it reaches poses that no start of a grid lies
//! near.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use nalgebra::Vector3;

use crate::neighbours::{GridIndex, KnnIndex};
use crate::plane::normals;
use crate::transform::RigidTransform;
use crate::{kabsch, squared_distance};

/// Bins of each of the three angle histograms of a descriptor.
const BINS: usize = 11;

/// Length of an FPFH descriptor: three angle histograms of [`BINS`] bins.
pub const FPFH_LEN: usize = 3 * BINS;

/// One point's descriptor: each of its three histograms sums to 100 (all zero for a point
/// without neighbours).
pub type Fpfh = [f32; FPFH_LEN];

/// Neighbours of each point for its normal (as the ICP targets' normals).
const NORMAL_NEIGHBOURS: usize = 10;

/// Unit normals of `points` ([`normals`] of the 10 nearest), each turned away from the cloud's
/// centroid: FPFH needs consistently signed normals, and on a body's surface seen from around
/// it, away from the centroid is outwards for most points.
pub fn outward_normals(points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    if points.is_empty() {
        return Vec::new();
    }
    let n = points.len() as f32;
    let c = points
        .iter()
        .fold(Vector3::zeros(), |a, p| a + Vector3::from(*p) / n);
    normals(points, &GridIndex::new(points), NORMAL_NEIGHBOURS)
        .into_iter()
        .zip(points)
        .map(|(m, p)| {
            let m = Vector3::from(m);
            let m = if m.dot(&(Vector3::from(*p) - c)) < 0.0 {
                -m
            } else {
                m
            };
            m.into()
        })
        .collect()
}

fn bin(x: f32, lo: f32, hi: f32) -> usize {
    (((x - lo) / (hi - lo) * BINS as f32) as isize).clamp(0, BINS as isize - 1) as usize
}

/// The FPFH descriptor of every point of `points` (with `normals`, unit and consistently
/// signed: [`outward_normals`]) over its neighbours within `radius`. Invariant to rotating
/// and moving the cloud (normals turned with it). As in the paper, a point's histogram adds
/// its neighbours' simplified histograms weighted by 1/distance (PCL and Open3D use
/// 1/distance²), and the frame's second axis is u x d (PCL's d x u mirrored), so the
/// descriptors are consistent with each other, not with PCL's. Every neighbour within the
/// radius counts (no cap), which the callers bound by the cloud's size.
pub fn fpfh(points: &[[f32; 3]], normals: &[[f32; 3]], radius: f32) -> Vec<Fpfh> {
    let index = KnnIndex::new(points);
    let neighbours: Vec<Vec<(u32, f32)>> = points
        .par_iter()
        .map(|p| {
            let mut near = index.within_radius(*p, radius);
            near.retain(|&(_, d2)| d2 > 0.0);
            near
        })
        .collect();
    let point = |i: usize| Vector3::from(points[i]);
    let normal = |i: usize| Vector3::from(normals[i]);
    // simplified point feature histograms (each normalised): the Darboux-frame angles of each
    // point's pairs
    let spfh: Vec<Fpfh> = neighbours
        .par_iter()
        .enumerate()
        .map(|(i, near)| {
            let mut h = [0.0f32; FPFH_LEN];
            for &(j, d2) in near {
                let j = j as usize;
                let d = (point(j) - point(i)) * (1.0 / d2.sqrt());
                // the frame sits on the point whose normal is closer to the line between them
                let (u, other, d) = if normal(i).dot(&d).abs() >= normal(j).dot(&d).abs() {
                    (normal(i), normal(j), d)
                } else {
                    (normal(j), normal(i), -d)
                };
                let v = u.cross(&d);
                let v_len = v.norm();
                if v_len < 1e-9 {
                    continue;
                }
                let v = v * (1.0 / v_len);
                let w = u.cross(&v);
                h[bin(v.dot(&other), -1.0, 1.0)] += 1.0;
                h[BINS + bin(u.dot(&d), -1.0, 1.0)] += 1.0;
                h[2 * BINS
                    + bin(
                        w.dot(&other).atan2(u.dot(&other)),
                        -std::f32::consts::PI,
                        std::f32::consts::PI,
                    )] += 1.0;
            }
            normalised(h)
        })
        .collect();
    neighbours
        .par_iter()
        .enumerate()
        .map(|(i, near)| {
            let mut h = spfh[i];
            if !near.is_empty() {
                let share = 1.0 / near.len() as f32;
                for &(j, d2) in near {
                    let w = share / d2.sqrt();
                    let theirs = &spfh[j as usize];
                    h.iter_mut().zip(theirs).for_each(|(a, b)| *a += w * b);
                }
            }
            normalised(h)
        })
        .collect()
}

/// `h` with each of its three histograms scaled to sum 100 (an empty one stays zero).
fn normalised(mut h: Fpfh) -> Fpfh {
    for part in h.chunks_mut(BINS) {
        let sum: f32 = part.iter().sum();
        if sum > 0.0 {
            part.iter_mut().for_each(|x| *x *= 100.0 / sum);
        }
    }
    h
}

/// For every source descriptor, the index of the nearest target descriptor (Euclidean, by
/// kiddo's k-d tree): one putative match per source point. Empty when either side is.
pub fn feature_matches(src: &[Fpfh], tgt: &[Fpfh]) -> Vec<(u32, u32)> {
    if src.is_empty() || tgt.is_empty() {
        return Vec::new();
    }
    // kiddo's immutable tree fails only beyond u32 items, and callers send at most 2048
    let tree: ImmutableKdTree<f32, FPFH_LEN> =
        ImmutableKdTree::new_from_slice(tgt).expect("kd-tree construction");
    src.par_iter()
        .enumerate()
        .map(|(i, f)| {
            let r = tree
                .query(f)
                .nearest_one::<SquaredEuclidean<f32>>()
                .execute();
            (i as u32, r.item)
        })
        .collect()
}

/// How [`ransac_poses`] samples and keeps hypotheses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacParams {
    /// Triples of matches drawn (rounded up to a multiple of the 16 streams they are drawn
    /// from).
    pub triples: usize,
    /// A match is an inlier of a hypothesis when the moved source point lies this close to
    /// its target point.
    pub inlier_distance: f32,
    /// A triple is fitted only when each of its edges is at least this long in the source and
    /// the shorter of each edge's two lengths (source, target) is at least this share of the
    /// longer: a rigid motion keeps lengths.
    pub min_edge: f32,
    pub edge_ratio: f32,
    /// How many hypotheses come back, the most inliers first, each at least `distinct_deg` or
    /// `distinct_distance` apart from every one before it.
    pub hypotheses: usize,
    pub distinct_deg: f64,
    pub distinct_distance: f64,
    /// Seed of the triples drawn (the result is the same for the same input and seed).
    pub seed: u64,
}

/// The [`RansacParams::hypotheses`] rigid motions, fitted (Kabsch) to triples of `matches`
/// (source index, target index) and admitted by `admit`, that most matches agree with:
/// (motion, inliers), the most first. Empty with fewer than 3 matches.
pub fn ransac_poses(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    matches: &[(u32, u32)],
    params: &RansacParams,
    admit: &(dyn Fn(&RigidTransform) -> bool + Sync),
) -> Vec<(RigidTransform, usize)> {
    if matches.len() < 3 || params.hypotheses == 0 {
        return Vec::new();
    }
    const CHUNKS: u64 = 16;
    let pair = |m: (u32, u32)| (src[m.0 as usize], tgt[m.1 as usize]);
    let min_edge2 = params.min_edge * params.min_edge;
    let ratio2 = params.edge_ratio * params.edge_ratio;
    let inlier2 = params.inlier_distance * params.inlier_distance;
    let mut hypotheses: Vec<(RigidTransform, usize)> = (0..CHUNKS)
        .into_par_iter()
        .flat_map_iter(|chunk| {
            let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
            rng.set_stream(chunk);
            let draws = params.triples.div_ceil(CHUNKS as usize);
            let mut found = Vec::new();
            for _ in 0..draws {
                let triple: [([f32; 3], [f32; 3]); 3] =
                    std::array::from_fn(|_| pair(matches[rng.random_range(0..matches.len())]));
                let rigid = (0..3).all(|a| {
                    let b = (a + 1) % 3;
                    let ds = squared_distance(triple[a].0, triple[b].0);
                    let dt = squared_distance(triple[a].1, triple[b].1);
                    ds >= min_edge2 && ds.min(dt) >= ratio2 * ds.max(dt)
                });
                if !rigid {
                    continue;
                }
                let from = triple.map(|t| t.0);
                let to = triple.map(|t| t.1);
                let Ok(motion) = kabsch(&from, &to, None) else {
                    continue;
                };
                if !admit(&motion) {
                    continue;
                }
                let inliers = matches
                    .iter()
                    .filter(|&&m| {
                        let (s, t) = pair(m);
                        squared_distance(motion.apply(s), t) < inlier2
                    })
                    .count();
                found.push((motion, inliers));
            }
            found
        })
        .collect();
    // most inliers first; ties keep the order drawn, so the result is deterministic
    hypotheses.sort_by_key(|h| std::cmp::Reverse(h.1));
    let mut kept: Vec<(RigidTransform, usize)> = Vec::with_capacity(params.hypotheses);
    for h in hypotheses {
        let distinct = kept.iter().all(|k| {
            let apart = k.0.inverse().compose(&h.0);
            apart.angle_degrees() > params.distinct_deg
                || apart.translation.norm() > params.distinct_distance
        });
        if distinct {
            kept.push(h);
            if kept.len() == params.hypotheses {
                break;
            }
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    /// An ellipsoid with bumps: no symmetry, so one pose aligns it.
    fn body() -> Vec<[f32; 3]> {
        crate::fibonacci_sphere(1500)
            .into_iter()
            .map(|p| {
                let bump = 1.0 + 0.15 * (3.0 * p[0]).sin() * (2.0 * p[1] + 1.0).cos();
                [
                    0.8 * p[0] * bump,
                    0.5 * p[1] * bump,
                    0.35 * p[2] * bump + 0.1 * p[0] * p[0],
                ]
            })
            .collect()
    }

    fn params(triples: usize) -> RansacParams {
        RansacParams {
            triples,
            inlier_distance: 0.05,
            min_edge: 0.05,
            edge_ratio: 0.9,
            hypotheses: 3,
            distinct_deg: 10.0,
            distinct_distance: 0.1,
            seed: 7,
        }
    }

    /// Panics unless `found` lies within `deg` degrees and `distance` of `truth`.
    fn assert_near(found: &RigidTransform, truth: &RigidTransform, deg: f64, distance: f64) {
        let off = found.inverse().compose(truth);
        assert!(
            off.angle_degrees() < deg && off.translation.norm() < distance,
            "{:.2} deg / {:.4} off",
            off.angle_degrees(),
            off.translation.norm()
        );
    }

    fn turned() -> RigidTransform {
        RigidTransform::new(
            UnitQuaternion::from_euler_angles(1.9, -0.7, 2.4),
            Vector3::new(0.3, -0.2, 0.4),
        )
    }

    #[test]
    fn descriptors_do_not_change_when_the_cloud_is_turned_and_moved() {
        let points = body();
        let moved = turned().apply_all(&points);
        let (a, b) = (
            fpfh(&points, &outward_normals(&points), 0.25),
            fpfh(&moved, &outward_normals(&moved), 0.25),
        );
        // a neighbour at the radius's edge or an angle on a bin's edge may flip with rounding:
        // nearly every descriptor stays within 1 (L1, of 300)
        let moved: Vec<f32> = a
            .iter()
            .zip(&b)
            .map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs()).sum())
            .collect();
        let kept = moved.iter().filter(|&&m| m < 1.0).count();
        assert!(
            kept * 100 >= moved.len() * 99,
            "{kept} of {} descriptors kept",
            moved.len()
        );
        let sums: Vec<f32> = a[0].chunks(BINS).map(|h| h.iter().sum()).collect();
        for s in sums {
            assert!((s - 100.0).abs() < 1e-3, "a histogram sums to {s}");
        }
        // and they tell points apart: not all alike
        let spread = a
            .iter()
            .map(|x| x.iter().zip(&a[0]).map(|(p, q)| (p - q).abs()).sum::<f32>())
            .fold(0.0f32, f32::max);
        assert!(spread > 20.0, "descriptors all alike ({spread})");
    }

    #[test]
    fn matched_features_recover_a_turn_of_more_than_a_hundred_degrees() {
        let points = body();
        let truth = turned();
        assert!(truth.angle_degrees() > 100.0);
        let moved = truth.apply_all(&points);
        // every other point on each side, so no match is exact
        let src: Vec<[f32; 3]> = points.iter().step_by(2).copied().collect();
        let tgt: Vec<[f32; 3]> = moved.iter().skip(1).step_by(2).copied().collect();
        let (fs, ft) = (
            fpfh(&src, &outward_normals(&src), 0.25),
            fpfh(&tgt, &outward_normals(&tgt), 0.25),
        );
        let matches = feature_matches(&fs, &ft);
        assert_eq!(matches.len(), src.len());
        let params = params(4000);
        let found = ransac_poses(&src, &tgt, &matches, &params, &|_| true);
        let (best, inliers) = found[0];
        assert!(inliers > 20, "{inliers} inliers");
        // a motion fitted to three noisy matches lands in the truth's basin, not on it
        assert_near(&best, &truth, 10.0, 0.1);
        let target = crate::IcpTarget::new(&tgt, true);
        assert_near(
            &crate::trimmed_icp(&src, &target, best, 30, 0.9),
            &truth,
            1.0,
            0.01,
        );
        // the same seed draws the same triples, on one thread as on several
        let one_thread = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| ransac_poses(&src, &tgt, &matches, &params, &|_| true));
        assert_eq!(one_thread, found);
        // a filter that refuses every motion leaves nothing
        assert!(ransac_poses(&src, &tgt, &matches, &params, &|_| false).is_empty());
    }

    #[test]
    fn too_few_matches_or_points_give_nothing() {
        let params = params(10);
        let p = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        assert!(ransac_poses(&p, &p, &[(0, 0), (1, 1)], &params, &|_| true).is_empty());
        assert!(feature_matches(&[], &[[0.0; FPFH_LEN]]).is_empty());
        assert!(fpfh(&[], &[], 0.25).is_empty());
        assert!(outward_normals(&[]).is_empty());
    }
}
