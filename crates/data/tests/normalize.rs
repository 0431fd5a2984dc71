//! Statistics and normalisers: hand-computed values, round trips, files, errors.

use data::normalize::{FeatureStats, NormMode, NormalizationStats, Normalizer, NormalizerSpec};
use serde_json::json;
use tch::{Kind, Tensor};

const TABLE: [[f32; 3]; 5] = [
    [1.0, -2.0, 5.0],
    [2.0, 0.0, 5.0],
    [3.0, 4.0, 5.0],
    [4.0, 2.0, 5.0],
    [10.0, -4.0, 5.0],
];

fn table_stats() -> FeatureStats {
    FeatureStats::compute(TABLE.iter().map(|r| r.as_slice())).unwrap()
}

fn close(a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "[{i}]: {x} vs {y} ({a:?} vs {b:?})");
    }
}

fn close32(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "[{i}]: {x} vs {y} ({a:?} vs {b:?})");
    }
}

fn err_text<T: std::fmt::Debug>(r: data::Result<T>) -> String {
    r.expect_err("expected an error").to_string()
}

fn tmp_path(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("dualcot-normalize-{}-{name}", std::process::id()))
}

#[test]
fn compute_matches_hand_computed_table() {
    let s = table_stats();
    assert_eq!(s.count, 5);
    close(&s.min, &[1.0, -4.0, 5.0], 0.0);
    close(&s.max, &[10.0, 4.0, 5.0], 0.0);
    close(&s.mean, &[4.0, 0.0, 5.0], 1e-12);
    // Population variance: dim 0: (9 + 4 + 1 + 0 + 36) / 5 = 10; dim 1: (4 + 0 + 16 + 4 + 16) / 5.
    close(&s.std, &[10f64.sqrt(), 8f64.sqrt(), 0.0], 1e-12);
    // numpy linear: index (n - 1) q = 0.04 and 3.96 over the sorted column.
    // dim 0 sorted 1 2 3 4 10: q01 = 1 + 0.04 * 1, q99 = 4 + 0.96 * 6.
    // dim 1 sorted -4 -2 0 2 4: q01 = -4 + 0.04 * 2, q99 = 2 + 0.96 * 2.
    close(&s.q01, &[1.04, -3.92, 5.0], 1e-12);
    close(&s.q99, &[9.76, 3.92, 5.0], 1e-12);
}

#[test]
fn quantiles_follow_numpy_linear_on_other_sizes() {
    // One row: every quantile is the value.
    let s = FeatureStats::compute([[7.5f32].as_slice()]).unwrap();
    close(&s.q01, &[7.5], 0.0);
    close(&s.q99, &[7.5], 0.0);
    assert_eq!(s.std, vec![0.0]);
    // 0..=100 shuffled: index 1.0 and 99.0 exactly.
    let rows: Vec<[f32; 1]> = (0..=100).map(|i| [((i * 37) % 101) as f32]).collect();
    let s = FeatureStats::compute(rows.iter().map(|r| r.as_slice())).unwrap();
    close(&s.q01, &[1.0], 1e-12);
    close(&s.q99, &[99.0], 1e-12);
    close(&s.mean, &[50.0], 1e-12);
    // Two values 0 and 1: q01 = 0.01, q99 = 0.99.
    let s = FeatureStats::compute([[1f32].as_slice(), [0f32].as_slice()]).unwrap();
    close(&s.q01, &[0.01], 1e-12);
    close(&s.q99, &[0.99], 1e-12);
}

#[test]
fn round_trip_each_mode() {
    let stats = table_stats();
    for mode in [
        NormMode::MinMax,
        NormMode::Quantile,
        NormMode::MeanStd,
        NormMode::Identity,
    ] {
        let n = Normalizer::new(mode, stats.clone(), &[]).unwrap();
        // Inside [q01, q99] for every dimension, so quantile mode does not clamp.
        for x in [[1.5f32, -3.0, 5.0], [9.0, 3.5, 5.0], [4.0, 0.0, 5.0]] {
            let y = n.normalize(&x).unwrap();
            let back = n.unnormalize(&y).unwrap();
            close32(&back, &x, 1e-5);
            if matches!(mode, NormMode::MinMax | NormMode::Quantile) {
                assert!(
                    y.iter().all(|v| (-1.0..=1.0).contains(v)),
                    "{mode:?}: {y:?}"
                );
            }
        }
    }
}

