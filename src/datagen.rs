//! Procedural default dataset: a seeded family of low-poly cars plus a few textured primitives,
//! written as OBJ+MTL+PNG and as GLB (glTF 2.0 binary) without any asset from outside the repository.
//!
//! Conventions: Y up, right-handed, cars face +Z (so the car's left side is +X), wheels touch y = 0.
//! Every part is a closed mesh wound counter-clockwise seen from outside. UVs are kept in image
//! convention internally (v = 0 is the top row, as in glTF); the OBJ writer flips v on output.
//! Only IEEE basic operations are used on floats (no libm `sin`/`cos`), so output bytes match on
//! every machine.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use glam::{Vec2, Vec3};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder, Rgb, RgbImage};
use serde_json::{json, Value};

/// Version of the generator; bump when output bytes change.
pub const GENERATOR_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum DatagenError {
    #[error("cannot write {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot encode {path}: {message}")]
    Encode { path: PathBuf, message: String },
    #[error("--n-cars {n} is more than the {most} cars a dataset may have")]
    TooManyCars { n: usize, most: usize },
}

/// One file written by [`generate`].
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct GeneratedFile {
    /// Relative to `out_dir`, with '/' separators.
    pub rel_path: String,
}

/// What to generate. Car `k` depends only on `(seed, k)`, so raising `n_cars` keeps earlier cars.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DatasetSpec {
    pub seed: u64,
    pub n_cars: usize,
}

impl DatasetSpec {
    /// The most cars one dataset holds (the embedded dataset has four; 10^8 aborted on allocation).
    pub const MAX_CARS: usize = 10_000;

    /// The spec, if its sizes are ones [`generate`] can write.
    pub fn check(self) -> Result<DatasetSpec, DatagenError> {
        if self.n_cars > Self::MAX_CARS {
            return Err(DatagenError::TooManyCars {
                n: self.n_cars,
                most: Self::MAX_CARS,
            });
        }
        Ok(self)
    }
}

impl Default for DatasetSpec {
    fn default() -> Self {
        Self { seed: 2024, n_cars: 4 }
    }
}

/// Writes the dataset under out_dir, atomically per file (write to a temporary name in the same
/// folder, then rename). Returns every file written, sorted by rel_path. Output bytes are a pure
/// function of the spec.
pub fn generate(out_dir: &Path, spec: &DatasetSpec) -> Result<Vec<GeneratedFile>, DatagenError> {
    let mut files = dataset_files(out_dir, spec)?;
    files.sort_by(|a, b| a.0.cmp(&b.0));
    let mut written = Vec::with_capacity(files.len());
    for (rel_path, bytes) in files {
        write_atomic(out_dir, &rel_path, &bytes)?;
        written.push(GeneratedFile { rel_path });
    }
    Ok(written)
}

/// The generated files under `dir` that differ from what [`generate`] writes there (read only,
/// nothing written). A missing file is no difference: the next bake writes it.
pub fn modified_files(dir: &Path, spec: &DatasetSpec) -> Result<Vec<PathBuf>, DatagenError> {
    let mut modified = Vec::new();
    for (rel, bytes) in dataset_files(dir, spec)? {
        let mut path = dir.to_path_buf();
        path.extend(rel.split('/'));
        match crate::fsio::read_regular(&path, crate::fsio::MAX_MESH_BYTES) {
            Ok(on_disk) if on_disk == bytes => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            _ => modified.push(path),
        }
    }
    Ok(modified)
}

/// A scratch copy of the dataset in the system's temporary folder, removed when dropped: for a
/// check that must read the generated files without writing into the dataset's own folder.
pub struct Scratch {
    pub dir: PathBuf,
}

