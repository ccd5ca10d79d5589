//! FlyingThings3D-like scenes: procedural objects (and optional library meshes) flying in front
//! of a moving camera, with a large static backdrop partly beyond the 35 m limit.

use std::sync::Arc;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::mesh::{self, Mesh};
use crate::render::Pinhole;
use crate::scene::{FlowDetail, MAX_DEPTH, Masks, SceneObject, Sensor, simulate};
use crate::shapes::TRAIN_FAMILIES;
use crate::{MeshLibrary, random_unit_quaternion};

/// Camera and motion ranges of the FlyingThings3D-like generator.
#[derive(Debug, Clone)]
pub struct ThingsConfig {
    pub width: usize,
    pub height: usize,
    /// Horizontal field of view (FlyingThings3D: f = 1050 px on 960 px, about 49 degrees).
    pub hfov_deg: f32,
    pub objects: (usize, usize),
    pub background_objects: (usize, usize),
    /// Per-axis standard deviation of an object's translation between frames (metres).
    pub object_translation_sigma: f32,
    pub object_max_rotation_deg: f32,
    pub camera_max_translation: [f32; 3],
    pub camera_max_rotation_deg: f32,
    /// Probability that an object is drawn from the mesh library (when one is given).
    pub library_share: f64,
}

impl ThingsConfig {
    /// The same scenes with every motion (objects' translations and rotations, the camera's)
    /// `factor` times as large: harder splits, and training on a range of difficulties.
    pub fn with_motion_scale(mut self, factor: f32) -> Self {
        self.object_translation_sigma *= factor;
        self.object_max_rotation_deg *= factor;
        for t in &mut self.camera_max_translation {
            *t *= factor;
        }
        self.camera_max_rotation_deg *= factor;
        self
    }
}

impl Default for ThingsConfig {
    fn default() -> Self {
        ThingsConfig {
            width: 240,
            height: 135,
            hfov_deg: 54.0,
            objects: (6, 14),
            background_objects: (2, 5),
            object_translation_sigma: 0.15,
            object_max_rotation_deg: 10.0,
            camera_max_translation: [0.25, 0.12, 0.4],
            camera_max_rotation_deg: 0.6,
            library_share: 0.3,
        }
    }
}

fn uniform_sym(rng: &mut impl Rng, a: f32) -> f32 {
    rng.random_range(-a..=a)
}

/// A random object mesh normalised to the unit sphere and stretched a little.
fn object_mesh(rng: &mut impl Rng, library: Option<&MeshLibrary>, share: f64) -> Arc<Mesh> {
    if let Some(lib) = library
        && !lib.is_empty()
        && rng.random_bool(share)
    {
        return lib.meshes[rng.random_range(0..lib.len())].clone();
    }
    let family = TRAIN_FAMILIES[rng.random_range(0..TRAIN_FAMILIES.len())];
    let mut m = family.build(rng);
    mesh::normalize_to_sphere(&mut m, 1.0);
    Arc::new(m)
}

/// Rotation about the object's centre plus a translation, in world coordinates.
fn object_motion(
    rng: &mut impl Rng,
    centre: Vector3<f64>,
    sigma: f32,
    max_rot_deg: f32,
) -> Isometry3<f64> {
    let n = Normal::new(0.0f32, sigma).expect("finite sigma");
    let t = Vector3::new(
        n.sample(rng).clamp(-3.0 * sigma, 3.0 * sigma),
        n.sample(rng).clamp(-3.0 * sigma, 3.0 * sigma),
        n.sample(rng).clamp(-3.0 * sigma, 3.0 * sigma),
    )
    .cast::<f64>();
    let axis = random_unit_quaternion(rng) * Vector3::z_axis();
    let angle = f64::from(rng.random_range(0.0..max_rot_deg.max(1e-6)).to_radians());
    let r = UnitQuaternion::from_axis_angle(&axis, angle);
    // p -> R (p - c) + c + t
    Isometry3::from_parts(Translation3::from(centre + t - r * centre), r)
}