#[test]
fn formulas_are_the_documented_ones() {
    let stats = table_stats();
    let x = [3.0f32, 1.0, 5.0];
    let mm = Normalizer::new(NormMode::MinMax, stats.clone(), &[]).unwrap();
    close32(
        &mm.normalize(&x).unwrap(),
        &[2.0 * 2.0 / 9.0 - 1.0, 2.0 * 5.0 / 8.0 - 1.0, 0.0],
        1e-6,
    );
    let q = Normalizer::new(NormMode::Quantile, stats.clone(), &[]).unwrap();
    close32(
        &q.normalize(&x).unwrap(),
        &[
            (2.0 * (3.0 - 1.04) / (9.76 - 1.04) - 1.0) as f32,
            (2.0 * (1.0 + 3.92) / 7.84 - 1.0) as f32,
            0.0,
        ],
        1e-6,
    );
    let ms = Normalizer::new(NormMode::MeanStd, stats.clone(), &[]).unwrap();
    close32(
        &ms.normalize(&x).unwrap(),
        &[
            (-1.0 / 10f64.sqrt()) as f32,
            (1.0 / 8f64.sqrt()) as f32,
            0.0,
        ],
        1e-6,
    );
    let id = Normalizer::new(NormMode::Identity, stats, &[]).unwrap();
    assert_eq!(id.normalize(&x).unwrap(), x.to_vec());
}

#[test]
fn quantile_mode_clamps_but_min_max_does_not() {
    let stats = table_stats();
    let q = Normalizer::new(NormMode::Quantile, stats.clone(), &[]).unwrap();
    let y = q.normalize(&[10.0, -4.0, 5.0]).unwrap();
    assert_eq!(y, vec![1.0, -1.0, 0.0]);
    let y = q.normalize(&[100.0, -100.0, 5.0]).unwrap();
    assert_eq!(y, vec![1.0, -1.0, 0.0]);
    // Unnormalising the clamp gives the quantiles back.
    close32(&q.unnormalize(&y).unwrap(), &[9.76, -3.92, 5.0], 1e-5);
    let mm = Normalizer::new(NormMode::MinMax, stats, &[]).unwrap();
    let y = mm.normalize(&[19.0, 4.0, 5.0]).unwrap();
    close32(&y, &[3.0, 1.0, 0.0], 1e-6);
}

#[test]
fn passthrough_dims_are_untouched() {
    let stats = table_stats();
    for mode in [NormMode::MinMax, NormMode::Quantile, NormMode::MeanStd] {
        let n = Normalizer::new(mode, stats.clone(), &[1]).unwrap();
        assert_eq!(n.keep, vec![false, true, false]);
        assert_eq!(n.passthrough_dims(), vec![1]);
        let x = [2.0f32, -123.25, 5.0];
        let y = n.normalize(&x).unwrap();
        assert_eq!(y[1], -123.25, "{mode:?}");
        assert_ne!(y[0], 2.0);
        assert_eq!(n.unnormalize(&y).unwrap()[1], -123.25);
        let t = n
            .normalize_tensor(&Tensor::from_slice(&x).view([1, 3]))
            .unwrap();
        assert_eq!(t.double_value(&[0, 1]), -123.25);
    }
}

#[test]
fn same_scaling_ignores_last_digit_noise_and_the_count_only() {
    let stats = table_stats();
    let n = Normalizer::new(NormMode::MinMax, stats.clone(), &[1]).unwrap();
    let mut noisy = stats.clone();
    noisy.mean[0] *= 1.0 + 1e-15; // what a JSON round trip may do to the last digit
    noisy.count += 7;
    let same = Normalizer::new(NormMode::MinMax, noisy, &[1]).unwrap();
    assert!(n.same_scaling(&same));
    let mut shifted = stats.clone();
    shifted.max[2] += 1e-3;
    let other = [
        Normalizer::new(NormMode::MinMax, shifted, &[1]).unwrap(),
        Normalizer::new(NormMode::MeanStd, stats.clone(), &[1]).unwrap(),
        Normalizer::new(NormMode::MinMax, stats, &[]).unwrap(),
    ];
    for o in &other {
        assert!(!n.same_scaling(o), "{o:?}");
    }
}