impl Scratch {
    pub fn generate(spec: &DatasetSpec) -> Result<Scratch, DatagenError> {
        let dir = std::env::temp_dir().join(format!("mesh2nerf-datagen-{}-{}", std::process::id(), spec.seed));
        let scratch = Scratch { dir };
        generate(&scratch.dir, spec)?;
        Ok(scratch)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Every output file as (rel_path, bytes), built in memory before anything touches the disk
/// (`out_dir` only names files in messages): what [`generate`] writes, for a check that must
/// not write.
pub fn dataset_files(out_dir: &Path, spec: &DatasetSpec) -> Result<Vec<(String, Vec<u8>)>, DatagenError> {
    let encode_err = |rel: &str, message: String| DatagenError::Encode {
        path: out_dir.join(rel),
        message,
    };
    let mut files = Vec::new();
    for index in 0..spec.n_cars {
        let params = car_params(spec.seed, index);
        let parts = build_car(&params);
        let stem = format!("car_{index:03}");
        let png_rel = format!("cars/{stem}_palette.png");
        let png = encode_png(&palette_image(&params)).map_err(|m| encode_err(&png_rel, m))?;
        if index % 2 == 0 {
            let header = format!("mesh2nerf datagen v{GENERATOR_VERSION} seed {} car {index}", spec.seed);
            let mtl = mtl_text(
                &header,
                &CAR_MATERIALS.map(|name| (name, [1.0; 3], Some(format!("{stem}_palette.png")))),
            );
            let obj = obj_text(&header, &format!("{stem}.mtl"), &parts, &CAR_MATERIALS);
            files.push((format!("cars/{stem}.obj"), obj.into_bytes()));
            files.push((format!("cars/{stem}.mtl"), mtl.into_bytes()));
            files.push((png_rel, png));
        } else {
            let glb_rel = format!("cars/{stem}.glb");
            let desc = GlbDesc {
                name: &stem,
                parts: &parts,
                materials: &CAR_MATERIALS,
                png: &png,
                wrap: CLAMP_TO_EDGE,
                // Non-identity root so loaders must compose the node hierarchy.
                root_translation: [0.0, 0.1, 0.0],
                root_rotation: [0.0, 0.0, 0.0, 1.0],
                root_scale: [0.5, 0.5, 0.5],
                wide_indices: false,
            };
            files.push((glb_rel.clone(), glb_bytes(&desc).map_err(|m| encode_err(&glb_rel, m))?));
        }
    }

    let header = format!("mesh2nerf datagen v{GENERATOR_VERSION} primitive");
    let cube_png_rel = "primitives/checker_cube.png";
    let cube_png = encode_png(&checker_image()).map_err(|m| encode_err(cube_png_rel, m))?;
    let cube_mtl = [("checker", [1.0; 3], Some("checker_cube.png".to_string()))];
    files.push((
        "primitives/checker_cube.obj".into(),
        obj_text(&header, "checker_cube.mtl", &[checker_cube()], &["checker"]).into_bytes(),
    ));
    files.push((
        "primitives/checker_cube.mtl".into(),
        mtl_text(&header, &cube_mtl).into_bytes(),
    ));
    files.push((cube_png_rel.into(), cube_png));

    let torus_mtl = [("torus", [0.8, 0.45, 0.1], None)];
    files.push((
        "primitives/plain_torus.obj".into(),
        obj_text(&header, "plain_torus.mtl", &[plain_torus()], &["torus"]).into_bytes(),
    ));
    files.push((
        "primitives/plain_torus.mtl".into(),
        mtl_text(&header, &torus_mtl).into_bytes(),
    ));

    let sphere_rel = "primitives/uv_sphere.glb";
    let sphere_png = encode_png(&stripe_image()).map_err(|m| encode_err(sphere_rel, m))?;
    let half_sqrt2 = std::f32::consts::FRAC_1_SQRT_2;
    let desc = GlbDesc {
        name: "uv_sphere",
        parts: &[uv_sphere()],
        materials: &["sphere"],
        png: &sphere_png,
        wrap: REPEAT,
        root_translation: [0.1, 0.0, -0.2],
        root_rotation: [0.0, half_sqrt2, 0.0, half_sqrt2], // 90 degrees about +Y
        root_scale: [0.75, 0.75, 0.75],
        wide_indices: true, // cars use u16 indices, so the sphere exercises u32
    };
    files.push((
        sphere_rel.into(),
        glb_bytes(&desc).map_err(|m| encode_err(sphere_rel, m))?,
    ));
    Ok(files)
}

fn write_atomic(out_dir: &Path, rel_path: &str, bytes: &[u8]) -> Result<(), DatagenError> {
    let mut path = out_dir.to_path_buf();
    path.extend(rel_path.split('/'));
    let dir = path.parent().expect("a joined relative path has a parent folder");
    std::fs::create_dir_all(dir).map_err(|source| DatagenError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    crate::dataset::files::write_atomic(&path, bytes).map_err(|source| DatagenError::Io { path, source })
}

// ---------------------------------------------------------------------------------------------
// Deterministic numerics.

/// splitmix64: tiny, seedable, and identical everywhere (unlike any std RNG, which we don't have).
struct SplitMix64(u64);

fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.0)
    }
    /// Uniform in [0, 1); 24 bits so the conversion to f32 is exact.
    fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u32 << 24) as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }
}

/// (sin, cos) of `turns` full turns. libm's sin/cos are not correctly rounded and differ between
/// platforms, so this uses range reduction plus Taylor series in f64 (only +, *, /, floor).
fn sin_cos_turns(turns: f64) -> (f32, f32) {
    let t = turns - turns.floor();
    let quadrant = (t * 4.0 + 0.5).floor();
    let x = (t - quadrant * 0.25) * std::f64::consts::TAU; // |x| <= pi/4
    let x2 = x * x;
    let (mut s, mut c) = (1.0f64, 1.0f64);
    for n in (1..=9).rev() {
        let n = n as f64;
        s = 1.0 - x2 / ((2.0 * n) * (2.0 * n + 1.0)) * s;
        c = 1.0 - x2 / ((2.0 * n - 1.0) * (2.0 * n)) * c;
    }
    let (s, c) = (x * s, c);
    let (s, c) = match quadrant as i64 % 4 {
        0 => (s, c),
        1 => (c, -s),
        2 => (-s, -c),
        _ => (-c, s),
    };
    (s as f32, c as f32)
}

// ---------------------------------------------------------------------------------------------
// In-memory meshes.

const NONE: u32 = u32::MAX;

/// One face corner: indices into positions / uvs / normals (`NONE` when the mesh has none).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Corner {
    p: u32,
    t: u32,
    n: u32,
}

/// OBJ-like indexed mesh: positions are shared within the mesh (so it can be closed) while UVs and
/// normals are per corner.
#[derive(Debug, Clone)]
struct Mesh {
    positions: Vec<Vec3>,
    /// Image convention: v = 0 at the top row.
    uvs: Vec<Vec2>,
    normals: Vec<Vec3>,
    /// Triangles or quads, counter-clockwise seen from outside.
    faces: Vec<Vec<Corner>>,
    /// Only the car body keeps quads, so loaders' triangulation gets exercised without making
    /// every part depend on it.
    keep_quads: bool,
    /// Subtracted from every pushed position: builders work in car space, parts store local space.
    offset: Vec3,
}

#[derive(Debug, Clone, Copy)]
enum Paint {
    /// Every corner samples this UV (the centre of a palette cell).
    Cell(Vec2),
    /// Each quad maps the whole texture (checker cube).
    FaceUnit,
}

fn centroid(points: &[Vec3]) -> Vec3 {
    points.iter().copied().sum::<Vec3>() / points.len() as f32
}

/// Newell's polygon normal (unnormalised); right-hand rule around the vertex order.
fn newell(points: &[Vec3]) -> Vec3 {
    let mut n = Vec3::ZERO;
    for (i, a) in points.iter().enumerate() {
        let b = points[(i + 1) % points.len()];
        n += Vec3::new(
            (a.y - b.y) * (a.z + b.z),
            (a.z - b.z) * (a.x + b.x),
            (a.x - b.x) * (a.y + b.y),
        );
    }
    n
}

