//! End-to-end websocket tests against an in-process server on 127.0.0.1.

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use futures_util::{SinkExt, StreamExt};
use serve::{
    ActionChunk, EchoBackend, Observation, PolicyBackend, ServerConfig, SessionState, SlowBackend,
    Value,
};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::error::Error as WsError;
use tokio_tungstenite::tungstenite::Message;

fn echo() -> Arc<EchoBackend> {
    Arc::new(EchoBackend::new(10, 7, 8))
}

fn timing(reply: &Value, key: &str) -> Value {
    reply
        .get(key)
        .cloned()
        .unwrap_or_else(|| panic!("reply without `{key}`: {reply:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_metadata_alternation_and_timing() {
    let backend = echo();
    let srv = TestServer::start(cfg(), backend.clone()).await;
    let (mut ws, meta) = connect(srv.addr).await;
    assert_eq!(
        meta.get("action_chunk_size").and_then(Value::as_f64),
        Some(10.0),
        "{meta:?}"
    );
    assert_eq!(meta.get("backend").and_then(Value::as_str), Some("echo"));

    for i in 0..3 {
        let s: Vec<f32> = (0..8).map(|d| d as f32 * 0.5 + i as f32).collect();
        let reply = infer(&mut ws, &libero_obs(&s, "put the bowl on the plate")).await;
        let (shape, vals) = actions(&reply);
        assert_eq!(shape, vec![10, 7]);
        let obs = Observation {
            images: vec![],
            state: Some(s.clone()),
            prompt: "put the bowl on the plate".into(),
        };
        assert_eq!(vals, backend.expected(&obs).actions, "request {i}");
        let st = timing(&reply, "server_timing");
        assert!(st
            .get("infer_ms")
            .and_then(Value::as_f64)
            .is_some_and(|t| t >= 0.0));
        let prev = st.get("prev_total_ms").and_then(Value::as_f64);
        if i == 0 {
            assert!(
                prev.is_none(),
                "no prev_total_ms on the first request: {st:?}"
            );
        } else {
            assert!(
                prev.is_some_and(|t| t > 0.0),
                "prev_total_ms from the 2nd request: {st:?}"
            );
        }
        assert!(timing(&reply, "policy_timing").get("infer_ms").is_some());
    }
    // Strictly alternating even when the client pipelines two requests: both are answered.
    send_value(&mut ws, &libero_obs(&[1.0; 8], "a")).await;
    send_value(&mut ws, &libero_obs(&[2.0; 8], "b")).await;
    for first in [1.0f32, 2.0] {
        match recv(&mut ws).await {
            Message::Binary(b) => {
                let (_, vals) = actions(&serve::msgpack::decode(&b).unwrap());
                assert!((vals[0] - (first + 0.001)).abs() < 1e-6, "{vals:?}");
            }
            m => panic!("{m:?}"),
        }
    }
    ws.close(None).await.unwrap();
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn numpy_encoding_round_trip_through_server() {
    // f64 state and int-typed values are accepted and converted.
    let srv = TestServer::start(cfg(), echo()).await;
    let (mut ws, _) = connect(srv.addr).await;
    let mut obs = libero_obs(&[0.0; 8], "x");
    let s64: Vec<u8> = (0..8)
        .flat_map(|i| (i as f64 * 0.25).to_le_bytes())
        .collect();
    set(
        &mut obs,
        "observation/state",
        Value::NdArray(serve::NdArray::new(serve::DType::F64, vec![8], s64).unwrap()),
    );
    let reply = infer(&mut ws, &obs).await;
    let (_, vals) = actions(&reply);
    assert!(
        (vals[7 + 3] - (0.75 + 1.0 + 0.001)).abs() < 1e-6,
        "{vals:?}"
    );
    srv.stop().await;
}

async fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    let mut tcp = TcpStream::connect(addr).await.unwrap();
    tcp.write_all(format!("GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut out = Vec::new();
    tokio::time::timeout(Duration::from_secs(5), tcp.read_to_end(&mut out))
        .await
        .unwrap()
        .unwrap();
    String::from_utf8_lossy(&out).into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn healthz_and_api_key() {
    let cfg = ServerConfig {
        api_key: Some("s3cret".into()),
        ..cfg()
    };
    let srv = TestServer::start(cfg, echo()).await;
    let h = http_get(srv.addr, "/healthz").await;
    assert!(h.starts_with("HTTP/1.1 200"), "{h}");
    assert!(h.ends_with("\r\n\r\nOK\n"), "{h:?}");

    for key in [None, Some("wrong")] {
        match connect_with(srv.addr, key).await {
            Err(WsError::Http(resp)) => assert_eq!(resp.status().as_u16(), 401),
            Err(e) => panic!("expected HTTP 401, got {e}"),
            Ok(_) => panic!("connection with key {key:?} was accepted"),
        }
    }
    let (mut ws, _) = connect_with(srv.addr, Some("s3cret"))
        .await
        .expect("right key");
    let r = infer(&mut ws, &libero_obs(&[0.0; 8], "ok")).await;
    assert_eq!(actions(&r).0, vec![10, 7]);
    srv.stop().await;
}

fn starvla_request(kind: &str, id: u64, examples: Vec<Value>) -> Value {
    Value::map([
        ("type", Value::Str(kind.into())),
        ("request_id", Value::UInt(id)),
        (
            "payload",
            Value::map([
                ("examples", Value::Array(examples)),
                ("unnorm_key", Value::Str("libero_spatial".into())),
            ]),
        ),
    ])
}

fn starvla_example(s: &[f32], lang: &str) -> Value {
    Value::map([
        (
            "image",
            Value::Array(vec![image(224, 224, 3, 1), image(224, 224, 3, 2)]),
        ),
        ("lang", Value::Str(lang.into())),
        ("state", state(s)),
    ])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn starvla_envelope() {
    let srv = TestServer::start(cfg(), echo()).await;
    let (mut ws, _) = connect(srv.addr).await;
    let r = infer(
        &mut ws,
        &Value::map([
            ("type", Value::Str("ping".into())),
            ("request_id", Value::UInt(7)),
        ]),
    )
    .await;
    assert_eq!(r.get("type").and_then(Value::as_str), Some("pong"), "{r:?}");
    assert_eq!(r.get("ok"), Some(&Value::Bool(true)));
    assert_eq!(r.get("request_id"), Some(&Value::UInt(7)));

    let req = starvla_request(
        "infer",
        8,
        vec![
            starvla_example(&[1.0; 8], "a"),
            starvla_example(&[2.0; 8], "b"),
        ],
    );
    let r = infer(&mut ws, &req).await;
    assert_eq!(r.get("status").and_then(Value::as_str), Some("ok"), "{r:?}");
    assert_eq!(
        r.get("type").and_then(Value::as_str),
        Some("inference_result")
    );
    assert_eq!(r.get("request_id"), Some(&Value::UInt(8)));
    let data = r.get("data").expect("data");
    let (shape, vals) = actions(data);
    assert_eq!(shape, vec![2, 10, 7]);
    assert!((vals[70] - 2.001).abs() < 1e-6);

    // Errors keep the connection open and echo the request id.
    let mut bad = starvla_example(&[1.0; 8], "a");
    remove(&mut bad, "lang");
    // one view for a policy of two cameras
    let mut one_view = starvla_example(&[1.0; 8], "a");
    if let Value::Map(m) = &mut one_view {
        m[0].1 = Value::Array(vec![image(224, 224, 3, 1)]);
    }
    let cases = vec![
        (starvla_request("infer", 9, vec![bad]), "lang"),
        (
            starvla_request("infer", 13, vec![one_view]),
            "has 1 view(s); the policy takes 2",
        ),
        (starvla_request("infer", 10, vec![]), "empty"),
        (starvla_request("dance", 11, vec![]), "unknown request type"),
        (
            starvla_request("infer", 12, vec![starvla_example(&[f32::NAN; 8], "a")]),
            "finite",
        ),
    ];
    for (req, needle) in cases {
        let r = infer(&mut ws, &req).await;
        assert_eq!(r.get("ok"), Some(&Value::Bool(false)), "{r:?}");
        assert_eq!(r.get("status").and_then(Value::as_str), Some("error"));
        assert_eq!(r.get("request_id"), req.get("request_id"));
        let msg = r
            .get("error")
            .and_then(|e| e.get("message"))
            .and_then(Value::as_str)
            .unwrap_or("");
        assert!(msg.contains(needle), "{msg:?} should mention {needle:?}");
    }
    // Garbage bytes and a text frame: also ok:false, connection kept.
    ws.send(Message::binary(vec![0xc1, 0xff, 0x00]))
        .await
        .unwrap();
    match recv(&mut ws).await {
        Message::Binary(b) => {
            let r = serve::msgpack::decode(&b).unwrap();
            assert_eq!(r.get("ok"), Some(&Value::Bool(false)), "{r:?}");
        }
        m => panic!("{m:?}"),
    }
    ws.send(Message::text("hello")).await.unwrap();
    match recv(&mut ws).await {
        Message::Binary(b) => assert_eq!(
            serve::msgpack::decode(&b).unwrap().get("ok"),
            Some(&Value::Bool(false))
        ),
        m => panic!("{m:?}"),
    }
    let r = infer(
        &mut ws,
        &Value::map([
            ("type", Value::Str("ping".into())),
            ("request_id", Value::UInt(13)),
        ]),
    )
    .await;
    assert_eq!(r.get("type").and_then(Value::as_str), Some("pong"));
    srv.stop().await;
}

/// Every malformed openpi request gets a text error frame and close 1011; the server then
/// keeps serving other clients.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_bad_inputs() {
    let cfg = ServerConfig {
        max_message_bytes: 1 << 20,
        ..cfg()
    };
    let srv = TestServer::start(cfg, echo()).await;
    let good = || libero_obs(&[0.5; 8], "p");
    let mut cases: Vec<(&str, Message, &str)> = Vec::new();
    let bin = |v: &Value| Message::binary(serve::msgpack::encode(v));
    cases.push((
        "malformed msgpack",
        Message::binary(vec![0x85, 0xa1]),
        "malformed",
    ));
    cases.push((
        "binary garbage",
        Message::binary(
            (0..500u32)
                .map(|i| (i * 7919 % 251) as u8)
                .collect::<Vec<u8>>(),
        ),
        "malformed",
    ));
    cases.push((
        "not a map",
        bin(&Value::Array(vec![Value::UInt(1)])),
        "must be a map",
    ));
    let mut v = good();
    remove(&mut v, "observation/wrist_image");
    cases.push(("missing key", bin(&v), "observation/wrist_image"));
    let mut v = good();
    set(&mut v, "observation/third_view", image(224, 224, 3, 0));
    cases.push((
        "unknown image key",
        bin(&v),
        "unexpected image `observation/third_view`",
    ));
    let mut v = good();
    remove(&mut v, "prompt");
    cases.push(("missing prompt", bin(&v), "prompt"));
    let mut v = good();
    let f: Vec<f32> = vec![0.0; 224 * 224 * 3];
    set(
        &mut v,
        "observation/image",
        Value::NdArray(serve::NdArray::from_f32(vec![224, 224, 3], &f).unwrap()),
    );
    cases.push(("wrong dtype", bin(&v), "uint8"));
    let mut v = good();
    set(&mut v, "observation/image", image(224, 224, 4, 0));
    cases.push(("wrong shape", bin(&v), "(H, W, 3)"));
    let mut v = good();
    set(&mut v, "observation/wrist_image", image(128, 128, 3, 0));
    cases.push(("wrong image size", bin(&v), "128x128"));
    let mut v = good();
    set(
        &mut v,
        "observation/state",
        state(&[0.0, 1.0, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]),
    );
    cases.push(("NaN state", bin(&v), "observation/state[2]"));
    let mut v = good();
    set(&mut v, "observation/state", state(&[f32::INFINITY; 8]));
    cases.push(("Inf state", bin(&v), "finite"));
    let mut v = good();
    set(&mut v, "observation/state", state(&[0.0; 5]));
    cases.push(("wrong state dim", bin(&v), "expected 8"));
    let mut v = good();
    set(&mut v, "prompt", Value::UInt(3));
    cases.push(("prompt not str", bin(&v), "prompt"));
    cases.push((
        "text frame",
        Message::text("{\"prompt\": \"hi\"}"),
        "text frames",
    ));
    cases.push((
        "oversized",
        Message::binary(vec![0u8; 3 << 20]),
        "too large",
    ));
    // An ndarray whose data does not match its shape.
    let mut raw = serve::msgpack::encode(&good());
    let pos = raw
        .windows(4)
        .rposition(|w| w == [0x93, 0xcc, 0xe0, 0xcc])
        .expect("shape [224,224,3]");
    raw[pos + 2] = 0xdf; // 223 rows
    cases.push((
        "data/shape mismatch",
        Message::binary(raw),
        "bytes but shape",
    ));

    for (name, msg, needle) in cases {
        let (mut ws, _) = connect(srv.addr).await;
        // One good request first: errors must not depend on being the first message.
        let _ = infer(&mut ws, &good()).await;
        ws.send(msg)
            .await
            .unwrap_or_else(|e| panic!("{name}: send: {e}"));
        let text = expect_fatal(&mut ws).await;
        assert!(
            text.contains(needle),
            "{name}: error {text:?} should mention {needle:?}"
        );
        assert_serving(srv.addr).await;
    }
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn disconnects_and_slow_clients_do_not_block_others() {
    let backend = Arc::new(SlowBackend::new(
        EchoBackend::new(10, 7, 8),
        Duration::from_millis(500),
    ));
    let srv = TestServer::start(cfg(), backend.clone()).await;
    // A client that disconnects mid-request.
    {
        let (mut ws, _) = connect(srv.addr).await;
        send_value(&mut ws, &libero_obs(&[0.0; 8], "bye")).await;
        drop(ws);
    }
    // A client stuck in the HTTP handshake and one stuck half-way through a websocket frame.
    let mut stuck_http = TcpStream::connect(srv.addr).await.unwrap();
    stuck_http
        .write_all(b"GET / HTTP/1.1\r\nHost: x\r\nUpgr")
        .await
        .unwrap();
    let (ws_half, _) = connect(srv.addr).await;
    let mut half_tcp = ws_half.into_inner();
    // Binary frame header announcing 1000 masked bytes, then only 10 of them.
    half_tcp
        .write_all(&[0x82, 0xfe, 0x03, 0xe8, 1, 2, 3, 4])
        .await
        .unwrap();
    half_tcp.write_all(&[0u8; 10]).await.unwrap();

    let t0 = Instant::now();
    assert_serving(srv.addr).await;
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "took {:?}",
        t0.elapsed()
    );
    drop(stuck_http);
    drop(half_tcp);
    assert_serving(srv.addr).await;
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pings_answered_during_slow_inference() {
    let backend = Arc::new(SlowBackend::new(
        EchoBackend::new(10, 7, 8),
        Duration::from_secs(3),
    ));
    let srv = TestServer::start(cfg(), backend.clone()).await;
    let (mut ws, _) = connect(srv.addr).await;
    send_value(&mut ws, &libero_obs(&[0.0; 8], "slow")).await;
    let t0 = Instant::now();
    let mut pongs = 0;
    let reply = loop {
        ws.send(Message::Ping(vec![pongs as u8].into()))
            .await
            .unwrap();
        let sent = Instant::now();
        let m = tokio::time::timeout(Duration::from_secs(10), ws.next())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        match m {
            Message::Pong(p) => {
                assert_eq!(p.as_ref(), &[pongs as u8]);
                assert!(
                    sent.elapsed() < Duration::from_millis(500),
                    "pong took {:?}",
                    sent.elapsed()
                );
                pongs += 1;
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
            Message::Binary(b) => break serve::msgpack::decode(&b).unwrap(),
            m => panic!("{m:?}"),
        }
    };
    assert!(t0.elapsed() >= Duration::from_millis(2900));
    assert!(pongs >= 8, "only {pongs} pongs during a 3 s inference");
    assert_eq!(actions(&reply).0, vec![10, 7]);
    assert_eq!(backend.calls(), 1);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_from_several_clients_are_batched() {
    let backend = Arc::new(EchoBackend::new(10, 7, 4));
    let cfg = ServerConfig {
        max_batch: 4,
        max_wait_ms: 50,
        ..cfg()
    };
    let srv = TestServer::start(cfg, backend.clone()).await;
    let mut clients = Vec::new();
    for c in 0..6 {
        let addr = srv.addr;
        clients.push(tokio::spawn(async move {
            let (mut ws, _) = connect(addr).await;
            for i in 0..5 {
                let s = [c as f32 * 10.0 + i as f32; 8];
                let r = infer(&mut ws, &libero_obs(&s, "")).await;
                // Each client gets its own answer back, not a neighbour's.
                assert_eq!(actions(&r).1[0], s[0], "client {c} request {i}");
            }
        }));
    }
    for c in clients {
        c.await.unwrap();
    }
    let sizes = backend.batch_sizes();
    assert_eq!(sizes.iter().sum::<usize>(), 30, "{sizes:?}");
    assert!(sizes.iter().all(|&b| (1..=4).contains(&b)), "{sizes:?}");
    let batched = sizes.iter().filter(|&&b| b > 1).count();
    assert!(batched >= 3, "expected several batches > 1, got {sizes:?}");
    eprintln!("batch sizes: {sizes:?}");
    srv.stop().await;
}

/// Answers each observation with how many its connection has sent so far (its session state)
/// and the observation's first state value; records the batch sizes.
struct PerConnection {
    batches: std::sync::Mutex<Vec<usize>>,
}

impl PolicyBackend for PerConnection {
    fn metadata(&self) -> serde_json::Value {
        serde_json::json!({})
    }
    fn max_batch(&self) -> usize {
        4
    }
    fn open_session(&self) -> SessionState {
        SessionState::new(0u32)
    }
    fn infer(
        &self,
        batch: &[Observation],
        sessions: &[SessionState],
    ) -> Result<Vec<ActionChunk>, String> {
        self.batches.lock().unwrap().push(batch.len());
        batch
            .iter()
            .zip(sessions)
            .map(|(obs, session)| {
                let seen = session.with(|n: &mut u32| {
                    *n += 1;
                    *n
                })?;
                let first = obs.state.as_ref().map_or(0.0, |s| s[0]);
                ActionChunk::new(vec![seen as f32, first], 1, 2)
            })
            .collect()
    }
}

/// Each observation reaches the backend with its own connection's state, in the order the
/// connection sent them, whether batched with other clients' or not.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_request_carries_its_own_connections_state() {
    let backend = Arc::new(PerConnection {
        batches: Default::default(),
    });
    let cfg = ServerConfig {
        max_batch: 4,
        max_wait_ms: 50,
        ..cfg()
    };
    let srv = TestServer::start(cfg, backend.clone()).await;
    let mut clients = Vec::new();
    for c in 0..6 {
        let addr = srv.addr;
        clients.push(tokio::spawn(async move {
            let (mut ws, _) = connect(addr).await;
            for i in 1..=5 {
                let s = [c as f32 * 10.0 + i as f32; 8];
                let r = infer(&mut ws, &libero_obs(&s, "")).await;
                assert_eq!(
                    actions(&r).1,
                    vec![i as f32, s[0]],
                    "client {c} request {i}"
                );
            }
        }));
    }
    for c in clients {
        c.await.unwrap();
    }
    let sizes = backend.batches.lock().unwrap().clone();
    assert_eq!(sizes.iter().sum::<usize>(), 30, "{sizes:?}");
    assert!(sizes.iter().any(|&b| b > 1), "never batched: {sizes:?}");
    // a new connection starts from a fresh state
    let (mut ws, _) = connect(srv.addr).await;
    let r = infer(&mut ws, &libero_obs(&[7.0; 8], "")).await;
    assert_eq!(actions(&r).1, vec![1.0, 7.0]);
    srv.stop().await;
}

struct Faulty {
    panic: bool,
}

impl PolicyBackend for Faulty {
    fn metadata(&self) -> serde_json::Value {
        serde_json::json!({})
    }
    fn max_batch(&self) -> usize {
        1
    }
    fn infer(
        &self,
        batch: &[Observation],
        _sessions: &[SessionState],
    ) -> Result<Vec<ActionChunk>, String> {
        if batch[0].prompt == "good" {
            return Ok(vec![ActionChunk::new(vec![0.0; 14], 2, 7)?]);
        }
        if self.panic {
            panic!("model exploded");
        }
        Err("CUDA out of memory".into())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn backend_errors_and_panics_are_reported() {
    for panic in [false, true] {
        let srv = TestServer::start(cfg(), Arc::new(Faulty { panic })).await;
        let (mut ws, meta) = connect(srv.addr).await;
        assert_eq!(meta, Value::Map(vec![]));
        send_value(&mut ws, &libero_obs(&[0.0; 8], "bad")).await;
        let text = expect_fatal(&mut ws).await;
        let needle = if panic {
            "model exploded"
        } else {
            "CUDA out of memory"
        };
        assert!(text.contains(needle), "{text}");
        // The worker survived.
        let (mut ws, _) = connect(srv.addr).await;
        let r = infer(&mut ws, &libero_obs(&[0.0; 8], "good")).await;
        assert_eq!(actions(&r).0, vec![2, 7]);
        srv.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_timeout_and_shutdown() {
    let backend = Arc::new(SlowBackend::new(
        EchoBackend::new(10, 7, 8),
        Duration::from_secs(2),
    ));
    let cfg = ServerConfig {
        request_timeout_s: 0.5,
        ..cfg()
    };
    let srv = TestServer::start(cfg, backend).await;
    let (mut ws, _) = connect(srv.addr).await;
    send_value(&mut ws, &libero_obs(&[0.0; 8], "x")).await;
    let text = expect_fatal(&mut ws).await;
    assert!(text.contains("did not finish within"), "{text}");
    // Shutdown closes idle and busy connections with 1001 and `serve` returns.
    let (mut idle, _) = connect(srv.addr).await;
    let (mut busy, _) = connect(srv.addr).await;
    send_value(&mut busy, &libero_obs(&[0.0; 8], "x")).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    let stop = tokio::spawn(srv.stop());
    for ws in [&mut idle, &mut busy] {
        match recv(ws).await {
            Message::Close(Some(f)) => assert_eq!(u16::from(f.code), 1001),
            m => panic!("{m:?}"),
        }
    }
    stop.await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_config_is_rejected() {
    for cfg in [
        ServerConfig {
            max_batch: 0,
            ..cfg()
        },
        ServerConfig {
            request_timeout_s: f64::INFINITY,
            ..cfg()
        },
        ServerConfig {
            handshake_timeout_s: f64::NAN,
            ..cfg()
        },
        ServerConfig {
            max_wait_ms: u64::MAX,
            ..cfg()
        },
    ] {
        let cfg = ServerConfig {
            host: "127.0.0.1".into(),
            port: 0,
            ..cfg
        };
        assert!(serve::Server::bind(cfg, echo()).await.is_err());
    }
}
