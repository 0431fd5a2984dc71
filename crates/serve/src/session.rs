//! One websocket connection: the policy metadata first, then request after request — each
//! decoded, handed to the protocol the connection speaks ([`crate::openpi`], or
//! [`crate::starvla`], chosen per connection under [`Protocol::Auto`] from its first message),
//! inferred through the batcher while the socket is still read (pings answered, a disconnect
//! cancels), and answered; and the connection's closing (1000, 1001 on shutdown, 1011 after an
//! openpi error).

use crate::backend::{ActionChunk, PolicyBackend, SessionState};
use crate::batcher::Job;
use crate::config::{Protocol, ServerConfig};
use crate::msgpack::{self, Value};
use crate::openpi;
use crate::schema::Observation;
use crate::starvla::{self, Request};
use futures_util::{SinkExt, StreamExt};
use std::collections::VecDeque;
use std::sync::atomic::AtomicUsize;
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::{oneshot, watch};
use tokio_tungstenite::tungstenite::error::Error as WsError;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::CloseFrame;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

/// What every connection of a server shares.
pub struct Shared {
    pub cfg: ServerConfig,
    /// The backend's metadata, msgpack-encoded: the first frame of every connection.
    pub metadata: Vec<u8>,
    /// Makes each connection's backend state.
    pub backend: Arc<dyn PolicyBackend>,
    pub jobs: mpsc::Sender<Job>,
    /// Open websocket sessions: the batcher waits for at most this many requests per batch.
    pub sessions: Arc<AtomicUsize>,
}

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

pub struct Session {
    ws: WebSocketStream<TcpStream>,
    shared: Arc<Shared>,
    stop: watch::Receiver<bool>,
    mode: Option<Mode>,
    /// A message that arrived while a reply was pending (handled next).
    queued: VecDeque<Message>,
    prev_total_ms: Option<f64>,
    /// The backend's state for this connection (e.g. its sampling generator).
    state: SessionState,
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
    pub fn new(
        ws: WebSocketStream<TcpStream>,
        shared: Arc<Shared>,
        stop: watch::Receiver<bool>,
    ) -> Self {
        let mode = match shared.cfg.protocol {
            Protocol::Auto => None,
            Protocol::OpenPi => Some(Mode::OpenPi),
            Protocol::StarVla => Some(Mode::StarVla),
        };
        let state = shared.backend.open_session();
        Session {
            ws,
            shared,
            stop,
            mode,
            queued: VecDeque::new(),
            prev_total_ms: None,
            state,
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

    pub async fn run(mut self) {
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
            let reply = starvla::error(request_id, message);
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
            let starvla = starvla::speaks(&value);
            self.mode = Some(if starvla { Mode::StarVla } else { Mode::OpenPi });
        }
        match self.mode {
            Some(Mode::StarVla) => self.on_starvla(value, start).await,
            _ => self.on_openpi(value, start).await,
        }
    }

    async fn on_openpi(&mut self, value: Value, start: Instant) -> Step {
        let obs = match openpi::observation(&self.shared.cfg.schema, &value) {
            Ok(o) => o,
            Err(e) => return Step::Fatal(e),
        };
        let (chunks, policy_ms) = match self.infer(vec![obs]).await {
            Ok(x) => x,
            Err(Interrupt::Gone) => return Step::Close,
            Err(Interrupt::Shutdown) => return Step::Shutdown,
            Err(Interrupt::Protocol(e)) => return Step::Fatal(e),
            Err(Interrupt::Timeout) => return Step::Fatal(self.timeout_msg()),
        };
        let actions = match openpi::actions(&chunks[0]) {
            Ok(a) => a,
            Err(e) => return Step::Fatal(e),
        };
        let reply = openpi::reply(actions, policy_ms, self.server_timing(start));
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
        let (request_id, kind) = starvla::request(&value);
        if let Some(m) = starvla::unsupported(&kind) {
            return self.on_error(Some(request_id), m).await;
        }
        if let Request::Ping = kind {
            return self.reply(starvla::pong(request_id), start).await;
        }
        let obs = match starvla::examples(&self.shared.cfg.schema, &value) {
            Ok(o) => o,
            Err(e) => return self.on_error(Some(request_id), e).await,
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
        let actions = match starvla::actions(&chunks) {
            Ok(a) => a,
            Err(e) => return self.on_error(Some(request_id), e).await,
        };
        let reply =
            starvla::inference_result(request_id, actions, policy_ms, self.server_timing(start));
        self.reply(reply, start).await
    }

    /// Submits observations to the worker and waits for all results while still reading the
    /// socket (so pings are answered and a disconnect cancels the request).
    async fn infer(&mut self, obs: Vec<Observation>) -> Result<(Vec<ActionChunk>, f64), Interrupt> {
        let mut rxs = Vec::with_capacity(obs.len());
        for o in obs {
            let (tx, rx) = oneshot::channel();
            let job = Job {
                obs: o,
                session: self.state.clone(),
                reply: tx,
            };
            if self.shared.jobs.send(job).is_err() {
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
