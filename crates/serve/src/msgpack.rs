//! A small, panic-free msgpack codec with openpi's numpy extension.
//!
//! openpi (`openpi_client/msgpack_numpy.py`) packs a numpy array as a map whose keys are msgpack
//! **bin** strings: `{b"__ndarray__": True, b"data": <bin, C order>, b"dtype": "<f4", b"shape":
//! [..]}`, and a numpy scalar as `{b"__npgeneric__": True, b"data": <item>, b"dtype": "<f4"}`.
//! Decoding turns those maps into [`Value::NdArray`] (scalars into plain numbers); encoding writes
//! [`Value::NdArray`] back in the same form so `msgpack_numpy.unpackb` rebuilds a numpy array.
//! The decoder never panics and never allocates more than the input could describe.

use std::fmt;

/// Maximum nesting depth of arrays/maps accepted by the decoder.
pub const MAX_DEPTH: usize = 64;

/// Errors from decoding msgpack or reading an ndarray. `path` names where in the message it
/// happened (`observation/image`, `payload.examples[0].image[1]`, …), empty at top level.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct DecodeError {
    pub path: String,
    pub message: String,
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() {
            write!(f, "msgpack: {}", self.message)
        } else {
            write!(f, "msgpack at `{}`: {}", self.path, self.message)
        }
    }
}

/// Element type of an [`NdArray`], parsed from a numpy dtype string (`"<f4"`, `"|u1"`, …).
/// Only little-endian (or byte-sized) layouts are accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F16,
    F32,
    F64,
}

impl DType {
    /// Bytes per element.
    pub fn itemsize(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 | DType::F16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }

    /// The numpy `dtype.str` spelling.
    pub fn numpy_str(self) -> &'static str {
        match self {
            DType::Bool => "|b1",
            DType::U8 => "|u1",
            DType::I8 => "|i1",
            DType::U16 => "<u2",
            DType::I16 => "<i2",
            DType::U32 => "<u4",
            DType::I32 => "<i4",
            DType::U64 => "<u8",
            DType::I64 => "<i8",
            DType::F16 => "<f2",
            DType::F32 => "<f4",
            DType::F64 => "<f8",
        }
    }

    /// Parses a numpy dtype string. Accepts `<`, `|`, `=` or no byte-order prefix; rejects `>`.
    pub fn parse(s: &str) -> Result<DType, String> {
        let body = match s.as_bytes().first() {
            Some(b'<') | Some(b'|') | Some(b'=') => &s[1..],
            Some(b'>') => {
                // Big-endian is fine for single-byte types only.
                let b = &s[1..];
                if !matches!(b, "b1" | "u1" | "i1") {
                    return Err(format!("big-endian dtype `{s}` is not supported"));
                }
                b
            }
            _ => s,
        };
        Ok(match body {
            "b1" | "?" => DType::Bool,
            "u1" | "B" => DType::U8,
            "i1" | "b" => DType::I8,
            "u2" => DType::U16,
            "i2" => DType::I16,
            "u4" => DType::U32,
            "i4" => DType::I32,
            "u8" => DType::U64,
            "i8" => DType::I64,
            "f2" | "e" => DType::F16,
            "f4" | "f" => DType::F32,
            "f8" | "d" => DType::F64,
            _ => return Err(format!("unsupported dtype `{s}`")),
        })
    }

    pub fn is_float(self) -> bool {
        matches!(self, DType::F16 | DType::F32 | DType::F64)
    }
}

