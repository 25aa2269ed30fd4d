//! The native CPU backend and the run-time [`Engine`] choice.

use ndarray::{Array3, Array4};

use crate::backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use crate::bundle::Bundle;
use crate::conv::Isa;
use crate::net::{E3Cnn, UNet};

/// Both networks compiled for the CPU, with their buffers.
#[derive(Debug, Clone)]
pub struct CpuBackend {
    unet: UNet,
    e3cnn: E3Cnn,
    classes: usize,
    isa: Isa,
}

fn check_input(input: &Array3<f32>, expected: [usize; 3]) -> Result<(), KernelError> {
    let got = [input.dim().0, input.dim().1, input.dim().2];
    if got != expected {
        return Err(KernelError::InputShape { expected, got });
    }
    if input.iter().any(|v| !v.is_finite()) {
        return Err(KernelError::NonFiniteInput);
    }
    Ok(())
}

impl CpuBackend {
    pub fn new(bundle: &Bundle) -> Self {
        Self {
            unet: UNet::new(bundle),
            e3cnn: E3Cnn::new(bundle),
            classes: bundle.manifest().unet.classes.len(),
            isa: Isa::detect(),
        }
    }

    pub fn unet(&mut self) -> &mut UNet {
        &mut self.unet
    }

    pub fn e3cnn(&mut self) -> &mut E3Cnn {
        &mut self.e3cnn
    }
}

impl Backend for CpuBackend {
    fn kind(&self) -> BackendKind {
        BackendKind::Cpu
    }

    fn describe(&self) -> String {
        format!(
            "cpu ({:?} microkernel, {} threads)",
            self.isa,
            rayon::current_num_threads()
        )
    }

    fn unet_input_dims(&self) -> [usize; 3] {
        self.unet.input_dims()
    }

    fn e3cnn_input_size(&self) -> usize {
        self.e3cnn.input_size()
    }

    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        let dims = self.unet.input_dims();
        check_input(input, dims)?;
        let x = input.as_standard_layout();
        let probs = self.unet.forward(x.as_slice().unwrap_or_default(), None);
        let probabilities =
            Array4::from_shape_vec((self.classes, dims[0], dims[1], dims[2]), probs.to_vec())
                .map_err(|e| KernelError::Device {
                    backend: "cpu",
                    reason: e.to_string(),
                })?;
        Ok(Segmentation { probabilities })
    }

    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        let s = self.e3cnn.input_size();
        check_input(input, [s; 3])?;
        let x = input.as_standard_layout();
        let [e_x, e_y, e_z] = self.e3cnn.forward(x.as_slice().unwrap_or_default(), None);
        Ok(RawAxes { e_x, e_y, e_z })
    }
}

/// The backend chosen at run time.
#[derive(Debug)]
pub enum Engine {
    Cpu(Box<CpuBackend>),
}

impl Engine {
    /// The native CPU backend.
    pub fn cpu(bundle: &Bundle) -> Result<Self, KernelError> {
        Ok(Self::Cpu(Box::new(CpuBackend::new(bundle))))
    }

    /// The backend of `kind`; the GPU backend is not built yet.
    pub fn new(kind: BackendKind, bundle: &Bundle) -> Result<Self, KernelError> {
        match kind {
            BackendKind::Cpu => Self::cpu(bundle),
            BackendKind::Gpu => Err(KernelError::Device {
                backend: "gpu",
                reason: "the GPU backend is not available in this build".to_owned(),
            }),
        }
    }

    fn inner(&self) -> &dyn Backend {
        match self {
            Self::Cpu(b) => b.as_ref(),
        }
    }

    fn inner_mut(&mut self) -> &mut dyn Backend {
        match self {
            Self::Cpu(b) => b.as_mut(),
        }
    }
}

impl Backend for Engine {
    fn kind(&self) -> BackendKind {
        self.inner().kind()
    }

    fn describe(&self) -> String {
        self.inner().describe()
    }

    fn unet_input_dims(&self) -> [usize; 3] {
        self.inner().unet_input_dims()
    }

    fn e3cnn_input_size(&self) -> usize {
        self.inner().e3cnn_input_size()
    }

    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        self.inner_mut().segment(input)
    }

    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        self.inner_mut().rotation_axes(input)
    }
}
