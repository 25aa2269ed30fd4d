//! NIfTI-1 read and write (`.nii`, `.nii.gz`), the only place RAS meets LPS.
//!
//! NIfTI world coordinates are RAS+; e3pose works in LPS. Reading flips the
//! first two world axes of the affine, writing flips them back. The sform is
//! used when present, else the qform, else (NIfTI "method 1") the voxel sizes.
//! Spatial units (m, mm, µm) are converted to mm.

use std::io::{Read, Write};
use std::path::Path;

use flate2::Compression;
use flate2::read::GzDecoder;
use flate2::write::GzEncoder;
use nalgebra::{Matrix3, Matrix4, Quaternion, Rotation3, UnitQuaternion};
use ndarray::{Array3, ShapeBuilder};
use thiserror::Error;

use crate::volume::{Volume, VolumeError};

pub const HEADER_SIZE: usize = 348;
/// Header, plus the 4-byte extension flag, where single-file data begins.
const MIN_VOX_OFFSET: usize = 352;
/// Refuse files claiming more voxels than this (4 GiB of f32).
pub const MAX_VOXELS: usize = 1 << 30;

#[derive(Debug, Error)]
pub enum NiftiError {
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("gzip stream is corrupt: {0}")]
    Gzip(std::io::Error),
    #[error("file is truncated: needed {expected} bytes, found {found}")]
    Truncated { expected: usize, found: usize },
    #[error("sizeof_hdr is {0}, expected 348 (not a NIfTI-1 file)")]
    BadHeaderSize(i32),
    #[error("NIfTI-2 files are not supported; convert to NIfTI-1")]
    Nifti2,
    #[error("bad magic {0:?}: expected \"n+1\" (single-file NIfTI-1)")]
    BadMagic([u8; 4]),
    #[error("split .hdr/.img NIfTI pairs are not supported; use a single .nii/.nii.gz file")]
    SplitPair,
    #[error("dim[0] = {0}: only 3D volumes (or 4D/5D with singleton extra axes) are supported")]
    UnsupportedRank(i16),
    #[error("dimension {axis} has size {size}; every spatial dimension must be at least 1")]
    ZeroDim { axis: usize, size: i16 },
    #[error("extra dimension {axis} has size {size}; only one time point/component is supported")]
    NotSingleVolume { axis: usize, size: i16 },
    #[error("{voxels} voxels exceeds the limit of {MAX_VOXELS}")]
    TooLarge { voxels: u128 },
    #[error("unsupported datatype code {0}")]
    UnsupportedDatatype(i16),
    #[error("bitpix {bitpix} does not match datatype {datatype}")]
    BitpixMismatch { datatype: i16, bitpix: i16 },
    #[error("vox_offset {0} is invalid (must be ≥ 352 and integral)")]
    BadVoxOffset(f32),
    #[error("{which} affine has a non-finite entry")]
    NonFiniteAffine { which: &'static str },
    #[error("scl_slope/scl_inter are not finite")]
    NonFiniteScaling,
    #[error("invalid volume: {0}")]
    Volume(#[from] VolumeError),
}

/// Voxel storage types we read. Writing uses f32 (images) or u8 (labels).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Datatype {
    U8,
    I8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Datatype {
    pub fn from_code(code: i16) -> Option<Self> {
        Some(match code {
            2 => Self::U8,
            256 => Self::I8,
            4 => Self::I16,
            512 => Self::U16,
            8 => Self::I32,
            768 => Self::U32,
            1024 => Self::I64,
            1280 => Self::U64,
            16 => Self::F32,
            64 => Self::F64,
            _ => return None,
        })
    }

    pub fn code(self) -> i16 {
        match self {
            Self::U8 => 2,
            Self::I8 => 256,
            Self::I16 => 4,
            Self::U16 => 512,
            Self::I32 => 8,
            Self::U32 => 768,
            Self::I64 => 1024,
            Self::U64 => 1280,
            Self::F32 => 16,
            Self::F64 => 64,
        }
    }

    pub fn size(self) -> usize {
        match self {
            Self::U8 | Self::I8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::I64 | Self::U64 | Self::F64 => 8,
        }
    }
}

/// What a read returns beside the volume.
#[derive(Debug, Clone, PartialEq)]
pub struct NiftiInfo {
    pub datatype: Datatype,
    /// Which transform placed the voxels: "sform", "qform" or "pixdim".
    pub transform: &'static str,
    pub description: String,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> NiftiError + '_ {
    move |source| NiftiError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Reads a `.nii` or `.nii.gz` file (gzip is detected from the content).
pub fn read_volume(path: impl AsRef<Path>) -> Result<Volume, NiftiError> {
    read_volume_with_info(path).map(|(v, _)| v)
}

pub fn read_volume_with_info(path: impl AsRef<Path>) -> Result<(Volume, NiftiInfo), NiftiError> {
    let path = path.as_ref();
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    let mut raw = Vec::new();
    std::io::BufReader::new(file)
        .read_to_end(&mut raw)
        .map_err(io_err(path))?;
    decode(&raw)
}

/// Decodes an in-memory NIfTI-1 file, gzipped or not.
pub fn decode(raw: &[u8]) -> Result<(Volume, NiftiInfo), NiftiError> {
    if raw.starts_with(&[0x1f, 0x8b]) {
        let mut dec = GzDecoder::new(raw);
        let mut header = vec![0u8; HEADER_SIZE];
        read_full(&mut dec, &mut header)?;
        let parsed = Header::parse(&header)?;
        // Read no more than the header promises: a lying header cannot make us
        // allocate beyond what the stream really holds.
        let want = parsed.vox_offset + parsed.data_bytes;
        let mut rest = Vec::new();
        dec.take((want - HEADER_SIZE) as u64)
            .read_to_end(&mut rest)
            .map_err(NiftiError::Gzip)?;
        header.extend_from_slice(&rest);
        parsed.decode_data(&header)
    } else {
        Header::parse(raw)?.decode_data(raw)
    }
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> Result<(), NiftiError> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => {
                return Err(NiftiError::Truncated {
                    expected: buf.len(),
                    found: got,
                });
            }
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(NiftiError::Gzip(e)),
        }
    }
    Ok(())
}