/// A numpy array: element type, shape and raw little-endian C-order bytes.
/// Invariant (checked by [`NdArray::new`]): `data.len() == product(shape) * itemsize`.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    dtype: DType,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl NdArray {
    /// Builds an array, checking that the byte length matches shape and dtype.
    pub fn new(dtype: DType, shape: Vec<usize>, data: Vec<u8>) -> Result<NdArray, String> {
        let numel = checked_numel(&shape)
            .ok_or_else(|| format!("shape {shape:?} overflows the element count"))?;
        let need = numel
            .checked_mul(dtype.itemsize())
            .ok_or_else(|| format!("shape {shape:?} overflows the byte count"))?;
        if data.len() != need {
            return Err(format!(
                "ndarray data is {} bytes but shape {shape:?} with dtype {} needs {need}",
                data.len(),
                dtype.numpy_str()
            ));
        }
        Ok(NdArray { dtype, shape, data })
    }

    /// A float32 array from values; `values.len()` must equal the shape's product.
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Result<NdArray, String> {
        let mut data = Vec::with_capacity(values.len() * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        NdArray::new(DType::F32, shape, data)
    }

    /// A uint8 array (e.g. an HWC image).
    pub fn from_u8(shape: Vec<usize>, values: Vec<u8>) -> Result<NdArray, String> {
        NdArray::new(DType::U8, shape, values)
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Raw little-endian bytes in C order.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    pub fn numel(&self) -> usize {
        self.data.len() / self.dtype.itemsize()
    }

    /// The bytes of a `uint8` array; error for any other dtype.
    pub fn as_u8(&self) -> Result<&[u8], String> {
        if self.dtype == DType::U8 {
            Ok(&self.data)
        } else {
            Err(format!(
                "expected dtype |u1 (uint8), got {}",
                self.dtype.numpy_str()
            ))
        }
    }

    /// All elements converted to f32 (any numeric or bool dtype).
    pub fn as_f32_vec(&self) -> Vec<f32> {
        self.as_f64_vec().into_iter().map(|v| v as f32).collect()
    }

    /// All elements converted to f64 (any numeric or bool dtype).
    pub fn as_f64_vec(&self) -> Vec<f64> {
        let d = &self.data;
        let n = self.dtype.itemsize();
        d.chunks_exact(n)
            .map(|c| match self.dtype {
                DType::Bool => f64::from(u8::from(c[0] != 0)),
                DType::U8 => f64::from(c[0]),
                DType::I8 => f64::from(c[0] as i8),
                DType::U16 => f64::from(u16::from_le_bytes([c[0], c[1]])),
                DType::I16 => f64::from(i16::from_le_bytes([c[0], c[1]])),
                DType::F16 => f64::from(f16_to_f32(u16::from_le_bytes([c[0], c[1]]))),
                DType::U32 => f64::from(u32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                DType::I32 => f64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                DType::F32 => f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                DType::U64 => u64::from_le_bytes(arr8(c)) as f64,
                DType::I64 => i64::from_le_bytes(arr8(c)) as f64,
                DType::F64 => f64::from_le_bytes(arr8(c)),
            })
            .collect()
    }
}

fn arr8(c: &[u8]) -> [u8; 8] {
    let mut a = [0u8; 8];
    a.copy_from_slice(&c[..8]);
    a
}

fn checked_numel(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

/// IEEE half → single.
fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = u32::from((h >> 10) & 0x1f);
    let mant = u32::from(h & 0x3ff);
    let bits = if exp == 0 {
        if mant == 0 {
            sign
        } else {
            // Subnormal: value = mant * 2^-24.
            let v = mant as f32 * f32::from_bits(0x3380_0000); // 2^-24
            return if sign != 0 { -v } else { v };
        }
    } else if exp == 0x1f {
        sign | 0x7f80_0000 | (mant << 13)
    } else {
        sign | ((exp + 112) << 23) | (mant << 13)
    };
    f32::from_bits(bits)
}

/// A decoded msgpack value. Integers keep their sign class; numpy arrays are [`Value::NdArray`].
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    Int(i64),
    UInt(u64),
    F32(f32),
    F64(f64),
    Str(String),
    Bin(Vec<u8>),
    Array(Vec<Value>),
    /// Key order is preserved.
    Map(Vec<(Value, Value)>),
    Ext(i8, Vec<u8>),
    NdArray(NdArray),
}

impl Value {
    /// A map from `(str key, value)` pairs.
    pub fn map<K: Into<String>>(entries: impl IntoIterator<Item = (K, Value)>) -> Value {
        Value::Map(
            entries
                .into_iter()
                .map(|(k, v)| (Value::Str(k.into()), v))
                .collect(),
        )
    }

    /// Looks up a key given as str **or** bin (numpy-extension maps use bin keys).
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(m) => m
                .iter()
                .find(|(k, _)| k.key_str() == Some(key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// The key as text: a str, or a bin holding UTF-8.
    pub fn key_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            Value::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// Any number (or bool) as f64.
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Int(i) => Some(i as f64),
            Value::UInt(u) => Some(u as f64),
            Value::F32(f) => Some(f64::from(f)),
            Value::F64(f) => Some(f),
            _ => None,
        }
    }

    /// A short name of the variant for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::UInt(_) => "int",
            Value::F32(_) | Value::F64(_) => "float",
            Value::Str(_) => "str",
            Value::Bin(_) => "bytes",
            Value::Array(_) => "list",
            Value::Map(_) => "map",
            Value::Ext(..) => "ext",
            Value::NdArray(_) => "ndarray",
        }
    }

    /// Converts JSON (e.g. backend metadata) to msgpack; integers stay integers.
    pub fn from_json(j: &serde_json::Value) -> Value {
        match j {
            serde_json::Value::Null => Value::Nil,
            serde_json::Value::Bool(b) => Value::Bool(*b),
            serde_json::Value::Number(n) => {
                if let Some(u) = n.as_u64() {
                    Value::UInt(u)
                } else if let Some(i) = n.as_i64() {
                    Value::Int(i)
                } else {
                    Value::F64(n.as_f64().unwrap_or(f64::NAN))
                }
            }
            serde_json::Value::String(s) => Value::Str(s.clone()),
            serde_json::Value::Array(a) => Value::Array(a.iter().map(Value::from_json).collect()),
            serde_json::Value::Object(o) => Value::Map(
                o.iter()
                    .map(|(k, v)| (Value::Str(k.clone()), Value::from_json(v)))
                    .collect(),
            ),
        }
    }
}

