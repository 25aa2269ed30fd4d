//! The native CPU backend: both networks compiled for the CPU
//! ([`crate::net`]). The GPU fallback policy is in `fallback.rs`, the
//! run-time choice of a backend in `engine.rs`.

use ndarray::{Array3, Array4};

use crate::backend::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use crate::bundle::Bundle;
use crate::conv::Isa;
use crate::net::{E3Cnn, UNet};
use crate::plan::check_input;

/// Both networks compiled for the CPU, with their buffers.
#[derive(Debug, Clone)]
pub struct CpuBackend {
    unet: UNet,
    e3cnn: E3Cnn,
    classes: usize,
    isa: Isa,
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
        let expected = self.classes * dims.iter().product::<usize>();
        if probs.len() != expected {
            return Err(KernelError::OutputSize {
                net: "U-Net",
                expected,
                got: probs.len(),
            });
        }
        let probabilities =
            Array4::from_shape_vec((self.classes, dims[0], dims[1], dims[2]), probs.to_vec())
                .expect("the length was checked");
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
