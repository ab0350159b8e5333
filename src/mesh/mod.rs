//! One in-memory triangle mesh for every input format (OBJ + MTL, glTF / GLB), its validation,
//! normalisation and area-weighted vertex normals (REFERENCE §4, PyTorch3D's convention).
//!
//! UVs are stored in the OBJ / PyTorch3D convention: v = 0 is the image's bottom row. The glTF
//! loader flips v when it reads a file, so shading never needs to know where a mesh came from.
//! Texel values are kept as stored in the file (no sRGB decoding), as PyTorch3D does.

mod error;
mod gltf_access;
mod gltf_load;
mod obj;

pub use error::{
    AccessorError, AccessorProblem, GltfError, MapKdError, MeshError, MtlError, PrimitiveError, TextureError, UriError,
    ViewError,
};

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::fsio::References;
use crate::geom::{Aabb, DVec3, Vec2, Vec3};

/// The most triangles a mesh may have, after instancing (about 3 GB in memory as a [`Mesh`]).
pub const MAX_TRIANGLES: usize = 1 << 25;

/// How texture coordinates outside [0, 1] are mapped back (glTF sampler wrap modes; OBJ repeats).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Wrap {
    Repeat,
    MirroredRepeat,
    ClampToEdge,
}

/// An RGB texture, texels as stored in the file scaled to [0, 1], row 0 at the image's top.
#[derive(Clone, Debug)]
pub struct Texture {
    /// Where it came from, for messages (`file.png`, or `model.glb#image3`).
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub texels: Texels,
}

/// A texture's texels, row by row. JPEGs and 8-bit RGB(A) PNGs keep their bytes, a quarter of
/// the memory of floats (a 4096² texture is 50 MB rather than 201 MB), which also spares the
/// load the kernel's zeroing of the floats' fresh pages (BENCHMARKS.md, "Textures as bytes"). A
/// byte reads as `c / 255` through [`UNIT_U8`], the value the float storage held, so every
/// sampled colour is the same to the bit.
#[derive(Clone, Debug)]
pub enum Texels {
    U8(Vec<[u8; 3]>),
    F32(Vec<[f32; 3]>),
}

/// `c as f32 / 255.0` for every byte c.
pub static UNIT_U8: [f32; 256] = {
    let mut t = [0f32; 256];
    let mut c = 0;
    while c < 256 {
        t[c] = c as f32 / 255.0;
        c += 1;
    }
    t
};

impl Texels {
    pub fn len(&self) -> usize {
        match self {
            Texels::U8(v) => v.len(),
            Texels::F32(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Texel `i` (row-major), scaled to [0, 1] for bytes.
    #[inline]
    pub fn get(&self, i: usize) -> [f32; 3] {
        match self {
            // Spelled out: an array `map` here can be left as a call to `try_map` in the texture
            // lookup's loop (4.5% of a chair bake's samples, when the lookup mapped arrays).
            Texels::U8(v) => {
                let [r, g, b] = v[i];
                [UNIT_U8[r as usize], UNIT_U8[g as usize], UNIT_U8[b as usize]]
            }
            Texels::F32(v) => v[i],
        }
    }

    /// The bytes the texels take.
    pub fn bytes(&self) -> usize {
        match self {
            Texels::U8(v) => std::mem::size_of_val(v.as_slice()),
            Texels::F32(v) => std::mem::size_of_val(v.as_slice()),
        }
    }
}

impl Texture {
    pub fn texel(&self, x: u32, y: u32) -> [f32; 3] {
        self.texels.get((y * self.width + x) as usize)
    }
}

/// A surface material: colour = texel × `base_color` (or `base_color` alone without UVs or texture).
#[derive(Clone, Debug)]
pub struct Material {
    pub name: String,
    pub base_color: Vec3,
    pub texture: Option<usize>,
    pub wrap_s: Wrap,
    pub wrap_t: Wrap,
}

impl Material {
    pub fn plain(name: &str, base_color: Vec3) -> Material {
        Material {
            name: name.to_string(),
            base_color,
            texture: None,
            wrap_s: Wrap::Repeat,
            wrap_t: Wrap::Repeat,
        }
    }
}

/// Which normals shading interpolates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormalSource {
    /// Area-weighted vertex normals from the geometry (PyTorch3D's `verts_normals`), always.
    #[default]
    AreaWeighted,
    /// The file's normals where it has them, area-weighted vertex normals elsewhere.
    File,
}

/// How a mesh is scaled into the render volume (DESIGN.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Normalisation {
    /// Bounding-box centre to the origin, largest half-extent to 1: the object fills `[-1,1]^3`.
    #[default]
    UnitCube,
    /// SRN / SSDNeRF: bounding-box centre to the origin, diagonal 1, then scaled by 2.
    Srn,
    /// Longest bounding-box side 1, centred (the Blender depth renderer's rescaling).
    UnitLongestSide,
    /// Keep the file's coordinates.
    None,
}

/// The similarity transform `p' = scale · (p − center)` that normalisation applied.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormalisationTransform {
    pub center: [f64; 3],
    pub scale: f64,
}

