//! Dataset frames for inspecting a checkpoint (`dualcot explain`, `dualcot probe`): the
//! cameras the checkpoint's policy reads, the teacher depth camera, the instruction and the
//! expert's CoT of each frame, chosen evenly over a dataset. Also reads depth images from files.

use crate::{InspectError, Result};
use data::cot::CotSource;
use data::dataset::LeRobotDataset;
use data::sample::{SampleReader, SampleSchema};
use image::RgbImage;
use std::path::Path;
use tch::Tensor;
use train::teacher::unpack_depth;

/// What a checkpoint's run config says about its inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSchema {
    /// The dataset cameras the policy reads, in order.
    pub cameras: Vec<String>,
    /// The depth camera of a simulator-depth teacher (`model.teacher.kind` `depth` or
    /// `pointmap`).
    pub depth_camera: Option<String>,
    pub cot_column: Option<String>,
}

impl FrameSchema {
    /// From `policy_config.json` of a checkpoint (as `dualcot train` or `dualcot init` write it).
    pub fn of_checkpoint(ckpt: &Path) -> Result<Self> {
        let config = run_config(ckpt)?;
        let data = &config["train"]["data"];
        let cameras: Vec<String> = data["cameras"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|c| c.as_str().map(str::to_owned))
                    .collect()
            })
            .unwrap_or_default();
        if cameras.is_empty() {
            return Err(InspectError::Checkpoint {
                path: ckpt.to_owned(),
                message: "policy_config.json names no cameras (train.data.cameras)".into(),
            });
        }
        let teacher = &config["train"]["model"]["teacher"];
        // both simulator-depth teachers read a packed depth camera
        let depth_camera = (teacher["kind"] == "depth" || teacher["kind"] == "pointmap")
            .then(|| teacher["camera"].as_str().map(str::to_owned))
            .flatten();
        Ok(Self {
            cameras,
            depth_camera,
            cot_column: data["cot_column"].as_str().map(str::to_owned),
        })
    }
}

/// The parsed `policy_config.json` of a checkpoint directory.
pub fn run_config(ckpt: &Path) -> Result<serde_json::Value> {
    let path = ckpt.join(runtime::layout::POLICY_CONFIG);
    let text = std::fs::read_to_string(&path).map_err(|e| InspectError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| InspectError::Checkpoint {
        path: path.clone(),
        message: e.to_string(),
    })
}

/// One frame as the inspection tools use it.
#[derive(Debug)]
pub struct Frame {
    pub index: usize,
    pub episode_index: i64,
    pub frame_index: i64,
    /// One image per schema camera.
    pub images: Vec<RgbImage>,
    pub instruction: String,
    /// `[H, W]` teacher depth in metres, when a depth camera was read.
    pub depth: Option<Tensor>,
    /// The expert's CoT text.
    pub cot: Option<String>,
}

/// `n` frame indices spread evenly over `len` frames (all of them when `n >= len`).
pub fn evenly_spaced(len: usize, n: usize) -> Vec<usize> {
    if n >= len {
        return (0..len).collect();
    }
    (0..n).map(|k| k * len / n).collect()
}

/// Reads `indices` of `ds`: the schema's cameras, `depth_camera` (packed 16-bit millimetres, as
/// `dualcot sim record` writes it) and the CoT text column when the dataset has it.
pub fn read_frames(
    ds: &LeRobotDataset,
    schema: &FrameSchema,
    depth_camera: Option<&str>,
    indices: &[usize],
) -> Result<Vec<Frame>> {
    let input = |e: data::DataError| InspectError::Input(format!("{}: {e}", ds.root.display()));
    let mut cameras = schema.cameras.clone();
    cameras.extend(depth_camera.map(str::to_owned));
    let cot = match &schema.cot_column {
        Some(c) if ds.info.features.contains_key(c) => CotSource::Text { column: c.clone() },
        _ => CotSource::None,
    };
    let reader = SampleReader::new(
        ds,
        SampleSchema {
            cameras,
            state: None,
            action: first_action_key(ds)?,
            horizon: 1,
            cot,
        },
    )
    .map_err(input)?;
    let n_rgb = schema.cameras.len();
    let mut frames = Vec::with_capacity(indices.len());
    for chunk in indices.chunks(64) {
        for mut s in reader.samples(chunk).map_err(input)? {
            let depth = match depth_camera {
                Some(_) => Some(unpack_depth(&s.images[n_rgb])?.f_squeeze_dim(0)?),
                None => None,
            };
            s.images.truncate(n_rgb);
            frames.push(Frame {
                index: s.index,
                episode_index: s.episode_index,
                frame_index: s.frame_index,
                images: s.images,
                instruction: s.instruction,
                depth,
                cot: s.cot,
            });
        }
    }
    Ok(frames)
}

