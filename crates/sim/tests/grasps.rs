//! The grasp log reads the expert's closings as one clean grasp of the right object per pick,
//! and a random policy's as mostly empty-handed and far from the target; the agreement with
//! the expert is total for the expert and chance-level for a random policy.

use sim::world::Action;
use sim::{
    evaluate, EvalConfig, ExpertPolicy, Held, Observation, Policy, RandomPolicy, SimError, Suite,
};

fn cfg(suites: Vec<Suite>, episodes: usize) -> EvalConfig {
    EvalConfig {
        suites,
        episodes_per_task: episodes,
        rollouts_per_suite: 0,
        ..EvalConfig::default()
    }
}

#[test]
fn expert_closes_once_per_pick_on_the_target() {
    let mut p = ExpertPolicy::new(0.0, 1);
    let r = evaluate(&mut p, &cfg(vec![Suite::Object, Suite::Long], 5)).unwrap();
    for e in &r.episodes {
        let picks = sim::task::Suite::tasks(e.suite)[e.task_index].goals.len();
        assert!(e.success);
        assert_eq!(e.grasps.closings.len(), picks, "{:?}", e);
        assert!(
            e.grasps.closings.iter().all(|c| c.held == Held::Target),
            "{:?}",
            e
        );
        // where: the first pick's object has not moved yet, and the offset is the xy distance
        let task = &sim::task::Suite::tasks(e.suite)[e.task_index];
        let start = task.initial_state(e.init_index).unwrap();
        let first = &e.grasps.closings[0];
        let at = start.objects[task.goals[0].obj].pos;
        assert!(
            (first.target_xy[0] - at[0]).abs() < 1e-6 && (first.target_xy[1] - at[1]).abs() < 1e-6
        );
        for c in &e.grasps.closings {
            let d = (c.gripper_xy[0] - c.target_xy[0]).hypot(c.gripper_xy[1] - c.target_xy[1]);
            assert!((d - c.xy_to_target_m).abs() < 1e-6, "{c:?}");
        }
    }
    let object = &r.suites[0].grasps;
    assert_eq!(object.closes_per_episode, 1.0);
    assert_eq!(
        (object.held_target, object.held_other, object.held_nothing),
        (1.0, 0.0, 0.0)
    );
    // blocks are grasped at the top centre (within the expert's 4-mm tolerance), at the top
    let d = object.median_target_distance_m.unwrap();
    let h = object.median_above_target_top_m.unwrap();
    assert!(d < 0.005, "median xy offset {d}");
    assert!(
        (-0.001..=0.005).contains(&h),
        "median height above the top {h}"
    );
    for e in &r.episodes {
        assert_eq!((e.subtasks_done, e.subtask_fraction()), (e.subtasks, 1.0));
    }
    assert!(r.suites.iter().all(|s| s.subtasks_done == 1.0));
    let markdown = r.markdown();
    assert!(
        markdown.contains("| object | 1.0 | 100% | 0% | 0% |"),
        "{markdown}"
    );
    for s in &r.suites {
        let a = &s.agreement;
        assert_eq!(
            (a.gripper_agreement, a.xy_within_30deg),
            (1.0, 1.0),
            "{a:?}"
        );
        assert!(a.median_xy_angle_deg.unwrap() < 1e-2, "{a:?}");
    }
    assert!(
        markdown.contains("## Agreement with the expert")
            && markdown.contains("| object | 0.0 | 100% | 100% |"),
        "{markdown}"
    );
}

#[test]
fn random_policy_closes_far_from_the_target() {
    let mut p = RandomPolicy::new(3, 8);
    let r = evaluate(&mut p, &cfg(vec![Suite::Object], 5)).unwrap();
    let g = &r.suites[0].grasps;
    eprintln!("{}", r.grasp_table());
    assert!(g.closes_per_episode > 1.0, "{g:?}");
    assert!(g.held_target < 0.2, "{g:?}");
    assert!((g.held_target + g.held_other + g.held_nothing - 1.0).abs() < 1e-6);
    assert!(g.median_target_distance_m.unwrap() > 0.03, "{g:?}");
    let a = &r.suites[0].agreement;
    let angle = a.median_xy_angle_deg.unwrap();
    assert!((60.0..120.0).contains(&angle), "{a:?}");
    assert!((0.3..0.7).contains(&a.gripper_agreement), "{a:?}");
}

/// The expert until the task's first sub-task holds, then still (gripper as last commanded).
struct FirstSubtaskOnly {
    expert: ExpertPolicy,
    task: Option<sim::task::Task>,
    grip: f32,
}

impl Policy for FirstSubtaskOnly {
    fn name(&self) -> &str {
        "first-subtask-only"
    }
    fn reset(&mut self, instruction: &str) -> Result<(), SimError> {
        self.task = sim::task::find_task(instruction);
        self.expert.reset(instruction)
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Action>, SimError> {
        let task = self.task.as_ref().expect("reset first");
        if task.current_subtask(&obs.world) != Some(0) {
            return Ok(vec![[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, self.grip]]);
        }
        let chunk = self.expert.act(obs)?;
        self.grip = chunk[0][6];
        Ok(chunk)
    }
    fn needs_images(&self) -> bool {
        false
    }
}

#[test]
fn sub_tasks_done_credit_a_long_task_half_done() {
    let mut p = FirstSubtaskOnly {
        expert: ExpertPolicy::new(0.0, 1),
        task: None,
        grip: -1.0,
    };
    let r = evaluate(&mut p, &cfg(vec![Suite::Long], 1)).unwrap();
    for e in &r.episodes {
        assert!(!e.success);
        assert_eq!(e.subtasks_done, 1, "{e:?}");
        assert!(e.subtasks >= 2);
    }
    let long = &r.suites[0];
    assert_eq!(long.success_rate, 0.0);
    // five tasks of two sub-tasks and one of three: (5 / 2 + 1 / 3) / 6
    let want = (5.0 / 2.0 + 1.0 / 3.0) / 6.0;
    assert!(
        (long.subtasks_done - want).abs() < 1e-6,
        "{}",
        long.subtasks_done
    );
    assert!(r.markdown().contains(&format!(
        "| **long** | all | (max 360 steps) | **0.0%** | {:.1}% |",
        100.0 * want
    )));
}
