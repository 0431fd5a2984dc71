//! `dualcot sim record`: expert demonstrations of the embedded benchmark written as a LeRobot
//! v3.0 dataset through the data crate — the same path real datasets take.
//!
//! Features: `observation.images.image` / `observation.images.wrist_image` (RGB, mp4 or PNG),
//! `observation.images.depth` / `observation.images.wrist_depth` (millimetres as 16 bits packed
//! into the red (high byte) and green (low byte) channels of a lossless PNG, with the camera's
//! intrinsics in the feature's `info`),
//! `observation.state` (8), `action` (7), `cot` (text).

use anyhow::{Context, Result};
use data::meta::Feature;
use data::writer::{DatasetWriter, FrameData, WriterOptions};
use sim::episode::{record_episode, RecordOptions};
use sim::render::{DepthImage, Renderer, RgbImage as SimRgb};
use sim::task::Suite;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// The recording perturbations' defaults, shared by the command line and [`RecordArgs::new`].
const DEFAULT_NOISE: f32 = 0.05;
const DEFAULT_YAW_NOISE: f32 = 0.5;
const DEFAULT_GRIPPER_GLITCH: f32 = 0.02;
const DEFAULT_DRIFT: f32 = 0.03;

#[derive(clap::Args)]
pub struct RecordArgs {
    /// spatial, object, goal, long, a comma list, or all.
    #[arg(long, default_value = "all")]
    pub suite: String,
    #[arg(long, default_value_t = 5)]
    pub episodes_per_task: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// Image side in pixels.
    #[arg(long, default_value_t = 64)]
    pub resolution: u32,
    /// Std of the noise added to the executed translation actions, for diverse
    /// demonstrations; the recorded action is the expert's clean one (DART).
    #[arg(long, default_value_t = DEFAULT_NOISE)]
    pub noise: f32,
    /// Std of the noise added to the executed yaw action, so every phase shows a turned
    /// gripper and the label that turns it back (the episodes start turned by up to 0.2 rad).
    #[arg(long, default_value_t = DEFAULT_YAW_NOISE)]
    pub yaw_noise: f32,
    /// Per-step probability that the executed gripper command is inverted for 3 steps (a
    /// missed grasp or a drop the expert then recovers from); labels stay the expert's.
    #[arg(long, default_value_t = DEFAULT_GRIPPER_GLITCH)]
    pub gripper_glitch: f32,
    /// Per-step probability that the executed horizontal move goes in one random direction for
    /// 5 steps instead of the expert's (4.5 cm off its path), labels staying the expert's.
    #[arg(long, default_value_t = DEFAULT_DRIFT)]
    pub drift: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// First initial state of each task: episodes start from states F..F+E (e.g. a held-out
    /// set after the demonstrations' 0..E).
    #[arg(long, default_value_t = 0)]
    pub first_init: usize,
    /// Suites (a comma list, or all) whose episodes start with the objects placed anywhere on
    /// the table instead of near the task's fixed layout, so a policy has to find them in the
    /// image rather than know them from the instruction. Evaluation always uses the fixed
    /// layouts. Default: none.
    #[arg(long, default_value = "")]
    pub random_layouts: String,
    /// After every episode whose instruction begins with its first sub-task's own
    /// instruction ("put the bowl on the plate, then ..."), also record this many frames from
    /// the state where that sub-task was done, instructed with it alone, the expert moving up
    /// and staying: the same images with "stay" instead of "go on", so a policy has to read
    /// the rest of the instruction. 0 = none.
    #[arg(long, default_value_t = 0)]
    pub prefix_stays: usize,
    /// Store RGB cameras as AV1 video instead of PNG.
    #[arg(long)]
    pub video: bool,
    /// Threads that simulate and render episodes (default: one per core); the dataset is the
    /// same bytes for any number.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Replace a dataset already at --out; it stays there, whole, until the new one is
    /// complete.
    #[arg(long)]
    pub overwrite: bool,
}

impl RecordArgs {
    /// The command's defaults for `episodes_per_task` demonstrations of `suite` into `out`.
    pub fn new(
        out: &std::path::Path,
        suite: &str,
        episodes_per_task: usize,
        resolution: u32,
    ) -> Self {
        Self {
            suite: suite.to_owned(),
            episodes_per_task,
            out: out.to_owned(),
            resolution,
            noise: DEFAULT_NOISE,
            yaw_noise: DEFAULT_YAW_NOISE,
            gripper_glitch: DEFAULT_GRIPPER_GLITCH,
            drift: DEFAULT_DRIFT,
            seed: 0,
            first_init: 0,
            random_layouts: String::new(),
            prefix_stays: 0,
            video: false,
            threads: None,
            overwrite: false,
        }
    }
}

