//! `dualcot probe position`: how well a linear map reads the 3-D position of the object an
//! instruction names from checkpoints' frozen hidden states — H_vis (the visual CoT's query
//! states) and the final states of the image tokens (what every variant has, `cot = none`
//! too). Frames come from the scripted expert's episodes in the simulator, which knows where
//! the object is; the probe is fitted on episodes from one set of initial states and scored
//! on held-out ones, against what knowing the task alone predicts.

use crate::sim_policy::{to_image, SimCamera};
use anyhow::{bail, Context, Result};
use inspect::position_probe::{group_mean_prediction, mean_distance, query_similarity, Ridge};
use runtime::loaded::{ActInput, LoadedPolicy};
use sim::{Observation, Policy, SimError};
use std::path::PathBuf;
use tch::{Kind, Tensor};

#[derive(clap::Args)]
pub struct PositionArgs {
    /// A checkpoint or training output directory, as `LABEL=DIR` or `DIR` (labelled by its
    /// directory name); repeatable, all probed on the same frames.
    #[arg(long = "checkpoint", required = true, value_name = "[LABEL=]DIR")]
    pub checkpoints: Vec<String>,
    /// Suites whose expert episodes give the frames (a comma list, or all).
    #[arg(long, default_value = "spatial")]
    pub suite: String,
    /// Initial states 0..N of each task the probe is fitted on (the demonstrations' states).
    #[arg(long, default_value_t = 20)]
    pub train_states: usize,
    /// Held-out initial states after those, the probe is scored on.
    #[arg(long, default_value_t = 10)]
    pub eval_states: usize,
    /// One frame every this many steps of an episode.
    #[arg(long, default_value_t = 10)]
    pub every: usize,
    /// Camera image side in pixels (the checkpoints' training resolution).
    #[arg(long, default_value_t = sim::eval::protocol::RESOLUTION)]
    pub res: u32,
    /// Also write the table as markdown here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Print the results as one JSON object last.
    #[arg(long)]
    pub json: bool,
}

/// One probe frame: the two cameras, the instruction, and where its named object is.
struct ProbeFrame {
    agent: image::RgbImage,
    wrist: image::RgbImage,
    instruction: String,
    /// Which task (of the suites, in order): the group a task-only read-out averages over.
    task: usize,
    /// The initial state the episode started from.
    init: usize,
    /// Centre x, y and bottom z (metres) of the object the first sub-task moves.
    xyz: [f32; 3],
}

/// The scripted expert, keeping a frame every `every` steps of its episodes.
struct Capturing {
    expert: Box<dyn Policy>,
    every: usize,
    tasks: Vec<String>,
    /// The evaluator runs each task's episodes from states `first..first + count` in turn.
    first: usize,
    count: usize,
    episodes: usize,
    frames: Vec<ProbeFrame>,
}

