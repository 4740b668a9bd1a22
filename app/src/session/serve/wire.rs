//! openpi's wire format: MessagePack, with numpy arrays as the maps openpi-client's
//! `msgpack_numpy` writes — `{b"__ndarray__": true, b"data": <bytes>, b"dtype": "<f4",
//! b"shape": [..]}` (the keys as MessagePack *bin*, since Python packs `bytes` keys so) —
//! and numpy scalars as `{b"__npgeneric__": true, b"data": v, b"dtype": ".."}`.
//!
//! [`decode`] turns a message into a [`Wire`] tree (string keys, arrays typed and checked);
//! [`encode`] writes one back the way `msgpack_numpy.unpackb` reads it. Nothing here knows
//! the model: [`super::request`] reads observations out of the tree.

use std::collections::BTreeMap;
use std::fmt;

use rmpv::Value;

/// Nesting the decoder follows before refusing a message (an observation is 2-3 deep).
pub const MAX_DEPTH: usize = 32;

/// A numpy element type, as its `dtype.str` names it (`<f4`, `|u1`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    Bool,
    U8,
    U16,
    I32,
    I64,
    F32,
    F64,
}

impl Dtype {
    /// Parses numpy's `dtype.str` (little-endian or byte-order-free types only).
    pub fn parse(s: &str) -> Result<Self, String> {
        // the byte-order character, split off as a char: a multi-byte first character
        // (found by the fuzzer) would panic a byte split
        let mut chars = s.chars();
        let order = chars.next();
        let code = chars.as_str();
        if !matches!(order, Some('<' | '|' | '=')) {
            return Err(format!("dtype `{s}`: only little-endian arrays are read (numpy's `<` or `|`)"));
        }
        Ok(match code {
            "b1" => Self::Bool,
            "u1" => Self::U8,
            "u2" => Self::U16,
            "i4" => Self::I32,
            "i8" => Self::I64,
            "f4" => Self::F32,
            "f8" => Self::F64,
            _ => return Err(format!("dtype `{s}` is not one of bool, uint8, uint16, int32, int64, float32, float64")),
        })
    }

    /// numpy's `dtype.str` of this type.
    pub fn numpy(self) -> &'static str {
        match self {
            Self::Bool => "|b1",
            Self::U8 => "|u1",
            Self::U16 => "<u2",
            Self::I32 => "<i4",
            Self::I64 => "<i8",
            Self::F32 => "<f4",
            Self::F64 => "<f8",
        }
    }

    /// numpy's name of it, for messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "bool",
            Self::U8 => "uint8",
            Self::U16 => "uint16",
            Self::I32 => "int32",
            Self::I64 => "int64",
            Self::F32 => "float32",
            Self::F64 => "float64",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::Bool | Self::U8 => 1,
            Self::U16 => 2,
            Self::I32 | Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }
}

/// A numpy array off the wire: C-ordered little-endian `data` of `shape`.
#[derive(Clone, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl fmt::Debug for NdArray {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ndarray({} {:?}, {} bytes)", self.dtype.name(), self.shape, self.data.len())
    }
}

impl NdArray {
    /// A float32 array of `shape` (row-major values).
    pub fn f32(shape: &[usize], values: &[f32]) -> Self {
        Self { dtype: Dtype::F32, shape: shape.to_vec(), data: values.iter().flat_map(|v| v.to_le_bytes()).collect() }
    }

    /// A uint8 array of `shape`.
    #[cfg(test)]
    pub fn u8(shape: &[usize], values: &[u8]) -> Self {
        Self { dtype: Dtype::U8, shape: shape.to_vec(), data: values.to_vec() }
    }

    /// Elements (the product of the shape).
    pub fn elements(&self) -> usize {
        self.shape.iter().product()
    }

    /// Every element as f64 (bool as 0/1).
    pub fn to_f64(&self) -> Vec<f64> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|b| match self.dtype {
                Dtype::Bool | Dtype::U8 => b[0] as f64,
                Dtype::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                Dtype::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                Dtype::I64 => i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f64,
                Dtype::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                Dtype::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
            })
            .collect()
    }
}

/// A decoded message: MessagePack's values with arrays recognised and map keys as text.
#[derive(Debug, Clone, PartialEq)]
pub enum Wire {
    Nil,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Wire>),
    Map(BTreeMap<String, Wire>),
    Array(NdArray),
}

