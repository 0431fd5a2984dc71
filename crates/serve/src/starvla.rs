//! The starVLA protocol: `{type, request_id, payload}` envelopes on the same port. `ping` is
//! answered with `pong`; `infer` carries `payload.examples`, a list of observations answered
//! with one `[examples, horizon, dim]` array. An error is an `ok: false` reply carrying the
//! request id, and the connection stays open.

use crate::backend::ActionChunk;
use crate::msgpack::{NdArray, Value};
use crate::schema::{Observation, ObservationSchema};

/// Whether a connection's first message is a starVLA envelope (`type` "infer" or "ping").
pub fn speaks(value: &Value) -> bool {
    matches!(
        value.get("type").and_then(Value::as_str),
        Some("infer" | "ping")
    )
}

/// What a request asks for.
pub enum Request {
    Ping,
    Infer,
    /// Any other `type`.
    Unknown(String),
    /// No str `type`.
    Untyped,
}

/// The request id (Nil when absent) and kind of an envelope.
pub fn request(value: &Value) -> (Value, Request) {
    let request_id = value.get("request_id").cloned().unwrap_or(Value::Nil);
    let kind = match value.get("type").and_then(Value::as_str) {
        Some("ping") => Request::Ping,
        Some("infer") => Request::Infer,
        Some(other) => Request::Unknown(other.to_owned()),
        None => Request::Untyped,
    };
    (request_id, kind)
}

/// Why a request of this kind cannot be served (unknown or missing `type`).
pub fn unsupported(kind: &Request) -> Option<String> {
    match kind {
        Request::Ping | Request::Infer => None,
        Request::Unknown(other) => Some(format!(
            "unknown request type `{other}` (expected \"infer\" or \"ping\")"
        )),
        Request::Untyped => {
            Some("request must be a map with a str `type` (\"infer\" or \"ping\")".to_string())
        }
    }
}

pub fn pong(request_id: Value) -> Value {
    Value::map([
        ("status", Value::Str("ok".into())),
        ("ok", Value::Bool(true)),
        ("type", Value::Str("pong".into())),
        ("request_id", request_id),
    ])
}

/// The observations of an `infer` request's `payload.examples`.
pub fn examples(schema: &ObservationSchema, value: &Value) -> Result<Vec<Observation>, String> {
    parse_examples(schema, value).map_err(|e| format!("invalid request: {e}"))
}

fn parse_examples(schema: &ObservationSchema, value: &Value) -> Result<Vec<Observation>, String> {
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
        .map(|(i, ex)| schema.parse_starvla_example(&format!("payload.examples[{i}]"), ex))
        .collect()
}

/// The `[examples, horizon, dim]` array of a request's chunks (all of one shape).
pub fn actions(chunks: &[ActionChunk]) -> Result<NdArray, String> {
    let (h, d) = (chunks[0].horizon, chunks[0].dim);
    if chunks.iter().any(|c| (c.horizon, c.dim) != (h, d)) {
        return Err("backend returned chunks of different shapes in one request".to_string());
    }
    let flat: Vec<f32> = chunks
        .iter()
        .flat_map(|c| c.actions.iter().copied())
        .collect();
    NdArray::from_f32(vec![chunks.len(), h, d], &flat)
}

/// The reply to an `infer` request.
pub fn inference_result(
    request_id: Value,
    actions: NdArray,
    policy_ms: f64,
    server_timing: Value,
) -> Value {
    Value::map([
        ("status", Value::Str("ok".into())),
        ("ok", Value::Bool(true)),
        ("type", Value::Str("inference_result".into())),
        ("request_id", request_id),
        ("data", Value::map([("actions", Value::NdArray(actions))])),
        (
            "policy_timing",
            Value::map([("infer_ms", Value::F64(policy_ms))]),
        ),
        ("server_timing", server_timing),
    ])
}

/// The `ok: false` reply of a failed request.
pub fn error(request_id: Option<Value>, message: String) -> Value {
    Value::map([
        ("status", Value::Str("error".into())),
        ("ok", Value::Bool(false)),
        ("type", Value::Str("error".into())),
        ("request_id", request_id.unwrap_or(Value::Nil)),
        ("error", Value::map([("message", Value::Str(message))])),
    ])
}
