//! MRD (ISMRMRD) streaming, sans I/O: message ids, the 198-byte image
//! header, a framer that says how many bytes it needs next, the image →
//! volume geometry, and the server's own messages. Pure byte work; the
//! socket is in `mrd_net.rs`.
//!
//! Wire facts (`shared/reference/bridge-protocols.md` §2): a little-endian
//! `u16` id, then a body whose length follows from the id (no outer length
//! prefix), so a message the server cannot parse ends the connection: there
//! is no way to find the next one.
//!
//! Geometry: `position` is the centre of the excited volume in LPS mm
//! (not the first voxel, unlike DICOM's ImagePositionPatient). Voxel x runs
//! along `read_dir`, y along `phase_dir`, z along `slice_dir`, with spacing
//! `field_of_view / matrix_size` per axis. Voxel centres sit at
//! (index + ½)·spacing inside the FOV box, so the box centre is at index
//! (n − 1)/2 and voxel (0, 0, 0) is at
//! `position − Σ_axis dir·spacing·(n − 1)/2`.

use thiserror::Error;

pub const ID_CONFIG_FILE: u16 = 1;
pub const ID_CONFIG_TEXT: u16 = 2;
pub const ID_HEADER: u16 = 3;
pub const ID_CLOSE: u16 = 4;
pub const ID_TEXT: u16 = 5;
pub const ID_ACQUISITION: u16 = 1008;
pub const ID_IMAGE: u16 = 1022;
pub const ID_WAVEFORM: u16 = 1026;
pub const ID_FEEDBACK: u16 = 1028;
pub const ID_NDARRAY: u16 = 1030;

/// CONFIG_FILE body: a NUL-padded name.
pub const CONFIG_FILE_SIZE: usize = 1024;
/// The packed image header.
pub const IMAGE_HEADER_SIZE: usize = 198;

/// Byte offsets in the image header (packed, little-endian).
pub mod field {
    pub const VERSION: usize = 0; // u16
    pub const DATA_TYPE: usize = 2; // u16
    pub const FLAGS: usize = 4; // u64
    pub const MEASUREMENT_UID: usize = 12; // u32
    pub const MATRIX_SIZE: usize = 16; // u16[3]
    pub const FIELD_OF_VIEW: usize = 22; // f32[3]
    pub const CHANNELS: usize = 34; // u16
    pub const POSITION: usize = 36; // f32[3]
    pub const READ_DIR: usize = 48; // f32[3]
    pub const PHASE_DIR: usize = 60; // f32[3]
    pub const SLICE_DIR: usize = 72; // f32[3]
    pub const PATIENT_TABLE_POSITION: usize = 84; // f32[3]
    pub const AVERAGE: usize = 96; // u16, then slice, contrast, phase, repetition, set
    pub const SLICE: usize = 98;
    pub const CONTRAST: usize = 100;
    pub const PHASE: usize = 102;
    pub const REPETITION: usize = 104;
    pub const SET: usize = 106;
    pub const ACQUISITION_TIME_STAMP: usize = 108; // u32
    pub const PHYSIOLOGY_TIME_STAMP: usize = 112; // u32[3]
    pub const IMAGE_TYPE: usize = 124; // u16
    pub const IMAGE_INDEX: usize = 126; // u16
    pub const IMAGE_SERIES_INDEX: usize = 128; // u16
    pub const USER_INT: usize = 130; // i32[8]
    pub const USER_FLOAT: usize = 162; // f32[8]
    pub const ATTRIBUTE_STRING_LEN: usize = 194; // u32
    /// Every field: name, offset, size in bytes (ismrmrd's names).
    pub const ALL: [(&str, usize, usize); 27] = [
        ("version", VERSION, 2),
        ("data_type", DATA_TYPE, 2),
        ("flags", FLAGS, 8),
        ("measurement_uid", MEASUREMENT_UID, 4),
        ("matrix_size", MATRIX_SIZE, 6),
        ("field_of_view", FIELD_OF_VIEW, 12),
        ("channels", CHANNELS, 2),
        ("position", POSITION, 12),
        ("read_dir", READ_DIR, 12),
        ("phase_dir", PHASE_DIR, 12),
        ("slice_dir", SLICE_DIR, 12),
        ("patient_table_position", PATIENT_TABLE_POSITION, 12),
        ("average", AVERAGE, 2),
        ("slice", SLICE, 2),
        ("contrast", CONTRAST, 2),
        ("phase", PHASE, 2),
        ("repetition", REPETITION, 2),
        ("set", SET, 2),
        ("acquisition_time_stamp", ACQUISITION_TIME_STAMP, 4),
        ("physiology_time_stamp", PHYSIOLOGY_TIME_STAMP, 12),
        ("image_type", IMAGE_TYPE, 2),
        ("image_index", IMAGE_INDEX, 2),
        ("image_series_index", IMAGE_SERIES_INDEX, 2),
        ("user_int", USER_INT, 32),
        ("user_float", USER_FLOAT, 32),
        ("attribute_string_len", ATTRIBUTE_STRING_LEN, 4),
        ("<end>", super::IMAGE_HEADER_SIZE, 0),
    ];
}

