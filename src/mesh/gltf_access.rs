//! glTF accessors read with every rule of the specification checked first (glTF 2.0 §3.6.2,
//! "Accessors", and §3.7.2.1, the attribute table): the component type, type and normalisation
//! each semantic allows, byte strides, that every element lies inside its buffer view and every
//! view inside its buffer, and sparse substitutions. A file that breaks one gets an error naming
//! the accessor; nothing is read past what backs it, so a tiny file cannot ask for gigabytes.

use gltf::accessor::{DataType, Dimensions};

use super::{AccessorError, AccessorProblem, ViewError};

/// What a semantic may hold, from the specification's attribute table.
#[derive(Clone, Copy, Debug)]
pub(super) enum Semantic {
    /// POSITION and NORMAL: VEC3 of FLOAT.
    Vec3Float(&'static str),
    /// TEXCOORD_n: VEC2 of FLOAT, or of normalised UNSIGNED_BYTE or UNSIGNED_SHORT.
    TexCoord(u32),
    /// Primitive indices: SCALAR of UNSIGNED_BYTE, UNSIGNED_SHORT or UNSIGNED_INT, no stride.
    Indices,
}

impl Semantic {
    fn name(self) -> String {
        match self {
            Semantic::Vec3Float(n) => n.to_string(),
            Semantic::TexCoord(set) => format!("TEXCOORD_{set}"),
            Semantic::Indices => "indices".into(),
        }
    }

    fn dimensions(self) -> Dimensions {
        match self {
            Semantic::Vec3Float(_) => Dimensions::Vec3,
            Semantic::TexCoord(_) => Dimensions::Vec2,
            Semantic::Indices => Dimensions::Scalar,
        }
    }

    /// Whether (component type, normalised) is allowed, and the rule to quote when it is not.
    fn allows(self, t: DataType, normalized: bool) -> Result<(), &'static str> {
        let ok = match self {
            Semantic::Vec3Float(_) => t == DataType::F32 && !normalized,
            Semantic::TexCoord(_) => match t {
                DataType::F32 => !normalized,
                DataType::U8 | DataType::U16 => normalized,
                _ => false,
            },
            Semantic::Indices => matches!(t, DataType::U8 | DataType::U16 | DataType::U32) && !normalized,
        };
        if ok {
            return Ok(());
        }
        Err(match self {
            Semantic::Vec3Float(_) => "FLOAT (5126), not normalized",
            Semantic::TexCoord(_) => "FLOAT (5126), or normalized UNSIGNED_BYTE (5121) or UNSIGNED_SHORT (5123)",
            Semantic::Indices => "UNSIGNED_BYTE (5121), UNSIGNED_SHORT (5123) or UNSIGNED_INT (5125), not normalized",
        })
    }
}

fn type_name(t: DataType) -> &'static str {
    match t {
        DataType::I8 => "BYTE (5120)",
        DataType::U8 => "UNSIGNED_BYTE (5121)",
        DataType::I16 => "SHORT (5122)",
        DataType::U16 => "UNSIGNED_SHORT (5123)",
        DataType::U32 => "UNSIGNED_INT (5125)",
        DataType::F32 => "FLOAT (5126)",
    }
}

/// The bytes of a buffer view, checked to lie inside its buffer.
fn view_bytes<'b>(view: &gltf::buffer::View, buffers: &'b [Vec<u8>]) -> Result<&'b [u8], ViewError> {
    let buffer = buffers
        .get(view.buffer().index())
        .ok_or(ViewError::MissingBuffer { view: view.index() })?;
    let end = view.offset().checked_add(view.length());
    end.and_then(|end| buffer.get(view.offset()..end))
        .ok_or(ViewError::Outside {
            view: view.index(),
            offset: view.offset(),
            length: view.length(),
            buffer: view.buffer().index(),
            len: buffer.len(),
        })
}

/// The bytes `count` elements of `elem` bytes at `offset` with `stride` span, checked against a
/// view of `available` bytes.
fn span(count: usize, elem: usize, stride: usize, offset: usize, available: usize) -> Option<usize> {
    if count == 0 {
        return (offset <= available).then_some(offset);
    }
    let last = (count - 1).checked_mul(stride)?.checked_add(elem)?;
    let end = offset.checked_add(last)?;
    (end <= available).then_some(end)
}

