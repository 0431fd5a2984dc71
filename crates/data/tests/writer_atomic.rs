//! The dataset writer moves a dataset into place only when it is complete: nothing appears at
//! the target before `finish`, an abandoned writer leaves nothing behind, an existing dataset is
//! replaced only when asked and stays whole until then, a directory of other files is never
//! replaced, and the partial directories of killed writers are removed once their process is
//! gone — while a live one's is an error naming it.

use data::dataset::LeRobotDataset;
use data::meta::Feature;
use data::writer::{DatasetWriter, FrameData, WriterOptions};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A fresh scratch directory holding nothing.
fn scratch(name: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("writer-atomic-{name}"));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}

fn options(replace: bool) -> WriterOptions {
    WriterOptions {
        video: None,
        replace,
        ..Default::default()
    }
}

fn writer(root: &Path, replace: bool) -> data::Result<DatasetWriter> {
    let mut features = BTreeMap::new();
    features.insert(
        "action".to_owned(),
        Feature {
            dtype: "float32".into(),
            shape: vec![2],
            names: None,
            info: None,
        },
    );
    DatasetWriter::create(root, features, options(replace))
}

/// One episode of 3 frames whose actions start at `value`.
fn frames(value: f32) -> Vec<FrameData> {
    (0..3)
        .map(|t| {
            let mut f = FrameData::default();
            f.vectors.insert("action".into(), vec![value, t as f32]);
            f
        })
        .collect()
}

fn write(root: &Path, episodes: usize, replace: bool) {
    let mut w = writer(root, replace).unwrap();
    for e in 0..episodes {
        w.add_episode("task", frames(e as f32)).unwrap();
    }
    w.finish().unwrap();
}

/// The names in `dir` starting with `.` (partial directories).
fn hidden(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    names.sort();
    names
}

#[test]
fn nothing_is_at_the_target_until_finish_and_an_abandoned_writer_leaves_nothing() {
    let parent = scratch("abandoned");
    let root = parent.join("ds");
    let mut w = writer(&root, false).unwrap();
    w.add_episode("task", frames(0.0)).unwrap();
    assert!(!root.exists(), "the target appeared before finish");
    assert_eq!(hidden(&parent).len(), 1, "one partial directory beside it");
    // a frame missing its feature fails, and the writer is dropped as a caller does on error
    let err = w.add_episode("task", vec![FrameData::default()]);
    assert!(err.is_err());
    drop(w);
    assert!(!root.exists());
    assert!(LeRobotDataset::open(&root).is_err());
    assert_eq!(
        hidden(&parent),
        Vec::<String>::new(),
        "the partial data stays"
    );

    write(&root, 2, false);
    assert_eq!(LeRobotDataset::open(&root).unwrap().info.total_episodes, 2);
    assert_eq!(hidden(&parent), Vec::<String>::new());
}

#[test]
fn a_dataset_is_replaced_only_when_asked_and_stays_whole_until_then() {
    let parent = scratch("replace");
    let root = parent.join("ds");
    write(&root, 2, false);
    let info = std::fs::read(root.join("meta/info.json")).unwrap();

    let err = writer(&root, false).err().expect("an existing dataset");
    assert!(
        err.to_string().contains("replacing it was not asked for"),
        "{err}"
    );

    let mut w = writer(&root, true).unwrap();
    for e in 0..3 {
        w.add_episode("task", frames(e as f32)).unwrap();
        assert_eq!(
            std::fs::read(root.join("meta/info.json")).unwrap(),
            info,
            "the old dataset changed while the new one was written"
        );
    }
    drop(w);
    assert_eq!(std::fs::read(root.join("meta/info.json")).unwrap(), info);
    assert_eq!(LeRobotDataset::open(&root).unwrap().info.total_episodes, 2);

    write(&root, 3, true);
    assert_eq!(LeRobotDataset::open(&root).unwrap().info.total_episodes, 3);
    assert_eq!(
        hidden(&parent),
        Vec::<String>::new(),
        "the old dataset is gone"
    );

    // a directory of other files is not a dataset to replace
    let other = parent.join("notes");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("mine.txt"), "keep").unwrap();
    let err = writer(&other, true).err().expect("not a dataset");
    assert!(err.to_string().contains("holds no dataset"), "{err}");
    assert_eq!(
        std::fs::read_to_string(other.join("mine.txt")).unwrap(),
        "keep"
    );
}

#[test]
fn a_killed_writers_partial_directory_is_removed_and_a_live_ones_is_named() {
    let parent = scratch("stale");
    let root = parent.join("ds");
    // a pid whose process has ended
    let mut gone = std::process::Command::new("true").spawn().unwrap();
    let dead = gone.id();
    gone.wait().unwrap();
    let stale = parent.join(format!(".ds.partial-{dead}"));
    std::fs::create_dir_all(stale.join("data")).unwrap();
    std::fs::write(stale.join("data/file-000.parquet"), b"torn").unwrap();
    // another target's partial directory is not this one's
    let other = parent.join(format!(".ds2.partial-{dead}"));
    std::fs::create_dir_all(&other).unwrap();

    let mut w = writer(&root, false).unwrap();
    let removed = w.removed_partials().to_vec();
    assert_eq!(removed.len(), 1, "{removed:?}");
    assert_eq!(
        (removed[0].path.clone(), removed[0].pid),
        (stale.clone(), dead)
    );
    assert!(!stale.exists());
    assert!(other.exists());
    w.add_episode("task", frames(0.0)).unwrap();
    w.finish().unwrap();
    assert!(LeRobotDataset::open(&root).is_ok());

    // a writer that still runs
    let mut live = std::process::Command::new("sleep")
        .arg("30")
        .spawn()
        .unwrap();
    let busy = parent.join(format!(".ds.partial-{}", live.id()));
    std::fs::create_dir_all(&busy).unwrap();
    let err = writer(&root, true).err().map(|e| e.to_string());
    live.kill().unwrap();
    live.wait().unwrap();
    let err = err.expect("a live writer's directory");
    assert!(
        err.contains(&busy.display().to_string()) && err.contains("still runs"),
        "{err}"
    );
    assert!(busy.exists(), "a live writer's directory was removed");
}