struct Header {
    big_endian: bool,
    dims: [usize; 3],
    datatype: Datatype,
    vox_offset: usize,
    data_bytes: usize,
    slope: f64,
    inter: f64,
    affine_ras: Matrix4<f64>,
    transform: &'static str,
    description: String,
}

struct Fields<'a> {
    b: &'a [u8],
    be: bool,
}

impl Fields<'_> {
    fn bytes<const N: usize>(&self, off: usize) -> [u8; N] {
        let mut out = [0u8; N];
        out.copy_from_slice(&self.b[off..off + N]);
        if self.be {
            out.reverse();
        }
        out
    }
    fn i16(&self, off: usize) -> i16 {
        i16::from_le_bytes(self.bytes(off))
    }
    fn f32(&self, off: usize) -> f32 {
        f32::from_le_bytes(self.bytes(off))
    }
}

impl Header {
    fn parse(b: &[u8]) -> Result<Header, NiftiError> {
        if b.len() < HEADER_SIZE {
            return Err(NiftiError::Truncated {
                expected: HEADER_SIZE,
                found: b.len(),
            });
        }
        let le = i32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        let be = i32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        let big_endian = match (le, be) {
            (348, _) => false,
            (_, 348) => true,
            (540, _) | (_, 540) => return Err(NiftiError::Nifti2),
            _ => return Err(NiftiError::BadHeaderSize(le)),
        };
        let f = Fields { b, be: big_endian };
        let magic = [b[344], b[345], b[346], b[347]];
        match &magic {
            b"n+1\0" => {}
            b"ni1\0" => return Err(NiftiError::SplitPair),
            _ => return Err(NiftiError::BadMagic(magic)),
        }
        let dim: [i16; 8] = std::array::from_fn(|i| f.i16(40 + 2 * i));
        if !(1..=7).contains(&dim[0]) {
            return Err(NiftiError::UnsupportedRank(dim[0]));
        }
        let rank = dim[0] as usize;
        let mut dims = [1usize; 3];
        for axis in 0..3 {
            let size = if axis < rank { dim[axis + 1] } else { 1 };
            if size < 1 {
                return Err(NiftiError::ZeroDim { axis, size });
            }
            dims[axis] = size as usize;
        }
        for (axis, &size) in dim.iter().enumerate().take(rank + 1).skip(4) {
            if size != 1 {
                return Err(NiftiError::NotSingleVolume {
                    axis: axis - 1,
                    size,
                });
            }
        }
        let voxels = dims.iter().map(|&d| d as u128).product::<u128>();
        if voxels > MAX_VOXELS as u128 {
            return Err(NiftiError::TooLarge { voxels });
        }
        let code = f.i16(70);
        let datatype = Datatype::from_code(code).ok_or(NiftiError::UnsupportedDatatype(code))?;
        let bitpix = f.i16(72);
        if bitpix as usize != 8 * datatype.size() {
            return Err(NiftiError::BitpixMismatch {
                datatype: code,
                bitpix,
            });
        }
        let vox_offset_f = f.f32(108);
        if !(vox_offset_f.is_finite()
            && vox_offset_f >= MIN_VOX_OFFSET as f32
            && vox_offset_f.fract() == 0.0
            && vox_offset_f < 1e9)
        {
            return Err(NiftiError::BadVoxOffset(vox_offset_f));
        }
        let (mut slope, inter) = (f.f32(112) as f64, f.f32(116) as f64);
        if !slope.is_finite() || !inter.is_finite() {
            // Both fields unused (NaN) is allowed by some writers only when slope is 0/NaN.
            if slope.is_nan() && (inter.is_nan() || inter == 0.0) {
                slope = 0.0;
            } else {
                return Err(NiftiError::NonFiniteScaling);
            }
        }
        let inter = if inter.is_finite() { inter } else { 0.0 };
        let pixdim: [f64; 8] = std::array::from_fn(|i| f.f32(76 + 4 * i) as f64);
        let unit = match f.b[123] & 0x07 {
            1 => 1000.0, // metres
            3 => 1e-3,   // micrometres
            _ => 1.0,    // mm, or unknown (assume mm as the NIfTI spec suggests)
        };
        let qform_code = f.i16(252);
        let sform_code = f.i16(254);
        let (mut affine_ras, transform) = if sform_code > 0 {
            let mut m = Matrix4::identity();
            for r in 0..3 {
                for c in 0..4 {
                    m[(r, c)] = f.f32(280 + 16 * r + 4 * c) as f64;
                }
            }
            if m.iter().any(|v| !v.is_finite()) {
                return Err(NiftiError::NonFiniteAffine { which: "sform" });
            }
            (m, "sform")
        } else if qform_code > 0 {
            let q = [f.f32(256), f.f32(260), f.f32(264)].map(|v| v as f64);
            let off = [f.f32(268), f.f32(272), f.f32(276)].map(|v| v as f64);
            if q.iter()
                .chain(off.iter())
                .chain(pixdim[..4].iter())
                .any(|v| !v.is_finite())
            {
                return Err(NiftiError::NonFiniteAffine { which: "qform" });
            }
            (qform_affine(q, off, &pixdim), "qform")
        } else {
            if pixdim[1..4].iter().any(|v| !v.is_finite()) {
                return Err(NiftiError::NonFiniteAffine { which: "pixdim" });
            }
            let mut m = Matrix4::identity();
            for a in 0..3 {
                m[(a, a)] = pixdim[a + 1];
            }
            (m, "pixdim")
        };
        for r in 0..3 {
            for c in 0..4 {
                affine_ras[(r, c)] *= unit;
            }
        }
        let descrip = &b[148..228];
        let end = descrip
            .iter()
            .position(|&c| c == 0)
            .unwrap_or(descrip.len());
        Ok(Header {
            big_endian,
            dims,
            datatype,
            vox_offset: vox_offset_f as usize,
            data_bytes: voxels as usize * datatype.size(),
            slope,
            inter,
            affine_ras,
            transform,
            description: String::from_utf8_lossy(&descrip[..end]).into_owned(),
        })
    }

