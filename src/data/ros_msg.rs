//! ROS 2 message definitions (`.msg`) as MCAP files store them for channels whose schema encoding
//! is `ros2msg`, parsed into a [`MsgRegistry`] that the dynamic CDR codec (`super::cdr`) walks.
//!
//! This module owns the `.msg` grammar, type-name normalisation and resolution, the recursion and
//! nesting checks, and the reference schema texts in [`schemas`].
//!
//! Schema text layout (as rosbag2 writes it): the top-level definition, then for every dependency
//! a separator line of `=` (80 of them), a line `MSG: pkg/Name` (some writers use
//! `MSG: pkg/msg/Name`; both are accepted) and that type's definition.
//!
//! Grammar of a definition line (`#` starts a comment, except inside a quoted string value):
//! - field: `TYPE name` with an optional default value after it (`int32 x 5`, `string s "a"`);
//! - constant: `TYPE NAME=VALUE` (`int32 FOO=1`, `string BAR="x"`); constants take no wire space;
//! - `TYPE` is a primitive (`bool byte char int8 uint8 int16 uint16 int32 uint32 int64 uint64
//!   float32 float64 string wstring`), a bounded string `string<=N` / `wstring<=N`, or a message
//!   type `pkg/Name`, `pkg/msg/Name` or bare `Name`, optionally followed by `[]` (unbounded
//!   sequence), `[N]` (fixed array) or `[<=N]` (bounded sequence).
//!
//! Names are normalised to `pkg/msg/Name`; lookups accept `pkg/Name` too. A bare `Name` resolves
//! in the enclosing type's package first, then `Header` → `std_msgs/msg/Header` (ROS 1 style
//! definitions). `builtin_interfaces/msg/Time` and `Duration` (`int32 sec`, `uint32 nanosec`) have
//! built-in fallbacks used only when the schema does not define them.
//!
//! One registry per MCAP schema record is the intended use ([`MsgRegistry::from_schema`]);
//! [`MsgRegistry::add_schema`] merges several schemas and refuses conflicting definitions.

use std::collections::{HashMap, HashSet};
use std::fmt;

/// Largest accepted fixed array length `T[N]` (a schema is input data too).
pub const MAX_FIXED_ARRAY_LEN: usize = 1 << 24;
/// Deepest accepted nesting of message types (bounds the decoder's recursion).
pub const MAX_NESTING_DEPTH: usize = 64;

/// A fixed-size primitive type. `byte` and `char` are 8-bit unsigned in ROS 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Primitive {
    Bool,
    Byte,
    Char,
    Int8,
    UInt8,
    Int16,
    UInt16,
    Int32,
    UInt32,
    Int64,
    UInt64,
    Float32,
    Float64,
}

impl Primitive {
    /// The primitive named `name` in `.msg` syntax.
    pub fn from_name(name: &str) -> Option<Primitive> {
        use Primitive::*;
        Some(match name {
            "bool" => Bool,
            "byte" => Byte,
            "char" => Char,
            "int8" => Int8,
            "uint8" => UInt8,
            "int16" => Int16,
            "uint16" => UInt16,
            "int32" => Int32,
            "uint32" => UInt32,
            "int64" => Int64,
            "uint64" => UInt64,
            "float32" => Float32,
            "float64" => Float64,
            _ => return None,
        })
    }

    /// The `.msg` spelling.
    pub fn name(self) -> &'static str {
        use Primitive::*;
        match self {
            Bool => "bool",
            Byte => "byte",
            Char => "char",
            Int8 => "int8",
            UInt8 => "uint8",
            Int16 => "int16",
            UInt16 => "uint16",
            Int32 => "int32",
            UInt32 => "uint32",
            Int64 => "int64",
            UInt64 => "uint64",
            Float32 => "float32",
            Float64 => "float64",
        }
    }

    /// Size on the wire in bytes (also its CDR alignment).
    pub fn size(self) -> usize {
        use Primitive::*;
        match self {
            Bool | Byte | Char | Int8 | UInt8 => 1,
            Int16 | UInt16 => 2,
            Int32 | UInt32 | Float32 => 4,
            Int64 | UInt64 | Float64 => 8,
        }
    }

    /// `byte`, `char` or `uint8`: arrays of these are byte buffers.
    pub fn is_byte_like(self) -> bool {
        matches!(self, Primitive::Byte | Primitive::Char | Primitive::UInt8)
    }

    /// Inclusive value range of an integer type (`None` for bool and floats).
    pub fn int_range(self) -> Option<(i128, i128)> {
        use Primitive::*;
        Some(match self {
            Byte | Char | UInt8 => (0, u8::MAX as i128),
            Int8 => (i8::MIN as i128, i8::MAX as i128),
            Int16 => (i16::MIN as i128, i16::MAX as i128),
            UInt16 => (0, u16::MAX as i128),
            Int32 => (i32::MIN as i128, i32::MAX as i128),
            UInt32 => (0, u32::MAX as i128),
            Int64 => (i64::MIN as i128, i64::MAX as i128),
            UInt64 => (0, u64::MAX as i128),
            Bool | Float32 | Float64 => return None,
        })
    }

    /// Signed integer type.
    pub fn is_signed_int(self) -> bool {
        use Primitive::*;
        matches!(self, Int8 | Int16 | Int32 | Int64)
    }
}

/// The element type of a field, without its array suffix.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum BaseType {
    Primitive(Primitive),
    /// `string` or `string<=N` (bound in bytes, without the terminator).
    String {
        bound: Option<usize>,
    },
    /// `wstring` or `wstring<=N` (bound in characters).
    WString {
        bound: Option<usize>,
    },
    /// A nested message; after parsing, the normalised full name (`pkg/msg/Name`).
    Msg(String),
}

/// Array suffix of a field type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Arity {
    /// No suffix.
    Single,
    /// `T[N]`: exactly N elements, no count on the wire.
    Fixed(usize),
    /// `T[<=N]`: a sequence of at most N elements.
    Bounded(usize),
    /// `T[]`: a sequence.
    Unbounded,
}

/// A field's full type.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct FieldType {
    pub base: BaseType,
    pub arity: Arity,
}

/// One field of a message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    pub name: String,
    pub ty: FieldType,
    /// The default value as written in the definition (quotes kept), if any.
    pub default: Option<String>,
}

/// The value of a constant.
#[derive(Debug, Clone, PartialEq)]
pub enum ConstValue {
    Bool(bool),
    Int(i64),
    UInt(u64),
    Float(f64),
    Str(String),
}

/// A constant (`TYPE NAME=VALUE`); it takes no space on the wire.
#[derive(Debug, Clone, PartialEq)]
pub struct Constant {
    pub name: String,
    pub ty: FieldType,
    pub value: ConstValue,
}

/// One parsed and resolved message type.
#[derive(Debug, Clone, PartialEq)]
pub struct MsgDef {
    /// Normalised full name, `pkg/msg/Name`.
    pub name: String,
    /// Fields in wire order.
    pub fields: Vec<Field>,
    pub constants: Vec<Constant>,
}

impl MsgDef {
    /// The package (`sensor_msgs` for `sensor_msgs/msg/JointState`).
    pub fn package(&self) -> &str {
        self.name.split('/').next().unwrap_or("")
    }

    /// The type's own name (`JointState`).
    pub fn short_name(&self) -> &str {
        self.name.rsplit('/').next().unwrap_or("")
    }

    /// The field called `name`.
    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields.iter().find(|f| f.name == name)
    }

    /// The constant called `name`.
    pub fn constant(&self, name: &str) -> Option<&Constant> {
        self.constants.iter().find(|c| c.name == name)
    }
}