impl Wire {
    /// What kind of value this is, for messages.
    pub fn kind(&self) -> String {
        match self {
            Self::Nil => "nil".into(),
            Self::Bool(_) => "a bool".into(),
            Self::Int(_) => "an integer".into(),
            Self::Float(_) => "a float".into(),
            Self::Str(_) => "a string".into(),
            Self::Bytes(_) => "bytes".into(),
            Self::List(_) => "a list".into(),
            Self::Map(_) => "a map".into(),
            Self::Array(a) => format!("a {} array of shape {:?}", a.dtype.name(), a.shape),
        }
    }
}

/// Decodes one message (bounded: [`MAX_DEPTH`] levels, arrays whose byte count matches
/// their shape and dtype).
pub fn decode(bytes: &[u8]) -> Result<Wire, String> {
    let mut cursor = bytes;
    let value = rmpv::decode::read_value_with_max_depth(&mut cursor, MAX_DEPTH)
        .map_err(|e| format!("not a MessagePack message: {e}"))?;
    if !cursor.is_empty() {
        return Err(format!("{} bytes after the end of the MessagePack message", cursor.len()));
    }
    from_value(value, "message")
}

fn key_text(key: Value, at: &str) -> Result<String, String> {
    match key {
        Value::String(s) => s.into_str().ok_or_else(|| format!("{at}: a map key is not UTF-8")),
        Value::Binary(b) => String::from_utf8(b).map_err(|_| format!("{at}: a map key is not UTF-8")),
        Value::Integer(i) => Ok(i.to_string()),
        other => Err(format!("{at}: a map key is {other}, not text")),
    }
}

fn from_value(value: Value, at: &str) -> Result<Wire, String> {
    Ok(match value {
        Value::Nil => Wire::Nil,
        Value::Boolean(b) => Wire::Bool(b),
        Value::Integer(i) => match i.as_i64() {
            Some(v) => Wire::Int(v),
            None => Wire::Float(i.as_f64().unwrap_or(f64::MAX)),
        },
        Value::F32(v) => Wire::Float(v as f64),
        Value::F64(v) => Wire::Float(v),
        Value::String(s) => Wire::Str(s.into_str().ok_or_else(|| format!("{at}: a string is not UTF-8"))?),
        Value::Binary(b) => Wire::Bytes(b),
        Value::Ext(_, _) => return Err(format!("{at}: MessagePack extension types are not read")),
        Value::Array(items) => Wire::List(
            items
                .into_iter()
                .enumerate()
                .map(|(i, v)| from_value(v, &format!("{at}[{i}]")))
                .collect::<Result<_, _>>()?,
        ),
        Value::Map(pairs) => {
            let mut map = BTreeMap::new();
            for (k, v) in pairs {
                let k = key_text(k, at)?;
                map.insert(k, v);
            }
            if map.contains_key("__ndarray__") {
                return ndarray(map, at).map(Wire::Array);
            }
            if map.contains_key("__npgeneric__") {
                return npgeneric(map, at);
            }
            let mut out = BTreeMap::new();
            for (k, v) in map {
                let inner = from_value(v, &format!("{at}/{k}"))?;
                out.insert(k, inner);
            }
            Wire::Map(out)
        }
    })
}

