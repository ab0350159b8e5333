//! Tests of `mod.rs`.

use super::*;

/// splitmix64, enough for seeded test cases.
fn rng(state: &mut u64) -> f32 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
}

/// An n × n grid of squares, two triangles each, of side `size` in all, centred on the
/// origin in the plane z = 0.
fn square_grid(n: u32, size: f32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let mut p = Vec::new();
    for i in 0..=n {
        for j in 0..=n {
            p.push(Vec3::new(
                (i as f32 / n as f32 - 0.5) * size,
                (j as f32 / n as f32 - 0.5) * size,
                0.0,
            ));
        }
    }
    let id = |i: u32, j: u32| i * (n + 1) + j;
    let t = (0..n)
        .flat_map(|i| {
            (0..n).flat_map(move |j| {
                [
                    [id(i, j), id(i + 1, j), id(i + 1, j + 1)],
                    [id(i, j), id(i + 1, j + 1), id(i, j + 1)],
                ]
            })
        })
        .collect();
    (p, t)
}

/// A seeded stream of draws, each the mix64 of the one before (the tests of SIMD builds
/// against portable ones).
pub(crate) fn draws(seed: u64) -> impl FnMut() -> u64 {
    let mut state = seed;
    move || {
        state = crate::rng::mix64(state);
        state
    }
}

/// A closed UV sphere: every edge shared by exactly two triangles.
pub(crate) fn sphere(n_lat: u32, n_lon: u32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let mut p = vec![Vec3::Y];
    for i in 1..n_lat {
        let th = std::f32::consts::PI * i as f32 / n_lat as f32;
        for j in 0..n_lon {
            let ph = std::f32::consts::TAU * j as f32 / n_lon as f32;
            p.push(Vec3::new(th.sin() * ph.cos(), th.cos(), th.sin() * ph.sin()));
        }
    }
    p.push(-Vec3::Y);
    let south = p.len() as u32 - 1;
    let ring = |i: u32, j: u32| 1 + (i - 1) * n_lon + (j % n_lon);
    let mut t = Vec::new();
    for j in 0..n_lon {
        t.push([0, ring(1, j + 1), ring(1, j)]);
        t.push([south, ring(n_lat - 1, j), ring(n_lat - 1, j + 1)]);
    }
    for i in 1..n_lat - 1 {
        for j in 0..n_lon {
            t.push([ring(i, j), ring(i, j + 1), ring(i + 1, j + 1)]);
            t.push([ring(i, j), ring(i + 1, j + 1), ring(i + 1, j)]);
        }
    }
    (p, t)
}

#[test]
fn bvh_matches_brute_force_on_random_rays() {
    let mut s = 7u64;
    let (pos, tris) = sphere_with_inner_triangles(12, 24, 200, &mut s);
    // Every preset on this CPU's build of the traversal, and medium on the portable one.
    let mut casters: Vec<(BvhPreset, RayCaster)> = BvhPreset::ALL
        .map(|p| (p, RayCaster::build(&pos, &tris, p)))
        .into_iter()
        .collect();
    let mut portable = RayCaster::build(&pos, &tris, BvhPreset::MediumBuild);
    portable.avx2 = false;
    casters.push((BvhPreset::MediumBuild, portable));
    for (preset, rc) in casters {
        let mut hits = Vec::new();
        let mut batch = Vec::new();
        let mut want_batch = Vec::new();
        for _ in 0..2000 {
            let o = Vec3::new(rng(&mut s), rng(&mut s), rng(&mut s)) * 6.0 - 3.0;
            let d = (Vec3::new(rng(&mut s), rng(&mut s), rng(&mut s)) * 2.0 - 1.0).normalize();
            let got = rc.closest(o, d, f32::INFINITY);
            let want = brute_force_closest(&pos, &tris, o, d);
            batch.push([o.x, o.y, o.z, d.x, d.y, d.z]);
            want_batch.push(got);
            assert_eq!(got.map(|h| h.t), want.map(|h| h.t), "{preset:?} o={o} d={d}");
            rc.hits(o, d, f32::INFINITY, 4, &mut hits);
            assert_eq!(hits, brute_force_hits(&pos, &tris, o, d, 4), "{preset:?} o={o} d={d}");
            assert!(hits.windows(2).all(|w| w[0].t < w[1].t), "ascending, distinct");
        }
        let mut got_batch = vec![None; batch.len()];
        rc.closest_rays(&batch, &mut got_batch);
        assert_eq!(
            got_batch, want_batch,
            "{preset:?}: the batch query answers as closest() does"
        );
    }
}

