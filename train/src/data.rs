//! Training and evaluation samples: where pairs come from (the simulator or HPLFlowNet folders),
//! drawing a fixed number of points per cloud, and the augmentation of the released code.
//!
//! Every sample is a pure function of a 64-bit seed, so a run that resumes at step `s` sees
//! exactly the data it would have seen without stopping. Training seeds have the top bit clear,
//! evaluation and validation seeds have it set: the splits never share a scene.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rcp_io::FlowSample;
use rcp_sim::{MeshLibrary, SceneKind, SimConfig};
use serde::{Deserialize, Serialize};

use crate::TrainError;

/// Top bit set: seeds of held-out splits.
pub const HELD_OUT_BIT: u64 = 1 << 63;
/// Offset of the small validation set that training evaluates periodically (disjoint from the
/// `rcp-eval --sim` split, which starts at `HELD_OUT_BIT`).
pub const TRAINING_VALIDATION_OFFSET: u64 = 1 << 40;

/// SplitMix64 finaliser: well-mixed seeds from structured inputs.
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of sample `j` of training step `step` in a run seeded with `run_seed` (top bit clear).
pub fn training_seed(run_seed: u64, step: u64, j: u64) -> u64 {
    mix(mix(mix(run_seed) ^ step) ^ j) & !HELD_OUT_BIT
}

/// Seed of sample `i` of a held-out split that starts at `base`.
pub fn held_out_seed(base: u64, i: u64) -> u64 {
    HELD_OUT_BIT | (base.wrapping_add(i) & !HELD_OUT_BIT)
}

/// Scene family of a simulated sample, by name on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum SimKind {
    Things,
    Lidar,
}

impl SimKind {
    pub fn scene_kind(self) -> SceneKind {
        match self {
            SimKind::Things => SceneKind::Things,
            SimKind::Lidar => SceneKind::Lidar,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            SimKind::Things => "things",
            SimKind::Lidar => "lidar",
        }
    }
}

/// Where training pairs come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum DataConfig {
    /// Generated on the fly; `lidar_fraction` of the samples are LiDAR sweeps, the rest
    /// FlyingThings3D-like scenes, whose objects also come from the `.ply`/`.obj` meshes in
    /// `meshes` when given (`sim/fetch-meshes.sh` fetches real ones).
    Sim {
        lidar_fraction: f64,
        /// Absent in checkpoints written before the option existed: procedural shapes only.
        #[serde(default)]
        meshes: Option<PathBuf>,
        /// Each scene's motions are scaled by a factor drawn uniformly from this range
        /// (`rcp_sim::SimConfig::with_motion_scale`); absent in older checkpoints: (1, 1).
        #[serde(default = "unit_motion_scale")]
        motion_scale: (f32, f32),
    },
    /// HPLFlowNet sample folders below `root`, drawn uniformly.
    Folder { root: PathBuf },
}

fn unit_motion_scale() -> (f32, f32) {
    (1.0, 1.0)
}

/// A source of labelled pairs, addressed by seed.
pub enum DataSource {
    Sim {
        lidar_fraction: f64,
        /// The generators' settings; `library` holds the meshes, if any.
        sim: Box<SimConfig>,
        motion_scale: (f32, f32),
    },
    Folder {
        dirs: Vec<PathBuf>,
    },
}

impl DataSource {
    pub fn open(cfg: &DataConfig) -> Result<Self, TrainError> {
        match cfg {
            DataConfig::Sim {
                lidar_fraction,
                meshes,
                motion_scale,
            } => {
                if !(0.0..=1.0).contains(lidar_fraction) {
                    return Err(TrainError::Config(format!(
                        "lidar fraction {lidar_fraction} is outside [0, 1]"
                    )));
                }
                let (lo, hi) = *motion_scale;
                if !(lo.is_finite() && lo > 0.0 && lo <= hi && hi <= rcp_sim::MAX_MOTION_SCALE) {
                    return Err(TrainError::Config(format!(
                        "motion scale {lo}..{hi}: give 0 < low <= high <= {}",
                        rcp_sim::MAX_MOTION_SCALE
                    )));
                }
                let library = match meshes {
                    None => None,
                    Some(dir) => Some(std::sync::Arc::new(load_meshes(dir)?)),
                };
                Ok(Self::Sim {
                    lidar_fraction: *lidar_fraction,
                    sim: Box::new(SimConfig {
                        library,
                        ..SimConfig::default()
                    }),
                    motion_scale: *motion_scale,
                })
            }
            DataConfig::Folder { root } => {
                let dirs = rcp_io::list_sample_dirs(root)
                    .map_err(|e| TrainError::Config(format!("training data: {e}")))?;
                if dirs.is_empty() {
                    return Err(TrainError::Config(format!(
                        "{}: no sample folders (subfolders with pc1.npy and pc2.npy)",
                        root.display()
                    )));
                }
                Ok(Self::Folder { dirs })
            }
        }
    }

