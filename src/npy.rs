//! Minimal NumPy `.npy` (format 1.0) reading and writing for the oracle interfaces
//! (`mesh2nerf raycast`): little-endian f32 / f64 / i32 / i64, C order.

use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    #[error("{path}")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: std::path::PathBuf, message: String },
}

fn err(path: &Path, message: impl Into<String>) -> NpyError {
    NpyError::Format {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> NpyError + '_ {
    move |source| NpyError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Reads a float array (f32 or f64) as f32 values with its shape.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>), NpyError> {
    let bytes = crate::fsio::read_regular(path, crate::fsio::MAX_NPY_BYTES).map_err(io(path))?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(err(path, "not a .npy file (bad magic)"));
    }
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(err(path, format!("unsupported .npy version {v}"))),
    };
    let header = bytes
        .get(start..start + header_len)
        .ok_or_else(|| err(path, "truncated header"))?;
    let header = String::from_utf8_lossy(header);
    let field = |key: &str| -> Option<String> {
        let i = header.find(&format!("'{key}'"))? + key.len() + 2;
        let rest = header[i..].trim_start().strip_prefix(':')?.trim_start();
        Some(rest.to_string())
    };
    let descr = field("descr").ok_or_else(|| err(path, "header has no descr"))?;
    let elem = if descr.starts_with("'<f4'") {
        4
    } else if descr.starts_with("'<f8'") {
        8
    } else {
        return Err(err(
            path,
            format!(
                "dtype {} is not little-endian float32/float64",
                &descr[..descr.find(',').unwrap_or(descr.len())]
            ),
        ));
    };
    if field("fortran_order").is_some_and(|v| v.starts_with("True")) {
        return Err(err(
            path,
            "Fortran-order arrays are not supported; save with np.ascontiguousarray",
        ));
    }
    let shape_text = field("shape").ok_or_else(|| err(path, "header has no shape"))?;
    let inner = shape_text
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| err(path, "malformed shape"))?;
    let shape: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| err(path, format!("malformed shape entry {s}")))
        })
        .collect::<Result<_, _>>()?;
    // Checked: a shape whose product wraps to 0 was read as no rays, with exit 0.
    let n = shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .filter(|n| n.checked_mul(elem).is_some())
        .ok_or_else(|| err(path, format!("shape {shape:?} holds more elements than memory can")))?;
    let data = &bytes[start + header_len..];
    if data.len() < n * elem {
        return Err(err(
            path,
            format!("truncated data: {} bytes for {n} elements", data.len()),
        ));
    }
    let values = if elem == 4 {
        data[..4 * n]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    } else {
        data[..8 * n]
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
            .collect()
    };
    Ok((shape, values))
}

fn write(path: &Path, descr: &str, shape: &[usize], data: &[u8]) -> Result<(), NpyError> {
    let shape_text = match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")
        ),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Pad so the data starts 64-byte aligned; the header ends with a newline.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    crate::dataset::files::write_atomic(path, &out).map_err(io(path))
}

pub fn write_f32(path: &Path, shape: &[usize], v: &[f32]) -> Result<(), NpyError> {
    write(
        path,
        "<f4",
        shape,
        &v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>(),
    )
}

pub fn write_i64(path: &Path, shape: &[usize], v: &[i64]) -> Result<(), NpyError> {
    write(
        path,
        "<i8",
        shape,
        &v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>(),
    )
}

pub fn write_i32(path: &Path, shape: &[usize], v: &[i32]) -> Result<(), NpyError> {
    write(
        path,
        "<i4",
        shape,
        &v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.npy");
        write_f32(&p, &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, f32::INFINITY]).unwrap();
        let (shape, v) = read_f32(&p).unwrap();
        assert_eq!(shape, vec![2, 3]);
        assert_eq!(v[5], f32::INFINITY);
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!((bytes.len() - 24) % 64, 0);
        std::fs::write(&p, b"nope").unwrap();
        assert!(read_f32(&p).unwrap_err().to_string().contains("magic"));
        // A shape whose product overflows (2^32 · 2^32 · 6 wrapped to 0 elements) is refused.
        let mut bad = bytes.clone();
        let text = String::from_utf8_lossy(&bytes[10..]).into_owned();
        let header = text.split('\n').next().unwrap();
        let evil = header.replace("(2, 3)", "(4294967296, 4294967296, 6)");
        let mut h = evil.trim_end().to_string();
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        bad.truncate(8);
        bad.extend_from_slice(&(h.len() as u16).to_le_bytes());
        bad.extend_from_slice(h.as_bytes());
        std::fs::write(&p, &bad).unwrap();
        let e = read_f32(&p).unwrap_err().to_string();
        assert!(e.contains("more elements"), "{e}");
    }
}
