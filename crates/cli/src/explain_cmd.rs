//! `dualcot explain`: what a checkpoint's CoT streams carry for one frame (decoded linguistic
//! CoT, probe depth next to the teacher depth, as a PNG panel + markdown page), or over many
//! held-out frames (`--eval-dataset`: CoT token accuracy / exact match, probe depth error).
//! The work is in inspect::explain, inspect::probe and inspect::panel.

use anyhow::{bail, Context, Result};
use data::dataset::LeRobotDataset;
use inspect::explain::{Explainer, Explanation};
use inspect::frames::{evenly_spaced, load_depth, read_frames, Frame};
use inspect::panel::{write_page, PageInfo};
use inspect::probe::{DepthProbe, ProbeScores};
use models::pipeline::parse_device;
use models::processor::load_image;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct ExplainArgs {
    /// Checkpoint directory (or a training output directory: its newest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The first camera's frame (PNG/JPEG), e.g. the agent view.
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// The second camera's frame, for checkpoints that read two (e.g. the wrist view).
    #[arg(long)]
    pub wrist: Option<PathBuf>,
    #[arg(long)]
    pub instruction: Option<String>,
    /// Teacher depth of --image: a 16-bit grey PNG in millimetres, or RGB with millimetres
    /// packed in R (high byte) / G (low byte) as `sim record` stores it.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Take the frame from a dataset instead (with its teacher depth and expert CoT).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub episode: i64,
    #[arg(long, default_value_t = 0)]
    pub frame: i64,
    /// Score over held-out frames of this dataset instead of explaining one frame.
    #[arg(long)]
    pub eval_dataset: Option<PathBuf>,
    /// Held-out frames (evenly spaced) for --eval-dataset.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Panels written for the first K frames of --eval-dataset.
    #[arg(long, default_value_t = 3)]
    pub panels: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// Depth probe directory [default: <checkpoint>/depth_probe].
    #[arg(long)]
    pub probe: Option<PathBuf>,
    /// Explain without a depth probe (decoded CoT only).
    #[arg(long)]
    pub no_probe: bool,
    /// The aux LM [default: <checkpoint>/aux_lm, then the training run's aux_lm/].
    #[arg(long)]
    pub aux_lm: Option<PathBuf>,
    /// Greedy decoding length cap [default: the training window, data.max_cot_tokens].
    #[arg(long)]
    pub max_tokens: Option<usize>,
    /// Dataset camera with the teacher depth [default: the probe's, else the checkpoint's].
    #[arg(long)]
    pub depth_camera: Option<String>,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Print the result as one JSON object last.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &ExplainArgs) -> Result<()> {
    let modes = [
        args.image.is_some(),
        args.dataset.is_some(),
        args.eval_dataset.is_some(),
    ];
    if modes.iter().filter(|&&m| m).count() != 1 {
        bail!("give exactly one of --image (with --instruction), --dataset, --eval-dataset");
    }
    let device = parse_device(&args.device)?;
    let mut ex = Explainer::load(&args.checkpoint, device)?;
    let probe = load_probe(&ex, args)?;
    if ex.has_linguistic_cot() {
        ex.load_aux_lm(args.aux_lm.as_deref(), args.max_tokens)?;
    } else {
        eprintln!("note: this checkpoint has no linguistic CoT; only the depth probe is shown");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    match &args.eval_dataset {
        Some(path) => evaluate(&ex, probe.as_ref(), path, args),
        None => explain_one(&ex, probe.as_ref(), args),
    }
}

fn load_probe(ex: &Explainer, args: &ExplainArgs) -> Result<Option<DepthProbe>> {
    if args.no_probe {
        return Ok(None);
    }
    if !ex.has_visual_cot() {
        eprintln!("note: this checkpoint has no visual CoT; no depth probe is shown");
        return Ok(None);
    }
    let dir = args
        .probe
        .clone()
        .unwrap_or_else(|| ex.checkpoint.join("depth_probe"));
    if !dir.join(inspect::probe::PROBE_CONFIG).is_file() {
        bail!(
            "no depth probe at {} ({} missing): train one with `dualcot probe train --checkpoint \
             {} --dataset DIR --out {}`, pass --probe DIR, or use --no-probe",
            dir.display(),
            inspect::probe::PROBE_CONFIG,
            ex.checkpoint.display(),
            dir.display()
        );
    }
    Ok(Some(
        DepthProbe::load(&dir, ex.loaded.policy.device())
            .with_context(|| format!("loading the depth probe from {}", dir.display()))?,
    ))
}

fn depth_camera(ex: &Explainer, probe: Option<&DepthProbe>, args: &ExplainArgs) -> Option<String> {
    args.depth_camera
        .clone()
        .or_else(|| probe.map(|p| p.config.depth_camera.clone()))
        .or_else(|| ex.schema.depth_camera.clone())
}

/// The frame from --image/--wrist/--instruction/--depth, or from --dataset.
fn frame_from_args(
    ex: &Explainer,
    probe: Option<&DepthProbe>,
    args: &ExplainArgs,
) -> Result<(Frame, String)> {
    if let Some(path) = &args.dataset {
        let ds = open(path)?;
        let index = ds.find(args.episode, args.frame).with_context(|| {
            format!(
                "episode {} frame {} in {}",
                args.episode,
                args.frame,
                path.display()
            )
        })?;
        let camera = depth_camera(ex, probe, args).filter(|c| ds.info.features.contains_key(c));
        let mut frames = read_frames(&ds, &ex.schema, camera.as_deref(), &[index])?;
        let source = format!(
            "episode {}, frame {} of `{}`",
            args.episode,
            args.frame,
            path.display()
        );
        return Ok((frames.remove(0), source));
    }
    let instruction = args
        .instruction
        .clone()
        .filter(|i| !i.trim().is_empty())
        .context("--image needs --instruction \"...\" (the task the policy is given)")?;
    let mut paths: Vec<&Path> = args.image.iter().map(PathBuf::as_path).collect();
    paths.extend(args.wrist.as_deref());
    let cams = &ex.schema.cameras;
    if paths.len() != cams.len() {
        bail!(
            "the checkpoint reads {} camera(s) ({}): give {}",
            cams.len(),
            cams.join(", "),
            if cams.len() == 2 {
                "--image and --wrist"
            } else {
                "--image only"
            }
        );
    }
    let images = paths
        .iter()
        .map(|p| load_image(p).with_context(|| format!("reading image {}", p.display())))
        .collect::<Result<Vec<_>>>()?;
    if images
        .iter()
        .any(|i| i.dimensions() != images[0].dimensions())
    {
        bail!(
            "--image is {}x{} but --wrist is {}x{}: give both cameras at the size they were recorded",
            images[0].width(),
            images[0].height(),
            images[1].width(),
            images[1].height()
        );
    }
    let depth = match &args.depth {
        Some(p) => {
            let d = load_depth(p)?;
            let (w, h) = images[0].dimensions();
            if d.size() != [i64::from(h), i64::from(w)] {
                bail!(
                    "--depth {} is {}x{}, --image is {w}x{h}",
                    p.display(),
                    d.size()[1],
                    d.size()[0]
                );
            }
            Some(d)
        }
        None => None,
    };
    let source = paths
        .iter()
        .map(|p| format!("`{}`", p.display()))
        .collect::<Vec<_>>()
        .join(" + ");
    Ok((
        Frame {
            index: 0,
            episode_index: -1,
            frame_index: -1,
            images,
            instruction,
            depth,
            cot: None,
        },
        source,
    ))
}

fn open(path: &Path) -> Result<LeRobotDataset> {
    LeRobotDataset::open(path).with_context(|| format!("opening dataset {}", path.display()))
}

fn explanation_json(frame: &Frame, e: &Explanation, files: &[PathBuf]) -> serde_json::Value {
    serde_json::json!({
        "instruction": frame.instruction,
        "episode_index": frame.episode_index,
        "frame_index": frame.frame_index,
        "decoded_cot": e.decoded.as_ref().map(|d| &d.text),
        "decoded_ids": e.decoded.as_ref().map(|d| &d.ids),
        "expert_cot": frame.cot,
        "cot_tokens": e.cot_score.map(|c| serde_json::json!({
            "window_correct": c.window.correct, "window_tokens": c.window.tokens,
            "window_exact": c.window.exact, "full_correct": c.full.correct,
            "full_tokens": c.full.tokens, "full_exact": c.full.exact,
            "parts_exact": {"state": c.parts[0], "location": c.parts[1], "action": c.parts[2]},
            "teacher_forced_correct": c.forced.correct, "teacher_forced_ce": c.forced_ce,
            "after_first_correct": c.after_first.correct,
            "location_values": c.location.map(|n| n.values),
            "location_abs_error_sum": c.location.map(|n| n.abs_sum),
        })),
        "depth": e.depth_scores,
        "files": files,
    })
}

fn page_info<'a>(
    ex: &'a Explainer,
    title: String,
    source: String,
    probe: Option<&DepthProbe>,
) -> PageInfo<'a> {
    PageInfo {
        title,
        checkpoint: &ex.checkpoint,
        source,
        camera_names: &ex.schema.cameras,
        max_depth: probe.map_or(10.0, |p| p.config.max_depth),
    }
}

