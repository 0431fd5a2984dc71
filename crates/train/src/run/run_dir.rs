//! The output directory before a run writes to it: whether it already holds a run, and what
//! [`Start`] says to do then — refuse, remove that run's files, or continue it from its newest
//! checkpoint when the config differs only in keys a resume may change ([`RESUMABLE`]).

use super::outputs::{METRICS_FILE, RUN_CONFIG_FILE};
use crate::config::TrainConfig;
use crate::plots::{LOSS_PLOT, LR_PLOT};
use crate::{Result, TrainError};
use runtime::layout::{CHECKPOINTS, NORMALIZATION, POLICY_CONFIG, TEACHER_STATS};
use serde_json::Value;
use std::path::Path;

/// What a run does with an output directory that already holds a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Start {
    /// A new run: an error when the directory holds a run already (`dualcot train`).
    #[default]
    New,
    /// Continue the run in the directory from its newest checkpoint (`--resume`); a directory
    /// without a run starts a new one, so a job restarted with the same command resumes.
    Resume,
    /// Remove the earlier run's files ([`RUN_FILES`]), then start a new run (`--overwrite`).
    Overwrite,
}

/// The entries `dualcot train` writes into `output.dir`, and the `.tmp` names its atomic writes
/// use on the way. `teacher_cache/` is not among them: its files are keyed by teacher, feature
/// shape and a fingerprint of the dataset and rebuilt when stale, so a new run cannot take
/// another's features from it, and runs may share it (`data.teacher_cache_dir`).
pub const RUN_FILES: &[&str] = &[
    RUN_CONFIG_FILE,
    NORMALIZATION,
    TEACHER_STATS,
    METRICS_FILE,
    LOSS_PLOT,
    LR_PLOT,
    "aux_lm",
    CHECKPOINTS,
];

/// Config keys (dotted; `section.*` for a whole section) a resume may change: what to train
/// further and how a step is computed or written, never what the weights were trained on or
/// how a step updates them. The rest is refused by name: a resume that changed them would
/// continue another training than the one its checkpoint holds.
pub const RESUMABLE: &[&str] = &[
    // how far to train: the schedule's total moves with it (a run resumed to more steps decays
    // over the new total), and `optim.minutes` budgets this command, not the run so far
    "optim.steps",
    "optim.minutes",
    // how a step is computed, not what it computes: micro-batches on threads and the sharding
    // of the optimizer over ranks, like the rank count itself, which a resume may change too
    "optim.data_parallel",
    "optim.zero",
    // how long the ranks wait for each other, and how many bad steps are tolerated
    "optim.dist_timeout_s",
    "optim.max_nan_steps",
    // a grown or moved dataset (the checkpoint's normalisation is kept, and said so), read by
    // as many loader threads as wanted (the same batches in the same order) with or without
    // decoded frames kept in memory, the teacher's features live or from a cache (the same
    // values) in any directory
    "data.dataset",
    "data.workers",
    "data.frame_cache_mb",
    "data.teacher_cache",
    "data.teacher_cache_dir",
    // where and how often the run writes checkpoints and metrics, how many it keeps
    "output.*",
];

/// Prepares `cfg.output.dir` for a run started as `start`, before anything is written: a
/// directory without a run's files is left as it is; one with them is an error naming it
/// ([`Start::New`]), is cleared of them ([`Start::Overwrite`]; other files stay), or has its
/// newest checkpoint's config compared with `cfg` ([`Start::Resume`]). Rank 0 alone calls this.
pub fn prepare(cfg: &TrainConfig, start: Start) -> Result<()> {
    let out = &cfg.output.dir;
    let found = run_files_in(out);
    if found.is_empty() {
        return Ok(());
    }
    match start {
        Start::New => Err(TrainError::input(format!(
            "{} already holds a training run ({}): pass --resume to continue it from its newest \
             checkpoint, or --overwrite to remove that run's files and start a new one (or set \
             output.dir to another directory)",
            out.display(),
            found.join(", ")
        ))),
        Start::Overwrite => {
            for name in &found {
                remove(&out.join(name))?;
            }
            println!(
                "a new run in {} over the earlier one: removed its {}",
                out.display(),
                found.join(", ")
            );
            Ok(())
        }
        Start::Resume => check_resume(cfg, &found),
    }
}

