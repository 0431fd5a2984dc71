//! From dataset samples to policy inputs: camera images through the VLM's image processor,
//! instruction through its tokenizer, state and action chunk normalised, CoT text tokenised for
//! the aux LM (with its end token), and teacher features from the simulator's depth camera (or
//! from the teacher-feature cache).

use crate::teacher_cache::TeacherCache;
use crate::{Result, TrainError};
use data::normalize::Normalizer;
use data::sample::Sample;
use data::transforms::ImageTransform;
use models::processor::ImageProcessor;
use models::prompt::Tokenizer;
use policy::da3_teacher::Da3Teacher;
use policy::visual_cot::{DepthPatchTeacher, Teacher};
use policy::{ImageInput, Observation, Targets};
use tch::{Device, Kind, Tensor};

/// Where the visual-CoT targets come from.
pub enum TeacherInput {
    None,
    /// The sample camera at this index is a depth map packed as 16-bit millimetres in R (high)
    /// and G (low), tiled by the teacher.
    PackedDepth {
        camera: usize,
        teacher: DepthPatchTeacher,
    },
    /// Depth Anything 3 features of the sample camera at this index.
    Da3 {
        camera: usize,
        teacher: Box<Da3Teacher>,
    },
    /// Features computed earlier, read from a cache by the sample's `teacher_key`.
    Cached(TeacherCache),
}

impl TeacherInput {
    /// The sample camera the teacher reads, if it reads one.
    pub fn camera(&self) -> Option<usize> {
        match self {
            TeacherInput::PackedDepth { camera, .. } | TeacherInput::Da3 { camera, .. } => {
                Some(*camera)
            }
            TeacherInput::None | TeacherInput::Cached(_) => None,
        }
    }

    /// Points the teacher at another sample camera (a reader with fewer cameras).
    pub fn set_camera(&mut self, index: usize) {
        if let TeacherInput::PackedDepth { camera, .. } | TeacherInput::Da3 { camera, .. } = self {
            *camera = index;
        }
    }

    /// (P, d_t) of the features.
    pub fn dims(&self) -> Option<(i64, i64)> {
        match self {
            TeacherInput::None => None,
            TeacherInput::PackedDepth { teacher, .. } => Some(teacher.dims()),
            TeacherInput::Da3 { teacher, .. } => Some(teacher.dims()),
            TeacherInput::Cached(cache) => Some(cache.dims()),
        }
    }

    /// The teacher's `[P, d_t]` features of one sample (`None` without a teacher).
    pub fn features_of(&self, s: &Sample) -> Result<Option<Tensor>> {
        match self {
            TeacherInput::None => Ok(None),
            TeacherInput::PackedDepth { camera, teacher } => {
                let img = s.images.get(*camera).ok_or_else(|| {
                    TrainError::Input(format!("sample {} has no depth camera {camera}", s.index))
                })?;
                Ok(Some(teacher.features(&unpack_depth(img)?)?))
            }
            TeacherInput::Da3 { camera, teacher } => {
                let img = s.images.get(*camera).ok_or_else(|| {
                    TrainError::Input(format!("sample {} has no DA3 camera {camera}", s.index))
                })?;
                Ok(Some(teacher.features_rgb(img)?))
            }
            TeacherInput::Cached(cache) => Ok(Some(cache.features(&s.teacher_key)?)),
        }
    }
}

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

/// `[1, H, W]` metres from a depth image packed as 16-bit millimetres over R (high) and G (low).
pub fn unpack_depth(img: &image::RgbImage) -> Result<Tensor> {
    let mm: Vec<f32> = img
        .pixels()
        .map(|p| f32::from(u16::from(p[0]) << 8 | u16::from(p[1])) / 1000.0)
        .collect();
    Ok(Tensor::f_from_slice(&mm)?
        .f_view([1, img.height() as i64, img.width() as i64])?
        .f_to_kind(Kind::Float)?)
}
