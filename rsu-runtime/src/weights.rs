//! The actor's parameters as a compact postcard blob, and their layout.
//!
//! The ONNX file is the single source of truth; the host tool (`sim-harness weights`, using
//! `crate::onnx`, feature `tract`) copies its initializers into a [`WeightBlob`], transposing every matrix into
//! nalgebra's column-major order so the native kernels read them without copies. The blob is the postcard
//! encoding of [`WeightBlob`]; [`ActorWeights::from_blob`] is a `const fn` that reads exactly that
//! encoding, so firmware bakes the weights into flash at compile time (`include_bytes!`) with no decoder at
//! run time and no RAM copy. A host test checks the const reader against postcard itself.

use serde::{Deserialize, Serialize};

/// First bytes of every blob.
pub const MAGIC: [u8; 4] = *b"RSUW";
/// Blob layout version.
pub const BLOB_FORMAT_VERSION: u8 = 1;

/// Node feature width.
pub const NODE_IN: usize = 4;
/// Hidden width.
pub const HIDDEN: usize = 64;
/// Edge embedding width.
pub const EDGE_HIDDEN: usize = 32;
/// Relations.
pub const RELATIONS: usize = 8;
/// Input width of an RGCN⁺ relation weight: `[mean n ‖ mean ẽ]`.
pub const CONV1_IN: usize = HIDDEN + EDGE_HIDDEN;

/// One parameter tensor: its ONNX initializer name, its torch shape and its offset in the flat array.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tensor {
    /// Initializer name in the ONNX file.
    pub name: &'static str,
    /// `[out, in]` for matrices, `[relations, out, in]` for relation stacks, `[n]` for biases.
    pub shape: &'static [usize],
    /// Offset of the first element in the flat parameter array.
    pub offset: usize,
}

impl Tensor {
    /// Number of elements.
    pub const fn len(&self) -> usize {
        let mut n = 1;
        let mut i = 0;
        while i < self.shape.len() {
            n *= self.shape[i];
            i += 1;
        }
        n
    }

    /// True for a tensor without elements (never, for the actor).
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

macro_rules! layout {
    ($($id:ident = $name:literal $shape:expr;)*) => {
        /// Offsets of every parameter in the flat array.
        #[allow(missing_docs)]
        pub mod offset {
            use super::*;
            layout!(@offsets 0usize; $($id $shape;)*);
        }
        /// Every parameter, in blob order (the order of the contract's table in `onnx/README.md`).
        pub const TENSORS: &[Tensor] = &[$(Tensor { name: $name, shape: &$shape, offset: offset::$id }),*];
    };
    (@offsets $at:expr; $id:ident $shape:expr; $($rest:tt)*) => {
        pub const $id: usize = $at;
        layout!(@offsets $at + product(&$shape); $($rest)*);
    };
    (@offsets $at:expr;) => {
        /// Total parameter count.
        pub const END: usize = $at;
    };
}

const fn product(shape: &[usize]) -> usize {
    let mut n = 1;
    let mut i = 0;
    while i < shape.len() {
        n *= shape[i];
        i += 1;
    }
    n
}

layout! {
    NODE_W = "node_encoder.weight" [HIDDEN, NODE_IN];
    NODE_B = "node_encoder.bias" [HIDDEN];
    EDGE_W = "edge_encoder.weight" [EDGE_HIDDEN, 2];
    EDGE_B = "edge_encoder.bias" [EDGE_HIDDEN];
    OMEGA_W = "omega_encoder.weight" [HIDDEN, 2];
    OMEGA_B = "omega_encoder.bias" [HIDDEN];
    CONV1_SELF = "conv1.self_weight" [HIDDEN, HIDDEN];
    CONV1_REL = "conv1.relation_weight" [RELATIONS, HIDDEN, CONV1_IN];
    CONV1_B = "conv1.bias" [HIDDEN];
    CONV2_ROOT = "conv2.root_weight" [HIDDEN, HIDDEN];
    CONV2_REL = "conv2.relation_weight" [RELATIONS, HIDDEN, HIDDEN];
    CONV2_B = "conv2.bias" [HIDDEN];
    HEAD_W = "head.weight" [HIDDEN, 2 * HIDDEN];
    HEAD_B = "head.bias" [HIDDEN];
    DEC_W = "decoder.weight" [1, HIDDEN];
    DEC_B = "decoder.bias" [1];
}

/// Number of actor parameters (99 169).
pub const PARAM_COUNT: usize = offset::END;

/// The blob's serde form (postcard). `P` is the parameter storage: `Vec<f32>` on the host.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct WeightBlob<P> {
    /// [`MAGIC`].
    pub magic: [u8; 4],
    /// [`BLOB_FORMAT_VERSION`].
    pub format_version: u8,
    /// Tensor contract version of the ONNX file the weights came from.
    pub contract_version: u8,
    /// [`NODE_IN`].
    pub node_features: u8,
    /// [`HIDDEN`].
    pub hidden: u8,
    /// [`EDGE_HIDDEN`].
    pub edge_hidden: u8,
    /// [`RELATIONS`].
    pub relations: u8,
    /// Lower action bound, m/s².
    pub a_min: f32,
    /// Upper action bound, m/s².
    pub a_max: f32,
    /// All parameters in [`TENSORS`] order, each matrix column-major (torch's `[out, in]` transposed).
    pub params: P,
    /// FNV-1a (32 bit) of the parameters' little-endian bytes.
    pub checksum: u32,
}

