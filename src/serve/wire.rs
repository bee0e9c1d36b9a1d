//! The wire format of openpi's WebSocket policy protocol: msgpack with NumPy
//! arrays in msgpack-numpy's encoding, exactly as `openpi_client.msgpack_numpy`
//! packs and unpacks them.
//!
//! An array is a map with **binary** keys:
//!
//! ```text
//! { b"__ndarray__": true, b"data": <bin: C-order bytes>, b"dtype": "<f4", b"shape": [d0, d1, ..] }
//! ```
//!
//! and a NumPy scalar is `{ b"__npgeneric__": true, b"data": <int|float|bool>, b"dtype": "<i8" }`.
//! A plain msgpack string (Python's `str`, e.g. `prompt`) is a [`Field::Text`].
//! The dtype string is NumPy's `dtype.str`: a byte order (`<`, `>`, `|`,
//! `=`), a kind (`f`, `i`, `u`, `b`, ...) and the item size in bytes.
//!
//! Decoding reads the message with [`rmpv`]'s borrowing decoder, so array
//! bytes are converted straight from the received frame. Keys `__ndarray__`
//! etc. are also accepted as strings on input (lenient); on output they are
//! always binary, because the Python side looks them up as `bytes`.

use rmpv::{Value, ValueRef};

/// An error in a received message, naming the field it concerns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// The observation key (`vl/hidden`), or `None` for the message as a whole.
    pub field: Option<String>,
    pub message: String,
}

impl FieldError {
    pub fn field(field: &str, message: impl Into<String>) -> FieldError {
        FieldError {
            field: Some(field.to_string()),
            message: message.into(),
        }
    }
    pub fn message(message: impl Into<String>) -> FieldError {
        FieldError {
            field: None,
            message: message.into(),
        }
    }
}

impl std::fmt::Display for FieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.field {
            Some(name) => write!(f, "observation field `{name}`: {}", self.message),
            None => write!(f, "malformed message: {}", self.message),
        }
    }
}

impl std::error::Error for FieldError {}

/// The element type of an array (NumPy kind + item size).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    F16,
    F32,
    F64,
    Bool,
    I8,
    I16,
    I32,
    I64,
    U8,
    U16,
    U32,
    U64,
}

impl Kind {
    pub fn size(self) -> usize {
        match self {
            Kind::Bool | Kind::I8 | Kind::U8 => 1,
            Kind::F16 | Kind::I16 | Kind::U16 => 2,
            Kind::F32 | Kind::I32 | Kind::U32 => 4,
            Kind::F64 | Kind::I64 | Kind::U64 => 8,
        }
    }
    /// NumPy's name of the type.
    pub fn name(self) -> &'static str {
        match self {
            Kind::F16 => "float16",
            Kind::F32 => "float32",
            Kind::F64 => "float64",
            Kind::Bool => "bool",
            Kind::I8 => "int8",
            Kind::I16 => "int16",
            Kind::I32 => "int32",
            Kind::I64 => "int64",
            Kind::U8 => "uint8",
            Kind::U16 => "uint16",
            Kind::U32 => "uint32",
            Kind::U64 => "uint64",
        }
    }
    fn is_int(self) -> bool {
        matches!(
            self,
            Kind::I8
                | Kind::I16
                | Kind::I32
                | Kind::I64
                | Kind::U8
                | Kind::U16
                | Kind::U32
                | Kind::U64
        )
    }
}

/// A parsed dtype string.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dtype {
    pub kind: Kind,
    pub big_endian: bool,
}

impl Dtype {
    /// Parse NumPy's `dtype.str` (`<f4`, `|u1`, `>i8`, `|b1`, ...).
    pub fn parse(s: &str) -> Option<Dtype> {
        let b = s.as_bytes();
        if b.len() < 3 {
            return None;
        }
        let big_endian = match b[0] {
            b'<' | b'|' | b'=' => false,
            b'>' => true,
            _ => return None,
        };
        // `get`, not indexing: byte 2 may fall inside a multi-byte character.
        let size: usize = s.get(2..)?.parse().ok()?;
        let kind = match (b[1], size) {
            (b'f', 2) => Kind::F16,
            (b'f', 4) => Kind::F32,
            (b'f', 8) => Kind::F64,
            (b'b', 1) => Kind::Bool,
            (b'i', 1) => Kind::I8,
            (b'i', 2) => Kind::I16,
            (b'i', 4) => Kind::I32,
            (b'i', 8) => Kind::I64,
            (b'u', 1) => Kind::U8,
            (b'u', 2) => Kind::U16,
            (b'u', 4) => Kind::U32,
            (b'u', 8) => Kind::U64,
            _ => return None,
        };
        Some(Dtype { kind, big_endian })
    }
}

