//! DualCoT-VLA: one VLM forward over `[V_obs, Q_vis, L_instr, Q_lin]` (sequence.rs) gives
//! H_vlm, H_vis = H[Q_vis], H_lin = H[Q_lin]; the loss is
//! `λ_vis·L_vis + λ_lin·L_lin + λ_act·L_act` (paper Eq. 7); inference is one VLM forward and
//! K Euler steps of the DiT.
//!
//! Variables live in one VarStore under three optimizer groups: `vlm.*` (group 0), `cot.*`
//! (query tokens and projectors, group 1), `action_head.*` (group 2). The teacher and the aux
//! LM are outside it: they are never trained and never saved with the policy.

use crate::action_head::{ActionHead, DitContext};
use crate::config::PolicyConfig;
use crate::flow_matching::{
    flow_matching_loss_drawn, initial_noise, sample_actions_from, FlowDraws,
};
use crate::linguistic_cot::{AuxDecoder, LinguisticCotHead};
use crate::rng::Rng;
use crate::sequence::{collate, gather_rows, layout, PromptTokens, SampleLayout, SequenceBatch};
use crate::visual_cot::VisualCotHead;
use crate::{PolicyError, Result};
use models::qwen3_vl::{GridThw, Qwen3Vl, Qwen3VlConfig, VisionOutput, VlInputs};
use std::path::Path;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

pub const GROUP_VLM: usize = 0;
pub const GROUP_COT: usize = 1;
pub const GROUP_HEAD: usize = 2;

/// One preprocessed image of an observation.
#[derive(Debug)]
pub struct ImageInput {
    /// `[t·h·w, C·T·P·P]` as the Qwen3-VL processor makes it.
    pub pixel_values: Tensor,
    pub grid: GridThw,
}

/// What the policy sees at one step.
#[derive(Debug)]
pub struct Observation {
    pub images: Vec<ImageInput>,
    /// Instruction text tokenised with the VLM's tokenizer.
    pub instruction_ids: Vec<i64>,
    /// `[state_dim]` (normalised), when the policy uses state.
    pub state: Option<Tensor>,
}

/// Training targets of a batch.
#[derive(Debug)]
pub struct Targets {
    /// `[B, H, A]` normalised action chunk.
    pub actions: Tensor,
    /// `[B, H]`: 1 where the chunk is inside the episode.
    pub action_mask: Tensor,
    /// `[B, T]` CoT ids in the aux LM's vocabulary and `[B, T]` mask (a zero row = no CoT).
    pub cot_ids: Tensor,
    pub cot_mask: Tensor,
    /// `[B, P, d_t]` teacher features (from the teacher or its cache).
    pub teacher_features: Option<Tensor>,
}

/// The loss terms of one batch; `total` carries the graph.
#[derive(Debug)]
pub struct Losses {
    pub total: Tensor,
    pub action: f64,
    pub visual: Option<f64>,
    pub linguistic: Option<f64>,
}

/// The result of the single VLM forward.
pub struct Encoded {
    /// `[B, L, d]` final-layer hidden states of every position, and `[B, L]` mask.
    pub h_vlm: Tensor,
    pub mask: Tensor,
    /// `[B, M, d]` / `[B, N, d]`, when the stream is on.
    pub h_vis: Option<Tensor>,
    pub h_lin: Option<Tensor>,
    pub sequence: SequenceBatch,
}

pub struct DualCotPolicy {
    pub vs: VarStore,
    pub vlm: Qwen3Vl,
    /// Q_vis `[M, d]`, Q_lin `[N, d]`.
    q_vis: Option<Tensor>,
    q_lin: Option<Tensor>,
    visual_cot: Option<VisualCotHead>,
    linguistic_cot: Option<LinguisticCotHead>,
    head: ActionHead,
    pub config: PolicyConfig,
    pub tokens: PromptTokens,
    device: Device,
    /// See [`Self::set_activation_checkpointing`].
    activation_checkpointing: bool,
}