/// A triangle mesh with per-corner attributes.
#[derive(Clone, Debug)]
pub struct Mesh {
    pub source: PathBuf,
    pub positions: Vec<Vec3>,
    /// Vertex indices of each triangle, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
    /// UVs of each triangle's corners (OBJ convention, v up); `None` where the face has none.
    pub corner_uvs: Vec<Option<[Vec2; 3]>>,
    /// Normals the file gave for each corner; `None` where it gave none.
    pub corner_normals: Vec<Option<[Vec3; 3]>>,
    pub tri_material: Vec<u32>,
    pub materials: Vec<Material>,
    pub textures: Vec<Texture>,
    /// Every file the loader read (the mesh, MTL files, textures, external buffers), in read order.
    pub inputs: Vec<PathBuf>,
}

impl Mesh {
    /// A mesh with materials and textures but no geometry yet, for loaders to fill.
    pub(crate) fn with_materials(
        path: &Path,
        materials: Vec<Material>,
        textures: Vec<Texture>,
        inputs: Vec<PathBuf>,
    ) -> Mesh {
        Mesh {
            source: path.to_path_buf(),
            positions: Vec::new(),
            triangles: Vec::new(),
            corner_uvs: Vec::new(),
            corner_normals: Vec::new(),
            tri_material: Vec::new(),
            materials,
            textures,
            inputs,
        }
    }

    /// Loads an OBJ (with its MTL files and textures) or a glTF / GLB file, reading the files it
    /// names only inside its own folder.
    pub fn load(path: &Path) -> Result<Mesh, MeshError> {
        Mesh::load_with(path, &References::MeshFolder)
    }

