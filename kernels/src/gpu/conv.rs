//! Convolution weights laid out for `shaders/conv.wgsl`, once per model.
//!
//! Output channels are grouped into tiles of `TCO` (in the order the caller
//! gives: parity classes contiguous for the E3CNN, so a tile never mixes
//! classes). For each tile the host lists the input channels whose kernel
//! slice is not entirely zero; the shader visits only those. Weights are
//! packed per tile as `[listed input][tap][TCO]`, so staging one input
//! channel's weights is one contiguous read, and 4 output channels load as
//! one vec4. An E3CNN self-connection is added to the kernel's centre tap.

use crate::conv::ConvSpec;

/// Workgroup memory the conv shader may use (the WebGPU default limit).
const SHARED_FLOATS: usize = 16384 / 4;
pub const NO_CHANNEL: u32 = u32::MAX;

/// Spatial tile and register block of one conv pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileShape {
    pub k: usize,
    pub tx: usize,
    pub ty: usize,
    pub tz: usize,
    pub vz: usize,
    pub tco: usize,
    pub ci_chunk: usize,
}

impl TileShape {
    /// The tile of a `k`-tap conv with `c_out` outputs on a `dims` grid.
    pub fn choose(k: usize, c_out: usize, dims: [usize; 3]) -> Self {
        let (tx, ty, vz) = (4, 4, 4);
        let tz = if dims[2] > 4 { 8 } else { 4 };
        let halo = (tx + k - 1) * (ty + k - 1) * (tz + k - 1);
        let k3 = k * k * k;
        let want = c_out.next_multiple_of(4);
        let tco = [16, 8, 4]
            .into_iter()
            .find(|&t| t <= want.max(4) && halo + k3 * t <= SHARED_FLOATS)
            .unwrap_or(4);
        let ci_chunk = [4, 2, 1]
            .into_iter()
            .find(|&c| c * (halo + k3 * tco) <= SHARED_FLOATS)
            .unwrap_or(1);
        Self {
            k,
            tx,
            ty,
            tz,
            vz,
            tco,
            ci_chunk,
        }
    }

    /// The WGSL constants the conv shader expects.
    pub fn wgsl_prefix(&self) -> String {
        format!(
            "const K: u32 = {}u;\nconst TX: u32 = {}u;\nconst TY: u32 = {}u;\nconst TZ: u32 = {}u;\n\
             const VZ: u32 = {}u;\nconst TCO: u32 = {}u;\nconst CI_CHUNK: u32 = {}u;\n",
            self.k, self.tx, self.ty, self.tz, self.vz, self.tco, self.ci_chunk
        )
    }

    pub fn shared_bytes(&self) -> usize {
        let halo = (self.tx + self.k - 1) * (self.ty + self.k - 1) * (self.tz + self.k - 1);
        4 * self.ci_chunk * (halo + self.k.pow(3) * self.tco)
    }
}

/// A convolution packed for the GPU.
#[derive(Debug, Clone)]
pub struct PackedConvGpu {
    pub shape: TileShape,
    pub c_in: usize,
    pub c_out: usize,
    /// Per tile: (first entry in `cis`, entries).
    pub tiles: Vec<(u32, u32)>,
    pub cis: Vec<u32>,
    /// Per tile slot: the real output channel, or [`NO_CHANNEL`].
    pub comap: Vec<u32>,
    /// Packed weights, then the biases (`bias_offset` in vec4 units).
    pub weights: Vec<f32>,
    pub bias_offset: usize,
    /// Multiply-adds per output voxel actually issued (zero blocks skipped).
    pub macs_per_voxel: usize,
}

