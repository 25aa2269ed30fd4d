//! The MURFI/"ERTI" external-image protocol, sans I/O: the header layout,
//! a framer that says how many bytes it needs next, the pixel layouts, and
//! the "ping" transform replies. Pure byte work; the sockets are in
//! `erti_net.rs`.
//!
//! Wire facts (`shared/reference/bridge-protocols.md` §1):
//! - optional 8-byte pre-header `<i32 header_size, i32 data_size>` (LE);
//! - the C struct `RtExternalImageInfo` with native x86-64 alignment (each
//!   field aligned to its own size, the struct to 8): 616 bytes, offsets in
//!   [`field`];
//! - int16 little-endian pixels, mosaic or plain (see [`Layout`]);
//! - `voxelToWorldMatrix` maps the *volume's* indices (as the reference
//!   receiver builds it, which differs between the layouts) to the
//!   scanner's patient frame. Siemens' patient frame is LPS, which is our
//!   world, so the matrix is used as the voxel→world affine unchanged.

use thiserror::Error;

/// Size of the packed header under native x86-64 alignment.
pub const HEADER_SIZE: usize = 616;
/// Size of the optional pre-header.
pub const PRE_HEADER_SIZE: usize = 8;

/// Byte offsets of the header fields (native x86-64 C alignment: a field of
/// size s starts at a multiple of s, char and bool at any byte). The byte
/// layout test checks each one against a C compiler and Python's `struct`.
pub mod field {
    pub const MAGIC: usize = 0; // char[5]
    pub const HEADER_VERSION: usize = 8; // i32, after 3 bytes of padding
    pub const SERIES_UID: usize = 12; // char[64]
    pub const SCAN_TYPE: usize = 76; // char[64]
    pub const IMAGE_TYPE: usize = 140; // char[16]
    pub const NOTE: usize = 156; // char[256]
    pub const DATA_TYPE: usize = 412; // char[16]
    pub const IS_LITTLE_ENDIAN: usize = 428; // bool
    pub const IS_MOSAIC: usize = 429; // bool
    pub const PIXEL_SPACING_READ_MM: usize = 432; // f64, after 2 bytes of padding
    pub const PIXEL_SPACING_PHASE_MM: usize = 440; // f64
    pub const PIXEL_SPACING_SLICE_MM: usize = 448; // f64
    pub const SLICE_GAP_MM: usize = 456; // f64
    pub const NUM_PIXELS_READ: usize = 464; // i32
    pub const NUM_PIXELS_PHASE: usize = 468; // i32
    pub const NUM_SLICES: usize = 472; // i32
    pub const VOXEL_TO_WORLD: usize = 476; // f32[16]
    pub const REPETITION_TIME_MS: usize = 540; // i32
    pub const REPETITION_DELAY_MS: usize = 544; // i32
    pub const CURRENT_TR: usize = 548; // i32
    pub const TOTAL_TR: usize = 552; // i32
    pub const IS_MOTION_CORRECTED: usize = 556; // bool
    pub const MC_ORDER: usize = 557; // char[5]
    pub const MC_TRANSLATION_MM: usize = 568; // f64[3] (x, y, z), after 6 bytes of padding
    pub const MC_ROTATION_RAD: usize = 592; // f64[3]
    /// Every field: name, offset, size in bytes.
    pub const ALL: [(&str, usize, usize); 30] = [
        ("magic", MAGIC, 5),
        ("headerVersion", HEADER_VERSION, 4),
        ("seriesUID", SERIES_UID, 64),
        ("scanType", SCAN_TYPE, 64),
        ("imageType", IMAGE_TYPE, 16),
        ("note", NOTE, 256),
        ("dataType", DATA_TYPE, 16),
        ("isLittleEndian", IS_LITTLE_ENDIAN, 1),
        ("isMosaic", IS_MOSAIC, 1),
        ("pixelSpacingReadMM", PIXEL_SPACING_READ_MM, 8),
        ("pixelSpacingPhaseMM", PIXEL_SPACING_PHASE_MM, 8),
        ("pixelSpacingSliceMM", PIXEL_SPACING_SLICE_MM, 8),
        ("sliceGapMM", SLICE_GAP_MM, 8),
        ("numPixelsRead", NUM_PIXELS_READ, 4),
        ("numPixelsPhase", NUM_PIXELS_PHASE, 4),
        ("numSlices", NUM_SLICES, 4),
        ("voxelToWorldMatrix", VOXEL_TO_WORLD, 64),
        ("repetitionTimeMS", REPETITION_TIME_MS, 4),
        ("repetitionDelayMS", REPETITION_DELAY_MS, 4),
        ("currentTR", CURRENT_TR, 4),
        ("totalTR", TOTAL_TR, 4),
        ("isMotionCorrected", IS_MOTION_CORRECTED, 1),
        ("mcOrder", MC_ORDER, 5),
        ("mcTranslationXMM", MC_TRANSLATION_MM, 8),
        ("mcTranslationYMM", MC_TRANSLATION_MM + 8, 8),
        ("mcTranslationZMM", MC_TRANSLATION_MM + 16, 8),
        ("mcRotationXRAD", MC_ROTATION_RAD, 8),
        ("mcRotationYRAD", MC_ROTATION_RAD + 8, 8),
        ("mcRotationZRAD", MC_ROTATION_RAD + 16, 8),
        ("<end>", super::HEADER_SIZE, 0),
    ];
}