/// Component `c` of element bytes `b` as f32 (normalised integers scaled to [0, 1]).
fn component(b: &[u8], t: DataType, normalized: bool, c: usize) -> f32 {
    match t {
        DataType::F32 => f32::from_le_bytes(b[4 * c..4 * c + 4].try_into().expect("4 bytes")),
        DataType::U8 if normalized => b[c] as f32 / 255.0,
        DataType::U16 if normalized => u16::from_le_bytes([b[2 * c], b[2 * c + 1]]) as f32 / 65535.0,
        DataType::U8 => b[c] as f32,
        DataType::U16 => u16::from_le_bytes([b[2 * c], b[2 * c + 1]]) as f32,
        DataType::U32 => u32::from_le_bytes(b[4 * c..4 * c + 4].try_into().expect("4 bytes")) as f32,
        DataType::I8 | DataType::I16 => unreachable!("no semantic read here allows signed integers"),
    }
}

fn index_value(b: &[u8], t: DataType) -> u32 {
    match t {
        DataType::U8 => b[0] as u32,
        DataType::U16 => u16::from_le_bytes([b[0], b[1]]) as u32,
        DataType::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        _ => unreachable!("index types are checked first"),
    }
}

/// The elements of `accessor`, read as `semantic` allows: `N` components each as f32 for
/// attributes, or one u32 for indices (in component 0, exactly). `zero_budget` bounds the bytes
/// an accessor without a buffer view may fill with zeros (nothing backs them in the file).
pub(super) fn read<const N: usize>(
    accessor: &gltf::Accessor,
    semantic: Semantic,
    buffers: &[Vec<u8>],
    zero_budget: u64,
) -> Result<Vec<[f32; N]>, AccessorError> {
    Ok(read_raw(accessor, semantic, buffers, zero_budget, N)?
        .chunks_exact(N)
        .map(|c| c.try_into().expect("N components"))
        .collect())
}

/// An accessor's error, named.
fn error(accessor: &gltf::Accessor, semantic: Semantic, problem: AccessorProblem) -> AccessorError {
    AccessorError {
        accessor: accessor.index(),
        semantic: semantic.name(),
        problem,
    }
}

fn header(accessor: &gltf::Accessor, semantic: Semantic) -> Result<(DataType, usize), AccessorError> {
    let t = accessor.data_type();
    let n = accessor.dimensions().multiplicity();
    if accessor.dimensions() != semantic.dimensions() {
        return Err(error(
            accessor,
            semantic,
            AccessorProblem::Type {
                found: accessor.dimensions(),
                expected: semantic.dimensions(),
            },
        ));
    }
    semantic.allows(t, accessor.normalized()).map_err(|rule| {
        error(
            accessor,
            semantic,
            AccessorProblem::ComponentType {
                found: type_name(t),
                normalized: accessor.normalized(),
                rule,
            },
        )
    })?;
    Ok((t, n))
}

/// The element bytes of the accessor's own view (dense part), each `elem` bytes long, or `None`
/// for an accessor without a view (zeros).
fn dense<'b>(
    accessor: &gltf::Accessor,
    semantic: Semantic,
    buffers: &'b [Vec<u8>],
    zero_budget: u64,
) -> Result<Option<(&'b [u8], usize)>, AccessorError> {
    let err = |problem| error(accessor, semantic, problem);
    let elem = accessor.size();
    let count = accessor.count();
    let Some(view) = accessor.view() else {
        let bytes = (count as u64).saturating_mul(elem as u64);
        if bytes > zero_budget {
            return Err(err(AccessorProblem::ZeroFill {
                count,
                bytes,
                budget: zero_budget,
            }));
        }
        return Ok(None);
    };
    let bytes = view_bytes(&view, buffers).map_err(|e| err(e.into()))?;
    let stride = view.stride().unwrap_or(elem);
    if matches!(semantic, Semantic::Indices) && view.stride().is_some() {
        return Err(err(AccessorProblem::IndexStride { view: view.index() }));
    }
    if stride < elem {
        return Err(err(AccessorProblem::Stride {
            view: view.index(),
            stride,
            elem,
        }));
    }
    if accessor.offset() % accessor.data_type().size() != 0 {
        return Err(err(AccessorProblem::Offset {
            offset: accessor.offset(),
            size: accessor.data_type().size(),
        }));
    }
    if span(count, elem, stride, accessor.offset(), bytes.len()).is_none() {
        return Err(err(AccessorProblem::PastView {
            count,
            elem,
            offset: accessor.offset(),
            stride,
            view: view.index(),
            len: bytes.len(),
        }));
    }
    Ok(Some((&bytes[accessor.offset()..], stride)))
}

