//! CPU convolutions: one [`ConvSpec`] describes a conv, [`ConvOp`] picks
//! the algorithm for the input size it will see and packs the weights for
//! that algorithm alone ([`ConvImpl`], one variant per algorithm):
//!
//! - [`PackedConv`] (`direct.rs`): the strip path, a blocked GEMM over
//!   (C_out × C_in·k³) with the im2col done strip by strip;
//! - [`Winograd2d`] (`winograd2d.rs`): F(2×2, r×r) in (x, y), direct along z
//!   (the default for the E3CNN's 5-tap convs on large planes);
//! - [`Winograd3d`] (`winograd3d.rs`): F(2×2×2, r³), opt-in;
//! - [`TapConv`] (`tapwise.rs`): one GEMM per tap over the positions it
//!   reaches (the default on small grids).
//!
//! All run on the register tiles, ISA dispatch, row groups and padding of
//! `microkernel.rs`; the two Winograd paths share their transforms
//! (`winograd.rs`).

mod direct;
mod microkernel;
mod tapwise;
mod winograd;
mod winograd2d;
mod winograd3d;

pub use direct::{ConvScratch, Mode, PackedConv};
pub use microkernel::{Epilogue, Isa, NR, pad_into};
pub use tapwise::{TapConv, TapScratch};
pub use winograd::Transforms;
pub use winograd2d::{Winograd2d, Winograd2dScratch};
pub use winograd3d::{Winograd3d, Winograd3dScratch};

use microkernel::RowPlan;

/// A convolution as the network states it: a 3D "same" conv of
/// `weight` `[c_out, c_in, k, k, k]`, with `centre` `[c_out, c_in]` added to
/// the centre tap (an E3CNN self-connection) and `bias` `[c_out]` when
/// given. `classes` optionally gives a sort key per input and per output
/// channel (the irreps' parity classes): channels with equal keys keep their
/// order, and a good order makes the zero blocks contiguous. Every backend
/// packs its kernels from one of these (the GPU orders its output tiles by
/// the output keys).
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec<'a> {
    pub weight: &'a [f32],
    pub centre: Option<&'a [f32]>,
    pub bias: Option<&'a [f32]>,
    pub c_out: usize,
    pub c_in: usize,
    pub k: usize,
    pub classes: Option<(&'a [u8], &'a [u8])>,
}

impl<'a> ConvSpec<'a> {
    /// A plain conv of `weight`: no centre, bias or classes.
    pub fn new(weight: &'a [f32], c_out: usize, c_in: usize, k: usize) -> Self {
        Self {
            weight,
            centre: None,
            bias: None,
            c_out,
            c_in,
            k,
            classes: None,
        }
    }

    /// Index of the centre tap in `k³`.
    pub fn centre_tap(&self) -> usize {
        let k = self.k;
        (k / 2) * k * k + (k / 2) * k + k / 2
    }

    /// The bias, zeros when there is none.
    pub(crate) fn bias_or_zero(&self) -> Vec<f32> {
        self.bias
            .map_or_else(|| vec![0.0; self.c_out], <[f32]>::to_vec)
    }

    /// Multiply-adds of the dense conv per output voxel.
    fn dense_macs_per_voxel(&self) -> usize {
        self.c_in * self.c_out * self.k * self.k * self.k
    }
}

/// Grids with every side at most this run 5-tap convs tap by tap by default:
/// on 4³, 66% of the (tap, position) pairs fall in the padding, and the light
/// E3CNN's 4³ convs ran 1.8–2.0× faster tap by tap (minima, alternated). On
/// 8³ (39% padding) it issued fewer MACs but ran no faster than the packed
/// strips (light l2.conv1 7.8 vs 6.4 ms, l2.conv2 12.1 vs 12.1: more and
/// shorter register-tile calls eat the saving), so it stops at 4.
pub const TAPWISE_MAX_SIDE: usize = 4;