    fn decode_data(self, raw: &[u8]) -> Result<(Volume, NiftiInfo), NiftiError> {
        let expected = self.vox_offset + self.data_bytes;
        if raw.len() < expected {
            return Err(NiftiError::Truncated {
                expected,
                found: raw.len(),
            });
        }
        let bytes = &raw[self.vox_offset..expected];
        let n = self.data_bytes / self.datatype.size();
        let mut values = Vec::with_capacity(n);
        let sz = self.datatype.size();
        let be = self.big_endian;
        for chunk in bytes.chunks_exact(sz) {
            let mut a = [0u8; 8];
            a[..sz].copy_from_slice(chunk);
            if be {
                a[..sz].reverse();
            }
            let v = match self.datatype {
                Datatype::U8 => a[0] as f64,
                Datatype::I8 => a[0] as i8 as f64,
                Datatype::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
                Datatype::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
                Datatype::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                Datatype::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                Datatype::I64 => i64::from_le_bytes(a) as f64,
                Datatype::U64 => u64::from_le_bytes(a) as f64,
                Datatype::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                Datatype::F64 => f64::from_le_bytes(a),
            };
            let v = if self.slope != 0.0 {
                v * self.slope + self.inter
            } else {
                v
            };
            values.push(v as f32);
        }
        let [nx, ny, nz] = self.dims;
        // NIfTI stores i fastest; ndarray's Fortran order matches, then we go standard.
        let data = Array3::from_shape_vec((nx, ny, nz).f(), values).map_err(|_| {
            NiftiError::Truncated {
                expected,
                found: raw.len(),
            }
        })?;
        let volume = Volume::new(
            data.as_standard_layout().to_owned(),
            ras_lps_flip(&self.affine_ras),
        )?;
        Ok((
            volume,
            NiftiInfo {
                datatype: self.datatype,
                transform: self.transform,
                description: self.description,
            },
        ))
    }
}

