//! Training samples: for frame t, the camera images, the instruction, the state, the action
//! chunk [t, t+H) with a mask past the episode end, the CoT text, and the key under which the
//! frame's teacher features are cached.

use crate::cot::{CotReader, CotSource};
use crate::dataset::LeRobotDataset;
use crate::transforms::ImageTransform;
use crate::{DataError, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// Which dataset keys feed the policy. Defaults follow LIBERO in LeRobot
/// (`observation.images.image`, `observation.images.wrist_image`, `observation.state`, `action`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SampleSchema {
    pub cameras: Vec<String>,
    pub state: Option<String>,
    pub action: String,
    /// Action chunk length H.
    pub horizon: usize,
    pub cot: CotSource,
}

impl Default for SampleSchema {
    fn default() -> Self {
        Self {
            cameras: vec![
                "observation.images.image".into(),
                "observation.images.wrist_image".into(),
            ],
            state: Some("observation.state".into()),
            action: "action".into(),
            horizon: 7,
            cot: CotSource::None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Sample {
    pub index: usize,
    pub episode_index: i64,
    pub frame_index: i64,
    /// One image per schema camera, in order.
    pub images: Vec<RgbImage>,
    pub instruction: String,
    pub state: Option<Vec<f32>>,
    /// `[H × A]` row-major; steps past the episode end repeat the last action and are masked.
    pub actions: Vec<f32>,
    pub action_mask: Vec<bool>,
    pub cot: Option<String>,
    /// Key of this frame in a teacher-feature cache.
    pub teacher_key: String,
}

/// Builds samples of one dataset under one schema.
pub struct SampleReader<'a> {
    pub dataset: &'a LeRobotDataset,
    pub schema: SampleSchema,
    cot: CotReader,
    /// Applied to the first `.1` cameras' images as samples are built.
    transform: Option<(ImageTransform, usize)>,
}

impl<'a> SampleReader<'a> {
    pub fn new(dataset: &'a LeRobotDataset, schema: SampleSchema) -> Result<Self> {
        for key in schema
            .cameras
            .iter()
            .chain(schema.state.iter())
            .chain(std::iter::once(&schema.action))
        {
            dataset.info.feature(&dataset.root, key)?;
        }
        if schema.horizon == 0 {
            return Err(DataError::input("sample horizon must be at least 1"));
        }
        let cot = CotReader::new(schema.cot.clone())?;
        Ok(Self {
            dataset,
            schema,
            cot,
            transform: None,
        })
    }

    /// Applies `transform` (resize, pad, 180° rotation) to the first `cameras` images of every
    /// sample where the sample is built, i.e. on the loader's worker threads, so the trainer's
    /// thread receives them ready.
    pub fn with_transform(mut self, transform: ImageTransform, cameras: usize) -> Self {
        self.transform = (!transform.is_identity()).then_some((transform, cameras));
        self
    }

    /// Samples of the given frames; images of each camera are fetched in one batched call.
    pub fn samples(&self, indices: &[usize]) -> Result<Vec<Sample>> {
        let mut per_camera = Vec::with_capacity(self.schema.cameras.len());
        for (c, key) in self.schema.cameras.iter().enumerate() {
            let mut images = self.dataset.images(key, indices)?;
            if let Some((transform, cameras)) = &self.transform {
                if c < *cameras {
                    for img in &mut images {
                        *img = transform.apply(img)?;
                    }
                }
            }
            per_camera.push(images);
        }
        let mut out = Vec::with_capacity(indices.len());
        for (slot, &index) in indices.iter().enumerate() {
            let images = per_camera
                .iter_mut()
                .map(|imgs| std::mem::take(&mut imgs[slot]))
                .collect();
            out.push(self.sample_without_images(index, images)?);
        }
        Ok(out)
    }

    fn sample_without_images(&self, index: usize, images: Vec<RgbImage>) -> Result<Sample> {
        let ds = self.dataset;
        let f = *ds.frame(index)?;
        let episode = ds.episode_range(f.episode_index)?;
        let h = self.schema.horizon;
        let mut actions = Vec::new();
        let mut mask = Vec::with_capacity(h);
        let mut last: Option<&[f32]> = None;
        for k in 0..h {
            let j = index + k;
            if j < episode.end {
                let a = ds.vector(&self.schema.action, j)?;
                actions.extend_from_slice(a);
                last = Some(a);
                mask.push(true);
            } else {
                let a =
                    last.ok_or_else(|| DataError::input(format!("frame {index} has no action")))?;
                actions.extend_from_slice(a);
                mask.push(false);
            }
        }
        let state = match &self.schema.state {
            Some(key) => Some(ds.vector(key, index)?.to_vec()),
            None => None,
        };
        Ok(Sample {
            index,
            episode_index: f.episode_index,
            frame_index: f.frame_index,
            images,
            instruction: ds.task(index)?.to_owned(),
            state,
            actions,
            action_mask: mask,
            cot: self.cot.cot(ds, index)?,
            teacher_key: format!("ep{:06}_f{:06}", f.episode_index, f.frame_index),
        })
    }
}