/// Backdrop: a bumpy wall far away (partly beyond 35 m) and sometimes a floor.
fn backdrop(rng: &mut impl Rng) -> Vec<Mesh> {
    let mut parts = Vec::new();
    let z0 = rng.random_range(16.0..36.0f32);
    let waves: Vec<(f32, f32, f32, f32)> = (0..4)
        .map(|_| {
            (
                rng.random_range(0.05..0.4),
                rng.random_range(0.05..0.4),
                rng.random_range(0.3..3.0),
                rng.random_range(0.0..6.3),
            )
        })
        .collect();
    let (half_w, half_h) = (z0 * 0.9, z0 * 0.6);
    let wall = mesh::param_grid(48, 30, false, false, |u, v| {
        let x = -half_w + 2.0 * half_w * u;
        let y = -half_h + 2.0 * half_h * v;
        let dz: f32 = waves
            .iter()
            .map(|(fx, fy, a, p)| a * (fx * x + fy * y + p).sin())
            .sum();
        [x, y, dz]
    });
    let tilt = UnitQuaternion::from_euler_angles(
        uniform_sym(rng, 0.25),
        uniform_sym(rng, 0.4),
        uniform_sym(rng, 0.1),
    );
    parts.push(mesh::transformed(
        wall,
        [1.0; 3],
        &Isometry3::from_parts(Translation3::new(0.0, 0.0, z0), tilt),
    ));
    if rng.random_bool(0.5) {
        let y0 = -rng.random_range(2.0..6.0f32);
        let floor = mesh::param_grid(24, 24, false, false, |u, v| {
            [-40.0 + 80.0 * u, 0.0, 1.0 + 55.0 * v]
        });
        let tilt =
            UnitQuaternion::from_euler_angles(uniform_sym(rng, 0.08), 0.0, uniform_sym(rng, 0.05));
        parts.push(mesh::transformed(
            floor,
            [1.0; 3],
            &Isometry3::from_parts(Translation3::new(0.0, y0, 0.0), tilt),
        ));
    }
    parts
}

pub fn generate<R: Rng>(
    rng: &mut R,
    cfg: &ThingsConfig,
    library: Option<&MeshLibrary>,
) -> FlowDetail {
    let cam = Pinhole::with_hfov(cfg.width, cfg.height, cfg.hfov_deg);
    let tan_x = cam.cx / cam.fx;
    let tan_y = cam.cy / cam.fy;
    let mut objects = Vec::new();

    for m in backdrop(rng) {
        objects.push(SceneObject::fixed(Arc::new(m), Isometry3::identity()));
    }

    let mut add = |rng: &mut R, depth: (f32, f32), radius: (f32, f32), motion_scale: f32| {
        let z = rng.random_range(depth.0..depth.1);
        let centre = Vector3::new(
            uniform_sym(rng, 0.95 * tan_x * z),
            uniform_sym(rng, 0.95 * tan_y * z),
            z,
        );
        let base = object_mesh(rng, library, cfg.library_share);
        let r = (rng.random_range(radius.0.ln()..radius.1.ln())).exp();
        let stretch = [
            r * rng.random_range(0.75..1.25),
            r * rng.random_range(0.75..1.25),
            r * rng.random_range(0.75..1.25),
        ];

        let pose1 = Isometry3::from_parts(
            Translation3::from(centre.cast::<f64>()),
            random_unit_quaternion(rng),
        );
        let motion = object_motion(
            rng,
            centre.cast::<f64>(),
            cfg.object_translation_sigma * motion_scale,
            cfg.object_max_rotation_deg * motion_scale,
        );
        objects.push(SceneObject {
            mesh: base,
            scale: stretch,
            pose1,
            pose2: motion * pose1,
        });
    };

    for _ in 0..rng.random_range(cfg.background_objects.0..=cfg.background_objects.1) {
        add(rng, (14.0, 30.0), (2.0, 6.0), 0.5);
    }
    for _ in 0..rng.random_range(cfg.objects.0..=cfg.objects.1) {
        add(rng, (3.0, 20.0), (0.35, 2.0), 1.0);
    }

    let rot = cfg.camera_max_rotation_deg.to_radians();
    let t = cfg.camera_max_translation;
    let sensor2 = Isometry3::from_parts(
        Translation3::new(
            uniform_sym(rng, t[0]),
            uniform_sym(rng, t[1]),
            uniform_sym(rng, t[2]),
        )
        .cast::<f64>(),
        UnitQuaternion::from_euler_angles(
            uniform_sym(rng, rot),
            uniform_sym(rng, rot),
            uniform_sym(rng, rot),
        )
        .cast::<f64>(),
    );
    simulate(
        &Sensor::Camera(cam),
        &objects,
        sensor2,
        Masks {
            max_depth: MAX_DEPTH,
            remove_ground: false,
        },
        rng,
    )
}
