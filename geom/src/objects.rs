//! Whole objects for the flow refinement: the source split into spatially separate pieces,
//! and a search for the rigid motion of one piece that does not depend on ICP's basin.
//!
//! A patch of a few hundred points is a small piece of surface: placed anywhere on a similar
//! surface it fits as well as in the right place, so where the network's flow is off by more
//! than ICP pulls in, the patches settle on wrong surfaces that fit. A whole object is
//! distinctive enough for a direct search: its translation is scored on a grid around the
//! network's motion, and ICP runs from the best placed cells.

use rayon::prelude::*;

use crate::refine::{IcpTarget, trimmed_icp, trimmed_mean};
use crate::search::{ShiftGrid, best_shifts};
use crate::{KnnIndex, RigidTransform};

/// Neighbours each source point may link to.
const LINK_NEIGHBOURS: usize = 8;

/// A point links to those of its [`LINK_NEIGHBOURS`] nearest neighbours closer than this many
/// times the median distance to them: the sampling density changes with depth, the gap
/// between two objects is a jump far above it.
const LINK_FACTOR: f32 = 2.5;

/// Steps of the translation grid on each side of the start (11 per axis).
const SEARCH_STEPS: u16 = 5;

/// Points of an object that score each translation.
const SEARCH_POINTS: usize = 128;

/// Best placed translations that ICP refines.
const SEARCH_KEEP: usize = 5;

/// ICP alternations of an object fit.
const OBJECT_ICP_ITERATIONS: usize = 30;

