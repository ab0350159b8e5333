//! The seeded low-poly cars and the textured primitives of the embedded dataset.

use glam::{Vec2, Vec3};
use image::{Rgb, RgbImage};

use super::geometry::*;

// ---------------------------------------------------------------------------------------------
// Cars.

/// One PBR/MTL material per kind of surface; all sample the same palette texture.
pub(crate) const CAR_MATERIALS: [&str; 5] = ["body", "glass", "tyre", "rim", "light"];
pub(crate) const MAT_BODY: usize = 0;
pub(crate) const MAT_GLASS: usize = 1;
pub(crate) const MAT_TYRE: usize = 2;
pub(crate) const MAT_RIM: usize = 3;
pub(crate) const MAT_LIGHT: usize = 4;

/// Palette layout: PALETTE_GRID x PALETTE_GRID cells of PALETTE_CELL_PX pixels, row-major from the
/// top-left; cell k holds the colour of `Cell` number k, unused cells are mid grey.
pub(crate) const PALETTE_GRID: u32 = 4;
pub(crate) const PALETTE_CELL_PX: u32 = 16;

#[derive(Debug, Clone, Copy)]
pub(crate) enum Cell {
    Body = 0,
    Cabin,
    Glass,
    Tyre,
    Rim,
    Headlight,
    Taillight,
    /// A racing stripe (varied family only; the default cars leave the cell mid grey).
    Stripe,
}
pub(crate) const CELL_COUNT: usize = 8;

/// The palette's colour of a cell no part uses.
pub(crate) const UNUSED_CELL: [u8; 3] = [128, 128, 128];

pub(crate) fn cell_uv(cell: Cell) -> Paint {
    let k = cell as u32;
    let g = PALETTE_GRID as f32;
    Paint::Cell(Vec2::new(
        ((k % PALETTE_GRID) as f32 + 0.5) / g,
        ((k / PALETTE_GRID) as f32 + 0.5) / g,
    ))
}

pub(crate) const WHEEL_SEGMENTS: usize = 16;

/// Everything that varies between cars (metres, sRGB colours indexed by `Cell`).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CarParams {
    pub(crate) length: f32,
    pub(crate) width: f32,
    pub(crate) body_height: f32,
    pub(crate) wheel_radius: f32,
    pub(crate) wheel_width: f32,
    pub(crate) front_overhang: f32,
    pub(crate) rear_overhang: f32,
    pub(crate) cabin_length: f32,
    pub(crate) cabin_height: f32,
    pub(crate) cabin_shift: f32,
    pub(crate) cabin_top_width: f32,
    pub(crate) windshield_run: f32,
    pub(crate) rear_run: f32,
    /// The hood's drop, as a fraction of the body height, and its run (m).
    pub(crate) hood_drop: f32,
    pub(crate) hood_run: f32,
    /// (run, drop) of the rear top chamfer (m).
    pub(crate) trunk: (f32, f32),
    /// A stripe of this width (m) along the top, front to back.
    pub(crate) stripe: Option<f32>,
    pub(crate) colours: [[u8; 3]; CELL_COUNT],
}

pub(crate) fn car_params(seed: u64, index: usize) -> CarParams {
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
        hood_drop: 0.3,
        hood_run: 0.3,
        trunk: (0.15, 0.1),
        stripe: None,
        colours: [
            body,
            cabin,
            [90, 110, 130],
            [35, 35, 38],
            [190, 190, 195],
            [245, 240, 200],
            [200, 20, 20],
            UNUSED_CELL,
        ],
    }
}

/// The body styles of the varied family.
pub(crate) const STYLES: [&str; 6] = ["sedan", "hatchback", "wagon", "suv", "van", "coupe"];

