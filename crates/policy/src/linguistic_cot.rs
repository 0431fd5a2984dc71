//! Linguistic chain of thought (paper §3.3): P_lin maps H_lin (N × d_vlm) to the frozen
//! auxiliary LM's width; P_lin(H_lin) is prepended as prefix embeddings to the embedded CoT text
//! y_1..y_T, and L_lin = −(1/T) Σ log p(y_i | prefix, y_<i) over real CoT tokens. The LM's
//! weights are frozen, but the gradient flows through it into P_lin and the VLM.

use crate::{PolicyError, Result};
use models::nn::Linear;
use models::qwen3::Qwen3Lm;
use tch::nn::{Path, VarStore};
use tch::{Device, Kind, Reduction, Tensor};

/// The frozen auxiliary decoder (Qwen3-0.6B in the paper), in its own VarStore so it is never in
/// the policy's optimizer or checkpoint.
pub struct AuxDecoder {
    pub vs: VarStore,
    pub lm: Qwen3Lm,
}

impl AuxDecoder {
    /// Loads a Hugging Face Qwen3 checkpoint directory, frozen.
    pub fn from_pretrained(dir: &std::path::Path, device: Device, kind: Kind) -> Result<Self> {
        let (mut vs, lm) = Qwen3Lm::from_pretrained(dir, device, kind)?;
        vs.freeze();
        Ok(Self { vs, lm })
    }

    /// Wraps an already-built LM, freezing its variables.
    pub fn frozen(mut vs: VarStore, lm: Qwen3Lm) -> Self {
        vs.freeze();
        Self { vs, lm }
    }

    /// The same frozen LM in a VarStore of its own (same device, kind and weights): what a
    /// training replica on another thread uses, since a tensor may move between threads but
    /// not be shared by them.
    pub fn replica(&self) -> Result<Self> {
        let mut vs = VarStore::new(self.vs.device());
        vs.set_kind(self.vs.kind());
        let lm = {
            let _zeros = models::nn::skip_init();
            Qwen3Lm::new(vs.root(), self.lm.config())?
        };
        vs.copy(&self.vs)?;
        let mut copy = Self::frozen(vs, lm);
        copy.set_activation_checkpointing(self.lm.model.activation_checkpointing());
        Ok(copy)
    }

    pub fn width(&self) -> i64 {
        self.lm.config().hidden_size
    }

    /// Activation checkpointing of the LM's decoder layers: the gradient that flows through
    /// the frozen LM into P_lin recomputes each layer instead of keeping its activations.
    pub fn set_activation_checkpointing(&mut self, on: bool) {
        self.lm.model.set_activation_checkpointing(on);
    }
}

/// P_lin: d_vlm → d_aux.
#[derive(Debug)]
pub struct LinguisticCotHead {
    p_lin: Linear,
}

impl LinguisticCotHead {
    pub fn new(p: Path, vlm_dim: i64, aux_dim: i64) -> Result<Self> {
        Ok(Self {
            p_lin: Linear::new(&p / "p_lin", vlm_dim, aux_dim, true)?,
        })
    }

    /// Starts P_lin out writing the aux LM's embedding of `start` into every prefix slot (bias
    /// = that embedding, weight scaled by 0.01): a fresh policy's prefix is then what the frozen
    /// LM was pretrained to continue from, not random vectors it never saw (which raised L_lin
    /// above the LM's own CE), and training moves it from there.
    pub fn start_at(&self, aux: &AuxDecoder, start: i64) -> Result<()> {
        let _guard = tch::no_grad_guard();
        let bias = self
            .p_lin
            .bias
            .as_ref()
            .ok_or_else(|| PolicyError::input("P_lin has no bias"))?;
        let ids = Tensor::f_from_slice(&[start])?.f_to_device(bias.device())?;
        let embedding = aux.lm.embed(&ids)?.f_view([-1])?.f_to_kind(bias.kind())?;
        if embedding.size() != bias.size() {
            return Err(PolicyError::input(format!(
                "the aux LM's embedding has width {:?}, P_lin writes {:?}",
                embedding.size(),
                bias.size()
            )));
        }
        bias.shallow_clone().f_copy_(&embedding)?;
        let _scaled = self.p_lin.weight.shallow_clone().f_mul_scalar_(0.01)?;
        Ok(())
    }

    /// The prefix P_lin(H_lin) `[B, N, d_aux]`.
    pub fn prefix(&self, h_lin: &Tensor) -> Result<Tensor> {
        Ok(self.p_lin.forward(h_lin)?)
    }

