//! Job: the DualCoT-VLA model — its forward pass, joint loss and action sampling.
//!
//! The DualCoT-VLA policy (paper §3): one Qwen3-VL forward over `[V_obs, Q_vis, L_instr, Q_lin]`
//! gives H_vis, H_lin and H_vlm; the visual CoT distils a frozen teacher's dense features from
//! H_vis, the linguistic CoT decodes CoT text from P_lin(H_lin) through a frozen Qwen3 LM, and a
//! flow-matching DiT turns H_vlm into action chunks.
//!
//! - [`sequence`]: the input sequence `[V_obs, Q_vis, L_instr, Q_lin]` and its batching.
//! - [`visual_cot`]: the teacher trait and the Q_spatial cross-attention projector (L_vis).
//! - [`da3_teacher`]: Depth Anything 3 as the teacher (preprocessing + frozen encoder).
//! - [`pointmap_teacher`]: the geometric teacher: camera-frame points and rays from depth.
//! - [`linguistic_cot`]: P_lin and the frozen aux LM (L_lin), CoT decoding.
//! - [`action_head`]: the DiT (GR00T N1.5 / starVLA style).
//! - [`flow_matching`]: training time/noise, the velocity loss, the Euler sampler.
//! - [`policy`]: the whole model: encode, joint loss, predict, AR-CoT variant.
//! - [`config`]: the policy configuration and the `cot` ablation switch.
//! - [`rng`]: the seeded generators training, evaluation and serving own, and the lock around
//!   what still draws from libtorch's process-wide generator.

pub mod action_head;
pub mod config;
pub mod da3_teacher;
pub mod error;
pub mod flow_matching;
pub mod linguistic_cot;
pub mod pointmap_teacher;
pub mod policy;
pub mod rng;
pub mod sequence;
pub mod visual_cot;

pub use config::{CotMode, PolicyConfig};
pub use error::{PolicyError, Result};
pub use policy::{DualCotPolicy, ImageInput, Losses, Observation, Targets};
pub use rng::Rng;