fn explain_one(ex: &Explainer, probe: Option<&DepthProbe>, args: &ExplainArgs) -> Result<()> {
    let (frame, source) = frame_from_args(ex, probe, args)?;
    let e = ex.explain(probe, std::slice::from_ref(&frame))?.remove(0);
    let info = page_info(ex, "DUALCOT EXPLAIN".into(), source, probe);
    let (png, md) = write_page(&args.out, "explain", &info, &frame, &e)?;
    let json = explanation_json(&frame, &e, &[png.clone(), md.clone()]);
    let json_path = args.out.join("explain.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    if let Some(d) = &e.decoded {
        println!("decoded CoT: {}", d.text);
    }
    if let Some(c) = &e.cot_score {
        println!(
            "expert CoT:  {}\ntoken accuracy {}/{} (training window), exact {}; teacher-forced {}/{}",
            frame.cot.as_deref().unwrap_or(""),
            c.window.correct,
            c.window.tokens,
            c.window.exact,
            c.forced.correct,
            c.forced.tokens
        );
    }
    if let Some(s) = &e.depth_scores {
        println!(
            "depth RMSE: probe {:.4} m, per-cell training mean {:.4} m, global training mean {:.4} m",
            s.probe.rmse, s.cell_mean_baseline.rmse, s.global_mean_baseline.rmse
        );
    }
    println!(
        "wrote {}, {}, {}",
        png.display(),
        md.display(),
        json_path.display()
    );
    if args.json {
        println!("{json}");
    }
    Ok(())
}

