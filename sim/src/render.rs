//! Z-buffer rasteriser for pinhole views, shared by the camera scenes and (as a fine proxy
//! image looked up per beam) by the LiDAR. Surfaces hide each other through the depth test; the
//! triangle id per pixel lets a point be traced back to its object and checked for visibility.

use nalgebra::{Isometry3, Point3};

use crate::mesh::Mesh;

/// Nearest depth a triangle may reach before it is clipped.
pub const NEAR: f32 = 0.05;
pub const NO_TRIANGLE: u32 = u32::MAX;

/// Pinhole camera, x right, y up, z forward; pixel (i, j) covers [i, i+1) x [j, j+1) with image
/// rows going down, so v = cy - fy * y / z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub width: usize,
    pub height: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Pinhole {
    /// Square pixels, principal point in the centre, horizontal field of view in degrees.
    pub fn with_hfov(width: usize, height: usize, hfov_deg: f32) -> Self {
        let f = width as f32 / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
        Pinhole {
            width,
            height,
            fx: f,
            fy: f,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
        }
    }

    pub fn project(&self, p: [f32; 3]) -> Option<(f32, f32)> {
        if p[2] < NEAR {
            return None;
        }
        Some((
            self.cx + self.fx * p[0] / p[2],
            self.cy - self.fy * p[1] / p[2],
        ))
    }

    /// Pixel (column, row) that `p` projects into, if inside the image.
    pub fn pixel_of(&self, p: [f32; 3]) -> Option<(usize, usize)> {
        let (u, v) = self.project(p)?;
        if u >= 0.0 && v >= 0.0 && (u as usize) < self.width && (v as usize) < self.height {
            Some((u as usize, v as usize))
        } else {
            None
        }
    }

    /// Camera-frame point at depth z on the ray through the centre of pixel (i, j).
    pub fn unproject(&self, i: usize, j: usize, z: f32) -> [f32; 3] {
        let u = i as f32 + 0.5;
        let v = j as f32 + 0.5;
        [(u - self.cx) * z / self.fx, -(v - self.cy) * z / self.fy, z]
    }
}

/// All triangles of one frame in the camera's coordinates, with the object each belongs to.
/// Triangle ids are stable across frames because every frame lists the objects in one order.
#[derive(Debug, Default, Clone)]
pub struct FrameGeometry {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    pub tri_object: Vec<u32>,
}

impl FrameGeometry {
    /// Adds `mesh`, scaled per axis in its own frame, then placed by `cam_from_object`.
    pub fn push(
        &mut self,
        mesh: &Mesh,
        scale: [f32; 3],
        cam_from_object: &Isometry3<f64>,
        object: u32,
    ) {
        let off = self.vertices.len() as u32;
        let iso: Isometry3<f32> = nalgebra::convert(*cam_from_object);
        self.vertices.extend(mesh.vertices.iter().map(|v| {
            let p = iso * Point3::new(v[0] * scale[0], v[1] * scale[1], v[2] * scale[2]);
            [p.x, p.y, p.z]
        }));
        self.triangles.extend(
            mesh.triangles
                .iter()
                .map(|t| [t[0] + off, t[1] + off, t[2] + off]),
        );
        self.tri_object
            .extend(std::iter::repeat_n(object, mesh.triangles.len()));
    }

    pub fn triangle(&self, t: u32) -> [[f32; 3]; 3] {
        self.triangles[t as usize].map(|i| self.vertices[i as usize])
    }
}

/// Depth (z, metres; infinity where nothing was hit) and triangle id per pixel, row-major.
#[derive(Debug, Clone)]
pub struct DepthImage {
    pub width: usize,
    pub height: usize,
    pub depth: Vec<f32>,
    pub tri: Vec<u32>,
}

impl DepthImage {
    pub fn at(&self, i: usize, j: usize) -> (f32, u32) {
        let k = j * self.width + i;
        (self.depth[k], self.tri[k])
    }
}