/// A sphere with `inner` random triangles inside it, so that rays meet several surfaces.
fn sphere_with_inner_triangles(n_lat: u32, n_lon: u32, inner: usize, s: &mut u64) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let (mut pos, mut tris) = sphere(n_lat, n_lon);
    for _ in 0..inner {
        let base = pos.len() as u32;
        let c = Vec3::new(rng(s), rng(s), rng(s)) * 1.2 - 0.6;
        for _ in 0..3 {
            pos.push(c + Vec3::new(rng(s), rng(s), rng(s)) * 0.3 - 0.15);
        }
        tris.push([base, base + 1, base + 2]);
    }
    (pos, tris)
}

/// [`square_grid`] three times over: triangles n..2n are triangles 0..n again, and 2n..3n
/// the same triangles once more, each starting at another corner (the same triangle, other
/// bits). Every hit is a three-way tie at one distance.
fn tripled_grid(n: u32, size: f32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let (pos, mut tris) = square_grid(n, size);
    let m = tris.len();
    for copy in 1..3 {
        for i in 0..m {
            let t = tris[i];
            tris.push(if copy == 1 { t } else { [t[1], t[2], t[0]] });
        }
    }
    (pos, tris)
}

/// The pixel rays of a pinhole camera at `eye` looking at the origin, `w` × `h`, row by
/// row (as `raycast --cameras` orders them), over a field of view of `fov` radians.
fn pinhole_rays(eye: Vec3, w: u32, h: u32, fov: f32) -> Vec<[f32; 6]> {
    let fwd = (-eye).normalize();
    let right = fwd.cross(Vec3::Z).try_normalize().unwrap_or(Vec3::X);
    let up = right.cross(fwd);
    let half = (fov * 0.5).tan();
    let mut rays = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let px = ((x as f32 + 0.5) / w as f32 * 2.0 - 1.0) * half;
            let py = (1.0 - (y as f32 + 0.5) / h as f32 * 2.0) * half;
            let d = (fwd + right * px + up * py).normalize();
            rays.push([eye.x, eye.y, eye.z, d.x, d.y, d.z]);
        }
    }
    rays
}

/// How many runs of eight rays the packet traversal takes (the others go one by one).
#[cfg(target_arch = "x86_64")]
fn packets_taken(rays: &[[f32; 6]]) -> usize {
    if !has_avx2() {
        return 0;
    }
    let mut p = packet::Packet::new(LEAD);
    let runs = rays.as_chunks::<{ packet::LANES }>().0;
    // SAFETY: the CPU reports AVX2.
    runs.iter().filter(|run| unsafe { p.fill(run) }).count()
}

/// `closest_rays` against `closest` ray by ray, every field to the bit.
fn assert_batch_is_single(rc: &RayCaster, rays: &[[f32; 6]], what: &str) {
    let mut got = vec![None; rays.len()];
    rc.closest_rays(rays, &mut got);
    let bits = |h: Option<Hit>| h.map(|h| (h.t.to_bits(), h.tri, h.u.to_bits(), h.v.to_bits()));
    for (i, (r, g)) in rays.iter().zip(&got).enumerate() {
        let want = rc.closest(Vec3::new(r[0], r[1], r[2]), Vec3::new(r[3], r[4], r[5]), f32::INFINITY);
        assert_eq!(bits(*g), bits(want), "{what}: ray {i} {r:?}");
    }
}

