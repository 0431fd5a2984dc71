//! The blocking Rust client against the real server: metadata, observations packed by
//! `ObservationSchema::to_openpi` decoded exactly by the server, action values and shapes,
//! server errors surfaced as `ClientError::Server`, API keys, a server that is not there.

mod common;

use common::{cfg, TestServer};
use serve::{
    Client, ClientError, EchoBackend, Image, Observation, ObservationSchema, ServerConfig,
};
use std::sync::Arc;
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(20);

fn observation(state: &[f32], prompt: &str) -> Observation {
    let image = |name: &str, fill: u8| Image {
        name: name.into(),
        height: 224,
        width: 224,
        rgb: vec![fill; 224 * 224 * 3],
    };
    Observation {
        images: vec![
            image("observation/image", 3),
            image("observation/wrist_image", 4),
        ],
        state: Some(state.to_vec()),
        prompt: prompt.into(),
    }
}

/// Runs blocking client code off the async runtime.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    tokio::task::spawn_blocking(f).await.expect("client thread")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_round_trips_with_the_server() {
    let backend = Arc::new(EchoBackend::new(10, 7, 4));
    let server = TestServer::start(cfg(), backend.clone()).await;
    let url = format!("ws://{}", server.addr);
    let expected: Vec<_> = (0..3)
        .map(|i| {
            let s: Vec<f32> = (0..8).map(|d| 0.25 * d as f32 - i as f32).collect();
            let obs = observation(&s, "pick the cube");
            (obs.clone(), backend.expected(&obs))
        })
        .collect();
    let sent = expected.clone();
    let got = blocking(move || {
        let mut c = Client::connect(&url, None, TIMEOUT).unwrap();
        let chunk = serve::client::metadata_usize(c.metadata(), "action_chunk_size");
        let schema = ObservationSchema::libero();
        let mut out = Vec::new();
        for (obs, _) in &sent {
            let reply = c.infer(&schema.to_openpi(obs).unwrap()).unwrap();
            assert!(reply.get("server_timing").is_some(), "{reply:?}");
            out.push(c.actions(&reply).unwrap());
        }
        c.close();
        (chunk, out)
    })
    .await;
    assert_eq!(got.0, Some(10));
    for (i, actions) in got.1.into_iter().enumerate() {
        let want = &expected[i].1;
        assert_eq!((actions.horizon, actions.dim), (want.horizon, want.dim));
        // the echo backend's output depends on every state value and the prompt, so equal
        // values mean the server decoded exactly what the client packed
        assert_eq!(actions.actions, want.actions, "request {i}");
        assert_eq!(actions.rows().count(), 10);
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_reports_server_errors_and_api_keys() {
    let backend = Arc::new(EchoBackend::new(10, 7, 4));
    let server = TestServer::start(
        ServerConfig {
            api_key: Some("k1".into()),
            ..cfg()
        },
        backend,
    )
    .await;
    let url = format!("{}", server.addr); // bare host:port works too
    blocking(move || {
        match Client::connect(&url, None, TIMEOUT) {
            Err(ClientError::Connect { message, .. }) => {
                assert!(message.contains("401"), "{message}")
            }
            Ok(_) => panic!("connected without the API key"),
            Err(e) => panic!("unexpected error {e}"),
        }
        let mut c = Client::connect(&url, Some("k1"), TIMEOUT).unwrap();
        let bad = observation(&[0.0; 3], "three state values");
        let schema = ObservationSchema {
            state_dim: None,
            ..ObservationSchema::libero()
        };
        match c.infer(&schema.to_openpi(&bad).unwrap()) {
            Err(ClientError::Server(text)) => {
                assert!(
                    text.contains("observation/state") && text.contains("expected 8"),
                    "{text}"
                )
            }
            other => panic!("expected the server's error text, got {other:?}"),
        }
    })
    .await;
    server.stop().await;
}

#[test]
fn connecting_to_nothing_is_a_clear_error() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port(); // bound then released: nothing listens there now
    let e = Client::connect(&format!("ws://127.0.0.1:{port}"), None, TIMEOUT)
        .err()
        .expect("no server");
    let text = e.to_string();
    assert!(
        text.starts_with("cannot connect to ws://127.0.0.1:"),
        "{text}"
    );
}