/// Bytes that end an MRD connection: the stream has no boundary to resume at.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MrdFrameError {
    #[error("unknown MRD message id {0}")]
    UnknownId(u16),
    #[error("MRD message id {id} ({name}) is not supported: send reconstructed IMAGE messages")]
    Unsupported { id: u16, name: &'static str },
    #[error("{what} of {len} bytes exceeds the limit of {limit}")]
    TooLong {
        what: &'static str,
        len: u64,
        limit: u64,
    },
    #[error("image data_type {0} is unknown (1..=8)")]
    DataType(u16),
    #[error("image matrix {matrix:?} × {channels} channels: {reason}")]
    Size {
        matrix: [u16; 3],
        channels: u16,
        reason: String,
    },
    #[error("{0}")]
    Internal(String),
}

/// An image that arrived whole but cannot be used as a navigator (the
/// stream goes on).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MrdImageError {
    #[error("image has {0} channels; a navigator has one")]
    Channels(u16),
    #[error("{field} is not finite")]
    NonFinite { field: &'static str },
    #[error("field_of_view {0:?} mm must be positive")]
    FieldOfView([f32; 3]),
    #[error("{field} {value:?} is not a direction (zero length)")]
    Direction {
        field: &'static str,
        value: [f32; 3],
    },
    #[error("voxel {index} is not finite")]
    NonFiniteVoxel { index: usize },
}

#[derive(Debug, Clone, Copy)]
pub struct MrdLimits {
    pub max_text_bytes: u64,
    pub max_image_bytes: u64,
    pub max_voxels: u64,
}

/// The image header fields the server uses.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageHeader {
    pub version: u16,
    pub data_type: u16,
    pub flags: u64,
    pub measurement_uid: u32,
    pub matrix_size: [u16; 3],
    pub field_of_view: [f32; 3],
    pub channels: u16,
    pub position: [f32; 3],
    pub read_dir: [f32; 3],
    pub phase_dir: [f32; 3],
    pub slice_dir: [f32; 3],
    pub patient_table_position: [f32; 3],
    pub acquisition_time_stamp: u32,
    pub image_type: u16,
    pub image_index: u16,
    pub image_series_index: u16,
    pub attribute_string_len: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct MrdImage {
    pub header: ImageHeader,
    pub attributes: String,
    pub pixels: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum MrdMessage {
    ConfigFile(String),
    ConfigText(String),
    Header(String),
    Text(String),
    Close,
    Image(Box<MrdImage>),
}

/// Voxel encodings a navigator keeps as they are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VoxelEncoding {
    Int16,
    Uint16,
    Float32,
}

/// An image as navigator parts: dims (x, y, z), voxels x fastest, affine.
#[derive(Debug, Clone, PartialEq)]
pub struct MrdVolume {
    pub dims: [u32; 3],
    pub encoding: VoxelEncoding,
    pub voxels: Vec<u8>,
    /// Row-major 4×4 voxel → LPS world (mm).
    pub affine: [f64; 16],
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_bits(u32_at(b, at))
}
fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}
fn f32x3(b: &[u8], at: usize) -> [f32; 3] {
    [f32_at(b, at), f32_at(b, at + 4), f32_at(b, at + 8)]
}

