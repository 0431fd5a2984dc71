//! One DINOv2 block as DA3 configures it: pre-norm attention and feed-forward, each scaled by a
//! LayerScale `gamma`; attention with a fused qkv projection, optional per-head QK LayerNorm and
//! optional 2-D rotary.

use super::config::{Da3Config, Ffn};
use super::rope::RopeTables;
use crate::nn::{LayerNorm, Linear};
use crate::Result;
use tch::nn::{Init, Path};
use tch::Tensor;

/// LayerNorm eps of the block norms (`Block(ln_eps=1e-6)`).
const BLOCK_EPS: f64 = 1e-6;
/// `nn.LayerNorm`'s default, used by the QK norms and the final norm.
pub const DEFAULT_EPS: f64 = 1e-5;

#[derive(Debug)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    qk_norm: Option<(LayerNorm, LayerNorm)>,
    heads: i64,
}

impl Attention {
    fn forward(&self, x: &Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
        let s = x.size();
        let (b, n, c) = (s[0], s[1], s[2]);
        let qkv = self
            .qkv
            .forward(x)?
            .f_reshape([b, n, 3, self.heads, c / self.heads])?
            .f_permute([2, 0, 3, 1, 4])?;
        let (mut q, mut k, v) = (qkv.f_get(0)?, qkv.f_get(1)?, qkv.f_get(2)?);
        if let Some((qn, kn)) = &self.qk_norm {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        if let Some(r) = rope {
            q = r.apply(&q)?;
            k = r.apply(&k)?;
        }
        let out = Tensor::f_scaled_dot_product_attention(
            &q,
            &k,
            &v,
            None::<Tensor>,
            0.0,
            false,
            None,
            false,
        )?;
        self.proj
            .forward(&out.f_transpose(1, 2)?.f_reshape([b, n, c])?)
    }
}

#[derive(Debug)]
enum FeedForward {
    Mlp { fc1: Linear, fc2: Linear },
    SwiGlu { w12: Linear, w3: Linear },
}

impl FeedForward {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Mlp { fc1, fc2 } => fc2.forward(&fc1.forward(x)?.f_gelu("none")?),
            Self::SwiGlu { w12, w3 } => {
                let h = w12.forward(x)?;
                let half = h.size()[2] / 2;
                let gate = h.f_narrow(2, 0, half)?.f_silu()?;
                w3.forward(&gate.f_mul(&h.f_narrow(2, half, half)?)?)
            }
        }
    }
}

/// `x + ls1·attn(norm1(x)); x + ls2·ffn(norm2(x))`.
#[derive(Debug)]
pub struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    ffn: FeedForward,
    ls2: Tensor,
    /// Whether this block applies rotary (the caller passes the tables).
    pub rope: bool,
}

impl Block {
    pub fn new(p: Path, cfg: &Da3Config, index: usize) -> Result<Self> {
        let d = cfg.embed_dim;
        let hd = cfg.head_dim();
        let a = &p / "attn";
        let qk_norm = if cfg.qk_norm(index) {
            Some((
                LayerNorm::new(&a / "q_norm", hd, DEFAULT_EPS)?,
                LayerNorm::new(&a / "k_norm", hd, DEFAULT_EPS)?,
            ))
        } else {
            None
        };
        let hidden = cfg.ffn_hidden();
        let m = &p / "mlp";
        let ffn = match cfg.ffn {
            Ffn::Mlp => FeedForward::Mlp {
                fc1: Linear::new(&m / "fc1", d, hidden, true)?,
                fc2: Linear::new(&m / "fc2", hidden, d, true)?,
            },
            Ffn::Swiglu => FeedForward::SwiGlu {
                w12: Linear::new(&m / "w12", d, 2 * hidden, true)?,
                w3: Linear::new(&m / "w3", hidden, d, true)?,
            },
        };
        Ok(Self {
            norm1: LayerNorm::new(&p / "norm1", d, BLOCK_EPS)?,
            attn: Attention {
                qkv: Linear::new(&a / "qkv", d, 3 * d, true)?,
                proj: Linear::new(&a / "proj", d, d, true)?,
                qk_norm,
                heads: cfg.num_heads,
            },
            ls1: (&p / "ls1").f_var("gamma", &[d], Init::Const(1.))?,
            norm2: LayerNorm::new(&p / "norm2", d, BLOCK_EPS)?,
            ffn,
            ls2: (&p / "ls2").f_var("gamma", &[d], Init::Const(1.))?,
            rope: cfg.rope(index),
        })
    }

    /// `x: [B, N, C]`; `rope` is used only if this block applies rotary.
    pub fn forward(&self, x: &Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
        let rope = rope.filter(|_| self.rope);
        let h = self.attn.forward(&self.norm1.forward(x)?, rope)?;
        let x = x.f_add(&h.f_mul(&self.ls1)?)?;
        let h = self.ffn.forward(&self.norm2.forward(&x)?)?;
        Ok(x.f_add(&h.f_mul(&self.ls2)?)?)
    }
}
