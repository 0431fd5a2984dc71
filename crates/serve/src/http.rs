//! The HTTP side of a connection: the request head read (bounded in size and time), `GET
//! /healthz` answered `200 OK`, the API key checked (`Authorization: Api-Key <key>`, else 401),
//! anything but a websocket upgrade refused (400 / 426), and the upgrade answered and handed to
//! a websocket [`Session`].

use crate::session::{Session, Shared};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::handshake::derive_accept_key;
use tokio_tungstenite::tungstenite::protocol::{Role, WebSocketConfig};
use tokio_tungstenite::WebSocketStream;

const MAX_HEAD_BYTES: usize = 16 * 1024;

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

pub async fn handle_tcp(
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

struct SessionGuard(Arc<AtomicUsize>);

impl Drop for SessionGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}
