//! ModelNet40-like registration pairs under the RPMNet "partial + noise" protocol: 2048 surface
//! points in the unit sphere, each cloud cropped to 70 % by its own random plane, rotation up to
//! 45 degrees about each axis, translation in [-0.5, 0.5], noise N(0, 0.01) clipped at 0.05.
//! [`PoseConfig`] changes the point count and the crop ([`Crop::View`]: what a depth camera
//! sees).

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand::seq::SliceRandom;
use rand_distr::{Distribution, Normal};
use rcp_io::PosePair;

use crate::mesh;
use crate::shapes::{Family, TRAIN_FAMILIES, VALIDATION_FAMILIES};
use crate::{MeshLibrary, ShapeSplit};

/// How each cloud of a pair is made partial.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Crop {
    /// The protocol's: the `keep` share farthest along a random direction (RPMNet's crop).
    #[default]
    Plane,
    /// The points seen from a viewpoint [`VIEW_DISTANCE`] from the shape's centre, as a range
    /// sensor sees an object: its far side and whatever it hides of itself are missing (about
    /// a third of a convex shape is kept; `keep` is not used). The source's viewpoint is
    /// random, the target's within [`VIEW_SPREAD_DEG`] of it (a sensor that moved), so that
    /// the two views share part of the surface.
    View,
}

/// Distance of a [`Crop::View`] viewpoint from the shape's centre (the shape fits the unit
/// sphere).
pub const VIEW_DISTANCE: f64 = 3.0;

/// Largest angle between the two viewpoints of a [`Crop::View`] pair (uniform over that cap).
pub const VIEW_SPREAD_DEG: f64 = 60.0;

/// Fewest points a [`Crop::View`] cloud keeps (the fewest rcpd accepts): viewpoints that see
/// less of a thin shape edge-on are drawn again, up to [`VIEW_DRAWS`] times.
pub const VIEW_MIN_POINTS: usize = 64;

/// Viewpoint pairs a [`Crop::View`] pair may draw before it keeps the last, however small.
pub const VIEW_DRAWS: usize = 32;

/// How far behind the surface a depth camera sees (through a pixel) a [`Crop::View`] point may
/// lie and still count as seen: the depth changes across a pixel on slanted surfaces.
const VIEW_DEPTH_TOLERANCE: f32 = 0.02;

#[derive(Debug, Clone, PartialEq)]
pub struct PoseConfig {
    pub points: usize,
    pub crop: Crop,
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
            crop: Crop::Plane,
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
    /// The [`PoseConfig::points`] points both clouds were cut from (unit sphere, object frame).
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

/// A unit direction within `max_deg` of `axis`, uniform over that cap of the sphere.
fn direction_near(axis: &Vector3<f64>, max_deg: f64, rng: &mut impl Rng) -> Vector3<f64> {
    let cos = rng.random_range(max_deg.to_radians().cos()..=1.0);
    let azimuth = rng.random_range(0.0..std::f64::consts::TAU);
    let side = axis.cross(&Vector3::x());
    let side = if side.norm() < 1e-6 {
        axis.cross(&Vector3::y())
    } else {
        side
    }
    .normalize();
    let spin = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(*axis), azimuth);
    (axis * cos + spin * side * (1.0 - cos * cos).max(0.0).sqrt()).normalize()
}

/// Indices of the points of `base` that a depth camera sees from direction `towards`,
/// [`VIEW_DISTANCE`] from the origin: `shape` is mapped as `base` was made from its samples
/// (`base` = (sample - centre) * scale), rendered, and a point is kept where nothing lies in
/// front of it.
fn view_crop(
    shape: &crate::Mesh,
    (centre, scale): ([f32; 3], f32),
    base: &[[f32; 3]],
    towards: &Vector3<f64>,
) -> Vec<u32> {
    use crate::render::{FrameGeometry, Pinhole, render};
    // the camera looks along its +z at the origin
    let turn = UnitQuaternion::rotation_between(&-*towards, &Vector3::z()).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    let ahead = Vector3::z() * VIEW_DISTANCE;
    let c = Vector3::new(centre[0] as f64, centre[1] as f64, centre[2] as f64) * scale as f64;
    let mut geometry = FrameGeometry::default();
    let cam_from_shape = Isometry3::from_parts(Translation3::from(ahead - turn * c), turn);
    geometry.push(shape, [scale; 3], &cam_from_shape, 0);
    // 45 degrees hold the unit sphere (39 degrees across from 3 away): about 220 pixels
    // across it, 0.01 apart
    let cam = Pinhole::with_hfov(256, 256, 45.0);
    let depth = render(&cam, &geometry);
    let cam_from_base: Isometry3<f32> =
        nalgebra::convert(Isometry3::from_parts(Translation3::from(ahead), turn));
    base.iter()
        .enumerate()
        .filter(|(_, p)| {
            let q = cam_from_base * Point3::new(p[0], p[1], p[2]);
            // a pixel whose centre misses the shape is its outline: grazing, not seen
            cam.pixel_of([q.x, q.y, q.z]).is_some_and(|(i, j)| {
                let surface = depth.at(i, j).0;
                surface.is_finite() && q.z <= surface + VIEW_DEPTH_TOLERANCE
            })
        })
        .map(|(i, _)| i as u32)
        .collect()
}

