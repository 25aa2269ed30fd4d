//! A loaded model: its identity, its preprocessing, and a way to make one
//! backend per worker (each worker owns its scratch and GPU buffers; the
//! GPU device and the CPU weights are shared by the process).

use std::path::Path;
use std::sync::Arc;

use e3pose_core::{Connectivity, RotationRule};
use e3pose_kernels::manifest::RotationRuleName;
use e3pose_kernels::{Backend, BackendKind, Bundle, EngineFactory, EyeStage, KernelError};
use thiserror::Error;

use crate::confidence::{Calibration, EYE_STAGE_DIR};
use crate::eye_stage::EyeSegmenter;
use crate::pipeline::PreprocessConfig;

/// Builds a fresh backend instance for one worker thread.
pub type BackendFactory = Arc<dyn Fn() -> Result<Box<dyn Backend>, KernelError> + Send + Sync>;

#[derive(Clone)]
pub struct Model {
    pub id: String,
    pub preprocess: PreprocessConfig,
    pub factory: BackendFactory,
    /// The eye stage the confidence runs on every navigator, when the
    /// bundle's calibration names one (each worker plans its own network).
    pub eye_stage: Option<Arc<EyeStage>>,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("id", &self.id)
            .field("preprocess", &self.preprocess)
            .finish_non_exhaustive()
    }
}

#[derive(Debug, Error)]
pub enum ModelError {
    #[error("model bundle {dir}: {source}")]
    Bundle {
        dir: String,
        #[source]
        source: Box<e3pose_kernels::BundleError>,
    },
    #[error("model bundle {dir}: preprocessing {what} is not supported by this server")]
    Unsupported { dir: String, what: String },
    #[error("model bundle {dir}: {source}")]
    Confidence {
        dir: String,
        #[source]
        source: crate::confidence::CalibrationError,
    },
    #[error("eye stage {dir}: {source}")]
    EyeStage {
        dir: String,
        #[source]
        source: Box<e3pose_kernels::BundleError>,
    },
    #[error(
        "eye stage {dir} is {found:?}; the confidence calibration was fitted with {expected:?}"
    )]
    EyeStageMismatch {
        dir: String,
        found: String,
        expected: String,
    },
    #[error("model bundle {dir}: backend cannot run it: {source}")]
    Backend {
        dir: String,
        #[source]
        source: Box<KernelError>,
    },
}