/// Why a schema cannot be used. `schema` is the MCAP schema name (the top-level type).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MsgError {
    #[error("ros2msg schema `{schema}`: line {line}: {reason}: `{text}`")]
    Malformed {
        schema: String,
        line: usize,
        text: String,
        reason: String,
    },
    #[error("ros2msg schema `{schema}`: `{name}` is not a valid message type name")]
    BadTypeName { schema: String, name: String },
    #[error(
        "ros2msg schema `{schema}`: message type `{referenced_by}`, field `{field}`: unknown type `{type_name}`"
    )]
    UnknownType {
        schema: String,
        referenced_by: String,
        field: String,
        type_name: String,
    },
    #[error("ros2msg schema `{schema}`: message type `{type_name}` contains itself ({cycle})")]
    Recursive {
        schema: String,
        type_name: String,
        cycle: String,
    },
    #[error("ros2msg schema `{schema}`: message types nest deeper than {max} levels ({chain})")]
    TooDeep {
        schema: String,
        max: usize,
        chain: String,
    },
    #[error("ros2msg schema `{schema}`: message type `{type_name}` is defined twice, differently")]
    Conflict { schema: String, type_name: String },
    #[error("ros2msg schema `{schema}`: the schema text is not UTF-8 (byte {offset})")]
    NotUtf8 { schema: String, offset: usize },
}

/// Message types by normalised name (`pkg/msg/Name`), all references resolved.
#[derive(Debug, Clone, Default)]
pub struct MsgRegistry {
    defs: HashMap<String, MsgDef>,
    /// Names whose definition is a built-in fallback rather than schema text.
    fallbacks: HashSet<String>,
}

impl MsgRegistry {
    /// An empty registry.
    pub fn new() -> Self {
        Self::default()
    }

    /// Parse one MCAP `ros2msg` schema: `type_name` is the schema name (e.g.
    /// `sensor_msgs/msg/JointState`), `text` its data.
    pub fn from_schema(type_name: &str, text: &str) -> Result<Self, MsgError> {
        let mut reg = Self::new();
        reg.add_schema(type_name, text)?;
        Ok(reg)
    }

    /// [`from_schema`](Self::from_schema) on the raw bytes of an MCAP schema record.
    pub fn from_schema_bytes(type_name: &str, data: &[u8]) -> Result<Self, MsgError> {
        let text = std::str::from_utf8(data).map_err(|e| MsgError::NotUtf8 {
            schema: type_name.to_string(),
            offset: e.valid_up_to(),
        })?;
        Self::from_schema(type_name, text)
    }

    /// Add the types of one schema; returns the normalised top-level name. Nothing is added when
    /// an error is returned.
    pub fn add_schema(&mut self, type_name: &str, text: &str) -> Result<String, MsgError> {
        let schema = type_name.to_string();
        let top = normalize_type_name(type_name).ok_or_else(|| MsgError::BadTypeName {
            schema: schema.clone(),
            name: type_name.to_string(),
        })?;
        let mut new: HashMap<String, MsgDef> = HashMap::new();
        let mut order: Vec<String> = Vec::new();
        for section in split_sections(&schema, &top, text)? {
            let def = parse_definition(&schema, &section.name, &section.lines)?;
            match new.get(&def.name) {
                Some(prev) if *prev != def => {
                    return Err(MsgError::Conflict {
                        schema,
                        type_name: def.name,
                    })
                }
                Some(_) => {}
                None => {
                    order.push(def.name.clone());
                    new.insert(def.name.clone(), def);
                }
            }
        }

        // Resolve references; add built-in fallbacks for what nothing defines.
        let mut used_fallbacks = Vec::new();
        for name in &order {
            let Some(def) = new.get(name) else { continue };
            let pkg = def.package().to_string();
            let mut resolved = Vec::with_capacity(def.fields.len());
            for field in &def.fields {
                let BaseType::Msg(raw) = &field.ty.base else {
                    resolved.push(None);
                    continue;
                };
                let known = |n: &str| {
                    new.contains_key(n)
                        || self.defs.contains_key(n)
                        || builtin_fallback(n).is_some()
                };
                let full =
                    resolve_reference(raw, &pkg, known).ok_or_else(|| MsgError::UnknownType {
                        schema: schema.clone(),
                        referenced_by: def.name.clone(),
                        field: field.name.clone(),
                        type_name: raw.clone(),
                    })?;
                resolved.push(Some(full));
            }
            let mut fallbacks_here = Vec::new();
            if let Some(def) = new.get_mut(name) {
                for (field, full) in def.fields.iter_mut().zip(resolved) {
                    if let Some(full) = full {
                        if !self.defs.contains_key(&full) && builtin_fallback(&full).is_some() {
                            fallbacks_here.push(full.clone());
                        }
                        field.ty.base = BaseType::Msg(full);
                    }
                }
            }
            for full in fallbacks_here {
                if !new.contains_key(&full) {
                    if let Some(def) = builtin_fallback(&full) {
                        new.insert(full.clone(), def);
                        used_fallbacks.push(full);
                    }
                }
            }
        }

        // Conflicts with what is already registered.
        for (name, def) in &new {
            if let Some(old) = self.defs.get(name) {
                if old != def && !self.fallbacks.contains(name) && !used_fallbacks.contains(name) {
                    return Err(MsgError::Conflict {
                        schema,
                        type_name: name.clone(),
                    });
                }
            }
        }

        // Recursion and depth over the combined view.
        let mut memo = HashMap::new();
        let mut stack = Vec::new();
        let mut names: Vec<&String> = new.keys().collect();
        names.sort();
        for name in names {
            check_nesting(&schema, name, &new, &self.defs, &mut stack, &mut memo)?;
        }

        for (name, def) in new {
            let is_fallback = used_fallbacks.contains(&name);
            if is_fallback && self.defs.contains_key(&name) {
                continue; // keep what is registered
            }
            if is_fallback {
                self.fallbacks.insert(name.clone());
            } else {
                self.fallbacks.remove(&name);
            }
            self.defs.insert(name, def);
        }
        Ok(top)
    }

    /// The definition of `name` (`pkg/msg/Name` or `pkg/Name`).
    pub fn get(&self, name: &str) -> Option<&MsgDef> {
        self.defs
            .get(name)
            .or_else(|| normalize_type_name(name).and_then(|n| self.defs.get(&n)))
    }

    /// Whether `name` is registered.
    pub fn contains(&self, name: &str) -> bool {
        self.get(name).is_some()
    }

    /// Registered type names, sorted.
    pub fn type_names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.defs.keys().map(String::as_str).collect();
        v.sort_unstable();
        v
    }

    /// Number of registered types.
    pub fn len(&self) -> usize {
        self.defs.len()
    }

    /// No types registered.
    pub fn is_empty(&self) -> bool {
        self.defs.is_empty()
    }
}

/// `pkg/Name` → `pkg/msg/Name`; `pkg/msg/Name` (or another middle part such as `srv`) is kept.
/// `None` for anything else (bare names need a package context).
pub fn normalize_type_name(name: &str) -> Option<String> {
    let parts: Vec<&str> = name.trim().split('/').collect();
    match parts.as_slice() {
        [pkg, ty] if is_ident(pkg) && is_ident(ty) => Some(format!("{pkg}/msg/{ty}")),
        [pkg, mid, ty] if is_ident(pkg) && is_ident(mid) && is_ident(ty) => {
            Some(format!("{pkg}/{mid}/{ty}"))
        }
        _ => None,
    }
}

fn is_ident(s: &str) -> bool {
    let mut chars = s.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic())
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

fn is_type_reference(s: &str) -> bool {
    is_ident(s) || normalize_type_name(s).is_some()
}

fn resolve_reference(raw: &str, pkg: &str, known: impl Fn(&str) -> bool) -> Option<String> {
    if raw.contains('/') {
        return normalize_type_name(raw).filter(|n| known(n));
    }
    let same_pkg = format!("{pkg}/msg/{raw}");
    if known(&same_pkg) {
        return Some(same_pkg);
    }
    if raw == "Header" && known("std_msgs/msg/Header") {
        return Some("std_msgs/msg/Header".to_string());
    }
    None
}

fn builtin_fallback(name: &str) -> Option<MsgDef> {
    let text = match name {
        "builtin_interfaces/msg/Time" => schemas::TIME,
        "builtin_interfaces/msg/Duration" => schemas::DURATION,
        _ => return None,
    };
    let lines: Vec<(usize, &str)> = text.lines().enumerate().map(|(i, l)| (i + 1, l)).collect();
    parse_definition(name, name, &lines).ok()
}

