//! The ERTI scanner side: images out to port 15000 (the ICE "vsend" role,
//! header as native x86-64 C lays out `RtExternalImageInfo`), "ping" to
//! port 15001 (the sequence's role).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use e3pose_core::Volume;

use super::{BridgeClientError, SliceFrame, axes};

/// How an image goes on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErtiOptions {
    /// Send the 8-byte `<header_size, data_size>` pre-header first.
    pub pre_header: bool,
    /// Mosaic layout (else plain).
    pub mosaic: bool,
}

/// Header field writer: each field at the next multiple of its element
/// size, as a C compiler for x86-64 places it.
struct NativeStruct {
    bytes: Vec<u8>,
}

impl NativeStruct {
    fn put(&mut self, align: usize, field: &[u8]) {
        let at = self.bytes.len().div_ceil(align) * align;
        self.bytes.resize(at, 0);
        self.bytes.extend_from_slice(field);
    }
    fn chars(&mut self, s: &str, n: usize) {
        let mut b: Vec<u8> = s.bytes().take(n - 1).collect();
        b.resize(n, 0);
        self.put(1, &b);
    }
    fn i32(&mut self, v: i32) {
        self.put(4, &v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.put(8, &v.to_le_bytes());
    }
    fn finish(mut self) -> Vec<u8> {
        let end = self.bytes.len().div_ceil(8) * 8;
        self.bytes.resize(end, 0);
        self.bytes
    }
}

/// Quantises to int16 keeping zero at zero (the server rescales intensities).
fn quantise(volume: &Volume) -> impl Fn(f32) -> i16 {
    let peak = volume
        .data()
        .iter()
        .fold(0f32, |m, v| m.max(v.abs()))
        .max(f32::MIN_POSITIVE);
    let scale = 32000.0 / peak;
    move |v| (v * scale).round() as i16
}

/// One image message. The volume's own indices become V: plain layout
/// means V[slice, phase, read] = volume[i, j, k] (so read runs along k);
/// mosaic means V[read, phase, slice] = volume[i, j, k]. Either way the
/// volume's affine is the header's voxelToWorldMatrix.
pub fn encode_image(
    volume: &Volume,
    series_uid: &str,
    current_tr: i32,
    options: ErtiOptions,
) -> Result<Vec<u8>, BridgeClientError> {
    let (_, spacing) = axes(volume)?;
    let [n0, n1, n2] = volume.dims();
    let fits = |n: usize| {
        i32::try_from(n).map_err(|_| BridgeClientError::Volume(format!("dimension {n} too large")))
    };
    // (read, phase, slices) and the spacing along each.
    let (sizes, spacing_rps) = if options.mosaic {
        ([n0, n1, n2], [spacing[0], spacing[1], spacing[2]])
    } else {
        ([n2, n1, n0], [spacing[2], spacing[1], spacing[0]])
    };
    let q = quantise(volume);
    let data = volume.data();
    let mut pixels: Vec<i16> = Vec::new();
    if options.mosaic {
        let (nr, np, ns) = (n0, n1, n2);
        let tiles = (1..).find(|t: &usize| t * t >= ns).unwrap_or(1);
        let width = tiles * np;
        pixels.resize(tiles * nr * width, 0);
        for s in 0..ns {
            for r in 0..nr {
                for p in 0..np {
                    let row = (s / tiles) * nr + r;
                    let col = (s % tiles) * np + p;
                    pixels[row * width + col] = q(data[[r, p, s]]);
                }
            }
        }
    } else {
        // A[read, phase, slice] in C order = volume[i, j, k] with i fastest.
        pixels.reserve(n0 * n1 * n2);
        for k in 0..n2 {
            for j in 0..n1 {
                for i in 0..n0 {
                    pixels.push(q(data[[i, j, k]]));
                }
            }
        }
    }
    let a = volume.affine();
    let mut h = NativeStruct {
        bytes: Vec::with_capacity(616),
    };
    h.chars("ERTI", 5);
    h.i32(1);
    h.chars(series_uid, 64);
    h.chars("e3pose-sim navigator", 64);
    h.chars("3D", 16);
    h.chars("", 256);
    h.chars("int16_t", 16);
    h.put(1, &[1]); // isLittleEndian
    h.put(1, &[options.mosaic as u8]);
    for s in spacing_rps {
        h.f64(s);
    }
    h.f64(0.0); // sliceGapMM
    for n in sizes {
        h.i32(fits(n)?);
    }
    for r in 0..4 {
        for c in 0..4 {
            h.put(4, &(a[(r, c)] as f32).to_le_bytes());
        }
    }
    h.i32(3000); // repetitionTimeMS
    h.i32(0);
    h.i32(current_tr);
    h.i32(0);
    h.put(1, &[0]); // isMotionCorrected
    h.chars("", 5);
    for _ in 0..6 {
        h.f64(0.0);
    }
    let header = h.finish();
    let body: Vec<u8> = pixels.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut out = Vec::with_capacity(8 + header.len() + body.len());
    if options.pre_header {
        out.extend_from_slice(&(header.len() as i32).to_le_bytes());
        out.extend_from_slice(&fits(body.len())?.to_le_bytes());
    }
    out.extend_from_slice(&header);
    out.extend_from_slice(&body);
    Ok(out)
}

/// What a ping brought back.
#[derive(Debug, Clone, PartialEq)]
pub enum PingReply {
    None,
    /// A state string ("busy" while the server processes a navigator).
    State(String),
    Frame(SliceFrame),
}

pub fn parse_ping_reply(text: &str) -> Result<PingReply, BridgeClientError> {
    let t = text.trim();
    if t == "none" {
        return Ok(PingReply::None);
    }
    let numbers: Result<Vec<f64>, _> = t.split_whitespace().map(str::parse::<f64>).collect();
    match numbers {
        Ok(n) if n.len() == 16 => Ok(PingReply::Frame(SliceFrame::from_row_major(&n)?)),
        _ if t.starts_with("unrecognized request") => Err(BridgeClientError::Protocol(t.into())),
        _ => Ok(PingReply::State(t.into())),
    }
}

/// Both ERTI connections of a scanner.
#[derive(Debug)]
pub struct ErtiClient {
    images: TcpStream,
    transforms: TcpStream,
    pub series_uid: String,
    pub options: ErtiOptions,
    sent: i32,
}

impl ErtiClient {
    pub fn connect(
        images: SocketAddr,
        transforms: SocketAddr,
        series_uid: &str,
        options: ErtiOptions,
        timeout: Duration,
    ) -> Result<Self, BridgeClientError> {
        let images = TcpStream::connect_timeout(&images, timeout)?;
        let transforms = TcpStream::connect_timeout(&transforms, timeout)?;
        for s in [&images, &transforms] {
            s.set_read_timeout(Some(timeout))?;
            s.set_write_timeout(Some(timeout))?;
            s.set_nodelay(true)?;
        }
        Ok(Self {
            images,
            transforms,
            series_uid: series_uid.into(),
            options,
            sent: 0,
        })
    }