// ----------------------------------------------------------------------------------------------
// Decoding
// ----------------------------------------------------------------------------------------------

/// Decodes exactly one msgpack value from `bytes` (trailing bytes are an error).
pub fn decode(bytes: &[u8]) -> Result<Value, DecodeError> {
    let mut d = Decoder {
        buf: bytes,
        pos: 0,
        path: Vec::new(),
    };
    let v = d.value(0)?;
    if d.pos != bytes.len() {
        return Err(d.err(format!(
            "{} trailing bytes after the value",
            bytes.len() - d.pos
        )));
    }
    Ok(v)
}

struct Decoder<'a> {
    buf: &'a [u8],
    pos: usize,
    path: Vec<String>,
}

impl<'a> Decoder<'a> {
    fn path_string(&self) -> String {
        let mut s = String::new();
        for p in &self.path {
            if p.starts_with('[') || s.is_empty() {
                s.push_str(p);
            } else {
                s.push('.');
                s.push_str(p);
            }
        }
        s
    }

    fn err(&self, message: impl Into<String>) -> DecodeError {
        DecodeError {
            path: self.path_string(),
            message: message.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        match end {
            Some(end) => {
                let s = &self.buf[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(self.err(format!(
                "truncated input: need {n} bytes at offset {}, {} left",
                self.pos,
                self.buf.len() - self.pos
            ))),
        }
    }

    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take(1)?[0])
    }
    fn be_u16(&mut self) -> Result<u16, DecodeError> {
        let b = self.take(2)?;
        Ok(u16::from_be_bytes([b[0], b[1]]))
    }
    fn be_u32(&mut self) -> Result<u32, DecodeError> {
        let b = self.take(4)?;
        Ok(u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn be_u64(&mut self) -> Result<u64, DecodeError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_be_bytes(a))
    }

    fn len_prefixed(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        self.take(n)
    }

    fn string(&mut self, n: usize) -> Result<Value, DecodeError> {
        let b = self.len_prefixed(n)?;
        match std::str::from_utf8(b) {
            Ok(s) => Ok(Value::Str(s.to_owned())),
            Err(_) => Err(self.err("str is not valid UTF-8")),
        }
    }

    fn ext(&mut self, n: usize) -> Result<Value, DecodeError> {
        let t = self.u8()? as i8;
        let b = self.take(n)?;
        Ok(Value::Ext(t, b.to_vec()))
    }

    /// Every element takes at least one byte: refuse counts larger than what is left, so a
    /// forged header cannot make us allocate.
    fn check_count(&self, count: usize, per_item: usize) -> Result<(), DecodeError> {
        let left = self.buf.len() - self.pos;
        if count.saturating_mul(per_item) > left {
            return Err(self.err(format!(
                "container claims {count} elements but only {left} bytes are left"
            )));
        }
        Ok(())
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value, DecodeError> {
        self.check_count(n, 1)?;
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            self.path.push(format!("[{i}]"));
            let v = self.value(depth + 1)?;
            self.path.pop();
            out.push(v);
        }
        Ok(Value::Array(out))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value, DecodeError> {
        self.check_count(n, 2)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            let name = match k.key_str() {
                Some(s) => s.to_owned(),
                None => format!("<{} key>", k.kind()),
            };
            self.path.push(name);
            let v = self.value(depth + 1)?;
            self.path.pop();
            out.push((k, v));
        }
        let m = Value::Map(out);
        self.numpy_extension(m)
    }

    /// Turns openpi's `__ndarray__` / `__npgeneric__` maps into typed values.
    fn numpy_extension(&self, m: Value) -> Result<Value, DecodeError> {
        if m.get("__ndarray__").is_some() {
            let dtype = m
                .get("dtype")
                .and_then(Value::key_str)
                .ok_or_else(|| self.err("ndarray without a str `dtype`"))?;
            let dtype = DType::parse(dtype).map_err(|e| self.err(e))?;
            let shape = match m.get("shape") {
                Some(Value::Array(a)) => a
                    .iter()
                    .map(|d| match d {
                        Value::UInt(u) => usize::try_from(*u).ok(),
                        Value::Int(i) => usize::try_from(*i).ok(),
                        _ => None,
                    })
                    .collect::<Option<Vec<usize>>>()
                    .ok_or_else(|| {
                        self.err("ndarray `shape` must be a list of non-negative ints")
                    })?,
                _ => return Err(self.err("ndarray without a list `shape`")),
            };
            let data = match m.get("data") {
                Some(Value::Bin(b)) => b.clone(),
                _ => return Err(self.err("ndarray without bytes `data`")),
            };
            return NdArray::new(dtype, shape, data)
                .map(Value::NdArray)
                .map_err(|e| self.err(e));
        }
        if m.get("__npgeneric__").is_some() {
            let dtype = m
                .get("dtype")
                .and_then(Value::key_str)
                .ok_or_else(|| self.err("numpy scalar without a str `dtype`"))?;
            let dtype = DType::parse(dtype).map_err(|e| self.err(e))?;
            let data = m
                .get("data")
                .ok_or_else(|| self.err("numpy scalar without `data`"))?;
            return Ok(match (dtype, data) {
                (DType::Bool, Value::Bool(b)) => Value::Bool(*b),
                (_, v @ (Value::Int(_) | Value::UInt(_) | Value::F32(_) | Value::F64(_))) => {
                    if dtype.is_float() {
                        Value::F64(v.as_f64().unwrap_or(f64::NAN))
                    } else {
                        v.clone()
                    }
                }
                _ => return Err(self.err("numpy scalar `data` is not a number")),
            });
        }
        Ok(m)
    }

    fn value(&mut self, depth: usize) -> Result<Value, DecodeError> {
        if depth > MAX_DEPTH {
            return Err(self.err(format!("nesting deeper than {MAX_DEPTH}")));
        }
        let b = self.u8()?;
        Ok(match b {
            0x00..=0x7f => Value::UInt(u64::from(b)),
            0x80..=0x8f => return self.map(usize::from(b & 0x0f), depth),
            0x90..=0x9f => return self.array(usize::from(b & 0x0f), depth),
            0xa0..=0xbf => return self.string(usize::from(b & 0x1f)),
            0xc0 => Value::Nil,
            0xc1 => return Err(self.err("reserved byte 0xc1")),
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xc4 => {
                let n = usize::from(self.u8()?);
                Value::Bin(self.len_prefixed(n)?.to_vec())
            }
            0xc5 => {
                let n = usize::from(self.be_u16()?);
                Value::Bin(self.len_prefixed(n)?.to_vec())
            }
            0xc6 => {
                let n = self.be_u32()? as usize;
                Value::Bin(self.len_prefixed(n)?.to_vec())
            }
            0xc7 => {
                let n = usize::from(self.u8()?);
                return self.ext(n);
            }
            0xc8 => {
                let n = usize::from(self.be_u16()?);
                return self.ext(n);
            }
            0xc9 => {
                let n = self.be_u32()? as usize;
                return self.ext(n);
            }
            0xca => Value::F32(f32::from_bits(self.be_u32()?)),
            0xcb => Value::F64(f64::from_bits(self.be_u64()?)),
            0xcc => Value::UInt(u64::from(self.u8()?)),
            0xcd => Value::UInt(u64::from(self.be_u16()?)),
            0xce => Value::UInt(u64::from(self.be_u32()?)),
            0xcf => Value::UInt(self.be_u64()?),
            0xd0 => Value::Int(i64::from(self.u8()? as i8)),
            0xd1 => Value::Int(i64::from(self.be_u16()? as i16)),
            0xd2 => Value::Int(i64::from(self.be_u32()? as i32)),
            0xd3 => Value::Int(self.be_u64()? as i64),
            0xd4 => return self.ext(1),
            0xd5 => return self.ext(2),
            0xd6 => return self.ext(4),
            0xd7 => return self.ext(8),
            0xd8 => return self.ext(16),
            0xd9 => {
                let n = usize::from(self.u8()?);
                return self.string(n);
            }
            0xda => {
                let n = usize::from(self.be_u16()?);
                return self.string(n);
            }
            0xdb => {
                let n = self.be_u32()? as usize;
                return self.string(n);
            }
            0xdc => {
                let n = usize::from(self.be_u16()?);
                return self.array(n, depth);
            }
            0xdd => {
                let n = self.be_u32()? as usize;
                return self.array(n, depth);
            }
            0xde => {
                let n = usize::from(self.be_u16()?);
                return self.map(n, depth);
            }
            0xdf => {
                let n = self.be_u32()? as usize;
                return self.map(n, depth);
            }
            0xe0..=0xff => Value::Int(i64::from(b as i8)),
        })
    }
}

// ----------------------------------------------------------------------------------------------
// Encoding
// ----------------------------------------------------------------------------------------------

/// Encodes a value; [`Value::NdArray`] becomes openpi's bin-keyed `__ndarray__` map.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    encode_into(v, &mut out);
    out
}

