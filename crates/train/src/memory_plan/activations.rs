//! Bytes a training forward keeps for backward, per sample, counted from what our modules'
//! libtorch ops save (inputs of matmuls, norms and activations, fused attention's q/k/v/out).
//! `b` is the compute dtype's size (4 f32, 2 bf16). The counts per token, derived op by op:
//!
//! - Qwen3 decoder layer: each RMSNorm keeps 8 B per value (f32: its normed values and output;
//!   bf16: its f32 copy of the input, and the bf16 normed values and output), f32 also keeps
//!   the layer's input and mid-layer residual (4·2 B·d); q, k get an RMSNorm each (+ their own
//!   values in f32), rotary keeps a rotated-half copy of q and k, fused attention keeps q, k, v
//!   (repeated to all heads), its output and the o_proj input: 6·b per q value; the gated MLP
//!   keeps gate, SiLU(gate), up and their product: 4·b per intermediate value.
//! - Vision block: LayerNorm inputs and outputs, the qkv output, q and k in f32 for the rotary
//!   and their rotated halves, attention output, projection input, MLP hidden twice (f32
//!   52·h + 8·I bytes, bf16 38·h + 4·I).
//! - With checkpointing a layer keeps only its input (b·width per token); during backward one
//!   layer at a time is recomputed with its full activations.

/// What one sample of a step feeds each module.
#[derive(Debug, Clone, Copy)]
pub struct Tokens {
    /// Vision-tower tokens (patches of all cameras, before merging).
    pub vision: i64,
    /// VLM text-model sequence length.
    pub text: i64,
    /// Aux-LM sequence length (linguistic queries + CoT tokens), 0 without the stream.
    pub aux: i64,
    /// DiT tokens (state/future prefix + horizon) and noise repeats.
    pub dit: i64,
    pub dit_repeats: i64,
}

/// Saved bytes per token of one Qwen3 decoder layer (`q` = heads·head_dim, `k` = kv
/// heads·head_dim, `i` = intermediate width).
pub fn decoder_layer(b: i64, d: i64, q: i64, k: i64, i: i64) -> i64 {
    let f32_extra = |n: i64| if b == 4 { 4 * n } else { 0 };
    let norms = 2 * 8 * d + 2 * f32_extra(d);
    let q_side = 8 * q + f32_extra(q) + 6 * b * q;
    let k_side = 8 * k + f32_extra(k) + b * k;
    norms + q_side + k_side + 4 * b * i
}

/// Saved bytes per token of one vision block (`h` hidden, `i` MLP width).
pub fn vision_block(b: i64, h: i64, i: i64) -> i64 {
    if b == 4 {
        52 * h + 8 * i
    } else {
        38 * h + 4 * i
    }
}

/// Saved bytes per token of one DiT block of width `w` (AdaLN norm and modulation, attention
/// in/out and its own k/v, the feed-forward's 4w hidden three times, the dropout masks).
pub fn dit_block(b: i64, w: i64) -> i64 {
    24 * b * w + 7 * w
}

/// A stack of `layers` identical layers of `per_token` saved bytes on `tokens` tokens of width
/// `width`: all of it, or with checkpointing each layer's input plus one layer recomputed.
pub fn stack(
    layers: i64,
    per_token: i64,
    tokens: i64,
    width: i64,
    b: i64,
    checkpointed: bool,
) -> i64 {
    if layers == 0 {
        return 0;
    }
    if checkpointed {
        layers * tokens * width * b + tokens * per_token
    } else {
        layers * tokens * per_token
    }
}

/// Logits of `tokens` positions over a `vocab` and their f32 cross-entropy (the compute-dtype
/// logits, their f32 copy and the saved log-softmax).
pub fn lm_loss(b: i64, tokens: i64, vocab: i64) -> i64 {
    tokens * vocab * (b + 4 + 4)
}
