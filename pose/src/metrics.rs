//! Registration metrics of the RPMNet code (as used by the paper's table).
//!
//! Error(R) = angle of R_gt^T R_pred (degrees); Error(t) = |R_gt^T (t_pred - t_gt)|;
//! MAE(R) = mean absolute difference of the extrinsic xyz Euler angles (degrees, scipy's
//! `as_euler('xyz')` convention: R = Rz Ry Rx); MAE(t) = mean absolute difference of the
//! translations (over the 3 components).

use rcp_geom::RigidTransform;
use serde::Serialize;

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PairErrors {
    pub error_r_deg: f64,
    pub error_t: f64,
    pub mae_r_deg: f64,
    pub mae_t: f64,
}

pub fn pair_errors(pred: &RigidTransform, truth: &RigidTransform) -> PairErrors {
    let residual = truth.inverse().compose(pred);
    let (pr, pp, py) = pred.rotation.euler_angles();
    let (tr, tp, ty) = truth.rotation.euler_angles();
    let mae_r = [(pr - tr), (pp - tp), (py - ty)]
        .iter()
        .map(|d| d.abs().to_degrees())
        .sum::<f64>()
        / 3.0;
    let mae_t = (pred.translation - truth.translation).abs().sum() / 3.0;
    PairErrors {
        error_r_deg: residual.rotation.angle().to_degrees(),
        error_t: residual.translation.norm(),
        mae_r_deg: mae_r,
        mae_t,
    }
}

/// Means over pairs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Summary {
    pub pairs: usize,
    pub mae_r_deg: f64,
    pub mae_t: f64,
    pub error_r_deg: f64,
    pub error_t: f64,
    /// median Error(R), robust to the few pairs that fail outright
    pub median_error_r_deg: f64,
    pub median_error_t: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

pub fn summarise(errs: &[PairErrors]) -> Summary {
    let n = errs.len().max(1) as f64;
    let mean = |f: fn(&PairErrors) -> f64| errs.iter().map(f).sum::<f64>() / n;
    Summary {
        pairs: errs.len(),
        mae_r_deg: mean(|e| e.mae_r_deg),
        mae_t: mean(|e| e.mae_t),
        error_r_deg: mean(|e| e.error_r_deg),
        error_t: mean(|e| e.error_t),
        median_error_r_deg: median(errs.iter().map(|e| e.error_r_deg).collect()),
        median_error_t: median(errs.iter().map(|e| e.error_t).collect()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rcp_geom::nalgebra::{UnitQuaternion, Vector3};

    #[test]
    fn errors_of_known_differences() {
        let truth = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.3, 0.2, 0.1),
            Vector3::new(0.1, 0.2, 0.3),
        );
        let e = pair_errors(&truth, &truth);
        assert!(e.error_r_deg < 1e-6 && e.error_t < 1e-12 && e.mae_r_deg < 1e-6);
        // pred = truth followed by 10 degrees about z and a 0.1 shift along x
        let extra = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.0, 0.0, 10f64.to_radians()),
            Vector3::new(0.1, 0.0, 0.0),
        );
        let pred = extra.compose(&truth);
        let e = pair_errors(&pred, &truth);
        assert!((e.error_r_deg - 10.0).abs() < 1e-9, "{e:?}");
        // Error(t) = |R_gt^T (t_pred - t_gt)|
        let want = (truth.rotation.inverse() * (pred.translation - truth.translation)).norm();
        assert!((e.error_t - want).abs() < 1e-12);
        // Euler differences: a pure yaw change on identity is 10 / 3 degrees on average
        let e = pair_errors(&extra, &RigidTransform::identity());
        assert!((e.mae_r_deg - 10.0 / 3.0).abs() < 1e-9);
        assert!((e.mae_t - 0.1 / 3.0).abs() < 1e-12);
    }
}
