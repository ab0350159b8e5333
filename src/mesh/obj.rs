//! Wavefront OBJ + MTL loading through tobj: polygons fan-triangulated, per-face materials,
//! `Kd` × `map_Kd` colour, file normals and UVs kept per corner.

use std::cell::RefCell;
use std::collections::HashMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use super::{
    decode_texture, MapKdError, Material, Mesh, MeshError, MtlError, Texture, TextureError, Wrap, MAX_TRIANGLES,
};
use crate::fsio::{self, References};
use crate::geom::{Vec2, Vec3};

/// tobj 4.0.5 panics on a colour line (`Ka`, `Kd`, `Ks` or `Ke`) with fewer than three numbers,
/// such as `Ks 0.5 0` (found by fuzzing, tests/fuzz-regressions/obj/). The MTL format lets one
/// number stand for all three (`Kd 0.8` is grey), so such a line is written out in full before
/// tobj reads it; a line with none or two is refused, by its number. Lines are split as tobj
/// splits them.
fn complete_mtl_colours(bytes: &[u8]) -> Result<std::borrow::Cow<'_, [u8]>, MtlError> {
    let mut out: Option<Vec<u8>> = None;
    for (i, line) in bytes.split(|&b| b == b'\n').enumerate() {
        let text = String::from_utf8_lossy(line);
        let mut words = text.split_whitespace();
        let mut rewritten = None;
        if let Some(key @ ("Ka" | "Kd" | "Ks" | "Ke")) = words.next() {
            let values: Vec<&str> = words.take(3).collect();
            match values.len() {
                3 => {}
                1 => rewritten = Some(format!("{key} {0} {0} {0}", values[0])),
                n => {
                    return Err(MtlError::ShortColour {
                        line: i + 1,
                        key: key.to_string(),
                        values: n,
                    })
                }
            }
        }
        match (rewritten, &mut out) {
            (Some(full), _) => {
                // The lines before this one, copied once.
                let buf = out.get_or_insert_with(|| {
                    let start = line.as_ptr() as usize - bytes.as_ptr() as usize;
                    bytes[..start].to_vec()
                });
                buf.extend_from_slice(full.as_bytes());
                buf.push(b'\n');
            }
            (None, Some(buf)) => {
                buf.extend_from_slice(line);
                buf.push(b'\n');
            }
            (None, None) => {}
        }
    }
    Ok(match out {
        Some(mut buf) => {
            // split() saw a last, possibly empty, piece after the final newline: no newline of
            // its own was in the input.
            buf.pop();
            std::borrow::Cow::Owned(buf)
        }
        None => std::borrow::Cow::Borrowed(bytes),
    })
}

/// tobj 4.0.5 multiplies a face's texture-coordinate and normal indices unchecked (`vt * 2 + 1`),
/// and a relative index (`-k`) reaching before the first element wraps to about 2^64: a release
/// build then reads some other coordinate without a word, a checked build panics (found by
/// fuzzing, tests/fuzz-regressions/obj/). Refused here, with the line: a relative index past the
/// elements declared so far, or an index larger than the file's length in bytes (which can name
/// nothing).
fn check_face_indices(bytes: &[u8]) -> Result<(), (usize, i128)> {
    let limit = bytes.len() as u128;
    // Positions, texture coordinates and normals declared so far.
    let mut counts = [0u128; 3];
    for (i, line) in bytes.split(|&b| b == b'\n').enumerate() {
        let text = String::from_utf8_lossy(line);
        let mut words = text.split_whitespace();
        match words.next() {
            Some("v") => counts[0] += 1,
            Some("vt") => counts[1] += 1,
            Some("vn") => counts[2] += 1,
            Some("f") => {
                for word in words {
                    for (kind, part) in word.split('/').take(3).enumerate() {
                        let Ok(index) = part.parse::<i128>() else { continue };
                        if index.unsigned_abs() > limit || (index < 0 && index.unsigned_abs() > counts[kind]) {
                            return Err((i + 1, index));
                        }
                    }
                }
            }
            _ => {}
        }
    }
    Ok(())
}

