//! Procedural shape families. Training and validation use disjoint families, as the paper's
//! ModelNet40 protocol holds out whole categories.

use std::f32::consts::{PI, TAU};

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rand::Rng;

use crate::mesh::*;

/// A family of shapes; each `build` call draws a new member from the family's parameter space.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Family {
    // Training families.
    Superquadric,
    Revolved,
    Extrusion,
    Blob,
    Chair,
    Table,
    Car,
    PrimitiveUnion,
    Cabinet,
    // Validation families.
    Supertoroid,
    Lamp,
    Spring,
    Airplane,
    Sofa,
    Bookshelf,
    Stairs,
}

pub const TRAIN_FAMILIES: &[Family] = &[
    Family::Superquadric,
    Family::Revolved,
    Family::Extrusion,
    Family::Blob,
    Family::Chair,
    Family::Table,
    Family::Car,
    Family::PrimitiveUnion,
    Family::Cabinet,
];

pub const VALIDATION_FAMILIES: &[Family] = &[
    Family::Supertoroid,
    Family::Lamp,
    Family::Spring,
    Family::Airplane,
    Family::Sofa,
    Family::Bookshelf,
    Family::Stairs,
];

fn log_uniform(rng: &mut impl Rng, lo: f32, hi: f32) -> f32 {
    (rng.random_range(lo.ln()..hi.ln())).exp()
}

fn random_rotation(rng: &mut impl Rng) -> UnitQuaternion<f32> {
    // Uniform on SO(3) (Shoemake).
    let (u1, u2, u3): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        a * (TAU * u2).sin(),
        a * (TAU * u2).cos(),
        b * (TAU * u3).sin(),
        b * (TAU * u3).cos(),
    ))
}

impl Family {
    /// A new member of the family, roughly centred, about unit size (normalise before use).
    pub fn build(self, rng: &mut impl Rng) -> Mesh {
        match self {
            Family::Superquadric => {
                let e1 = log_uniform(rng, 0.25, 2.0);
                let e2 = log_uniform(rng, 0.25, 2.0);
                let s = [
                    rng.random_range(0.4..1.0),
                    rng.random_range(0.4..1.0),
                    rng.random_range(0.4..1.0),
                ];
                scaled(superquadric(e1, e2, 48), s)
            }
            Family::Revolved => revolved(rng),
            Family::Extrusion => extrusion(rng),
            Family::Blob => blob(rng),
            Family::Chair => chair(rng),
            Family::Table => table(rng),
            Family::Car => car(rng),
            Family::PrimitiveUnion => primitive_union(rng),
            Family::Cabinet => cabinet(rng),
            Family::Supertoroid => {
                let minor = rng.random_range(0.15..0.5);
                let m = supertoroid(
                    minor,
                    log_uniform(rng, 0.3, 2.0),
                    log_uniform(rng, 0.3, 2.0),
                    48,
                );
                scaled(
                    m,
                    [1.0, rng.random_range(0.6..1.6), rng.random_range(0.6..1.0)],
                )
            }
            Family::Lamp => lamp(rng),
            Family::Spring => spring(rng),
            Family::Airplane => airplane(rng),
            Family::Sofa => sofa(rng),
            Family::Bookshelf => bookshelf(rng),
            Family::Stairs => stairs(rng),
        }
    }
}

/// Smooth radius profile through random control radii (cosine interpolation).
fn smooth_profile(ctrl: &[f32], height: f32, rings: usize) -> Vec<[f32; 2]> {
    (0..rings)
        .map(|i| {
            let t = i as f32 / (rings - 1) as f32 * (ctrl.len() - 1) as f32;
            let k = (t.floor() as usize).min(ctrl.len() - 2);
            let f = t - k as f32;
            let w = (1.0 - (f * PI).cos()) / 2.0;
            let r = ctrl[k] * (1.0 - w) + ctrl[k + 1] * w;
            [r, -height / 2.0 + height * i as f32 / (rings - 1) as f32]
        })
        .collect()
}

fn revolved(rng: &mut impl Rng) -> Mesh {
    let n = rng.random_range(3..7);
    let mut ctrl: Vec<f32> = (0..n).map(|_| rng.random_range(0.15..0.6)).collect();
    // Bottles get a neck, bowls a wide mouth, vases stay free.
    match rng.random_range(0..3) {
        0 => {
            let last = ctrl.len() - 1;
            ctrl[last] = rng.random_range(0.05..0.12);
        }
        1 => {
            ctrl[0] = rng.random_range(0.1..0.3);
            let last = ctrl.len() - 1;
            ctrl[last] = rng.random_range(0.5..0.8);
        }
        _ => {}
    }
    let h = rng.random_range(0.6..2.0);
    revolve(&smooth_profile(&ctrl, h, 24), 40)
}

