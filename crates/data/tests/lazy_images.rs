//! Camera images in parquet read by row, the decoded-frame cache, and image transforms on the
//! loader's workers: each must hand out exactly what reading everything eagerly gives.

use data::dataset::LeRobotDataset;
use data::frame_cache::FrameCache;
use data::loader::{for_each_batch, LoaderConfig};
use data::sample::{SampleReader, SampleSchema};
use data::synthetic::CAMERAS;
use data::table::{self, Column};
use data::transforms::ImageTransform;
use image::RgbImage;
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// 12 episodes × 30 frames of 32×32 PNGs: two data files (10 episodes per file), the first of
/// 300 rows in three row groups.
fn png_dataset(name: &str) -> PathBuf {
    let root = scratch(name);
    data::synthetic::write(&root, 12, 30, 32, None).unwrap();
    root
}

fn data_file(root: &Path, file: usize) -> PathBuf {
    root.join(format!("data/chunk-000/file-{file:03}.parquet"))
}

fn png(bytes: &[u8]) -> RgbImage {
    image::load_from_memory(bytes).unwrap().to_rgb8()
}

#[test]
fn images_read_by_row_equal_the_eagerly_read_file() {
    let root = png_dataset("lazy-rows");
    let file = std::fs::File::open(data_file(&root, 0)).unwrap();
    let meta = parquet::file::reader::FileReader::metadata(
        &parquet::file::serialized_reader::SerializedFileReader::new(file).unwrap(),
    )
    .clone();
    assert_eq!(meta.num_row_groups(), 3, "300 rows in row groups of 100");

    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.len(), 360);
    let eager: Vec<Vec<Option<Vec<u8>>>> = (0..2)
        .map(|f| {
            let t = table::Table::read(&data_file(&root, f)).unwrap();
            match t.column(CAMERAS[1]).unwrap() {
                Column::Bytes(v) => v.clone(),
                other => panic!("camera column read as {other:?}"),
            }
        })
        .collect();
    // row-group edges, both files, the last row, repeats and any order
    let indices = [
        0, 99, 100, 101, 199, 200, 299, 300, 359, 5, 100, 0, 250, 301,
    ];
    let images = ds.images(CAMERAS[1], &indices).unwrap();
    assert_eq!(images.len(), indices.len());
    for (&i, img) in indices.iter().zip(&images) {
        let f = ds.frame(i).unwrap();
        let bytes = eager[f.table][f.row].as_deref().unwrap();
        assert_eq!(
            img,
            &png(bytes),
            "frame {i} (file {}, row {})",
            f.table,
            f.row
        );
    }
    // one at a time, the same
    for &i in &indices {
        assert_eq!(
            ds.images(CAMERAS[1], &[i]).unwrap()[0],
            images[indices.iter().position(|&j| j == i).unwrap()]
        );
    }
}

#[test]
fn a_corrupt_image_names_its_frame_and_camera() {
    let root = png_dataset("lazy-corrupt");
    let path = data_file(&root, 1);
    let mut t = table::Table::read(&path).unwrap();
    if let Some(Column::Bytes(v)) = t.columns.get_mut(CAMERAS[0]) {
        v[7] = Some(b"not a png".to_vec());
    }
    let columns: Vec<(&str, &Column)> = t.columns.iter().map(|(k, c)| (k.as_str(), c)).collect();
    table::write(&path, &columns).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let bad = 300 + 7;
    let e = ds.images(CAMERAS[0], &[3, bad]).unwrap_err().to_string();
    assert!(
        e.contains(&format!("frame {bad}")) && e.contains(CAMERAS[0]),
        "{e}"
    );
    assert!(
        ds.images(CAMERAS[1], &[bad]).is_ok(),
        "the other camera is intact"
    );
}

fn solid(side: u32, v: u8) -> RgbImage {
    RgbImage::from_pixel(side, side, image::Rgb([v, v, v]))
}