pub(super) fn load(path: &Path, refs: &References) -> Result<Mesh, MeshError> {
    let dir = path.parent().unwrap_or(Path::new("")).to_path_buf();
    let bytes = fsio::read_regular(path, fsio::MAX_MESH_BYTES).map_err(|source| MeshError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    check_face_indices(&bytes).map_err(|(line, index)| MeshError::Invalid {
        path: path.to_path_buf(),
        message: format!("line {line}: face index {index} names no element declared before it"),
    })?;
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
        ..Default::default()
    };
    // tobj reports a failed material library without its name: remember what was asked for.
    let mtl_files: RefCell<Vec<(PathBuf, Option<MtlError>)>> = RefCell::new(Vec::new());
    let (models, materials) = tobj::load_obj_buf(&mut BufReader::new(bytes.as_slice()), &options, |mtl_path| {
        let (full, read) = match refs.resolve(path, &dir, mtl_path) {
            Ok(full) => {
                let read = fsio::read_regular(&full, fsio::MAX_JSON_BYTES).map_err(MtlError::from);
                (full, read)
            }
            Err(e) => (dir.join(mtl_path), Err(e.into())),
        };
        let (result, problem) = match read {
            Ok(bytes) => match complete_mtl_colours(&bytes) {
                Ok(bytes) => {
                    let r = tobj::load_mtl_buf(&mut bytes.as_ref());
                    let problem = r.as_ref().err().map(|e| MtlError::Parse(e.clone()));
                    (r, problem)
                }
                Err(e) => (Err(tobj::LoadError::MaterialParseError), Some(e)),
            },
            Err(e) => (Err(tobj::LoadError::OpenFileFailed), Some(e)),
        };
        mtl_files.borrow_mut().push((full, problem));
        result
    })
    .map_err(|source| MeshError::Obj {
        path: path.to_path_buf(),
        what: "",
        source,
    })?;
    let mut mtl_files = mtl_files.into_inner();
    if let Some(i) = mtl_files.iter().position(|(_, p)| p.is_some()) {
        let (mtl, problem) = mtl_files.swap_remove(i);
        return Err(MeshError::Mtl {
            path: path.to_path_buf(),
            mtl,
            source: problem.expect("found above"),
        });
    }
    let obj_materials = materials.map_err(|source| MeshError::Obj {
        path: path.to_path_buf(),
        what: " (its materials)",
        source,
    })?;
    // Textures are named relative to the MTL file that names them (usually beside the OBJ).
    let tex_dir = mtl_files
        .first()
        .and_then(|(p, _)| p.parent().map(Path::to_path_buf))
        .unwrap_or(dir.clone());

    let mut textures: Vec<Texture> = Vec::new();
    let mut texture_index: HashMap<PathBuf, usize> = HashMap::new();
    let mut texture_paths: Vec<PathBuf> = Vec::new();
    let mut materials = Vec::with_capacity(obj_materials.len() + 1);
    for m in &obj_materials {
        let texture = match &m.diffuse_texture {
            Some(spec) => {
                let file = texture_file_name(spec).map_err(|source| MeshError::Texture {
                    path: path.to_path_buf(),
                    texture: spec.clone(),
                    source: TextureError::Options {
                        material: m.name.clone(),
                        source,
                    },
                })?;
                let tex_path = tex_dir.join(&file);
                let index = match texture_index.get(&tex_path) {
                    Some(&i) => i,
                    None => {
                        let texture_error = |source: TextureError| MeshError::Texture {
                            path: path.to_path_buf(),
                            texture: tex_path.display().to_string(),
                            source,
                        };
                        refs.resolve(path, &tex_dir, Path::new(&file))
                            .map_err(|e| texture_error(e.into()))?;
                        let bytes = fsio::read_regular(&tex_path, fsio::MAX_IMAGE_FILE_BYTES).map_err(|source| {
                            texture_error(TextureError::Read {
                                material: m.name.clone(),
                                source,
                            })
                        })?;
                        let tex = decode_texture(&bytes, &tex_path.display().to_string()).map_err(texture_error)?;
                        textures.push(tex);
                        texture_paths.push(tex_path.clone());
                        texture_index.insert(tex_path, textures.len() - 1);
                        textures.len() - 1
                    }
                };
                Some(index)
            }
            None => None,
        };
        let kd = m.diffuse.unwrap_or([1.0; 3]);
        materials.push(Material {
            name: m.name.clone(),
            base_color: Vec3::from(kd),
            texture,
            wrap_s: Wrap::Repeat,
            wrap_t: Wrap::Repeat,
        });
    }
    // Faces without `usemtl` get a white default material.
    let default_material = materials.len() as u32;
    materials.push(Material::plain("default", Vec3::ONE));

    let inputs = std::iter::once(path.to_path_buf())
        .chain(mtl_files.iter().map(|(p, _)| p.clone()))
        .chain(texture_paths)
        .collect();
    let mut mesh = Mesh::with_materials(path, materials, textures, inputs);
    // Sized up front: growing by doubling copies each array and leaves up to half of it unused
    // (on a 1.1M-triangle OBJ the bake's peak RSS fell from 453-467 to 416-427 MB).
    let n_triangles: usize = models.iter().map(|m| m.mesh.indices.len() / 3).sum();
    if n_triangles > MAX_TRIANGLES {
        return Err(MeshError::Invalid {
            path: path.to_path_buf(),
            message: format!("the mesh has {n_triangles} triangles, more than the {MAX_TRIANGLES} a mesh may have"),
        });
    }
    mesh.positions
        .reserve_exact(models.iter().map(|m| m.mesh.positions.len() / 3).sum());
    mesh.triangles.reserve_exact(n_triangles);
    mesh.tri_material.reserve_exact(n_triangles);
    mesh.corner_uvs.reserve_exact(n_triangles);
    mesh.corner_normals.reserve_exact(n_triangles);
    for model in &models {
        let m = &model.mesh;
        let base = mesh.positions.len() as u32;
        let n_pos = m.positions.len() / 3;
        mesh.positions
            .extend(m.positions.chunks_exact(3).map(|p| Vec3::new(p[0], p[1], p[2])));
        let material = match m.material_id {
            Some(id) if id < obj_materials.len() => id as u32,
            Some(id) => {
                return Err(MeshError::Invalid {
                    path: path.to_path_buf(),
                    message: format!("object {} uses material #{id}, which no MTL file defines", model.name),
                })
            }
            None => default_material,
        };
        let has_uv = !m.texcoord_indices.is_empty() && m.texcoord_indices.len() == m.indices.len();
        let has_normals = !m.normal_indices.is_empty() && m.normal_indices.len() == m.indices.len();
        let n_uv = m.texcoords.len() / 2;
        let n_normals = m.normals.len() / 3;
        for (f, corners) in m.indices.chunks_exact(3).enumerate() {
            if let Some(&i) = corners.iter().find(|&&i| i as usize >= n_pos) {
                return Err(MeshError::Invalid {
                    path: path.to_path_buf(),
                    message: format!("object {}: face {f} refers to vertex {i} of {n_pos}", model.name),
                });
            }
            mesh.triangles
                .push([corners[0] + base, corners[1] + base, corners[2] + base]);
            mesh.tri_material.push(material);
            let uv = has_uv.then(|| {
                let ti = &m.texcoord_indices[3 * f..3 * f + 3];
                ti.iter().all(|&i| (i as usize) < n_uv).then(|| {
                    [0, 1, 2].map(|k| {
                        let i = ti[k] as usize;
                        Vec2::new(m.texcoords[2 * i], m.texcoords[2 * i + 1])
                    })
                })
            });
            mesh.corner_uvs.push(uv.flatten());
            let normals = has_normals.then(|| {
                let ni = &m.normal_indices[3 * f..3 * f + 3];
                ni.iter().all(|&i| (i as usize) < n_normals).then(|| {
                    [0, 1, 2].map(|k| {
                        let i = ni[k] as usize;
                        Vec3::new(m.normals[3 * i], m.normals[3 * i + 1], m.normals[3 * i + 2]).normalize_or_zero()
                    })
                })
            });
            mesh.corner_normals.push(normals.flatten());
        }
    }
    Ok(mesh)
}

