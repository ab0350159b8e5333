//! Writing the generated meshes: OBJ + MTL text, PNG textures, and GLB (glTF 2.0 binary) with
//! the node hierarchy, materials and an embedded texture.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder, RgbImage};
use serde_json::{json, Value};

use super::geometry::*;

/// What can go wrong encoding a generated file.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    #[error("cannot encode the PNG")]
    Png(#[source] image::ImageError),
    #[error("cannot encode the glTF JSON")]
    Json(#[source] serde_json::Error),
    #[error("the GLB would be over 4 GiB")]
    TooLarge,
    #[error("{part}: index {index} needs u32 indices")]
    WideIndex { part: String, index: u32 },
}

// ---------------------------------------------------------------------------------------------
// Writers.

macro_rules! out {
    ($s:expr, $($arg:tt)*) => { writeln!($s, $($arg)*).expect("formatting into a String cannot fail") };
}

/// OBJ with one `o`/`usemtl` block per part; positions are written in car space (local + origin).
pub(crate) fn obj_text(header: &str, mtllib: &str, parts: &[Part], materials: &[&str]) -> String {
    let mut s = String::new();
    out!(s, "# {header}");
    out!(s, "mtllib {mtllib}");
    let (mut vo, mut to, mut no) = (1u32, 1u32, 1u32);
    for part in parts {
        let m = &part.mesh;
        out!(s, "o {}", part.name);
        for p in &m.positions {
            let w = *p + part.origin;
            out!(s, "v {:.6} {:.6} {:.6}", w.x, w.y, w.z);
        }
        for t in &m.uvs {
            out!(s, "vt {:.6} {:.6}", t.x, 1.0 - t.y);
        }
        for n in &m.normals {
            out!(s, "vn {:.6} {:.6} {:.6}", n.x, n.y, n.z);
        }
        out!(s, "usemtl {}", materials[part.material]);
        for face in &m.faces {
            s.push('f');
            for c in face {
                match (c.t != NONE, c.n != NONE) {
                    (true, true) => write!(s, " {}/{}/{}", vo + c.p, to + c.t, no + c.n),
                    (true, false) => write!(s, " {}/{}", vo + c.p, to + c.t),
                    (false, true) => write!(s, " {}//{}", vo + c.p, no + c.n),
                    (false, false) => write!(s, " {}", vo + c.p),
                }
                .expect("formatting into a String cannot fail");
            }
            s.push('\n');
        }
        vo += m.positions.len() as u32;
        to += m.uvs.len() as u32;
        no += m.normals.len() as u32;
    }
    s
}

pub(crate) fn mtl_text(header: &str, materials: &[(&str, [f32; 3], Option<String>)]) -> String {
    let mut s = String::new();
    out!(s, "# {header}");
    for (name, kd, map) in materials {
        out!(s, "\nnewmtl {name}");
        out!(s, "Ka 0.000000 0.000000 0.000000");
        out!(s, "Kd {:.6} {:.6} {:.6}", kd[0], kd[1], kd[2]);
        out!(s, "Ks 0.000000 0.000000 0.000000");
        out!(s, "d 1.000000");
        out!(s, "illum 1");
        if let Some(map) = map {
            out!(s, "map_Kd {map}");
        }
    }
    s
}

pub(crate) fn encode_png(img: &RgbImage) -> Result<Vec<u8>, EncodeError> {
    let mut buf = Vec::new();
    // Fixed settings: the bytes depend only on the pixels and the pinned png crate.
    PngEncoder::new_with_quality(&mut buf, CompressionType::Default, FilterType::Adaptive)
        .write_image(img.as_raw(), img.width(), img.height(), ExtendedColorType::Rgb8)
        .map_err(EncodeError::Png)?;
    Ok(buf)
}

pub(crate) const CLAMP_TO_EDGE: u32 = 33071;
pub(crate) const REPEAT: u32 = 10497;
pub(crate) const LINEAR: u32 = 9729;

pub(crate) struct GlbDesc<'a> {
    pub(crate) name: &'a str,
    pub(crate) parts: &'a [Part],
    pub(crate) materials: &'a [&'a str],
    pub(crate) png: &'a [u8],
    pub(crate) wrap: u32,
    pub(crate) root_translation: [f32; 3],
    pub(crate) root_rotation: [f32; 4],
    pub(crate) root_scale: [f32; 3],
    pub(crate) wide_indices: bool,
}

