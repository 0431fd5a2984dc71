//! Scaled dot-product attention through libtorch's fused kernel, and the masks it needs.

use crate::Result;
use tch::{Device, Kind, Tensor};

/// `[B, H_kv, S, D] -> [B, H_kv·n_rep, S, D]`, each kv head serving `n_rep` query heads (GQA).
pub fn repeat_kv(x: &Tensor, n_rep: i64) -> Result<Tensor> {
    if n_rep == 1 {
        return Ok(x.shallow_clone());
    }
    let s = x.size();
    let (b, h, len, d) = (s[0], s[1], s[2], s[3]);
    Ok(x.f_unsqueeze(2)?
        .f_expand([b, h, n_rep, len, d], false)?
        .f_reshape([b, h * n_rep, len, d])?)
}

/// `softmax(q kᵀ · scale + mask) v` with `q: [B,H,L,D]`, `k, v: [B,H,S,D]`; `mask` is boolean
/// (true = may attend), broadcastable to `[B,H,L,S]`.
pub fn attend(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    Ok(Tensor::f_scaled_dot_product_attention(
        q, k, v, mask, 0.0, false, scale, false,
    )?)
}

/// Boolean `[B, 1, L, S]` mask: query `i` (absolute position `past + i`) may attend key `j` when
/// `j <= past + i` and key `j` is not padding. `key_valid: [B, S]` (nonzero = real token), or
/// `None` when nothing is padded. A padded query row would otherwise see no key at all (NaN in
/// softmax); it is allowed its own position, which changes nothing for real tokens.
pub fn causal_padding_mask(
    batch: i64,
    query_len: i64,
    past: i64,
    key_valid: Option<&Tensor>,
    device: Device,
) -> Result<Tensor> {
    let keys = past + query_len;
    let opts = (Kind::Int64, device);
    let q_pos = Tensor::f_arange_start(past, keys, opts)?.f_view([query_len, 1])?;
    let k_pos = Tensor::f_arange(keys, opts)?.f_view([1, keys])?;
    let causal = k_pos.f_le_tensor(&q_pos)?; // [L, S]
    let mask = causal
        .f_unsqueeze(0)?
        .f_expand([batch, query_len, keys], false)?;
    let mask = match key_valid {
        None => mask,
        Some(valid) => {
            let valid = valid.f_to_device(device)?.f_ne(0)?;
            if valid.size() != [batch, keys] {
                return Err(crate::ModelError::input(format!(
                    "attention mask has shape {:?}, expected [{batch}, {keys}]",
                    valid.size()
                )));
            }
            let own = q_pos.f_eq_tensor(&k_pos)?.f_unsqueeze(0)?;
            mask.f_logical_and(&valid.f_unsqueeze(1)?)?
                .f_logical_or(&own)?
        }
    };
    Ok(mask.f_unsqueeze(1)?)
}