    /// L_lin for CoT ids `[B, T]` with mask `[B, T]` (1 = real token; a row of zeros = a frame
    /// without CoT, which contributes nothing). Returns 0 (with a graph) when no row has CoT.
    pub fn loss(
        &self,
        h_lin: &Tensor,
        aux: &AuxDecoder,
        cot_ids: &Tensor,
        cot_mask: &Tensor,
    ) -> Result<Tensor> {
        let prefix = self.prefix(h_lin)?;
        let (b, n) = (prefix.size()[0], prefix.size()[1]);
        let t = cot_ids.size()[1];
        if cot_ids.size()[0] != b || cot_mask.size() != cot_ids.size() {
            return Err(PolicyError::input(format!(
                "CoT ids {:?} / mask {:?} do not match a batch of {b}",
                cot_ids.size(),
                cot_mask.size()
            )));
        }
        if t == 0 {
            return Ok(prefix.f_sum(Kind::Float)?.f_mul_scalar(0.0)?);
        }
        let tokens = aux.lm.embed(cot_ids)?.f_to_kind(prefix.kind())?;
        let embeds = Tensor::f_cat(&[&prefix, &tokens], 1)?;
        let ones = Tensor::f_ones([b, n], (Kind::Int64, prefix.device()))?;
        let mask = Tensor::f_cat(&[&ones, &cot_mask.f_to_kind(Kind::Int64)?], 1)?;
        let hidden = aux.lm.forward_embeds(&embeds, Some(&mask), None)?;
        // position n-1+i predicts y_i
        let logits = aux.lm.logits(&hidden.f_narrow(1, n - 1, t)?)?;
        let v = logits.size()[2];
        let ce = logits
            .f_reshape([b * t, v])?
            .f_to_kind(Kind::Float)?
            .f_cross_entropy_loss::<Tensor>(
                &cot_ids.f_reshape([b * t])?,
                None,
                Reduction::None,
                -100,
                0.0,
            )?;
        let weight = cot_mask.f_reshape([b * t])?.f_to_kind(Kind::Float)?;
        let count = weight.f_sum(Kind::Float)?.f_clamp_min(1.0)?;
        Ok(ce.f_mul(&weight)?.f_sum(Kind::Float)?.f_div(&count)?)
    }

    /// Teacher-forced next-token predictions for CoT ids `[1, T]` of one sample: the argmax at
    /// every position given the prefix and the true y_<i, and the mean CE over the T tokens
    /// (L_lin of this sample). Greedy decoding compounds its first mistake; this does not.
    pub fn teacher_forced(
        &self,
        h_lin: &Tensor,
        aux: &AuxDecoder,
        cot_ids: &Tensor,
    ) -> Result<(Vec<i64>, f64)> {
        let _guard = tch::no_grad_guard();
        let t = cot_ids.size().get(1).copied().unwrap_or(0);
        if cot_ids.size() != [1, t] || t == 0 || h_lin.size().first() != Some(&1) {
            return Err(PolicyError::input(format!(
                "teacher forcing takes one sample: H_lin {:?}, CoT ids {:?}",
                h_lin.size(),
                cot_ids.size()
            )));
        }
        let prefix = self.prefix(h_lin)?;
        let n = prefix.size()[1];
        let tokens = aux.lm.embed(cot_ids)?.f_to_kind(prefix.kind())?;
        let hidden = aux
            .lm
            .forward_embeds(&Tensor::f_cat(&[&prefix, &tokens], 1)?, None, None)?;
        // position n-1+i predicts y_i
        let logits = aux
            .lm
            .logits(&hidden.f_narrow(1, n - 1, t)?)?
            .f_squeeze_dim(0)?
            .f_to_kind(Kind::Float)?;
        let ce = logits
            .f_cross_entropy_loss::<Tensor>(
                &cot_ids.f_squeeze_dim(0)?,
                None,
                Reduction::Mean,
                -100,
                0.0,
            )?
            .double_value(&[]);
        let argmax = Vec::<i64>::try_from(logits.f_argmax(-1, false)?)?;
        Ok((argmax, ce))
    }

    /// Greedy decoding of the latent CoT from the prefix of one sample (`h_lin` `[1, N, d]`).
    pub fn decode(
        &self,
        h_lin: &Tensor,
        aux: &AuxDecoder,
        max_tokens: usize,
        eos: Option<i64>,
    ) -> Result<Vec<i64>> {
        self.decode_after(h_lin, aux, &[], max_tokens, eos)
    }

    /// Greedy decoding that continues after the given leading CoT tokens (e.g. the expert's
    /// first token, to see the stream without its first-token error). Returns `lead` followed
    /// by up to `max_tokens − lead.len()` generated ids.
    pub fn decode_after(
        &self,
        h_lin: &Tensor,
        aux: &AuxDecoder,
        lead: &[i64],
        max_tokens: usize,
        eos: Option<i64>,
    ) -> Result<Vec<i64>> {
        let _guard = tch::no_grad_guard();
        let mut prompt = self.prefix(h_lin)?;
        if !lead.is_empty() {
            let ids = Tensor::f_from_slice(lead)?
                .f_view([1, lead.len() as i64])?
                .f_to_device(prompt.device())?;
            let tokens = aux.lm.embed(&ids)?.f_to_kind(prompt.kind())?;
            prompt = Tensor::f_cat(&[&prompt, &tokens], 1)?;
        }
        let mut out = lead.to_vec();
        if lead.last().is_some_and(|&t| Some(t) == eos) {
            return Ok(out);
        }
        out.extend(
            aux.lm
                .generate_greedy(&prompt, max_tokens.saturating_sub(lead.len()), eos)?,
        );
        Ok(out)
    }
}
