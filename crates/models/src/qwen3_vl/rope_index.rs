//! 3-D (t, h, w) position ids for Qwen3-VL's multimodal RoPE, the rule of transformers'
//! `get_rope_index` for images: text tokens advance all three axes together; the merged tokens
//! of an image sit on a `(1, h/m, w/m)` grid starting at the next text position, and text after
//! the image continues from one past the largest position used.

use super::vision::GridThw;
use crate::{ModelError, Result};

/// Token ids the rule needs.
#[derive(Debug, Clone, Copy)]
pub struct VisionTokens {
    pub image: i64,
    pub vision_start: i64,
    pub merge_size: i64,
}

/// Multimodal positions of a batch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RopeIndex {
    /// `[3][B][L]`: the t, h and w position of every token.
    pub positions: [Vec<Vec<i64>>; 3],
    /// `[B]`: `max position + 1 - L`, which continues the positions during decoding.
    pub deltas: Vec<i64>,
}

/// Positions of one batch: `ids[b]` is sample b's token ids (padded to a common length),
/// `valid[b][j]` whether position j is a real token (None = all real). Images are consumed from
/// `grids` in order, across the batch. Padded positions get position 1, as in the reference.
pub fn rope_index(
    ids: &[Vec<i64>],
    valid: Option<&[Vec<bool>]>,
    grids: &[GridThw],
    tokens: VisionTokens,
) -> Result<RopeIndex> {
    let len = ids.first().map_or(0, Vec::len);
    let mut out: [Vec<Vec<i64>>; 3] = std::array::from_fn(|_| vec![vec![1; len]; ids.len()]);
    let mut deltas = Vec::with_capacity(ids.len());
    let mut next_grid = grids.iter();
    for (b, sample) in ids.iter().enumerate() {
        if sample.len() != len {
            return Err(ModelError::input(
                "token id rows of a batch differ in length",
            ));
        }
        let keep: Vec<usize> = match valid {
            Some(v) => (0..len)
                .filter(|&j| v[b].get(j).copied().unwrap_or(false))
                .collect(),
            None => (0..len).collect(),
        };
        let toks: Vec<i64> = keep.iter().map(|&j| sample[j]).collect();
        let images = toks
            .windows(2)
            .filter(|w| w[0] == tokens.vision_start && w[1] == tokens.image)
            .count();
        let mut pos: [Vec<i64>; 3] = Default::default();
        let mut next = 0i64; // first position of the next run
        let mut st = 0usize;
        for _ in 0..images {
            let Some(ed) = toks[st..]
                .iter()
                .position(|&t| t == tokens.image)
                .map(|i| st + i)
            else {
                break;
            };
            let &[t, h, w] = next_grid.next().ok_or_else(|| {
                ModelError::input(format!(
                    "more images in the prompt than the {} image grids given",
                    grids.len()
                ))
            })?;
            let (gh, gw) = (h / tokens.merge_size, w / tokens.merge_size);
            for i in 0..(ed - st) as i64 {
                pos.iter_mut().for_each(|axis| axis.push(next + i));
            }
            let base = next + (ed - st) as i64;
            for ti in 0..t {
                for hi in 0..gh {
                    for wi in 0..gw {
                        pos[0].push(base + ti);
                        pos[1].push(base + hi);
                        pos[2].push(base + wi);
                    }
                }
            }
            next = base + (t - 1).max(gh - 1).max(gw - 1) + 1;
            st = ed + (t * gh * gw) as usize;
        }
        if st < toks.len() {
            for i in 0..(toks.len() - st) as i64 {
                pos.iter_mut().for_each(|axis| axis.push(next + i));
            }
        }
        if pos[0].len() != toks.len() {
            return Err(ModelError::input(format!(
                "sample {b}: the image placeholder tokens do not match the image grids ({} positions for {} tokens)",
                pos[0].len(),
                toks.len()
            )));
        }
        for (axis, p) in pos.iter().enumerate() {
            for (&j, &v) in keep.iter().zip(p) {
                out[axis][b][j] = v;
            }
        }
        let max = pos.iter().flatten().copied().max().unwrap_or(-1);
        deltas.push(max + 1 - len as i64);
    }
    Ok(RopeIndex {
        positions: out,
        deltas,
    })
}