fn check_nesting(
    schema: &str,
    name: &str,
    new: &HashMap<String, MsgDef>,
    old: &HashMap<String, MsgDef>,
    stack: &mut Vec<String>,
    memo: &mut HashMap<String, usize>,
) -> Result<usize, MsgError> {
    if let Some(&d) = memo.get(name) {
        return Ok(d);
    }
    if let Some(pos) = stack.iter().position(|s| s == name) {
        let mut cycle: Vec<&str> = stack[pos..].iter().map(String::as_str).collect();
        cycle.push(name);
        return Err(MsgError::Recursive {
            schema: schema.to_string(),
            type_name: name.to_string(),
            cycle: cycle.join(" -> "),
        });
    }
    if stack.len() >= MAX_NESTING_DEPTH {
        let mut chain: Vec<&str> = stack.iter().take(3).map(String::as_str).collect();
        chain.push("...");
        chain.push(name);
        return Err(MsgError::TooDeep {
            schema: schema.to_string(),
            max: MAX_NESTING_DEPTH,
            chain: chain.join(" -> "),
        });
    }
    let Some(def) = new.get(name).or_else(|| old.get(name)) else {
        return Ok(1); // unreachable after resolution
    };
    stack.push(name.to_string());
    let mut depth = 1;
    for field in &def.fields {
        if let BaseType::Msg(child) = &field.ty.base {
            let d = check_nesting(schema, child, new, old, stack, memo)?;
            depth = depth.max(d + 1);
        }
    }
    stack.pop();
    memo.insert(name.to_string(), depth);
    Ok(depth)
}

struct Section<'t> {
    name: String,
    lines: Vec<(usize, &'t str)>,
}

fn malformed(schema: &str, line: usize, text: &str, reason: impl Into<String>) -> MsgError {
    MsgError::Malformed {
        schema: schema.to_string(),
        line,
        text: text.trim().chars().take(200).collect(),
        reason: reason.into(),
    }
}

fn split_sections<'t>(
    schema: &str,
    top: &str,
    text: &'t str,
) -> Result<Vec<Section<'t>>, MsgError> {
    let mut sections = vec![Section {
        name: top.to_string(),
        lines: Vec::new(),
    }];
    let mut expect_header = false;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        let t = line.trim();
        if t.len() >= 3 && t.bytes().all(|b| b == b'=') {
            expect_header = true;
            continue;
        }
        if expect_header {
            if t.is_empty() {
                continue;
            }
            if let Some(rest) = t.strip_prefix("MSG:") {
                let name = normalize_type_name(rest.trim()).ok_or_else(|| {
                    malformed(schema, n, line, "invalid message type name after `MSG:`")
                })?;
                sections.push(Section {
                    name,
                    lines: Vec::new(),
                });
                expect_header = false;
                continue;
            }
            if t.starts_with("IDL:") {
                return Err(malformed(
                    schema,
                    n,
                    line,
                    "IDL sections are not supported in a ros2msg schema",
                ));
            }
            return Err(malformed(
                schema,
                n,
                line,
                "expected `MSG: <package>/<Name>` after a separator line",
            ));
        }
        if let Some(last) = sections.last_mut() {
            last.lines.push((n, line));
        }
    }
    Ok(sections)
}

fn parse_definition(schema: &str, name: &str, lines: &[(usize, &str)]) -> Result<MsgDef, MsgError> {
    let mut def = MsgDef {
        name: name.to_string(),
        fields: Vec::new(),
        constants: Vec::new(),
    };
    let mut seen = HashSet::new();
    for &(n, line) in lines {
        let item = parse_line(line).map_err(|reason| malformed(schema, n, line, reason))?;
        let item_name = match &item {
            Some(Item::Field(f)) => f.name.clone(),
            Some(Item::Constant(c)) => c.name.clone(),
            None => continue,
        };
        if !seen.insert(item_name.clone()) {
            return Err(malformed(
                schema,
                n,
                line,
                format!("`{item_name}` is declared twice in `{name}`"),
            ));
        }
        match item {
            Some(Item::Field(f)) => def.fields.push(f),
            Some(Item::Constant(c)) => def.constants.push(c),
            None => {}
        }
    }
    Ok(def)
}

enum Item {
    Field(Field),
    Constant(Constant),
}

/// Parse one definition line; `Ok(None)` for blank and comment lines.
fn parse_line(line: &str) -> Result<Option<Item>, String> {
    let s = line.trim_start();
    if s.is_empty() || s.starts_with('#') {
        return Ok(None);
    }
    let type_end = s
        .find(|c: char| c.is_whitespace() || c == '#')
        .unwrap_or(s.len());
    let type_tok = &s[..type_end];
    let ty = parse_type(type_tok)?;
    let stringy = matches!(ty.base, BaseType::String { .. } | BaseType::WString { .. });
    let after_type = &s[type_end..];
    if !after_type.starts_with(char::is_whitespace) {
        return Err("missing field name after the type".into());
    }
    let rest = strip_comment(after_type, stringy).trim();
    if rest.is_empty() {
        return Err("missing field name after the type".into());
    }
    let name_end = rest
        .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .unwrap_or(rest.len());
    let name = &rest[..name_end];
    if !is_ident(name) {
        return Err(format!(
            "invalid field name `{}`",
            rest.split_whitespace().next().unwrap_or(rest)
        ));
    }
    let after = &rest[name_end..];
    let after_trim = after.trim_start();
    if let Some(value) = after_trim.strip_prefix('=') {
        let value = value.trim();
        if ty.arity != Arity::Single || matches!(ty.base, BaseType::Msg(_)) {
            return Err("constants must have a primitive or string type".into());
        }
        if value.is_empty() {
            return Err(format!("constant `{name}` has no value"));
        }
        let value = parse_const(&ty.base, value)?;
        return Ok(Some(Item::Constant(Constant {
            name: name.to_string(),
            ty,
            value,
        })));
    }
    let default = if after_trim.is_empty() {
        None
    } else if after.starts_with(char::is_whitespace) {
        Some(after_trim.to_string())
    } else {
        return Err(format!("invalid character after field name `{name}`"));
    };
    Ok(Some(Item::Field(Field {
        name: name.to_string(),
        ty,
        default,
    })))
}

/// Cut a trailing `#` comment; with `quote_aware`, a `#` inside '…' or "…" is kept.
fn strip_comment(s: &str, quote_aware: bool) -> &str {
    let mut quote: Option<char> = None;
    let mut escaped = false;
    for (i, c) in s.char_indices() {
        match quote {
            Some(q) => {
                if escaped {
                    escaped = false;
                } else if c == '\\' {
                    escaped = true;
                } else if c == q {
                    quote = None;
                }
            }
            None => {
                if c == '#' {
                    return &s[..i];
                }
                if quote_aware && (c == '"' || c == '\'') {
                    quote = Some(c);
                }
            }
        }
    }
    s
}

fn parse_usize(s: &str) -> Result<usize, String> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!("invalid size `{s}`"));
    }
    s.parse::<usize>()
        .map_err(|_| format!("size `{s}` is too large"))
}

fn parse_type(tok: &str) -> Result<FieldType, String> {
    let (base_tok, arity) = match tok.strip_suffix(']') {
        Some(inner_and_base) => {
            let open = inner_and_base
                .rfind('[')
                .ok_or_else(|| format!("unbalanced `]` in type `{tok}`"))?;
            let inner = &inner_and_base[open + 1..];
            let arity = if inner.is_empty() {
                Arity::Unbounded
            } else if let Some(b) = inner.strip_prefix("<=") {
                Arity::Bounded(parse_usize(b)?)
            } else {
                let n = parse_usize(inner)?;
                if n == 0 || n > MAX_FIXED_ARRAY_LEN {
                    return Err(format!(
                        "fixed array size {n} is outside 1..={MAX_FIXED_ARRAY_LEN}"
                    ));
                }
                Arity::Fixed(n)
            };
            (&inner_and_base[..open], arity)
        }
        None => (tok, Arity::Single),
    };
    if base_tok.contains('[') || base_tok.contains(']') {
        return Err(format!("invalid array type `{tok}`"));
    }
    let base = if let Some(b) = base_tok.strip_prefix("string<=") {
        BaseType::String {
            bound: Some(parse_usize(b)?),
        }
    } else if let Some(b) = base_tok.strip_prefix("wstring<=") {
        BaseType::WString {
            bound: Some(parse_usize(b)?),
        }
    } else if base_tok == "string" {
        BaseType::String { bound: None }
    } else if base_tok == "wstring" {
        BaseType::WString { bound: None }
    } else if let Some(p) = Primitive::from_name(base_tok) {
        BaseType::Primitive(p)
    } else if is_type_reference(base_tok) {
        BaseType::Msg(base_tok.to_string())
    } else {
        return Err(format!("invalid type `{tok}`"));
    };
    Ok(FieldType { base, arity })
}