pub fn render(cam: &Pinhole, geo: &FrameGeometry) -> DepthImage {
    let mut img = DepthImage {
        width: cam.width,
        height: cam.height,
        depth: vec![f32::INFINITY; cam.width * cam.height],
        tri: vec![NO_TRIANGLE; cam.width * cam.height],
    };
    let mut poly = Vec::with_capacity(4);
    for (t, tri) in geo.triangles.iter().enumerate() {
        let vs = tri.map(|i| geo.vertices[i as usize]);
        if vs.iter().all(|v| v[2] < NEAR) {
            continue;
        }
        clip_near(&vs, &mut poly);
        for k in 1..poly.len().saturating_sub(1) {
            raster_triangle(cam, [poly[0], poly[k], poly[k + 1]], t as u32, &mut img);
        }
    }
    img
}

/// Sutherland-Hodgman against the plane z = NEAR: keeps the part of the triangle in front.
fn clip_near(vs: &[[f32; 3]; 3], out: &mut Vec<[f32; 3]>) {
    out.clear();
    for k in 0..3 {
        let a = vs[k];
        let b = vs[(k + 1) % 3];
        let (ina, inb) = (a[2] >= NEAR, b[2] >= NEAR);
        if ina {
            out.push(a);
        }
        if ina != inb {
            let s = (NEAR - a[2]) / (b[2] - a[2]);
            out.push([a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), NEAR]);
        }
    }
}

fn raster_triangle(cam: &Pinhole, v: [[f32; 3]; 3], id: u32, img: &mut DepthImage) {
    // f64 edge functions: clipped vertices near the camera project far outside the image.
    let s: [(f64, f64, f64); 3] = v.map(|p| {
        let z = f64::from(p[2]);
        (
            f64::from(cam.cx) + f64::from(cam.fx) * f64::from(p[0]) / z,
            f64::from(cam.cy) - f64::from(cam.fy) * f64::from(p[1]) / z,
            1.0 / z,
        )
    });
    let area = (s[1].0 - s[0].0) * (s[2].1 - s[0].1) - (s[1].1 - s[0].1) * (s[2].0 - s[0].0);
    if area.abs() < 1e-12 {
        return;
    }
    let min_x = s.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let max_x = s.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
    let min_y = s.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let max_y = s.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let (w, h) = (cam.width as f64, cam.height as f64);
    if max_x < 0.0 || max_y < 0.0 || min_x >= w || min_y >= h {
        return;
    }
    let i0 = (min_x - 0.5).ceil().max(0.0) as usize;
    let i1 = ((max_x - 0.5).floor().min(w - 1.0)) as isize;
    let j0 = (min_y - 0.5).ceil().max(0.0) as usize;
    let j1 = ((max_y - 0.5).floor().min(h - 1.0)) as isize;
    if i1 < i0 as isize || j1 < j0 as isize {
        return;
    }
    // Edge functions e_k(x, y) = a_k x + b_k y + c_k, scaled by 1/area so that inside means all
    // three are >= 0 and they are the barycentric weights. Each row is walked only over the span
    // where all three hold, so slivers cost their area rather than their bounding box.
    let inv_area = 1.0 / area;
    let coeff = |p: (f64, f64, f64), q: (f64, f64, f64)| {
        // (q.x - p.x)(y - p.y) - (q.y - p.y)(x - p.x)
        let a = -(q.1 - p.1) * inv_area;
        let b = (q.0 - p.0) * inv_area;
        let c = (-(q.0 - p.0) * p.1 + (q.1 - p.1) * p.0) * inv_area;
        (a, b, c)
    };
    let e = [coeff(s[1], s[2]), coeff(s[2], s[0]), coeff(s[0], s[1])];
    for j in j0..=j1 as usize {
        let y = j as f64 + 0.5;
        let (mut lo, mut hi) = (i0 as f64 + 0.5, i1 as f64 + 0.5);
        let mut empty = false;
        for &(a, b, c) in &e {
            let r = b * y + c;
            if a > 0.0 {
                lo = lo.max(-r / a);
            } else if a < 0.0 {
                hi = hi.min(-r / a);
            } else if r < 0.0 {
                empty = true;
            }
        }
        if empty || hi < lo {
            continue;
        }
        let ia = ((lo - 0.5).ceil().max(i0 as f64)) as usize;
        let ib = ((hi - 0.5).floor().min(i1 as f64)) as isize;
        if ib < ia as isize {
            continue;
        }
        let row = j * img.width;
        for i in ia..=ib as usize {
            let x = i as f64 + 0.5;
            let w0 = e[0].0 * x + e[0].1 * y + e[0].2;
            let w1 = e[1].0 * x + e[1].1 * y + e[1].2;
            let w2 = 1.0 - w0 - w1;
            // Span ends are computed in floating point; re-check the weights at the ends.
            if w0 < -1e-9 || w1 < -1e-9 || w2 < -1e-9 {
                continue;
            }
            let inv_z = w0 * s[0].2 + w1 * s[1].2 + w2 * s[2].2;
            let z = (1.0 / inv_z) as f32;
            let k = row + i;
            if z < img.depth[k] {
                img.depth[k] = z;
                img.tri[k] = id;
            }
        }
    }
}