    /// [`Mesh::load`] with the files the mesh names allowed where `refs` says.
    pub fn load_with(path: &Path, refs: &References) -> Result<Mesh, MeshError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .unwrap_or_default();
        let mesh = match ext.as_str() {
            "obj" => obj::load(path, refs)?,
            "gltf" | "glb" => gltf_load::load(path, refs)?,
            _ => {
                return Err(MeshError::UnknownFormat {
                    path: path.to_path_buf(),
                })
            }
        };
        mesh.validate()?;
        Ok(mesh)
    }

    pub fn n_triangles(&self) -> usize {
        self.triangles.len()
    }

    /// Checks what every later stage relies on: at least one triangle, finite positions, indices in
    /// range, one attribute entry per triangle, material and texture indices in range.
    pub fn validate(&self) -> Result<(), MeshError> {
        let invalid = |message: String| MeshError::Invalid {
            path: self.source.clone(),
            message,
        };
        if self.triangles.is_empty() {
            return Err(invalid("the mesh has no triangles".into()));
        }
        if self.triangles.len() > MAX_TRIANGLES {
            return Err(invalid(format!(
                "the mesh has {} triangles, more than the {MAX_TRIANGLES} a mesh may have",
                self.triangles.len()
            )));
        }
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            return Err(invalid(format!(
                "vertex {i} has a non-finite coordinate {:?}",
                self.positions[i]
            )));
        }
        let n = self.positions.len() as u32;
        if let Some(t) = self.triangles.iter().position(|tri| tri.iter().any(|&i| i >= n)) {
            return Err(invalid(format!(
                "triangle {t} refers to vertex {:?}, but there are only {n} vertices",
                self.triangles[t]
            )));
        }
        let nt = self.triangles.len();
        if self.corner_uvs.len() != nt || self.corner_normals.len() != nt || self.tri_material.len() != nt {
            return Err(invalid("per-triangle attribute arrays disagree in length".into()));
        }
        if let Some(t) = self
            .tri_material
            .iter()
            .position(|&m| m as usize >= self.materials.len())
        {
            return Err(invalid(format!("triangle {t} uses a material that does not exist")));
        }
        if let Some(m) = self
            .materials
            .iter()
            .find(|m| m.texture.is_some_and(|t| t >= self.textures.len()))
        {
            return Err(invalid(format!(
                "material {} uses a texture that does not exist",
                m.name
            )));
        }
        let bad_uv = self
            .corner_uvs
            .iter()
            .flatten()
            .any(|c| c.iter().any(|uv| !uv.is_finite()));
        if bad_uv {
            return Err(invalid("a texture coordinate is not finite".into()));
        }
        Ok(())
    }

    pub fn bounds(&self) -> Aabb {
        let mut b = Aabb::EMPTY;
        for &p in &self.positions {
            b.grow(p);
        }
        b
    }

    /// Scales the mesh into the render volume; returns the transform applied. Computed in f64
    /// so the result does not depend on the order of vertices.
    pub fn normalise(&mut self, mode: Normalisation) -> Result<NormalisationTransform, MeshError> {
        let b = self.bounds();
        let (min, max) = (b.min.as_dvec3(), b.max.as_dvec3());
        let center = (min + max) * 0.5;
        let extent = max - min;
        let scale = match mode {
            Normalisation::UnitCube => 2.0 / extent.max_element(),
            Normalisation::Srn => 2.0 / extent.length(),
            Normalisation::UnitLongestSide => 1.0 / extent.max_element(),
            Normalisation::None => {
                return Ok(NormalisationTransform {
                    center: [0.0; 3],
                    scale: 1.0,
                });
            }
        };
        if !scale.is_finite() || scale <= 0.0 {
            return Err(MeshError::Invalid {
                path: self.source.clone(),
                message: format!("the mesh has zero extent {extent:?} and cannot be normalised"),
            });
        }
        for p in &mut self.positions {
            *p = ((p.as_dvec3() - center) * scale).as_vec3();
        }
        Ok(NormalisationTransform {
            center: center.to_array(),
            scale,
        })
    }

    /// Area-weighted vertex normals: the sum of the unnormalised face normals
    /// `(v1 − v0) × (v2 − v0)` of the faces around each vertex, then normalised
    /// (PyTorch3D `Meshes.verts_normals_packed`). A vertex with no area around it gets zero.
    pub fn area_weighted_vertex_normals(&self) -> Vec<Vec3> {
        let mut sums = vec![DVec3::ZERO; self.positions.len()];
        for tri in &self.triangles {
            let [a, b, c] = tri.map(|i| self.positions[i as usize].as_dvec3());
            let n = (b - a).cross(c - a);
            for &i in tri {
                sums[i as usize] += n;
            }
        }
        sums.into_iter()
            .map(|s| {
                // PyTorch3D normalises with eps 1e-6 on the norm; a zero sum stays zero.
                let len = s.length();
                if len > 1e-6 {
                    (s / len).as_vec3()
                } else {
                    Vec3::ZERO
                }
            })
            .collect()
    }

    /// The three corner normals that shading interpolates for every triangle.
    pub fn shading_normals(&self, source: NormalSource) -> Vec<[Vec3; 3]> {
        let vertex = self.area_weighted_vertex_normals();
        self.triangles
            .iter()
            .zip(&self.corner_normals)
            .map(|(tri, file)| match (source, file) {
                (NormalSource::File, Some(n)) => *n,
                _ => tri.map(|i| vertex[i as usize]),
            })
            .collect()
    }
}

