//! Colour at a hit: Phong exactly as PyTorch3D computes it (REFERENCE §4,
//! `pytorch3d/renderer/lighting.py` `diffuse` / `specular`, `mesh/shading.py` `phong_shading`),
//! unlit albedo, and bilinear texture sampling in either PyTorch3D's or Blender's convention.

use serde::{Deserialize, Serialize};

use crate::geom::{Vec2, Vec3};
use crate::mesh::{Mesh, NormalSource, Texture, Wrap};
use crate::raycast::Hit;

/// Where texel centres sit in UV space.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TextureSampling {
    /// PyTorch3D's `grid_sample(align_corners=True)`: x = u·(W − 1), y = (1 − v)·(H − 1).
    #[default]
    AlignCorners,
    /// Blender's Linear image texture: texel centres at half-integers, x = u·W − 0.5,
    /// y = (1 − v)·H − 0.5 (REFERENCE §5).
    PixelCenters,
}

/// A point light with PyTorch3D's `PointLights` colours and the material's shininess.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PhongLight {
    pub position: [f32; 3],
    pub ambient: [f32; 3],
    pub diffuse: [f32; 3],
    pub specular: [f32; 3],
    pub shininess: f32,
}

impl PhongLight {
    /// Mesh2NeRF's ABO setting: light at (0, 1, 0), ambient 0.8, diffuse 0.3, specular 0.2.
    pub fn abo() -> PhongLight {
        PhongLight {
            position: [0.0, 1.0, 0.0],
            ambient: [0.8; 3],
            diffuse: [0.3; 3],
            specular: [0.2; 3],
            shininess: 64.0,
        }
    }

    /// Mesh2NeRF's Poly Haven setting: light at (0, 2, 0), ambient 1.0, diffuse 0.3, specular 0.2.
    pub fn polyhaven() -> PhongLight {
        PhongLight {
            position: [0.0, 2.0, 0.0],
            ambient: [1.0; 3],
            diffuse: [0.3; 3],
            specular: [0.2; 3],
            shininess: 64.0,
        }
    }
}

/// The hit-colour function. Any BRDF can replace Phong: only this changes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum Shading {
    Phong(PhongLight),
    /// Texel × material colour, no light.
    Unlit,
}

/// Everything shading needs from a mesh, computed once per scene.
pub struct SurfaceShader<'a> {
    mesh: &'a Mesh,
    normals: Vec<[Vec3; 3]>,
    sampling: TextureSampling,
    /// Whether callers should prefetch ([`prefetch_triangle`](Self::prefetch_triangle)): only
    /// when the per-triangle data is larger than a core's L2 (1 MiB on the development machine),
    /// since below that the hints are instructions spent for nothing.
    prefetch: bool,
}

/// What the shader found at a hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Surface {
    pub point: Vec3,
    pub normal: Vec3,
    pub albedo: Vec3,
}