fn star_radii(rng: &mut impl Rng) -> Vec<f32> {
    let n = 96;
    let kind = rng.random_range(0..4);
    let sides = rng.random_range(3..9) as f32;
    let inner = rng.random_range(0.35..0.8);
    let phase: f32 = rng.random_range(0.0..TAU);
    let noise: Vec<(f32, f32, f32)> = (0..4)
        .map(|k| {
            (
                (k + 2) as f32,
                rng.random_range(0.0..0.12),
                rng.random_range(0.0..TAU),
            )
        })
        .collect();
    (0..n)
        .map(|i| {
            let a = i as f32 / n as f32 * TAU + phase;
            match kind {
                // Regular polygon: distance to the edge along angle a.
                0 => {
                    let sector = TAU / sides;
                    let local = a.rem_euclid(sector) - sector / 2.0;
                    (sector / 2.0).cos() / local.cos()
                }
                // Star.
                1 => {
                    let t = (a * sides / TAU).fract();
                    let tri = 1.0 - (2.0 * t - 1.0).abs();
                    inner + (1.0 - inner) * tri
                }
                // Gear.
                2 => {
                    if (a * sides * 2.0 / TAU).fract() < 0.5 {
                        1.0
                    } else {
                        0.8
                    }
                }
                // Smooth random outline.
                _ => {
                    0.7 + noise
                        .iter()
                        .map(|(f, amp, ph)| amp * (f * a + ph).sin())
                        .sum::<f32>()
                }
            }
        })
        .collect()
}

fn extrusion(rng: &mut impl Rng) -> Mesh {
    let radii = star_radii(rng);
    let h = rng.random_range(0.1..1.0);
    let twist = if rng.random_bool(0.3) {
        rng.random_range(-1.2..1.2)
    } else {
        0.0
    };
    let taper = if rng.random_bool(0.3) {
        rng.random_range(0.3..1.0)
    } else {
        1.0
    };
    extrude_star(&radii, h, twist, taper, 12)
}

fn blob(rng: &mut impl Rng) -> Mesh {
    blob_with_resolution(rng, 48)
}

/// Noise-displaced sphere with `n` segments around (tree canopies use a coarse one).
pub(crate) fn blob_with_resolution(rng: &mut impl Rng, n: usize) -> Mesh {
    let terms: Vec<(Vector3<f32>, f32, f32, f32)> = (0..rng.random_range(3..7))
        .map(|_| {
            let d = random_rotation(rng) * Vector3::z();
            (
                d,
                rng.random_range(1.0..5.0),
                rng.random_range(0.03..0.18),
                rng.random_range(0.0..TAU),
            )
        })
        .collect();
    let mut m = superquadric(1.0, 1.0, n);
    for v in &mut m.vertices {
        let n = Vector3::new(v[0], v[1], v[2]);
        let r = 1.0
            + terms
                .iter()
                .map(|(d, f, a, p)| a * (f * d.dot(&n) * PI + p).sin())
                .sum::<f32>();
        *v = [v[0] * r, v[1] * r, v[2] * r];
    }
    scaled(
        m,
        [
            rng.random_range(0.6..1.0),
            rng.random_range(0.6..1.0),
            rng.random_range(0.6..1.0),
        ],
    )
}

fn leg(rng_round: bool, top: [f32; 3], bottom: [f32; 3], t: f32) -> Mesh {
    if rng_round {
        rod(bottom, top, t, 12)
    } else {
        let c = [
            (top[0] + bottom[0]) / 2.0,
            (top[1] + bottom[1]) / 2.0,
            (top[2] + bottom[2]) / 2.0,
        ];
        cuboid(c, [t, (top[1] - bottom[1]).abs() / 2.0, t])
    }
}