/// Sparse substitutions: (element index, element bytes) pairs, checked.
fn sparse<'b>(
    accessor: &gltf::Accessor,
    semantic: Semantic,
    buffers: &'b [Vec<u8>],
) -> Result<Vec<(usize, &'b [u8])>, AccessorError> {
    let Some(sparse) = accessor.sparse() else {
        return Ok(Vec::new());
    };
    let err = |problem| error(accessor, semantic, problem);
    let n = sparse.count();
    if n > accessor.count() {
        return Err(err(AccessorProblem::SparseCount {
            n,
            count: accessor.count(),
        }));
    }
    let elem = accessor.size();
    let iv = sparse.indices();
    let index_type = match iv.index_type() {
        gltf::accessor::sparse::IndexType::U8 => DataType::U8,
        gltf::accessor::sparse::IndexType::U16 => DataType::U16,
        gltf::accessor::sparse::IndexType::U32 => DataType::U32,
    };
    let ibytes = view_bytes(&iv.view(), buffers).map_err(|e| err(e.into()))?;
    let isize = index_type.size();
    span(n, isize, isize, iv.offset(), ibytes.len())
        .ok_or_else(|| err(AccessorProblem::SparsePast { what: "indices" }))?;
    let vv = sparse.values();
    let vbytes = view_bytes(&vv.view(), buffers).map_err(|e| err(e.into()))?;
    span(n, elem, elem, vv.offset(), vbytes.len())
        .ok_or_else(|| err(AccessorProblem::SparsePast { what: "values" }))?;
    let mut out = Vec::with_capacity(n);
    let mut previous: Option<u32> = None;
    for k in 0..n {
        let at = iv.offset() + k * isize;
        let i = index_value(&ibytes[at..at + isize], index_type);
        if i as usize >= accessor.count() || previous.is_some_and(|p| i <= p) {
            return Err(err(AccessorProblem::SparseIndex { index: i, entry: k }));
        }
        previous = Some(i);
        let v = vv.offset() + k * elem;
        out.push((i as usize, &vbytes[v..v + elem]));
    }
    Ok(out)
}

fn read_raw(
    accessor: &gltf::Accessor,
    semantic: Semantic,
    buffers: &[Vec<u8>],
    zero_budget: u64,
    n: usize,
) -> Result<Vec<f32>, AccessorError> {
    let (t, dims) = header(accessor, semantic)?;
    debug_assert_eq!(dims, n);
    let normalized = accessor.normalized();
    let count = accessor.count();
    let dense = dense(accessor, semantic, buffers, zero_budget)?;
    let subs = sparse(accessor, semantic, buffers)?;
    let mut out = Vec::new();
    out.try_reserve_exact(count * n)
        .map_err(|_| error(accessor, semantic, AccessorProblem::Alloc(count)))?;
    match dense {
        Some((bytes, stride)) => {
            for e in 0..count {
                let b = &bytes[e * stride..];
                out.extend((0..n).map(|c| component(b, t, normalized, c)));
            }
        }
        None => out.resize(count * n, 0.0),
    }
    for (i, b) in subs {
        for c in 0..n {
            out[i * n + c] = component(b, t, normalized, c);
        }
    }
    Ok(out)
}

/// The values of an index accessor.
pub(super) fn read_indices(
    accessor: &gltf::Accessor,
    buffers: &[Vec<u8>],
    zero_budget: u64,
) -> Result<Vec<u32>, AccessorError> {
    let semantic = Semantic::Indices;
    let (t, _) = header(accessor, semantic)?;
    let count = accessor.count();
    let dense = dense(accessor, semantic, buffers, zero_budget)?;
    let subs = sparse(accessor, semantic, buffers)?;
    let mut out = Vec::new();
    out.try_reserve_exact(count)
        .map_err(|_| error(accessor, semantic, AccessorProblem::Alloc(count)))?;
    match dense {
        Some((bytes, stride)) => out.extend((0..count).map(|e| index_value(&bytes[e * stride..], t))),
        None => out.resize(count, 0),
    }
    for (i, b) in subs {
        out[i] = index_value(b, t);
    }
    Ok(out)
}