/// The [`RUN_FILES`] (and their `.tmp` names) present in `out`, in that order.
fn run_files_in(out: &Path) -> Vec<String> {
    RUN_FILES
        .iter()
        .flat_map(|name| [name.to_string(), format!("{name}.tmp")])
        .filter(|name| out.join(name).symlink_metadata().is_ok())
        .collect()
}

fn remove(path: &Path) -> Result<()> {
    let meta = path
        .symlink_metadata()
        .map_err(|e| TrainError::io(path, e))?;
    let removed = if meta.is_dir() {
        std::fs::remove_dir_all(path)
    } else {
        std::fs::remove_file(path)
    };
    removed.map_err(|e| TrainError::io(path, e))
}

/// A resume: the newest checkpoint's config (or, in a checkpoint without one, the run's
/// `train_config.json`) against `cfg`. Changes to [`RESUMABLE`] keys are printed, any other is
/// an error naming every such key with both values.
fn check_resume(cfg: &TrainConfig, found: &[String]) -> Result<()> {
    let out = &cfg.output.dir;
    let Some(checkpoint) = runtime::checkpoint::latest(out)? else {
        return Err(TrainError::input(format!(
            "--resume: {} holds files of a run ({}) but no finished checkpoint to continue from; \
             pass --overwrite instead to remove them and start a new run",
            out.display(),
            found.join(", ")
        )));
    };
    let saved = [checkpoint.join(POLICY_CONFIG), out.join(RUN_CONFIG_FILE)]
        .iter()
        .find_map(|p| saved_train_config(p).map(|v| (p.clone(), v)));
    let Some((source, saved)) = saved else {
        return Err(TrainError::input(format!(
            "--resume: neither {} nor {} says which config {} was trained with (a \"train\" \
             object), so a resume cannot check it continues the same run",
            checkpoint.join(POLICY_CONFIG).display(),
            out.join(RUN_CONFIG_FILE).display(),
            checkpoint.display()
        )));
    };
    let now = serde_json::to_value(cfg).map_err(|e| TrainError::input(e.to_string()))?;
    let changes = changed_keys(&normalized(saved), &now);
    let (allowed, refused): (Vec<_>, Vec<_>) = changes.into_iter().partition(|c| resumable(&c.key));
    if !refused.is_empty() {
        return Err(TrainError::input(format!(
            "--resume: {} was trained with a config (in {}) that differs in {} a resume cannot \
             change: {}. A resume may change only {}; to train with the new values start a new \
             run (--overwrite, or another output.dir)",
            checkpoint.display(),
            source.display(),
            if refused.len() == 1 { "a key" } else { "keys" },
            refused
                .iter()
                .map(Change::describe)
                .collect::<Vec<_>>()
                .join("; "),
            RESUMABLE.join(", ")
        )));
    }
    for c in &allowed {
        println!("resume: {}", c.describe());
    }
    Ok(())
}

/// The `"train"` object of a JSON file, if it has one.
fn saved_train_config(path: &Path) -> Option<Value> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut value: Value = serde_json::from_str(&text).ok()?;
    match value.get_mut("train").map(Value::take) {
        Some(train @ Value::Object(_)) => Some(train),
        _ => None,
    }
}

/// A saved config as this build writes it, defaults filled in for keys it did not have yet;
/// one this build cannot read stays as saved (its differences are then named as they are).
fn normalized(saved: Value) -> Value {
    match serde_json::from_value::<TrainConfig>(saved.clone()) {
        Ok(cfg) => serde_json::to_value(cfg).unwrap_or(saved),
        Err(_) => saved,
    }
}