/// Decodes an image into a texture. `name` is used in messages.
///
/// JPEGs go through libjpeg-turbo (vendored by the `mozjpeg` crate, ISLOW DCT, fancy upsampling),
/// which gives exactly the texels PIL (and so PyTorch3D and Blender) sees; the `image` crate's
/// zune-jpeg differs in 12-30% of texels by up to 5/255. Everything else goes through `image`.
/// The png crate (0.18.1) panics on a palette whose length is not a multiple of 3 (it checks
/// only 3 to 768 bytes; found by fuzzing, tests/fuzz-regressions/gltf/): the PNG's chunks
/// before its image data are walked and such a palette is refused first.
pub(crate) fn check_png_palette(bytes: &[u8]) -> Result<(), TextureError> {
    const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
    if !bytes.starts_with(SIGNATURE) {
        return Ok(());
    }
    let mut at = SIGNATURE.len();
    while let Some(head) = bytes.get(at..at + 8) {
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]);
        match &head[4..8] {
            b"PLTE" if len % 3 != 0 => return Err(TextureError::Palette { len }),
            b"IDAT" | b"IEND" => break,
            _ => {}
        }
        // Length, type, data, CRC; a chunk past the end is the decoder's to report.
        at = match at.checked_add(12 + len as usize) {
            Some(next) => next,
            None => break,
        };
    }
    Ok(())
}

pub(crate) fn decode_texture(bytes: &[u8], name: &str) -> Result<Texture, TextureError> {
    check_png_palette(bytes)?;
    let (width, height, texels) = if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        decode_jpeg(bytes)?
    } else {
        // TGA has no signature: a format the bytes do not reveal is taken from the file's name.
        let format = image::guess_format(bytes)
            .or_else(|_| image::ImageFormat::from_path(name))
            .map_err(TextureError::Decode)?;
        let img = image::load_from_memory_with_format(bytes, format).map_err(TextureError::Decode)?;
        let (w, h) = (img.width(), img.height());
        let rgb8 = matches!(img.color(), image::ColorType::Rgb8 | image::ColorType::Rgba8);
        check_texture_size(w as usize, h as usize, if rgb8 { 3 } else { 12 })?;
        // `image` scales an 8-bit RGB or RGBA channel to f32 as c / 255 (a test checks it against
        // `UNIT_U8`), so those bytes are kept. Grey PNGs keep their floats: `image` turns grey
        // into RGB floats 1 ulp away from c / 255 for some values. 16-bit PNGs keep theirs too.
        let texels = if rgb8 {
            Texels::U8(img.to_rgb8().pixels().map(|p| p.0).collect())
        } else {
            Texels::F32(img.to_rgb32f().pixels().map(|p| p.0).collect())
        };
        (w, h, texels)
    };
    if width == 0 || height == 0 {
        return Err(TextureError::Empty);
    }
    Ok(Texture {
        name: name.to_string(),
        width,
        height,
        texels,
    })
}

/// Refuses a decoded size above [`crate::fsio::MAX_TEXTURE_BYTES`], for every format.
fn check_texture_size(width: usize, height: usize, bytes_per_texel: usize) -> Result<(), TextureError> {
    let bytes = (width as u64)
        .saturating_mul(height as u64)
        .saturating_mul(bytes_per_texel as u64);
    if bytes > crate::fsio::MAX_TEXTURE_BYTES {
        return Err(TextureError::TooLarge { width, height, bytes });
    }
    Ok(())
}