pub fn encode_into(v: &Value, out: &mut Vec<u8>) {
    match v {
        Value::Nil => out.push(0xc0),
        Value::Bool(b) => out.push(if *b { 0xc3 } else { 0xc2 }),
        Value::UInt(u) => write_uint(*u, out),
        Value::Int(i) => {
            if *i >= 0 {
                write_uint(*i as u64, out)
            } else {
                write_negative(*i, out)
            }
        }
        Value::F32(f) => {
            out.push(0xca);
            out.extend_from_slice(&f.to_bits().to_be_bytes());
        }
        Value::F64(f) => {
            out.push(0xcb);
            out.extend_from_slice(&f.to_bits().to_be_bytes());
        }
        Value::Str(s) => write_str(s, out),
        Value::Bin(b) => write_bin(b, out),
        Value::Array(a) => {
            write_header(a.len(), 0x90, 0xdc, 0xdd, out);
            for x in a {
                encode_into(x, out);
            }
        }
        Value::Map(m) => {
            write_header(m.len(), 0x80, 0xde, 0xdf, out);
            for (k, x) in m {
                encode_into(k, out);
                encode_into(x, out);
            }
        }
        Value::Ext(t, data) => {
            let n = data.len();
            match n {
                1 => out.push(0xd4),
                2 => out.push(0xd5),
                4 => out.push(0xd6),
                8 => out.push(0xd7),
                16 => out.push(0xd8),
                _ if n <= 0xff => out.extend_from_slice(&[0xc7, n as u8]),
                _ if n <= 0xffff => {
                    out.push(0xc8);
                    out.extend_from_slice(&(n as u16).to_be_bytes());
                }
                _ => {
                    out.push(0xc9);
                    out.extend_from_slice(&(n as u32).to_be_bytes());
                }
            }
            out.push(*t as u8);
            out.extend_from_slice(data);
        }
        Value::NdArray(a) => {
            out.push(0x84);
            write_bin(b"__ndarray__", out);
            out.push(0xc3);
            write_bin(b"data", out);
            write_bin(&a.data, out);
            write_bin(b"dtype", out);
            write_str(a.dtype.numpy_str(), out);
            write_bin(b"shape", out);
            write_header(a.shape.len(), 0x90, 0xdc, 0xdd, out);
            for &d in &a.shape {
                write_uint(d as u64, out);
            }
        }
    }
}

