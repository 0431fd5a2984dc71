//! Episodes run in lockstep with batched queries (`EvalConfig::batch`): for a policy that is a
//! function of the observation alone, the report must not depend on the batch size.

use sim::{evaluate, Action, EvalConfig, EvalReport, Expert, Observation, Policy, SimError, Suite};

/// The noise-free expert, built afresh for every observation (so a pure function of the state),
/// counting the batches it is given.
struct StatelessExpert {
    resets: usize,
    largest_batch: usize,
    batched_queries: usize,
}

impl StatelessExpert {
    fn new() -> Self {
        Self {
            resets: 0,
            largest_batch: 0,
            batched_queries: 0,
        }
    }
}

impl Policy for StatelessExpert {
    fn name(&self) -> &str {
        "stateless-expert"
    }
    fn reset(&mut self, instruction: &str) -> Result<(), SimError> {
        self.resets += 1;
        assert!(sim::task::find_task(instruction).is_some());
        Ok(())
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Action>, SimError> {
        // a batch can hold several tasks' episodes: the task comes with each observation
        let task = sim::task::find_task(&obs.instruction).expect("a benchmark instruction");
        let (a, _) = Expert::new(task, 0.0, 0).act(&obs.world);
        Ok(vec![a])
    }
    fn max_batch(&self) -> usize {
        usize::MAX
    }
    fn act_batch(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Action>>, SimError> {
        self.largest_batch = self.largest_batch.max(obs.len());
        self.batched_queries += 1;
        obs.iter().map(|o| self.act(o)).collect()
    }
    fn needs_images(&self) -> bool {
        false
    }
}

/// What a report says, episode by episode and rollout by rollout.
fn outcome(r: &EvalReport) -> (String, Vec<(usize, usize, bool, usize)>) {
    let mut json = serde_json::to_value(r).unwrap();
    json.as_object_mut().unwrap().remove("batch");
    let rollouts = r
        .rollouts
        .iter()
        .map(|k| (k.task_index, k.init_index, k.success, k.frames.len()))
        .collect();
    (json.to_string(), rollouts)
}

#[test]
fn batched_episodes_give_the_report_of_one_at_a_time() {
    // in 90 steps the expert finishes every object task and a few long ones, so the report
    // has both outcomes and the rollout strip picks a first failure
    let cfg = EvalConfig {
        suites: vec![Suite::Object, Suite::Long],
        episodes_per_task: 5,
        max_steps: Some(90),
        ..EvalConfig::default()
    };
    let mut one = StatelessExpert::new();
    let sequential = evaluate(&mut one, &cfg).unwrap();
    assert_eq!((sequential.batch, one.batched_queries), (1, 0));
    let long = &sequential.suites[1];
    assert!(
        long.successes > 0 && long.successes < long.episodes,
        "{} of {}",
        long.successes,
        long.episodes
    );
    assert!(sequential.rollouts.iter().any(|r| !r.success));

    for batch in [2, 5, 64] {
        let mut batched = StatelessExpert::new();
        let report = evaluate(
            &mut batched,
            &EvalConfig {
                batch,
                ..cfg.clone()
            },
        )
        .unwrap();
        assert_eq!(report.batch, batch);
        // batches run across the tasks of a suite (7 object tasks × 5 episodes)
        assert_eq!(batched.largest_batch, batch.min(35), "batch {batch}");
        assert_eq!(batched.resets, one.resets, "one reset per episode");
        assert_eq!(outcome(&report), outcome(&sequential), "batch {batch}");
        assert!(report.markdown().contains("episodes per batch"));
    }
}

#[test]
fn policies_with_per_episode_state_are_not_batched() {
    let cfg = EvalConfig {
        suites: vec![Suite::Goal],
        episodes_per_task: 3,
        batch: 8,
        ..EvalConfig::default()
    };
    let mut expert = sim::make_policy("expert", 0).unwrap();
    let report = evaluate(expert.as_mut(), &cfg).unwrap();
    assert_eq!((report.batch, report.overall), (1, 1.0));
    let zero = EvalConfig { batch: 0, ..cfg };
    let e = evaluate(expert.as_mut(), &zero).unwrap_err().to_string();
    assert!(e.contains("batch must be at least 1"), "{e}");
}

#[test]
fn a_batch_answered_with_the_wrong_number_of_chunks_is_an_error() {
    struct Short(StatelessExpert);
    impl Policy for Short {
        fn name(&self) -> &str {
            "short"
        }
        fn reset(&mut self, instruction: &str) -> Result<(), SimError> {
            self.0.reset(instruction)
        }
        fn act(&mut self, obs: &Observation) -> Result<Vec<Action>, SimError> {
            self.0.act(obs)
        }
        fn max_batch(&self) -> usize {
            4
        }
        fn act_batch(&mut self, obs: &[Observation]) -> Result<Vec<Vec<Action>>, SimError> {
            let mut chunks = self.0.act_batch(obs)?;
            chunks.pop();
            Ok(chunks)
        }
        fn needs_images(&self) -> bool {
            false
        }
    }
    let cfg = EvalConfig {
        suites: vec![Suite::Spatial],
        episodes_per_task: 3,
        batch: 3,
        ..EvalConfig::default()
    };
    let e = evaluate(&mut Short(StatelessExpert::new()), &cfg)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("short") && e.contains("2 chunks for 3 observations"),
        "{e}"
    );
}
