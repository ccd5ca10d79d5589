//! Differentiable weighted Kabsch in candle, by Horn's quaternion method.
//!
//! candle has no SVD, so the rotation is the dominant eigenvector of Horn's symmetric 4x4
//! matrix `N(H)` built from the weighted cross-covariance `H`. Everything but the eigenvector is
//! plain candle ops (centroids, covariance, two constant linear maps: `H -> N` and
//! `q q^T -> R`). The eigenvector is one custom op: the forward solves the 4x4 symmetric
//! eigenproblem in f64 (nalgebra), the backward uses the analytic derivative of a simple
//! eigenvector, `dq = sum_{j>0} v_j v_j^T dN q / (l_0 - l_j)`, with the eigen-gaps clamped from
//! below so that near-degenerate clouds (collinear points, rotation about the line undefined)
//! give large but finite gradients instead of infinities.

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Result, Shape, Tensor, bail};
use rcp_geom::nalgebra::{Matrix4, SymmetricEigen, Vector4};

/// Smallest eigen-gap used in the backward, relative to the spectral radius of `N`.
pub const RELATIVE_GAP_FLOOR: f64 = 1e-3;

/// The dominant eigenvector (unit, sign fixed so that its first component is >= 0) of a
/// symmetric 4x4 matrix, as a candle op with an analytic backward.
#[derive(Clone, Copy, Debug)]
struct DominantEigenvector;

fn eigen(n: &[f64]) -> (Vec<f64>, Matrix4<f64>) {
    let m = Matrix4::from_row_slice(n);
    let m = (m + m.transpose()) * 0.5;
    let e = SymmetricEigen::new(m);
    // sort eigenpairs by eigenvalue, largest first
    let mut order: Vec<usize> = (0..4).collect();
    order.sort_by(|&a, &b| e.eigenvalues[b].total_cmp(&e.eigenvalues[a]));
    let vals: Vec<f64> = order.iter().map(|&i| e.eigenvalues[i]).collect();
    let mut vecs = Matrix4::zeros();
    for (c, &i) in order.iter().enumerate() {
        let mut v: Vector4<f64> = e.eigenvectors.column(i).into();
        // deterministic sign: the first eigenvector has w >= 0 (q and -q are one rotation)
        if c == 0 && v[0] < 0.0 {
            v = -v;
        }
        vecs.set_column(c, &v);
    }
    (vals, vecs)
}

fn read_f64(s: &CpuStorage, l: &Layout) -> Result<Vec<f64>> {
    let (start, end) = match l.contiguous_offsets() {
        Some(o) => o,
        None => bail!("dominant eigenvector: input must be contiguous"),
    };
    Ok(match s {
        CpuStorage::F32(v) => v[start..end].iter().map(|&x| x as f64).collect(),
        CpuStorage::F64(v) => v[start..end].to_vec(),
        _ => bail!("dominant eigenvector: input must be f32 or f64"),
    })
}

impl CustomOp1 for DominantEigenvector {
    fn name(&self) -> &'static str {
        "dominant-eigenvector-4x4"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        if l.shape().dims() != [4, 4] {
            bail!("dominant eigenvector: expected [4, 4], got {:?}", l.shape());
        }
        let n = read_f64(s, l)?;
        if n.iter().any(|v| !v.is_finite()) {
            bail!("dominant eigenvector: matrix is not finite");
        }
        let (_, vecs) = eigen(&n);
        let q: Vec<f64> = vecs.column(0).iter().copied().collect();
        let out = match s {
            CpuStorage::F32(_) => CpuStorage::F32(q.iter().map(|&x| x as f32).collect()),
            _ => CpuStorage::F64(q),
        };
        Ok((out, Shape::from(4)))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let dtype = arg.dtype();
        let n: Vec<f64> = arg.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
        let g: Vec<f64> = grad.to_dtype(DType::F64)?.to_vec1()?;
        let g = Vector4::from_row_slice(&g);
        let (vals, vecs) = eigen(&n);
        let scale = vals.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let floor = (scale * RELATIVE_GAP_FLOOR).max(1e-12);
        let q: Vector4<f64> = vecs.column(0).into();
        // dL/dN = sum_j (v_j . g) / gap_j * v_j q^T, symmetrised (N is symmetric by construction)
        let mut dn = Matrix4::zeros();
        for j in 1..4 {
            let vj: Vector4<f64> = vecs.column(j).into();
            let gap = (vals[0] - vals[j]).max(floor);
            dn += vj * q.transpose() * (vj.dot(&g) / gap);
        }
        let dn = (dn + dn.transpose()) * 0.5;
        let flat: Vec<f64> = dn.transpose().iter().copied().collect(); // row-major
        Ok(Some(
            Tensor::from_vec(flat, (4, 4), &Device::Cpu)?.to_dtype(dtype)?,
        ))
    }
}

