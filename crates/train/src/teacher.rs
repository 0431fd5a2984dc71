//! Where a run's visual-CoT targets come from ([`TeacherInput`]): none, the simulator's packed
//! depth camera, Depth Anything 3 on a camera, or the teacher-feature cache that replaces a live
//! teacher ([`attach`]).

use crate::teacher_cache::{cache_path, dataset_fingerprint, CacheKey, CacheStatus, TeacherCache};
use crate::{Result, TrainError};
use data::cot::CotSource;
use data::dataset::LeRobotDataset;
use data::sample::{Sample, SampleReader, SampleSchema};
use policy::da3_teacher::Da3Teacher;
use policy::visual_cot::{DepthPatchTeacher, Teacher};
use std::path::PathBuf;
use tch::{Kind, Tensor};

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

/// Where and for what a run caches its teacher's features.
pub struct CacheSpec {
    pub dir: PathBuf,
    /// The teacher's kind and configuration (the cache's [`CacheKey::teacher`]).
    pub teacher: serde_json::Value,
    /// The dataset's action key (every sample reader needs one).
    pub action: String,
    /// Decoding threads while building.
    pub workers: usize,
    /// Whether a missing or stale cache may be built here (on rank 0, or alone); otherwise it
    /// is an error: the ranks of a job read the one rank 0 built.
    pub may_build: bool,
}

/// Swaps a live teacher for its cache under `spec.dir`: opens (or builds) the cache of this
/// dataset and teacher, and removes the teacher's camera from `cameras` when only the teacher
/// read it (index ≥ `vlm_cameras`), so training no longer decodes it. A teacher input that reads
/// no camera is returned unchanged.
pub fn attach(
    ds: &LeRobotDataset,
    cameras: &mut Vec<String>,
    vlm_cameras: usize,
    mut teacher: TeacherInput,
    spec: &CacheSpec,
) -> Result<(TeacherInput, Option<CacheStatus>)> {
    let (Some(camera), Some((patches, dim))) = (teacher.camera(), teacher.dims()) else {
        return Ok((teacher, None));
    };
    let name = cameras
        .get(camera)
        .cloned()
        .ok_or_else(|| TrainError::Input(format!("teacher camera index {camera} out of range")))?;
    let key = CacheKey {
        teacher: spec.teacher.clone(),
        patches,
        dim,
        dataset: dataset_fingerprint(ds)?,
    };
    // the cache is built from a reader of the teacher's camera alone
    let schema = SampleSchema {
        cameras: vec![name],
        state: None,
        action: spec.action.clone(),
        horizon: 1,
        cot: CotSource::None,
    };
    let reader = SampleReader::new(ds, schema).map_err(|e| TrainError::Input(e.to_string()))?;
    teacher.set_camera(0);
    let path = cache_path(&spec.dir, &key.teacher);
    let live = |s: &Sample| -> Result<Tensor> {
        teacher
            .features_of(s)?
            .ok_or_else(|| TrainError::Input("the teacher gave no features to cache".into()))
    };
    let (cache, status) = if spec.may_build {
        TeacherCache::open_or_build(&path, &key, &reader, spec.workers, &live)?
    } else {
        TeacherCache::open_built_elsewhere(&path, &key)?
    };
    if camera >= vlm_cameras {
        cameras.remove(camera);
    }
    Ok((TeacherInput::Cached(cache), Some(status)))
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