/// Disjoint-set root with path halving.
pub(crate) fn root(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// The connected pieces of `points` (indices, each piece in increasing order, pieces ordered
/// by their first index): each point is linked to its near neighbours (see [`LINK_FACTOR`]).
pub(crate) fn separate_pieces(points: &[[f32; 3]], index: &KnnIndex) -> Vec<Vec<u32>> {
    let k = (LINK_NEIGHBOURS + 1).min(points.len());
    if k < 2 {
        return (0..points.len() as u32).map(|i| vec![i]).collect();
    }
    let (idx, d2) = index.knn(points, k);
    let mut parent: Vec<usize> = (0..points.len()).collect();
    let mut sorted = Vec::with_capacity(k);
    for i in 0..points.len() {
        let row = i * k..(i + 1) * k;
        // the first neighbour of a point is itself (or a duplicate of it); knn distances are
        // squared, so the median is compared squared too
        sorted.clear();
        sorted.extend_from_slice(&d2[row.start + 1..row.end]);
        sorted.sort_by(f32::total_cmp);
        let limit = LINK_FACTOR * LINK_FACTOR * sorted[sorted.len() / 2];
        for (&j, &dist) in idx[row.clone()].iter().zip(&d2[row]).skip(1) {
            if dist <= limit {
                let (a, b) = (root(&mut parent, i), root(&mut parent, j as usize));
                parent[a] = b;
            }
        }
    }
    let mut piece_of = vec![usize::MAX; points.len()];
    let mut pieces: Vec<Vec<u32>> = Vec::new();
    for i in 0..points.len() {
        let r = root(&mut parent, i);
        if piece_of[r] == usize::MAX {
            piece_of[r] = pieces.len();
            pieces.push(Vec::new());
        }
        pieces[piece_of[r]].push(i as u32);
    }
    pieces
}

/// The rigid motion of the body `a` onto `target`: trimmed ICP from `start` and from the
/// [`SEARCH_KEEP`] translations of `start` on a grid of `radius` each way that best place a
/// subsample of `a`; the best placed result (trimmed mean distance, nearest `keep` share) and
/// its cost.
pub(crate) fn searched_fit(
    a: &[[f32; 3]],
    target: &IcpTarget,
    start: RigidTransform,
    radius: f32,
    keep: f64,
) -> (RigidTransform, f32) {
    let cost = |t: &RigidTransform| target.trimmed_cost(&t.apply_all(a), keep);
    let refine = |s: RigidTransform| {
        let r = trimmed_icp(a, target, s, OBJECT_ICP_ITERATIONS, keep);
        (r, cost(&r))
    };
    let first = refine(start);
    if radius <= 0.0 || a.is_empty() {
        return first;
    }
    let grid = ShiftGrid {
        radius,
        steps: SEARCH_STEPS,
        sample_points: SEARCH_POINTS,
        starts: SEARCH_KEEP,
    };
    let mut best = first;
    for shifted in best_shifts(a, target, &start, &grid, keep) {
        let r = refine(shifted);
        if r.1 < best.1 {
            best = r;
        }
    }
    best
}

/// The rows `rows` of `src` moved by `flow`.
pub(crate) fn moved_rows(src: &[[f32; 3]], flow: &[[f32; 3]], rows: &[u32]) -> Vec<[f32; 3]> {
    rows.iter()
        .map(|&i| {
            let (p, f) = (src[i as usize], flow[i as usize]);
            [p[0] + f[0], p[1] + f[1], p[2] + f[2]]
        })
        .collect()
}

/// Each piece of at least `min_points` moved by its [`searched_fit`] from the rigid fit of
/// `flow` over it, where that places the piece closer to the target than `flow` does; None
/// when no piece changed.
pub(crate) fn searched_starts(
    src: &[[f32; 3]],
    target: &IcpTarget,
    flow: &[[f32; 3]],
    pieces: &[Vec<u32>],
    min_points: usize,
    radius: f32,
    keep: f64,
) -> Option<Vec<[f32; 3]>> {
    let fits: Vec<(usize, RigidTransform)> = pieces
        .par_iter()
        .enumerate()
        .filter(|(_, p)| p.len() >= min_points.max(3))
        .filter_map(|(n, piece)| {
            let a: Vec<[f32; 3]> = piece.iter().map(|&i| src[i as usize]).collect();
            let b = moved_rows(src, flow, piece);
            let start = crate::kabsch(&a, &b, None).ok()?;
            let (motion, cost) = searched_fit(&a, target, start, radius, keep);
            (cost < target.trimmed_cost(&b, keep)).then_some((n, motion))
        })
        .collect();
    if fits.is_empty() {
        return None;
    }
    let mut out = flow.to_vec();
    for (n, motion) in fits {
        for &i in &pieces[n] {
            let p = src[i as usize];
            let q = motion.apply(p);
            out[i as usize] = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
        }
    }
    Some(out)
}

/// [`best_per_piece`] takes the last candidate (the whole-piece rigid fit) wherever it places
/// the piece at most this much farther from the target (relative) than the best placed
/// candidate, both by the trimmed mean and by the plain mean distance. Patches slide along a
/// wide flat piece (a wall) and fit it a little closer than the true motion does; the plain
/// mean keeps the rigid fit from winning where it leaves a small part of the piece (an
/// object on the wall, a car on the road) off the target, which the trimmed mean would not
/// see. Validation (`rcp-eval --sim things --iters 7`, session 9), served EPE3D without /
/// with: seed 100 0.0405 / 0.0400, seed 200 0.0233 / 0.0181, seed 300 (30 pairs) 0.0275 /
/// 0.0262; 0.03 gave 0.0401 / 0.0199 / 0.0264. LiDAR-like seed 100 (`--sim lidar --iters 14`)
/// 0.00118 / 0.00119 (0.00123 without the plain-mean test).
pub(crate) const RIGID_SLACK: f32 = 0.06;

/// Per piece, whichever of `candidates` (flows, one vector per source point) places it
/// closest to the target (trimmed mean distance; the earlier candidate on a tie), except that
/// the last candidate, the whole-piece rigid fit, wins where it is within [`RIGID_SLACK`] of
/// the best. Each candidate's distances are computed once per piece.
pub(crate) fn best_per_piece(
    src: &[[f32; 3]],
    target: &IcpTarget,
    candidates: &[&[[f32; 3]]],
    pieces: &[Vec<u32>],
    keep: f64,
) -> Vec<[f32; 3]> {
    let Some(first) = candidates.first() else {
        return Vec::new();
    };
    let last = candidates.len() - 1;
    let winner: Vec<usize> = pieces
        .par_iter()
        .map(|piece| {
            let mut d = Vec::with_capacity(piece.len());
            // (trimmed mean, plain mean) distance of each candidate
            let costs: Vec<(f32, f32)> = candidates
                .iter()
                .map(|f| {
                    d.clear();
                    d.extend(
                        moved_rows(src, f, piece)
                            .iter()
                            .map(|p| target.index.nearest(*p).1.sqrt()),
                    );
                    let mean = d.iter().sum::<f32>() / d.len().max(1) as f32;
                    (trimmed_mean(&mut d, keep), mean)
                })
                .collect();
            let (best, trimmed, plain) =
                costs
                    .iter()
                    .enumerate()
                    .fold((0, f32::INFINITY, f32::INFINITY), |best, (n, c)| {
                        if c.0 < best.1 { (n, c.0, c.1) } else { best }
                    });
            let rigid = costs[last];
            let within = 1.0 + RIGID_SLACK;
            if rigid.0 <= trimmed * within && rigid.1 <= plain * within {
                last
            } else {
                best
            }
        })
        .collect();
    let mut out = first.to_vec();
    for (piece, n) in pieces.iter().zip(winner) {
        if n > 0 {
            for &i in piece {
                out[i as usize] = candidates[n][i as usize];
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    /// A bumpy closed surface of `n` points centred at `centre`.
    fn blob(n: usize, centre: [f32; 3], radius: f32) -> Vec<[f32; 3]> {
        crate::test_shapes::bumpy_blob(n, centre, radius, [1.3, 1.0, 0.8], [0.3, 0.2])
    }

    #[test]
    fn separate_objects_are_separate_pieces_and_each_stays_whole() {
        let mut points = blob(600, [0.0, 0.0, 5.0], 0.5);
        points.extend(blob(400, [2.5, 0.0, 5.0], 0.4));
        let pieces = separate_pieces(&points, &KnnIndex::new(&points));
        let big: Vec<&Vec<u32>> = pieces.iter().filter(|p| p.len() >= 50).collect();
        assert_eq!(
            big.len(),
            2,
            "sizes {:?}",
            pieces.iter().map(Vec::len).collect::<Vec<_>>()
        );
        assert!(
            big.iter()
                .any(|p| p.iter().all(|&i| i < 600) && p.len() >= 590)
        );
        assert!(
            big.iter()
                .any(|p| p.iter().all(|&i| i >= 600) && p.len() >= 390)
        );
    }

    /// The target holds the moved object and, where the object started, a decoy of another
    /// shape: ICP from the start settles on the decoy, the search finds the object.
    #[test]
    fn the_search_finds_an_object_moved_beyond_icps_reach() {
        let body = blob(800, [0.0, 0.0, 4.0], 0.4);
        let truth = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.05, 0.08, -0.04),
            Vector3::new(0.35, -0.2, 0.3),
        );
        let mut tgt = truth.apply_all(&body);
        tgt.extend(
            blob(800, [0.0, 0.0, 4.0], 0.45)
                .iter()
                .map(|p| [p[2] - 4.0, p[1], p[0] + 4.0]),
        );
        let target = IcpTarget::new(&tgt, true);
        let start = RigidTransform::identity();
        let error = |t: &RigidTransform| {
            body.iter()
                .map(|p| crate::squared_distance(t.apply(*p), truth.apply(*p)).sqrt())
                .sum::<f32>()
                / body.len() as f32
        };
        let (near, _) = searched_fit(&body, &target, start, 0.0, 0.9);
        let (searched, cost) = searched_fit(&body, &target, start, 0.5, 0.9);
        assert!(
            error(&near) > 0.05,
            "ICP alone should miss it here ({} m off); the test needs a harder start",
            error(&near)
        );
        assert!(
            error(&searched) < 0.01 && cost < 0.01,
            "searched fit {} m off (cost {cost})",
            error(&searched)
        );
    }

    #[test]
    fn per_piece_choice_takes_the_better_placed_flow_of_each_piece() {
        let mut src = blob(300, [0.0, 0.0, 5.0], 0.5);
        src.extend(blob(300, [3.0, 0.0, 5.0], 0.5));
        let shift = [0.1f32, 0.0, 0.0];
        let tgt: Vec<[f32; 3]> = src.iter().map(|p| [p[0] + shift[0], p[1], p[2]]).collect();
        let target = IcpTarget::new(&tgt, false);
        let pieces = separate_pieces(&src, &KnnIndex::new(&src));
        // `a` right on the first object, `b` right on the second
        let wrong = [0.0f32, 0.3, 0.0];
        let a: Vec<[f32; 3]> = (0..600)
            .map(|i| if i < 300 { shift } else { wrong })
            .collect();
        let b: Vec<[f32; 3]> = (0..600)
            .map(|i| if i < 300 { wrong } else { shift })
            .collect();
        let out = best_per_piece(&src, &target, &[&a, &b], &pieces, 0.9);
        assert!(out.iter().all(|f| *f == shift));
    }

    /// A flat grid matched onto itself: the rigid candidate (last) lands every point 10.5 mm
    /// off the target, the first 10 mm off. The rigid one wins within the slack, not beyond
    /// it, and not where it leaves a few points far off (which the trimmed mean drops).
    #[test]
    fn the_whole_piece_fit_wins_within_the_slack_unless_it_leaves_points_off() {
        let src: Vec<[f32; 3]> = (0..100)
            .map(|i| [(i % 10) as f32, (i / 10) as f32, 0.0])
            .collect();
        let target = IcpTarget::new(&src, false);
        let pieces = vec![(0..100u32).collect::<Vec<_>>()];
        let up = |dz: f32| vec![[0.0f32, 0.0, dz]; 100];
        let choose = |rigid: &[[f32; 3]]| {
            let near = up(0.010);
            let out = best_per_piece(&src, &target, &[&near, rigid], &pieces, 0.9);
            if out == near {
                "near"
            } else if out == rigid {
                "rigid"
            } else {
                "mixed"
            }
        };
        // 10.5 mm is 5 % more than 10 mm, 12 mm 20 % more: inside and outside the slack
        assert_eq!(choose(&up(0.0105)), "rigid");
        assert_eq!(choose(&up(0.012)), "near");
        let mut lifted = up(0.0105);
        for f in &mut lifted[..5] {
            f[2] = 1.0;
        }
        assert_eq!(choose(&lifted), "near");
    }
}
