/// Index of the lexicographically smallest point (x, then y, then z; ties: lowest index).
///
/// Farthest-point sampling starts here rather than at index 0 so that the sampled subset does not
/// depend on the order of the input points: shuffling a cloud gives the same sample.
pub fn canonical_start(points: &[[f32; 3]]) -> usize {
    let mut best = 0;
    for (i, p) in points.iter().enumerate().skip(1) {
        let b = points[best];
        if (p[0], p[1], p[2]) < (b[0], b[1], b[2]) {
            best = i;
        }
    }
    best
}

/// `m` of `points` drawn uniformly without replacement, in their original order; all of them
/// when there are at most `m`. Seeded, so the same cloud always gives the same subset. A
/// random draw of a uniform surface sample is again one, at a lower density: what the
/// registration protocol's clouds are, so distance settings chosen on them still hold
/// (farthest-point sampling would even the spacing out instead).
pub fn random_subset(points: &[[f32; 3]], m: usize, seed: u64) -> Vec<[f32; 3]> {
    use rand::SeedableRng;
    if points.len() <= m {
        return points.to_vec();
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut idx = rand::seq::index::sample(&mut rng, points.len(), m).into_vec();
    idx.sort_unstable();
    idx.into_iter().map(|i| points[i]).collect()
}

/// Farthest-point sampling: `m` indices into `points`, the first being `start`, each next one the
/// point farthest from all chosen so far (ties go to the lowest index, so the order is
/// deterministic). Returns all indices in FPS order when `m >= points.len()`.
///
/// The points are laid out as three coordinate arrays and the distances updated in lanes of
/// [`LANES`], so the O(n m) inner loop vectorises; the arithmetic per point is that of
/// [`crate::squared_distance`], so the result is the same as the plain loop's, bit for bit.
pub fn farthest_point_sampling(points: &[[f32; 3]], m: usize, start: usize) -> Vec<u32> {
    let n = points.len();
    let m = m.min(n);
    if m == 0 {
        return Vec::new();
    }
    // Padded to whole lanes with copies of point 0: a copy's distance never exceeds point 0's
    // own, and the search below takes the lowest index, so padding is never chosen.
    let padded = n.div_ceil(LANES) * LANES;
    let coord = |a: usize| -> Vec<f32> {
        (0..padded)
            .map(|i| points[if i < n { i } else { 0 }][a])
            .collect()
    };
    let (xs, ys, zs) = (coord(0), coord(1), coord(2));
    let mut chosen = Vec::with_capacity(m);
    // squared distance of every point to the nearest chosen one
    let mut nearest = vec![f32::INFINITY; padded];
    let mut last = start.min(n - 1);
    chosen.push(last as u32);
    for _ in 1..m {
        let c = points[last];
        let mut lane_max = [f32::NEG_INFINITY; LANES];
        for (((d, x), y), z) in nearest
            .chunks_exact_mut(LANES)
            .zip(xs.chunks_exact(LANES))
            .zip(ys.chunks_exact(LANES))
            .zip(zs.chunks_exact(LANES))
        {
            for j in 0..LANES {
                let (dx, dy, dz) = (x[j] - c[0], y[j] - c[1], z[j] - c[2]);
                let nd = (dx * dx + dy * dy + dz * dz).min(d[j]);
                d[j] = nd;
                lane_max[j] = lane_max[j].max(nd);
            }
        }
        let best = lane_max.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        // the first point at the largest distance (the plain loop's strict `>` picks it too)
        last = nearest
            .chunks_exact(LANES)
            .position(|d| d.contains(&best))
            .map(|chunk| {
                let d = &nearest[chunk * LANES..(chunk + 1) * LANES];
                chunk * LANES + d.iter().position(|&v| v == best).expect("in this chunk")
            })
            .expect("the largest distance is in some chunk");
        chosen.push(last as u32);
    }
    chosen
}

/// Width of the distance updates in [`farthest_point_sampling`] (one AVX-512 register).
const LANES: usize = 16;

/// Gathers `points[idx]`.
pub fn gather_points(points: &[[f32; 3]], idx: &[u32]) -> Vec<[f32; 3]> {
    idx.iter().map(|&i| points[i as usize]).collect()
}

/// `n` points spread evenly over the unit sphere (a Fibonacci lattice along z): directions to
/// probe a shape from, or a test sphere whose normals are its points.
pub fn fibonacci_sphere(n: usize) -> Vec<[f32; 3]> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let r = (1.0 - z * z).sqrt();
            let a = golden * i as f32;
            [r * a.cos(), r * a.sin(), z]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::squared_distance;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn a_random_subset_keeps_m_distinct_points_in_order_and_repeats_for_its_seed() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let points: Vec<[f32; 3]> = (0..5000)
            .map(|i| [i as f32, rng.random::<f32>(), rng.random::<f32>()])
            .collect();
        let a = random_subset(&points, 2048, 1);
        assert_eq!(a.len(), 2048);
        // x is the point's index: strictly rising means distinct and in the cloud's order
        assert!(a.windows(2).all(|w| w[0][0] < w[1][0]));
        assert!(a.iter().all(|p| points[p[0] as usize] == *p));
        assert_eq!(a, random_subset(&points, 2048, 1));
        assert_ne!(a, random_subset(&points, 2048, 2));
        // spread over the whole cloud, not a block of it
        let first_half = a.iter().filter(|p| p[0] < 2500.0).count();
        assert!(
            (950..1100).contains(&first_half),
            "{first_half} of 2048 in the first half"
        );
        assert_eq!(
            random_subset(&points[..100], 2048, 1),
            points[..100].to_vec()
        );
        assert!(random_subset(&[], 10, 1).is_empty());
    }

    /// The definition, written out: recompute every distance to the chosen set each step.
    fn fps_by_definition(points: &[[f32; 3]], m: usize, start: usize) -> Vec<u32> {
        let mut chosen = vec![start as u32];
        while chosen.len() < m.min(points.len()) {
            let mut best = (-1.0f32, 0u32);
            for (i, p) in points.iter().enumerate() {
                let d = chosen
                    .iter()
                    .map(|&c| squared_distance(*p, points[c as usize]))
                    .fold(f32::INFINITY, f32::min);
                if d > best.0 {
                    best = (d, i as u32);
                }
            }
            chosen.push(best.1);
        }
        chosen
    }

    #[test]
    fn picks_extremes_in_order() {
        // On a line 0,1,2,...,10 starting at 0: farthest is 10, then 5, then 2 (ties -> lowest).
        let pts: Vec<[f32; 3]> = (0..=10).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert_eq!(farthest_point_sampling(&pts, 4, 0), vec![0, 10, 5, 2]);
    }

    #[test]
    fn hand_computed_square() {
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [1.0, 2.0, 0.0],
            [0.5, 1.0, 0.0],
        ];
        // from 0: farthest is 3 (sqrt 5); then min-dist: 1 -> 1, 2 -> 1, 4 -> 1.25
        assert_eq!(farthest_point_sampling(&pts, 3, 0), vec![0, 3, 4]);
        assert_eq!(canonical_start(&pts), 0);
    }

    #[test]
    fn matches_the_definition_with_ties() {
        let mut r = ChaCha8Rng::seed_from_u64(7);
        // a coarse lattice has many equal distances
        let pts: Vec<[f32; 3]> = (0..400)
            .map(|_| {
                [
                    r.random_range(0..6) as f32,
                    r.random_range(0..4) as f32,
                    r.random_range(0..6) as f32,
                ]
            })
            .collect();
        for (m, start) in [(40, 0), (100, 17), (400, canonical_start(&pts))] {
            assert_eq!(
                farthest_point_sampling(&pts, m, start),
                fps_by_definition(&pts, m, start)
            );
        }
    }

    #[test]
    fn matches_the_definition_off_the_lane_width() {
        let mut r = ChaCha8Rng::seed_from_u64(8);
        // 1001 points: the last lane is padded; point 0 is an extreme, so the padding copies of
        // it are as far as it is and must never be picked instead
        let mut pts: Vec<[f32; 3]> = (0..1001)
            .map(|_| {
                [
                    r.random_range(-5.0..5.0),
                    r.random_range(-1.0..1.0),
                    r.random_range(0.0..20.0),
                ]
            })
            .collect();
        pts[0] = [-9.0, -3.0, -4.0];
        for (m, start) in [(120, 500), (60, 1000), (30, canonical_start(&pts))] {
            let got = farthest_point_sampling(&pts, m, start);
            assert!(got.iter().all(|&i| (i as usize) < pts.len()));
            assert_eq!(
                got,
                fps_by_definition(&pts, m, start),
                "m={m} start={start}"
            );
        }
    }

    #[test]
    fn clamps_to_cloud_size_and_visits_every_point_once() {
        let pts: Vec<[f32; 3]> = (0..7).map(|i| [i as f32, (i * i) as f32, 0.0]).collect();
        let mut idx = farthest_point_sampling(&pts, 100, 3);
        assert_eq!(idx[0], 3);
        idx.sort();
        assert_eq!(idx, (0..7).collect::<Vec<u32>>());
        assert!(farthest_point_sampling(&[], 5, 0).is_empty());
        assert!(farthest_point_sampling(&pts, 0, 0).is_empty());
    }

    #[test]
    fn canonical_start_is_order_independent() {
        let mut r = ChaCha8Rng::seed_from_u64(1);
        let pts: Vec<[f32; 3]> = (0..500)
            .map(|_| [r.random_range(-5.0..5.0), r.random_range(-1.0..1.0), 0.0])
            .collect();
        let s = canonical_start(&pts);
        let mut rev = pts.clone();
        rev.reverse();
        assert_eq!(pts[s], rev[canonical_start(&rev)]);
        assert_eq!(gather_points(&pts, &[s as u32, 0]), vec![pts[s], pts[0]]);
    }
}
