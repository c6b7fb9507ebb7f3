//! Dynamic CDR codec: ROS 2 message payloads (XCDR1 "plain CDR", what the ROS 2 rmw
//! implementations put on the wire and rosbag2 stores in MCAP with message encoding `cdr`)
//! decoded into a [`Value`] tree by walking the definitions of a [`MsgRegistry`], and the
//! matching encoder (used by tests and recording writers).
//!
//! This module owns the wire rules and the value tree:
//! - a 4-byte encapsulation header: `00 01` CDR little endian, `00 00` CDR big endian, then two
//!   option bytes (ignored);
//! - every primitive aligned to its own size (at most 8) relative to the first byte after the
//!   header; `bool` is one byte;
//! - `string`: `uint32` length including the NUL terminator, the bytes, the NUL (a length of 0
//!   is read as the empty string); `wstring` (Fast DDS layout): `uint32` character count, then
//!   one `uint32` code point per character, no terminator;
//! - sequences (`T[]`, `T[<=N]`): `uint32` count, then the elements; fixed arrays (`T[N]`): the
//!   elements only. As in Fast CDR, an empty sequence has no alignment padding after its count;
//! - a message without fields is one (zero) byte on the wire, as rosidl generates it.
//!
//! Decoding is defensive: a declared count or length is checked against the bytes that remain
//! before anything is allocated, so random or truncated input gives a [`CdrError`] naming the
//! message type, the field path and the byte offset (counted from the start of the payload,
//! header included), never a panic or a huge allocation. `uint8`/`byte`/`char` arrays decode to
//! one [`Value::Bytes`] copy (images are megabytes), `float64`/`float32` arrays to
//! [`Value::F64s`]/[`Value::F32s`]. Bytes after the last field (alignment slack) are ignored.

use std::borrow::Cow;

use super::ros_msg::{
    parse_const, Arity, BaseType, ConstValue, FieldType, MsgDef, MsgRegistry, Primitive,
};

/// Length of the encapsulation header.
pub const HEADER_LEN: usize = 4;
/// Most elements reserved up front for a list before they are decoded.
const MAX_PREALLOC: usize = 4096;
/// Most values [`default_value`] builds.
const MAX_DEFAULT_VALUES: usize = 1 << 24;

/// A decoded message value.
///
/// Integers decode to [`I64`](Value::I64) (signed types) or [`U64`](Value::U64) (unsigned,
/// `byte`, `char`), `float32`/`float64` scalars to [`F64`](Value::F64), messages to
/// [`Struct`](Value::Struct) with the fields in definition order, arrays of `uint8`/`byte`/`char`
/// to [`Bytes`](Value::Bytes), of `float64` to [`F64s`](Value::F64s), of `float32` to
/// [`F32s`](Value::F32s) and all other arrays to [`List`](Value::List).
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Bool(bool),
    I64(i64),
    U64(u64),
    F64(f64),
    Str(String),
    Bytes(Vec<u8>),
    F64s(Vec<f64>),
    F32s(Vec<f32>),
    List(Vec<Value>),
    Struct(Vec<(String, Value)>),
}

/// Byte order of an encoded payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endian {
    Little,
    Big,
}

/// What went wrong at one field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Problem {
    #[error("truncated: needs {needed} bytes, {available} left")]
    Truncated { needed: usize, available: usize },
    #[error(
        "declared length {count} (at least {min_bytes} bytes) exceeds the {available} bytes left"
    )]
    LengthTooLarge {
        count: u64,
        min_bytes: u128,
        available: usize,
    },
    #[error("length {len} exceeds the bound {bound}")]
    BoundExceeded { len: usize, bound: usize },
    #[error("string is not NUL-terminated")]
    NotNulTerminated,
    #[error("invalid wide character code {0:#x}")]
    InvalidChar(u32),
    #[error("expected {expected}, found {found}")]
    WrongType {
        expected: String,
        found: &'static str,
    },
    #[error("value {value} is out of range for {ty}")]
    OutOfRange { value: String, ty: &'static str },
    #[error("missing field")]
    MissingField,
    #[error("unknown field `{0}` (not in the message definition)")]
    UnknownField(String),
    #[error("fixed array needs exactly {expected} elements, found {found}")]
    ArrayLength { expected: usize, found: usize },
    #[error("{0} is too large")]
    TooLarge(String),
    #[error("message type `{0}` is not in the registry")]
    UnknownType(String),
}

/// Why a payload cannot be decoded or a value cannot be encoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CdrError {
    #[error("unknown message type `{0}` (not in the schema registry)")]
    UnknownType(String),
    #[error("{type_name}: payload of {len} bytes has no 4-byte CDR encapsulation header")]
    MissingHeader { type_name: String, len: usize },
    #[error(
        "{type_name}: unsupported encapsulation {kind:#06x} (only 0x0000 CDR big endian and 0x0001 CDR little endian)"
    )]
    Encapsulation { type_name: String, kind: u16 },
    #[error("cannot decode {type_name}: field `{path}` at byte {offset}: {problem}")]
    Decode {
        type_name: String,
        path: String,
        offset: usize,
        problem: Problem,
    },
    #[error("cannot encode {type_name}: field `{path}` (output byte {offset}): {problem}")]
    Encode {
        type_name: String,
        path: String,
        offset: usize,
        problem: Problem,
    },
}

impl CdrError {
    /// The field path of a decode/encode error (`header.stamp.sec`, `name[2]`).
    pub fn path(&self) -> Option<&str> {
        match self {
            CdrError::Decode { path, .. } | CdrError::Encode { path, .. } => Some(path),
            _ => None,
        }
    }

    /// The field-level problem of a decode/encode error.
    pub fn problem(&self) -> Option<&Problem> {
        match self {
            CdrError::Decode { problem, .. } | CdrError::Encode { problem, .. } => Some(problem),
            _ => None,
        }
    }
}

/// Why a [`Value`] lookup or conversion failed; `path` is the lookup path (`(value)` for the
/// value itself).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ValueError {
    #[error("no field `{segment}` in `{path}`")]
    Missing { path: String, segment: String },
    #[error("`{path}` is {found}, expected {expected}")]
    WrongType {
        path: String,
        expected: &'static str,
        found: &'static str,
    },
    #[error("`{path}`: index {index} is out of range (length {len})")]
    OutOfBounds {
        path: String,
        index: usize,
        len: usize,
    },
    #[error("`{path}`: {value} does not fit in {target}")]
    OutOfRange {
        path: String,
        value: String,
        target: &'static str,
    },
    #[error("invalid value path `{0}`")]
    BadPath(String),
}

// ---------------------------------------------------------------------------------------------
// Value accessors

enum Seg<'p> {
    Field(&'p str),
    Index(usize),
}

fn parse_path(path: &str) -> Result<Vec<Seg<'_>>, ValueError> {
    let bad = || ValueError::BadPath(path.to_string());
    let mut segs = Vec::new();
    if path.is_empty() {
        return Ok(segs);
    }
    for part in path.split('.') {
        if part.is_empty() {
            return Err(bad());
        }
        let (name, mut rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if !name.is_empty() {
            if name.bytes().all(|b| b.is_ascii_digit()) {
                segs.push(Seg::Index(name.parse().map_err(|_| bad())?));
            } else {
                segs.push(Seg::Field(name));
            }
        } else if rest.is_empty() {
            return Err(bad());
        }
        while !rest.is_empty() {
            let close = rest.find(']').ok_or_else(bad)?;
            let idx = rest.get(1..close).ok_or_else(bad)?;
            if idx.is_empty() || !idx.bytes().all(|b| b.is_ascii_digit()) {
                return Err(bad());
            }
            segs.push(Seg::Index(idx.parse().map_err(|_| bad())?));
            rest = &rest[close + 1..];
            if !rest.is_empty() && !rest.starts_with('[') {
                return Err(bad());
            }
        }
    }
    Ok(segs)
}

fn shown(path: &str) -> String {
    if path.is_empty() {
        "(value)".to_string()
    } else {
        path.to_string()
    }
}

fn join(path: &str, seg: &str) -> String {
    if path.is_empty() {
        seg.to_string()
    } else {
        format!("{path}.{seg}")
    }
}

impl Value {
    /// A struct value from `(name, value)` pairs.
    pub fn structure<S: Into<String>>(fields: impl IntoIterator<Item = (S, Value)>) -> Value {
        Value::Struct(fields.into_iter().map(|(n, v)| (n.into(), v)).collect())
    }

