//! The scripted expert: solves every task from any initial state by feedback on the world
//! state, with optional action noise, and writes a three-part CoT for every frame.

use crate::rng::Rng;
use crate::task::{Goal, Relation, Task};
use crate::world::{Action, World, MAX_DELTA_POS, MAX_DELTA_YAW, WORKSPACE_MAX};

/// What the expert is doing this step (the "action formulation" of the CoT).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    LiftToTravel,
    MoveAboveObject,
    LowerToObject,
    Grasp,
    ReopenAfterMiss,
    MoveAboveTarget,
    LowerOntoTarget,
    Release,
    Done,
}

/// Horizontal distance within which the expert descends, and within which it grasps / releases.
const COARSE: f32 = 0.015;
const FINE: f32 = 0.004;

pub struct Expert {
    task: Task,
    noise: f32,
    rng: Rng,
}

/// Where the expert wants the fingertip to go, and the gripper command.
struct Plan {
    target: [f32; 3],
    grip: f32,
    phase: Phase,
    subtask: Option<usize>,
    place_xy: Option<[f32; 2]>,
}

impl Expert {
    /// `noise`: std of Gaussian noise added to the translation actions (0 = none).
    pub fn new(task: Task, noise: f32, seed: u64) -> Self {
        Self {
            task,
            noise: noise.max(0.0),
            rng: Rng::new(seed),
        }
    }

    pub fn task(&self) -> &Task {
        &self.task
    }

    /// The next action and the frame's CoT text.
    pub fn act(&mut self, w: &World) -> (Action, String) {
        let n = w.objects.len();
        let valid = w.check().is_ok()
            && self.task.objects.len() == n
            && self.task.goals.iter().all(|g| g.obj < n && g.target < n);
        if !valid {
            let msg = "<think>State: the world does not match the task. Location: unknown. Action: stay.</think>";
            return ([0.0; 7], msg.to_string());
        }
        let plan = self.plan(w);
        let p = w.gripper.pos;
        let mut a = [0.0f32; 7];
        for k in 0..3 {
            a[k] = ((plan.target[k] - p[k]) / MAX_DELTA_POS).clamp(-1.0, 1.0);
            let moving = !matches!(plan.phase, Phase::Done | Phase::Grasp | Phase::Release);
            if self.noise > 0.0 && moving {
                a[k] = (a[k] + self.noise * self.rng.normal()).clamp(-1.0, 1.0);
            }
        }
        a[5] = (-w.gripper.yaw / MAX_DELTA_YAW).clamp(-1.0, 1.0);
        a[6] = plan.grip;
        let cot = self.cot(w, &plan);
        (a, cot)
    }

    fn travel_height(&self, w: &World, moving: &[usize]) -> f32 {
        let top = w
            .objects
            .iter()
            .enumerate()
            .filter(|(i, _)| !moving.contains(i))
            .map(|(_, o)| o.top())
            .fold(0.0f32, f32::max);
        let carried = moving
            .iter()
            .map(|&i| w.gripper.pos[2] - w.objects[i].pos[2])
            .fold(0.0f32, f32::max);
        (top + carried + 0.035).min(WORKSPACE_MAX[2])
    }

    /// Where to set `g.obj` down: the target's centre, or a free spot in a container.
    fn place_xy(&self, w: &World, g: &Goal, moving: &[usize]) -> [f32; 2] {
        let t = &w.objects[g.target];
        let c = [t.pos[0], t.pos[1]];
        if g.rel == Relation::On {
            return c;
        }
        let off = (t.inner_half() - w.objects[g.obj].half - 0.004).max(0.0);
        let cands = [
            [0.0, 0.0],
            [-off, -off],
            [off, -off],
            [-off, off],
            [off, off],
            [-off, 0.0],
            [off, 0.0],
        ];
        for d in cands {
            let (x, y) = (c[0] + d[0], c[1] + d[1]);
            if w.fits_in(g.obj, g.target, x, y, moving) {
                return [x, y];
            }
        }
        c
    }

