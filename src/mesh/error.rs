//! What can be wrong with a mesh file and the files it names, each error with the file, the
//! part of it (buffer, accessor, node, texture) and the rule it breaks; causes kept as sources.

use std::path::PathBuf;

use gltf::accessor::Dimensions;

use super::MAX_TRIANGLES;
use crate::fsio::{human_bytes, ReferenceError};

/// What went wrong while reading or checking a mesh; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error("{path}: cannot read")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a valid {format} file: {message}")]
    Parse {
        path: PathBuf,
        format: &'static str,
        message: String,
    },
    #[error("{path}: not a valid OBJ file{what}")]
    Obj {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: tobj::LoadError,
    },
    #[error("{path}: not a valid OBJ file: its material library {mtl} cannot be loaded")]
    Mtl {
        path: PathBuf,
        mtl: PathBuf,
        #[source]
        source: MtlError,
    },
    #[error("{path}: not a valid glTF file")]
    Gltf {
        path: PathBuf,
        #[source]
        source: GltfError,
    },
    #[error("{path}: texture {texture}")]
    Texture {
        path: PathBuf,
        texture: String,
        #[source]
        source: TextureError,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: unsupported mesh format (expected .obj, .gltf or .glb)")]
    UnknownFormat { path: PathBuf },
}

