//! Neighbourhood structure of the network: sampling, k nearest neighbours and interpolation
//! weights. Everything here is plain Rust on `[f32; 3]` positions: positions never need a
//! gradient (the network detaches warped positions, as the released code does), so the indices and
//! weights are constants that the candle graph gathers with.
//!
//! The geometry itself lives in rcp-geom (re-exported here); this module holds the network's
//! choices: which index answers its kNN queries, the released code's interpolation rule and its
//! curvature feature.

use rcp_geom::{GridIndex, InverseDistance, three_nn_weights_with};

pub use rcp_geom::{
    canonical_start, clamp_to_radius, farthest_point_sampling, gather_points, interpolate,
    knn_brute_force, prefix,
};

/// k nearest neighbours of `queries` in `known` (exact; nearest first, ties: lower index), as
/// flat `[Q * k]` indices and squared distances.
///
/// The network's kNN index is rcp-geom's voxel grid ([`GridIndex`]: see there for the measured
/// comparison with the k-d tree); its tie order is the one the shipped weights were trained with.
pub fn knn(known: &[[f32; 3]], queries: &[[f32; 3]], k: usize) -> (Vec<u32>, Vec<f32>) {
    GridIndex::new(known).knn(queries, k)
}

/// 3-NN inverse-distance interpolation weights of `queries` over `known`: flat `[Q * 3]` indices
/// and weights (each row sums to one). Weight = 1/distance (not squared), distance clamped at
/// 1e-10, as in the released code. With fewer than 3 known points the missing slots repeat the
/// nearest with weight 0.
pub fn three_nn_weights(known: &[[f32; 3]], queries: &[[f32; 3]]) -> (Vec<u32>, Vec<f32>) {
    three_nn_weights_with(
        &GridIndex::new(known),
        queries,
        InverseDistance::Clamp(1e-10),
    )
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

    #[test]
    fn knn_is_the_exact_brute_force_order() {
        // exact duplicates: equal distances, lower index first
        let mut pts: Vec<[f32; 3]> = crate::synthetic::street_scene(3000, 1);
        pts.extend_from_slice(&pts.clone()[..200]);
        let qs = gather_points(
            &pts,
            &farthest_point_sampling(&pts, 700, canonical_start(&pts)),
        );
        for k in [32, 16, 3] {
            assert_eq!(knn(&pts, &qs, k), knn_brute_force(&pts, &qs, k), "k={k}");
        }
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
        assert_eq!(i, vec![0, 1, 2]);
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
        // two known points: the third slot repeats the nearest with weight 0
        let (i, w) = three_nn_weights(&known[..2], &[[0.5, 0.0, 0.0]]);
        assert_eq!(i, vec![0, 1, 0]);
        assert!((w[0] - 0.75).abs() < 1e-6 && (w[1] - 0.25).abs() < 1e-6 && w[2] == 0.0);
    }

    /// Seeded weights on a fixed pair: the neighbourhood code must not move the flow. (When the
    /// geometry was merged into rcp-geom the shipped weights' flow on this pair was checked
    /// bit-identical before and after; the test uses seeded weights so that shipping new
    /// weights does not change it.) Prints the hash of the flow's bits (equal hashes =
    /// bit-identical output on this machine) and checks a summary against recorded figures,
    /// with a tolerance that allows another CPU's floating-point kernels.
    #[test]
    fn seeded_network_flow_is_unchanged() {
        let mut est = crate::RcpFlowEstimator::with_seed(7, &crate::RcpConfig::default())
            .expect("seeded network");
        est.set_norm_from_input(true);
        let src = crate::synthetic::street_scene(2048, 3);
        let tgt: Vec<[f32; 3]> = crate::synthetic::street_scene(2048, 4)
            .iter()
            .map(|p| [p[0] + 0.3, p[1], p[2] + 0.5])
            .collect();
        let flow = est.flow(&src, &tgt, 2).expect("flow");
        let mut hash = 0xcbf2_9ce4_8422_2325u64;
        for v in flow.iter().flatten() {
            hash = (hash ^ u64::from(v.to_bits())).wrapping_mul(0x0100_0000_01b3);
        }
        let mean: [f64; 3] = std::array::from_fn(|a| {
            flow.iter().map(|f| f64::from(f[a])).sum::<f64>() / flow.len() as f64
        });
        let abs_sum: f64 = flow.iter().flatten().map(|v| f64::from(v.abs())).sum();
        // recorded on the 2-core Xeon VM after the merge
        const HASH: u64 = 0x9dea_5bbb_a53e_e19d;
        eprintln!(
            "flow bits hash {hash:016x} ({}); mean {mean:?}; sum |flow| {abs_sum}; flow[0] {:?}; flow[1000] {:?}",
            if hash == HASH {
                "bit-identical to the recorded flow"
            } else {
                "not bit-identical to the recorded flow"
            },
            flow[0],
            flow[1000]
        );
        let close = |a: f64, b: f64, tol: f64| (a - b).abs() <= tol;
        let expected_mean = [-1.447_499_876, -0.111_798_715, 0.732_585_291];
        for a in 0..3 {
            assert!(close(mean[a], expected_mean[a], 1e-4), "mean {mean:?}");
        }
        assert!(close(abs_sum, 8_409.305_2, 0.1), "sum |flow| {abs_sum}");
        for (got, expected) in [
            (flow[0], [2.780_879_5, 0.636_280_2, -0.005_416_87]),
            (flow[1000], [-4.481_19, -0.445_757_63, -0.697_437_3]),
        ] {
            for a in 0..3 {
                assert!(
                    close(f64::from(got[a]), expected[a], 1e-3),
                    "{got:?} vs {expected:?}"
                );
            }
        }
    }

    #[test]
    fn radius_clamp_and_curvature() {
        // middle of 11 points on a line, 0.1 apart: self, 1..4 on both sides, and of the two at
        // 0.5 the lower index (-0.5): offsets sum to -0.5, divided by 9
        let pts: Vec<[f32; 3]> = (-5..=5).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        let c = curvature(&pts);
        assert!((c[5][0] + 0.5 / 9.0).abs() < 1e-6, "{:?}", c[5]);
        assert!(c[5][1] == 0.0 && c[5][2] == 0.0);
        // the end point's neighbours all lie on one side: mean offset is positive in x
        assert!(c[0][0] > 0.0);
        // neighbours beyond 2.5 m count as the point itself: of the origin's 10 nearest only the
        // point 1 m away is within reach, so its curvature is (1, 0, 0) / 9
        let mut sparse = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        sparse.extend((0..9).map(|i| [50.0 + i as f32, 0.0, 0.0]));
        assert_eq!(curvature(&sparse)[0], [1.0 / 9.0, 0.0, 0.0]);
    }
}
