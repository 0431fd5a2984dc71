//! Expert rollouts for recording datasets: every frame's images (both cameras, RGB and
//! depth), proprio state, action, instruction and CoT text.

use crate::expert::Expert;
use crate::render::{DepthImage, Renderer, RgbImage};
use crate::rng::Rng;
use crate::task::{Suite, Task};
use crate::world::{Action, World};
use crate::SimError;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub agent_rgb: RgbImage,
    pub wrist_rgb: RgbImage,
    /// Metres along the optical axis; `DepthImage::to_mm` gives the u16 millimetre image.
    pub agent_depth: DepthImage,
    pub wrist_depth: DepthImage,
    /// 8-D proprio before the action.
    pub state: [f32; 8],
    /// The clean expert's action for this state (the label); what was executed may differ by
    /// the recording's perturbations.
    pub action: Action,
    /// `<think>State: ... Location: ... Action: ...</think>`
    pub cot: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub suite: Suite,
    pub task_index: usize,
    pub instruction: String,
    pub init_index: usize,
    pub frames: Vec<Frame>,
    /// The task's success predicate held after the last frame's action.
    pub success: bool,
    /// With [`RecordOptions::prefix_stay_frames`]: frames from the state where this episode's
    /// first sub-task was done, instructed with that sub-task alone
    /// ([`Task::first_subtask_alone`]), so the expert moves up and stays there.
    pub prefix_stay: Option<Box<Episode>>,
}

#[derive(Clone, Copy, Debug)]
pub struct RecordOptions {
    pub renderer: Renderer,
    /// Std of Gaussian noise added to the executed translation actions (0 = clean); 0.1 gives
    /// diverse demos. The recorded action stays the expert's clean one (DART, Laskey et al.
    /// 2017): the data visits states off the expert's path, labelled with how to get back.
    pub noise: f32,
    /// Std of Gaussian noise added to the executed yaw action (0 = clean). Every episode
    /// starts turned (±0.2 rad) and the expert turns back to 0 within two steps, so without
    /// this only the first frames show a turned gripper and the label that corrects it: a
    /// policy that leaves a few degrees uncorrected then sees a proprio and a wrist view the
    /// data has only at an episode's start, for the whole episode (it kept acting as at the
    /// start: the agreement table's median xy angle was 119° on `spatial`, 42° with the
    /// initial yaw zeroed). At 0.5 the recorded yaw spreads ~3° around 0 in every phase.
    pub yaw_noise: f32,
    /// Per-step probability of a gripper glitch: the executed gripper command is inverted for
    /// [`GLITCH_STEPS`] steps (an early close that misses, or a drop), while the labels stay the
    /// expert's, so the data shows how to recover from both. 0 = none.
    pub gripper_glitch: f32,
    /// Per-step probability of a drift: for [`DRIFT_STEPS`] steps the executed horizontal move
    /// is [`DRIFT_PUSH`] of the largest step in one random direction instead of the expert's
    /// (4.5 cm off its path, the size of a learned policy's misses; i.i.d. noise is corrected
    /// every step, so it only ever shows millimetres), labels the expert's. 0 = none.
    pub drift: f32,
    pub seed: u64,
    /// Defaults to the suite's step budget.
    pub max_steps: Option<usize>,
    /// For tasks whose instruction begins with their first sub-task's own instruction
    /// ("put the bowl on the plate, then ..."): this many frames of [`Episode::prefix_stay`]
    /// (0 = none). They show the same images as the episode's frames after that sub-task,
    /// with the shorter instruction and "stay" instead of "go on", so a policy has to read
    /// the rest of the instruction to go on.
    pub prefix_stay_frames: usize,
    /// Start from [`crate::task::Task::random_layout_state`] (objects anywhere on the table)
    /// instead of the task's seeded initial state near its fixed layout.
    pub random_layout: bool,
}

impl Default for RecordOptions {
    fn default() -> Self {
        Self {
            renderer: Renderer::default(),
            noise: 0.0,
            yaw_noise: 0.0,
            gripper_glitch: 0.0,
            drift: 0.0,
            seed: 0,
            max_steps: None,
            prefix_stay_frames: 0,
            random_layout: false,
        }
    }
}

/// Length of one gripper glitch, in steps.
pub const GLITCH_STEPS: usize = 3;

/// Length of one drift, in steps, and its push as a fraction of the largest step.
pub const DRIFT_STEPS: usize = 5;
pub const DRIFT_PUSH: f32 = 0.6;