/// `"…"` or `'…'` with backslash escapes → the string; anything else as written.
pub(crate) fn unquote(v: &str) -> String {
    let bytes = v.as_bytes();
    let quoted = bytes.len() >= 2
        && (bytes[0] == b'"' || bytes[0] == b'\'')
        && bytes[bytes.len() - 1] == bytes[0];
    if !quoted {
        return v.to_string();
    }
    let inner = &v[1..v.len() - 1];
    let mut out = String::with_capacity(inner.len());
    let mut chars = inner.chars();
    while let Some(c) = chars.next() {
        if c != '\\' {
            out.push(c);
            continue;
        }
        match chars.next() {
            Some('n') => out.push('\n'),
            Some('t') => out.push('\t'),
            Some(e @ ('\\' | '"' | '\'')) => out.push(e),
            Some(other) => {
                out.push('\\');
                out.push(other);
            }
            None => out.push('\\'),
        }
    }
    out
}

fn parse_int(v: &str) -> Option<i128> {
    let (neg, digits) = match v.strip_prefix('-') {
        Some(d) => (true, d),
        None => (false, v.strip_prefix('+').unwrap_or(v)),
    };
    let (radix, digits) = if let Some(h) = digits
        .strip_prefix("0x")
        .or_else(|| digits.strip_prefix("0X"))
    {
        (16, h)
    } else if let Some(b) = digits.strip_prefix("0b") {
        (2, b)
    } else if let Some(o) = digits.strip_prefix("0o") {
        (8, o)
    } else {
        (10, digits)
    };
    if digits.is_empty() || digits.len() > 40 || !digits.chars().all(|c| c.is_digit(radix)) {
        return None;
    }
    let x = i128::from_str_radix(digits, radix).ok()?;
    Some(if neg { -x } else { x })
}

/// Parse a constant (or scalar default) value of type `base`.
pub(crate) fn parse_const(base: &BaseType, v: &str) -> Result<ConstValue, String> {
    match base {
        BaseType::String { bound } => {
            let s = unquote(v);
            match bound {
                Some(b) if s.len() > *b => Err(format!("string value longer than its bound {b}")),
                _ => Ok(ConstValue::Str(s)),
            }
        }
        BaseType::WString { bound } => {
            let s = unquote(v);
            match bound {
                Some(b) if s.chars().count() > *b => {
                    Err(format!("wstring value longer than its bound {b}"))
                }
                _ => Ok(ConstValue::Str(s)),
            }
        }
        BaseType::Msg(_) => Err("constants must have a primitive or string type".into()),
        BaseType::Primitive(p) => match p {
            Primitive::Bool => match v {
                "true" | "True" | "TRUE" | "1" => Ok(ConstValue::Bool(true)),
                "false" | "False" | "FALSE" | "0" => Ok(ConstValue::Bool(false)),
                _ => Err(format!("`{v}` is not a bool")),
            },
            Primitive::Float32 | Primitive::Float64 => v
                .parse::<f64>()
                .map(ConstValue::Float)
                .map_err(|_| format!("`{v}` is not a {}", p.name())),
            _ => {
                let x = parse_int(v).ok_or_else(|| format!("`{v}` is not an integer"))?;
                let (lo, hi) = p.int_range().unwrap_or((0, 0));
                if x < lo || x > hi {
                    return Err(format!("{v} is out of range for {}", p.name()));
                }
                Ok(if p.is_signed_int() {
                    ConstValue::Int(x as i64)
                } else {
                    ConstValue::UInt(x as u64)
                })
            }
        },
    }
}

impl fmt::Display for BaseType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BaseType::Primitive(p) => f.write_str(p.name()),
            BaseType::String { bound: None } => f.write_str("string"),
            BaseType::String { bound: Some(b) } => write!(f, "string<={b}"),
            BaseType::WString { bound: None } => f.write_str("wstring"),
            BaseType::WString { bound: Some(b) } => write!(f, "wstring<={b}"),
            BaseType::Msg(n) => f.write_str(n),
        }
    }
}

impl fmt::Display for FieldType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.base)?;
        match self.arity {
            Arity::Single => Ok(()),
            Arity::Fixed(n) => write!(f, "[{n}]"),
            Arity::Bounded(n) => write!(f, "[<={n}]"),
            Arity::Unbounded => f.write_str("[]"),
        }
    }
}

/// Real ROS 2 Humble message definitions (ros2/common_interfaces, ros2/rcl_interfaces), laid
/// out as rosbag2 stores them in MCAP `ros2msg` schema records: the top-level definition, then
/// for each dependency a blank line, 80 `=`, `MSG: pkg/Name` and its definition. The constant
/// names are the top-level types; use them as schema data with schema name
/// `pkg/msg/Name` (see [`ALL`](schemas::ALL)).
pub mod schemas {
    macro_rules! sep {
        ($name:literal) => {
            concat!(
                "\n================================================================================\nMSG: ",
                $name,
                "\n"
            )
        };
    }

    macro_rules! time_def {
        () => {
            "# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 10e9).
uint32 nanosec
"
        };
    }

    macro_rules! duration_def {
        () => {
            "# Duration defines a period between two time points.
# Messages of this datatype are of ROS Time following this design:
# https://design.ros2.org/articles/clock_and_time.html

# Seconds component, range is valid over any possible int32 value.
int32 sec

# Nanoseconds component in the range of [0, 10e9).
uint32 nanosec
"
        };
    }

    macro_rules! header_def {
        () => {
            "# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
"
        };
    }

    macro_rules! header_deps {
        () => {
            concat!(
                sep!("std_msgs/Header"),
                header_def!(),
                sep!("builtin_interfaces/Time"),
                time_def!()
            )
        };
    }

    macro_rules! joint_state_def {
        () => {
            "# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.

std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort
"
        };
    }

    /// The `header` field of both image messages, with its comment as upstream writes it.
    macro_rules! image_header_field {
        () => {
            "std_msgs/Header header # Header timestamp should be acquisition time of image
                             # Header frame_id should be optical frame of camera
                             # origin of frame should be optical center of cameara
                             # +x should point to the right in the image
                             # +y should point down in the image
                             # +z should point into to plane of the image
"
        };
    }

    macro_rules! compressed_image_def {
        () => {
            concat!(
                "# This message contains a compressed image.

",
                image_header_field!(),
                "
string format                # Specifies the format of the data
                             # Acceptable values differ by the image transport used:
                             # - compressed_image_transport:
                             #     ORIG_PIXFMT; CODEC compressed [COMPRESSED_PIXFMT]
                             #   where:
                             #   - ORIG_PIXFMT is pixel format of the raw image, i.e.
                             #     the content of sensor_msgs/Image/encoding with
                             #     values from include/sensor_msgs/image_encodings.h
                             #   - CODEC is one of [jpeg, png, tiff]
                             #   - COMPRESSED_PIXFMT is only appended for color images
                             #     and is the pixel format used by the compression
                             #     algorithm. Valid values for jpeg encoding are:
                             #     [bgr8, rgb8]. Valid values for png encoding are:
                             #     [bgr8, rgb8, bgr16, rgb16].
                             #   If the field is empty or does not correspond to the
                             #   above pattern, the image is treated as bgr8 or mono8
                             #   jpeg image (depending on the number of channels).
                             # - compressed_depth_image_transport:
                             #     ORIG_PIXFMT; compressedDepth CODEC
                             #   where:
                             #   - ORIG_PIXFMT is pixel format of the raw image, i.e.
                             #     the content of sensor_msgs/Image/encoding with
                             #     values from include/sensor_msgs/image_encodings.h
                             #     It is usually one of [16UC1, 32FC1].
                             #   - CODEC is one of [png, rvl]
                             #   If the field is empty or does not correspond to the
                             #   above pattern, the image is treated as png image.
                             # - Other image transports can store whatever values they
                             #   need for successful decoding of the image. Refer to
                             #   documentation of the other transports for details.

uint8[] data                 # Compressed image buffer
"
            )
        };
    }

