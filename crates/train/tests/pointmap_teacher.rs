//! The targets' per-channel standardisation (stats, their file) and the pointmap teacher's
//! intrinsics as a dataset's feature info holds them.

use data::meta::Feature;
use std::path::Path;
use tch::{Kind, Tensor};
use train::config::TeacherSection;
use train::teacher_stats::{Standardizer, StatsAccumulator, TeacherStats};

/// Frames of `[P, d]` features with a different offset and scale per channel, and one constant
/// channel.
fn frames(n: usize, patches: i64, dim: i64) -> Vec<Tensor> {
    let scale = Tensor::arange(dim, (Kind::Float, tch::Device::Cpu)) * 3.0 + 0.5;
    let offset = Tensor::arange(dim, (Kind::Float, tch::Device::Cpu)) * -2.0 + 10.0;
    (0..n)
        .map(|i| {
            let k =
                Tensor::arange(patches * dim, (Kind::Float, tch::Device::Cpu)).view([patches, dim]);
            // deterministic spread: sin of the index and the frame
            let x = ((k * 0.37 + i as f64 * 1.3).sin() * &scale + &offset).contiguous();
            let _ = x.narrow(1, dim - 1, 1).fill_(4.25);
            x
        })
        .collect()
}

fn stats_of(frames: &[Tensor]) -> TeacherStats {
    let dim = frames[0].size()[1];
    let mut acc = StatsAccumulator::new(dim).unwrap();
    for f in frames {
        acc.add(f).unwrap();
    }
    acc.finish(serde_json::json!({"kind": "test"})).unwrap()
}

#[test]
fn standardised_targets_have_zero_mean_and_unit_std_per_channel() {
    let (patches, dim) = (5, 7);
    let frames = frames(12, patches, dim);
    let stats = stats_of(&frames);
    assert_eq!(
        (stats.frames, stats.patches, stats.dim()),
        (12, patches, dim)
    );
    let s = Standardizer::new(stats).unwrap();
    let all = Tensor::cat(
        &frames
            .iter()
            .map(|f| s.apply(f).unwrap())
            .collect::<Vec<_>>(),
        0,
    )
    .to_kind(Kind::Double); // [frames·P, d]
    let mean = all.mean_dim([0].as_slice(), false, Kind::Double);
    let std = all.std_correction([0].as_slice(), 0, false); // population std, as computed
    for c in 0..dim {
        let (m, sd) = (mean.double_value(&[c]), std.double_value(&[c]));
        assert!(m.abs() < 1e-5, "channel {c}: mean {m}");
        if c == dim - 1 {
            // constant over the dataset: only centred
            assert!(sd.abs() < 1e-6, "channel {c}: std {sd}");
            assert_eq!(s.stats().std[c as usize], 1.0);
        } else {
            assert!((sd - 1.0).abs() < 1e-5, "channel {c}: std {sd}");
        }
    }
}

#[test]
fn stats_round_trip_through_their_file() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("teacher-stats-roundtrip");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(runtime::layout::TEACHER_STATS);
    let stats = stats_of(&frames(4, 3, 6));
    stats.save(&path).unwrap();
    let back = TeacherStats::load(&path).unwrap();
    assert_eq!(back, stats, "the same numbers bit for bit");
    let f = frames(1, 3, 6).remove(0);
    let a = Standardizer::new(stats).unwrap().apply(&f).unwrap();
    let b = Standardizer::new(back).unwrap().apply(&f).unwrap();
    assert!(a.equal(&b));
    // damaged files are errors naming the file
    std::fs::write(&path, "{\"mean\": [1.0]}").unwrap();
    let e = TeacherStats::load(&path).unwrap_err().to_string();
    assert!(e.contains("teacher_stats.json"), "{e}");
    let mut bad = stats_of(&frames(2, 3, 6));
    bad.std[0] = 0.0;
    std::fs::write(&path, bad.to_bytes().unwrap()).unwrap();
    let e = TeacherStats::load(&path).unwrap_err().to_string();
    assert!(e.contains("positive"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn depth_feature(info: Option<serde_json::Value>) -> Feature {
    Feature {
        dtype: "image".into(),
        shape: vec![64, 64, 3],
        names: None,
        info,
    }
}

#[test]
fn intrinsics_are_read_from_the_feature_info_or_named_as_missing() {
    let root = Path::new("/data/demos");
    let camera = "observation.images.depth";
    let info = serde_json::json!({
        "depth.encoding": "uint16 millimetres, R = high byte, G = low byte",
        "depth.intrinsics": {"focal_px": 65.6, "cx": 32.0, "cy": 32.0, "fov_y_deg": 52.0},
    });
    let k = train::pointmap::intrinsics(root, camera, &depth_feature(Some(info))).unwrap();
    assert_eq!(
        (k.width, k.height, k.focal_px, k.cx, k.cy),
        (64, 64, 65.6, 32.0, 32.0)
    );
    let t = train::pointmap::teacher(root, camera, &depth_feature(None), 8);
    let e = t.err().unwrap().to_string();
    assert!(e.contains("depth.intrinsics"), "{e}");
    assert!(
        e.contains(camera) && e.contains("/data/demos/meta/info.json"),
        "{e}"
    );
    let partial = serde_json::json!({"depth.intrinsics": {"focal_px": 65.6, "cx": 32.0}});
    let e = train::pointmap::intrinsics(root, camera, &depth_feature(Some(partial)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("depth.intrinsics.cy"), "{e}");
}

#[test]
fn the_pointmap_section_parses_standardises_by_default_and_refuses_unknown_keys() {
    let parse = |s: &str| toml::from_str::<TeacherSection>(s);
    let t = parse("kind = \"pointmap\"\ncamera = \"observation.images.depth\"\npatch = 8").unwrap();
    assert!(t.standardize());
    let off = parse("kind = \"pointmap\"\ncamera = \"d\"\npatch = 8\nstandardize = false").unwrap();
    assert!(!off.standardize());
    let depth = parse("kind = \"depth\"\ncamera = \"d\"\npatch = 8").unwrap();
    assert!(
        !depth.standardize(),
        "the depth teacher keeps raw metres by default"
    );
    let normals = parse("kind = \"pointmap\"\ncamera = \"d\"\npatch = 8\nnormals = true");
    assert!(matches!(
        normals,
        Ok(TeacherSection::Pointmap {
            normals: Some(true),
            ..
        })
    ));
    let e = parse("kind = \"pointmap\"\ncamera = \"d\"\npatch = 8\ncolors = true")
        .unwrap_err()
        .to_string();
    assert!(e.contains("colors"), "{e}");
    let e = parse("kind = \"depth\"\ncamera = \"d\"\npatch = 8\nnormals = true")
        .unwrap_err()
        .to_string();
    assert!(e.contains("normals"), "normals are the pointmap's: {e}");
    assert!(
        parse("kind = \"pointmap\"\ncamera = \"d\"").is_err(),
        "patch is required"
    );
}