/// A received array, borrowing its bytes from the message.
#[derive(Debug, Clone)]
pub struct Array<'a> {
    pub dtype: Dtype,
    /// The dtype string as sent (for messages).
    pub dtype_str: String,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

/// A received scalar: a plain msgpack number or a NumPy scalar.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scalar {
    Int(i128),
    Float(f64),
    Bool(bool),
}

/// One received value of an observation.
#[derive(Debug, Clone)]
pub enum Field<'a> {
    Array(Array<'a>),
    /// A scalar, with the NumPy dtype when it came as `__npgeneric__`.
    Scalar(Scalar, Option<Dtype>),
    /// A msgpack string (valid UTF-8), as Python packs a `str` (`prompt`).
    Text(&'a str),
}

impl Field<'_> {
    /// What was sent, for error messages.
    pub fn describe(&self) -> String {
        match self {
            Field::Array(a) => format!("an array of dtype {} and shape {:?}", a.dtype_str, a.shape),
            Field::Scalar(Scalar::Int(v), _) => format!("the integer {v}"),
            Field::Scalar(Scalar::Float(v), _) => format!("the number {v}"),
            Field::Scalar(Scalar::Bool(v), _) => format!("the boolean {v}"),
            Field::Text(t) => format!("a string of {} bytes", t.len()),
        }
    }
}

fn key_bytes<'v>(k: &'v ValueRef<'_>) -> Option<&'v [u8]> {
    match k {
        ValueRef::Binary(b) => Some(b),
        ValueRef::String(s) => s.as_str().map(str::as_bytes),
        _ => None,
    }
}

fn key_text(k: &ValueRef<'_>) -> Option<String> {
    key_bytes(k).and_then(|b| std::str::from_utf8(b).ok().map(str::to_string))
}

fn scalar_of(v: &ValueRef<'_>) -> Option<Scalar> {
    Some(match v {
        ValueRef::Integer(i) => match (i.as_i64(), i.as_u64()) {
            (Some(x), _) => Scalar::Int(x as i128),
            (None, Some(x)) => Scalar::Int(x as i128),
            _ => return None,
        },
        ValueRef::F32(x) => Scalar::Float(*x as f64),
        ValueRef::F64(x) => Scalar::Float(*x),
        ValueRef::Boolean(b) => Scalar::Bool(*b),
        _ => return None,
    })
}

/// Most entries of an array's msgpack-numpy map (`__ndarray__` or `nd`,
/// `data`, `dtype`, `shape`, `type`/`kind`, with room to spare); a larger
/// map is refused before any lookup in it.
pub const MAX_NDARRAY_KEYS: usize = 16;

/// Decode one observation message into its fields (key order kept). A top
/// level map of more than `max_keys` entries (an observation has at most
/// that many keys) is refused before any per-key work; duplicates are found
/// in linear time.
pub fn decode_observation(
    bytes: &[u8],
    max_keys: usize,
) -> Result<Vec<(String, Field<'_>)>, FieldError> {
    let mut rd = bytes;
    let value = rmpv::decode::read_value_ref_with_max_depth(&mut rd, 32)
        .map_err(|e| FieldError::message(format!("not a msgpack value ({e})")))?;
    if !rd.is_empty() {
        return Err(FieldError::message(format!(
            "{} bytes after the end of the msgpack value",
            rd.len()
        )));
    }
    let ValueRef::Map(entries) = value else {
        return Err(FieldError::message(
            "expected a msgpack map of observation arrays at the top level",
        ));
    };
    if entries.len() > max_keys {
        return Err(FieldError::message(format!(
            "a map of {} keys; an observation has at most {max_keys}",
            entries.len()
        )));
    }
    let mut out = Vec::with_capacity(entries.len());
    let mut seen = std::collections::HashSet::with_capacity(entries.len());
    for (k, v) in entries {
        let name = key_text(&k).ok_or_else(|| {
            FieldError::message(format!(
                "observation keys are strings; got the key {:?}",
                k.to_owned()
            ))
        })?;
        if !seen.insert(name.clone()) {
            return Err(FieldError::field(&name, "given twice"));
        }
        let field = decode_field(&name, v)?;
        out.push((name, field));
    }
    Ok(out)
}

