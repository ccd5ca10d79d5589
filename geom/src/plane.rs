//! Surface normals and a point-to-plane step: the registration network's auxiliary pose and
//! the flow's patch refinement both fit correspondences along the target's normals.
//!
//! A Kabsch fit onto closest points is one step of point-to-point ICP, whose convergence is
//! linear and slow when the clouds must slide along their surfaces. Measured in session 6 on 20
//! validation pairs with no rotation (shipped pose weights, Kabsch confidences set to the true
//! overlap): the translation error only fell from 0.19 to 0.077 in 7 iterations. Fitting the
//! same correspondences point-to-plane (distance along the target's normal only) lets the cloud
//! slide, as point-to-plane ICP does.

use nalgebra::{Matrix3, Matrix6, SymmetricEigen, UnitQuaternion, Vector3, Vector6};

use crate::{GridIndex, RigidTransform};

/// Unit normals of `points` from the covariance of their `k` nearest neighbours (the
/// eigenvector of the smallest eigenvalue; the sign is arbitrary, point-to-plane does not
/// need it). `index` is the index of `points`.
pub fn normals(points: &[[f32; 3]], index: &GridIndex, k: usize) -> Vec<[f32; 3]> {
    let k = k.min(points.len()).max(1);
    let (idx, _) = index.knn(points, k);
    idx.chunks(k)
        .map(|row| {
            let pts: Vec<Vector3<f64>> = row
                .iter()
                .map(|&j| {
                    let p = points[j as usize];
                    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
                })
                .collect();
            let c = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
            let cov: Matrix3<f64> = pts.iter().map(|p| (p - c) * (p - c).transpose()).sum();
            let e = SymmetricEigen::new(cov);
            let i = e.eigenvalues.imin();
            let n = e.eigenvectors.column(i);
            [n[0] as f32, n[1] as f32, n[2] as f32]
        })
        .collect()
}

/// The rigid motion `delta` minimising `sum_i w_i ((delta(y_i) - q_i) . n_i)^2` to first order
/// (one Gauss-Newton step, rotation about the weighted centroid of `y`), with a small damping
/// so that directions the planes do not constrain (a flat cloud sliding in its plane) stay put.
/// `None` when the weights sum to zero.
pub fn point_to_plane_step(
    y: &[[f32; 3]],
    q: &[[f32; 3]],
    n: &[[f32; 3]],
    w: &[f32],
) -> Option<RigidTransform> {
    let v = |p: [f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    let wsum: f64 = w.iter().map(|&x| x.max(0.0) as f64).sum();
    if wsum <= 0.0 || !wsum.is_finite() {
        return None;
    }
    let c = y
        .iter()
        .zip(w)
        .map(|(p, &wi)| v(*p) * wi.max(0.0) as f64)
        .sum::<Vector3<f64>>()
        / wsum;
    let mut a = Matrix6::<f64>::zeros();
    let mut b = Vector6::<f64>::zeros();
    for i in 0..y.len() {
        let wi = w[i].max(0.0) as f64 / wsum;
        if wi == 0.0 {
            continue;
        }
        let (yi, qi, ni) = (v(y[i]) - c, v(q[i]) - c, v(n[i]));
        let row = {
            let r = yi.cross(&ni);
            Vector6::new(r[0], r[1], r[2], ni[0], ni[1], ni[2])
        };
        let res = (qi - yi).dot(&ni);
        a += row * row.transpose() * wi;
        b += row * (res * wi);
    }
    let damping = 1e-6 * (a.trace() / 6.0).max(1e-12);
    let x = (a + Matrix6::identity() * damping).cholesky()?.solve(&b);
    if x.iter().any(|e| !e.is_finite()) {
        return None;
    }
    let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
    let translation = Vector3::new(x[3], x[4], x[5]);
    // y -> R (y - c) + c + t
    Some(RigidTransform::new(
        rotation,
        c + translation - rotation * c,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fibonacci sphere: even coverage, exact normals = the points.
    fn sphere(n: usize) -> Vec<[f32; 3]> {
        crate::fibonacci_sphere(n)
    }

    #[test]
    fn normals_of_a_sphere_point_outward_or_inward() {
        let p = sphere(800);
        for (x, n) in p.iter().zip(normals(&p, &GridIndex::new(&p), 10)) {
            let cos = (x[0] * n[0] + x[1] * n[1] + x[2] * n[2]).abs();
            assert!(cos > 0.99, "{x:?} {n:?}");
        }
    }

    #[test]
    fn a_small_motion_is_recovered_from_exact_correspondences() {
        // an ellipsoid (a sphere would leave rotations about its centre unconstrained)
        let y: Vec<[f32; 3]> = sphere(600)
            .into_iter()
            .map(|p| [p[0], 0.6 * p[1], 0.4 * p[2]])
            .collect();
        let n = normals(&y, &GridIndex::new(&y), 10);
        let truth = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.02, -0.03, 0.015),
            Vector3::new(0.03, -0.02, 0.01),
        );
        let q = truth.apply_all(&y);
        let w = vec![1.0; y.len()];
        let mut pose = RigidTransform::identity();
        // Gauss-Newton with exact correspondences: a few steps reach the motion
        for _ in 0..4 {
            let moved = pose.apply_all(&y);
            let d = point_to_plane_step(&moved, &q, &n, &w).unwrap();
            pose = d.compose(&pose);
        }
        let err = truth.inverse().compose(&pose);
        assert!(err.angle_degrees() < 0.01, "{}", err.angle_degrees());
        assert!(err.translation.norm() < 1e-4, "{}", err.translation.norm());
        assert!(point_to_plane_step(&y, &q, &n, &vec![0.0; y.len()]).is_none());
    }

    #[test]
    fn a_plane_slides_nowhere_it_is_not_pushed() {
        // flat square; the targets lie 0.1 above it: only the normal motion is constrained
        let y: Vec<[f32; 3]> = (0..400)
            .map(|i| [(i % 20) as f32 / 19.0, (i / 20) as f32 / 19.0, 0.0])
            .collect();
        let n = vec![[0.0, 0.0, 1.0]; y.len()];
        let q: Vec<[f32; 3]> = y.iter().map(|p| [p[0] + 0.3, p[1], 0.1]).collect();
        let d = point_to_plane_step(&y, &q, &n, &vec![1.0; y.len()]).unwrap();
        assert!((d.translation.z - 0.1).abs() < 1e-6, "{:?}", d.translation);
        assert!(d.translation.x.abs() < 1e-6 && d.translation.y.abs() < 1e-6);
        assert!(d.angle_degrees() < 1e-4);
    }
}
