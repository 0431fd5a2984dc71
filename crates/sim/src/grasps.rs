//! Why a policy fails, read off the simulator at every closing of the gripper: did it then hold
//! the object the current sub-task needs, another object, or nothing, and how far (horizontally
//! and above its top) was the fingertip from that object? A success rate alone cannot tell a
//! policy that goes to the wrong place from one that closes a moment too early.

use crate::task::Task;
use crate::world::World;
use serde::{Deserialize, Serialize};

/// What a closing gripper then held.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Held {
    /// The object the current sub-task needs.
    Target,
    Other,
    Nothing,
}

/// One closing of the gripper, against the current sub-task's object.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct Closing {
    pub held: Held,
    /// Horizontal distance (m) from the fingertip to the object's centre.
    pub xy_to_target_m: f32,
    /// Fingertip height above the object's top (m; negative = below it).
    pub above_target_top_m: f32,
    /// Where it happened: the fingertip's and the object's table xy (m), so closings can be
    /// mapped per task (absent in reports written before they were recorded).
    #[serde(default)]
    pub gripper_xy: [f32; 2],
    #[serde(default)]
    pub target_xy: [f32; 2],
}

/// One episode's gripper closings, in order.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct GraspLog {
    pub closings: Vec<Closing>,
}

impl GraspLog {
    /// Record a closing of the gripper in the step that led to `after`. `subtask` is the
    /// current sub-task before that step (a grasp can undo an earlier sub-task, so it is not
    /// read off `after`); closings with every sub-task done are not counted.
    pub fn record_closing(&mut self, task: &Task, subtask: Option<usize>, after: &World) {
        let Some(obj) = subtask.map(|k| task.goals[k].obj) else {
            return;
        };
        let Some(target) = after.objects.get(obj) else {
            return;
        };
        let p = after.gripper.pos;
        self.closings.push(Closing {
            held: match after.held {
                Some(h) if h == obj => Held::Target,
                Some(_) => Held::Other,
                None => Held::Nothing,
            },
            xy_to_target_m: (p[0] - target.pos[0]).hypot(p[1] - target.pos[1]),
            above_target_top_m: p[2] - target.top(),
            gripper_xy: [p[0], p[1]],
            target_xy: [target.pos[0], target.pos[1]],
        });
    }
}

/// A suite's closings, pooled over its episodes.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct GraspSummary {
    pub closes_per_episode: f32,
    /// Fractions of all closings (0 when there were none).
    pub held_target: f32,
    pub held_other: f32,
    pub held_nothing: f32,
    /// Medians over all closings (None when there were none).
    pub median_target_distance_m: Option<f32>,
    pub median_above_target_top_m: Option<f32>,
}

impl GraspSummary {
    pub fn of<'a>(logs: impl IntoIterator<Item = &'a GraspLog>) -> Self {
        let mut episodes = 0;
        let mut all: Vec<Closing> = Vec::new();
        for log in logs {
            episodes += 1;
            all.extend_from_slice(&log.closings);
        }
        let fraction = |held: Held| {
            all.iter().filter(|c| c.held == held).count() as f32 / all.len().max(1) as f32
        };
        Self {
            closes_per_episode: all.len() as f32 / (episodes as f32).max(1.0),
            held_target: fraction(Held::Target),
            held_other: fraction(Held::Other),
            held_nothing: fraction(Held::Nothing),
            median_target_distance_m: median(all.iter().map(|c| c.xy_to_target_m).collect()),
            median_above_target_top_m: median(all.iter().map(|c| c.above_target_top_m).collect()),
        }
    }
}

/// The median of `v` ([`numeric::quantile::median`]; None when empty).
pub(crate) fn median(v: Vec<f32>) -> Option<f32> {
    if v.is_empty() {
        return None;
    }
    let v: Vec<f64> = v.into_iter().map(f64::from).collect();
    Some(numeric::quantile::median(&v) as f32)
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn median_of_odd_even_and_empty() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(Vec::new()), None);
    }
}
