//! rcp-sim: deterministic training data for rcp.
//!
//! - FlyingThings3D-like and KITTI-like scene-flow samples in the HPLFlowNet convention
//!   (row i of pc2 is row i of pc1 moved by its true motion, in the second sensor frame; points
//!   occluded in the second view dropped; depth < 35 m; LiDAR ground removed at y < -1.4).
//! - ModelNet40-like registration pairs (RPMNet partial + noise protocol) whose training and
//!   validation shapes come from disjoint families.
//!
//! Every sample is a pure function of its seed (ChaCha8, one stream per kind of data).

pub mod lidar;
pub mod mesh;
pub mod pose;
pub mod render;
pub mod scene;
pub mod shapes;
pub mod things;

use std::path::Path;
use std::sync::Arc;

use nalgebra::{Quaternion, UnitQuaternion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rcp_io::{FlowSample, IoError, Mesh, PosePair};

pub use lidar::LidarConfig;
pub use pose::{PoseConfig, PoseDetail};
pub use scene::FlowDetail;
pub use shapes::{Family, TRAIN_FAMILIES, VALIDATION_FAMILIES};
pub use things::ThingsConfig;

/// Bumped whenever a change alters what a seed produces, so a data set on disk (its
/// `rcp-sim.json`) and a table made from it can name the generator that made them.
pub const GENERATOR_VERSION: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SceneKind {
    Things,
    Lidar,
}

/// Shape families of the two splits are disjoint (see [`TRAIN_FAMILIES`],
/// [`VALIDATION_FAMILIES`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ShapeSplit {
    Train,
    Validation,
}

/// Stream ids keep the kinds of data independent for one seed.
const STREAM_THINGS: u64 = 1;
const STREAM_LIDAR: u64 = 2;
const STREAM_POSE_TRAIN: u64 = 3;
const STREAM_POSE_VAL: u64 = 4;
const STREAM_SAMPLING: u64 = 5;

fn rng_for(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// Everything the generators can be tuned with; `Default` is what the API functions use.
#[derive(Debug, Clone, Default)]
pub struct SimConfig {
    pub things: ThingsConfig,
    pub lidar: LidarConfig,
    pub pose: PoseConfig,
    /// Extra object meshes (for flow scenes and training pose pairs only).
    pub library: Option<Arc<MeshLibrary>>,
}

/// Largest motion scale the tools accept (`rcp-train --motion-scale`, `rcp-eval --motion-scale`).
pub const MAX_MOTION_SCALE: f32 = 10.0;

impl SimConfig {
    /// Flow scenes of both kinds with their motions `factor` times as large (see
    /// `ThingsConfig::with_motion_scale`, `LidarConfig::with_motion_scale`); pose pairs unchanged.
    pub fn with_motion_scale(mut self, factor: f32) -> Self {
        self.things = self.things.with_motion_scale(factor);
        self.lidar = self.lidar.with_motion_scale(factor);
        self
    }
}

/// Meshes loaded from a directory, each normalised to the unit sphere.
#[derive(Debug, Clone, Default)]
pub struct MeshLibrary {
    pub meshes: Vec<Arc<Mesh>>,
}

impl MeshLibrary {
    /// Loads every `.ply` and `.obj` directly inside `dir` (sorted by name, so the library and
    /// therefore the generated data are the same on every machine). Meshes without triangles
    /// are skipped.
    pub fn load_dir(dir: &Path) -> Result<Self, IoError> {
        let mut paths: Vec<_> = std::fs::read_dir(dir)
            .map_err(|e| IoError::Io {
                path: dir.to_path_buf(),
                source: e,
            })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension()
                    .map(|e| {
                        let e = e.to_string_lossy().to_ascii_lowercase();
                        e == "ply" || e == "obj"
                    })
                    .unwrap_or(false)
            })
            .collect();
        paths.sort();
        let mut meshes = Vec::new();
        for p in paths {
            let mut m = rcp_io::read_mesh(&p)?;
            if m.triangles.is_empty() {
                continue;
            }
            mesh::normalize_to_sphere(&mut m, 1.0);
            meshes.push(Arc::new(m));
        }
        Ok(MeshLibrary { meshes })
    }

    pub fn len(&self) -> usize {
        self.meshes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.meshes.is_empty()
    }
}

/// One HPLFlowNet-convention sample (pc1, pc2 with row correspondence), depth < 35 m, occluded
/// points dropped.
pub fn generate_flow_sample(kind: SceneKind, seed: u64) -> FlowSample {
    generate_flow_detail(kind, seed, &SimConfig::default()).sample
}

pub fn generate_flow_detail(kind: SceneKind, seed: u64, cfg: &SimConfig) -> FlowDetail {
    match kind {
        SceneKind::Things => {
            let mut rng = rng_for(seed, STREAM_THINGS);
            things::generate(&mut rng, &cfg.things, cfg.library.as_deref())
        }
        SceneKind::Lidar => {
            let mut rng = rng_for(seed, STREAM_LIDAR);
            lidar::generate(&mut rng, &cfg.lidar)
        }
    }
}

/// ModelNet40-like registration pair (2048 points in the unit sphere, each cloud cut to 70 % by
/// a plane, noisy), with the true transform (maps src onto tgt); [`generate_pose_detail`] takes
/// other [`PoseConfig`]s.
pub fn generate_pose_pair(split: ShapeSplit, seed: u64) -> PosePair {
    generate_pose_detail(split, seed, &SimConfig::default()).pair
}

pub fn generate_pose_detail(split: ShapeSplit, seed: u64, cfg: &SimConfig) -> PoseDetail {
    let stream = match split {
        ShapeSplit::Train => STREAM_POSE_TRAIN,
        ShapeSplit::Validation => STREAM_POSE_VAL,
    };
    let mut rng = rng_for(seed, stream);
    pose::generate(&mut rng, split, &cfg.pose, cfg.library.as_deref())
}

/// Draws `n` row indices of `cloud` deterministically: without replacement when the cloud has
/// at least `n` points, otherwise every row once plus random repeats, shuffled. An empty cloud
/// gives no indices.
pub fn sample_points(cloud: &[[f32; 3]], n: usize, seed: u64) -> Vec<u32> {
    let len = cloud.len();
    if len == 0 {
        return Vec::new();
    }
    let mut rng = rng_for(seed, STREAM_SAMPLING);
    if len >= n {
        return rand::seq::index::sample(&mut rng, len, n)
            .into_iter()
            .map(|i| i as u32)
            .collect();
    }
    let mut idx: Vec<u32> = (0..len as u32).collect();
    idx.extend((0..n - len).map(|_| rng.random_range(0..len as u32)));
    rand::seq::SliceRandom::shuffle(idx.as_mut_slice(), &mut rng);
    idx
}

/// Uniformly distributed rotation (Shoemake's method).
pub fn random_unit_quaternion<T>(rng: &mut (impl Rng + ?Sized)) -> UnitQuaternion<T>
where
    T: nalgebra::RealField + Copy + From<f32>,
{
    let (u1, u2, u3): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
    let tau = std::f32::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    UnitQuaternion::from_quaternion(Quaternion::new(
        T::from(a * (tau * u2).sin()),
        T::from(a * (tau * u2).cos()),
        T::from(b * (tau * u3).sin()),
        T::from(b * (tau * u3).cos()),
    ))
}

#[cfg(test)]
mod tests;