/// Roll the expert out from initial state `init_index` of a task and record every frame.
/// The episode ends at success (the frame whose action achieved it is the last) or at the
/// step budget. With [`RecordOptions::prefix_stay_frames`] it also carries the prefix-stay
/// episode of [`Episode::prefix_stay`].
pub fn record_episode(
    suite: Suite,
    task_index: usize,
    init_index: usize,
    opts: &RecordOptions,
) -> Result<Episode, SimError> {
    let task = suite.task(task_index)?;
    let world = if opts.random_layout {
        task.random_layout_state(init_index, opts.seed)?
    } else {
        task.initial_state(init_index)?
    };
    let max_steps = opts.max_steps.unwrap_or(suite.max_steps());
    let seed = opts.seed ^ ((suite as u64) << 40) ^ ((task_index as u64) << 20) ^ init_index as u64;
    let prefix_task = (opts.prefix_stay_frames > 0)
        .then(|| task.first_subtask_alone())
        .flatten();
    // the world once the first sub-task is done (a goal holds only once the object is let
    // go of), for the prefix-stay episode
    let mut first_done: Option<World> = None;
    let (frames, world) = roll_out(&task, world, opts, seed, max_steps, |w, _| {
        if prefix_task.is_some() && first_done.is_none() && task.goals[0].satisfied(w) {
            first_done = Some(w.clone());
        }
        task.success(w)
    })?;
    let prefix_stay = match (prefix_task, first_done) {
        (Some(prefix), Some(done)) => {
            let n = opts.prefix_stay_frames;
            let seed = seed ^ 0x9F1E_0000_0000_0000;
            let (frames, last) = roll_out(&prefix, done, opts, seed, n, |_, k| k >= n)?;
            Some(Box::new(Episode {
                suite,
                task_index,
                instruction: prefix.instruction.clone(),
                init_index,
                frames,
                // a gripper glitch may pick the block up again; the expert then puts it back
                success: prefix.success(&last),
                prefix_stay: None,
            }))
        }
        _ => None,
    };
    Ok(Episode {
        suite,
        task_index,
        instruction: task.instruction.clone(),
        init_index,
        frames,
        success: task.success(&world),
        prefix_stay,
    })
}

/// Roll the expert of `task` out from `world`, executing its actions under `opts`'
/// perturbations (seeded by `seed`) and recording every frame, until `stop(world, frames so
/// far)` holds or `max_steps` frames; returns the frames and the last world.
fn roll_out(
    task: &Task,
    mut world: World,
    opts: &RecordOptions,
    seed: u64,
    max_steps: usize,
    mut stop: impl FnMut(&World, usize) -> bool,
) -> Result<(Vec<Frame>, World), SimError> {
    let mut expert = Expert::new(task.clone(), 0.0, seed);
    let mut rng = Rng::new(seed ^ 0xDA27_0000_0000_0001);
    let mut glitch_left = 0;
    let (mut drift_left, mut drift_dir) = (0, [0.0f32; 2]);
    let mut frames = Vec::new();
    while !stop(&world, frames.len()) && frames.len() < max_steps {
        let views = opts.renderer.render_views(&world);
        let state = world.proprio();
        let (action, cot) = expert.act(&world);
        let mut executed = action;
        if opts.noise > 0.0 {
            for a in executed.iter_mut().take(3) {
                *a = (*a + opts.noise * rng.normal()).clamp(-1.0, 1.0);
            }
        }
        if opts.yaw_noise > 0.0 {
            executed[5] = (executed[5] + opts.yaw_noise * rng.normal()).clamp(-1.0, 1.0);
        }
        if glitch_left == 0 && opts.gripper_glitch > 0.0 && rng.f32() < opts.gripper_glitch {
            glitch_left = GLITCH_STEPS;
        }
        if glitch_left > 0 {
            glitch_left -= 1;
            executed[6] = -action[6];
        }
        if opts.drift > 0.0 {
            if drift_left == 0 && rng.f32() < opts.drift {
                drift_left = DRIFT_STEPS;
                let angle = rng.range(0.0, std::f32::consts::TAU);
                drift_dir = [angle.cos(), angle.sin()];
            }
            if drift_left > 0 {
                drift_left -= 1;
                // replaced, not added: the expert's full correction would cancel a push
                for (a, d) in executed.iter_mut().zip(drift_dir) {
                    *a = DRIFT_PUSH * d;
                }
            }
        }
        world.step(&executed)?;
        frames.push(Frame {
            agent_rgb: views.agent_rgb,
            wrist_rgb: views.wrist_rgb,
            agent_depth: views.agent_depth,
            wrist_depth: views.wrist_depth,
            state,
            action,
            cot,
        });
    }
    Ok((frames, world))
}