fn decode_field<'a>(name: &str, v: ValueRef<'a>) -> Result<Field<'a>, FieldError> {
    let bad = |m: String| FieldError::field(name, m);
    if let Some(s) = scalar_of(&v) {
        return Ok(Field::Scalar(s, None));
    }
    if let ValueRef::String(text) = v {
        return text
            .into_str()
            .map(Field::Text)
            .ok_or_else(|| bad("a string that is not valid UTF-8".into()));
    }
    let ValueRef::Map(entries) = v else {
        let got = match &v {
            ValueRef::Nil => "None (nil)".to_string(),
            ValueRef::Binary(b) => format!(
                "{} bytes of binary data (Python bytes: send text as str, arrays as NumPy arrays)",
                b.len()
            ),
            ValueRef::Array(items) => format!(
                "a list of {} items (send arrays as NumPy arrays, text as str)",
                items.len()
            ),
            other => format!("a msgpack {:?}", other.to_owned()),
        };
        return Err(bad(format!(
            "expected a NumPy array in msgpack-numpy encoding (a map with keys __ndarray__, data, dtype, shape), a number or a string; got {got}"
        )));
    };
    if entries.len() > MAX_NDARRAY_KEYS {
        return Err(bad(format!(
            "a msgpack-numpy map of {} entries; an array has at most {MAX_NDARRAY_KEYS}",
            entries.len()
        )));
    }
    let get = |key: &[u8]| {
        entries
            .iter()
            .find(|(k, _)| key_bytes(k) == Some(key))
            .map(|(_, v)| v)
    };
    let dtype_of = || -> Result<(Dtype, String), FieldError> {
        let s = match get(b"dtype") {
            Some(ValueRef::String(s)) => s.as_str().map(str::to_string),
            Some(ValueRef::Binary(b)) => std::str::from_utf8(b).ok().map(str::to_string),
            _ => None,
        }
        .ok_or_else(|| bad("msgpack-numpy map without a string `dtype`".into()))?;
        let d = Dtype::parse(&s)
            .ok_or_else(|| bad(format!("dtype `{s}` is not a NumPy numeric dtype")))?;
        Ok((d, s))
    };
    if get(b"__ndarray__").is_some() {
        let (dtype, dtype_str) = dtype_of()?;
        let data = match get(b"data") {
            Some(ValueRef::Binary(b)) => *b,
            _ => return Err(bad("msgpack-numpy array without binary `data`".into())),
        };
        let shape = match get(b"shape") {
            Some(ValueRef::Array(dims)) => dims
                .iter()
                .map(|d| match d {
                    ValueRef::Integer(i) => i.as_u64().and_then(|x| usize::try_from(x).ok()),
                    _ => None,
                })
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| bad("`shape` must be a list of non-negative integers".into()))?,
            _ => return Err(bad("msgpack-numpy array without a list `shape`".into())),
        };
        let numel = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .and_then(|n| n.checked_mul(dtype.kind.size()));
        if numel != Some(data.len()) {
            return Err(bad(format!(
                "`data` holds {} bytes, but shape {shape:?} of dtype {dtype_str} needs {}",
                data.len(),
                numel.map_or("more than fit in memory".to_string(), |n| n.to_string())
            )));
        }
        return Ok(Field::Array(Array {
            dtype,
            dtype_str,
            shape,
            data,
        }));
    }
    if get(b"__npgeneric__").is_some() {
        let (dtype, _) = dtype_of()?;
        let s = get(b"data")
            .and_then(scalar_of)
            .ok_or_else(|| bad("NumPy scalar without a numeric `data`".into()))?;
        return Ok(Field::Scalar(s, Some(dtype)));
    }
    Err(bad(
        "a map without `__ndarray__` or `__npgeneric__`: expected a NumPy array in msgpack-numpy encoding".into(),
    ))
}

fn expect_shape(
    name: &str,
    a: &Array<'_>,
    want: &[usize],
    meaning: &str,
) -> Result<(), FieldError> {
    if a.shape != want {
        return Err(FieldError::field(
            name,
            format!("shape {:?}, expected {want:?} ({meaning})", a.shape),
        ));
    }
    Ok(())
}

