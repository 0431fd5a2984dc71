//! Temporal ensembling in closed-loop evaluation (`EvalConfig::ensemble`): what it changes and
//! what it must leave alone.

use sim::{evaluate, Action, EvalConfig, EvalReport, Expert, Observation, Policy, SimError, Suite};

/// The noise-free expert's action for the observed state, repeated `chunk` times: a chunking
/// policy whose later actions go stale, so how the overlapping chunks are combined matters.
struct RepeatingExpert {
    chunk: usize,
}

impl Policy for RepeatingExpert {
    fn name(&self) -> &str {
        "repeating-expert"
    }
    fn reset(&mut self, _instruction: &str) -> Result<(), SimError> {
        Ok(())
    }
    fn act(&mut self, obs: &Observation) -> Result<Vec<Action>, SimError> {
        let task = sim::task::find_task(&obs.instruction).expect("a benchmark instruction");
        let (a, _) = Expert::new(task, 0.0, 0).act(&obs.world);
        Ok(vec![a; self.chunk])
    }
    fn needs_images(&self) -> bool {
        false
    }
}

fn run(chunk: usize, ensemble: Option<f32>) -> EvalReport {
    let cfg = EvalConfig {
        suites: vec![Suite::Goal],
        episodes_per_task: 2,
        replan: 2,
        ensemble,
        max_steps: Some(60),
        ..EvalConfig::default()
    };
    evaluate(&mut RepeatingExpert { chunk }, &cfg).unwrap()
}

/// The report without the field that names the setting.
fn outcome(r: &EvalReport) -> String {
    let mut json = serde_json::to_value(r).unwrap();
    json.as_object_mut().unwrap().remove("ensemble");
    json.to_string()
}

#[test]
fn ensembling_mixes_overlapping_chunks_only() {
    let plain = run(8, None);
    assert_eq!(plain.ensemble, None);
    // the mean of the overlapping chunks executes other actions than the newest chunk's
    let mean = run(8, Some(0.0));
    assert_eq!(mean.ensemble, Some(0.0));
    assert!(mean.markdown().contains("temporal ensemble decay 0"));
    assert_ne!(outcome(&mean), outcome(&plain));
    // a decay so steep that older predictions weigh nothing is the newest chunk alone
    assert_eq!(outcome(&run(8, Some(60.0))), outcome(&plain));
    // chunks that never overlap (one action each, or exactly `replan` actions) are untouched
    assert_eq!(outcome(&run(1, Some(0.0))), outcome(&run(1, None)));
    assert_eq!(outcome(&run(2, Some(0.0))), outcome(&run(2, None)));
}

#[test]
fn a_bad_decay_is_an_error() {
    let cfg = EvalConfig {
        suites: vec![Suite::Goal],
        episodes_per_task: 1,
        ensemble: Some(-0.5),
        ..EvalConfig::default()
    };
    let err = evaluate(&mut RepeatingExpert { chunk: 8 }, &cfg)
        .unwrap_err()
        .to_string();
    assert!(err.contains("temporal ensemble decay"), "{err}");
}
