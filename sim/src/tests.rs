use std::collections::HashSet;
use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3};

use super::*;
use crate::render::Pinhole;
use crate::scene::{GROUND_Y, MAX_DEPTH, Masks, SceneObject, Sensor, simulate};

fn apply(iso: &Isometry3<f64>, p: [f32; 3]) -> [f64; 3] {
    let q = iso * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
    [q.x, q.y, q.z]
}

fn dist(a: [f64; 3], b: [f32; 3]) -> f64 {
    ((a[0] - f64::from(b[0])).powi(2)
        + (a[1] - f64::from(b[1])).powi(2)
        + (a[2] - f64::from(b[2])).powi(2))
    .sqrt()
}

#[test]
fn flow_samples_are_deterministic_per_seed() {
    for kind in [SceneKind::Things, SceneKind::Lidar] {
        let a = generate_flow_sample(kind, 7);
        let b = generate_flow_sample(kind, 7);
        assert_eq!(a, b, "{kind:?}");
        let c = generate_flow_sample(kind, 8);
        assert_ne!(a.pc1, c.pc1, "{kind:?}");
    }
}

fn check_common_conventions(d: &FlowDetail) {
    let s = &d.sample;
    assert_eq!(s.pc1.len(), s.pc2.len());
    assert_eq!(s.pc1.len(), d.object.len());
    assert_eq!(
        d.raw_points,
        s.pc1.len() + d.dropped_occluded + d.dropped_depth + d.dropped_ground
    );
    for (a, b) in s.pc1.iter().zip(&s.pc2) {
        assert!(a[2] < MAX_DEPTH && b[2] < MAX_DEPTH, "{a:?} {b:?}");
        assert!(a[2] > 0.0 && b[2] > 0.0);
        assert!(a.iter().chain(b).all(|v| v.is_finite()));
    }
}

