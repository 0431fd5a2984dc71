//! The grasp log reads the expert's closings as one clean grasp of the right object per pick,
//! and a random policy's as mostly empty-handed and far from the target.

use sim::{evaluate, EvalConfig, ExpertPolicy, Held, RandomPolicy, Suite};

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
    let markdown = r.markdown();
    assert!(
        markdown.contains("| object | 1.0 | 100% | 0% | 0% |"),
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
}
