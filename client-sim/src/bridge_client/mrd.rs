//! The MRD scanner side (a FIRE client's role): CONFIG_FILE and HEADER,
//! then one IMAGE per navigator, each answered by a TEXT prescription
//! (JSON), and CLOSE.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use e3pose_core::geometry::rotation_from_matrix;
use e3pose_core::{Pose, Volume};
use nalgebra::{Matrix3, Point3, Vector3};

use super::{BridgeClientError, SliceFrame, axes};

const CONFIG_FILE: u16 = 1;
const HEADER: u16 = 3;
const CLOSE: u16 = 4;
const TEXT: u16 = 5;
const IMAGE: u16 = 1022;

/// The header XML sent at the start (no patient fields).
const HEADER_XML: &str = "<?xml version=\"1.0\"?><ismrmrdHeader xmlns=\"http://www.ismrm.org/ISMRMRD\"><experimentalConditions><H1resonanceFrequency_Hz>63500000</H1resonanceFrequency_Hz></experimentalConditions><encoding><encodedSpace><matrixSize><x>54</x><y>54</y><z>20</z></matrixSize><fieldOfView_mm><x>324</x><y>324</y><z>120</z></fieldOfView_mm></encodedSpace><reconSpace><matrixSize><x>54</x><y>54</y><z>20</z></matrixSize><fieldOfView_mm><x>324</x><y>324</y><z>120</z></fieldOfView_mm></reconSpace><trajectory>cartesian</trajectory></encoding></ismrmrdHeader>";

/// One IMAGE message (float32, one channel). Voxel i runs along read_dir,
/// j along phase_dir, k along slice_dir; position is the FOV centre, the
/// point at index ((n−1)/2) on every axis.
pub fn encode_image(volume: &Volume, image_index: u16) -> Result<Vec<u8>, BridgeClientError> {
    let (dirs, spacing) = axes(volume)?;
    let dims = volume.dims();
    let mut matrix = [0u16; 3];
    for (m, &d) in matrix.iter_mut().zip(dims.iter()) {
        *m = u16::try_from(d)
            .map_err(|_| BridgeClientError::Volume(format!("dimension {d} exceeds 65535")))?;
    }
    let centre = volume.voxel_to_world(Point3::new(
        (dims[0] as f64 - 1.0) / 2.0,
        (dims[1] as f64 - 1.0) / 2.0,
        (dims[2] as f64 - 1.0) / 2.0,
    ));
    let mut h = [0u8; 198];
    let mut put = |at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
    put(0, &1u16.to_le_bytes()); // version
    put(2, &5u16.to_le_bytes()); // float32
    for a in 0..3 {
        put(16 + 2 * a, &matrix[a].to_le_bytes());
        put(
            22 + 4 * a,
            &((dims[a] as f64 * spacing[a]) as f32).to_le_bytes(),
        );
        put(36 + 4 * a, &(centre[a] as f32).to_le_bytes());
        for (axis, at) in [48, 60, 72].into_iter().enumerate() {
            put(at + 4 * a, &(dirs[(a, axis)] as f32).to_le_bytes());
        }
    }
    put(34, &1u16.to_le_bytes()); // channels
    put(124, &1u16.to_le_bytes()); // magnitude
    put(126, &image_index.to_le_bytes());
    let mut out = Vec::with_capacity(2 + 198 + 8 + 4 * volume.data().len());
    out.extend_from_slice(&IMAGE.to_le_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(&0u64.to_le_bytes()); // no attributes
    let d = volume.data();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                out.extend_from_slice(&d[[i, j, k]].to_le_bytes());
            }
        }
    }
    Ok(out)
}

/// One prescription as the server's TEXT reply carries it.
#[derive(Debug, Clone, PartialEq)]
pub struct MrdReply {
    pub session_id: String,
    pub index: Option<u32>,
    pub image_index: Option<u16>,
    pub status: String,
    pub reason: String,
    pub frame: Option<SliceFrame>,
    pub fov_centre: Option<Point3<f64>>,
    /// The head pose T the prescription follows (head → LPS world).
    pub pose: Option<Pose>,
}

