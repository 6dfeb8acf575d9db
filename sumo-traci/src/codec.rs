//! The wire format: big-endian primitives, typed values, command framing and status responses.
//!
//! ```text
//! message  := u32 total_len (counting these 4 bytes), command*
//! command  := u8 len, u8 id, body            -- len counts itself, the id and the body; len ≤ 255
//!           | u8 0, i32 len, u8 id, body     -- extended: len counts the 5 length bytes, the id and the body
//! status   := command with body (u8 result, string description)
//! ```
//!
//! Reading never panics: every shortage, negative length or unknown type becomes a
//! [`TraciError::Protocol`] that names what was being read.

use crate::error::{Result, StatusKind, TraciError};
use crate::ids::types;

/// Largest message this client accepts from SUMO (a sanity bound on the 4-byte length), bytes.
pub const MAX_MESSAGE_LEN: usize = 256 << 20;
/// Deepest nesting of compound values the reader follows.
pub const MAX_COMPOUND_DEPTH: usize = 16;

/// A typed TraCI value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// 0x07.
    UByte(u8),
    /// 0x08.
    Byte(i8),
    /// 0x09.
    Int(i32),
    /// 0x0B.
    Double(f64),
    /// 0x0C.
    String(String),
    /// 0x0E.
    StringList(Vec<String>),
    /// 0x0F: typed values.
    Compound(Vec<Value>),
    /// 0x10.
    DoubleList(Vec<f64>),
    /// 0x01: x, y in m.
    Position2D(f64, f64),
    /// 0x03: x, y, z in m.
    Position3D(f64, f64, f64),
    /// 0x04: edge id, position on the edge (m), lane index.
    RoadMapPosition {
        /// Edge id.
        edge: String,
        /// Position along the edge, m.
        pos: f64,
        /// Lane index.
        lane: u8,
    },
    /// 0x06: points.
    Polygon(Vec<(f64, f64)>),
    /// 0x11: red, green, blue, alpha.
    Color([u8; 4]),
}

impl Value {
    /// The type id written before the value.
    pub fn type_id(&self) -> u8 {
        match self {
            Value::UByte(_) => types::UBYTE,
            Value::Byte(_) => types::BYTE,
            Value::Int(_) => types::INTEGER,
            Value::Double(_) => types::DOUBLE,
            Value::String(_) => types::STRING,
            Value::StringList(_) => types::STRING_LIST,
            Value::Compound(_) => types::COMPOUND,
            Value::DoubleList(_) => types::DOUBLE_LIST,
            Value::Position2D(..) => types::POSITION_2D,
            Value::Position3D(..) => types::POSITION_3D,
            Value::RoadMapPosition { .. } => types::POSITION_ROADMAP,
            Value::Polygon(_) => types::POLYGON,
            Value::Color(_) => types::COLOR,
        }
    }

