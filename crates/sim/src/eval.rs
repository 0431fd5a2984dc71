//! Closed-loop evaluation of a [`Policy`] over suites, with chunked execution and a replan
//! interval as LIBERO clients do. Success is the task predicate on the simulator state.

use crate::agreement::{AgreementLog, AgreementSummary};
use crate::ensemble::ChunkEnsemble;
use crate::expert::Expert;
use crate::grasps::{GraspLog, GraspSummary};
use crate::policy::{Observation, Policy};
use crate::render::{Renderer, RgbImage, View};
use crate::task::{Suite, INIT_STATES};
use crate::world::{Action, World};
use crate::SimError;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug)]
pub struct EvalConfig {
    pub suites: Vec<Suite>,
    /// Episodes per task (1..=50); episode e uses initial state (seed + e) mod 50.
    pub episodes_per_task: usize,
    pub seed: u64,
    /// Actions executed from each chunk before the policy is queried again (≥ 1).
    pub replan: usize,
    /// Temporal ensembling of overlapping chunks ([`ChunkEnsemble`]): each executed action is
    /// the mean of every chunk's prediction for that step, weighted `exp(−decay · age)`.
    /// `None` executes the newest chunk as predicted.
    pub ensemble: Option<f32>,
    /// Consecutive episodes of a suite (task by task) run in lockstep, their observations
    /// batched into one query (≥ 1; capped by the policy's [`Policy::max_batch`], which is 1
    /// for policies with per-episode state). A learned policy draws one noise tensor per
    /// batch, so its results depend on the batch size.
    pub batch: usize,
    pub renderer: Renderer,
    /// Overrides every suite's step budget.
    pub max_steps: Option<usize>,
    /// Rollouts per suite whose agent-view frames (every max_steps/12 steps and the last) are
    /// kept for the report strip; the suite's first failure is kept as well.
    pub rollouts_per_suite: usize,
}

/// The evaluation protocol `dualcot demo` reports and `sim eval` defaults to, so that a plain
/// `sim eval --policy <the demo's checkpoint>` re-runs the demo's evaluation episode for
/// episode.
pub mod protocol {
    /// Episodes per task.
    pub const EPISODES_PER_TASK: usize = 5;
    /// Actions executed from each predicted chunk before the policy is queried again.
    pub const REPLAN: usize = 2;
    /// Episodes of a suite run in lockstep, their observations batched into one forward.
    pub const BATCH: usize = 64;
    /// Expert demonstrations per task the demo records, from initial states 0..20.
    pub const DEMONSTRATIONS_PER_TASK: usize = 20;
    /// The first initial state evaluated (the states after the demonstrations'), which also
    /// seeds the policy's sampling.
    pub const SEED: u64 = DEMONSTRATIONS_PER_TASK as u64;
    /// Camera image side in pixels.
    pub const RESOLUTION: u32 = 64;
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            suites: Suite::ALL.to_vec(),
            episodes_per_task: 10,
            seed: 0,
            replan: 8,
            ensemble: None,
            batch: 1,
            renderer: Renderer::default(),
            max_steps: None,
            rollouts_per_suite: 2,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub suite: Suite,
    pub task_index: usize,
    pub init_index: usize,
    pub success: bool,
    pub steps: usize,
    /// Every closing of the gripper (absent in reports written before it was recorded).
    #[serde(default)]
    pub grasps: GraspLog,
    /// Every executed action against the expert's for the same state (absent in older reports).
    #[serde(default)]
    pub agreement: AgreementLog,
    /// Sub-tasks completed: the most leading goals of the task that held at once (all of them
    /// on success; absent in older reports). `long` tasks have 2–3, the others 1.
    #[serde(default)]
    pub subtasks_done: usize,
    #[serde(default)]
    pub subtasks: usize,
}