/// Bytes per voxel of an MRD data_type.
pub fn data_type_size(t: u16) -> Option<u64> {
    Some(match t {
        1 | 2 => 2,
        3..=5 => 4,
        6 | 7 => 8,
        8 => 16,
        _ => return None,
    })
}

impl ImageHeader {
    pub fn parse(b: &[u8]) -> Result<ImageHeader, MrdFrameError> {
        if b.len() < IMAGE_HEADER_SIZE {
            return Err(MrdFrameError::Internal(format!(
                "image header has {} bytes, needs {IMAGE_HEADER_SIZE}",
                b.len()
            )));
        }
        use field::*;
        Ok(ImageHeader {
            version: u16_at(b, VERSION),
            data_type: u16_at(b, DATA_TYPE),
            flags: u64_at(b, FLAGS),
            measurement_uid: u32_at(b, MEASUREMENT_UID),
            matrix_size: [
                u16_at(b, MATRIX_SIZE),
                u16_at(b, MATRIX_SIZE + 2),
                u16_at(b, MATRIX_SIZE + 4),
            ],
            field_of_view: f32x3(b, FIELD_OF_VIEW),
            channels: u16_at(b, CHANNELS),
            position: f32x3(b, POSITION),
            read_dir: f32x3(b, READ_DIR),
            phase_dir: f32x3(b, PHASE_DIR),
            slice_dir: f32x3(b, SLICE_DIR),
            patient_table_position: f32x3(b, PATIENT_TABLE_POSITION),
            acquisition_time_stamp: u32_at(b, ACQUISITION_TIME_STAMP),
            image_type: u16_at(b, IMAGE_TYPE),
            image_index: u16_at(b, IMAGE_INDEX),
            image_series_index: u16_at(b, IMAGE_SERIES_INDEX),
            attribute_string_len: u32_at(b, ATTRIBUTE_STRING_LEN),
        })
    }

