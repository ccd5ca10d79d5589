//! Which source points have a counterpart in the target: the supervision of the Kabsch
//! confidences and the oracle that measures what perfect confidences would give.
//!
//! Under the protocol each cloud keeps 70 % of the shape through its own random plane, so
//! about a third of the source has nothing to match. Measured in session 6 (20 validation
//! pairs, shipped weights): with no rotation at all the network's Error(t) is still 0.115 and
//! ICP's 0.125, against 0.02 and 0.0007 on uncropped pairs: the non-overlapping points pull the
//! fit. The confidences are the network's only way to drop them.

use candle_core::{Device, Result, Tensor};
use rcp_geom::RigidTransform;

/// A source point counts as overlapping when the true motion brings it within this distance
/// of a target point. The clouds' point spacing is about 0.04 (1434 points on shapes in the
/// unit sphere) and the noise difference of two points up to 0.02 at 1 sigma.
pub const OVERLAP_RADIUS: f32 = 0.05;

/// 1.0 for each point of `points` (source frame) that `truth` sends within `radius` of some
/// point of `tgt`, else 0.0.
pub fn overlap_labels(
    points: &[[f32; 3]],
    truth: &RigidTransform,
    tgt: &[[f32; 3]],
    radius: f32,
) -> Vec<f32> {
    let (_, d2) = rcp_model::neighbors::knn(tgt, &truth.apply_all(points), 1);
    d2.iter()
        .map(|&d| if d <= radius * radius { 1.0 } else { 0.0 })
        .collect()
}

/// Mean binary cross-entropy of `logits` `[n, 1]` against `labels` (0/1, one per row),
/// computed from the logits so that confident mistakes keep a finite, useful gradient.
pub fn bce_with_logits(logits: &Tensor, labels: &[f32]) -> Result<Tensor> {
    let y =
        Tensor::from_slice(labels, (labels.len(), 1), &Device::Cpu)?.to_dtype(logits.dtype())?;
    // max(x, 0) - x y + log(1 + exp(-|x|))
    let soft = ((logits.abs()?.neg()?.exp()? + 1.0)?).log()?;
    ((logits.relu()? - (logits * y)?)? + soft)?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rcp_geom::nalgebra::{UnitQuaternion, Vector3};
    use rcp_sim::{ShapeSplit, generate_pose_pair};

    #[test]
    fn labels_mark_the_points_the_target_kept() {
        // target = the source's half with x <= 0.2, moved by a known motion
        let truth = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.3, -0.2, 0.5),
            Vector3::new(0.1, 0.4, -0.3),
        );
        let src: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                let a = i as f32 * 0.37;
                [(i as f32 / 200.0) - 1.0, a.sin(), a.cos()]
            })
            .collect();
        let kept: Vec<[f32; 3]> = src.iter().copied().filter(|p| p[0] <= 0.2).collect();
        let tgt = truth.apply_all(&kept);
        let labels = overlap_labels(&src, &truth, &tgt, 0.01);
        for (p, l) in src.iter().zip(&labels) {
            assert_eq!(*l, if p[0] <= 0.2 { 1.0 } else { 0.0 }, "{p:?}");
        }
        // the identity does not bring the points onto the moved target
        let wrong = overlap_labels(&src, &RigidTransform::identity(), &tgt, 0.01);
        assert!(wrong.iter().sum::<f32>() < 10.0);
    }

    #[test]
    fn protocol_pairs_have_a_partial_overlap() {
        let mut shares = Vec::new();
        for seed in 0..5 {
            let p = generate_pose_pair(ShapeSplit::Train, seed);
            let truth = crate::train::transform_of(&p).unwrap();
            let l = overlap_labels(&p.src, &truth, &p.tgt, OVERLAP_RADIUS);
            shares.push(l.iter().sum::<f32>() / l.len() as f32);
        }
        // two independent 70 % crops: neither all nor almost none of the source overlaps
        for s in &shares {
            assert!((0.3..0.97).contains(s), "{shares:?}");
        }
    }

    #[test]
    fn bce_matches_its_definition_and_stays_finite_when_confidently_wrong() {
        let x = Tensor::new(&[[2.0f32], [-1.0], [0.0], [-80.0]], &Device::Cpu).unwrap();
        let y = [1.0, 0.0, 1.0, 1.0];
        let got = bce_with_logits(&x, &y).unwrap().to_scalar::<f32>().unwrap();
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        let want = (-(sig(2.0)).ln() - (1.0 - sig(-1.0)).ln() - (0.5f32).ln() + 80.0) / 4.0;
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        let g = candle_core::Var::from_tensor(&x).unwrap();
        let loss = bce_with_logits(g.as_tensor(), &y).unwrap();
        let grad = loss.backward().unwrap();
        let d: Vec<f32> = grad
            .get(g.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        // d/dx = (sigmoid(x) - y) / n
        for ((dx, xv), yv) in d.iter().zip([2.0f32, -1.0, 0.0, -80.0]).zip(y) {
            assert!((dx - (sig(xv) - yv) / 4.0).abs() < 1e-5, "{d:?}");
        }
    }
}