#[test]
fn packets_of_camera_rays_answer_as_single_rays_do() {
    // A sphere with triangles inside it (several surfaces per ray), and a grid three times
    // over (every hit a three-way tie, which the smallest id must win), seen by cameras from
    // eight directions, one in each octant of view directions, and along the axes (rays in
    // the axis planes, zero direction components).
    let (pos, tris) = sphere_with_inner_triangles(16, 32, 300, &mut 5u64);
    let (grid, cells) = tripled_grid(16, 1.6);
    let mut eyes: Vec<Vec3> = Vec::new();
    for sx in [-1.0, 1.0] {
        for sy in [-1.0, 1.0] {
            for sz in [-1.0, 1.0] {
                eyes.push(Vec3::new(sx * 2.1, sy * 2.7, sz * 3.3));
            }
        }
    }
    eyes.extend([
        Vec3::X * 3.0,
        -Vec3::Y * 3.0,
        Vec3::new(0.0, 0.001, 3.0),
        -Vec3::Z * 3.0,
    ]);
    for (mesh, (pos, tris)) in [("sphere", (&pos, &tris)), ("grid x3", (&grid, &cells))] {
        for preset in [BvhPreset::FastBuild, BvhPreset::MediumBuild] {
            let rc = RayCaster::build(pos, tris, preset);
            let mut packets = 0;
            let mut runs = 0;
            for (e, &eye) in eyes.iter().enumerate() {
                let rays = pinhole_rays(eye, 48, 40, 0.9);
                assert_batch_is_single(&rc, &rays, &format!("{mesh} {preset:?} eye {e}"));
                #[cfg(target_arch = "x86_64")]
                {
                    packets += packets_taken(&rays);
                }
                runs += rays.len() / 8;
                // Hits where brute force has them, on a sample.
                for r in rays.iter().step_by(37) {
                    let (o, d) = (Vec3::new(r[0], r[1], r[2]), Vec3::new(r[3], r[4], r[5]));
                    let want = brute_force_closest(pos, tris, o, d).map(|h| (h.t.to_bits(), h.tri));
                    let got = rc.closest(o, d, f32::INFINITY).map(|h| (h.t.to_bits(), h.tri));
                    assert_eq!(got, want, "{mesh} {preset:?} eye {e}");
                }
            }
            // The packets were really taken: most runs of a camera's rays share an octant and
            // a dominant axis.
            if cfg!(target_arch = "x86_64") && has_avx2() {
                assert!(packets * 10 > runs * 8, "{mesh}: {packets} of {runs} runs as packets");
            }
        }
    }
}

#[test]
fn packets_of_odd_rays_answer_as_single_rays_do() {
    // Runs of eight that the packet turns away (mixed octants, mixed dominant axes, a NaN or
    // infinite origin, an infinite or zero direction) or takes with edge cases (rays through
    // vertices and edges, exactly along the axes, identical rays), and a tail of fewer
    // than eight.
    let (p, t) = sphere(10, 20);
    let rc = RayCaster::build(&p, &t, BvhPreset::MediumBuild);
    let mut rays: Vec<[f32; 6]> = Vec::new();
    let ray = |o: Vec3, d: Vec3| [o.x, o.y, o.z, d.x, d.y, d.z];
    // Through every vertex and edge midpoint, eight rays per target from one origin.
    for (i, tri) in t.iter().enumerate().step_by(3) {
        let target = (p[tri[0] as usize] + p[tri[1] as usize]) * 0.5;
        let o = target * 3.0 + Vec3::new(0.01, 0.02, 0.03) * (i % 5) as f32;
        for k in 0..8 {
            let aim = if k % 2 == 0 { target } else { p[tri[k % 3] as usize] };
            rays.push(ray(o, (aim - o).normalize()));
        }
    }
    // Exactly along each axis, eight parallel rays in a row, both ways.
    for axis in [Vec3::X, Vec3::Y, Vec3::Z] {
        for sign in [1.0, -1.0] {
            let d = axis * sign;
            let side = if axis == Vec3::X { Vec3::Y } else { Vec3::X };
            for k in 0..8 {
                rays.push(ray(-d * 3.0 + side * (k as f32 * 0.1 - 0.35), d));
            }
        }
    }
    // Eight identical rays; then one odd lane in otherwise coherent runs.
    rays.extend(std::iter::repeat_n(ray(Vec3::new(0.2, -3.0, 0.1), Vec3::Y), 8));
    let odd = [
        ray(Vec3::new(0.0, 3.0, 0.0), -Vec3::Y), // another octant
        ray(Vec3::new(-3.0, 0.0, 0.0), Vec3::new(1.0, 0.0, 0.9).normalize()), // another axis
        ray(Vec3::new(f32::NAN, 0.0, -3.0), Vec3::Z),
        ray(Vec3::new(f32::INFINITY, 0.0, -3.0), Vec3::Z),
        ray(Vec3::new(0.0, 0.0, -3.0), Vec3::new(0.0, 0.0, f32::INFINITY)),
        ray(Vec3::new(0.0, 0.0, -3.0), Vec3::ZERO),
        ray(Vec3::new(0.0, 0.0, -3.0), Vec3::new(-0.0, -0.0, 1.0)),
    ];
    for o in odd {
        for k in 0..8 {
            if k == 5 {
                rays.push(o);
            } else {
                rays.push(ray(Vec3::new(k as f32 * 0.05, 0.01, -3.0), Vec3::Z));
            }
        }
    }
    rays.extend_from_within(..5);
    assert_batch_is_single(&rc, &rays, "odd rays");
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        assert!(
            packets_taken(&rays) > rays.len() / 8 / 2,
            "most of these runs are packets"
        );
    }
}