    /// The variant's name, for messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Bool(_) => "a bool",
            Value::I64(_) => "a signed integer",
            Value::U64(_) => "an unsigned integer",
            Value::F64(_) => "a float",
            Value::Str(_) => "a string",
            Value::Bytes(_) => "a byte array",
            Value::F64s(_) => "a float64 array",
            Value::F32s(_) => "a float32 array",
            Value::List(_) => "a list",
            Value::Struct(_) => "a struct",
        }
    }

    /// The field `name` of a struct.
    pub fn field(&self, name: &str) -> Option<&Value> {
        match self {
            Value::Struct(fields) => fields.iter().find(|(n, _)| n == name).map(|(_, v)| v),
            _ => None,
        }
    }

    /// The value at `path`: field names separated by `.`, list indices as `name[i]` (or a
    /// numeric segment), e.g. `header.stamp.sec`, `name[0]`. The empty path is the value itself.
    pub fn get(&self, path: &str) -> Result<&Value, ValueError> {
        let mut cur = self;
        let mut walked = String::new();
        for seg in parse_path(path)? {
            cur = match seg {
                Seg::Field(name) => {
                    let Value::Struct(fields) = cur else {
                        return Err(ValueError::WrongType {
                            path: shown(&walked),
                            expected: "a struct",
                            found: cur.kind(),
                        });
                    };
                    let found = fields.iter().find(|(n, _)| n == name).map(|(_, v)| v);
                    let Some(v) = found else {
                        return Err(ValueError::Missing {
                            path: shown(&walked),
                            segment: name.to_string(),
                        });
                    };
                    walked = join(&walked, name);
                    v
                }
                Seg::Index(i) => {
                    let Value::List(items) = cur else {
                        return Err(ValueError::WrongType {
                            path: shown(&walked),
                            expected: "a list",
                            found: cur.kind(),
                        });
                    };
                    let Some(v) = items.get(i) else {
                        return Err(ValueError::OutOfBounds {
                            path: shown(&walked),
                            index: i,
                            len: items.len(),
                        });
                    };
                    walked = format!("{walked}[{i}]");
                    v
                }
            };
        }
        Ok(cur)
    }

    /// Mutable [`get`](Self::get).
    pub fn get_mut(&mut self, path: &str) -> Result<&mut Value, ValueError> {
        let segs = parse_path(path)?;
        let mut cur = self;
        let mut walked = String::new();
        for seg in segs {
            let kind = cur.kind();
            cur = match (seg, cur) {
                (Seg::Field(name), Value::Struct(fields)) => {
                    let Some((_, v)) = fields.iter_mut().find(|(n, _)| n == name) else {
                        return Err(ValueError::Missing {
                            path: shown(&walked),
                            segment: name.to_string(),
                        });
                    };
                    walked = join(&walked, name);
                    v
                }
                (Seg::Index(i), Value::List(items)) => {
                    let len = items.len();
                    let Some(v) = items.get_mut(i) else {
                        return Err(ValueError::OutOfBounds {
                            path: shown(&walked),
                            index: i,
                            len,
                        });
                    };
                    walked = format!("{walked}[{i}]");
                    v
                }
                (Seg::Field(_), _) => {
                    return Err(ValueError::WrongType {
                        path: shown(&walked),
                        expected: "a struct",
                        found: kind,
                    })
                }
                (Seg::Index(_), _) => {
                    return Err(ValueError::WrongType {
                        path: shown(&walked),
                        expected: "a list",
                        found: kind,
                    })
                }
            };
        }
        Ok(cur)
    }

    /// Replace the existing value at `path`.
    pub fn set(&mut self, path: &str, value: Value) -> Result<(), ValueError> {
        *self.get_mut(path)? = value;
        Ok(())
    }

    fn wrong(&self, path: &str, expected: &'static str) -> ValueError {
        ValueError::WrongType {
            path: shown(path),
            expected,
            found: self.kind(),
        }
    }

    fn bool_p(&self, path: &str) -> Result<bool, ValueError> {
        match self {
            Value::Bool(b) => Ok(*b),
            _ => Err(self.wrong(path, "a bool")),
        }
    }

    fn f64_p(&self, path: &str) -> Result<f64, ValueError> {
        match self {
            Value::F64(x) => Ok(*x),
            Value::I64(x) => Ok(*x as f64),
            Value::U64(x) => Ok(*x as f64),
            _ => Err(self.wrong(path, "a number")),
        }
    }

    fn i64_p(&self, path: &str) -> Result<i64, ValueError> {
        match self {
            Value::I64(x) => Ok(*x),
            Value::U64(x) => i64::try_from(*x).map_err(|_| ValueError::OutOfRange {
                path: shown(path),
                value: x.to_string(),
                target: "i64",
            }),
            _ => Err(self.wrong(path, "an integer")),
        }
    }

    fn u64_p(&self, path: &str) -> Result<u64, ValueError> {
        match self {
            Value::U64(x) => Ok(*x),
            Value::I64(x) => u64::try_from(*x).map_err(|_| ValueError::OutOfRange {
                path: shown(path),
                value: x.to_string(),
                target: "u64",
            }),
            _ => Err(self.wrong(path, "an integer")),
        }
    }

    fn str_p(&self, path: &str) -> Result<&str, ValueError> {
        match self {
            Value::Str(s) => Ok(s),
            _ => Err(self.wrong(path, "a string")),
        }
    }

    fn bytes_p(&self, path: &str) -> Result<&[u8], ValueError> {
        match self {
            Value::Bytes(b) => Ok(b),
            _ => Err(self.wrong(path, "a byte array")),
        }
    }

    fn f64s_p(&self, path: &str) -> Result<Cow<'_, [f64]>, ValueError> {
        match self {
            Value::F64s(v) => Ok(Cow::Borrowed(v)),
            Value::F32s(v) => Ok(Cow::Owned(v.iter().map(|&x| x as f64).collect())),
            Value::List(items) => items
                .iter()
                .enumerate()
                .map(|(i, v)| v.f64_p(&format!("{}[{i}]", shown(path))))
                .collect::<Result<Vec<_>, _>>()
                .map(Cow::Owned),
            _ => Err(self.wrong(path, "a numeric array")),
        }
    }

    fn list_p(&self, path: &str) -> Result<&[Value], ValueError> {
        match self {
            Value::List(v) => Ok(v),
            _ => Err(self.wrong(path, "a list")),
        }
    }

    fn strs_p(&self, path: &str) -> Result<Vec<&str>, ValueError> {
        self.list_p(path)?
            .iter()
            .enumerate()
            .map(|(i, v)| v.str_p(&format!("{}[{i}]", shown(path))))
            .collect()
    }

    /// A bool.
    pub fn as_bool(&self) -> Result<bool, ValueError> {
        self.bool_p("")
    }
    /// Any number as f64.
    pub fn as_f64(&self) -> Result<f64, ValueError> {
        self.f64_p("")
    }
    /// An integer as i64.
    pub fn as_i64(&self) -> Result<i64, ValueError> {
        self.i64_p("")
    }
    /// An integer as u64.
    pub fn as_u64(&self) -> Result<u64, ValueError> {
        self.u64_p("")
    }
    /// A string.
    pub fn as_str(&self) -> Result<&str, ValueError> {
        self.str_p("")
    }
    /// A byte array (`uint8[]`, `byte[]`, `char[]`, and their fixed/bounded forms).
    pub fn as_bytes(&self) -> Result<&[u8], ValueError> {
        self.bytes_p("")
    }
    /// A numeric array as f64 (borrowed from [`F64s`](Value::F64s), converted otherwise).
    pub fn as_f64s(&self) -> Result<Cow<'_, [f64]>, ValueError> {
        self.f64s_p("")
    }
    /// A list's elements.
    pub fn as_list(&self) -> Result<&[Value], ValueError> {
        self.list_p("")
    }
    /// A list of strings (`string[]`).
    pub fn as_strs(&self) -> Result<Vec<&str>, ValueError> {
        self.strs_p("")
    }
    /// A struct's fields.
    pub fn as_struct(&self) -> Result<&[(String, Value)], ValueError> {
        match self {
            Value::Struct(f) => Ok(f),
            _ => Err(self.wrong("", "a struct")),
        }
    }

    /// [`get`](Self::get) then [`as_bool`](Self::as_bool).
    pub fn bool_at(&self, path: &str) -> Result<bool, ValueError> {
        self.get(path)?.bool_p(path)
    }
    /// [`get`](Self::get) then [`as_f64`](Self::as_f64).
    pub fn f64_at(&self, path: &str) -> Result<f64, ValueError> {
        self.get(path)?.f64_p(path)
    }
    /// [`get`](Self::get) then [`as_i64`](Self::as_i64).
    pub fn i64_at(&self, path: &str) -> Result<i64, ValueError> {
        self.get(path)?.i64_p(path)
    }
    /// [`get`](Self::get) then [`as_u64`](Self::as_u64).
    pub fn u64_at(&self, path: &str) -> Result<u64, ValueError> {
        self.get(path)?.u64_p(path)
    }
    /// [`get`](Self::get) then [`as_str`](Self::as_str).
    pub fn str_at(&self, path: &str) -> Result<&str, ValueError> {
        self.get(path)?.str_p(path)
    }
    /// [`get`](Self::get) then [`as_bytes`](Self::as_bytes).
    pub fn bytes_at(&self, path: &str) -> Result<&[u8], ValueError> {
        self.get(path)?.bytes_p(path)
    }
    /// [`get`](Self::get) then [`as_f64s`](Self::as_f64s).
    pub fn f64s_at(&self, path: &str) -> Result<Cow<'_, [f64]>, ValueError> {
        self.get(path)?.f64s_p(path)
    }
    /// [`get`](Self::get) then [`as_list`](Self::as_list).
    pub fn list_at(&self, path: &str) -> Result<&[Value], ValueError> {
        self.get(path)?.list_p(path)
    }
    /// [`get`](Self::get) then [`as_strs`](Self::as_strs).
    pub fn strs_at(&self, path: &str) -> Result<Vec<&str>, ValueError> {
        self.get(path)?.strs_p(path)
    }

    /// A `builtin_interfaces/Time` (or `Duration`) at `path` (`sec`, `nanosec`) in nanoseconds.
    pub fn time_ns_at(&self, path: &str) -> Result<i64, ValueError> {
        let sec_path = join(path, "sec");
        let nsec_path = join(path, "nanosec");
        let sec = self.i64_at(&sec_path)?;
        let nsec = self.u64_at(&nsec_path)?;
        (sec as i128 * 1_000_000_000 + nsec as i128)
            .try_into()
            .map_err(|_| ValueError::OutOfRange {
                path: shown(path),
                value: format!("{sec} s + {nsec} ns"),
                target: "i64 nanoseconds",
            })
    }
}

impl From<bool> for Value {
    fn from(v: bool) -> Self {
        Value::Bool(v)
    }
}
impl From<i64> for Value {
    fn from(v: i64) -> Self {
        Value::I64(v)
    }
}
impl From<i32> for Value {
    fn from(v: i32) -> Self {
        Value::I64(v as i64)
    }
}
impl From<u64> for Value {
    fn from(v: u64) -> Self {
        Value::U64(v)
    }
}
impl From<u32> for Value {
    fn from(v: u32) -> Self {
        Value::U64(v as u64)
    }
}
impl From<f64> for Value {
    fn from(v: f64) -> Self {
        Value::F64(v)
    }
}
impl From<&str> for Value {
    fn from(v: &str) -> Self {
        Value::Str(v.to_string())
    }
}
impl From<String> for Value {
    fn from(v: String) -> Self {
        Value::Str(v)
    }
}
impl From<Vec<u8>> for Value {
    fn from(v: Vec<u8>) -> Self {
        Value::Bytes(v)
    }
}
impl From<Vec<f64>> for Value {
    fn from(v: Vec<f64>) -> Self {
        Value::F64s(v)
    }
}
impl From<Vec<f32>> for Value {
    fn from(v: Vec<f32>) -> Self {
        Value::F32s(v)
    }
}
impl From<Vec<Value>> for Value {
    fn from(v: Vec<Value>) -> Self {
        Value::List(v)
    }
}

