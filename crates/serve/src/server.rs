//! The websocket server: HTTP upgrade (with `/healthz` and API-key check), one async task per
//! connection, and one inference worker thread that batches requests across connections.

use std::collections::VecDeque;
use std::future::Future;
use std::net::SocketAddr;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, watch};
use tokio::task::JoinSet;
use tokio_tungstenite::tungstenite::error::Error as WsError;
use tokio_tungstenite::tungstenite::handshake::derive_accept_key;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

use crate::backend::{ActionChunk, PolicyBackend};
use crate::msgpack::{self, NdArray, Value};
use crate::schema::{Observation, ObservationSchema};

/// Which request format a connection speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// Decide per connection from its first message: a map with `type: "infer" | "ping"` is
    /// starVLA, anything else openpi.
    Auto,
    /// openpi: observation map in, action map out; errors → text frame + close 1011.
    OpenPi,
    /// starVLA envelope: `{type, request_id, payload}`; errors → `ok: false` reply, kept open.
    StarVla,
}

/// Server settings. `Default` listens on 0.0.0.0:8000 like openpi's `serve_policy.py`.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub host: String,
    /// 0 picks a free port (see [`Server::local_addr`]).
    pub port: u16,
    /// If set, websocket upgrades need `Authorization: Api-Key <key>` (else HTTP 401).
    pub api_key: Option<String>,
    /// Largest accepted websocket message (and frame).
    pub max_message_bytes: usize,
    /// Upper bound on the batch size (also capped by [`PolicyBackend::max_batch`]).
    pub max_batch: usize,
    /// How long the worker waits for more requests when several connections are open.
    pub max_wait_ms: u64,
    /// Limit on waiting for one inference result, and on sending one reply.
    pub request_timeout_s: f64,
    /// Limit on receiving the HTTP upgrade request.
    pub handshake_timeout_s: f64,
    pub protocol: Protocol,
    pub schema: ObservationSchema,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            host: "0.0.0.0".into(),
            port: 8000,
            api_key: None,
            max_message_bytes: 64 << 20,
            max_batch: 8,
            max_wait_ms: 5,
            request_timeout_s: 60.0,
            handshake_timeout_s: 10.0,
            protocol: Protocol::Auto,
            schema: ObservationSchema::libero(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("config: {0}")]
    Config(String),
}

const MAX_HEAD_BYTES: usize = 16 * 1024;

struct Job {
    obs: Observation,
    reply: oneshot::Sender<Result<(ActionChunk, f64), String>>,
}

struct Shared {
    cfg: ServerConfig,
    metadata: Vec<u8>,
    jobs: mpsc::Sender<Job>,
    /// Open websocket sessions: the worker waits for at most this many requests per batch.
    sessions: Arc<AtomicUsize>,
}

/// A bound, not yet running server.
pub struct Server {
    listener: TcpListener,
    cfg: ServerConfig,
    backend: Arc<dyn PolicyBackend>,
}