impl EpisodeResult {
    /// Fraction of the task's sub-tasks completed (0 when unknown).
    pub fn subtask_fraction(&self) -> f32 {
        self.subtasks_done as f32 / self.subtasks.max(1) as f32
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TaskResult {
    pub task_index: usize,
    pub instruction: String,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f32,
    pub mean_steps: f32,
    /// Mean fraction of the sub-tasks completed per episode (partial credit on `long`).
    #[serde(default)]
    pub subtasks_done: f32,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SuiteResult {
    pub suite: Suite,
    pub tasks: Vec<TaskResult>,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f32,
    pub mean_steps: f32,
    pub max_steps: usize,
    /// Mean fraction of the sub-tasks completed per episode.
    #[serde(default)]
    pub subtasks_done: f32,
    #[serde(default)]
    pub grasps: GraspSummary,
    #[serde(default)]
    pub agreement: AgreementSummary,
}

/// Agent-view frames of one rollout, for the report's strip.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Rollout {
    pub suite: Suite,
    pub task_index: usize,
    pub init_index: usize,
    pub instruction: String,
    pub success: bool,
    pub frames: Vec<RgbImage>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    pub policy: String,
    pub seed: u64,
    pub replan: usize,
    /// The temporal-ensemble decay, when on (absent in older reports: off).
    #[serde(default)]
    pub ensemble: Option<f32>,
    /// Episodes per batched query (absent in older reports: 1).
    #[serde(default = "one")]
    pub batch: usize,
    pub suites: Vec<SuiteResult>,
    pub episodes: Vec<EpisodeResult>,
    /// Mean of the per-suite success rates.
    pub overall: f32,
    #[serde(skip)]
    pub rollouts: Vec<Rollout>,
}

fn one() -> usize {
    1
}

impl EvalReport {
    /// `{"suites": {"<suite>": {"success_rate": f, "episodes": n}, ...}, "overall": f}`
    pub fn summary_json(&self) -> serde_json::Value {
        let mut suites = serde_json::Map::new();
        for s in &self.suites {
            suites.insert(
                s.suite.name().to_string(),
                serde_json::json!({"success_rate": s.success_rate, "episodes": s.episodes}),
            );
        }
        serde_json::json!({"suites": suites, "overall": self.overall})
    }

    /// A markdown table: one row per task, a summary row per suite, and the overall rate.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Evaluation: policy `{}` (seed {}, replan {}{}{})\n\n| suite | task | instruction | success | sub-tasks done | episodes | mean steps |\n|---|---|---|---|---|---|---|\n",
            self.policy,
            self.seed,
            self.replan,
            self.ensemble
                .map_or_else(String::new, |d| format!(", temporal ensemble decay {d}")),
            if self.batch > 1 {
                format!(", {} episodes per batch", self.batch)
            } else {
                String::new()
            }
        );
        for r in &self.suites {
            for t in &r.tasks {
                s += &format!(
                    "| {} | {} | {} | {:.1}% | {:.1}% | {} | {:.1} |\n",
                    r.suite,
                    t.task_index,
                    t.instruction,
                    100.0 * t.success_rate,
                    100.0 * t.subtasks_done,
                    t.episodes,
                    t.mean_steps
                );
            }
            s += &format!(
                "| **{}** | all | (max {} steps) | **{:.1}%** | {:.1}% | {} | {:.1} |\n",
                r.suite,
                r.max_steps,
                100.0 * r.success_rate,
                100.0 * r.subtasks_done,
                r.episodes,
                r.mean_steps
            );
        }
        s += &format!(
            "\n**Overall (mean over suites): {:.1}%**\n\n## Gripper closings\n\n{}\n## Agreement with the expert\n\n{}",
            100.0 * self.overall,
            self.grasp_table(),
            self.agreement_table()
        );
        let chains = self.chain_table();
        if !chains.is_empty() {
            s += &format!(
                "\n## Sub-task chains\n\nPer task with several sub-tasks: of the episodes that had the k-th sub-task to do next (the ones before it done), how many got it done too:\n\n{chains}"
            );
        }
        s
    }