impl Model {
    /// Loads and validates a bundle, and checks that `kind` can run it by
    /// building one backend now (a bundle is refused whole, never half-loaded).
    pub fn load(dir: &Path, kind: BackendKind) -> Result<Model, ModelError> {
        let d = dir.display().to_string();
        let bundle = Bundle::load(dir).map_err(|source| ModelError::Bundle {
            dir: d.clone(),
            source: Box::new(source),
        })?;
        let m = bundle.manifest();
        let p = &m.preprocessing;
        let unsupported = |what: String| ModelError::Unsupported {
            dir: d.clone(),
            what,
        };
        if p.intensity_rescale.method != "minmax"
            || p.intensity_rescale.out_min != 0.0
            || p.intensity_rescale.out_max != 1.0
        {
            return Err(unsupported(format!(
                "intensity rescale {:?}",
                p.intensity_rescale
            )));
        }
        if !(p.rescale_before_resample && p.rescale_after_resample && p.e3cnn_rescale_after_crop) {
            return Err(unsupported(
                "without min-max rescaling at every step".into(),
            ));
        }
        if (p.brain_class, p.eye_class) != (1, 2) || !p.brain_largest_component {
            return Err(unsupported(format!(
                "classes brain={} eyes={} largest_component={}",
                p.brain_class, p.eye_class, p.brain_largest_component
            )));
        }
        let connectivity = Connectivity::from_count(p.component_connectivity).ok_or_else(|| {
            unsupported(format!(
                "component connectivity {}",
                p.component_connectivity
            ))
        })?;
        let [a, b, c] = p.e3cnn_input;
        if a != b || b != c {
            return Err(unsupported(format!(
                "non-cubic E3CNN input {:?}",
                p.e3cnn_input
            )));
        }
        let sane = |x: f64, hi: f64| x.is_finite() && x > 0.0 && x <= hi;
        if !sane(p.crop_fraction, 1.0) || !sane(p.unet_spacing_mm, 100.0) {
            return Err(unsupported(format!(
                "crop fraction {} / U-Net spacing {} mm",
                p.crop_fraction, p.unet_spacing_mm
            )));
        }
        // The manifest reader has already refused a convention that is not an
        // object or names a rule this engine does not know.
        let rotation_rule = match m.e3cnn.output_convention.rotation {
            RotationRuleName::SvdPseudovectorSign => RotationRule::SvdPseudovectorSign,
            RotationRuleName::SvdCrossVectors => RotationRule::SvdCrossVectors,
        };
        let calibration =
            Calibration::load_from_bundle(dir).map_err(|source| ModelError::Confidence {
                dir: d.clone(),
                source,
            })?;
        let eye_stage = match calibration.as_ref().and_then(|c| c.eye_stage.as_deref()) {
            None => None,
            Some(id) => Some(Arc::new(load_named_eye_stage(
                &dir.join(EYE_STAGE_DIR),
                id,
            )?)),
        };
        let preprocess = PreprocessConfig {
            unet_dims: p.unet_grid,
            unet_spacing_mm: p.unet_spacing_mm,
            brain_threshold: p.brain_threshold as f32,
            eye_threshold: p.eye_threshold as f32,
            connectivity,
            crop_fraction: p.crop_fraction,
            e3cnn_size: a,
            rotation_rule,
            views: calibration.as_ref().map_or(0, |c| c.views),
            calibration,
        };
        let id = m.model_id.clone();
        // One factory per model, owned by the closure every worker builds its
        // backend through: the workers share its GPU device (opened here, on
        // the proving call below) and its CPU weights.
        let engines = EngineFactory::new(kind, Arc::new(bundle));
        let factory: BackendFactory =
            Arc::new(move || Ok(Box::new(engines.engine()?) as Box<dyn Backend>));
        // Prove the backend can be built before anyone relies on this model.
        factory().map_err(|source| ModelError::Backend {
            dir: d.clone(),
            source: Box::new(source),
        })?;
        Ok(Model {
            id,
            preprocess,
            factory,
            eye_stage,
        })
    }

    /// One worker's eye stage network, when the model runs one.
    pub fn eye_segmenter(&self) -> Option<EyeSegmenter> {
        self.eye_stage.as_deref().map(EyeSegmenter::new)
    }
}

/// The eye stage in `dir`, refused unless its model id is `id` (the one the
/// calibration was fitted with).
pub fn load_named_eye_stage(dir: &Path, id: &str) -> Result<EyeStage, ModelError> {
    let d = dir.display().to_string();
    let stage = EyeStage::load(dir).map_err(|source| ModelError::EyeStage {
        dir: d.clone(),
        source: Box::new(source),
    })?;
    if stage.model_id() != id {
        return Err(ModelError::EyeStageMismatch {
            dir: d,
            found: stage.model_id().to_owned(),
            expected: id.to_owned(),
        });
    }
    Ok(stage)
}

/// Which backend a command asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackendRequest {
    /// A hardware GPU when there is one (never a software rasteriser), else the CPU.
    Auto,
    Cpu,
    /// The GPU backend on the best adapter there is; fails without one.
    Gpu,
}

/// Loads the model on the requested backend. `Auto` takes the GPU only when
/// wgpu sees a hardware adapter, and the CPU when that GPU cannot run the model.
pub fn load_model(dir: &Path, request: BackendRequest) -> Result<Model, ModelError> {
    match request {
        BackendRequest::Cpu => Model::load(dir, BackendKind::Cpu),
        BackendRequest::Gpu => Model::load(dir, BackendKind::Gpu),
        BackendRequest::Auto => match e3pose_kernels::gpu::hardware_adapter() {
            None => {
                tracing::info!("backend auto: no hardware GPU adapter; using the CPU");
                Model::load(dir, BackendKind::Cpu)
            }
            Some(a) => match Model::load(dir, BackendKind::Gpu) {
                Ok(m) => Ok(m),
                Err(e @ ModelError::Backend { .. }) => {
                    tracing::warn!(adapter = %a, error = %e, "backend auto: the GPU cannot run the model; using the CPU");
                    Model::load(dir, BackendKind::Cpu)
                }
                Err(e) => Err(e),
            },
        },
    }
}