/// Car `index` of the varied family (a category to train a generator on, issue 24): six body
/// styles with their own proportions, cabins and wheels, twelve paints, two-tone cabins, window
/// tints, rim finishes and stripes. Its stream is not the default family's, so those cars
/// are untouched. Returns the style's index and the parameters.
pub(crate) fn car_params_varied(seed: u64, index: usize) -> (usize, CarParams) {
    let mut rng = SplitMix64(mix64(seed ^ mix64(index as u64 + 1) ^ 0x7661_7269_6564));
    const PAINTS: [[u8; 3]; 12] = [
        [200, 30, 30],
        [30, 70, 190],
        [230, 190, 40],
        [40, 140, 70],
        [235, 235, 235],
        [30, 30, 35],
        [170, 175, 180],
        [235, 120, 30],
        [120, 40, 140],
        [20, 130, 150],
        [110, 70, 40],
        [150, 200, 60],
    ];
    let style = rng.below(STYLES.len() as u64) as usize;
    let pick = |rng: &mut SplitMix64| PAINTS[rng.below(PAINTS.len() as u64) as usize];
    let jitter =
        |c: [u8; 3], rng: &mut SplitMix64| c.map(|v| (v as i64 + rng.below(31) as i64 - 15).clamp(0, 255) as u8);
    let paint = pick(&mut rng);
    let body = jitter(paint, &mut rng);
    let cabin = match rng.below(4) {
        0 | 1 => body,
        2 => [240, 240, 240],
        _ => [25, 25, 28],
    };
    // (length, width, body height, wheel radius, cabin length / length, cabin height, cabin
    // shift / length, windshield and rear runs / cabin height, hood run, trunk run and drop)
    type R = (f32, f32);
    #[allow(clippy::type_complexity)]
    let ranges: [(R, R, R, R, R, R, R, R, R, R, R, R); 6] = [
        // sedan
        (
            (4.2, 4.9),
            (1.7, 1.9),
            (0.5, 0.65),
            (0.3, 0.36),
            (0.42, 0.52),
            (0.38, 0.48),
            (-0.08, -0.02),
            (0.8, 1.2),
            (0.5, 0.9),
            (0.35, 0.55),
            (0.25, 0.45),
            (0.08, 0.15),
        ),
        // hatchback
        (
            (3.6, 4.2),
            (1.65, 1.8),
            (0.5, 0.62),
            (0.29, 0.34),
            (0.5, 0.6),
            (0.42, 0.52),
            (-0.16, -0.1),
            (0.7, 1.1),
            (0.1, 0.3),
            (0.3, 0.45),
            (0.06, 0.12),
            (0.04, 0.08),
        ),
        // wagon
        (
            (4.4, 5.0),
            (1.75, 1.9),
            (0.52, 0.64),
            (0.31, 0.36),
            (0.6, 0.68),
            (0.42, 0.5),
            (-0.14, -0.08),
            (0.8, 1.1),
            (0.05, 0.2),
            (0.35, 0.5),
            (0.06, 0.12),
            (0.04, 0.08),
        ),
        // suv
        (
            (4.3, 4.9),
            (1.85, 2.0),
            (0.7, 0.9),
            (0.38, 0.45),
            (0.55, 0.65),
            (0.5, 0.65),
            (-0.1, -0.04),
            (0.5, 0.8),
            (0.1, 0.3),
            (0.35, 0.5),
            (0.1, 0.2),
            (0.06, 0.12),
        ),
        // van
        (
            (4.5, 5.2),
            (1.85, 2.0),
            (0.75, 0.95),
            (0.34, 0.4),
            (0.72, 0.8),
            (0.7, 0.9),
            (-0.08, -0.04),
            (0.4, 0.7),
            (0.02, 0.1),
            (0.2, 0.35),
            (0.05, 0.1),
            (0.04, 0.08),
        ),
        // coupe
        (
            (4.0, 4.6),
            (1.75, 1.9),
            (0.45, 0.55),
            (0.32, 0.36),
            (0.35, 0.45),
            (0.32, 0.4),
            (-0.06, 0.0),
            (1.1, 1.5),
            (0.9, 1.4),
            (0.4, 0.6),
            (0.2, 0.35),
            (0.08, 0.14),
        ),
    ];
    let (l, w, bh, wr, cl, ch, cs, wsr, rr, hr, tr, td) = ranges[style];
    let mut r = |x: R| rng.range(x.0, x.1);
    let length = r(l);
    let width = r(w);
    let body_height = r(bh);
    let wheel_radius = r(wr);
    let mut cabin_length = length * r(cl);
    let cabin_height = r(ch);
    let mut cabin_shift = length * r(cs);
    let mut windshield_run = cabin_height * r(wsr);
    let mut rear_run = cabin_height * r(rr);
    let hood_run = r(hr);
    let trunk = (r(tr), r(td));
    let front_overhang = wheel_radius + r((0.35, 0.6));
    let rear_overhang = wheel_radius + r((0.3, 0.55));
    let wheel_width = r((0.2, 0.28));
    let cabin_top_width = r((0.76, 0.92));
    let hood_drop = r((0.2, 0.4));
    // The cabin stays on the body's flat top (z from −L/2 + trunk run to L/2 − hood run, 2 cm
    // clear of each end) and its roof longer than 0.3 m.
    let (z0, z1) = (-length / 2.0 + trunk.0 + 0.02, length / 2.0 - hood_run - 0.02);
    cabin_shift = cabin_shift.clamp(z0 + 0.6, z1 - 0.6);
    cabin_length = cabin_length.min(2.0 * (cabin_shift - z0).min(z1 - cabin_shift));
    let runs = windshield_run + rear_run;
    if runs > cabin_length - 0.3 {
        let k = (cabin_length - 0.3) / runs;
        windshield_run *= k;
        rear_run *= k;
    }
    let tints = [[90, 110, 130], [40, 45, 55], [120, 150, 160]];
    let glass = tints[rng.below(3) as usize];
    let rims = [[190, 190, 195], [30, 30, 32], [200, 170, 90]];
    let rim = rims[rng.below(3) as usize];
    let stripe = (rng.below(100) < 35).then(|| rng.range(0.15, 0.35));
    let stripe_colour = match rng.below(3) {
        0 => [240, 240, 240],
        1 => [20, 20, 22],
        _ => pick(&mut rng),
    };
    let params = CarParams {
        length,
        width,
        body_height,
        wheel_radius,
        wheel_width,
        front_overhang,
        rear_overhang,
        cabin_length,
        cabin_height,
        cabin_shift,
        cabin_top_width,
        windshield_run,
        rear_run,
        hood_drop,
        hood_run,
        trunk,
        stripe,
        colours: [
            body,
            cabin,
            glass,
            [35, 35, 38],
            rim,
            [245, 240, 200],
            [200, 20, 20],
            if stripe.is_some() { stripe_colour } else { UNUSED_CELL },
        ],
    };
    (style, params)
}