/// libjpeg's warnings that mean data is missing: a file cut short decodes with grey where its
/// end was (`JWRN_JPEG_EOF`, "Premature end of JPEG file"; `JWRN_HIT_MARKER`, "premature end of
/// data segment"). PNG refuses a truncated file; so does this. Other warnings (extraneous bytes
/// between markers, for instance) are accepted, as PIL accepts them.
extern "C-unwind" fn refuse_missing_data(cinfo: &mut mozjpeg_sys::jpeg_common_struct, level: std::os::raw::c_int) {
    // SAFETY: libjpeg calls this with its own, valid error manager installed.
    let code = unsafe { cinfo.err.as_ref() }.map_or(0, |e| e.msg_code);
    let missing = code == mozjpeg_sys::JWRN_JPEG_EOF as std::os::raw::c_int
        || code == mozjpeg_sys::JWRN_HIT_MARKER as std::os::raw::c_int;
    if level < 0 && missing {
        std::panic::resume_unwind(Box::new(
            "the file is truncated (premature end of JPEG data)".to_string(),
        ));
    }
}

/// libjpeg reports errors by unwinding out of its callback; catch that and return the message.
fn decode_jpeg(bytes: &[u8]) -> Result<(u32, u32, Texels), TextureError> {
    let result = std::panic::catch_unwind(|| -> Result<(usize, usize, Vec<[u8; 3]>), TextureError> {
        let io = TextureError::JpegIo;
        // SAFETY: jpeg_std_error fills every field of a zeroed error manager.
        let mut err: mozjpeg_sys::jpeg_error_mgr = unsafe { std::mem::zeroed() };
        unsafe { mozjpeg_sys::jpeg_std_error(&mut err) };
        err.error_exit = Some(unwind_error_exit);
        err.emit_message = Some(refuse_missing_data);
        let header = mozjpeg::Decompress::builder()
            .with_err(err)
            .from_mem(bytes)
            .map_err(io)?;
        // The header gives the size: refuse before a 4 KB file's claimed 30000x30000 is decoded.
        check_texture_size(header.width(), header.height(), 3)?;
        let mut started = header.rgb().map_err(io)?;
        let (w, h) = (started.width(), started.height());
        let px: Vec<[u8; 3]> = started.read_scanlines().map_err(io)?;
        started.finish().map_err(io)?;
        Ok((w, h, px))
    });
    let (w, h, px) = match result {
        Ok(Ok(v)) => v,
        Ok(Err(e)) => return Err(e),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()));
            return Err(TextureError::Jpeg(msg.unwrap_or_else(|| "corrupt data".into())));
        }
    };
    if px.len() != w * h {
        return Err(TextureError::JpegPixels {
            got: px.len(),
            width: w,
            height: h,
        });
    }
    Ok((w as u32, h as u32, Texels::U8(px)))
}

