//! Rigid poses (SE(3)), slice planes, stack plans and prescriptions.

use nalgebra::{Matrix3, Matrix4, Point3, Rotation3, Vector3};
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum PoseError {
    #[error("matrix has a non-finite entry")]
    NonFinite,
    #[error("bottom row must be [0, 0, 0, 1]")]
    NotRigid,
    #[error("rotation part is not orthonormal (‖RᵀR − I‖ = {0:e})")]
    NotOrthonormal(f64),
    #[error("rotation part is a reflection (det = {0})")]
    Reflection(f64),
}

/// Tolerance on ‖RᵀR − I‖ when accepting a matrix as a rotation.
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-4;

/// A rigid transform x' = R x + t.
///
/// As a head pose it maps head-frame coordinates to world (LPS mm); as a plane
/// frame it maps in-plane coordinates (read, phase, normal) to its parent frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

impl Default for Pose {
    fn default() -> Self {
        Self::identity()
    }
}

impl Pose {
    pub fn new(rotation: Rotation3<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    pub fn identity() -> Self {
        Self::new(Rotation3::identity(), Vector3::zeros())
    }

    /// `self ∘ other`: first `other`, then `self`.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose::new(
            self.rotation * other.rotation,
            self.rotation * other.translation + self.translation,
        )
    }

    pub fn inverse(&self) -> Pose {
        let r = self.rotation.inverse();
        Pose::new(r, -(r * self.translation))
    }

    pub fn apply_point(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation * p.coords + self.translation)
    }

    pub fn apply_vector(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * v
    }

    pub fn to_matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(self.rotation.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// Accepts a 4×4 rigid matrix; the rotation part is re-orthonormalised
    /// (within [`ORTHONORMAL_TOLERANCE`]) so that round-trips through f32 stay rigid.
    pub fn from_matrix(m: &Matrix4<f64>) -> Result<Pose, PoseError> {
        if m.iter().any(|v| !v.is_finite()) {
            return Err(PoseError::NonFinite);
        }
        if [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]] != [0.0, 0.0, 0.0, 1.0] {
            return Err(PoseError::NotRigid);
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
        let rotation = rotation_from_matrix(&r)?;
        Ok(Pose::new(rotation, m.fixed_view::<3, 1>(0, 3).into()))
    }

    /// Rotation angle in radians (0..π).
    pub fn angle(&self) -> f64 {
        crate::metrics::rotation_error(&self.rotation, &Rotation3::identity())
    }
}

/// Validates a near-orthonormal matrix and returns the closest rotation.
pub fn rotation_from_matrix(r: &Matrix3<f64>) -> Result<Rotation3<f64>, PoseError> {
    if r.iter().any(|v| !v.is_finite()) {
        return Err(PoseError::NonFinite);
    }
    let err = (r.transpose() * r - Matrix3::identity()).norm();
    if err > ORTHONORMAL_TOLERANCE {
        return Err(PoseError::NotOrthonormal(err));
    }
    let det = r.determinant();
    if det < 0.0 {
        return Err(PoseError::Reflection(det));
    }
    let svd = r.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(PoseError::NotOrthonormal(err));
    };
    Ok(Rotation3::from_matrix_unchecked(u * vt))
}

/// A slice plane: an SE(3) frame whose origin is the slice centre and whose
/// rotation columns are the read, phase and normal directions (right-handed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub frame: Pose,
}

impl Plane {
    pub fn new(frame: Pose) -> Self {
        Self { frame }
    }

    /// From a centre and read/phase directions; the normal is read × phase.
    pub fn from_directions(
        origin: Point3<f64>,
        read: Vector3<f64>,
        phase: Vector3<f64>,
    ) -> Result<Plane, PoseError> {
        let normal = read.cross(&phase);
        let r = Matrix3::from_columns(&[read, phase, normal]);
        Ok(Plane::new(Pose::new(
            rotation_from_matrix(&r)?,
            origin.coords,
        )))
    }

    pub fn origin(&self) -> Point3<f64> {
        Point3::from(self.frame.translation)
    }

    pub fn read(&self) -> Vector3<f64> {
        self.frame.rotation.matrix().column(0).into()
    }

    pub fn phase(&self) -> Vector3<f64> {
        self.frame.rotation.matrix().column(1).into()
    }

    pub fn normal(&self) -> Vector3<f64> {
        self.frame.rotation.matrix().column(2).into()
    }

    /// The plane carried by a rigid transform: T · P.
    pub fn transformed(&self, t: &Pose) -> Plane {
        Plane::new(t.compose(&self.frame))
    }

    /// Signed distance of a point from the plane along its normal.
    pub fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        (p - self.origin()).dot(&self.normal())
    }
}

/// The prescription P̃ = T · P of a head-frame plane under head pose T.
pub fn prescribe(pose: &Pose, plane_in_head: &Plane) -> Plane {
    plane_in_head.transformed(pose)
}

