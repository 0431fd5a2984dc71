//! Where a run's visual-CoT targets come from ([`TeacherInput`]): none, the simulator's packed
//! depth camera, its pointmap, Depth Anything 3 on a camera, or the teacher-feature cache that
//! replaces a live teacher ([`attach`]); and standardised over the dataset ([`dataset_stats`]).

use crate::teacher_cache::{cache_path, dataset_fingerprint, CacheKey, CacheStatus, TeacherCache};
use crate::teacher_stats::{Standardizer, StatsAccumulator, TeacherStats};
use crate::{Result, TrainError};
use data::cot::CotSource;
use data::dataset::LeRobotDataset;
use data::loader::{for_each_batch, LoaderConfig};
use data::sample::{Sample, SampleReader, SampleSchema};
use policy::da3_teacher::Da3Teacher;
use policy::pointmap_teacher::PointmapTeacher;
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
    /// The camera-frame points and rays of the packed depth map at this sample camera.
    Pointmap {
        camera: usize,
        teacher: PointmapTeacher,
    },
    /// Depth Anything 3 features of the sample camera at this index.
    Da3 {
        camera: usize,
        teacher: Box<Da3Teacher>,
    },
    /// Features computed earlier, read from a cache by the sample's `teacher_key`.
    Cached(TeacherCache),
    /// Another input's features standardised per channel.
    Standardized(Box<TeacherInput>, Standardizer),
}

impl TeacherInput {
    /// The sample camera the teacher reads, if it reads one.
    pub fn camera(&self) -> Option<usize> {
        match self {
            TeacherInput::PackedDepth { camera, .. }
            | TeacherInput::Pointmap { camera, .. }
            | TeacherInput::Da3 { camera, .. } => Some(*camera),
            TeacherInput::Standardized(inner, _) => inner.camera(),
            TeacherInput::None | TeacherInput::Cached(_) => None,
        }
    }

    /// Points the teacher at another sample camera (a reader with fewer cameras).
    pub fn set_camera(&mut self, index: usize) {
        match self {
            TeacherInput::PackedDepth { camera, .. }
            | TeacherInput::Pointmap { camera, .. }
            | TeacherInput::Da3 { camera, .. } => *camera = index,
            TeacherInput::Standardized(inner, _) => inner.set_camera(index),
            TeacherInput::None | TeacherInput::Cached(_) => {}
        }
    }

    /// The teacher code's [output version](DepthPatchTeacher::OUTPUT_VERSION), for the cache's
    /// key; `None` without a live teacher.
    pub fn output_version(&self) -> Option<u64> {
        match self {
            TeacherInput::PackedDepth { .. } => Some(DepthPatchTeacher::OUTPUT_VERSION),
            TeacherInput::Pointmap { .. } => Some(PointmapTeacher::OUTPUT_VERSION),
            TeacherInput::Da3 { .. } => Some(Da3Teacher::OUTPUT_VERSION),
            // the cache holds raw features: standardised ones are not cached
            TeacherInput::None | TeacherInput::Cached(_) | TeacherInput::Standardized(..) => None,
        }
    }