    /// `(suite, solved, episodes)` per suite, in the report's order.
    pub fn suite_counts(&self) -> Vec<(String, usize, usize)> {
        self.suites
            .iter()
            .map(|s| (s.suite.name().to_string(), s.successes, s.episodes))
            .collect()
    }

    /// Episodes solved per suite with the rate's 95 % Wilson interval, and, given a baseline
    /// evaluated on the same episodes (e.g. the random policy), the one-sided Fisher exact test
    /// that this policy is above it (markdown).
    pub fn uncertainty_section(&self, baseline: Option<&EvalReport>) -> String {
        let mut s = "## Uncertainty\n\nEpisodes solved, and the success rate's 95 % interval (Wilson, %):\n\n| suite | solved (interval) |\n|---|---|\n".to_string();
        for (name, k, n) in self.suite_counts() {
            s += &format!("| {name} | {} |\n", crate::stats::interval_cell(k, n));
        }
        if let Some(b) = baseline {
            s += &format!(
                "\n{}\n",
                crate::stats::versus_baseline(
                    &format!("`{}`", self.policy),
                    &self.suite_counts(),
                    &format!("`{}`", b.policy),
                    &b.suite_counts()
                )
            );
        }
        s
    }

    /// Per suite, what the gripper's closings achieved (markdown): how often, the fraction
    /// that then held the current sub-task's object / another / nothing, and the median
    /// fingertip offset from that object (horizontal to its centre, height above its top).
    pub fn grasp_table(&self) -> String {
        let mut s = String::from(
            "| suite | closings / episode | held target | held other | held nothing | median xy to target (cm) | median above its top (cm) |\n|---|---:|---:|---:|---:|---:|---:|\n",
        );
        let cm = |v: Option<f32>| v.map_or("–".to_string(), |m| format!("{:.1}", 100.0 * m));
        for r in &self.suites {
            let g = &r.grasps;
            s += &format!(
                "| {} | {:.1} | {:.0}% | {:.0}% | {:.0}% | {} | {} |\n",
                r.suite,
                g.closes_per_episode,
                100.0 * g.held_target,
                100.0 * g.held_other,
                100.0 * g.held_nothing,
                cm(g.median_target_distance_m),
                cm(g.median_above_target_top_m)
            );
        }
        s
    }

    /// Per suite, how the executed actions compare with the scripted expert's for the same
    /// states (markdown): the median angle between the horizontal moves, the fraction of moves
    /// within 30° of the expert's, and how often the gripper command had the expert's sign.
    pub fn agreement_table(&self) -> String {
        let mut s = String::from(
            "| suite | median xy angle (°) | moves within 30° | gripper agrees |\n|---|---:|---:|---:|\n",
        );
        for r in &self.suites {
            let a = &r.agreement;
            s += &format!(
                "| {} | {} | {:.0}% | {:.0}% |\n",
                r.suite,
                a.median_xy_angle_deg
                    .map_or("–".to_string(), |m| format!("{m:.1}")),
                100.0 * a.xy_within_30deg,
                100.0 * a.gripper_agreement
            );
        }
        s
    }

    /// A plain-text table for the terminal.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<8} {:>9} {:>10} {:>9} {:>11}\n",
            "suite", "success", "sub-tasks", "episodes", "mean steps"
        );
        for r in &self.suites {
            s += &format!(
                "{:<8} {:>8.1}% {:>9.1}% {:>9} {:>11.1}\n",
                r.suite.name(),
                100.0 * r.success_rate,
                100.0 * r.subtasks_done,
                r.episodes,
                r.mean_steps
            );
        }
        s += &format!("{:<8} {:>8.1}%\n", "overall", 100.0 * self.overall);
        s
    }
}

