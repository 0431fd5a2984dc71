//! A checkpoint is served and evaluated as it was trained: a policy trained on one camera of a
//! two-camera LeRobot dataset records that camera in its checkpoint, `dualcot serve` asks for
//! exactly that image (under its openpi name, or the one `--image-key` gives it), answers a
//! one-image request, and turns a request with a second image into an error naming it; the
//! in-process policy refuses a second image too; `sim eval --server` sends what the server asks.

mod common;

use serve::msgpack::Value;
use serve::{Client, Image, Observation, ObservationSchema};
use std::path::PathBuf;
use std::process::Child;
use std::sync::OnceLock;
use std::time::Duration;

/// One tiny checkpoint trained for 2 steps on the agent camera alone, shared by the tests.
fn one_camera_checkpoint() -> PathBuf {
    static CKPT: OnceLock<PathBuf> = OnceLock::new();
    CKPT.get_or_init(|| {
        common::train_tiny_checkpoint_with(
            "one-camera",
            &[r#"data.cameras=["observation.images.image"]"#],
        )
    })
    .clone()
}

struct Served(Child);

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn connect(port: u16) -> Client {
    Client::connect(
        &format!("ws://127.0.0.1:{port}"),
        None,
        Duration::from_secs(60),
    )
    .unwrap()
}

fn frame(name: &str) -> Image {
    Image {
        name: name.into(),
        height: 64,
        width: 64,
        rgb: (0..64 * 64 * 3).map(|i| (i * 7 % 251) as u8).collect(),
    }
}

/// The openpi request a client sends with images under `keys`.
fn request(keys: &[&str]) -> Value {
    let schema = ObservationSchema {
        image_keys: keys.iter().map(|k| k.to_string()).collect(),
        image_size: None,
        ..ObservationSchema::libero()
    };
    let obs = Observation {
        images: keys.iter().map(|k| frame(k)).collect(),
        state: Some(vec![0.1; 8]),
        prompt: "put the red block on the plate".into(),
    };
    schema.to_openpi(&obs).unwrap()
}

fn strings(v: Option<&Value>) -> Vec<String> {
    match v {
        Some(Value::Array(items)) => items
            .iter()
            .map(|s| s.as_str().unwrap().to_owned())
            .collect(),
        other => panic!("not a list of strings: {other:?}"),
    }
}

#[test]
fn the_checkpoint_records_its_inputs() {
    let dir = runtime::checkpoint::resolve(&one_camera_checkpoint()).unwrap();
    let text = std::fs::read_to_string(dir.join(runtime::layout::POLICY_CONFIG)).unwrap();
    let config: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        config["inputs"],
        serde_json::json!({
            "cameras": ["observation.images.image"],
            "state": {"key": "observation.state", "dim": 8},
            "action": {"key": "action", "dim": 7},
            "horizon": 8,
        })
    );
    assert_eq!(config["policy"]["cameras"], 1);
}

#[test]
fn a_one_camera_checkpoint_serves_one_image_key() {
    let (child, port) = common::serve(&one_camera_checkpoint());
    let _server = Served(child);
    let mut client = connect(port);
    let meta = client.metadata().clone();
    assert_eq!(strings(meta.get("image_keys")), ["observation/image"]);
    assert_eq!(strings(meta.get("state_keys")), ["observation/state"]);

    let reply = client.infer(&request(&["observation/image"])).unwrap();
    let chunk = client.actions(&reply).unwrap();
    assert_eq!((chunk.horizon, chunk.dim), (8, 7));
    assert!(chunk.actions.iter().all(|a| a.is_finite()));

    // LIBERO's two images to a one-camera policy: an error naming the extra one
    let mut client = connect(port);
    let err = client
        .infer(&request(&["observation/image", "observation/wrist_image"]))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("unexpected image `observation/wrist_image`")
            && err.contains("1 image(s): observation/image"),
        "{err}"
    );
    // and a request without the trained camera names it
    let mut client = connect(port);
    let err = client
        .infer(&request(&["observation/wrist_image"]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("observation/wrist_image"), "{err}");
}

#[test]
fn image_key_renames_a_trained_camera() {
    let ckpt = one_camera_checkpoint();
    let (child, port) =
        common::serve_with(&ckpt, &["--image-key", "observation.images.image=cam_high"]);
    let _server = Served(child);
    let mut client = connect(port);
    assert_eq!(strings(client.metadata().get("image_keys")), ["cam_high"]);
    let reply = client.infer(&request(&["cam_high"])).unwrap();
    assert_eq!(client.actions(&reply).unwrap().horizon, 8);

    // a camera the checkpoint does not have is a startup error that lists the trained ones
    let out = common::dualcot()
        .args(["serve", "--checkpoint"])
        .arg(&ckpt)
        .args([
            "--image-key",
            "observation.images.wrist_image=wrist",
            "--port",
            "1",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no camera `observation.images.wrist_image`")
            && err.contains("trained on observation.images.image"),
        "{err}"
    );
}

#[test]
fn the_loaded_policy_refuses_a_second_image() {
    let dir = runtime::checkpoint::resolve(&one_camera_checkpoint()).unwrap();
    let loaded = runtime::loaded::LoadedPolicy::load(&dir, tch::Device::Cpu).unwrap();
    let img = image::RgbImage::from_pixel(64, 64, image::Rgb([30, 60, 90]));
    let state = [0.0f32; 8];
    let rng = &mut policy::Rng::new(0);
    let chunk = loaded
        .act(std::slice::from_ref(&img), "go", Some(&state), rng)
        .unwrap();
    assert_eq!((chunk.len(), chunk[0].len()), (8, 7));
    let err = loaded
        .act(&[img.clone(), img.clone()], "go", Some(&state), rng)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("2 image(s) given")
            && err.contains("trained on 1 camera(s): observation.images.image"),
        "{err}"
    );
    let err = loaded
        .act(std::slice::from_ref(&img), "go", Some(&state[..5]), rng)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("state has 5 values") && err.contains("`observation.state` with 8"),
        "{err}"
    );
    let err = loaded
        .act(std::slice::from_ref(&img), "go", None, rng)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no state") && err.contains("trained on `observation.state`"),
        "{err}"
    );
}

#[test]
fn sim_eval_against_the_server_sends_what_it_asks_for() {
    let (child, port) = common::serve(&one_camera_checkpoint());
    let _server = Served(child);
    let out = common::dualcot()
        .args(["sim", "eval", "--suite", "goal", "--episodes", "1"])
        .args(["--max-steps", "4", "--json", "--server"])
        .arg(format!("ws://127.0.0.1:{port}"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "sim eval --server failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}
