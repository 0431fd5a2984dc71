//! The Python side of a benchmark: running a reference script and reading the JSON object it
//! prints on its last line.

use anyhow::{bail, Context, Result};
use std::process::Command;

/// Runs a Python reference benchmark and reads the JSON object on its last output line.
pub fn reference_json(python: &std::path::Path, cmd: &mut Command) -> Result<serde_json::Value> {
    let out = cmd
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    if !out.status.success() {
        bail!(
            "reference benchmark failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().last().unwrap_or("");
    serde_json::from_str(last)
        .with_context(|| format!("reading the reference's JSON line `{last}`"))
}