/// Run `policy` closed loop over the configured suites.
pub fn evaluate(policy: &mut dyn Policy, cfg: &EvalConfig) -> Result<EvalReport, SimError> {
    if cfg.replan == 0 {
        return Err(SimError::Config(
            "replan interval must be at least 1".into(),
        ));
    }
    // validated once here; every episode starts from an empty copy
    let ensemble = cfg.ensemble.map(ChunkEnsemble::new).transpose()?;
    if cfg.batch == 0 {
        return Err(SimError::Config(
            "evaluation batch must be at least 1 episode".into(),
        ));
    }
    if cfg.episodes_per_task == 0 || cfg.episodes_per_task > INIT_STATES {
        return Err(SimError::Config(format!(
            "episodes per task must be in 1..={INIT_STATES}, got {}",
            cfg.episodes_per_task
        )));
    }
    if cfg.suites.is_empty() {
        return Err(SimError::Config("no suites selected".into()));
    }
    let batch = cfg.batch.min(policy.max_batch()).max(1);
    let mut suites = Vec::new();
    let mut episodes = Vec::new();
    let mut rollouts = Vec::new();
    for &suite in &cfg.suites {
        let tasks = suite.tasks();
        let max_steps = cfg.max_steps.unwrap_or(suite.max_steps());
        let per_task = cfg.episodes_per_task;
        // (task, episode) in task order; `batch` consecutive ones run in lockstep
        let order: Vec<(usize, usize)> = (0..tasks.len())
            .flat_map(|t| (0..per_task).map(move |e| (t, e)))
            .collect();
        let init_of = |e: usize| (cfg.seed as usize % INIT_STATES + e) % INIT_STATES;
        let mut totals = vec![(0usize, 0usize, 0.0f32); tasks.len()]; // successes, steps, sub-tasks
        let mut kept = 0;
        // besides the planned rollouts, keep the suite's first failure (among the first 20
        // episodes) so the strip shows both outcomes
        let (mut kept_fail, mut probes) = (false, 0);
        let rps = cfg.rollouts_per_suite;
        // keep the first episode of evenly spread tasks
        let planned = |task: &crate::task::Task, e: usize, kept: usize| {
            kept < rps && e == 0 && task.index * rps.max(1) / tasks.len().max(1) >= kept
        };
        let probing = |kept_fail: bool, probes: usize| !kept_fail && probes < 20 && rps > 0;
        for group in order.chunks(batch) {
            // Which episodes are kept is decided in episode order after the group has run (a
            // probe depends on the outcomes before it); frames are recorded for every episode
            // that could still be chosen given the state at the group's start.
            let can_probe = probing(kept_fail, probes);
            let starts: Vec<(&crate::task::Task, usize, bool)> = group
                .iter()
                .map(|&(t, e)| {
                    (
                        &tasks[t],
                        init_of(e),
                        can_probe || planned(&tasks[t], e, kept),
                    )
                })
                .collect();
            let runs = run_episodes(policy, &starts, max_steps, ensemble.as_ref(), cfg)?;
            for (&(t, e), run) in group.iter().zip(runs) {
                let (task, init) = (&tasks[t], init_of(e));
                let keep = planned(task, e, kept);
                let probe = !keep && probing(kept_fail, probes);
                probes += probe as usize;
                let EpisodeRun {
                    success,
                    steps,
                    frames,
                    grasps,
                    agreement,
                    subtasks_done,
                } = run;
                if keep || (probe && !success) {
                    kept += keep as usize;
                    kept_fail |= !success;
                    rollouts.push(Rollout {
                        suite,
                        task_index: task.index,
                        init_index: init,
                        instruction: task.instruction.clone(),
                        success,
                        frames,
                    });
                }
                let episode = EpisodeResult {
                    suite,
                    task_index: task.index,
                    init_index: init,
                    success,
                    steps,
                    grasps,
                    agreement,
                    subtasks_done,
                    subtasks: task.goals.len(),
                };
                let total = &mut totals[t];
                total.0 += success as usize;
                total.1 += steps;
                total.2 += episode.subtask_fraction();
                episodes.push(episode);
            }
        }
        let task_results: Vec<TaskResult> = tasks
            .iter()
            .zip(&totals)
            .map(|(task, &(succ, steps_sum, subtask_sum))| TaskResult {
                task_index: task.index,
                instruction: task.instruction.clone(),
                episodes: per_task,
                successes: succ,
                success_rate: succ as f32 / per_task as f32,
                mean_steps: steps_sum as f32 / per_task as f32,
                subtasks_done: subtask_sum / per_task as f32,
            })
            .collect();
        let n: usize = task_results.iter().map(|t| t.episodes).sum();
        let s: usize = task_results.iter().map(|t| t.successes).sum();
        let steps: f32 = task_results
            .iter()
            .map(|t| t.mean_steps * t.episodes as f32)
            .sum();
        let of_suite = || episodes.iter().filter(|e| e.suite == suite);
        let grasps = GraspSummary::of(of_suite().map(|e| &e.grasps));
        let agreement = AgreementSummary::of(of_suite().map(|e| &e.agreement));
        suites.push(SuiteResult {
            suite,
            tasks: task_results,
            episodes: n,
            successes: s,
            success_rate: s as f32 / n.max(1) as f32,
            mean_steps: steps / n.max(1) as f32,
            max_steps,
            subtasks_done: of_suite().map(EpisodeResult::subtask_fraction).sum::<f32>()
                / n.max(1) as f32,
            grasps,
            agreement,
        });
    }
    let overall = suites.iter().map(|s| s.success_rate).sum::<f32>() / suites.len() as f32;
    Ok(EvalReport {
        policy: policy.name().to_string(),
        seed: cfg.seed,
        replan: cfg.replan,
        ensemble: cfg.ensemble,
        batch,
        suites,
        episodes,
        overall,
        rollouts,
    })
}