    macro_rules! image_def {
        () => {
            concat!(
                "# This message contains an uncompressed image
# (0, 0) is at top-left corner of image

",
                image_header_field!(),
                "                             # If the frame_id here and the frame_id of the CameraInfo
                             # message associated with the image conflict
                             # the behavior is undefined

uint32 height                # image height, that is, number of rows
uint32 width                 # image width, that is, number of columns

# The legal values for encoding are in file include/sensor_msgs/image_encodings.hpp
# If you want to standardize a new string format, join
# ros-users@lists.ros.org and send an email proposing a new encoding.

string encoding       # Encoding of pixels -- channel meaning, ordering, size
                      # taken from the list of strings in include/sensor_msgs/image_encodings.hpp

uint8 is_bigendian    # is this data bigendian?
uint32 step           # Full row length in bytes
uint8[] data          # actual matrix data, size is (step * rows)
"
            )
        };
    }

    macro_rules! camera_info_def {
        () => {
            r#"# This message defines meta information for a camera. It should be in a
# camera namespace on topic "camera_info" and accompanied by up to five
# image topics named:
#
#   image_raw - raw data from the camera driver, possibly Bayer encoded
#   image            - monochrome, distorted
#   image_color      - color, distorted
#   image_rect       - monochrome, rectified
#   image_rect_color - color, rectified
#
# The image_pipeline contains packages (image_proc, stereo_image_proc)
# for producing the four processed image topics from image_raw and
# camera_info. The meaning of the camera parameters are described in
# detail at http://www.ros.org/wiki/image_pipeline/CameraInfo.
#
# The image_geometry package provides a user-friendly interface to
# common operations using this meta information. If you want to, e.g.,
# project a 3d point into image coordinates, we strongly recommend
# using image_geometry.
#
# If the camera is uncalibrated, the matrices D, K, R, P should be left
# zeroed out. In particular, clients may assume that K[0] == 0.0
# indicates an uncalibrated camera.

#######################################################################
#                     Image acquisition info                          #
#######################################################################

# Time of image acquisition, camera coordinate frame ID
std_msgs/Header header # Header timestamp should be acquisition time of image
                       # Header frame_id should be optical frame of camera
                       # origin of frame should be optical center of camera
                       # +x should point to the right in the image
                       # +y should point down in the image
                       # +z should point into the plane of the image


#######################################################################
#                      Calibration Parameters                         #
#######################################################################
# These are fixed during camera calibration. Their values will be the #
# same in all messages until the camera is recalibrated. Note that    #
# self-calibrating systems may "recalibrate" frequently.              #
#                                                                     #
# The internal parameters can be used to warp a raw (distorted) image #
# to:                                                                 #
#   1. An undistorted image (requires D and K)                        #
#   2. A rectified image (requires D, K, R)                           #
# The projection matrix P projects 3D points into the rectified image.#
#######################################################################

# The image dimensions with which the camera was calibrated.
# Normally this will be the full camera resolution in pixels.
uint32 height
uint32 width

# The distortion model used. Supported models are listed in
# sensor_msgs/distortion_models.hpp. For most cameras, "plumb_bob" - a
# simple model of radial and tangential distortion - is sufficent.
string distortion_model

# The distortion parameters, size depending on the distortion model.
# For "plumb_bob", the 5 parameters are: (k1, k2, t1, t2, k3).
float64[] d

# Intrinsic camera matrix for the raw (distorted) images.
#     [fx  0 cx]
# K = [ 0 fy cy]
#     [ 0  0  1]
# Projects 3D points in the camera coordinate frame to 2D pixel
# coordinates using the focal lengths (fx, fy) and principal point
# (cx, cy).
float64[9] k # 3x3 row-major matrix

# Rectification matrix (stereo cameras only)
# A rotation matrix aligning the camera coordinate system to the ideal
# stereo image plane so that epipolar lines in both stereo images are
# parallel.
float64[9] r # 3x3 row-major matrix

# Projection/camera matrix
#     [fx'  0  cx' Tx]
# P = [ 0  fy' cy' Ty]
#     [ 0   0   1   0]
# By convention, this matrix specifies the intrinsic (camera) matrix
#  of the processed (rectified) image. That is, the left 3x3 portion
#  is the normal camera intrinsic matrix for the rectified image.
# It projects 3D points in the camera coordinate frame to 2D pixel
#  coordinates using the focal lengths (fx', fy') and principal point
#  (cx', cy') - these may differ from the values in K.
# For monocular cameras, Tx = Ty = 0. Normally, monocular cameras will
#  also have R = the identity and P[1:3,1:3] = K.
# For a stereo pair, the fourth column [Tx Ty 0]' is related to the
#  position of the optical center of the second camera in the first
#  camera's frame. We assume Tz = 0 so both cameras are in the same
#  stereo image plane. The first camera always has Tx = Ty = 0. For
#  the right (second) camera of a horizontal stereo pair, Ty = 0 and
#  Tx = -fx' * B, where B is the baseline between the cameras.
# Given a 3D point [X Y Z]', the projection (x, y) of the point onto
#  the rectified image is given by:
#  [u v w]' = P * [X Y Z 1]'
#         x = u / w
#         y = v / w
#  This holds for both images of a stereo pair.
float64[12] p # 3x4 row-major matrix


#######################################################################
#                      Operational Parameters                         #
#######################################################################
# These define the image region actually captured by the camera       #
# driver. Although they affect the geometry of the output image, they #
# may be changed freely without recalibrating the camera.             #
#######################################################################

# Binning refers here to any camera setting which combines rectangular
#  neighborhoods of pixels into larger "super-pixels." It reduces the
#  resolution of the output image to
#  (width / binning_x) x (height / binning_y).
# The default values binning_x = binning_y = 0 is considered the same
#  as binning_x = binning_y = 1 (no subsampling).
uint32 binning_x
uint32 binning_y

# Region of interest (subwindow of full camera resolution), given in
#  full resolution (unbinned) image coordinates. A particular ROI
#  always denotes the same window of pixels on the camera sensor,
#  regardless of binning settings.
# The default setting of roi (all values 0) is considered the same as
#  full resolution (roi.width = width, roi.height = height).
RegionOfInterest roi
"#
        };
    }

    macro_rules! region_of_interest_def {
        () => {
            r#"# This message is used to specify a region of interest within an image.
#
# When used to specify the ROI setting of the camera when the image was
# taken, the height and width fields should either match the height and
# width fields for the associated image; or height = width = 0
# indicates that the full resolution image was captured.

uint32 x_offset  # Leftmost pixel of the ROI
                 # (0 if the ROI includes the left edge of the image)
uint32 y_offset  # Topmost pixel of the ROI
                 # (0 if the ROI includes the top edge of the image)
uint32 height    # Height of ROI
uint32 width     # Width of ROI

# True if a distinct rectified ROI should be calculated from the "raw"
# ROI in this message. Typically this should be False if the full image
# is captured (ROI not used), and True if a subwindow is captured (ROI
# used).
bool do_rectify
"#
        };
    }

    macro_rules! pose_stamped_def {
        () => {
            "# A Pose with reference coordinate frame and timestamp

std_msgs/Header header
Pose pose
"
        };
    }

    macro_rules! pose_def {
        () => {
            "# A representation of pose in free space, composed of position and orientation.

Point position
Quaternion orientation
"
        };
    }

    macro_rules! point_def {
        () => {
            "# This contains the position of a point in free space
float64 x
float64 y
float64 z
"
        };
    }

    macro_rules! quaternion_def {
        () => {
            "# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1
"
        };
    }

    macro_rules! example_deprecation {
        () => {
            "# This was originally provided as an example message.
# It is deprecated as of Foxy, it is recommended to create your own
# semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

"
        };
    }