    /// A short name of the value's type, for error messages.
    pub fn type_name(&self) -> &'static str {
        type_name(self.type_id())
    }

    /// The double, if this is one.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Double(d) => Some(*d),
            _ => None,
        }
    }

    /// The integer, if this is one.
    pub fn as_i32(&self) -> Option<i32> {
        match self {
            Value::Int(i) => Some(*i),
            _ => None,
        }
    }

    /// The string, if this is one.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    /// The string list, if this is one.
    pub fn as_string_list(&self) -> Option<&[String]> {
        match self {
            Value::StringList(l) => Some(l),
            _ => None,
        }
    }

    /// The 2D position, if this is one.
    pub fn as_position(&self) -> Option<(f64, f64)> {
        match self {
            Value::Position2D(x, y) => Some((*x, *y)),
            _ => None,
        }
    }

    /// Appends the type id and the value.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        put_u8(out, self.type_id());
        self.encode_untyped(out)
    }

    /// Appends the value without its type id.
    pub fn encode_untyped(&self, out: &mut Vec<u8>) -> Result<()> {
        match self {
            Value::UByte(b) => put_u8(out, *b),
            Value::Byte(b) => out.extend_from_slice(&b.to_be_bytes()),
            Value::Int(i) => put_i32(out, *i),
            Value::Double(d) => put_f64(out, *d),
            Value::String(s) => put_string(out, s)?,
            Value::StringList(l) => put_string_list(out, l)?,
            Value::Compound(items) => {
                put_i32(out, count(items.len(), "compound")?);
                for item in items {
                    item.encode(out)?;
                }
            }
            Value::DoubleList(l) => {
                put_i32(out, count(l.len(), "double list")?);
                for d in l {
                    put_f64(out, *d);
                }
            }
            Value::Position2D(x, y) => {
                put_f64(out, *x);
                put_f64(out, *y);
            }
            Value::Position3D(x, y, z) => {
                put_f64(out, *x);
                put_f64(out, *y);
                put_f64(out, *z);
            }
            Value::RoadMapPosition { edge, pos, lane } => {
                put_string(out, edge)?;
                put_f64(out, *pos);
                put_u8(out, *lane);
            }
            Value::Polygon(points) => {
                if points.len() < 256 {
                    put_u8(out, points.len() as u8);
                } else {
                    put_u8(out, 0);
                    put_i32(out, count(points.len(), "polygon")?);
                }
                for (x, y) in points {
                    put_f64(out, *x);
                    put_f64(out, *y);
                }
            }
            Value::Color(rgba) => out.extend_from_slice(rgba),
        }
        Ok(())
    }
}

/// A short name of a type id, for error messages.
pub fn type_name(type_id: u8) -> &'static str {
    match type_id {
        types::UBYTE => "ubyte",
        types::BYTE => "byte",
        types::INTEGER => "int",
        types::DOUBLE => "double",
        types::STRING => "string",
        types::STRING_LIST => "stringList",
        types::COMPOUND => "compound",
        types::DOUBLE_LIST => "doubleList",
        types::POSITION_2D => "2D position",
        types::POSITION_3D => "3D position",
        types::POSITION_ROADMAP => "road-map position",
        types::POLYGON => "polygon",
        types::COLOR => "color",
        _ => "unknown type",
    }
}

fn count(n: usize, what: &str) -> Result<i32> {
    i32::try_from(n).map_err(|_| TraciError::protocol(format!("{what} too long to encode ({n} elements)")))
}

/// A short label for error messages, `"{prefix} 0x{id:02x}"`, built on the stack: decoding a step must not
/// allocate for text that only an error would show.
pub struct Label {
    buf: [u8; Label::CAPACITY],
    len: usize,
}

impl Label {
    const CAPACITY: usize = 48;

    /// The label; a prefix too long for the buffer is cut (at a character boundary).
    pub fn new(prefix: &str, id: u8) -> Self {
        const HEX: &[u8; 16] = b"0123456789abcdef";
        let mut end = prefix.len().min(Self::CAPACITY - 5);
        while !prefix.is_char_boundary(end) {
            end -= 1;
        }
        let mut buf = [0u8; Self::CAPACITY];
        buf[..end].copy_from_slice(&prefix.as_bytes()[..end]);
        buf[end..end + 5].copy_from_slice(&[b' ', b'0', b'x', HEX[usize::from(id >> 4)], HEX[usize::from(id & 15)]]);
        Self { buf, len: end + 5 }
    }

    /// The text.
    pub fn as_str(&self) -> &str {
        // Whole characters of a &str and ASCII: always UTF-8.
        core::str::from_utf8(&self.buf[..self.len]).unwrap_or("label")
    }
}

/// Appends a byte.
pub fn put_u8(out: &mut Vec<u8>, v: u8) {
    out.push(v);
}

/// Appends a big-endian i32.
pub fn put_i32(out: &mut Vec<u8>, v: i32) {
    out.extend_from_slice(&v.to_be_bytes());
}

/// Appends a big-endian f64.
pub fn put_f64(out: &mut Vec<u8>, v: f64) {
    out.extend_from_slice(&v.to_be_bytes());
}