/// Read element `i` of a little/big-endian array of `n`-byte items.
fn item<const N: usize>(a: &Array<'_>, i: usize) -> [u8; N] {
    let mut b: [u8; N] = a.data[i * N..(i + 1) * N].try_into().expect("item size");
    if a.dtype.big_endian {
        b.reverse();
    }
    b
}

/// A floating-point array (float32 or float16), finite, of the given shape;
/// `meaning` names the dimensions for the message.
pub fn f32_array(
    name: &str,
    field: &Field<'_>,
    want: &[usize],
    meaning: &str,
) -> Result<Vec<f32>, FieldError> {
    let Field::Array(a) = field else {
        return Err(FieldError::field(
            name,
            format!(
                "expected a float32 array of shape {want:?} ({meaning}), got {}",
                field.describe()
            ),
        ));
    };
    let n = a.shape.iter().product::<usize>();
    let v: Vec<f32> = match a.dtype.kind {
        Kind::F32 => (0..n)
            .map(|i| f32::from_le_bytes(item::<4>(a, i)))
            .collect(),
        Kind::F16 => (0..n)
            .map(|i| half::f16::from_le_bytes(item::<2>(a, i)).to_f32())
            .collect(),
        k => {
            return Err(FieldError::field(
                name,
                format!(
                    "dtype {} ({}), expected float32 or float16 (send `.astype(np.float32)`)",
                    a.dtype_str,
                    k.name()
                ),
            ))
        }
    };
    expect_shape(name, a, want, meaning)?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(FieldError::field(
            name,
            format!("holds a non-finite value ({}) at flat index {i}", v[i]),
        ));
    }
    Ok(v)
}

/// Integer values of an integer array (uint8, int32, int64, and bool when
/// `bools`), shape unchecked.
fn int_values(name: &str, a: &Array<'_>, bools: bool) -> Result<Vec<i64>, FieldError> {
    let n = a.shape.iter().product::<usize>();
    Ok(match a.dtype.kind {
        Kind::U8 => a.data.iter().map(|&b| i64::from(b)).collect(),
        Kind::Bool if bools => a.data.iter().map(|&b| i64::from(b != 0)).collect(),
        Kind::I32 => (0..n)
            .map(|i| i64::from(i32::from_le_bytes(item::<4>(a, i))))
            .collect(),
        Kind::I64 => (0..n)
            .map(|i| i64::from_le_bytes(item::<8>(a, i)))
            .collect(),
        k => {
            return Err(FieldError::field(
                name,
                format!(
                    "dtype {} ({}), expected {}",
                    a.dtype_str,
                    k.name(),
                    if bools {
                        "uint8, bool, int32 or int64"
                    } else {
                        "uint8, int32 or int64"
                    }
                ),
            ))
        }
    })
}

/// An integer scalar: a plain msgpack integer, a NumPy integer scalar
/// (uint8, int32, int64) or a 0-d integer array; in `range`.
pub fn int_scalar(
    name: &str,
    field: &Field<'_>,
    range: std::ops::RangeInclusive<i128>,
    meaning: &str,
) -> Result<i128, FieldError> {
    let v = match field {
        Field::Scalar(Scalar::Int(v), dt) => {
            if let Some(d) = dt {
                if !matches!(d.kind, Kind::U8 | Kind::I32 | Kind::I64 | Kind::U64) {
                    return Err(FieldError::field(
                        name,
                        format!(
                            "NumPy scalar of dtype {}, expected an integer",
                            d.kind.name()
                        ),
                    ));
                }
            }
            *v
        }
        Field::Array(a) if a.shape.is_empty() && a.dtype.kind == Kind::U64 => {
            u64::from_le_bytes(item::<8>(a, 0)) as i128
        }
        Field::Array(a) if a.shape.is_empty() && a.dtype.kind.is_int() => {
            int_values(name, a, false)?[0] as i128
        }
        other => {
            return Err(FieldError::field(
                name,
                format!(
                    "expected an integer scalar ({meaning}), got {}",
                    other.describe()
                ),
            ))
        }
    };
    if !range.contains(&v) {
        return Err(FieldError::field(
            name,
            format!(
                "{v} is outside {}..={} ({meaning})",
                range.start(),
                range.end()
            ),
        ));
    }
    Ok(v)
}

