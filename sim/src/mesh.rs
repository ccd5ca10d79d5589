//! Mesh building blocks for the procedural shape families: parametric grids, primitives,
//! surfaces of revolution, extrusions, tube sweeps, plus transforms, normalisation and
//! area-weighted surface sampling.

use std::f32::consts::{PI, TAU};

use nalgebra::{Isometry3, Point3};
use rand::Rng;
pub use rcp_io::Mesh;

/// Grid surface over (u, v) in [0, 1]^2 with `nu` x `nv` vertices; `wrap_u`/`wrap_v` close the
/// grid (the last column/row connects to the first) so seams have no gap.
pub fn param_grid(
    nu: usize,
    nv: usize,
    wrap_u: bool,
    wrap_v: bool,
    f: impl Fn(f32, f32) -> [f32; 3],
) -> Mesh {
    let du = if wrap_u { nu } else { nu - 1 } as f32;
    let dv = if wrap_v { nv } else { nv - 1 } as f32;
    let mut m = Mesh::default();
    for j in 0..nv {
        for i in 0..nu {
            m.vertices.push(f(i as f32 / du, j as f32 / dv));
        }
    }
    let cu = if wrap_u { nu } else { nu - 1 };
    let cv = if wrap_v { nv } else { nv - 1 };
    for j in 0..cv {
        for i in 0..cu {
            let i1 = (i + 1) % nu;
            let j1 = (j + 1) % nv;
            let a = (j * nu + i) as u32;
            let b = (j * nu + i1) as u32;
            let c = (j1 * nu + i1) as u32;
            let d = (j1 * nu + i) as u32;
            m.triangles.push([a, b, c]);
            m.triangles.push([a, c, d]);
        }
    }
    m
}

pub fn append(dst: &mut Mesh, src: &Mesh) {
    let off = dst.vertices.len() as u32;
    dst.vertices.extend_from_slice(&src.vertices);
    dst.triangles.extend(
        src.triangles
            .iter()
            .map(|t| [t[0] + off, t[1] + off, t[2] + off]),
    );
}

pub fn merged(parts: &[Mesh]) -> Mesh {
    let mut m = Mesh::default();
    for p in parts {
        append(&mut m, p);
    }
    m
}

/// Scales per axis, then applies `iso`.
pub fn transformed(mut m: Mesh, scale: [f32; 3], iso: &Isometry3<f32>) -> Mesh {
    for v in &mut m.vertices {
        let p = iso * Point3::new(v[0] * scale[0], v[1] * scale[1], v[2] * scale[2]);
        *v = [p.x, p.y, p.z];
    }
    m
}

pub fn translated(mut m: Mesh, t: [f32; 3]) -> Mesh {
    for v in &mut m.vertices {
        v[0] += t[0];
        v[1] += t[1];
        v[2] += t[2];
    }
    m
}

pub fn scaled(mut m: Mesh, s: [f32; 3]) -> Mesh {
    for v in &mut m.vertices {
        v[0] *= s[0];
        v[1] *= s[1];
        v[2] *= s[2];
    }
    m
}

/// Axis-aligned box centred at `c` with half extents `h`.
pub fn cuboid(c: [f32; 3], h: [f32; 3]) -> Mesh {
    let mut m = Mesh::default();
    for k in 0..8 {
        m.vertices.push([
            c[0] + if k & 1 == 0 { -h[0] } else { h[0] },
            c[1] + if k & 2 == 0 { -h[1] } else { h[1] },
            c[2] + if k & 4 == 0 { -h[2] } else { h[2] },
        ]);
    }
    const FACES: [[u32; 4]; 6] = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    for f in FACES {
        m.triangles.push([f[0], f[1], f[2]]);
        m.triangles.push([f[0], f[2], f[3]]);
    }
    m
}

/// Surface of revolution about the y axis of a profile of (radius, height) samples; ends whose
/// radius is above zero are closed with a fan cap.
pub fn revolve(profile: &[[f32; 2]], segments: usize) -> Mesh {
    let n = profile.len();
    let mut m = param_grid(segments, n, true, false, |u, v| {
        let k = ((v * (n - 1) as f32).round() as usize).min(n - 1);
        let [r, y] = profile[k];
        let a = u * TAU;
        [r * a.cos(), y, r * a.sin()]
    });
    for (k, ring) in [(0usize, 0usize), (n - 1, n - 1)] {
        let [r, y] = profile[k];
        if r > 1e-4 {
            let centre = m.vertices.len() as u32;
            m.vertices.push([0.0, y, 0.0]);
            for i in 0..segments {
                let a = (ring * segments + i) as u32;
                let b = (ring * segments + (i + 1) % segments) as u32;
                m.triangles.push([centre, a, b]);
            }
        }
    }
    m
}

