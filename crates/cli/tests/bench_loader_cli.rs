//! `dualcot bench loader` end to end on tiny datasets: every storage × thread count gives a row
//! of the documented JSON, and a bad storage name is an error naming it.

mod common;

#[test]
fn bench_loader_reports_every_storage_and_thread_count() {
    let out = common::dualcot()
        .args([
            "bench",
            "loader",
            "--episodes",
            "2",
            "--frames",
            "40",
            "--size",
            "64",
        ])
        .args([
            "--batch-size",
            "8",
            "--batches",
            "3",
            "--storage",
            "png,av1,h264",
        ])
        .args(["--threads", "1,2", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let last: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    let rows = last["rows"].as_array().unwrap();
    let keys: Vec<(String, u64)> = rows
        .iter()
        .map(|r| {
            (
                r["storage"].as_str().unwrap().to_string(),
                r["threads"].as_u64().unwrap(),
            )
        })
        .collect();
    let want: Vec<(String, u64)> = ["png", "av1", "h264"]
        .iter()
        .flat_map(|s| [(s.to_string(), 1), (s.to_string(), 2)])
        .collect();
    assert_eq!(keys, want);
    for r in rows {
        assert!(r["samples_per_s"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["p90_batch_ms"].as_f64().unwrap() > 0.0, "{r}");
    }
    assert!(last["reference"].is_null(), "no reference asked for");

    let bad = common::dualcot()
        .args(["bench", "loader", "--storage", "webp"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--storage webp: png, av1 or h264"));
}

#[test]
fn bench_loader_on_recorded_datasets_reports_each_processes_peak_memory() {
    let dir = common::tmp("bench-loader-recorded");
    common::record_goal_demos(&dir);
    let out = common::dualcot()
        .args(["bench", "loader", "--dataset"])
        .arg(&dir)
        .args(["--threads", "1,2", "--batch-size", "8", "--batches", "2"])
        .args(["--cache-mb", "16", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let last: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    let rows = last["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{last}");
    let frames = data::dataset::LeRobotDataset::open(&dir).unwrap().len() as u64;
    for (r, threads) in rows.iter().zip([1, 2]) {
        assert_eq!(r["threads"].as_u64(), Some(threads), "{r}");
        assert_eq!(r["frames"].as_u64(), Some(frames), "{r}");
        assert!(r["dataset_bytes"].as_u64().unwrap() > 0, "{r}");
        assert!(r["samples_per_s"].as_f64().unwrap() > 0.0, "{r}");
        // a child process with libtorch loaded holds tens of MiB at least
        assert!(r["peak_rss_mb"].as_f64().unwrap() > 10.0, "{r}");
    }

    let missing = common::dualcot()
        .args(["bench", "loader", "--dataset", "/nonexistent/dataset"])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(
        String::from_utf8_lossy(&missing.stderr).contains("/nonexistent/dataset"),
        "{}",
        String::from_utf8_lossy(&missing.stderr)
    );
}
