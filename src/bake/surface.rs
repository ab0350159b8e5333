//! Drawing a scene's surface samples ([`crate::dataset::surface`]): `n` points on the normalised
//! mesh, uniform by area, each with the shader's normal and albedo there.
//!
//! Point i picks its triangle by inverting the cumulative area at (i + u₀)/n (stratified over
//! the surface, so no region is left out by chance) and its place in the triangle with the
//! square-root map of (u₁, u₂), which is uniform by area. The u are draws of the scene's stream
//! at the reserved view coordinate [`SURFACE_STREAM`], so the points depend only on the mesh,
//! the sample seed, the scene's name and n.

use crate::dataset::surface::SurfaceSamples;
use crate::mesh::Mesh;
use crate::raycast::Hit;
use crate::rng::Stream;
use crate::shade::SurfaceShader;

/// The `view` coordinate of the surface samples' random streams (no view has it).
pub const SURFACE_STREAM: u64 = u64::MAX;

/// `n` surface samples of `mesh` (none when it has no area).
pub(super) fn draw(mesh: &Mesh, shader: &SurfaceShader, n: usize, seed: u64, scene_key: u64) -> SurfaceSamples {
    let corners = |t: &[u32; 3]| t.map(|i| mesh.positions[i as usize]);
    // Cumulative areas in f64: a million small triangles summed in f32 lose the last ones.
    let mut cdf = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    for t in &mesh.triangles {
        let [a, b, c] = corners(t);
        total += 0.5 * (b - a).cross(c - a).length() as f64;
        cdf.push(total);
    }
    let mut out = SurfaceSamples::default();
    if !(total > 0.0) || n == 0 {
        return out;
    }
    for i in 0..n {
        let stream = Stream::new(seed, scene_key, SURFACE_STREAM, i as u64);
        let target = (i as f64 + stream.uniform_f64(0)) / n as f64 * total;
        // The first triangle whose cumulative area passes the target (never a zero-area one).
        let tri = cdf.partition_point(|&c| c <= target).min(cdf.len() - 1);
        let r = stream.uniform(1).sqrt();
        let (u, v) = (r * (1.0 - stream.uniform(2)), r * stream.uniform(2));
        // The square-root map: barycentrics (1 − r, r(1 − s), r s) are uniform on the triangle.
        let s = shader.surface(&Hit {
            t: 0.0,
            tri: tri as u32,
            u,
            v,
        });
        let [a, b, c] = corners(&mesh.triangles[tri]);
        let face = (b - a).cross(c - a).normalize_or_zero();
        out.point.push(s.point.to_array());
        out.face_normal.push(face.to_array());
        out.normal.push(s.normal.to_array());
        out.albedo.push(s.albedo.to_array());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Vec3;
    use crate::mesh::{Material, NormalSource};
    use crate::shade::TextureSampling;

    /// Two triangles of a unit square at z = 0 (areas 0.5 each, colours red and blue), and a
    /// triangle of area 1 at z = 1 (green): a quarter of the samples on each square half, half on
    /// the big triangle.
    fn mesh() -> Mesh {
        let mut m = Mesh::with_materials(
            std::path::Path::new("t.obj"),
            [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]
                .map(|c| Material::plain("m", Vec3::from(c)))
                .to_vec(),
            Vec::new(),
            Vec::new(),
        );
        m.positions = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(2.0, 0.0, 1.0),
            Vec3::new(0.0, 1.0, 1.0),
        ];
        m.triangles = vec![[0, 1, 2], [0, 2, 3], [4, 5, 6]];
        m.tri_material = vec![0, 1, 2];
        m.corner_uvs = vec![None; 3];
        m.corner_normals = vec![None; 3];
        m
    }

    #[test]
    fn samples_lie_on_the_surface_by_area_with_its_normal_and_colour() {
        let m = mesh();
        let shader = SurfaceShader::new(&m, NormalSource::AreaWeighted, TextureSampling::AlignCorners);
        let s = draw(&m, &shader, 4000, 7, 11);
        assert_eq!(s.len(), 4000);
        let (mut red, mut blue, mut green) = (0, 0, 0);
        for i in 0..s.len() {
            let [x, y, z] = s.point[i];
            assert_eq!(s.face_normal[i], [0.0, 0.0, 1.0]);
            match s.albedo[i] {
                [1.0, 0.0, 0.0] => {
                    red += 1;
                    // Below the diagonal of the square: y <= x.
                    assert!(
                        z == 0.0 && y <= x + 1e-6 && (0.0..=1.0).contains(&x),
                        "{:?}",
                        s.point[i]
                    );
                }
                [0.0, 0.0, 1.0] => {
                    blue += 1;
                    assert!(z == 0.0 && y >= x - 1e-6, "{:?}", s.point[i]);
                }
                [0.0, 1.0, 0.0] => {
                    green += 1;
                    assert!((z - 1.0).abs() < 1e-6 && x / 2.0 + y <= 1.0 + 1e-6, "{:?}", s.point[i]);
                }
                other => panic!("albedo {other:?}"),
            }
        }
        // Stratified by area: exactly proportional up to one sample per triangle boundary.
        assert!(
            (red as i32 - 1000).abs() <= 1 && (blue as i32 - 1000).abs() <= 1,
            "{red} {blue}"
        );
        assert!((green as i32 - 2000).abs() <= 1, "{green}");
        // Uniform inside a triangle: the green one's mean is its centroid (2/3, 1/3).
        let mean = s.point.iter().filter(|p| p[2] > 0.5).fold([0.0f64; 2], |a, p| {
            [a[0] + p[0] as f64 / green as f64, a[1] + p[1] as f64 / green as f64]
        });
        assert!(
            (mean[0] - 2.0 / 3.0).abs() < 0.02 && (mean[1] - 1.0 / 3.0).abs() < 0.02,
            "{mean:?}"
        );
        // The same arguments draw the same points; another seed others.
        assert_eq!(draw(&m, &shader, 4000, 7, 11), s);
        assert_ne!(draw(&m, &shader, 4000, 8, 11).point, s.point);
    }

    #[test]
    fn a_mesh_without_area_has_no_samples() {
        let mut m = mesh();
        m.positions[5] = m.positions[4];
        m.positions[6] = m.positions[4];
        m.triangles.truncate(3);
        m.triangles.drain(0..2);
        m.tri_material = vec![2];
        m.corner_uvs.truncate(1);
        m.corner_normals.truncate(1);
        let shader = SurfaceShader::new(&m, NormalSource::AreaWeighted, TextureSampling::AlignCorners);
        assert!(draw(&m, &shader, 100, 0, 0).is_empty());
    }
}
