use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::{GeomError, RigidTransform};

/// Weighted Kabsch: the rigid motion minimising `sum_i w_i |R s_i + t - d_i|^2`, solved by an
/// SVD of the weighted cross-covariance in f64 (with the reflection fixed so det R = +1).
///
/// Fails with [`GeomError::Degenerate`] when the weights sum to (almost) zero or the weighted
/// source points are collinear, where the rotation is not determined.
pub fn kabsch(
    src: &[[f32; 3]],
    dst: &[[f32; 3]],
    weights: Option<&[f32]>,
) -> Result<RigidTransform, GeomError> {
    if src.len() != dst.len() {
        return Err(GeomError::LengthMismatch {
            what: "target points",
            got: dst.len(),
            expected: src.len(),
        });
    }
    if let Some(w) = weights
        && w.len() != src.len()
    {
        return Err(GeomError::LengthMismatch {
            what: "weights",
            got: w.len(),
            expected: src.len(),
        });
    }
    if src.len() < 3 {
        return Err(GeomError::TooFewPoints {
            got: src.len(),
            needed: 3,
        });
    }
    let weight = |i: usize| weights.map_or(1.0, |w| w[i].max(0.0) as f64);
    let v = |p: [f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);

    let mut total = 0.0;
    let mut cs = Vector3::zeros();
    let mut cd = Vector3::zeros();
    for i in 0..src.len() {
        let w = weight(i);
        total += w;
        cs += w * v(src[i]);
        cd += w * v(dst[i]);
    }
    if total <= 1e-12 || !total.is_finite() {
        return Err(GeomError::Degenerate(format!(
            "weights sum to {total:e}; at least some must be positive"
        )));
    }
    cs /= total;
    cd /= total;

    let mut h = Matrix3::zeros();
    let mut spread = Matrix3::zeros();
    for i in 0..src.len() {
        let w = weight(i);
        let a = v(src[i]) - cs;
        let b = v(dst[i]) - cd;
        h += w * a * b.transpose();
        spread += w * a * a.transpose();
    }
    // Collinear (or coincident) sources leave a rotation about their line undetermined.
    let ev = spread.symmetric_eigenvalues();
    let mut ev: Vec<f64> = ev.iter().copied().collect();
    if !(ev.iter().all(|e| e.is_finite()) && h.iter().all(|x| x.is_finite())) {
        return Err(GeomError::Degenerate(
            "the points' spread is not finite (coordinates too large)".into(),
        ));
    }
    ev.sort_by(|a, b| b.total_cmp(a));
    if ev[0] <= 1e-18 || ev[1] <= 1e-10 * ev[0] {
        return Err(GeomError::Degenerate(
            "source points are collinear or coincident; rotation is not determined".into(),
        ));
    }

    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let translation = cd - rotation * cs;
    Ok(RigidTransform::new(rotation, translation))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<[f32; 3]> {
        (0..40)
            .map(|i| {
                let f = i as f32;
                [(f * 0.37).sin() * 2.0, (f * 0.91).cos(), (f * 0.13) - 2.0]
            })
            .collect()
    }

    #[test]
    fn recovers_an_exact_rigid_motion() {
        let truth = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.4, -0.7, 1.2),
            Vector3::new(0.5, -1.5, 3.0),
        );
        let src = cloud();
        let dst = truth.apply_all(&src);
        let est = kabsch(&src, &dst, None).unwrap();
        assert!((est.matrix() - truth.matrix()).abs().max() < 1e-5);
    }

    #[test]
    fn coordinates_near_f32_overflow_are_an_error_not_a_panic() {
        let src = [
            [3.0e38, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [-3.0e38, 1.0, 1.0],
        ];
        let dst = [
            [3.0e38, 1.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.0, 1.0, 1.0],
            [3.0e38, 2.0, 1.0],
        ];
        assert!(kabsch(&src, &dst, None).is_err());
    }

    #[test]
    fn weights_ignore_outliers() {
        let truth = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.0, 0.3, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
        );
        let src = cloud();
        let mut dst = truth.apply_all(&src);
        let mut w = vec![1.0f32; src.len()];
        for i in 0..5 {
            dst[i] = [100.0, -40.0, 7.0];
            w[i] = 0.0;
        }
        let est = kabsch(&src, &dst, Some(&w)).unwrap();
        assert!((est.matrix() - truth.matrix()).abs().max() < 1e-5);
    }

    #[test]
    fn degenerate_inputs_are_typed_errors() {
        let line: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert!(matches!(
            kabsch(&line, &line, None),
            Err(GeomError::Degenerate(_))
        ));
        let src = cloud();
        let zero = vec![0.0f32; src.len()];
        assert!(matches!(
            kabsch(&src, &src, Some(&zero)),
            Err(GeomError::Degenerate(_))
        ));
        assert!(matches!(
            kabsch(&src[..2], &src[..2], None),
            Err(GeomError::TooFewPoints { .. })
        ));
        assert!(matches!(
            kabsch(&src, &src[..5], None),
            Err(GeomError::LengthMismatch { .. })
        ));
    }
}
