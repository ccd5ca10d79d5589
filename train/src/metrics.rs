//! Scene-flow metrics with the definitions shared by the RCP, PointPWC and FLOT code:
//! `e = |pred - gt|`, `rel = e / (|gt| + 1e-4)`; EPE3D = mean e; Acc3DS = share of
//! `e < 0.05 or rel < 0.05`; Acc3DR = share of `e < 0.1 or rel < 0.1`; Outliers3D = share of
//! `e > 0.3 or rel > 0.1`.

use serde::{Deserialize, Serialize};

/// Metrics of one sample or the mean over several.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct FlowMetrics {
    pub epe3d: f64,
    pub acc3ds: f64,
    pub acc3dr: f64,
    pub outliers3d: f64,
}

/// Metrics of a predicted flow against the true flow at the same points.
///
/// # Panics
/// When the two slices differ in length or are empty (a programming error, not user input).
pub fn flow_metrics(pred: &[[f32; 3]], gt: &[[f32; 3]]) -> FlowMetrics {
    assert_eq!(
        pred.len(),
        gt.len(),
        "prediction and truth differ in length"
    );
    assert!(!gt.is_empty(), "metrics of an empty cloud");
    let mut sum = FlowMetrics::default();
    for (p, g) in pred.iter().zip(gt) {
        let e = norm([p[0] - g[0], p[1] - g[1], p[2] - g[2]]) as f64;
        let rel = e / (norm(*g) as f64 + 1e-4);
        sum.epe3d += e;
        sum.acc3ds += f64::from(u8::from(e < 0.05 || rel < 0.05));
        sum.acc3dr += f64::from(u8::from(e < 0.1 || rel < 0.1));
        sum.outliers3d += f64::from(u8::from(e > 0.3 || rel > 0.1));
    }
    let n = gt.len() as f64;
    FlowMetrics {
        epe3d: sum.epe3d / n,
        acc3ds: sum.acc3ds / n,
        acc3dr: sum.acc3dr / n,
        outliers3d: sum.outliers3d / n,
    }
}

fn norm(v: [f32; 3]) -> f32 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Running mean of per-sample metrics (every sample has the same point count at evaluation, so
/// this equals the mean over all points).
#[derive(Debug, Clone, Default)]
pub struct MetricsMean {
    sum: FlowMetrics,
    count: usize,
}

impl MetricsMean {
    pub fn add(&mut self, m: &FlowMetrics) {
        self.sum.epe3d += m.epe3d;
        self.sum.acc3ds += m.acc3ds;
        self.sum.acc3dr += m.acc3dr;
        self.sum.outliers3d += m.outliers3d;
        self.count += 1;
    }

    pub fn count(&self) -> usize {
        self.count
    }

    pub fn mean(&self) -> FlowMetrics {
        let n = self.count.max(1) as f64;
        FlowMetrics {
            epe3d: self.sum.epe3d / n,
            acc3ds: self.sum.acc3ds / n,
            acc3dr: self.sum.acc3dr / n,
            outliers3d: self.sum.outliers3d / n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_prediction() {
        let gt = [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]];
        let m = flow_metrics(&gt, &gt);
        assert_eq!(m.epe3d, 0.0);
        assert_eq!(m.acc3ds, 1.0);
        assert_eq!(m.acc3dr, 1.0);
        assert_eq!(m.outliers3d, 0.0);
    }

    #[test]
    fn hand_computed_values() {
        // Point 1: gt (1,0,0), pred (1.04,0,0): e = 0.04 -> strict, relaxed, no outlier.
        // Point 2: gt (0,0,0), pred (0,0.08,0): e = 0.08, rel = 0.08/1e-4 = 800 -> relaxed only,
        //          and an outlier (rel > 0.1).
        // Point 3: gt (10,0,0), pred (10.4,0,0): e = 0.4, rel = 0.4/10.0001 = 0.039996 -> strict
        //          and relaxed through rel; outlier because e > 0.3.
        // Point 4: gt (0,0,1), pred (0,0,0.8): e = 0.2, rel = 0.2 / 1.0001 -> none; outlier by rel.
        let gt = [
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [10.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
        ];
        let pred = [
            [1.04, 0.0, 0.0],
            [0.0, 0.08, 0.0],
            [10.4, 0.0, 0.0],
            [0.0, 0.0, 0.8],
        ];
        let m = flow_metrics(&pred, &gt);
        let epe = (0.04 + 0.08 + 0.4 + 0.2) / 4.0;
        assert!((m.epe3d - epe).abs() < 1e-6, "{}", m.epe3d);
        assert_eq!(m.acc3ds, 0.5);
        assert_eq!(m.acc3dr, 0.75);
        assert_eq!(m.outliers3d, 0.75);
    }

    #[test]
    fn mean_of_samples() {
        let mut acc = MetricsMean::default();
        acc.add(&FlowMetrics {
            epe3d: 1.0,
            acc3ds: 0.0,
            acc3dr: 1.0,
            outliers3d: 0.5,
        });
        acc.add(&FlowMetrics {
            epe3d: 3.0,
            acc3ds: 1.0,
            acc3dr: 0.0,
            outliers3d: 0.5,
        });
        let m = acc.mean();
        assert_eq!(acc.count(), 2);
        assert_eq!(m.epe3d, 2.0);
        assert_eq!(m.acc3ds, 0.5);
        assert_eq!(m.acc3dr, 0.5);
        assert_eq!(m.outliers3d, 0.5);
    }
}