/// Why a blob was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlobError {
    /// Ends early.
    Truncated,
    /// Does not start with [`MAGIC`].
    Magic,
    /// Unsupported [`BLOB_FORMAT_VERSION`].
    Version(u8),
    /// Layer sizes differ from this runtime's.
    Dimensions,
    /// Parameter count differs from [`PARAM_COUNT`].
    ParamCount,
    /// Action bounds not finite or not `a_min < a_max`.
    Bounds,
    /// A parameter is NaN or infinite.
    NonFinite,
    /// Checksum mismatch (corrupted blob).
    Checksum,
    /// Bytes after the blob.
    TrailingBytes,
}

impl core::fmt::Display for BlobError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let what = match self {
            BlobError::Truncated => "weight blob ends early",
            BlobError::Magic => "not a weight blob (bad magic)",
            BlobError::Version(_) => "unsupported weight blob version",
            BlobError::Dimensions => "weight blob layer sizes differ from this runtime's",
            BlobError::ParamCount => "weight blob parameter count differs from this runtime's",
            BlobError::Bounds => "weight blob action bounds invalid",
            BlobError::NonFinite => "weight blob holds NaN or infinite parameters",
            BlobError::Checksum => "weight blob checksum mismatch (corrupted)",
            BlobError::TrailingBytes => "bytes after the weight blob",
        };
        f.write_str(what)
    }
}

impl core::error::Error for BlobError {}

/// FNV-1a over the little-endian bytes of `params`.
pub const fn checksum(params: &[f32]) -> u32 {
    let mut hash: u32 = 0x811c_9dc5;
    let mut i = 0;
    while i < params.len() {
        let bytes = params[i].to_bits().to_le_bytes();
        let mut k = 0;
        while k < 4 {
            hash ^= bytes[k] as u32;
            hash = hash.wrapping_mul(0x0100_0193);
            k += 1;
        }
        i += 1;
    }
    hash
}

/// Actor parameters with their action bounds. `S` holds the flat array: `[f32; PARAM_COUNT]` in a static,
/// `Vec<f32>` on hosts.
#[derive(Clone, Debug, PartialEq)]
pub struct ActorWeights<S> {
    /// Lower action bound, m/s².
    pub a_min: f32,
    /// Upper action bound, m/s².
    pub a_max: f32,
    params: S,
}

/// A borrowed view of actor parameters; what the native model runs on.
#[derive(Clone, Copy, Debug)]
pub struct WeightsView<'a> {
    /// Lower action bound, m/s².
    pub a_min: f32,
    /// Upper action bound, m/s².
    pub a_max: f32,
    params: &'a [f32; PARAM_COUNT],
}

impl<'a> WeightsView<'a> {
    /// The flat parameters.
    pub fn params(&self) -> &'a [f32; PARAM_COUNT] {
        self.params
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

// `?` is not available in const fn.
macro_rules! tri {
    ($e:expr) => {
        match $e {
            Ok(v) => v,
            Err(e) => return Err(e),
        }
    };
}

impl<'a> Reader<'a> {
    const fn byte(&mut self) -> Result<u8, BlobError> {
        if self.at >= self.bytes.len() {
            return Err(BlobError::Truncated);
        }
        self.at += 1;
        Ok(self.bytes[self.at - 1])
    }