/// libjpeg's fatal errors, unwound out of its callback with the formatted message.
extern "C-unwind" fn unwind_error_exit(cinfo: &mut mozjpeg_sys::jpeg_common_struct) {
    let mut buffer = [0u8; 80];
    // SAFETY: libjpeg's own message formatter, with its own error manager and an 80-byte buffer
    // (JMSG_LENGTH_MAX).
    let message = unsafe {
        match cinfo.err.as_ref().and_then(|e| e.format_message) {
            Some(format) => {
                // The binding declares the buffer `&[u8; 80]`, but libjpeg writes into it: call
                // it through a pointer, as the mozjpeg crate does.
                let format: unsafe extern "C-unwind" fn(&mut mozjpeg_sys::jpeg_common_struct, *mut u8) =
                    std::mem::transmute(format);
                format(cinfo, buffer.as_mut_ptr());
                let text = buffer.split(|&c| c == 0).next().unwrap_or_default();
                String::from_utf8_lossy(text).into_owned()
            }
            None => "corrupt data".into(),
        }
    };
    std::panic::resume_unwind(Box::new(message));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corrupt_and_truncated_jpegs_are_errors_not_crashes() {
        let cat =
            crate::fsio::shared_meshes().join("polyhaven-concrete_cat_statue/textures/concrete_cat_statue_diff_1k.jpg");
        let bytes = std::fs::read(&cat).expect("the shared cat texture");
        let ok = decode_texture(&bytes, "cat").unwrap();
        assert_eq!((ok.width, ok.height), (1024, 1024));
        // A JPEG header and nothing else, and one whose entropy-coded data is garbage.
        let e = decode_texture(&bytes[..600], "cut").unwrap_err().to_string();
        assert!(e.contains("JPEG"), "{e}");
        let mut garbled = bytes.clone();
        for b in &mut garbled[2000..] {
            *b = 0xFF;
        }
        // libjpeg may accept garbled scans with warnings; it must not crash either way.
        let _ = decode_texture(&garbled, "garbled");
        assert!(decode_texture(&[0xFF, 0xD8, 0xFF, 0xE0, 0, 0], "tiny").is_err());
    }

    /// `img` encoded as a PNG.
    fn png(img: image::DynamicImage) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    /// png 0.18.1 panics on a palette that is not whole RGB entries: refused before decoding
    /// (the chunks are walked without their CRCs, which the decoder checks).
    #[test]
    fn a_palette_of_partial_entries_is_refused_before_the_png_decoder() {
        let chunk = |kind: &[u8], data: &[u8]| {
            let mut c = (data.len() as u32).to_be_bytes().to_vec();
            c.extend_from_slice(kind);
            c.extend_from_slice(data);
            c.extend_from_slice(&[0; 4]);
            c
        };
        let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
        bytes.extend(chunk(b"IHDR", &[0, 0, 0, 2, 0, 0, 0, 2, 8, 3, 0, 0, 0]));
        bytes.extend(chunk(b"PLTE", &[255, 0, 0, 16]));
        bytes.extend(chunk(b"IDAT", &[0; 8]));
        let e = decode_texture(&bytes, "t.png").unwrap_err().to_string();
        assert_eq!(
            e,
            "cannot decode PNG: its palette (PLTE) has 4 bytes, not a whole number of RGB entries"
        );
        assert!(check_png_palette(&png(image::RgbImage::new(2, 2).into())).is_ok());
    }

    #[test]
    fn textures_read_as_the_floats_image_gives() {
        // Every byte value in the 8-bit layouts PNGs have, and a 16-bit one: the texels must be
        // those of `image`'s own f32 conversion, to the bit, whatever the storage (bytes for RGB
        // and RGBA, floats for grey, which `image` does not scale as c / 255, and 16 bits).
        let (w, h) = (16u32, 16u32);
        let v = |x: u32, y: u32, c: u32| ((y * w + x) * 7 + c * 85) as u8;
        let imgs: Vec<(&str, image::DynamicImage, bool)> = vec![
            (
                "rgb8",
                image::RgbImage::from_fn(w, h, |x, y| image::Rgb([v(x, y, 0), v(x, y, 1), v(x, y, 2)])).into(),
                true,
            ),
            (
                "rgba8",
                image::RgbaImage::from_fn(w, h, |x, y| {
                    image::Rgba([v(x, y, 0), v(x, y, 1), v(x, y, 2), v(x, y, 3)])
                })
                .into(),
                true,
            ),
            (
                "l8",
                image::GrayImage::from_fn(w, h, |x, y| image::Luma([v(x, y, 0)])).into(),
                false,
            ),
            (
                "la8",
                image::GrayAlphaImage::from_fn(w, h, |x, y| image::LumaA([v(x, y, 0), v(x, y, 3)])).into(),
                false,
            ),
            (
                "rgb16",
                image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(w, h, |x, y| {
                    image::Rgb([v(x, y, 0) as u16 * 257 + 3, v(x, y, 1) as u16 * 255, v(x, y, 2) as u16])
                })
                .into(),
                false,
            ),
        ];
        let mut bytes_seen = [false; 256];
        for (name, img, eight_bit) in imgs {
            let encoded = png(img);
            let want = image::load_from_memory(&encoded).unwrap().to_rgb32f();
            let tex = decode_texture(&encoded, name).unwrap();
            assert_eq!(matches!(tex.texels, Texels::U8(_)), eight_bit, "{name}");
            assert_eq!(
                tex.texels.bytes(),
                (w * h) as usize * if eight_bit { 3 } else { 12 },
                "{name}"
            );
            for (x, y, p) in want.enumerate_pixels() {
                let got = tex.texel(x, y);
                assert_eq!(got.map(f32::to_bits), p.0.map(f32::to_bits), "{name} ({x}, {y})");
                if let Texels::U8(b) = &tex.texels {
                    for c in b[(y * w + x) as usize] {
                        bytes_seen[c as usize] = true;
                    }
                }
            }
        }
        assert!(bytes_seen.iter().all(|&b| b), "the images cover every byte value");
        // The JPEG path scales by the same table: what the float storage held before.
        for c in 0..=255u8 {
            assert_eq!(UNIT_U8[c as usize].to_bits(), (c as f32 / 255.0).to_bits());
        }
    }

    #[test]
    fn bmp_and_tga_textures_read_as_the_png_of_the_same_pixels() {
        // Older OBJ assets name BMP and TGA maps; TGA has no signature and is known by its name.
        let (w, h) = (5u32, 3u32);
        let img: image::DynamicImage = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x * 50) as u8, (y * 80) as u8, (x * y * 13) as u8])
        })
        .into();
        let want = decode_texture(&png(img.clone()), "t.png").unwrap();
        for (format, name) in [
            (image::ImageFormat::Bmp, "t.bmp"),
            (image::ImageFormat::Tga, "maps/T.TGA"),
        ] {
            let mut encoded = std::io::Cursor::new(Vec::new());
            img.write_to(&mut encoded, format).unwrap();
            let tex = decode_texture(encoded.get_ref(), name).unwrap();
            assert_eq!((tex.width, tex.height), (w, h), "{name}");
            for (x, y) in (0..h).flat_map(|y| (0..w).map(move |x| (x, y))) {
                assert_eq!(tex.texel(x, y), want.texel(x, y), "{name} ({x}, {y})");
            }
        }
        // Bytes that are no image, under a name that says nothing: a clear error.
        let e = decode_texture(b"not an image", "texture 3").unwrap_err().to_string();
        assert!(e.contains("cannot decode image"), "{e}");
    }

    fn tetra() -> Mesh {
        let positions = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(4.0, 0.0, 0.0),
            Vec3::new(0.0, 2.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
        ];
        let triangles = vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
        let n = triangles.len();
        Mesh {
            source: "tetra".into(),
            positions,
            triangles,
            corner_uvs: vec![None; n],
            corner_normals: vec![None; n],
            tri_material: vec![0; n],
            materials: vec![Material::plain("m", Vec3::ONE)],
            textures: vec![],
            inputs: vec![],
        }
    }

    #[test]
    fn unit_cube_normalisation_fills_the_cube() {
        let mut m = tetra();
        let t = m.normalise(Normalisation::UnitCube).unwrap();
        let b = m.bounds();
        assert!((b.max.x - 1.0).abs() < 1e-6 && (b.min.x + 1.0).abs() < 1e-6);
        assert!((b.max.y - 0.5).abs() < 1e-6 && (b.min.y + 0.5).abs() < 1e-6);
        assert_eq!(t.scale, 0.5);
    }

    #[test]
    fn srn_normalisation_has_diagonal_two() {
        let mut m = tetra();
        m.normalise(Normalisation::Srn).unwrap();
        let d = m.bounds().extent().length();
        assert!((d - 2.0).abs() < 1e-5, "{d}");
    }

    #[test]
    fn area_weighted_normals_match_hand_sum() {
        // Vertex 0 touches three faces with area-weighted normals (0,0,-8), (0,-4,0), (-2,0,0).
        let m = tetra();
        let n = m.area_weighted_vertex_normals();
        let expected = Vec3::new(-2.0, -4.0, -8.0).normalize();
        assert!((n[0] - expected).length() < 1e-6, "{:?}", n[0]);
    }

    #[test]
    fn validation_names_the_problem() {
        let mut m = tetra();
        m.positions[2].y = f32::NAN;
        let e = m.validate().unwrap_err().to_string();
        assert!(
            e.contains("tetra") && e.contains("vertex 2") && e.contains("non-finite"),
            "{e}"
        );
        let mut m = tetra();
        m.triangles.clear();
        m.corner_uvs.clear();
        m.corner_normals.clear();
        m.tri_material.clear();
        assert!(m.validate().unwrap_err().to_string().contains("no triangles"));
    }
}
