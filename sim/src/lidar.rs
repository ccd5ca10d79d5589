//! KITTI-like sweeps: a 64-beam LiDAR in a street of buildings, poles, trees, parked and moving
//! cars and pedestrians, with ego-motion between the two sweeps.

use std::sync::Arc;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;

use crate::mesh::{self, Mesh};
use crate::render::Pinhole;
use crate::scene::{FlowDetail, MAX_DEPTH, Masks, SceneObject, Sensor, simulate};
use crate::shapes;

/// Sensor and scene ranges of the KITTI-like generator (HDL-64E-like defaults).
#[derive(Debug, Clone)]
pub struct LidarConfig {
    pub beams: usize,
    pub elevation_top_deg: f32,
    pub elevation_bottom_deg: f32,
    pub azimuth_step_deg: f32,
    /// Beams are cast within +-this of straight ahead (KITTI's scene-flow data covers the
    /// front camera's field of view).
    pub azimuth_half_fov_deg: f32,
    pub sensor_height: (f32, f32),
    pub ego_forward: (f32, f32),
    pub ego_max_yaw_deg: f32,
    /// Range of a moving car's travel between the sweeps (metres).
    pub car_step: (f32, f32),
    pub moving_cars: (usize, usize),
    pub pedestrians: (usize, usize),
    pub range_noise: f32,
    pub dropout: f64,
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            beams: 64,
            elevation_top_deg: 2.0,
            elevation_bottom_deg: -24.8,
            azimuth_step_deg: 0.17,
            azimuth_half_fov_deg: 45.0,
            sensor_height: (1.68, 1.78),
            ego_forward: (0.5, 1.5),
            ego_max_yaw_deg: 1.5,
            car_step: (0.2, 1.6),
            moving_cars: (1, 5),
            pedestrians: (0, 4),
            range_noise: 0.01,
            dropout: 0.03,
        }
    }
}

impl LidarConfig {
    /// The same streets with the ego-motion and the cars' travel `factor` times as large
    /// (pedestrians keep their pace).
    pub fn with_motion_scale(mut self, factor: f32) -> Self {
        self.ego_forward = (self.ego_forward.0 * factor, self.ego_forward.1 * factor);
        self.ego_max_yaw_deg *= factor;
        self.car_step = (self.car_step.0 * factor, self.car_step.1 * factor);
        self
    }

    /// Beam directions and a pinhole proxy with pixels one azimuth step wide that reaches
    /// `VISIBILITY_MARGIN_DEG` beyond the beams, so points that drift sideways between sweeps are
    /// still checked for occlusion rather than dropped as out of view.
    pub fn sensor(&self, ground: Option<(f32, u32)>) -> Sensor {
        let elevations: Vec<f32> = (0..self.beams)
            .map(|k| {
                let t = k as f32 / (self.beams.max(2) - 1) as f32;
                (self.elevation_top_deg + t * (self.elevation_bottom_deg - self.elevation_top_deg))
                    .to_radians()
            })
            .collect();
        let n_az = (2.0 * self.azimuth_half_fov_deg / self.azimuth_step_deg).floor() as usize + 1;
        let azimuths: Vec<f32> = (0..n_az)
            .map(|k| (-self.azimuth_half_fov_deg + k as f32 * self.azimuth_step_deg).to_radians())
            .collect();
        let el_step =
            (self.elevation_top_deg - self.elevation_bottom_deg) / (self.beams.max(2) - 1) as f32;
        let pix = self.azimuth_step_deg.min(el_step).to_radians();
        let f = 1.0 / pix.tan();
        let half = (self.azimuth_half_fov_deg + VISIBILITY_MARGIN_DEG).to_radians();
        let cos_edge = half.cos();
        let top = (self.elevation_top_deg.max(0.0) + 0.5).to_radians().tan() / cos_edge;
        let bottom = (-self.elevation_bottom_deg.min(0.0) + 0.5)
            .to_radians()
            .tan()
            / cos_edge;
        let width = (2.0 * f * half.tan()).ceil() as usize + 2;
        let height = (f * (top + bottom)).ceil() as usize + 2;
        let proxy = Pinhole {
            width,
            height,
            fx: f,
            fy: f,
            cx: width as f32 / 2.0,
            cy: f * top + 1.0,
        };
        Sensor::Lidar {
            elevations,
            azimuths,
            proxy,
            range_noise: self.range_noise,
            dropout: self.dropout,
            ground,
        }
    }
}

