//! Neighbourhood structure of the network: sampling, k nearest neighbours and interpolation
//! weights. Everything here is plain Rust on `[f32; 3]` positions: positions never need a
//! gradient (the network detaches warped positions, as the released code does), so the indices and
//! weights are constants that the candle graph gathers with.

use rayon::prelude::*;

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

#[inline]
fn sq_dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// Farthest-point sampling of `m` points starting at `start`: each next point is the one farthest
/// from the points taken so far (ties: lowest index). Returns indices in sampling order.
pub fn farthest_point_sampling(points: &[[f32; 3]], m: usize, start: usize) -> Vec<u32> {
    let n = points.len();
    let m = m.min(n);
    if m == 0 {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(m);
    let mut min_d = vec![f32::INFINITY; n];
    let mut last = start.min(n - 1);
    out.push(last as u32);
    for _ in 1..m {
        let c = points[last];
        let mut best = -1.0f32;
        let mut best_i = 0usize;
        for (i, (p, d)) in points.iter().zip(min_d.iter_mut()).enumerate() {
            let nd = sq_dist(*p, c).min(*d);
            *d = nd;
            if nd > best {
                best = nd;
                best_i = i;
            }
        }
        last = best_i;
        out.push(last as u32);
    }
    out
}

/// Gathers `points[idx]`.
pub fn gather_points(points: &[[f32; 3]], idx: &[u32]) -> Vec<[f32; 3]> {
    idx.iter().map(|&i| points[i as usize]).collect()
}

/// A uniform voxel grid over a cloud for exact k-nearest-neighbour queries.
///
/// Cells are sized for about 2 points each; a query scans rings of cells outwards until the k-th
/// distance found is certainly smaller than anything in the next ring. Exact (same result as brute
/// force, ties broken by lower index), and much faster than brute force at the densities here.
pub struct NeighborGrid<'a> {
    points: &'a [[f32; 3]],
    origin: [f32; 3],
    cell: f32,
    dims: [usize; 3],
    /// cell start offsets into `order`, length = cells + 1
    starts: Vec<u32>,
    /// point indices sorted by cell, ascending index inside a cell
    order: Vec<u32>,
}

impl<'a> NeighborGrid<'a> {
    pub fn new(points: &'a [[f32; 3]]) -> Self {
        let n = points.len().max(1);
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if points.is_empty() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let ext = [
            (hi[0] - lo[0]).max(1e-6),
            (hi[1] - lo[1]).max(1e-6),
            (hi[2] - lo[2]).max(1e-6),
        ];
        // Aim at ~2 points per occupied cell; clouds are surfaces, so use the volume only as a
        // start and cap the cell count.
        let target_cells = (n as f32 / 2.0).max(1.0);
        let vol = ext[0] * ext[1] * ext[2];
        let mut cell = (vol / target_cells).cbrt();
        // Surfaces fill few cells of a volume grid: shrink cells towards the surface density.
        let area_cell =
            ((ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2]) / target_cells).sqrt();
        cell = cell.min(area_cell).max(1e-6);
        let max_cells = 4 * n + 64;
        let mut dims;
        loop {
            dims = [
                ((ext[0] / cell).floor() as usize + 1).max(1),
                ((ext[1] / cell).floor() as usize + 1).max(1),
                ((ext[2] / cell).floor() as usize + 1).max(1),
            ];
            if dims[0] * dims[1] * dims[2] <= max_cells {
                break;
            }
            cell *= 1.25;
        }
        let ncells = dims[0] * dims[1] * dims[2];
        let mut counts = vec![0u32; ncells + 1];
        let cell_of: Vec<u32> = points
            .iter()
            .map(|p| {
                let c = Self::cell_coords(lo, cell, dims, *p);
                (c[0] + dims[0] * (c[1] + dims[1] * c[2])) as u32
            })
            .collect();
        for &c in &cell_of {
            counts[c as usize + 1] += 1;
        }
        for i in 0..ncells {
            counts[i + 1] += counts[i];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut order = vec![0u32; points.len()];
        for (i, &c) in cell_of.iter().enumerate() {
            order[fill[c as usize] as usize] = i as u32;
            fill[c as usize] += 1;
        }
        NeighborGrid {
            points,
            origin: lo,
            cell,
            dims,
            starts,
            order,
        }
    }