    /// `builtin_interfaces/msg/Time`.
    pub const TIME: &str = time_def!();
    /// `builtin_interfaces/msg/Duration`.
    pub const DURATION: &str = duration_def!();
    /// `std_msgs/msg/Header`.
    pub const HEADER: &str = concat!(header_def!(), sep!("builtin_interfaces/Time"), time_def!());
    /// `std_msgs/msg/Float64`.
    pub const FLOAT64: &str = concat!(example_deprecation!(), "float64 data\n");
    /// `std_msgs/msg/Bool`.
    pub const BOOL: &str = concat!(example_deprecation!(), "bool data\n");
    /// `sensor_msgs/msg/JointState`.
    pub const JOINT_STATE: &str = concat!(joint_state_def!(), header_deps!());
    /// `sensor_msgs/msg/CompressedImage`.
    pub const COMPRESSED_IMAGE: &str = concat!(compressed_image_def!(), header_deps!());
    /// `sensor_msgs/msg/Image`.
    pub const IMAGE: &str = concat!(image_def!(), header_deps!());
    /// `sensor_msgs/msg/CameraInfo`.
    pub const CAMERA_INFO: &str = concat!(
        camera_info_def!(),
        header_deps!(),
        sep!("sensor_msgs/RegionOfInterest"),
        region_of_interest_def!()
    );
    /// What `geometry_msgs/Pose` refers to.
    macro_rules! pose_deps {
        () => {
            concat!(
                sep!("geometry_msgs/Point"),
                point_def!(),
                sep!("geometry_msgs/Quaternion"),
                quaternion_def!()
            )
        };
    }

    /// `geometry_msgs/msg/PoseStamped`.
    pub const POSE_STAMPED: &str = concat!(
        pose_stamped_def!(),
        header_deps!(),
        sep!("geometry_msgs/Pose"),
        pose_def!(),
        pose_deps!()
    );

    macro_rules! pose_array_def {
        () => {
            "# An array of poses with a header for global reference.

std_msgs/Header header

Pose[] poses
"
        };
    }

    /// `std_msgs/msg/String`.
    pub const STRING: &str = concat!(example_deprecation!(), "string data\n");
    /// `std_msgs/msg/Int32`.
    pub const INT32: &str = concat!(example_deprecation!(), "int32 data\n");
    /// `geometry_msgs/msg/Point`.
    pub const POINT: &str = point_def!();
    /// `geometry_msgs/msg/Quaternion`.
    pub const QUATERNION: &str = quaternion_def!();
    /// `geometry_msgs/msg/Pose`.
    pub const POSE: &str = concat!(pose_def!(), pose_deps!());
    /// `geometry_msgs/msg/PoseArray`.
    pub const POSE_ARRAY: &str = concat!(
        pose_array_def!(),
        header_deps!(),
        sep!("geometry_msgs/Pose"),
        pose_def!(),
        pose_deps!()
    );

