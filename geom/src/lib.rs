//! Point-cloud geometry shared by the network, the classical estimator and the tools:
//! farthest-point sampling, k-nearest neighbours (kiddo's k-d tree and a voxel grid, both exact)
//! with within-radius queries, 3-NN inverse-distance interpolation, weighted Kabsch and rigid
//! point-to-point ICP, a translation grid search for rigid fits, and a piecewise-rigid
//! refinement of a scene flow, and a global registration by matched FPFH features and RANSAC.
//!
//! Everything here is plain Rust on `[f32; 3]` points and deterministic for a given input.

mod features;
mod icp;
mod kabsch;
mod neighbours;
mod objects;
mod plane;
mod refine;
mod sampling;
mod search;
mod transform;

pub use features::{
    FPFH_LEN, Fpfh, RansacParams, feature_matches, fpfh, outward_normals, ransac_poses,
};
pub use icp::{IcpParams, IcpResult, icp, icp_with_index};
pub use kabsch::kabsch;
pub use nalgebra;
pub use neighbours::{
    GridIndex, InverseDistance, KnnIndex, NearestNeighbours, clamp_to_radius, interpolate,
    knn_brute_force, prefix, three_nn_weights, three_nn_weights_with,
};
pub use plane::{normals, point_to_plane_step};
pub use refine::{IcpTarget, PatchRefineParams, refine_flow_by_patches, trimmed_icp, trimmed_mean};
pub use sampling::{
    canonical_start, farthest_point_sampling, fibonacci_sphere, gather_points, random_subset,
};
pub use search::{ShiftGrid, best_shifts};
pub use transform::RigidTransform;

/// Why a geometric computation could not produce an answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeomError {
    /// The computation needs at least `needed` points and got `got`.
    #[error("too few points: {got} given, at least {needed} needed")]
    TooFewPoints { got: usize, needed: usize },
    /// The input has no unique answer (collinear points, zero total weight...).
    #[error("degenerate input: {0}")]
    Degenerate(String),
    /// A matrix that should be a rigid motion is not one.
    #[error("not a rigid transform: {0}")]
    NotRigid(String),
    /// Two inputs that must have the same length do not.
    #[error("length mismatch: {what} has {got} entries, expected {expected}")]
    LengthMismatch {
        what: &'static str,
        got: usize,
        expected: usize,
    },
}

/// Squared Euclidean distance between two points.
#[inline]
pub fn squared_distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// Shapes shared by the unit tests.
#[cfg(test)]
pub(crate) mod test_shapes {
    /// `n` points of a bumpy closed surface, no symmetry for ICP to slide along: a Fibonacci
    /// sphere whose radius `scale` varies by `bumps` (amplitudes of two smooth terms),
    /// stretched per axis by `stretch`, centred at `centre`.
    pub fn bumpy_blob(
        n: usize,
        centre: [f32; 3],
        scale: f32,
        stretch: [f32; 3],
        bumps: [f32; 2],
    ) -> Vec<[f32; 3]> {
        // the lattice runs along y here: its z becomes y, its (x, y) become (x, z)
        crate::fibonacci_sphere(n)
            .into_iter()
            .map(|[x, z, y]| {
                let s = scale * (1.0 + bumps[0] * (3.0 * x).sin() * (2.0 * y).cos() + bumps[1] * z);
                [
                    centre[0] + stretch[0] * s * x,
                    centre[1] + stretch[1] * s * y,
                    centre[2] + stretch[2] * s * z,
                ]
            })
            .collect()
    }
}