#[test]
fn things_conventions_and_sizes() {
    let cfg = SimConfig::default();
    for seed in 0..4 {
        let d = generate_flow_detail(SceneKind::Things, seed, &cfg);
        check_common_conventions(&d);
        let n = d.sample.pc1.len();
        assert!((5_000..40_000).contains(&n), "seed {seed}: {n} points");
        // Flow magnitudes of the FlyingThings3D scale: most below a metre.
        let flow = d.sample.flow();
        let mags: Vec<f32> = flow
            .iter()
            .map(|f| (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt())
            .collect();
        let below_1m = mags.iter().filter(|&&m| m < 1.0).count() as f32 / n as f32;
        assert!(below_1m > 0.8, "seed {seed}: {below_1m}");
        let mean = mags.iter().sum::<f32>() / n as f32;
        assert!(mean > 0.02 && mean < 1.0, "seed {seed}: mean flow {mean}");
    }
}

#[test]
fn lidar_conventions_ground_removed_and_static_world_moves_with_ego() {
    let cfg = SimConfig::default();
    for seed in 0..3 {
        let d = generate_flow_detail(SceneKind::Lidar, seed, &cfg);
        check_common_conventions(&d);
        let s = &d.sample;
        assert!(s.pc1.len() > 3_000, "seed {seed}: {} points", s.pc1.len());
        assert!(d.dropped_ground > 1_000, "ground never hit?");
        for (a, b) in s.pc1.iter().zip(&s.pc2) {
            assert!(!(a[1] < GROUND_Y && b[1] < GROUND_Y));
        }
        // Object 0 is the static street: its points move by the inverse ego-motion only.
        let ego_inv = d.sensor2_pose.inverse();
        let mut static_rows = 0;
        for i in 0..s.pc1.len() {
            if d.object[i] == 0 {
                static_rows += 1;
                assert!(dist(apply(&ego_inv, s.pc1[i]), s.pc2[i]) < 1e-3);
            }
        }
        assert!(static_rows > s.pc1.len() / 2);
        // Ego-motion forward 0.5-1.5 m: static points come towards the sensor.
        let fwd = d.sensor2_pose.translation.z;
        assert!((0.5..=1.5).contains(&fwd));
    }
}

#[test]
fn lidar_has_64_rings() {
    let cfg = LidarConfig::default();
    let Sensor::Lidar {
        elevations,
        azimuths,
        ..
    } = cfg.sensor(None)
    else {
        panic!("not a lidar");
    };
    assert_eq!(elevations.len(), 64);
    assert!((elevations[0].to_degrees() - 2.0).abs() < 1e-4);
    assert!((elevations[63].to_degrees() + 24.8).abs() < 1e-4);
    assert_eq!(azimuths.len(), 530);
}

fn wall_and_occluder(occluder_x2: f64) -> (Vec<SceneObject>, Pinhole) {
    let wall = Arc::new(mesh::cuboid([0.0, 0.0, 20.0], [30.0, 20.0, 0.1]));
    let occluder = Arc::new(mesh::cuboid([0.0, 0.0, 0.0], [2.0, 2.0, 0.2]));
    let objects = vec![
        SceneObject::fixed(wall, Isometry3::identity()),
        SceneObject {
            mesh: occluder,
            scale: [1.0; 3],
            pose1: Isometry3::from_parts(Translation3::new(-4.0, 0.0, 8.0), Default::default()),
            pose2: Isometry3::from_parts(
                Translation3::new(occluder_x2, 0.0, 8.0),
                Default::default(),
            ),
        },
    ];
    (objects, Pinhole::with_hfov(160, 120, 60.0))
}

#[test]
fn occlusion_in_the_second_view_drops_points() {
    let masks = Masks {
        max_depth: MAX_DEPTH,
        remove_ground: false,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    // The occluder's frame-2 silhouette, as tangents: front face at z = 7.8, half size 2.
    let inside = |p: [f32; 3]| {
        let t = 2.0 / 7.8 - 0.02;
        (p[0] / p[2]).abs() < t && (p[1] / p[2]).abs() < t
    };
    let (still, cam) = wall_and_occluder(-4.0);
    let d_still = simulate(
        &Sensor::Camera(cam),
        &still,
        Isometry3::identity(),
        masks,
        &mut rng,
    );
    let wall_behind = d_still
        .sample
        .pc1
        .iter()
        .zip(&d_still.object)
        .filter(|(p, o)| **o == 0 && inside(**p))
        .count();
    assert!(wall_behind > 200, "{wall_behind}");
    assert_eq!(d_still.dropped_occluded, 0);

    let (moving, cam) = wall_and_occluder(0.0);
    let d = simulate(
        &Sensor::Camera(cam),
        &moving,
        Isometry3::identity(),
        masks,
        &mut rng,
    );
    let leaked = d
        .sample
        .pc1
        .iter()
        .zip(&d.object)
        .filter(|(p, o)| **o == 0 && inside(**p))
        .count();
    assert_eq!(leaked, 0, "wall points hidden in frame 2 were kept");
    assert!(
        d.dropped_occluded >= wall_behind,
        "{} < {wall_behind}",
        d.dropped_occluded
    );
    // The occluder itself moved 4 m to the right and stays visible, with its true flow.
    let occ: Vec<usize> = (0..d.object.len()).filter(|&i| d.object[i] == 1).collect();
    assert!(occ.len() > 100);
    for i in occ {
        let f = [
            d.sample.pc2[i][0] - d.sample.pc1[i][0],
            d.sample.pc2[i][1] - d.sample.pc1[i][1],
            d.sample.pc2[i][2] - d.sample.pc1[i][2],
        ];
        assert!(
            (f[0] - 4.0).abs() < 1e-4 && f[1].abs() < 1e-4 && f[2].abs() < 1e-4,
            "{f:?}"
        );
    }
}

#[test]
fn pose_pairs_follow_the_protocol() {
    let cfg = SimConfig::default();
    for seed in 0..10 {
        for split in [ShapeSplit::Train, ShapeSplit::Validation] {
            let d = generate_pose_detail(split, seed, &cfg);
            let p = &d.pair;
            assert_eq!(d.base.len(), 2048);
            let rmax = d
                .base
                .iter()
                .map(|q| (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt())
                .fold(0f32, f32::max);
            assert!((rmax - 1.0).abs() < 1e-4, "{rmax}");
            assert_eq!(p.src.len(), 1434);
            assert_eq!(p.tgt.len(), 1434);
            assert!(
                d.transform
                    .translation
                    .vector
                    .iter()
                    .all(|t| t.abs() <= 0.5)
            );
            // The stored matrix is the transform, and it maps src's noiseless points onto tgt's.
            let m = p.transform.unwrap();
            let h = d.transform.to_homogeneous();
            for r in 0..4 {
                for c in 0..4 {
                    assert_eq!(m[r][c], h[(r, c)]);
                }
            }
            let tgt_of: std::collections::HashMap<u32, usize> = d
                .tgt_index
                .iter()
                .enumerate()
                .map(|(row, &i)| (i, row))
                .collect();
            let mut common = 0;
            for (row, &i) in d.src_index.iter().enumerate() {
                let clean_src = d.base[i as usize];
                assert!(
                    clean_src
                        .iter()
                        .zip(&p.src[row])
                        .all(|(a, b)| (a - b).abs() <= 0.05 + 1e-6)
                );
                if let Some(&trow) = tgt_of.get(&i) {
                    common += 1;
                    let mapped = apply(&d.transform, clean_src);
                    // tgt row = T(base) + noise clipped at 0.05 per axis.
                    assert!(dist(mapped, p.tgt[trow]) <= 0.05 * 3f64.sqrt() + 1e-5);
                }
            }
            assert!(common > 300, "{common}");
        }
    }
}

/// `rcp-sim pose --points`: other point counts keep the protocol's 70 % crops.
#[test]
fn pose_pairs_of_other_point_counts_keep_seventy_percent_of_each() {
    let mut cfg = SimConfig::default();
    cfg.pose.points = 8192;
    let d = generate_pose_detail(ShapeSplit::Validation, 4, &cfg);
    assert_eq!(d.base.len(), 8192);
    assert_eq!((d.pair.src.len(), d.pair.tgt.len()), (5734, 5734));
}

#[test]
fn pose_transform_maps_src_onto_tgt_not_the_reverse() {
    let d = generate_pose_detail(ShapeSplit::Train, 3, &SimConfig::default());
    let p = &d.pair;
    // Median nearest-neighbour distance: the crops overlap only in part, so a mean would be
    // dominated by src points whose region tgt's plane cut away.
    let nn_mean = |cloud: &[[f64; 3]]| {
        let mut d: Vec<f64> = cloud
            .iter()
            .map(|a| {
                p.tgt
                    .iter()
                    .map(|b| dist(*a, *b))
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        d.sort_by(f64::total_cmp);
        d[d.len() / 2]
    };
    let forward: Vec<[f64; 3]> = p.src.iter().map(|q| apply(&d.transform, *q)).collect();
    let backward: Vec<[f64; 3]> = p
        .src
        .iter()
        .map(|q| apply(&d.transform.inverse(), *q))
        .collect();
    let (f, b) = (nn_mean(&forward), nn_mean(&backward));
    assert!(f < 0.05, "{f}");
    assert!(b > 3.0 * f, "{f} {b}");
}

#[test]
fn splits_draw_only_their_own_families() {
    let cfg = SimConfig::default();
    let mut seen_train = HashSet::new();
    let mut seen_val = HashSet::new();
    for seed in 0..150 {
        let t = generate_pose_detail(ShapeSplit::Train, seed, &cfg)
            .family
            .unwrap();
        let v = generate_pose_detail(ShapeSplit::Validation, seed, &cfg)
            .family
            .unwrap();
        assert!(TRAIN_FAMILIES.contains(&t) && !VALIDATION_FAMILIES.contains(&t));
        assert!(VALIDATION_FAMILIES.contains(&v) && !TRAIN_FAMILIES.contains(&v));
        seen_train.insert(t);
        seen_val.insert(v);
    }
    assert_eq!(seen_train.len(), TRAIN_FAMILIES.len());
    assert_eq!(seen_val.len(), VALIDATION_FAMILIES.len());
}

#[test]
fn pose_pairs_are_deterministic() {
    assert_eq!(
        generate_pose_pair(ShapeSplit::Validation, 11),
        generate_pose_pair(ShapeSplit::Validation, 11)
    );
    assert_ne!(
        generate_pose_pair(ShapeSplit::Validation, 11),
        generate_pose_pair(ShapeSplit::Validation, 12)
    );
    // The two splits with one seed are different pairs.
    assert_ne!(
        generate_pose_pair(ShapeSplit::Train, 11).src,
        generate_pose_pair(ShapeSplit::Validation, 11).src
    );
}

#[test]
fn sample_points_contract() {
    let cloud: Vec<[f32; 3]> = (0..100).map(|i| [i as f32, 0.0, 0.0]).collect();
    let a = sample_points(&cloud, 40, 5);
    assert_eq!(a, sample_points(&cloud, 40, 5));
    assert_ne!(a, sample_points(&cloud, 40, 6));
    assert_eq!(a.len(), 40);
    assert_eq!(
        a.iter().collect::<HashSet<_>>().len(),
        40,
        "repeats without need"
    );
    assert!(a.iter().all(|&i| i < 100));
    let b = sample_points(&cloud, 250, 5);
    assert_eq!(b.len(), 250);
    assert_eq!(
        b.iter().collect::<HashSet<_>>().len(),
        100,
        "every row used when upsampling"
    );
    assert_eq!(sample_points(&cloud, 100, 1).len(), 100);
    assert!(sample_points(&[], 10, 1).is_empty());
    assert!(sample_points(&cloud, 0, 1).is_empty());
}

#[test]
fn mesh_library_loads_a_directory() {
    let d = tempfile::tempdir().unwrap();
    std::fs::write(
        d.path().join("tri.obj"),
        "v 0 0 0\nv 2 0 0\nv 0 2 0\nv 0 0 2\nf 1 2 3\nf 1 2 4\n",
    )
    .unwrap();
    std::fs::write(d.path().join("notes.txt"), "not a mesh").unwrap();
    let lib = MeshLibrary::load_dir(d.path()).unwrap();
    assert_eq!(lib.len(), 1);
    let r = lib.meshes[0]
        .vertices
        .iter()
        .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
        .fold(0f32, f32::max);
    assert!((r - 1.0).abs() < 1e-5);
    let cfg = SimConfig {
        library: Some(Arc::new(lib)),
        things: ThingsConfig {
            library_share: 1.0,
            ..Default::default()
        },
        ..Default::default()
    };
    let s = generate_flow_detail(SceneKind::Things, 1, &cfg);
    assert!(!s.sample.pc1.is_empty());
}

#[test]
fn pose_rotations_stay_within_45_degrees_per_axis() {
    let cfg = SimConfig::default();
    for seed in 0..200 {
        let d = generate_pose_detail(ShapeSplit::Train, seed, &cfg);
        // R = Rx(ax) Ry(ay) Rz(az), so R^T = Rz(-az) Ry(-ay) Rx(-ax), whose (roll, pitch, yaw)
        // in nalgebra's convention are (-ax, -ay, -az).
        let (rx, ry, rz) = d.transform.rotation.inverse().euler_angles();
        for a in [rx, ry, rz] {
            assert!(
                a.abs().to_degrees() <= 45.0 + 1e-6,
                "seed {seed}: {}",
                a.to_degrees()
            );
        }
    }
}

#[test]
fn written_samples_read_back_identical() {
    let dir = tempfile::tempdir().unwrap();
    let s = generate_flow_sample(SceneKind::Lidar, 21);
    rcp_io::write_flow_sample(&dir.path().join("000000"), &s).unwrap();
    assert_eq!(
        rcp_io::read_flow_sample(&dir.path().join("000000")).unwrap(),
        s
    );
    let p = generate_pose_pair(ShapeSplit::Validation, 21);
    rcp_io::write_pose_pair(&dir.path().join("000001"), &p).unwrap();
    assert_eq!(
        rcp_io::read_pose_pair(&dir.path().join("000001")).unwrap(),
        p
    );
}

#[test]
fn no_degenerate_scenes_over_many_seeds() {
    // Seed 1048 once put a parked car around the LiDAR and produced an empty sample.
    let cfg = SimConfig::default();
    for seed in 1000..1060 {
        let n = generate_flow_detail(SceneKind::Lidar, seed, &cfg)
            .sample
            .pc1
            .len();
        assert!(n > 3_000, "lidar seed {seed}: {n} points");
        let n = generate_flow_detail(SceneKind::Things, seed, &cfg)
            .sample
            .pc1
            .len();
        assert!(n > 3_000, "things seed {seed}: {n} points");
    }
}

fn mean_flow(s: &FlowSample) -> f64 {
    let total: f64 = s
        .pc1
        .iter()
        .zip(&s.pc2)
        .map(|(a, b)| dist([a[0].into(), a[1].into(), a[2].into()], *b))
        .sum();
    total / s.pc1.len() as f64
}

#[test]
fn motion_scale_one_is_the_default_and_two_moves_more() {
    let doubled = SimConfig::default().with_motion_scale(2.0);
    let same = SimConfig::default().with_motion_scale(1.0);
    for kind in [SceneKind::Things, SceneKind::Lidar] {
        let (mut base, mut hard) = (0.0, 0.0);
        for seed in 0..4 {
            let d = generate_flow_sample(kind, seed);
            assert_eq!(
                d,
                generate_flow_detail(kind, seed, &same).sample,
                "{kind:?}"
            );
            let h = generate_flow_detail(kind, seed, &doubled);
            check_common_conventions(&h);
            base += mean_flow(&d);
            hard += mean_flow(&h.sample);
        }
        assert!(
            hard > 1.5 * base,
            "{kind:?}: mean flow {hard} at scale 2 against {base} at scale 1"
        );
    }
}