/// What can be wrong with bytes on the image port. Every variant but
/// [`ErtiError::Layout`] leaves the stream without a trustworthy message
/// boundary, so the connection is closed after it.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ErtiError {
    #[error("wrong magic {0:?} (expected \"ERTI\" or \"SIMU\")")]
    WrongMagic(String),
    #[error(
        "pre-header announces a {0}-byte header; this protocol's header is {HEADER_SIZE} bytes"
    )]
    HeaderSize(i32),
    #[error("pre-header announces {announced} pixel bytes, the header's sizes need {expected}")]
    DataSize { announced: i64, expected: u64 },
    #[error("dataType {0:?} is not supported (only \"int16_t\")")]
    DataType(String),
    #[error("isLittleEndian is false; only little-endian pixels are supported")]
    BigEndian,
    #[error("sizes read {read} × phase {phase} × slices {slices} are not all positive")]
    NonPositiveSize { read: i32, phase: i32, slices: i32 },
    #[error("{voxels} voxels exceed the limit of {limit}")]
    TooManyVoxels { voxels: u64, limit: u64 },
    #[error("{bytes} pixel bytes exceed the limit of {limit}")]
    TooManyBytes { bytes: u64, limit: u64 },
    #[error("{0}")]
    Layout(String),
}

/// Limits applied before any buffer is sized from a header.
#[derive(Debug, Clone, Copy)]
pub struct ErtiLimits {
    pub max_voxels: u64,
    pub max_pixel_bytes: u64,
}

/// The header fields the server uses (the rest are kept as read, for the record).
#[derive(Debug, Clone, PartialEq)]
pub struct ErtiHeader {
    pub magic: String,
    pub header_version: i32,
    pub series_uid: String,
    pub scan_type: String,
    pub image_type: String,
    pub data_type: String,
    pub is_little_endian: bool,
    pub is_mosaic: bool,
    pub pixel_spacing_mm: [f64; 3],
    pub slice_gap_mm: f64,
    /// read, phase, slices.
    pub sizes: [u32; 3],
    /// Row-major 4×4, as sent.
    pub voxel_to_world: [f32; 16],
    pub repetition_time_ms: i32,
    pub current_tr: i32,
    pub total_tr: i32,
}

/// One decoded image message.
#[derive(Debug, Clone, PartialEq)]
pub struct ErtiImage {
    pub header: ErtiHeader,
    /// Whether the 8-byte pre-header came first.
    pub pre_header: bool,
    pub pixels: Vec<u8>,
}