/// diag(−1, −1, 1, 1) · m: converts RAS↔LPS (its own inverse).
fn ras_lps_flip(m: &Matrix4<f64>) -> Matrix4<f64> {
    let mut out = *m;
    for c in 0..4 {
        out[(0, c)] = -out[(0, c)];
        out[(1, c)] = -out[(1, c)];
    }
    out
}

fn qform_affine(q: [f64; 3], offset: [f64; 3], pixdim: &[f64; 8]) -> Matrix4<f64> {
    let [b, c, d] = q;
    let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
    let r = UnitQuaternion::from_quaternion(Quaternion::new(a, b, c, d))
        .to_rotation_matrix()
        .into_inner();
    let qfac = if pixdim[0] < 0.0 { -1.0 } else { 1.0 };
    let scale = [pixdim[1], pixdim[2], pixdim[3] * qfac];
    let mut m = Matrix4::identity();
    for row in 0..3 {
        for col in 0..3 {
            m[(row, col)] = r[(row, col)] * scale[col];
        }
        m[(row, 3)] = offset[row];
    }
    m
}

/// The qform (quaternion b, c, d; qfac) closest to an affine's linear part.
fn qform_from_affine(m: &Matrix4<f64>) -> ([f64; 3], f64) {
    let lin: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
    let mut dir = lin;
    for c in 0..3 {
        let n = lin.column(c).norm();
        dir.set_column(c, &(lin.column(c) / n));
    }
    let qfac = if dir.determinant() < 0.0 { -1.0 } else { 1.0 };
    if qfac < 0.0 {
        let col = -dir.column(2);
        dir.set_column(2, &col);
    }
    // Nearest rotation (the columns may be slightly sheared).
    let svd = dir.svd(true, true);
    let rot = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => u * vt,
        _ => Matrix3::identity(),
    };
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot));
    let q = if q.w < 0.0 {
        -q.into_inner()
    } else {
        q.into_inner()
    };
    ([q.i, q.j, q.k], qfac)
}

