//! The policy's trainable parameters in a fixed order, each with its optimizer group (VLM, CoT
//! streams, action head).

use policy::DualCotPolicy;

/// The policy's trainable parameters with their optimizer groups.
pub fn policy_parameters(policy: &DualCotPolicy) -> Vec<(String, tch::Tensor, usize)> {
    let mut params: Vec<(String, tch::Tensor, usize)> = policy
        .vs
        .variables()
        .into_iter()
        .map(|(name, t)| {
            let group = DualCotPolicy::group_of(&name);
            (name, t, group)
        })
        .collect();
    params.sort_by(|a, b| a.0.cmp(&b.0));
    params
}
