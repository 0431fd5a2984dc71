//! `sim eval --trace FILE`: wraps any policy and writes one JSON line per episode start and per
//! query (step, proprio, returned chunk), so two evaluations can be compared action by action
//! (e.g. in-process against served). Each f32 is printed exactly (as the f64 it widens to), so
//! equal lines mean bit-equal values.

use anyhow::{Context, Result};
use sim::{Observation, Policy, SimError};
use std::io::{BufWriter, Write};
use std::path::Path;

pub struct TracingPolicy {
    inner: Box<dyn Policy>,
    out: BufWriter<std::fs::File>,
}

impl TracingPolicy {
    pub fn new(inner: Box<dyn Policy>, path: &Path) -> Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("creating the trace file {}", path.display()))?;
        Ok(Self {
            inner,
            out: BufWriter::new(file),
        })
    }

    fn write(&mut self, line: serde_json::Value) -> Result<(), SimError> {
        writeln!(self.out, "{line}")
            .and_then(|_| self.out.flush())
            .map_err(|e| SimError::Policy {
                policy: self.inner.name().to_string(),
                message: format!("writing the trace: {e}"),
            })
    }
}

impl Policy for TracingPolicy {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn reset(&mut self, instruction: &str) -> Result<(), SimError> {
        self.write(serde_json::json!({ "reset": instruction }))?;
        self.inner.reset(instruction)
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<sim::world::Action>, SimError> {
        let chunk = self.inner.act(obs)?;
        self.write(serde_json::json!({
            "step": obs.step,
            "state": obs.state,
            "actions": chunk,
        }))?;
        Ok(chunk)
    }

    fn needs_images(&self) -> bool {
        self.inner.needs_images()
    }
}