fn write_header(n: usize, fix: u8, m16: u8, m32: u8, out: &mut Vec<u8>) {
    if n < 16 {
        out.push(fix | n as u8);
    } else if n <= 0xffff {
        out.push(m16);
        out.extend_from_slice(&(n as u16).to_be_bytes());
    } else {
        out.push(m32);
        out.extend_from_slice(&(n as u32).to_be_bytes());
    }
}

fn write_uint(u: u64, out: &mut Vec<u8>) {
    if u < 0x80 {
        out.push(u as u8);
    } else if u <= 0xff {
        out.extend_from_slice(&[0xcc, u as u8]);
    } else if u <= 0xffff {
        out.push(0xcd);
        out.extend_from_slice(&(u as u16).to_be_bytes());
    } else if u <= 0xffff_ffff {
        out.push(0xce);
        out.extend_from_slice(&(u as u32).to_be_bytes());
    } else {
        out.push(0xcf);
        out.extend_from_slice(&u.to_be_bytes());
    }
}

fn write_negative(i: i64, out: &mut Vec<u8>) {
    if i >= -32 {
        out.push(i as i8 as u8);
    } else if i >= i64::from(i8::MIN) {
        out.extend_from_slice(&[0xd0, i as i8 as u8]);
    } else if i >= i64::from(i16::MIN) {
        out.push(0xd1);
        out.extend_from_slice(&(i as i16).to_be_bytes());
    } else if i >= i64::from(i32::MIN) {
        out.push(0xd2);
        out.extend_from_slice(&(i as i32).to_be_bytes());
    } else {
        out.push(0xd3);
        out.extend_from_slice(&i.to_be_bytes());
    }
}