/// Which algorithm a [`ConvOp`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algorithm {
    /// [`PackedConv`]: every tap.
    Direct,
    /// [`Winograd2d`]: F(2×2, r×r) in (x, y), direct along z (default where it fits).
    Winograd2d,
    /// [`Winograd3d`]: F(2×2×2, r³) (opt-in; memory-bound here).
    Winograd3d,
    /// [`TapConv`]: one GEMM per tap over the positions it reaches (default
    /// on small grids, where most taps read padding).
    Tapwise,
}

impl Algorithm {
    /// The family name reports and tests use: "direct", "winograd", "tapwise".
    pub fn family(self) -> &'static str {
        match self {
            Algorithm::Direct => "direct",
            Algorithm::Winograd2d | Algorithm::Winograd3d => "winograd",
            Algorithm::Tapwise => "tapwise",
        }
    }

    /// The default algorithm for a k-tap conv with `c_in` inputs on `dims`:
    /// Winograd-2D for the 5-tap E3CNN kernels on planes of at least 16×16
    /// with 8+ input channels (measured 1.2–1.9× faster than direct there),
    /// else direct/packed. The 3-tap U-Net convs stay direct: with 8–64
    /// channels the transforms eat the gain; so do 8³ and 4³ planes. (Timed
    /// op by op, the light E3CNN's 30→36 conv on 32³ looked faster direct;
    /// in the whole network Winograd-2D there was 4–6 ms faster.) Tap by
    /// tap on grids of side [`TAPWISE_MAX_SIDE`] and less.
    pub fn default_for(k: usize, c_in: usize, dims: [usize; 3]) -> Self {
        if k == 5 && c_in >= 8 && dims[1] >= 16 && dims[2] >= 16 && Winograd2d::supports(dims) {
            Algorithm::Winograd2d
        } else if k == 5 && dims.iter().all(|&d| d <= TAPWISE_MAX_SIDE) {
            Algorithm::Tapwise
        } else {
            Algorithm::Direct
        }
    }
}

/// One algorithm's convolution, its weights packed for that algorithm only.
#[derive(Debug, Clone)]
pub enum ConvImpl {
    Direct(PackedConv),
    Winograd2d(Winograd2d),
    Winograd3d(Winograd3d),
    Tapwise(TapConv),
}

/// A convolution with its algorithm fixed at build time for the input size
/// it will see (`dims`).
#[derive(Debug, Clone)]
pub struct ConvOp {
    imp: ConvImpl,
    dims: [usize; 3],
    macs: f64,
    dense_macs: f64,
}

/// Scratch memory of every convolution algorithm.
#[derive(Debug, Default, Clone)]
pub struct ConvOpScratch {
    pub direct: ConvScratch,
    pub winograd2d: Winograd2dScratch,
    pub winograd3d: Winograd3dScratch,
    pub tapwise: TapScratch,
}

impl ConvOp {
    /// The conv of `spec` on inputs of `dims`; `algorithm` overrides the
    /// default (falling back to direct where the size or kernel does not
    /// allow it).
    pub fn new(spec: &ConvSpec<'_>, dims: [usize; 3], algorithm: Option<Algorithm>) -> Self {
        let k = spec.k;
        let algo = algorithm.unwrap_or_else(|| Algorithm::default_for(k, spec.c_in, dims));
        let winograd_k = k == 3 || k == 5;
        let plan = RowPlan::new(spec);
        let n = (dims[0] * dims[1] * dims[2]) as f64;
        // Multiply-adds per voxel of the strip path, and of all k³ taps
        // (Winograd transforms the whole cube, zero corner taps included).
        let per = plan.macs_issued as f64;
        let kf = k as f64;
        let per_all = per * kf.powi(3) / plan.live_taps.len() as f64;
        let a = kf + 1.0;
        let (imp, macs) = match algo {
            Algorithm::Winograd3d if winograd_k && Winograd3d::supports(dims) => (
                ConvImpl::Winograd3d(Winograd3d::from_plan(spec, &plan)),
                per_all / kf.powi(3) * a.powi(3) / 8.0 * n,
            ),
            Algorithm::Winograd2d if winograd_k && Winograd2d::supports(dims) => (
                ConvImpl::Winograd2d(Winograd2d::from_plan(spec, &plan)),
                per_all / kf.powi(3) * a.powi(2) * kf / 4.0 * n,
            ),
            Algorithm::Tapwise => {
                let t = TapConv::new(spec, dims);
                // By default only where it saves work: with few output
                // channels (the 9-channel output conv) its dead lanes cost
                // more than the padding taps it skips.
                if algorithm.is_some() || (t.macs() as f64) < 0.75 * per * n {
                    let macs = t.macs() as f64;
                    (ConvImpl::Tapwise(t), macs)
                } else {
                    (ConvImpl::Direct(PackedConv::from_plan(spec, plan)), per * n)
                }
            }
            _ => (ConvImpl::Direct(PackedConv::from_plan(spec, plan)), per * n),
        };
        Self {
            imp,
            dims,
            macs,
            dense_macs: spec.dense_macs_per_voxel() as f64 * n,
        }
    }