pub const VISIBILITY_MARGIN_DEG: f32 = 8.0;

fn yaw(a: f32) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::y_axis(), f64::from(a))
}

fn at(x: f32, y: f32, z: f32, heading: f32) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(f64::from(x), f64::from(y), f64::from(z)),
        yaw(heading),
    )
}

fn place(m: Mesh, x: f32, y: f32, z: f32, heading: f32) -> Mesh {
    let iso: Isometry3<f32> = nalgebra::convert(at(x, y, z, heading));
    mesh::transformed(m, [1.0; 3], &iso)
}

fn canopy(rng: &mut impl Rng, radius: f32) -> Mesh {
    let mut m = shapes::blob_with_resolution(rng, 24);
    mesh::normalize_to_sphere(&mut m, 1.0);
    mesh::scaled(m, [radius, radius * rng.random_range(0.7..1.2), radius])
}

fn pedestrian(rng: &mut impl Rng) -> Mesh {
    let h = rng.random_range(1.5..1.9);
    let body = mesh::translated(
        mesh::scaled(mesh::superquadric(0.7, 0.8, 16), [0.22, h * 0.38, 0.15]),
        [0.0, h * 0.42, 0.0],
    );
    let head = mesh::translated(
        mesh::scaled(mesh::superquadric(1.0, 1.0, 12), [0.1, 0.12, 0.1]),
        [0.0, h * 0.9, 0.0],
    );
    mesh::merged(&[body, head])
}

