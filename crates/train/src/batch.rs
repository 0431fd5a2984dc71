//! From dataset samples to policy inputs: camera images through the VLM's image processor,
//! instruction through its tokenizer, state and action chunk normalised, CoT text tokenised for
//! the aux LM (with its end token), and teacher features from the simulator's depth camera (or
//! from the teacher-feature cache; see [`crate::teacher`]).

use crate::teacher::TeacherInput;
use crate::{Result, TrainError};
use data::normalize::Normalizer;
use data::sample::Sample;
use data::transforms::ImageTransform;
use models::processor::ImageProcessor;
use models::prompt::Tokenizer;
use policy::{ImageInput, Observation, Targets};
use tch::{Device, Tensor};

pub struct BatchBuilder {
    pub processor: ImageProcessor,
    pub tokenizer: Tokenizer,
    /// Tokenizer of the aux LM (the VLM's when they share a vocabulary).
    pub aux_tokenizer: Tokenizer,
    /// Appended to every CoT so decoding learns to stop.
    pub cot_end: Option<i64>,
    pub max_cot_tokens: usize,
    /// The first `vlm_cameras` sample images feed the VLM, after `transform`.
    pub vlm_cameras: usize,
    pub transform: ImageTransform,
    pub state: Option<Normalizer>,
    pub action: Normalizer,
    pub teacher: TeacherInput,
    pub horizon: usize,
    pub device: Device,
}

impl BatchBuilder {
    pub fn build(&self, samples: &[Sample]) -> Result<(Vec<Observation>, Targets)> {
        let b = samples.len() as i64;
        if b == 0 {
            return Err(TrainError::Input("empty batch".into()));
        }
        let mut obs = Vec::with_capacity(samples.len());
        let mut actions = Vec::new();
        let mut mask = Vec::new();
        let mut cots: Vec<Vec<i64>> = Vec::new();
        let mut features = Vec::new();
        for s in samples {
            if s.images.len() < self.vlm_cameras {
                return Err(TrainError::Input(format!(
                    "sample {} has {} images, the policy reads {}",
                    s.index,
                    s.images.len(),
                    self.vlm_cameras
                )));
            }
            let images = s.images[..self.vlm_cameras]
                .iter()
                .map(|img| {
                    let img = self
                        .transform
                        .apply(img)
                        .map_err(|e| TrainError::Input(e.to_string()))?;
                    let p = self.processor.preprocess(&img)?;
                    Ok(ImageInput {
                        pixel_values: p.pixel_values,
                        grid: p.grid_thw,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            let state = match (&self.state, &s.state) {
                (Some(norm), Some(x)) => {
                    let y = norm
                        .normalize(x)
                        .map_err(|e| TrainError::Input(format!("sample {} state: {e}", s.index)))?;
                    Some(Tensor::f_from_slice(&y)?)
                }
                _ => None,
            };
            obs.push(Observation {
                images,
                instruction_ids: self.tokenizer.encode(&s.instruction)?,
                state,
            });
            let dim = s.actions.len() / self.horizon.max(1);
            for step in s.actions.chunks(dim.max(1)) {
                let y = self
                    .action
                    .normalize(step)
                    .map_err(|e| TrainError::Input(format!("sample {} action: {e}", s.index)))?;
                actions.extend(y);
            }
            mask.extend(s.action_mask.iter().map(|&m| i64::from(m)));
            let mut ids = match &s.cot {
                Some(text) => self.aux_tokenizer.encode(text)?,
                None => vec![],
            };
            if !ids.is_empty() {
                ids.truncate(self.max_cot_tokens.saturating_sub(1));
                ids.extend(self.cot_end);
            }
            cots.push(ids);
            if let Some(f) = self.teacher.features_of(s)? {
                features.push(f);
            }
        }
        let a = (actions.len() as i64) / (b * self.horizon as i64);
        let t = cots.iter().map(Vec::len).max().unwrap_or(0) as i64;
        let mut cot_ids = vec![0i64; (b * t) as usize];
        let mut cot_mask = vec![0i64; (b * t) as usize];
        for (r, ids) in cots.iter().enumerate() {
            let base = r * t as usize;
            cot_ids[base..base + ids.len()].copy_from_slice(ids);
            cot_mask[base..base + ids.len()]
                .iter_mut()
                .for_each(|m| *m = 1);
        }
        let to = |t: Tensor| t.f_to_device(self.device);
        let targets = Targets {
            actions: to(Tensor::f_from_slice(&actions)?.f_view([b, self.horizon as i64, a])?)?,
            action_mask: to(Tensor::f_from_slice(&mask)?.f_view([b, self.horizon as i64])?)?,
            cot_ids: to(Tensor::f_from_slice(&cot_ids)?.f_view([b, t])?)?,
            cot_mask: to(Tensor::f_from_slice(&cot_mask)?.f_view([b, t])?)?,
            teacher_features: if features.is_empty() {
                None
            } else {
                Some(to(Tensor::f_stack(&features, 0)?)?)
            },
        };
        Ok((obs, targets))
    }
}
