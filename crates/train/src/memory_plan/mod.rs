//! `dualcot train --plan`: the memory a run needs per device, from its config alone — the
//! parameters of every module (trained or frozen), the bytes of weights, f32 master weights,
//! gradients, optimizer moments and activations (per layer and per sample), the teacher, and
//! the largest per-device batch that fits a given memory. Arithmetic, not a trial run, so the
//! paper's recipes plan on a laptop; `bench train` measures the same runs' peaks beside it
//! (docs/performance.md has the comparison).

pub mod activations;
mod input;
pub mod params;
mod resolve;

pub use input::PlanInput;
pub use resolve::{resolve, FrameSource};

use crate::config::Precision;
use serde::Serialize;
use std::collections::BTreeMap;

#[derive(Debug, Clone, Serialize)]
pub struct ModuleRow {
    pub module: String,
    pub params: i64,
    pub trained: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct MemoryPlan {
    pub modules: Vec<ModuleRow>,
    /// Bytes by part: weights, master_weights, gradients, gradient_sums, optimizer_moments,
    /// optimizer_scratch, communication_buckets, activations, runtime.
    pub by_part: BTreeMap<String, u64>,
    /// Activation bytes of one sample by module (what a batch multiplies).
    pub activations_per_sample: BTreeMap<String, u64>,
    /// Saved bytes of one layer for one sample (no checkpointing), by stack.
    pub per_layer_per_sample: BTreeMap<String, u64>,
    pub total_bytes: u64,
    /// The largest micro-batch that fits `memory`, when given.
    pub max_batch: Option<u64>,
    pub memory: Option<u64>,
}

/// What a training process holds besides the tensors: libtorch's own resident code and data
/// (~350 MiB measured at start-up here), the data loader's buffers and the allocator's slack;
/// 512 MiB matched the peaks `bench train` measured on CPU (the CUDA context is of the same
/// order).
pub const RUNTIME_BYTES: u64 = 512 << 20;

pub fn plan(p: &PlanInput) -> MemoryPlan {
    let b: i64 = match p.precision {
        Precision::F32 => 4,
        Precision::Bf16Mixed => 2,
    };
    let v = &p.vlm.vision_config;
    let t = &p.vlm.text_config;
    let (embed, layers) = params::text(t, p.vlm.tied_embeddings());
    let (cot, head) = params::policy_parts(&p.vlm, &p.policy).unwrap_or((0, 0));
    let mut modules = vec![
        row(
            "vision tower",
            params::vision(v),
            !p.policy.freeze_vision_tower,
        ),
        row("text embeddings + norm + LM head", embed, true),
        row(
            &format!("text decoder ({} layers)", t.num_hidden_layers),
            layers,
            true,
        ),
        row("CoT queries + projectors", cot, true),
        row("DiT action head", head, true),
    ];
    if let Some(a) = &p.aux {
        let (e, l) = params::text(a, a.tie_word_embeddings.unwrap_or(false));
        modules.push(row("aux LM (frozen)", e + l, false));
    }
    if p.teacher_params > 0 {
        modules.push(row("teacher (frozen)", p.teacher_params, false));
    }
    let all: i64 = modules.iter().map(|m| m.params).sum();
    let trained: i64 = modules.iter().filter(|m| m.trained).map(|m| m.params).sum();
    let mixed = p.precision == Precision::Bf16Mixed;
    let largest_trained = (t.vocab_size * t.hidden_size).max(t.hidden_size * t.intermediate_size);

    let mut by_part = BTreeMap::new();
    let mut put = |k: &str, v: i64| {
        by_part.insert(k.to_string(), v.max(0) as u64);
    };
    // ZeRO-1: each rank keeps the masters and moments of its share (by parameter: the plan
    // takes an even split; the largest tensor bounds how uneven it can be)
    let shard = |n: i64| {
        if p.zero {
            (n + p.world_size - 1) / p.world_size
        } else {
            n
        }
    };
    put("weights", b * all);
    put("master_weights", if mixed { shard(4 * trained) } else { 0 });
    put("gradients", b * trained);
    put(
        "gradient_sums",
        // under ZeRO-1 every rank reduces the same (model-dtype) gradients: no f32 sums
        if mixed && p.grad_accumulation > 1 && !p.zero {
            4 * trained
        } else {
            0
        },
    );
    put("optimizer_moments", shard(8 * trained));
    // the flattened copy of one gradient bucket a collective works on
    let bucket = dist::DEFAULT_BUCKET_BYTES as i64;
    put(
        "communication_buckets",
        if p.world_size > 1 { bucket } else { 0 },
    );
    // mixed: one chunk of f32 gradient and its f64 square sum at a time; f32: the fused update
    // works in place
    let chunk = largest_trained.min(1 << 24);
    put("optimizer_scratch", if mixed { 12 * chunk } else { 0 });
    put("runtime", RUNTIME_BYTES as i64);

    let (per_sample, per_layer) = activations_per_sample(p, b);
    let sample_total: u64 = per_sample.values().sum();
    put("activations", sample_total as i64 * p.micro_batch);
    let total: u64 = by_part.values().sum();
    let fixed = total - by_part["activations"];
    let max_batch = p
        .memory
        .map(|m| m.saturating_sub(fixed) / sample_total.max(1));
    MemoryPlan {
        modules,
        by_part,
        activations_per_sample: per_sample,
        per_layer_per_sample: per_layer,
        total_bytes: total,
        max_batch,
        memory: p.memory,
    }
}

fn row(name: &str, params: i64, trained: bool) -> ModuleRow {
    ModuleRow {
        module: name.into(),
        params,
        trained,
    }
}

/// Activation bytes of one sample by module, and one layer's by stack.
fn activations_per_sample(p: &PlanInput, b: i64) -> (BTreeMap<String, u64>, BTreeMap<String, u64>) {
    use activations::*;
    let ck = p.checkpointing;
    let v = &p.vlm.vision_config;
    let t = &p.vlm.text_config;
    let tok = p.tokens;
    let mut out = BTreeMap::new();
    let mut layer = BTreeMap::new();

    let vb = vision_block(b, v.hidden_size, v.intermediate_size);
    let patch_in = v.in_channels * v.temporal_patch_size * v.patch_size * v.patch_size;
    let mergers = 1 + v.deepstack_visual_indexes.len() as i64;
    let vision = tok.vision * b * patch_in
        + stack(v.depth, vb, tok.vision, v.hidden_size, b, ck)
        + mergers * tok.vision * 4 * v.hidden_size * b;
    layer.insert("vision block".into(), (tok.vision * vb) as u64);
    out.insert("vision tower".into(), vision as u64);

    let (q, k) = (
        t.num_attention_heads * t.head_dim(),
        t.kv_heads() * t.head_dim(),
    );
    let db = decoder_layer(b, t.hidden_size, q, k, t.intermediate_size);
    let text = tok.text * t.hidden_size * (b + 8)
        + stack(t.num_hidden_layers, db, tok.text, t.hidden_size, b, ck);
    layer.insert("text decoder layer".into(), (tok.text * db) as u64);
    out.insert("text decoder".into(), text as u64);

    let dit = &p.policy.dit;
    let w = dit.width();
    let r = tok.dit_repeats.max(1);
    let cross = if dit.interleave_self_attention {
        (dit.layers + 1) / 2
    } else {
        dit.layers
    };
    let kv = cross * 2 * tok.text * w * b * r;
    let bb = dit_block(b, w);
    let head = kv + stack(dit.layers, bb, tok.dit * r, w, b, ck);
    layer.insert("DiT block".into(), (tok.dit * r * bb) as u64);
    out.insert("DiT action head".into(), head as u64);

    if let Some(a) = &p.aux {
        let (q, k) = (
            a.num_attention_heads * a.head_dim(),
            a.kv_heads() * a.head_dim(),
        );
        let ab = decoder_layer(b, a.hidden_size, q, k, a.intermediate_size);
        let aux = tok.aux * a.hidden_size * (b + 8)
            + stack(a.num_hidden_layers, ab, tok.aux, a.hidden_size, b, ck)
            + lm_loss(b, tok.aux, a.vocab_size);
        layer.insert("aux LM layer".into(), (tok.aux * ab) as u64);
        out.insert("aux LM".into(), aux as u64);
    }
    (out, layer)
}

/// The plan as a table for people.
pub fn render(plan: &MemoryPlan, notes: &[String]) -> String {
    use crate::memory::gib;
    let mut s = String::new();
    for n in notes {
        s.push_str(&format!("note: {n}\n"));
    }
    s.push_str("\nparameters\n");
    for m in &plan.modules {
        s.push_str(&format!(
            "  {:<40} {:>14}  {}\n",
            m.module,
            group_digits(m.params),
            if m.trained { "trained" } else { "frozen" }
        ));
    }
    s.push_str("\nactivations of one sample (kept for backward)\n");
    for (k, v) in &plan.activations_per_sample {
        s.push_str(&format!("  {k:<40} {:>12}\n", gib(*v)));
    }
    s.push_str("  one layer, one sample, none checkpointed:\n");
    for (k, v) in &plan.per_layer_per_sample {
        s.push_str(&format!("    {k:<38} {:>12}\n", gib(*v)));
    }
    s.push_str("\nbytes by part\n");
    for (k, v) in &plan.by_part {
        s.push_str(&format!("  {k:<40} {:>12}\n", gib(*v)));
    }
    s.push_str(&format!(
        "  {:<40} {:>12}\n",
        "total",
        gib(plan.total_bytes)
    ));
    if let (Some(m), Some(max)) = (plan.memory, plan.max_batch) {
        s.push_str(&format!(
            "\n{} fit{} {}: the largest micro-batch that fits is {max}\n",
            gib(plan.total_bytes),
            if plan.total_bytes <= m { "s" } else { "s NOT" },
            gib(m)
        ));
    }
    s
}

fn group_digits(n: i64) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}
