//! Pinhole intrinsics and projection.

use nalgebra::{Isometry3, Matrix3, Point3, Vector2};

use crate::RansacError;
use crate::error::check_finite_rows;

/// Pinhole intrinsics, validated: upper-triangular with positive focal lengths.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// The camera matrix `K`.
    pub k: Matrix3<f64>,
    /// `K⁻¹`, precomputed for bearings.
    pub k_inv: Matrix3<f64>,
}

impl Intrinsics {
    /// Validates a 3×3 camera matrix (row-major `k_33[row][col]`).
    pub fn new(k_33: Matrix3<f64>) -> Result<Self, RansacError> {
        if k_33.iter().any(|v| !v.is_finite()) {
            return Err(RansacError::invalid("K", "contains NaN or inf"));
        }
        let below_diagonal = [k_33[(1, 0)], k_33[(2, 0)], k_33[(2, 1)]];
        if below_diagonal.iter().any(|&v| v != 0.0) || k_33[(2, 2)] != 1.0 {
            return Err(RansacError::invalid(
                "K",
                "must be upper-triangular with K[2,2] = 1",
            ));
        }
        if k_33[(0, 0)] <= 0.0 || k_33[(1, 1)] <= 0.0 {
            return Err(RansacError::invalid(
                "K",
                "focal lengths K[0,0] and K[1,1] must be positive",
            ));
        }
        let k_inv = k_33
            .try_inverse()
            .ok_or_else(|| RansacError::invalid("K", "is not invertible"))?;
        Ok(Self { k: k_33, k_inv })
    }

    /// Pixel of a camera-frame point; `None` when it is not in front of the camera.
    #[inline]
    pub fn project(&self, p_cam: &Point3<f64>) -> Option<Vector2<f64>> {
        if p_cam.z <= 0.0 {
            return None;
        }
        let uvw = self.k * p_cam.coords;
        Some(Vector2::new(uvw.x / uvw.z, uvw.y / uvw.z))
    }
}

/// Projects world points through `cam_from_world` and `k`; points behind the camera give NaN.
pub fn project_points(
    points_world: &[[f64; 3]],
    k: &Intrinsics,
    cam_from_world: &Isometry3<f64>,
) -> Result<Vec<[f64; 2]>, RansacError> {
    check_finite_rows(points_world, "points")?;
    Ok(points_world
        .iter()
        .map(|p| {
            let p_cam = cam_from_world * Point3::new(p[0], p[1], p[2]);
            k.project(&p_cam)
                .map_or([f64::NAN, f64::NAN], |uv| [uv.x, uv.y])
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::k_525;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn projects_by_the_pinhole_formula() {
        let k = Intrinsics::new(k_525()).unwrap();
        let pose = Isometry3::from_parts(
            Translation3::new(0.1, -0.2, 1.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.3, 0.0)),
        );
        let x = [0.5, 0.25, 2.0];
        let uv = project_points(&[x], &k, &pose).unwrap()[0];
        let c = pose * Point3::new(x[0], x[1], x[2]);
        assert!((uv[0] - (525.0 * c.x / c.z + 320.0)).abs() < 1e-9);
        assert!((uv[1] - (525.0 * c.y / c.z + 240.0)).abs() < 1e-9);
    }

    #[test]
    fn behind_the_camera_is_nan() {
        let k = Intrinsics::new(k_525()).unwrap();
        let uv = project_points(&[[0.0, 0.0, -1.0]], &k, &Isometry3::identity()).unwrap()[0];
        assert!(uv[0].is_nan() && uv[1].is_nan());
    }

    #[test]
    fn rejects_bad_intrinsics() {
        let mut lower = k_525();
        lower[(1, 0)] = 3.0;
        for bad in [Matrix3::zeros(), lower, Matrix3::from_element(f64::NAN)] {
            let err = Intrinsics::new(bad).unwrap_err();
            assert!(matches!(err, RansacError::InvalidInput { arg: "K", .. }));
        }
    }

    #[test]
    fn rejects_non_finite_points() {
        let k = Intrinsics::new(k_525()).unwrap();
        let err = project_points(
            &[[0.0; 3], [f64::NAN, 0.0, 1.0]],
            &k,
            &Isometry3::identity(),
        )
        .unwrap_err();
        assert_eq!(err.to_string(), "points: row 1 is not finite");
    }
}