    #[inline]
    fn cell_coords(origin: [f32; 3], cell: f32, dims: [usize; 3], p: [f32; 3]) -> [usize; 3] {
        let mut c = [0usize; 3];
        for a in 0..3 {
            let v = ((p[a] - origin[a]) / cell).floor();
            c[a] = if v.is_nan() || v < 0.0 {
                0
            } else {
                (v as usize).min(dims[a] - 1)
            };
        }
        c
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The k nearest points of `q`, nearest first, written into `idx`/`d2` (length k).
    fn query_into(&self, q: [f32; 3], k: usize, idx: &mut [u32], d2: &mut [f32]) {
        let mut count = 0usize;
        let c = Self::cell_coords(self.origin, self.cell, self.dims, q);
        // Distance from q to the boundary of its own cell block grows by `cell` per ring.
        let max_ring = self.dims[0].max(self.dims[1]).max(self.dims[2]);
        for ring in 0..=max_ring {
            let r = ring as isize;
            let lo = [c[0] as isize - r, c[1] as isize - r, c[2] as isize - r];
            let hi = [c[0] as isize + r, c[1] as isize + r, c[2] as isize + r];
            for z in lo[2].max(0)..=hi[2].min(self.dims[2] as isize - 1) {
                for y in lo[1].max(0)..=hi[1].min(self.dims[1] as isize - 1) {
                    let on_shell_zy = z == lo[2] || z == hi[2] || y == lo[1] || y == hi[1];
                    let xs: Box<dyn Iterator<Item = isize>> = if on_shell_zy {
                        Box::new(lo[0].max(0)..=hi[0].min(self.dims[0] as isize - 1))
                    } else {
                        let mut v = Vec::with_capacity(2);
                        if lo[0] >= 0 {
                            v.push(lo[0]);
                        }
                        if hi[0] < self.dims[0] as isize && hi[0] != lo[0] {
                            v.push(hi[0]);
                        }
                        Box::new(v.into_iter())
                    };
                    for x in xs {
                        let cell =
                            x as usize + self.dims[0] * (y as usize + self.dims[1] * z as usize);
                        let s = self.starts[cell] as usize;
                        let e = self.starts[cell + 1] as usize;
                        for &pi in &self.order[s..e] {
                            let d = sq_dist(self.points[pi as usize], q);
                            insert_sorted(idx, d2, &mut count, k, pi, d);
                        }
                    }
                }
            }
            if count == k {
                // Every point not yet seen lies outside the scanned block: at least this far.
                let mut margin = f32::INFINITY;
                for a in 0..3 {
                    let cell_lo = self.origin[a] + (c[a] as f32 - ring as f32) * self.cell;
                    let cell_hi = self.origin[a] + (c[a] as f32 + ring as f32 + 1.0) * self.cell;
                    let block_covers_lo = c[a] < ring + 1; // block reaches grid start
                    let block_covers_hi = c[a] + ring + 1 >= self.dims[a];
                    if !block_covers_lo {
                        margin = margin.min(q[a] - cell_lo);
                    }
                    if !block_covers_hi {
                        margin = margin.min(cell_hi - q[a]);
                    }
                }
                if margin == f32::INFINITY {
                    break; // the whole grid was scanned
                }
                let margin = margin.max(0.0);
                if d2[k - 1] <= margin * margin {
                    break;
                }
            }
        }
    }

    /// k nearest neighbours (nearest first; ties: lower index) of every query, as flat `[Q*k]`
    /// indices and squared distances. `k` must not exceed the number of points.
    pub fn knn(&self, queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
        assert!(
            k <= self.points.len(),
            "k={k} > {} points",
            self.points.len()
        );
        let mut idx = vec![0u32; queries.len() * k];
        let mut d2 = vec![0f32; queries.len() * k];
        if k == 0 {
            return (idx, d2);
        }
        idx.par_chunks_mut(k)
            .zip(d2.par_chunks_mut(k))
            .zip(queries.par_iter())
            .with_min_len(64)
            .for_each(|((i, d), q)| self.query_into(*q, k, i, d));
        (idx, d2)
    }
}

/// Inserts (pi, d) into the sorted prefix of length `count` (capacity k), keeping ascending
/// (distance, index) order.
#[inline]
fn insert_sorted(idx: &mut [u32], d2: &mut [f32], count: &mut usize, k: usize, pi: u32, d: f32) {
    if *count == k {
        let (wd, wi) = (d2[k - 1], idx[k - 1]);
        if d > wd || (d == wd && pi > wi) {
            return;
        }
    }
    let mut pos = if *count < k { *count } else { k - 1 };
    while pos > 0 && (d2[pos - 1] > d || (d2[pos - 1] == d && idx[pos - 1] > pi)) {
        d2[pos] = d2[pos - 1];
        idx[pos] = idx[pos - 1];
        pos -= 1;
    }
    d2[pos] = d;
    idx[pos] = pi;
    if *count < k {
        *count += 1;
    }
}

/// Brute-force k nearest neighbours, the reference the grid is tested against.
pub fn knn_brute_force(known: &[[f32; 3]], queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
    let mut idx = vec![0u32; queries.len() * k];
    let mut d2 = vec![0f32; queries.len() * k];
    if k == 0 {
        return (idx, d2);
    }
    idx.par_chunks_mut(k)
        .zip(d2.par_chunks_mut(k))
        .zip(queries.par_iter())
        .for_each(|((i, d), q)| {
            let mut count = 0;
            for (pi, p) in known.iter().enumerate() {
                insert_sorted(i, d, &mut count, k, pi as u32, sq_dist(*p, *q));
            }
        });
    (idx, d2)
}

/// k nearest neighbours of `queries` in `known` (exact).
pub fn knn(known: &[[f32; 3]], queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
    NeighborGrid::new(known).knn(queries, k)
}

/// Takes the first `k` of every row of a sorted `[Q*k_full]` neighbour list.
pub fn prefix(idx: &[u32], k_full: usize, k: usize) -> Vec<u32> {
    assert!(k <= k_full);
    idx.chunks(k_full)
        .flat_map(|r| r[..k].iter().copied())
        .collect()
}

/// Replaces neighbours farther than `radius` (Euclidean) by the row's nearest one, as the
/// released code's "kNN within radius" does. Returns the new indices.
pub fn clamp_to_radius(idx: &[u32], d2: &[f32], k: usize, radius: f32) -> Vec<u32> {
    let r2 = radius * radius;
    let mut out = idx.to_vec();
    for (row, drow) in out.chunks_mut(k).zip(d2.chunks(k)) {
        let first = row[0];
        for (i, d) in row.iter_mut().zip(drow) {
            if *d > r2 {
                *i = first;
            }
        }
    }
    out
}

/// 3-NN inverse-distance interpolation weights of `queries` over `known`: flat `[Q*3]` indices
/// and weights (each row sums to one). Weight = 1/distance (not squared), distance clamped at
/// 1e-10, as in the released code. With fewer than 3 known points the missing slots repeat the
/// nearest with weight 0.
pub fn three_nn_weights(known: &[[f32; 3]], queries: &[[f32; 3]]) -> (Vec<u32>, Vec<f32>) {
    let k = known.len().min(3);
    let (idx, d2) = knn(known, queries, k);
    let mut out_i = Vec::with_capacity(queries.len() * 3);
    let mut out_w = Vec::with_capacity(queries.len() * 3);
    for (ir, dr) in idx.chunks(k.max(1)).zip(d2.chunks(k.max(1))) {
        let inv: Vec<f32> = dr.iter().map(|d| 1.0 / d.sqrt().max(1e-10)).collect();
        let s: f32 = inv.iter().sum();
        for j in 0..3 {
            if j < k {
                out_i.push(ir[j]);
                out_w.push(inv[j] / s);
            } else {
                out_i.push(ir[0]);
                out_w.push(0.0);
            }
        }
    }
    (out_i, out_w)
}

/// Interpolates per-point 3-vectors with weights from [`three_nn_weights`].
pub fn interpolate(values: &[[f32; 3]], idx: &[u32], w: &[f32]) -> Vec<[f32; 3]> {
    idx.chunks(3)
        .zip(w.chunks(3))
        .map(|(i, w)| {
            let mut o = [0f32; 3];
            for j in 0..3 {
                let v = values[i[j] as usize];
                for a in 0..3 {
                    o[a] += w[j] * v[a];
                }
            }
            o
        })
        .collect()
}

/// Local curvature of the released code: mean offset to the 10 nearest neighbours (self
/// included, so divided by 9) within 2.5 m (farther ones replaced by the point itself).
pub fn curvature(points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    const K: usize = 10;
    const RADIUS: f32 = 2.5;
    let k = K.min(points.len());
    let (idx, d2) = knn(points, points, k);
    let idx = clamp_to_radius(&idx, &d2, k, RADIUS);
    points
        .iter()
        .zip(idx.chunks(k))
        .map(|(p, row)| {
            let mut s = [0f32; 3];
            for &j in row {
                let q = points[j as usize];
                for a in 0..3 {
                    s[a] += q[a] - p[a];
                }
            }
            [s[0] / 9.0, s[1] / 9.0, s[2] / 9.0]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                [
                    r.random_range(-5.0..5.0),
                    r.random_range(-1.0..1.0),
                    r.random_range(0.0..20.0),
                ]
            })
            .collect()
    }