    /// `(schema name, schema data)` for every schema above.
    pub const ALL: &[(&str, &str)] = &[
        ("sensor_msgs/msg/JointState", JOINT_STATE),
        ("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE),
        ("sensor_msgs/msg/Image", IMAGE),
        ("sensor_msgs/msg/CameraInfo", CAMERA_INFO),
        ("geometry_msgs/msg/PoseStamped", POSE_STAMPED),
        ("std_msgs/msg/Float64", FLOAT64),
        ("std_msgs/msg/Bool", BOOL),
        ("std_msgs/msg/Header", HEADER),
        ("builtin_interfaces/msg/Time", TIME),
        ("builtin_interfaces/msg/Duration", DURATION),
        ("std_msgs/msg/String", STRING),
        ("std_msgs/msg/Int32", INT32),
        ("geometry_msgs/msg/Pose", POSE),
        ("geometry_msgs/msg/PoseArray", POSE_ARRAY),
        ("geometry_msgs/msg/Point", POINT),
        ("geometry_msgs/msg/Quaternion", QUATERNION),
    ];
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ty(base: BaseType, arity: Arity) -> FieldType {
        FieldType { base, arity }
    }
    fn prim(p: Primitive) -> BaseType {
        BaseType::Primitive(p)
    }
    fn msg(n: &str) -> BaseType {
        BaseType::Msg(n.to_string())
    }
    fn field_list(def: &MsgDef) -> Vec<(String, String)> {
        def.fields
            .iter()
            .map(|f| (f.name.clone(), f.ty.to_string()))
            .collect()
    }
    fn pairs(v: &[(&str, &str)]) -> Vec<(String, String)> {
        v.iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    }

    #[test]
    fn every_reference_schema_parses() {
        for (name, text) in schemas::ALL {
            let reg =
                MsgRegistry::from_schema(name, text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(reg.contains(name), "{name}");
        }
    }

    #[test]
    fn separator_is_80_equals_signs() {
        let line = schemas::JOINT_STATE
            .lines()
            .find(|l| l.starts_with('='))
            .unwrap();
        assert_eq!(line.len(), 80);
        assert!(schemas::JOINT_STATE.contains("\n\n==="));
        assert!(schemas::JOINT_STATE.contains("=\nMSG: std_msgs/Header\n# Standard"));
    }

    #[test]
    fn joint_state_fields() {
        let reg =
            MsgRegistry::from_schema("sensor_msgs/msg/JointState", schemas::JOINT_STATE).unwrap();
        let js = reg.get("sensor_msgs/JointState").unwrap();
        assert_eq!(js.name, "sensor_msgs/msg/JointState");
        assert_eq!(
            field_list(js),
            pairs(&[
                ("header", "std_msgs/msg/Header"),
                ("name", "string[]"),
                ("position", "float64[]"),
                ("velocity", "float64[]"),
                ("effort", "float64[]"),
            ])
        );
        let header = reg.get("std_msgs/msg/Header").unwrap();
        assert_eq!(
            field_list(header),
            pairs(&[
                ("stamp", "builtin_interfaces/msg/Time"),
                ("frame_id", "string")
            ])
        );
        let time = reg.get("builtin_interfaces/Time").unwrap();
        assert_eq!(
            field_list(time),
            pairs(&[("sec", "int32"), ("nanosec", "uint32")])
        );
        assert_eq!(reg.len(), 3);
        assert!(reg.constants_free());
    }

    impl MsgRegistry {
        fn constants_free(&self) -> bool {
            self.defs.values().all(|d| d.constants.is_empty())
        }
    }

    #[test]
    fn camera_info_fields() {
        let reg =
            MsgRegistry::from_schema("sensor_msgs/msg/CameraInfo", schemas::CAMERA_INFO).unwrap();
        let ci = reg.get("sensor_msgs/msg/CameraInfo").unwrap();
        assert_eq!(
            field_list(ci),
            pairs(&[
                ("header", "std_msgs/msg/Header"),
                ("height", "uint32"),
                ("width", "uint32"),
                ("distortion_model", "string"),
                ("d", "float64[]"),
                ("k", "float64[9]"),
                ("r", "float64[9]"),
                ("p", "float64[12]"),
                ("binning_x", "uint32"),
                ("binning_y", "uint32"),
                ("roi", "sensor_msgs/msg/RegionOfInterest"),
            ])
        );
        assert_eq!(ci.field("k").unwrap().ty.arity, Arity::Fixed(9));
        let roi = reg.get("sensor_msgs/RegionOfInterest").unwrap();
        assert_eq!(
            field_list(roi),
            pairs(&[
                ("x_offset", "uint32"),
                ("y_offset", "uint32"),
                ("height", "uint32"),
                ("width", "uint32"),
                ("do_rectify", "bool"),
            ])
        );
    }

    #[test]
    fn images_and_scalars() {
        let reg =
            MsgRegistry::from_schema("sensor_msgs/msg/CompressedImage", schemas::COMPRESSED_IMAGE)
                .unwrap();
        assert_eq!(
            field_list(reg.get("sensor_msgs/msg/CompressedImage").unwrap()),
            pairs(&[
                ("header", "std_msgs/msg/Header"),
                ("format", "string"),
                ("data", "uint8[]"),
            ])
        );
        let reg = MsgRegistry::from_schema("sensor_msgs/msg/Image", schemas::IMAGE).unwrap();
        assert_eq!(
            field_list(reg.get("sensor_msgs/msg/Image").unwrap()),
            pairs(&[
                ("header", "std_msgs/msg/Header"),
                ("height", "uint32"),
                ("width", "uint32"),
                ("encoding", "string"),
                ("is_bigendian", "uint8"),
                ("step", "uint32"),
                ("data", "uint8[]"),
            ])
        );
        let reg = MsgRegistry::from_schema("std_msgs/msg/Float64", schemas::FLOAT64).unwrap();
        assert_eq!(
            field_list(reg.get("std_msgs/Float64").unwrap()),
            pairs(&[("data", "float64")])
        );
        let reg = MsgRegistry::from_schema("std_msgs/msg/Bool", schemas::BOOL).unwrap();
        assert_eq!(
            field_list(reg.get("std_msgs/Bool").unwrap()),
            pairs(&[("data", "bool")])
        );
    }

    #[test]
    fn pose_stamped_resolves_bare_names_in_own_package() {
        let reg = MsgRegistry::from_schema("geometry_msgs/msg/PoseStamped", schemas::POSE_STAMPED)
            .unwrap();
        let ps = reg.get("geometry_msgs/msg/PoseStamped").unwrap();
        assert_eq!(
            field_list(ps),
            pairs(&[
                ("header", "std_msgs/msg/Header"),
                ("pose", "geometry_msgs/msg/Pose")
            ])
        );
        assert_eq!(
            field_list(reg.get("geometry_msgs/Pose").unwrap()),
            pairs(&[
                ("position", "geometry_msgs/msg/Point"),
                ("orientation", "geometry_msgs/msg/Quaternion")
            ])
        );
        let q = reg.get("geometry_msgs/msg/Quaternion").unwrap();
        assert_eq!(q.field("w").unwrap().default.as_deref(), Some("1"));
        assert_eq!(q.field("x").unwrap().default.as_deref(), Some("0"));
        assert_eq!(reg.len(), 6);
    }

    #[test]
    fn msg_lines_with_msg_infix_are_accepted() {
        let text = schemas::JOINT_STATE
            .replace("MSG: std_msgs/Header", "MSG: std_msgs/msg/Header")
            .replace(
                "MSG: builtin_interfaces/Time",
                "MSG: builtin_interfaces/msg/Time",
            );
        let reg = MsgRegistry::from_schema("sensor_msgs/JointState", &text).unwrap();
        assert!(reg.contains("sensor_msgs/msg/JointState"));
        assert!(reg.contains("std_msgs/Header"));
        assert_eq!(reg.len(), 3);
    }

    #[test]
    fn crlf_line_endings() {
        let text = schemas::POSE_STAMPED.replace('\n', "\r\n");
        let reg = MsgRegistry::from_schema("geometry_msgs/msg/PoseStamped", &text).unwrap();
        assert_eq!(reg.len(), 6);
    }

    #[test]
    fn types_constants_defaults_and_comments() {
        let text = r#"# a comment
int32 FOO=1
int32 NEG = -7 # negative
uint8 HEX=0x10
float64 HALF=2.5e-1
bool ON=true
string BAR="x # not a comment" # a comment
string PLAIN=hello world
string SQ='it''s'
int32 x 5
string s "a#b"  # c
string<=8 tag
wstring w
wstring<=3 wb
int32[<=3] small
float32[4] f
byte b
char c
int8[] i8s
uint64[2] big
string<=5[<=2] names
bool[] flags
float64[] xs [1.0, 2.0]   # default array
"#;
        let reg = MsgRegistry::from_schema("my_msgs/msg/All", text).unwrap();
        let d = reg.get("my_msgs/All").unwrap();
        let c = |n: &str| d.constant(n).unwrap().value.clone();
        assert_eq!(c("FOO"), ConstValue::Int(1));
        assert_eq!(c("NEG"), ConstValue::Int(-7));
        assert_eq!(c("HEX"), ConstValue::UInt(16));
        assert_eq!(c("HALF"), ConstValue::Float(0.25));
        assert_eq!(c("ON"), ConstValue::Bool(true));
        assert_eq!(c("BAR"), ConstValue::Str("x # not a comment".into()));
        assert_eq!(c("PLAIN"), ConstValue::Str("hello world".into()));
        assert_eq!(c("SQ"), ConstValue::Str("it''s".into()));
        assert_eq!(d.constants.len(), 8);
        assert_eq!(
            field_list(d),
            pairs(&[
                ("x", "int32"),
                ("s", "string"),
                ("tag", "string<=8"),
                ("w", "wstring"),
                ("wb", "wstring<=3"),
                ("small", "int32[<=3]"),
                ("f", "float32[4]"),
                ("b", "byte"),
                ("c", "char"),
                ("i8s", "int8[]"),
                ("big", "uint64[2]"),
                ("names", "string<=5[<=2]"),
                ("flags", "bool[]"),
                ("xs", "float64[]"),
            ])
        );
        assert_eq!(d.field("x").unwrap().default.as_deref(), Some("5"));
        assert_eq!(d.field("s").unwrap().default.as_deref(), Some("\"a#b\""));
        assert_eq!(
            d.field("xs").unwrap().default.as_deref(),
            Some("[1.0, 2.0]")
        );
        assert_eq!(
            d.field("names").unwrap().ty,
            ty(BaseType::String { bound: Some(5) }, Arity::Bounded(2))
        );
        assert_eq!(
            d.field("f").unwrap().ty,
            ty(prim(Primitive::Float32), Arity::Fixed(4))
        );
    }

    fn malformed_line(text: &str) -> (usize, String) {
        match MsgRegistry::from_schema("my_msgs/msg/Bad", text) {
            Err(MsgError::Malformed { line, reason, .. }) => (line, reason),
            other => panic!("expected Malformed for {text:?}, got {other:?}"),
        }
    }

    #[test]
    fn malformed_lines_report_line_number() {
        assert_eq!(malformed_line("int32 a\n\n int32\n").0, 3);
        assert_eq!(malformed_line("# c\nint32 a b c\nint32 x[\n").0, 3);
        assert_eq!(malformed_line("int32[0] a\n").0, 1);
        assert_eq!(malformed_line("int32[99999999999] a\n").0, 1);
        assert_eq!(malformed_line("float64[[3]] a\n").0, 1);
        assert_eq!(malformed_line("int32 1abc\n").0, 1);
        assert_eq!(malformed_line("int32 a$\n").0, 1);
        assert_eq!(malformed_line("int32#x a\n").0, 1);
        assert_eq!(malformed_line("a-b c\n").0, 1);
        let (l, r) = malformed_line("int32 a\nuint8 X=300\n");
        assert_eq!(l, 2);
        assert!(r.contains("out of range"), "{r}");
        assert!(malformed_line("bool B=maybe\n").1.contains("bool"));
        assert!(malformed_line("float64 F=abc\n").1.contains("float64"));
        assert!(malformed_line("int32[] A=1\n").1.contains("constants"));
        assert!(malformed_line("string<=2 S=\"abc\"\n").1.contains("bound"));
        assert!(malformed_line("int32 a\nint32 a\n").1.contains("twice"));
        // Section headers
        let sep = "=".repeat(80);
        assert_eq!(
            malformed_line(&format!("int32 a\n{sep}\nint32 b\n")).0,
            3,
            "missing MSG: line"
        );
        assert!(malformed_line(&format!("int32 a\n{sep}\nIDL: a/B\n"))
            .1
            .contains("IDL"));
        assert_eq!(
            malformed_line(&format!("A a\n{sep}\nMSG: not a name\n")).0,
            3
        );
        // The line number counts across sections.
        assert_eq!(
            malformed_line(&format!(
                "my_msgs/A a\n{sep}\nMSG: my_msgs/A\nint32 ok\n??? x\n"
            ))
            .0,
            5
        );
    }

    #[test]
    fn malformed_error_message_names_schema_line_and_text() {
        let e = MsgRegistry::from_schema("my_msgs/msg/Bad", "int32 a\nfloat64 = 3\n").unwrap_err();
        let s = e.to_string();
        assert!(s.contains("my_msgs/msg/Bad"), "{s}");
        assert!(s.contains("line 2"), "{s}");
        assert!(s.contains("float64 = 3"), "{s}");
    }

    #[test]
    fn unknown_type_names_referencing_type_and_field() {
        let sep = "=".repeat(80);
        let text =
            format!("my_msgs/Inner inner\n{sep}\nMSG: my_msgs/Inner\nint32 a\nGhost ghost\n");
        match MsgRegistry::from_schema("my_msgs/msg/Outer", &text) {
            Err(MsgError::UnknownType {
                referenced_by,
                field,
                type_name,
                ..
            }) => {
                assert_eq!(referenced_by, "my_msgs/msg/Inner");
                assert_eq!(field, "ghost");
                assert_eq!(type_name, "Ghost");
            }
            other => panic!("{other:?}"),
        }
        // A qualified reference to a missing package.
        let e = MsgRegistry::from_schema("a/msg/B", "other_pkg/Thing t\n").unwrap_err();
        assert!(e.to_string().contains("other_pkg/Thing"), "{e}");
        assert!(e.to_string().contains("field `t`"), "{e}");
        // ROS 1 `time` is not a ROS 2 type.
        assert!(matches!(
            MsgRegistry::from_schema("a/msg/B", "time t\n"),
            Err(MsgError::UnknownType { .. })
        ));
    }

    #[test]
    fn recursion_is_rejected() {
        let sep = "=".repeat(80);
        let text = format!("B b\n{sep}\nMSG: p/B\nA[] back\n");
        match MsgRegistry::from_schema("p/msg/A", &text) {
            Err(MsgError::Recursive { cycle, .. }) => {
                assert!(cycle.contains("p/msg/A -> p/msg/B -> p/msg/A"), "{cycle}")
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            MsgRegistry::from_schema("p/msg/A", "int32 x\nA[<=2] children\n"),
            Err(MsgError::Recursive { .. })
        ));
    }

    #[test]
    fn deep_nesting_is_rejected_without_overflowing_the_stack() {
        let sep = "=".repeat(80);
        let mut text = String::from("T0 next\n");
        for i in 0..2000 {
            text.push_str(&format!("{sep}\nMSG: p/T{i}\nT{} next\n", i + 1));
        }
        text.push_str(&format!("{sep}\nMSG: p/T2000\nint32 end\n"));
        assert!(matches!(
            MsgRegistry::from_schema("p/msg/Top", &text),
            Err(MsgError::TooDeep { .. })
        ));
        // A wide diamond does not blow up (memoised).
        let mut text = String::from("D0 a\nD0 b\n");
        for i in 0..40 {
            text.push_str(&format!("{sep}\nMSG: p/D{i}\nD{n} a\nD{n} b\n", n = i + 1));
        }
        text.push_str(&format!("{sep}\nMSG: p/D40\nint32 end\n"));
        MsgRegistry::from_schema("p/msg/Top", &text).unwrap();
    }

    #[test]
    fn ros1_style_header_and_same_package_preference() {
        let sep = "=".repeat(80);
        // Bare `Header` in another package → std_msgs/msg/Header.
        let text = format!(
            "Header header\nfloat64 v\n{sep}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
        );
        let reg = MsgRegistry::from_schema("my_msgs/msg/Reading", &text).unwrap();
        assert_eq!(
            reg.get("my_msgs/Reading").unwrap().fields[0].ty.base,
            msg("std_msgs/msg/Header")
        );
        // Built-in Time fallback was used.
        assert!(reg.contains("builtin_interfaces/msg/Time"));
        // A Header in the same package wins.
        let text = format!(
            "Header header\n{sep}\nMSG: std_msgs/Header\nstring frame_id\n{sep}\nMSG: my_msgs/Header\nint32 mine\n"
        );
        let reg = MsgRegistry::from_schema("my_msgs/msg/Reading", &text).unwrap();
        assert_eq!(
            reg.get("my_msgs/Reading").unwrap().fields[0].ty.base,
            msg("my_msgs/msg/Header")
        );
    }

    #[test]
    fn builtin_time_and_duration_fallbacks() {
        let reg = MsgRegistry::from_schema(
            "my_msgs/msg/Span",
            "builtin_interfaces/Time start\nbuiltin_interfaces/msg/Duration length\n",
        )
        .unwrap();
        let dur = reg.get("builtin_interfaces/msg/Duration").unwrap();
        assert_eq!(
            field_list(dur),
            pairs(&[("sec", "int32"), ("nanosec", "uint32")])
        );
        assert!(reg.contains("builtin_interfaces/Time"));
        // No fallback for anything else.
        assert!(MsgRegistry::from_schema("a/msg/B", "builtin_interfaces/Other o\n").is_err());
    }

    #[test]
    fn add_schema_merges_and_refuses_conflicts() {
        let mut reg = MsgRegistry::new();
        assert!(reg.is_empty());
        let top = reg
            .add_schema("sensor_msgs/JointState", schemas::JOINT_STATE)
            .unwrap();
        assert_eq!(top, "sensor_msgs/msg/JointState");
        reg.add_schema("sensor_msgs/msg/CameraInfo", schemas::CAMERA_INFO)
            .unwrap();
        assert_eq!(reg.len(), 5);
        let err = reg
            .add_schema("std_msgs/msg/Header", "string frame_id\n")
            .unwrap_err();
        assert!(matches!(err, MsgError::Conflict { .. }), "{err}");
        assert_eq!(reg.len(), 5);
        // A schema may refer to types registered earlier.
        reg.add_schema(
            "my_msgs/msg/Pair",
            "sensor_msgs/JointState a\nsensor_msgs/JointState b\n",
        )
        .unwrap();
        // A real definition replaces an earlier built-in fallback.
        let mut reg = MsgRegistry::from_schema("a/msg/B", "builtin_interfaces/Time t\n").unwrap();
        reg.add_schema("builtin_interfaces/msg/Time", "int32 sec\nuint32 nanosec\n")
            .unwrap();
        reg.add_schema("c/msg/D", "builtin_interfaces/Time t\n")
            .unwrap();
    }

    #[test]
    fn bad_names_and_bytes() {
        assert!(matches!(
            MsgRegistry::from_schema("JointState", "int32 a\n"),
            Err(MsgError::BadTypeName { .. })
        ));
        assert!(matches!(
            MsgRegistry::from_schema_bytes("a/msg/B", b"int32 a\n\xff\xfe"),
            Err(MsgError::NotUtf8 { offset: 8, .. })
        ));
        assert_eq!(
            normalize_type_name("sensor_msgs/Image").as_deref(),
            Some("sensor_msgs/msg/Image")
        );
        assert_eq!(
            normalize_type_name("sensor_msgs/msg/Image").as_deref(),
            Some("sensor_msgs/msg/Image")
        );
        assert_eq!(normalize_type_name("Image"), None);
        assert_eq!(normalize_type_name("a/b/c/d"), None);
        assert_eq!(normalize_type_name("a//B"), None);
    }

    #[test]
    fn empty_definition_is_a_message_without_fields() {
        let reg = MsgRegistry::from_schema("std_msgs/msg/Empty", "").unwrap();
        assert!(reg.get("std_msgs/Empty").unwrap().fields.is_empty());
    }

    #[test]
    fn random_schema_text_never_panics() {
        let mut rng = crate::util::rng::SplitMix64::new(0x9E37_79B9_7F4A_7C15);
        let mut next = move || rng.next_u64();
        let alphabet: Vec<char> = "abcxyzAB019_/[]<=#\"' \n\t=-.MSG:int32string"
            .chars()
            .collect();
        let lines: Vec<&str> = schemas::CAMERA_INFO.lines().collect();
        for i in 0..3000 {
            let text: String = if i % 2 == 0 {
                let n = (next() % 120) as usize;
                (0..n)
                    .map(|_| alphabet[(next() % alphabet.len() as u64) as usize])
                    .collect()
            } else {
                // Mutate a real schema: drop, duplicate or garble lines.
                let mut out = String::new();
                for l in &lines {
                    match next() % 16 {
                        0 => {}
                        1 => {
                            out.push_str(l);
                            out.push('\n');
                            out.push_str(l);
                        }
                        2 => out.extend(l.chars().rev()),
                        3 => out.push_str(&l[..l.len() / 2]),
                        _ => out.push_str(l),
                    }
                    out.push('\n');
                }
                out
            };
            let _ = MsgRegistry::from_schema("p/msg/Fuzz", &text);
        }
    }
}
