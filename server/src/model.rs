//! A loaded model: its identity, its preprocessing, and a way to make one
//! backend per worker (each worker owns its weights layout and scratch).

use std::sync::Arc;

use e3pose_kernels::{Backend, KernelError};

use crate::pipeline::PreprocessConfig;

/// Builds a fresh backend instance for one worker thread.
pub type BackendFactory = Arc<dyn Fn() -> Result<Box<dyn Backend>, KernelError> + Send + Sync>;

#[derive(Clone)]
pub struct Model {
    pub id: String,
    pub preprocess: PreprocessConfig,
    pub factory: BackendFactory,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("id", &self.id)
            .field("preprocess", &self.preprocess)
            .finish_non_exhaustive()
    }
}