impl Server {
    /// Binds `cfg.host:cfg.port`.
    pub async fn bind(
        cfg: ServerConfig,
        backend: Arc<dyn PolicyBackend>,
    ) -> Result<Server, ServeError> {
        if cfg.max_batch == 0 || backend.max_batch() == 0 {
            return Err(ServeError::Config("max_batch must be at least 1".into()));
        }
        for (name, t) in [
            ("request_timeout_s", cfg.request_timeout_s),
            ("handshake_timeout_s", cfg.handshake_timeout_s),
        ] {
            // Also rules out NaN/inf, so `Duration::from_secs_f64` later cannot panic.
            if !(t > 0.0 && Duration::try_from_secs_f64(t).is_ok() && t < 1e9) {
                return Err(ServeError::Config(format!(
                    "{name} must be a positive number of seconds, got {t}"
                )));
            }
        }
        if cfg.max_wait_ms > 60_000 {
            return Err(ServeError::Config(format!(
                "max_wait_ms must be at most 60000, got {}",
                cfg.max_wait_ms
            )));
        }
        if cfg.max_message_bytes == 0 {
            return Err(ServeError::Config(
                "max_message_bytes must be positive".into(),
            ));
        }
        let listener = TcpListener::bind((cfg.host.as_str(), cfg.port)).await?;
        Ok(Server {
            listener,
            cfg,
            backend,
        })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Serves until `shutdown` resolves, then closes open connections (code 1001) and returns.
    pub async fn serve(self, shutdown: impl Future<Output = ()>) -> Result<(), ServeError> {
        let Server {
            listener,
            cfg,
            backend,
        } = self;
        let metadata = msgpack::encode(&Value::from_json(&backend.metadata()));
        let (tx, rx) = mpsc::channel::<Job>();
        let sessions = Arc::new(AtomicUsize::new(0));
        let max_batch = cfg.max_batch.min(backend.max_batch());
        let max_wait = Duration::from_millis(cfg.max_wait_ms);
        let worker_sessions = sessions.clone();
        std::thread::Builder::new()
            .name("serve-infer".into())
            .spawn(move || worker(rx, backend, max_batch, max_wait, worker_sessions))?;
        let shared = Arc::new(Shared {
            cfg,
            metadata,
            jobs: tx,
            sessions,
        });
        let (stop_tx, stop_rx) = watch::channel(false);
        let mut tasks = JoinSet::new();
        tracing::info!(addr = ?listener.local_addr().ok(), "policy server listening");
        tokio::pin!(shutdown);
        loop {
            tokio::select! {
                _ = &mut shutdown => break,
                accepted = listener.accept() => match accepted {
                    Ok((tcp, peer)) => {
                        let _ = tcp.set_nodelay(true);
                        tasks.spawn(handle_tcp(tcp, peer, shared.clone(), stop_rx.clone()));
                    }
                    Err(e) => {
                        // e.g. EMFILE: back off instead of spinning.
                        tracing::warn!("accept failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                },
                Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
            }
        }
        let _ = stop_tx.send(true);
        let drain = async { while tasks.join_next().await.is_some() {} };
        if tokio::time::timeout(Duration::from_secs(5), drain)
            .await
            .is_err()
        {
            tasks.abort_all();
        }
        Ok(())
    }
}

/// Binds and serves until `shutdown` resolves.
pub async fn serve(
    cfg: ServerConfig,
    backend: Arc<dyn PolicyBackend>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServeError> {
    Server::bind(cfg, backend).await?.serve(shutdown).await
}

/// Blocking entry point: builds a tokio runtime and serves until Ctrl-C.
pub fn run(cfg: ServerConfig, backend: Arc<dyn PolicyBackend>) -> Result<(), ServeError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let server = Server::bind(cfg, backend).await?;
        eprintln!("serving on ws://{}", server.local_addr()?);
        server
            .serve(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await
    })
}

// ----------------------------------------------------------------------------------------------
// Inference worker
// ----------------------------------------------------------------------------------------------

fn worker(
    rx: mpsc::Receiver<Job>,
    backend: Arc<dyn PolicyBackend>,
    max_batch: usize,
    max_wait: Duration,
    sessions: Arc<AtomicUsize>,
) {
    while let Ok(first) = rx.recv() {
        let mut jobs = vec![first];
        while jobs.len() < max_batch {
            match rx.try_recv() {
                Ok(j) => jobs.push(j),
                Err(_) => break,
            }
        }
        // Only wait when other connections could still contribute a request.
        let deadline = Instant::now() + max_wait;
        while jobs.len() < max_batch.min(sessions.load(Ordering::SeqCst)) {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            match rx.recv_timeout(deadline - now) {
                Ok(j) => jobs.push(j),
                Err(_) => break,
            }
        }
        // Requests whose client went away are dropped unanswered.
        jobs.retain(|j| !j.reply.is_closed());
        if jobs.is_empty() {
            continue;
        }
        let (obs, replies): (Vec<Observation>, Vec<_>) =
            jobs.into_iter().map(|j| (j.obs, j.reply)).unzip();
        let t0 = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| backend.infer(&obs)));
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let result = match result {
            Ok(Ok(chunks)) if chunks.len() == obs.len() => {
                match chunks
                    .iter()
                    .find(|c| c.horizon.checked_mul(c.dim) != Some(c.actions.len()))
                {
                    Some(c) => Err(format!(
                        "backend returned a chunk with {} values for horizon {} × dim {}",
                        c.actions.len(),
                        c.horizon,
                        c.dim
                    )),
                    None => Ok(chunks),
                }
            }
            Ok(Ok(chunks)) => Err(format!(
                "backend returned {} chunks for a batch of {}",
                chunks.len(),
                obs.len()
            )),
            Ok(Err(e)) => Err(format!("policy inference failed: {e}")),
            Err(panic) => {
                let msg = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                Err(format!("policy inference panicked: {msg}"))
            }
        };
        tracing::debug!(batch = obs.len(), ms, "inference");
        match result {
            Ok(chunks) => {
                for (r, c) in replies.into_iter().zip(chunks) {
                    let _ = r.send(Ok((c, ms)));
                }
            }
            Err(e) => {
                tracing::warn!("{e}");
                for r in replies {
                    let _ = r.send(Err(e.clone()));
                }
            }
        }
    }
}

// ----------------------------------------------------------------------------------------------
// HTTP upgrade
// ----------------------------------------------------------------------------------------------

struct Head {
    method: String,
    path: String,
    headers: Vec<(String, String)>,
}

impl Head {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
    fn header_has_token(&self, name: &str, token: &str) -> bool {
        self.headers
            .iter()
            .filter(|(k, _)| k.eq_ignore_ascii_case(name))
            .any(|(_, v)| v.split(',').any(|t| t.trim().eq_ignore_ascii_case(token)))
    }
}

/// Reads the request head; returns it and any bytes already read past it.
async fn read_head(tcp: &mut TcpStream) -> Result<(Head, Vec<u8>), String> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let n = tcp.read(&mut chunk).await.map_err(|e| e.to_string())?;
        if n == 0 {
            return Err("connection closed during the HTTP request".into());
        }
        buf.extend_from_slice(&chunk[..n]);
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut req = httparse::Request::new(&mut headers);
        match req.parse(&buf) {
            Ok(httparse::Status::Complete(len)) => {
                let head = Head {
                    method: req.method.unwrap_or("").to_owned(),
                    path: req.path.unwrap_or("").to_owned(),
                    headers: req
                        .headers
                        .iter()
                        .map(|h| {
                            (
                                h.name.to_owned(),
                                String::from_utf8_lossy(h.value).into_owned(),
                            )
                        })
                        .collect(),
                };
                return Ok((head, buf[len..].to_vec()));
            }
            Ok(httparse::Status::Partial) if buf.len() < MAX_HEAD_BYTES => continue,
            Ok(httparse::Status::Partial) => return Err("HTTP request head too large".into()),
            Err(e) => return Err(format!("bad HTTP request: {e}")),
        }
    }
}