impl Mesh {
    fn new(offset: Vec3, keep_quads: bool) -> Self {
        Self {
            positions: Vec::new(),
            uvs: Vec::new(),
            normals: Vec::new(),
            faces: Vec::new(),
            keep_quads,
            offset,
        }
    }
    fn pos(&mut self, p: Vec3) -> u32 {
        self.positions.push(p - self.offset);
        (self.positions.len() - 1) as u32
    }
    fn uv(&mut self, uv: Vec2) -> u32 {
        self.uvs.push(uv);
        (self.uvs.len() - 1) as u32
    }
    fn normal(&mut self, n: Vec3) -> u32 {
        self.normals.push(n.normalize());
        (self.normals.len() - 1) as u32
    }
    fn face(&mut self, c: &[Corner]) {
        match c.len() {
            3 => self.faces.push(c.to_vec()),
            4 if self.keep_quads => self.faces.push(c.to_vec()),
            4 => {
                self.faces.push(vec![c[0], c[1], c[2]]);
                self.faces.push(vec![c[0], c[2], c[3]]);
            }
            n => unreachable!("faces are triangles or quads, got {n} corners"),
        }
    }
    /// UV indices for a quad's corners (bottom-left, bottom-right, top-right, top-left).
    fn quad_uvs(&mut self, paint: Paint, cell: Option<u32>) -> [u32; 4] {
        match (paint, cell) {
            (Paint::Cell(_), Some(t)) => [t; 4],
            _ => [Vec2::new(0.0, 1.0), Vec2::ONE, Vec2::new(1.0, 0.0), Vec2::ZERO].map(|uv| self.uv(uv)),
        }
    }

    /// Closed solid between two matching rings (prism, frustum, cylinder): side quads plus caps.
    /// Rings may come in either orientation; they are reordered to wind around bottom -> top.
    fn add_loft(&mut self, bottom: &[Vec3], top: &[Vec3], paint: Paint, smooth_sides: bool) {
        assert!(
            bottom.len() == top.len() && bottom.len() >= 3,
            "loft rings must be matching polygons"
        );
        let axis = centroid(top) - centroid(bottom);
        let (mut bottom, mut top) = (bottom.to_vec(), top.to_vec());
        if newell(&bottom).dot(axis) < 0.0 {
            bottom.reverse();
            top.reverse();
        }
        let n = bottom.len();
        let b: Vec<u32> = bottom.iter().map(|&p| self.pos(p)).collect();
        let t: Vec<u32> = top.iter().map(|&p| self.pos(p)).collect();
        let cell = match paint {
            Paint::Cell(uv) => Some(self.uv(uv)),
            Paint::FaceUnit => None,
        };
        // Smooth sides (wheels) use the radial direction, shared by both rings.
        let dir = axis.normalize();
        let c0 = centroid(&bottom);
        let radial: Vec<u32> = if smooth_sides {
            bottom
                .iter()
                .map(|&p| (p - c0) - dir * (p - c0).dot(dir))
                .collect::<Vec<_>>()
                .into_iter()
                .map(|r| self.normal(r))
                .collect()
        } else {
            Vec::new()
        };
        for i in 0..n {
            let j = (i + 1) % n;
            let ps = [b[i], b[j], t[j], t[i]];
            let ns = if smooth_sides {
                [radial[i], radial[j], radial[j], radial[i]]
            } else {
                [self.normal(newell(&[bottom[i], bottom[j], top[j], top[i]])); 4]
            };
            let ts = self.quad_uvs(paint, cell);
            self.face(&[0, 1, 2, 3].map(|k| Corner {
                p: ps[k],
                t: ts[k],
                n: ns[k],
            }));
        }
        self.add_cap(&t, &top, paint, cell);
        let (b_rev, bottom_rev): (Vec<u32>, Vec<Vec3>) =
            b.iter().rev().zip(bottom.iter().rev()).map(|(&i, &p)| (i, p)).unzip();
        self.add_cap(&b_rev, &bottom_rev, paint, cell);
    }

    /// Planar convex cap whose ring is already wound outward: a quad fan for small even rings
    /// (body sides become quads), a centre fan of triangles otherwise (wheel caps).
    fn add_cap(&mut self, idx: &[u32], pts: &[Vec3], paint: Paint, cell: Option<u32>) {
        let n = idx.len();
        let normal = self.normal(newell(pts));
        if n % 2 == 0 && n <= 8 {
            for k in (1..n - 1).step_by(2) {
                let ts = self.quad_uvs(paint, cell);
                let ps = [idx[0], idx[k], idx[k + 1], idx[k + 2]];
                self.face(&[0, 1, 2, 3].map(|m| Corner {
                    p: ps[m],
                    t: ts[m],
                    n: normal,
                }));
            }
        } else {
            let t = cell.expect("unit UVs are only defined for quad caps");
            let centre = self.pos(centroid(pts));
            for i in 0..n {
                let ps = [centre, idx[i], idx[(i + 1) % n]];
                self.face(&ps.map(|p| Corner { p, t, n: normal }));
            }
        }
    }

    fn add_box(&mut self, min: Vec3, max: Vec3, paint: Paint) {
        let ring = |y: f32| {
            [
                Vec3::new(min.x, y, min.z),
                Vec3::new(min.x, y, max.z),
                Vec3::new(max.x, y, max.z),
                Vec3::new(max.x, y, min.z),
            ]
        };
        self.add_loft(&ring(min.y), &ring(max.y), paint, false);
    }

    /// Cylinder along X around `centre`, `segments` around, with closed caps.
    fn add_cylinder_x(&mut self, centre: Vec3, half_width: f32, radius: f32, segments: usize, paint: Paint) {
        let ring = |x: f32| -> Vec<Vec3> {
            (0..segments)
                .map(|k| {
                    let (s, c) = sin_cos_turns(k as f64 / segments as f64);
                    centre + Vec3::new(x, radius * s, radius * c)
                })
                .collect()
        };
        self.add_loft(&ring(-half_width), &ring(half_width), paint, true);
    }
}

/// A named, single-material piece; `origin` becomes the GLB child node's translation and is added
/// back for OBJ output.
#[derive(Debug, Clone)]
struct Part {
    name: String,
    material: usize,
    origin: Vec3,
    mesh: Mesh,
}