#[test]
fn constant_dims_map_to_zero_and_back() {
    let rows = [[5.0f32, 1.0], [5.0, 2.0], [5.0, 3.0]];
    let stats = FeatureStats::compute(rows.iter().map(|r| r.as_slice())).unwrap();
    for mode in [NormMode::MinMax, NormMode::Quantile, NormMode::MeanStd] {
        let n = Normalizer::new(mode, stats.clone(), &[]).unwrap();
        let y = n.normalize(&[5.0, 2.0]).unwrap();
        assert_eq!(y[0], 0.0, "{mode:?}");
        assert!(y[0].is_finite());
        let back = n.unnormalize(&y).unwrap();
        assert_eq!(back[0], 5.0, "{mode:?}");
        close32(&back, &[5.0, 2.0], 1e-6);
    }
}

#[test]
fn tensor_versions_broadcast_and_agree_with_slices() {
    let stats = table_stats();
    let rows: Vec<f32> = vec![
        1.5, -3.0, 5.0, 9.0, 3.5, 5.0, 4.0, 0.0, 5.0, 20.0, -9.0, 5.0, 2.0, 2.0, 5.0, 7.0, 1.0, 5.0,
    ];
    for mode in [
        NormMode::MinMax,
        NormMode::Quantile,
        NormMode::MeanStd,
        NormMode::Identity,
    ] {
        let n = Normalizer::new(mode, stats.clone(), &[2]).unwrap();
        let x = Tensor::from_slice(&rows).view([2, 3, 3]);
        let y = n.normalize_tensor(&x).unwrap();
        assert_eq!(y.size(), vec![2, 3, 3]);
        assert_eq!(y.kind(), Kind::Float);
        let flat: Vec<f32> = Vec::try_from(y.view([-1])).unwrap();
        let expected: Vec<f32> = rows
            .chunks(3)
            .flat_map(|r| n.normalize(r).unwrap())
            .collect();
        close32(&flat, &expected, 1e-6);
        let back = n.unnormalize_tensor(&y).unwrap();
        let back: Vec<f32> = Vec::try_from(back.view([-1])).unwrap();
        let expected_back: Vec<f32> = expected
            .chunks(3)
            .flat_map(|r| n.unnormalize(r).unwrap())
            .collect();
        close32(&back, &expected_back, 1e-5);
    }
    // f64 stays f64; integer input becomes f32.
    let n = Normalizer::new(NormMode::MinMax, stats, &[]).unwrap();
    let x = Tensor::from_slice(&[1.0f64, -4.0, 5.0]);
    assert_eq!(n.normalize_tensor(&x).unwrap().kind(), Kind::Double);
    let x = Tensor::from_slice(&[1i64, -4, 5]);
    let y = n.normalize_tensor(&x).unwrap();
    assert_eq!(y.kind(), Kind::Float);
    let y: Vec<f32> = Vec::try_from(y).unwrap();
    close32(&y, &[-1.0, -1.0, 0.0], 1e-6);
}

#[test]
fn aggregate_equals_compute_over_concatenation() {
    let a: Vec<[f32; 2]> = (0..7)
        .map(|i| [i as f32 * 0.5 - 1.0, (i * i) as f32])
        .collect();
    let b: Vec<[f32; 2]> = (0..13)
        .map(|i| [100.0 + (i % 4) as f32, -3.0 * i as f32 + 0.25])
        .collect();
    let c: Vec<[f32; 2]> = vec![[-7.0, 0.125]];
    let parts: Vec<FeatureStats> = [&a, &b, &c]
        .iter()
        .map(|p| FeatureStats::compute(p.iter().map(|r| r.as_slice())).unwrap())
        .collect();
    let agg = FeatureStats::aggregate(&parts).unwrap();
    let all = FeatureStats::compute(a.iter().chain(&b).chain(&c).map(|r| r.as_slice())).unwrap();
    assert_eq!(agg.count, all.count);
    assert_eq!(agg.count, 21);
    close(&agg.min, &all.min, 1e-9);
    close(&agg.max, &all.max, 1e-9);
    close(&agg.mean, &all.mean, 1e-9);
    close(&agg.std, &all.std, 1e-9);
    // Quantiles: the count-weighted mean of the parts' quantiles.
    let wq01: Vec<f64> = (0..2)
        .map(|d| (7.0 * parts[0].q01[d] + 13.0 * parts[1].q01[d] + parts[2].q01[d]) / 21.0)
        .collect();
    close(&agg.q01, &wq01, 1e-12);
    assert_eq!(agg.q99.len(), 2);

    // A part without quantiles leaves them empty.
    let mut parts = parts;
    parts[1].q01.clear();
    parts[1].q99.clear();
    let agg = FeatureStats::aggregate(&parts).unwrap();
    assert!(agg.q01.is_empty() && agg.q99.is_empty());
    assert!(!agg.has_quantiles());
    close(&agg.std, &all.std, 1e-9);
}