pub(crate) fn palette_image(p: &CarParams) -> RgbImage {
    RgbImage::from_fn(
        PALETTE_GRID * PALETTE_CELL_PX,
        PALETTE_GRID * PALETTE_CELL_PX,
        |x, y| {
            let k = ((y / PALETTE_CELL_PX) * PALETTE_GRID + x / PALETTE_CELL_PX) as usize;
            Rgb(p.colours.get(k).copied().unwrap_or(UNUSED_CELL))
        },
    )
}

pub(crate) fn build_car(p: &CarParams) -> Vec<Part> {
    let (hl, hw) = (p.length / 2.0, p.width / 2.0);
    let yb = p.wheel_radius * 0.55; // ground clearance
    let yt = yb + p.body_height;
    let chamfer = 0.08; // bottom corners
    let hood_drop = p.body_height * p.hood_drop;
    let hood_run = p.hood_run;
    let trunk = p.trunk; // (run, drop) of the rear top chamfer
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

    // A stripe: a thin box on the body's flat top, from the trunk's chamfer to the hood's, 8 mm
    // proud (where the cabin sits on it, the cabin hides it).
    if let Some(width) = p.stripe {
        let (lo, hi) = (
            v(-width / 2.0, yt - 0.01, -hl + trunk.0),
            v(width / 2.0, yt + 0.008, hl - hood_run),
        );
        let mut stripe = Part::at("stripe", MAT_BODY, (lo + hi) / 2.0, false);
        stripe.mesh.add_box(lo, hi, cell_uv(Cell::Stripe));
        parts.push(stripe);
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
pub(crate) fn checker_cube() -> Part {
    let mut cube = Part::at("checker_cube", 0, Vec3::ZERO, false);
    cube.mesh.add_box(Vec3::splat(-0.5), Vec3::splat(0.5), Paint::FaceUnit);
    cube
}

/// 8x8 checker on 128x128; the top-left square is red so a flipped v is visible.
pub(crate) fn checker_image() -> RgbImage {
    RgbImage::from_fn(128, 128, |x, y| match (x / 16, y / 16) {
        (0, 0) => Rgb([220, 40, 40]),
        (i, j) if (i + j) % 2 == 0 => Rgb([235, 235, 235]),
        _ => Rgb([40, 40, 48]),
    })
}

/// Unit sphere, 32 segments x 16 stacks, smooth normals. u runs 0..2 around so the texture
/// repeats twice (exercises REPEAT); v runs 0 (north) .. 1 (south).
pub(crate) fn uv_sphere() -> Part {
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
pub(crate) fn stripe_image() -> RgbImage {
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
pub(crate) fn plain_torus() -> Part {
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