impl DualCotPolicy {
    /// A policy with freshly initialised weights, drawn from libtorch's generator (seed it
    /// with [`crate::rng::seed_global`] first; under `models::nn::skip_init` they are zeros and
    /// nothing is drawn); load a VLM checkpoint into it with [`Self::load_vlm`].
    pub fn new(
        vlm_config: &Qwen3VlConfig,
        tokens: PromptTokens,
        config: PolicyConfig,
        device: Device,
    ) -> Result<Self> {
        Self::new_in(vlm_config, tokens, config, device, Kind::Float)
    }

    /// As [`Self::new`], with the weights created in `kind` (a 4B model in bf16 never holds
    /// its f32 copy).
    pub fn new_in(
        vlm_config: &Qwen3VlConfig,
        tokens: PromptTokens,
        config: PolicyConfig,
        device: Device,
        kind: Kind,
    ) -> Result<Self> {
        config.validate()?;
        let mut vs = VarStore::new(device);
        vs.set_kind(kind);
        let d = vlm_config.text_config.hidden_size;
        let vlm = Qwen3Vl::new(vs.root().set_group(GROUP_VLM) / "vlm", vlm_config)?;
        let cot = vs.root().set_group(GROUP_COT) / "cot";
        // normal(0, 0.02), zeros under skip_init
        let query_init = models::nn::weight_init();
        let (m, n) = config.query_counts();
        let q_vis = if m > 0 {
            Some(cot.f_var("q_vis", &[m as i64, d], query_init)?)
        } else {
            None
        };
        let q_lin = if n > 0 {
            Some(cot.f_var("q_lin", &[n as i64, d], query_init)?)
        } else {
            None
        };
        let visual_cot = if config.cot.visual() {
            Some(VisualCotHead::new(
                &cot / "visual",
                d,
                config.teacher_patches,
                config.teacher_dim,
                config.visual_cot_heads,
            )?)
        } else {
            None
        };
        let linguistic_cot = if config.cot.linguistic() {
            Some(LinguisticCotHead::new(
                &cot / "linguistic",
                d,
                config.aux_dim,
            )?)
        } else {
            None
        };
        let head = ActionHead::new(
            vs.root().set_group(GROUP_HEAD) / "action_head",
            &config.dit,
            d,
            config.action_dim,
            config.state_dim,
        )?;
        let policy = Self {
            vs,
            vlm,
            q_vis,
            q_lin,
            visual_cot,
            linguistic_cot,
            head,
            config,
            tokens,
            device,
            activation_checkpointing: false,
        };
        policy.apply_freezing();
        Ok(policy)
    }

    /// The same policy (configuration, weights, frozen parts) in a VarStore of its own on the
    /// same device and in the same kind: a data-parallel training replica for another thread,
    /// since a tensor may move between threads but not be shared by them.
    pub fn replica(&self, vlm_config: &Qwen3VlConfig) -> Result<Self> {
        let mut copy = {
            let _zeros = models::nn::skip_init();
            Self::new(
                vlm_config,
                self.tokens.clone(),
                self.config.clone(),
                self.device,
            )?
        };
        copy.vs.set_kind(self.vs.kind());
        copy.vs.copy(&self.vs)?;
        copy.set_activation_checkpointing(self.activation_checkpointing);
        Ok(copy)
    }

    /// Copies a Hugging Face Qwen3-VL checkpoint into the VLM part.
    pub fn load_vlm(&self, dir: &Path) -> Result<()> {
        Qwen3Vl::load_weights(&self.vs, "vlm.", dir)?;
        Ok(())
    }

    /// Frozen parts (the vision tower when configured) keep no gradient, so no optimizer step
    /// can move them.
    fn apply_freezing(&self) {
        if self.config.freeze_vision_tower {
            for (name, t) in self.vs.variables() {
                if name.starts_with("vlm.model.visual.") {
                    let _ = t.set_requires_grad(false);
                }
            }
        }
    }

