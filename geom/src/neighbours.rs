//! k nearest neighbours, within-radius queries and 3-NN inverse-distance interpolation: the one
//! implementation shared by the network (rcp-model, rcp-pose), the trainer's losses, ICP and the
//! daemon.
//!
//! Two exact indexes answer [`NearestNeighbours::knn`] with one contract: flat `[Q * k]` rows,
//! nearest first, squared Euclidean distances, and when fewer than `k` points are indexed the
//! farthest one found repeats to fill the row.
//! - [`KnnIndex`], kiddo's immutable k-d tree: nearest-one and within-radius queries too; what
//!   ICP, the daemon and the trainer use. Equally distant points come in kiddo's order.
//! - [`GridIndex`], a uniform voxel grid: ties always go to the lower index, so the result is
//!   exactly [`knn_brute_force`]'s; what the network uses (see its doc for why).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use crate::squared_distance;

/// An exact k-nearest-neighbour index over one cloud.
pub trait NearestNeighbours {
    /// Number of indexed points.
    fn len(&self) -> usize;

    /// Whether the index holds no point.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The `k` nearest indexed points of every query, nearest first, as flat `[Q * k]` indices
    /// and squared distances (see the module doc for the padding of small clouds). An empty
    /// index gives two empty vectors.
    fn knn(&self, queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>);
}