impl Part {
    /// Builder fed car-space coordinates, stored relative to `origin`.
    fn at(name: &str, material: usize, origin: Vec3, keep_quads: bool) -> Self {
        Self {
            name: name.to_string(),
            material,
            origin,
            mesh: Mesh::new(origin, keep_quads),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Cars.

/// One PBR/MTL material per kind of surface; all sample the same palette texture.
const CAR_MATERIALS: [&str; 5] = ["body", "glass", "tyre", "rim", "light"];
const MAT_BODY: usize = 0;
const MAT_GLASS: usize = 1;
const MAT_TYRE: usize = 2;
const MAT_RIM: usize = 3;
const MAT_LIGHT: usize = 4;

/// Palette layout: PALETTE_GRID x PALETTE_GRID cells of PALETTE_CELL_PX pixels, row-major from the
/// top-left; cell k holds the colour of `Cell` number k, unused cells are mid grey.
const PALETTE_GRID: u32 = 4;
const PALETTE_CELL_PX: u32 = 16;

#[derive(Debug, Clone, Copy)]
enum Cell {
    Body = 0,
    Cabin,
    Glass,
    Tyre,
    Rim,
    Headlight,
    Taillight,
}
const CELL_COUNT: usize = 7;

fn cell_uv(cell: Cell) -> Paint {
    let k = cell as u32;
    let g = PALETTE_GRID as f32;
    Paint::Cell(Vec2::new(
        ((k % PALETTE_GRID) as f32 + 0.5) / g,
        ((k / PALETTE_GRID) as f32 + 0.5) / g,
    ))
}

const WHEEL_SEGMENTS: usize = 16;

/// Everything that varies between cars (metres, sRGB colours indexed by `Cell`).
#[derive(Debug, Clone, PartialEq)]
struct CarParams {
    length: f32,
    width: f32,
    body_height: f32,
    wheel_radius: f32,
    wheel_width: f32,
    front_overhang: f32,
    rear_overhang: f32,
    cabin_length: f32,
    cabin_height: f32,
    cabin_shift: f32,
    cabin_top_width: f32,
    windshield_run: f32,
    rear_run: f32,
    colours: [[u8; 3]; CELL_COUNT],
}

fn car_params(seed: u64, index: usize) -> CarParams {
    // Hash (seed, index) into an independent stream so car k never depends on n_cars.
    let mut rng = SplitMix64(mix64(seed ^ mix64(index as u64 + 1)));
    const PAINTS: [[u8; 3]; 8] = [
        [200, 30, 30],
        [30, 70, 190],
        [230, 190, 40],
        [40, 140, 70],
        [235, 235, 235],
        [30, 30, 35],
        [170, 175, 180],
        [235, 120, 30],
    ];
    let paint = PAINTS[rng.below(PAINTS.len() as u64) as usize];
    let body = paint.map(|c| (c as i64 + rng.below(25) as i64 - 12).clamp(0, 255) as u8);
    let cabin = match rng.below(3) {
        0 => body,
        1 => [240, 240, 240],
        _ => [25, 25, 28],
    };
    let length = rng.range(3.6, 4.8);
    let wheel_radius = rng.range(0.30, 0.38);
    let cabin_height = rng.range(0.38, 0.55);
    // These ranges keep the cabin on the body's flat top and its roof longer than 0.3 m.
    CarParams {
        length,
        width: rng.range(1.65, 1.95),
        body_height: rng.range(0.5, 0.7),
        wheel_radius,
        wheel_width: rng.range(0.20, 0.27),
        front_overhang: wheel_radius + rng.range(0.35, 0.6),
        rear_overhang: wheel_radius + rng.range(0.3, 0.55),
        cabin_length: length * rng.range(0.42, 0.58),
        cabin_height,
        cabin_shift: -length * rng.range(0.02, 0.1),
        cabin_top_width: rng.range(0.76, 0.9),
        windshield_run: cabin_height * rng.range(0.7, 1.2),
        rear_run: cabin_height * rng.range(0.3, 0.9),
        colours: [
            body,
            cabin,
            [90, 110, 130],
            [35, 35, 38],
            [190, 190, 195],
            [245, 240, 200],
            [200, 20, 20],
        ],
    }
}

fn palette_image(p: &CarParams) -> RgbImage {
    RgbImage::from_fn(
        PALETTE_GRID * PALETTE_CELL_PX,
        PALETTE_GRID * PALETTE_CELL_PX,
        |x, y| {
            let k = ((y / PALETTE_CELL_PX) * PALETTE_GRID + x / PALETTE_CELL_PX) as usize;
            Rgb(p.colours.get(k).copied().unwrap_or([128, 128, 128]))
        },
    )
}

fn build_car(p: &CarParams) -> Vec<Part> {
    let (hl, hw) = (p.length / 2.0, p.width / 2.0);
    let yb = p.wheel_radius * 0.55; // ground clearance
    let yt = yb + p.body_height;
    let chamfer = 0.08; // bottom corners
    let hood_drop = p.body_height * 0.3;
    let hood_run = 0.3;
    let trunk = (0.15, 0.1); // (run, drop) of the rear top chamfer
    let mut parts = Vec::new();

    // Body: a chamfered side profile (z, y) extruded across the width; quads kept.
    let profile = [
        (-hl + chamfer, yb),
        (hl - chamfer, yb),
        (hl, yb + chamfer),
        (hl, yt - hood_drop),
        (hl - hood_run, yt),
        (-hl + trunk.0, yt),
        (-hl, yt - trunk.1),
        (-hl, yb + chamfer),
    ];
    let ring = |x: f32| profile.map(|(z, y)| Vec3::new(x, y, z));
    let mut body = Part::at("body", MAT_BODY, Vec3::new(0.0, yb, 0.0), true);
    body.mesh.add_loft(&ring(-hw), &ring(hw), cell_uv(Cell::Body), false);
    parts.push(body);

    // Cabin: tapered box sunk 2 cm into the body so no faces are coplanar.
    let (yc0, yc1) = (yt - 0.02, yt + p.cabin_height);
    let (bw, tw) = (hw * 0.9, hw * 0.9 * p.cabin_top_width);
    let (bz0, bz1) = (
        p.cabin_shift - p.cabin_length / 2.0,
        p.cabin_shift + p.cabin_length / 2.0,
    );
    let (tz0, tz1) = (bz0 + p.rear_run, bz1 - p.windshield_run);
    let cabin_ring = |y: f32, w: f32, z0: f32, z1: f32| {
        [
            Vec3::new(-w, y, z0),
            Vec3::new(-w, y, z1),
            Vec3::new(w, y, z1),
            Vec3::new(w, y, z0),
        ]
    };
    let cabin_centre = Vec3::new(0.0, yc0, p.cabin_shift);
    let mut cabin = Part::at("cabin", MAT_BODY, cabin_centre, false);
    cabin.mesh.add_loft(
        &cabin_ring(yc0, bw, bz0, bz1),
        &cabin_ring(yc1, tw, tz0, tz1),
        cell_uv(Cell::Cabin),
        false,
    );
    parts.push(cabin);

    // Windows: thin slabs over an inset of each cabin face, 12 mm proud of it.
    let v = Vec3::new;
    let faces = [
        (
            "window_front",
            [v(-bw, yc0, bz1), v(bw, yc0, bz1), v(tw, yc1, tz1), v(-tw, yc1, tz1)],
        ),
        (
            "window_rear",
            [v(bw, yc0, bz0), v(-bw, yc0, bz0), v(-tw, yc1, tz0), v(tw, yc1, tz0)],
        ),
        (
            "window_left",
            [v(bw, yc0, bz1), v(bw, yc0, bz0), v(tw, yc1, tz0), v(tw, yc1, tz1)],
        ),
        (
            "window_right",
            [v(-bw, yc0, bz0), v(-bw, yc0, bz1), v(-tw, yc1, tz1), v(-tw, yc1, tz0)],
        ),
    ];
    for (name, [a, b, c, d]) in faces {
        let at = |u: f32, w: f32| a.lerp(b, u).lerp(d.lerp(c, u), w);
        let quad = [at(0.1, 0.3), at(0.9, 0.3), at(0.9, 0.88), at(0.1, 0.88)];
        let mut n = newell(&quad).normalize();
        if n.dot(centroid(&quad) - (cabin_centre + Vec3::Y * p.cabin_height / 2.0)) < 0.0 {
            n = -n;
        }
        let mut w = Part::at(name, MAT_GLASS, centroid(&quad), false);
        w.mesh.add_loft(
            &quad.map(|q| q - n * 0.01),
            &quad.map(|q| q + n * 0.012),
            cell_uv(Cell::Glass),
            false,
        );
        parts.push(w);
    }

    // Lights: small boxes poking out of the front and rear faces (+x is the car's left).
    for (name, side) in [("l", 1.0f32), ("r", -1.0)] {
        let x = side * (hw - 0.3);
        let y1 = yt - hood_drop - 0.04;
        let head = (v(x - 0.14, y1 - 0.1, hl - 0.02), v(x + 0.14, y1, hl + 0.015));
        let y1 = yt - trunk.1 - 0.04;
        let tail = (v(x - 0.14, y1 - 0.1, -hl - 0.015), v(x + 0.14, y1, -hl + 0.02));
        for (kind, cell, (lo, hi)) in [
            ("headlight", Cell::Headlight, head),
            ("taillight", Cell::Taillight, tail),
        ] {
            let mut light = Part::at(&format!("{kind}_{name}"), MAT_LIGHT, (lo + hi) / 2.0, false);
            light.mesh.add_box(lo, hi, cell_uv(cell));
            parts.push(light);
        }
    }

    // Wheels: built around the local origin so all four share identical geometry (one GLB mesh
    // instanced by four nodes). The hubcap is a slightly wider, smaller cylinder.
    let wx = hw - p.wheel_width / 2.0 + 0.03;
    let (zf, zr) = (hl - p.front_overhang, -hl + p.rear_overhang);
    for (name, centre) in [
        ("fl", v(wx, p.wheel_radius, zf)),
        ("fr", v(-wx, p.wheel_radius, zf)),
        ("rl", v(wx, p.wheel_radius, zr)),
        ("rr", v(-wx, p.wheel_radius, zr)),
    ] {
        let mut tyre = Part::at(&format!("tyre_{name}"), MAT_TYRE, Vec3::ZERO, false);
        tyre.mesh.add_cylinder_x(
            Vec3::ZERO,
            p.wheel_width / 2.0,
            p.wheel_radius,
            WHEEL_SEGMENTS,
            cell_uv(Cell::Tyre),
        );
        tyre.origin = centre;
        let mut rim = Part::at(&format!("rim_{name}"), MAT_RIM, Vec3::ZERO, false);
        rim.mesh.add_cylinder_x(
            Vec3::ZERO,
            p.wheel_width / 2.0 + 0.012,
            p.wheel_radius * 0.62,
            WHEEL_SEGMENTS,
            cell_uv(Cell::Rim),
        );
        rim.origin = centre;
        parts.extend([tyre, rim]);
    }
    parts
}

// ---------------------------------------------------------------------------------------------
// Primitives.

/// Unit cube centred at the origin: 8 shared positions, 24 corner UVs (the whole texture on every
/// face), 6 face normals.
fn checker_cube() -> Part {
    let mut cube = Part::at("checker_cube", 0, Vec3::ZERO, false);
    cube.mesh.add_box(Vec3::splat(-0.5), Vec3::splat(0.5), Paint::FaceUnit);
    cube
}

/// 8x8 checker on 128x128; the top-left square is red so a flipped v is visible.
fn checker_image() -> RgbImage {
    RgbImage::from_fn(128, 128, |x, y| match (x / 16, y / 16) {
        (0, 0) => Rgb([220, 40, 40]),
        (i, j) if (i + j) % 2 == 0 => Rgb([235, 235, 235]),
        _ => Rgb([40, 40, 48]),
    })
}

/// Unit sphere, 32 segments x 16 stacks, smooth normals. u runs 0..2 around so the texture
/// repeats twice (exercises REPEAT); v runs 0 (north) .. 1 (south).
fn uv_sphere() -> Part {
    const SEGS: usize = 32;
    const STACKS: usize = 16;
    let mut sphere = Part::at("uv_sphere", 0, Vec3::new(0.0, 0.25, 0.0), false);
    let m = &mut sphere.mesh;
    m.offset = Vec3::ZERO; // built in local space; the origin only moves the child node
                           // Position i and normal i coincide on a unit sphere.
    let push = |m: &mut Mesh, p: Vec3| {
        m.pos(p);
        m.normal(p);
    };
    push(m, Vec3::Y);
    for k in 1..STACKS {
        let (s, c) = sin_cos_turns(k as f64 / (2 * STACKS) as f64);
        for j in 0..SEGS {
            let (sj, cj) = sin_cos_turns(j as f64 / SEGS as f64);
            push(m, Vec3::new(s * cj, c, s * sj));
        }
    }
    push(m, -Vec3::Y);
    let south = (m.positions.len() - 1) as u32;
    for k in 0..=STACKS {
        // Pole rows sample the middle of each segment because the pole corner has no width.
        let shift = if k == 0 || k == STACKS { 0.5 } else { 0.0 };
        for j in 0..=SEGS {
            m.uv(Vec2::new(
                2.0 * (j as f32 + shift) / SEGS as f32,
                k as f32 / STACKS as f32,
            ));
        }
    }
    let p = |k: usize, j: usize| match k {
        0 => 0,
        k if k == STACKS => south,
        k => (1 + (k - 1) * SEGS + j % SEGS) as u32,
    };
    let c = |k: usize, j: usize| Corner {
        p: p(k, j),
        t: (k * (SEGS + 1) + j) as u32,
        n: p(k, j),
    };
    for k in 0..STACKS {
        for j in 0..SEGS {
            // Outward order around a cell: (k,j) -> (k,j+1) -> (k+1,j+1) -> (k+1,j).
            if k == 0 {
                m.face(&[c(0, j), c(1, j + 1), c(1, j)]);
            } else if k == STACKS - 1 {
                m.face(&[c(k, j), c(k, j + 1), c(STACKS, j)]);
            } else {
                m.face(&[c(k, j), c(k, j + 1), c(k + 1, j + 1), c(k + 1, j)]);
            }
        }
    }
    sphere
}

/// 8 vertical stripes over a top-to-bottom brightness ramp, integer maths only.
fn stripe_image() -> RgbImage {
    RgbImage::from_fn(128, 64, |x, y| {
        let base: [u32; 3] = if (x / 16) % 2 == 0 {
            [220, 60, 60]
        } else {
            [60, 90, 220]
        };
        let f = 255 - 2 * y;
        Rgb(base.map(|c| (c * f / 255) as u8))
    })
}

/// Torus in the XZ plane with positions only: no UVs, no normals, a Kd colour.
fn plain_torus() -> Part {
    const MAJOR: usize = 32;
    const MINOR: usize = 16;
    let (big_r, small_r) = (0.7f32, 0.25f32);
    let mut torus = Part::at("plain_torus", 0, Vec3::ZERO, false);
    let m = &mut torus.mesh;
    for i in 0..MAJOR {
        let (si, ci) = sin_cos_turns(i as f64 / MAJOR as f64);
        for j in 0..MINOR {
            let (sj, cj) = sin_cos_turns(j as f64 / MINOR as f64);
            let r = big_r + small_r * cj;
            m.pos(Vec3::new(r * ci, small_r * sj, r * si));
        }
    }
    let c = |i: usize, j: usize| Corner {
        p: ((i % MAJOR) * MINOR + j % MINOR) as u32,
        t: NONE,
        n: NONE,
    };
    for i in 0..MAJOR {
        for j in 0..MINOR {
            m.face(&[c(i, j), c(i, j + 1), c(i + 1, j + 1), c(i + 1, j)]);
        }
    }
    torus
}

// ---------------------------------------------------------------------------------------------
// Writers.

macro_rules! out {
    ($s:expr, $($arg:tt)*) => { writeln!($s, $($arg)*).expect("formatting into a String cannot fail") };
}

/// OBJ with one `o`/`usemtl` block per part; positions are written in car space (local + origin).
fn obj_text(header: &str, mtllib: &str, parts: &[Part], materials: &[&str]) -> String {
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

fn mtl_text(header: &str, materials: &[(&str, [f32; 3], Option<String>)]) -> String {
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

fn encode_png(img: &RgbImage) -> Result<Vec<u8>, String> {
    let mut buf = Vec::new();
    // Fixed settings: the bytes depend only on the pixels and the pinned png crate.
    PngEncoder::new_with_quality(&mut buf, CompressionType::Default, FilterType::Adaptive)
        .write_image(img.as_raw(), img.width(), img.height(), ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    Ok(buf)
}

const CLAMP_TO_EDGE: u32 = 33071;
const REPEAT: u32 = 10497;
const LINEAR: u32 = 9729;

struct GlbDesc<'a> {
    name: &'a str,
    parts: &'a [Part],
    materials: &'a [&'a str],
    png: &'a [u8],
    wrap: u32,
    root_translation: [f32; 3],
    root_rotation: [f32; 4],
    root_scale: [f32; 3],
    wide_indices: bool,
}

/// glTF vertex streams: one vertex per distinct (position, uv, normal) corner.
#[derive(Debug, PartialEq)]
struct GlbPrimitive {
    positions: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
    uvs: Vec<[f32; 2]>,
    indices: Vec<u32>,
}

fn glb_primitive(mesh: &Mesh) -> GlbPrimitive {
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
struct BinChunk {
    data: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl BinChunk {
    fn view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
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
    fn accessor(&mut self, view: usize, component: u32, count: usize, kind: &str) -> usize {
        self.accessors
            .push(json!({ "bufferView": view, "componentType": component, "count": count, "type": kind }));
        self.accessors.len() - 1
    }
    fn floats<const N: usize>(&mut self, data: &[[f32; N]], kind: &str) -> usize {
        let bytes: Vec<u8> = data.iter().flatten().flat_map(|f| f.to_le_bytes()).collect();
        let view = self.view(&bytes, Some(34962));
        self.accessor(view, 5126, data.len(), kind)
    }
}

fn glb_bytes(d: &GlbDesc) -> Result<Vec<u8>, String> {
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
                    .map_err(|_| format!("{name}: index {i} needs u32"))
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
    let mut json_chunk = serde_json::to_vec(&doc).map_err(|e| e.to_string())?;
    while json_chunk.len() % 4 != 0 {
        json_chunk.push(b' ');
    }
    let total =
        u32::try_from(12 + 8 + json_chunk.len() + 8 + bin.data.len()).map_err(|_| "GLB over 4 GiB".to_string())?;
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

// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;

    fn read_tree(dir: &Path, files: &[GeneratedFile]) -> Vec<(String, Vec<u8>)> {
        files
            .iter()
            .map(|f| {
                (
                    f.rel_path.clone(),
                    std::fs::read(dir.join(&f.rel_path)).expect("generated file is readable"),
                )
            })
            .collect()
    }

    fn all_meshes(seed: u64) -> Vec<Part> {
        let mut parts: Vec<Part> = (0..6).flat_map(|i| build_car(&car_params(seed, i))).collect();
        parts.extend([checker_cube(), uv_sphere(), plain_torus()]);
        parts
    }

    #[test]
    fn reruns_are_byte_identical_and_layout_matches() {
        let (a, b) = (
            tempfile::tempdir().expect("tempdir"),
            tempfile::tempdir().expect("tempdir"),
        );
        let spec = DatasetSpec::default();
        let fa = generate(a.path(), &spec).expect("generate a");
        let fb = generate(b.path(), &spec).expect("generate b");
        assert_eq!(fa, fb);
        assert_eq!(read_tree(a.path(), &fa), read_tree(b.path(), &fb));
        let names: Vec<&str> = fa.iter().map(|f| f.rel_path.as_str()).collect();
        let mut sorted = names.clone();
        sorted.sort();
        assert_eq!(names, sorted);
        for want in [
            "cars/car_000.obj",
            "cars/car_000.mtl",
            "cars/car_000_palette.png",
            "cars/car_001.glb",
            "cars/car_002.obj",
            "cars/car_003.glb",
            "primitives/checker_cube.obj",
            "primitives/checker_cube.mtl",
            "primitives/checker_cube.png",
            "primitives/uv_sphere.glb",
            "primitives/plain_torus.obj",
            "primitives/plain_torus.mtl",
        ] {
            assert!(names.contains(&want), "missing {want}");
        }
        assert_eq!(names.len(), 2 * 3 + 2 + 6);
        // No temporaries left behind.
        for dir in ["cars", "primitives"] {
            for e in std::fs::read_dir(a.path().join(dir)).expect("read_dir") {
                let name = e.expect("entry").file_name().to_string_lossy().into_owned();
                assert!(!name.ends_with(".tmp"), "leftover {name}");
            }
        }
        // Rewriting over existing files works (rename replaces).
        assert_eq!(generate(a.path(), &spec).expect("regenerate"), fa);
    }

    #[test]
    fn seeds_and_indices_change_cars() {
        assert_ne!(car_params(1, 0), car_params(2, 0));
        assert_ne!(car_params(1, 0), car_params(1, 1));
        assert_eq!(car_params(7, 3), car_params(7, 3));
        let (a, b) = (
            tempfile::tempdir().expect("tempdir"),
            tempfile::tempdir().expect("tempdir"),
        );
        generate(a.path(), &DatasetSpec { seed: 1, n_cars: 1 }).expect("seed 1");
        generate(b.path(), &DatasetSpec { seed: 2, n_cars: 1 }).expect("seed 2");
        let read = |d: &Path| std::fs::read(d.join("cars/car_000.obj")).expect("obj");
        assert_ne!(read(a.path()), read(b.path()));
    }

    #[test]
    fn every_mesh_is_closed_outward_and_non_degenerate() {
        for seed in [0, 1, 2024, u64::MAX] {
            for part in all_meshes(seed) {
                let m = &part.mesh;
                let mut directed: BTreeMap<(u32, u32), u32> = BTreeMap::new();
                let mut volume = 0.0f64;
                for face in &m.faces {
                    assert!(
                        face.len() == 3 || (face.len() == 4 && m.keep_quads),
                        "{}: bad face size",
                        part.name
                    );
                    let pts: Vec<Vec3> = face.iter().map(|c| m.positions[c.p as usize]).collect();
                    if pts.len() == 4 {
                        let n = (pts[1] - pts[0]).cross(pts[2] - pts[0]).normalize();
                        assert!(n.dot(pts[3] - pts[0]).abs() < 1e-5, "{}: non-planar quad", part.name);
                    }
                    for k in 1..face.len() - 1 {
                        let (a, b, c) = (pts[0], pts[k], pts[k + 1]);
                        let cross = (b - a).cross(c - a);
                        assert!(cross.length() > 1e-6, "{}: degenerate triangle", part.name);
                        volume += a.as_dvec3().dot(b.as_dvec3().cross(c.as_dvec3())) / 6.0;
                    }
                    for (i, c) in face.iter().enumerate() {
                        let next = face[(i + 1) % face.len()].p;
                        assert_ne!(c.p, next, "{}: repeated corner", part.name);
                        *directed.entry((c.p, next)).or_default() += 1;
                    }
                }
                // Each directed edge once and its twin once: closed, manifold, consistently wound.
                for (&(a, b), &count) in &directed {
                    assert_eq!(count, 1, "{}: edge {a}->{b} used {count} times", part.name);
                    assert_eq!(directed.get(&(b, a)), Some(&1), "{}: edge {a}-{b} is open", part.name);
                }
                assert!(volume > 1e-5, "{}: inward winding (volume {volume})", part.name);
                let used: std::collections::BTreeSet<u32> = m.faces.iter().flatten().map(|c| c.p).collect();
                assert_eq!(used.len(), m.positions.len(), "{}: unused positions", part.name);
            }
        }
    }

    #[test]
    fn sin_cos_is_accurate() {
        for k in 0..64 {
            let (s, c) = sin_cos_turns(k as f64 / 64.0);
            let a = k as f64 / 64.0 * std::f64::consts::TAU;
            assert!(
                (s as f64 - a.sin()).abs() < 1e-6 && (c as f64 - a.cos()).abs() < 1e-6,
                "k={k}"
            );
        }
    }

    #[test]
    fn glb_files_are_well_formed() {
        let dir = tempfile::tempdir().expect("tempdir");
        let files = generate(dir.path(), &DatasetSpec::default()).expect("generate");
        let mut checked = 0;
        for f in files.iter().filter(|f| f.rel_path.ends_with(".glb")) {
            let bytes = std::fs::read(dir.path().join(&f.rel_path)).expect("glb");
            let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
            assert_eq!((word(0), word(4), word(8) as usize), (0x46546C67, 2, bytes.len()));
            let json_len = word(12) as usize;
            assert_eq!((json_len % 4, word(16)), (0, 0x4E4F534A));
            let bin_at = 20 + json_len;
            let bin_len = word(bin_at) as usize;
            assert_eq!((bin_len % 4, word(bin_at + 4)), (0, 0x004E4942));
            assert_eq!(bin_at + 8 + bin_len, bytes.len());
            let doc: Value = serde_json::from_slice(&bytes[20..bin_at]).expect("JSON chunk parses");
            assert_eq!(doc["asset"]["version"], "2.0");
            assert!(doc["buffers"][0]["byteLength"].as_u64().expect("byteLength") as usize <= bin_len);
            for view in doc["bufferViews"].as_array().expect("views") {
                let (off, len) = (
                    view["byteOffset"].as_u64().expect("offset"),
                    view["byteLength"].as_u64().expect("len"),
                );
                assert_eq!(off % 4, 0);
                assert!((off + len) as usize <= bin_len);
            }
            let root = &doc["nodes"][0];
            assert!(root["children"].as_array().expect("children").len() >= 1 && root["scale"].is_array());
            let wrap = if f.rel_path.contains("sphere") {
                REPEAT
            } else {
                CLAMP_TO_EDGE
            };
            assert_eq!(doc["samplers"][0]["wrapS"], wrap);
            // The real loader dependency must accept it too (validation included).
            let gdoc = gltf::Gltf::from_slice(&bytes).expect("gltf crate parses and validates the GLB");
            let blob = gdoc.blob.as_deref().expect("GLB has a BIN chunk");
            let image = gdoc.images().next().expect("one image");
            let gltf::image::Source::View { view, mime_type } = image.source() else {
                panic!("image must live in a bufferView")
            };
            assert_eq!(mime_type, "image/png");
            image::load_from_memory(&blob[view.offset()..view.offset() + view.length()]).expect("embedded PNG decodes");
            for mesh in gdoc.meshes() {
                for prim in mesh.primitives() {
                    let reader = prim.reader(|_| Some(blob));
                    let n = reader.read_positions().expect("positions").count();
                    assert_eq!(reader.read_normals().expect("normals").count(), n);
                    assert_eq!(reader.read_tex_coords(0).expect("uvs").into_f32().count(), n);
                    assert_eq!(reader.read_indices().expect("indices").into_u32().count() % 3, 0);
                }
            }
            checked += 1;
        }
        assert_eq!(checked, 3);
        // Cars instance one tyre mesh from four nodes.
        let car = std::fs::read(dir.path().join("cars/car_001.glb")).expect("car glb");
        let gdoc = gltf::Gltf::from_slice(&car).expect("parse");
        let tyre_meshes: std::collections::BTreeSet<usize> = gdoc
            .nodes()
            .filter(|n| n.name().is_some_and(|s| s.starts_with("tyre_")))
            .filter_map(|n| n.mesh().map(|m| m.index()))
            .collect();
        assert_eq!(tyre_meshes.len(), 1);
    }

    #[test]
    fn obj_files_have_quads_materials_and_load() {
        let dir = tempfile::tempdir().expect("tempdir");
        generate(dir.path(), &DatasetSpec::default()).expect("generate");
        let text = std::fs::read_to_string(dir.path().join("cars/car_000.obj")).expect("obj");
        assert!(
            text.lines()
                .any(|l| l.starts_with("f ") && l.split_whitespace().count() == 5),
            "no quads"
        );
        assert!(
            text.lines()
                .filter(|l| l.starts_with("usemtl "))
                .map(|l| l.to_string())
                .collect::<std::collections::BTreeSet<_>>()
                .len()
                >= 4
        );
        let torus = std::fs::read_to_string(dir.path().join("primitives/plain_torus.obj")).expect("torus");
        assert!(!torus.lines().any(|l| l.starts_with("vn") || l.starts_with("vt")));
        let opts = tobj::LoadOptions {
            triangulate: true,
            single_index: true,
            ..Default::default()
        };
        let (models, mats) = tobj::load_obj(dir.path().join("cars/car_000.obj"), &opts).expect("obj loads");
        let mats = mats.expect("mtl loads");
        assert_eq!(mats.len(), CAR_MATERIALS.len());
        assert!(mats
            .iter()
            .all(|m| m.diffuse_texture.as_deref() == Some("car_000_palette.png")));
        assert!(models.len() >= 5);
        let (cube, _) = tobj::load_obj(dir.path().join("primitives/checker_cube.obj"), &opts).expect("cube loads");
        assert_eq!(cube[0].mesh.positions.len(), 24 * 3);
        let png = image::open(dir.path().join("cars/car_000_palette.png")).expect("palette decodes");
        assert_eq!(
            (png.width(), png.height(), png.color()),
            (64, 64, image::ColorType::Rgb8)
        );
    }
}
