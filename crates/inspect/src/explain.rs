//! Inspecting what a checkpoint's two CoT streams carry (paper §4): the linguistic CoT decoded
//! greedily from the P_lin(H_lin) prefix through the frozen aux LM, and the frozen H_vis read by
//! a depth probe ([`crate::probe`]). [`Explainer`] loads a checkpoint of any layout `dualcot
//! train` writes, finds its aux LM, and turns [`Frame`]s into H_vis, decoded CoT text, probe
//! training sets and CoT scores.

use crate::cot_match::{CotSummary, CotTally, FrameCot};
use crate::frames::{run_config, Frame, FrameSchema};
use crate::probe::{pool_depth, DepthProbe, ProbeScores, ProbeSet};
use crate::{InspectError, Result};
use models::prompt::Tokenizer;
use policy::linguistic_cot::AuxDecoder;
use policy::Observation;
use runtime::layout::TOKENIZER;
use runtime::loaded::{ActInput, LoadedPolicy};
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

/// Frames per VLM forward when extracting H_vis.
const BATCH: usize = 32;

/// The frozen aux LM with the tokenizer its CoT targets were made with.
pub struct CotDecoder {
    aux: AuxDecoder,
    pub tokenizer: Tokenizer,
    /// `<|im_end|>`, appended to every training target, where the tokenizer has it.
    pub eos: Option<i64>,
    /// `data.max_cot_tokens` of training: targets were cut to this many tokens (end included).
    pub window: usize,
    /// Greedy decoding stops after this many tokens.
    pub max_new: usize,
    pub dir: PathBuf,
}

impl CotDecoder {
    /// The training target of a CoT text (cut to the window, end token appended), the whole
    /// text's ids with the end token, and whether the cut dropped tokens.
    pub fn targets(&self, text: &str) -> Result<(Vec<i64>, Vec<i64>, bool)> {
        let ids = self.tokenizer.encode(text)?;
        let keep = self.window.saturating_sub(1);
        let truncated = ids.len() > keep;
        let mut window: Vec<i64> = ids.iter().copied().take(keep).collect();
        window.extend(self.eos);
        let mut full = ids;
        full.extend(self.eos);
        Ok((window, full, truncated))
    }
}

/// A decoded linguistic CoT: the ids (with the end token when one was generated) and the text.
#[derive(Debug, Clone)]
pub struct DecodedCot {
    pub ids: Vec<i64>,
    pub text: String,
}

pub struct Explainer {
    pub loaded: LoadedPolicy,
    pub schema: FrameSchema,
    pub checkpoint: PathBuf,
    config: serde_json::Value,
    cot: Option<CotDecoder>,
}

fn input(message: impl Into<String>) -> InspectError {
    InspectError::Input(message.into())
}

