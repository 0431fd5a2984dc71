//! A synthetic two-camera dataset for benchmarks and demos of the data path: smooth moving
//! patterns (codec-friendly), 8-D state, 7-D action, a text CoT column.

use crate::meta::Feature;
use crate::video::EncodeOptions;
use crate::writer::{DatasetWriter, FrameData, WriterOptions};
use crate::Result;
use image::RgbImage;
use std::collections::BTreeMap;
use std::path::Path;

pub const CAMERAS: [&str; 2] = ["observation.images.image", "observation.images.wrist_image"];

/// Writes `episodes` × `frames` frames of `size`×`size` images as a v3.0 dataset at `root`
/// (videos when `video` is set, else PNGs in parquet).
pub fn write(
    root: &Path,
    episodes: usize,
    frames: usize,
    size: u32,
    video: Option<EncodeOptions>,
) -> Result<()> {
    let camera_dtype = if video.is_some() { "video" } else { "image" };
    let feature = |dtype: &str, shape: Vec<i64>| Feature {
        dtype: dtype.into(),
        shape,
        names: None,
        info: None,
    };
    let mut features = BTreeMap::new();
    for cam in CAMERAS {
        features.insert(
            cam.to_owned(),
            feature(camera_dtype, vec![size as i64, size as i64, 3]),
        );
    }
    features.insert("observation.state".into(), feature("float32", vec![8]));
    features.insert("action".into(), feature("float32", vec![7]));
    features.insert("cot".into(), feature("string", vec![1]));
    let opts = WriterOptions {
        fps: 10.0,
        video,
        episodes_per_file: 10,
        ..Default::default()
    };
    let mut writer = DatasetWriter::create(root, features, opts)?;
    for e in 0..episodes {
        let data = (0..frames)
            .map(|t| {
                let mut f = FrameData::default();
                for (c, cam) in CAMERAS.iter().enumerate() {
                    f.images.insert((*cam).into(), pattern(size, e, t, c));
                }
                f.vectors.insert(
                    "observation.state".into(),
                    (0..8).map(|d| (t + d) as f32 * 0.01).collect(),
                );
                f.vectors.insert(
                    "action".into(),
                    (0..7)
                        .map(|d| (e + d) as f32 * 0.1 - t as f32 * 0.01)
                        .collect(),
                );
                f.texts.insert(
                    "cot".into(),
                    format!("<think>episode {e}, step {t}</think>"),
                );
                f
            })
            .collect();
        writer.add_episode(
            if e % 2 == 0 {
                "pick up the block"
            } else {
                "open the drawer"
            },
            data,
        )?;
    }
    writer.finish()?;
    Ok(())
}

fn pattern(size: u32, e: usize, t: usize, camera: usize) -> RgbImage {
    let shift = (t * 3 + e * 17) as u32;
    RgbImage::from_fn(size, size, |x, y| {
        let u = (x + shift) % size;
        image::Rgb([
            (u * 255 / size) as u8,
            (y * 255 / size) as u8,
            (64 + camera as u32 * 96) as u8,
        ])
    })
}