    fn plan(&self, w: &World) -> Plan {
        let p = w.gripper.pos;
        let grip_now = if w.gripper.closed { 1.0 } else { -1.0 };
        let Some(k) = self.task.current_subtask(w) else {
            let up = [p[0], p[1], (p[2] + 0.05).min(WORKSPACE_MAX[2])];
            let target = if w.held.is_some() { p } else { up };
            return Plan {
                target,
                grip: if w.held.is_some() { -1.0 } else { grip_now },
                phase: Phase::Done,
                subtask: None,
                place_xy: None,
            };
        };
        let g = self.task.goals[k];
        let moving = w.moving_set();
        let travel = self.travel_height(w, &moving);
        let xy_to = |x: f32, y: f32| (p[0] - x).hypot(p[1] - y);
        let mk = |target, grip, phase, place_xy| Plan {
            target,
            grip,
            phase,
            subtask: Some(k),
            place_xy,
        };
        match w.held {
            Some(h) if h == g.obj => {
                let o = &w.objects[h];
                let place = self.place_xy(w, &g, &moving);
                let off = [p[0] - o.pos[0], p[1] - o.pos[1]];
                let (tx, ty) = (place[0] + off[0], place[1] + off[1]);
                let d = xy_to(tx, ty);
                let surface = w.surface_under(h, o.pos[0], o.pos[1], &moving);
                let above = o.pos[2] - surface;
                if d > COARSE {
                    if p[2] < travel - 0.01 && d > COARSE {
                        mk([p[0], p[1], travel], 1.0, Phase::LiftToTravel, Some(place))
                    } else {
                        mk(
                            [tx, ty, p[2].max(travel)],
                            1.0,
                            Phase::MoveAboveTarget,
                            Some(place),
                        )
                    }
                } else if d > FINE && above <= 0.003 {
                    // down but slightly off: correct sideways at this height
                    mk([tx, ty, p[2]], 1.0, Phase::LowerOntoTarget, Some(place))
                } else if above > 0.003 {
                    let z = p[2] - above;
                    mk([tx, ty, z], 1.0, Phase::LowerOntoTarget, Some(place))
                } else {
                    mk(p, -1.0, Phase::Release, Some(place))
                }
            }
            Some(_) => mk(p, -1.0, Phase::Release, None),
            None if w.gripper.closed => mk(
                [p[0], p[1], p[2] + 0.02],
                -1.0,
                Phase::ReopenAfterMiss,
                None,
            ),
            None => {
                let o = &w.objects[g.obj];
                // Blocks are grasped from the top centre, containers by the rim.
                let gx = if o.kind.is_container() {
                    o.pos[0] + o.inner_half()
                } else {
                    o.pos[0]
                };
                let (gy, gz) = (o.pos[1], o.top());
                let d = xy_to(gx, gy);
                let above = p[2] - gz;
                if d > COARSE {
                    if p[2] < travel - 0.01 && d > COARSE {
                        mk([p[0], p[1], travel], -1.0, Phase::LiftToTravel, None)
                    } else {
                        mk(
                            [gx, gy, p[2].max(travel)],
                            -1.0,
                            Phase::MoveAboveObject,
                            None,
                        )
                    }
                } else if d > FINE && above <= 0.004 {
                    mk([gx, gy, p[2]], -1.0, Phase::LowerToObject, None)
                } else if above > 0.004 {
                    mk([gx, gy, gz], -1.0, Phase::LowerToObject, None)
                } else {
                    mk(p, 1.0, Phase::Grasp, None)
                }
            }
        }
    }

    fn cot(&self, w: &World, plan: &Plan) -> String {
        let t = &self.task;
        let n = t.goals.len();
        let grip = match (w.gripper.closed, w.held) {
            (_, Some(h)) => format!("gripper closed, holding the {}", t.names[h]),
            (true, None) => "gripper closed, empty".to_string(),
            (false, None) => "gripper open".to_string(),
        };
        let p = w.gripper.pos;
        let Some(k) = plan.subtask else {
            return format!(
                "<think>State: all {n} sub-task(s) done, {grip}. Location: gripper at ({:.2}, {:.2}, {:.2}). Action: move up and stay; the task is complete.</think>",
                p[0], p[1], p[2]
            );
        };
        let g = t.goals[k];
        let done = t.goals.iter().filter(|g| g.satisfied(w)).count();
        let progress = match plan.phase {
            Phase::LiftToTravel if w.held.is_some() => "carrying",
            Phase::LiftToTravel | Phase::MoveAboveObject | Phase::LowerToObject | Phase::Grasp => {
                "reaching"
            }
            Phase::ReopenAfterMiss => "grasp missed",
            Phase::MoveAboveTarget | Phase::LowerOntoTarget => "carrying",
            Phase::Release => "placing",
            Phase::Done => "done",
        };
        let (o, tg) = (&w.objects[g.obj], &w.objects[g.target]);
        let (on, tn) = (&t.names[g.obj], &t.names[g.target]);
        let dx = o.pos[0] - tg.pos[0];
        let dy = o.pos[1] - tg.pos[1];
        let mut rel = Vec::new();
        if dx.abs() >= 0.01 {
            rel.push(format!(
                "{:.2} m {}",
                dx.abs(),
                if dx < 0.0 { "left of" } else { "right of" }
            ));
        }
        if dy.abs() >= 0.01 {
            rel.push(format!(
                "{:.2} m {}",
                dy.abs(),
                if dy < 0.0 { "in front of" } else { "behind" }
            ));
        }
        let rel = if rel.is_empty() {
            "right over".to_string()
        } else {
            rel.join(" and ")
        };
        let action = match plan.phase {
            Phase::LiftToTravel => "lift the gripper to a safe height".to_string(),
            Phase::MoveAboveObject => format!("move above the {on}"),
            Phase::LowerToObject => format!("lower the gripper onto the {on}"),
            Phase::Grasp => format!("close the gripper to grasp the {on}"),
            Phase::ReopenAfterMiss => "open the gripper and retry".to_string(),
            Phase::MoveAboveTarget => format!("carry the {on} above the {tn}"),
            Phase::LowerOntoTarget => {
                let prep = if g.rel == Relation::In {
                    "into"
                } else {
                    "onto"
                };
                format!("lower the {on} {prep} the {tn}")
            }
            Phase::Release => "open the gripper to release".to_string(),
            Phase::Done => "stay".to_string(),
        };
        let spot = match plan.place_xy {
            Some([x, y]) => format!(", set-down spot ({x:.2}, {y:.2})"),
            None => String::new(),
        };
        format!(
            "<think>State: sub-task {}/{} ({}), {}, {} of {} done, {}. Location: {} at ({:.2}, {:.2}, {:.2}), {} the {} at ({:.2}, {:.2}){}; gripper at ({:.2}, {:.2}, {:.2}). Action: {}.</think>",
            k + 1,
            n,
            t.subtasks[k],
            progress,
            done,
            n,
            grip,
            on,
            o.pos[0],
            o.pos[1],
            o.pos[2],
            rel,
            tn,
            tg.pos[0],
            tg.pos[1],
            spot,
            p[0],
            p[1],
            p[2],
            action
        )
    }
}
