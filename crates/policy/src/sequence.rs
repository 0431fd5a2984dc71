//! The VLM input sequence of DualCoT (paper §3.1): `[V_obs, Q_vis, L_instr, Q_lin]`.
//!
//! One sample reads, in the Qwen3-VL chat template:
//! `<|im_start|>user\n` · images (`<|vision_start|>` pads `<|vision_end|>` each) · M visual
//! query slots · instruction · `<|im_end|>\n<|im_start|>assistant\n` · N linguistic query slots.
//! The linguistic queries sit where the assistant would write its reasoning (where the AR-CoT
//! variant does write it), so under the causal mask Q_lin sees the image and the instruction,
//! and Q_vis sees the image but not the instruction. Query slots hold a placeholder id whose
//! embedding is replaced by the learnable query vectors; rows are right-padded.

use crate::{PolicyError, Result};
use models::prompt::{Tokenizer, IMAGE_PAD, IM_END, IM_START, VISION_END, VISION_START};
use std::ops::Range;
use tch::{Device, Tensor};

/// Token ids of the template pieces, read from the checkpoint's tokenizer once.
#[derive(Debug, Clone)]
pub struct PromptTokens {
    pub user_prefix: Vec<i64>,
    pub assistant_prefix: Vec<i64>,
    pub vision_start: i64,
    pub vision_end: i64,
    pub image_pad: i64,
    /// Id put in query slots and padding (`<|endoftext|>`); its embedding is never used there.
    pub placeholder: i64,
}

impl PromptTokens {
    pub fn from_tokenizer(tok: &Tokenizer) -> Result<Self> {
        Ok(Self {
            user_prefix: tok.encode(&format!("{IM_START}user\n"))?,
            assistant_prefix: tok.encode(&format!("{IM_END}\n{IM_START}assistant\n"))?,
            vision_start: tok.token_id(VISION_START)?,
            vision_end: tok.token_id(VISION_END)?,
            image_pad: tok.token_id(IMAGE_PAD)?,
            placeholder: tok.token_id("<|endoftext|>")?,
        })
    }
}

/// Where each segment of one sample's sequence lies.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampleLayout {
    pub ids: Vec<i64>,
    /// From the first `<|vision_start|>` to the last `<|vision_end|>`.
    pub images: Range<usize>,
    pub q_vis: Range<usize>,
    pub instruction: Range<usize>,
    pub q_lin: Range<usize>,
}

/// Lays out one sample. `image_tokens[k]` is the merged-token count of image k; `m`/`n` are the
/// query counts (0 when that stream is off).
pub fn layout(
    tokens: &PromptTokens,
    image_tokens: &[i64],
    instruction: &[i64],
    m: usize,
    n: usize,
) -> SampleLayout {
    let mut ids = tokens.user_prefix.clone();
    let images_start = ids.len();
    for &count in image_tokens {
        ids.push(tokens.vision_start);
        ids.extend(std::iter::repeat_n(tokens.image_pad, count.max(0) as usize));
        ids.push(tokens.vision_end);
    }
    let images = images_start..ids.len();
    let q_vis = ids.len()..ids.len() + m;
    ids.extend(std::iter::repeat_n(tokens.placeholder, m));
    let instruction_range = ids.len()..ids.len() + instruction.len();
    ids.extend_from_slice(instruction);
    ids.extend_from_slice(&tokens.assistant_prefix);
    let q_lin = ids.len()..ids.len() + n;
    ids.extend(std::iter::repeat_n(tokens.placeholder, n));
    SampleLayout {
        ids,
        images,
        q_vis,
        instruction: instruction_range,
        q_lin,
    }
}

/// A right-padded batch of laid-out samples as tensors.
#[derive(Debug)]
pub struct SequenceBatch {
    /// `[B, L]` i64.
    pub input_ids: Tensor,
    /// `[B, L]` i64, 1 = real token.
    pub attention_mask: Tensor,
    /// `[B, L]` bool: query slots (Q_vis then Q_lin within each row).
    pub query_mask: Tensor,
    /// `[B, M]` / `[B, N]` i64 positions of the query slots, for gathering H_vis / H_lin.
    pub q_vis_index: Tensor,
    pub q_lin_index: Tensor,
    pub layouts: Vec<SampleLayout>,
}

pub fn collate(layouts: Vec<SampleLayout>, pad: i64, device: Device) -> Result<SequenceBatch> {
    let b = layouts.len();
    if b == 0 {
        return Err(PolicyError::input("empty batch"));
    }
    let m = layouts[0].q_vis.len();
    let n = layouts[0].q_lin.len();
    if layouts
        .iter()
        .any(|l| l.q_vis.len() != m || l.q_lin.len() != n)
    {
        return Err(PolicyError::input(
            "samples of a batch have different query counts",
        ));
    }
    let len = layouts.iter().map(|l| l.ids.len()).max().unwrap_or(0);
    let mut ids = vec![pad; b * len];
    let mut mask = vec![0i64; b * len];
    let mut query = vec![false; b * len];
    let (mut vis_idx, mut lin_idx) = (Vec::with_capacity(b * m), Vec::with_capacity(b * n));
    for (row, l) in layouts.iter().enumerate() {
        let base = row * len;
        ids[base..base + l.ids.len()].copy_from_slice(&l.ids);
        mask[base..base + l.ids.len()]
            .iter_mut()
            .for_each(|v| *v = 1);
        for j in l.q_vis.clone().chain(l.q_lin.clone()) {
            query[base + j] = true;
        }
        vis_idx.extend(l.q_vis.clone().map(|j| j as i64));
        lin_idx.extend(l.q_lin.clone().map(|j| j as i64));
    }
    let shape = [b as i64, len as i64];
    let to = |t: Tensor| t.f_to_device(device);
    Ok(SequenceBatch {
        input_ids: to(Tensor::f_from_slice(&ids)?.f_view(shape)?)?,
        attention_mask: to(Tensor::f_from_slice(&mask)?.f_view(shape)?)?,
        query_mask: to(Tensor::f_from_slice(&query)?.f_view(shape)?)?,
        q_vis_index: to(Tensor::f_from_slice(&vis_idx)?.f_view([b as i64, m as i64])?)?,
        q_lin_index: to(Tensor::f_from_slice(&lin_idx)?.f_view([b as i64, n as i64])?)?,
        layouts,
    })
}

/// Rows `index[b, :]` of `h[b]`: `[B, L, d]`, `[B, K]` → `[B, K, d]`.
pub fn gather_rows(h: &Tensor, index: &Tensor) -> Result<Tensor> {
    let d = h.size()[2];
    let idx = index
        .f_unsqueeze(-1)?
        .f_expand([index.size()[0], index.size()[1], d], false)?;
    Ok(h.f_gather(1, &idx, false)?)
}