#[test]
fn of_coincident_triangles_the_smallest_id_is_the_hit() {
    // A grid of triangles, then the same triangles again (ids n..2n) and a third time
    // (2n..3n): every hit is a three-way tie at one distance, and which copy a traversal
    // meets first depends on the BVH. The answer must not: the smallest id, as brute force.
    let (pos, tris) = tripled_grid(24, 1.0);
    let n = tris.len() / 3;
    let mut s = 11u64;
    for preset in BvhPreset::ALL {
        let rc = RayCaster::build(&pos, &tris, preset);
        for _ in 0..400 {
            let o = Vec3::new(rng(&mut s) - 0.5, rng(&mut s) - 0.5, 2.0);
            let target = Vec3::new(rng(&mut s) - 0.5, rng(&mut s) - 0.5, 0.0);
            let d = (target - o).normalize();
            let got = rc.closest(o, d, f32::INFINITY).expect("aimed at the grid");
            let want = brute_force_closest(&pos, &tris, o, d).expect("aimed at the grid");
            // The exact copy ties with the original to the bit, so it can never win; the
            // rotated one may round nearer.
            assert!(
                !(n..2 * n).contains(&(got.tri as usize)),
                "{preset:?}: copy {} won",
                got.tri
            );
            assert_eq!(got, want, "{preset:?} o={o} d={d}");
        }
    }
}

#[test]
fn stats_count_every_triangle_once_and_the_root_box_as_one() {
    let (p, t) = sphere(16, 32);
    let rc = RayCaster::build(&p, &t, BvhPreset::MediumBuild);
    let s = rc.stats();
    // Lanes used in all packs: every triangle once (no spatial splits in this preset).
    let used = (s.pack_fill * (wide::PACK * s.packs) as f64).round() as usize;
    assert_eq!(used, t.len());
    assert!(s.leaves <= s.packs && s.packs <= 8 * s.leaves, "{s:?}");
    // The root's box is the scene's: it contributes exactly 1, every other node less.
    assert!(s.node_sah >= 1.0 && s.node_sah < s.nodes as f64, "{s:?}");
    // A line through a sphere's box meets at least the packs of the surface it crosses.
    assert!(s.pack_sah > 1.0, "{s:?}");
    assert!(s.node_fill > 0.0 && s.node_fill <= 1.0, "{s:?}");
}