    /// The pair for `seed` (and the kind, for simulated data).
    pub fn sample(&self, seed: u64) -> Result<(FlowSample, Option<SimKind>), TrainError> {
        match self {
            Self::Sim {
                lidar_fraction,
                sim,
                motion_scale: (lo, hi),
            } => {
                let mut rng = ChaCha8Rng::seed_from_u64(mix(seed ^ 0x5eed));
                let kind = if rng.random::<f64>() < *lidar_fraction {
                    SimKind::Lidar
                } else {
                    SimKind::Things
                };
                let factor = if lo < hi {
                    rng.random_range(*lo..=*hi)
                } else {
                    *lo
                };
                let cfg = sim.as_ref().clone().with_motion_scale(factor);
                let sample = rcp_sim::generate_flow_detail(kind.scene_kind(), seed, &cfg).sample;
                Ok((sample, Some(kind)))
            }
            Self::Folder { dirs } => {
                let i = (mix(seed) % dirs.len() as u64) as usize;
                Ok((read_sample(&dirs[i])?, None))
            }
        }
    }
}

/// The mesh library of `--meshes`: an error names the directory when it cannot be read or holds
/// no mesh, so a run never silently trains on procedural shapes only.
pub fn load_meshes(dir: &Path) -> Result<MeshLibrary, TrainError> {
    let lib = MeshLibrary::load_dir(dir)
        .map_err(|e| TrainError::Config(format!("meshes {}: {e}", dir.display())))?;
    if lib.is_empty() {
        return Err(TrainError::Config(format!(
            "meshes {}: no .ply or .obj mesh with triangles in it (sim/fetch-meshes.sh fetches some)",
            dir.display()
        )));
    }
    Ok(lib)
}

/// Reads one HPLFlowNet folder, checking that pc1 and pc2 pair up row by row.
pub fn read_sample(dir: &Path) -> Result<FlowSample, TrainError> {
    let s = rcp_io::read_flow_sample(dir)
        .map_err(|e| TrainError::Config(format!("sample {}: {e}", dir.display())))?;
    if s.pc1.len() != s.pc2.len() || s.pc1.is_empty() {
        return Err(TrainError::Config(format!(
            "sample {}: pc1 has {} rows and pc2 {}; they must be equal and non-zero",
            dir.display(),
            s.pc1.len(),
            s.pc2.len()
        )));
    }
    Ok(s)
}

/// A pair ready for the network: `src` and `tgt` drawn independently, `gt` the true flow at
/// every `src` point.
#[derive(Debug, Clone)]
pub struct Pair {
    pub src: Vec<[f32; 3]>,
    pub tgt: Vec<[f32; 3]>,
    pub gt: Vec<[f32; 3]>,
}

/// Draws `n` points from each cloud independently (seeded). Ground truth comes from the rows of
/// pc2 that correspond to the drawn rows of pc1, i.e. is computed before sampling the target.
pub fn draw_pair(sample: &FlowSample, n: usize, seed: u64) -> Pair {
    let i1 = rcp_sim::sample_points(&sample.pc1, n, mix(seed ^ 0x1111));
    let i2 = rcp_sim::sample_points(&sample.pc2, n, mix(seed ^ 0x2222));
    let src: Vec<[f32; 3]> = i1.iter().map(|&i| sample.pc1[i as usize]).collect();
    let gt = i1
        .iter()
        .map(|&i| {
            let (a, b) = (sample.pc1[i as usize], sample.pc2[i as usize]);
            [b[0] - a[0], b[1] - a[1], b[2] - a[2]]
        })
        .collect();
    let tgt = i2.iter().map(|&i| sample.pc2[i as usize]).collect();
    Pair { src, tgt, gt }
}