#[test]
fn aggregate_errors() {
    assert!(err_text(FeatureStats::aggregate(&[])).contains("no parts"));
    let a = FeatureStats::compute([[1f32, 2.0].as_slice()]).unwrap();
    let b = FeatureStats::compute([[1f32].as_slice()]).unwrap();
    let e = err_text(FeatureStats::aggregate(&[a, b]));
    assert!(e.contains("part 1") && e.contains("dimensions"), "{e}");
}

fn lerobot_json() -> serde_json::Value {
    json!({
        "action": {
            "min": [-1.0, 0.0],
            "max": [1.0, 2.0],
            "mean": [0.1, 1.0],
            "std": [0.5, 0.25],
            "count": [1234],
            "q01": [-0.9, 0.1],
            "q10": [-0.5, 0.5],
            "q50": [0.0, 1.0],
            "q90": [0.5, 1.5],
            "q99": [0.9, 1.9]
        },
        "observation.images.front": {
            "min": [[[0.0]], [[0.0]], [[0.0]]],
            "max": [[[1.0]], [[1.0]], [[1.0]]],
            "mean": [[[0.4]], [[0.5]], [[0.6]]],
            "std": [[[0.2]], [[0.2]], [[0.3]]],
            "count": [100]
        },
        "observation.state": {
            "min": [0.0],
            "max": [1.0],
            "mean": [0.5],
            "count": [10]
        }
    })
}

#[test]
fn from_lerobot_reads_stats_json() {
    let v = lerobot_json();
    let s = FeatureStats::from_lerobot(&v, "action").unwrap();
    assert_eq!(s.count, 1234);
    assert_eq!(s.min, vec![-1.0, 0.0]);
    assert_eq!(s.max, vec![1.0, 2.0]);
    assert_eq!(s.mean, vec![0.1, 1.0]);
    assert_eq!(s.std, vec![0.5, 0.25]);
    assert_eq!(s.q01, vec![-0.9, 0.1]);
    assert_eq!(s.q99, vec![0.9, 1.9]);
    // The entry itself works too.
    let s2 = FeatureStats::from_lerobot(&v["action"], "action").unwrap();
    assert_eq!(s, s2);
    // Image stats [3, 1, 1] flatten; no quantiles → empty, and quantile mode says why.
    let img = FeatureStats::from_lerobot(&v, "observation.images.front").unwrap();
    assert_eq!(img.mean, vec![0.4, 0.5, 0.6]);
    assert!(img.q01.is_empty() && img.q99.is_empty());
    let e = err_text(Normalizer::new(NormMode::Quantile, img.clone(), &[]));
    assert!(e.contains("q01"), "{e}");
    Normalizer::new(NormMode::MeanStd, img, &[]).unwrap();
}

#[test]
fn from_lerobot_errors_name_key_and_field() {
    let v = lerobot_json();
    let e = err_text(FeatureStats::from_lerobot(&v, "observation.state"));
    assert!(
        e.contains("observation.state") && e.contains("'std'"),
        "{e}"
    );
    let e = err_text(FeatureStats::from_lerobot(&v, "nope"));
    assert!(e.contains("nope"), "{e}");
    let bad =
        json!({"action": {"min": [0], "max": [1], "mean": [0.5], "std": [0.1, 0.2], "count": [3]}});
    let e = err_text(FeatureStats::from_lerobot(&bad, "action"));
    assert!(e.contains("action") && e.contains("std"), "{e}");
    let bad =
        json!({"action": {"min": [0], "max": [1], "mean": [0.5], "std": [0.1], "count": [3, 4]}});
    let e = err_text(FeatureStats::from_lerobot(&bad, "action"));
    assert!(e.contains("count"), "{e}");
    let bad =
        json!({"action": {"min": ["x"], "max": [1], "mean": [0.5], "std": [0.1], "count": [3]}});
    let e = err_text(FeatureStats::from_lerobot(&bad, "action"));
    assert!(e.contains("'min'"), "{e}");
}