/// One key whose value differs between the saved config and the new one.
#[derive(Debug, Clone, PartialEq)]
struct Change {
    key: String,
    saved: Value,
    now: Value,
}

impl Change {
    fn describe(&self) -> String {
        let show = |v: &Value| match v {
            Value::Null => "unset".to_owned(),
            v => v.to_string(),
        };
        format!("{} = {} → {}", self.key, show(&self.saved), show(&self.now))
    }
}

/// Every leaf (dotted key) whose value differs between `saved` and `now`; objects are walked,
/// arrays and scalars compared whole, an absent key equals an unset (`null`) one.
fn changed_keys(saved: &Value, now: &Value) -> Vec<Change> {
    let mut out = Vec::new();
    walk("", saved, now, &mut out);
    out
}

fn walk(prefix: &str, saved: &Value, now: &Value, out: &mut Vec<Change>) {
    match (saved, now) {
        (Value::Object(a), Value::Object(b)) => {
            let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                let (x, y) = (
                    a.get(k).unwrap_or(&Value::Null),
                    b.get(k).unwrap_or(&Value::Null),
                );
                walk(&key, x, y, out);
            }
        }
        // a table on one side only (e.g. `model.teacher` set or removed): every key it has
        (Value::Object(a), Value::Null) => walk(prefix, saved, &Value::Object(empty_like(a)), out),
        (Value::Null, Value::Object(b)) => walk(prefix, &Value::Object(empty_like(b)), now, out),
        (x, y) if x != y => out.push(Change {
            key: prefix.to_owned(),
            saved: x.clone(),
            now: y.clone(),
        }),
        _ => {}
    }
}

/// An object with `like`'s keys, each unset.
fn empty_like(like: &serde_json::Map<String, Value>) -> serde_json::Map<String, Value> {
    like.keys().map(|k| (k.clone(), Value::Null)).collect()
}

/// Whether a resume may change `key` ([`RESUMABLE`]).
fn resumable(key: &str) -> bool {
    RESUMABLE
        .iter()
        .any(|allowed| match allowed.strip_suffix(".*") {
            Some(section) => key
                .strip_prefix(section)
                .is_some_and(|rest| rest.starts_with('.')),
            None => key == *allowed,
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn changed_keys_are_dotted_leaves_and_unset_equals_absent() {
        let saved = json!({"optim": {"lr_head": 1e-4, "steps": 10, "minutes": null},
                           "model": {"teacher": {"kind": "depth", "patch": 8}}});
        let now = json!({"optim": {"lr_head": 2e-4, "steps": 10},
                         "model": {"teacher": null}, "data": {"cameras": ["a", "b"]}});
        let keys: Vec<String> = changed_keys(&saved, &now)
            .into_iter()
            .map(|c| c.key)
            .collect();
        assert_eq!(
            keys,
            [
                "data.cameras",
                "model.teacher.kind",
                "model.teacher.patch",
                "optim.lr_head"
            ]
        );
        assert!(changed_keys(&saved, &saved).is_empty());
    }

    #[test]
    fn every_resumable_key_is_a_config_key() {
        let tiny = include_str!("../../../../configs/sim_tiny.toml");
        let cfg = serde_json::to_value(TrainConfig::parse(tiny, &[]).unwrap()).unwrap();
        for key in RESUMABLE {
            let path = key.strip_suffix(".*").unwrap_or(key);
            let found = path.split('.').try_fold(&cfg, |v, part| v.get(part));
            assert!(found.is_some(), "{key} is not a key of TrainConfig");
        }
    }

    #[test]
    fn only_the_listed_keys_and_sections_are_resumable() {
        for ok in ["optim.steps", "output.keep", "output.dir", "data.dataset"] {
            assert!(resumable(ok), "{ok}");
        }
        for refused in [
            "optim.lr_head",
            "optim.steps_extra",
            "outputs.keep",
            "output",
            "model.cot",
            "data.cameras",
        ] {
            assert!(!resumable(refused), "{refused}");
        }
    }
}