#[test]
fn the_frame_cache_stays_within_its_bytes_and_drops_the_least_recently_used() {
    let frame = 10 * 10 * 3;
    let cache = FrameCache::new(frame * 5 / 2); // room for two frames
    cache.insert("cam", 1, &solid(10, 1));
    cache.insert("cam", 2, &solid(10, 2));
    assert_eq!(cache.get("cam", 1), Some(solid(10, 1))); // 1 is now the most recent
    cache.insert("cam", 3, &solid(10, 3)); // so 2 leaves
    assert_eq!(cache.get("cam", 2), None);
    assert_eq!(cache.get("cam", 1), Some(solid(10, 1)));
    assert_eq!(cache.get("cam", 3), Some(solid(10, 3)));
    assert_eq!(cache.get("other", 3), None, "keys include the camera");
    let stats = cache.stats();
    assert_eq!((stats.frames, stats.bytes), (2, 2 * frame));
    assert_eq!((stats.hits, stats.misses), (3, 2));
    // replacing a frame does not count it twice; a frame larger than the cache is not kept
    cache.insert("cam", 3, &solid(10, 4));
    assert_eq!(cache.stats().bytes, 2 * frame);
    cache.insert("cam", 9, &solid(20, 9));
    assert_eq!(cache.get("cam", 9), None);
    assert_eq!(cache.stats().frames, 2);
}

/// Every batch of two epochs, images included.
fn two_epochs(reader: &SampleReader) -> Vec<(usize, Vec<RgbImage>)> {
    let cfg = LoaderConfig {
        batch_size: 16,
        workers: 2,
        seed: 3,
        ..Default::default()
    };
    let mut out = Vec::new();
    for epoch in 0..2 {
        for_each_batch(reader, &cfg, epoch, |_, batch| {
            out.extend(batch.into_iter().map(|s| (s.index, s.images)));
            Ok(())
        })
        .unwrap();
    }
    out
}

fn schema() -> SampleSchema {
    SampleSchema {
        cameras: CAMERAS.iter().map(|c| (*c).to_owned()).collect(),
        ..Default::default()
    }
}

#[test]
fn loading_through_the_frame_cache_changes_no_sample() {
    let root = png_dataset("lazy-cache");
    let plain = LeRobotDataset::open(&root).unwrap();
    let mut cached = LeRobotDataset::open(&root).unwrap();
    cached.set_frame_cache(64 << 20);
    let expected = two_epochs(&SampleReader::new(&plain, schema()).unwrap());
    let got = two_epochs(&SampleReader::new(&cached, schema()).unwrap());
    assert_eq!(got, expected);
    // the second epoch reads from the cache every frame the first one used (both cameras)
    let per_epoch = expected.len() / 2;
    let first: std::collections::BTreeSet<usize> =
        expected[..per_epoch].iter().map(|s| s.0).collect();
    let again = expected[per_epoch..]
        .iter()
        .filter(|s| first.contains(&s.0))
        .count();
    assert!(again > per_epoch / 2, "{again} of {per_epoch}");
    let stats = cached.frame_cache().unwrap().stats();
    assert_eq!(stats.hits, 2 * again as u64);
    assert_eq!(stats.misses, 2 * (2 * per_epoch - again) as u64);
    assert_eq!(stats.bytes, stats.frames * 32 * 32 * 3);
    assert_eq!(stats.frames as u64, stats.misses);

    // a cache smaller than the dataset still hands out the same samples
    let mut small = LeRobotDataset::open(&root).unwrap();
    small.set_frame_cache(100 * 32 * 32 * 3);
    assert_eq!(
        two_epochs(&SampleReader::new(&small, schema()).unwrap()),
        expected
    );
    assert!(small.frame_cache().unwrap().stats().bytes <= 100 * 32 * 32 * 3);
}

#[test]
fn transforms_on_the_workers_equal_transforms_after_loading() {
    let root = png_dataset("lazy-transform");
    let ds = LeRobotDataset::open(&root).unwrap();
    let transform = ImageTransform {
        resize: Some((40, 24)),
        pad: true,
        rotate_180: true,
    };
    let plain = two_epochs(&SampleReader::new(&ds, schema()).unwrap());
    let on_workers = two_epochs(
        &SampleReader::new(&ds, schema())
            .unwrap()
            .with_transform(transform, 1),
    );
    assert_eq!(plain.len(), on_workers.len());
    for ((i, before), (j, after)) in plain.iter().zip(&on_workers) {
        assert_eq!(i, j, "same order");
        assert_eq!(after[0], transform.apply(&before[0]).unwrap());
        assert_eq!(after[0].dimensions(), (40, 24));
        assert_eq!(after[1], before[1], "only the first camera is transformed");
    }
}
