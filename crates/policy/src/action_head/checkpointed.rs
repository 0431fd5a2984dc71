//! One DiT block as a recomputed segment (activation checkpointing): its tensors — the tokens,
//! the AdaLN modulation, the keys/values or H_vlm it attends to, the dropout masks drawn for
//! it — go in as the segment's inputs, so the block keeps none of its activations and the
//! recompute sees exactly what the forward saw (the masks are inputs, not redrawn).

use super::{Block, BlockKeys, BlockMasks, DropoutMasks, Modulation};
use crate::{PolicyError, Result};
use recompute::Shared;
use tch::Tensor;

/// Which optional tensors follow the fixed ones in the segment's inputs.
#[derive(Clone, Copy)]
struct Layout {
    /// 0 = own keys, 2 = (K, V), 1 = H_vlm.
    key_tensors: usize,
    key_mask: bool,
    /// The dropout rate, when masks follow.
    dropout: Option<f64>,
    attn_final: bool,
    ff_final: bool,
}

/// `block.forward(x, ada, keys, drop)`, recomputed during backward.
pub(super) fn block(
    block: &Shared<Block>,
    x: &Tensor,
    ada: &Modulation,
    keys: BlockKeys,
    drop: Option<(&DropoutMasks, &BlockMasks)>,
) -> Result<Tensor> {
    let mut inputs: Vec<&Tensor> = vec![x, &ada.one_plus_scale, &ada.shift];
    let key_mask = match keys {
        BlockKeys::Own => None,
        BlockKeys::Kv(k, v, mask) => {
            inputs.extend([k, v]);
            mask
        }
        BlockKeys::Raw(h_vlm, mask) => {
            inputs.push(h_vlm);
            mask
        }
    };
    inputs.extend(key_mask);
    let layout = Layout {
        key_tensors: match keys {
            BlockKeys::Own => 0,
            BlockKeys::Kv(..) => 2,
            BlockKeys::Raw(..) => 1,
        },
        key_mask: key_mask.is_some(),
        dropout: drop.map(|(d, _)| d.p),
        attn_final: drop.is_some_and(|(_, m)| m.attn_final.is_some()),
        ff_final: drop.is_some_and(|(_, m)| m.ff_final.is_some()),
    };
    if let Some((_, m)) = drop {
        inputs.push(&m.attn_out);
        inputs.extend(m.attn_final.as_ref());
        inputs.push(&m.ff_hidden);
        inputs.extend(m.ff_final.as_ref());
    }
    let block = block.clone();
    let mut out = recompute::checkpoint(&inputs, 1, move |xs| {
        run(&block, xs, layout)
            .map(|y| vec![y])
            .map_err(|e| e.to_string())
    })
    .map_err(PolicyError::from)?;
    Ok(out.remove(0))
}

/// The block on the unpacked inputs.
fn run(block: &Block, xs: &[Tensor], layout: Layout) -> Result<Tensor> {
    let mut rest = xs[3..].iter();
    let mut next = || {
        rest.next()
            .ok_or_else(|| PolicyError::input("checkpointed DiT block: too few inputs"))
    };
    let ada = Modulation {
        one_plus_scale: xs[1].shallow_clone(),
        shift: xs[2].shallow_clone(),
    };
    let (k, v) = match layout.key_tensors {
        2 => (Some(next()?), Some(next()?)),
        1 => (Some(next()?), None),
        _ => (None, None),
    };
    let mask = if layout.key_mask { Some(next()?) } else { None };
    let keys = match (k, v) {
        (Some(k), Some(v)) => BlockKeys::Kv(k, v, mask),
        (Some(h_vlm), None) => BlockKeys::Raw(h_vlm, mask),
        _ => BlockKeys::Own,
    };
    let masks = match layout.dropout {
        None => None,
        Some(p) => {
            let attn_out = next()?.shallow_clone();
            let attn_final = if layout.attn_final {
                Some(next()?.shallow_clone())
            } else {
                None
            };
            let ff_hidden = next()?.shallow_clone();
            let ff_final = if layout.ff_final {
                Some(next()?.shallow_clone())
            } else {
                None
            };
            let one = BlockMasks {
                attn_out,
                attn_final,
                ff_hidden,
                ff_final,
            };
            // only the rate is read from the set; the block's own masks come in `one`
            Some((DropoutMasks::rate_only(p), one))
        }
    };
    block.forward(&xs[0], &ada, keys, masks.as_ref().map(|(d, m)| (d, m)))
}