/// Standard slice orientations, defined in the fetal head frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Orientation {
    /// Normal e_x (left→right); read e_y, phase e_z.
    Sagittal,
    /// Normal −e_y (anterior→posterior); read e_x, phase e_z.
    Coronal,
    /// Normal e_z (inferior→superior); read e_x, phase e_y.
    Axial,
}

impl Orientation {
    /// Rotation whose columns are (read, phase, normal) in head coordinates.
    pub fn rotation(self) -> Rotation3<f64> {
        let (x, y, z) = (Vector3::x(), Vector3::y(), Vector3::z());
        let cols = match self {
            Orientation::Sagittal => [y, z, x],
            Orientation::Coronal => [x, z, -y],
            Orientation::Axial => [x, y, z],
        };
        Rotation3::from_matrix_unchecked(Matrix3::from_columns(&cols))
    }

    pub fn name(self) -> &'static str {
        match self {
            Orientation::Sagittal => "sagittal",
            Orientation::Coronal => "coronal",
            Orientation::Axial => "axial",
        }
    }
}

impl std::str::FromStr for Orientation {
    type Err = StackPlanError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "sagittal" | "sag" => Ok(Orientation::Sagittal),
            "coronal" | "cor" => Ok(Orientation::Coronal),
            "axial" | "ax" | "transverse" => Ok(Orientation::Axial),
            other => Err(StackPlanError::UnknownOrientation(other.to_string())),
        }
    }
}

#[derive(Debug, Error, Clone, PartialEq)]
pub enum StackPlanError {
    #[error("unknown slice orientation {0:?} (expected sagittal, coronal or axial)")]
    UnknownOrientation(String),
    #[error("a stack needs at least one slice")]
    NoSlices,
    #[error("slice {name} must be finite and positive, got {value}")]
    BadLength { name: &'static str, value: f64 },
    #[error("too many slices: {0} (limit {MAX_SLICES})")]
    TooManySlices(usize),
}

/// Upper bound on slices in one stack; real stacks have at most a few hundred.
pub const MAX_SLICES: usize = 4096;

/// K parallel slices in the head frame.
#[derive(Debug, Clone, PartialEq)]
pub struct StackPlan {
    pub orientation: Option<Orientation>,
    pub thickness_mm: f64,
    pub spacing_mm: f64,
    pub slices: Vec<Plane>,
}

fn positive(name: &'static str, value: f64) -> Result<f64, StackPlanError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(StackPlanError::BadLength { name, value })
    }
}

impl StackPlan {
    /// `n` parallel slices centred on the head origin, `spacing_mm` apart
    /// (centre to centre) along the orientation's normal, in acquisition order
    /// from the most negative position to the most positive.
    pub fn parallel(
        orientation: Orientation,
        n: usize,
        thickness_mm: f64,
        spacing_mm: f64,
    ) -> Result<StackPlan, StackPlanError> {
        if n == 0 {
            return Err(StackPlanError::NoSlices);
        }
        if n > MAX_SLICES {
            return Err(StackPlanError::TooManySlices(n));
        }
        positive("thickness", thickness_mm)?;
        positive("spacing", spacing_mm)?;
        let rot = orientation.rotation();
        let normal: Vector3<f64> = rot.matrix().column(2).into();
        let slices = (0..n)
            .map(|k| {
                let offset = (k as f64 - (n as f64 - 1.0) / 2.0) * spacing_mm;
                Plane::new(Pose::new(rot, normal * offset))
            })
            .collect();
        Ok(StackPlan {
            orientation: Some(orientation),
            thickness_mm,
            spacing_mm,
            slices,
        })
    }

    /// The fewest slices at `spacing_mm` whose slabs cover `extent_mm` along the normal.
    pub fn covering(
        orientation: Orientation,
        extent_mm: f64,
        thickness_mm: f64,
        spacing_mm: f64,
    ) -> Result<StackPlan, StackPlanError> {
        positive("extent", extent_mm)?;
        positive("thickness", thickness_mm)?;
        positive("spacing", spacing_mm)?;
        // First and last slab edges must reach ±extent/2.
        let span = (extent_mm - thickness_mm).max(0.0);
        let n = (span / spacing_mm).ceil() as usize + 1;
        Self::parallel(orientation, n, thickness_mm, spacing_mm)
    }

    /// Explicit planes (head frame).
    pub fn explicit(
        slices: Vec<Plane>,
        thickness_mm: f64,
        spacing_mm: f64,
    ) -> Result<StackPlan, StackPlanError> {
        if slices.is_empty() {
            return Err(StackPlanError::NoSlices);
        }
        if slices.len() > MAX_SLICES {
            return Err(StackPlanError::TooManySlices(slices.len()));
        }
        positive("thickness", thickness_mm)?;
        positive("spacing", spacing_mm)?;
        Ok(StackPlan {
            orientation: None,
            thickness_mm,
            spacing_mm,
            slices,
        })
    }

    pub fn len(&self) -> usize {
        self.slices.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slices.is_empty()
    }