    /// Pixel bytes after the attributes, checked against the limits.
    pub fn pixel_bytes(&self, limits: &MrdLimits) -> Result<u64, MrdFrameError> {
        let size = data_type_size(self.data_type).ok_or(MrdFrameError::DataType(self.data_type))?;
        let err = |reason: String| MrdFrameError::Size {
            matrix: self.matrix_size,
            channels: self.channels,
            reason,
        };
        if self.matrix_size.contains(&0) || self.channels == 0 {
            return Err(err("every size must be at least 1".into()));
        }
        // At most 65535³ × 65535 voxels: fits u64 (2^64 > 2^64 − …) only
        // with care, so saturate.
        let voxels = self
            .matrix_size
            .iter()
            .fold(self.channels as u64, |a, &m| a.saturating_mul(m as u64));
        if voxels > limits.max_voxels {
            return Err(err(format!(
                "{voxels} voxels exceed the limit of {}",
                limits.max_voxels
            )));
        }
        let bytes = voxels.saturating_mul(size);
        if bytes > limits.max_image_bytes {
            return Err(MrdFrameError::TooLong {
                what: "image pixel data",
                len: bytes,
                limit: limits.max_image_bytes,
            });
        }
        Ok(bytes)
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Stage {
    Id,
    ConfigFile,
    Length {
        id: u16,
    },
    Body {
        id: u16,
        len: usize,
    },
    ImageHeader,
    AttributeLength {
        header: Box<ImageHeader>,
    },
    Attributes {
        header: Box<ImageHeader>,
        len: usize,
    },
    Pixels {
        header: Box<ImageHeader>,
        attributes: String,
        len: usize,
    },
}

/// A sans-I/O framer: read exactly [`MrdFramer::wanted`] bytes, pass them
/// to [`MrdFramer::advance`], repeat. After an error, drop the connection.
#[derive(Debug, Clone)]
pub struct MrdFramer {
    limits: MrdLimits,
    stage: Stage,
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

impl MrdFramer {
    pub fn new(limits: MrdLimits) -> Self {
        Self {
            limits,
            stage: Stage::Id,
        }
    }

    pub fn wanted(&self) -> usize {
        match &self.stage {
            Stage::Id => 2,
            Stage::ConfigFile => CONFIG_FILE_SIZE,
            Stage::Length { .. } => 4,
            Stage::Body { len, .. } => *len,
            Stage::ImageHeader => IMAGE_HEADER_SIZE,
            Stage::AttributeLength { .. } => 8,
            Stage::Attributes { len, .. } => *len,
            Stage::Pixels { len, .. } => *len,
        }
    }

    pub fn at_boundary(&self) -> bool {
        self.stage == Stage::Id
    }

    /// Takes exactly `wanted()` bytes (a zero-length body is `&[]`).
    pub fn advance(&mut self, bytes: &[u8]) -> Result<Option<MrdMessage>, MrdFrameError> {
        if bytes.len() != self.wanted() {
            return Err(MrdFrameError::Internal(format!(
                "framer needs {} bytes, was given {}",
                self.wanted(),
                bytes.len()
            )));
        }
        let stage = std::mem::replace(&mut self.stage, Stage::Id);
        match stage {
            Stage::Id => {
                let id = u16_at(bytes, 0);
                match id {
                    ID_CONFIG_FILE => self.stage = Stage::ConfigFile,
                    ID_CONFIG_TEXT | ID_HEADER | ID_TEXT => self.stage = Stage::Length { id },
                    ID_CLOSE => return Ok(Some(MrdMessage::Close)),
                    ID_IMAGE => self.stage = Stage::ImageHeader,
                    ID_ACQUISITION => {
                        return Err(MrdFrameError::Unsupported {
                            id,
                            name: "ACQUISITION",
                        });
                    }
                    ID_WAVEFORM => {
                        return Err(MrdFrameError::Unsupported {
                            id,
                            name: "WAVEFORM",
                        });
                    }
                    ID_FEEDBACK => {
                        return Err(MrdFrameError::Unsupported {
                            id,
                            name: "FEEDBACK",
                        });
                    }
                    ID_NDARRAY => {
                        return Err(MrdFrameError::Unsupported {
                            id,
                            name: "NDARRAY",
                        });
                    }
                    other => return Err(MrdFrameError::UnknownId(other)),
                }
                Ok(None)
            }
            Stage::ConfigFile => {
                let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
                Ok(Some(MrdMessage::ConfigFile(text(&bytes[..end]))))
            }
            Stage::Length { id } => {
                let len = u32_at(bytes, 0) as u64;
                if len > self.limits.max_text_bytes {
                    return Err(MrdFrameError::TooLong {
                        what: match id {
                            ID_CONFIG_TEXT => "CONFIG_TEXT",
                            ID_HEADER => "HEADER XML",
                            _ => "TEXT",
                        },
                        len,
                        limit: self.limits.max_text_bytes,
                    });
                }
                if len == 0 {
                    return Ok(Some(text_message(id, String::new())));
                }
                self.stage = Stage::Body {
                    id,
                    len: len as usize,
                };
                Ok(None)
            }
            Stage::Body { id, .. } => Ok(Some(text_message(id, text(bytes)))),
            Stage::ImageHeader => {
                let header = ImageHeader::parse(bytes)?;
                // Sizes are checked now, before anything is read on their word.
                header.pixel_bytes(&self.limits)?;
                self.stage = Stage::AttributeLength {
                    header: Box::new(header),
                };
                Ok(None)
            }
            Stage::AttributeLength { header } => {
                let len = u64_at(bytes, 0);
                if len > self.limits.max_text_bytes {
                    return Err(MrdFrameError::TooLong {
                        what: "image attribute string",
                        len,
                        limit: self.limits.max_text_bytes,
                    });
                }
                self.after_attributes(header, len as usize, String::new())
            }
            Stage::Attributes { header, .. } => self.after_attributes(header, 0, text(bytes)),
            Stage::Pixels {
                header, attributes, ..
            } => Ok(Some(MrdMessage::Image(Box::new(MrdImage {
                header: *header,
                attributes,
                pixels: bytes.to_vec(),
            })))),
        }
    }

    /// Moves on from the attribute length (or the attributes) to the pixels.
    fn after_attributes(
        &mut self,
        header: Box<ImageHeader>,
        attribute_len: usize,
        attributes: String,
    ) -> Result<Option<MrdMessage>, MrdFrameError> {
        if attribute_len > 0 {
            self.stage = Stage::Attributes {
                header,
                len: attribute_len,
            };
            return Ok(None);
        }
        let len = header.pixel_bytes(&self.limits)? as usize;
        self.stage = Stage::Pixels {
            header,
            attributes,
            len,
        };
        Ok(None)
    }
}

fn text_message(id: u16, s: String) -> MrdMessage {
    match id {
        ID_CONFIG_TEXT => MrdMessage::ConfigText(s),
        ID_HEADER => MrdMessage::Header(s),
        _ => MrdMessage::Text(s),
    }
}

fn unit(v: [f32; 3], field: &'static str) -> Result<[f64; 3], MrdImageError> {
    if v.iter().any(|c| !c.is_finite()) {
        return Err(MrdImageError::NonFinite { field });
    }
    let d = v.map(|c| c as f64);
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if n < 1e-6 {
        return Err(MrdImageError::Direction { field, value: v });
    }
    // Directions travel as f32; renormalise so the spacing stays exact.
    Ok(d.map(|c| c / n))
}

impl MrdImage {
    /// The navigator parts. Orthogonality of the directions is left to the
    /// common navigator check (a sheared affine is refused there).
    pub fn volume(&self) -> Result<MrdVolume, MrdImageError> {
        let h = &self.header;
        if h.channels != 1 {
            return Err(MrdImageError::Channels(h.channels));
        }
        if h.field_of_view.iter().any(|c| !c.is_finite()) {
            return Err(MrdImageError::NonFinite {
                field: "field_of_view",
            });
        }
        if h.field_of_view.iter().any(|&c| c <= 0.0) {
            return Err(MrdImageError::FieldOfView(h.field_of_view));
        }
        if h.position.iter().any(|c| !c.is_finite()) {
            return Err(MrdImageError::NonFinite { field: "position" });
        }
        let dirs = [
            unit(h.read_dir, "read_dir")?,
            unit(h.phase_dir, "phase_dir")?,
            unit(h.slice_dir, "slice_dir")?,
        ];
        let n = h.matrix_size.map(|m| m as f64);
        let spacing = [0, 1, 2].map(|a| h.field_of_view[a] as f64 / n[a]);
        let mut affine = [0f64; 16];
        for row in 0..3 {
            let mut origin = h.position[row] as f64;
            for axis in 0..3 {
                let col = dirs[axis][row] * spacing[axis];
                affine[4 * row + axis] = col;
                origin -= col * (n[axis] - 1.0) / 2.0;
            }
            affine[4 * row + 3] = origin;
        }
        affine[15] = 1.0;
        let (encoding, voxels) = self.voxels()?;
        Ok(MrdVolume {
            dims: h.matrix_size.map(|m| m as u32),
            encoding,
            voxels,
            affine,
        })
    }

    /// Voxels in a navigator encoding: 16-bit and f32 data as they are,
    /// other types as f32 (complex as magnitude).
    fn voxels(&self) -> Result<(VoxelEncoding, Vec<u8>), MrdImageError> {
        let p = &self.pixels;
        let as_f32 = |values: &mut dyn Iterator<Item = f64>| -> Result<Vec<u8>, MrdImageError> {
            let mut out = Vec::with_capacity(p.len());
            for (index, v) in values.enumerate() {
                let v = v as f32;
                if !v.is_finite() {
                    return Err(MrdImageError::NonFiniteVoxel { index });
                }
                out.extend_from_slice(&v.to_le_bytes());
            }
            Ok(out)
        };
        let c4 = |c: &[u8]| [c[0], c[1], c[2], c[3]];
        let c8 = |c: &[u8]| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&c[..8]);
            a
        };
        Ok(match self.header.data_type {
            1 => (VoxelEncoding::Uint16, p.clone()),
            2 => (VoxelEncoding::Int16, p.clone()),
            5 => (VoxelEncoding::Float32, p.clone()),
            3 => (
                VoxelEncoding::Float32,
                as_f32(&mut p.chunks_exact(4).map(|c| u32::from_le_bytes(c4(c)) as f64))?,
            ),
            4 => (
                VoxelEncoding::Float32,
                as_f32(&mut p.chunks_exact(4).map(|c| i32::from_le_bytes(c4(c)) as f64))?,
            ),
            6 => (
                VoxelEncoding::Float32,
                as_f32(&mut p.chunks_exact(8).map(|c| f64::from_le_bytes(c8(c))))?,
            ),
            7 => (
                VoxelEncoding::Float32,
                as_f32(&mut p.chunks_exact(8).map(|c| {
                    let (re, im) = (
                        f32::from_le_bytes(c4(c)) as f64,
                        f32::from_le_bytes(c4(&c[4..])) as f64,
                    );
                    re.hypot(im)
                }))?,
            ),
            _ => {
                (
                    VoxelEncoding::Float32,
                    as_f32(&mut p.chunks_exact(16).map(|c| {
                        f64::from_le_bytes(c8(c)).hypot(f64::from_le_bytes(c8(&c[8..])))
                    }))?,
                )
            }
        })
    }
}

/// A TEXT message.
pub fn encode_text(s: &str) -> Vec<u8> {
    let mut b = Vec::with_capacity(6 + s.len());
    b.extend_from_slice(&ID_TEXT.to_le_bytes());
    b.extend_from_slice(&(s.len() as u32).to_le_bytes());
    b.extend_from_slice(s.as_bytes());
    b
}

/// A CLOSE message.
pub fn encode_close() -> Vec<u8> {
    ID_CLOSE.to_le_bytes().to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: MrdLimits = MrdLimits {
        max_text_bytes: 1 << 20,
        max_image_bytes: 64 << 20,
        max_voxels: 1 << 24,
    };

    /// The offsets the protocol facts list, and the packed sizes of the
    /// fields in order: each field must start where the previous one ends.
    #[test]
    fn image_header_is_198_packed_bytes() {
        let doc = [
            ("version", 0),
            ("data_type", 2),
            ("flags", 4),
            ("measurement_uid", 12),
            ("matrix_size", 16),
            ("field_of_view", 22),
            ("channels", 34),
            ("position", 36),
            ("read_dir", 48),
            ("phase_dir", 60),
            ("slice_dir", 72),
            ("patient_table_position", 84),
            ("average", 96),
            ("acquisition_time_stamp", 108),
            ("physiology_time_stamp", 112),
            ("image_type", 124),
            ("image_index", 126),
            ("image_series_index", 128),
            ("user_int", 130),
            ("user_float", 162),
            ("attribute_string_len", 194),
        ];
        for (name, off) in doc {
            let (_, got, _) = field::ALL
                .iter()
                .find(|(n, _, _)| *n == name)
                .expect("field listed");
            assert_eq!(*got, off, "{name}");
        }
        let mut end = 0;
        for (name, off, size) in field::ALL {
            assert_eq!(off, end, "{name} must follow the previous field (packed)");
            end += size;
        }
        assert_eq!(end, 198);
        assert_eq!(IMAGE_HEADER_SIZE, 198);
    }

    /// An independent header writer (offsets spelled out here).
    fn header(
        matrix: [u16; 3],
        fov: [f32; 3],
        pos: [f32; 3],
        dirs: [[f32; 3]; 3],
        dt: u16,
    ) -> Vec<u8> {
        let mut h = vec![0u8; 198];
        h[0..2].copy_from_slice(&1u16.to_le_bytes());
        h[2..4].copy_from_slice(&dt.to_le_bytes());
        for (a, m) in matrix.iter().enumerate() {
            h[16 + 2 * a..18 + 2 * a].copy_from_slice(&m.to_le_bytes());
        }
        let put3 = |h: &mut Vec<u8>, at: usize, v: [f32; 3]| {
            for (a, c) in v.iter().enumerate() {
                h[at + 4 * a..at + 4 * a + 4].copy_from_slice(&c.to_le_bytes());
            }
        };
        put3(&mut h, 22, fov);
        h[34..36].copy_from_slice(&1u16.to_le_bytes());
        put3(&mut h, 36, pos);
        put3(&mut h, 48, dirs[0]);
        put3(&mut h, 60, dirs[1]);
        put3(&mut h, 72, dirs[2]);
        h[126..128].copy_from_slice(&9u16.to_le_bytes());
        h
    }

    fn image_message(h: &[u8], attrs: &str, pixels: &[u8]) -> Vec<u8> {
        let mut b = ID_IMAGE.to_le_bytes().to_vec();
        b.extend_from_slice(h);
        b.extend_from_slice(&(attrs.len() as u64).to_le_bytes());
        b.extend_from_slice(attrs.as_bytes());
        b.extend_from_slice(pixels);
        b
    }

    fn frames(bytes: &[u8]) -> Result<Vec<MrdMessage>, MrdFrameError> {
        let mut f = MrdFramer::new(LIMITS);
        let (mut at, mut out) = (0, Vec::new());
        while at < bytes.len() {
            let n = f.wanted();
            let chunk = bytes
                .get(at..at + n)
                .ok_or(MrdFrameError::Internal("truncated".into()))?;
            at += n;
            if let Some(m) = f.advance(chunk)? {
                out.push(m);
            }
        }
        Ok(out)
    }

    #[test]
    fn a_session_frames_message_by_message() {
        let mut b = Vec::new();
        b.extend_from_slice(&ID_CONFIG_FILE.to_le_bytes());
        let mut name = b"e3pose".to_vec();
        name.resize(1024, 0);
        b.extend_from_slice(&name);
        b.extend_from_slice(&ID_HEADER.to_le_bytes());
        b.extend_from_slice(&5u32.to_le_bytes());
        b.extend_from_slice(b"<x/>\n");
        b.extend_from_slice(&encode_text(""));
        let dirs = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let h = header([2, 3, 4], [8.0, 12.0, 20.0], [1.0, 2.0, 3.0], dirs, 2);
        let pixels: Vec<u8> = (0..24i16).flat_map(|v| v.to_le_bytes()).collect();
        b.extend_from_slice(&image_message(&h, "<ismrmrdMeta/>", &pixels));
        b.extend_from_slice(&image_message(&h, "", &pixels));
        b.extend_from_slice(&encode_close());
        let m = frames(&b).expect("frames");
        assert_eq!(m.len(), 6);
        assert_eq!(m[0], MrdMessage::ConfigFile("e3pose".into()));
        assert_eq!(m[1], MrdMessage::Header("<x/>\n".into()));
        assert_eq!(m[2], MrdMessage::Text(String::new()));
        let MrdMessage::Image(img) = &m[3] else {
            panic!("image expected")
        };
        assert_eq!(img.attributes, "<ismrmrdMeta/>");
        assert_eq!(img.header.image_index, 9);
        assert_eq!(img.pixels, pixels);
        assert!(matches!(&m[4], MrdMessage::Image(i) if i.attributes.is_empty()));
        assert_eq!(m[5], MrdMessage::Close);
    }

    #[test]
    fn geometry_centres_the_fov_on_position() {
        // read along −y, phase along +z, slice along −x (a rotated frame).
        let dirs = [[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]];
        let h = header([4, 6, 3], [24.0, 30.0, 15.0], [10.0, -20.0, 30.0], dirs, 5);
        let pixels = vec![0u8; 4 * 72];
        let img = &frames(&image_message(&h, "", &pixels)).expect("frame")[0];
        let MrdMessage::Image(img) = img else {
            panic!("image")
        };
        let v = img.volume().expect("volume");
        assert_eq!(v.dims, [4, 6, 3]);
        assert_eq!(v.encoding, VoxelEncoding::Float32);
        let a = v.affine;
        let world = |i: f64, j: f64, k: f64| {
            [0, 1, 2].map(|r| a[4 * r] * i + a[4 * r + 1] * j + a[4 * r + 2] * k + a[4 * r + 3])
        };
        // Spacing 6, 5, 5 mm; the middle of the index box is the position.
        assert_eq!(world(1.5, 2.5, 1.0), [10.0, -20.0, 30.0]);
        assert_eq!(world(0.0, 0.0, 0.0), [10.0 + 5.0, -20.0 + 9.0, 30.0 - 12.5]);
        assert_eq!([a[1], a[5], a[9]], [0.0, 0.0, 5.0]);
    }

    #[test]
    fn data_types_become_navigator_voxels() {
        let dirs = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let cases: [(u16, Vec<u8>, VoxelEncoding, f32); 4] = [
            (1, 7u16.to_le_bytes().repeat(8), VoxelEncoding::Uint16, 7.0),
            (
                4,
                (-3i32).to_le_bytes().repeat(8),
                VoxelEncoding::Float32,
                -3.0,
            ),
            (
                6,
                2.5f64.to_le_bytes().repeat(8),
                VoxelEncoding::Float32,
                2.5,
            ),
            (
                7,
                [3.0f32.to_le_bytes(), 4.0f32.to_le_bytes()]
                    .concat()
                    .repeat(8),
                VoxelEncoding::Float32,
                5.0,
            ),
        ];
        for (dt, pixels, enc, first) in cases {
            let h = header([2, 2, 2], [2.0; 3], [0.0; 3], dirs, dt);
            let m = frames(&image_message(&h, "", &pixels)).expect("frame");
            let MrdMessage::Image(img) = &m[0] else {
                panic!("image")
            };
            let v = img.volume().expect("volume");
            assert_eq!(v.encoding, enc, "data_type {dt}");
            let got = match enc {
                VoxelEncoding::Uint16 => u16::from_le_bytes([v.voxels[0], v.voxels[1]]) as f32,
                _ => f32::from_le_bytes([v.voxels[0], v.voxels[1], v.voxels[2], v.voxels[3]]),
            };
            assert_eq!(got, first, "data_type {dt}");
        }
    }

    #[test]
    fn bad_streams_and_images_are_named() {
        assert_eq!(
            frames(&7u16.to_le_bytes()),
            Err(MrdFrameError::UnknownId(7))
        );
        assert!(matches!(
            frames(&ID_ACQUISITION.to_le_bytes()),
            Err(MrdFrameError::Unsupported { id: 1008, .. })
        ));
        let mut long = ID_TEXT.to_le_bytes().to_vec();
        long.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(frames(&long), Err(MrdFrameError::TooLong { .. })));
        let dirs = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let h = header([2, 2, 2], [2.0; 3], [0.0; 3], dirs, 9);
        assert_eq!(
            frames(&image_message(&h, "", &[])),
            Err(MrdFrameError::DataType(9))
        );
        let h = header([65535, 65535, 65535], [2.0; 3], [0.0; 3], dirs, 2);
        assert!(matches!(
            frames(&image_message(&h, "", &[])),
            Err(MrdFrameError::Size { .. })
        ));
        let mut attr = image_message(&header([2, 2, 2], [2.0; 3], [0.0; 3], dirs, 2), "", &[]);
        attr[200..208].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(frames(&attr), Err(MrdFrameError::TooLong { .. })));
        // Whole images that are no navigator.
        let check = |h: Vec<u8>, pixels: Vec<u8>| {
            let m = frames(&image_message(&h, "", &pixels)).expect("frames");
            let MrdMessage::Image(img) = &m[0] else {
                panic!("image")
            };
            img.volume().expect_err("not a navigator")
        };
        let zero = [[0.0; 3], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(matches!(
            check(header([2, 2, 2], [2.0; 3], [0.0; 3], zero, 2), vec![0; 16]),
            MrdImageError::Direction {
                field: "read_dir",
                ..
            }
        ));
        assert!(matches!(
            check(
                header([2, 2, 2], [2.0, 0.0, 2.0], [0.0; 3], dirs, 2),
                vec![0; 16]
            ),
            MrdImageError::FieldOfView(_)
        ));
        assert!(matches!(
            check(
                header([2, 2, 2], [2.0; 3], [f32::NAN, 0.0, 0.0], dirs, 2),
                vec![0; 16]
            ),
            MrdImageError::NonFinite { field: "position" }
        ));
        assert!(matches!(
            check(
                header([2, 2, 2], [2.0; 3], [0.0; 3], dirs, 6),
                [f64::INFINITY.to_le_bytes(), 0f64.to_le_bytes()]
                    .concat()
                    .repeat(4)
            ),
            MrdImageError::NonFiniteVoxel { index: 0 }
        ));
        let mut two = header([2, 2, 2], [2.0; 3], [0.0; 3], dirs, 2);
        two[34..36].copy_from_slice(&2u16.to_le_bytes());
        assert_eq!(check(two, vec![0; 32]), MrdImageError::Channels(2));
    }
}