/// How a dataset was recorded (the options and [`sim::SIM_VERSION`]), next to its LeRobot
/// metadata, so a reuse can check the dataset is what it would record now.
pub const RECORDING_INFO: &str = "meta/recording.json";

impl RecordArgs {
    /// The content of [`RECORDING_INFO`] for a recording with these options.
    pub fn recording_info(&self) -> serde_json::Value {
        // 0.05 as written, not as the f64 nearest the f32 (0.05000000074505806)
        let short = |x: f32| x.to_string().parse::<f64>().unwrap_or(f64::from(x));
        serde_json::json!({
            "sim_version": sim::SIM_VERSION,
            "suite": self.suite,
            "episodes_per_task": self.episodes_per_task,
            "resolution": self.resolution,
            "noise": short(self.noise),
            "yaw_noise": short(self.yaw_noise),
            "gripper_glitch": short(self.gripper_glitch),
            "drift": short(self.drift),
            "seed": self.seed,
            "first_init": self.first_init,
            "random_layouts": self.random_layouts,
            "prefix_stays": self.prefix_stays,
            "video": self.video,
        })
    }

    /// Why `dir` does not hold a recording made with exactly these options by this simulator
    /// (`None` when it does): no record of how it was made, or the options and versions that
    /// differ.
    pub fn why_not_recorded_in(&self, dir: &std::path::Path) -> Option<String> {
        let path = dir.join(RECORDING_INFO);
        let Ok(bytes) = std::fs::read(&path) else {
            return Some(format!("no {}", path.display()));
        };
        let Ok(serde_json::Value::Object(then)) = serde_json::from_slice(&bytes) else {
            return Some(format!("{} is not a JSON object", path.display()));
        };
        let serde_json::Value::Object(now) = self.recording_info() else {
            return Some("no recording options".into());
        };
        let mut keys: Vec<&String> = then.keys().chain(now.keys()).collect();
        keys.sort();
        keys.dedup();
        let null = serde_json::Value::Null;
        let differ: Vec<String> = keys
            .into_iter()
            .filter(|k| then.get(*k) != now.get(*k))
            .map(|k| {
                format!(
                    "{k} {} (now {})",
                    then.get(k).unwrap_or(&null),
                    now.get(k).unwrap_or(&null)
                )
            })
            .collect();
        (!differ.is_empty()).then(|| format!("recorded with {}", differ.join(", ")))
    }
}

pub const AGENT: &str = "observation.images.image";
pub const WRIST: &str = "observation.images.wrist_image";
pub const AGENT_DEPTH: &str = "observation.images.depth";
pub const WRIST_DEPTH: &str = "observation.images.wrist_depth";