    const fn f32(&mut self) -> Result<f32, BlobError> {
        if self.at + 4 > self.bytes.len() {
            return Err(BlobError::Truncated);
        }
        let b = [self.bytes[self.at], self.bytes[self.at + 1], self.bytes[self.at + 2], self.bytes[self.at + 3]];
        self.at += 4;
        Ok(f32::from_le_bytes(b))
    }

    /// postcard's unsigned varint (LEB128), at most 32 bits here.
    const fn varint(&mut self) -> Result<u32, BlobError> {
        let mut value: u32 = 0;
        let mut shift = 0;
        loop {
            let b = tri!(self.byte());
            if shift == 28 && b > 0x0f {
                return Err(BlobError::ParamCount);
            }
            value |= ((b & 0x7f) as u32) << shift;
            if b & 0x80 == 0 {
                return Ok(value);
            }
            shift += 7;
        }
    }
}

/// The header fields before the parameters; also used to size host-side storage.
const fn read_header(r: &mut Reader<'_>) -> Result<(f32, f32), BlobError> {
    let mut i = 0;
    while i < 4 {
        if tri!(r.byte()) != MAGIC[i] {
            return Err(BlobError::Magic);
        }
        i += 1;
    }
    let version = tri!(r.byte());
    if version != BLOB_FORMAT_VERSION {
        return Err(BlobError::Version(version));
    }
    let _contract = tri!(r.byte());
    let dims = [tri!(r.byte()), tri!(r.byte()), tri!(r.byte()), tri!(r.byte())];
    if dims[0] as usize != NODE_IN
        || dims[1] as usize != HIDDEN
        || dims[2] as usize != EDGE_HIDDEN
        || dims[3] as usize != RELATIONS
    {
        return Err(BlobError::Dimensions);
    }
    let a_min = tri!(r.f32());
    let a_max = tri!(r.f32());
    // Written so that NaN fails too.
    if !(a_min.is_finite() && a_max.is_finite() && a_min < a_max) {
        return Err(BlobError::Bounds);
    }
    if tri!(r.varint()) as usize != PARAM_COUNT {
        return Err(BlobError::ParamCount);
    }
    Ok((a_min, a_max))
}

const fn read_params(r: &mut Reader<'_>, out: &mut [f32; PARAM_COUNT]) -> Result<(), BlobError> {
    let mut i = 0;
    while i < PARAM_COUNT {
        let v = tri!(r.f32());
        if !v.is_finite() {
            return Err(BlobError::NonFinite);
        }
        out[i] = v;
        i += 1;
    }
    if tri!(r.varint()) != checksum(out) {
        return Err(BlobError::Checksum);
    }
    if r.at != r.bytes.len() {
        return Err(BlobError::TrailingBytes);
    }
    Ok(())
}

impl ActorWeights<[f32; PARAM_COUNT]> {
    /// Decodes a blob; `const`, so a `static` built from `include_bytes!` is checked at compile time.
    pub const fn from_blob(bytes: &[u8]) -> Result<Self, BlobError> {
        let mut r = Reader { bytes, at: 0 };
        let (a_min, a_max) = tri!(read_header(&mut r));
        let mut params = [0.0f32; PARAM_COUNT];
        tri!(read_params(&mut r, &mut params));
        Ok(Self { a_min, a_max, params })
    }
}

/// Storage of the flat parameter array.
pub trait ParamStorage {
    /// The parameters.
    fn params(&self) -> &[f32; PARAM_COUNT];
}

impl ParamStorage for [f32; PARAM_COUNT] {
    fn params(&self) -> &[f32; PARAM_COUNT] {
        self
    }
}

#[cfg(feature = "std")]
impl ParamStorage for std::boxed::Box<[f32; PARAM_COUNT]> {
    fn params(&self) -> &[f32; PARAM_COUNT] {
        self
    }
}

impl<S: ParamStorage> ActorWeights<S> {
    /// A borrowed view for the native model.
    pub fn view(&self) -> WeightsView<'_> {
        WeightsView { a_min: self.a_min, a_max: self.a_max, params: self.params.params() }
    }
}

#[cfg(feature = "std")]
impl ActorWeights<std::boxed::Box<[f32; PARAM_COUNT]>> {
    /// Decodes a blob into heap storage (hosts; a 388 KiB array is too big for a thread's stack).
    pub fn from_blob_boxed(bytes: &[u8]) -> Result<Self, BlobError> {
        let mut r = Reader { bytes, at: 0 };
        let (a_min, a_max) = read_header(&mut r)?;
        let mut params: std::boxed::Box<[f32; PARAM_COUNT]> =
            std::vec![0.0f32; PARAM_COUNT].into_boxed_slice().try_into().map_err(|_| BlobError::ParamCount)?;
        read_params(&mut r, &mut params)?;
        Ok(Self { a_min, a_max, params })
    }

