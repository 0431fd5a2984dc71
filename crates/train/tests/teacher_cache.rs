//! The teacher-feature cache with a teacher that is not the depth one (a pooled projection of
//! an RGB camera): cached features equal live ones bit for bit; a cache of another teacher,
//! shape or dataset is rebuilt; a truncated or foreign file is reported, then rebuilt.

use data::dataset::LeRobotDataset;
use data::sample::{Sample, SampleReader, SampleSchema};
use data::transforms::to_chw_tensor;
use policy::visual_cot::{PooledProjectionTeacher, Teacher};
use std::path::PathBuf;
use tch::Tensor;
use train::teacher_cache::{dataset_fingerprint, CacheKey, TeacherCache};

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

struct Fixture {
    ds: LeRobotDataset,
    dir: PathBuf,
}

fn fixture(name: &str) -> Fixture {
    let dir = scratch(name);
    data::synthetic::write(&dir.join("ds"), 2, 6, 32, None).unwrap();
    Fixture {
        ds: LeRobotDataset::open(&dir.join("ds")).unwrap(),
        dir,
    }
}

fn reader(ds: &LeRobotDataset) -> SampleReader<'_> {
    let schema = SampleSchema {
        cameras: vec![data::synthetic::CAMERAS[0].into()],
        horizon: 1,
        ..Default::default()
    };
    SampleReader::new(ds, schema).unwrap()
}

fn key(ds: &LeRobotDataset, t: &PooledProjectionTeacher, seed: i64) -> CacheKey {
    let (patches, dim) = t.dims();
    CacheKey {
        teacher: serde_json::json!({"kind": "pooled_projection", "seed": seed}),
        teacher_code: 1,
        patches,
        dim,
        dataset: dataset_fingerprint(ds).unwrap(),
    }
}

fn live(t: &PooledProjectionTeacher) -> impl Fn(&Sample) -> train::Result<Tensor> + '_ {
    move |s: &Sample| Ok(t.features(&to_chw_tensor(&s.images[0]).unwrap())?)
}