/// Points centred on their centroid and scaled so the farthest lies on the unit sphere, with
/// that centre and scale.
fn unit_sphere(mut pts: Vec<[f32; 3]>) -> (Vec<[f32; 3]>, ([f32; 3], f32)) {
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
    (pts, (c, s))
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
    let (base, fit) = unit_sphere(mesh::sample_surface(&shape, cfg.points, rng));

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

    let (mut src_index, mut tgt_index) = match cfg.crop {
        Crop::Plane => (
            plane_crop(&base, cfg.keep, rng),
            plane_crop(&base, cfg.keep, rng),
        ),
        Crop::View => {
            let mut views = || {
                let src_view: Vector3<f64> = crate::random_unit_quaternion(rng) * Vector3::z();
                let tgt_view = direction_near(&src_view, VIEW_SPREAD_DEG, rng);
                (
                    view_crop(&shape, fit, &base, &src_view),
                    view_crop(&shape, fit, &base, &tgt_view),
                )
            };
            let mut pair = views();
            for _ in 1..VIEW_DRAWS {
                if pair.0.len().min(pair.1.len()) >= VIEW_MIN_POINTS {
                    break;
                }
                pair = views();
            }
            pair
        }
    };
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// From 3 radii away a sphere shows the cap within acos(1/3) of the viewing direction: a
    /// third of its surface, and nothing behind it.
    #[test]
    fn a_view_of_a_sphere_keeps_the_near_cap() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let shape = mesh::superquadric(1.0, 1.0, 96);
        let (base, fit) = unit_sphere(mesh::sample_surface(&shape, 4096, &mut rng));
        for _ in 0..4 {
            let towards: Vector3<f64> = crate::random_unit_quaternion(&mut rng) * Vector3::z();
            let kept = view_crop(&shape, fit, &base, &towards);
            let share = kept.len() as f64 / base.len() as f64;
            assert!((share - 1.0 / 3.0).abs() < 0.04, "kept {share}");
            // the cap's axis: the mean of the kept points
            let mean = kept.iter().fold(Vector3::zeros(), |a: Vector3<f64>, &i| {
                let p = base[i as usize];
                a + Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
            });
            let axis = mean.normalize();
            assert!(axis.dot(&towards) > 0.99, "the cap faces the viewpoint");
            let lowest = kept
                .iter()
                .map(|&i| {
                    let p = base[i as usize];
                    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64).dot(&axis)
                })
                .fold(f64::MAX, f64::min);
            assert!(
                lowest > 1.0 / 3.0 - 0.08,
                "a kept point {lowest} along the view"
            );
        }
    }

    #[test]
    fn directions_near_an_axis_stay_within_the_cap_and_fill_it() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for axis in [Vector3::x(), Vector3::new(0.3, -0.5, 0.8).normalize()] {
            let angles: Vec<f64> = (0..2000)
                .map(|_| {
                    direction_near(&axis, 60.0, &mut rng)
                        .angle(&axis)
                        .to_degrees()
                })
                .collect();
            assert!(angles.iter().all(|a| *a <= 60.0 + 1e-9));
            // uniform over the cap: half its area lies within acos((1 + cos 60) / 2) = 41.4 deg
            let inner = angles.iter().filter(|a| **a <= 41.41).count() as f64 / 2000.0;
            assert!((inner - 0.5).abs() < 0.05, "{inner}");
        }
    }
}