    /// All slices prescribed in world coordinates under one head pose.
    pub fn prescribe(&self, pose: &Pose) -> Vec<Plane> {
        self.slices.iter().map(|p| prescribe(pose, p)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn arb_pose() -> impl Strategy<Value = Pose> {
        (
            proptest::array::uniform3(-3.2f64..3.2),
            proptest::array::uniform3(-200.0f64..200.0),
        )
            .prop_map(|(a, t)| {
                Pose::new(
                    Rotation3::from_euler_angles(a[0], a[1], a[2]),
                    Vector3::new(t[0], t[1], t[2]),
                )
            })
    }

    fn close(a: &Pose, b: &Pose, tol: f64) -> bool {
        (a.to_matrix() - b.to_matrix()).norm() < tol
    }

    proptest! {
        #[test]
        fn composition_is_associative(a in arb_pose(), b in arb_pose(), c in arb_pose()) {
            prop_assert!(close(&a.compose(&b).compose(&c), &a.compose(&b.compose(&c)), 1e-9));
        }

        #[test]
        fn inverse_cancels(a in arb_pose(), p in proptest::array::uniform3(-100.0f64..100.0)) {
            prop_assert!(close(&a.compose(&a.inverse()), &Pose::identity(), 1e-9));
            prop_assert!(close(&a.inverse().compose(&a), &Pose::identity(), 1e-9));
            let p = Point3::new(p[0], p[1], p[2]);
            prop_assert!((a.inverse().apply_point(&a.apply_point(&p)) - p).norm() < 1e-9);
        }

        #[test]
        fn composition_matches_matrix_product(a in arb_pose(), b in arb_pose(), p in proptest::array::uniform3(-100.0f64..100.0)) {
            let m = a.to_matrix() * b.to_matrix();
            prop_assert!((a.compose(&b).to_matrix() - m).norm() < 1e-9);
            let p = Point3::new(p[0], p[1], p[2]);
            prop_assert!((a.compose(&b).apply_point(&p) - a.apply_point(&b.apply_point(&p))).norm() < 1e-9);
            let back = Pose::from_matrix(&m).expect("rigid");
            prop_assert!(close(&back, &a.compose(&b), 1e-9));
        }

        #[test]
        fn prescription_moves_with_the_head(a in arb_pose(), b in arb_pose()) {
            // Prescribing under a∘b equals prescribing under b then moving by a.
            let plan = StackPlan::parallel(Orientation::Coronal, 5, 3.0, 3.5).expect("plan");
            for (p, q) in plan.prescribe(&a.compose(&b)).iter().zip(plan.prescribe(&b)) {
                prop_assert!(close(&p.frame, &q.transformed(&a).frame, 1e-9));
            }
        }
    }

    #[test]
    fn orientations_are_right_handed_and_named() {
        for o in [
            Orientation::Sagittal,
            Orientation::Coronal,
            Orientation::Axial,
        ] {
            let r = o.rotation();
            assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
            assert_eq!(o.name().parse::<Orientation>(), Ok(o));
        }
        assert_eq!(
            Orientation::Sagittal.rotation().matrix().column(2),
            Vector3::x()
        );
        assert!("oblique".parse::<Orientation>().is_err());
    }

    #[test]
    fn from_matrix_rejects_bad_input() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = -1.0;
        assert!(matches!(
            Pose::from_matrix(&m),
            Err(PoseError::Reflection(_))
        ));
        m[(0, 0)] = 2.0;
        assert!(matches!(
            Pose::from_matrix(&m),
            Err(PoseError::NotOrthonormal(_))
        ));
        m[(0, 0)] = f64::NAN;
        assert_eq!(Pose::from_matrix(&m), Err(PoseError::NonFinite));
        let mut m = Matrix4::identity();
        m[(3, 1)] = 0.5;
        assert_eq!(Pose::from_matrix(&m), Err(PoseError::NotRigid));
    }

    #[test]
    fn stack_plans() {
        let plan = StackPlan::parallel(Orientation::Axial, 4, 3.0, 3.0).expect("plan");
        let z: Vec<f64> = plan.slices.iter().map(|p| p.origin().z).collect();
        assert_eq!(z, vec![-4.5, -1.5, 1.5, 4.5]);
        let cover = StackPlan::covering(Orientation::Sagittal, 90.0, 3.0, 3.0).expect("plan");
        assert_eq!(cover.len(), 30);
        let first = cover.slices[0].origin().x - 1.5;
        let last = cover.slices[29].origin().x + 1.5;
        assert!(first <= -45.0 + 1e-9 && last >= 45.0 - 1e-9);
        assert_eq!(
            StackPlan::parallel(Orientation::Axial, 0, 3.0, 3.0),
            Err(StackPlanError::NoSlices)
        );
        assert!(StackPlan::parallel(Orientation::Axial, 3, f64::NAN, 3.0).is_err());
        assert!(StackPlan::parallel(Orientation::Axial, 3, 3.0, -1.0).is_err());
    }
}