fn files_in(dir: &std::path::Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

fn all_samples(r: &SampleReader) -> Vec<Sample> {
    r.samples(&(0..r.dataset.len()).collect::<Vec<_>>())
        .unwrap()
}

#[test]
fn cached_features_equal_live_features_bit_for_bit() {
    let f = fixture("tcache-exact");
    let r = reader(&f.ds);
    let teacher = PooledProjectionTeacher::new(2, 3, 8, 0).unwrap();
    let k = key(&f.ds, &teacher, 0);
    let path = f.dir.join("cache/t.bin");
    let (cache, status) = TeacherCache::open_or_build(&path, &k, &r, 2, &live(&teacher)).unwrap();
    assert_eq!(status.built.as_deref(), Some("no cache yet"));
    assert_eq!((cache.len(), cache.dims()), (12, (4, 8)));
    assert_eq!(
        files_in(&f.dir.join("cache")),
        ["t.bin"],
        "temp file renamed"
    );
    drop(cache);
    // a second open maps the file instead of computing
    let (cache, status) = TeacherCache::open_or_build(&path, &k, &r, 2, &|_: &Sample| {
        panic!("an up-to-date cache must not run the teacher")
    })
    .unwrap();
    assert_eq!(status.built, None);
    for s in all_samples(&r) {
        let cached = cache.features(&s.teacher_key).unwrap();
        let fresh = live(&teacher)(&s).unwrap();
        assert!(cached.equal(&fresh), "frame {}", s.teacher_key);
    }
    let err = cache.features("ep999999_f000000").unwrap_err().to_string();
    assert!(err.contains("ep999999_f000000"), "{err}");
}

#[test]
fn a_cache_of_another_teacher_shape_or_dataset_is_rebuilt() {
    let f = fixture("tcache-stale");
    let r = reader(&f.ds);
    let path = f.dir.join("t.bin");
    let a = PooledProjectionTeacher::new(2, 3, 8, 0).unwrap();
    TeacherCache::build(&path, &key(&f.ds, &a, 0), &r, 0, &live(&a)).unwrap();

    // same shape, other teacher config: its own features replace the old ones
    let b = PooledProjectionTeacher::new(2, 3, 8, 5).unwrap();
    let kb = key(&f.ds, &b, 5);
    let err = TeacherCache::open(&path, &kb).err().unwrap().to_string();
    assert!(
        err.contains("teacher") && err.contains("\"seed\":5"),
        "{err}"
    );
    let (cache, status) = TeacherCache::open_or_build(&path, &kb, &r, 0, &live(&b)).unwrap();
    assert!(status.built.unwrap().starts_with("stale: made by teacher"));
    let s = &all_samples(&r)[3];
    assert!(cache
        .features(&s.teacher_key)
        .unwrap()
        .equal(&live(&b)(s).unwrap()));
    assert!(!cache
        .features(&s.teacher_key)
        .unwrap()
        .equal(&live(&a)(s).unwrap()));

    // another patch grid
    let c = PooledProjectionTeacher::new(4, 3, 8, 5).unwrap();
    let err = TeacherCache::open(&path, &key(&f.ds, &c, 5)).err().unwrap();
    assert!(err.to_string().contains("shape [4, 8]"), "{err}");

    // the dataset re-recorded in place (other frames): its fingerprint differs
    drop(cache);
    let before = dataset_fingerprint(&f.ds).unwrap();
    std::fs::remove_dir_all(&f.ds.root).unwrap();
    data::synthetic::write(&f.ds.root, 2, 7, 32, None).unwrap();
    let ds2 = LeRobotDataset::open(&f.ds.root).unwrap();
    assert_ne!(dataset_fingerprint(&ds2).unwrap(), before);
    let r2 = reader(&ds2);
    let (cache, status) =
        TeacherCache::open_or_build(&path, &key(&ds2, &b, 5), &r2, 0, &live(&b)).unwrap();
    assert!(status.built.unwrap().contains("another dataset"));
    assert_eq!(cache.len(), 14);
}

#[test]
fn a_cache_of_an_older_teacher_code_version_is_rebuilt() {
    let f = fixture("tcache-code");
    let r = reader(&f.ds);
    let path = f.dir.join("t.bin");
    let t = PooledProjectionTeacher::new(2, 3, 8, 0).unwrap();
    let old = key(&f.ds, &t, 0);
    TeacherCache::build(&path, &old, &r, 0, &live(&t)).unwrap();
    let new = CacheKey {
        teacher_code: old.teacher_code + 1,
        ..old.clone()
    };
    let (_, status) = TeacherCache::open_or_build(&path, &new, &r, 0, &live(&t)).unwrap();
    assert_eq!(
        status.built.as_deref(),
        Some("stale: made by teacher code of output version 1, this build's is 2")
    );
    // rebuilt under the new version: the next run reuses it, the old version's key does not
    let (_, status) = TeacherCache::open_or_build(&path, &new, &r, 0, &live(&t)).unwrap();
    assert_eq!(status.built, None);
    assert!(TeacherCache::open(&path, &old).is_err());
}

#[test]
fn truncated_or_foreign_files_are_reported_then_rebuilt() {
    let f = fixture("tcache-trunc");
    let r = reader(&f.ds);
    let path = f.dir.join("t.bin");
    let t = PooledProjectionTeacher::new(2, 3, 8, 0).unwrap();
    let k = key(&f.ds, &t, 0);
    TeacherCache::build(&path, &k, &r, 0, &live(&t)).unwrap();
    let full = std::fs::read(&path).unwrap();
    for (cut, expect) in [
        (full.len() - 10, "truncated or damaged"),
        (300, "truncated or damaged"),
        (20, "truncated: 20 bytes"),
        (0, "truncated: 0 bytes"),
    ] {
        std::fs::write(&path, &full[..cut]).unwrap();
        let err = TeacherCache::open(&path, &k).err().unwrap().to_string();
        assert!(
            err.contains(expect) && err.contains("t.bin"),
            "{cut}: {err}"
        );
        let (cache, status) = TeacherCache::open_or_build(&path, &k, &r, 0, &live(&t)).unwrap();
        assert!(status.built.unwrap().contains(expect));
        assert_eq!(cache.len(), 12);
    }
    std::fs::write(&path, vec![7u8; 100]).unwrap();
    let err = TeacherCache::open(&path, &k).err().unwrap().to_string();
    assert!(err.contains("not a teacher-feature cache"), "{err}");
    // a teacher whose features do not have the announced shape fails the build cleanly
    let wrong = CacheKey {
        dim: 9,
        ..k.clone()
    };
    let err = TeacherCache::build(&path, &wrong, &r, 0, &live(&t))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("expected [4, 9]"), "{err}");
    assert_eq!(files_in(&f.dir), ["ds", "t.bin"], "no temp file left");
    assert!(TeacherCache::open(&path, &k).is_err(), "old file untouched");
}