fn chair(rng: &mut impl Rng) -> Mesh {
    let w = rng.random_range(0.35..0.6);
    let d = rng.random_range(0.35..0.6);
    let seat_y = rng.random_range(0.35..0.55);
    let st = rng.random_range(0.03..0.08);
    let lt = rng.random_range(0.02..0.05);
    let round = rng.random_bool(0.5);
    let back_h = rng.random_range(0.3..0.8);
    let mut parts = vec![cuboid([0.0, seat_y, 0.0], [w, st, d])];
    for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        let x = sx * (w - lt);
        let z = sz * (d - lt);
        parts.push(leg(round, [x, seat_y, z], [x, 0.0, z], lt));
    }
    if rng.random_bool(0.5) {
        parts.push(cuboid(
            [0.0, seat_y + st + back_h / 2.0, -d + st],
            [w, back_h / 2.0, st],
        ));
    } else {
        let slats = rng.random_range(2..6);
        for k in 0..slats {
            let x = -w + lt + (2.0 * (w - lt)) * k as f32 / (slats - 1) as f32;
            parts.push(cuboid(
                [x, seat_y + back_h / 2.0, -d + lt],
                [lt, back_h / 2.0, lt],
            ));
        }
        parts.push(cuboid([0.0, seat_y + back_h, -d + lt], [w, 0.05, lt * 1.5]));
    }
    if rng.random_bool(0.3) {
        for sx in [-1.0, 1.0] {
            parts.push(cuboid([sx * w, seat_y + 0.2, 0.0], [lt, 0.02, d * 0.9]));
            parts.push(cuboid([sx * w, seat_y + 0.1, d * 0.8], [lt, 0.1, lt]));
        }
    }
    merged(&parts)
}

fn table(rng: &mut impl Rng) -> Mesh {
    let w = rng.random_range(0.5..1.2);
    let d = rng.random_range(0.4..1.0);
    let h = rng.random_range(0.4..0.9);
    let t = rng.random_range(0.02..0.06);
    let round_top = rng.random_bool(0.35);
    let mut parts = vec![if round_top {
        scaled(frustum(1.0, 1.0, h - t, h + t, 40), [w, 1.0, d])
    } else {
        cuboid([0.0, h, 0.0], [w, t, d])
    }];
    if rng.random_bool(0.3) {
        // Pedestal table.
        parts.push(rod(
            [0.0, 0.0, 0.0],
            [0.0, h, 0.0],
            rng.random_range(0.04..0.1),
            16,
        ));
        parts.push(frustum(w.min(d) * 0.5, w.min(d) * 0.4, 0.0, 0.05, 24));
    } else {
        let lt = rng.random_range(0.02..0.06);
        let inset = if round_top { 0.6 } else { 0.92 };
        let round = rng.random_bool(0.5);
        for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let (x, z) = (sx * w * inset, sz * d * inset);
            parts.push(leg(round, [x, h, z], [x, 0.0, z], lt));
        }
        if rng.random_bool(0.4) {
            parts.push(cuboid([0.0, h * 0.25, 0.0], [w * inset, 0.015, d * inset]));
        }
    }
    merged(&parts)
}

/// Car body in its own frame: x right (width), y up, z forward (length), wheels on y = 0.
pub(crate) fn car(rng: &mut impl Rng) -> Mesh {
    let len = rng.random_range(3.6..5.0) / 2.0;
    let wid = rng.random_range(1.6..1.95) / 2.0;
    let body_h = rng.random_range(0.55..0.9);
    let cabin_h = rng.random_range(0.45..0.8);
    let wheel_r = rng.random_range(0.28..0.38);
    let clearance = wheel_r * 0.8;
    let body = translated(
        scaled(superquadric(0.25, 0.25, 20), [wid, body_h / 2.0, len]),
        [0.0, clearance + body_h / 2.0, 0.0],
    );
    let cabin_len = len * rng.random_range(0.45..0.8);
    let cabin = translated(
        scaled(
            superquadric(0.35, 0.3, 16),
            [wid * 0.92, cabin_h / 2.0, cabin_len],
        ),
        [
            0.0,
            clearance + body_h + cabin_h / 2.0 - 0.08,
            -len * rng.random_range(0.0..0.3),
        ],
    );
    let mut parts = vec![body, cabin];
    for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
        let x = sx * (wid - 0.1);
        let z = sz * len * 0.68;
        parts.push(rod(
            [x - 0.11, wheel_r, z],
            [x + 0.11, wheel_r, z],
            wheel_r,
            12,
        ));
    }
    merged(&parts)
}

fn primitive_union(rng: &mut impl Rng) -> Mesh {
    let n = rng.random_range(2..6);
    let parts: Vec<Mesh> = (0..n)
        .map(|_| {
            let base = match rng.random_range(0..4) {
                0 => cuboid([0.0; 3], [1.0; 3]),
                1 => frustum(1.0, 1.0, -1.0, 1.0, 24),
                2 => frustum(1.0, 0.0, -1.0, 1.0, 24),
                _ => superquadric(1.0, 1.0, 24),
            };
            let s = [
                rng.random_range(0.1..0.6),
                rng.random_range(0.1..0.6),
                rng.random_range(0.1..0.6),
            ];
            let t = Vector3::new(
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
            );
            transformed(
                base,
                s,
                &Isometry3::from_parts(t.into(), random_rotation(rng)),
            )
        })
        .collect();
    merged(&parts)
}