/// A volume ready for the navigator wire form: dims of V, V's voxels as
/// little-endian int16 with the first index fastest, and V's affine.
#[derive(Debug, Clone, PartialEq)]
pub struct ErtiVolume {
    pub dims: [u32; 3],
    pub voxels_le_i16: Vec<u8>,
    /// Row-major 4×4 voxel (V's indices) → LPS world.
    pub affine: [f64; 16],
}

/// How the pixels are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// One square 2D image of n×n tiles, n = ceil(√slices), row-major; tile
    /// k at tile-row k / n, tile-column k mod n; inside a tile the row index
    /// is the read index and the column index the phase index (the header's
    /// read/phase sizes are per tile). V = V[read, phase, slice].
    Mosaic,
    /// A C-order array A[read, phase, slice]; V = A with axes 0 and 2
    /// swapped, V[slice, phase, read].
    Plain,
}

fn cstr(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

fn i32_at(b: &[u8], at: usize) -> i32 {
    i32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn f64_at(b: &[u8], at: usize) -> f64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    f64::from_le_bytes(a)
}

fn magic_ok(first4: &[u8]) -> bool {
    first4 == b"ERTI" || first4 == b"SIMU"
}

/// Mosaic side length in tiles: ceil(√slices), exactly (no float rounding).
pub fn mosaic_tiles(slices: u32) -> u32 {
    let mut n = (slices as f64).sqrt() as u32;
    while n.saturating_mul(n) < slices {
        n += 1;
    }
    while n > 1 && (n - 1) * (n - 1) >= slices {
        n -= 1;
    }
    n.max(1)
}

impl ErtiHeader {
    /// Parses and checks a 616-byte header.
    pub fn parse(b: &[u8], limits: &ErtiLimits) -> Result<ErtiHeader, ErtiError> {
        if b.len() < HEADER_SIZE {
            return Err(ErtiError::Layout(format!(
                "header has {} bytes, needs {HEADER_SIZE}",
                b.len()
            )));
        }
        use field::*;
        if !magic_ok(&b[MAGIC..MAGIC + 4]) {
            return Err(ErtiError::WrongMagic(cstr(&b[MAGIC..MAGIC + 5])));
        }
        let data_type = cstr(&b[DATA_TYPE..DATA_TYPE + 16]);
        if data_type != "int16_t" {
            return Err(ErtiError::DataType(data_type));
        }
        let is_little_endian = b[IS_LITTLE_ENDIAN] != 0;
        if !is_little_endian {
            return Err(ErtiError::BigEndian);
        }
        let (read, phase, slices) = (
            i32_at(b, NUM_PIXELS_READ),
            i32_at(b, NUM_PIXELS_PHASE),
            i32_at(b, NUM_SLICES),
        );
        if read <= 0 || phase <= 0 || slices <= 0 {
            return Err(ErtiError::NonPositiveSize {
                read,
                phase,
                slices,
            });
        }
        let sizes = [read as u32, phase as u32, slices as u32];
        // Three positive i32s can overflow u64 only beyond 2^64; saturate.
        let voxels = sizes
            .iter()
            .fold(1u64, |acc, &s| acc.saturating_mul(s as u64));
        if voxels > limits.max_voxels {
            return Err(ErtiError::TooManyVoxels {
                voxels,
                limit: limits.max_voxels,
            });
        }
        let mut voxel_to_world = [0f32; 16];
        for (i, v) in voxel_to_world.iter_mut().enumerate() {
            *v = f32_at(b, VOXEL_TO_WORLD + 4 * i);
        }
        let header = ErtiHeader {
            magic: cstr(&b[MAGIC..MAGIC + 5]),
            header_version: i32_at(b, HEADER_VERSION),
            series_uid: cstr(&b[SERIES_UID..SERIES_UID + 64]),
            scan_type: cstr(&b[SCAN_TYPE..SCAN_TYPE + 64]),
            image_type: cstr(&b[IMAGE_TYPE..IMAGE_TYPE + 16]),
            data_type,
            is_little_endian,
            is_mosaic: b[IS_MOSAIC] != 0,
            pixel_spacing_mm: [
                f64_at(b, PIXEL_SPACING_READ_MM),
                f64_at(b, PIXEL_SPACING_PHASE_MM),
                f64_at(b, PIXEL_SPACING_SLICE_MM),
            ],
            slice_gap_mm: f64_at(b, SLICE_GAP_MM),
            sizes,
            voxel_to_world,
            repetition_time_ms: i32_at(b, REPETITION_TIME_MS),
            current_tr: i32_at(b, CURRENT_TR),
            total_tr: i32_at(b, TOTAL_TR),
        };
        let bytes = header.pixel_bytes();
        if bytes > limits.max_pixel_bytes {
            return Err(ErtiError::TooManyBytes {
                bytes,
                limit: limits.max_pixel_bytes,
            });
        }
        Ok(header)
    }

    pub fn layout(&self) -> Layout {
        if self.is_mosaic {
            Layout::Mosaic
        } else {
            Layout::Plain
        }
    }

    /// Bytes of int16 pixel data that follow the header.
    pub fn pixel_bytes(&self) -> u64 {
        let [r, p, s] = self.sizes.map(|v| v as u64);
        match self.layout() {
            Layout::Plain => [r, p, s].iter().fold(2u64, |a, &b| a.saturating_mul(b)),
            Layout::Mosaic => {
                let n = mosaic_tiles(self.sizes[2]) as u64;
                [n, n, r, p].iter().fold(2u64, |a, &b| a.saturating_mul(b))
            }
        }
    }
}

/// Where the framer is in a message.
#[derive(Debug, Clone, PartialEq)]
enum Stage {
    /// The first 4 bytes: the magic (no pre-header) or the pre-header's header_size.
    Start,
    /// The pre-header's data_size.
    DataSize,
    /// The header (the rest of it, when the magic came first).
    Header {
        pre: Option<i64>,
        have: Vec<u8>,
    },
    Pixels {
        header: Box<ErtiHeader>,
        pre: bool,
    },
}

/// A sans-I/O framer: the caller reads exactly [`ErtiFramer::wanted`]
/// bytes and hands them to [`ErtiFramer::advance`], until a message comes
/// out. After an error the framer must be dropped with the connection.
#[derive(Debug, Clone)]
pub struct ErtiFramer {
    limits: ErtiLimits,
    stage: Stage,
}

impl ErtiFramer {
    pub fn new(limits: ErtiLimits) -> Self {
        Self {
            limits,
            stage: Stage::Start,
        }
    }

    /// Bytes needed next.
    pub fn wanted(&self) -> usize {
        match &self.stage {
            Stage::Start | Stage::DataSize => 4,
            Stage::Header { have, .. } => HEADER_SIZE - have.len(),
            Stage::Pixels { header, .. } => header.pixel_bytes() as usize,
        }
    }

    /// True between messages (nothing of the next one read yet).
    pub fn at_boundary(&self) -> bool {
        self.stage == Stage::Start
    }

    /// The series of the message being read, once its header is in.
    pub fn series_uid(&self) -> Option<&str> {
        match &self.stage {
            Stage::Pixels { header, .. } => Some(&header.series_uid),
            _ => None,
        }
    }

    /// Takes exactly `wanted()` bytes.
    pub fn advance(&mut self, bytes: &[u8]) -> Result<Option<ErtiImage>, ErtiError> {
        if bytes.len() != self.wanted() {
            return Err(ErtiError::Layout(format!(
                "framer needs {} bytes, was given {}",
                self.wanted(),
                bytes.len()
            )));
        }
        let stage = std::mem::replace(&mut self.stage, Stage::Start);
        match stage {
            Stage::Start => {
                if magic_ok(bytes) {
                    self.stage = Stage::Header {
                        pre: None,
                        have: bytes.to_vec(),
                    };
                } else {
                    let header_size = i32_at(bytes, 0);
                    if header_size as usize != HEADER_SIZE {
                        // Neither a magic nor our pre-header: say what it looked like.
                        if bytes.iter().all(|b| b.is_ascii_graphic()) {
                            return Err(ErtiError::WrongMagic(cstr(bytes)));
                        }
                        return Err(ErtiError::HeaderSize(header_size));
                    }
                    self.stage = Stage::DataSize;
                }
                Ok(None)
            }
            Stage::DataSize => {
                self.stage = Stage::Header {
                    pre: Some(i32_at(bytes, 0) as i64),
                    have: Vec::with_capacity(HEADER_SIZE),
                };
                Ok(None)
            }
            Stage::Header { pre, mut have } => {
                have.extend_from_slice(bytes);
                let header = ErtiHeader::parse(&have, &self.limits)?;
                if let Some(announced) = pre
                    && announced != header.pixel_bytes() as i64
                {
                    return Err(ErtiError::DataSize {
                        announced,
                        expected: header.pixel_bytes(),
                    });
                }
                self.stage = Stage::Pixels {
                    header: Box::new(header),
                    pre: pre.is_some(),
                };
                Ok(None)
            }
            Stage::Pixels { header, pre } => Ok(Some(ErtiImage {
                header: *header,
                pre_header: pre,
                pixels: bytes.to_vec(),
            })),
        }
    }
}

impl ErtiImage {
    /// Builds V (see [`Layout`]) with its affine. Voxels stay int16 LE.
    pub fn volume(&self) -> Result<ErtiVolume, ErtiError> {
        let h = &self.header;
        if self.pixels.len() as u64 != h.pixel_bytes() {
            return Err(ErtiError::Layout(format!(
                "{} pixel bytes for a header that needs {}",
                self.pixels.len(),
                h.pixel_bytes()
            )));
        }
        let [nr, np, ns] = h.sizes.map(|v| v as usize);
        let (dims, voxels_le_i16) = match h.layout() {
            // A[r, p, s] in C order has s fastest, then p, then r; V[s, p, r]
            // read first-index-fastest is the same byte sequence.
            Layout::Plain => ([ns, np, nr], self.pixels.clone()),
            Layout::Mosaic => {
                let n = mosaic_tiles(h.sizes[2]) as usize;
                let width = n * np;
                let mut out = Vec::with_capacity(2 * nr * np * ns);
                for s in 0..ns {
                    let (tile_row, tile_col) = (s / n, s % n);
                    for p in 0..np {
                        for r in 0..nr {
                            let row = tile_row * nr + r;
                            let col = tile_col * np + p;
                            let at = 2 * (row * width + col);
                            out.extend_from_slice(&self.pixels[at..at + 2]);
                        }
                    }
                }
                ([nr, np, ns], out)
            }
        };
        let mut affine = [0f64; 16];
        for (a, &m) in affine.iter_mut().zip(h.voxel_to_world.iter()) {
            *a = m as f64;
        }
        Ok(ErtiVolume {
            dims: dims.map(|d| d as u32),
            voxels_le_i16,
            affine,
        })
    }
}

/// A request on the transform port.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TransformRequest {
    Ping,
    Other([u8; 4]),
}