/// glTF vertex streams: one vertex per distinct (position, uv, normal) corner.
#[derive(Debug, PartialEq)]
pub(crate) struct GlbPrimitive {
    pub(crate) positions: Vec<[f32; 3]>,
    pub(crate) normals: Vec<[f32; 3]>,
    pub(crate) uvs: Vec<[f32; 2]>,
    pub(crate) indices: Vec<u32>,
}

pub(crate) fn glb_primitive(mesh: &Mesh) -> GlbPrimitive {
    let mut prim = GlbPrimitive {
        positions: Vec::new(),
        normals: Vec::new(),
        uvs: Vec::new(),
        indices: Vec::new(),
    };
    let mut seen: BTreeMap<Corner, u32> = BTreeMap::new();
    for face in &mesh.faces {
        let idx: Vec<u32> = face
            .iter()
            .map(|c| {
                *seen.entry(*c).or_insert_with(|| {
                    prim.positions.push(mesh.positions[c.p as usize].to_array());
                    prim.normals.push(
                        mesh.normals
                            .get(c.n as usize)
                            .expect("GLB meshes carry normals")
                            .to_array(),
                    );
                    prim.uvs
                        .push(mesh.uvs.get(c.t as usize).expect("GLB meshes carry UVs").to_array());
                    (prim.positions.len() - 1) as u32
                })
            })
            .collect();
        // Same fan split as the loaders use for OBJ quads.
        for k in 1..idx.len() - 1 {
            prim.indices.extend([idx[0], idx[k], idx[k + 1]]);
        }
    }
    prim
}

/// The GLB binary chunk under construction, with its bufferViews and accessors.
pub(crate) struct BinChunk {
    pub(crate) data: Vec<u8>,
    pub(crate) views: Vec<Value>,
    pub(crate) accessors: Vec<Value>,
}

impl BinChunk {
    pub(crate) fn view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        // glTF requires accessor data aligned to its component size; 4 covers every type used.
        while self.data.len() % 4 != 0 {
            self.data.push(0);
        }
        let mut view = json!({ "buffer": 0, "byteOffset": self.data.len(), "byteLength": bytes.len() });
        if let Some(target) = target {
            view["target"] = json!(target);
        }
        self.data.extend_from_slice(bytes);
        self.views.push(view);
        self.views.len() - 1
    }
    pub(crate) fn accessor(&mut self, view: usize, component: u32, count: usize, kind: &str) -> usize {
        self.accessors
            .push(json!({ "bufferView": view, "componentType": component, "count": count, "type": kind }));
        self.accessors.len() - 1
    }
    pub(crate) fn floats<const N: usize>(&mut self, data: &[[f32; N]], kind: &str) -> usize {
        let bytes: Vec<u8> = data.iter().flatten().flat_map(|f| f.to_le_bytes()).collect();
        let view = self.view(&bytes, Some(34962));
        self.accessor(view, 5126, data.len(), kind)
    }
}

