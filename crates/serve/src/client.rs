//! A blocking openpi websocket client: what `openpi_client.WebsocketClientPolicy` does, for Rust
//! callers (the embedded benchmark's evaluator, the load benchmark). Connect, read the metadata
//! frame, then one msgpack observation out / one action map back per call; a text frame is the
//! server's error message.

use std::io::ErrorKind;
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

use tungstenite::client::IntoClientRequest;
use tungstenite::error::Error as WsError;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use crate::msgpack::{self, Value};

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot connect to {url}: {message}")]
    Connect { url: String, message: String },
    #[error("websocket error talking to {url}: {message}")]
    Transport { url: String, message: String },
    /// The server answered with a text frame (openpi's error report).
    #[error("the policy server reported an error: {0}")]
    Server(String),
    #[error("unexpected reply from {url}: {message}")]
    Reply { url: String, message: String },
}

/// One predicted chunk as received: `horizon × dim` row-major f32.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplyActions {
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub dim: usize,
}

impl ReplyActions {
    pub fn rows(&self) -> impl Iterator<Item = &[f32]> {
        self.actions.chunks(self.dim.max(1))
    }
}

pub struct Client {
    ws: WebSocket<TcpStream>,
    metadata: Value,
    url: String,
}

/// `ws://host:port[/path]`, or a bare `host:port`.
fn normalize_url(url: &str) -> Result<String, String> {
    let url = url.trim();
    if url.starts_with("wss://") {
        return Err("wss:// (TLS) is not supported; use ws://".into());
    }
    if url.starts_with("ws://") {
        Ok(url.to_owned())
    } else if url.contains("://") {
        Err(format!("`{url}` is not a ws:// URL"))
    } else {
        Ok(format!("ws://{url}"))
    }
}

impl Client {
    /// Connects (TCP connect limited by `timeout`; each later read/write too) and reads the
    /// metadata frame. `api_key` is sent as `Authorization: Api-Key <key>`.
    pub fn connect(
        url: &str,
        api_key: Option<&str>,
        timeout: Duration,
    ) -> Result<Client, ClientError> {
        let connect_err = |message: String| ClientError::Connect {
            url: url.to_owned(),
            message,
        };
        let url = normalize_url(url).map_err(connect_err)?;
        let mut req = url
            .as_str()
            .into_client_request()
            .map_err(|e| connect_err(e.to_string()))?;
        if let Some(k) = api_key {
            let v = format!("Api-Key {k}")
                .parse()
                .map_err(|_| connect_err("the API key is not a valid header value".into()))?;
            req.headers_mut().insert("Authorization", v);
        }
        let host = req.uri().host().unwrap_or("").to_owned();
        let port = req.uri().port_u16().unwrap_or(80);
        let addrs: Vec<_> = (host.trim_matches(['[', ']']), port)
            .to_socket_addrs()
            .map_err(|e| connect_err(format!("resolving {host}:{port}: {e}")))?
            .collect();
        let mut last = format!("{host}:{port} resolves to no address");
        let mut tcp = None;
        for a in &addrs {
            match TcpStream::connect_timeout(a, timeout) {
                Ok(s) => {
                    tcp = Some(s);
                    break;
                }
                Err(e) => last = e.to_string(),
            }
        }
        let tcp = tcp.ok_or_else(|| connect_err(last))?;
        let io = |e: std::io::Error| connect_err(e.to_string());
        tcp.set_nodelay(true).map_err(io)?;
        tcp.set_read_timeout(Some(timeout)).map_err(io)?;
        tcp.set_write_timeout(Some(timeout)).map_err(io)?;
        // like openpi's client: no size limit on replies
        let cfg = WebSocketConfig::default()
            .max_message_size(None)
            .max_frame_size(None);
        let (ws, _response) = tungstenite::client::client_with_config(req, tcp, Some(cfg))
            .map_err(|e| connect_err(format!("websocket handshake failed: {e}")))?;
        let mut client = Client {
            ws,
            metadata: Value::Nil,
            url,
        };
        client.metadata = client.receive()?;
        Ok(client)
    }

