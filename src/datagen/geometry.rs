//! The generator's geometry: a deterministic RNG and trigonometry (IEEE basic operations only,
//! so output bytes match on every machine), and an in-memory mesh of parts with corners, UVs and
//! normals that the cars and primitives are built from.

use glam::{Vec2, Vec3};

// ---------------------------------------------------------------------------------------------
// Deterministic numerics.

/// splitmix64: tiny, seedable, and identical everywhere (unlike any std RNG, which we don't have).
pub(crate) struct SplitMix64(pub(crate) u64);

pub(crate) fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl SplitMix64 {
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.0)
    }
    /// Uniform in [0, 1); 24 bits so the conversion to f32 is exact.
    pub(crate) fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u32 << 24) as f32
    }
    pub(crate) fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
    pub(crate) fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }
}

/// (sin, cos) of `turns` full turns. libm's sin/cos are not correctly rounded and differ between
/// platforms, so this uses range reduction plus Taylor series in f64 (only +, *, /, floor).
pub(crate) fn sin_cos_turns(turns: f64) -> (f32, f32) {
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

pub(crate) const NONE: u32 = u32::MAX;

/// One face corner: indices into positions / uvs / normals (`NONE` when the mesh has none).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) struct Corner {
    pub(crate) p: u32,
    pub(crate) t: u32,
    pub(crate) n: u32,
}

/// OBJ-like indexed mesh: positions are shared within the mesh (so it can be closed) while UVs and
/// normals are per corner.
#[derive(Debug, Clone)]
pub(crate) struct Mesh {
    pub(crate) positions: Vec<Vec3>,
    /// Image convention: v = 0 at the top row.
    pub(crate) uvs: Vec<Vec2>,
    pub(crate) normals: Vec<Vec3>,
    /// Triangles or quads, counter-clockwise seen from outside.
    pub(crate) faces: Vec<Vec<Corner>>,
    /// Only the car body keeps quads, so loaders' triangulation gets exercised without making
    /// every part depend on it.
    pub(crate) keep_quads: bool,
    /// Subtracted from every pushed position: builders work in car space, parts store local space.
    pub(crate) offset: Vec3,
}

#[derive(Debug, Clone, Copy)]
pub(crate) enum Paint {
    /// Every corner samples this UV (the centre of a palette cell).
    Cell(Vec2),
    /// Each quad maps the whole texture (checker cube).
    FaceUnit,
}

pub(crate) fn centroid(points: &[Vec3]) -> Vec3 {
    points.iter().copied().sum::<Vec3>() / points.len() as f32
}

/// Newell's polygon normal (unnormalised); right-hand rule around the vertex order.
pub(crate) fn newell(points: &[Vec3]) -> Vec3 {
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
    pub(crate) fn new(offset: Vec3, keep_quads: bool) -> Self {
        Self {
            positions: Vec::new(),
            uvs: Vec::new(),
            normals: Vec::new(),
            faces: Vec::new(),
            keep_quads,
            offset,
        }
    }
    pub(crate) fn pos(&mut self, p: Vec3) -> u32 {
        self.positions.push(p - self.offset);
        (self.positions.len() - 1) as u32
    }
    pub(crate) fn uv(&mut self, uv: Vec2) -> u32 {
        self.uvs.push(uv);
        (self.uvs.len() - 1) as u32
    }
    pub(crate) fn normal(&mut self, n: Vec3) -> u32 {
        self.normals.push(n.normalize());
        (self.normals.len() - 1) as u32
    }
    pub(crate) fn face(&mut self, c: &[Corner]) {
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
    pub(crate) fn quad_uvs(&mut self, paint: Paint, cell: Option<u32>) -> [u32; 4] {
        match (paint, cell) {
            (Paint::Cell(_), Some(t)) => [t; 4],
            _ => [Vec2::new(0.0, 1.0), Vec2::ONE, Vec2::new(1.0, 0.0), Vec2::ZERO].map(|uv| self.uv(uv)),
        }
    }

    /// Closed solid between two matching rings (prism, frustum, cylinder): side quads plus caps.
    /// Rings may come in either orientation; they are reordered to wind around bottom -> top.
    pub(crate) fn add_loft(&mut self, bottom: &[Vec3], top: &[Vec3], paint: Paint, smooth_sides: bool) {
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
    pub(crate) fn add_cap(&mut self, idx: &[u32], pts: &[Vec3], paint: Paint, cell: Option<u32>) {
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

    pub(crate) fn add_box(&mut self, min: Vec3, max: Vec3, paint: Paint) {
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
    pub(crate) fn add_cylinder_x(&mut self, centre: Vec3, half_width: f32, radius: f32, segments: usize, paint: Paint) {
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
pub(crate) struct Part {
    pub(crate) name: String,
    pub(crate) material: usize,
    pub(crate) origin: Vec3,
    pub(crate) mesh: Mesh,
}

impl Part {
    /// Builder fed car-space coordinates, stored relative to `origin`.
    pub(crate) fn at(name: &str, material: usize, origin: Vec3, keep_quads: bool) -> Self {
        Self {
            name: name.to_string(),
            material,
            origin,
            mesh: Mesh::new(origin, keep_quads),
        }
    }
}