/// Cylinder (or frustum) along y from y0 to y1, radii r0 at y0 and r1 at y1, capped.
pub fn frustum(r0: f32, r1: f32, y0: f32, y1: f32, segments: usize) -> Mesh {
    revolve(&[[r0, y0], [r1, y1]], segments)
}

/// Cylinder of radius r between two points (capped).
pub fn rod(a: [f32; 3], b: [f32; 3], r: f32, segments: usize) -> Mesh {
    let d = nalgebra::Vector3::new(b[0] - a[0], b[1] - a[1], b[2] - a[2]);
    let len = d.norm().max(1e-6);
    let rot = nalgebra::UnitQuaternion::rotation_between(&nalgebra::Vector3::y(), &(d / len))
        .unwrap_or_else(|| {
            nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), PI)
        });
    let iso = Isometry3::from_parts(nalgebra::Translation3::new(a[0], a[1], a[2]), rot);
    transformed(frustum(r, r, 0.0, len, segments), [1.0; 3], &iso)
}

/// Signed power used by superquadrics: sign(x) |x|^e.
pub fn spow(x: f32, e: f32) -> f32 {
    x.signum() * x.abs().powf(e)
}

/// Superquadric (superellipsoid) with exponents e1 (latitude) and e2 (longitude), unit radii.
pub fn superquadric(e1: f32, e2: f32, n: usize) -> Mesh {
    // The pole rows collapse to one point each; their triangles have zero area, so neither the
    // rasteriser nor the surface sampler ever picks them.
    param_grid(n, n / 2 + 1, true, false, |u, v| {
        let lon = u * TAU - PI;
        let lat = v * PI - PI / 2.0;
        [
            spow(lat.cos(), e1) * spow(lon.cos(), e2),
            spow(lat.sin(), e1),
            spow(lat.cos(), e1) * spow(lon.sin(), e2),
        ]
    })
}

/// Supertoroid: major radius 1, minor radius `minor`, exponents e1, e2.
pub fn supertoroid(minor: f32, e1: f32, e2: f32, n: usize) -> Mesh {
    param_grid(n, n / 2, true, true, |u, v| {
        let a = u * TAU - PI;
        let b = v * TAU - PI;
        let ring = 1.0 + minor * spow(b.cos(), e1);
        [
            ring * spow(a.cos(), e2),
            minor * spow(b.sin(), e1),
            ring * spow(a.sin(), e2),
        ]
    })
}

/// Prism over a star-shaped polygon (radius per angle) from z = -h to z = +h, capped by fans from
/// the centre (valid because the polygon is star-shaped about it). `twist` turns the top
/// cross-section by that many radians, `taper` scales it.
pub fn extrude_star(radii: &[f32], h: f32, twist: f32, taper: f32, rings: usize) -> Mesh {
    let n = radii.len();
    let mut m = param_grid(n, rings.max(2), true, false, |u, v| {
        let k = ((u * n as f32).round() as usize) % n;
        let a = k as f32 / n as f32 * TAU + twist * v;
        let s = 1.0 + (taper - 1.0) * v;
        [
            radii[k] * s * a.cos(),
            radii[k] * s * a.sin(),
            -h + 2.0 * h * v,
        ]
    });
    let rows = rings.max(2);
    for (ring, z) in [(0usize, -h), (rows - 1, h)] {
        let centre = m.vertices.len() as u32;
        m.vertices.push([0.0, 0.0, z]);
        for i in 0..n {
            m.triangles.push([
                centre,
                (ring * n + i) as u32,
                (ring * n + (i + 1) % n) as u32,
            ]);
        }
    }
    m
}

/// Tube of radius r swept along a closed or open curve c(t), t in [0, 1].
pub fn tube(curve: impl Fn(f32) -> [f32; 3], r: f32, samples: usize, sides: usize) -> Mesh {
    use nalgebra::Vector3;
    let pts: Vec<Vector3<f32>> = (0..samples)
        .map(|i| {
            let p = curve(i as f32 / (samples - 1) as f32);
            Vector3::new(p[0], p[1], p[2])
        })
        .collect();
    // Parallel-transport frames avoid the twisting of Frenet frames at inflection points.
    let tangent = |i: usize| {
        let a = pts[i.saturating_sub(1)];
        let b = pts[(i + 1).min(samples - 1)];
        (b - a).try_normalize(1e-9).unwrap_or(Vector3::z())
    };
    let t0 = tangent(0);
    let mut normal = t0.cross(&Vector3::y());
    if normal.norm() < 1e-3 {
        normal = t0.cross(&Vector3::x());
    }
    normal = normal.normalize();
    let mut frames = Vec::with_capacity(samples);
    let mut prev_t = t0;
    for i in 0..samples {
        let t = tangent(i);
        let axis = prev_t.cross(&t);
        if axis.norm() > 1e-7 {
            let angle = prev_t.dot(&t).clamp(-1.0, 1.0).acos();
            let q = nalgebra::UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_normalize(axis),
                angle,
            );
            normal = q * normal;
        }
        prev_t = t;
        frames.push((normal, t.cross(&normal)));
    }
    param_grid(sides, samples, true, false, |u, v| {
        let i = ((v * (samples - 1) as f32).round() as usize).min(samples - 1);
        let (n1, n2) = frames[i];
        let a = u * TAU;
        let p = pts[i] + (n1 * a.cos() + n2 * a.sin()) * r;
        [p.x, p.y, p.z]
    })
}

