//! Shared helpers for the websocket tests: an in-process server on a free loopback port and a
//! tokio-tungstenite client.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serve::{NdArray, PolicyBackend, Server, ServerConfig, Value};
use tokio::net::TcpStream;
use tokio::sync::oneshot;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::error::Error as WsError;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

pub type Ws = WebSocketStream<TcpStream>;

pub struct TestServer {
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    handle: Option<tokio::task::JoinHandle<()>>,
}

impl TestServer {
    pub async fn start(mut cfg: ServerConfig, backend: Arc<dyn PolicyBackend>) -> TestServer {
        cfg.host = "127.0.0.1".into();
        cfg.port = 0;
        let server = Server::bind(cfg, backend).await.expect("bind");
        let addr = server.local_addr().unwrap();
        let (tx, rx) = oneshot::channel::<()>();
        let handle = tokio::spawn(async move {
            server
                .serve(async {
                    let _ = rx.await;
                })
                .await
                .expect("serve");
        });
        TestServer {
            addr,
            stop: Some(tx),
            handle: Some(handle),
        }
    }

    /// Stops the server and waits for `serve` to return.
    pub async fn stop(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.handle.take() {
            tokio::time::timeout(Duration::from_secs(10), h)
                .await
                .expect("serve did not stop")
                .unwrap();
        }
    }
}

pub fn cfg() -> ServerConfig {
    ServerConfig {
        request_timeout_s: 20.0,
        ..ServerConfig::default()
    }
}

/// Connects and reads the metadata frame.
pub async fn connect_with(addr: SocketAddr, api_key: Option<&str>) -> Result<(Ws, Value), WsError> {
    let tcp = TcpStream::connect(addr).await?;
    let mut req = format!("ws://{addr}/").into_client_request()?;
    if let Some(k) = api_key {
        req.headers_mut()
            .insert("Authorization", format!("Api-Key {k}").parse().unwrap());
    }
    let wscfg = WebSocketConfig::default()
        .max_message_size(None)
        .max_frame_size(None);
    let (mut ws, _) = tokio_tungstenite::client_async_with_config(req, tcp, Some(wscfg)).await?;
    let meta = match recv(&mut ws).await {
        Message::Binary(b) => serve::msgpack::decode(&b).expect("metadata msgpack"),
        other => panic!("expected binary metadata first, got {other:?}"),
    };
    Ok((ws, meta))
}

pub async fn connect(addr: SocketAddr) -> (Ws, Value) {
    connect_with(addr, None).await.expect("connect")
}

/// Next data/close message (pings/pongs skipped), with a 15 s limit.
pub async fn recv(ws: &mut Ws) -> Message {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(15), ws.next())
            .await
            .expect("timed out waiting for the server")
            .expect("stream ended")
            .expect("websocket error");
        match m {
            Message::Ping(_) | Message::Pong(_) => continue,
            m => return m,
        }
    }
}

pub fn image(h: usize, w: usize, c: usize, fill: u8) -> Value {
    Value::NdArray(NdArray::from_u8(vec![h, w, c], vec![fill; h * w * c]).unwrap())
}

pub fn state(vals: &[f32]) -> Value {
    Value::NdArray(NdArray::from_f32(vec![vals.len()], vals).unwrap())
}

pub fn libero_obs(s: &[f32], prompt: &str) -> Value {
    Value::map([
        ("observation/image", image(224, 224, 3, 10)),
        ("observation/wrist_image", image(224, 224, 3, 20)),
        ("observation/state", state(s)),
        ("prompt", Value::Str(prompt.into())),
    ])
}

pub fn set(v: &mut Value, key: &str, new: Value) {
    if let Value::Map(m) = v {
        m.retain(|(k, _)| k.key_str() != Some(key));
        m.push((Value::Str(key.into()), new));
    }
}

pub fn remove(v: &mut Value, key: &str) {
    if let Value::Map(m) = v {
        m.retain(|(k, _)| k.key_str() != Some(key));
    }
}

pub async fn send_value(ws: &mut Ws, v: &Value) {
    ws.send(Message::binary(serve::msgpack::encode(v)))
        .await
        .expect("send");
}

/// Sends an observation and decodes the binary reply.
pub async fn infer(ws: &mut Ws, obs: &Value) -> Value {
    send_value(ws, obs).await;
    match recv(ws).await {
        Message::Binary(b) => serve::msgpack::decode(&b).expect("reply msgpack"),
        other => panic!("expected a binary reply, got {other:?}"),
    }
}

/// Expects openpi's error behaviour: a text frame, then close code 1011. Returns the text.
pub async fn expect_fatal(ws: &mut Ws) -> String {
    let text = match recv(ws).await {
        Message::Text(t) => t.to_string(),
        other => panic!("expected a text error frame, got {other:?}"),
    };
    match recv(ws).await {
        Message::Close(Some(f)) => assert_eq!(f.code, CloseCode::Error, "close code"),
        other => panic!("expected close 1011, got {other:?}"),
    }
    text
}

/// The `actions` ndarray of a reply as (shape, values).
pub fn actions(reply: &Value) -> (Vec<usize>, Vec<f32>) {
    match reply.get("actions") {
        Some(Value::NdArray(a)) => (a.shape().to_vec(), a.as_f32_vec()),
        other => panic!("reply without ndarray `actions`: {other:?} in {reply:?}"),
    }
}

/// A fresh client gets a correct answer: the server is still serving.
pub async fn assert_serving(addr: SocketAddr) {
    let (mut ws, _) = connect(addr).await;
    let r = infer(&mut ws, &libero_obs(&[1.0; 8], "still alive?")).await;
    let (shape, _) = actions(&r);
    assert_eq!(shape, vec![10, 7]);
    let _ = ws.close(None).await;
}
