//! What `dualcot` needs besides its own code, so that an installed binary runs from any
//! directory: the demo's run config and tiny VLM files (tokenizer, image processor, config) and
//! the tiny DA3 encoder's shape travel inside the binary; the Python reference scripts of the
//! benchmarks are read from a dualcot checkout, `dualcot --repo DIR` or the one it was built
//! from.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// `configs/sim_demo.toml`, the demo's training run.
const DEMO_CONFIG: &str = include_str!("../../../configs/sim_demo.toml");

/// The files of `fixtures/qwen3vl_tiny` the demo's VLM is built from (its weights start from
/// random init, so no safetensors).
const DEMO_VLM: [(&str, &[u8]); 3] = [
    (
        "config.json",
        include_bytes!("../../../fixtures/qwen3vl_tiny/config.json"),
    ),
    (
        "tokenizer.json",
        include_bytes!("../../../fixtures/qwen3vl_tiny/tokenizer.json"),
    ),
    (
        "preprocessor_config.json",
        include_bytes!("../../../fixtures/qwen3vl_tiny/preprocessor_config.json"),
    ),
];

/// `fixtures/da3_tiny/config.json`: the parity fixture's DA3 encoder shape.
const DA3_TINY_CONFIG: &str = include_str!("../../../fixtures/da3_tiny/config.json");

/// Where the demo's run config and VLM files were written.
pub struct DemoAssets {
    pub config: PathBuf,
    pub vlm: PathBuf,
}

/// Writes the demo's run config and VLM files under `dir` (`sim_demo.toml`, `vlm/`), replacing
/// what an earlier run left there.
pub fn write_demo_assets(dir: &Path) -> Result<DemoAssets> {
    let write = |path: &Path, bytes: &[u8]| {
        std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
    };
    let vlm = dir.join("vlm");
    std::fs::create_dir_all(&vlm).with_context(|| format!("creating {}", vlm.display()))?;
    for (name, bytes) in DEMO_VLM {
        write(&vlm.join(name), bytes)?;
    }
    let config = dir.join("sim_demo.toml");
    write(&config, DEMO_CONFIG.as_bytes())?;
    Ok(DemoAssets { config, vlm })
}

/// The encoder config of `fixtures/da3_tiny`.
pub fn da3_tiny_config() -> Result<models::da3::Da3Config> {
    let file: serde_json::Value =
        serde_json::from_str(DA3_TINY_CONFIG).context("the embedded tiny DA3 config.json")?;
    let cfg: models::da3::Da3Config = serde_json::from_value(file["encoder"].clone())
        .context("the embedded tiny DA3 config.json's encoder")?;
    cfg.validate()
        .map_err(|e| anyhow::anyhow!("the embedded tiny DA3 config.json: {e}"))?;
    Ok(cfg)
}

static REPO: OnceLock<PathBuf> = OnceLock::new();

/// Records `dualcot --repo DIR` (once, at start-up).
pub fn set_repo(dir: PathBuf) {
    let _ = REPO.set(dir);
}

/// The checkout this binary was built from, while it exists.
fn build_checkout() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A file of a dualcot checkout, by its path from the checkout's root (`python/…`): under
/// `--repo DIR` when given, else under the checkout this binary was built from.
pub fn repo_file(relative: &str) -> Result<PathBuf> {
    if let Some(dir) = REPO.get() {
        let path = dir.join(relative);
        if !path.is_file() {
            bail!(
                "{relative} is not in {} (--repo): give the root of a dualcot checkout",
                dir.display()
            );
        }
        return Ok(path);
    }
    let path = build_checkout().join(relative);
    if !path.is_file() {
        bail!(
            "{relative} not found: this dualcot was built from {}, which no longer has it; \
             pass `dualcot --repo DIR …` with the root of a dualcot checkout",
            build_checkout().display()
        );
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_demo_files_are_the_fixtures() {
        let dir = std::env::temp_dir().join(format!("dualcot-assets-{}", std::process::id()));
        let assets = write_demo_assets(&dir).unwrap();
        let repo = build_checkout();
        assert_eq!(
            std::fs::read(&assets.config).unwrap(),
            std::fs::read(repo.join("configs/sim_demo.toml")).unwrap()
        );
        for (name, _) in DEMO_VLM {
            assert_eq!(
                std::fs::read(assets.vlm.join(name)).unwrap(),
                std::fs::read(repo.join("fixtures/qwen3vl_tiny").join(name)).unwrap(),
                "{name}"
            );
        }
        // a second run overwrites in place
        write_demo_assets(&dir).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_embedded_da3_config_reads_as_the_fixture_does() {
        let fixture = models::da3::Da3Config::from_checkpoint_dir(
            &build_checkout().join("fixtures/da3_tiny"),
        )
        .unwrap();
        assert_eq!(da3_tiny_config().unwrap(), fixture);
    }

    #[test]
    fn a_missing_script_names_the_flag() {
        let e = repo_file("python/no_such_script.py")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("python/no_such_script.py") && e.contains("--repo"),
            "{e}"
        );
        assert!(repo_file("python/bench_latency.py").is_ok());
    }
}