fn write_str(s: &str, out: &mut Vec<u8>) {
    let n = s.len();
    if n < 32 {
        out.push(0xa0 | n as u8);
    } else if n <= 0xff {
        out.extend_from_slice(&[0xd9, n as u8]);
    } else if n <= 0xffff {
        out.push(0xda);
        out.extend_from_slice(&(n as u16).to_be_bytes());
    } else {
        out.push(0xdb);
        out.extend_from_slice(&(n as u32).to_be_bytes());
    }
    out.extend_from_slice(s.as_bytes());
}

fn write_bin(b: &[u8], out: &mut Vec<u8>) {
    let n = b.len();
    if n <= 0xff {
        out.extend_from_slice(&[0xc4, n as u8]);
    } else if n <= 0xffff {
        out.push(0xc5);
        out.extend_from_slice(&(n as u16).to_be_bytes());
    } else {
        out.push(0xc6);
        out.extend_from_slice(&(n as u32).to_be_bytes());
    }
    out.extend_from_slice(b);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Value {
        Value::map([
            (
                "observation/state",
                Value::NdArray(NdArray::from_f32(vec![8], &[0.5; 8]).unwrap()),
            ),
            (
                "observation/image",
                Value::NdArray(NdArray::from_u8(vec![4, 5, 3], vec![7; 60]).unwrap()),
            ),
            (
                "prompt",
                Value::Str("pick up the bowl and place it on the plate".into()),
            ),
            ("n", Value::Int(-40_000)),
            ("u", Value::UInt(1 << 40)),
            ("f", Value::F64(1.25)),
            (
                "list",
                Value::Array((0..20).map(|i| Value::Int(-(i * 1000) - 1)).collect()),
            ),
            ("nil", Value::Nil),
            ("ext", Value::Ext(3, vec![1, 2, 3])),
        ])
    }

    #[test]
    fn round_trip() {
        let v = sample();
        let bytes = encode(&v);
        assert_eq!(decode(&bytes).unwrap(), v);
    }

    #[test]
    fn ndarray_uses_bin_keys_like_msgpack_numpy() {
        let a = Value::NdArray(NdArray::from_f32(vec![1], &[1.0]).unwrap());
        let b = encode(&a);
        // fixmap(4), then bin8 key "__ndarray__".
        assert_eq!(b[0], 0x84);
        assert_eq!(&b[1..3], &[0xc4, 11]);
        assert_eq!(&b[3..14], b"__ndarray__");
    }

    #[test]
    fn size_mismatch_names_the_key() {
        // {"observation/state": {b"__ndarray__": true, b"data": 3 bytes, b"dtype": "<f4", b"shape": [1]}}
        let mut out = vec![0x81];
        write_str("observation/state", &mut out);
        out.push(0x84);
        write_bin(b"__ndarray__", &mut out);
        out.push(0xc3);
        write_bin(b"data", &mut out);
        write_bin(&[1, 2, 3], &mut out);
        write_bin(b"dtype", &mut out);
        write_str("<f4", &mut out);
        write_bin(b"shape", &mut out);
        out.extend_from_slice(&[0x91, 0x01]);
        let e = decode(&out).unwrap_err();
        assert_eq!(e.path, "observation/state");
        assert!(e.message.contains("3 bytes"), "{e}");
    }

    #[test]
    fn f16_conversion() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert!(f16_to_f32(0x7c00).is_infinite());
    }

    /// Deterministic xorshift "fuzzing": random bytes, truncations and bit flips of a valid
    /// message must never panic (errors are fine).
    #[test]
    fn never_panics_on_garbage() {
        let mut s: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        let valid = encode(&sample());
        for cut in 0..valid.len() {
            let _ = decode(&valid[..cut]);
        }
        for _ in 0..20_000 {
            let mut m = valid.clone();
            for _ in 0..(next() % 4 + 1) {
                let i = (next() as usize) % m.len();
                m[i] = next() as u8;
            }
            let _ = decode(&m);
            let len = (next() % 64) as usize;
            let r: Vec<u8> = (0..len).map(|_| next() as u8).collect();
            let _ = decode(&r);
        }
        // Deep nesting and huge claimed sizes.
        assert!(decode(&vec![0x91; 10_000]).is_err());
        assert!(decode(&[0xdd, 0xff, 0xff, 0xff, 0xff]).is_err());
        assert!(decode(&[0xdf, 0xff, 0xff, 0xff, 0xff]).is_err());
        assert!(decode(&[0xc6, 0xff, 0xff, 0xff, 0xff]).is_err());
    }
}