/// `map_Kd` may carry options before the file name (`-bm 1.0 tex.png`, `-s 1 1 1 tex.png`;
/// the MTL specification's list): they are skipped with their arguments, and the rest of the line
/// is the file name, spaces included (`-bm 1 my tex.png` names `my tex.png`). An unknown option
/// is an error rather than a guess. Windows separators are accepted.
fn texture_file_name(spec: &str) -> Result<String, MapKdError> {
    /// The first whitespace-separated token of `s` and what follows it (leading space removed).
    fn token(s: &str) -> (&str, &str) {
        let end = s.find(char::is_whitespace).unwrap_or(s.len());
        (&s[..end], s[end..].trim_start())
    }
    let mut rest = spec.trim();
    while rest.starts_with('-') {
        let (option, mut after) = token(rest);
        // (least, most) arguments; -o, -s and -t take one to three numbers.
        let (least, most) = match option {
            "-blendu" | "-blendv" | "-cc" | "-clamp" | "-boost" | "-bm" | "-texres" | "-imfchan" | "-type" => (1, 1),
            "-mm" => (2, 2),
            "-o" | "-s" | "-t" => (1, 3),
            other => return Err(MapKdError::Unknown(other.to_string())),
        };
        for k in 0..most {
            let (arg, next) = token(after);
            if k >= least && arg.parse::<f32>().is_err() {
                break;
            }
            if arg.is_empty() {
                return Err(MapKdError::MissingArgument(option.to_string()));
            }
            after = next;
        }
        rest = after;
    }
    if rest.is_empty() {
        return Err(MapKdError::NoFile);
    }
    Ok(rest.replace('\\', "/"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The two inputs tobj 4.0.5 panics on (or, in a release build, misreads) are completed
    /// where the format allows it, else refused by line; valid files pass unchanged.
    #[test]
    fn short_colours_and_out_of_range_relative_indices_are_refused_by_line() {
        let full = b"newmtl m\nKd 1 1 1\nKs 0.5 0.5 0.5\nNs 10\n";
        assert!(matches!(
            complete_mtl_colours(full).unwrap(),
            std::borrow::Cow::Borrowed(_)
        ));
        // One number stands for all three, as the MTL format has it; the other lines are kept.
        let grey = complete_mtl_colours(b"newmtl m\nKd 0.8\nNs 10\nKa 0.1").unwrap();
        assert_eq!(&*grey, b"newmtl m\nKd 0.8 0.8 0.8\nNs 10\nKa 0.1 0.1 0.1");
        let m = tobj::load_mtl_buf(&mut grey.as_ref()).unwrap().0;
        assert_eq!(m[0].diffuse, Some([0.8; 3]));
        let e = complete_mtl_colours(b"newmtl m\n  Ks 0.5 0\r\n")
            .unwrap_err()
            .to_string();
        assert_eq!(e, "line 2: Ks has 2 of its three numbers");
        let e = complete_mtl_colours(b"newmtl m\nKe\n").unwrap_err().to_string();
        assert_eq!(e, "line 2: Ke has 0 of its three numbers");
        let ok = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf -3/-1 -2/-1 -1/-1\nf 1//1 2 3\n";
        assert_eq!(check_face_indices(ok), Ok(()));
        assert_eq!(
            check_face_indices(b"v 0 0 0\nv 1 0 0\nvt 0 0\nf 1/-2 2/1 1/1\n"),
            Err((4, -2))
        );
        assert_eq!(check_face_indices(b"v 0 0 0\nf 1 -2 1\n"), Err((2, -2)));
        assert_eq!(
            check_face_indices(b"v 0 0 0\nf 1 2 9223372036854775807\n"),
            Err((2, 9223372036854775807))
        );
    }

    #[test]
    fn texture_options_are_stripped() {
        let name = |s: &str| texture_file_name(s).unwrap();
        assert_eq!(name("Textures/colormap.png"), "Textures/colormap.png");
        assert_eq!(name("-bm 1.000000 textures/a.exr"), "textures/a.exr");
        assert_eq!(name("tex\\b.png"), "tex/b.png");
        // A name with spaces keeps them, after options of every arity.
        assert_eq!(name("-bm 1 my tex.png"), "my tex.png");
        assert_eq!(name("-s 1 1 1 -o 0.5 a b.png"), "a b.png");
        assert_eq!(name("-s 2 -clamp on -mm 0 1 x.png"), "x.png");
        assert_eq!(name("my tex.png"), "my tex.png");
        for bad in ["-bm", "-zz 1 tex.png", "-bm 1"] {
            assert!(texture_file_name(bad).is_err(), "{bad}");
        }
    }
}