fn ndarray(mut map: BTreeMap<String, Value>, at: &str) -> Result<NdArray, String> {
    let dtype = match map.remove("dtype") {
        Some(Value::String(s)) => Dtype::parse(s.as_str().unwrap_or_default()).map_err(|e| format!("{at}: {e}"))?,
        Some(Value::Binary(b)) => Dtype::parse(&String::from_utf8_lossy(&b)).map_err(|e| format!("{at}: {e}"))?,
        _ => return Err(format!("{at}: a numpy array without a text `dtype`")),
    };
    let shape = match map.remove("shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| format!("{at}: a numpy array's shape is not a list of sizes"))?,
        _ => return Err(format!("{at}: a numpy array without a `shape` list")),
    };
    let data = match map.remove("data") {
        Some(Value::Binary(b)) => b,
        _ => return Err(format!("{at}: a numpy array without `data` bytes")),
    };
    let expected = shape
        .iter()
        .try_fold(dtype.size(), |n, &d| n.checked_mul(d))
        .ok_or_else(|| format!("{at}: shape {shape:?} overflows"))?;
    if data.len() != expected {
        return Err(format!(
            "{at}: a {} array of shape {shape:?} needs {expected} bytes, the message has {}",
            dtype.name(),
            data.len()
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

fn npgeneric(mut map: BTreeMap<String, Value>, at: &str) -> Result<Wire, String> {
    match map.remove("data") {
        Some(Value::Integer(i)) => {
            Ok(i.as_i64().map(Wire::Int).unwrap_or_else(|| Wire::Float(i.as_f64().unwrap_or(0.0))))
        }
        Some(Value::F32(v)) => Ok(Wire::Float(v as f64)),
        Some(Value::F64(v)) => Ok(Wire::Float(v)),
        Some(Value::Boolean(b)) => Ok(Wire::Bool(b)),
        _ => Err(format!("{at}: a numpy scalar without a number in `data`")),
    }
}

fn to_value(w: &Wire) -> Value {
    match w {
        Wire::Nil => Value::Nil,
        Wire::Bool(b) => Value::Boolean(*b),
        Wire::Int(i) => Value::from(*i),
        Wire::Float(f) => Value::F64(*f),
        Wire::Str(s) => Value::from(s.as_str()),
        Wire::Bytes(b) => Value::Binary(b.clone()),
        Wire::List(items) => Value::Array(items.iter().map(to_value).collect()),
        Wire::Map(map) => Value::Map(map.iter().map(|(k, v)| (Value::from(k.as_str()), to_value(v))).collect()),
        Wire::Array(a) => {
            // The keys as bin, as Python packs `b"__ndarray__"`: msgpack_numpy's object hook
            // looks them up as bytes.
            let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
            Value::Map(vec![
                (key("__ndarray__"), Value::Boolean(true)),
                (key("data"), Value::Binary(a.data.clone())),
                (key("dtype"), Value::from(a.dtype.numpy())),
                (key("shape"), Value::Array(a.shape.iter().map(|&d| Value::from(d as u64)).collect())),
            ])
        }
    }
}

/// Encodes `w` as one message.
pub fn encode(w: &Wire) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, &to_value(w));
    out
}

/// A map of `pairs` (for building replies).
pub fn map<const N: usize>(pairs: [(&str, Wire); N]) -> Wire {
    Wire::Map(pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_with_bin_keys_as_python_packs_them() {
        let a = NdArray::f32(&[2, 3], &[0.0, 1.0, 2.0, 3.0, 4.5, -1.0]);
        let msg = map([("actions", Wire::Array(a.clone())), ("n", Wire::Int(3))]);
        let bytes = encode(&msg);
        assert_eq!(decode(&bytes).unwrap(), msg);
        // the array's keys are bin (0xc4 + length), the outer key is str (0xa7 "actions")
        let needle = [&[0xc4, 11][..], b"__ndarray__"].concat();
        assert!(bytes.windows(needle.len()).any(|w| w == needle.as_slice()));
        assert!(bytes.windows(8).any(|w| w == [&[0xa7][..], b"actions"].concat().as_slice()));
        assert_eq!(a.to_f64(), vec![0.0, 1.0, 2.0, 3.0, 4.5, -1.0]);
    }

    #[test]
    fn a_wrong_byte_count_or_dtype_is_refused_with_the_key() {
        let mut bad = NdArray::u8(&[2, 2], &[1, 2, 3, 4]);
        bad.data.pop();
        let e = decode(&encode(&map([("obs", map([("image", Wire::Array(bad))]))]))).unwrap_err();
        assert!(e.contains("message/obs") && e.contains("needs 4 bytes"), "{e}");
        assert!(Dtype::parse(">f4").unwrap_err().contains("little-endian"));
        assert!(Dtype::parse("<c8").unwrap_err().contains("not one of"));
        assert_eq!(Dtype::parse("<f8").unwrap(), Dtype::F64);
        // a multi-byte first character (found by the fuzzer: `Σ<f4` panicked a byte split)
        for s in ["Σ<f4", "\u{fffd}<f4", "", "<"] {
            assert!(Dtype::parse(s).is_err(), "{s}");
        }
        assert!(
            decode(&[0x85, 0xa3, b'a', b'b', b'c']).unwrap_err().contains("not a MessagePack message"),
            "a truncated map"
        );
        assert!(decode(&[0x91]).is_err(), "a truncated list");
        let mut two = encode(&Wire::Int(1));
        two.extend(encode(&Wire::Int(2)));
        assert!(decode(&two).unwrap_err().contains("after the end"));
    }

    #[test]
    fn deep_nesting_is_refused_not_followed() {
        let bytes = vec![0x91; 100_000];
        assert!(decode(&bytes).is_err());
    }

    #[test]
    fn numpy_scalars_decode_to_numbers() {
        let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
        let v = Value::Map(vec![
            (key("__npgeneric__"), Value::Boolean(true)),
            (key("data"), Value::from(7)),
            (key("dtype"), Value::from("<i8")),
        ]);
        let mut bytes = Vec::new();
        rmpv::encode::write_value(&mut bytes, &v).unwrap();
        assert_eq!(decode(&bytes).unwrap(), Wire::Int(7));
    }
}