/// Records expert episodes of `args.suite` (a name, a comma list or `all`) into a dataset. It is
/// written beside `args.out` and moved there when complete (`data::writer`): an error or a kill
/// leaves what was there before.
pub fn run(args: &RecordArgs) -> Result<()> {
    let suites = Suite::parse_list(&args.suite)?;
    if args.out.join("meta/info.json").is_file() && !args.overwrite {
        anyhow::bail!(
            "{} already holds a dataset: pass --overwrite to replace it (it stays until the new \
             recording is complete), or choose another --out",
            args.out.display()
        );
    }
    let random_layouts = match args.random_layouts.trim() {
        "" => Vec::new(),
        list => Suite::parse_list(list).context("--random-layouts")?,
    };
    let res = args.resolution as i64;
    let camera = |dtype: &str, info: Option<serde_json::Value>| Feature {
        dtype: dtype.into(),
        shape: vec![res, res, 3],
        names: Some(serde_json::json!(["height", "width", "channels"])),
        info,
    };
    let rgb_dtype = if args.video { "video" } else { "image" };
    let depth_info = |fov_y_deg: f32| {
        serde_json::json!({
            "depth.encoding": "uint16 millimetres, R = high byte, G = low byte",
            "depth.intrinsics": depth_intrinsics(fov_y_deg, args.resolution),
        })
    };
    let mut features = BTreeMap::new();
    features.insert(AGENT.to_owned(), camera(rgb_dtype, None));
    features.insert(WRIST.to_owned(), camera(rgb_dtype, None));
    features.insert(
        AGENT_DEPTH.to_owned(),
        camera("image", Some(depth_info(sim::render::AGENT_FOV_Y_DEG))),
    );
    features.insert(
        WRIST_DEPTH.to_owned(),
        camera("image", Some(depth_info(sim::render::WRIST_FOV_Y_DEG))),
    );
    let vector = |n: i64| Feature {
        dtype: "float32".into(),
        shape: vec![n],
        names: None,
        info: None,
    };
    features.insert("observation.state".into(), vector(8));
    features.insert("action".into(), vector(7));
    features.insert(
        "cot".into(),
        Feature {
            dtype: "string".into(),
            shape: vec![1],
            names: None,
            info: None,
        },
    );
    let opts = WriterOptions {
        fps: 10.0,
        robot_type: Some("dualcot-tabletop".into()),
        video: args.video.then(data::video::EncodeOptions::default),
        episodes_per_file: 50,
        replace: args.overwrite,
    };
    let mut writer = DatasetWriter::create(&args.out, features, opts)?;
    for stale in writer.removed_partials() {
        println!(
            "removed {}, the partial recording of a process ({}) that no longer runs",
            stale.path.display(),
            stale.pid
        );
    }
    let record = RecordOptions {
        renderer: Renderer {
            width: args.resolution,
            height: args.resolution,
        },
        noise: args.noise,
        yaw_noise: args.yaw_noise,
        gripper_glitch: args.gripper_glitch,
        drift: args.drift,
        seed: args.seed,
        max_steps: None,
        prefix_stay_frames: args.prefix_stays,
        random_layout: false,
    };
    let total: usize = suites
        .iter()
        .map(|s| s.tasks().len() * args.episodes_per_task)
        .sum();
    let bar = indicatif::ProgressBar::new(total as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{msg:>10} [{bar:30}] {pos}/{len} episodes, {elapsed} (ETA {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (mut frames_total, mut failed, mut stays) = (0, 0, 0);
    let episodes: Vec<(Suite, usize, usize)> = suites
        .iter()
        .flat_map(|&suite| {
            (0..suite.tasks().len()).flat_map(move |task| {
                (args.first_init..args.first_init + args.episodes_per_task)
                    .map(move |init| (suite, task, init))
            })
        })
        .collect();
    // Rendering takes most of the time: the episodes are simulated and rendered on every core
    // (thread k takes episodes k, k + n, ...) while this thread encodes and writes them in
    // order, so the dataset is the same bytes as a one-thread recording.
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    std::thread::scope(|scope| -> Result<()> {
        let (tx, rx) = std::sync::mpsc::sync_channel(2 * threads);
        for k in 0..threads {
            let (tx, record, episodes) = (tx.clone(), &record, &episodes);
            let random_layouts = &random_layouts;
            scope.spawn(move || {
                for (i, &(suite, task, init)) in
                    episodes.iter().enumerate().skip(k).step_by(threads)
                {
                    let record = RecordOptions {
                        random_layout: random_layouts.contains(&suite),
                        ..*record
                    };
                    let ep = record_episode(suite, task, init, &record)
                        .with_context(|| {
                            format!("recording {} task {task} init {init}", suite.name())
                        })
                        .and_then(|ep| {
                            let frames = to_frames(&ep)?;
                            let stay = match &ep.prefix_stay {
                                Some(stay) => Some((stay.instruction.clone(), to_frames(stay)?)),
                                None => None,
                            };
                            Ok((ep, frames, stay))
                        });
                    let stop = ep.is_err();
                    // a closed channel means the writer stopped on an error
                    if tx.send((i, suite, ep)).is_err() || stop {
                        return;
                    }
                }
            });
        }
        drop(tx);
        let mut early = BTreeMap::new();
        let mut next = 0;
        for (i, suite, ep) in rx {
            early.insert(i, (suite, ep));
            while let Some((suite, ep)) = early.remove(&next) {
                let (ep, frames, stay) = ep?;
                bar.set_message(suite.name());
                if !ep.success {
                    failed += 1;
                }
                frames_total += ep.frames.len();
                writer.add_episode(&ep.instruction, frames)?;
                if let Some((instruction, frames)) = stay {
                    frames_total += frames.len();
                    stays += 1;
                    writer.add_episode(&instruction, frames)?;
                }
                bar.inc(1);
                next += 1;
            }
        }
        // a thread that failed sent its error, which the loop returned when its turn came; one
        // that panicked makes the scope panic
        Ok(())
    })?;
    bar.finish_and_clear();
    // how it was recorded, inside the dataset before it is moved into place
    let recording = serde_json::to_string_pretty(&args.recording_info())?;
    let info = writer
        .finish_with(&[(RECORDING_INFO, recording.as_bytes())])
        .with_context(|| format!("finishing the dataset {}", args.out.display()))?;
    println!(
        "{}: {} episodes, {frames_total} frames, {} tasks ({failed} expert episodes did not succeed{})",
        args.out.display(),
        info.total_episodes,
        info.total_tasks,
        if args.prefix_stays > 0 {
            format!("; {stays} of the episodes are prefix stays")
        } else {
            String::new()
        }
    );
    Ok(())
}

fn to_frames(ep: &sim::Episode) -> Result<Vec<FrameData>> {
    ep.frames.iter().map(to_frame).collect()
}

fn to_frame(f: &sim::episode::Frame) -> Result<FrameData> {
    let mut out = FrameData::default();
    out.images.insert(AGENT.into(), rgb(&f.agent_rgb)?);
    out.images.insert(WRIST.into(), rgb(&f.wrist_rgb)?);
    out.images
        .insert(AGENT_DEPTH.into(), packed_depth(&f.agent_depth)?);
    out.images
        .insert(WRIST_DEPTH.into(), packed_depth(&f.wrist_depth)?);
    out.vectors
        .insert("observation.state".into(), f.state.to_vec());
    out.vectors.insert("action".into(), f.action.to_vec());
    out.texts.insert("cot".into(), f.cot.clone());
    Ok(out)
}

fn rgb(img: &SimRgb) -> Result<image::RgbImage> {
    image::RgbImage::from_raw(img.width, img.height, img.data.clone())
        .context("rendered image has the wrong size")
}

/// The pinhole intrinsics of a square depth camera of `side` pixels, as a depth feature's
/// `depth.intrinsics` (what the pointmap teacher reads): focal length and principal point in
/// pixels, pixel centres at half-integers, the camera frame x right, y up, z forward, and the
/// depth the z of the point a pixel sees.
fn depth_intrinsics(fov_y_deg: f32, side: u32) -> serde_json::Value {
    serde_json::json!({
        "focal_px": sim::render::focal_px(fov_y_deg, side),
        "cx": 0.5 * f64::from(side),
        "cy": 0.5 * f64::from(side),
        "fov_y_deg": fov_y_deg,
        "frame": "x right, y up, z forward; pixel (i, j) at x = (i + 0.5 - cx) z / focal_px, y = (cy - j - 0.5) z / focal_px",
    })
}

/// Depth in millimetres, 16 bits split over R (high) and G (low): lossless in PNG.
fn packed_depth(depth: &DepthImage) -> Result<image::RgbImage> {
    let mm = depth.to_mm();
    let mut bytes = Vec::with_capacity(mm.len() * 3);
    for v in mm {
        bytes.extend_from_slice(&[(v >> 8) as u8, (v & 0xff) as u8, 0]);
    }
    image::RgbImage::from_raw(depth.width, depth.height, bytes)
        .context("depth image has the wrong size")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_is_recognised_only_with_the_same_options() {
        let dir = std::env::temp_dir().join(format!("dualcot-recinfo-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let args = RecordArgs::new(&dir, "all", 20, 64);
        assert!(
            args.why_not_recorded_in(&dir).is_some(),
            "nothing recorded yet"
        );
        std::fs::create_dir_all(dir.join("meta")).unwrap();
        let info = serde_json::to_string(&args.recording_info()).unwrap();
        std::fs::write(dir.join(RECORDING_INFO), &info).unwrap();
        assert!(args.why_not_recorded_in(&dir).is_none());
        for other in [
            RecordArgs {
                yaw_noise: 0.0,
                ..RecordArgs::new(&dir, "all", 20, 64)
            },
            RecordArgs {
                drift: 0.0,
                ..RecordArgs::new(&dir, "all", 20, 64)
            },
            RecordArgs::new(&dir, "all", 20, 96),
            RecordArgs::new(&dir, "object", 20, 64),
            RecordArgs {
                seed: 1,
                ..RecordArgs::new(&dir, "all", 20, 64)
            },
            RecordArgs {
                random_layouts: "goal".into(),
                ..RecordArgs::new(&dir, "all", 20, 64)
            },
        ] {
            assert!(
                other.why_not_recorded_in(&dir).is_some(),
                "{}",
                other.recording_info()
            );
        }
        // a recording by another simulator version is not this one's
        let older = info.replace(
            &format!("\"sim_version\":{}", sim::SIM_VERSION),
            "\"sim_version\":0",
        );
        assert_ne!(older, info);
        std::fs::write(dir.join(RECORDING_INFO), older).unwrap();
        assert!(args.why_not_recorded_in(&dir).is_some());
        assert_eq!(
            args.why_not_recorded_in(&dir).as_deref(),
            Some(format!("recorded with sim_version 0 (now {})", sim::SIM_VERSION).as_str())
        );
        std::fs::write(dir.join(RECORDING_INFO), &info).unwrap();
        assert_eq!(
            RecordArgs::new(&dir, "all", 20, 96)
                .why_not_recorded_in(&dir)
                .as_deref(),
            Some("recorded with resolution 64 (now 96)")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