/// A string field (`prompt`): the text as sent.
pub fn text<'a>(name: &str, field: &Field<'a>, meaning: &str) -> Result<&'a str, FieldError> {
    match field {
        Field::Text(t) => Ok(t),
        other => Err(FieldError::field(
            name,
            format!("expected a string ({meaning}), got {}", other.describe()),
        )),
    }
}

/// A 0/1 mask array (uint8, bool, int32 or int64) of the given shape.
pub fn mask_array(
    name: &str,
    field: &Field<'_>,
    want: &[usize],
    meaning: &str,
) -> Result<Vec<u8>, FieldError> {
    let Field::Array(a) = field else {
        return Err(FieldError::field(
            name,
            format!(
                "expected a uint8 array of shape {want:?} ({meaning}), got {}",
                field.describe()
            ),
        ));
    };
    let v = int_values(name, a, true)?;
    expect_shape(name, a, want, meaning)?;
    if let Some(i) = v.iter().position(|&x| !(0..=1).contains(&x)) {
        return Err(FieldError::field(
            name,
            format!(
                "value {} at flat index {i}; the mask holds 0 (text) or 1 (image)",
                v[i]
            ),
        ));
    }
    Ok(v.into_iter().map(|x| x as u8).collect())
}

// ---- encoding ----

/// A string value.
pub fn s(x: &str) -> Value {
    Value::String(x.into())
}