fn cabinet(rng: &mut impl Rng) -> Mesh {
    let w = rng.random_range(0.3..0.8);
    let h = rng.random_range(0.3..1.0);
    let d = rng.random_range(0.2..0.5);
    let mut parts = vec![cuboid([0.0, h, 0.0], [w, h, d])];
    let rows = rng.random_range(1..5);
    let cols = rng.random_range(1..3);
    for r in 0..rows {
        for c in 0..cols {
            let cw = w / cols as f32;
            let ch = h / rows as f32;
            let x = -w + cw * (2 * c + 1) as f32;
            let y = ch * (2 * r + 1) as f32;
            parts.push(cuboid([x, y, d + 0.01], [cw * 0.9, ch * 0.9, 0.012]));
            parts.push(cuboid([x, y, d + 0.03], [cw * 0.25, 0.015, 0.012]));
        }
    }
    if rng.random_bool(0.5) {
        for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            parts.push(cuboid(
                [sx * w * 0.9, -0.05, sz * d * 0.9],
                [0.03, 0.05, 0.03],
            ));
        }
    }
    merged(&parts)
}

fn lamp(rng: &mut impl Rng) -> Mesh {
    let base_r = rng.random_range(0.12..0.3);
    let h = rng.random_range(0.6..1.6);
    let mut parts = vec![frustum(base_r, base_r * 0.8, 0.0, 0.05, 32)];
    let pole_r = rng.random_range(0.01..0.03);
    let top = if rng.random_bool(0.5) {
        parts.push(rod([0.0, 0.0, 0.0], [0.0, h, 0.0], pole_r, 12));
        [0.0, h, 0.0]
    } else {
        // Desk lamp: two arms.
        let elbow = [0.0, h * 0.6, rng.random_range(-0.3..0.3)];
        let top = [0.0, h, elbow[2] + rng.random_range(0.1..0.4)];
        parts.push(rod([0.0, 0.0, 0.0], elbow, pole_r, 12));
        parts.push(rod(elbow, top, pole_r, 12));
        top
    };
    let shade_h = rng.random_range(0.15..0.4);
    let (r_top, r_bot) = (rng.random_range(0.05..0.2), rng.random_range(0.15..0.35));
    parts.push(translated(
        frustum(r_bot, r_top, -shade_h * 0.7, shade_h * 0.3, 32),
        top,
    ));
    merged(&parts)
}

fn spring(rng: &mut impl Rng) -> Mesh {
    let r = rng.random_range(0.03..0.1);
    if rng.random_bool(0.5) {
        let turns = rng.random_range(2.0..6.0);
        let rad = rng.random_range(0.3..0.6);
        let h = rng.random_range(0.5..1.5);
        tube(
            |t| {
                let a = t * turns * TAU;
                [rad * a.cos(), -h / 2.0 + h * t, rad * a.sin()]
            },
            r,
            160,
            10,
        )
    } else {
        // Torus knot (p, q).
        let (p, q) = [(2.0, 3.0), (3.0, 4.0), (2.0, 5.0), (3.0, 5.0)][rng.random_range(0..4)];
        tube(
            |t| {
                let a = t * TAU;
                let rr = 0.6 + 0.25 * (q * a).cos();
                [rr * (p * a).cos(), 0.25 * (q * a).sin(), rr * (p * a).sin()]
            },
            r,
            240,
            10,
        )
    }
}

fn airplane(rng: &mut impl Rng) -> Mesh {
    let len = rng.random_range(0.8..1.2);
    let fr = rng.random_range(0.06..0.12);
    let span = rng.random_range(0.6..1.2);
    let chord = rng.random_range(0.12..0.3);
    let sweep = rng.random_range(0.0..0.3);
    let mut parts = vec![scaled(superquadric(1.0, 1.0, 32), [fr, fr, len])];
    // Wings: thin slabs swept back.
    for s in [-1.0f32, 1.0] {
        let wing = cuboid(
            [s * span / 2.0, 0.0, -sweep / 2.0],
            [span / 2.0, 0.015, chord / 2.0],
        );
        parts.push(wing);
    }
    let tail_z = -len * 0.85;
    parts.push(cuboid(
        [0.0, fr * 1.8, tail_z],
        [0.012, fr * 1.8, chord * 0.4],
    ));
    parts.push(cuboid(
        [0.0, fr * 0.3, tail_z],
        [span * 0.22, 0.012, chord * 0.3],
    ));
    if rng.random_bool(0.5) {
        for s in [-1.0f32, 1.0] {
            parts.push(translated(
                scaled(frustum(1.0, 1.0, -1.0, 1.0, 16), [0.04, 0.12, 0.04]),
                [s * span * 0.3, -0.06, 0.0],
            ));
        }
    }
    merged(&parts)
}