impl PackedConvGpu {
    /// Packs the conv of `spec` for inputs of `dims`. Output channels fill
    /// the tiles in the order of the spec's output classes (stable; the
    /// identity without classes), so a tile never mixes parity classes.
    pub fn new(spec: &ConvSpec<'_>, dims: [usize; 3]) -> Self {
        let ConvSpec {
            weight,
            centre,
            bias,
            c_out,
            c_in,
            k,
            classes,
        } = *spec;
        let k3 = k * k * k;
        let centre_tap = spec.centre_tap();
        let mut dense = weight.to_vec();
        if let Some(s) = centre {
            for co in 0..c_out {
                for ci in 0..c_in {
                    dense[(co * c_in + ci) * k3 + centre_tap] += s[co * c_in + ci];
                }
            }
        }
        let mut order: Vec<usize> = (0..c_out).collect();
        if let Some((_, ko)) = classes {
            order.sort_by_key(|&c| ko[c]);
        }
        let shape = TileShape::choose(k, c_out, dims);
        let tco = shape.tco;
        let ntiles = c_out.div_ceil(tco);
        let mut tiles = Vec::with_capacity(ntiles);
        let mut cis = Vec::new();
        let mut comap = Vec::with_capacity(ntiles * tco);
        let mut packed: Vec<f32> = Vec::new();
        let mut biases = Vec::with_capacity(ntiles * tco);
        let mut issued = 0usize;
        for t in 0..ntiles {
            let chans: Vec<Option<usize>> =
                (0..tco).map(|j| order.get(t * tco + j).copied()).collect();
            let real = chans.iter().flatten().count();
            let listed: Vec<usize> = (0..c_in)
                .filter(|&ci| {
                    chans.iter().flatten().any(|&co| {
                        dense[(co * c_in + ci) * k3..][..k3]
                            .iter()
                            .any(|&v| v != 0.0)
                    })
                })
                .collect();
            issued += listed.len() * real * k3;
            let start = cis.len();
            let count = listed.len().next_multiple_of(shape.ci_chunk);
            for j in 0..count {
                let ci = listed.get(j).copied();
                cis.push(ci.unwrap_or(0) as u32);
                for tap in 0..k3 {
                    for ch in &chans {
                        packed.push(match (ci, ch) {
                            (Some(ci), Some(co)) => dense[(co * c_in + ci) * k3 + tap],
                            _ => 0.0,
                        });
                    }
                }
            }
            tiles.push((start as u32, count as u32));
            for ch in &chans {
                comap.push(ch.map_or(NO_CHANNEL, |c| c as u32));
                biases.push(match (bias, ch) {
                    (Some(b), Some(co)) => b[*co],
                    _ => 0.0,
                });
            }
        }
        let bias_offset = packed.len() / 4;
        packed.extend(biases);
        Self {
            shape,
            c_in,
            c_out,
            tiles,
            cis,
            comap,
            weights: packed,
            bias_offset,
            macs_per_voxel: issued,
        }
    }

    /// `meta` for the shader: tiles, then input lists, then the channel map;
    /// with the offsets of the last two.
    pub fn meta(&self) -> (Vec<u32>, u32, u32) {
        let mut m: Vec<u32> = self.tiles.iter().flat_map(|&(s, c)| [s, c]).collect();
        let cis_at = m.len() as u32;
        m.extend(&self.cis);
        let comap_at = m.len() as u32;
        m.extend(&self.comap);
        (m, cis_at, comap_at)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_fit_workgroup_memory_and_skip_zero_slices() {
        for k in [1, 3, 5, 7] {
            for c_out in [1, 3, 4, 9, 16, 60] {
                let s = TileShape::choose(k, c_out, [16, 16, 16]);
                assert!(s.shared_bytes() <= 16384, "{s:?}");
                assert!(s.tco.is_multiple_of(4) && s.tz.is_multiple_of(s.vz));
            }
        }
        // Two output channels, two inputs; input 1 feeds only output 0.
        let k = 3;
        let mut w = vec![0.0f32; 2 * 2 * 27];
        w[27] = 1.0; // co 0, ci 1
        w[2 * 27 + 5] = 2.0; // co 1, ci 0
        // Output 1 first: its class key is the smaller.
        let classes: (&[u8], &[u8]) = (&[0, 0], &[1, 0]);
        let spec = ConvSpec {
            classes: Some(classes),
            ..ConvSpec::new(&w, 2, 2, k)
        };
        let p = PackedConvGpu::new(&spec, [8, 8, 8]);
        assert_eq!(p.tiles.len(), 1);
        assert_eq!(p.macs_per_voxel, 2 * 2 * 27);
        assert_eq!(&p.comap[..3], &[1, 0, NO_CHANNEL]);
        // A tile of output 0 alone would list input 1 only.
        let solo = PackedConvGpu::new(&ConvSpec::new(&w[..54], 1, 2, k), [8, 8, 8]);
        assert_eq!(solo.macs_per_voxel, 27);
        assert_eq!(solo.cis[0], 1);
    }
}