/// Samples need an action key; any float vector feature does (the action is not used here).
fn first_action_key(ds: &LeRobotDataset) -> Result<String> {
    if ds.info.features.contains_key("action") {
        return Ok("action".into());
    }
    ds.info
        .features
        .iter()
        .find(|(_, f)| f.dtype == "float32" || f.dtype == "float64")
        .map(|(k, _)| k.clone())
        .ok_or_else(|| {
            InspectError::Input(format!(
                "{}: the dataset has no action or other float feature",
                ds.root.display()
            ))
        })
}

/// A depth image file as `[H, W]` metres: a 16-bit grey PNG in millimetres (what
/// `DepthImage::save_png_mm` writes) or an 8-bit RGB PNG packing millimetres as R = high byte,
/// G = low byte (what `dualcot sim record` stores and `data inspect --dump-images` writes).
pub fn load_depth(path: &Path) -> Result<Tensor> {
    let img = image::open(path)
        .map_err(|e| InspectError::Input(format!("depth image {}: {e}", path.display())))?;
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let metres = match img {
        image::DynamicImage::ImageLuma16(g) => {
            let mm: Vec<f32> = g.pixels().map(|p| f32::from(p[0]) / 1000.0).collect();
            Tensor::f_from_slice(&mm)?.f_view([h, w])?
        }
        image::DynamicImage::ImageRgb8(rgb) => unpack_depth(&rgb)?.f_squeeze_dim(0)?,
        image::DynamicImage::ImageRgba8(_) => unpack_depth(&img.to_rgb8())?.f_squeeze_dim(0)?,
        other => {
            return Err(InspectError::Input(format!(
                "depth image {}: {:?} pixels; expected 16-bit grey millimetres or RGB with \
                 millimetres packed in R (high byte) and G (low byte)",
                path.display(),
                other.color()
            )))
        }
    };
    Ok(metres)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evenly_spaced_covers_the_range_without_repeats() {
        assert_eq!(evenly_spaced(10, 4), vec![0, 2, 5, 7]);
        assert_eq!(evenly_spaced(3, 8), vec![0, 1, 2]);
        assert!(evenly_spaced(0, 4).is_empty());
    }

    #[test]
    fn depth_files_in_both_encodings_give_metres() {
        let dir = std::env::temp_dir().join(format!("depth-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mm: [u16; 2] = [1234, 10000];
        let grey =
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(2, 1, mm.to_vec()).unwrap();
        grey.save(dir.join("grey.png")).unwrap();
        let packed = image::RgbImage::from_fn(2, 1, |x, _| {
            let v = mm[x as usize];
            image::Rgb([(v >> 8) as u8, (v & 0xff) as u8, 0])
        });
        packed.save(dir.join("packed.png")).unwrap();
        for name in ["grey.png", "packed.png"] {
            let d = load_depth(&dir.join(name)).unwrap();
            assert_eq!(d.size(), [1, 2]);
            let v: Vec<f32> = Vec::try_from(d.flatten(0, -1)).unwrap();
            assert!(
                (v[0] - 1.234).abs() < 1e-6 && (v[1] - 10.0).abs() < 1e-6,
                "{name}: {v:?}"
            );
        }
        let e = load_depth(&dir.join("missing.png"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.png"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
