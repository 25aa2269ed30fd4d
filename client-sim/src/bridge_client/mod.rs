//! Scanner-side halves of the bridge protocols: what an ICE program and a
//! pulse sequence (ERTI) or a FIRE client (MRD) send and read, so the
//! simulated scanner can drive the server's adapters. Written from the
//! protocol facts independently of the server's decoders, so a bug shared
//! by both sides cannot hide in a round trip. Blocking std sockets.

pub mod erti;
pub mod mrd;

use e3pose_core::Volume;
use nalgebra::{Matrix3, Matrix4, Vector3};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum BridgeClientError {
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("server answered something unexpected: {0}")]
    Protocol(String),
    #[error("volume cannot be sent: {0}")]
    Volume(String),
    #[error("no prescription within {0:?}")]
    Timeout(std::time::Duration),
}

/// The prescribed slice frame from the 16 numbers the server sends: columns
/// read, phase, normal, centre (LPS mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SliceFrame(pub Matrix4<f64>);

impl SliceFrame {
    pub fn from_row_major(m: &[f64]) -> Result<Self, BridgeClientError> {
        if m.len() != 16 || m.iter().any(|v| !v.is_finite()) {
            return Err(BridgeClientError::Protocol(format!(
                "a slice frame needs 16 finite numbers, got {m:?}"
            )));
        }
        Ok(Self(Matrix4::from_row_slice(m)))
    }
    pub fn read(&self) -> Vector3<f64> {
        self.0.fixed_view::<3, 1>(0, 0).into()
    }
    pub fn phase(&self) -> Vector3<f64> {
        self.0.fixed_view::<3, 1>(0, 1).into()
    }
    pub fn normal(&self) -> Vector3<f64> {
        self.0.fixed_view::<3, 1>(0, 2).into()
    }
    pub fn centre(&self) -> Vector3<f64> {
        self.0.fixed_view::<3, 1>(0, 3).into()
    }
}

/// The volume's axis directions (unit columns) and spacings, refusing a
/// sheared affine: neither protocol can carry one.
pub(crate) fn axes(volume: &Volume) -> Result<(Matrix3<f64>, [f64; 3]), BridgeClientError> {
    let lin = volume.affine().fixed_view::<3, 3>(0, 0).into_owned();
    let mut dirs = lin;
    let mut spacing = [0.0; 3];
    for (c, s) in spacing.iter_mut().enumerate() {
        *s = lin.column(c).norm();
        dirs.set_column(c, &(lin.column(c) / *s));
    }
    let skew = (dirs.transpose() * dirs - Matrix3::identity()).abs().max();
    if skew > 1e-4 {
        return Err(BridgeClientError::Volume(format!(
            "voxel axes are not orthogonal (skew {skew:.1e})"
        )));
    }
    Ok((dirs, spacing))
}
