use rayon::prelude::*;

use crate::{GeomError, KnnIndex, RigidTransform, kabsch};

/// Settings of rigid point-to-point ICP.
#[derive(Debug, Clone)]
pub struct IcpParams {
    /// Upper bound on alternations of matching and Kabsch.
    pub max_iterations: usize,
    /// Stop when an update moves the source by less than this (metres, max over the
    /// rotation's effect at the cloud's radius plus the translation change).
    pub tolerance: f64,
    /// Pairs farther apart than this (metres) are not used; infinity uses every pair.
    pub max_correspondence_distance: f32,
    /// Starting estimate (source -> target).
    pub initial: RigidTransform,
}

impl Default for IcpParams {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            tolerance: 1e-6,
            max_correspondence_distance: f32::INFINITY,
            initial: RigidTransform::identity(),
        }
    }
}

/// What ICP found and how it got there.
#[derive(Debug, Clone)]
pub struct IcpResult {
    /// Source -> target.
    pub transform: RigidTransform,
    /// Alternations run.
    pub iterations: usize,
    /// Root-mean-square distance of the used pairs after the last update.
    pub rmse: f64,
    /// Whether the update fell below the tolerance before `max_iterations`.
    pub converged: bool,
}

/// Rigid point-to-point ICP of `src` onto `tgt` (kiddo for matching, Kabsch for the update).
pub fn icp(src: &[[f32; 3]], tgt: &[[f32; 3]], params: &IcpParams) -> Result<IcpResult, GeomError> {
    let index = KnnIndex::new(tgt);
    icp_with_index(src, &index, tgt, params)
}

/// [`icp`] with a prebuilt index of `tgt`, for callers that register many sources against one
/// target.
pub fn icp_with_index(
    src: &[[f32; 3]],
    tgt_index: &KnnIndex,
    tgt: &[[f32; 3]],
    params: &IcpParams,
) -> Result<IcpResult, GeomError> {
    if src.len() < 3 || tgt.len() < 3 {
        return Err(GeomError::TooFewPoints {
            got: src.len().min(tgt.len()),
            needed: 3,
        });
    }
    if tgt_index.len() != tgt.len() {
        return Err(GeomError::LengthMismatch {
            what: "target index",
            got: tgt_index.len(),
            expected: tgt.len(),
        });
    }
    let radius = src
        .iter()
        .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() as f64)
        .fold(0.0, f64::max)
        .max(1.0);
    let max_d2 = params.max_correspondence_distance * params.max_correspondence_distance;
    let mut current = params.initial;
    let mut matched_src = Vec::with_capacity(src.len());
    let mut matched_tgt = Vec::with_capacity(src.len());
    let mut rmse = f64::NAN;
    for it in 1..=params.max_iterations {
        let moved = current.apply_all(src);
        let pairs: Vec<(u32, f32)> = moved.par_iter().map(|p| tgt_index.nearest(*p)).collect();
        matched_src.clear();
        matched_tgt.clear();
        let mut sq = 0.0f64;
        for (i, &(j, d2)) in pairs.iter().enumerate() {
            if d2 <= max_d2 {
                matched_src.push(moved[i]);
                matched_tgt.push(tgt[j as usize]);
                sq += d2 as f64;
            }
        }
        if matched_src.len() < 3 {
            return Err(GeomError::Degenerate(format!(
                "only {} source points have a target point within {} m",
                matched_src.len(),
                params.max_correspondence_distance
            )));
        }
        rmse = (sq / matched_src.len() as f64).sqrt();
        let update = kabsch(&matched_src, &matched_tgt, None)?;
        current = update.compose(&current);
        let change = update.rotation.angle() * radius + update.translation.norm();
        if change < params.tolerance {
            return Ok(IcpResult {
                transform: current,
                iterations: it,
                rmse,
                converged: true,
            });
        }
    }
    Ok(IcpResult {
        transform: current,
        iterations: params.max_iterations,
        rmse,
        converged: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    /// A bumpy closed surface: no symmetry for ICP to slide along.
    fn blob(n: usize) -> Vec<[f32; 3]> {
        crate::test_shapes::bumpy_blob(n, [0.0; 3], 1.0, [1.5, 1.0, 0.8], [0.25, 0.15])
    }

    #[test]
    fn recovers_a_small_rigid_motion() {
        let truth = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.05, -0.04, 0.06),
            Vector3::new(0.05, -0.03, 0.04),
        );
        let src = blob(2000);
        let tgt = truth.apply_all(&blob(2000));
        let out = icp(&src, &tgt, &IcpParams::default()).unwrap();
        assert!(out.converged, "{out:?}");
        assert!(
            (out.transform.matrix() - truth.matrix()).abs().max() < 1e-3,
            "{out:?}"
        );
        assert!(out.rmse < 1e-3);
    }

    #[test]
    fn too_few_points_and_no_matches_are_errors() {
        let src = blob(100);
        assert!(matches!(
            icp(&src[..2], &src, &IcpParams::default()),
            Err(GeomError::TooFewPoints { .. })
        ));
        let far: Vec<[f32; 3]> = src.iter().map(|p| [p[0] + 100.0, p[1], p[2]]).collect();
        let params = IcpParams {
            max_correspondence_distance: 1.0,
            ..IcpParams::default()
        };
        assert!(matches!(
            icp(&src, &far, &params),
            Err(GeomError::Degenerate(_))
        ));
    }
}