#[test]
fn compute_errors_name_the_problem() {
    let none: Vec<&[f32]> = Vec::new();
    assert!(err_text(FeatureStats::compute(none)).contains("no rows"));
    let e = err_text(FeatureStats::compute([
        [1f32, 2.0].as_slice(),
        [1f32, 2.0].as_slice(),
        [3f32].as_slice(),
    ]));
    assert!(e.contains("row 2") && e.contains("ragged"), "{e}");
    let e = err_text(FeatureStats::compute([
        [1f32, 2.0].as_slice(),
        [1f32, f32::NAN].as_slice(),
    ]));
    assert!(
        e.contains("row 1") && e.contains("dim 1") && e.contains("NaN"),
        "{e}"
    );
    let e = err_text(FeatureStats::compute([[f32::INFINITY].as_slice()]));
    assert!(e.contains("row 0") && e.contains("dim 0"), "{e}");
}

#[test]
fn wrong_dims_are_errors() {
    let n = Normalizer::new(NormMode::MinMax, table_stats(), &[]).unwrap();
    let e = err_text(n.normalize(&[1.0, 2.0]));
    assert!(e.contains('2') && e.contains('3'), "{e}");
    assert!(n.unnormalize(&[1.0; 4]).is_err());
    let e = err_text(n.normalize_tensor(&Tensor::zeros([4, 2], (Kind::Float, tch::Device::Cpu))));
    assert!(e.contains("[4, 2]"), "{e}");
    assert!(n.unnormalize_tensor(&Tensor::from(1.0f32)).is_err());
    let e = err_text(Normalizer::new(NormMode::MinMax, table_stats(), &[3]));
    assert!(e.contains("passthrough dimension 3"), "{e}");
}

#[test]
fn norm_mode_serde_names() {
    for (mode, name) in [
        (NormMode::MinMax, "\"min_max\""),
        (NormMode::Quantile, "\"quantile\""),
        (NormMode::MeanStd, "\"mean_std\""),
        (NormMode::Identity, "\"identity\""),
    ] {
        assert_eq!(serde_json::to_string(&mode).unwrap(), name);
        assert_eq!(serde_json::from_str::<NormMode>(name).unwrap(), mode);
    }
}

#[test]
fn save_load_round_trip() {
    let mut file = NormalizationStats::default();
    let action = Normalizer::new(NormMode::Quantile, table_stats(), &[2]).unwrap();
    file.insert("action", &action);
    file.features.insert(
        "observation.state".into(),
        NormalizerSpec {
            mode: NormMode::MeanStd,
            stats: table_stats(),
            passthrough: vec![],
        },
    );
    let path = tmp_path("round-trip.json");
    file.save(&path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("\n  \"features\""), "pretty JSON: {text}");
    assert!(text.contains("\"quantile\""));
    let back = NormalizationStats::load(&path).unwrap();
    assert_eq!(back, file);
    let n = back.normalizer("action").unwrap();
    assert_eq!(n, action);
    let x = [2.5f32, 1.0, 7.0];
    assert_eq!(n.normalize(&x).unwrap(), action.normalize(&x).unwrap());
    let e = err_text(back.normalizer("missing"));
    assert!(e.contains("missing") && e.contains("action"), "{e}");
    std::fs::remove_file(&path).unwrap();
}

#[test]
fn load_errors_name_file_and_key() {
    let path = tmp_path("bad.json");
    let bad = json!({"features": {"action": {"mode": "quantile", "stats": {
        "min": [0.0], "max": [1.0], "mean": [0.5], "std": [0.1], "count": 3}}}});
    std::fs::write(&path, serde_json::to_vec(&bad).unwrap()).unwrap();
    let e = err_text(NormalizationStats::load(&path));
    assert!(
        e.contains("bad.json") && e.contains("'action'") && e.contains("q01"),
        "{e}"
    );
    std::fs::write(
        &path,
        b"{\"features\": {\"action\": {\"mode\": \"zscore\"}}}",
    )
    .unwrap();
    let e = err_text(NormalizationStats::load(&path));
    assert!(e.contains("bad.json") && e.contains("zscore"), "{e}");
    std::fs::remove_file(&path).unwrap();
    let e = err_text(NormalizationStats::load(&path));
    assert!(e.contains("bad.json"), "{e}");
}
