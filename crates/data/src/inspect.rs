//! A dataset summary and one frame's contents, as `dualcot data inspect` prints them.

use crate::cot::{CotReader, CotSource};
use crate::dataset::LeRobotDataset;
use crate::Result;
use serde_json::{json, Value};
use std::path::Path;

/// `{codebase_version, fps, total_episodes, total_frames, features, tasks}`.
pub fn summary(ds: &LeRobotDataset) -> Value {
    let features: serde_json::Map<String, Value> = ds
        .info
        .features
        .iter()
        .map(|(k, f)| (k.clone(), json!({"dtype": f.dtype, "shape": f.shape})))
        .collect();
    json!({
        "codebase_version": ds.info.codebase_version,
        "fps": ds.info.fps,
        "total_episodes": ds.episodes.len(),
        "total_frames": ds.len(),
        "features": features,
        "tasks": ds.tasks.values().collect::<Vec<_>>(),
    })
}

/// One frame: `{episode_index, frame_index, timestamp, task, state, action, cot, images}`.
/// `cot` is read from the first of `cot_columns` the dataset has (text or token ids with
/// `tokenizer`), else null. With `dump_images`, each camera image is written as
/// `<dir>/<feature key>.png`.
pub fn frame(
    ds: &LeRobotDataset,
    episode: i64,
    frame_index: i64,
    cot_source: CotSource,
    dump_images: Option<&Path>,
) -> Result<Value> {
    let index = ds.find(episode, frame_index)?;
    let f = *ds.frame(index)?;
    let vector = |key: &str| -> Result<Value> {
        Ok(match ds.info.features.get(key) {
            Some(_) => json!(ds.vector(key, index)?),
            None => Value::Null,
        })
    };
    let cot = CotReader::new(cot_source)?.cot(ds, index)?;
    let mut images = serde_json::Map::new();
    for (key, feature) in ds.info.features.iter().filter(|(_, f)| f.is_visual()) {
        let img = ds.images(key, &[index])?.remove(0);
        images.insert(key.clone(), json!([img.height(), img.width(), 3]));
        if let Some(dir) = dump_images {
            std::fs::create_dir_all(dir).map_err(|e| crate::DataError::io(dir, e))?;
            let path = dir.join(format!("{key}.png"));
            img.save(&path).map_err(|e| {
                crate::DataError::format(&path, format!("writing {} image: {e}", feature.dtype))
            })?;
        }
    }
    Ok(json!({
        "episode_index": f.episode_index,
        "frame_index": f.frame_index,
        "timestamp": f.timestamp,
        "task": ds.task(index)?,
        "state": vector("observation.state")?,
        "action": vector("action")?,
        "cot": cot,
        "images": images,
    }))
}