// ---------------------------------------------------------------------------------------------
// Errors with a path built while unwinding (no cost on success)

enum PathPart {
    Field(String),
    Index(usize),
}

struct Fail {
    /// Offset relative to the first byte after the header.
    offset: usize,
    problem: Problem,
    /// Innermost first.
    rev_path: Vec<PathPart>,
}

impl Fail {
    fn at_field(mut self, name: &str) -> Fail {
        self.rev_path.push(PathPart::Field(name.to_string()));
        self
    }
    fn at_index(mut self, i: usize) -> Fail {
        self.rev_path.push(PathPart::Index(i));
        self
    }
    fn path(&self) -> String {
        let mut s = String::new();
        for part in self.rev_path.iter().rev() {
            match part {
                PathPart::Field(n) => {
                    if !s.is_empty() {
                        s.push('.');
                    }
                    s.push_str(n);
                }
                PathPart::Index(i) => s.push_str(&format!("[{i}]")),
            }
        }
        if s.is_empty() {
            s.push_str("(message)");
        }
        s
    }
    fn into_decode(self, type_name: &str) -> CdrError {
        CdrError::Decode {
            type_name: type_name.to_string(),
            path: self.path(),
            offset: self.offset + HEADER_LEN,
            problem: self.problem,
        }
    }
    fn into_encode(self, type_name: &str) -> CdrError {
        CdrError::Encode {
            type_name: type_name.to_string(),
            path: self.path(),
            offset: self.offset + HEADER_LEN,
            problem: self.problem,
        }
    }
}

type R<T> = Result<T, Fail>;

fn fail(offset: usize, problem: Problem) -> Fail {
    Fail {
        offset,
        problem,
        rev_path: Vec::new(),
    }
}

fn lookup<'r>(reg: &'r MsgRegistry, name: &str, offset: usize) -> R<&'r MsgDef> {
    reg.get(name)
        .ok_or_else(|| fail(offset, Problem::UnknownType(name.to_string())))
}

// ---------------------------------------------------------------------------------------------
// Decoder

/// Decode one CDR payload (header included) of message type `type_name`.
pub fn decode(registry: &MsgRegistry, type_name: &str, bytes: &[u8]) -> Result<Value, CdrError> {
    let def = registry
        .get(type_name)
        .ok_or_else(|| CdrError::UnknownType(type_name.to_string()))?;
    if bytes.len() < HEADER_LEN {
        return Err(CdrError::MissingHeader {
            type_name: def.name.clone(),
            len: bytes.len(),
        });
    }
    let kind = u16::from_be_bytes([bytes[0], bytes[1]]);
    let big = match kind {
        0x0000 => true,
        0x0001 => false,
        _ => {
            return Err(CdrError::Encapsulation {
                type_name: def.name.clone(),
                kind,
            })
        }
    };
    let mut r = Reader {
        data: &bytes[HEADER_LEN..],
        pos: 0,
        big,
    };
    r.message(registry, def)
        .map_err(|f| f.into_decode(&def.name))
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    big: bool,
}

macro_rules! read_num {
    ($self:ident, $t:ty) => {{
        const N: usize = std::mem::size_of::<$t>();
        let s = $self.fetch(N, N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        if $self.big {
            <$t>::from_be_bytes(a)
        } else {
            <$t>::from_le_bytes(a)
        }
    }};
}

macro_rules! decode_nums {
    ($self:ident, $t:ty, $bytes:expr, $wrap:expr) => {{
        const N: usize = std::mem::size_of::<$t>();
        let big = $self.big;
        $bytes
            .chunks_exact(N)
            .map(|c| {
                let mut a = [0u8; N];
                a.copy_from_slice(c);
                $wrap(if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                })
            })
            .collect()
    }};
}

impl<'a> Reader<'a> {
    fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    /// Align to `align`, then take `n` bytes; the error points at the unaligned start.
    fn fetch(&mut self, align: usize, n: usize) -> R<&'a [u8]> {
        let start = self.pos;
        let pad = (align - start % align) % align;
        let available = self.remaining();
        if pad > available || n > available - pad {
            return Err(fail(
                start,
                Problem::Truncated {
                    needed: pad.saturating_add(n),
                    available,
                },
            ));
        }
        let from = start + pad;
        self.pos = from + n;
        Ok(&self.data[from..from + n])
    }

    fn u32(&mut self) -> R<u32> {
        Ok(read_num!(self, u32))
    }

    fn message(&mut self, reg: &MsgRegistry, def: &MsgDef) -> R<Value> {
        if def.fields.is_empty() {
            // rosidl's `structure_needs_at_least_one_member` byte.
            if self.remaining() > 0 {
                self.pos += 1;
            }
            return Ok(Value::Struct(Vec::new()));
        }
        let mut out = Vec::with_capacity(def.fields.len());
        for f in &def.fields {
            let v = self.field(reg, &f.ty).map_err(|e| e.at_field(&f.name))?;
            out.push((f.name.clone(), v));
        }
        Ok(Value::Struct(out))
    }

    fn field(&mut self, reg: &MsgRegistry, ty: &FieldType) -> R<Value> {
        match ty.arity {
            Arity::Single => self.single(reg, &ty.base),
            Arity::Fixed(n) => self.elements(reg, &ty.base, n, self.pos),
            Arity::Bounded(_) | Arity::Unbounded => {
                let at = self.pos;
                let count = self.u32()? as usize;
                if let Arity::Bounded(bound) = ty.arity {
                    if count > bound {
                        return Err(fail(at, Problem::BoundExceeded { len: count, bound }));
                    }
                }
                self.elements(reg, &ty.base, count, at)
            }
        }
    }

    fn single(&mut self, reg: &MsgRegistry, base: &BaseType) -> R<Value> {
        match base {
            BaseType::Primitive(p) => self.primitive(*p),
            BaseType::String { bound } => self.string(*bound).map(Value::Str),
            BaseType::WString { bound } => self.wstring(*bound).map(Value::Str),
            BaseType::Msg(name) => {
                let def = lookup(reg, name, self.pos)?;
                self.message(reg, def)
            }
        }
    }

    fn primitive(&mut self, p: Primitive) -> R<Value> {
        Ok(match p {
            Primitive::Bool => Value::Bool(read_num!(self, u8) != 0),
            Primitive::Byte | Primitive::Char | Primitive::UInt8 => {
                Value::U64(read_num!(self, u8) as u64)
            }
            Primitive::Int8 => Value::I64(read_num!(self, i8) as i64),
            Primitive::Int16 => Value::I64(read_num!(self, i16) as i64),
            Primitive::UInt16 => Value::U64(read_num!(self, u16) as u64),
            Primitive::Int32 => Value::I64(read_num!(self, i32) as i64),
            Primitive::UInt32 => Value::U64(read_num!(self, u32) as u64),
            Primitive::Int64 => Value::I64(read_num!(self, i64)),
            Primitive::UInt64 => Value::U64(read_num!(self, u64)),
            Primitive::Float32 => Value::F64(read_num!(self, f32) as f64),
            Primitive::Float64 => Value::F64(read_num!(self, f64)),
        })
    }

    fn string(&mut self, bound: Option<usize>) -> R<String> {
        let at = self.pos;
        let len = self.u32()? as usize;
        if len == 0 {
            return Ok(String::new());
        }
        if let Some(b) = bound {
            if len - 1 > b {
                return Err(fail(
                    at,
                    Problem::BoundExceeded {
                        len: len - 1,
                        bound: b,
                    },
                ));
            }
        }
        if len > self.remaining() {
            return Err(fail(
                at,
                Problem::LengthTooLarge {
                    count: len as u64,
                    min_bytes: len as u128,
                    available: self.remaining(),
                },
            ));
        }
        let bytes = self.fetch(1, len)?;
        let (body, nul) = bytes.split_at(len - 1);
        if nul != [0] {
            return Err(fail(at, Problem::NotNulTerminated));
        }
        Ok(String::from_utf8_lossy(body).into_owned())
    }

    fn wstring(&mut self, bound: Option<usize>) -> R<String> {
        let at = self.pos;
        let count = self.u32()? as usize;
        if let Some(b) = bound {
            if count > b {
                return Err(fail(
                    at,
                    Problem::BoundExceeded {
                        len: count,
                        bound: b,
                    },
                ));
            }
        }
        if count == 0 {
            return Ok(String::new());
        }
        let available = self.remaining();
        if (count as u128) * 4 > available as u128 {
            return Err(fail(
                at,
                Problem::LengthTooLarge {
                    count: count as u64,
                    min_bytes: count as u128 * 4,
                    available,
                },
            ));
        }
        let bytes = self.fetch(4, count * 4)?;
        let codes: Vec<u32> = decode_nums!(self, u32, bytes, |x| x);
        codes
            .into_iter()
            .map(|c| char::from_u32(c).ok_or_else(|| fail(at, Problem::InvalidChar(c))))
            .collect()
    }

    /// `count` elements of `base`; `at` is where the count (or the fixed array) starts.
    fn elements(
        &mut self,
        reg: &MsgRegistry,
        base: &BaseType,
        count: usize,
        at: usize,
    ) -> R<Value> {
        let min_elem = match base {
            BaseType::Primitive(p) => p.size(),
            BaseType::String { .. } | BaseType::WString { .. } => 4,
            // Every message occupies at least one byte.
            BaseType::Msg(_) => 1,
        };
        let available = self.remaining();
        let min_bytes = count as u128 * min_elem as u128;
        if min_bytes > available as u128 {
            return Err(fail(
                at,
                Problem::LengthTooLarge {
                    count: count as u64,
                    min_bytes,
                    available,
                },
            ));
        }
        if let BaseType::Primitive(p) = base {
            let p = *p;
            if count == 0 {
                // No alignment padding for an empty sequence.
                return Ok(empty_array(p));
            }
            let size = p.size();
            let bytes = self.fetch(size, count * size)?;
            return Ok(match p {
                Primitive::Byte | Primitive::Char | Primitive::UInt8 => {
                    Value::Bytes(bytes.to_vec())
                }
                Primitive::Float64 => Value::F64s(decode_nums!(self, f64, bytes, |x| x)),
                Primitive::Float32 => Value::F32s(decode_nums!(self, f32, bytes, |x| x)),
                Primitive::Bool => {
                    Value::List(bytes.iter().map(|&b| Value::Bool(b != 0)).collect())
                }
                Primitive::Int8 => {
                    Value::List(bytes.iter().map(|&b| Value::I64(b as i8 as i64)).collect())
                }
                Primitive::Int16 => {
                    Value::List(decode_nums!(self, i16, bytes, |x| Value::I64(x as i64)))
                }
                Primitive::UInt16 => {
                    Value::List(decode_nums!(self, u16, bytes, |x| Value::U64(x as u64)))
                }
                Primitive::Int32 => {
                    Value::List(decode_nums!(self, i32, bytes, |x| Value::I64(x as i64)))
                }
                Primitive::UInt32 => {
                    Value::List(decode_nums!(self, u32, bytes, |x| Value::U64(x as u64)))
                }
                Primitive::Int64 => Value::List(decode_nums!(self, i64, bytes, Value::I64)),
                Primitive::UInt64 => Value::List(decode_nums!(self, u64, bytes, Value::U64)),
            });
        }
        let mut items = Vec::with_capacity(count.min(MAX_PREALLOC));
        for i in 0..count {
            let v = self.single(reg, base).map_err(|e| e.at_index(i))?;
            items.push(v);
        }
        Ok(Value::List(items))
    }
}

