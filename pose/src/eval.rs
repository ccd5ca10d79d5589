//! Evaluation of the pose network against rigid ICP from identity, on pair folders or on
//! simulated validation pairs: MAE(R), MAE(t), Error(R), Error(t) (see [`crate::metrics`]).

use crate::estimator::{RcpPoseEstimator, SearchPath};
use crate::metrics::{PairErrors, Summary, pair_errors, summarise};
use crate::pictures::draw_pair;
use crate::train::transform_of;
use crate::weights::PoseError;
use rcp_geom::{IcpParams, RigidTransform, icp};
use rcp_io::PosePair;
use rcp_sim::{ShapeSplit, generate_pose_pair};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Where the pairs come from.
#[derive(Clone, Debug)]
pub enum PairSource {
    /// A folder of pair folders (`src.npy`, `tgt.npy`, `transform.npy`), sorted by name.
    Folders(PathBuf),
    /// `count` pairs of a simulated split, seeds `seed..seed+count`.
    Sim {
        split: ShapeSplit,
        count: usize,
        seed: u64,
    },
}

/// Named pairs with their ground truth.
pub fn load_pairs(source: &PairSource) -> Result<Vec<(String, PosePair)>, PoseError> {
    match source {
        PairSource::Folders(root) => {
            let dirs = rcp_io::list_sample_dirs(root)
                .map_err(|e| PoseError::Input(format!("{}: {e}", root.display())))?;
            if dirs.is_empty() {
                return Err(PoseError::Input(format!(
                    "{}: no pair folders (subfolders with src.npy) found",
                    root.display()
                )));
            }
            dirs.iter()
                .map(|d| {
                    let p =
                        rcp_io::read_pose_pair(d).map_err(|e| PoseError::Input(e.to_string()))?;
                    if p.transform.is_none() {
                        return Err(PoseError::Input(format!(
                            "{}: no transform.npy, cannot score this pair",
                            d.display()
                        )));
                    }
                    let name = d
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_else(|| d.display().to_string());
                    Ok((name, p))
                })
                .collect()
        }
        PairSource::Sim { split, count, seed } => Ok((0..*count as u64)
            .map(|i| {
                let s = seed + i;
                (format!("sim-{s:05}"), generate_pose_pair(*split, s))
            })
            .collect()),
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct PairResult {
    pub name: String,
    pub model: PairErrors,
    pub icp: PairErrors,
    pub model_ms: f64,
    pub icp_ms: f64,
    /// the model's pose refined by ICP (`--refine-icp`), and the time of model + ICP
    pub refined: Option<PairErrors>,
    pub refined_ms: Option<f64>,
    /// with `--refine-plane`: the part of the refinement that answered (`SearchPath`: the two
    /// starts agreed, the first search, the second search, the far slides, the feature
    /// search, or none of the later ones and the first search's answer still doubted)
    pub refined_path: Option<SearchPath>,
    /// with `--refine-plane`: the same refinement started from ICP's pose instead (what the
    /// network contributes), and the time of ICP + refinement
    pub icp_refined: Option<PairErrors>,
    pub icp_refined_ms: Option<f64>,
    /// predicted (model) and ICP poses as row-major 4x4
    pub model_pose: [[f64; 4]; 4],
    pub icp_pose: [[f64; 4]; 4],
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub weights: String,
    pub iterations: usize,
    /// the model ran with the true overlap as its Kabsch confidences (`--oracle-confidence`)
    pub oracle_confidence: bool,
    /// the weight-free options the model ran with (the weights' metadata or the overrides)
    pub point_to_plane: bool,
    pub distance_kernel: f32,
    /// the network's internal level: 1/this of the input points (`--internal-divisor`)
    pub internal_divisor: usize,
    pub second_start: bool,
    /// the network also iterated from matched FPFH features and kept the cheaper run
    /// (`--feature-start`)
    pub feature_start: bool,
    /// how many feature hypotheses started runs (`--feature-start-count`)
    pub feature_start_count: usize,
    pub model: Summary,
    pub icp: Summary,
    pub mean_model_ms: f64,
    pub mean_icp_ms: f64,
    /// ICP started from the model's pose (`--refine-icp`); time = model + ICP
    pub refined: Option<Summary>,
    pub mean_refined_ms: Option<f64>,
    /// what the refined row ran after the model
    pub refinement: Option<Refinement>,
    /// the plane refinement's search stride (`--search-stride`; 1 = the whole source)
    pub search_stride: usize,
    /// the most points per cloud the plane refinement's search works on
    /// (`--search-max-points`; 0 = every point)
    pub search_max_points: usize,
    /// whether the plane refinement accepted two agreeing starts without its search
    /// (`--early-accept`)
    pub early_accept: bool,
    /// whether the plane refinement slid doubted answers farther (`--far-slides`)
    pub far_slides: bool,
    /// whether the plane refinement matched features where every search stayed doubted
    /// (`--feature-search`)
    pub feature_search: bool,
    /// with `--refine-plane`: how many pairs the two agreeing starts answered
    pub agreed_pairs: Option<usize>,
    /// `--refine-plane`: the refinement started from ICP's pose
    pub icp_refined: Option<Summary>,
    pub mean_icp_refined_ms: Option<f64>,
    /// the model's errors after each iteration (index 0 = initial pose), same forward
    pub per_iteration: Vec<Summary>,
    pub pairs: Vec<PairResult>,
}

fn matrix_rows(t: &RigidTransform) -> [[f64; 4]; 4] {
    let m = t.matrix();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// Runs the model and ICP (identity start, default parameters) on every pair; draws a picture
/// per pair into `pictures` when given.
pub fn evaluate(
    est: &RcpPoseEstimator,
    weights_name: &str,
    pairs: &[(String, PosePair)],
    iterations: usize,
    pictures: Option<&Path>,
    progress: impl FnMut(usize),
) -> Result<EvalReport, PoseError> {
    evaluate_with(
        est,
        weights_name,
        pairs,
        iterations,
        pictures,
        EvalOptions::default(),
        progress,
    )
}

/// What the extra row of an evaluation runs after the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Refinement {
    /// point-to-point ICP (default parameters) from the model's pose (`--refine-icp`)
    Icp,
    /// trimmed point-to-plane ICP from the model's pose and from ICP's
    /// ([`crate::estimator::refine_with_plane_icp_searched_from`] with the estimator's
    /// search options: what rcpd serves; `--refine-plane`); adds a row of the same search from
    /// ICP's pose alone (one start, so never answered early)
    Plane,
}

/// What an evaluation adds to the model and ICP rows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EvalOptions {
    /// a refinement after the model, reported as its own row
    pub refine: Option<Refinement>,
    /// the model's Kabsch confidences replaced by the true overlap (a diagnostic ceiling; the
    /// report says so)
    pub oracle_confidence: bool,
}

/// The ICP start that rcpd's refinement gets: ICP from identity in the pair's frame
/// ([`crate::frame::InputFrame`]), which is `icp_pose` (the baseline row's, computed on the
/// pair as it is) where the frame leaves the pair alone.
fn served_icp_start(
    pair: &PosePair,
    icp_pose: RigidTransform,
) -> Result<RigidTransform, PoseError> {
    if crate::frame::InputFrame::for_source(&pair.src).is_identity() {
        return Ok(icp_pose);
    }
    crate::estimator::refine_with_icp(&pair.src, &pair.tgt, &RigidTransform::identity())
}

/// [`evaluate`] with [`EvalOptions`].
pub fn evaluate_with(
    est: &RcpPoseEstimator,
    weights_name: &str,
    pairs: &[(String, PosePair)],
    iterations: usize,
    pictures: Option<&Path>,
    opts: EvalOptions,
    mut progress: impl FnMut(usize),
) -> Result<EvalReport, PoseError> {
    let plane = opts.refine == Some(Refinement::Plane);
    if let Some(dir) = pictures {
        std::fs::create_dir_all(dir).map_err(|source| PoseError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    let mut results = Vec::with_capacity(pairs.len());
    let mut per_iteration: Vec<Vec<PairErrors>> = vec![Vec::new(); iterations + 1];
    for (i, (name, pair)) in pairs.iter().enumerate() {
        let truth = transform_of(pair)?;
        let t = Instant::now();
        let all = if opts.oracle_confidence {
            est.poses_with_true_overlap(&pair.src, &pair.tgt, iterations, &truth)
        } else {
            est.poses(&pair.src, &pair.tgt, iterations)
        }
        .map_err(|e| PoseError::Input(format!("pair {name}: {e}")))?;
        let model_ms = t.elapsed().as_secs_f64() * 1e3;
        let pred = *all.last().expect("at least the initial pose");
        for (k, p) in all.iter().enumerate() {
            per_iteration[k].push(pair_errors(p, &truth));
        }
        let t = Instant::now();
        let icp_pose = icp(&pair.src, &pair.tgt, &IcpParams::default())
            .map(|r| r.transform)
            .map_err(|e| PoseError::Input(format!("pair {name}: ICP: {e}")))?;
        let icp_ms = t.elapsed().as_secs_f64() * 1e3;
        let served_icp = if plane {
            served_icp_start(pair, icp_pose)
                .map_err(|e| PoseError::Input(format!("pair {name}: ICP in the frame: {e}")))?
        } else {
            icp_pose
        };
        let refined = match opts.refine {
            Some(how) => {
                let t = Instant::now();
                let (r, path) = match how {
                    Refinement::Plane => crate::estimator::refine_with_plane_icp_searched_from(
                        &pair.src,
                        &pair.tgt,
                        &[pred, served_icp],
                        est.rotation_range_deg(),
                        est.search_options(),
                    )
                    .map(|r| (r.pose, Some(r.path))),
                    Refinement::Icp => {
                        crate::estimator::refine_with_icp(&pair.src, &pair.tgt, &pred)
                            .map(|r| (r, None))
                    }
                }
                .map_err(|e| PoseError::Input(format!("pair {name}: {e}")))?;
                Some((
                    pair_errors(&r, &truth),
                    model_ms + t.elapsed().as_secs_f64() * 1e3,
                    path,
                ))
            }
            None => None,
        };
        let icp_refined = if plane {
            let t = Instant::now();
            // the whole search (no early answer), with the served search's stride and cap
            let search = crate::estimator::SearchOptions {
                stride: est.search_stride(),
                max_points: est.search_max_points(),
                ..crate::estimator::SearchOptions::FULL
            };
            let r = crate::estimator::refine_with_plane_icp_searched_from(
                &pair.src,
                &pair.tgt,
                &[served_icp],
                est.rotation_range_deg(),
                search,
            )
            .map_err(|e| PoseError::Input(format!("pair {name}: {e}")))?
            .pose;
            Some((
                pair_errors(&r, &truth),
                icp_ms + t.elapsed().as_secs_f64() * 1e3,
            ))
        } else {
            None
        };
        if let Some(dir) = pictures {
            draw_pair(&dir.join(format!("{name}.png")), pair, &pred)?;
        }
        results.push(PairResult {
            name: name.clone(),
            model: pair_errors(&pred, &truth),
            icp: pair_errors(&icp_pose, &truth),
            model_ms,
            icp_ms,
            refined: refined.map(|r| r.0),
            refined_ms: refined.map(|r| r.1),
            refined_path: refined.and_then(|r| r.2),
            icp_refined: icp_refined.map(|r| r.0),
            icp_refined_ms: icp_refined.map(|r| r.1),
            model_pose: matrix_rows(&pred),
            icp_pose: matrix_rows(&icp_pose),
        });
        progress(i + 1);
    }
    let n = results.len().max(1) as f64;
    Ok(EvalReport {
        weights: weights_name.to_string(),
        iterations,
        oracle_confidence: opts.oracle_confidence,
        point_to_plane: est.net().config().point_to_plane,
        distance_kernel: est.net().config().distance_kernel,
        internal_divisor: est.net().config().internal_divisor,
        second_start: est.net().config().second_start,
        // the true-overlap diagnostic runs from the network's own start only
        feature_start: est.feature_start() && !opts.oracle_confidence,
        feature_start_count: est.feature_start_count(),
        model: summarise(&results.iter().map(|r| r.model).collect::<Vec<_>>()),
        icp: summarise(&results.iter().map(|r| r.icp).collect::<Vec<_>>()),
        mean_model_ms: results.iter().map(|r| r.model_ms).sum::<f64>() / n,
        mean_icp_ms: results.iter().map(|r| r.icp_ms).sum::<f64>() / n,
        refined: opts
            .refine
            .is_some()
            .then(|| summarise(&results.iter().filter_map(|r| r.refined).collect::<Vec<_>>())),
        mean_refined_ms: opts
            .refine
            .is_some()
            .then(|| results.iter().filter_map(|r| r.refined_ms).sum::<f64>() / n),
        refinement: opts.refine,
        search_stride: est.search_stride(),
        search_max_points: est.search_max_points(),
        early_accept: est.search_options().early_accept,
        far_slides: est.search_options().far_slides,
        feature_search: est.search_options().feature_search,
        agreed_pairs: plane.then(|| {
            results
                .iter()
                .filter(|r| r.refined_path == Some(SearchPath::Agreed))
                .count()
        }),
        icp_refined: plane.then(|| {
            summarise(
                &results
                    .iter()
                    .filter_map(|r| r.icp_refined)
                    .collect::<Vec<_>>(),
            )
        }),
        mean_icp_refined_ms: plane
            .then(|| results.iter().filter_map(|r| r.icp_refined_ms).sum::<f64>() / n),
        per_iteration: per_iteration.iter().map(|e| summarise(e)).collect(),
        pairs: results,
    })
}

/// The report as a Markdown table (means over pairs; medians of the isotropic errors).
pub fn format_table(r: &EvalReport) -> String {
    let row = |name: &str, s: &Summary, ms: f64| {
        format!(
            "| {name} | {:.3} | {:.4} | {:.3} | {:.4} | {:.3} | {:.4} | {:.0} |\n",
            s.mae_r_deg,
            s.mae_t,
            s.error_r_deg,
            s.error_t,
            s.median_error_r_deg,
            s.median_error_t,
            ms
        )
    };
    let mut out = format!(
        "{} pairs, model {} with {} iterations on 1/{} of the points{}; auxiliary pose {}, distance kernel {}, {}{}\n\n",
        r.model.pairs,
        r.weights,
        r.iterations,
        r.internal_divisor,
        if r.oracle_confidence {
            " (diagnostic: Kabsch confidences = the true overlap)"
        } else {
            ""
        },
        if r.point_to_plane {
            "point-to-plane"
        } else {
            "point-to-point"
        },
        match r.distance_kernel {
            c if c > 0.0 => format!("{c} x the median distance"),
            _ => "off".into(),
        },
        if r.second_start {
            "two starts (the network's and ICP's)"
        } else {
            "the network's start"
        },
        match (r.feature_start, r.feature_start_count) {
            (false, _) => String::new(),
            (true, 1) => ", and the start matched FPFH features give (the cheaper run kept)".into(),
            (true, n) => format!(
                ", and the {n} starts matched FPFH features give most (the cheapest run kept)"
            ),
        }
    );
    out += "| method | MAE(R) deg | MAE(t) | Error(R) deg | Error(t) | median Error(R) | median Error(t) | ms/pair |\n";
    out += "|---|---|---|---|---|---|---|---|\n";
    out += &row("RCP pose", &r.model, r.mean_model_ms);
    out += &row("ICP (identity start)", &r.icp, r.mean_icp_ms);
    if let (Some(s), Some(ms)) = (&r.refined, r.mean_refined_ms) {
        let name = match r.refinement {
            Some(Refinement::Plane) => {
                let mut how = Vec::new();
                if r.search_stride > 1 {
                    how.push(format!("--pose-search-stride {}", r.search_stride));
                }
                if r.search_max_points != crate::estimator::SEARCH_MAX_POINTS {
                    how.push(format!("--pose-search-max-points {}", r.search_max_points));
                }
                if !r.early_accept {
                    how.push("--pose-early-accept false".to_string());
                }
                if !r.far_slides {
                    how.push("--pose-far-slides false".to_string());
                }
                if !r.feature_search {
                    how.push("--pose-feature-search false".to_string());
                }
                let agreed = match (r.early_accept, r.agreed_pairs) {
                    (true, Some(n)) => format!(
                        "; {n} of {} pairs answered by the two starts' agreement",
                        r.model.pairs
                    ),
                    _ => String::new(),
                };
                format!(
                    "RCP pose + trimmed point-to-plane ICP from it and from ICP's pose (served{}{agreed})",
                    if how.is_empty() {
                        String::new()
                    } else {
                        format!(" with {}", how.join(" "))
                    },
                )
            }
            _ => "RCP pose + ICP (ICP from the model's pose)".to_string(),
        };
        out += &row(&name, s, ms);
    }
    if let (Some(s), Some(ms)) = (&r.icp_refined, r.mean_icp_refined_ms) {
        out += &row(
            "ICP + the same refinement from ICP's pose (no network)",
            s,
            ms,
        );
    }
    out += "\nRCP pose after each iteration (0 = initial pose):\n\n";
    out += "| iteration | Error(R) deg | Error(t) | median Error(R) | median Error(t) |\n|---|---|---|---|---|\n";
    for (k, s) in r.per_iteration.iter().enumerate() {
        out += &format!(
            "| {k} | {:.3} | {:.4} | {:.3} | {:.4} |\n",
            s.error_r_deg, s.error_t, s.median_error_r_deg, s.median_error_t
        );
    }
    out
}

/// Which simulated split `--sim` draws from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SimSplit {
    Train,
    Val,
}

/// The command line of pose evaluation, shared by `rcp-eval-pose` and `rcp-eval pose` so the
/// two stay identical.
#[derive(clap::Args, Debug, Clone)]
pub struct EvalPoseArgs {
    /// Folder of pair folders (src.npy, tgt.npy, transform.npy)
    pub pairs: Option<PathBuf>,
    /// Simulated pairs instead of a folder
    #[arg(long, value_enum)]
    pub sim: Option<SimSplit>,
    #[arg(long, default_value_t = 50)]
    pub count: usize,
    /// First seed of the simulated pairs
    #[arg(long, default_value_t = 1_000_000)]
    pub seed: u64,
    #[arg(long, default_value = "weights/rcp-pose.safetensors")]
    pub weights: PathBuf,
    /// Iterations after the initial pose (paper: 7)
    #[arg(long, visible_alias = "iters", default_value_t = 7)]
    pub iterations: usize,
    /// Write the full report (per pair too) as JSON here
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Draw one PNG per pair into this folder
    #[arg(long)]
    pub pictures: Option<PathBuf>,
    /// Also save the simulated pairs as pair folders here (reusable by other tools)
    #[arg(long)]
    pub save_pairs: Option<PathBuf>,
    /// Also run ICP started from the model's pose and report it as an extra row
    #[arg(long, conflicts_with = "refine_plane")]
    pub refine_icp: bool,
    /// Also run trimmed point-to-plane ICP started from the model's pose (what
    /// `rcpd --pose-refine plane` serves) and report it as an extra row
    #[arg(long)]
    pub refine_plane: bool,
    /// Per-axis rotation range (degrees) within which `--refine-plane` prefers its answer, as
    /// `rcpd --pose-rotation-range` (default: the trained 45 + 10; 180 = no preference)
    #[arg(long)]
    pub rotation_range: Option<f64>,
    /// `--refine-plane` fits every N-th source point in its search first, as
    /// `rcpd --pose-search-stride` (default 1: the whole source; at most 4)
    #[arg(long, value_name = "N")]
    pub search_stride: Option<usize>,
    /// `--refine-plane` searches random subsets of at most N points of larger clouds and
    /// fits the answer on every point, as `rcpd --pose-search-max-points` (default 2048; 0 =
    /// search every point)
    #[arg(long, value_name = "N")]
    pub search_max_points: Option<usize>,
    /// `--refine-plane` answers without its search when the network's start and ICP's agree,
    /// as `rcpd --pose-early-accept` (default true)
    #[arg(long, value_name = "BOOL")]
    pub early_accept: Option<bool>,
    /// `--refine-plane` slides the first search's answer up to 1.0 when both searches' answers
    /// break the crops' cut, as `rcpd --pose-far-slides` (default true)
    #[arg(long, value_name = "BOOL")]
    pub far_slides: Option<bool>,
    /// `--refine-plane` matches FPFH features when every search's answer breaks the crops'
    /// cut, as `rcpd --pose-feature-search` (default true)
    #[arg(long, value_name = "BOOL")]
    pub feature_search: Option<bool>,
    /// Diagnostic: replace the model's Kabsch confidences by the true overlap of each source
    /// point (needs the pairs' transforms); measures what better confidences would give
    #[arg(long)]
    pub oracle_confidence: bool,
    /// Robust distance kernel on the Kabsch confidences (scale on the median distance to the
    /// target; 0 = off), instead of what the weights' metadata says
    #[arg(long)]
    pub distance_kernel: Option<f32>,
    /// Auxiliary poses fitted point-to-plane (`true`) or point-to-point (`false`), instead of
    /// what the weights' metadata says
    #[arg(long)]
    pub point_to_plane: Option<bool>,
    /// The network works on 1/N of the input points (2 or 4) instead of what the weights'
    /// metadata says, as `rcpd --pose-internal-divisor`
    #[arg(long, value_name = "N")]
    pub internal_divisor: Option<usize>,
    /// The network also iterates from the pose matched FPFH features give and keeps the
    /// better-aligned run, as `rcpd --pose-feature-start` (default false). Not with
    /// `--oracle-confidence`, which runs from the network's start
    #[arg(long, value_name = "BOOL")]
    pub feature_start: Option<bool>,
    /// With `--feature-start true`: how many feature hypotheses (most inliers first) each
    /// start a run, as `rcpd --pose-feature-start-count` (default 1)
    #[arg(long, value_name = "N")]
    pub feature_start_count: Option<usize>,
    /// Iterate also from ICP's start and keep the better-aligned pose (`true`), or not
    /// (`false`), instead of what the weights' metadata says
    #[arg(long)]
    pub second_start: Option<bool>,
    /// Batch norms use each cloud's own statistics instead of the running estimates (weights
    /// whose metadata says `inference_input_stats = true` do so without this flag)
    #[arg(long)]
    pub bn_batch_stats: bool,
    /// Batch norms use the running estimates even where the weights' metadata asks for each
    /// cloud's own statistics
    #[arg(long, conflicts_with = "bn_batch_stats")]
    pub bn_running_stats: bool,
}

/// Runs a whole evaluation from the command line: loads the weights and the pairs, prints the
/// Markdown table and writes the JSON report and pictures when asked.
pub fn run_cli(args: &EvalPoseArgs) -> anyhow::Result<EvalReport> {
    use anyhow::{Context, bail};
    let source = match (&args.pairs, args.sim) {
        (Some(dir), None) => PairSource::Folders(dir.clone()),
        (None, Some(s)) => PairSource::Sim {
            split: match s {
                SimSplit::Train => ShapeSplit::Train,
                SimSplit::Val => ShapeSplit::Validation,
            },
            count: args.count,
            seed: args.seed,
        },
        _ => bail!("give either a pairs folder or --sim train|val (not both)"),
    };
    if args.iterations > rcp_model::MAX_ITERATIONS {
        bail!(
            "--iterations {} exceeds {}",
            args.iterations,
            rcp_model::MAX_ITERATIONS
        );
    }
    if args.feature_start_count.is_some_and(|n| n != 1) && args.feature_start != Some(true) {
        bail!("--feature-start-count needs --feature-start true: without it no feature start runs");
    }
    if args.feature_start == Some(true) && args.oracle_confidence {
        bail!(
            "--feature-start true and --oracle-confidence: the diagnostic runs from the \
             network's own start only"
        );
    }
    let mut est = RcpPoseEstimator::from_safetensors(&args.weights)
        .with_context(|| format!("loading {}", args.weights.display()))?;
    if args.bn_batch_stats || args.bn_running_stats {
        est.set_norm_from_input(args.bn_batch_stats);
    }
    if let Some(c) = args.distance_kernel {
        est.set_distance_kernel(c)?;
    }
    if let Some(r) = args.rotation_range {
        est.set_rotation_range_deg(r)?;
    }
    if let Some(n) = args.search_stride {
        est.set_search_stride(n)?;
    }
    if let Some(n) = args.search_max_points {
        est.set_search_max_points(n)?;
    }
    if let Some(on) = args.early_accept {
        est.set_early_accept(on);
    }
    if let Some(on) = args.far_slides {
        est.set_far_slides(on);
    }
    if let Some(on) = args.feature_search {
        est.set_feature_search(on);
    }
    if let Some(on) = args.point_to_plane {
        est.set_point_to_plane(on);
    }
    if let Some(d) = args.internal_divisor {
        est.set_internal_divisor(d)?;
    }
    if let Some(on) = args.second_start {
        est.set_second_start(on);
    }
    if let Some(on) = args.feature_start {
        est.set_feature_start(on);
    }
    if let Some(n) = args.feature_start_count {
        est.set_feature_start_count(n)?;
    }
    eprintln!(
        "batch norms: {}",
        if est.mode() == rcp_model::Mode::EvalInputStats {
            "each cloud's own statistics"
        } else {
            "running estimates"
        }
    );
    let pairs = load_pairs(&source)?;
    if let Some(dir) = &args.save_pairs {
        for (name, p) in &pairs {
            rcp_io::write_pose_pair(&dir.join(name), p)
                .with_context(|| format!("saving pair {name}"))?;
        }
    }
    let bar = indicatif::ProgressBar::new(pairs.len() as u64);
    let report = evaluate_with(
        &est,
        &args.weights.display().to_string(),
        &pairs,
        args.iterations,
        args.pictures.as_deref(),
        EvalOptions {
            refine: if args.refine_plane {
                Some(Refinement::Plane)
            } else if args.refine_icp {
                Some(Refinement::Icp)
            } else {
                None
            },
            oracle_confidence: args.oracle_confidence,
        },
        |i| bar.set_position(i as u64),
    )?;
    bar.finish_and_clear();
    print!("{}", format_table(&report));
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::PoseConfig;

    /// `--search-max-points N` reaches the arguments (`rcpd --pose-search-max-points`'s twin);
    /// without it the estimator's default cap stands.
    #[test]
    fn the_search_cap_is_an_evaluation_flag() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            eval: EvalPoseArgs,
        }
        let parse = |extra: &[&str]| {
            let mut argv = vec!["rcp-eval-pose", "--sim", "val"];
            argv.extend(extra);
            <Cli as clap::Parser>::try_parse_from(argv).unwrap().eval
        };
        assert_eq!(parse(&[]).search_max_points, None);
        assert_eq!(
            parse(&["--search-max-points", "0"]).search_max_points,
            Some(0)
        );
        assert!(
            <Cli as clap::Parser>::try_parse_from(["x", "--search-max-points", "all"]).is_err()
        );
    }

    /// `--feature-start true` with `--oracle-confidence` is refused before anything loads
    /// (the weights named do not exist); either alone gets past that check.
    #[test]
    fn the_feature_start_and_the_true_overlap_diagnostic_are_refused_together() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            eval: EvalPoseArgs,
        }
        let run = |extra: &[&str]| -> String {
            let mut argv = vec!["rcp-eval-pose", "--sim", "val", "--count", "1"];
            argv.extend(["--weights", "/nonexistent/rcp-pose.safetensors"]);
            argv.extend(extra);
            let cli = <Cli as clap::Parser>::try_parse_from(argv).unwrap();
            format!("{:#}", run_cli(&cli.eval).unwrap_err())
        };
        let count = run(&["--feature-start-count", "3"]);
        assert!(
            count.contains("--feature-start-count needs --feature-start true"),
            "{count}"
        );
        let both = run(&["--feature-start", "true", "--oracle-confidence"]);
        assert!(
            both.contains("--feature-start true and --oracle-confidence"),
            "{both}"
        );
        for alone in [
            &["--feature-start", "true"][..],
            &["--oracle-confidence"][..],
        ] {
            let e = run(alone);
            assert!(
                e.contains("/nonexistent/rcp-pose.safetensors"),
                "{alone:?}: {e}"
            );
        }
    }

    #[test]
    fn evaluates_folders_and_sim_pairs_with_pictures() {
        let dir = tempfile::tempdir().unwrap();
        let pairs = load_pairs(&PairSource::Sim {
            split: ShapeSplit::Validation,
            count: 2,
            seed: 7,
        })
        .unwrap();
        for (name, p) in &pairs {
            rcp_io::write_pose_pair(&dir.path().join(name), p).unwrap();
        }
        let back = load_pairs(&PairSource::Folders(dir.path().to_path_buf())).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[0].1.src, pairs[0].1.src);
        let est = RcpPoseEstimator::with_seed(1, &PoseConfig::default()).unwrap();
        let pics = dir.path().join("pics");
        let r = evaluate(&est, "seeded", &back, 1, Some(&pics), |_| {}).unwrap();
        assert_eq!(r.pairs.len(), 2);
        assert!(r.icp.error_r_deg.is_finite() && r.model.error_r_deg.is_finite());
        assert!(pics.join("sim-00007.png").exists());
        let table = format_table(&r);
        assert!(table.contains("ICP (identity start)"));
        assert_eq!(r.per_iteration.len(), 2);
        // the last iteration's summary is the model's
        assert_eq!(r.per_iteration[1], r.model);
        assert!(r.refined.is_none() && !table.contains("RCP pose + ICP"));
        // --refine-icp: an extra row, each pair's entry is ICP run from the model's pose
        let rr = evaluate_with(
            &est,
            "seeded",
            &back,
            1,
            None,
            EvalOptions {
                refine: Some(Refinement::Icp),
                oracle_confidence: false,
            },
            |_| {},
        )
        .unwrap();
        assert!(format_table(&rr).contains("RCP pose + ICP"));
        assert_eq!(rr.refinement, Some(Refinement::Icp));
        for (p, (_, pair)) in rr.pairs.iter().zip(&back) {
            let start = rcp_geom::RigidTransform::from_matrix(
                &rcp_geom::nalgebra::Matrix4::from_fn(|i, j| p.model_pose[i][j]),
            )
            .unwrap();
            let want = crate::estimator::refine_with_icp(&pair.src, &pair.tgt, &start).unwrap();
            let truth = transform_of(pair).unwrap();
            assert_eq!(p.refined, Some(pair_errors(&want, &truth)));
        }
        assert_eq!(rr.refined.unwrap().pairs, 2);
        // --refine-plane: the extra row is the trimmed point-to-plane refinement
        let rp = evaluate_with(
            &est,
            "seeded",
            &back,
            1,
            None,
            EvalOptions {
                refine: Some(Refinement::Plane),
                ..EvalOptions::default()
            },
            |_| {},
        )
        .unwrap();
        assert_eq!(rp.refinement, Some(Refinement::Plane));
        assert!(format_table(&rp).contains("trimmed point-to-plane"));
        assert!(format_table(&rp).contains("no network"));
        assert_eq!(rp.icp_refined.unwrap().pairs, 2);
        // the report's poses went through a 4x4 matrix: equal to round-off
        let close = |a: Option<PairErrors>, b: PairErrors| {
            let a = a.expect("an entry");
            (a.error_r_deg - b.error_r_deg).abs() < 1e-9
                && (a.error_t - b.error_t).abs() < 1e-9
                && (a.mae_r_deg - b.mae_r_deg).abs() < 1e-9
                && (a.mae_t - b.mae_t).abs() < 1e-9
        };
        let pose_of = |m: &[[f64; 4]; 4]| {
            rcp_geom::RigidTransform::from_matrix(&rcp_geom::nalgebra::Matrix4::from_fn(|i, j| {
                m[i][j]
            }))
            .unwrap()
        };
        for (p, (_, pair)) in rp.pairs.iter().zip(&back) {
            let (model, icp) = (pose_of(&p.model_pose), pose_of(&p.icp_pose));
            let truth = transform_of(pair).unwrap();
            let range = est.rotation_range_deg();
            let both = crate::estimator::refine_with_plane_icp_searched_from(
                &pair.src,
                &pair.tgt,
                &[model, icp],
                range,
                est.search_options(),
            )
            .unwrap();
            assert_eq!(p.refined_path, Some(both.path));
            let both = both.pose;
            assert!(
                close(p.refined, pair_errors(&both, &truth)),
                "{:?}",
                p.refined
            );
            let from_icp =
                crate::estimator::refine_with_plane_icp(&pair.src, &pair.tgt, &icp, range).unwrap();
            assert!(close(p.icp_refined, pair_errors(&from_icp, &truth)));
            // the served path runs the same refinement from the same two starts
            let served = est
                .pose_refined_by_plane_icp(&pair.src, &pair.tgt, 1)
                .unwrap();
            assert!(close(
                Some(pair_errors(&served, &truth)),
                pair_errors(&both, &truth)
            ));
        }
        // --oracle-confidence: said in the report and the title; the poses are those of the
        // estimator's true-overlap path
        let ro = evaluate_with(
            &est,
            "seeded",
            &back,
            1,
            None,
            EvalOptions {
                refine: None,
                oracle_confidence: true,
            },
            |_| {},
        )
        .unwrap();
        assert!(ro.oracle_confidence && !r.oracle_confidence);
        assert!(format_table(&ro).contains("the true overlap"));
        // the options the model ran with are in the report and the title
        assert!(!r.point_to_plane && r.distance_kernel == 0.0 && !r.second_start);
        assert!(format_table(&r).contains("auxiliary pose point-to-point, distance kernel off"));
        assert_eq!(r.internal_divisor, est.net().config().internal_divisor);
        assert!(format_table(&r).contains(&format!(
            "iterations on 1/{} of the points",
            r.internal_divisor
        )));
        for (p, (_, pair)) in ro.pairs.iter().zip(&back) {
            let truth = transform_of(pair).unwrap();
            let want = est
                .poses_with_true_overlap(&pair.src, &pair.tgt, 1, &truth)
                .unwrap();
            assert_eq!(p.model_pose, matrix_rows(want.last().unwrap()));
        }
        // an empty folder is a clear error
        let empty = tempfile::tempdir().unwrap();
        assert!(load_pairs(&PairSource::Folders(empty.path().to_path_buf())).is_err());
    }
}
