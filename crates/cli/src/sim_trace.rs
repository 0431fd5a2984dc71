//! `sim eval --trace FILE [--trace-frames DIR]`: wraps any policy and writes one JSON line per
//! episode start and per query (step, proprio, returned chunk), so two evaluations can be
//! compared action by action (e.g. in-process against served). Each f32 is printed exactly (as
//! the f64 it widens to), so equal lines mean bit-equal values.
//!
//! Every query line also carries `expert_cot`: the CoT the noise-free expert writes for the
//! state the policy reached (which sub-task is current, where the objects are, what it would
//! do), read off the simulator. With `--trace-frames` the camera frames the policy saw are
//! written as PNGs, so `dualcot explain --image --wrist --instruction` can decode what the
//! checkpoint itself thinks at that state and the two CoTs can be compared.

use anyhow::{Context, Result};
use sim::{Observation, Policy, SimError};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

pub struct TracingPolicy {
    inner: Box<dyn Policy>,
    out: BufWriter<std::fs::File>,
    /// Where the frames go, when they are kept.
    frames: Option<PathBuf>,
    /// Episodes started so far; the current one is `episodes - 1`.
    episodes: usize,
    /// The current episode's noise-free expert: a pure function of the state (its noise is 0).
    expert: Option<sim::Expert>,
}

/// File name of a traced frame: episode (in evaluation order), step, camera.
pub fn frame_name(episode: usize, step: usize, camera: &str) -> String {
    format!("e{episode:04}_s{step:03}_{camera}.png")
}

impl TracingPolicy {
    pub fn new(inner: Box<dyn Policy>, path: &Path, frames: Option<&Path>) -> Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("creating the trace file {}", path.display()))?;
        if let Some(dir) = frames {
            std::fs::create_dir_all(dir).with_context(|| {
                format!("creating the trace frames directory {}", dir.display())
            })?;
        }
        Ok(Self {
            inner,
            out: BufWriter::new(file),
            frames: frames.map(Path::to_path_buf),
            episodes: 0,
            expert: None,
        })
    }

    fn error(&self, message: String) -> SimError {
        SimError::Policy {
            policy: self.inner.name().to_string(),
            message,
        }
    }

    fn write(&mut self, line: serde_json::Value) -> Result<(), SimError> {
        writeln!(self.out, "{line}")
            .and_then(|_| self.out.flush())
            .map_err(|e| self.error(format!("writing the trace: {e}")))
    }

    fn save_frames(&self, dir: &Path, obs: &Observation) -> Result<(), SimError> {
        let episode = self.episodes.saturating_sub(1);
        for (camera, img) in [("agent", &obs.agent_rgb), ("wrist", &obs.wrist_rgb)] {
            let img = img
                .as_ref()
                .ok_or_else(|| self.error("no camera image to write to the trace".into()))?;
            let path = dir.join(frame_name(episode, obs.step, camera));
            img.to_image()
                .save(&path)
                .map_err(|e| self.error(format!("writing {}: {e}", path.display())))?;
        }
        Ok(())
    }
}

impl Policy for TracingPolicy {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn reset(&mut self, instruction: &str) -> Result<(), SimError> {
        self.write(serde_json::json!({ "reset": instruction, "episode": self.episodes }))?;
        self.episodes += 1;
        self.expert = sim::task::find_task(instruction).map(|t| sim::Expert::new(t, 0.0, 0));
        self.inner.reset(instruction)
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<sim::world::Action>, SimError> {
        let chunk = self.inner.act(obs)?;
        if let Some(dir) = &self.frames {
            self.save_frames(dir, obs)?;
        }
        let expert_cot = self.expert.as_mut().map(|e| e.act(&obs.world).1);
        self.write(serde_json::json!({
            "step": obs.step,
            "state": obs.state,
            "actions": chunk,
            "expert_cot": expert_cot,
        }))?;
        Ok(chunk)
    }

    /// Frames are kept only when rendered: asking for them renders for any policy.
    fn needs_images(&self) -> bool {
        self.inner.needs_images() || self.frames.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lines(path: &Path) -> Vec<serde_json::Value> {
        std::fs::read_to_string(path)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    /// A noop policy's trace of two `long` episodes: episode numbers on the resets, the
    /// expert's CoT of the first sub-task on every query (the noop never finishes it), and one
    /// agent and one wrist PNG per query, named after the episode and step.
    #[test]
    fn a_trace_carries_the_experts_cot_and_the_frames_the_policy_saw() {
        let dir = std::env::temp_dir().join(format!("dualcot-trace-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (trace, frames) = (dir.join("trace.jsonl"), dir.join("frames"));
        let noop = sim::make_policy("noop", 0).unwrap();
        assert!(!noop.needs_images());
        let mut p = TracingPolicy::new(noop, &trace, Some(&frames)).unwrap();
        assert!(p.needs_images());
        let cfg = sim::EvalConfig {
            suites: vec![sim::Suite::Long],
            episodes_per_task: 1,
            max_steps: Some(12),
            ..sim::EvalConfig::default()
        };
        let tasks = sim::Suite::Long.tasks().len();
        sim::evaluate(&mut p, &cfg).unwrap();
        drop(p);
        let lines = lines(&trace);
        let resets: Vec<_> = lines.iter().filter(|l| l.get("reset").is_some()).collect();
        assert_eq!(resets.len(), tasks);
        for (k, r) in resets.iter().enumerate() {
            assert_eq!(r["episode"], k);
        }
        let mut episode = 0;
        let mut queries = 0;
        for l in &lines {
            if let Some(e) = l.get("episode") {
                episode = e.as_u64().unwrap() as usize;
                continue;
            }
            let cot = l["expert_cot"].as_str().unwrap();
            assert!(cot.starts_with("<think>State: sub-task 1/"), "{cot}");
            let step = l["step"].as_u64().unwrap() as usize;
            for camera in ["agent", "wrist"] {
                let img = image::open(frames.join(frame_name(episode, step, camera))).unwrap();
                assert_eq!((img.width(), img.height()), (64, 64));
            }
            queries += 1;
        }
        // the noop's chunks hold one action: a query at each of the 12 steps
        assert_eq!(queries, 12 * tasks);
        assert_eq!(std::fs::read_dir(&frames).unwrap().count(), 2 * queries);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