/// Augmentation of the released code: one similarity-like map for both clouds (per-axis scale
/// 0.95-1.05, rotation about the vertical axis within 10 degrees, shift within 1 m), then the
/// second cloud alone shifted within 0.2 m. The true flow follows both.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Augmentation {
    pub scale_low: f32,
    pub scale_high: f32,
    pub max_rotation_deg: f32,
    pub max_shift: f32,
    pub max_target_shift: f32,
}

impl Default for Augmentation {
    fn default() -> Self {
        Self {
            scale_low: 0.95,
            scale_high: 1.05,
            max_rotation_deg: 10.0,
            max_shift: 1.0,
            max_target_shift: 0.2,
        }
    }
}

impl Augmentation {
    pub fn apply(&self, pair: &mut Pair, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(seed ^ 0xa46));
        let s: [f32; 3] =
            std::array::from_fn(|_| rng.random_range(self.scale_low..=self.scale_high));
        let a = rng
            .random_range(-self.max_rotation_deg..=self.max_rotation_deg)
            .to_radians();
        let t: [f32; 3] =
            std::array::from_fn(|_| rng.random_range(-self.max_shift..=self.max_shift));
        let t2: [f32; 3] = std::array::from_fn(|_| {
            rng.random_range(-self.max_target_shift..=self.max_target_shift)
        });
        let (sin, cos) = a.sin_cos();
        // Rotation about y (up), after the per-axis scale.
        let map = |p: [f32; 3]| -> [f32; 3] {
            let q = [p[0] * s[0], p[1] * s[1], p[2] * s[2]];
            [
                cos * q[0] + sin * q[2] + t[0],
                q[1] + t[1],
                -sin * q[0] + cos * q[2] + t[2],
            ]
        };
        for (p, g) in pair.src.iter_mut().zip(pair.gt.iter_mut()) {
            let moved = [p[0] + g[0], p[1] + g[1], p[2] + g[2]];
            let a1 = map(*p);
            let a2 = map(moved);
            *g = [
                a2[0] + t2[0] - a1[0],
                a2[1] + t2[1] - a1[1],
                a2[2] + t2[2] - a1[2],
            ];
            *p = a1;
        }
        for q in pair.tgt.iter_mut() {
            let a2 = map(*q);
            *q = [a2[0] + t2[0], a2[1] + t2[1], a2[2] + t2[2]];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy_sample() -> FlowSample {
        let pc1: Vec<[f32; 3]> = (0..500)
            .map(|i| {
                let f = i as f32;
                [f.sin() * 3.0, (f * 0.37).cos(), 5.0 + (f * 0.11).sin()]
            })
            .collect();
        let pc2 = pc1
            .iter()
            .enumerate()
            .map(|(i, p)| [p[0] + 0.1 * (i % 7) as f32, p[1], p[2] - 0.2])
            .collect();
        FlowSample { pc1, pc2 }
    }

    /// A tetrahedron-like open mesh in `dir`, enough for the library to load.
    fn write_mesh(dir: &Path) {
        std::fs::write(
            dir.join("tet.obj"),
            "v 0 0 0\nv 2 0 0\nv 0 2 0\nv 0 0 2\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n",
        )
        .unwrap();
    }

    #[test]
    fn meshes_change_the_things_scenes_deterministically() {
        let d = tempfile::tempdir().unwrap();
        write_mesh(d.path());
        let things_only = |meshes: Option<PathBuf>| {
            DataSource::open(&DataConfig::Sim {
                lidar_fraction: 0.0,
                meshes,
                motion_scale: (1.0, 1.0),
            })
            .unwrap()
        };
        let plain = things_only(None);
        let with = things_only(Some(d.path().to_path_buf()));
        let again = things_only(Some(d.path().to_path_buf()));
        let mut differ = 0;
        for seed in 0..6 {
            let (a, _) = plain.sample(seed).unwrap();
            let (b, kind) = with.sample(seed).unwrap();
            let (c, _) = again.sample(seed).unwrap();
            assert_eq!(kind, Some(SimKind::Things));
            assert_eq!(b.pc1, c.pc1, "seed {seed}: not deterministic");
            assert_eq!(b.pc2, c.pc2);
            if a.pc1 != b.pc1 {
                differ += 1;
            }
        }
        // each object is a library mesh with probability 0.3, several objects per scene
        assert!(differ > 0, "the meshes never appeared in 6 scenes");
    }

    #[test]
    fn a_mesh_directory_without_meshes_is_refused_by_name() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("readme.txt"), "no mesh").unwrap();
        let err = DataSource::open(&DataConfig::Sim {
            lidar_fraction: 0.5,
            meshes: Some(d.path().to_path_buf()),
            motion_scale: (1.0, 1.0),
        })
        .err()
        .expect("an empty mesh directory must be an error");
        let msg = err.to_string();
        assert!(msg.contains("no .ply or .obj"), "{msg}");
        assert!(msg.contains(&d.path().display().to_string()), "{msg}");
    }

    #[test]
    fn configs_written_before_meshes_existed_still_load() {
        let old = r#"{"Sim":{"lidar_fraction":0.5}}"#;
        let cfg: DataConfig = serde_json::from_str(old).unwrap();
        assert_eq!(
            cfg,
            DataConfig::Sim {
                lidar_fraction: 0.5,
                meshes: None,
                motion_scale: (1.0, 1.0),
            }
        );
    }

    #[test]
    fn a_motion_scale_range_draws_harder_scenes_per_sample() {
        let open = |motion_scale| {
            DataSource::open(&DataConfig::Sim {
                lidar_fraction: 0.5,
                meshes: None,
                motion_scale,
            })
            .unwrap()
        };
        let (plain, ranged) = (open((1.0, 1.0)), open((1.5, 3.0)));
        let flow = |s: &FlowSample| -> f32 {
            s.pc1
                .iter()
                .zip(&s.pc2)
                .map(|(a, b)| (0..3).map(|k| (b[k] - a[k]).powi(2)).sum::<f32>().sqrt())
                .sum::<f32>()
                / s.pc1.len() as f32
        };
        for seed in 0..4 {
            let (a, ka) = plain.sample(seed).unwrap();
            let (b, kb) = ranged.sample(seed).unwrap();
            assert_eq!(ka, kb, "the scale must not change the scene kind");
            assert_eq!(b, ranged.sample(seed).unwrap().0, "not deterministic");
            assert!(
                flow(&b) > 1.2 * flow(&a),
                "seed {seed}: {} vs {}",
                flow(&b),
                flow(&a)
            );
        }
        for bad in [(0.0, 1.0), (2.0, 1.0), (1.0, f32::NAN), (1.0, 11.0)] {
            let err = DataSource::open(&DataConfig::Sim {
                lidar_fraction: 0.5,
                meshes: None,
                motion_scale: bad,
            })
            .err()
            .expect("a bad motion scale must be refused");
            assert!(err.to_string().contains("motion scale"), "{err}");
        }
    }

    #[test]
    fn seeds_are_split() {
        for s in 0..100 {
            assert_eq!(training_seed(7, s, 0) & HELD_OUT_BIT, 0);
            assert_ne!(held_out_seed(0, s) & HELD_OUT_BIT, 0);
        }
        assert_ne!(training_seed(7, 1, 0), training_seed(7, 0, 1));
    }

    #[test]
    fn truth_comes_from_matching_rows() {
        let s = toy_sample();
        let pair = draw_pair(&s, 256, 3);
        assert_eq!(pair.src.len(), 256);
        assert_eq!(pair.tgt.len(), 256);
        for (p, g) in pair.src.iter().zip(&pair.gt) {
            let i = s.pc1.iter().position(|q| q == p).unwrap();
            let expect = [s.pc2[i][0] - p[0], s.pc2[i][1] - p[1], s.pc2[i][2] - p[2]];
            assert_eq!(*g, expect);
        }
        // Independent draws: the target is not the source's rows of pc2.
        let moved: Vec<[f32; 3]> = pair
            .src
            .iter()
            .zip(&pair.gt)
            .map(|(p, g)| [p[0] + g[0], p[1] + g[1], p[2] + g[2]])
            .collect();
        assert_ne!(moved, pair.tgt);
    }

    #[test]
    fn augmentation_keeps_flow_consistent_with_target_cloud() {
        // With all of pc1 drawn in order (n = len), src + gt must equal the augmented pc2 rows.
        let s = toy_sample();
        let mut pair = Pair {
            src: s.pc1.clone(),
            tgt: s.pc2.clone(),
            gt: s.flow(),
        };
        Augmentation::default().apply(&mut pair, 42);
        for i in 0..pair.src.len() {
            for c in 0..3 {
                let moved = pair.src[i][c] + pair.gt[i][c];
                assert!((moved - pair.tgt[i][c]).abs() < 1e-4, "row {i}");
            }
        }
        assert_ne!(pair.src, s.pc1);
    }
}
