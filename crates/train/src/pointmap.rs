//! `teacher = { kind = "pointmap", ... }`: the pointmap teacher of a packed depth feature, with
//! the camera intrinsics `dualcot sim record` stores in the feature's `info` in
//! `meta/info.json` as `depth.intrinsics = { focal_px, cx, cy, ... }` (pixels).

use crate::{Result, TrainError};
use data::meta::Feature;
use policy::pointmap_teacher::{Intrinsics, PointmapTeacher};
use std::path::Path;

/// The key of a depth feature's `info` that holds its intrinsics.
pub const INTRINSICS_KEY: &str = "depth.intrinsics";

/// The intrinsics of the depth feature `camera` (shape `[H, W, C]`) of the dataset at `root`; a
/// feature without them is an error naming what is missing.
pub fn intrinsics(root: &Path, camera: &str, feature: &Feature) -> Result<Intrinsics> {
    let (height, width) = match feature.shape.as_slice() {
        [h, w, ..] if *h > 0 && *w > 0 => (*h, *w),
        shape => {
            return Err(TrainError::input(format!(
                "model.teacher.camera `{camera}` has shape {shape:?}, not [H, W, C]"
            )))
        }
    };
    let info_json = root.join("meta/info.json");
    let missing = |what: &str| {
        TrainError::input(format!(
            "the pointmap teacher needs the camera intrinsics of `{camera}`: {} has no {what} in \
             the feature's info (`{INTRINSICS_KEY}` with focal_px, cx and cy in pixels; \
             `dualcot sim record` writes them, record the dataset again)",
            info_json.display()
        ))
    };
    let table = feature
        .info
        .as_ref()
        .and_then(|i| i.get(INTRINSICS_KEY))
        .ok_or_else(|| missing(&format!("`{INTRINSICS_KEY}`")))?;
    let number = |key: &str| {
        table
            .get(key)
            .and_then(serde_json::Value::as_f64)
            .ok_or_else(|| missing(&format!("number `{INTRINSICS_KEY}.{key}`")))
    };
    Ok(Intrinsics {
        width,
        height,
        focal_px: number("focal_px")?,
        cx: number("cx")?,
        cy: number("cy")?,
    })
}

/// The pointmap teacher of the depth feature `camera` in `patch × patch` tiles.
pub fn teacher(
    root: &Path,
    camera: &str,
    feature: &Feature,
    patch: i64,
) -> Result<PointmapTeacher> {
    Ok(PointmapTeacher::new(
        intrinsics(root, camera, feature)?,
        patch,
    )?)
}
