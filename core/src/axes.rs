//! The E(3)-Pose output step: raw head axes from the network → a rotation.
//!
//! The network predicts e_x as a pseudovector (`1e`), whose sign flips under a
//! reflection of the input, and e_y, e_z as true vectors (`1o`). The sign of
//! e_x therefore carries no information: it is chosen so that det R = +1.

use nalgebra::{Matrix3, Rotation3, Vector3};
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum AxisError {
    #[error("predicted axis {axis} is not finite")]
    NonFinite { axis: &'static str },
    #[error("predicted axis {axis} has norm {norm:e}, too small to define a direction")]
    Degenerate { axis: &'static str, norm: f64 },
}

/// Norms below this are treated as "no direction predicted".
pub const MIN_AXIS_NORM: f64 = 1e-8;

/// The rotation recovered from the network's three axes, with diagnostics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisEstimate {
    pub rotation: Rotation3<f64>,
    /// Norms of the raw e_x, e_y, e_z before normalisation (a confidence cue).
    pub norms: [f64; 3],
    /// Whether −e_x was used to make the frame right-handed.
    pub flipped_pseudovector: bool,
    /// Frobenius distance between the normalised axes and the rotation (0 for
    /// perfectly orthogonal predictions; up to 2√3 for contradictory ones).
    pub orthogonality_residual: f64,
}

/// How the three predicted axes become a rotation. The bundle names it
/// (`e3cnn.output_convention.rotation`, BUNDLE.md 5.4; the names are read by
/// `e3pose_kernels::manifest::RotationRuleName`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RotationRule {
    /// The method's rule: all three axes, the sign of e_x chosen for det = +1.
    #[default]
    SvdPseudovectorSign,
    /// e_x replaced by e_y × e_z before the same orthonormalisation. For a
    /// network whose pseudovector is its weakest output; the vectors then
    /// decide the whole frame.
    SvdCrossVectors,
}

/// [`rotation_from_axes`] under `rule`. The norms reported are always the raw
/// network outputs, e_x's included, so confidence cues do not change meaning
/// with the rule.
pub fn rotation_by_rule(
    rule: RotationRule,
    ex: Vector3<f64>,
    ey: Vector3<f64>,
    ez: Vector3<f64>,
) -> Result<AxisEstimate, AxisError> {
    match rule {
        RotationRule::SvdPseudovectorSign => rotation_from_axes(ex, ey, ez),
        RotationRule::SvdCrossVectors => {
            let uy = checked_unit("e_y", ey)?.0;
            let uz = checked_unit("e_z", ez)?.0;
            let ex_norm = checked_unit("e_x", ex).map_or(0.0, |(_, n)| n);
            // Parallel e_y and e_z leave no cross product: that is the
            // degenerate case of this rule, named after the axis it makes.
            let mut est = rotation_from_axes(uy.cross(&uz), ey, ez)?;
            est.norms[0] = ex_norm;
            Ok(est)
        }
    }
}

fn checked_unit(axis: &'static str, v: Vector3<f64>) -> Result<(Vector3<f64>, f64), AxisError> {
    if v.iter().any(|c| !c.is_finite()) {
        return Err(AxisError::NonFinite { axis });
    }
    let norm = v.norm();
    if norm < MIN_AXIS_NORM {
        return Err(AxisError::Degenerate { axis, norm });
    }
    Ok((v / norm, norm))
}

/// Normalise each axis, stack them as columns, take the closest rotation
/// (U Vᵀ of the SVD), and choose the sign of e_x that gives det = +1.
pub fn rotation_from_axes(
    ex: Vector3<f64>,
    ey: Vector3<f64>,
    ez: Vector3<f64>,
) -> Result<AxisEstimate, AxisError> {
    let mut unit = [Vector3::zeros(); 3];
    let mut norms = [0.0; 3];
    for (a, (name, v)) in [("e_x", ex), ("e_y", ey), ("e_z", ez)]
        .into_iter()
        .enumerate()
    {
        (unit[a], norms[a]) = checked_unit(name, v)?;
    }
    let m = Matrix3::from_columns(&unit);
    let flipped = m.determinant() < 0.0;
    let m = if flipped {
        Matrix3::from_columns(&[-unit[0], unit[1], unit[2]])
    } else {
        m
    };
    let r = closest_rotation(&m);
    Ok(AxisEstimate {
        rotation: r,
        norms,
        flipped_pseudovector: flipped,
        orthogonality_residual: (r.matrix() - m).norm(),
    })
}