/// What one closed-loop episode produced.
struct EpisodeRun {
    success: bool,
    steps: usize,
    frames: Vec<RgbImage>,
    grasps: GraspLog,
    agreement: AgreementLog,
    /// The most leading sub-tasks that held at once.
    subtasks_done: usize,
}

/// Leading goals of `task` that hold in `world` (all of them when it is solved).
fn leading_goals_done(task: &crate::task::Task, world: &World) -> usize {
    task.current_subtask(world).unwrap_or(task.goals.len())
}

/// One episode in flight.
struct Running<'t> {
    task: &'t crate::task::Task,
    world: World,
    /// Noise-free, so a pure function of the state: the label of every state the policy
    /// reaches.
    expert: Expert,
    agreement: AgreementLog,
    grasps: GraspLog,
    /// Agent-view frames every `every` steps, when this episode keeps them.
    frames: Option<Vec<RgbImage>>,
    every: usize,
    success: bool,
    subtasks_done: usize,
    max_steps: usize,
    ensemble: Option<ChunkEnsemble>,
}

impl<'t> Running<'t> {
    fn start(
        task: &'t crate::task::Task,
        init: usize,
        max_steps: usize,
        keep_frames: bool,
        ensemble: Option<ChunkEnsemble>,
    ) -> Result<Self, SimError> {
        let world = task.initial_state(init)?;
        Ok(Self {
            task,
            success: task.success(&world),
            subtasks_done: leading_goals_done(task, &world),
            world,
            expert: Expert::new(task.clone(), 0.0, 0),
            agreement: AgreementLog::default(),
            grasps: GraspLog::default(),
            frames: keep_frames.then(Vec::new),
            every: (max_steps / 12).max(1),
            max_steps,
            ensemble,
        })
    }

    fn finished(&self) -> bool {
        self.success || self.world.steps >= self.max_steps
    }

    fn observe(&self, renderer: &Renderer, images: bool) -> Observation {
        let mut obs = Observation {
            instruction: self.task.instruction.clone(),
            step: self.world.steps,
            state: self.world.proprio(),
            agent_rgb: None,
            wrist_rgb: None,
            agent_depth: None,
            wrist_depth: None,
            world: self.world.clone(),
        };
        if images {
            let v = renderer.render_views(&self.world);
            obs.agent_rgb = Some(v.agent_rgb);
            obs.wrist_rgb = Some(v.wrist_rgb);
            obs.agent_depth = Some(v.agent_depth);
            obs.wrist_depth = Some(v.wrist_depth);
        }
        obs
    }

