//! The run's teacher: where the visual-CoT targets come from (`model.teacher`: the simulator's
//! packed depth camera, its pointmap, Depth Anything 3 on a camera, or none), swapped for its
//! feature cache when `data.teacher_cache` is on, standardised per channel when
//! `model.teacher.standardize` is (stats over the dataset, or a resumed checkpoint's, written to
//! `<out>/teacher_stats.json`), and the cameras samples must be read with for it.

use crate::config::{Precision, TeacherSection, TrainConfig};
use crate::teacher::{attach, dataset_stats, standardized, CacheSpec, TeacherInput};
use crate::teacher_cache::CacheStatus;
use crate::teacher_stats::TeacherStats;
use crate::{Result, TrainError};
use data::dataset::LeRobotDataset;
use policy::visual_cot::DepthPatchTeacher;
use runtime::layout::TEACHER_STATS;
use std::path::Path;
use tch::Device;

/// The teacher as its cache key names it: the config section, and the dtype a DA3 teacher
/// computes in when it is not f32 (bf16 features are other numbers).
fn cache_key_teacher(cfg: &TrainConfig) -> serde_json::Value {
    let mut key = serde_json::to_value(&cfg.model.teacher).unwrap_or_default();
    // the cache holds the raw features whether or not they are standardised after
    if let Some(obj) = key.as_object_mut() {
        obj.remove("standardize");
    }
    let da3 = matches!(cfg.model.teacher, Some(TeacherSection::Da3 { .. }));
    if let (true, Some(obj)) = (
        da3 && cfg.optim.precision != Precision::F32,
        key.as_object_mut(),
    ) {
        obj.insert("compute_dtype".into(), cfg.optim.precision.name().into());
    }
    key
}

pub struct RunTeacher {
    /// The teacher, or its cache in place of it.
    pub input: TeacherInput,
    /// (P, d_t) of its features; (1, 1) without a teacher.
    pub dims: (i64, i64),
    /// The cameras samples are read with: the VLM's (`data.cameras`), then the one only the
    /// live teacher reads.
    pub cameras: Vec<String>,
    /// The teacher-feature cache, when one is used.
    pub cache: Option<CacheStatus>,
    /// The bytes of `teacher_stats.json` the targets are standardised with, when they are.
    pub stats: Option<Vec<u8>>,
}

impl RunTeacher {
    /// The configured teacher on `ds` (a DA3 model is loaded onto `device`); with
    /// `data.teacher_cache`, its cache under `data.teacher_cache_dir` (or
    /// `<out>/teacher_cache`), opened or built now.
    /// Only `main` (rank 0, or a process alone) may build the cache; the other ranks open it.
    /// A standardised teacher of a run resuming from `resume_from` keeps that checkpoint's
    /// stats.
    pub fn prepare(
        cfg: &TrainConfig,
        ds: &LeRobotDataset,
        device: Device,
        main: bool,
        resume_from: Option<&Path>,
    ) -> Result<Self> {
        let input = |e: data::DataError| TrainError::input(e.to_string());
        let mut cameras = cfg.data.cameras.clone();
        let teacher = match &cfg.model.teacher {
            Some(TeacherSection::Depth { camera, patch, .. }) => {
                let f = ds.info.feature(&ds.root, camera).map_err(input)?;
                let t = DepthPatchTeacher::new(f.shape[0], f.shape[1], *patch)?;
                cameras.push(camera.clone());
                TeacherInput::PackedDepth {
                    camera: cameras.len() - 1,
                    teacher: t,
                }
            }
            Some(TeacherSection::Pointmap {
                camera,
                patch,
                normals,
                ..
            }) => {
                let f = ds.info.feature(&ds.root, camera).map_err(input)?;
                let t = crate::pointmap::teacher(&ds.root, camera, f, *patch)?
                    .with_normals(normals.unwrap_or(false));
                cameras.push(camera.clone());
                TeacherInput::Pointmap {
                    camera: cameras.len() - 1,
                    teacher: t,
                }
            }
            Some(section @ TeacherSection::Da3 { camera, .. }) => {
                let index = match cameras.iter().position(|c| c == camera) {
                    Some(i) => i,
                    None => {
                        cameras.push(camera.clone());
                        cameras.len() - 1
                    }
                };
                let f = ds.info.feature(&ds.root, camera).map_err(input)?;
                TeacherInput::Da3 {
                    camera: index,
                    teacher: Box::new(crate::da3::teacher(
                        section,
                        &f.shape,
                        device,
                        cfg.optim.precision.compute_kind(),
                    )?),
                }
            }
            None => TeacherInput::None,
        };
        let dims = teacher.dims().unwrap_or((1, 1));
        let spec = CacheSpec {
            dir: cfg
                .data
                .teacher_cache_dir
                .clone()
                .unwrap_or_else(|| cfg.output.dir.join("teacher_cache")),
            teacher: cache_key_teacher(cfg),
            action: cfg.data.action.clone(),
            workers: cfg.data.workers,
            may_build: main,
        };
        let (mut teacher, cache) = if cfg.data.teacher_cache {
            attach(ds, &mut cameras, cfg.data.cameras.len(), teacher, &spec)?
        } else {
            (teacher, None)
        };
        let standardize = cfg.model.teacher.as_ref().is_some_and(|t| t.standardize());
        let stats_path = cfg.output.dir.join(TEACHER_STATS);
        let (teacher, stats) = if standardize {
            let (stats, bytes) = match resume_from {
                Some(dir) => checkpoint_stats(dir)?,
                None => {
                    let stats = dataset_stats(ds, &cameras, &mut teacher, &spec)?;
                    let bytes = stats.to_bytes()?;
                    (stats, bytes)
                }
            };
            if main {
                models::checkpoint::write_atomic(&stats_path, &bytes)?;
                println!(
                    "teacher targets standardised per channel over {} frames ({})",
                    stats.frames,
                    if resume_from.is_some() {
                        "the checkpoint's stats"
                    } else {
                        "the dataset's stats"
                    }
                );
            }
            (standardized(teacher, stats)?, Some(bytes))
        } else {
            (teacher, None)
        };
        if let Some(c) = cache.as_ref().filter(|_| main) {
            match &c.built {
                Some(why) => println!(
                    "teacher cache: built {} ({} frames, {:.1} s; {why})",
                    c.path.display(),
                    c.frames,
                    c.seconds
                ),
                None => println!(
                    "teacher cache: reusing {} ({} frames)",
                    c.path.display(),
                    c.frames
                ),
            }
        }
        Ok(Self {
            input: teacher,
            dims,
            cameras,
            cache,
            stats,
        })
    }
}

/// The stats a checkpoint's targets were standardised with, and the file's bytes (kept byte for
/// byte); a checkpoint without them is an error (it was trained on targets of another scale).
fn checkpoint_stats(dir: &Path) -> Result<(TeacherStats, Vec<u8>)> {
    let path = dir.join(TEACHER_STATS);
    if !path.is_file() {
        return Err(TrainError::input(format!(
            "model.teacher standardises its targets but the checkpoint {} has no {TEACHER_STATS}: \
             it was trained on unstandardised ones",
            dir.display()
        )));
    }
    let stats = TeacherStats::load(&path)?;
    let bytes = std::fs::read(&path).map_err(|e| TrainError::io(&path, e))?;
    Ok((stats, bytes))
}