async fn http_reply(tcp: &mut TcpStream, status: &str, body: &str) {
    let resp = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = tcp.write_all(resp.as_bytes()).await;
    let _ = tcp.shutdown().await;
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn handle_tcp(
    mut tcp: TcpStream,
    peer: SocketAddr,
    shared: Arc<Shared>,
    stop: watch::Receiver<bool>,
) {
    let limit = Duration::from_secs_f64(shared.cfg.handshake_timeout_s);
    let (head, rest) = match tokio::time::timeout(limit, read_head(&mut tcp)).await {
        Ok(Ok(x)) => x,
        Ok(Err(e)) => {
            tracing::debug!(%peer, "{e}");
            if e.starts_with("bad HTTP") || e.contains("too large") {
                http_reply(&mut tcp, "400 Bad Request", &format!("{e}\n")).await;
            }
            return;
        }
        Err(_) => {
            tracing::debug!(%peer, "handshake timed out");
            return;
        }
    };
    let path = head.path.split('?').next().unwrap_or("");
    if path == "/healthz" {
        http_reply(&mut tcp, "200 OK", "OK\n").await;
        return;
    }
    if let Some(key) = &shared.cfg.api_key {
        let want = format!("Api-Key {key}");
        let ok = head
            .header("authorization")
            .is_some_and(|v| constant_time_eq(v.trim().as_bytes(), want.as_bytes()));
        if !ok {
            tracing::info!(%peer, "rejected: missing or wrong API key");
            http_reply(&mut tcp, "401 Unauthorized", "Unauthorized\n").await;
            return;
        }
    }
    let ws_key = head.header("sec-websocket-key").map(str::to_owned);
    let upgrade = head.method == "GET"
        && head.header_has_token("upgrade", "websocket")
        && head.header_has_token("connection", "upgrade");
    let Some(ws_key) = ws_key.filter(|_| upgrade) else {
        http_reply(
            &mut tcp,
            "426 Upgrade Required",
            "this is a websocket policy server\n",
        )
        .await;
        return;
    };
    if head.header("sec-websocket-version").map(str::trim) != Some("13") {
        http_reply(
            &mut tcp,
            "426 Upgrade Required",
            "unsupported websocket version\n",
        )
        .await;
        return;
    }
    let resp = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {}\r\n\r\n",
        derive_accept_key(ws_key.trim().as_bytes())
    );
    if tcp.write_all(resp.as_bytes()).await.is_err() {
        return;
    }
    let wscfg = WebSocketConfig::default()
        .max_message_size(Some(shared.cfg.max_message_bytes))
        .max_frame_size(Some(shared.cfg.max_message_bytes));
    let ws = WebSocketStream::from_partially_read(tcp, rest, Role::Server, Some(wscfg)).await;
    shared.sessions.fetch_add(1, Ordering::SeqCst);
    let _guard = SessionGuard(shared.sessions.clone());
    tracing::info!(%peer, "client connected");
    Session::new(ws, shared, stop).run().await;
    tracing::info!(%peer, "client disconnected");
}