/// Appends a string: i32 length, UTF-8 bytes.
pub fn put_string(out: &mut Vec<u8>, s: &str) -> Result<()> {
    put_i32(out, count(s.len(), "string")?);
    out.extend_from_slice(s.as_bytes());
    Ok(())
}

/// Appends a string list: i32 count, strings.
pub fn put_string_list<S: AsRef<str>>(out: &mut Vec<u8>, list: &[S]) -> Result<()> {
    put_i32(out, count(list.len(), "string list")?);
    for s in list {
        put_string(out, s.as_ref())?;
    }
    Ok(())
}

/// Appends one command: the short form when it fits in 255 bytes, else the extended form. `body` writes the
/// command's body after its id.
pub fn put_command(out: &mut Vec<u8>, id: u8, body: impl FnOnce(&mut Vec<u8>) -> Result<()>) -> Result<()> {
    let start = out.len();
    // Reserve the extended header; shrink to the short one afterwards if the command is small.
    out.extend_from_slice(&[0, 0, 0, 0, 0, id]);
    let body_start = out.len();
    if let Err(e) = body(out) {
        out.truncate(start);
        return Err(e);
    }
    let body_len = out.len() - body_start;
    if body_len + 2 <= 255 {
        out[start] = (body_len + 2) as u8;
        out[start + 1] = id;
        out.drain(start + 2..body_start);
    } else {
        let Ok(len) = i32::try_from(body_len + 6) else {
            out.truncate(start);
            return Err(TraciError::protocol(format!("command 0x{id:02x} too long to encode ({body_len} bytes)")));
        };
        out[start] = 0;
        out[start + 1..start + 5].copy_from_slice(&len.to_be_bytes());
    }
    Ok(())
}

/// Starts a message: a 4-byte length placeholder that [`finish_message`] fills in.
pub fn start_message(out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&[0; 4]);
}

/// Writes the total length into a message begun with [`start_message`].
pub fn finish_message(out: &mut [u8]) -> Result<()> {
    let len = u32::try_from(out.len())
        .map_err(|_| TraciError::protocol(format!("message too long to encode ({} bytes)", out.len())))?;
    if out.len() < 4 {
        return Err(TraciError::protocol("message shorter than its length field"));
    }
    out[..4].copy_from_slice(&len.to_be_bytes());
    Ok(())
}

/// The total length a message header announces; checked against the 4 header bytes and [`MAX_MESSAGE_LEN`].
pub fn message_len(header: [u8; 4]) -> Result<usize> {
    let len = u32::from_be_bytes(header) as usize;
    if len < 4 {
        return Err(TraciError::protocol(format!("message length {len} is shorter than the 4-byte length field")));
    }
    if len > MAX_MESSAGE_LEN {
        return Err(TraciError::protocol(format!("message length {len} exceeds the limit of {MAX_MESSAGE_LEN}")));
    }
    Ok(len)
}

