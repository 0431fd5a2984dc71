//! The scripted expert solves every suite; random and noop policies do not.

use sim::{evaluate, EvalConfig, ExpertPolicy, NoopPolicy, RandomPolicy, Suite};

fn cfg(episodes: usize) -> EvalConfig {
    EvalConfig {
        episodes_per_task: episodes,
        rollouts_per_suite: 0,
        ..EvalConfig::default()
    }
}

#[test]
fn expert_solves_every_suite() {
    let mut p = ExpertPolicy::new(0.0, 1);
    let r = evaluate(&mut p, &cfg(50)).unwrap();
    for s in &r.suites {
        eprintln!(
            "expert {}: {:.3} over {} episodes, mean steps {:.1}",
            s.suite, s.success_rate, s.episodes, s.mean_steps
        );
        for t in &s.tasks {
            eprintln!(
                "  task {} {:.2} {:.1}",
                t.task_index, t.success_rate, t.mean_steps
            );
        }
    }
    for s in &r.suites {
        assert!(s.episodes >= 50);
        assert!(s.success_rate >= 0.98, "{} {}", s.suite, s.success_rate);
    }
}

#[test]
fn noisy_expert_still_solves_every_suite() {
    let mut p = ExpertPolicy::new(0.3, 2);
    let r = evaluate(&mut p, &cfg(10)).unwrap();
    for s in &r.suites {
        eprintln!("noisy expert {}: {:.3}", s.suite, s.success_rate);
        assert!(s.success_rate >= 0.95, "{} {}", s.suite, s.success_rate);
    }
}

#[test]
fn random_and_noop_fail() {
    let mut noop = NoopPolicy;
    let r = evaluate(&mut noop, &cfg(10)).unwrap();
    assert_eq!(r.overall, 0.0);
    let mut rnd = RandomPolicy::new(3, 8);
    let r = evaluate(&mut rnd, &cfg(10)).unwrap();
    for s in &r.suites {
        eprintln!("random {}: {:.3}", s.suite, s.success_rate);
        assert!(s.success_rate <= 0.05, "{} {}", s.suite, s.success_rate);
    }
    assert_eq!(r.suites.len(), Suite::ALL.len());
}