/// A k-d tree over one cloud, built once and queried many times (the target cloud's index is
/// reused across ICP's iterations and the trainer's losses).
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

    /// [`NearestNeighbours::knn`]: the `k` nearest indexed points of every query.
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
                // kiddo finds nothing when every distance overflows f32: no neighbour then.
                let Some(last) = found.len().checked_sub(1) else {
                    ic.fill(0);
                    dc.fill(f32::INFINITY);
                    return;
                };
                for j in 0..k {
                    let r = &found[j.min(last)];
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

impl NearestNeighbours for KnnIndex {
    fn len(&self) -> usize {
        self.len
    }

    fn knn(&self, queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
        KnnIndex::knn(self, queries, k)
    }
}

/// A uniform voxel grid over one cloud for exact k-nearest-neighbour queries, ties broken by the
/// lower index (the same rows as [`knn_brute_force`], bit for bit).
///
/// Why the network's kNN queries use it rather than [`KnnIndex`]: it is faster on the network's
/// shapes, most at k = 32 (its set_conv groupings), and its ties go to the lower index, the order
/// the shipped weights were trained with. Build + query medians, one thread, simulated LiDAR
/// sweep, queries = the next farthest-point level (`benches/benches/neighbours.rs`, 2-core Xeon
/// VM under load from two training runs): kiddo / grid = 1.17 (8192 known, k = 32), 1.22 (2048,
/// k = 32), 1.29 (1024, k = 32), 0.91 to 1.46 at k = 16, 4, 3; kiddo is ahead only at 8192
/// points with k <= 4 (0.96, 0.98) and at 2048 points with k = 16 (0.91).
///
/// Cells are sized for about 2 points each; a query scans rings of cells outwards until the k-th
/// distance found is certainly smaller than anything in the next ring.
pub struct GridIndex {
    /// The indexed points in cell order (`points[j]` is input point `order[j]`), so a cell's
    /// points are read contiguously.
    points: Vec<[f32; 3]>,
    origin: [f32; 3],
    cell: f32,
    dims: [usize; 3],
    /// Cell start offsets into `order`, length = cells + 1.
    starts: Vec<u32>,
    /// Point indices sorted by cell, ascending index inside a cell.
    order: Vec<u32>,
}

impl GridIndex {
    /// Builds the grid over a copy of `points`.
    pub fn new(points: &[[f32; 3]]) -> Self {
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
            // In f64 and clamped per axis, so huge extents cannot wrap the cell count.
            let axis = |e: f32| {
                (f64::from(e) / f64::from(cell))
                    .floor()
                    .min(max_cells as f64)
            };
            dims = [
                axis(ext[0]) as usize + 1,
                axis(ext[1]) as usize + 1,
                axis(ext[2]) as usize + 1,
            ];
            if dims[0].saturating_mul(dims[1]).saturating_mul(dims[2]) <= max_cells {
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
        GridIndex {
            points: order.iter().map(|&i| points[i as usize]).collect(),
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

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the index holds no point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The k nearest points of `q` (`k <= len`), nearest first, written into `idx`/`d2`.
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
                    let (x_lo, x_hi) = (lo[0].max(0), hi[0].min(self.dims[0] as isize - 1));
                    // Inside the shell's z/y extent only the two x ends of the row are new.
                    let step = if on_shell_zy {
                        1
                    } else {
                        (hi[0] - lo[0]).max(1) as usize
                    };
                    for x in (lo[0]..=hi[0])
                        .step_by(step)
                        .filter(|x| (x_lo..=x_hi).contains(x))
                    {
                        let cell =
                            x as usize + self.dims[0] * (y as usize + self.dims[1] * z as usize);
                        let s = self.starts[cell] as usize;
                        let e = self.starts[cell + 1] as usize;
                        for (p, &pi) in self.points[s..e].iter().zip(&self.order[s..e]) {
                            let d = squared_distance(*p, q);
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

    /// [`NearestNeighbours::knn`]: the `k` nearest indexed points of every query (ties: lower
    /// index).
    pub fn knn(&self, queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
        let n = self.points.len();
        if n == 0 {
            return (Vec::new(), Vec::new());
        }
        let mut idx = vec![0u32; queries.len() * k];
        let mut d2 = vec![0f32; queries.len() * k];
        if k == 0 {
            return (idx, d2);
        }
        let found = k.min(n);
        idx.par_chunks_mut(k)
            .zip(d2.par_chunks_mut(k))
            .zip(queries.par_iter())
            .with_min_len(64)
            .for_each(|((i, d), q)| {
                self.query_into(*q, found, &mut i[..found], &mut d[..found]);
                pad_row(i, d, found);
            });
        (idx, d2)
    }
}

impl NearestNeighbours for GridIndex {
    fn len(&self) -> usize {
        self.points.len()
    }

    fn knn(&self, queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
        GridIndex::knn(self, queries, k)
    }
}

/// Repeats the last of the `found` entries of a row up to its end.
#[inline]
fn pad_row(idx: &mut [u32], d2: &mut [f32], found: usize) {
    for j in found..idx.len() {
        idx[j] = idx[found - 1];
        d2[j] = d2[found - 1];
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

/// Brute-force k nearest neighbours (ties: lower index), the reference both indexes are tested
/// against; same contract as [`NearestNeighbours::knn`].
pub fn knn_brute_force(known: &[[f32; 3]], queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
    if known.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let mut idx = vec![0u32; queries.len() * k];
    let mut d2 = vec![0f32; queries.len() * k];
    if k == 0 {
        return (idx, d2);
    }
    let found = k.min(known.len());
    idx.par_chunks_mut(k)
        .zip(d2.par_chunks_mut(k))
        .zip(queries.par_iter())
        .for_each(|((i, d), q)| {
            let mut count = 0;
            for (pi, p) in known.iter().enumerate() {
                let dist = squared_distance(*p, *q);
                insert_sorted(i, d, &mut count, found, pi as u32, dist);
            }
            pad_row(i, d, found);
        });
    (idx, d2)
}

/// Takes the first `k` of every row of a sorted `[Q * k_full]` neighbour list.
pub fn prefix(idx: &[u32], k_full: usize, k: usize) -> Vec<u32> {
    assert!(k <= k_full, "prefix of {k} > row length {k_full}");
    idx.chunks(k_full)
        .flat_map(|r| r[..k].iter().copied())
        .collect()
}

/// Within-radius neighbours on a fixed-width list: replaces neighbours farther than `radius`
/// (Euclidean) by the row's nearest one, as the released RCP code's "kNN within radius" does.
/// Returns the new indices.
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

/// How an inverse distance stays finite for a query that sits on a known point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InverseDistance {
    /// `1 / (distance + eps)`: PointNet++'s feature propagation (the trainer's losses, 1e-8).
    Offset(f32),
    /// `1 / max(distance, eps)`: the released RCP code (the network, 1e-10).
    Clamp(f32),
}

impl InverseDistance {
    #[inline]
    fn weight(self, squared_distance: f32) -> f32 {
        match self {
            InverseDistance::Offset(eps) => 1.0 / (squared_distance.sqrt() + eps),
            InverseDistance::Clamp(eps) => 1.0 / squared_distance.sqrt().max(eps),
        }
    }
}

/// 3-NN inverse-distance interpolation weights of `queries` over the indexed `known` cloud:
/// flat `[Q * 3]` indices and weights, each row summing to one. With fewer than 3 known points
/// the missing slots repeat the nearest with weight 0; an empty index gives empty vectors.
pub fn three_nn_weights_with(
    known: &impl NearestNeighbours,
    queries: &[[f32; 3]],
    rule: InverseDistance,
) -> (Vec<u32>, Vec<f32>) {
    let k = known.len().min(3);
    if k == 0 {
        return (Vec::new(), Vec::new());
    }
    let (idx, d2) = known.knn(queries, k);
    let mut out_i = Vec::with_capacity(queries.len() * 3);
    let mut out_w = Vec::with_capacity(queries.len() * 3);
    for (ir, dr) in idx.chunks(k).zip(d2.chunks(k)) {
        let mut inv = [0f32; 3];
        let mut total = 0f32;
        for (v, &d) in inv.iter_mut().zip(dr) {
            *v = rule.weight(d);
            total += *v;
        }
        for j in 0..3 {
            if j < k {
                out_i.push(ir[j]);
                out_w.push(inv[j] / total);
            } else {
                out_i.push(ir[0]);
                out_w.push(0.0);
            }
        }
    }
    (out_i, out_w)
}

/// [`three_nn_weights_with`] PointNet++'s rule, `1 / (distance + 1e-8)`.
pub fn three_nn_weights(
    known: &impl NearestNeighbours,
    queries: &[[f32; 3]],
) -> (Vec<u32>, Vec<f32>) {
    three_nn_weights_with(known, queries, InverseDistance::Offset(1e-8))
}

/// Applies interpolation weights from [`three_nn_weights`] to per-point 3-vectors.
pub fn interpolate(values: &[[f32; 3]], idx: &[u32], w: &[f32]) -> Vec<[f32; 3]> {
    idx.chunks(3)
        .zip(w.chunks(3))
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
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                [
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(0.0..20.0),
                ]
            })
            .collect()
    }

    /// A flat 50 x 40 lattice plus exact copies of its first 100 points: many equal distances.
    fn lattice_with_duplicates() -> Vec<[f32; 3]> {
        let mut pts: Vec<[f32; 3]> = (0..2000)
            .map(|i| [(i % 50) as f32 * 0.1, 0.0, (i / 50) as f32 * 0.1])
            .collect();
        pts.extend_from_slice(&pts.clone()[..100]);
        pts
    }

    const CASES: [(usize, usize, usize, u64); 5] = [
        (1000, 300, 16, 2),
        (64, 50, 64, 3),
        (5000, 1000, 32, 4),
        (7, 5, 3, 5),
        (500, 50, 1, 6),
    ];

    #[test]
    fn grid_matches_brute_force_exactly() {
        for (n, q, k, seed) in CASES {
            let pts = random_cloud(n, seed);
            let qs = random_cloud(q, seed + 100);
            assert_eq!(
                GridIndex::new(&pts).knn(&qs, k),
                knn_brute_force(&pts, &qs, k),
                "n={n} k={k}"
            );
        }
        // equal distances everywhere: ties go to the lower index in both
        let pts = lattice_with_duplicates();
        let qs = random_cloud(200, 9);
        assert_eq!(
            GridIndex::new(&pts).knn(&qs, 8),
            knn_brute_force(&pts, &qs, 8)
        );
    }

    #[test]
    fn huge_extents_neither_wrap_the_grid_nor_lose_neighbours() {
        // A dense cluster and a few points far out: per-axis cell counts near 2^63 would wrap
        // a plain usize product.
        let mut pts = random_cloud(300, 11);
        pts.extend([
            [9.0e18, 0.0, 0.0],
            [0.0, -9.0e18, 1.0],
            [3.0e38, 3.0e38, -3.0e38],
        ]);
        let qs = random_cloud(40, 12);
        assert_eq!(
            GridIndex::new(&pts).knn(&qs, 8),
            knn_brute_force(&pts, &qs, 8)
        );
        // Thin clouds of every length whose squared distances stay finite (beyond that, ties
        // of infinite distances make the order arbitrary).
        for e in 10..19 {
            for m in [1.0f32, 2.5, 5.0] {
                let len = m * 10f32.powi(e);
                let mut line: Vec<[f32; 3]> = (0..40)
                    .map(|i| [len * i as f32 / 40.0, (i % 2) as f32, 0.0])
                    .collect();
                line.push([0.0, 2.0, 1.0]);
                assert_eq!(
                    GridIndex::new(&line).knn(&line[..10], 4),
                    knn_brute_force(&line, &line[..10], 4),
                    "length {len:e}"
                );
            }
        }
    }

    #[test]
    fn kd_tree_matches_brute_force() {
        for (n, q, k, seed) in CASES {
            let pts = random_cloud(n, seed);
            let qs = random_cloud(q, seed + 100);
            let (ti, td) = KnnIndex::new(&pts).knn(&qs, k);
            let (bi, bd) = knn_brute_force(&pts, &qs, k);
            assert_eq!(td, bd, "n={n} k={k}: distances");
            // random clouds have no equal distances, so the order is the same too
            assert_eq!(ti, bi, "n={n} k={k}: indices");
        }
        // with ties the distances still agree; the indices are some of the equally near ones
        let pts = lattice_with_duplicates();
        let qs = random_cloud(200, 9);
        let (ti, td) = KnnIndex::new(&pts).knn(&qs, 8);
        let (_, bd) = knn_brute_force(&pts, &qs, 8);
        assert_eq!(td, bd);
        for ((&i, &d), q) in ti.iter().zip(&td).zip(qs.iter().flat_map(|q| [q; 8])) {
            assert_eq!(squared_distance(pts[i as usize], *q), d);
        }
    }

    #[test]
    fn small_and_empty_clouds_pad_the_same_in_every_index() {
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let q = [[0.1, 0.0, 0.0]];
        let expected = (vec![0, 1, 1, 1], vec![0.01f32, 0.81, 0.81, 0.81]);
        let (i, d) = knn_brute_force(&pts, &q, 4);
        assert_eq!(i, expected.0);
        for (a, b) in d.iter().zip(&expected.1) {
            assert!((a - b).abs() < 1e-6);
        }
        assert_eq!(GridIndex::new(&pts).knn(&q, 4), (i.clone(), d.clone()));
        assert_eq!(KnnIndex::new(&pts).knn(&q, 4), (i, d));
        assert_eq!(GridIndex::new(&[]).knn(&q, 3), (vec![], vec![]));
        assert_eq!(KnnIndex::new(&[]).knn(&q, 3), (vec![], vec![]));
        assert_eq!(knn_brute_force(&[], &q, 3), (vec![], vec![]));
        assert_eq!(GridIndex::new(&pts).knn(&q, 0), (vec![], vec![]));
        assert!(NearestNeighbours::is_empty(&GridIndex::new(&[])));
    }

    #[test]
    fn nearest_and_radius_queries() {
        let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.3, 0.0, 0.0]];
        let index = KnnIndex::new(&pts);
        assert_eq!(index.nearest([0.9, 0.0, 0.0]).0, 1);
        let found = index.within_radius([0.0, 0.0, 0.0], 0.5);
        assert_eq!(found.len(), 2);
        assert_eq!(found[0], (0, 0.0));
        assert_eq!(found[1].0, 2);
        assert!(index.within_radius([5.0, 0.0, 0.0], 1.0).is_empty());
        assert!(KnnIndex::new(&[]).within_radius([0.0; 3], 1.0).is_empty());
    }

    #[test]
    fn prefix_and_radius_clamp() {
        assert_eq!(prefix(&[1, 2, 3, 4, 5, 6], 3, 2), vec![1, 2, 4, 5]);
        let idx = [3, 4, 5, 6];
        let d2 = [0.5, 1.0, 16.0, 100.0];
        assert_eq!(clamp_to_radius(&idx, &d2, 4, 3.5), vec![3, 4, 3, 3]);
        assert_eq!(clamp_to_radius(&idx, &d2, 2, 3.5), vec![3, 4, 5, 5]);
    }

    #[test]
    fn interpolation_weights_are_inverse_distance_under_both_rules() {
        let known = vec![
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [0.0, 4.0, 0.0],
            [50.0, 0.0, 0.0],
        ];
        let values = vec![
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [9.0, 9.0, 9.0],
        ];
        // distances 1, sqrt(5), sqrt(17): weights proportional to their inverses
        let inv = [1.0f32, 1.0 / 5f32.sqrt(), 1.0 / 17f32.sqrt()];
        let total: f32 = inv.iter().sum();
        let grid = GridIndex::new(&known);
        let tree = KnnIndex::new(&known);
        for rule in [InverseDistance::Offset(1e-8), InverseDistance::Clamp(1e-10)] {
            let (idx, w) = three_nn_weights_with(&grid, &[[0.0, 0.0, 1.0]], rule);
            assert_eq!(idx, vec![0, 1, 2]);
            for j in 0..3 {
                assert!((w[j] - inv[j] / total).abs() < 1e-6, "{rule:?}");
            }
            assert_eq!(
                three_nn_weights_with(&tree, &[[0.0, 0.0, 1.0]], rule),
                (idx.clone(), w.clone())
            );
            let out = interpolate(&values, &idx, &w);
            for j in 0..3 {
                assert!((out[0][j] - inv[j] / total).abs() < 1e-6);
            }
            // a query on a known point takes (almost) exactly its value
            let (idx, w) = three_nn_weights_with(&tree, &[[2.0, 0.0, 0.0]], rule);
            assert_eq!(idx[0], 1);
            assert!(w[0] > 0.999_999, "{rule:?}: {w:?}");
            assert!((interpolate(&values, &idx, &w)[0][1] - 1.0).abs() < 1e-5);
        }
        // on the point itself the clamp is exact: all weight there; the offset leaves ~1e-8
        let (_, w) =
            three_nn_weights_with(&grid, &[[2.0, 0.0, 0.0]], InverseDistance::Clamp(1e-10));
        assert_eq!(w[0], 1.0);
        assert_eq!(
            three_nn_weights(&tree, &[[0.0, 0.0, 1.0]]),
            three_nn_weights_with(&tree, &[[0.0, 0.0, 1.0]], InverseDistance::Offset(1e-8))
        );
    }

    #[test]
    fn interpolation_over_fewer_than_three_points() {
        let known = vec![[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]];
        let index = GridIndex::new(&known);
        let (idx, w) = three_nn_weights(&index, &[[1.0, 0.0, 0.0]]);
        // inverse distances 1 and 1/2: weights 2/3 and 1/3, the missing third slot has weight 0
        assert_eq!(idx, vec![0, 1, 0]);
        assert!((w[0] - 2.0 / 3.0).abs() < 1e-6 && (w[1] - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(w[2], 0.0);
        assert_eq!(
            three_nn_weights(&KnnIndex::new(&known), &[[1.0, 0.0, 0.0]]),
            (idx, w)
        );
        let (idx, w) = three_nn_weights(&GridIndex::new(&known[..1]), &[[1.0, 0.0, 0.0]]);
        assert_eq!((idx, w), (vec![0, 0, 0], vec![1.0, 0.0, 0.0]));
        assert_eq!(
            three_nn_weights(&KnnIndex::new(&[]), &[[1.0, 0.0, 0.0]]),
            (vec![], vec![])
        );
    }
}
