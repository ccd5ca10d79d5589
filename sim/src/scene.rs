//! Two-frame simulation shared by the camera and LiDAR scenes: objects with a pose at each
//! frame, a sensor moving between frames, points from frame 1's view, their true motion, and
//! the HPLFlowNet masks (visible in frame 2, depth, ground).

use std::sync::Arc;

use nalgebra::{Isometry3, Point3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use rcp_io::FlowSample;

use crate::mesh::Mesh;
use crate::render::{FrameGeometry, NO_TRIANGLE, Pinhole, is_visible, ray_plane, render};

/// Depth limit of the HPLFlowNet preprocessing (both frames).
pub const MAX_DEPTH: f32 = 35.0;
/// Ground threshold of the KITTI preprocessing: points below it in both frames are removed.
pub const GROUND_Y: f32 = -1.4;

/// A rigid object; poses map object coordinates to the world (= sensor frame 1).
#[derive(Debug, Clone)]
pub struct SceneObject {
    pub mesh: Arc<Mesh>,
    /// Per-axis scale applied in the object's frame (lets scenes share library meshes).
    pub scale: [f32; 3],
    pub pose1: Isometry3<f64>,
    pub pose2: Isometry3<f64>,
}

impl SceneObject {
    pub fn fixed(mesh: Arc<Mesh>, pose: Isometry3<f64>) -> Self {
        SceneObject {
            mesh,
            scale: [1.0; 3],
            pose1: pose,
            pose2: pose,
        }
    }
}

/// How frame 1 is sampled.
#[derive(Debug, Clone)]
pub enum Sensor {
    /// One point per pixel of a pinhole camera.
    Camera(Pinhole),
    /// Beams at the given elevations x azimuths (radians; azimuth 0 = forward, positive to the
    /// right), looked up in a fine pinhole proxy image that covers them all.
    Lidar {
        elevations: Vec<f32>,
        azimuths: Vec<f32>,
        proxy: Pinhole,
        range_noise: f32,
        dropout: f64,
        /// Flat ground y = height (world frame), hit analytically rather than rasterised (it
        /// hides nothing above it), belonging to the given object.
        ground: Option<(f32, u32)>,
    },
}

/// Triangle id given to analytic ground hits.
pub const GROUND_TRIANGLE: u32 = u32::MAX - 1;

impl Sensor {
    fn view(&self) -> &Pinhole {
        match self {
            Sensor::Camera(c) => c,
            Sensor::Lidar { proxy, .. } => proxy,
        }
    }
}

/// Which masks of the HPLFlowNet preprocessing apply.
#[derive(Debug, Clone, Copy)]
pub struct Masks {
    pub max_depth: f32,
    pub remove_ground: bool,
}

/// A sample with what the generator knows beyond the two clouds.
#[derive(Debug, Clone)]
pub struct FlowDetail {
    pub sample: FlowSample,
    /// Object index (into the scene's list) of every row.
    pub object: Vec<u32>,
    /// Sensor 2's pose in the world (= sensor 1 frame).
    pub sensor2_pose: Isometry3<f64>,
    /// Points frame 1 produced, before any mask.
    pub raw_points: usize,
    pub dropped_occluded: usize,
    pub dropped_depth: usize,
    pub dropped_ground: usize,
}

fn geometry(
    objects: &[SceneObject],
    cam_from_world: &Isometry3<f64>,
    second: bool,
) -> FrameGeometry {
    let mut g = FrameGeometry::default();
    for (k, o) in objects.iter().enumerate() {
        let pose = if second { o.pose2 } else { o.pose1 };
        g.push(&o.mesh, o.scale, &(cam_from_world * pose), k as u32);
    }
    g
}

/// Renders both frames and builds the sample. `rng` drives sensor noise and dropout only.
pub fn simulate(
    sensor: &Sensor,
    objects: &[SceneObject],
    sensor2_pose: Isometry3<f64>,
    masks: Masks,
    rng: &mut impl Rng,
) -> FlowDetail {
    let view = sensor.view();
    let geo1 = geometry(objects, &Isometry3::identity(), false);
    let cam2_from_world = sensor2_pose.inverse();
    let geo2 = geometry(objects, &cam2_from_world, true);
    let img1 = render(view, &geo1);
    let img2 = render(view, &geo2);

    // Frame-1 points with the triangle each lies on.
    let mut hits: Vec<([f32; 3], u32)> = Vec::new();
    match sensor {
        Sensor::Camera(cam) => {
            for j in 0..cam.height {
                for i in 0..cam.width {
                    let (z, t) = img1.at(i, j);
                    if t != NO_TRIANGLE {
                        hits.push((cam.unproject(i, j, z), t));
                    }
                }
            }
        }
        Sensor::Lidar {
            elevations,
            azimuths,
            proxy,
            range_noise,
            dropout,
            ground,
        } => {
            let noise = Normal::new(0.0f32, range_noise.max(0.0)).expect("finite sigma");
            for &el in elevations {
                for &az in azimuths {
                    let d = [el.cos() * az.sin(), el.sin(), el.cos() * az.cos()];
                    let Some((i, j)) = proxy.pixel_of(d) else {
                        continue;
                    };
                    let (z, t) = img1.at(i, j);
                    // Exact range on the pixel's triangle; the pixel depth when the beam only
                    // grazes that triangle's plane.
                    let mut hit = (t != NO_TRIANGLE).then(|| {
                        let pixel_range = z / d[2];
                        let r = match ray_plane(d, geo1.triangle(t)) {
                            Some(r) if (r - pixel_range).abs() < 0.05 * pixel_range + 0.05 => r,
                            _ => pixel_range,
                        };
                        (r, t)
                    });
                    if let Some((gy, _)) = ground
                        && d[1] < 0.0
                    {
                        let rg = gy / d[1];
                        if hit.is_none_or(|(r, _)| rg < r) {
                            hit = Some((rg, GROUND_TRIANGLE));
                        }
                    }
                    let Some((r, t)) = hit else { continue };
                    if rng.random_bool(*dropout) {
                        continue;
                    }
                    let r = r + noise.sample(rng);
                    hits.push(([d[0] * r, d[1] * r, d[2] * r], t));
                }
            }
        }
    }

    // Per-object motion from frame-1 sensor coordinates to frame-2 sensor coordinates.
    let motion: Vec<Isometry3<f32>> = objects
        .iter()
        .map(|o| nalgebra::convert(cam2_from_world * o.pose2 * o.pose1.inverse()))
        .collect();

    let mut detail = FlowDetail {
        sample: FlowSample::default(),
        object: Vec::new(),
        sensor2_pose,
        raw_points: hits.len(),
        dropped_occluded: 0,
        dropped_depth: 0,
        dropped_ground: 0,
    };
    let ground_object = match sensor {
        Sensor::Lidar {
            ground: Some((_, o)),
            ..
        } => *o,
        _ => 0,
    };
    for (p1, t) in hits {
        let obj = if t == GROUND_TRIANGLE {
            ground_object
        } else {
            geo1.tri_object[t as usize]
        };
        let q = motion[obj as usize] * Point3::new(p1[0], p1[1], p1[2]);
        let p2 = [q.x, q.y, q.z];
        if !is_visible(view, &img2, p2, t) {
            detail.dropped_occluded += 1;
            continue;
        }
        if !(p1[2] < masks.max_depth && p2[2] < masks.max_depth) {
            detail.dropped_depth += 1;
            continue;
        }
        if masks.remove_ground && p1[1] < GROUND_Y && p2[1] < GROUND_Y {
            detail.dropped_ground += 1;
            continue;
        }
        detail.sample.pc1.push(p1);
        detail.sample.pc2.push(p2);
        detail.object.push(obj);
    }
    detail
}