    /// Builds weights from parameters already in blob order (used by the ONNX importer).
    pub fn from_params(a_min: f32, a_max: f32, params: std::vec::Vec<f32>) -> Result<Self, BlobError> {
        if !(a_min.is_finite() && a_max.is_finite() && a_min < a_max) {
            return Err(BlobError::Bounds);
        }
        if params.iter().any(|p| !p.is_finite()) {
            return Err(BlobError::NonFinite);
        }
        let params = params.into_boxed_slice().try_into().map_err(|_| BlobError::ParamCount)?;
        Ok(Self { a_min, a_max, params })
    }

    /// Encodes as a postcard blob.
    pub fn to_blob(&self, contract_version: u8) -> std::vec::Vec<u8> {
        let blob = WeightBlob {
            magic: MAGIC,
            format_version: BLOB_FORMAT_VERSION,
            contract_version,
            node_features: NODE_IN as u8,
            hidden: HIDDEN as u8,
            edge_hidden: EDGE_HIDDEN as u8,
            relations: RELATIONS as u8,
            a_min: self.a_min,
            a_max: self.a_max,
            params: &self.params[..],
            checksum: checksum(&self.params[..]),
        };
        // Serialising plain numbers into a Vec cannot fail.
        postcard::to_stdvec(&blob).unwrap_or_default()
    }
}

#[cfg(all(test, feature = "std"))]
mod tests {
    extern crate std;
    use super::*;
    use std::vec::Vec;

    fn sample() -> ActorWeights<std::boxed::Box<[f32; PARAM_COUNT]>> {
        let params: Vec<f32> = (0..PARAM_COUNT).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
        ActorWeights::from_params(-5.0, 3.0, params).unwrap()
    }

    #[test]
    fn layout_matches_the_contract() {
        assert_eq!(PARAM_COUNT, 99_169);
        let mut at = 0;
        for t in TENSORS {
            assert_eq!(t.offset, at, "{}", t.name);
            at += t.len();
        }
        assert_eq!(at, PARAM_COUNT);
    }

    #[test]
    fn const_reader_agrees_with_postcard() {
        let w = sample();
        let blob = w.to_blob(1);
        let decoded: WeightBlob<Vec<f32>> = postcard::from_bytes(&blob).unwrap();
        assert_eq!(&decoded.params[..], &w.params[..]);
        assert_eq!(decoded.checksum, checksum(&w.params[..]));
        let back = ActorWeights::from_blob_boxed(&blob).unwrap();
        assert_eq!(back, w);
        let back_const = ActorWeights::from_blob(&blob).unwrap();
        assert_eq!(&back_const.params[..], &w.params[..]);
    }

    #[test]
    fn damaged_blobs_are_rejected() {
        let blob = sample().to_blob(1);
        assert_eq!(ActorWeights::from_blob_boxed(&blob[..3]).err(), Some(BlobError::Truncated));
        assert_eq!(ActorWeights::from_blob_boxed(&blob[..blob.len() - 1]).err(), Some(BlobError::Truncated));
        let mut bad = blob.clone();
        bad[0] = b'X';
        assert_eq!(ActorWeights::from_blob_boxed(&bad).err(), Some(BlobError::Magic));
        let mut bad = blob.clone();
        bad[4] = 9;
        assert_eq!(ActorWeights::from_blob_boxed(&bad).err(), Some(BlobError::Version(9)));
        let mut bad = blob.clone();
        bad[7] = 65;
        assert_eq!(ActorWeights::from_blob_boxed(&bad).err(), Some(BlobError::Dimensions));
        let mut bad = blob.clone();
        bad[1000] ^= 0x01;
        assert_eq!(ActorWeights::from_blob_boxed(&bad).err(), Some(BlobError::Checksum));
        let mut longer = blob.clone();
        longer.push(0);
        assert_eq!(ActorWeights::from_blob_boxed(&longer).err(), Some(BlobError::TrailingBytes));
        let mut nan = blob;
        let header = 4 + 6 + 8 + 3; // magic, six u8, two f32, three-byte varint of 99 169
        nan[header..header + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(ActorWeights::from_blob_boxed(&nan).err(), Some(BlobError::NonFinite));
    }
}