impl<'a> SurfaceShader<'a> {
    pub fn new(mesh: &'a Mesh, normals: NormalSource, sampling: TextureSampling) -> SurfaceShader<'a> {
        let per_triangle = std::mem::size_of::<[u32; 3]>()
            + std::mem::size_of::<[Vec3; 3]>()
            + std::mem::size_of::<u32>()
            + std::mem::size_of::<Option<[Vec2; 3]>>();
        let bytes = mesh.triangles.len() * per_triangle + mesh.positions.len() * std::mem::size_of::<Vec3>();
        SurfaceShader {
            mesh,
            normals: mesh.shading_normals(normals),
            sampling,
            prefetch: bytes > 1 << 20,
        }
    }

    /// Whether the mesh is large enough for [`prefetch_triangle`](Self::prefetch_triangle) to pay.
    #[inline]
    pub fn prefetches(&self) -> bool {
        self.prefetch
    }

    /// Asks for the per-triangle data that [`surface`](Self::surface) reads for triangle
    /// `tri`, ahead of the call: hits land on triangles all over the mesh's arrays (the Stanford
    /// bunny's faces are shuffled in its file), and each of those reads was a wait on L3.
    /// [`prefetch_corners`](Self::prefetch_corners) then asks for the corners' positions, once
    /// the triangle's indices have arrived.
    #[inline(always)]
    pub fn prefetch_triangle(&self, tri: u32) {
        let tri = tri as usize;
        prefetch(self.mesh.triangles.get(tri));
        prefetch(self.normals.get(tri));
        prefetch(self.mesh.tri_material.get(tri));
        prefetch(self.mesh.corner_uvs.get(tri));
    }

    /// The second stage of [`prefetch_triangle`](Self::prefetch_triangle): the positions of
    /// triangle `tri`'s corners.
    #[inline(always)]
    pub fn prefetch_corners(&self, tri: u32) {
        if let Some(idx) = self.mesh.triangles.get(tri as usize) {
            for &i in idx {
                prefetch(self.mesh.positions.get(i as usize));
            }
        }
    }

    /// Point, interpolated shading normal (renormalised) and albedo at a hit.
    pub fn surface(&self, hit: &Hit) -> Surface {
        let tri = hit.tri as usize;
        let w = [1.0 - hit.u - hit.v, hit.u, hit.v];
        let idx = self.mesh.triangles[tri];
        let p = idx.map(|i| self.mesh.positions[i as usize]);
        let point = p[0] * w[0] + p[1] * w[1] + p[2] * w[2];
        let n = self.normals[tri];
        let mut normal = n[0] * w[0] + n[1] * w[1] + n[2] * w[2];
        // PyTorch3D normalises with eps 1e-6; a vanishing interpolated normal falls back to the face's.
        let len = normal.length();
        normal = if len > 1e-6 {
            normal / len
        } else {
            (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero()
        };
        let material = &self.mesh.materials[self.mesh.tri_material[tri] as usize];
        let albedo = match (material.texture, &self.mesh.corner_uvs[tri]) {
            (Some(t), Some(uv)) => {
                let uv = uv[0] * w[0] + uv[1] * w[1] + uv[2] * w[2];
                let texel = sample_bilinear(
                    &self.mesh.textures[t],
                    uv,
                    material.wrap_s,
                    material.wrap_t,
                    self.sampling,
                );
                Vec3::from(texel) * material.base_color
            }
            _ => material.base_color,
        };
        Surface { point, normal, albedo }
    }
}

/// Asks for the cache lines of `value`, if any (a hint: it never faults and changes nothing).
#[inline(always)]
fn prefetch<T>(value: Option<&T>) {
    #[cfg(target_arch = "x86_64")]
    if let Some(v) = value {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let ptr = v as *const T as *const i8;
        // SAFETY: a prefetch never faults, whatever the address.
        unsafe {
            _mm_prefetch::<_MM_HINT_T0>(ptr);
            _mm_prefetch::<_MM_HINT_T0>(ptr.wrapping_add(std::mem::size_of::<T>().max(1) - 1));
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = value;
}

/// PyTorch3D's Phong: `(ambient + diffuse·max(0, n·L))·texel + specular·(max(0, V·R)·[n·L > 0])^shininess`,
/// with L and V normalised, R = −L + 2(n·L)n, material colours 1, no attenuation, no clamping.
#[inline]
pub fn phong(light: &PhongLight, s: &Surface, camera: Vec3) -> Vec3 {
    let l = (Vec3::from(light.position) - s.point).normalize_or_zero();
    let v = (camera - s.point).normalize_or_zero();
    let cos = s.normal.dot(l);
    let diffuse = Vec3::from(light.diffuse) * cos.max(0.0);
    let reflect = -l + 2.0 * cos * s.normal;
    let spec_base = if cos > 0.0 { v.dot(reflect).max(0.0) } else { 0.0 };
    let specular = Vec3::from(light.specular) * spec_base.powf(light.shininess);
    (Vec3::from(light.ambient) + diffuse) * s.albedo + specular
}

/// The colour of a surface point seen from `camera`.
#[inline]
pub fn shade(shading: &Shading, s: &Surface, camera: Vec3) -> Vec3 {
    match shading {
        Shading::Phong(light) => phong(light, s, camera),
        Shading::Unlit => s.albedo,
    }
}

fn wrap_coord(u: f32, mode: Wrap) -> f32 {
    match mode {
        Wrap::ClampToEdge => u.clamp(0.0, 1.0),
        Wrap::Repeat => u - u.floor(),
        Wrap::MirroredRepeat => {
            let t = u - 2.0 * (u * 0.5).floor();
            if t > 1.0 {
                2.0 - t
            } else {
                t
            }
        }
    }
}

fn wrap_index(i: i64, n: u32, mode: Wrap) -> u32 {
    let n = n as i64;
    let j = match mode {
        Wrap::ClampToEdge => i.clamp(0, n - 1),
        Wrap::Repeat => i.rem_euclid(n),
        Wrap::MirroredRepeat => {
            let p = i.rem_euclid(2 * n);
            if p < n {
                p
            } else {
                2 * n - 1 - p
            }
        }
    };
    j as u32
}

/// Bilinear texture lookup with v flipped (v = 0 is the image's bottom row).
pub fn sample_bilinear(tex: &Texture, uv: Vec2, wrap_s: Wrap, wrap_t: Wrap, sampling: TextureSampling) -> [f32; 3] {
    let (w, h) = (tex.width, tex.height);
    let (x, y, xw, yw) = match sampling {
        // PyTorch3D wraps UVs into [0, 1] first (border padding), then spans corner to corner.
        TextureSampling::AlignCorners => {
            let u = wrap_coord(uv.x, wrap_s);
            let v = wrap_coord(uv.y, wrap_t);
            (
                u * (w - 1) as f32,
                (1.0 - v) * (h - 1) as f32,
                Wrap::ClampToEdge,
                Wrap::ClampToEdge,
            )
        }
        TextureSampling::PixelCenters => (uv.x * w as f32 - 0.5, (1.0 - uv.y) * h as f32 - 0.5, wrap_s, wrap_t),
    };
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (x0, y0) = (x0 as i64, y0 as i64);
    let xs = [wrap_index(x0, w, xw), wrap_index(x0 + 1, w, xw)];
    let ys = [wrap_index(y0, h, yw), wrap_index(y0 + 1, h, yw)];
    let mut out = [0.0f32; 3];
    let weights = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
    for (k, (xi, yi)) in [(xs[0], ys[0]), (xs[1], ys[0]), (xs[0], ys[1]), (xs[1], ys[1])]
        .into_iter()
        .enumerate()
    {
        let t = tex.texel(xi, yi);
        for c in 0..3 {
            out[c] += weights[k] * t[c];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Texels;

    fn ramp(w: u32, h: u32) -> Texture {
        // Texel (x, y) = (x, y, 0) so bilinear lookups return fractional pixel coordinates.
        let texels = Texels::F32(
            (0..h)
                .flat_map(|y| (0..w).map(move |x| [x as f32, y as f32, 0.0]))
                .collect(),
        );
        Texture {
            name: "ramp".into(),
            width: w,
            height: h,
            texels,
        }
    }

    #[test]
    fn align_corners_maps_unit_square_to_corner_texels() {
        let t = ramp(5, 3);
        let s = |u, v| {
            sample_bilinear(
                &t,
                Vec2::new(u, v),
                Wrap::ClampToEdge,
                Wrap::ClampToEdge,
                TextureSampling::AlignCorners,
            )
        };
        assert_eq!(s(0.0, 1.0), [0.0, 0.0, 0.0]); // top-left
        assert_eq!(s(1.0, 0.0), [4.0, 2.0, 0.0]); // bottom-right
        let m = s(0.5, 0.5);
        assert!((m[0] - 2.0).abs() < 1e-6 && (m[1] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn pixel_centres_follow_blender() {
        let t = ramp(4, 4);
        // u = 0.125 is the centre of texel 0; v = 1 − 0.125 the centre of row 0.
        let r = sample_bilinear(
            &t,
            Vec2::new(0.125, 0.875),
            Wrap::Repeat,
            Wrap::Repeat,
            TextureSampling::PixelCenters,
        );
        assert!(r[0].abs() < 1e-6 && r[1].abs() < 1e-6);
        // Halfway between texel 3 and (wrapped) texel 0.
        let r = sample_bilinear(
            &t,
            Vec2::new(1.0, 0.875),
            Wrap::Repeat,
            Wrap::Repeat,
            TextureSampling::PixelCenters,
        );
        assert!((r[0] - 1.5).abs() < 1e-6, "{r:?}");
        let r = sample_bilinear(
            &t,
            Vec2::new(1.0, 0.875),
            Wrap::ClampToEdge,
            Wrap::ClampToEdge,
            TextureSampling::PixelCenters,
        );
        assert!((r[0] - 3.0).abs() < 1e-6, "{r:?}");
    }

    #[test]
    fn wrap_modes() {
        assert!((wrap_coord(1.25, Wrap::Repeat) - 0.25).abs() < 1e-6);
        assert!((wrap_coord(-0.25, Wrap::Repeat) - 0.75).abs() < 1e-6);
        assert!((wrap_coord(1.25, Wrap::MirroredRepeat) - 0.75).abs() < 1e-6);
        assert_eq!(wrap_coord(1.25, Wrap::ClampToEdge), 1.0);
        assert_eq!(wrap_index(-1, 4, Wrap::MirroredRepeat), 0);
        assert_eq!(wrap_index(4, 4, Wrap::MirroredRepeat), 3);
    }

    #[test]
    fn phong_closed_form() {
        // A surface point at the origin with normal +Y, light straight above at (0, 1, 0), camera
        // at (0, 0, 1)·... placed at 45° so V·R can be derived by hand:
        // L = (0,1,0), n·L = 1, R = −L + 2n = (0,1,0). Camera at (0,1,1)/√2·d: V = (0,1,1)/√2,
        // V·R = 1/√2, specular = 0.2·(1/√2)^64 = 0.2·2^-32.
        let light = PhongLight::abo();
        let s = Surface {
            point: Vec3::ZERO,
            normal: Vec3::Y,
            albedo: Vec3::new(0.5, 0.25, 1.0),
        };
        let c = phong(&light, &s, Vec3::new(0.0, 3.0, 3.0));
        let spec = 0.2 * 2f32.powi(-32);
        let expected = Vec3::new(0.5, 0.25, 1.0) * (0.8 + 0.3) + Vec3::splat(spec);
        assert!((c - expected).length() < 1e-6, "{c} vs {expected}");
        // Camera on the reflection direction: V·R = 1, full specular 0.2 on top.
        let c = phong(&light, &s, Vec3::new(0.0, 5.0, 0.0));
        assert!((c - (Vec3::new(0.5, 0.25, 1.0) * 1.1 + 0.2)).length() < 1e-6);
        // Light behind the surface: ambient only, and no specular (n·L ≤ 0).
        let below = Surface { normal: -Vec3::Y, ..s };
        let c = phong(&light, &below, Vec3::new(0.0, -5.0, 0.0));
        assert!((c - Vec3::new(0.5, 0.25, 1.0) * 0.8).length() < 1e-6);
    }
}
