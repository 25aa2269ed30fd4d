//! The simulated scanner side of e3pose: procedural fetal heads in a uterus,
//! navigator acquisition with MRI artifacts, fetal head motion, training
//! dataset export and preview montages.
//!
//! Everything follows the conventions of [`e3pose_core`]: LPS world in mm,
//! the head frame (origin at the brain centre of mass, e_x left→right,
//! e_y posterior→anterior, e_z inferior→superior of the fetus) and head poses
//! x_w = R x_h + t.
//!
//! - [`phantom`]: an analytic (implicit-surface) fetus, placenta, uterus and
//!   mother, evaluated at any world point through the head pose.
//! - [`harmonic`]: a second, independently built phantom family (star-shaped
//!   spherical-harmonic surfaces, its own contrast and mother), never used
//!   for training: the cross-family test set.
//! - [`acquisition`]: field-of-view boxes and PSF-integrated rendering of a
//!   phantom into a [`e3pose_core::Volume`] plus its label map.
//! - [`artifacts`]: Rician noise, a smooth polynomial bias field and the
//!   spin-history saturation band of a previously excited slice.
//! - [`motion`]: a stochastic fetal head motion model sampled once per TR,
//!   and trajectories saved to / loaded from CSV.
//! - [`annotation`]: the E(3)-Pose annotation rule (head frame from brain and
//!   eye labels).
//! - [`dataset`]: reproducible training-set export (NIfTI + pose CSV).
//! - [`preview`]: PNG montages of orthogonal slices with a label overlay.
//! - [`bridge_client`]: the scanner side of the ERTI and MRD bridge protocols.
//! - [`scan`]: the closed-loop interleaved acquisition against a pose server
//!   (over a [`link::PoseLink`]), scored against motion-blind prescriptions.
//! - [`soak`]: many concurrent scanners at TR cadence, latency and reply books.
//! - [`link`], [`stats`], [`chart`]: the gRPC link (messages encoded by
//!   `e3pose_proto::convert`), percentiles and the reply ledger, PNG charts
//!   (plotters, with an embedded DejaVu Sans).
//!
//! A simulated session, navigator by navigator:
//!
//! ```
//! use e3pose_client_sim::{ArtifactSpec, MotionModel, NavigatorSpec, Phantom, SpinHistory, acquire_navigator};
//! use e3pose_core::{Plane, Pose};
//! use nalgebra::{Point3, Vector3};
//!
//! let phantom = Phantom::sample(30.0, 7)?; // GA 30 weeks, seed 7
//! let motion = MotionModel::default().simulate(&phantom.rest_pose(), 3, 1)?; // 3 TRs
//! for (k, tr) in motion.samples.iter().enumerate() {
//!     // previous slice: 3 mm thick, 1 s before, through the head centre
//!     let prev = Plane::new(Pose::new(tr.pose.rotation, tr.pose.translation));
//!     let artifacts = ArtifactSpec {
//!         snr: Some(15.0),
//!         spin_history: Some(SpinHistory::new(prev, 3.0, 1.0, 4.0)?),
//!         ..ArtifactSpec::none()
//!     };
//!     let spec = NavigatorSpec::new(Point3::from(tr.pose.translation + Vector3::new(5.0, 0.0, 0.0)));
//!     let nav = acquire_navigator(&phantom, &tr.pose, &spec, &artifacts, k as u64)?;
//!     assert_eq!(nav.volume.dims(), [54, 54, 20]); // 324×324×120 mm at 6 mm
//!     assert_eq!(nav.pose, tr.pose); // the ground truth travels with the image
//! }
//! # Ok::<(), e3pose_client_sim::SimError>(())
//! ```

pub mod acquisition;
pub mod annotation;
pub mod artifacts;
pub mod bridge_client;
pub mod bridge_link;
pub mod chart;
pub mod cli_security;
pub mod dataset;
pub mod harmonic;
pub mod link;
pub mod motion;
pub mod phantom;
pub mod preview;
pub mod rng;
pub mod scan;
mod sdf;
pub mod slices;
pub mod soak;
pub mod stats;
pub mod study;
pub mod study_chart;

pub use acquisition::{
    Acquisition, NavigatorSpec, Psf, RenderOptions, Scene, acquire, acquire_navigator,
    acquire_scene, render, render_scene,
};
pub use annotation::{
    AnnotationError, HeadAnnotation, annotate_labels, annotate_labels_with_hint,
    head_frame_from_landmarks,
};
pub use artifacts::{ArtifactSpec, BiasField, SpinHistory};
pub use motion::{MotionModel, MotionState, Trajectory, TrajectorySample};
pub use phantom::{
    Biometry, ContrastMode, LesionKind, LesionSpec, Phantom, PhantomOptions, Texture, Tissue,
};

use thiserror::Error;

/// Errors of the simulator library. Every outside input (CLI values, CSV
/// files, specs) is checked and reported through this type.
#[derive(Debug, Error)]
pub enum SimError {
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter { name: &'static str, reason: String },
    #[error(transparent)]
    Volume(#[from] e3pose_core::VolumeError),
    #[error(transparent)]
    Nifti(#[from] e3pose_core::nifti::NiftiError),
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}: {reason}")]
    Csv {
        path: String,
        line: usize,
        reason: String,
    },
    #[error("PNG encoding failed: {0}")]
    Png(String),
    #[error("drawing a chart failed: {0}")]
    Chart(String),
}

impl SimError {
    pub(crate) fn param(name: &'static str, reason: impl Into<String>) -> Self {
        SimError::InvalidParameter {
            name,
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        SimError::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

/// Checks that a parameter is finite and inside `[lo, hi]`.
pub(crate) fn check_range(
    name: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
) -> Result<f64, SimError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(value)
    } else {
        Err(SimError::param(
            name,
            format!("{value} is outside [{lo}, {hi}]"),
        ))
    }
}
