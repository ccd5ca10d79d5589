use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

/// A k-d tree over one cloud, built once and queried many times (the target cloud's index is
/// reused across the network's iterations and ICP's).
pub struct KnnIndex {
    tree: Option<ImmutableKdTree<f32, 3>>,
    len: usize,
}

impl KnnIndex {
    /// Builds the index. An empty cloud gives an index whose queries return nothing.
    pub fn new(points: &[[f32; 3]]) -> Self {
        let tree = if points.is_empty() {
            None
        } else {
            // Construction only fails for clouds beyond u32 items, which no caller allows.
            Some(ImmutableKdTree::new_from_slice(points).expect("kd-tree construction"))
        };
        Self {
            tree,
            len: points.len(),
        }
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the index holds no point.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The `k` nearest indexed points of every query, nearest first, as flat `[Q * k]` indices
    /// and squared distances. When fewer than `k` points are indexed, the farthest found
    /// neighbour is repeated so every query still has exactly `k` entries.
    pub fn knn(&self, queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
        let mut idx = vec![0u32; queries.len() * k];
        let mut dist = vec![0f32; queries.len() * k];
        let Some(tree) = &self.tree else {
            return (Vec::new(), Vec::new());
        };
        if k == 0 {
            return (idx, dist);
        }
        let kk = NonZeroUsize::new(k).expect("k > 0");
        idx.par_chunks_mut(k)
            .zip(dist.par_chunks_mut(k))
            .zip(queries.par_iter())
            .for_each(|((ic, dc), q)| {
                let found = tree
                    .query(q)
                    .nearest_n::<SquaredEuclidean<f32>>(kk)
                    .execute();
                for j in 0..k {
                    let r = &found[j.min(found.len() - 1)];
                    ic[j] = r.item;
                    dc[j] = r.distance;
                }
            });
        (idx, dist)
    }

    /// The nearest indexed point: (index, squared distance). Panics on an empty index.
    pub fn nearest(&self, q: [f32; 3]) -> (u32, f32) {
        let tree = self.tree.as_ref().expect("nearest() on an empty KnnIndex");
        let r = tree
            .query(&q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        (r.item, r.distance)
    }

    /// Every indexed point within `radius` (Euclidean, inclusive) of `q`, nearest first, as
    /// (index, squared distance).
    pub fn within_radius(&self, q: [f32; 3], radius: f32) -> Vec<(u32, f32)> {
        let Some(tree) = &self.tree else {
            return Vec::new();
        };
        tree.query(&q)
            .within::<SquaredEuclidean<f32>>(radius * radius)
            .execute()
            .into_iter()
            .map(|r| (r.item, r.distance))
            .collect()
    }
}

/// Inverse-distance weights of the 3 nearest `known` points of every query (PointNet++'s
/// feature propagation): flat `[Q * 3]` indices and weights summing to one per query.
pub fn three_nn_weights(known: &KnnIndex, queries: &[[f32; 3]]) -> (Vec<u32>, Vec<f32>) {
    let (idx, d2) = known.knn(queries, 3);
    let mut w = vec![0f32; d2.len()];
    for (wc, dc) in w.chunks_mut(3).zip(d2.chunks(3)) {
        let mut total = 0.0;
        for (wi, &d) in wc.iter_mut().zip(dc) {
            *wi = 1.0 / (d.sqrt() + 1e-8);
            total += *wi;
        }
        for wi in wc.iter_mut() {
            *wi /= total;
        }
    }
    (idx, w)
}

/// Applies interpolation weights from [`three_nn_weights`] (or any flat k-way weights) to
/// per-point 3-vectors.
pub fn interpolate(values: &[[f32; 3]], idx: &[u32], w: &[f32]) -> Vec<[f32; 3]> {
    let k = 3;
    idx.chunks(k)
        .zip(w.chunks(k))
        .map(|(ic, wc)| {
            let mut out = [0.0f32; 3];
            for (&i, &wi) in ic.iter().zip(wc) {
                let v = values[i as usize];
                out[0] += wi * v[0];
                out[1] += wi * v[1];
                out[2] += wi * v[2];
            }
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::squared_distance;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                [
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-5.0..5.0),
                ]
            })
            .collect()
    }

    #[test]
    fn knn_matches_brute_force() {
        let pts = random_cloud(500, 1);
        let queries = random_cloud(50, 2);
        let index = KnnIndex::new(&pts);
        let k = 8;
        let (idx, d2) = index.knn(&queries, k);
        for (qi, q) in queries.iter().enumerate() {
            let mut all: Vec<(f32, u32)> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (squared_distance(*p, *q), i as u32))
                .collect();
            all.sort_by(|a, b| a.partial_cmp(b).unwrap());
            for j in 0..k {
                assert!(
                    (d2[qi * k + j] - all[j].0).abs() < 1e-4,
                    "distance {qi} {j}"
                );
                assert_eq!(idx[qi * k + j], all[j].1, "index {qi} {j}");
            }
        }
    }

    #[test]
    fn knn_pads_small_clouds_and_radius_query_is_exact() {
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let index = KnnIndex::new(&pts);
        let (idx, _) = index.knn(&[[0.1, 0.0, 0.0]], 4);
        assert_eq!(idx, vec![0, 1, 1, 1]);
        let found = index.within_radius([0.0, 0.0, 0.0], 0.5);
        assert_eq!(found, vec![(0, 0.0)]);
        assert_eq!(index.nearest([0.9, 0.0, 0.0]).0, 1);
        assert!(KnnIndex::new(&[]).knn(&[[0.0; 3]], 3).0.is_empty());
    }

    #[test]
    fn interpolation_weights_are_inverse_distance() {
        let known = vec![
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [0.0, 4.0, 0.0],
            [50.0, 0.0, 0.0],
        ];
        let index = KnnIndex::new(&known);
        let (idx, w) = three_nn_weights(&index, &[[0.0, 0.0, 1.0]]);
        // distances: 1, sqrt(5), sqrt(17): weights proportional to their inverses.
        let inv = [1.0f32, 1.0 / 5f32.sqrt(), 1.0 / 17f32.sqrt()];
        let total: f32 = inv.iter().sum();
        assert_eq!(idx, vec![0, 1, 2]);
        for j in 0..3 {
            assert!((w[j] - inv[j] / total).abs() < 1e-6);
        }
        let values = vec![
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [9.0, 9.0, 9.0],
        ];
        let out = interpolate(&values, &idx, &w);
        for j in 0..3 {
            assert!((out[0][j] - inv[j] / total).abs() < 1e-6);
        }
        // A query on a known point takes (almost) exactly its value.
        let (idx, w) = three_nn_weights(&index, &[[2.0, 0.0, 0.0]]);
        let out = interpolate(&values, &idx, &w);
        assert!((out[0][1] - 1.0).abs() < 1e-5);
    }
}