pub fn parse_reply(text: &str) -> Result<MrdReply, BridgeClientError> {
    let bad = |why: &str| BridgeClientError::Protocol(format!("{why}: {text}"));
    let v: serde_json::Value = serde_json::from_str(text).map_err(|_| bad("TEXT is not JSON"))?;
    if v["type"] != "e3pose.prescription" {
        return Err(bad("not a prescription"));
    }
    let numbers = |x: &serde_json::Value| -> Option<Vec<f64>> {
        x.as_array()?.iter().map(|n| n.as_f64()).collect()
    };
    let frame = match numbers(&v["matrix"]) {
        Some(m) => Some(SliceFrame::from_row_major(&m)?),
        None => None,
    };
    let fov_centre = numbers(&v["fov_centre"])
        .filter(|c| c.len() == 3)
        .map(|c| Point3::new(c[0], c[1], c[2]));
    let pose = match (
        numbers(&v["pose"]["rotation"]),
        numbers(&v["pose"]["translation"]),
    ) {
        (Some(r), Some(t)) if r.len() == 9 && t.len() == 3 => {
            let rotation = rotation_from_matrix(&Matrix3::from_row_slice(&r))
                .map_err(|e| bad(&format!("pose rotation: {e}")))?;
            Some(Pose::new(rotation, Vector3::new(t[0], t[1], t[2])))
        }
        (None, None) => None,
        _ => return Err(bad("pose needs 9 rotation and 3 translation numbers")),
    };
    Ok(MrdReply {
        session_id: v["session_id"].as_str().unwrap_or("").into(),
        pose,
        index: v["index"].as_u64().map(|i| i as u32),
        image_index: v["image_index"].as_u64().map(|i| i as u16),
        status: v["status"].as_str().unwrap_or("").into(),
        reason: v["reason"].as_str().unwrap_or("").into(),
        frame,
        fov_centre,
    })
}

/// A message from the server.
#[derive(Debug, Clone, PartialEq)]
pub enum ServerMessage {
    Text(String),
    Close,
}

/// A FIRE-style MRD connection.
#[derive(Debug)]
pub struct MrdClient {
    stream: TcpStream,
    next_image: u16,
}

impl MrdClient {
    /// Connects and sends CONFIG_FILE and HEADER.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, BridgeClientError> {
        let stream = TcpStream::connect_timeout(&addr, timeout)?;
        stream.set_read_timeout(Some(timeout))?;
        stream.set_write_timeout(Some(timeout))?;
        stream.set_nodelay(true)?;
        let mut c = Self {
            stream,
            next_image: 0,
        };
        let mut b = CONFIG_FILE.to_le_bytes().to_vec();
        let mut name = b"e3pose".to_vec();
        name.resize(1024, 0);
        b.extend_from_slice(&name);
        b.extend_from_slice(&HEADER.to_le_bytes());
        b.extend_from_slice(&(HEADER_XML.len() as u32).to_le_bytes());
        b.extend_from_slice(HEADER_XML.as_bytes());
        c.stream.write_all(&b)?;
        Ok(c)
    }

    /// Sends one navigator; returns its image_index.
    pub fn send(&mut self, volume: &Volume) -> Result<u16, BridgeClientError> {
        let index = self.next_image;
        self.stream.write_all(&encode_image(volume, index)?)?;
        self.next_image = self.next_image.wrapping_add(1);
        Ok(index)
    }

    pub fn read_message(&mut self) -> Result<ServerMessage, BridgeClientError> {
        let mut id = [0u8; 2];
        self.stream.read_exact(&mut id)?;
        match u16::from_le_bytes(id) {
            TEXT => {
                let mut len = [0u8; 4];
                self.stream.read_exact(&mut len)?;
                let len = u32::from_le_bytes(len) as usize;
                if len > 1 << 20 {
                    return Err(BridgeClientError::Protocol(format!("TEXT of {len} bytes")));
                }
                let mut t = vec![0u8; len];
                self.stream.read_exact(&mut t)?;
                Ok(ServerMessage::Text(
                    String::from_utf8_lossy(&t).into_owned(),
                ))
            }
            CLOSE => Ok(ServerMessage::Close),
            other => Err(BridgeClientError::Protocol(format!(
                "unexpected message id {other}"
            ))),
        }
    }

    /// Sends a navigator and reads the prescription that answers it.
    pub fn exchange(&mut self, volume: &Volume) -> Result<MrdReply, BridgeClientError> {
        let sent = self.send(volume)?;
        loop {
            match self.read_message()? {
                ServerMessage::Text(t) => {
                    let r = parse_reply(&t)?;
                    if r.image_index == Some(sent) {
                        return Ok(r);
                    }
                }
                ServerMessage::Close => {
                    return Err(BridgeClientError::Protocol(
                        "server closed the session".into(),
                    ));
                }
            }
        }
    }

    /// Sends CLOSE and collects the remaining replies up to the server's CLOSE.
    pub fn close(&mut self) -> Result<Vec<MrdReply>, BridgeClientError> {
        self.stream.write_all(&CLOSE.to_le_bytes())?;
        let mut rest = Vec::new();
        loop {
            match self.read_message()? {
                ServerMessage::Text(t) => rest.push(parse_reply(&t)?),
                ServerMessage::Close => return Ok(rest),
            }
        }
    }
}