/// What to store in the file.
#[derive(Debug, Clone, Copy)]
enum Payload<'a> {
    F32(&'a Array3<f32>),
    U8(&'a Array3<u8>),
}

fn encode(payload: Payload<'_>, affine_lps: &Matrix4<f64>, description: &str) -> Vec<u8> {
    let (dims, datatype) = match payload {
        Payload::F32(a) => (a.dim(), Datatype::F32),
        Payload::U8(a) => (a.dim(), Datatype::U8),
    };
    let ras = ras_lps_flip(affine_lps);
    let mut h = vec![0u8; MIN_VOX_OFFSET];
    let put = |h: &mut Vec<u8>, off: usize, bytes: &[u8]| {
        h[off..off + bytes.len()].copy_from_slice(bytes)
    };
    put(&mut h, 0, &348i32.to_le_bytes());
    let dim: [i16; 8] = [3, dims.0 as i16, dims.1 as i16, dims.2 as i16, 1, 1, 1, 1];
    for (i, d) in dim.iter().enumerate() {
        put(&mut h, 40 + 2 * i, &d.to_le_bytes());
    }
    put(&mut h, 70, &datatype.code().to_le_bytes());
    put(&mut h, 72, &((8 * datatype.size()) as i16).to_le_bytes());
    let lin: Matrix3<f64> = ras.fixed_view::<3, 3>(0, 0).into();
    let (quat, qfac) = qform_from_affine(&ras);
    let pixdim = [
        qfac,
        lin.column(0).norm(),
        lin.column(1).norm(),
        lin.column(2).norm(),
        1.0,
        1.0,
        1.0,
        1.0,
    ];
    for (i, p) in pixdim.iter().enumerate() {
        put(&mut h, 76 + 4 * i, &(*p as f32).to_le_bytes());
    }
    put(&mut h, 108, &(MIN_VOX_OFFSET as f32).to_le_bytes());
    put(&mut h, 112, &1.0f32.to_le_bytes());
    put(&mut h, 116, &0.0f32.to_le_bytes());
    h[123] = 2; // spatial unit: mm
    let desc = description.as_bytes();
    let n = desc.len().min(79);
    h[148..148 + n].copy_from_slice(&desc[..n]);
    put(&mut h, 252, &1i16.to_le_bytes()); // qform: scanner anatomical
    put(&mut h, 254, &1i16.to_le_bytes()); // sform: scanner anatomical
    for (i, v) in quat.iter().enumerate() {
        put(&mut h, 256 + 4 * i, &(*v as f32).to_le_bytes());
    }
    for r in 0..3 {
        put(&mut h, 268 + 4 * r, &(ras[(r, 3)] as f32).to_le_bytes());
        for c in 0..4 {
            put(
                &mut h,
                280 + 16 * r + 4 * c,
                &(ras[(r, c)] as f32).to_le_bytes(),
            );
        }
    }
    h[344..348].copy_from_slice(b"n+1\0");
    let (nx, ny, nz) = dims;
    h.reserve(nx * ny * nz * datatype.size());
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                match payload {
                    Payload::F32(a) => h.extend_from_slice(&a[[i, j, k]].to_le_bytes()),
                    Payload::U8(a) => h.push(a[[i, j, k]]),
                }
            }
        }
    }
    h
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), NiftiError> {
    let gz = path.extension().is_some_and(|e| e == "gz");
    let file = std::fs::File::create(path).map_err(io_err(path))?;
    let mut w = std::io::BufWriter::new(file);
    if gz {
        let mut enc = GzEncoder::new(w, Compression::default());
        enc.write_all(bytes).map_err(io_err(path))?;
        w = enc.finish().map_err(io_err(path))?;
    } else {
        w.write_all(bytes).map_err(io_err(path))?;
    }
    w.flush().map_err(io_err(path))
}

fn check_writable_dims(d: (usize, usize, usize)) -> Result<(), NiftiError> {
    for (axis, n) in [d.0, d.1, d.2].into_iter().enumerate() {
        if n > i16::MAX as usize {
            return Err(NiftiError::ZeroDim {
                axis,
                size: i16::MAX,
            });
        }
    }
    Ok(())
}

/// Writes a float32 NIfTI-1 file; `.gz` in the name selects gzip.
pub fn write_volume(path: impl AsRef<Path>, volume: &Volume) -> Result<(), NiftiError> {
    check_writable_dims(volume.data().dim())?;
    write_bytes(
        path.as_ref(),
        &encode(Payload::F32(volume.data()), volume.affine(), "e3pose"),
    )
}