#[test]
fn barycentrics_reconstruct_the_hit_point() {
    let (p, t) = sphere(8, 16);
    let rc = RayCaster::build(&p, &t, BvhPreset::MediumBuild);
    let mut s = 3u64;
    for _ in 0..500 {
        let o = Vec3::new(rng(&mut s), rng(&mut s), rng(&mut s)) * 0.2 + Vec3::new(0.0, 0.0, -4.0);
        let target = Vec3::new(rng(&mut s), rng(&mut s), rng(&mut s)) - 0.5;
        let d = (target - o).normalize();
        let h = rc.closest(o, d, f32::INFINITY).expect("aimed inside the sphere");
        let [a, b, c] = t[h.tri as usize].map(|i| p[i as usize]);
        let q = a * (1.0 - h.u - h.v) + b * h.u + c * h.v;
        assert!((q - (o + d * h.t)).length() < 1e-5, "{q} vs {}", o + d * h.t);
    }
}

#[test]
fn rays_through_vertices_and_edges_never_slip_through() {
    // Rays aimed exactly at every vertex and edge midpoint of a closed mesh, from axis-aligned
    // and oblique directions, must hit: the watertight guarantee.
    let (p, t) = sphere(10, 20);
    let rc = RayCaster::build(&p, &t, BvhPreset::MediumBuild);
    let mut targets: Vec<Vec3> = p.clone();
    for tri in &t {
        for k in 0..3 {
            targets.push((p[tri[k] as usize] + p[tri[(k + 1) % 3] as usize]) * 0.5);
        }
    }
    let dirs = [
        Vec3::X,
        Vec3::Y,
        Vec3::Z,
        -Vec3::X,
        Vec3::new(1.0, 1.0, 0.0).normalize(),
        Vec3::new(0.3, -0.5, 0.8).normalize(),
    ];
    let mut misses = 0;
    for &target in &targets {
        for &d in &dirs {
            // Through an interior point, along (often exactly) axis-plane directions.
            let o = target * 0.5 - d * 3.0;
            let d1 = (target * 0.5 - o).normalize();
            if rc.closest(o, d1, f32::INFINITY).is_none() {
                misses += 1;
            }
            // Exactly through the vertex or edge point itself, from outside.
            let o = target + target.normalize() * 2.0 + d * 0.5;
            let d2 = (target - o).normalize();
            if rc.closest(o, d2, f32::INFINITY).is_none() {
                misses += 1;
            }
        }
    }
    assert_eq!(misses, 0);
}

#[test]
fn the_column_test_is_the_scalar_test_to_the_bit() {
    // Rays at the corners, edge midpoints and random points of a closed sphere's triangles,
    // of thin and degenerate ones, from axis-aligned and oblique directions of both signs:
    // hits, misses, exact-zero edge functions (the f64 path) and t limits on both sides.
    let (p, t) = sphere(6, 9);
    let mut tris: Vec<[Vec3A; 3]> = t.iter().map(|f| f.map(|v| Vec3A::from(p[v as usize]))).collect();
    tris.push([Vec3A::ZERO, Vec3A::X, Vec3A::X * 2.0]);
    tris.push([Vec3A::ZERO, Vec3A::ZERO, Vec3A::Y]);
    tris.push([Vec3A::ZERO, Vec3A::new(1.0, 1e-7, 0.0), Vec3A::new(2.0, 0.0, 1e-7)]);
    tris.push([Vec3A::splat(f32::NAN), Vec3A::X, Vec3A::Y]);
    let mut state = 7u64;
    let dirs = [
        Vec3A::X,
        -Vec3A::Y,
        Vec3A::Z,
        -Vec3A::Z,
        Vec3A::new(1.0, -1.0, 0.0),
        Vec3A::new(0.3, -0.5, 0.8),
    ];
    let (mut n, mut hits, mut zeros) = (0, 0, 0);
    for tri in &tris {
        let cols = columns(tri);
        let mut targets = vec![tri[0], tri[1], tri[2]];
        targets.extend((0..3).map(|k| (tri[k] + tri[(k + 1) % 3]) * 0.5));
        for _ in 0..4 {
            let (a, b) = (rng(&mut state), rng(&mut state));
            targets.push(tri[0] + (tri[1] - tri[0]) * a + (tri[2] - tri[0]) * (b * (1.0 - a)));
            targets.push(Vec3A::new(rng(&mut state), rng(&mut state), rng(&mut state)) * 2.0 - 1.0);
        }
        for &target in &targets {
            for d in dirs {
                let d = d.normalize();
                for back in [3.0, 0.5] {
                    let origin = target - d * back;
                    let s = Shear::new(origin, d);
                    zeros += {
                        let a = (tri[0] - origin).to_array();
                        let (b, c) = ((tri[1] - origin).to_array(), (tri[2] - origin).to_array());
                        let sh = |v: [f32; 3]| (v[s.kx] - s.sx * v[s.kz], v[s.ky] - s.sy * v[s.kz]);
                        let ((ax, ay), (bx, by), (cx, cy)) = (sh(a), sh(b), sh(c));
                        (cx * by - cy * bx == 0.0 || ax * cy - ay * cx == 0.0 || bx * ay - by * ax == 0.0) as usize
                    };
                    for (t_min, t_max) in [(0.0, f32::INFINITY), (LEAD, f32::INFINITY), (0.0, back), (back, 10.0)] {
                        let want = intersect_watertight(&s, tri, t_min, t_max);
                        let got = intersect_columns(&s, &cols, t_min, t_max);
                        let bits =
                            |h: Option<(f32, f32, f32)>| h.map(|(t, u, v)| [t.to_bits(), u.to_bits(), v.to_bits()]);
                        assert_eq!(
                            bits(got),
                            bits(want),
                            "{tri:?} from {origin} along {d}, t in ({t_min}, {t_max})"
                        );
                        n += 1;
                        hits += want.is_some() as usize;
                    }
                }
            }
        }
    }
    assert!(hits > n / 10 && hits < n * 9 / 10, "{hits} hits of {n} tests");
    assert!(zeros > 100, "only {zeros} rays met an exact-zero edge function");
}