fn empty_array(p: Primitive) -> Value {
    match p {
        Primitive::Byte | Primitive::Char | Primitive::UInt8 => Value::Bytes(Vec::new()),
        Primitive::Float64 => Value::F64s(Vec::new()),
        Primitive::Float32 => Value::F32s(Vec::new()),
        _ => Value::List(Vec::new()),
    }
}

// ---------------------------------------------------------------------------------------------
// Encoder

/// Encode `value` as a little-endian CDR payload (header included) of type `type_name`.
///
/// `value` must be a [`Value::Struct`] with exactly the definition's fields (any order). Numbers
/// are accepted in any numeric variant that fits the field type (range-checked); `uint8`-like
/// arrays as [`Bytes`](Value::Bytes) or a [`List`](Value::List) of integers; float arrays as
/// [`F64s`](Value::F64s), [`F32s`](Value::F32s) or a list of numbers. See [`default_value`] for
/// a starting point.
pub fn encode(registry: &MsgRegistry, type_name: &str, value: &Value) -> Result<Vec<u8>, CdrError> {
    encode_with(registry, type_name, value, Endian::Little)
}

/// [`encode`] with a chosen byte order.
pub fn encode_with(
    registry: &MsgRegistry,
    type_name: &str,
    value: &Value,
    endian: Endian,
) -> Result<Vec<u8>, CdrError> {
    let def = registry
        .get(type_name)
        .ok_or_else(|| CdrError::UnknownType(type_name.to_string()))?;
    let big = endian == Endian::Big;
    let mut w = Writer {
        buf: vec![0, if big { 0 } else { 1 }, 0, 0],
        big,
    };
    w.message(registry, def, value)
        .map_err(|f| f.into_encode(&def.name))?;
    Ok(w.buf)
}

struct Writer {
    buf: Vec<u8>,
    big: bool,
}

macro_rules! put_num {
    ($self:ident, $t:ty, $v:expr) => {{
        let v: $t = $v;
        $self.pad(std::mem::size_of::<$t>());
        if $self.big {
            $self.buf.extend_from_slice(&v.to_be_bytes());
        } else {
            $self.buf.extend_from_slice(&v.to_le_bytes());
        }
    }};
}

fn wrong(expected: impl Into<String>, v: &Value, at: usize) -> Fail {
    fail(
        at,
        Problem::WrongType {
            expected: expected.into(),
            found: v.kind(),
        },
    )
}

fn value_len(v: &Value, at: usize) -> R<usize> {
    match v {
        Value::Bytes(b) => Ok(b.len()),
        Value::F64s(x) => Ok(x.len()),
        Value::F32s(x) => Ok(x.len()),
        Value::List(x) => Ok(x.len()),
        _ => Err(wrong("an array", v, at)),
    }
}

impl Writer {
    fn pos(&self) -> usize {
        self.buf.len() - HEADER_LEN
    }