/// Writes a uint8 label map (0 background, 1 brain, 2 eyes) with a volume's affine.
pub fn write_labels(
    path: impl AsRef<Path>,
    labels: &Array3<u8>,
    affine_lps: &Matrix4<f64>,
) -> Result<(), NiftiError> {
    check_writable_dims(labels.dim())?;
    write_bytes(
        path.as_ref(),
        &encode(Payload::U8(labels), affine_lps, "e3pose labels"),
    )
}

/// Encodes a float32 volume as an uncompressed NIfTI-1 byte buffer.
pub fn encode_volume(volume: &Volume) -> Vec<u8> {
    encode(Payload::F32(volume.data()), volume.affine(), "e3pose")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Grid;
    use nalgebra::Point3;

    fn sample_volume() -> Volume {
        let dir = Rotation3::from_euler_angles(0.2, -0.4, 0.9).into_inner();
        let grid = Grid::centred(
            [4, 5, 6],
            &dir,
            [1.5, 2.0, 3.0],
            Point3::new(10.0, -20.0, 5.0),
        )
        .expect("grid");
        let data =
            Array3::from_shape_fn((4, 5, 6), |(i, j, k)| (i * 100 + j * 10 + k) as f32 * 0.5);
        Volume::new(data, *grid.affine()).expect("volume")
    }

    #[test]
    fn round_trip_plain_and_gzip() {
        let v = sample_volume();
        let dir = tempfile::tempdir().expect("tempdir");
        for name in ["a.nii", "a.nii.gz"] {
            let p = dir.path().join(name);
            write_volume(&p, &v).expect("write");
            let (r, info) = read_volume_with_info(&p).expect("read");
            assert_eq!(info.transform, "sform");
            assert_eq!(r.data(), v.data());
            assert!((r.affine() - v.affine()).norm() < 1e-4, "{name}");
        }
    }

    #[test]
    fn qform_fallback_matches_sform() {
        let v = sample_volume();
        let mut bytes = encode_volume(&v);
        bytes[254..256].copy_from_slice(&0i16.to_le_bytes());
        let (r, info) = decode(&bytes).expect("decode");
        assert_eq!(info.transform, "qform");
        assert!((r.affine() - v.affine()).norm() < 1e-4);
    }

    #[test]
    fn malformed_files_give_typed_errors() {
        let good = encode_volume(&sample_volume());
        assert!(matches!(
            decode(&good[..200]),
            Err(NiftiError::Truncated { .. })
        ));
        assert!(matches!(
            decode(&good[..good.len() - 3]),
            Err(NiftiError::Truncated { .. })
        ));
        let mut b = good.clone();
        b[344..348].copy_from_slice(b"abcd");
        assert!(matches!(decode(&b), Err(NiftiError::BadMagic(_))));
        let mut b = good.clone();
        b[42..44].copy_from_slice(&0i16.to_le_bytes());
        assert!(matches!(
            decode(&b),
            Err(NiftiError::ZeroDim { axis: 0, .. })
        ));
        let mut b = good.clone();
        b[284..288].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            decode(&b),
            Err(NiftiError::NonFiniteAffine { which: "sform" })
        ));
        let mut b = good.clone();
        b[0..4].copy_from_slice(&123i32.to_le_bytes());
        assert!(matches!(decode(&b), Err(NiftiError::BadHeaderSize(123))));
        let mut b = good.clone();
        b[70..72].copy_from_slice(&32i16.to_le_bytes()); // complex64
        assert!(matches!(
            decode(&b),
            Err(NiftiError::UnsupportedDatatype(32))
        ));
        let mut b = good.clone();
        for a in 0..3 {
            b[42 + 2 * a..44 + 2 * a].copy_from_slice(&i16::MAX.to_le_bytes());
        }
        assert!(matches!(decode(&b), Err(NiftiError::TooLarge { .. })));
        let mut b = good.clone();
        b[352..356].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            decode(&b),
            Err(NiftiError::Volume(VolumeError::NonFiniteVoxel([0, 0, 0])))
        ));
        let mut b = good;
        b[40..42].copy_from_slice(&4i16.to_le_bytes());
        b[48..50].copy_from_slice(&3i16.to_le_bytes());
        assert!(matches!(
            decode(&b),
            Err(NiftiError::NotSingleVolume { axis: 3, size: 3 })
        ));
        assert!(decode(&[0x1f, 0x8b, 0, 0]).is_err());
    }
}
