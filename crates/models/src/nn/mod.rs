//! A thin neural-net layer over tch. Each module takes the `nn::Path` of its HF checkpoint key
//! (`model.language_model.layers.0.self_attn.q_proj`), so a VarStore name reads like the
//! safetensors key and loading is a name-for-name copy.
//!
//! Every forward uses tch's fallible `f_*` calls: shape errors from user input become `Result`s.

mod attention;
mod rotary;

pub use attention::{attend, causal_padding_mask, repeat_kv};
pub use rotary::{apply_rotary, rotate_half};

use crate::Result;
use tch::nn::{Init, Path};
use tch::{Kind, Tensor};

thread_local! {
    static SKIP_INIT: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// While the guard lives, new weights on this thread are zeros instead of random: a model about
/// to be overwritten by a checkpoint should not spend seconds drawing billions of normals.
pub struct SkipInit(bool);

pub fn skip_init() -> SkipInit {
    SkipInit(SKIP_INIT.with(|s| s.replace(true)))
}

impl Drop for SkipInit {
    fn drop(&mut self) {
        SKIP_INIT.with(|s| s.set(self.0));
    }
}

/// Initialisation of weight matrices when a model is built without a checkpoint (tests,
/// benchmarks, training from scratch): HF's normal(0, 0.02).
pub fn weight_init() -> Init {
    if SKIP_INIT.with(|s| s.get()) {
        Init::Const(0.)
    } else {
        Init::Randn {
            mean: 0.,
            stdev: 0.02,
        }
    }
}

/// `y = x Wᵀ + b`, weight `[out, in]` as in PyTorch and the checkpoints.
#[derive(Debug)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    pub fn new(p: Path, in_dim: i64, out_dim: i64, bias: bool) -> Result<Self> {
        let weight = p.f_var("weight", &[out_dim, in_dim], weight_init())?;
        let bias = if bias {
            Some(p.f_var("bias", &[out_dim], Init::Const(0.))?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.f_linear(&self.weight, self.bias.as_ref())?)
    }
}

/// Token embedding table `[vocab, dim]`.
#[derive(Debug)]
pub struct Embedding {
    pub weight: Tensor,
}

impl Embedding {
    pub fn new(p: Path, vocab: i64, dim: i64) -> Result<Self> {
        let weight = p.f_var("weight", &[vocab, dim], weight_init())?;
        Ok(Self { weight })
    }

    /// Looks up `ids` (any shape, i64); ids outside the vocabulary are an error, not a crash.
    pub fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        let vocab = self.weight.size()[0];
        if ids.numel() > 0 {
            let (lo, hi) = (ids.f_min()?.int64_value(&[]), ids.f_max()?.int64_value(&[]));
            if lo < 0 || hi >= vocab {
                return Err(crate::ModelError::input(format!(
                    "token id out of range: ids span [{lo}, {hi}], vocabulary has {vocab} entries"
                )));
            }
        }
        Ok(Tensor::f_embedding(&self.weight, ids, -1, false, false)?)
    }
}

/// RMSNorm as Qwen3: normalise in f32, cast back, then scale (`weight * x.to(dtype)`).
#[derive(Debug)]
pub struct RmsNorm {
    pub weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn new(p: Path, dim: i64, eps: f64) -> Result<Self> {
        let weight = p.f_var("weight", &[dim], Init::Const(1.))?;
        Ok(Self { weight, eps })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dtype = x.kind();
        let x32 = x.f_to_kind(Kind::Float)?;
        let variance = x32
            .f_pow_tensor_scalar(2)?
            .f_mean_dim(-1, true, Kind::Float)?;
        let normed = x32.f_mul(&variance.f_add_scalar(self.eps)?.f_rsqrt()?)?;
        Ok(self.weight.f_mul(&normed.f_to_kind(dtype)?)?)
    }
}

/// LayerNorm with affine weight and bias (vision tower, patch mergers).
#[derive(Debug)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    dim: i64,
    eps: f64,
}

impl LayerNorm {
    pub fn new(p: Path, dim: i64, eps: f64) -> Result<Self> {
        let weight = p.f_var("weight", &[dim], Init::Const(1.))?;
        let bias = p.f_var("bias", &[dim], Init::Const(0.))?;
        Ok(Self {
            weight,
            bias,
            dim,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.f_layer_norm(
            [self.dim],
            Some(&self.weight),
            Some(&self.bias),
            self.eps,
            false,
        )?)
    }
}

/// Activation functions named as in HF configs (`hidden_act`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Silu,
    /// `gelu_pytorch_tanh`
    GeluTanh,
    /// exact erf GELU (`gelu`)
    Gelu,
}

impl Activation {
    pub fn from_hf(name: &str) -> Option<Self> {
        match name {
            "silu" | "swish" => Some(Self::Silu),
            "gelu_pytorch_tanh" | "gelu_new" | "gelu_fast" => Some(Self::GeluTanh),
            "gelu" => Some(Self::Gelu),
            _ => None,
        }
    }

    pub fn forward(self, x: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Self::Silu => x.f_silu()?,
            Self::GeluTanh => x.f_gelu("tanh")?,
            Self::Gelu => x.f_gelu("none")?,
        })
    }
}

/// SwiGLU MLP of the Qwen3 decoder: `down(act(gate(x)) * up(x))`.
#[derive(Debug)]
pub struct GatedMlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    act: Activation,
}

impl GatedMlp {
    pub fn new(p: Path, dim: i64, hidden: i64, act: Activation) -> Result<Self> {
        Ok(Self {
            gate_proj: Linear::new(&p / "gate_proj", dim, hidden, false)?,
            up_proj: Linear::new(&p / "up_proj", dim, hidden, false)?,
            down_proj: Linear::new(&p / "down_proj", hidden, dim, false)?,
            act,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let gate = self.act.forward(&self.gate_proj.forward(x)?)?;
        self.down_proj
            .forward(&gate.f_mul(&self.up_proj.forward(x)?)?)
    }
}

/// Two-layer MLP `fc2(act(fc1(x)))` with biases (vision blocks and patch mergers).
#[derive(Debug)]
pub struct Mlp {
    linear_fc1: Linear,
    linear_fc2: Linear,
    act: Activation,
}

impl Mlp {
    pub fn new(p: Path, dims: (i64, i64, i64), act: Activation) -> Result<Self> {
        let (input, hidden, output) = dims;
        Ok(Self {
            linear_fc1: Linear::new(&p / "linear_fc1", input, hidden, true)?,
            linear_fc2: Linear::new(&p / "linear_fc2", hidden, output, true)?,
            act,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.linear_fc2
            .forward(&self.act.forward(&self.linear_fc1.forward(x)?)?)
    }
}
