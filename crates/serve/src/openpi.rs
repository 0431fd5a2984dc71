//! The openpi protocol (`openpi-client==0.1.2`): one msgpack observation map per binary frame
//! in, one `{actions, policy_timing, server_timing}` map out. Any error ends the connection: its
//! message as a text frame, then close code 1011.

use crate::backend::ActionChunk;
use crate::msgpack::{NdArray, Value};
use crate::schema::{Observation, ObservationSchema};

/// The observation of a request.
pub fn observation(schema: &ObservationSchema, value: &Value) -> Result<Observation, String> {
    schema
        .parse_openpi(value)
        .map_err(|e| format!("invalid observation: {e}"))
}

/// The `[horizon, dim]` array of a chunk.
pub fn actions(chunk: &ActionChunk) -> Result<NdArray, String> {
    NdArray::from_f32(vec![chunk.horizon, chunk.dim], &chunk.actions)
}

/// The reply: the actions, the backend's inference time, the server's timing.
pub fn reply(actions: NdArray, policy_ms: f64, server_timing: Value) -> Value {
    Value::map([
        ("actions", Value::NdArray(actions)),
        (
            "policy_timing",
            Value::map([("infer_ms", Value::F64(policy_ms))]),
        ),
        ("server_timing", server_timing),
    ])
}
