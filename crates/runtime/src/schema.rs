//! What a checkpoint was trained to see and produce, recorded in its `policy_config.json` under
//! `"inputs"`: the cameras in order (dataset feature keys), the state key and size, the action
//! key, size and horizon. Serving and evaluation take their schema from here, never from a
//! robot's usual layout.

use crate::{Result, RuntimeError};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSchema {
    /// Camera features fed to the VLM, in order (`observation.images.image`, ...).
    pub cameras: Vec<String>,
    /// Proprio state feature, when the policy uses one.
    pub state: Option<Feature>,
    pub action: Feature,
    /// Actions per predicted chunk.
    pub horizon: i64,
}

/// A vector feature of the dataset: its key and width.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Feature {
    pub key: String,
    pub dim: i64,
}

impl InputSchema {
    /// The schema of a policy trained on `cameras`, `state` and `action` (dataset keys).
    pub fn new(
        cameras: &[String],
        state: Option<&str>,
        action: &str,
        pc: &policy::PolicyConfig,
    ) -> Result<Self> {
        let state = match (state, pc.state_dim) {
            (Some(key), Some(dim)) => Some(Feature {
                key: key.to_owned(),
                dim,
            }),
            (None, None) => None,
            (key, dim) => {
                return Err(RuntimeError::Input(format!(
                    "state key {key:?} and the policy's state_dim {dim:?} disagree"
                )))
            }
        };
        if cameras.len() as i64 != pc.cameras {
            return Err(RuntimeError::Input(format!(
                "{} camera keys for a policy of {} cameras",
                cameras.len(),
                pc.cameras
            )));
        }
        Ok(Self {
            cameras: cameras.to_vec(),
            state,
            action: Feature {
                key: action.to_owned(),
                dim: pc.action_dim,
            },
            horizon: pc.horizon,
        })
    }

    /// Checks the schema against the policy it was saved with (a hand-edited file could differ).
    pub fn check(&self, pc: &policy::PolicyConfig) -> std::result::Result<(), String> {
        let cameras = self.cameras.len() as i64;
        if cameras != pc.cameras {
            return Err(format!(
                "`inputs.cameras` lists {cameras} camera(s), the policy was built for {}",
                pc.cameras
            ));
        }
        if self.state.as_ref().map(|s| s.dim) != pc.state_dim {
            return Err(format!(
                "`inputs.state` is {:?}, the policy's state_dim is {:?}",
                self.state, pc.state_dim
            ));
        }
        if (self.action.dim, self.horizon) != (pc.action_dim, pc.horizon) {
            return Err(format!(
                "`inputs` says action dim {} and horizon {}, the policy {} and {}",
                self.action.dim, self.horizon, pc.action_dim, pc.horizon
            ));
        }
        Ok(())
    }
}

/// The key an openpi client sends a dataset feature under: `observation.images.X` becomes
/// `observation/X`, any other key has its dots replaced by slashes. So LIBERO's
/// `observation.images.image` / `observation.images.wrist_image` / `observation.state` are
/// served as openpi's LIBERO example sends them: `observation/image`, `observation/wrist_image`,
/// `observation/state`.
pub fn client_key(dataset_key: &str) -> String {
    match dataset_key.strip_prefix("observation.images.") {
        Some(rest) => format!("observation/{rest}"),
        None => dataset_key.replace('.', "/"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_keys_follow_openpi_libero() {
        assert_eq!(client_key("observation.images.image"), "observation/image");
        assert_eq!(
            client_key("observation.images.wrist_image"),
            "observation/wrist_image"
        );
        assert_eq!(client_key("observation.state"), "observation/state");
        assert_eq!(
            client_key("observation.images.ego_view.left"),
            "observation/ego_view.left"
        );
        assert_eq!(client_key("front"), "front");
    }
}