/// Constant `[16, 9]` map from the row-major cross-covariance `H` (H_ab = sum w s_a d_b) to
/// Horn's row-major symmetric matrix `N`, whose dominant eigenvector is the rotation (w,x,y,z).
fn horn_map() -> Vec<f64> {
    // index of H_ab in the flat [9]
    let h = |a: usize, b: usize| a * 3 + b;
    let (x, y, z) = (0, 1, 2);
    // each entry of N as a list of (sign, H index)
    let entries: [[&[(f64, usize)]; 4]; 4] = [
        [
            &[(1.0, h(x, x)), (1.0, h(y, y)), (1.0, h(z, z))],
            &[(1.0, h(y, z)), (-1.0, h(z, y))],
            &[(1.0, h(z, x)), (-1.0, h(x, z))],
            &[(1.0, h(x, y)), (-1.0, h(y, x))],
        ],
        [
            &[(1.0, h(y, z)), (-1.0, h(z, y))],
            &[(1.0, h(x, x)), (-1.0, h(y, y)), (-1.0, h(z, z))],
            &[(1.0, h(x, y)), (1.0, h(y, x))],
            &[(1.0, h(z, x)), (1.0, h(x, z))],
        ],
        [
            &[(1.0, h(z, x)), (-1.0, h(x, z))],
            &[(1.0, h(x, y)), (1.0, h(y, x))],
            &[(-1.0, h(x, x)), (1.0, h(y, y)), (-1.0, h(z, z))],
            &[(1.0, h(y, z)), (1.0, h(z, y))],
        ],
        [
            &[(1.0, h(x, y)), (-1.0, h(y, x))],
            &[(1.0, h(z, x)), (1.0, h(x, z))],
            &[(1.0, h(y, z)), (1.0, h(z, y))],
            &[(-1.0, h(x, x)), (-1.0, h(y, y)), (1.0, h(z, z))],
        ],
    ];
    let mut m = vec![0.0; 16 * 9];
    for (r, row) in entries.iter().enumerate() {
        for (c, terms) in row.iter().enumerate() {
            for &(s, i) in terms.iter() {
                m[(r * 4 + c) * 9 + i] += s;
            }
        }
    }
    m
}

/// Constant `[9, 16]` map from the row-major outer product `q q^T` (q = w,x,y,z) to the
/// row-major rotation matrix of the unit quaternion q.
fn rotation_map() -> Vec<f64> {
    let (w, x, y, z) = (0, 1, 2, 3);
    let qq = |a: usize, b: usize| a * 4 + b;
    let entries: [&[(f64, usize)]; 9] = [
        &[
            (1.0, qq(w, w)),
            (1.0, qq(x, x)),
            (-1.0, qq(y, y)),
            (-1.0, qq(z, z)),
        ],
        &[(2.0, qq(x, y)), (-2.0, qq(w, z))],
        &[(2.0, qq(x, z)), (2.0, qq(w, y))],
        &[(2.0, qq(x, y)), (2.0, qq(w, z))],
        &[
            (1.0, qq(w, w)),
            (-1.0, qq(x, x)),
            (1.0, qq(y, y)),
            (-1.0, qq(z, z)),
        ],
        &[(2.0, qq(y, z)), (-2.0, qq(w, x))],
        &[(2.0, qq(x, z)), (-2.0, qq(w, y))],
        &[(2.0, qq(y, z)), (2.0, qq(w, x))],
        &[
            (1.0, qq(w, w)),
            (-1.0, qq(x, x)),
            (-1.0, qq(y, y)),
            (1.0, qq(z, z)),
        ],
    ];
    let mut m = vec![0.0; 9 * 16];
    for (r, terms) in entries.iter().enumerate() {
        for &(s, i) in terms.iter() {
            m[r * 16 + i] += s;
        }
    }
    m
}