/// Bytes of one request on the transform port.
pub const REQUEST_SIZE: usize = 4;

pub fn parse_request(bytes: &[u8; REQUEST_SIZE]) -> TransformRequest {
    if bytes == b"ping" {
        TransformRequest::Ping
    } else {
        TransformRequest::Other(*bytes)
    }
}

/// An answer on the transform port (NUL-terminated ASCII on the wire).
#[derive(Debug, Clone, PartialEq)]
pub enum TransformReply {
    /// Nothing new since the last matrix handed out.
    None,
    /// A state string, e.g. "busy" while a navigator is being processed.
    State(String),
    /// Row-major 4×4 in LPS: the prescribed slice frame P̃ = T·P (columns
    /// read, phase, normal, centre) — M_register · M_prescription.
    Matrix([f64; 16]),
    Unrecognized([u8; 4]),
}

impl TransformReply {
    /// The reply text without its NUL.
    pub fn text(&self) -> String {
        match self {
            TransformReply::None => "none".into(),
            TransformReply::State(s) => s.chars().filter(|c| c.is_ascii() && *c != '\0').collect(),
            TransformReply::Matrix(m) => {
                let mut s = String::with_capacity(16 * 14);
                for v in m {
                    // C's "%0.9f " (fixed, 9 decimals, a space after each).
                    s.push_str(&format!("{v:.9} "));
                }
                s
            }
            TransformReply::Unrecognized(b) => {
                let shown: String = b
                    .iter()
                    .map(|&c| {
                        if c.is_ascii_graphic() || c == b' ' {
                            (c as char).to_string()
                        } else {
                            format!("\\x{c:02x}")
                        }
                    })
                    .collect();
                format!("unrecognized request '{shown}'")
            }
        }
    }