/// A float32 array in msgpack-numpy encoding (binary keys, `<f4`, C order).
pub fn f32_ndarray(shape: &[usize], v: &[f32]) -> Value {
    ndarray(
        shape,
        "<f4",
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

/// An int32 array in msgpack-numpy encoding (`<i4`, C order).
pub fn i32_ndarray(shape: &[usize], v: &[i32]) -> Value {
    ndarray(
        shape,
        "<i4",
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

/// An array of numpy dtype `dtype` in msgpack-numpy encoding.
fn ndarray(shape: &[usize], dtype: &str, data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), s(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A map with string keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (s(k), v)).collect())
}

/// Serialise a value.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

/// A JSON value as msgpack (for the metadata's model config).
pub fn from_json(v: &serde_json::Value) -> Value {
    match v {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => {
            if let Some(u) = n.as_u64() {
                Value::from(u)
            } else if let Some(i) = n.as_i64() {
                Value::from(i)
            } else {
                Value::F64(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        serde_json::Value::String(x) => s(x),
        serde_json::Value::Array(a) => Value::Array(a.iter().map(from_json).collect()),
        serde_json::Value::Object(o) => {
            Value::Map(o.iter().map(|(k, v)| (s(k), from_json(v))).collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nd(dtype: &str, shape: &[u64], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), s(dtype)),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    #[test]
    fn dtype_strings_parse_like_numpy() {
        assert_eq!(Dtype::parse("<f4").unwrap().kind, Kind::F32);
        assert_eq!(Dtype::parse("<f2").unwrap().kind, Kind::F16);
        assert_eq!(Dtype::parse("|u1").unwrap().kind, Kind::U8);
        assert_eq!(Dtype::parse("|b1").unwrap().kind, Kind::Bool);
        let be = Dtype::parse(">i8").unwrap();
        assert!(be.big_endian && be.kind == Kind::I64);
        for bad in ["", "<f", "<c8", "xf4", "<U3", "<f3"] {
            assert!(Dtype::parse(bad).is_none(), "{bad}");
        }
    }

    #[test]
    fn arrays_convert_from_every_accepted_dtype() {
        let f16: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
            .collect();
        let be: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|x| x.to_be_bytes())
            .collect();
        for v in [
            nd("<f2", &[2], f16),
            nd(">f4", &[2], be),
            f32_ndarray(&[2], &[1.5, -2.0]),
        ] {
            let msg = encode(&map(vec![("x", v)]));
            let fields = decode_observation(&msg, 16).unwrap();
            assert_eq!(
                f32_array("x", &fields[0].1, &[2], "n").unwrap(),
                vec![1.5, -2.0]
            );
        }
        let msg = encode(&map(vec![
            ("a", Value::from(7)),
            ("b", nd("<i8", &[], 7i64.to_le_bytes().to_vec())),
            (
                "c",
                Value::Map(vec![
                    (
                        Value::Binary(b"__npgeneric__".to_vec()),
                        Value::Boolean(true),
                    ),
                    (Value::Binary(b"data".to_vec()), Value::from(7)),
                    (Value::Binary(b"dtype".to_vec()), s("<i4")),
                ]),
            ),
            ("m", nd("|b1", &[3], vec![1, 0, 1])),
        ]));
        let f = decode_observation(&msg, 16).unwrap();
        for (_, field) in &f[..3] {
            assert_eq!(int_scalar("k", field, 0..=10, "k").unwrap(), 7);
        }
        assert_eq!(mask_array("m", &f[3].1, &[3], "n").unwrap(), vec![1, 0, 1]);
    }

    #[test]
    fn bad_fields_are_named() {
        let nan: Vec<u8> = [0.0f32, f32::NAN]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let msg = encode(&map(vec![
            ("x", nd("<f4", &[2], nan)),
            ("y", nd("<f8", &[1], vec![0; 8])),
            ("z", nd("<f4", &[3], vec![0; 8])),
        ]));
        let e = decode_observation(&msg, 16).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("z"), "{e}");
        let msg = encode(&map(vec![
            (
                "x",
                nd(
                    "<f4",
                    &[2],
                    [0.0f32, f32::NAN]
                        .iter()
                        .flat_map(|x| x.to_le_bytes())
                        .collect(),
                ),
            ),
            ("y", nd("<f8", &[1], vec![0; 8])),
        ]));
        let f = decode_observation(&msg, 16).unwrap();
        let e = f32_array("x", &f[0].1, &[2], "n").unwrap_err();
        assert!(
            e.to_string().contains("`x`") && e.to_string().contains("non-finite"),
            "{e}"
        );
        let e = f32_array("y", &f[1].1, &[1], "n").unwrap_err();
        assert!(e.to_string().contains("float64"), "{e}");
        let e = f32_array("x", &f[0].1, &[3], "n").unwrap_err();
        assert!(e.to_string().contains("shape [2], expected [3]"), "{e}");
        assert!(decode_observation(b"\xc1", 16).is_err());
        assert!(decode_observation(&encode(&Value::from(3)), 16).is_err());
        let mut two = encode(&map(vec![]));
        two.push(0);
        assert!(decode_observation(&two, 16).is_err());
    }

    /// A value of no accepted kind names what it is (a prompt sent as
    /// bytes, None or a list once got only the NumPy-array wording).
    #[test]
    fn values_of_other_kinds_are_named() {
        for (v, needle) in [
            (
                Value::Binary(b"pick".to_vec()),
                "4 bytes of binary data (Python bytes: send text as str",
            ),
            (Value::Nil, "None (nil)"),
            (
                Value::Array(vec![Value::from("a"), Value::from("b")]),
                "a list of 2 items",
            ),
        ] {
            let msg = encode(&map(vec![("prompt", v)]));
            let e = decode_observation(&msg, 16).unwrap_err();
            assert_eq!(e.field.as_deref(), Some("prompt"), "{e}");
            assert!(e.to_string().contains(needle), "{e}");
        }
    }

    /// Maps past the bounds are refused by their size, before any per-key
    /// work (a 200,000-key map once took minutes through a quadratic
    /// duplicate check); duplicates are still found.
    #[test]
    fn oversized_maps_are_refused_by_size() {
        let keys: Vec<(String, Value)> = (0..200_000)
            .map(|i| (format!("k{i}"), Value::from(i)))
            .collect();
        let msg = encode(&Value::Map(
            keys.into_iter().map(|(k, v)| (Value::from(k), v)).collect(),
        ));
        let e = decode_observation(&msg, 16).unwrap_err();
        assert!(e.to_string().contains("200000 keys"), "{e}");
        assert!(e.to_string().contains("at most 16"), "{e}");
        let mut wide = vec![
            ("__ndarray__", Value::from(true)),
            ("dtype", Value::from("<f4")),
        ];
        let names: Vec<String> = (0..MAX_NDARRAY_KEYS).map(|i| format!("x{i}")).collect();
        wide.extend(names.iter().map(|n| (n.as_str(), Value::from(0))));
        let msg = encode(&map(vec![("a", map(wide))]));
        let e = decode_observation(&msg, 16).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("a"), "{e}");
        assert!(e.to_string().contains("at most 16"), "{e}");
        let dup = encode(&Value::Map(vec![
            (Value::from("a"), Value::from(1)),
            (Value::from("b"), Value::from(1)),
            (Value::from("a"), Value::from(2)),
        ]));
        let e = decode_observation(&dup, 16).unwrap_err();
        assert!(e.to_string().contains("given twice"), "{e}");
    }
}