    /// The map the server sent on connect.
    pub fn metadata(&self) -> &Value {
        &self.metadata
    }

    /// Sends one observation (a msgpack map, e.g. from `ObservationSchema::to_openpi`) and
    /// returns the decoded reply map.
    pub fn infer(&mut self, observation: &Value) -> Result<Value, ClientError> {
        let frame = Message::binary(msgpack::encode(observation));
        self.ws.send(frame).map_err(|e| self.transport(e))?;
        self.receive()
    }

    /// Closes the connection politely (errors ignored: the server may already be gone).
    pub fn close(mut self) {
        let _ = self.ws.close(None);
        while self.ws.read().is_ok() {}
    }

    fn receive(&mut self) -> Result<Value, ClientError> {
        loop {
            let msg = self.ws.read().map_err(|e| self.transport(e))?;
            match msg {
                Message::Binary(b) => {
                    return msgpack::decode(&b).map_err(|e| self.reply(e.to_string()))
                }
                Message::Text(t) => return Err(ClientError::Server(t.to_string())),
                Message::Close(frame) => {
                    let why = frame
                        .map(|f| format!(" (code {}, {})", u16::from(f.code), f.reason))
                        .unwrap_or_default();
                    return Err(self.reply(format!("the server closed the connection{why}")));
                }
                // tungstenite queues the pong itself
                Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => {}
            }
        }
    }

    fn transport(&self, e: WsError) -> ClientError {
        let message = match e {
            WsError::Io(io) if matches!(io.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                "timed out waiting for the server".to_owned()
            }
            other => other.to_string(),
        };
        ClientError::Transport {
            url: self.url.clone(),
            message,
        }
    }

    fn reply(&self, message: String) -> ClientError {
        ClientError::Reply {
            url: self.url.clone(),
            message,
        }
    }

    /// The `actions` of an openpi reply: a 2-D numeric ndarray (horizon, dim).
    pub fn actions(&self, reply: &Value) -> Result<ReplyActions, ClientError> {
        let a = match reply.get("actions") {
            Some(Value::NdArray(a)) => a,
            Some(v) => {
                return Err(self.reply(format!("`actions` is a {}, not an ndarray", v.kind())))
            }
            None => return Err(self.reply("the reply has no `actions`".into())),
        };
        let (horizon, dim) = match a.shape() {
            [h, d] if *h > 0 && *d > 0 => (*h, *d),
            s => {
                return Err(self.reply(format!(
                    "`actions` has shape {s:?}, expected (horizon, dim)"
                )))
            }
        };
        if !(a.dtype().is_float()) {
            return Err(self.reply(format!("`actions` has dtype {}", a.dtype().numpy_str())));
        }
        let actions = a.as_f32_vec();
        if let Some(i) = actions.iter().position(|v| !v.is_finite()) {
            return Err(self.reply(format!("`actions` value {i} is {}", actions[i])));
        }
        Ok(ReplyActions {
            actions,
            horizon,
            dim,
        })
    }
}

/// A number from the metadata map (e.g. `action_chunk_size`).
pub fn metadata_usize(meta: &Value, key: &str) -> Option<usize> {
    meta.get(key)
        .and_then(Value::as_f64)
        .filter(|v| *v >= 0.0 && v.fract() == 0.0)
        .map(|v| v as usize)
}

#[cfg(test)]
mod tests {
    use super::normalize_url;

    #[test]
    fn urls() {
        assert_eq!(
            normalize_url("127.0.0.1:8000").unwrap(),
            "ws://127.0.0.1:8000"
        );
        assert_eq!(normalize_url(" ws://h:1/x ").unwrap(), "ws://h:1/x");
        assert!(normalize_url("wss://h:1").unwrap_err().contains("TLS"));
        assert!(normalize_url("http://h:1")
            .unwrap_err()
            .contains("not a ws://"));
    }
}
