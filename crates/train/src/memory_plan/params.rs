//! Parameter counts of the models a run holds, from their configs alone (no weights are
//! allocated, so the paper's 4B model is planned on any machine). The VLM and LM counts follow
//! the modules in `models` term by term; `policy_parts` builds the policy's own heads (small)
//! to count them exactly. Tests check every count against a built model.

use crate::Result;
use models::qwen3::TextConfig;
use models::qwen3_vl::{Qwen3VlConfig, VisionConfig};
use policy::action_head::ActionHead;
use policy::linguistic_cot::LinguisticCotHead;
use policy::visual_cot::VisualCotHead;
use policy::PolicyConfig;
use tch::nn::VarStore;
use tch::{Device, Kind};

/// Parameters of a Qwen3-VL vision tower: patch embedding, position table, blocks, merger and
/// the DeepStack mergers.
pub fn vision(c: &VisionConfig) -> i64 {
    let (h, i) = (c.hidden_size, c.intermediate_size);
    let patch = h * c.in_channels * c.temporal_patch_size * c.patch_size * c.patch_size + h;
    let positions = c.num_position_embeddings * h;
    let block = 2 * h + 2 * h + (h * 3 * h + 3 * h) + (h * h + h) + (h * i + i) + (i * h + h);
    let merged = h * c.spatial_merge_size * c.spatial_merge_size;
    let merger = |norm: i64| {
        2 * norm + merged * merged + merged + merged * c.out_hidden_size + c.out_hidden_size
    };
    patch
        + positions
        + c.depth * block
        + merger(h)
        + c.deepstack_visual_indexes.len() as i64 * merger(merged)
}

/// One Qwen3 decoder layer.
pub fn decoder_layer(c: &TextConfig) -> i64 {
    let (d, hd) = (c.hidden_size, c.head_dim());
    let (q, kv) = (c.num_attention_heads * hd, c.kv_heads() * hd);
    let bias = if c.attention_bias { q + 2 * kv + d } else { 0 };
    d + d * q + 2 * d * kv + q * d + bias + 2 * hd + d + 3 * d * c.intermediate_size
}

/// A Qwen3 text model: embedding, layers, final norm, and the LM head unless `tied`.
pub fn text(c: &TextConfig, tied: bool) -> (i64, i64) {
    let embed = c.vocab_size * c.hidden_size;
    let head = if tied { 0 } else { embed };
    (
        embed + head + c.hidden_size,
        c.num_hidden_layers * decoder_layer(c),
    )
}

/// The policy's own modules besides the VLM, counted on a built copy: (queries and CoT
/// projectors, DiT action head).
pub fn policy_parts(vlm: &Qwen3VlConfig, pc: &PolicyConfig) -> Result<(i64, i64)> {
    let _zeros = models::nn::skip_init();
    let mut vs = VarStore::new(Device::Cpu);
    // half the bytes of f32 while counting (a DiT-L head is hundreds of MB)
    vs.set_kind(Kind::BFloat16);
    let d = vlm.text_config.hidden_size;
    let root = vs.root();
    if pc.cot.visual() {
        VisualCotHead::new(
            &root / "visual",
            d,
            pc.teacher_patches,
            pc.teacher_dim,
            pc.visual_cot_heads,
        )?;
    }
    if pc.cot.linguistic() {
        LinguisticCotHead::new(&root / "linguistic", d, pc.aux_dim)?;
    }
    let (m, n) = pc.query_counts();
    let cot_params: i64 = vs
        .variables()
        .values()
        .map(|t| t.numel() as i64)
        .sum::<i64>()
        + (m + n) as i64 * d;
    ActionHead::new(&root / "head", &pc.dit, d, pc.action_dim, pc.state_dim)?;
    let all: i64 = vs.variables().values().map(|t| t.numel() as i64).sum();
    Ok((cot_params, all - (cot_params - (m + n) as i64 * d)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use models::qwen3::Qwen3Lm;
    use models::qwen3_vl::Qwen3Vl;

    fn built(vs: &VarStore, prefix: &str) -> i64 {
        vs.variables()
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, t)| t.numel() as i64)
            .sum()
    }

    #[test]
    fn counts_equal_the_built_models() {
        let _zeros = models::nn::skip_init();
        for preset in ["tiny", "demo", "deep"] {
            let cfg = models::presets::qwen3_vl(preset).unwrap();
            let vs = VarStore::new(Device::Cpu);
            Qwen3Vl::new(vs.root(), &cfg).unwrap();
            assert_eq!(
                vision(&cfg.vision_config),
                built(&vs, "model.visual."),
                "{preset} vision"
            );
            let (embed, layers) = text(&cfg.text_config, cfg.tied_embeddings());
            let text_built = built(&vs, "model.language_model.") + built(&vs, "lm_head.");
            assert_eq!(embed + layers, text_built, "{preset} text");
        }
        let lm = models::presets::qwen3_lm("tiny").unwrap();
        let vs = VarStore::new(Device::Cpu);
        Qwen3Lm::new(vs.root(), &lm).unwrap();
        let (e, l) = text(&lm, lm.tie_word_embeddings.unwrap_or(false));
        assert_eq!(e + l, built(&vs, ""), "aux LM");
    }
}