/// Rotation `[3, 3]` of a unit quaternion `q [4]` (w, x, y, z), differentiable.
pub fn quaternion_to_matrix(q: &Tensor) -> Result<Tensor> {
    let dt = q.dtype();
    let map = Tensor::from_vec(rotation_map(), (9, 16), &Device::Cpu)?.to_dtype(dt)?;
    let q = q.reshape((4, 1))?;
    let outer = q.matmul(&q.t()?)?.reshape((16, 1))?;
    map.matmul(&outer)?.reshape((3, 3))
}

/// A rigid motion as tensors: `x -> R x + t` with `rotation [3, 3]`, `translation [1, 3]`.
#[derive(Clone, Debug)]
pub struct PoseTensors {
    pub rotation: Tensor,
    pub translation: Tensor,
}

impl PoseTensors {
    pub fn identity(dtype: DType) -> Result<Self> {
        Ok(Self {
            rotation: Tensor::eye(3, dtype, &Device::Cpu)?,
            translation: Tensor::zeros((1, 3), dtype, &Device::Cpu)?,
        })
    }

    /// Moves points `[n, 3]`.
    pub fn apply(&self, points: &Tensor) -> Result<Tensor> {
        points
            .matmul(&self.rotation.t()?)?
            .broadcast_add(&self.translation)
    }

    /// `self ∘ first`.
    pub fn compose(&self, first: &PoseTensors) -> Result<Self> {
        Ok(Self {
            rotation: self.rotation.matmul(&first.rotation)?,
            translation: first
                .translation
                .matmul(&self.rotation.t()?)?
                .add(&self.translation)?,
        })
    }

    /// A 4 x 4 rigid matrix (rows) as constant tensors of `dtype`.
    pub fn from_rows(m: &[[f64; 4]; 4], dtype: DType) -> Result<Self> {
        let r: Vec<f64> = (0..3).flat_map(|i| (0..3).map(move |j| m[i][j])).collect();
        let t = vec![m[0][3], m[1][3], m[2][3]];
        Ok(Self {
            rotation: Tensor::from_vec(r, (3, 3), &Device::Cpu)?.to_dtype(dtype)?,
            translation: Tensor::from_vec(t, (1, 3), &Device::Cpu)?.to_dtype(dtype)?,
        })
    }

    /// A plain transform as constant tensors of `dtype`.
    pub fn from_rigid(t: &rcp_geom::RigidTransform, dtype: DType) -> Result<Self> {
        let m = t.matrix();
        Self::from_rows(
            &std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)])),
            dtype,
        )
    }

    pub fn detach(&self) -> Self {
        Self {
            rotation: self.rotation.detach(),
            translation: self.translation.detach(),
        }
    }

    /// As a plain transform (the rotation re-orthonormalised through a quaternion).
    pub fn to_rigid(&self) -> Result<rcp_geom::RigidTransform> {
        use rcp_geom::nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
        let r: Vec<f64> = self
            .rotation
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1()?;
        let t: Vec<f64> = self
            .translation
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1()?;
        if r.iter().chain(&t).any(|v| !v.is_finite()) {
            bail!("pose: the network produced a non-finite pose");
        }
        let m = Matrix3::from_row_slice(&r);
        let rot = Rotation3::from_matrix_eps(&m, 1e-9, 100, Rotation3::identity());
        Ok(rcp_geom::RigidTransform {
            rotation: UnitQuaternion::from_rotation_matrix(&rot),
            translation: Vector3::new(t[0], t[1], t[2]),
        })
    }
}

/// Weighted Kabsch: the rigid motion minimising `sum_i w_i |R s_i + t - d_i|^2`, differentiable
/// in `dst [n, 3]`, `weights [n, 1]` (and `src`). Weights must be >= 0 with a positive sum.
pub fn weighted_kabsch(src: &Tensor, dst: &Tensor, weights: &Tensor) -> Result<PoseTensors> {
    weighted_kabsch_with_prior(src, dst, weights, None)
}