/// Whether a point `p` (camera frame) lying on triangle `own` can be seen: some pixel around its
/// projection shows that very triangle, or nothing nearer than `p` (within a tolerance that
/// absorbs the depth change across a pixel on slanted surfaces) covers its pixel.
pub fn is_visible(cam: &Pinhole, img: &DepthImage, p: [f32; 3], own: u32) -> bool {
    let Some((i, j)) = cam.pixel_of(p) else {
        return false;
    };
    let (zb, tb) = img.at(i, j);
    if tb == own || zb == f32::INFINITY {
        return true;
    }
    for dj in -1isize..=1 {
        for di in -1isize..=1 {
            let (ii, jj) = (i as isize + di, j as isize + dj);
            if ii >= 0
                && jj >= 0
                && (ii as usize) < cam.width
                && (jj as usize) < cam.height
                && img.at(ii as usize, jj as usize).1 == own
            {
                return true;
            }
        }
    }
    p[2] <= zb + 0.01 * p[2] + 0.02
}

/// Intersection distance along unit direction `d` from the origin with the plane of `tri`.
pub fn ray_plane(d: [f32; 3], tri: [[f32; 3]; 3]) -> Option<f32> {
    let [a, b, c] = tri;
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let w = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let n = [
        u[1] * w[2] - u[2] * w[1],
        u[2] * w[0] - u[0] * w[2],
        u[0] * w[1] - u[1] * w[0],
    ];
    let denom = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
    if denom.abs() < 1e-12 {
        return None;
    }
    let t = (n[0] * a[0] + n[1] * a[1] + n[2] * a[2]) / denom;
    (t > 0.0).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::cuboid;

    #[test]
    fn nearer_box_hides_farther_one() {
        let cam = Pinhole::with_hfov(64, 48, 60.0);
        let mut geo = FrameGeometry::default();
        let far = cuboid([0.0, 0.0, 10.0], [5.0, 5.0, 0.1]);
        let near = cuboid([0.0, 0.0, 4.0], [0.5, 0.5, 0.1]);
        geo.push(&far, [1.0; 3], &Isometry3::identity(), 0);
        geo.push(&near, [1.0; 3], &Isometry3::identity(), 1);
        let img = render(&cam, &geo);
        let (z, t) = img.at(32, 24);
        assert!((z - 3.9).abs() < 1e-3, "{z}");
        assert_eq!(geo.tri_object[t as usize], 1);
        let (z, t) = img.at(8, 8);
        assert!((z - 9.9).abs() < 1e-3, "{z}");
        assert_eq!(geo.tri_object[t as usize], 0);
        // Beyond the far box's edge there is nothing.
        assert_eq!(img.at(0, 0).1, NO_TRIANGLE);
        // Unprojected pixel centres lie on the front face.
        let p = cam.unproject(8, 8, z);
        assert!((p[2] - 9.9).abs() < 1e-4);
    }

    #[test]
    fn clipping_keeps_the_part_in_front_of_the_camera() {
        let cam = Pinhole::with_hfov(64, 48, 90.0);
        let mut geo = FrameGeometry::default();
        // Floor from behind the camera to far ahead.
        let floor = cuboid([0.0, -1.0, 5.0], [10.0, 0.01, 10.0]);
        geo.push(&floor, [1.0; 3], &Isometry3::identity(), 0);
        let img = render(&cam, &geo);
        let hits = img.depth.iter().filter(|z| z.is_finite()).count();
        assert!(hits > 64 * 20, "{hits}");
        // Bottom row sees the floor close by, above the horizon nothing.
        assert!(img.at(32, 47).0 < 2.0);
        assert!(img.at(32, 0).0.is_infinite());
    }
}