    /// Execute the first `replan` actions of `chunk` (ensembled with the earlier chunks'
    /// predictions when on), or fewer if the episode ends.
    fn execute(
        &mut self,
        chunk: &[Action],
        replan: usize,
        renderer: &Renderer,
    ) -> Result<(), SimError> {
        let query_step = self.world.steps;
        if let Some(e) = &mut self.ensemble {
            e.push(query_step, chunk);
        }
        for (k, predicted) in chunk.iter().take(replan).enumerate() {
            let a = &match &self.ensemble {
                Some(e) => e.action_at(query_step + k),
                None => *predicted,
            };
            if let Some(frames) = &mut self.frames {
                if self.world.steps.is_multiple_of(self.every) {
                    frames.push(renderer.render(&self.world, View::Agent).0);
                }
            }
            let w = &mut self.world;
            let (was_open, subtask) = (!w.gripper.closed, self.task.current_subtask(w));
            self.agreement.record(a, &self.expert.act(w).0);
            w.step(a)?;
            if was_open && w.gripper.closed {
                self.grasps.record_closing(self.task, subtask, w);
            }
            self.success = self.task.success(w);
            self.subtasks_done = self.subtasks_done.max(leading_goals_done(self.task, w));
            if self.finished() {
                break;
            }
        }
        Ok(())
    }

    fn end(self, renderer: &Renderer) -> EpisodeRun {
        let frames = self.frames.map_or_else(Vec::new, |mut f| {
            f.push(renderer.render(&self.world, View::Agent).0);
            f
        });
        EpisodeRun {
            success: self.success,
            steps: self.world.steps,
            frames,
            grasps: self.grasps,
            agreement: self.agreement,
            subtasks_done: self.subtasks_done,
        }
    }
}

/// Run one episode per `(task, initial state, keep frames)` in lockstep: at every query the
/// observations of the episodes still running go to the policy together, and each executes
/// its own chunk. `reset` is called for each at its start; each gets its own copy of the empty
/// `ensemble`, when on.
fn run_episodes(
    policy: &mut dyn Policy,
    starts: &[(&crate::task::Task, usize, bool)],
    max_steps: usize,
    ensemble: Option<&ChunkEnsemble>,
    cfg: &EvalConfig,
) -> Result<Vec<EpisodeRun>, SimError> {
    let mut runs = Vec::with_capacity(starts.len());
    for &(task, init, keep) in starts {
        policy.reset(&task.instruction)?;
        runs.push(Running::start(
            task,
            init,
            max_steps,
            keep,
            ensemble.cloned(),
        )?);
    }
    let images = policy.needs_images();
    loop {
        let active: Vec<usize> = (0..runs.len()).filter(|&i| !runs[i].finished()).collect();
        if active.is_empty() {
            break;
        }
        let obs: Vec<Observation> = active
            .iter()
            .map(|&i| runs[i].observe(&cfg.renderer, images))
            .collect();
        // a group of one is a policy that does not batch (or a last partial group): `act`
        let chunks = match (starts.len(), obs.as_slice()) {
            (1, [one]) => vec![policy.act(one)?],
            _ => policy.act_batch(&obs)?,
        };
        if chunks.len() != obs.len() {
            return Err(SimError::Policy {
                policy: policy.name().to_string(),
                message: format!(
                    "returned {} chunks for {} observations",
                    chunks.len(),
                    obs.len()
                ),
            });
        }
        for (&i, chunk) in active.iter().zip(&chunks) {
            if chunk.is_empty() {
                return Err(SimError::EmptyChunk {
                    policy: policy.name().to_string(),
                    step: runs[i].world.steps,
                });
            }
            runs[i].execute(chunk, cfg.replan, &cfg.renderer)?;
        }
    }
    Ok(runs.into_iter().map(|r| r.end(&cfg.renderer)).collect())
}
