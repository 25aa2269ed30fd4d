//! The e3pose engine: one navigator in, one pose and its verdict out, on
//! domain types. The bundle's preprocessing, segmentation → crop → rotation
//! (the pipeline), the eye stage, the confidence score, the safety verdicts
//! and the tracking rules live here. It knows no network, protocol or
//! runtime: the daemon (`e3pose-server`) and the tools build on it.

pub mod confidence;
pub mod coverage;
pub mod eye_stage;
pub mod model;
#[cfg(feature = "test-support")]
pub mod oracle;
pub mod pipeline;
pub mod prescription;
pub mod safety;
pub mod tracking;
