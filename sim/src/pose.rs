//! ModelNet40-like registration pairs under the RPMNet "partial + noise" protocol: 2048 surface
//! points in the unit sphere, each cloud cropped to 70 % by its own random plane, rotation up to
//! 45 degrees about each axis, translation in [-0.5, 0.5], noise N(0, 0.01) clipped at 0.05.

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand::seq::SliceRandom;
use rand_distr::{Distribution, Normal};
use rcp_io::PosePair;

use crate::mesh;
use crate::shapes::{Family, TRAIN_FAMILIES, VALIDATION_FAMILIES};
use crate::{MeshLibrary, ShapeSplit};

#[derive(Debug, Clone, PartialEq)]
pub struct PoseConfig {
    pub points: usize,
    pub keep: f32,
    pub max_angle_deg: f64,
    pub max_translation: f64,
    pub noise_sigma: f32,
    pub noise_clip: f32,
    /// Probability that a training shape comes from the mesh library, when one is given.
    /// Library meshes never appear in the validation split.
    pub library_share: f64,
}

impl Default for PoseConfig {
    fn default() -> Self {
        PoseConfig {
            points: 2048,
            keep: 0.7,
            max_angle_deg: 45.0,
            max_translation: 0.5,
            noise_sigma: 0.01,
            noise_clip: 0.05,
            library_share: 0.2,
        }
    }
}

/// A pair with what the generator knows beyond it.
#[derive(Debug, Clone)]
pub struct PoseDetail {
    pub pair: PosePair,
    /// None when the shape came from the mesh library.
    pub family: Option<Family>,
    /// The 2048 points both clouds were cut from (unit sphere, object frame).
    pub base: Vec<[f32; 3]>,
    /// Row i of src is base[src_index[i]] plus noise; row i of tgt is T base[tgt_index[i]] plus
    /// noise.
    pub src_index: Vec<u32>,
    pub tgt_index: Vec<u32>,
    pub transform: Isometry3<f64>,
}

/// Indices of the `keep` share of points farthest along a random direction from the centroid
/// (the half-space side of a random plane through it), as RPMNet's RandomCrop.
fn plane_crop(points: &[[f32; 3]], keep: f32, rng: &mut impl Rng) -> Vec<u32> {
    let dir = crate::random_unit_quaternion(rng) * Vector3::z();
    let n = points.len() as f32;
    let c = points.iter().fold([0f32; 3], |a, p| {
        [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]
    });
    let mut d: Vec<(f64, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let v = Vector3::new(
                f64::from(p[0] - c[0]),
                f64::from(p[1] - c[1]),
                f64::from(p[2] - c[2]),
            );
            (v.dot(&dir), i as u32)
        })
        .collect();
    d.sort_by(|a, b| b.0.total_cmp(&a.0));
    let k = (keep * points.len() as f32).round() as usize;
    d.into_iter().take(k).map(|(_, i)| i).collect()
}

/// Points centred on their centroid and scaled so the farthest lies on the unit sphere.
fn unit_sphere(mut pts: Vec<[f32; 3]>) -> Vec<[f32; 3]> {
    let n = pts.len().max(1) as f32;
    let c = pts.iter().fold([0f32; 3], |a, p| {
        [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]
    });
    let mut r = 0f32;
    for p in &mut pts {
        for k in 0..3 {
            p[k] -= c[k];
        }
        r = r.max((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt());
    }
    let s = 1.0 / r.max(1e-9);
    for p in &mut pts {
        for x in p.iter_mut() {
            *x *= s;
        }
    }
    pts
}

pub fn generate(
    rng: &mut impl Rng,
    split: ShapeSplit,
    cfg: &PoseConfig,
    library: Option<&MeshLibrary>,
) -> PoseDetail {
    let families = match split {
        ShapeSplit::Train => TRAIN_FAMILIES,
        ShapeSplit::Validation => VALIDATION_FAMILIES,
    };
    let (family, mut shape) = match library {
        Some(lib)
            if split == ShapeSplit::Train
                && !lib.is_empty()
                && rng.random_bool(cfg.library_share) =>
        {
            (None, (*lib.meshes[rng.random_range(0..lib.len())]).clone())
        }
        _ => {
            let f = families[rng.random_range(0..families.len())];
            (Some(f), f.build(rng))
        }
    };
    mesh::normalize_to_sphere(&mut shape, 1.0);
    let shape = mesh::scaled(
        shape,
        [
            rng.random_range(0.8..1.2),
            rng.random_range(0.8..1.2),
            rng.random_range(0.8..1.2),
        ],
    );
    let base = unit_sphere(mesh::sample_surface(&shape, cfg.points, rng));

    let a = cfg.max_angle_deg.to_radians();
    let (ax, ay, az) = (
        rng.random_range(-a..=a),
        rng.random_range(-a..=a),
        rng.random_range(-a..=a),
    );
    let rot = Rotation3::from_axis_angle(&Vector3::x_axis(), ax)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), ay)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), az);
    let t = cfg.max_translation;
    let transform = Isometry3::from_parts(
        Translation3::new(
            rng.random_range(-t..=t),
            rng.random_range(-t..=t),
            rng.random_range(-t..=t),
        ),
        UnitQuaternion::from_rotation_matrix(&rot),
    );

    let mut src_index = plane_crop(&base, cfg.keep, rng);
    let mut tgt_index = plane_crop(&base, cfg.keep, rng);
    src_index.shuffle(rng);
    tgt_index.shuffle(rng);

    let noise = Normal::new(0.0f32, cfg.noise_sigma).expect("finite sigma");
    let clip = cfg.noise_clip;
    let mut jitter = |p: [f32; 3]| p.map(|x| x + noise.sample(rng).clamp(-clip, clip));
    let src: Vec<[f32; 3]> = src_index
        .iter()
        .map(|&i| jitter(base[i as usize]))
        .collect();
    let iso32: Isometry3<f32> = nalgebra::convert(transform);
    let tgt: Vec<[f32; 3]> = tgt_index
        .iter()
        .map(|&i| {
            let p = base[i as usize];
            let q = iso32 * Point3::new(p[0], p[1], p[2]);
            jitter([q.x, q.y, q.z])
        })
        .collect();

    let m = transform.to_homogeneous();
    let mut matrix = [[0.0; 4]; 4];
    for (r, row) in matrix.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    PoseDetail {
        pair: PosePair {
            src,
            tgt,
            transform: Some(matrix),
        },
        family,
        base,
        src_index,
        tgt_index,
        transform,
    }
}