/// Discards what the client still sends (e.g. the rest of an oversized message) before closing,
/// so the kernel does not answer with a reset that could destroy the error frame in flight.
async fn linger(mut tcp: TcpStream) {
    let _ = tcp.shutdown().await;
    let mut sink = [0u8; 16 * 1024];
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        while let Ok(n) = tcp.read(&mut sink).await {
            if n == 0 {
                break;
            }
        }
    })
    .await;
}

struct SessionGuard(Arc<AtomicUsize>);

impl Drop for SessionGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

// ----------------------------------------------------------------------------------------------
// Websocket session
// ----------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    OpenPi,
    StarVla,
}

/// Why waiting for a reply stopped early.
enum Interrupt {
    /// The client closed or the socket failed: drop the request.
    Gone,
    /// Too many messages sent ahead of the reply.
    Protocol(String),
    Timeout,
    /// The server is shutting down.
    Shutdown,
}

struct Session {
    ws: WebSocketStream<TcpStream>,
    shared: Arc<Shared>,
    stop: watch::Receiver<bool>,
    mode: Option<Mode>,
    /// A message that arrived while a reply was pending (handled next).
    queued: VecDeque<Message>,
    prev_total_ms: Option<f64>,
}

/// The outcome of handling one message.
enum Step {
    Continue,
    /// openpi error: send as text, close with 1011.
    Fatal(String),
    Close,
    /// Server shutdown: close with 1001.
    Shutdown,
}