/// Why an OBJ's material library could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum MtlError {
    #[error(transparent)]
    Reference(#[from] ReferenceError),
    #[error(transparent)]
    Read(#[from] std::io::Error),
    #[error(transparent)]
    Parse(#[from] tobj::LoadError),
    #[error("line {line}: {key} has {values} of its three numbers")]
    ShortColour { line: usize, key: String, values: usize },
}

/// A glTF document that breaks a rule of the format, or a file it names that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum GltfError {
    #[error(transparent)]
    Parse(#[from] gltf::Error),
    #[error("its GLB header gives a length of {length} bytes, shorter than the 12-byte header")]
    GlbLength { length: u32 },
    #[error("image {image} {problem}")]
    Image { image: usize, problem: &'static str },
    #[error("buffer {buffer} refers to the GLB binary chunk, which is missing")]
    BinMissing { buffer: usize },
    #[error("buffer {buffer}")]
    Buffer {
        buffer: usize,
        #[source]
        source: UriError,
    },
    #[error("buffer {buffer} is truncated: {len} bytes, but the file declares {declared}")]
    Truncated { buffer: usize, len: usize, declared: usize },
    #[error("node {node} is a child of nodes {first} and {second}; a glTF node has at most one parent")]
    TwoParents { node: usize, first: usize, second: usize },
    #[error("node {node} is a root of the scene and a child of node {parent}; scene roots have no parent")]
    RootIsChild { node: usize, parent: usize },
    #[error("node {node} is reached twice (a cycle, or a root listed twice)")]
    ReachedTwice { node: usize },
    #[error("its node instances add up to {triangles} triangles, more than the {MAX_TRIANGLES} a mesh may have")]
    TooManyTriangles { triangles: u64 },
    #[error("mesh {mesh} primitive {primitive}")]
    Primitive {
        mesh: usize,
        primitive: usize,
        #[source]
        source: PrimitiveError,
    },
}

/// A primitive whose attributes or indices cannot make triangles.
#[derive(Debug, thiserror::Error)]
pub enum PrimitiveError {
    #[error(transparent)]
    Accessor(#[from] AccessorError),
    #[error("has no POSITION attribute")]
    NoPosition,
    #[error("its {attribute} attribute names accessor {index}, but the file has {accessors} accessors")]
    MissingAccessor {
        attribute: &'static str,
        index: usize,
        accessors: usize,
    },
    #[error("{0} vertices are too many")]
    TooManyVertices(usize),
    #[error("index {index} is out of range for {n} vertices")]
    IndexRange { index: u32, n: u32 },
    #[error("attribute counts differ from the POSITION count")]
    Counts,
}

/// An accessor that breaks the specification's rules for its semantic (glTF 2.0 §3.6.2).
#[derive(Debug, thiserror::Error)]
#[error("accessor {accessor} ({semantic})")]
pub struct AccessorError {
    pub accessor: usize,
    pub semantic: String,
    #[source]
    pub problem: AccessorProblem,
}

#[derive(Debug, thiserror::Error)]
pub enum AccessorProblem {
    #[error("has type {found:?}; it must be {expected:?}")]
    Type { found: Dimensions, expected: Dimensions },
    #[error("has componentType {found}{}; it must be {rule}", if *.normalized { ", normalized" } else { "" })]
    ComponentType {
        found: &'static str,
        normalized: bool,
        rule: &'static str,
    },
    #[error(
        "has no bufferView and {count} elements: {} of zeros that nothing in the file backs (at most {} here); refusing it",
        human_bytes(*.bytes),
        human_bytes(*.budget)
    )]
    ZeroFill { count: usize, bytes: u64, budget: u64 },
    #[error(transparent)]
    View(#[from] ViewError),
    #[error("buffer view {view} has a byteStride, which index views may not have")]
    IndexStride { view: usize },
    #[error("buffer view {view} has byteStride {stride}, less than the {elem}-byte element")]
    Stride { view: usize, stride: usize, elem: usize },
    #[error("byteOffset {offset} is not a multiple of its component size {size}")]
    Offset { offset: usize, size: usize },
    #[error(
        "{count} elements of {elem} bytes from byteOffset {offset} with stride {stride} run past the end of \
         buffer view {view} ({len} bytes)"
    )]
    PastView {
        count: usize,
        elem: usize,
        offset: usize,
        stride: usize,
        view: usize,
        len: usize,
    },
    #[error("sparse: {n} substitutions for {count} elements")]
    SparseCount { n: usize, count: usize },
    #[error("sparse: its {what} run past their buffer view")]
    SparsePast { what: &'static str },
    #[error("sparse: index {index} (entry {entry}) is out of range or not increasing")]
    SparseIndex { index: u32, entry: usize },
    #[error("cannot allocate {0} elements")]
    Alloc(usize),
}

/// A buffer view outside the buffers.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("buffer view {view} names a missing buffer")]
    MissingBuffer { view: usize },
    #[error("buffer view {view} (bytes {offset} + {length}) lies outside buffer {buffer} ({len} bytes)")]
    Outside {
        view: usize,
        offset: usize,
        length: usize,
        buffer: usize,
        len: usize,
    },
}

/// A buffer or image URI that is not read.
#[derive(Debug, thiserror::Error)]
pub enum UriError {
    #[error("malformed data URI (no comma)")]
    Malformed,
    #[error("data URI is not base64-encoded")]
    NotBase64,
    #[error("data URI holds invalid base64")]
    BadBase64,
    #[error("URI {uri} is not a relative file path (remote files are not fetched)")]
    Remote { uri: String },
    #[error("URI {uri} escapes the folder of {model}; refusing to read it")]
    Escapes { uri: String, model: PathBuf },
    #[error("URI {uri}")]
    Reference {
        uri: String,
        #[source]
        source: ReferenceError,
    },
    #[error("cannot read {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A texture that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TextureError {
    #[error("cannot decode image")]
    Decode(#[source] image::ImageError),
    /// libjpeg's own message (it reports errors as text).
    #[error("cannot decode JPEG: {0}")]
    Jpeg(String),
    #[error("cannot decode JPEG")]
    JpegIo(#[source] std::io::Error),
    #[error("cannot decode JPEG: {got} pixels for {width}x{height}")]
    JpegPixels { got: usize, width: usize, height: usize },
    #[error(
        "cannot decode image: {width}x{height} would take {} decoded, more than the {} limit",
        human_bytes(*.bytes),
        human_bytes(crate::fsio::MAX_TEXTURE_BYTES)
    )]
    TooLarge { width: usize, height: usize, bytes: u64 },
    #[error("image is empty")]
    Empty,
    #[error("cannot decode PNG: its palette (PLTE) has {len} bytes, not a whole number of RGB entries")]
    Palette { len: u32 },
    #[error("its buffer view lies outside the buffer")]
    ViewOutside,
    #[error(transparent)]
    Uri(#[from] UriError),
    #[error(transparent)]
    Reference(#[from] ReferenceError),
    #[error("cannot read it (named by material {material})")]
    Read {
        material: String,
        #[source]
        source: std::io::Error,
    },
    #[error("in material {material}")]
    Options {
        material: String,
        #[source]
        source: MapKdError,
    },
}

/// A `map_Kd` line the MTL format does not define.
#[derive(Debug, thiserror::Error)]
pub enum MapKdError {
    #[error("map_Kd option {0} is not one the MTL format defines")]
    Unknown(String),
    #[error("map_Kd option {0} is missing its argument")]
    MissingArgument(String),
    #[error("map_Kd names no file after its options")]
    NoFile,
}