    fn pad(&mut self, align: usize) {
        let pad = (align - self.pos() % align) % align;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    fn u32_len(&mut self, len: usize, what: &str) -> R<()> {
        let n = u32::try_from(len)
            .map_err(|_| fail(self.pos(), Problem::TooLarge(format!("{what} of {len}"))))?;
        put_num!(self, u32, n);
        Ok(())
    }

    fn message(&mut self, reg: &MsgRegistry, def: &MsgDef, v: &Value) -> R<()> {
        let Value::Struct(fields) = v else {
            return Err(wrong(format!("a struct ({})", def.name), v, self.pos()));
        };
        if let Some((name, _)) = fields.iter().find(|(n, _)| def.field(n).is_none()) {
            return Err(fail(self.pos(), Problem::UnknownField(name.clone())));
        }
        if def.fields.is_empty() {
            put_num!(self, u8, 0);
            return Ok(());
        }
        for (i, f) in def.fields.iter().enumerate() {
            let val = match fields.get(i) {
                Some((n, val)) if *n == f.name => val,
                _ => match fields.iter().find(|(n, _)| *n == f.name) {
                    Some((_, val)) => val,
                    None => return Err(fail(self.pos(), Problem::MissingField).at_field(&f.name)),
                },
            };
            self.field(reg, &f.ty, val)
                .map_err(|e| e.at_field(&f.name))?;
        }
        Ok(())
    }

    fn field(&mut self, reg: &MsgRegistry, ty: &FieldType, v: &Value) -> R<()> {
        match ty.arity {
            Arity::Single => self.single(reg, &ty.base, v),
            Arity::Fixed(n) => {
                let len = value_len(v, self.pos())?;
                if len != n {
                    return Err(fail(
                        self.pos(),
                        Problem::ArrayLength {
                            expected: n,
                            found: len,
                        },
                    ));
                }
                self.elements(reg, &ty.base, v)
            }
            Arity::Bounded(_) | Arity::Unbounded => {
                let len = value_len(v, self.pos())?;
                if let Arity::Bounded(bound) = ty.arity {
                    if len > bound {
                        return Err(fail(self.pos(), Problem::BoundExceeded { len, bound }));
                    }
                }
                self.u32_len(len, "sequence length")?;
                self.elements(reg, &ty.base, v)
            }
        }
    }

    fn single(&mut self, reg: &MsgRegistry, base: &BaseType, v: &Value) -> R<()> {
        match base {
            BaseType::Primitive(p) => self.primitive(*p, v),
            BaseType::String { bound } => {
                let Value::Str(s) = v else {
                    return Err(wrong("a string", v, self.pos()));
                };
                if let Some(b) = bound {
                    if s.len() > *b {
                        return Err(fail(
                            self.pos(),
                            Problem::BoundExceeded {
                                len: s.len(),
                                bound: *b,
                            },
                        ));
                    }
                }
                self.u32_len(s.len() + 1, "string length")?;
                self.buf.extend_from_slice(s.as_bytes());
                self.buf.push(0);
                Ok(())
            }
            BaseType::WString { bound } => {
                let Value::Str(s) = v else {
                    return Err(wrong("a string", v, self.pos()));
                };
                let n = s.chars().count();
                if let Some(b) = bound {
                    if n > *b {
                        return Err(fail(
                            self.pos(),
                            Problem::BoundExceeded { len: n, bound: *b },
                        ));
                    }
                }
                self.u32_len(n, "wstring length")?;
                for c in s.chars() {
                    put_num!(self, u32, c as u32);
                }
                Ok(())
            }
            BaseType::Msg(name) => {
                let def = lookup(reg, name, self.pos())?;
                self.message(reg, def, v)
            }
        }
    }

    fn primitive(&mut self, p: Primitive, v: &Value) -> R<()> {
        let at = self.pos();
        match p {
            Primitive::Bool => match v {
                Value::Bool(b) => put_num!(self, u8, *b as u8),
                _ => return Err(wrong("a bool", v, at)),
            },
            Primitive::Float32 | Primitive::Float64 => {
                let x = match v {
                    Value::F64(x) => *x,
                    Value::I64(x) => *x as f64,
                    Value::U64(x) => *x as f64,
                    _ => return Err(wrong("a number", v, at)),
                };
                if p == Primitive::Float32 {
                    put_num!(self, f32, x as f32);
                } else {
                    put_num!(self, f64, x);
                }
            }
            _ => {
                let x: i128 = match v {
                    Value::I64(x) => *x as i128,
                    Value::U64(x) => *x as i128,
                    _ => return Err(wrong("an integer", v, at)),
                };
                let (lo, hi) = p.int_range().unwrap_or((0, 0));
                if x < lo || x > hi {
                    return Err(fail(
                        at,
                        Problem::OutOfRange {
                            value: x.to_string(),
                            ty: p.name(),
                        },
                    ));
                }
                match p.size() {
                    1 => put_num!(self, u8, x as u8),
                    2 => put_num!(self, u16, x as u16),
                    4 => put_num!(self, u32, x as u32),
                    _ => put_num!(self, u64, x as u64),
                }
            }
        }
        Ok(())
    }

    fn elements(&mut self, reg: &MsgRegistry, base: &BaseType, v: &Value) -> R<()> {
        if let BaseType::Primitive(p) = base {
            let p = *p;
            match v {
                Value::Bytes(b) if p.is_byte_like() => {
                    self.buf.extend_from_slice(b);
                    return Ok(());
                }
                Value::F64s(x) if matches!(p, Primitive::Float64 | Primitive::Float32) => {
                    for &e in x {
                        if p == Primitive::Float64 {
                            put_num!(self, f64, e);
                        } else {
                            put_num!(self, f32, e as f32);
                        }
                    }
                    return Ok(());
                }
                Value::F32s(x) if matches!(p, Primitive::Float64 | Primitive::Float32) => {
                    for &e in x {
                        if p == Primitive::Float64 {
                            put_num!(self, f64, e as f64);
                        } else {
                            put_num!(self, f32, e);
                        }
                    }
                    return Ok(());
                }
                Value::List(_) => {}
                _ => return Err(wrong(format!("a {}[] value", p.name()), v, self.pos())),
            }
        }
        let Value::List(items) = v else {
            return Err(wrong(format!("a list of {base}"), v, self.pos()));
        };
        for (i, item) in items.iter().enumerate() {
            self.single(reg, base, item).map_err(|e| e.at_index(i))?;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Default values

/// A value of type `type_name` with every field at its `.msg` default (when it has a scalar
/// default) or zero / empty: sequences empty, fixed arrays filled, nested messages built the
/// same way. A convenient start for [`encode`]: fill in fields with [`Value::set`].
pub fn default_value(registry: &MsgRegistry, type_name: &str) -> Result<Value, CdrError> {
    let def = registry
        .get(type_name)
        .ok_or_else(|| CdrError::UnknownType(type_name.to_string()))?;
    let mut budget = MAX_DEFAULT_VALUES;
    default_message(registry, def, &mut budget).map_err(|f| f.into_encode(&def.name))
}

fn spend(budget: &mut usize, n: usize) -> R<()> {
    if n > *budget {
        return Err(fail(
            0,
            Problem::TooLarge(format!(
                "a default value of more than {MAX_DEFAULT_VALUES} elements"
            )),
        ));
    }
    *budget -= n;
    Ok(())
}

fn default_message(reg: &MsgRegistry, def: &MsgDef, budget: &mut usize) -> R<Value> {
    let mut out = Vec::with_capacity(def.fields.len());
    for f in &def.fields {
        let v = default_field(reg, &f.ty, f.default.as_deref(), budget)
            .map_err(|e| e.at_field(&f.name))?;
        out.push((f.name.clone(), v));
    }
    Ok(Value::Struct(out))
}

fn const_to_value(c: ConstValue) -> Value {
    match c {
        ConstValue::Bool(b) => Value::Bool(b),
        ConstValue::Int(i) => Value::I64(i),
        ConstValue::UInt(u) => Value::U64(u),
        ConstValue::Float(x) => Value::F64(x),
        ConstValue::Str(s) => Value::Str(s),
    }
}

fn zero(reg: &MsgRegistry, base: &BaseType, budget: &mut usize) -> R<Value> {
    spend(budget, 1)?;
    Ok(match base {
        BaseType::Primitive(p) => match p {
            Primitive::Bool => Value::Bool(false),
            Primitive::Float32 | Primitive::Float64 => Value::F64(0.0),
            p if p.is_signed_int() => Value::I64(0),
            _ => Value::U64(0),
        },
        BaseType::String { .. } | BaseType::WString { .. } => Value::Str(String::new()),
        BaseType::Msg(name) => {
            let def = lookup(reg, name, 0)?;
            default_message(reg, def, budget)?
        }
    })
}

fn default_field(
    reg: &MsgRegistry,
    ty: &FieldType,
    default: Option<&str>,
    budget: &mut usize,
) -> R<Value> {
    match ty.arity {
        Arity::Single => {
            if let (Some(text), false) = (default, matches!(ty.base, BaseType::Msg(_))) {
                if let Ok(c) = parse_const(&ty.base, text) {
                    spend(budget, 1)?;
                    return Ok(const_to_value(c));
                }
            }
            zero(reg, &ty.base, budget)
        }
        Arity::Bounded(_) | Arity::Unbounded => Ok(match &ty.base {
            BaseType::Primitive(p) => empty_array(*p),
            _ => Value::List(Vec::new()),
        }),
        Arity::Fixed(n) => {
            if let BaseType::Primitive(p) = &ty.base {
                spend(budget, n)?;
                return Ok(match p {
                    p if p.is_byte_like() => Value::Bytes(vec![0; n]),
                    Primitive::Float64 => Value::F64s(vec![0.0; n]),
                    Primitive::Float32 => Value::F32s(vec![0.0; n]),
                    _ => {
                        let z = zero(reg, &ty.base, budget)?;
                        Value::List(vec![z; n])
                    }
                });
            }
            let mut items = Vec::with_capacity(n.min(MAX_PREALLOC));
            for _ in 0..n {
                items.push(zero(reg, &ty.base, budget)?);
            }
            Ok(Value::List(items))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::ros_msg::schemas;
    use super::*;

    fn reg(name: &str, text: &str) -> MsgRegistry {
        MsgRegistry::from_schema(name, text).unwrap_or_else(|e| panic!("{e}"))
    }

    fn time(sec: i32, nanosec: u32) -> Value {
        Value::structure([("sec", Value::from(sec)), ("nanosec", Value::from(nanosec))])
    }

    fn header(sec: i32, nanosec: u32, frame: &str) -> Value {
        Value::structure([
            ("stamp", time(sec, nanosec)),
            ("frame_id", Value::from(frame)),
        ])
    }

    fn joint_state() -> Value {
        Value::structure([
            ("header", header(1, 2, "base")),
            ("name", Value::List(vec!["j1".into()])),
            ("position", Value::F64s(vec![1.5])),
            ("velocity", Value::F64s(vec![])),
            ("effort", Value::F64s(vec![-2.0])),
        ])
    }

    /// The JointState above, written out by hand from the CDR rules (offsets after the header).
    const JOINT_STATE_LE: &[u8] = &[
        0x00, 0x01, 0x00, 0x00, // encapsulation: CDR little endian
        0x01, 0x00, 0x00, 0x00, // 0: header.stamp.sec = 1
        0x02, 0x00, 0x00, 0x00, // 4: header.stamp.nanosec = 2
        0x05, 0x00, 0x00, 0x00, // 8: frame_id length 5 (with NUL)
        b'b', b'a', b's', b'e', 0x00, // 12: "base\0"
        0x00, 0x00, 0x00, // 17: pad to 20
        0x01, 0x00, 0x00, 0x00, // 20: name count 1
        0x03, 0x00, 0x00, 0x00, // 24: length 3
        b'j', b'1', 0x00, // 28: "j1\0"
        0x00, // 31: pad to 32
        0x01, 0x00, 0x00, 0x00, // 32: position count 1
        0x00, 0x00, 0x00, 0x00, // 36: pad to 40 (float64 alignment)
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xF8, 0x3F, // 40: 1.5
        0x00, 0x00, 0x00, 0x00, // 48: velocity count 0 (no padding after an empty sequence)
        0x01, 0x00, 0x00, 0x00, // 52: effort count 1
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xC0, // 56: -2.0
    ];

    const JOINT_STATE_BE: &[u8] = &[
        0x00, 0x00, 0x00, 0x00, // encapsulation: CDR big endian
        0x00, 0x00, 0x00, 0x01, // sec
        0x00, 0x00, 0x00, 0x02, // nanosec
        0x00, 0x00, 0x00, 0x05, b'b', b'a', b's', b'e', 0x00, 0x00, 0x00, 0x00, // frame_id
        0x00, 0x00, 0x00, 0x01, // name count
        0x00, 0x00, 0x00, 0x03, b'j', b'1', 0x00, 0x00, // "j1" + pad
        0x00, 0x00, 0x00, 0x01, 0x00, 0x00, 0x00, 0x00, // position count + pad
        0x3F, 0xF8, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // 1.5
        0x00, 0x00, 0x00, 0x00, // velocity count 0
        0x00, 0x00, 0x00, 0x01, // effort count
        0xC0, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, // -2.0
    ];

    #[test]
    fn joint_state_byte_exact_encoding() {
        let r = reg("sensor_msgs/msg/JointState", schemas::JOINT_STATE);
        let bytes = encode(&r, "sensor_msgs/msg/JointState", &joint_state()).unwrap();
        assert_eq!(bytes, JOINT_STATE_LE);
        let be = encode_with(&r, "sensor_msgs/JointState", &joint_state(), Endian::Big).unwrap();
        assert_eq!(be, JOINT_STATE_BE);
    }

    #[test]
    fn joint_state_decodes_little_and_big_endian() {
        let r = reg("sensor_msgs/msg/JointState", schemas::JOINT_STATE);
        for bytes in [JOINT_STATE_LE, JOINT_STATE_BE] {
            let v = decode(&r, "sensor_msgs/msg/JointState", bytes).unwrap();
            assert_eq!(v, joint_state());
            assert_eq!(v.i64_at("header.stamp.sec").unwrap(), 1);
            assert_eq!(v.u64_at("header.stamp.nanosec").unwrap(), 2);
            assert_eq!(v.time_ns_at("header.stamp").unwrap(), 1_000_000_002);
            assert_eq!(v.str_at("header.frame_id").unwrap(), "base");
            assert_eq!(v.strs_at("name").unwrap(), vec!["j1"]);
            assert_eq!(v.str_at("name[0]").unwrap(), "j1");
            assert_eq!(&*v.f64s_at("position").unwrap(), &[1.5]);
            assert!(v.f64s_at("velocity").unwrap().is_empty());
            assert_eq!(&*v.f64s_at("effort").unwrap(), &[-2.0]);
        }
        // Options bytes are ignored.
        let mut with_options = JOINT_STATE_LE.to_vec();
        with_options[2] = 0x12;
        with_options[3] = 0x03;
        assert_eq!(
            decode(&r, "sensor_msgs/JointState", &with_options).unwrap(),
            joint_state()
        );
        // Trailing slack after the last field is ignored.
        with_options.extend_from_slice(&[0, 0, 0]);
        assert_eq!(
            decode(&r, "sensor_msgs/JointState", &with_options).unwrap(),
            joint_state()
        );
    }

    /// Aligning an empty float64 sequence (wrong) would shift `effort` and misread it.
    #[test]
    fn empty_sequence_has_no_padding() {
        let r = reg("sensor_msgs/msg/JointState", schemas::JOINT_STATE);
        let mut v = joint_state();
        v.set("position", Value::F64s(vec![])).unwrap();
        v.set("velocity", Value::F64s(vec![])).unwrap();
        let bytes = encode(&r, "sensor_msgs/msg/JointState", &v).unwrap();
        // ... name ends at 31; pad to 32; counts at 32, 36, 40; pad 44..48; -2.0 at 48.
        assert_eq!(bytes.len(), HEADER_LEN + 56);
        assert_eq!(
            &bytes[HEADER_LEN + 32..HEADER_LEN + 48],
            &[0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0]
        );
        assert_eq!(decode(&r, "sensor_msgs/msg/JointState", &bytes).unwrap(), v);
    }

    fn camera_info() -> Value {
        Value::structure([
            (
                "header",
                header(1_700_000_000, 999_999_999, "left_wrist_optical"),
            ),
            ("height", Value::from(720u32)),
            ("width", Value::from(1280u32)),
            ("distortion_model", "plumb_bob".into()),
            ("d", Value::F64s(vec![-0.1, 0.01, 0.001, -0.002, 0.0])),
            (
                "k",
                Value::F64s(vec![600.0, 0.0, 640.0, 0.0, 601.0, 360.0, 0.0, 0.0, 1.0]),
            ),
            (
                "r",
                Value::F64s(vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
            ),
            (
                "p",
                Value::F64s(vec![
                    600.0, 0.0, 640.0, 0.0, 0.0, 601.0, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                ]),
            ),
            ("binning_x", Value::from(0u32)),
            ("binning_y", Value::from(2u32)),
            (
                "roi",
                Value::structure([
                    ("x_offset", Value::from(3u32)),
                    ("y_offset", Value::from(4u32)),
                    ("height", Value::from(5u32)),
                    ("width", Value::from(6u32)),
                    ("do_rectify", Value::Bool(true)),
                ]),
            ),
        ])
    }

    fn samples() -> Vec<(&'static str, &'static str, Value)> {
        let jpeg: Vec<u8> = (0..1000u32).map(|i| (i * 7 % 256) as u8).collect();
        vec![
            ("sensor_msgs/msg/JointState", schemas::JOINT_STATE, {
                Value::structure([
                    ("header", header(-5, 7, "")),
                    (
                        "name",
                        Value::List(vec![
                            "left_shoulder_pan_joint".into(),
                            "é".into(),
                            "".into(),
                        ]),
                    ),
                    ("position", Value::F64s(vec![0.1, -0.2, 3.5])),
                    ("velocity", Value::F64s(vec![])),
                    ("effort", Value::F64s(vec![1e-300, f64::MAX, -0.0])),
                ])
            }),
            (
                "sensor_msgs/msg/CompressedImage",
                schemas::COMPRESSED_IMAGE,
                {
                    Value::structure([
                        ("header", header(10, 20, "cam")),
                        ("format", "rgb8; jpeg compressed bgr8".into()),
                        ("data", Value::Bytes(jpeg.clone())),
                    ])
                },
            ),
            ("sensor_msgs/msg/Image", schemas::IMAGE, {
                Value::structure([
                    ("header", header(11, 21, "cam")),
                    ("height", Value::from(2u32)),
                    ("width", Value::from(3u32)),
                    ("encoding", "rgb8".into()),
                    ("is_bigendian", Value::from(0u32)),
                    ("step", Value::from(9u32)),
                    ("data", Value::Bytes((0..18).collect())),
                ])
            }),
            (
                "sensor_msgs/msg/CameraInfo",
                schemas::CAMERA_INFO,
                camera_info(),
            ),
            ("geometry_msgs/msg/PoseStamped", schemas::POSE_STAMPED, {
                Value::structure([
                    ("header", header(3, 4, "world")),
                    (
                        "pose",
                        Value::structure([
                            (
                                "position",
                                Value::structure([
                                    ("x", Value::F64(0.5)),
                                    ("y", Value::F64(-0.25)),
                                    ("z", Value::F64(1.0)),
                                ]),
                            ),
                            (
                                "orientation",
                                Value::structure([
                                    ("x", Value::F64(0.0)),
                                    ("y", Value::F64(0.0)),
                                    ("z", Value::F64(0.6)),
                                    ("w", Value::F64(0.8)),
                                ]),
                            ),
                        ]),
                    ),
                ])
            }),
            (
                "std_msgs/msg/Float64",
                schemas::FLOAT64,
                Value::structure([("data", Value::F64(0.75))]),
            ),
            (
                "std_msgs/msg/Bool",
                schemas::BOOL,
                Value::structure([("data", Value::Bool(true))]),
            ),
            (
                "std_msgs/msg/Header",
                schemas::HEADER,
                header(i32::MIN, u32::MAX, "x"),
            ),
            (
                "builtin_interfaces/msg/Time",
                schemas::TIME,
                time(i32::MAX, 999_999_999),
            ),
            (
                "builtin_interfaces/msg/Duration",
                schemas::DURATION,
                time(-1, 1),
            ),
        ]
    }

    #[test]
    fn reference_messages_round_trip_both_endians() {
        for (name, text, value) in samples() {
            let r = reg(name, text);
            for endian in [Endian::Little, Endian::Big] {
                let bytes = encode_with(&r, name, &value, endian).unwrap();
                let back = decode(&r, name, &bytes).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(back, value, "{name} {endian:?}");
            }
        }
    }

    #[test]
    fn camera_info_accessors() {
        let r = reg("sensor_msgs/msg/CameraInfo", schemas::CAMERA_INFO);
        let bytes = encode(&r, "sensor_msgs/CameraInfo", &camera_info()).unwrap();
        let v = decode(&r, "sensor_msgs/CameraInfo", &bytes).unwrap();
        assert_eq!(v.str_at("distortion_model").unwrap(), "plumb_bob");
        assert_eq!(v.f64s_at("k").unwrap()[2], 640.0);
        assert_eq!(v.f64s_at("p").unwrap().len(), 12);
        assert_eq!(v.u64_at("width").unwrap(), 1280);
        assert!(v.bool_at("roi.do_rectify").unwrap());
        assert_eq!(v.f64_at("roi.width").unwrap(), 6.0);
        assert_eq!(
            v.time_ns_at("header.stamp").unwrap(),
            1_700_000_000 * 1_000_000_000 + 999_999_999
        );
    }

    const ALL_TYPES: &str = r#"# every field kind
uint8 MODE_A=1
string NAME="n # x"
bool b
byte by
char ch
int8 i8
uint8 u8
int16 i16
uint16 u16
int32 i32
uint32 u32
int64 i64
uint64 u64
float32 f32
float64 f64
string s
string<=5 bs
wstring ws
wstring<=3 bws
bool[] bools
byte[3] bytes3
char[] chars
int8[] i8s
uint8[<=4] u8s
int16[2] i16s
uint16[] u16s
int32[] i32s
uint32[2] u32s
int64[] i64s
uint64[] u64s
float32[] f32s
float32[3] f32_fixed
float64[4] f64_fixed
float64[<=3] f64_bounded
string[] strs
string<=3[2] bstrs
wstring[] wstrs
Inner inner
Inner[] inners
Inner[2] inner_fixed
Empty empty
Empty[] empties
================================================================================
MSG: test_msgs/Inner
uint8 flag
float64 value
builtin_interfaces/Time stamp
================================================================================
MSG: test_msgs/Empty
"#;

    fn inner(flag: u64, value: f64) -> Value {
        Value::structure([
            ("flag", Value::U64(flag)),
            ("value", Value::F64(value)),
            ("stamp", time(flag as i32, 1)),
        ])
    }

    fn all_types_value() -> Value {
        let list = |v: Vec<Value>| Value::List(v);
        Value::structure([
            ("b", Value::Bool(true)),
            ("by", Value::U64(255)),
            ("ch", Value::U64(b'A' as u64)),
            ("i8", Value::I64(-128)),
            ("u8", Value::U64(200)),
            ("i16", Value::I64(-30000)),
            ("u16", Value::U64(65535)),
            ("i32", Value::I64(-2_000_000_000)),
            ("u32", Value::U64(4_000_000_000)),
            ("i64", Value::I64(i64::MIN)),
            ("u64", Value::U64(u64::MAX)),
            ("f32", Value::F64(0.25)),
            ("f64", Value::F64(std::f64::consts::PI)),
            ("s", "hello, CDR".into()),
            ("bs", "abcde".into()),
            ("ws", "wide ☃".into()),
            ("bws", "ÿ€".into()),
            (
                "bools",
                list(vec![
                    Value::Bool(true),
                    Value::Bool(false),
                    Value::Bool(true),
                ]),
            ),
            ("bytes3", Value::Bytes(vec![1, 2, 3])),
            ("chars", Value::Bytes(b"xyz".to_vec())),
            ("i8s", list(vec![Value::I64(-1), Value::I64(127)])),
            ("u8s", Value::Bytes(vec![9, 8, 7, 6])),
            ("i16s", list(vec![Value::I64(-2), Value::I64(2)])),
            ("u16s", list(vec![Value::U64(1)])),
            (
                "i32s",
                list(vec![Value::I64(-3), Value::I64(i32::MAX as i64)]),
            ),
            (
                "u32s",
                list(vec![Value::U64(0), Value::U64(u32::MAX as u64)]),
            ),
            ("i64s", list(vec![Value::I64(-4)])),
            ("u64s", list(vec![Value::U64(5), Value::U64(6)])),
            ("f32s", Value::F32s(vec![1.5, -2.5])),
            ("f32_fixed", Value::F32s(vec![0.0, 1.0, 2.0])),
            ("f64_fixed", Value::F64s(vec![1.0, 2.0, 3.0, 4.0])),
            ("f64_bounded", Value::F64s(vec![7.0])),
            ("strs", list(vec!["a".into(), "".into(), "ccc".into()])),
            ("bstrs", list(vec!["xyz".into(), "q".into()])),
            ("wstrs", list(vec!["ω".into()])),
            ("inner", inner(1, 0.5)),
            ("inners", list(vec![inner(2, 1.5), inner(3, 2.5)])),
            ("inner_fixed", list(vec![inner(4, 3.5), inner(5, 4.5)])),
            ("empty", Value::Struct(vec![])),
            (
                "empties",
                list(vec![Value::Struct(vec![]), Value::Struct(vec![])]),
            ),
        ])
    }

    #[test]
    fn every_field_kind_round_trips() {
        let r = reg("test_msgs/msg/AllTypes", ALL_TYPES);
        let v = all_types_value();
        for endian in [Endian::Little, Endian::Big] {
            let bytes = encode_with(&r, "test_msgs/AllTypes", &v, endian).unwrap();
            let back = decode(&r, "test_msgs/AllTypes", &bytes).unwrap();
            assert_eq!(back, v, "{endian:?}");
        }
        // Compact forms are chosen by the decoder.
        let bytes = encode(&r, "test_msgs/AllTypes", &v).unwrap();
        let back = decode(&r, "test_msgs/AllTypes", &bytes).unwrap();
        assert!(matches!(back.get("chars").unwrap(), Value::Bytes(_)));
        assert!(matches!(back.get("f32s").unwrap(), Value::F32s(_)));
        assert_eq!(&*back.f64s_at("f32s").unwrap(), &[1.5, -2.5]);
        assert_eq!(back.f64_at("inners[1].value").unwrap(), 2.5);
        assert_eq!(back.i64_at("inner_fixed.1.stamp.sec").unwrap(), 5);
    }

    #[test]
    fn encoder_accepts_loose_numeric_forms() {
        let r = reg("test_msgs/msg/AllTypes", ALL_TYPES);
        let mut v = all_types_value();
        v.set("u8s", Value::List(vec![Value::U64(9), Value::I64(8)]))
            .unwrap();
        v.set(
            "f64_fixed",
            Value::List(vec![1.into(), 2u32.into(), 3.0.into(), Value::F64(4.0)]),
        )
        .unwrap();
        v.set("f32", Value::I64(2)).unwrap();
        let bytes = encode(&r, "test_msgs/AllTypes", &v).unwrap();
        let back = decode(&r, "test_msgs/AllTypes", &bytes).unwrap();
        assert_eq!(back.bytes_at("u8s").unwrap(), &[9, 8]);
        assert_eq!(&*back.f64s_at("f64_fixed").unwrap(), &[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(back.f64_at("f32").unwrap(), 2.0);
        // Field order in the value does not matter.
        let Value::Struct(mut fields) = all_types_value() else {
            unreachable!()
        };
        fields.reverse();
        let shuffled = encode(&r, "test_msgs/AllTypes", &Value::Struct(fields)).unwrap();
        assert_eq!(
            shuffled,
            encode(&r, "test_msgs/AllTypes", &all_types_value()).unwrap()
        );
    }

    fn encode_err(r: &MsgRegistry, name: &str, v: &Value) -> (String, Problem) {
        match encode(r, name, v) {
            Err(CdrError::Encode { path, problem, .. }) => (path, problem),
            other => panic!("expected an encode error, got {other:?}"),
        }
    }

    #[test]
    fn encode_errors_name_the_field() {
        let r = reg("test_msgs/msg/AllTypes", ALL_TYPES);
        let name = "test_msgs/msg/AllTypes";
        let with = |path: &str, x: Value| {
            let mut v = all_types_value();
            v.set(path, x).unwrap();
            v
        };
        let (p, e) = encode_err(&r, name, &with("u8", Value::U64(256)));
        assert_eq!(p, "u8");
        assert!(matches!(e, Problem::OutOfRange { .. }));
        let (p, e) = encode_err(&r, name, &with("i32", Value::F64(1.0)));
        assert_eq!(p, "i32");
        assert!(matches!(e, Problem::WrongType { .. }));
        let (p, e) = encode_err(&r, name, &with("f64_fixed", Value::F64s(vec![1.0; 3])));
        assert_eq!(
            (p.as_str(), e),
            (
                "f64_fixed",
                Problem::ArrayLength {
                    expected: 4,
                    found: 3
                }
            )
        );
        let (p, e) = encode_err(&r, name, &with("bs", "toolong".into()));
        assert_eq!(
            (p.as_str(), e),
            ("bs", Problem::BoundExceeded { len: 7, bound: 5 })
        );
        let (p, e) = encode_err(&r, name, &with("u8s", Value::Bytes(vec![0; 5])));
        assert_eq!(
            (p.as_str(), e),
            ("u8s", Problem::BoundExceeded { len: 5, bound: 4 })
        );
        let (p, _) = encode_err(&r, name, &with("inners[1].stamp.sec", Value::I64(1 << 40)));
        assert_eq!(p, "inners[1].stamp.sec");
        let (p, _) = encode_err(&r, name, &with("i32s", Value::F64s(vec![1.0])));
        assert_eq!(p, "i32s");
        // Missing and unknown fields.
        let Value::Struct(mut fields) = all_types_value() else {
            unreachable!()
        };
        fields.retain(|(n, _)| n != "strs");
        let (p, e) = encode_err(&r, name, &Value::Struct(fields.clone()));
        assert_eq!((p.as_str(), e), ("strs", Problem::MissingField));
        fields.push(("strs".into(), Value::List(vec![])));
        fields.push(("bogus".into(), Value::Bool(true)));
        let (_, e) = encode_err(&r, name, &Value::Struct(fields));
        assert_eq!(e, Problem::UnknownField("bogus".into()));
        let err = encode(&r, name, &with("i32", Value::F64(1.0))).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("test_msgs/msg/AllTypes") && msg.contains("`i32`"),
            "{msg}"
        );
        assert!(matches!(
            encode(&r, "nope/Nope", &Value::Struct(vec![])),
            Err(CdrError::UnknownType(_))
        ));
    }

    #[test]
    fn truncation_at_every_length_is_an_error_naming_a_field() {
        let mut samples = samples();
        samples.push(("test_msgs/msg/AllTypes", ALL_TYPES, all_types_value()));
        for (name, text, value) in samples {
            let r = reg(name, text);
            for endian in [Endian::Little, Endian::Big] {
                let bytes = encode_with(&r, name, &value, endian).unwrap();
                for len in 0..bytes.len() {
                    match decode(&r, name, &bytes[..len]) {
                        Err(CdrError::MissingHeader { .. }) => assert!(len < HEADER_LEN),
                        Err(CdrError::Decode {
                            path,
                            offset,
                            problem,
                            ..
                        }) => {
                            assert!(len >= HEADER_LEN);
                            assert!(
                                path != "(message)" || name.ends_with("Empty"),
                                "{name} {len}"
                            );
                            assert!(offset <= len, "{name} {len}: offset {offset}");
                            assert!(
                                matches!(
                                    problem,
                                    Problem::Truncated { .. } | Problem::LengthTooLarge { .. }
                                ),
                                "{name} {len}: {problem:?}"
                            );
                        }
                        other => {
                            // Only the trailing Empty byte of AllTypes may be optional.
                            let ok = name.ends_with("AllTypes") && len + 1 == bytes.len();
                            assert!(
                                ok,
                                "{name} truncated to {len} of {}: {other:?}",
                                bytes.len()
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn truncation_errors_point_at_the_field() {
        let r = reg("sensor_msgs/msg/JointState", schemas::JOINT_STATE);
        let at = |len: usize| match decode(&r, "sensor_msgs/msg/JointState", &JOINT_STATE_LE[..len])
            .unwrap_err()
        {
            CdrError::Decode { path, offset, .. } => (path, offset),
            e => panic!("{e}"),
        };
        assert_eq!(at(6), ("header.stamp.sec".to_string(), 4));
        assert_eq!(at(10), ("header.stamp.nanosec".to_string(), 8));
        assert_eq!(at(18), ("header.frame_id".to_string(), 12));
        assert_eq!(at(34), ("name[0]".to_string(), 28));
        assert_eq!(at(50), ("position".to_string(), 40));
        assert_eq!(at(66), ("effort".to_string(), 56));
        let e = decode(&r, "sensor_msgs/msg/JointState", &JOINT_STATE_LE[..66]).unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("sensor_msgs/msg/JointState")
                && s.contains("`effort`")
                && s.contains("byte 56"),
            "{s}"
        );
    }

    #[test]
    fn huge_declared_lengths_fail_without_allocating() {
        let r = reg("sensor_msgs/msg/CompressedImage", schemas::COMPRESSED_IMAGE);
        let name = "sensor_msgs/msg/CompressedImage";
        let v = Value::structure([
            ("header", header(1, 2, "c")),
            ("format", "jpeg".into()),
            ("data", Value::Bytes(vec![1, 2, 3, 4])),
        ]);
        let mut bytes = encode(&r, name, &v).unwrap();
        // header: sec 4..8, nanosec 8..12, frame_id len 12..16 "c\0" 16..18, pad, format len 20..24
        // "jpeg\0" 24..29, pad, data count 32..36.
        assert_eq!(&bytes[32..36], &[4, 0, 0, 0]);
        bytes[32..36].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
        let e = decode(&r, name, &bytes).unwrap_err();
        assert_eq!(e.path(), Some("data"));
        assert!(
            matches!(
                e.problem(),
                Some(Problem::LengthTooLarge {
                    count: 0xFFFF_FFF0,
                    ..
                })
            ),
            "{e}"
        );
        // A huge string length.
        let mut bytes = encode(&r, name, &v).unwrap();
        bytes[20..24].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = decode(&r, name, &bytes).unwrap_err();
        assert_eq!(e.path(), Some("format"));
        assert!(
            matches!(e.problem(), Some(Problem::LengthTooLarge { .. })),
            "{e}"
        );
        // A huge count of strings and of messages.
        let s = reg("sensor_msgs/msg/JointState", schemas::JOINT_STATE);
        let mut js = JOINT_STATE_LE.to_vec();
        js[24..28].copy_from_slice(&0x4000_0000u32.to_le_bytes());
        let e = decode(&s, "sensor_msgs/JointState", &js).unwrap_err();
        assert_eq!(e.path(), Some("name"));
        let mut one = MsgRegistry::new();
        one.add_schema("p/msg/Seq", "p/Item[] items\n===\nMSG: p/Item\nbool x\n")
            .unwrap();
        let bytes = [0, 1, 0, 0, 0xFF, 0xFF, 0xFF, 0xFF, 1, 1, 1];
        let e = decode(&one, "p/Seq", &bytes).unwrap_err();
        assert!(
            matches!(
                e.problem(),
                Some(Problem::LengthTooLarge {
                    count: 0xFFFF_FFFF,
                    ..
                })
            ),
            "{e}"
        );
    }

    #[test]
    fn bounds_and_bad_strings_are_decode_errors() {
        let r = reg("p/msg/B", "int32[<=2] xs\nstring<=3 s\n");
        // count 3 > bound 2
        let bytes = [0, 1, 0, 0, 3, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 3, 0, 0, 0];
        let e = decode(&r, "p/B", &bytes).unwrap_err();
        assert_eq!(
            (e.path(), e.problem()),
            (
                Some("xs"),
                Some(&Problem::BoundExceeded { len: 3, bound: 2 })
            )
        );
        // string of 4 chars > bound 3
        let bytes = [
            0, 1, 0, 0, 0, 0, 0, 0, 5, 0, 0, 0, b'a', b'b', b'c', b'd', 0,
        ];
        let e = decode(&r, "p/B", &bytes).unwrap_err();
        assert_eq!(
            (e.path(), e.problem()),
            (
                Some("s"),
                Some(&Problem::BoundExceeded { len: 4, bound: 3 })
            )
        );
        // missing NUL
        let bytes = [0, 1, 0, 0, 0, 0, 0, 0, 3, 0, 0, 0, b'a', b'b', b'c'];
        let e = decode(&r, "p/B", &bytes).unwrap_err();
        assert_eq!(e.problem(), Some(&Problem::NotNulTerminated));
        // length 0 is tolerated as the empty string
        let bytes = [0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
        assert_eq!(decode(&r, "p/B", &bytes).unwrap().str_at("s").unwrap(), "");
        // unsupported encapsulation (PL_CDR_LE) and unknown type
        let bytes = [0, 3, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
        assert!(matches!(
            decode(&r, "p/B", &bytes),
            Err(CdrError::Encapsulation { kind: 3, .. })
        ));
        assert!(matches!(
            decode(&r, "p/Nope", &bytes),
            Err(CdrError::UnknownType(_))
        ));
        // invalid wide char
        let w = reg("p/msg/W", "wstring w\n");
        let bytes = [0, 1, 0, 0, 1, 0, 0, 0, 0x00, 0xD8, 0, 0];
        assert_eq!(
            decode(&w, "p/W", &bytes).unwrap_err().problem(),
            Some(&Problem::InvalidChar(0xD800))
        );
    }

    #[test]
    fn empty_message_is_one_byte() {
        let r = reg("std_msgs/msg/Empty", "");
        let bytes = encode(&r, "std_msgs/Empty", &Value::Struct(vec![])).unwrap();
        assert_eq!(bytes, [0, 1, 0, 0, 0]);
        assert_eq!(
            decode(&r, "std_msgs/Empty", &bytes).unwrap(),
            Value::Struct(vec![])
        );
        assert_eq!(
            decode(&r, "std_msgs/Empty", &bytes[..4]).unwrap(),
            Value::Struct(vec![])
        );
    }

    struct XorShift(u64);
    impl XorShift {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
    }

    #[test]
    fn random_and_mutated_payloads_never_panic() {
        let mut rng = XorShift(0x1234_5678_9ABC_DEF1);
        let mut samples = samples();
        samples.push(("test_msgs/msg/AllTypes", ALL_TYPES, all_types_value()));
        for (name, text, value) in samples {
            let r = reg(name, text);
            let good = encode(&r, name, &value).unwrap();
            for i in 0..3000 {
                let bytes: Vec<u8> = if i % 3 == 0 {
                    let n = (rng.next() % 300) as usize;
                    let mut b: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                    if b.len() >= 2 {
                        b[0] = 0;
                        b[1] = (rng.next() % 2) as u8;
                    }
                    b
                } else {
                    let mut b = good.clone();
                    for _ in 0..1 + rng.next() % 4 {
                        let at = HEADER_LEN + (rng.next() as usize) % (b.len() - HEADER_LEN);
                        b[at] = match rng.next() % 3 {
                            0 => 0xFF,
                            1 => rng.next() as u8,
                            _ => b[at] ^ 0x80,
                        };
                    }
                    let keep = b.len() - (rng.next() as usize % 3).min(b.len());
                    b.truncate(keep);
                    b
                };
                if let Ok(v) = decode(&r, name, &bytes) {
                    // Whatever decodes re-encodes (values are well formed).
                    let again = encode(&r, name, &v);
                    assert!(again.is_ok() || matches!(again, Err(CdrError::Encode { .. })));
                }
            }
        }
    }

    #[test]
    fn value_access_errors_name_the_path() {
        let v = joint_state();
        assert_eq!(
            v.get("header.stamp.secs").unwrap_err(),
            ValueError::Missing {
                path: "header.stamp".into(),
                segment: "secs".into()
            }
        );
        assert_eq!(
            v.str_at("header.stamp.sec").unwrap_err(),
            ValueError::WrongType {
                path: "header.stamp.sec".into(),
                expected: "a string",
                found: "a signed integer"
            }
        );
        assert!(matches!(
            v.get("name[3]"),
            Err(ValueError::OutOfBounds {
                index: 3,
                len: 1,
                ..
            })
        ));
        assert!(matches!(
            v.get("header.frame_id.x"),
            Err(ValueError::WrongType {
                expected: "a struct",
                ..
            })
        ));
        assert!(matches!(v.get("header..x"), Err(ValueError::BadPath(_))));
        assert!(matches!(v.get("name[x]"), Err(ValueError::BadPath(_))));
        assert!(matches!(v.get("name[0"), Err(ValueError::BadPath(_))));
        assert_eq!(v.get("").unwrap(), &v);
        assert!(v.as_f64().unwrap_err().to_string().contains("(value)"));
        assert_eq!(
            Value::U64(u64::MAX).as_i64().unwrap_err().to_string(),
            "`(value)`: 18446744073709551615 does not fit in i64"
        );
        assert!(Value::I64(-1).as_u64().is_err());
        assert_eq!(Value::U64(3).as_f64().unwrap(), 3.0);
        assert_eq!(
            &*Value::List(vec![1.into(), 2.5.into()]).as_f64s().unwrap(),
            &[1.0, 2.5]
        );
        assert_eq!(
            Value::List(vec![1.into(), "x".into()])
                .as_f64s()
                .unwrap_err(),
            ValueError::WrongType {
                path: "(value)[1]".into(),
                expected: "a number",
                found: "a string"
            }
        );
        assert!(v.bytes_at("position").is_err());
        assert_eq!(
            v.field("header").unwrap().str_at("frame_id").unwrap(),
            "base"
        );
        let mut w = v.clone();
        w.set("header.stamp.sec", 9.into()).unwrap();
        assert_eq!(w.i64_at("header.stamp.sec").unwrap(), 9);
        assert!(w.set("header.nope", 1.into()).is_err());
        assert!(
            Value::structure([("sec", Value::I64(i64::MAX)), ("nanosec", Value::U64(0))])
                .time_ns_at("")
                .is_err()
        );
    }

    #[test]
    fn default_values_encode() {
        let r = reg("sensor_msgs/msg/CameraInfo", schemas::CAMERA_INFO);
        let mut v = default_value(&r, "sensor_msgs/msg/CameraInfo").unwrap();
        assert_eq!(v.f64s_at("k").unwrap().len(), 9);
        assert_eq!(v.f64s_at("p").unwrap().len(), 12);
        assert!(v.f64s_at("d").unwrap().is_empty());
        v.set("distortion_model", "equidistant".into()).unwrap();
        let bytes = encode(&r, "sensor_msgs/msg/CameraInfo", &v).unwrap();
        assert_eq!(decode(&r, "sensor_msgs/msg/CameraInfo", &bytes).unwrap(), v);
        // .msg defaults are used.
        let r = reg("geometry_msgs/msg/PoseStamped", schemas::POSE_STAMPED);
        let v = default_value(&r, "geometry_msgs/PoseStamped").unwrap();
        assert_eq!(v.f64_at("pose.orientation.w").unwrap(), 1.0);
        assert_eq!(v.f64_at("pose.orientation.x").unwrap(), 0.0);
        encode(&r, "geometry_msgs/PoseStamped", &v).unwrap();
        let r = reg("test_msgs/msg/AllTypes", ALL_TYPES);
        let v = default_value(&r, "test_msgs/AllTypes").unwrap();
        let bytes = encode(&r, "test_msgs/AllTypes", &v).unwrap();
        assert_eq!(decode(&r, "test_msgs/AllTypes", &bytes).unwrap(), v);
    }

    #[test]
    fn large_image_decodes_to_one_byte_buffer() {
        let r = reg("sensor_msgs/msg/CompressedImage", schemas::COMPRESSED_IMAGE);
        let data: Vec<u8> = (0..8 << 20).map(|i: u32| (i % 251) as u8).collect();
        let v = Value::structure([
            ("header", header(1, 2, "cam")),
            ("format", "jpeg".into()),
            ("data", Value::Bytes(data.clone())),
        ]);
        let bytes = encode(&r, "sensor_msgs/msg/CompressedImage", &v).unwrap();
        let back = decode(&r, "sensor_msgs/msg/CompressedImage", &bytes).unwrap();
        // One `Bytes` buffer (`bytes_at` reads no per-element array); its speed is the mcap
        // bench's business, not a timed test's.
        assert!(matches!(back.get("data"), Ok(Value::Bytes(_))));
        assert_eq!(back.bytes_at("data").unwrap(), &data[..]);
    }
}