#[test]
fn surfaces_next_to_the_origin_are_found() {
    // obvhs skips boxes that end within 1e-4 (absolute) of the origin: a flat patch of tiny
    // triangles closer than that must still be hit, by closest and k-hit queries alike.
    let (p, t) = square_grid(20, 2e-4);
    let rc = RayCaster::build(&p, &t, BvhPreset::MediumBuild);
    let mut hits = Vec::new();
    for gap in [1e-6f32, 1e-5, 5e-5, 2e-4] {
        let o = Vec3::new(3.3e-6, -1.7e-6, -gap);
        let h = rc.closest(o, Vec3::Z, f32::INFINITY).expect("the patch is right ahead");
        assert!((h.t - gap).abs() < 1e-8, "gap {gap}: t {}", h.t);
        rc.hits(o, Vec3::Z, f32::INFINITY, 4, &mut hits);
        assert_eq!(hits.len(), 1, "gap {gap}");
    }
}

#[test]
fn grid_terrain_rays_in_axis_planes_hit() {
    // The case that broke obvhs's own test: a flat grid, camera rays lying exactly in the
    // axis planes through its vertices.
    let n = 16;
    let mut p = Vec::new();
    for i in 0..=n {
        for j in 0..=n {
            p.push(Vec3::new(
                i as f32 / n as f32 * 2.0 - 1.0,
                0.0,
                j as f32 / n as f32 * 2.0 - 1.0,
            ));
        }
    }
    let id = |i: u32, j: u32| i * (n + 1) + j;
    let mut t = Vec::new();
    for i in 0..n {
        for j in 0..n {
            t.push([id(i, j), id(i, j + 1), id(i + 1, j + 1)]);
            t.push([id(i, j), id(i + 1, j + 1), id(i + 1, j)]);
        }
    }
    let rc = RayCaster::build(&p, &t, BvhPreset::MediumBuild);
    let mut misses = 0;
    for i in 1..n {
        for j in 1..4 * n {
            let x = i as f32 / n as f32 * 2.0 - 1.0;
            let z = j as f32 / (4 * n) as f32 * 2.0 - 1.0;
            let o = Vec3::new(x, 2.0, -3.0);
            let d = (Vec3::new(x, 0.0, z) - o).normalize();
            if rc.closest(o, d, f32::INFINITY).is_none() {
                misses += 1;
            }
        }
    }
    assert_eq!(misses, 0);
}
