//! Why a policy fails, read off the simulator at every closing of the gripper: did it then hold
//! the object the current sub-task needs, another object, or nothing, and how far (horizontally
//! and above its top) was the fingertip from that object? A success rate alone cannot tell a
//! policy that goes to the wrong place from one that closes a moment too early.

use crate::task::Task;
use crate::world::World;
use serde::{Deserialize, Serialize};

/// One episode's gripper closings.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct GraspLog {
    /// Times the gripper went from open to closed.
    pub closes: usize,
    /// Closings after which the gripper held the current sub-task's object ...
    pub held_target: usize,
    /// ... another object (the rest held nothing).
    pub held_other: usize,
    /// At each closing: horizontal distance (m) from the fingertip to the centre of the current
    /// sub-task's object.
    pub target_distance_m: Vec<f32>,
    /// At each closing: fingertip height above that object's top (m; negative = below it).
    pub above_target_top_m: Vec<f32>,
}

impl GraspLog {
    /// Record the step `before` → `after` if it closed the gripper. Closings with every
    /// sub-task done (nothing left to grasp) are not counted.
    pub fn observe(&mut self, task: &Task, before: &World, after: &World) {
        if before.gripper.closed || !after.gripper.closed {
            return;
        }
        let Some(k) = task.current_subtask(before) else {
            return;
        };
        let Some(target) = before.objects.get(task.goals[k].obj) else {
            return;
        };
        let p = after.gripper.pos;
        self.closes += 1;
        match after.held {
            Some(h) if h == task.goals[k].obj => self.held_target += 1,
            Some(_) => self.held_other += 1,
            None => {}
        }
        let distance = (p[0] - target.pos[0]).hypot(p[1] - target.pos[1]);
        self.target_distance_m.push(distance);
        self.above_target_top_m.push(p[2] - target.top());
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
        let (mut episodes, mut closes, mut target, mut other) = (0, 0, 0, 0);
        let (mut distances, mut heights) = (Vec::new(), Vec::new());
        for log in logs {
            episodes += 1;
            closes += log.closes;
            target += log.held_target;
            other += log.held_other;
            distances.extend_from_slice(&log.target_distance_m);
            heights.extend_from_slice(&log.above_target_top_m);
        }
        let fraction = |n: usize| n as f32 / closes.max(1) as f32;
        Self {
            closes_per_episode: closes as f32 / episodes.max(1) as f32,
            held_target: fraction(target),
            held_other: fraction(other),
            held_nothing: if closes == 0 {
                0.0
            } else {
                fraction(closes - target - other)
            },
            median_target_distance_m: median(distances),
            median_above_target_top_m: median(heights),
        }
    }
}

fn median(mut v: Vec<f32>) -> Option<f32> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f32::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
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