/// Centres on the bounding-box centre and scales so the farthest vertex is at `radius`.
pub fn normalize_to_sphere(m: &mut Mesh, radius: f32) {
    if m.vertices.is_empty() {
        return;
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for v in &m.vertices {
        for k in 0..3 {
            lo[k] = lo[k].min(v[k]);
            hi[k] = hi[k].max(v[k]);
        }
    }
    let c = [
        (lo[0] + hi[0]) / 2.0,
        (lo[1] + hi[1]) / 2.0,
        (lo[2] + hi[2]) / 2.0,
    ];
    let mut r2 = 0f32;
    for v in &mut m.vertices {
        for k in 0..3 {
            v[k] -= c[k];
        }
        r2 = r2.max(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    }
    let s = radius / r2.sqrt().max(1e-9);
    for v in &mut m.vertices {
        for x in v.iter_mut() {
            *x *= s;
        }
    }
}

pub fn triangle_area(a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> f32 {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let w = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let x = u[1] * w[2] - u[2] * w[1];
    let y = u[2] * w[0] - u[0] * w[2];
    let z = u[0] * w[1] - u[1] * w[0];
    0.5 * (x * x + y * y + z * z).sqrt()
}

/// `n` points uniformly distributed over the surface (area-weighted triangle choice, uniform
/// barycentric coordinates), as ModelNet40's point sets are made.
pub fn sample_surface(m: &Mesh, n: usize, rng: &mut impl Rng) -> Vec<[f32; 3]> {
    let mut cdf = Vec::with_capacity(m.triangles.len());
    let mut total = 0f64;
    for t in &m.triangles {
        let [a, b, c] = t.map(|i| m.vertices[i as usize]);
        total += f64::from(triangle_area(a, b, c));
        cdf.push(total);
    }
    if total <= 0.0 {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let x = rng.random::<f64>() * total;
            let k = cdf.partition_point(|&c| c < x).min(cdf.len() - 1);
            let [a, b, c] = m.triangles[k].map(|i| m.vertices[i as usize]);
            let (mut r1, mut r2) = (rng.random::<f32>(), rng.random::<f32>());
            if r1 + r2 > 1.0 {
                r1 = 1.0 - r1;
                r2 = 1.0 - r2;
            }
            [
                a[0] + r1 * (b[0] - a[0]) + r2 * (c[0] - a[0]),
                a[1] + r1 * (b[1] - a[1]) + r2 * (c[1] - a[1]),
                a[2] + r1 * (b[2] - a[2]) + r2 * (c[2] - a[2]),
            ]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn area(m: &Mesh) -> f32 {
        m.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.vertices[i as usize]);
                triangle_area(a, b, c)
            })
            .sum()
    }

    #[test]
    fn primitive_areas_match_closed_forms() {
        let b = cuboid([0.0; 3], [1.0, 2.0, 3.0]);
        assert!((area(&b) - 8.0 * (2.0 + 3.0 + 6.0)).abs() < 1e-3);
        let s = superquadric(1.0, 1.0, 96);
        assert!(
            (area(&s) - 4.0 * PI).abs() / (4.0 * PI) < 0.01,
            "{}",
            area(&s)
        );
        let c = frustum(1.0, 1.0, 0.0, 2.0, 128);
        assert!((area(&c) - (2.0 * PI * 2.0 + 2.0 * PI)).abs() < 0.02);
    }

    #[test]
    fn surface_samples_lie_on_the_surface() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let m = cuboid([0.0; 3], [1.0, 0.5, 0.25]);
        for p in sample_surface(&m, 500, &mut rng) {
            let on = (p[0].abs() - 1.0).abs() < 1e-5
                || (p[1].abs() - 0.5).abs() < 1e-5
                || (p[2].abs() - 0.25).abs() < 1e-5;
            assert!(on && p[0].abs() <= 1.0 + 1e-5, "{p:?}");
        }
    }

    #[test]
    fn normalisation_puts_farthest_vertex_on_sphere() {
        let mut m = translated(cuboid([0.0; 3], [3.0, 1.0, 1.0]), [5.0, 5.0, 5.0]);
        normalize_to_sphere(&mut m, 1.0);
        let r = m
            .vertices
            .iter()
            .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
            .fold(0f32, f32::max);
        assert!((r - 1.0).abs() < 1e-5);
    }
}