/// The rotation nearest to `m` in Frobenius norm. When `m` is (nearly) singular
/// the polar factor may be a reflection; the singular direction with the
/// smallest singular value then takes the sign that makes det = +1.
fn closest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (u, vt) = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => (u, vt),
        _ => return Rotation3::identity(),
    };
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        // nalgebra does not promise sorted singular values: flip the smallest.
        let (imin, _) =
            svd.singular_values
                .iter()
                .enumerate()
                .fold(
                    (0, f64::INFINITY),
                    |best, (i, &s)| if s < best.1 { (i, s) } else { best },
                );
        d[(imin, imin)] = -1.0;
    }
    Rotation3::from_matrix_unchecked(u * d * vt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn arb_rotation() -> impl Strategy<Value = Rotation3<f64>> {
        proptest::array::uniform3(-3.2f64..3.2)
            .prop_map(|a| Rotation3::from_euler_angles(a[0], a[1], a[2]))
    }

    proptest! {
        #[test]
        fn recovers_rotation_from_scaled_sign_flipped_noisy_axes(
            r in arb_rotation(),
            scale in proptest::array::uniform3(0.01f64..50.0),
            flip in any::<bool>(),
            noise in proptest::array::uniform9(-0.05f64..0.05),
        ) {
            let cols: Vec<Vector3<f64>> = (0..3).map(|c| r.matrix().column(c).into()).collect();
            let sign = if flip { -1.0 } else { 1.0 };
            let n = |a: usize| Vector3::new(noise[3 * a], noise[3 * a + 1], noise[3 * a + 2]);
            let est = rotation_from_axes(
                (cols[0] + n(0)) * scale[0] * sign,
                (cols[1] + n(1)) * scale[1],
                (cols[2] + n(2)) * scale[2],
            ).expect("well-posed axes");
            let m = est.rotation.matrix();
            prop_assert!((m.determinant() - 1.0).abs() < 1e-9);
            prop_assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-9);
            prop_assert_eq!(est.flipped_pseudovector, flip);
            // With per-component noise ≤ 0.05 the recovered frame stays within ~8°.
            let err = crate::metrics::rotation_error(&est.rotation, &r).to_degrees();
            prop_assert!(err < 8.0, "error {}°", err);
            let exact = rotation_from_axes(cols[0] * sign, cols[1], cols[2]).expect("exact axes");
            prop_assert!(crate::metrics::rotation_error(&exact.rotation, &r) < 1e-6);
        }

        #[test]
        fn always_a_proper_rotation(v in proptest::array::uniform9(-1.0f64..1.0)) {
            let col = |a: usize| Vector3::new(v[3 * a], v[3 * a + 1], v[3 * a + 2]);
            if let Ok(est) = rotation_from_axes(col(0), col(1), col(2)) {
                let m = est.rotation.matrix();
                prop_assert!((m.determinant() - 1.0).abs() < 1e-9);
                prop_assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-9);
            }
        }
    }

    #[test]
    fn the_cross_rule_ignores_the_pseudovector() {
        let r = Rotation3::from_euler_angles(0.3, -1.1, 2.0);
        let col = |c: usize| -> Vector3<f64> { r.matrix().column(c).into() };
        let garbage = Vector3::new(0.2, -0.9, 0.4);
        let est = rotation_by_rule(RotationRule::SvdCrossVectors, garbage, col(1) * 3.0, col(2))
            .expect("well-posed vectors");
        assert!(crate::metrics::rotation_error(&est.rotation, &r) < 1e-9);
        assert!(!est.flipped_pseudovector);
        assert!((est.norms[0] - garbage.norm()).abs() < 1e-12);
        assert!((est.norms[1] - 3.0).abs() < 1e-12);
        // The same garbage through the method's rule gives another frame.
        let svd = rotation_by_rule(RotationRule::SvdPseudovectorSign, garbage, col(1), col(2))
            .expect("finite axes");
        assert!(crate::metrics::rotation_error(&svd.rotation, &r) > 0.1);
        // A missing e_x does not matter to it; parallel vectors do.
        assert!(
            rotation_by_rule(
                RotationRule::SvdCrossVectors,
                Vector3::zeros(),
                col(1),
                col(2)
            )
            .is_ok()
        );
        assert!(matches!(
            rotation_by_rule(RotationRule::SvdCrossVectors, garbage, col(2), col(2)),
            Err(AxisError::Degenerate { axis: "e_x", .. })
        ));
        assert!(matches!(
            rotation_by_rule(
                RotationRule::SvdCrossVectors,
                garbage,
                Vector3::zeros(),
                col(2)
            ),
            Err(AxisError::Degenerate { axis: "e_y", .. })
        ));
    }

    #[test]
    fn collinear_axes_still_give_a_rotation() {
        let v = Vector3::new(0.0, 0.0, 1.0);
        let est = rotation_from_axes(v, v, v).expect("finite, non-zero");
        assert!((est.rotation.matrix().determinant() - 1.0).abs() < 1e-9);
        assert!(est.orthogonality_residual > 1.0);
    }

    #[test]
    fn rejects_degenerate_axes() {
        let z = Vector3::zeros();
        let x = Vector3::x();
        assert!(matches!(
            rotation_from_axes(x, z, x),
            Err(AxisError::Degenerate { axis: "e_y", .. })
        ));
        assert!(matches!(
            rotation_from_axes(Vector3::new(f64::NAN, 0.0, 0.0), x, x),
            Err(AxisError::NonFinite { axis: "e_x" })
        ));
    }
}
