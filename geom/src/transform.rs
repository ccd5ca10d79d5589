use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};

use crate::GeomError;

/// A rigid motion x -> R x + t, kept in f64 so composing many of them stays exact enough.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidTransform {
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl Default for RigidTransform {
    fn default() -> Self {
        Self::identity()
    }
}

impl RigidTransform {
    pub fn identity() -> Self {
        Self {
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    pub fn new(rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// Moves one point.
    #[inline]
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let v =
            self.rotation * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + self.translation;
        [v.x as f32, v.y as f32, v.z as f32]
    }

    /// Moves every point of a cloud.
    pub fn apply_all(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let r: Matrix3<f64> = self.rotation.to_rotation_matrix().into_inner();
        let t = self.translation;
        points
            .iter()
            .map(|p| {
                let v = r * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + t;
                [v.x as f32, v.y as f32, v.z as f32]
            })
            .collect()
    }

    /// The homogeneous 4 x 4 matrix that maps source coordinates onto target coordinates.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = self.rotation.to_homogeneous();
        m[(0, 3)] = self.translation.x;
        m[(1, 3)] = self.translation.y;
        m[(2, 3)] = self.translation.z;
        m
    }

    /// Reads a homogeneous matrix back, checking that it is a rigid motion (orthonormal
    /// rotation with determinant +1 within 1e-4, last row 0 0 0 1).
    pub fn from_matrix(m: &Matrix4<f64>) -> Result<Self, GeomError> {
        if m.iter().any(|v| !v.is_finite()) {
            return Err(GeomError::NotRigid("matrix has non-finite entries".into()));
        }
        let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-6 {
            return Err(GeomError::NotRigid(format!(
                "last row is {last:?}, expected [0, 0, 0, 1]"
            )));
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let orth = (r.transpose() * r - Matrix3::identity()).abs().max();
        let det = r.determinant();
        if orth > 1e-4 || (det - 1.0).abs() > 1e-4 {
            return Err(GeomError::NotRigid(format!(
                "rotation block is not a proper rotation (|R^T R - I| = {orth:.2e}, det = {det:.6})"
            )));
        }
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        Ok(Self {
            rotation,
            translation: Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        })
    }

    /// `self ∘ first`: apply `first`, then `self`.
    pub fn compose(&self, first: &RigidTransform) -> Self {
        Self {
            rotation: self.rotation * first.rotation,
            translation: self.rotation * first.translation + self.translation,
        }
    }

    pub fn inverse(&self) -> Self {
        let inv = self.rotation.inverse();
        Self {
            rotation: inv,
            translation: -(inv * self.translation),
        }
    }

    /// The rotation as a unit quaternion (w, x, y, z) with w >= 0.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = self.rotation.quaternion();
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.i, s * q.j, s * q.k]
    }

    /// Rotation angle in degrees (0..=180).
    pub fn angle_degrees(&self) -> f64 {
        self.rotation.angle().to_degrees()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_round_trip_compose_and_inverse() {
        let a = RigidTransform::new(
            UnitQuaternion::from_euler_angles(0.3, -0.2, 0.5),
            Vector3::new(1.0, -2.0, 0.5),
        );
        let b = RigidTransform::new(
            UnitQuaternion::from_euler_angles(-0.1, 0.4, 0.05),
            Vector3::new(0.0, 0.3, -1.0),
        );
        let back = RigidTransform::from_matrix(&a.matrix()).unwrap();
        assert!((back.matrix() - a.matrix()).abs().max() < 1e-12);
        let p = [0.7f32, -1.1, 2.0];
        let ab = a.compose(&b).apply(p);
        let seq = a.apply(b.apply(p));
        for j in 0..3 {
            assert!((ab[j] - seq[j]).abs() < 1e-5);
        }
        let id = a.compose(&a.inverse()).matrix();
        assert!((id - Matrix4::identity()).abs().max() < 1e-12);
        let q = a.quaternion_wxyz();
        assert!(q[0] >= 0.0 && ((q.iter().map(|v| v * v).sum::<f64>()) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rejects_non_rigid_matrices() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = 2.0;
        assert!(matches!(
            RigidTransform::from_matrix(&m),
            Err(GeomError::NotRigid(_))
        ));
        let mut m = Matrix4::identity();
        m[(0, 0)] = -1.0; // a reflection
        assert!(RigidTransform::from_matrix(&m).is_err());
        let mut m = Matrix4::identity();
        m[(3, 0)] = 0.5;
        assert!(RigidTransform::from_matrix(&m).is_err());
    }
}