    /// Activation checkpointing (`model.activation_checkpointing = "layers"`): every vision
    /// block, text decoder layer and DiT block keeps only its inputs during a training forward
    /// and is recomputed during backward. Same numbers, less memory, one more forward.
    pub fn set_activation_checkpointing(&mut self, on: bool) {
        self.activation_checkpointing = on;
        self.vlm.set_activation_checkpointing(on);
        self.head.set_activation_checkpointing(on);
    }

    pub fn device(&self) -> Device {
        self.device
    }

    pub fn action_head(&self) -> &ActionHead {
        &self.head
    }

    /// The one VLM forward of a batch of observations.
    pub fn encode(&self, obs: &[Observation]) -> Result<Encoded> {
        self.check_cameras(obs)?;
        let (m, n) = self.config.query_counts();
        let layouts = obs.iter().map(|o| self.layout_of(o, m, n)).collect();
        let sequence = collate(layouts, self.tokens.placeholder, self.device)?;
        let embeds = self.vlm.embed_tokens(&sequence.input_ids)?;
        let embeds = self.splice_queries(&embeds, &sequence.query_mask, obs.len() as i64)?;
        let (vision, grids) = self.encode_images(obs)?;
        let image_mask = sequence.input_ids.f_eq(self.vlm.config.image_token_id)?;
        let (positions, _) =
            self.vlm
                .position_ids(&sequence.input_ids, Some(&sequence.attention_mask), &grids)?;
        let h_vlm = self.vlm.forward_embeds(
            &embeds,
            vision.as_ref().map(|v| (&image_mask, v)),
            &positions,
            Some(&sequence.attention_mask),
            None,
        )?;
        let h_vis = if m > 0 {
            Some(gather_rows(&h_vlm, &sequence.q_vis_index)?)
        } else {
            None
        };
        let h_lin = if n > 0 {
            Some(gather_rows(&h_vlm, &sequence.q_lin_index)?)
        } else {
            None
        };
        Ok(Encoded {
            mask: sequence.attention_mask.shallow_clone(),
            h_vlm,
            h_vis,
            h_lin,
            sequence,
        })
    }

    /// Every observation carries one image per trained camera: a different count would still
    /// encode (the sequence just gets more or fewer image tokens) and act on inputs the policy
    /// never saw.
    fn check_cameras(&self, obs: &[Observation]) -> Result<()> {
        let want = self.config.cameras;
        match obs.iter().position(|o| o.images.len() as i64 != want) {
            None => Ok(()),
            Some(i) => Err(PolicyError::input(format!(
                "observation {i} has {} image(s); the policy was trained on {want} camera(s)",
                obs[i].images.len()
            ))),
        }
    }

    /// Replaces the embeddings of the query slots by Q_vis then Q_lin, for every row.
    fn splice_queries(&self, embeds: &Tensor, query_mask: &Tensor, batch: i64) -> Result<Tensor> {
        let queries: Vec<&Tensor> = self.q_vis.iter().chain(self.q_lin.iter()).collect();
        if queries.is_empty() {
            return Ok(embeds.shallow_clone());
        }
        let per_row = Tensor::f_cat(&queries, 0)?.f_to_kind(embeds.kind())?;
        let rows = per_row.f_repeat([batch, 1])?;
        let mask = query_mask.f_unsqueeze(-1)?.f_expand_as(embeds)?;
        Ok(embeds.f_masked_scatter(&mask, &rows)?)
    }

    fn encode_images(&self, obs: &[Observation]) -> Result<(Option<VisionOutput>, Vec<GridThw>)> {
        let (pixels, grids) = self.pixels(obs)?;
        let vision = match pixels {
            Some(p) => Some(self.vlm.visual.forward(&p, &grids)?),
            None => None,
        };
        Ok((vision, grids))
    }

    /// One observation's sequence with `m` / `n` query slots.
    fn layout_of(&self, obs: &Observation, m: usize, n: usize) -> SampleLayout {
        let counts: Vec<i64> = obs
            .images
            .iter()
            .map(|i| self.vlm.visual.merged_tokens(i.grid))
            .collect();
        layout(&self.tokens, &counts, &obs.instruction_ids, m, n)
    }