    pub fn to_wire(&self) -> Vec<u8> {
        let mut b = self.text().into_bytes();
        b.push(0);
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: ErtiLimits = ErtiLimits {
        max_voxels: 1 << 24,
        max_pixel_bytes: 64 << 20,
    };

    /// An independent encoder for the tests: fields written at offsets
    /// computed here from the field list with the alignment rule, not taken
    /// from [`field`].
    fn encode(sizes: [i32; 3], mosaic: bool, m: [f32; 16], pixels: &[i16], pre: bool) -> Vec<u8> {
        let mut h = vec![0u8; HEADER_SIZE];
        let mut at = 0usize;
        let mut put = |h: &mut Vec<u8>, align: usize, bytes: &[u8]| {
            at = at.div_ceil(align) * align;
            h[at..at + bytes.len()].copy_from_slice(bytes);
            at += bytes.len();
        };
        let chars = |s: &str, n: usize| {
            let mut v = s.as_bytes().to_vec();
            v.resize(n, 0);
            v
        };
        put(&mut h, 1, &chars("ERTI", 5));
        put(&mut h, 4, &1i32.to_le_bytes());
        put(&mut h, 1, &chars("1.2.3.4", 64));
        put(&mut h, 1, &chars("EPI", 64));
        put(&mut h, 1, &chars("3D", 16));
        put(&mut h, 1, &chars("", 256));
        put(&mut h, 1, &chars("int16_t", 16));
        put(&mut h, 1, &[1]);
        put(&mut h, 1, &[mosaic as u8]);
        for v in [6.0f64, 6.0, 6.0, 0.0] {
            put(&mut h, 8, &v.to_le_bytes());
        }
        for v in sizes {
            put(&mut h, 4, &v.to_le_bytes());
        }
        for v in m {
            put(&mut h, 4, &v.to_le_bytes());
        }
        for v in [3000i32, 0, 7, 100] {
            put(&mut h, 4, &v.to_le_bytes());
        }
        put(&mut h, 1, &[0]);
        put(&mut h, 1, &chars("", 5));
        for v in [0.0f64; 6] {
            put(&mut h, 8, &v.to_le_bytes());
        }
        assert_eq!(at.div_ceil(8) * 8, HEADER_SIZE, "alignment arithmetic");
        let data: Vec<u8> = pixels.iter().flat_map(|v| v.to_le_bytes()).collect();
        let mut out = Vec::new();
        if pre {
            out.extend_from_slice(&(HEADER_SIZE as i32).to_le_bytes());
            out.extend_from_slice(&(data.len() as i32).to_le_bytes());
        }
        out.extend_from_slice(&h);
        out.extend_from_slice(&data);
        out
    }

    fn frame(bytes: &[u8]) -> Result<ErtiImage, ErtiError> {
        let mut f = ErtiFramer::new(LIMITS);
        let mut at = 0;
        loop {
            let n = f.wanted();
            if at + n > bytes.len() {
                return Err(ErtiError::Layout("truncated".into()));
            }
            if let Some(img) = f.advance(&bytes[at..at + n])? {
                return Ok(img);
            }
            at += n;
        }
    }

    const AFFINE: [f32; 16] = [
        0.0, 0.0, 6.0, -90.0, 0.0, 5.0, 0.0, -80.0, 4.0, 0.0, 0.0, -30.0, 0.0, 0.0, 0.0, 1.0,
    ];

    #[test]
    fn offsets_follow_native_alignment() {
        // Each field starts at the first multiple of its element size after
        // the previous one ends; the struct is padded to 8.
        let mut end = 0usize;
        for w in field::ALL.windows(2) {
            let (name, off, size) = w[0];
            let elem = match name {
                "magic" | "seriesUID" | "scanType" | "imageType" | "note" | "dataType"
                | "mcOrder" | "isLittleEndian" | "isMosaic" | "isMotionCorrected" => 1,
                "voxelToWorldMatrix" => 4,
                _ => size,
            };
            assert_eq!(off, end.div_ceil(elem) * elem, "{name}");
            end = off + size;
            assert!(end <= w[1].1, "{name} overlaps {}", w[1].0);
        }
        assert_eq!(end, 616);
        assert_eq!(HEADER_SIZE, 616);
    }

    #[test]
    fn plain_image_with_and_without_pre_header() {
        // A[r, p, s] with value 100 r + 10 p + s; V[s, p, r] must hold it.
        let (nr, np, ns) = (3, 4, 2);
        let mut pix = Vec::new();
        for r in 0..nr {
            for p in 0..np {
                for s in 0..ns {
                    pix.push((100 * r + 10 * p + s) as i16);
                }
            }
        }
        for pre in [false, true] {
            let img = frame(&encode([nr, np, ns], false, AFFINE, &pix, pre)).expect("frame");
            assert_eq!(img.pre_header, pre);
            assert_eq!(img.header.series_uid, "1.2.3.4");
            assert_eq!(img.header.current_tr, 7);
            let v = img.volume().expect("volume");
            assert_eq!(v.dims, [ns as u32, np as u32, nr as u32]);
            let at = |i: usize, j: usize, k: usize| {
                let o = 2 * (i + ns as usize * (j + np as usize * k));
                i16::from_le_bytes([v.voxels_le_i16[o], v.voxels_le_i16[o + 1]])
            };
            for s in 0..ns as usize {
                for p in 0..np as usize {
                    for r in 0..nr as usize {
                        assert_eq!(at(s, p, r), (100 * r + 10 * p + s) as i16);
                    }
                }
            }
            assert_eq!(v.affine[2], 6.0);
            assert_eq!(v.affine[3], -90.0);
            assert_eq!(v.affine[15], 1.0);
        }
    }

    #[test]
    fn mosaic_tiles_are_slices() {
        // 5 slices → 3×3 tiles of 2 (read) × 3 (phase).
        let (nr, np, ns) = (2usize, 3usize, 5usize);
        let n = 3;
        let mut mosaic = vec![-1i16; n * nr * n * np];
        for s in 0..ns {
            for r in 0..nr {
                for p in 0..np {
                    let row = (s / n) * nr + r;
                    let col = (s % n) * np + p;
                    mosaic[row * n * np + col] = (100 * r + 10 * p + s) as i16;
                }
            }
        }
        let img = frame(&encode([2, 3, 5], true, AFFINE, &mosaic, true)).expect("frame");
        let v = img.volume().expect("volume");
        assert_eq!(v.dims, [2, 3, 5]);
        for s in 0..ns {
            for p in 0..np {
                for r in 0..nr {
                    let o = 2 * (r + nr * (p + np * s));
                    let got = i16::from_le_bytes([v.voxels_le_i16[o], v.voxels_le_i16[o + 1]]);
                    assert_eq!(got, (100 * r + 10 * p + s) as i16);
                }
            }
        }
    }

    #[test]
    fn mosaic_side_is_the_ceiling_of_the_root() {
        let want = [
            (1, 1),
            (2, 2),
            (4, 2),
            (5, 3),
            (9, 3),
            (10, 4),
            (36, 6),
            (37, 7),
        ];
        for (s, n) in want {
            assert_eq!(mosaic_tiles(s), n, "{s}");
        }
        assert_eq!(mosaic_tiles(i32::MAX as u32), 46341);
    }

    #[test]
    fn bad_headers_are_named() {
        let good = encode([4, 4, 4], false, AFFINE, &[0; 64], false);
        let mut b = good.clone();
        b[..4].copy_from_slice(b"XXXX");
        assert!(matches!(frame(&b), Err(ErtiError::WrongMagic(m)) if m == "XXXX"));
        let mut b = good.clone();
        b[field::DATA_TYPE..field::DATA_TYPE + 6].copy_from_slice(b"float\0");
        assert!(matches!(frame(&b), Err(ErtiError::DataType(_))));
        let mut b = good.clone();
        b[field::IS_LITTLE_ENDIAN] = 0;
        assert_eq!(frame(&b), Err(ErtiError::BigEndian));
        let mut b = good.clone();
        b[field::NUM_SLICES..field::NUM_SLICES + 4].copy_from_slice(&(-1i32).to_le_bytes());
        assert!(matches!(frame(&b), Err(ErtiError::NonPositiveSize { .. })));
        let mut b = good.clone();
        for f in [
            field::NUM_PIXELS_READ,
            field::NUM_PIXELS_PHASE,
            field::NUM_SLICES,
        ] {
            b[f..f + 4].copy_from_slice(&i32::MAX.to_le_bytes());
        }
        assert!(matches!(frame(&b), Err(ErtiError::TooManyVoxels { .. })));
        let mut pre = encode([4, 4, 4], false, AFFINE, &[0; 64], true);
        pre[4..8].copy_from_slice(&10i32.to_le_bytes());
        assert!(matches!(frame(&pre), Err(ErtiError::DataSize { .. })));
        let mut pre = encode([4, 4, 4], false, AFFINE, &[0; 64], true);
        pre[..4].copy_from_slice(&600i32.to_le_bytes());
        assert_eq!(frame(&pre), Err(ErtiError::HeaderSize(600)));
        let small = ErtiLimits {
            max_voxels: 1 << 20,
            max_pixel_bytes: 100,
        };
        let mut f = ErtiFramer::new(small);
        assert_eq!(f.advance(&good[..4]), Ok(None));
        assert!(matches!(
            f.advance(&good[4..HEADER_SIZE]),
            Err(ErtiError::TooManyBytes { bytes: 128, .. })
        ));
    }

    #[test]
    fn transform_replies_are_nul_terminated_ascii() {
        assert_eq!(TransformReply::None.to_wire(), b"none\0");
        assert_eq!(parse_request(b"ping"), TransformRequest::Ping);
        let mut m = [0.0; 16];
        m[0] = 1.0;
        m[3] = -12.5;
        m[15] = 1.0;
        let w = TransformReply::Matrix(m).to_wire();
        assert_eq!(*w.last().expect("nul"), 0);
        let text = std::str::from_utf8(&w[..w.len() - 1]).expect("ascii");
        assert!(text.starts_with("1.000000000 0.000000000 0.000000000 -12.500000000 "));
        assert_eq!(text.split_whitespace().count(), 16);
        assert!(text.ends_with("1.000000000 "));
        let u = TransformReply::Unrecognized(*b"pin\x01").text();
        assert_eq!(u, "unrecognized request 'pin\\x01'");
    }
}