pub(crate) fn glb_bytes(d: &GlbDesc) -> Result<Vec<u8>, EncodeError> {
    let mut bin = BinChunk {
        data: Vec::new(),
        views: Vec::new(),
        accessors: Vec::new(),
    };
    // Parts with bit-identical local geometry (the four wheels) share one glTF mesh.
    let mut unique: Vec<(GlbPrimitive, usize)> = Vec::new();
    let mut mesh_of_part = Vec::new();
    for part in d.parts {
        let prim = glb_primitive(&part.mesh);
        let found = unique.iter().position(|(p, m)| *p == prim && *m == part.material);
        mesh_of_part.push(found.unwrap_or_else(|| {
            unique.push((prim, part.material));
            unique.len() - 1
        }));
    }
    let mut meshes = Vec::new();
    for (k, (prim, material)) in unique.iter().enumerate() {
        let name = &d.parts[mesh_of_part
            .iter()
            .position(|&m| m == k)
            .expect("every mesh has a part")]
        .name;
        let pos = bin.floats(&prim.positions, "VEC3");
        let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
        for p in &prim.positions {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        bin.accessors[pos]["min"] = json!(lo);
        bin.accessors[pos]["max"] = json!(hi);
        let nrm = bin.floats(&prim.normals, "VEC3");
        let uv = bin.floats(&prim.uvs, "VEC2");
        let (bytes, component): (Vec<u8>, u32) = if d.wide_indices {
            (prim.indices.iter().flat_map(|i| i.to_le_bytes()).collect(), 5125)
        } else {
            let narrow = |&i: &u32| {
                u16::try_from(i)
                    .map(u16::to_le_bytes)
                    .map_err(|_| EncodeError::WideIndex {
                        part: name.to_string(),
                        index: i,
                    })
            };
            (
                prim.indices.iter().map(narrow).collect::<Result<Vec<_>, _>>()?.concat(),
                5123,
            )
        };
        let view = bin.view(&bytes, Some(34963));
        let idx = bin.accessor(view, component, prim.indices.len(), "SCALAR");
        meshes.push(json!({
            "name": name,
            "primitives": [{
                "attributes": { "POSITION": pos, "NORMAL": nrm, "TEXCOORD_0": uv },
                "indices": idx, "material": material, "mode": 4
            }]
        }));
    }
    let image_view = bin.view(d.png, None);
    while bin.data.len() % 4 != 0 {
        bin.data.push(0);
    }

    let mut nodes = vec![json!({
        "name": d.name,
        "translation": d.root_translation, "rotation": d.root_rotation, "scale": d.root_scale,
        "children": (1..=d.parts.len()).collect::<Vec<_>>()
    })];
    for (part, mesh) in d.parts.iter().zip(&mesh_of_part) {
        nodes.push(json!({ "name": part.name, "mesh": mesh, "translation": part.origin.to_array() }));
    }
    let materials: Vec<Value> = d
        .materials
        .iter()
        .map(|name| {
            json!({ "name": name, "pbrMetallicRoughness": {
                "baseColorTexture": { "index": 0 }, "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                "metallicFactor": 0.0, "roughnessFactor": 0.8 } })
        })
        .collect();
    let doc = json!({
        "asset": { "version": "2.0", "generator": "mesh2nerf datagen" },
        "scene": 0,
        "scenes": [{ "name": d.name, "nodes": [0] }],
        "nodes": nodes,
        "meshes": meshes,
        "materials": materials,
        "textures": [{ "sampler": 0, "source": 0 }],
        "samplers": [{ "magFilter": LINEAR, "minFilter": LINEAR, "wrapS": d.wrap, "wrapT": d.wrap }],
        "images": [{ "bufferView": image_view, "mimeType": "image/png" }],
        "buffers": [{ "byteLength": bin.data.len() }],
        "bufferViews": bin.views,
        "accessors": bin.accessors,
    });
    let mut json_chunk = serde_json::to_vec(&doc).map_err(EncodeError::Json)?;
    while json_chunk.len() % 4 != 0 {
        json_chunk.push(b' ');
    }
    let total = u32::try_from(12 + 8 + json_chunk.len() + 8 + bin.data.len()).map_err(|_| EncodeError::TooLarge)?;
    let mut out = Vec::with_capacity(total as usize);
    for word in [0x4654_6C67, 2, total, json_chunk.len() as u32, 0x4E4F_534A] {
        out.extend_from_slice(&u32::to_le_bytes(word));
    }
    out.extend_from_slice(&json_chunk);
    out.extend_from_slice(&(bin.data.len() as u32).to_le_bytes());
    out.extend_from_slice(&0x004E_4942u32.to_le_bytes());
    out.extend_from_slice(&bin.data);
    Ok(out)
}
