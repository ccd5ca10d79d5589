//! rcp-sim: writes reproducible data sets to disk (HPLFlowNet flow folders, registration pair
//! folders), draws preview pictures, and times the generators.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use plotters::prelude::*;
use rayon::prelude::*;
use rcp_sim::{
    MeshLibrary, SceneKind, ShapeSplit, SimConfig, generate_flow_detail, generate_pose_detail,
};

#[derive(Parser)]
#[command(
    version,
    about = "Deterministic scene-flow and registration data for rcp"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Kind {
    Things,
    Lidar,
}

#[derive(Clone, Copy, ValueEnum)]
enum Split {
    Train,
    Val,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum CropKind {
    Plane,
    View,
}

#[derive(Clone, Copy, ValueEnum)]
enum What {
    Things,
    Lidar,
    PoseTrain,
    PoseVal,
}

#[derive(Subcommand)]
enum Command {
    /// Scene-flow samples: DIR/000000/{pc1,pc2}.npy ...; sample i uses seed S + i.
    Flow {
        #[arg(long, value_enum)]
        kind: Kind,
        #[arg(long)]
        count: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Directory of extra .ply/.obj object meshes (FlyingThings3D-like scenes only).
        #[arg(long)]
        meshes: Option<PathBuf>,
    },
    /// Registration pairs: DIR/000000/{src,tgt,transform}.npy ...; pair i uses seed S + i.
    Pose {
        #[arg(long, value_enum)]
        split: Split,
        #[arg(long)]
        count: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Directory of extra .ply/.obj meshes (training split only).
        #[arg(long)]
        meshes: Option<PathBuf>,
        /// Points sampled on each shape before the crops (the protocol's 2048; a plane crop
        /// keeps 70 % of them, so 92..=46811 gives clouds of rcpd's 64..=32768 points). Other
        /// counts draw other samples from the same seeds.
        #[arg(long, default_value_t = 2048, value_parser = clap::value_parser!(u32).range(92..=46811))]
        points: u32,
        /// How each cloud is made partial: `plane` (the protocol's 70 % crop by a random
        /// plane) or `view` (the points a depth camera sees from a random direction 3 away:
        /// the far side and self-occlusions missing, as in a range scan).
        #[arg(long, value_enum, default_value_t = CropKind::Plane)]
        crop: CropKind,
    },
    /// PNG of one sample: bird's-eye and front views (pc1 green, pc2 blue; pose: src green,
    /// tgt blue, src moved by the true transform red).
    Preview {
        #[arg(long, value_enum)]
        what: What,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Directory of extra .ply/.obj meshes (as for `flow` and `pose`).
        #[arg(long)]
        meshes: Option<PathBuf>,
    },
    /// Times generation, one sample after another on one thread, and prints statistics.
    Bench {
        #[arg(long, value_enum)]
        what: What,
        #[arg(long, default_value_t = 20)]
        count: u64,
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        /// Directory of extra .ply/.obj meshes (as for `flow` and `pose`).
        #[arg(long)]
        meshes: Option<PathBuf>,
    },
}

fn config(meshes: Option<&Path>) -> Result<SimConfig> {
    let mut cfg = SimConfig::default();
    if let Some(dir) = meshes {
        let lib = MeshLibrary::load_dir(dir)?;
        eprintln!("loaded {} meshes from {}", lib.len(), dir.display());
        cfg.library = Some(Arc::new(lib));
    }
    Ok(cfg)
}

fn write_manifest(out: &Path, fields: serde_json::Value) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("rcp-sim.json");
    std::fs::write(&path, serde_json::to_string_pretty(&fields)? + "\n")
        .with_context(|| format!("writing {}", path.display()))
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Flow {
            kind,
            count,
            seed,
            out,
            meshes,
        } => {
            let cfg = config(meshes.as_deref())?;
            let scene = match kind {
                Kind::Things => SceneKind::Things,
                Kind::Lidar => SceneKind::Lidar,
            };
            let start = Instant::now();
            let points: Vec<usize> = (0..count)
                .into_par_iter()
                .map(|i| -> Result<usize> {
                    let d = generate_flow_detail(scene, seed + i, &cfg);
                    rcp_io::write_flow_sample(&out.join(format!("{i:06}")), &d.sample)?;
                    Ok(d.sample.pc1.len())
                })
                .collect::<Result<_>>()?;
            write_manifest(
                &out,
                serde_json::json!({
                    "generator": "rcp-sim flow",
                    "version": env!("CARGO_PKG_VERSION"),
                    "generator_version": rcp_sim::GENERATOR_VERSION,
                    "kind": format!("{scene:?}"),
                    "count": count,
                    "first_seed": seed,
                    "meshes": meshes.as_ref().map(|p| p.display().to_string()),
                    "convention": "HPLFlowNet: pc1.npy, pc2.npy float32 N x 3, x right, y up, z forward; row i of pc2 = row i of pc1 moved",
                }),
            )?;
            let mean = points.iter().sum::<usize>() as f64 / points.len().max(1) as f64;
            eprintln!(
                "wrote {count} samples to {} in {:.1} s (mean {mean:.0} points)",
                out.display(),
                start.elapsed().as_secs_f64()
            );
        }
        Command::Pose {
            split,
            count,
            seed,
            out,
            meshes,
            points,
            crop,
        } => {
            let mut cfg = config(meshes.as_deref())?;
            cfg.pose.points = points as usize;
            cfg.pose.crop = match crop {
                CropKind::Plane => rcp_sim::pose::Crop::Plane,
                CropKind::View => rcp_sim::pose::Crop::View,
            };
            let split = match split {
                Split::Train => ShapeSplit::Train,
                Split::Val => ShapeSplit::Validation,
            };
            let start = Instant::now();
            (0..count).into_par_iter().try_for_each(|i| -> Result<()> {
                let d = generate_pose_detail(split, seed + i, &cfg);
                rcp_io::write_pose_pair(&out.join(format!("{i:06}")), &d.pair)?;
                Ok(())
            })?;
            write_manifest(
                &out,
                serde_json::json!({
                    "generator": "rcp-sim pose",
                    "version": env!("CARGO_PKG_VERSION"),
                    "generator_version": rcp_sim::GENERATOR_VERSION,
                    "split": format!("{split:?}"),
                    "count": count,
                    "first_seed": seed,
                    "points": points,
                    "crop": format!("{crop:?}").to_lowercase(),
                    "meshes": meshes.as_ref().map(|p| p.display().to_string()),
                    "convention": "src.npy, tgt.npy float32 N x 3; transform.npy float64 4x4 maps src onto tgt",
                }),
            )?;
            eprintln!(
                "wrote {count} pairs to {} in {:.1} s",
                out.display(),
                start.elapsed().as_secs_f64()
            );
        }
        Command::Preview {
            what,
            seed,
            out,
            meshes,
        } => preview(what, seed, &out, &config(meshes.as_deref())?)?,
        Command::Bench {
            what,
            count,
            seed,
            meshes,
        } => bench(what, count, seed, &config(meshes.as_deref())?),
    }
    Ok(())
}