impl Session {
    fn new(
        ws: WebSocketStream<TcpStream>,
        shared: Arc<Shared>,
        stop: watch::Receiver<bool>,
    ) -> Self {
        let mode = match shared.cfg.protocol {
            Protocol::Auto => None,
            Protocol::OpenPi => Some(Mode::OpenPi),
            Protocol::StarVla => Some(Mode::StarVla),
        };
        Session {
            ws,
            shared,
            stop,
            mode,
            queued: VecDeque::new(),
            prev_total_ms: None,
        }
    }

    fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.shared.cfg.request_timeout_s)
    }

    async fn send(&mut self, msg: Message) -> bool {
        matches!(
            tokio::time::timeout(self.timeout(), self.ws.send(msg)).await,
            Ok(Ok(()))
        )
    }

    async fn run(mut self) {
        let meta = Message::binary(self.shared.metadata.clone());
        if !self.send(meta).await {
            return;
        }
        loop {
            let msg = if let Some(m) = self.queued.pop_front() {
                Ok(m)
            } else {
                tokio::select! {
                    m = self.ws.next() => match m {
                        Some(m) => m,
                        None => return,
                    },
                    _ = self.stop.changed() => {
                        self.close(CloseCode::Away, "server shutting down").await;
                        return;
                    }
                }
            };
            let step = match msg {
                Ok(Message::Binary(b)) => self.on_binary(&b).await,
                Ok(Message::Text(_)) => {
                    self.on_error(
                        None,
                        "text frames are not accepted; send msgpack binary frames".into(),
                    )
                    .await
                }
                Ok(Message::Close(_)) => Step::Close,
                Ok(_) => Step::Continue, // ping/pong: tungstenite answers pings itself
                Err(WsError::Capacity(e)) => {
                    // The stream is unusable after an oversized frame: report and close.
                    Step::Fatal(format!(
                        "message too large ({e}); the limit is {} bytes",
                        self.shared.cfg.max_message_bytes
                    ))
                }
                Err(e) => {
                    tracing::debug!("websocket error: {e}");
                    return;
                }
            };
            match step {
                Step::Continue => {}
                Step::Close => {
                    self.drain().await;
                    return;
                }
                Step::Shutdown => {
                    self.close(CloseCode::Away, "server shutting down").await;
                    return;
                }
                Step::Fatal(err) => {
                    tracing::warn!("closing connection: {err}");
                    let _ = self.send(Message::text(err)).await;
                    let frame = CloseFrame {
                        code: CloseCode::Error,
                        reason: "internal error".into(),
                    };
                    let _ =
                        tokio::time::timeout(Duration::from_secs(2), self.ws.close(Some(frame)))
                            .await;
                    self.drain().await;
                    linger(self.ws.into_inner()).await;
                    return;
                }
            }
        }
    }

    async fn close(&mut self, code: CloseCode, reason: &str) {
        let frame = CloseFrame {
            code,
            reason: reason.to_owned().into(),
        };
        let _ = tokio::time::timeout(Duration::from_secs(2), self.ws.close(Some(frame))).await;
        self.drain().await;
    }

    /// Lets the closing handshake finish (bounded).
    async fn drain(&mut self) {
        let _ = tokio::time::timeout(Duration::from_secs(2), async {
            while let Some(Ok(_)) = self.ws.next().await {}
        })
        .await;
    }

    /// Error handling per mode: starVLA gets an `ok: false` reply, openpi a fatal close.
    async fn on_error(&mut self, request_id: Option<Value>, message: String) -> Step {
        if self.mode == Some(Mode::StarVla) {
            tracing::info!("request error: {message}");
            let reply = Value::map([
                ("status", Value::Str("error".into())),
                ("ok", Value::Bool(false)),
                ("type", Value::Str("error".into())),
                ("request_id", request_id.unwrap_or(Value::Nil)),
                ("error", Value::map([("message", Value::Str(message))])),
            ]);
            if self.send(Message::binary(msgpack::encode(&reply))).await {
                Step::Continue
            } else {
                Step::Close
            }
        } else {
            Step::Fatal(message)
        }
    }

    async fn on_binary(&mut self, bytes: &[u8]) -> Step {
        let start = Instant::now();
        let value = match msgpack::decode(bytes) {
            Ok(v) => v,
            Err(e) => return self.on_error(None, format!("malformed request: {e}")).await,
        };
        if self.mode.is_none() {
            let starvla = matches!(
                value.get("type").and_then(Value::as_str),
                Some("infer" | "ping")
            );
            self.mode = Some(if starvla { Mode::StarVla } else { Mode::OpenPi });
        }
        match self.mode {
            Some(Mode::StarVla) => self.on_starvla(value, start).await,
            _ => self.on_openpi(value, start).await,
        }
    }

    async fn on_openpi(&mut self, value: Value, start: Instant) -> Step {
        let obs = match self.shared.cfg.schema.parse_openpi(&value) {
            Ok(o) => o,
            Err(e) => return Step::Fatal(format!("invalid observation: {e}")),
        };
        let (chunks, policy_ms) = match self.infer(vec![obs]).await {
            Ok(x) => x,
            Err(Interrupt::Gone) => return Step::Close,
            Err(Interrupt::Shutdown) => return Step::Shutdown,
            Err(Interrupt::Protocol(e)) => return Step::Fatal(e),
            Err(Interrupt::Timeout) => return Step::Fatal(self.timeout_msg()),
        };
        let chunk = &chunks[0];
        let actions = match NdArray::from_f32(vec![chunk.horizon, chunk.dim], &chunk.actions) {
            Ok(a) => a,
            Err(e) => return Step::Fatal(e),
        };
        let reply = Value::map([
            ("actions", Value::NdArray(actions)),
            (
                "policy_timing",
                Value::map([("infer_ms", Value::F64(policy_ms))]),
            ),
            ("server_timing", self.server_timing(start)),
        ]);
        self.reply(reply, start).await
    }

    fn timeout_msg(&self) -> String {
        format!(
            "inference did not finish within {} s",
            self.shared.cfg.request_timeout_s
        )
    }

    fn server_timing(&self, start: Instant) -> Value {
        let mut t = vec![("infer_ms", Value::F64(start.elapsed().as_secs_f64() * 1e3))];
        if let Some(p) = self.prev_total_ms {
            t.push(("prev_total_ms", Value::F64(p)));
        }
        Value::map(t)
    }

    async fn reply(&mut self, reply: Value, start: Instant) -> Step {
        let ok = self.send(Message::binary(msgpack::encode(&reply))).await;
        self.prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
        if ok {
            Step::Continue
        } else {
            Step::Close
        }
    }

    async fn on_starvla(&mut self, value: Value, start: Instant) -> Step {
        let request_id = value.get("request_id").cloned().unwrap_or(Value::Nil);
        let kind = value.get("type").and_then(Value::as_str).map(str::to_owned);
        match kind.as_deref() {
            Some("ping") => {
                let reply = Value::map([
                    ("status", Value::Str("ok".into())),
                    ("ok", Value::Bool(true)),
                    ("type", Value::Str("pong".into())),
                    ("request_id", request_id),
                ]);
                self.reply(reply, start).await
            }
            Some("infer") => {
                let obs = match self.starvla_examples(&value) {
                    Ok(o) => o,
                    Err(e) => {
                        return self
                            .on_error(Some(request_id), format!("invalid request: {e}"))
                            .await
                    }
                };
                let (chunks, policy_ms) = match self.infer(obs).await {
                    Ok(x) => x,
                    Err(Interrupt::Gone) => return Step::Close,
                    Err(Interrupt::Shutdown) => return Step::Shutdown,
                    Err(Interrupt::Protocol(e)) => return self.on_error(Some(request_id), e).await,
                    Err(Interrupt::Timeout) => {
                        let m = self.timeout_msg();
                        return self.on_error(Some(request_id), m).await;
                    }
                };
                let (h, d) = (chunks[0].horizon, chunks[0].dim);
                if chunks.iter().any(|c| (c.horizon, c.dim) != (h, d)) {
                    let m =
                        "backend returned chunks of different shapes in one request".to_string();
                    return self.on_error(Some(request_id), m).await;
                }
                let flat: Vec<f32> = chunks
                    .iter()
                    .flat_map(|c| c.actions.iter().copied())
                    .collect();
                let actions = match NdArray::from_f32(vec![chunks.len(), h, d], &flat) {
                    Ok(a) => a,
                    Err(e) => return self.on_error(Some(request_id), e).await,
                };
                let reply = Value::map([
                    ("status", Value::Str("ok".into())),
                    ("ok", Value::Bool(true)),
                    ("type", Value::Str("inference_result".into())),
                    ("request_id", request_id),
                    ("data", Value::map([("actions", Value::NdArray(actions))])),
                    (
                        "policy_timing",
                        Value::map([("infer_ms", Value::F64(policy_ms))]),
                    ),
                    ("server_timing", self.server_timing(start)),
                ]);
                self.reply(reply, start).await
            }
            Some(other) => {
                let m = format!("unknown request type `{other}` (expected \"infer\" or \"ping\")");
                self.on_error(Some(request_id), m).await
            }
            None => {
                let m =
                    "request must be a map with a str `type` (\"infer\" or \"ping\")".to_string();
                self.on_error(Some(request_id), m).await
            }
        }
    }

    fn starvla_examples(&self, value: &Value) -> Result<Vec<Observation>, String> {
        let payload = value.get("payload").ok_or("missing key `payload`")?;
        let examples = match payload.get("examples") {
            Some(Value::Array(a)) if !a.is_empty() => a,
            Some(Value::Array(_)) => return Err("`payload.examples` is empty".into()),
            Some(v) => {
                return Err(format!(
                    "`payload.examples` must be a list, got {}",
                    v.kind()
                ))
            }
            None => return Err("missing key `payload.examples`".into()),
        };
        examples
            .iter()
            .enumerate()
            .map(|(i, ex)| {
                self.shared
                    .cfg
                    .schema
                    .parse_starvla_example(&format!("payload.examples[{i}]"), ex)
            })
            .collect()
    }

    /// Submits observations to the worker and waits for all results while still reading the
    /// socket (so pings are answered and a disconnect cancels the request).
    async fn infer(&mut self, obs: Vec<Observation>) -> Result<(Vec<ActionChunk>, f64), Interrupt> {
        let mut rxs = Vec::with_capacity(obs.len());
        for o in obs {
            let (tx, rx) = oneshot::channel();
            if self.shared.jobs.send(Job { obs: o, reply: tx }).is_err() {
                return Err(Interrupt::Protocol(
                    "inference worker is not running".into(),
                ));
            }
            rxs.push(rx);
        }
        let all = futures_util::future::join_all(rxs);
        tokio::pin!(all);
        let deadline = tokio::time::sleep(self.timeout());
        tokio::pin!(deadline);
        loop {
            tokio::select! {
                results = &mut all => {
                    let mut chunks = Vec::with_capacity(results.len());
                    let mut ms: f64 = 0.0;
                    for r in results {
                        match r {
                            Ok(Ok((c, t))) => { ms = ms.max(t); chunks.push(c); }
                            Ok(Err(e)) => return Err(Interrupt::Protocol(e)),
                            Err(_) => return Err(Interrupt::Protocol("inference worker stopped".into())),
                        }
                    }
                    return Ok((chunks, ms));
                }
                m = self.ws.next() => match m {
                    Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => {}
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return Err(Interrupt::Gone),
                    Some(Ok(m)) => {
                        if !self.queued.is_empty() {
                            return Err(Interrupt::Protocol(
                                "client sent several requests without waiting for replies".into(),
                            ));
                        }
                        self.queued.push_back(m);
                    }
                },
                _ = &mut deadline => return Err(Interrupt::Timeout),
                _ = self.stop.changed() => return Err(Interrupt::Shutdown),
            }
        }
    }
}
