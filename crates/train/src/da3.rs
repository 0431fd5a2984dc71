//! `teacher = { kind = "da3", ... }`: the DA3 teacher built from its config section for the
//! camera's frame size.

use crate::config::TeacherSection;
use crate::{Result, TrainError};
use models::da3::{Da3Preprocessor, ResizeMethod};
use policy::da3_teacher::{Da3Teacher, Da3TeacherConfig};
use tch::{Device, Kind};

/// The teacher of a `Da3` section for frames of the dataset feature shape `[H, W, C]`.
/// The encoder's weights and compute are in `kind` (features come out f32).
pub fn teacher(
    section: &TeacherSection,
    shape: &[i64],
    device: Device,
    kind: Kind,
) -> Result<Da3Teacher> {
    let TeacherSection::Da3 {
        checkpoint,
        camera,
        layer,
        process_res,
        resize,
        ..
    } = section
    else {
        return Err(TrainError::Input("not a DA3 teacher section".into()));
    };
    let frame = match shape {
        [h, w, ..] if *h > 0 && *w > 0 => (*w as u32, *h as u32),
        _ => {
            return Err(TrainError::Input(format!(
                "model.teacher.camera `{camera}` has shape {shape:?}, not [H, W, C]"
            )))
        }
    };
    let mut cfg = Da3TeacherConfig::new(checkpoint, frame);
    cfg.kind = kind;
    cfg.layers = layer.as_ref().map(|l| l.to_vec()).unwrap_or_default();
    let method: ResizeMethod = match resize {
        Some(m) => m
            .parse()
            .map_err(|e| TrainError::Input(format!("model.teacher.resize: {e}")))?,
        None => ResizeMethod::default(),
    };
    cfg.preprocessor = Da3Preprocessor {
        process_res: process_res.unwrap_or(Da3Preprocessor::default().process_res),
        method,
        ..Default::default()
    };
    Ok(Da3Teacher::load(&cfg, device)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Da3Layers;

    fn parse(text: &str) -> std::result::Result<TeacherSection, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    #[test]
    fn section_parses_one_or_several_layers() {
        let one = parse(
            r#"kind = "da3"
checkpoint = "ckpt"
camera = "observation.images.image"
layer = 11"#,
        )
        .unwrap();
        let many = parse(
            r#"kind = "da3"
checkpoint = "ckpt"
camera = "cam"
layer = [5, 11]
process_res = 252"#,
        )
        .unwrap();
        match (one, many) {
            (
                TeacherSection::Da3 { layer: Some(a), .. },
                TeacherSection::Da3 {
                    layer: Some(b),
                    process_res: Some(252),
                    ..
                },
            ) => {
                assert_eq!(a, Da3Layers::One(11));
                assert_eq!(b.to_vec(), vec![5, 11]);
            }
            other => panic!("{other:?}"),
        }
        let e = parse(
            r#"kind = "da3"
checkpoint = "c"
camera = "c"
layers = 3"#,
        )
        .unwrap_err();
        assert!(e.contains("layers"), "{e}");
    }

    #[test]
    fn bad_resize_and_camera_shape_are_named() {
        let section = parse(
            r#"kind = "da3"
checkpoint = "c"
camera = "cam"
resize = "stretch""#,
        )
        .unwrap();
        let e = teacher(&section, &[64, 64, 3], Device::Cpu, Kind::Float)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("model.teacher.resize") && e.contains("stretch"),
            "{e}"
        );
        let e = teacher(&section, &[64], Device::Cpu, Kind::Float)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("cam") && e.contains("[64]"), "{e}");
    }
}