type Cloud<'a> = (&'a [[f32; 3]], RGBColor);

/// Two panels: bird's-eye (x right, z up the page) and front view (x right, y up).
fn draw(
    out: &Path,
    title: &str,
    clouds: &[Cloud],
    extent: ([f32; 2], [f32; 2], [f32; 2]),
) -> Result<()> {
    let root = BitMapBackend::new(out, (1400, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 22))?;
    let panels = root.split_evenly((1, 2));
    let (xr, yr, zr) = extent;
    for (k, area) in panels.iter().enumerate() {
        let (name, vr) = if k == 0 {
            ("bird's-eye: x (right) vs z (forward)", zr)
        } else {
            ("front: x (right) vs y (up)", yr)
        };
        let mut chart = ChartBuilder::on(area)
            .caption(name, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d(xr[0]..xr[1], vr[0]..vr[1])?;
        chart.configure_mesh().light_line_style(WHITE).draw()?;
        for (cloud, colour) in clouds {
            let step = (cloud.len() / 12_000).max(1);
            chart.draw_series(cloud.iter().step_by(step).map(|p| {
                let v = if k == 0 { p[2] } else { p[1] };
                Circle::new((p[0], v), 1, colour.mix(0.6).filled())
            }))?;
        }
    }
    root.present()?;
    Ok(())
}

fn preview(what: What, seed: u64, out: &Path, cfg: &SimConfig) -> Result<()> {
    let green = RGBColor(20, 160, 60);
    let blue = RGBColor(30, 80, 220);
    let red = RGBColor(220, 40, 40);
    match what {
        What::Things | What::Lidar => {
            let kind = if matches!(what, What::Things) {
                SceneKind::Things
            } else {
                SceneKind::Lidar
            };
            let d = generate_flow_detail(kind, seed, cfg);
            let s = &d.sample;
            let title = format!(
                "{kind:?} seed {seed}: {} points (dropped: {} occluded, {} depth, {} ground)",
                s.pc1.len(),
                d.dropped_occluded,
                d.dropped_depth,
                d.dropped_ground
            );
            let (xr, yr) = match kind {
                SceneKind::Things => ([-18.0, 18.0], [-12.0, 12.0]),
                SceneKind::Lidar => ([-25.0, 25.0], [-2.0, 12.0]),
            };
            draw(
                out,
                &title,
                &[(&s.pc1, green), (&s.pc2, blue)],
                (xr, yr, [0.0, 36.0]),
            )?;
            if kind == SceneKind::Things {
                camera_view(&out.with_extension("view.png"), cfg, &s.pc1)?;
            }
        }
        What::PoseTrain | What::PoseVal => {
            let split = if matches!(what, What::PoseTrain) {
                ShapeSplit::Train
            } else {
                ShapeSplit::Validation
            };
            let d = generate_pose_detail(split, seed, cfg);
            let iso: nalgebra::Isometry3<f32> = nalgebra::convert(d.transform);
            let moved: Vec<[f32; 3]> = d
                .pair
                .src
                .iter()
                .map(|p| {
                    let q = iso * nalgebra::Point3::new(p[0], p[1], p[2]);
                    [q.x, q.y, q.z]
                })
                .collect();
            let title = format!("{split:?} pair seed {seed}: family {:?}", d.family);
            let r = [-1.8, 1.8];
            draw(
                out,
                &title,
                &[(&d.pair.src, green), (&d.pair.tgt, blue), (&moved, red)],
                (r, r, r),
            )?;
        }
    }
    eprintln!("wrote {}", out.display());
    Ok(())
}

/// The kept pc1 points painted back into the camera image (near = bright); black pixels had
/// no point or lost it to a mask.
fn camera_view(out: &Path, cfg: &SimConfig, pc1: &[[f32; 3]]) -> Result<()> {
    let t = &cfg.things;
    let cam = rcp_sim::render::Pinhole::with_hfov(t.width, t.height, t.hfov_deg);
    let scale = 4;
    let root = BitMapBackend::new(
        out,
        ((cam.width * scale) as u32, (cam.height * scale) as u32),
    )
    .into_drawing_area();
    root.fill(&BLACK)?;
    for p in pc1 {
        if let Some((i, j)) = cam.pixel_of(*p) {
            let v = (255.0 * (1.0 - p[2] / 35.0)).clamp(40.0, 255.0) as u8;
            let (x, y) = ((i * scale) as i32, (j * scale) as i32);
            root.draw(&Rectangle::new(
                [(x, y), (x + scale as i32, y + scale as i32)],
                RGBColor(v, v, 255 - v / 2).filled(),
            ))?;
        }
    }
    root.present()?;
    eprintln!("wrote {}", out.display());
    Ok(())
}

fn bench(what: What, count: u64, seed: u64, cfg: &SimConfig) {
    let mut ms = Vec::new();
    let mut points = 0usize;
    let mut fewest = usize::MAX;
    let mut flow_sum = 0f64;
    let mut flow_n = 0usize;
    let mut under_1m = 0usize;
    for i in 0..count {
        let t = Instant::now();
        match what {
            What::Things | What::Lidar => {
                let kind = if matches!(what, What::Things) {
                    SceneKind::Things
                } else {
                    SceneKind::Lidar
                };
                let d = generate_flow_detail(kind, seed + i, cfg);
                ms.push(t.elapsed().as_secs_f64() * 1e3);
                points += d.sample.pc1.len();
                fewest = fewest.min(d.sample.pc1.len());
                for f in d.sample.flow() {
                    let m = f64::from((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt());
                    flow_sum += m;
                    flow_n += 1;
                    under_1m += usize::from(m < 1.0);
                }
            }
            What::PoseTrain | What::PoseVal => {
                let split = if matches!(what, What::PoseTrain) {
                    ShapeSplit::Train
                } else {
                    ShapeSplit::Validation
                };
                let d = generate_pose_detail(split, seed + i, cfg);
                ms.push(t.elapsed().as_secs_f64() * 1e3);
                points += d.pair.src.len();
                fewest = fewest.min(d.pair.src.len());
            }
        }
    }
    let mut sorted = ms.clone();
    sorted.sort_by(f64::total_cmp);
    let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize];
    let mean = ms.iter().sum::<f64>() / ms.len().max(1) as f64;
    println!(
        "samples {count}  mean {mean:.1} ms  median {:.1} ms  p95 {:.1} ms  max {:.1} ms  mean points {:.0}  fewest {fewest}",
        q(0.5),
        q(0.95),
        sorted.last().copied().unwrap_or(0.0),
        points as f64 / count.max(1) as f64
    );
    if flow_n > 0 {
        println!(
            "mean |flow| {:.3} m  share below 1 m {:.3}",
            flow_sum / flow_n as f64,
            under_1m as f64 / flow_n as f64
        );
    }
}
