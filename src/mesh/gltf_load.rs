//! glTF 2.0 / GLB loading: the whole node hierarchy with its transforms, every mesh and
//! primitive, `baseColorFactor` × `baseColorTexture` on its own `texCoord` set, sampler wrap
//! modes and `KHR_texture_transform`, buffers and images embedded, in data URIs or in files
//! beside the model (never outside its folder).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use gltf::mesh::Mode;
use gltf::texture::WrappingMode;

use super::gltf_access::{self, Semantic};
use super::{
    decode_texture, GltfError, Material, Mesh, MeshError, PrimitiveError, Texture, TextureError, UriError, Wrap,
    MAX_TRIANGLES,
};
use crate::fsio::{self, References};
use crate::geom::{DMat3, DMat4, DVec3, Vec2, Vec3};

/// The glTF or GLB in `bytes`, parsed and validated. gltf 1.4.1 panics on three kinds of file
/// that its validation lets through or reaches too late (found by fuzzing,
/// tests/fuzz-regressions/glb/), so they are refused here first: a GLB header whose length is
/// shorter than the header (an underflow) and a primitive whose POSITION names an accessor the
/// file lacks (validation indexes it before checking) here; an image with a buffer view but no
/// MIME type, or with neither, when a material uses it ([`image_source`]).
fn parse(bytes: &[u8]) -> Result<gltf::Gltf, GltfError> {
    if bytes.len() >= 12 && bytes.starts_with(b"glTF") {
        let length = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
        if length < 12 {
            return Err(GltfError::GlbLength { length });
        }
    }
    let unchecked = gltf::Gltf::from_slice_without_validation(bytes)?;
    let json = unchecked.document.as_json();
    for (m, mesh) in json.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            let position = gltf::json::validation::Checked::Valid(gltf::json::mesh::Semantic::Positions);
            if let Some(index) = primitive.attributes.get(&position) {
                if index.value() >= json.accessors.len() {
                    return Err(GltfError::Primitive {
                        mesh: m,
                        primitive: p,
                        source: PrimitiveError::MissingAccessor {
                            attribute: "POSITION",
                            index: index.value(),
                            accessors: json.accessors.len(),
                        },
                    });
                }
            }
        }
    }
    let document = gltf::Document::from_json(unchecked.document.into_json())?;
    Ok(gltf::Gltf {
        document,
        blob: unchecked.blob,
    })
}

/// `image.source()`, which unwraps a MIME type its buffer view needs and a URI it has without
/// one (gltf 1.4.1; found by fuzzing): such an image is refused instead.
fn image_source<'a>(image: &gltf::Image<'a>, json: &gltf::json::Root) -> Result<gltf::image::Source<'a>, GltfError> {
    let raw = &json.images[image.index()];
    let problem = match (&raw.buffer_view, &raw.uri, &raw.mime_type) {
        (Some(_), _, None) => Some("has a buffer view but no MIME type"),
        (None, None, _) => Some("has neither a buffer view nor a URI"),
        _ => None,
    };
    match problem {
        Some(problem) => Err(GltfError::Image {
            image: image.index(),
            problem,
        }),
        None => Ok(image.source()),
    }
}