fn evaluate(
    ex: &Explainer,
    probe: Option<&DepthProbe>,
    path: &Path,
    args: &ExplainArgs,
) -> Result<()> {
    if args.frames == 0 {
        bail!("--frames must be at least 1");
    }
    let ds = open(path)?;
    let camera = depth_camera(ex, probe, args).filter(|c| ds.info.features.contains_key(c));
    let frames = read_frames(
        &ds,
        &ex.schema,
        camera.as_deref(),
        &evenly_spaced(ds.len(), args.frames),
    )?;
    let mut per_frame = Vec::new();
    let cot = if ex.cot_decoder().is_some() {
        Some(ex.evaluate_cot(&frames, |f, d, c| {
            per_frame.push(serde_json::json!({
                "episode_index": f.episode_index, "frame_index": f.frame_index,
                "decoded_cot": d.text, "window_correct": c.window.correct,
                "window_tokens": c.window.tokens, "first_token": c.first_token(),
                "teacher_forced_correct": c.forced.correct, "teacher_forced_ce": c.forced_ce,
                "after_first_correct": c.after_first.correct,
                "location_values": c.location.map(|n| n.values),
                "location_abs_error_sum": c.location.map(|n| n.abs_sum),
            }));
        })?)
    } else {
        None
    };
    let depth: Option<ProbeScores> = match (probe, &camera) {
        (Some(p), Some(_)) => {
            for f in &frames {
                inspect::explain::check_frame_size(p, f)?;
            }
            Some(p.evaluate(&ex.probe_set(&frames, p.config.grid, p.config.max_depth)?)?)
        }
        _ => None,
    };
    let shown = &frames[..args.panels.min(frames.len())];
    let mut pages = Vec::new();
    for (f, e) in shown.iter().zip(ex.explain(probe, shown)?) {
        let stem = format!("frame-ep{:04}-f{:04}", f.episode_index, f.frame_index);
        let source = format!(
            "episode {}, frame {} of `{}`",
            f.episode_index,
            f.frame_index,
            path.display()
        );
        let info = page_info(
            ex,
            format!(
                "DUALCOT EXPLAIN: EPISODE {} FRAME {}",
                f.episode_index, f.frame_index
            ),
            source,
            probe,
        );
        let (png, md) = write_page(&args.out, &stem, &info, f, &e)?;
        pages.push(explanation_json(f, &e, &[png, md]));
    }
    let report = serde_json::json!({
        "checkpoint": ex.checkpoint,
        "eval_dataset": path,
        "frames": frames.len(),
        "cot": cot,
        "depth": depth,
        "depth_camera": camera,
        "aux_lm": ex.cot_decoder().map(|c| &c.dir),
        "baselines": "cell_mean: each probe-grid cell predicted as its mean over the probe's \
                      training frames; global_mean: every cell predicted as the mean depth of all \
                      training cells",
        "panels": pages,
        "per_frame": per_frame,
    });
    let json_path = args.out.join("explain_eval.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    if let Some(c) = &cot {
        println!(
            "CoT over {} frames: token accuracy {:.4} (training window of {} tokens), exact match \
             {:.4}; whole CoT {:.4} / {:.4} ({} of {} longer than the window, mean {:.1} tokens); \
             parts exact: State {:.4}, Location {:.4}, Action {:.4}; Location numbers: same \
             form {:.4}, mean |error| {:.4} m over {} values, within 0.01 m {:.4}; first token \
             right {:.4}, token accuracy after the expert's first token {:.4}; teacher-forced \
             token accuracy {:.4}, CE {:.4}",
            c.frames,
            c.token_accuracy,
            c.window_tokens,
            c.exact_match,
            c.full_token_accuracy,
            c.full_exact_match,
            c.frames_truncated,
            c.frames,
            c.mean_expert_tokens,
            c.part_exact_match.state,
            c.part_exact_match.location,
            c.part_exact_match.action,
            c.location_numbers.same_form,
            c.location_numbers.mean_abs_error,
            c.location_numbers.values,
            c.location_numbers.within_step,
            c.first_token_accuracy,
            c.after_first_token_accuracy,
            c.teacher_forced_token_accuracy,
            c.teacher_forced_ce
        );
    }
    if let Some(s) = &depth {
        println!(
            "depth over {} frames: RMSE probe {:.4} m, per-cell training mean {:.4} m, global \
             training mean {:.4} m; abs-rel {:.4} / {:.4} / {:.4}",
            s.frames,
            s.probe.rmse,
            s.cell_mean_baseline.rmse,
            s.global_mean_baseline.rmse,
            s.probe.abs_rel,
            s.cell_mean_baseline.abs_rel,
            s.global_mean_baseline.abs_rel
        );
    }
    println!(
        "wrote {} and {} panel(s) in {}",
        json_path.display(),
        pages.len(),
        args.out.display()
    );
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}