    /// All images of a batch, concatenated in order on the policy's device, with their grids.
    fn pixels(&self, obs: &[Observation]) -> Result<(Option<Tensor>, Vec<GridThw>)> {
        let images: Vec<&ImageInput> = obs.iter().flat_map(|o| &o.images).collect();
        if images.is_empty() {
            return Ok((None, vec![]));
        }
        let grids: Vec<GridThw> = images.iter().map(|i| i.grid).collect();
        let pixels: Vec<Tensor> = images
            .iter()
            .map(|i| i.pixel_values.f_to_device(self.device))
            .collect::<std::result::Result<_, _>>()?;
        Ok((Some(Tensor::f_cat(&pixels, 0)?), grids))
    }

    fn states(&self, obs: &[Observation]) -> Result<Option<Tensor>> {
        let Some(dim) = self.config.state_dim else {
            return Ok(None);
        };
        let rows = obs
            .iter()
            .map(|o| {
                let s = o.state.as_ref().ok_or_else(|| {
                    PolicyError::input("the policy uses state but an observation has none")
                })?;
                if s.size() != [dim] {
                    return Err(PolicyError::input(format!(
                        "state has shape {:?}, expected [{dim}]",
                        s.size()
                    )));
                }
                Ok(s.f_to_device(self.device)?.f_to_kind(Kind::Float)?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Some(Tensor::f_stack(&rows, 0)?))
    }

    /// The joint training loss of a batch, its randomness drawn from `rng`. `aux` is required
    /// when the linguistic stream is on, teacher features when the visual stream is on.
    pub fn loss(
        &self,
        obs: &[Observation],
        targets: &Targets,
        aux: Option<&AuxDecoder>,
        rng: &mut Rng,
    ) -> Result<Losses> {
        let draws = self.flow_draws(targets, rng)?;
        self.loss_drawn(obs, targets, aux, &draws)
    }

    /// The flow-matching noise, times and dropout masks of a batch's loss (all of the loss's
    /// randomness), drawn from `rng`.
    pub fn flow_draws(&self, targets: &Targets, rng: &mut Rng) -> Result<FlowDraws> {
        let s = targets.actions.size();
        if s.len() != 3 {
            return Err(PolicyError::input(format!(
                "target actions have shape {s:?}, expected [batch, horizon, action_dim]"
            )));
        }
        FlowDraws::draw(
            &self.head,
            s[0],
            s[1],
            self.config.repeated_diffusion_steps,
            rng,
        )
    }

    /// As [`Self::loss`], with the randomness drawn beforehand ([`Self::flow_draws`]): what lets
    /// replicas on other threads compute micro-batches with the numbers a sequential run draws.
    pub fn loss_drawn(
        &self,
        obs: &[Observation],
        targets: &Targets,
        aux: Option<&AuxDecoder>,
        draws: &FlowDraws,
    ) -> Result<Losses> {
        let enc = self.encode(obs)?;
        let state = self.states(obs)?;
        let ctx = self.head.context(&enc.h_vlm, Some(&enc.mask))?;
        let l_act = flow_matching_loss_drawn(
            &self.head,
            &ctx,
            &targets.actions.f_to_device(self.device)?,
            &targets.action_mask.f_to_device(self.device)?,
            state.as_ref(),
            self.config.repeated_diffusion_steps,
            draws,
        )?;
        let mut total = l_act.f_mul_scalar(self.config.lambda_act)?;
        let mut visual = None;
        if let (Some(head), Some(h_vis)) = (&self.visual_cot, &enc.h_vis) {
            let features = targets.teacher_features.as_ref().ok_or_else(|| {
                PolicyError::input("the visual CoT is on but the batch has no teacher features")
            })?;
            let l_vis = head.loss(h_vis, &features.f_to_device(self.device)?)?;
            visual = Some(l_vis.double_value(&[]));
            total = total.f_add(&l_vis.f_mul_scalar(self.config.lambda_vis)?)?;
        }
        let mut linguistic = None;
        if let (Some(head), Some(h_lin)) = (&self.linguistic_cot, &enc.h_lin) {
            let aux = aux.ok_or_else(|| {
                PolicyError::input("the linguistic CoT is on but no aux LM was given")
            })?;
            let l_lin = head.loss(
                h_lin,
                aux,
                &targets.cot_ids.f_to_device(self.device)?,
                &targets.cot_mask.f_to_device(self.device)?,
            )?;
            linguistic = Some(l_lin.double_value(&[]));
            total = total.f_add(&l_lin.f_mul_scalar(self.config.lambda_lin)?)?;
        }
        Ok(Losses {
            action: l_act.double_value(&[]),
            total,
            visual,
            linguistic,
        })
    }

    /// Action chunks `[B, H, A]` (normalised) for a batch of observations: one VLM forward,
    /// K/V of H_vlm computed once, K Euler steps from the initial noise of `rng` (its B rows in
    /// order, [`Self::noise`]).
    pub fn predict(&self, obs: &[Observation], rng: &mut Rng) -> Result<Tensor> {
        let noise = self.noise(rng, obs.len() as i64)?;
        self.predict_from(obs, &noise)
    }

    /// As [`Self::predict`], from the given initial noise `[B, H, A]` (one row per
    /// observation, e.g. each drawn from its own client's generator).
    pub fn predict_from(&self, obs: &[Observation], noise: &Tensor) -> Result<Tensor> {
        let _guard = tch::no_grad_guard();
        let enc = self.encode(obs)?;
        self.act(&enc.h_vlm, Some(&enc.mask), obs, noise)
    }

    /// The initial noise of sampling `rows` chunks: `[rows, H, A]` standard normals from `rng`,
    /// row after row, on the CPU.
    pub fn noise(&self, rng: &mut Rng, rows: i64) -> Result<Tensor> {
        initial_noise(&self.head, rng, rows, self.config.horizon)
    }

    /// The action-head stage of inference: the cross-attention K/V of `h_vlm` `[B, S, d]`
    /// (mask `[B, S]`, nonzero = real token) once, then K Euler steps from `noise` `[B, H, A]`.
    /// [`Self::predict`] and [`Self::predict_ar_cot`] end with it; `bench latency` times it on
    /// its own.
    pub fn act(
        &self,
        h_vlm: &Tensor,
        mask: Option<&Tensor>,
        obs: &[Observation],
        noise: &Tensor,
    ) -> Result<Tensor> {
        let _guard = tch::no_grad_guard();
        let want = [
            obs.len() as i64,
            self.config.horizon,
            self.config.action_dim,
        ];
        if noise.size() != want {
            return Err(PolicyError::input(format!(
                "initial noise has shape {:?}; {} observation(s) need {want:?}",
                noise.size(),
                obs.len()
            )));
        }
        let ctx = self.head.context(h_vlm, mask)?;
        self.sample(&ctx, obs, noise)
    }

    fn sample(&self, ctx: &DitContext, obs: &[Observation], noise: &Tensor) -> Result<Tensor> {
        let state = self.states(obs)?;
        sample_actions_from(
            &self.head,
            ctx,
            state.as_ref(),
            noise,
            self.config.euler_steps,
        )
    }

    /// Starts the linguistic stream's P_lin out writing the aux LM's `start` token (see
    /// [`LinguisticCotHead::start_at`]); nothing to do without the stream.
    pub fn start_linguistic_prefix_at(&self, aux: &AuxDecoder, start: i64) -> Result<()> {
        match &self.linguistic_cot {
            Some(head) => head.start_at(aux, start),
            None => Ok(()),
        }
    }

    /// Greedy decoding of the latent linguistic CoT of one observation through the aux LM.
    pub fn decode_linguistic_cot(
        &self,
        obs: &Observation,
        aux: &AuxDecoder,
        max_tokens: usize,
        eos: Option<i64>,
    ) -> Result<Vec<i64>> {
        self.decode_linguistic_cot_after(obs, aux, &[], max_tokens, eos)
    }

    /// As [`Self::decode_linguistic_cot`], continuing after the leading CoT tokens `lead`
    /// (returned first).
    pub fn decode_linguistic_cot_after(
        &self,
        obs: &Observation,
        aux: &AuxDecoder,
        lead: &[i64],
        max_tokens: usize,
        eos: Option<i64>,
    ) -> Result<Vec<i64>> {
        let _guard = tch::no_grad_guard();
        let (head, h_lin) = self.linguistic_of(obs)?;
        head.decode_after(&h_lin, aux, lead, max_tokens, eos)
    }

    /// The linguistic CoT head and H_lin of one observation (one VLM forward).
    fn linguistic_of(&self, obs: &Observation) -> Result<(&LinguisticCotHead, Tensor)> {
        let head = self.linguistic_cot.as_ref().ok_or_else(|| {
            PolicyError::input("this policy has no linguistic CoT (cot = none or visual)")
        })?;
        let enc = self.encode(std::slice::from_ref(obs))?;
        let h_lin = enc
            .h_lin
            .ok_or_else(|| PolicyError::input("no linguistic queries in the sequence"))?;
        Ok((head, h_lin))
    }

    /// Teacher-forced next-token predictions of one observation's linguistic CoT for the CoT
    /// ids `cot` (aux-LM vocabulary): the argmax per position and the mean CE.
    pub fn teacher_forced_cot(
        &self,
        obs: &Observation,
        aux: &AuxDecoder,
        cot: &[i64],
    ) -> Result<(Vec<i64>, f64)> {
        let _guard = tch::no_grad_guard();
        let (head, h_lin) = self.linguistic_of(obs)?;
        let ids = Tensor::f_from_slice(cot)?
            .f_view([1, cot.len() as i64])?
            .f_to_device(self.device)?;
        head.teacher_forced(&h_lin, aux, &ids)
    }

    /// The AR-CoT variant of Table 3 for one observation: the VLM first generates `cot_tokens`
    /// tokens of reasoning with a KV cache (no query tokens), then the action head conditions on
    /// the whole sequence, sampling from the initial noise of `rng`. Returns the chunk
    /// `[1, H, A]` and the generated ids.
    pub fn predict_ar_cot(
        &self,
        obs: &Observation,
        cot_tokens: usize,
        rng: &mut Rng,
    ) -> Result<(Tensor, Vec<i64>)> {
        let noise = self.noise(rng, 1)?;
        let (hidden, ids) = self.generate_cot(obs, cot_tokens)?;
        Ok((
            self.act(&hidden, None, std::slice::from_ref(obs), &noise)?,
            ids,
        ))
    }

    /// The VLM stage of the AR-CoT variant: greedy generation of `cot_tokens` tokens with a KV
    /// cache over the plain prompt (no query tokens). Returns the final-layer hidden states of
    /// prompt and generated tokens `[1, S + cot_tokens, d]` and the generated ids.
    pub fn generate_cot(&self, obs: &Observation, cot_tokens: usize) -> Result<(Tensor, Vec<i64>)> {
        let _guard = tch::no_grad_guard();
        self.check_cameras(std::slice::from_ref(obs))?;
        let plain = self.layout_of(obs, 0, 0);
        let sequence = collate(vec![plain], self.tokens.placeholder, self.device)?;
        let (vision_pixels, grids) = self.pixels(std::slice::from_ref(obs))?;
        let inputs = VlInputs {
            input_ids: sequence.input_ids,
            attention_mask: None,
            pixel_values: vision_pixels,
            image_grid_thw: grids,
        };
        let generation = self.vlm.generate_with_hidden(&inputs, cot_tokens, None)?;
        let hidden = generation
            .hidden
            .ok_or_else(|| PolicyError::input("generation returned no hidden states"))?;
        Ok((hidden, generation.ids))
    }

    /// Trainable variables by optimizer group, for parameter-group learning rates.
    pub fn group_of(name: &str) -> usize {
        if name.starts_with("vlm.") {
            GROUP_VLM
        } else if name.starts_with("cot.") {
            GROUP_COT
        } else {
            GROUP_HEAD
        }
    }
}