pub(super) fn load(path: &Path, refs: &References) -> Result<Mesh, MeshError> {
    let invalid = |source: GltfError| MeshError::Gltf {
        path: path.to_path_buf(),
        source,
    };
    let bytes = fsio::read_regular(path, fsio::MAX_MESH_BYTES).map_err(|source| MeshError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let gltf = parse(&bytes).map_err(invalid)?;
    let dir = path.parent().unwrap_or(Path::new(""));
    let doc = &gltf.document;

    let mut inputs = vec![path.to_path_buf()];
    // Buffers, each checked against its declared length so accessor reads stay in bounds.
    let mut buffers: Vec<Vec<u8>> = Vec::new();
    for buffer in doc.buffers() {
        let data = match buffer.source() {
            gltf::buffer::Source::Bin => gltf
                .blob
                .clone()
                .ok_or_else(|| invalid(GltfError::BinMissing { buffer: buffer.index() }))?,
            gltf::buffer::Source::Uri(uri) => read_uri(path, dir, uri, refs, fsio::MAX_MESH_BYTES, &mut inputs)
                .map_err(|source| {
                    invalid(GltfError::Buffer {
                        buffer: buffer.index(),
                        source,
                    })
                })?,
        };
        if data.len() < buffer.length() {
            return Err(invalid(GltfError::Truncated {
                buffer: buffer.index(),
                len: data.len(),
                declared: buffer.length(),
            }));
        }
        buffers.push(data);
    }
    // What an accessor without a buffer view may fill with zeros: no more than the file and its
    // buffers hold (a 542-byte file asked for 10^8 vertices that way).
    let zero_budget = (bytes.len() as u64 + buffers.iter().map(|b| b.len() as u64).sum::<u64>()).max(1 << 20);

    // Textures are decoded lazily, once per image, when a material uses them.
    let mut textures: Vec<Texture> = Vec::new();
    let mut texture_of_image: HashMap<usize, usize> = HashMap::new();
    let mut load_image = |image: gltf::Image| -> Result<usize, MeshError> {
        if let Some(&t) = texture_of_image.get(&image.index()) {
            return Ok(t);
        }
        let (name, encoded) = match image_source(&image, doc.as_json()).map_err(invalid)? {
            gltf::image::Source::View { view, .. } => {
                let buf = &buffers[view.buffer().index()];
                let name = format!("image {} (embedded)", image.index());
                let range = view.offset().checked_add(view.length()).map(|end| view.offset()..end);
                let bytes = range.and_then(|r| buf.get(r)).ok_or_else(|| MeshError::Texture {
                    path: path.to_path_buf(),
                    texture: name.clone(),
                    source: TextureError::ViewOutside,
                })?;
                (name, bytes.to_vec())
            }
            gltf::image::Source::Uri { uri, .. } => {
                let name = if uri.starts_with("data:") {
                    format!("image {} (data URI)", image.index())
                } else {
                    uri.to_string()
                };
                let bytes = read_uri(path, dir, uri, refs, fsio::MAX_IMAGE_FILE_BYTES, &mut inputs).map_err(|e| {
                    MeshError::Texture {
                        path: path.to_path_buf(),
                        texture: name.clone(),
                        source: e.into(),
                    }
                })?;
                (name, bytes)
            }
        };
        let tex = decode_texture(&encoded, &name).map_err(|source| MeshError::Texture {
            path: path.to_path_buf(),
            texture: name.clone(),
            source,
        })?;
        textures.push(tex);
        texture_of_image.insert(image.index(), textures.len() - 1);
        Ok(textures.len() - 1)
    };

    // Materials: index i of the document is material i here; the last one is glTF's default.
    let mut materials = Vec::new();
    let mut material_uv: Vec<(u32, Option<UvTransform>)> = Vec::new();
    for m in doc.materials() {
        let pbr = m.pbr_metallic_roughness();
        let f = pbr.base_color_factor();
        let mut material = Material::plain(
            m.name().unwrap_or(&format!("material{}", m.index().unwrap_or(0))),
            Vec3::new(f[0], f[1], f[2]),
        );
        let mut uv = (0, None);
        if let Some(info) = pbr.base_color_texture() {
            let texture = info.texture();
            material.texture = Some(load_image(texture.source())?);
            let sampler = texture.sampler();
            material.wrap_s = wrap(sampler.wrap_s());
            material.wrap_t = wrap(sampler.wrap_t());
            uv.0 = info.tex_coord();
            if let Some(t) = info.texture_transform() {
                // The extension's own texCoord overrides the texture info's.
                uv.0 = t.tex_coord().unwrap_or(uv.0);
                uv.1 = Some(UvTransform::new(t.offset(), t.rotation(), t.scale()));
            }
        }
        materials.push(material);
        material_uv.push(uv);
    }
    let default_material = materials.len() as u32;
    materials.push(Material::plain("default", Vec3::ONE));
    material_uv.push((0, None));

    let mut mesh = Mesh::with_materials(path, materials, textures, inputs);

    // Walk the scene graph (the default scene, else the first, else every root node), after
    // checking that it is a forest as glTF requires (one parent per node, roots of a scene have
    // none) and counting the triangles its instances add up to: a 2.3 KB file whose 40 levels
    // of nodes each had two parents asked for 2^40 instances.
    let instances = node_instances(doc).map_err(invalid)?;
    let mut n_triangles: u64 = 0;
    for (node, _) in &instances {
        if let Some(gmesh) = node.mesh() {
            for prim in gmesh.primitives() {
                n_triangles += primitive_triangles(&prim);
            }
        }
    }
    if n_triangles > MAX_TRIANGLES as u64 {
        return Err(invalid(GltfError::TooManyTriangles { triangles: n_triangles }));
    }
    for (node, world) in instances {
        if let Some(gmesh) = node.mesh() {
            for prim in gmesh.primitives() {
                let material = prim.material().index().map(|i| i as u32).unwrap_or(default_material);
                let (uv_set, uv_transform) = material_uv[material as usize];
                add_primitive(
                    &mut mesh,
                    &prim,
                    &buffers,
                    zero_budget,
                    world,
                    material,
                    uv_set,
                    uv_transform,
                )
                .map_err(|source| {
                    invalid(GltfError::Primitive {
                        mesh: gmesh.index(),
                        primitive: prim.index(),
                        source,
                    })
                })?;
            }
        }
    }
    Ok(mesh)
}

/// Every node to draw with its world transform: the roots (of the default scene, else the first
/// scene, else every node without a parent) and what lies below them. Refuses a node with two
/// parents, a scene root that is some node's child, and a node reached twice (glTF 2.0 §3.5.3:
/// "the node hierarchy must be a set of disjoint strict trees").
fn node_instances(doc: &gltf::Document) -> Result<Vec<(gltf::Node<'_>, DMat4)>, GltfError> {
    let mut parent: Vec<Option<usize>> = vec![None; doc.nodes().len()];
    for n in doc.nodes() {
        for c in n.children() {
            if let Some(p) = parent[c.index()] {
                return Err(GltfError::TwoParents {
                    node: c.index(),
                    first: p,
                    second: n.index(),
                });
            }
            parent[c.index()] = Some(n.index());
        }
    }
    let roots: Vec<gltf::Node> = match doc.default_scene().or_else(|| doc.scenes().next()) {
        Some(scene) => scene.nodes().collect(),
        None => doc.nodes().filter(|n| parent[n.index()].is_none()).collect(),
    };
    if let Some(r) = roots.iter().find(|r| parent[r.index()].is_some()) {
        return Err(GltfError::RootIsChild {
            node: r.index(),
            parent: parent[r.index()].expect("checked"),
        });
    }
    let mut seen = vec![false; doc.nodes().len()];
    let mut out = Vec::new();
    let mut stack: Vec<(gltf::Node, DMat4)> = roots.into_iter().map(|n| (n, DMat4::IDENTITY)).collect();
    while let Some((node, parent_world)) = stack.pop() {
        if std::mem::replace(&mut seen[node.index()], true) {
            return Err(GltfError::ReachedTwice { node: node.index() });
        }
        let local = DMat4::from_cols_array_2d(&node.transform().matrix().map(|c| c.map(f64::from)));
        let world = parent_world * local;
        for child in node.children() {
            stack.push((child, world));
        }
        out.push((node, world));
    }
    Ok(out)
}

/// The triangles a primitive adds, from its accessors' counts alone (nothing is read).
fn primitive_triangles(prim: &gltf::Primitive) -> u64 {
    let n = match prim.indices() {
        Some(i) => i.count(),
        None => prim.get(&gltf::Semantic::Positions).map_or(0, |a| a.count()),
    } as u64;
    match prim.mode() {
        Mode::Triangles => n / 3,
        Mode::TriangleStrip | Mode::TriangleFan => n.saturating_sub(2),
        _ => 0,
    }
}

fn wrap(mode: WrappingMode) -> Wrap {
    match mode {
        WrappingMode::ClampToEdge => Wrap::ClampToEdge,
        WrappingMode::MirroredRepeat => Wrap::MirroredRepeat,
        WrappingMode::Repeat => Wrap::Repeat,
    }
}

/// `KHR_texture_transform`: uv' = T · R · S · uv, in glTF's UV space (v down).
#[derive(Clone, Copy, Debug)]
struct UvTransform {
    m: [[f32; 3]; 2],
}

impl UvTransform {
    fn new(offset: [f32; 2], rotation: f32, scale: [f32; 2]) -> UvTransform {
        let (s, c) = rotation.sin_cos();
        // Rows of the 2x3 matrix T·R·S from the extension's specification.
        UvTransform {
            m: [
                [c * scale[0], s * scale[1], offset[0]],
                [-s * scale[0], c * scale[1], offset[1]],
            ],
        }
    }

    fn apply(&self, uv: [f32; 2]) -> [f32; 2] {
        let m = &self.m;
        [
            m[0][0] * uv[0] + m[0][1] * uv[1] + m[0][2],
            m[1][0] * uv[0] + m[1][1] * uv[1] + m[1][2],
        ]
    }
}

#[allow(clippy::too_many_arguments)]
fn add_primitive(
    mesh: &mut Mesh,
    prim: &gltf::Primitive,
    buffers: &[Vec<u8>],
    zero_budget: u64,
    world_from_object: DMat4,
    material: u32,
    uv_set: u32,
    uv_transform: Option<UvTransform>,
) -> Result<(), PrimitiveError> {
    let positions: Vec<[f32; 3]> = match prim.get(&gltf::Semantic::Positions) {
        Some(a) => gltf_access::read(&a, Semantic::Vec3Float("POSITION"), buffers, zero_budget)?,
        None => return Err(PrimitiveError::NoPosition),
    };
    let n = u32::try_from(positions.len()).map_err(|_| PrimitiveError::TooManyVertices(positions.len()))?;
    let indices: Vec<u32> = match prim.indices() {
        Some(a) => gltf_access::read_indices(&a, buffers, zero_budget)?,
        None => (0..n).collect(),
    };
    if let Some(&index) = indices.iter().find(|&&i| i >= n) {
        return Err(PrimitiveError::IndexRange { index, n });
    }
    let tris: Vec<[u32; 3]> = match prim.mode() {
        Mode::Triangles => indices.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        Mode::TriangleStrip => (2..indices.len())
            .map(|i| {
                // Every other triangle of a strip is flipped to keep the winding.
                if i % 2 == 0 {
                    [indices[i - 2], indices[i - 1], indices[i]]
                } else {
                    [indices[i - 1], indices[i - 2], indices[i]]
                }
            })
            .collect(),
        Mode::TriangleFan => (2..indices.len())
            .map(|i| [indices[0], indices[i - 1], indices[i]])
            .collect(),
        // Points and lines have no surface to hit.
        _ => return Ok(()),
    };
    let normals: Option<Vec<[f32; 3]>> = prim
        .get(&gltf::Semantic::Normals)
        .map(|a| gltf_access::read(&a, Semantic::Vec3Float("NORMAL"), buffers, zero_budget))
        .transpose()?;
    let uvs: Option<Vec<[f32; 2]>> = prim
        .get(&gltf::Semantic::TexCoords(uv_set))
        .map(|a| gltf_access::read(&a, Semantic::TexCoord(uv_set), buffers, zero_budget))
        .transpose()?;
    if normals.as_ref().is_some_and(|v| v.len() != positions.len())
        || uvs.as_ref().is_some_and(|v| v.len() != positions.len())
    {
        return Err(PrimitiveError::Counts);
    }

    let linear = DMat3::from_mat4(world_from_object);
    let normal_matrix = linear.inverse().transpose();
    // A mirroring transform flips the winding; swap two corners so faces still face outwards.
    let mirrored = linear.determinant() < 0.0;
    let base = mesh.positions.len() as u32;
    mesh.positions.extend(positions.iter().map(|p| {
        world_from_object
            .transform_point3(DVec3::from(p.map(f64::from)))
            .as_vec3()
    }));
    // Reserved per primitive, as the OBJ loader does for the whole file (growth by doubling
    // faults in pages it never fills).
    mesh.triangles.reserve(tris.len());
    mesh.tri_material.reserve(tris.len());
    mesh.corner_uvs.reserve(tris.len());
    mesh.corner_normals.reserve(tris.len());
    for tri in tris {
        let tri = if mirrored { [tri[0], tri[2], tri[1]] } else { tri };
        mesh.triangles.push(tri.map(|i| i + base));
        mesh.tri_material.push(material);
        mesh.corner_uvs.push(uvs.as_ref().map(|uv| {
            tri.map(|i| {
                let raw = uv[i as usize];
                let t = uv_transform.map_or(raw, |x| x.apply(raw));
                // glTF's v runs down the image; the mesh keeps OBJ's v-up convention.
                Vec2::new(t[0], 1.0 - t[1])
            })
        }));
        mesh.corner_normals.push(normals.as_ref().map(|nr| {
            tri.map(|i| {
                (normal_matrix * DVec3::from(nr[i as usize].map(f64::from)))
                    .normalize_or_zero()
                    .as_vec3()
            })
        }));
    }
    Ok(())
}

/// Reads a buffer or image URI: a base64 `data:` URI, or a relative file that `refs` allows
/// (by default inside the model's folder, symbolic links resolved), a regular file of at most
/// `max_bytes`.
fn read_uri(
    model: &Path,
    dir: &Path,
    uri: &str,
    refs: &References,
    max_bytes: u64,
    inputs: &mut Vec<PathBuf>,
) -> Result<Vec<u8>, UriError> {
    if let Some(rest) = uri.strip_prefix("data:") {
        let (header, payload) = rest.split_once(',').ok_or(UriError::Malformed)?;
        if !header.ends_with(";base64") {
            return Err(UriError::NotBase64);
        }
        return base64_decode(payload).ok_or(UriError::BadBase64);
    }
    if uri.contains("://") {
        return Err(UriError::Remote { uri: uri.to_string() });
    }
    let decoded = percent_decode(uri);
    let rel = Path::new(&decoded);
    // Lexically first (a quick, clear message for `../` and absolute paths), then through
    // symbolic links by `refs`, which may widen the root or trust the data.
    let escapes = rel
        .components()
        .try_fold(0i32, |depth, c| {
            let d = match c {
                std::path::Component::Normal(_) => depth + 1,
                std::path::Component::ParentDir => depth - 1,
                std::path::Component::CurDir => depth,
                std::path::Component::RootDir | std::path::Component::Prefix(_) => -1,
            };
            (d >= 0).then_some(d)
        })
        .is_none();
    if escapes && *refs == References::MeshFolder {
        return Err(UriError::Escapes {
            uri: uri.to_string(),
            model: model.to_path_buf(),
        });
    }
    let full = refs.resolve(model, dir, rel).map_err(|source| UriError::Reference {
        uri: uri.to_string(),
        source,
    })?;
    let bytes = fsio::read_regular(&full, max_bytes).map_err(|source| UriError::Read {
        path: full.clone(),
        source,
    })?;
    inputs.push(full);
    Ok(bytes)
}

/// `%XX` escapes decoded (on bytes: the text around an escape may be any UTF-8).
fn percent_decode(s: &str) -> String {
    let bytes = s.as_bytes();
    let hex = |b: u8| (b as char).to_digit(16).map(|d| d as u8);
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            if let (Some(h), Some(l)) = (
                bytes.get(i + 1).copied().and_then(hex),
                bytes.get(i + 2).copied().and_then(hex),
            ) {
                out.push(h << 4 | l);
                i += 3;
                continue;
            }
        }
        out.push(bytes[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(s.len() * 3 / 4);
    let mut acc: u32 = 0;
    let mut bits = 0;
    for c in s.bytes() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' | b'-' => 62,
            b'/' | b'_' => 63,
            b'=' => break,
            b' ' | b'\n' | b'\r' | b'\t' => continue,
            _ => return None,
        };
        acc = (acc << 6) | v as u32;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The files gltf 1.4.1 panics on are refused by [`parse`] with what is wrong.
    #[test]
    fn files_the_gltf_crate_panics_on_are_refused_first() {
        let doc = |extra: &str| {
            format!(
                r#"{{"asset": {{"version": "2.0"}}, "buffers": [{{"byteLength": 36, "uri": "data:application/octet-stream;base64,{}"}}],
                    "bufferViews": [{{"buffer": 0, "byteLength": 36}}],
                    "accessors": [{{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]}}],
                    "meshes": [{{"primitives": [{{"attributes": {{"POSITION": 0}}}}]}}] {extra}}}"#,
                "A".repeat(48)
            )
        };
        assert!(parse(doc("").as_bytes()).is_ok());
        let e = |json: String| e_bytes(json.as_bytes());
        let missing = doc("").replace(r#""POSITION": 0"#, r#""POSITION": 2"#);
        assert_eq!(
            e(missing),
            "mesh 0 primitive 0: its POSITION attribute names accessor 2, but the file has 1 accessors"
        );
        // Images are checked when a material uses one: a file whose unused image is broken loads.
        for (image, problem) in [
            (r#"{}"#, "image 0 has neither a buffer view nor a URI"),
            (r#"{"bufferView": 0}"#, "image 0 has a buffer view but no MIME type"),
        ] {
            let g = parse(doc(&format!(r#", "images": [{image}]"#)).as_bytes()).unwrap();
            let first = g.document.images().next().unwrap();
            let e = image_source(&first, g.document.as_json()).map(|_| ()).unwrap_err();
            assert_eq!(e.to_string(), problem);
        }
        let mut glb = b"glTF".to_vec();
        glb.extend_from_slice(&2u32.to_le_bytes());
        glb.extend_from_slice(&4u32.to_le_bytes());
        glb.extend_from_slice(&[0; 16]);
        assert!(e_bytes(&glb).contains("length of 4 bytes"));
    }

    /// The error's message with its sources, as the command line prints it.
    fn e_bytes(b: &[u8]) -> String {
        crate::error::chain(&parse(b).unwrap_err())
    }

    #[test]
    fn base64_round_trip() {
        assert_eq!(base64_decode("aGVsbG8gd29ybGQ=").unwrap(), b"hello world");
        assert_eq!(base64_decode("AAEC").unwrap(), vec![0, 1, 2]);
        assert!(base64_decode("a*b").is_none());
    }

    #[test]
    fn uris_may_not_escape_the_model_folder() {
        let model = Path::new("/x/m.gltf");
        let refs = References::MeshFolder;
        for bad in ["../secret.bin", "a/../../b.bin", "/etc/passwd"] {
            let e = read_uri(model, Path::new("/x"), bad, &refs, 100, &mut Vec::new())
                .unwrap_err()
                .to_string();
            assert!(e.contains("escapes"), "{bad}: {e}");
        }
        assert!(
            read_uri(model, Path::new("/x"), "http://host/b.bin", &refs, 100, &mut Vec::new())
                .unwrap_err()
                .to_string()
                .contains("remote")
        );
        assert_eq!(percent_decode("a%20b.png"), "a b.png");
        // A multi-byte character right after '%' is not an escape (it sliced a char boundary).
        assert_eq!(percent_decode("%aé.bin"), "%aé.bin");
        assert_eq!(percent_decode("%é"), "%é");
        assert_eq!(percent_decode("x%4"), "x%4");
        assert_eq!(percent_decode("%C3%A9"), "é");
    }

    fn base64(bytes: &[u8]) -> String {
        const A: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
        let mut out = String::new();
        for c in bytes.chunks(3) {
            let n = (c[0] as u32) << 16 | (*c.get(1).unwrap_or(&0) as u32) << 8 | *c.get(2).unwrap_or(&0) as u32;
            for k in 0..4 {
                out.push(if k <= c.len() {
                    A[(n >> (18 - 6 * k) & 63) as usize] as char
                } else {
                    '='
                });
            }
        }
        out
    }

    /// A non-indexed triangle in a data-URI buffer, instanced by a scaled parent with a
    /// translated child and by a mirroring node: transforms compose parent·child, and the
    /// mirrored copy keeps outward winding.
    #[test]
    fn node_hierarchy_non_indexed_primitives_and_data_uris() {
        let tri: [f32; 9] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let bytes: Vec<u8> = tri.iter().flat_map(|v| v.to_le_bytes()).collect();
        let json = format!(
            r#"{{"asset": {{"version": "2.0"}}, "scene": 0, "scenes": [{{"nodes": [0, 2]}}],
            "nodes": [{{"scale": [2, 2, 2], "children": [1]}}, {{"translation": [1, 0, 0], "mesh": 0}},
                      {{"scale": [-1, 1, 1], "mesh": 0}}],
            "meshes": [{{"primitives": [{{"attributes": {{"POSITION": 0}}}}]}}],
            "accessors": [{{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                            "min": [0, 0, 0], "max": [1, 1, 0]}}],
            "bufferViews": [{{"buffer": 0, "byteLength": 36}}],
            "buffers": [{{"byteLength": 36, "uri": "data:application/octet-stream;base64,{}"}}]}}"#,
            base64(&bytes)
        );
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.gltf");
        std::fs::write(&p, json).unwrap();
        let m = load(&p, &References::MeshFolder).unwrap();
        assert_eq!(m.n_triangles(), 2);
        let tri_of = |t: usize| m.triangles[t].map(|i| m.positions[i as usize]);
        // The stack pops the mirroring node first; find each instance by its x range.
        let (a, b) = if tri_of(0)[1].x > 0.0 { (0, 1) } else { (1, 0) };
        assert_eq!(
            tri_of(a),
            [
                Vec3::new(2.0, 0.0, 0.0),
                Vec3::new(4.0, 0.0, 0.0),
                Vec3::new(2.0, 2.0, 0.0)
            ]
        );
        let n = |t: [Vec3; 3]| (t[1] - t[0]).cross(t[2] - t[0]).normalize();
        assert_eq!(n(tri_of(a)), Vec3::Z);
        assert_eq!(n(tri_of(b)), Vec3::Z, "the mirrored instance keeps its outward side");
        assert!(m.corner_uvs.iter().all(Option::is_none));
        assert_eq!(m.inputs, vec![p.clone()]);
    }

    #[test]
    fn texture_transform_matches_the_specification() {
        // Scale 2, then rotate 90°, then offset (0.5, 0): (1, 0) → (2, 0) → (0, -2) → (0.5, -2).
        let t = UvTransform::new([0.5, 0.0], std::f32::consts::FRAC_PI_2, [2.0, 2.0]);
        let p = t.apply([1.0, 0.0]);
        assert!((p[0] - 0.5).abs() < 1e-6 && (p[1] + 2.0).abs() < 1e-6, "{p:?}");
    }
}