impl Policy for Capturing {
    fn name(&self) -> &str {
        "expert"
    }
    fn reset(&mut self, instruction: &str) -> Result<(), SimError> {
        self.episodes += 1;
        self.expert.reset(instruction)
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<sim::Action>, SimError> {
        if obs.step.is_multiple_of(self.every) {
            let task = sim::task::find_task(&obs.instruction)
                .ok_or_else(|| SimError::UnknownInstruction(obs.instruction.clone()))?;
            let named = task.goals.first().map(|g| g.obj).ok_or_else(|| {
                SimError::Config(format!("task {:?} has no sub-task", task.instruction))
            })?;
            let task_index = self
                .tasks
                .iter()
                .position(|t| *t == obs.instruction)
                .ok_or_else(|| SimError::UnknownInstruction(obs.instruction.clone()))?;
            self.frames.push(ProbeFrame {
                agent: to_image(&obs.agent_rgb)?,
                wrist: to_image(&obs.wrist_rgb)?,
                instruction: obs.instruction.clone(),
                task: task_index,
                init: self.first + (self.episodes - 1) % self.count,
                xyz: obs.world.objects[named].pos,
            });
        }
        self.expert.act(obs)
    }
    fn needs_images(&self) -> bool {
        true
    }
}

/// Frames of the expert's episodes from initial states `first..first + count` of every task.
fn expert_frames(args: &PositionArgs, first: usize, count: usize) -> Result<Vec<ProbeFrame>> {
    let suites = sim::Suite::parse_list(&args.suite)?;
    let tasks: Vec<String> = suites
        .iter()
        .flat_map(|s| s.tasks())
        .map(|t| t.instruction)
        .collect();
    let mut capture = Capturing {
        expert: sim::make_policy("expert", first as u64)?,
        every: args.every.max(1),
        tasks,
        first,
        count,
        episodes: 0,
        frames: Vec::new(),
    };
    let cfg = sim::EvalConfig {
        suites,
        episodes_per_task: count,
        seed: first as u64,
        replan: 1,
        batch: 1,
        renderer: sim::Renderer::new(args.res, args.res)?,
        rollouts_per_suite: 0,
        ..sim::EvalConfig::default()
    };
    sim::evaluate(&mut capture, &cfg)?;
    Ok(capture.frames)
}

/// A checkpoint's features of `frames`: H_vis `[N, M, d]` when it has a visual CoT, and the
/// image tokens' final states flattened `[N, T·d]`.
fn features(loaded: &LoadedPolicy, frames: &[ProbeFrame]) -> Result<(Option<Tensor>, Tensor)> {
    let cameras = loaded
        .inputs
        .cameras
        .iter()
        .map(|k| SimCamera::of_dataset_key(k))
        .collect::<Result<Vec<_>>>()?;
    let _guard = tch::no_grad_guard();
    let (mut vis, mut img) = (Vec::new(), Vec::new());
    for chunk in frames.chunks(32) {
        let images: Vec<Vec<image::RgbImage>> = chunk
            .iter()
            .map(|f| {
                cameras
                    .iter()
                    .map(|c| match c {
                        SimCamera::Agent => f.agent.clone(),
                        SimCamera::Wrist => f.wrist.clone(),
                    })
                    .collect()
            })
            .collect();
        let obs = chunk
            .iter()
            .zip(&images)
            .map(|(f, images)| {
                loaded.observation(&ActInput {
                    images,
                    instruction: &f.instruction,
                    state: None,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let enc = loaded.policy.encode(&obs)?;
        let span = enc.sequence.layouts[0].images.clone();
        if enc.sequence.layouts.iter().any(|l| l.images != span) {
            bail!("frames of one batch put their image tokens at different positions");
        }
        let tokens = enc
            .h_vlm
            .narrow(1, span.start as i64, span.len() as i64)
            .flatten(1, -1);
        img.push(tokens.to_device(tch::Device::Cpu).to_kind(Kind::Float));
        if let Some(h) = enc.h_vis {
            vis.push(h.to_device(tch::Device::Cpu).to_kind(Kind::Float));
        }
    }
    let vis = (!vis.is_empty()).then(|| Tensor::cat(&vis, 0));
    Ok((vis, Tensor::cat(&img, 0)))
}

fn targets(frames: &[ProbeFrame]) -> Tensor {
    let flat: Vec<f32> = frames.iter().flat_map(|f| f.xyz).collect();
    Tensor::from_slice(&flat).view([frames.len() as i64, 3])
}

/// One checkpoint's scores, in centimetres.
struct Scores {
    label: String,
    cot: String,
    h_vis_cm: Option<f64>,
    image_tokens_cm: f64,
    query_similarity: Option<f64>,
}

pub fn run(args: &PositionArgs) -> Result<()> {
    if args.train_states < 5 || args.eval_states == 0 {
        bail!("--train-states must be at least 5 (a fifth of them picks the ridge penalty) and --eval-states at least 1");
    }
    if args.train_states + args.eval_states > sim::INIT_STATES {
        bail!(
            "--train-states + --eval-states = {} exceeds the {} initial states of a task",
            args.train_states + args.eval_states,
            sim::INIT_STATES
        );
    }
    let device = models::pipeline::parse_device(&args.device)?;
    let checkpoints: Vec<(String, PathBuf)> = args
        .checkpoints
        .iter()
        .map(|c| match c.split_once('=') {
            Some((label, dir)) => (label.to_string(), PathBuf::from(dir)),
            None => {
                let dir = PathBuf::from(c);
                let label = dir
                    .file_name()
                    .map_or(c.clone(), |n| n.to_string_lossy().into_owned());
                (label, dir)
            }
        })
        .collect();
    let t0 = std::time::Instant::now();
    let train = expert_frames(args, 0, args.train_states)?;
    let eval = expert_frames(args, args.train_states, args.eval_states)?;
    println!(
        "{} fitting frames (initial states 0..{}), {} held-out frames ({}..{}), one every {} steps ({:.1} s)",
        train.len(),
        args.train_states,
        eval.len(),
        args.train_states,
        args.train_states + args.eval_states,
        args.every,
        t0.elapsed().as_secs_f64()
    );
    let (y_train, y_eval) = (targets(&train), targets(&eval));
    // the penalty is chosen on the last fifth of the fitting episodes, whole episodes
    let val_from = args.train_states - args.train_states / 5;
    let val: Vec<bool> = train.iter().map(|f| f.init >= val_from).collect();
    let groups = |fs: &[ProbeFrame]| fs.iter().map(|f| f.task).collect::<Vec<_>>();
    let task_mean = mean_distance(
        &group_mean_prediction(&y_train, &groups(&train), &groups(&eval))?,
        &y_eval,
    )?;
    let overall_mean = mean_distance(
        &group_mean_prediction(&y_train, &vec![0; train.len()], &vec![0; eval.len()])?,
        &y_eval,
    )?;
    let probe = |x_train: &Tensor, x_eval: &Tensor| -> Result<f64> {
        let r = Ridge::fit(x_train, &y_train, &val)?;
        Ok(mean_distance(&r.predict(x_eval)?, &y_eval)?)
    };
    let mut scores = Vec::new();
    for (label, dir) in &checkpoints {
        let t = std::time::Instant::now();
        let ckpt = runtime::checkpoint::resolve(dir)
            .with_context(|| format!("checkpoint `{label}` at {}", dir.display()))?;
        let loaded = LoadedPolicy::load(&ckpt, device)?;
        let (vis_train, img_train) = features(&loaded, &train)?;
        let (vis_eval, img_eval) = features(&loaded, &eval)?;
        let (h_vis_cm, query_sim) = match (&vis_train, &vis_eval) {
            (Some(a), Some(b)) => (
                Some(100.0 * probe(&a.flatten(1, -1), &b.flatten(1, -1))?),
                Some(query_similarity(b)?),
            ),
            _ => (None, None),
        };
        let s = Scores {
            label: label.clone(),
            cot: format!("{:?}", loaded.policy.config.cot).to_lowercase(),
            h_vis_cm,
            image_tokens_cm: 100.0 * probe(&img_train, &img_eval)?,
            query_similarity: query_sim,
        };
        println!(
            "{}: H_vis {} cm, image tokens {:.2} cm ({:.1} s)",
            s.label,
            s.h_vis_cm.map_or("–".into(), |v| format!("{v:.2}")),
            s.image_tokens_cm,
            t.elapsed().as_secs_f64()
        );
        scores.push(s);
    }
    let md = table(&scores, 100.0 * task_mean, 100.0 * overall_mean);
    println!("\n{md}");
    if let Some(out) = &args.out {
        std::fs::write(out, &md).with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    if args.json {
        let rows: Vec<serde_json::Value> = scores
            .iter()
            .map(|s| {
                serde_json::json!({
                    "label": s.label, "cot": s.cot, "h_vis_cm": s.h_vis_cm,
                    "image_tokens_cm": s.image_tokens_cm, "query_similarity": s.query_similarity,
                })
            })
            .collect();
        let json = serde_json::json!({
            "checkpoints": rows,
            "task_mean_cm": 100.0 * task_mean,
            "overall_mean_cm": 100.0 * overall_mean,
            "fit_frames": train.len(),
            "eval_frames": eval.len(),
        });
        println!("{json}");
    }
    Ok(())
}

fn table(scores: &[Scores], task_mean_cm: f64, overall_mean_cm: f64) -> String {
    let mut s = String::from(
        "Mean 3-D error (cm) of a linear (ridge) read-out of the named object's position on held-out episodes; query similarity: mean cosine between the visual queries' states (1 = collapsed):\n\n| checkpoint | cot | from H_vis | from the image tokens | query similarity |\n|---|---|---:|---:|---:|\n",
    );
    for r in scores {
        s += &format!(
            "| {} | {} | {} | {:.2} | {} |\n",
            r.label,
            r.cot,
            r.h_vis_cm.map_or("–".into(), |v| format!("{v:.2}")),
            r.image_tokens_cm,
            r.query_similarity.map_or("–".into(), |v| format!("{v:.3}"))
        );
    }
    s += &format!(
        "| the task's mean position (no image) | – | {task_mean_cm:.2} | {task_mean_cm:.2} | – |\n| the overall mean position | – | {overall_mean_cm:.2} | {overall_mean_cm:.2} | – |\n"
    );
    s
}