    /// (P, d_t) of the features.
    pub fn dims(&self) -> Option<(i64, i64)> {
        match self {
            TeacherInput::None => None,
            TeacherInput::PackedDepth { teacher, .. } => Some(teacher.dims()),
            TeacherInput::Pointmap { teacher, .. } => Some(teacher.dims()),
            TeacherInput::Da3 { teacher, .. } => Some(teacher.dims()),
            TeacherInput::Cached(cache) => Some(cache.dims()),
            TeacherInput::Standardized(inner, _) => inner.dims(),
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
            TeacherInput::Pointmap { camera, teacher } => {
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
            TeacherInput::Standardized(inner, standardizer) => inner
                .features_of(s)?
                .map(|f| standardizer.apply(&f))
                .transpose(),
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
    let (Some(camera), Some((patches, dim)), Some(teacher_code)) =
        (teacher.camera(), teacher.dims(), teacher.output_version())
    else {
        return Ok((teacher, None));
    };
    let name = cameras
        .get(camera)
        .cloned()
        .ok_or_else(|| TrainError::Input(format!("teacher camera index {camera} out of range")))?;
    let key = CacheKey {
        teacher: spec.teacher.clone(),
        teacher_code,
        patches,
        dim,
        dataset: dataset_fingerprint(ds)?,
    };
    // the cache is built from a reader of the teacher's camera alone
    let reader = camera_reader(ds, name, spec)?;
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

/// A reader of the camera `camera` of `ds` alone (and the action every reader needs).
fn camera_reader<'a>(
    ds: &'a LeRobotDataset,
    camera: String,
    spec: &CacheSpec,
) -> Result<SampleReader<'a>> {
    let schema = SampleSchema {
        cameras: vec![camera],
        state: None,
        action: spec.action.clone(),
        horizon: 1,
        cot: CotSource::None,
    };
    SampleReader::new(ds, schema).map_err(|e| TrainError::Input(e.to_string()))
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

/// The per-channel stats of `teacher`'s features over every frame of `ds`, in dataset order:
/// read from the cache when `teacher` is one, else computed by the live teacher from a reader of
/// its camera (`cameras[teacher.camera()]`) alone. Both give the same numbers (the cache holds
/// the live features bit for bit and the sums run in the same order). The stats name the
/// teacher as `spec.teacher` does.
pub fn dataset_stats(
    ds: &LeRobotDataset,
    cameras: &[String],
    teacher: &mut TeacherInput,
    spec: &CacheSpec,
) -> Result<TeacherStats> {
    let (_, dim) = teacher
        .dims()
        .ok_or_else(|| TrainError::input("no teacher to standardise"))?;
    let mut acc = StatsAccumulator::new(dim)?;
    if let TeacherInput::Cached(cache) = teacher {
        for row in 0..cache.len() {
            acc.add(&cache.row(row)?)?;
        }
        return acc.finish(spec.teacher.clone());
    }
    let camera = teacher
        .camera()
        .ok_or_else(|| TrainError::input("the teacher reads no camera to standardise over"))?;
    let name = cameras
        .get(camera)
        .cloned()
        .ok_or_else(|| TrainError::Input(format!("teacher camera index {camera} out of range")))?;
    let reader = camera_reader(ds, name, spec)?;
    // the same order as the cache's build: one pass over the dataset, unshuffled
    let loader = LoaderConfig {
        batch_size: 32,
        shuffle: false,
        workers: spec.workers,
        drop_last: false,
        ..Default::default()
    };
    teacher.set_camera(0);
    let mut failure = None;
    let passed = for_each_batch(&reader, &loader, 0, |_, samples| {
        for s in &samples {
            let added = teacher.features_of(s).and_then(|f| match f {
                Some(f) => acc.add(&f),
                None => Err(TrainError::input("the teacher gave no features")),
            });
            if let Err(e) = added {
                failure = Some(e);
                return Err(data::DataError::input("teacher features failed"));
            }
        }
        Ok(())
    });
    teacher.set_camera(camera);
    passed.map_err(|e| {
        failure
            .take()
            .unwrap_or_else(|| TrainError::input(e.to_string()))
    })?;
    acc.finish(spec.teacher.clone())
}

/// `teacher` standardised with `stats`; stats of another feature width are an error.
pub fn standardized(teacher: TeacherInput, stats: TeacherStats) -> Result<TeacherInput> {
    let dim = teacher.dims().map(|(_, d)| d);
    if dim != Some(stats.dim()) {
        return Err(TrainError::input(format!(
            "the teacher stats have {} channels, the teacher gives {} per patch",
            stats.dim(),
            dim.unwrap_or(0)
        )));
    }
    Ok(TeacherInput::Standardized(
        Box::new(teacher),
        Standardizer::new(stats)?,
    ))
}