/// [`weighted_kabsch`] with a prior toward the identity rotation: `prior [1]` (>= 0) times the
/// clouds' weighted spread is added to Horn's matrix at the identity quaternion, i.e. to the
/// objective `q^T N q`. When the correspondences carry no rotation (every source point matched
/// to about the same target point, as an untrained feature matching does) the result is the
/// identity rotation with the centroid shift instead of an arbitrary rotation; with
/// informative correspondences the data term dominates.
pub fn weighted_kabsch_with_prior(
    src: &Tensor,
    dst: &Tensor,
    weights: &Tensor,
    prior: Option<&Tensor>,
) -> Result<PoseTensors> {
    let dt = src.dtype();
    let wsum = (weights.sum_all()? + 1e-12)?;
    let wn = weights.broadcast_div(&wsum)?; // [n, 1]
    let cs = src.broadcast_mul(&wn)?.sum_keepdim(0)?; // [1, 3]
    let cd = dst.broadcast_mul(&wn)?.sum_keepdim(0)?;
    let s = src.broadcast_sub(&cs)?;
    let d = dst.broadcast_sub(&cd)?;
    let h = s.broadcast_mul(&wn)?.t()?.matmul(&d)?; // [3, 3], H_ab = sum w s_a d_b
    let map = Tensor::from_vec(horn_map(), (16, 9), &Device::Cpu)?.to_dtype(dt)?;
    let mut n = map.matmul(&h.reshape((9, 1))?)?.reshape((4, 4))?;
    if let Some(prior) = prior {
        // weighted spread: (sum w |s|^2 + sum w |d|^2) / 2, the largest value q^T N q reaches
        let spread = ((s.sqr()?.broadcast_mul(&wn)?.sum_all()?
            + d.sqr()?.broadcast_mul(&wn)?.sum_all()?)?
            * 0.5)?;
        let mut e00 = vec![0.0f32; 16];
        e00[0] = 1.0;
        let e00 = Tensor::from_vec(e00, (4, 4), &Device::Cpu)?.to_dtype(dt)?;
        let scale = prior.flatten_all()?.reshape(())?.mul(&spread)?;
        n = (n + e00.broadcast_mul(&scale)?)?;
    }
    let q = n.contiguous()?.apply_op1(DominantEigenvector)?;
    let rotation = quaternion_to_matrix(&q)?;
    let translation = cd.sub(&cs.matmul(&rotation.t()?)?)?;
    Ok(PoseTensors {
        rotation,
        translation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rcp_geom::nalgebra::{UnitQuaternion, Vector3};

    fn cloud(n: usize, scale: [f64; 3], seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .flat_map(|_| {
                let p: [f64; 3] = std::array::from_fn(|a| rng.random_range(-1.0..1.0) * scale[a]);
                p
            })
            .collect()
    }

    fn t64(v: &[f64], rows: usize, cols: usize) -> Tensor {
        Tensor::from_vec(v.to_vec(), (rows, cols), &Device::Cpu).unwrap()
    }

    fn moved(src: &[f64], q: &UnitQuaternion<f64>, t: Vector3<f64>) -> Vec<f64> {
        src.chunks(3)
            .flat_map(|p| {
                let v = q * Vector3::new(p[0], p[1], p[2]) + t;
                [v.x, v.y, v.z]
            })
            .collect()
    }

    #[test]
    fn exact_on_a_rigid_motion() {
        let n = 50;
        let src = cloud(n, [1.0, 0.7, 0.4], 1);
        let q = UnitQuaternion::from_euler_angles(0.5, -0.3, 0.9);
        let t = Vector3::new(0.2, -0.4, 0.1);
        let dst = moved(&src, &q, t);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let w: Vec<f64> = (0..n).map(|_| rng.random_range(0.1..1.0)).collect();
        let pose = weighted_kabsch(&t64(&src, n, 3), &t64(&dst, n, 3), &t64(&w, n, 1)).unwrap();
        let r: Vec<f64> = pose.rotation.flatten_all().unwrap().to_vec1().unwrap();
        let want = q.to_rotation_matrix();
        for a in 0..3 {
            for b in 0..3 {
                assert!((r[a * 3 + b] - want[(a, b)]).abs() < 1e-10, "R[{a}{b}]");
            }
        }
        let tt: Vec<f64> = pose.translation.flatten_all().unwrap().to_vec1().unwrap();
        for a in 0..3 {
            assert!((tt[a] - t[a]).abs() < 1e-10);
        }
        // agrees with the plain-Rust Kabsch of rcp-geom on noisy data too
        let noisy: Vec<f64> = dst
            .iter()
            .map(|v| v + rng.random_range(-0.05..0.05))
            .collect();
        let pose = weighted_kabsch(&t64(&src, n, 3), &t64(&noisy, n, 3), &t64(&w, n, 1)).unwrap();
        let pts = |v: &[f64]| -> Vec<[f32; 3]> {
            v.chunks(3)
                .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
                .collect()
        };
        let wf: Vec<f32> = w.iter().map(|&x| x as f32).collect();
        let reference = rcp_geom::kabsch(&pts(&src), &pts(&noisy), Some(&wf)).unwrap();
        let got = pose.to_rigid().unwrap();
        assert!(got.rotation.angle_to(&reference.rotation) < 1e-4);
        assert!((got.translation - reference.translation).norm() < 1e-4);
    }

    /// Scalar loss of the Kabsch output with fixed random coefficients (touches R and t).
    fn loss(src: &Tensor, dst: &Tensor, w: &Tensor, coef: &Tensor) -> Tensor {
        let p = weighted_kabsch(src, dst, w).unwrap();
        let flat = Tensor::cat(
            &[
                p.rotation.flatten_all().unwrap(),
                p.translation.flatten_all().unwrap(),
            ],
            0,
        )
        .unwrap();
        (flat * coef).unwrap().sum_all().unwrap()
    }

    /// Analytic gradients (dst and weights) against central finite differences, f64.
    fn gradient_check(src: &[f64], dst: &[f64], w: &[f64], tol: f64) -> f64 {
        let n = w.len();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let coef: Vec<f64> = (0..12).map(|_| rng.random_range(-1.0..1.0)).collect();
        let coef = Tensor::from_vec(coef, 12, &Device::Cpu).unwrap();
        let s = t64(src, n, 3);
        let dv = candle_core::Var::from_tensor(&t64(dst, n, 3)).unwrap();
        let wv = candle_core::Var::from_tensor(&t64(w, n, 1)).unwrap();
        let l = loss(&s, dv.as_tensor(), wv.as_tensor(), &coef);
        let grads = l.backward().unwrap();
        let gd: Vec<f64> = grads
            .get(dv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let gw: Vec<f64> = grads
            .get(wv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(gd.iter().chain(&gw).all(|g| g.is_finite()));
        let h = 1e-6;
        let f = |d: &[f64], w: &[f64]| -> f64 {
            loss(&s, &t64(d, n, 3), &t64(w, n, 1), &coef)
                .to_scalar::<f64>()
                .unwrap()
        };
        let mut worst = 0.0f64;
        for i in 0..dst.len() {
            let (mut a, mut b) = (dst.to_vec(), dst.to_vec());
            a[i] += h;
            b[i] -= h;
            let fd = (f(&a, w) - f(&b, w)) / (2.0 * h);
            let err = (fd - gd[i]).abs() / (1.0 + fd.abs());
            worst = worst.max(err);
            assert!(err < tol, "d dst[{i}]: analytic {} vs numeric {fd}", gd[i]);
        }
        for i in 0..n {
            let (mut a, mut b) = (w.to_vec(), w.to_vec());
            a[i] += h;
            b[i] -= h;
            let fd = (f(dst, &a) - f(dst, &b)) / (2.0 * h);
            let err = (fd - gw[i]).abs() / (1.0 + fd.abs());
            worst = worst.max(err);
            assert!(err < tol, "d w[{i}]: analytic {} vs numeric {fd}", gw[i]);
        }
        worst
    }

    fn noisy_pair(n: usize, scale: [f64; 3], seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let src = cloud(n, scale, seed);
        let q = UnitQuaternion::from_euler_angles(0.3, 0.6, -0.4);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 100);
        let dst: Vec<f64> = moved(&src, &q, Vector3::new(0.1, 0.2, -0.3))
            .into_iter()
            .map(|v| v + rng.random_range(-0.02..0.02))
            .collect();
        let w: Vec<f64> = (0..n).map(|_| rng.random_range(0.2..1.0)).collect();
        (src, dst, w)
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let (s, d, w) = noisy_pair(12, [1.0, 0.8, 0.6], 3);
        gradient_check(&s, &d, &w, 1e-5);
    }

    #[test]
    fn gradient_matches_on_a_nearly_planar_cloud() {
        // thickness 1 % of the extent: the rotation is still well defined
        let (s, d, w) = noisy_pair(12, [1.0, 0.8, 0.01], 4);
        gradient_check(&s, &d, &w, 1e-4);
    }

    #[test]
    fn nearly_collinear_cloud_gives_finite_gradients() {
        // rotation about the line is almost undetermined: the gap floor keeps gradients finite
        for (k, scale) in [[1.0, 1e-4, 1e-4], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
            .into_iter()
            .enumerate()
        {
            let (s, d, w) = noisy_pair(10, scale, 5 + k as u64);
            let n = w.len();
            let dv = candle_core::Var::from_tensor(&t64(&d, n, 3)).unwrap();
            let wv = candle_core::Var::from_tensor(&t64(&w, n, 1)).unwrap();
            let coef = Tensor::ones(12, DType::F64, &Device::Cpu).unwrap();
            let l = loss(&t64(&s, n, 3), dv.as_tensor(), wv.as_tensor(), &coef);
            assert!(l.to_scalar::<f64>().unwrap().is_finite());
            let g = l.backward().unwrap();
            for v in [&dv, &wv] {
                let gv: Vec<f64> = g
                    .get(v.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                assert!(gv.iter().all(|x| x.is_finite()), "case {k}: {gv:?}");
            }
        }
    }

    #[test]
    fn prior_pulls_uninformative_matches_to_identity() {
        let n = 30;
        let src = cloud(n, [1.0, 0.8, 0.5], 21);
        // every point matched to (about) one target point: no rotation information
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(22);
        let dst: Vec<f64> = (0..n)
            .flat_map(|_| [0.3 + rng.random_range(-1e-3..1e-3), -0.2, 0.1])
            .collect();
        let w = vec![1.0; n];
        let prior = Tensor::new(&[0.5f64], &Device::Cpu).unwrap();
        let p = weighted_kabsch_with_prior(
            &t64(&src, n, 3),
            &t64(&dst, n, 3),
            &t64(&w, n, 1),
            Some(&prior),
        )
        .unwrap()
        .to_rigid()
        .unwrap();
        assert!(p.rotation.angle() < 0.01, "{}", p.rotation.angle());
        // informative matches: a small prior biases the rotation only slightly
        let q = UnitQuaternion::from_euler_angles(0.4, -0.3, 0.5);
        let dst = moved(&src, &q, Vector3::new(0.1, 0.0, 0.2));
        let small = Tensor::new(&[0.05f64], &Device::Cpu).unwrap();
        let p = weighted_kabsch_with_prior(
            &t64(&src, n, 3),
            &t64(&dst, n, 3),
            &t64(&w, n, 1),
            Some(&small),
        )
        .unwrap()
        .to_rigid()
        .unwrap();
        assert!(p.rotation.angle_to(&q).to_degrees() < 5.0);
        // and the prior's weight gets a gradient
        let pv = candle_core::Var::from_tensor(&small).unwrap();
        let l = weighted_kabsch_with_prior(
            &t64(&src, n, 3),
            &t64(&dst, n, 3),
            &t64(&w, n, 1),
            Some(pv.as_tensor()),
        )
        .unwrap()
        .rotation
        .sum_all()
        .unwrap();
        let g = l.backward().unwrap();
        let gp: Vec<f64> = g.get(pv.as_tensor()).unwrap().to_vec1().unwrap();
        assert!(gp[0].is_finite() && gp[0] != 0.0);
    }

    #[test]
    fn works_in_f32() {
        let n = 40;
        let src = cloud(n, [1.0, 1.0, 1.0], 7);
        let q = UnitQuaternion::from_euler_angles(0.7, 0.2, 0.1);
        let dst = moved(&src, &q, Vector3::new(0.5, 0.0, 0.0));
        let f = |v: &[f64], c: usize| t64(v, n, c).to_dtype(DType::F32).unwrap();
        let w = vec![1.0; n];
        let p = weighted_kabsch(&f(&src, 3), &f(&dst, 3), &f(&w, 1)).unwrap();
        let got = p.to_rigid().unwrap();
        assert!(got.rotation.angle_to(&q) < 1e-5);
    }
}
