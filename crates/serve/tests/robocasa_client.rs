//! `python/robocasa_gr1_eval.py --dry-run` (no simulator) against the server speaking
//! starVLA's envelope: GR1-shaped observations (224x224 ego view, 58-D sin/cos state) arrive
//! intact, and the (1, 16, 29) reply is split into the env's 7/7/6/6/3 action parts in order.
//! The echo backend's actions are a function of the state it received, so comparing them with
//! the state the script says it sent checks the packing both ways.

mod common;
#[path = "openpi_venv.rs"]
mod openpi_venv;

use std::sync::Arc;
use std::time::Duration;

use common::{cfg, TestServer};
use openpi_venv::{run_repo_script, venv_python};
use serve::{EchoBackend, Observation, ObservationSchema, ServerConfig};

const PARTS: [(&str, usize); 5] = [
    ("left_arm", 7),
    ("right_arm", 7),
    ("left_hand", 6),
    ("right_hand", 6),
    ("waist", 3),
];

/// The script prints each f32 widened to f64; back to f32 is exact (serde_json's f64 parsing
/// may be 1 ulp off in f64, never enough to change the f32).
fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap_or_else(|| panic!("not a list: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gr1_client_packs_observations_and_actions() {
    let Some(python) = testkit::require(tokio::task::spawn_blocking(venv_python).await.unwrap())
    else {
        return;
    };
    let backend = Arc::new(EchoBackend::new(16, 29, 4));
    let cfg = ServerConfig {
        // GR1's one ego view: the client sends exactly as many views as the schema names
        schema: ObservationSchema {
            image_keys: vec!["observation/ego_view".into()],
            state_dim: Some(58),
            ..ObservationSchema::libero()
        },
        ..cfg()
    };
    let srv = TestServer::start(cfg, backend.clone()).await;
    let args = vec![
        "--dry-run".to_string(),
        "2".into(),
        "--port".into(),
        srv.addr.port().to_string(),
    ];
    let (ok, out) = tokio::task::spawn_blocking(move || {
        run_repo_script(
            &python,
            "python/robocasa_gr1_eval.py",
            &args,
            Duration::from_secs(90),
        )
    })
    .await
    .unwrap();
    println!("{out}");
    assert!(ok, "robocasa_gr1_eval.py --dry-run failed:\n{out}");
    let lines: Vec<serde_json::Value> = out
        .lines()
        .filter_map(|l| l.strip_prefix("DRYRUN {"))
        .map(|l| serde_json::from_str(&format!("{{{l}")).unwrap())
        .collect();
    assert_eq!(lines.len(), 2, "{out}");
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["image_shape"], serde_json::json!([224, 224, 3]));
        assert_eq!(l["chunk_shape"], serde_json::json!([16, 29]));
        assert_eq!(l["executed"], 12);
        let state = floats(&l["state"]);
        assert_eq!(state.len(), 58);
        // per part: sin block then cos block of the same joints
        let mut at = 0;
        for (name, n) in PARTS {
            for j in 0..n {
                let (s, c) = (state[at + j], state[at + n + j]);
                assert!(
                    (s * s + c * c - 1.0).abs() < 1e-5,
                    "{name}[{j}]: sin {s} cos {c}"
                );
            }
            at += 2 * n;
        }
        // what the server computed from what it received equals the first row the client got
        let received = Observation {
            images: vec![],
            state: Some(state.clone()),
            prompt: l["lang"].as_str().unwrap().to_owned(),
        };
        let want = backend.expected(&received).actions[..29].to_vec();
        assert_eq!(floats(&l["first_row"]), want, "query {i}");
        // and the env action is that row cut into the parts, in order
        let mut cut = Vec::new();
        for (name, n) in PARTS {
            let part = floats(&l["first_action"][format!("action.{name}")]);
            assert_eq!(part.len(), n, "action.{name}");
            cut.extend(part);
        }
        assert_eq!(cut, want, "query {i}");
    }
    assert!(out.contains("DRYRUN OK"), "{out}");
    srv.stop().await;
}