/// A cursor over received bytes. Every read checks the remaining length.
#[derive(Clone, Debug)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// A reader over `buf` (the bytes after a message's length field).
    pub fn new(buf: &'a [u8]) -> Self {
        Reader { buf, pos: 0 }
    }

    /// Bytes read so far.
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Bytes left.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// Whether every byte has been read.
    pub fn is_empty(&self) -> bool {
        self.remaining() == 0
    }

    /// Errors unless every byte has been read.
    pub fn expect_end(&self, what: &str) -> Result<()> {
        if self.is_empty() {
            Ok(())
        } else {
            Err(TraciError::protocol(format!(
                "{} unexpected byte(s) after {what} (at offset {})",
                self.remaining(),
                self.pos
            )))
        }
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.remaining() < n {
            return Err(TraciError::protocol(format!(
                "truncated {what}: needs {n} byte(s) at offset {}, only {} left",
                self.pos,
                self.remaining()
            )));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }

    /// Skips `n` bytes.
    pub fn skip(&mut self, n: usize, what: &str) -> Result<()> {
        self.take(n, what).map(|_| ())
    }

    /// An unsigned byte.
    pub fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.array::<1>(what)?[0])
    }

    /// A signed byte.
    pub fn i8(&mut self, what: &str) -> Result<i8> {
        Ok(i8::from_be_bytes(self.array(what)?))
    }

    /// A big-endian i32.
    pub fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_be_bytes(self.array(what)?))
    }

    /// A big-endian f64.
    pub fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_be_bytes(self.array(what)?))
    }

    /// A non-negative element count that cannot exceed what is left at `min_size` bytes per element.
    fn count(&mut self, min_size: usize, what: &str) -> Result<usize> {
        let n = self.i32(what)?;
        let n = usize::try_from(n).map_err(|_| TraciError::protocol(format!("negative length {n} of {what}")))?;
        if n.saturating_mul(min_size) > self.remaining() {
            return Err(TraciError::protocol(format!(
                "length {n} of {what} exceeds the {} byte(s) left at offset {}",
                self.remaining(),
                self.pos
            )));
        }
        Ok(n)
    }

    /// A string (i32 length, bytes). Invalid UTF-8 is replaced, not rejected.
    pub fn string(&mut self, what: &str) -> Result<String> {
        Ok(String::from_utf8_lossy(self.string_bytes(what)?).into_owned())
    }

    /// A string's bytes (i32 length, bytes), borrowed: for a string that is usually skipped.
    pub fn string_bytes(&mut self, what: &str) -> Result<&'a [u8]> {
        let n = self.count(1, what)?;
        self.take(n, what)
    }

    /// A string list (i32 count, strings).
    pub fn string_list(&mut self, what: &str) -> Result<Vec<String>> {
        let n = self.count(4, what)?;
        let mut list = Vec::with_capacity(n);
        for _ in 0..n {
            list.push(self.string(what)?);
        }
        Ok(list)
    }

    /// A typed value: type id, then the value.
    pub fn value(&mut self, what: &str) -> Result<Value> {
        self.value_at_depth(what, 0)
    }

    /// A value of the given type (the type id already read).
    pub fn untyped_value(&mut self, type_id: u8, what: &str) -> Result<Value> {
        self.untyped_at_depth(type_id, what, 0)
    }

    fn value_at_depth(&mut self, what: &str, depth: usize) -> Result<Value> {
        let type_id = self.u8(what)?;
        self.untyped_at_depth(type_id, what, depth)
    }

    fn untyped_at_depth(&mut self, type_id: u8, what: &str, depth: usize) -> Result<Value> {
        Ok(match type_id {
            types::UBYTE => Value::UByte(self.u8(what)?),
            types::BYTE => Value::Byte(self.i8(what)?),
            types::INTEGER => Value::Int(self.i32(what)?),
            types::DOUBLE => Value::Double(self.f64(what)?),
            types::STRING => Value::String(self.string(what)?),
            types::STRING_LIST => Value::StringList(self.string_list(what)?),
            types::COMPOUND => {
                if depth >= MAX_COMPOUND_DEPTH {
                    return Err(TraciError::protocol(format!(
                        "{what}: compound values nested deeper than {MAX_COMPOUND_DEPTH}"
                    )));
                }
                let n = self.count(2, what)?;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.value_at_depth(what, depth + 1)?);
                }
                Value::Compound(items)
            }
            types::DOUBLE_LIST => {
                let n = self.count(8, what)?;
                let mut list = Vec::with_capacity(n);
                for _ in 0..n {
                    list.push(self.f64(what)?);
                }
                Value::DoubleList(list)
            }
            types::POSITION_2D => Value::Position2D(self.f64(what)?, self.f64(what)?),
            types::POSITION_3D => Value::Position3D(self.f64(what)?, self.f64(what)?, self.f64(what)?),
            types::POSITION_ROADMAP => {
                Value::RoadMapPosition { edge: self.string(what)?, pos: self.f64(what)?, lane: self.u8(what)? }
            }
            types::POLYGON => {
                let mut n = self.u8(what)? as usize;
                if n == 0 {
                    n = self.count(16, what)?;
                } else if n * 16 > self.remaining() {
                    return Err(TraciError::protocol(format!("truncated {what}: polygon of {n} points")));
                }
                let mut points = Vec::with_capacity(n);
                for _ in 0..n {
                    points.push((self.f64(what)?, self.f64(what)?));
                }
                Value::Polygon(points)
            }
            types::COLOR => Value::Color(self.array(what)?),
            other => {
                return Err(TraciError::protocol(format!(
                    "{what}: unknown value type 0x{other:02x} at offset {}",
                    self.pos - 1
                )));
            }
        })
    }

    /// A command header: (id, length of the command's content after the header). The extended form is read
    /// when the first byte is 0.
    pub fn command_header(&mut self, what: &str) -> Result<(u8, usize)> {
        let short = self.u8(what)?;
        let (len, header) = if short == 0 {
            let n = self.i32(what)?;
            (usize::try_from(n).map_err(|_| TraciError::protocol(format!("{what}: negative command length {n}")))?, 6)
        } else {
            (short as usize, 2)
        };
        let id = self.u8(what)?;
        if len < header {
            return Err(TraciError::protocol(format!(
                "{what}: command 0x{id:02x} declares length {len}, less than its {header}-byte header"
            )));
        }
        Ok((id, len - header))
    }

    /// A status response to the command `expected`: Ok(None) for success, Ok(Some((kind, description)))
    /// for a failure; Err when the bytes are not a status for that command.
    pub fn status(&mut self, expected: u8) -> Result<Option<(StatusKind, String)>> {
        // Several statuses per step: neither the label nor an OK status's (empty) text allocates.
        let label = Label::new("status of command", expected);
        let what = label.as_str();
        let (id, _len) = self.command_header(what)?;
        if id != expected {
            return Err(TraciError::protocol(format!(
                "status for command 0x{id:02x} where one for 0x{expected:02x} was expected"
            )));
        }
        let result = self.u8(what)?;
        let description = self.string_bytes(what)?;
        Ok(if result == super::ids::status::OK {
            None
        } else {
            Some((StatusKind::from_byte(result), String::from_utf8_lossy(description).into_owned()))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> Vec<Value> {
        vec![
            Value::UByte(200),
            Value::Byte(-3),
            Value::Int(-123_456),
            Value::Double(13.89),
            Value::String("veh.0".into()),
            Value::String(String::new()),
            Value::StringList(vec!["a".into(), "".into(), "ccc".into()]),
            Value::Compound(vec![Value::Double(1.0), Value::Compound(vec![Value::String("x".into())])]),
            Value::DoubleList(vec![1.5, -2.5]),
            Value::Position2D(1.6, -107.2),
            Value::Position3D(1.0, 2.0, 3.0),
            Value::RoadMapPosition { edge: "S2C".into(), pos: 12.5, lane: 0 },
            Value::Polygon(vec![(0.0, 0.0), (1.0, 2.0)]),
            Value::Polygon((0..300).map(|i| (i as f64, 0.0)).collect()),
            Value::Color([1, 2, 3, 255]),
        ]
    }

    #[test]
    fn values_round_trip() {
        for v in samples() {
            let mut buf = Vec::new();
            v.encode(&mut buf).unwrap();
            let mut r = Reader::new(&buf);
            assert_eq!(r.value("sample").unwrap(), v);
            r.expect_end("sample").unwrap();
        }
    }

    #[test]
    fn every_truncation_is_a_protocol_error() {
        for v in samples() {
            let mut buf = Vec::new();
            v.encode(&mut buf).unwrap();
            for cut in 0..buf.len() {
                match Reader::new(&buf[..cut]).value("sample") {
                    Err(TraciError::Protocol(msg)) => assert!(msg.contains("sample"), "{msg}"),
                    other => panic!("{v:?} cut at {cut}: {other:?}"),
                }
            }
        }
    }

    #[test]
    fn encoding_is_big_endian() {
        let mut buf = Vec::new();
        Value::Int(0x0102_0304).encode(&mut buf).unwrap();
        assert_eq!(buf, [0x09, 1, 2, 3, 4]);
        buf.clear();
        Value::String("ab".into()).encode(&mut buf).unwrap();
        assert_eq!(buf, [0x0C, 0, 0, 0, 2, b'a', b'b']);
        buf.clear();
        Value::Double(1.0).encode(&mut buf).unwrap();
        assert_eq!(buf, [0x0B, 0x3F, 0xF0, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn garbage_lengths_and_types_are_rejected() {
        // Negative string length.
        let err = Reader::new(&[0x0C, 0xFF, 0xFF, 0xFF, 0xFF]).value("name").unwrap_err();
        assert!(matches!(&err, TraciError::Protocol(m) if m.contains("negative length")), "{err}");
        // A string list announcing 2^31-1 elements must not allocate them.
        let err = Reader::new(&[0x0E, 0x7F, 0xFF, 0xFF, 0xFF, 0, 0]).value("ids").unwrap_err();
        assert!(matches!(&err, TraciError::Protocol(m) if m.contains("exceeds")), "{err}");
        // Unknown type id.
        let err = Reader::new(&[0x42, 0]).value("speed").unwrap_err();
        assert!(matches!(&err, TraciError::Protocol(m) if m.contains("unknown value type 0x42")), "{err}");
        // Compounds nested too deep.
        let mut deep = Vec::new();
        for _ in 0..100 {
            deep.extend_from_slice(&[0x0F, 0, 0, 0, 1]);
        }
        deep.extend_from_slice(&[0x07, 1]);
        let err = Reader::new(&deep).value("nested").unwrap_err();
        assert!(matches!(&err, TraciError::Protocol(m) if m.contains("nested deeper")), "{err}");
        // Invalid UTF-8 is replaced.
        let v = Reader::new(&[0x0C, 0, 0, 0, 2, 0xC3, 0x28]).value("s").unwrap();
        assert_eq!(v.as_str().map(|s| s.chars().count()), Some(2));
    }

    #[test]
    fn commands_use_the_short_form_up_to_255_bytes_then_the_extended_form() {
        let mut out = Vec::new();
        put_command(&mut out, 0xc4, |o| {
            o.extend_from_slice(&[7; 253]);
            Ok(())
        })
        .unwrap();
        assert_eq!(out.len(), 255);
        assert_eq!(&out[..2], &[255, 0xc4]);
        let mut r = Reader::new(&out);
        assert_eq!(r.command_header("c").unwrap(), (0xc4, 253));

        let mut out = Vec::new();
        put_command(&mut out, 0xc4, |o| {
            o.extend_from_slice(&[7; 254]);
            Ok(())
        })
        .unwrap();
        assert_eq!(out.len(), 260);
        assert_eq!(&out[..6], &[0, 0, 0, 1, 4, 0xc4]);
        let mut r = Reader::new(&out);
        assert_eq!(r.command_header("c").unwrap(), (0xc4, 254));
        assert_eq!(r.remaining(), 254);

        // A failing body leaves nothing behind.
        let mut out = vec![1, 2, 3];
        assert!(put_command(&mut out, 0x02, |_| Err(TraciError::protocol("no"))).is_err());
        assert_eq!(out, [1, 2, 3]);
    }

    #[test]
    fn command_headers_shorter_than_themselves_are_rejected() {
        for bytes in [&[1u8, 0x02][..], &[0, 0, 0, 0, 5, 0x02], &[0, 0xFF, 0xFF, 0xFF, 0xFF, 0x02], &[0, 0, 0]] {
            assert!(matches!(Reader::new(bytes).command_header("h"), Err(TraciError::Protocol(_))), "{bytes:?}");
        }
    }

    #[test]
    fn status_parsing() {
        let ok = [7, 0x02, 0x00, 0, 0, 0, 0];
        assert_eq!(Reader::new(&ok).status(0x02).unwrap(), None);
        let mut err = vec![0, 0x02, 0xFF];
        put_string(&mut err, "Vehicle 'x' is not known").unwrap();
        err[0] = err.len() as u8;
        let (kind, desc) = Reader::new(&err).status(0x02).unwrap().unwrap();
        assert_eq!(kind, StatusKind::Error);
        assert_eq!(desc, "Vehicle 'x' is not known");
        let ni = [7, 0x02, 0x01, 0, 0, 0, 0];
        assert_eq!(Reader::new(&ni).status(0x02).unwrap().unwrap().0, StatusKind::NotImplemented);
        // Status for the wrong command.
        assert!(matches!(Reader::new(&ok).status(0xc4), Err(TraciError::Protocol(m)) if m.contains("0xc4")));
        // Truncated.
        for cut in 0..ok.len() {
            assert!(matches!(Reader::new(&ok[..cut]).status(0x02), Err(TraciError::Protocol(_))));
        }
    }

    #[test]
    fn labels_name_the_command_without_allocating() {
        assert_eq!(Label::new("status of command", 0xc4).as_str(), "status of command 0xc4");
        assert_eq!(Label::new("", 0x0a).as_str(), " 0x0a");
        // A prefix longer than the buffer is cut at a character boundary, never split.
        let long = "é".repeat(40);
        let label = Label::new(&long, 0xff);
        assert!(label.as_str().ends_with(" 0xff"), "{}", label.as_str());
        assert!(label.as_str().len() <= Label::CAPACITY);
        assert!(label.as_str().starts_with("éé"));
        // Errors still say which command they are about.
        let truncated = [7, 0x02, 0x00, 0, 0, 0];
        assert!(matches!(Reader::new(&truncated).status(0x02), Err(TraciError::Protocol(m)) if m.contains("0x02")));
    }

    #[test]
    fn message_lengths() {
        assert!(message_len([0, 0, 0, 3]).is_err());
        assert_eq!(message_len([0, 0, 0, 4]).unwrap(), 4);
        assert!(message_len([0xFF, 0xFF, 0xFF, 0xFF]).is_err());
        let mut m = Vec::new();
        start_message(&mut m);
        put_command(&mut m, 0x7F, |_| Ok(())).unwrap();
        finish_message(&mut m).unwrap();
        assert_eq!(m, [0, 0, 0, 6, 2, 0x7F]);
    }

    mod properties {
        use super::super::*;
        use proptest::prelude::*;

        fn value() -> impl Strategy<Value = super::super::Value> {
            let leaf = prop_oneof![
                any::<u8>().prop_map(Value::UByte),
                any::<i8>().prop_map(Value::Byte),
                any::<i32>().prop_map(Value::Int),
                (-1e9f64..1e9).prop_map(Value::Double),
                "[a-zA-Z0-9_:.#-]{0,12}".prop_map(Value::String),
                prop::collection::vec("[a-z0-9]{0,6}", 0..5).prop_map(Value::StringList),
                prop::collection::vec(-1e6f64..1e6, 0..5).prop_map(Value::DoubleList),
                (-1e4f64..1e4, -1e4f64..1e4).prop_map(|(x, y)| Value::Position2D(x, y)),
                ("[a-z]{0,5}", 0f64..500.0, any::<u8>()).prop_map(|(edge, pos, lane)| Value::RoadMapPosition {
                    edge,
                    pos,
                    lane
                }),
                any::<[u8; 4]>().prop_map(Value::Color),
            ];
            leaf.prop_recursive(3, 16, 4, |inner| prop::collection::vec(inner, 0..4).prop_map(Value::Compound))
        }

        proptest! {
            #[test]
            fn random_values_round_trip(v in value()) {
                let mut buf = Vec::new();
                v.encode(&mut buf).unwrap();
                let mut r = Reader::new(&buf);
                prop_assert_eq!(r.value("v").unwrap(), v);
                prop_assert!(r.is_empty());
            }

            #[test]
            fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..64)) {
                let mut r = Reader::new(&bytes);
                while !r.is_empty() {
                    if r.value("v").is_err() {
                        break;
                    }
                }
                let _ = Reader::new(&bytes).status(0x02);
                let _ = Reader::new(&bytes).command_header("h");
            }
        }
    }
}