pub fn generate(rng: &mut impl Rng, cfg: &LidarConfig) -> FlowDetail {
    let h = rng.random_range(cfg.sensor_height.0..cfg.sensor_height.1);
    let ground_y = -h;
    // Lanes: the sensor drives in the middle of its lane (x = 0), the oncoming lane lies one
    // lane width to the left, and each side may have a parking lane along its curb. Parked and
    // moving cars thus never overlap the sensor.
    let lane = rng.random_range(3.0..3.6f32);
    let parking = [rng.random_bool(0.5), rng.random_bool(0.75)]; // [left, right]
    let margin = |park: bool| if park { 2.3 } else { 0.4 };
    let right_curb = lane / 2.0 + margin(parking[1]);
    let left_curb = -1.5 * lane - margin(parking[0]);
    let road_c = (left_curb + right_curb) / 2.0;
    let road_half = (right_curb - left_curb) / 2.0;
    let sidewalk = rng.random_range(2.0..4.5f32);
    // Nothing beyond ~45 m can give a point under the 35 m limit in either sweep (ego moves at
    // most 1.5 m), nor hide one, so the street is built only that far.
    let (z_min, z_max) = (-8.0f32, 46.0f32);

    // The flat ground is hit analytically (see `Sensor::Lidar::ground`); sidewalks are raised
    // slabs cut into 10 m pieces so no triangle spans the whole view.
    let mut fixed: Vec<Mesh> = Vec::new();
    let curb = rng.random_range(0.1..0.18);
    for s in [-1.0f32, 1.0] {
        let inner = road_c + s * road_half;
        let mut z = z_min;
        while z < z_max {
            fixed.push(mesh::cuboid(
                [inner + s * sidewalk / 2.0, ground_y + curb / 2.0, z + 5.0],
                [sidewalk / 2.0, curb / 2.0, 5.0],
            ));
            z += 10.0;
        }
    }
    let walk_y = ground_y + curb;

    for s in [-1.0f32, 1.0] {
        let curb_x = road_c + s * road_half;
        let facade_x = curb_x + s * sidewalk;
        // Buildings, with gaps, walls and balconies.
        let mut z = z_min + rng.random_range(0.0..5.0);
        while z < z_max {
            let len = rng.random_range(6.0..25.0f32);
            if rng.random_bool(0.15) {
                // Gap (parking lot or side street), sometimes closed by a wall or fence.
                if rng.random_bool(0.5) {
                    let wh = rng.random_range(0.8..2.5);
                    fixed.push(mesh::cuboid(
                        [facade_x + s * 0.2, ground_y + wh / 2.0, z + len / 2.0],
                        [0.1, wh / 2.0, len / 2.0],
                    ));
                }
            } else {
                let setback = rng.random_range(0.0..3.0f32);
                let depth = rng.random_range(8.0..15.0f32);
                let height = rng.random_range(4.0..20.0f32);
                let x0 = facade_x + s * setback;
                fixed.push(mesh::cuboid(
                    [x0 + s * depth / 2.0, ground_y + height / 2.0, z + len / 2.0],
                    [depth / 2.0, height / 2.0, len / 2.0],
                ));
                if rng.random_bool(0.4) {
                    let floors = (height / 3.0) as usize;
                    for f in 1..floors {
                        if rng.random_bool(0.5) {
                            let bw = rng.random_range(1.5..4.0f32).min(len / 2.0);
                            let bz = z + rng.random_range(bw..(len - bw).max(bw + 0.1));
                            fixed.push(mesh::cuboid(
                                [x0 - s * 0.5, ground_y + 3.0 * f as f32, bz],
                                [0.5, 0.08, bw / 2.0],
                            ));
                        }
                    }
                }
            }
            z += len + rng.random_range(0.0..2.0);
        }
        // Poles and street lights.
        let mut z = z_min + rng.random_range(0.0..10.0);
        while z < z_max {
            let ph = rng.random_range(3.0..9.0f32);
            let x = curb_x + s * 0.5;
            fixed.push(mesh::rod(
                [x, walk_y, z],
                [x, walk_y + ph, z],
                rng.random_range(0.05..0.15),
                10,
            ));
            if rng.random_bool(0.5) {
                let arm = rng.random_range(1.0..2.5);
                fixed.push(mesh::rod(
                    [x, walk_y + ph, z],
                    [x - s * arm, walk_y + ph, z],
                    0.05,
                    8,
                ));
                fixed.push(mesh::cuboid(
                    [x - s * arm, walk_y + ph - 0.1, z],
                    [0.3, 0.1, 0.15],
                ));
            } else if rng.random_bool(0.3) {
                // Sign board.
                fixed.push(mesh::cuboid([x, walk_y + ph - 0.4, z], [0.35, 0.35, 0.03]));
            }
            z += rng.random_range(8.0..25.0);
        }
        // Trees and bushes.
        if rng.random_bool(0.75) {
            let mut z = z_min + rng.random_range(0.0..8.0);
            while z < z_max {
                let x = curb_x + s * sidewalk * rng.random_range(0.4..0.8);
                let trunk_h = rng.random_range(1.5..3.5f32);
                let r = rng.random_range(1.2..3.0f32);
                fixed.push(mesh::rod(
                    [x, walk_y, z],
                    [x, walk_y + trunk_h + r * 0.5, z],
                    rng.random_range(0.1..0.25),
                    10,
                ));
                fixed.push(mesh::translated(
                    canopy(rng, r),
                    [x, walk_y + trunk_h + r * 0.8, z],
                ));
                z += rng.random_range(6.0..16.0);
            }
        }
        for _ in 0..rng.random_range(0..10) {
            let r = rng.random_range(0.4..1.2f32);
            let x = facade_x - s * rng.random_range(0.5..1.5);
            let z = rng.random_range(z_min..z_max);
            fixed.push(mesh::translated(canopy(rng, r), [x, walk_y + r * 0.6, z]));
        }
        // Street furniture: bollards, bins, low walls in front of the facades.
        for _ in 0..rng.random_range(0..8) {
            let x = curb_x + s * rng.random_range(0.3..sidewalk - 0.3);
            let z = rng.random_range(z_min..z_max);
            if rng.random_bool(0.5) {
                fixed.push(mesh::rod([x, walk_y, z], [x, walk_y + 1.0, z], 0.08, 8));
            } else {
                fixed.push(mesh::cuboid(
                    [x, walk_y + 0.5, z],
                    [
                        rng.random_range(0.25..0.6),
                        0.5,
                        rng.random_range(0.25..0.6),
                    ],
                ));
            }
        }
        if rng.random_bool(0.4) {
            let z0 = rng.random_range(z_min..z_max - 5.0);
            let len = rng.random_range(5.0..25.0f32).min(z_max - z0);
            let wh = rng.random_range(0.6..1.6);
            let x = facade_x - s * 0.3;
            let mut z = z0;
            while z < z0 + len {
                fixed.push(mesh::cuboid(
                    [x, walk_y + wh / 2.0, z + 2.5],
                    [0.15, wh / 2.0, 2.5],
                ));
                z += 5.0;
            }
        }
        // Parked cars along the curb, where that side has a parking lane.
        let side_parks = parking[usize::from(s > 0.0)];
        let mut z = z_min + rng.random_range(0.0..6.0);
        while side_parks && z < z_max {
            if rng.random_bool(0.75) {
                let heading = if rng.random_bool(0.8) {
                    0.0
                } else {
                    std::f32::consts::PI
                } + rng.random_range(-0.05..0.05);
                let x = curb_x - s * rng.random_range(1.0..1.25);
                fixed.push(place(shapes::car(rng), x, ground_y, z, heading));
            }
            z += rng.random_range(4.8..7.5);
        }
    }

    let mut fixed_mesh = Mesh::default();
    for m in &fixed {
        mesh::append(&mut fixed_mesh, m);
    }
    let mut objects = vec![SceneObject::fixed(
        Arc::new(fixed_mesh),
        Isometry3::identity(),
    )];

    // Moving cars in the ego lane (same direction) and the oncoming lane.
    let oncoming_x = -lane;
    let mut taken: Vec<(bool, f32)> = Vec::new();
    for _ in 0..rng.random_range(cfg.moving_cars.0..=cfg.moving_cars.1) {
        let oncoming = rng.random_bool(0.4);
        let z = if oncoming {
            rng.random_range(6.0..60.0f32)
        } else {
            rng.random_range(7.0..45.0f32)
        };
        if taken
            .iter()
            .any(|&(o, tz)| o == oncoming && (tz - z).abs() < 7.0)
        {
            continue;
        }
        taken.push((oncoming, z));
        let x = if oncoming {
            oncoming_x + rng.random_range(-0.3..0.3)
        } else {
            rng.random_range(-0.3..0.3)
        };
        let heading =
            if oncoming { std::f32::consts::PI } else { 0.0 } + rng.random_range(-0.04..0.04);
        let step = rng.random_range(cfg.car_step.0..cfg.car_step.1);
        let turn = rng.random_range(-0.015..0.015f32);
        let pose1 = at(x, ground_y, z, heading);
        let forward = pose1.rotation * Vector3::z();
        let pose2 = Isometry3::from_parts(
            Translation3::from(pose1.translation.vector + forward * f64::from(step)),
            yaw(turn) * pose1.rotation,
        );
        objects.push(SceneObject {
            mesh: Arc::new(shapes::car(rng)),
            scale: [1.0; 3],
            pose1,
            pose2,
        });
    }
    for _ in 0..rng.random_range(cfg.pedestrians.0..=cfg.pedestrians.1) {
        let s = if rng.random_bool(0.5) { -1.0f32 } else { 1.0 };
        let x = road_c + s * (road_half + sidewalk * rng.random_range(0.2..0.8));
        let z = rng.random_range(4.0..35.0f32);
        let heading = if rng.random_bool(0.5) {
            0.0
        } else {
            std::f32::consts::PI
        };
        let pose1 = at(x, walk_y, z, heading);
        let forward = pose1.rotation * Vector3::z();
        let pose2 = Isometry3::from_parts(
            Translation3::from(
                pose1.translation.vector + forward * f64::from(rng.random_range(0.0..0.18f32)),
            ),
            pose1.rotation,
        );
        objects.push(SceneObject {
            mesh: Arc::new(pedestrian(rng)),
            scale: [1.0; 3],
            pose1,
            pose2,
        });
    }

    let fwd = rng.random_range(cfg.ego_forward.0..cfg.ego_forward.1);
    let yaw_max = cfg.ego_max_yaw_deg.to_radians();
    let small = 0.2f32.to_radians();
    let sensor2 = Isometry3::from_parts(
        Translation3::new(
            f64::from(rng.random_range(-0.05..0.05f32)),
            f64::from(rng.random_range(-0.02..0.02f32)),
            f64::from(fwd),
        ),
        UnitQuaternion::from_euler_angles(
            f64::from(rng.random_range(-small..small)),
            f64::from(rng.random_range(-yaw_max..yaw_max)),
            f64::from(rng.random_range(-small..small)),
        ),
    );
    simulate(
        &cfg.sensor(Some((ground_y, 0))),
        &objects,
        sensor2,
        Masks {
            max_depth: MAX_DEPTH,
            remove_ground: true,
        },
        rng,
    )
}