    /// Pushes one navigator image.
    pub fn send(&mut self, volume: &Volume) -> Result<(), BridgeClientError> {
        let bytes = encode_image(volume, &self.series_uid, self.sent + 1, self.options)?;
        self.images.write_all(&bytes)?;
        self.sent += 1;
        Ok(())
    }

    /// One "ping" and its NUL-terminated answer.
    pub fn ping(&mut self) -> Result<PingReply, BridgeClientError> {
        self.transforms.write_all(b"ping")?;
        let mut text = Vec::new();
        let mut byte = [0u8; 1];
        loop {
            self.transforms.read_exact(&mut byte)?;
            if byte[0] == 0 {
                break;
            }
            text.push(byte[0]);
            if text.len() > 4096 {
                return Err(BridgeClientError::Protocol(
                    "reply longer than 4096 bytes".into(),
                ));
            }
        }
        parse_ping_reply(&String::from_utf8_lossy(&text))
    }

    /// Sends a navigator and pings until its prescription arrives. "none"
    /// right after sending can mean the image is not queued yet, so it is
    /// asked again too.
    pub fn exchange(
        &mut self,
        volume: &Volume,
        poll: Duration,
        within: Duration,
    ) -> Result<SliceFrame, BridgeClientError> {
        self.send(volume)?;
        let start = Instant::now();
        loop {
            if let PingReply::Frame(f) = self.ping()? {
                return Ok(f);
            }
            if start.elapsed() > within {
                return Err(BridgeClientError::Timeout(within));
            }
            std::thread::sleep(poll);
        }
    }
}