    pub fn algorithm(&self) -> Algorithm {
        match self.imp {
            ConvImpl::Direct(_) => Algorithm::Direct,
            ConvImpl::Winograd2d(_) => Algorithm::Winograd2d,
            ConvImpl::Winograd3d(_) => Algorithm::Winograd3d,
            ConvImpl::Tapwise(_) => Algorithm::Tapwise,
        }
    }

    /// The algorithm's convolution.
    pub fn implementation(&self) -> &ConvImpl {
        &self.imp
    }

    pub fn is_winograd(&self) -> bool {
        matches!(self.imp, ConvImpl::Winograd2d(_) | ConvImpl::Winograd3d(_))
    }

    /// The input size the op was planned for.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Multiply-adds issued per forward on the planned size (per-point
    /// products only for Winograd).
    pub fn macs(&self) -> f64 {
        self.macs
    }

    /// Multiply-adds of the dense direct convolution on the planned size.
    pub fn dense_macs(&self) -> f64 {
        self.dense_macs
    }

    pub fn forward(
        &self,
        x: &[f32],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut ConvOpScratch,
    ) {
        self.forward_elu(x, dims, out, scratch, None);
    }

    /// The convolution followed by an ELU with `alpha` when given.
    pub fn forward_elu(
        &self,
        x: &[f32],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut ConvOpScratch,
        elu: Option<f32>,
    ) {
        let epi = Epilogue { elu, affine: None };
        self.forward_parts(&[x], dims, out, scratch, epi);
    }

    /// [`Self::forward_elu`] on the channel concatenation of `parts` (a
    /// U-Net skip and its upsampled partner), never materialised. Only the
    /// direct path runs on other sizes than the planned one; the others
    /// panic there (a wiring bug: networks call every op on its planned size).
    pub fn forward_parts(
        &self,
        parts: &[&[f32]],
        dims: [usize; 3],
        out: &mut [f32],
        scratch: &mut ConvOpScratch,
        epi: Epilogue<'_>,
    ) {
        let planned = |name: &str| {
            assert_eq!(
                dims, self.dims,
                "a {name} conv planned for {:?} called on {dims:?}",
                self.dims
            );
        };
        match &self.imp {
            ConvImpl::Direct(c) => {
                c.forward_parts(parts, dims, out, &mut scratch.direct, epi);
                return;
            }
            ConvImpl::Tapwise(t) => {
                planned("tap-wise");
                t.forward_parts(parts, out, &mut scratch.tapwise, epi);
                return;
            }
            ConvImpl::Winograd2d(w) => {
                planned("Winograd-2D");
                w.forward_parts(parts, dims, out, &mut scratch.winograd2d);
            }
            ConvImpl::Winograd3d(w) => {
                planned("Winograd-3D");
                w.forward_parts(parts, dims, out, &mut scratch.winograd3d);
            }
        }
        // The Winograd output transforms have no epilogue: a second pass.
        if !epi.is_identity() {
            let n: usize = dims.iter().product();
            for (o, ch) in out.chunks_mut(n.max(1)).enumerate() {
                for v in ch.iter_mut() {
                    *v = epi.apply(o, *v);
                }
            }
        }
    }
}