impl Explainer {
    /// Loads the policy of a checkpoint directory (or a training output's newest checkpoint).
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let checkpoint = runtime::checkpoint::resolve(dir)?;
        Ok(Self {
            loaded: LoadedPolicy::load(&checkpoint, device)?,
            schema: FrameSchema::of_checkpoint(&checkpoint)?,
            config: run_config(&checkpoint)?,
            checkpoint,
            cot: None,
        })
    }

    pub fn has_linguistic_cot(&self) -> bool {
        self.loaded.policy.config.cot.linguistic()
    }

    pub fn has_visual_cot(&self) -> bool {
        self.loaded.policy.config.query_counts().0 > 0
    }

    /// Where the aux LM of this checkpoint may be: `<ckpt>/aux_lm`, then for an aux LM that
    /// training pretrained (`model.aux_lm = "pretrain:..."`) the run's `aux_lm/` (two levels
    /// above `checkpoints/step-N/`, then `output.dir` as written), else the configured path.
    pub fn aux_lm_candidates(&self) -> Vec<PathBuf> {
        let mut out = vec![self.checkpoint.join("aux_lm")];
        match self.config["train"]["model"]["aux_lm"].as_str() {
            Some(a) if a.starts_with("pretrain:") => {
                if let Some(run) = self.checkpoint.parent().and_then(Path::parent) {
                    out.push(run.join("aux_lm"));
                }
                if let Some(run) = self.config["train"]["output"]["dir"].as_str() {
                    out.push(Path::new(run).join("aux_lm"));
                }
            }
            Some(a) => out.push(PathBuf::from(a)),
            None => {}
        }
        out
    }

    /// Loads the aux LM (`explicit`, else the first of [`Self::aux_lm_candidates`] that holds
    /// one). `max_new` caps decoding (default: the training window).
    pub fn load_aux_lm(&mut self, explicit: Option<&Path>, max_new: Option<usize>) -> Result<()> {
        if !self.has_linguistic_cot() {
            return Err(input(format!(
                "checkpoint {} has no linguistic CoT (cot = {:?}): there is no text to decode",
                self.checkpoint.display(),
                self.loaded.policy.config.cot
            )));
        }
        let is_lm =
            |d: &Path| d.join("config.json").is_file() && d.join("model.safetensors").is_file();
        let dir = match explicit {
            Some(d) if is_lm(d) => d.to_owned(),
            Some(d) => {
                return Err(input(format!(
                "--aux-lm {}: not a Qwen3 checkpoint directory (config.json + model.safetensors)",
                d.display()
            )))
            }
            None => {
                let candidates = self.aux_lm_candidates();
                candidates.iter().find(|d| is_lm(d)).cloned().ok_or_else(|| {
                    let looked: Vec<String> =
                        candidates.iter().map(|d| d.display().to_string()).collect();
                    input(format!(
                        "checkpoint {} decodes its linguistic CoT with an aux LM, but none was found \
                         (looked in {}); pass --aux-lm DIR (the run's aux_lm/ or the Qwen3 checkpoint \
                         it was trained with)",
                        self.checkpoint.display(),
                        looked.join(", ")
                    ))
                })?
            }
        };
        let aux = AuxDecoder::from_pretrained(&dir, self.loaded.policy.device(), Kind::Float)?;
        let expected = self.loaded.policy.config.aux_dim;
        if aux.width() != expected {
            return Err(input(format!(
                "aux LM {} has width {}, but this checkpoint's P_lin maps to {expected}: it was \
                 trained with another aux LM",
                dir.display(),
                aux.width()
            )));
        }
        // training tokenises CoT targets with the aux LM's tokenizer when it has one
        let tok_path = if dir.join(TOKENIZER).is_file() {
            dir.join(TOKENIZER)
        } else {
            self.checkpoint.join(TOKENIZER)
        };
        let tokenizer = Tokenizer::from_file(&tok_path)?;
        let window = self.config["train"]["data"]["max_cot_tokens"]
            .as_u64()
            .unwrap_or(96) as usize;
        self.cot = Some(CotDecoder {
            aux,
            eos: tokenizer.token_id("<|im_end|>").ok(),
            tokenizer,
            window,
            max_new: max_new.unwrap_or(window),
            dir,
        });
        Ok(())
    }

    pub fn cot_decoder(&self) -> Option<&CotDecoder> {
        self.cot.as_ref()
    }

    fn observation(&self, f: &Frame) -> Result<Observation> {
        let want = &self.schema.cameras;
        if f.images.len() != want.len() {
            return Err(input(format!(
                "the checkpoint reads {} camera image(s) ({}), got {}",
                want.len(),
                want.join(", "),
                f.images.len()
            )));
        }
        Ok(self.loaded.observation(&ActInput {
            images: &f.images,
            instruction: &f.instruction,
            state: None,
        })?)
    }

    /// Frozen H_vis `[N, M, d]` (CPU, f32) of the frames, batched; no graph.
    pub fn h_vis(&self, frames: &[Frame]) -> Result<Tensor> {
        if !self.has_visual_cot() {
            return Err(input(format!(
                "checkpoint {} has no visual CoT queries (cot = {:?}): there is no H_vis to probe",
                self.checkpoint.display(),
                self.loaded.policy.config.cot
            )));
        }
        if frames.is_empty() {
            return Err(input("no frames"));
        }
        let _guard = tch::no_grad_guard();
        let mut rows = Vec::new();
        for chunk in frames.chunks(BATCH) {
            let obs = chunk
                .iter()
                .map(|f| self.observation(f))
                .collect::<Result<Vec<_>>>()?;
            let enc = self.loaded.policy.encode(&obs)?;
            let h = enc
                .h_vis
                .ok_or_else(|| input("the policy returned no H_vis"))?;
            rows.push(h.f_to_device(Device::Cpu)?.f_to_kind(Kind::Float)?);
        }
        Ok(Tensor::f_cat(&rows, 0)?)
    }

    /// H_vis and the teacher depth pooled to `grid`, for training or scoring a probe; every
    /// frame must carry a depth map.
    pub fn probe_set(&self, frames: &[Frame], grid: [i64; 2], max_depth: f32) -> Result<ProbeSet> {
        let maps = frames
            .iter()
            .map(|f| {
                f.depth.as_ref().map(Tensor::shallow_clone).ok_or_else(|| {
                    input(format!(
                        "frame {} (episode {}, frame {}) has no teacher depth",
                        f.index, f.episode_index, f.frame_index
                    ))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let (depth, valid) = pool_depth(&Tensor::f_stack(&maps, 0)?, grid, max_depth)?;
        Ok(ProbeSet {
            h_vis: self.h_vis(frames)?,
            depth,
            valid,
        })
    }

    /// The probe's depth `[N, rows, cols]` for frames of the size it was trained on.
    pub fn probe_depth(&self, probe: &DepthProbe, frames: &[Frame]) -> Result<Tensor> {
        for f in frames {
            check_frame_size(probe, f)?;
        }
        probe.predict(&self.h_vis(frames)?)
    }

    /// Greedy decoding of one frame's linguistic CoT (needs [`Self::load_aux_lm`]).
    pub fn decode_cot(&self, f: &Frame) -> Result<DecodedCot> {
        let cot = self
            .cot
            .as_ref()
            .ok_or_else(|| input("no aux LM loaded to decode the linguistic CoT"))?;
        let obs = self.observation(f)?;
        let ids = self
            .loaded
            .policy
            .decode_linguistic_cot(&obs, &cot.aux, cot.max_new, cot.eos)?;
        let text = cot.tokenizer.decode(&ids, true)?;
        Ok(DecodedCot { ids, text })
    }

    /// Scores one decoded CoT against the expert's text (greedy and teacher-forced).
    pub fn score_cot(&self, f: &Frame, expert: &str, decoded: &DecodedCot) -> Result<FrameCot> {
        let cot = self
            .cot
            .as_ref()
            .ok_or_else(|| input("no aux LM loaded to decode the linguistic CoT"))?;
        let (window, full, _) = cot.targets(expert)?;
        let obs = self.observation(f)?;
        let policy = &self.loaded.policy;
        let (argmax, ce) = policy.teacher_forced_cot(&obs, &cot.aux, &window)?;
        let after = policy.decode_linguistic_cot_after(
            &obs,
            &cot.aux,
            &window[..1],
            cot.max_new,
            cot.eos,
        )?;
        Ok(FrameCot::score(
            (&window, &full),
            (expert, &decoded.text),
            (&decoded.ids, &after),
            (&argmax, ce),
        ))
    }

    /// Decodes every frame that has an expert CoT and scores it; `each` sees every frame's
    /// decoded CoT and score.
    pub fn evaluate_cot(
        &self,
        frames: &[Frame],
        mut each: impl FnMut(&Frame, &DecodedCot, &FrameCot),
    ) -> Result<CotSummary> {
        let window = self
            .cot
            .as_ref()
            .ok_or_else(|| input("no aux LM loaded to decode the linguistic CoT"))?
            .window;
        let mut tally = CotTally::default();
        for f in frames {
            let Some(expert) = &f.cot else { continue };
            let decoded = self.decode_cot(f)?;
            let score = self.score_cot(f, expert, &decoded)?;
            tally.add(&score, expert);
            each(f, &decoded, &score);
        }
        let summary = tally.summary(window);
        if summary.frames == 0 {
            return Err(input(
                "none of the frames has an expert CoT to compare with (no `cot` column?)",
            ));
        }
        Ok(summary)
    }
}

/// What `dualcot explain` shows for one frame.
pub struct Explanation {
    pub decoded: Option<DecodedCot>,
    /// The decoded CoT scored against the expert's, when the frame has one.
    pub cot_score: Option<FrameCot>,
    /// `[rows, cols]` probe depth.
    pub probe_depth: Option<Tensor>,
    /// The teacher depth pooled to the probe grid, and its mask.
    pub teacher_grid: Option<(Tensor, Tensor)>,
    /// This frame's probe and baseline errors (when it has teacher depth with valid cells).
    pub depth_scores: Option<ProbeScores>,
}

impl Explainer {
    /// Decodes (when an aux LM is loaded) and probes (when `probe` is given) every frame.
    pub fn explain(
        &self,
        probe: Option<&DepthProbe>,
        frames: &[Frame],
    ) -> Result<Vec<Explanation>> {
        let h_vis = match probe {
            Some(p) => {
                for f in frames {
                    check_frame_size(p, f)?;
                }
                Some(self.h_vis(frames)?)
            }
            None => None,
        };
        let mut out = Vec::with_capacity(frames.len());
        for (k, f) in frames.iter().enumerate() {
            let decoded = match &self.cot {
                Some(_) => Some(self.decode_cot(f)?),
                None => None,
            };
            let cot_score = match (&decoded, &f.cot) {
                (Some(d), Some(expert)) => Some(self.score_cot(f, expert, d)?),
                _ => None,
            };
            let (mut probe_depth, mut teacher_grid, mut depth_scores) = (None, None, None);
            if let (Some(p), Some(h)) = (probe, &h_vis) {
                let row = h.f_narrow(0, k as i64, 1)?;
                probe_depth = Some(p.predict(&row)?.f_squeeze_dim(0)?);
                if let Some(d) = &f.depth {
                    let (grid, valid) =
                        pool_depth(&d.f_unsqueeze(0)?, p.config.grid, p.config.max_depth)?;
                    if valid.f_sum(Kind::Float)?.double_value(&[]) > 0.0 {
                        depth_scores = Some(p.evaluate(&ProbeSet {
                            h_vis: row,
                            depth: grid.shallow_clone(),
                            valid: valid.shallow_clone(),
                        })?);
                    }
                    teacher_grid = Some((grid.f_squeeze_dim(0)?, valid.f_squeeze_dim(0)?));
                }
            }
            out.push(Explanation {
                decoded,
                cot_score,
                probe_depth,
                teacher_grid,
                depth_scores,
            });
        }
        Ok(out)
    }
}

/// A probe reads features of frames of the size it was trained on; other sizes give other
/// image tokens and a depth map on another grid.
pub fn check_frame_size(probe: &DepthProbe, f: &Frame) -> Result<()> {
    let [w, h] = probe.config.frame_size;
    for img in &f.images {
        if img.dimensions() != (w, h) {
            return Err(input(format!(
                "image is {}x{}, but the depth probe was trained on {w}x{h} frames; resize it \
                 to {w}x{h} or train a probe on frames of this size",
                img.width(),
                img.height()
            )));
        }
    }
    let [dw, dh] = probe.config.depth_size;
    if let Some(d) = &f.depth {
        if d.size() != [i64::from(dh), i64::from(dw)] {
            return Err(input(format!(
                "depth map is {}x{}, but the probe was trained against {dw}x{dh} teacher depth",
                d.size()[1],
                d.size()[0]
            )));
        }
    }
    Ok(())
}