    #[test]
    fn fps_order_on_a_line() {
        // Points on a line: start 0 -> farthest is 10 -> then the middle 5 -> then 2 or 7 ...
        let pts: Vec<[f32; 3]> = (0..=10).map(|i| [i as f32, 0.0, 0.0]).collect();
        let s = farthest_point_sampling(&pts, 4, 0);
        assert_eq!(s, vec![0, 10, 5, 2]); // 2 and 8 tie at distance 3 from {0,5,10}... lowest wins
    }

    #[test]
    fn fps_hand_computed_square() {
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [1.0, 2.0, 0.0],
            [0.5, 1.0, 0.0],
        ];
        // from 0: farthest is 3 (sqrt 5); then min-dist: 1 -> 1, 2 -> 1, 4 -> 1.25 (vs 0: 1.25, vs 3: 1.25)
        assert_eq!(farthest_point_sampling(&pts, 3, 0), vec![0, 3, 4]);
        assert_eq!(canonical_start(&pts), 0);
    }

    #[test]
    fn canonical_start_is_order_independent() {
        let pts = cloud(500, 1);
        let s = canonical_start(&pts);
        let mut rev = pts.clone();
        rev.reverse();
        assert_eq!(pts[s], rev[canonical_start(&rev)]);
    }

    #[test]
    fn grid_knn_matches_brute_force() {
        for (n, q, k, seed) in [
            (1000, 300, 16, 2),
            (64, 50, 64, 3),
            (5000, 1000, 32, 4),
            (7, 5, 3, 5),
        ] {
            let pts = cloud(n, seed);
            let qs = cloud(q, seed + 100);
            let (gi, gd) = knn(&pts, &qs, k);
            let (bi, bd) = knn_brute_force(&pts, &qs, k);
            assert_eq!(gi, bi, "n={n} k={k}");
            assert_eq!(gd, bd);
        }
    }

    #[test]
    fn grid_knn_on_a_flat_surface_and_duplicates() {
        let mut pts: Vec<[f32; 3]> = (0..2000)
            .map(|i| [(i % 50) as f32 * 0.1, 0.0, (i / 50) as f32 * 0.1])
            .collect();
        pts.extend_from_slice(&pts.clone()[..100]); // exact duplicates: ties by index
        let qs = cloud(200, 9);
        let (gi, gd) = knn(&pts, &qs, 8);
        let (bi, bd) = knn_brute_force(&pts, &qs, 8);
        assert_eq!(gi, bi);
        assert_eq!(gd, bd);
    }

    #[test]
    fn interpolation_weights_hand_computed() {
        let known = [
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [0.0, 4.0, 0.0],
            [100.0, 0.0, 0.0],
        ];
        let (i, w) = three_nn_weights(&known, &[[1.0, 0.0, 0.0]]);
        // distances 1, 1, sqrt(17): weights ∝ 1, 1, 1/sqrt(17)
        assert_eq!(&i[..2], &[0, 1]);
        assert_eq!(i[2], 2);
        let inv17 = 1.0 / 17f32.sqrt();
        let s = 2.0 + inv17;
        assert!((w[0] - 1.0 / s).abs() < 1e-6 && (w[1] - 1.0 / s).abs() < 1e-6);
        assert!((w[2] - inv17 / s).abs() < 1e-6);
        // at a known point the weight is (almost) all on it
        let (i, w) = three_nn_weights(&known, &[[2.0, 0.0, 0.0]]);
        assert_eq!(i[0], 1);
        assert!(w[0] > 0.999_999);
        let v = interpolate(
            &[
                [1.0, 0.0, 0.0],
                [3.0, 0.0, 0.0],
                [5.0, 0.0, 0.0],
                [7.0, 0.0, 0.0],
            ],
            &i,
            &w,
        );
        assert!((v[0][0] - 3.0).abs() < 1e-5);
    }

    #[test]
    fn radius_clamp_and_curvature() {
        let idx = [3, 4, 5, 6];
        let d2 = [0.5, 1.0, 16.0, 100.0];
        assert_eq!(clamp_to_radius(&idx, &d2, 4, 3.5), vec![3, 4, 3, 3]);
        // middle of 11 points on a line, 0.1 apart: self, 1..4 on both sides, and of the two at
        // 0.5 the lower index (-0.5): offsets sum to -0.5, divided by 9
        let pts: Vec<[f32; 3]> = (-5..=5).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        let c = curvature(&pts);
        assert!((c[5][0] + 0.5 / 9.0).abs() < 1e-6, "{:?}", c[5]);
        assert!(c[5][1] == 0.0 && c[5][2] == 0.0);
        // the end point's neighbours all lie on one side: mean offset is positive in x
        assert!(c[0][0] > 0.0);
    }
}