fn sofa(rng: &mut impl Rng) -> Mesh {
    let w = rng.random_range(0.8..1.6);
    let d = rng.random_range(0.35..0.55);
    let seat = rng.random_range(0.2..0.35);
    let back = rng.random_range(0.25..0.5);
    let arm_w = rng.random_range(0.06..0.15);
    let mut parts = vec![
        cuboid([0.0, seat / 2.0, 0.0], [w, seat / 2.0, d]),
        cuboid([0.0, seat + back / 2.0, -d + 0.08], [w, back / 2.0, 0.08]),
    ];
    for s in [-1.0f32, 1.0] {
        parts.push(cuboid(
            [s * (w - arm_w), seat + 0.1, 0.0],
            [arm_w, 0.12 + seat / 2.0, d],
        ));
    }
    let cushions = rng.random_range(1..4);
    let cw = (w - 2.0 * arm_w) / cushions as f32;
    for k in 0..cushions {
        let x = -w + 2.0 * arm_w + cw * (2 * k + 1) as f32;
        parts.push(translated(
            scaled(superquadric(0.3, 0.3, 16), [cw * 0.95, 0.06, d * 0.85]),
            [x, seat + 0.05, 0.05],
        ));
    }
    merged(&parts)
}

fn bookshelf(rng: &mut impl Rng) -> Mesh {
    let w = rng.random_range(0.3..0.7);
    let h = rng.random_range(0.6..1.2);
    let d = rng.random_range(0.12..0.3);
    let t = 0.02;
    let mut parts = vec![
        cuboid([-w, h, 0.0], [t, h, d]),
        cuboid([w, h, 0.0], [t, h, d]),
        cuboid([0.0, h, -d], [w, h, t / 2.0]),
    ];
    let shelves = rng.random_range(2..7);
    for k in 0..=shelves {
        let y = 2.0 * h * k as f32 / shelves as f32;
        parts.push(cuboid([0.0, y, 0.0], [w, t, d]));
        if k < shelves && rng.random_bool(0.6) {
            let gap = 2.0 * h / shelves as f32;
            let mut x = -w + t;
            while x < w - 0.1 {
                let bw = rng.random_range(0.01..0.04);
                let bh = gap * rng.random_range(0.5..0.85) / 2.0;
                parts.push(cuboid([x + bw, y + t + bh, 0.0], [bw, bh, d * 0.8]));
                x += 2.0 * bw + rng.random_range(0.0..0.02);
            }
        }
    }
    merged(&parts)
}

fn stairs(rng: &mut impl Rng) -> Mesh {
    let steps = rng.random_range(3..10);
    let w = rng.random_range(0.3..0.8);
    let rise = rng.random_range(0.1..0.2);
    let run = rng.random_range(0.15..0.3);
    let mut parts: Vec<Mesh> = (0..steps)
        .map(|k| {
            let y = rise * (k as f32 + 0.5);
            let z = run * k as f32;
            cuboid(
                [0.0, y / 2.0 + rise / 4.0, z],
                [w, y / 2.0 + rise / 4.0, run / 2.0],
            )
        })
        .collect();
    if rng.random_bool(0.5) {
        let top = [w, rise * steps as f32 + 0.6, run * (steps - 1) as f32];
        parts.push(rod([w, rise + 0.6, 0.0], top, 0.02, 8));
    }
    merged(&parts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn splits_are_disjoint_and_every_family_builds() {
        for f in TRAIN_FAMILIES {
            assert!(!VALIDATION_FAMILIES.contains(f), "{f:?} in both splits");
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for &f in TRAIN_FAMILIES.iter().chain(VALIDATION_FAMILIES) {
            for _ in 0..5 {
                let m = f.build(&mut rng);
                assert!(m.triangles.len() >= 12, "{f:?}");
                assert!(m.vertices.iter().flatten().all(|v| v.is_finite()), "{f:?}");
                let area: f32 = m
                    .triangles
                    .iter()
                    .map(|t| {
                        let [a, b, c] = t.map(|i| m.vertices[i as usize]);
                        triangle_area(a, b, c)
                    })
                    .sum();
                assert!(area > 1e-3, "{f:?} has no area");
            }
        }
    }
}
