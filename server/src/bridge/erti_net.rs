//! The ERTI listeners: images in (port 15000), "ping" transform pulls
//! (port 15001). Each series (seriesUID) is one session; the transform port
//! answers for the newest series.
//!
//! Ping answers: "busy" while a navigator of the current series is being
//! processed (the sequence should ask again: a fresher matrix is coming),
//! else the newest prescription's 16 numbers once (each matrix is handed
//! out one time), else "none". A reply without a pose (ERROR) gives no
//! matrix: the sequence keeps its current slice rather than a guess.

use std::net::SocketAddr;
use std::sync::Arc;

use e3pose_proto::v1;
use parking_lot::Mutex;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tokio::task::JoinSet;

use super::erti::{
    ErtiFramer, ErtiImage, ErtiLimits, REQUEST_SIZE, TransformReply, TransformRequest,
    parse_request,
};
use super::{
    ReadError, attach_session, connection_permit, plane_matrix, read_message, record_exchange,
    reject,
};
use crate::app::App;
use crate::config::ErtiConfig;
use crate::session::Session;

const PROTOCOL: &str = "erti";

#[derive(Debug)]
struct Series {
    uid: String,
    session: Arc<Session>,
    /// Opened by this bridge (closed when the next series starts).
    owned: bool,
    next_index: u64,
}

#[derive(Debug, Default)]
struct Feedback {
    session: Option<Arc<Session>>,
    in_flight: u32,
    /// Arrival number of the navigator whose answer is held.
    newest_seq: Option<u64>,
    newest: Option<[f64; 16]>,
    newest_index: u32,
    delivered: bool,
}

/// State shared by both ERTI listeners.
#[derive(Debug)]
pub struct Erti {
    app: Arc<App>,
    cfg: ErtiConfig,
    limits: ErtiLimits,
    series: tokio::sync::Mutex<Option<Series>>,
    feedback: Mutex<Feedback>,
}

impl Erti {
    pub fn new(app: Arc<App>, cfg: ErtiConfig, max_voxels: u64) -> Arc<Self> {
        let limits = ErtiLimits {
            max_voxels,
            max_pixel_bytes: (cfg.max_pixel_mib as u64) << 20,
        };
        Arc::new(Self {
            app,
            cfg,
            limits,
            series: tokio::sync::Mutex::new(None),
            feedback: Mutex::new(Feedback::default()),
        })
    }

    fn current_session(&self) -> Option<Arc<Session>> {
        self.feedback.lock().session.clone()
    }

    /// The session for a series, starting it (and ending the previous
    /// bridge-owned one) when the series is new. Returns the session and
    /// the navigator's arrival number within the series.
    async fn series_session(
        &self,
        uid: &str,
        peer: &SocketAddr,
    ) -> Result<(Arc<Session>, u64), String> {
        let mut guard = self.series.lock().await;
        if let Some(s) = guard.as_mut()
            && s.uid == uid
        {
            let n = s.next_index;
            s.next_index += 1;
            return Ok((s.session.clone(), n));
        }
        let (session, owned) = attach_session(
            &self.app,
            self.cfg.plan,
            &self.cfg.stack,
            format!("erti series {uid}"),
        )
        .await
        .map_err(|e| e.to_string())?;
        tracing::info!(session = %session.id, %peer, "ERTI series started");
        let previous = guard.replace(Series {
            uid: uid.to_string(),
            session: session.clone(),
            owned,
            next_index: 1,
        });
        *self.feedback.lock() = Feedback {
            session: Some(session.clone()),
            ..Default::default()
        };
        drop(guard);
        if let Some(p) = previous
            && p.owned
        {
            self.app
                .end_session(
                    &p.session.id,
                    "the next ERTI series started",
                    crate::app::SessionEnd::default(),
                )
                .await;
        }
        Ok((session, 0))
    }

    async fn image(self: &Arc<Self>, img: ErtiImage, peer: &SocketAddr) {
        let (session, seq) = match self.series_session(&img.header.series_uid, peer).await {
            Ok(s) => s,
            Err(why) => {
                let current = self.current_session();
                reject(
                    &self.app,
                    PROTOCOL,
                    "session",
                    current.as_deref(),
                    0,
                    peer,
                    &why,
                );
                return;
            }
        };
        let index = (seq % session.plan.len().max(1) as u64) as u32;
        let volume = match img.volume() {
            Ok(v) => v,
            Err(e) => {
                reject(
                    &self.app,
                    PROTOCOL,
                    "image",
                    Some(&session),
                    index,
                    peer,
                    &e.to_string(),
                );
                return;
            }
        };
        let h = &img.header;
        let navigator = v1::Navigator {
            session_id: session.id.clone(),
            index,
            acquisition_time_s: h.current_tr as f64 * h.repetition_time_ms as f64 * 1e-3,
            dims: volume.dims.to_vec(),
            voxel_type: v1::VoxelType::Int16 as i32,
            voxels: volume.voxels_le_i16,
            affine: volume.affine.to_vec(),
            previous_slice: None,
        };
        self.feedback.lock().in_flight += 1;
        let rx = self.app.enqueue(session.clone(), navigator);
        let this = self.clone();
        tokio::spawn(async move {
            let reply = rx.await;
            let mut fb = this.feedback.lock();
            // A navigator of an earlier series: its answer is no longer wanted.
            if !fb
                .session
                .as_ref()
                .is_some_and(|s| Arc::ptr_eq(s, &session))
            {
                return;
            }
            fb.in_flight = fb.in_flight.saturating_sub(1);
            if fb.newest_seq.is_some_and(|n| n > seq) {
                return;
            }
            // Invalid navigators were recorded by the worker; they bring no matrix.
            let matrix = match &reply {
                Ok(Ok(p)) => plane_matrix(p),
                _ => None,
            };
            fb.newest_seq = Some(seq);
            fb.newest = matrix;
            fb.newest_index = index;
            fb.delivered = false;
        });
    }

    fn answer(
        &self,
        request: &TransformRequest,
    ) -> (TransformReply, Option<Arc<Session>>, Option<u32>) {
        let mut fb = self.feedback.lock();
        let session = fb.session.clone();
        let reply = match request {
            TransformRequest::Other(b) => TransformReply::Unrecognized(*b),
            TransformRequest::Ping if fb.in_flight > 0 => TransformReply::State("busy".into()),
            TransformRequest::Ping => match fb.newest {
                Some(m) if !fb.delivered => {
                    fb.delivered = true;
                    TransformReply::Matrix(m)
                }
                _ => TransformReply::None,
            },
        };
        let index = matches!(reply, TransformReply::Matrix(_)).then_some(fb.newest_index);
        (reply, session, index)
    }
}

async fn image_connection(erti: Arc<Erti>, mut stream: TcpStream, peer: SocketAddr) {
    let timeouts = erti.cfg.timeouts();
    let mut framer = ErtiFramer::new(erti.limits);
    let mut buf = Vec::new();
    loop {
        match read_message(&mut stream, &mut framer, &mut buf, &timeouts).await {
            Ok(Some(img)) => erti.image(img, &peer).await,
            Ok(None) => break,
            Err(ReadError::Idle(_)) => {
                tracing::debug!(%peer, "ERTI image connection idle; closed");
                break;
            }
            Err(e) => {
                // Attribute the error to the series being read, else the current one.
                let series = erti.series.lock().await;
                let session = match (framer.series_uid(), series.as_ref()) {
                    (Some(uid), Some(s)) if s.uid == uid => Some(s.session.clone()),
                    _ => None,
                }
                .or_else(|| erti.current_session());
                drop(series);
                reject(
                    &erti.app,
                    PROTOCOL,
                    e.kind(),
                    session.as_deref(),
                    0,
                    &peer,
                    &e.to_string(),
                );
                break;
            }
        }
        framer = ErtiFramer::new(erti.limits);
    }
}

async fn transform_connection(erti: Arc<Erti>, mut stream: TcpStream, peer: SocketAddr) {
    let idle = std::time::Duration::from_secs_f64(erti.cfg.idle_timeout_s);
    let whole = std::time::Duration::from_secs_f64(erti.cfg.message_timeout_s);
    loop {
        let mut req = [0u8; REQUEST_SIZE];
        // First byte under the idle timeout, the rest under the message timeout.
        match tokio::time::timeout(idle, stream.read(&mut req[..1])).await {
            Ok(Ok(1)) => {}
            Ok(Ok(_)) => return,
            Ok(Err(_)) | Err(_) => return,
        }
        match tokio::time::timeout(whole, stream.read_exact(&mut req[1..])).await {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => {
                let s = erti.current_session();
                reject(
                    &erti.app,
                    PROTOCOL,
                    "truncated",
                    s.as_deref(),
                    0,
                    &peer,
                    &format!("transform request cut off: {e}"),
                );
                return;
            }
            Err(_) => {
                let s = erti.current_session();
                reject(
                    &erti.app,
                    PROTOCOL,
                    "timeout",
                    s.as_deref(),
                    0,
                    &peer,
                    "transform request incomplete (slow sender)",
                );
                return;
            }
        }
        let request = parse_request(&req);
        let (reply, session, index) = erti.answer(&request);
        if let TransformRequest::Other(_) = request {
            reject(
                &erti.app,
                PROTOCOL,
                "request",
                session.as_deref(),
                0,
                &peer,
                &reply.text(),
            );
        }
        let wire = reply.to_wire();
        if let Some(s) = &session {
            let asked = String::from_utf8_lossy(&req).into_owned();
            record_exchange(s, PROTOCOL, &asked, &reply.text(), index);
        }
        if stream.write_all(&wire).await.is_err() {
            return;
        }
    }
}

/// Accepts on both ports until `stop` turns true; then ends every connection.
pub async fn run(
    erti: Arc<Erti>,
    images: TcpListener,
    transforms: TcpListener,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let image_slots = Arc::new(Semaphore::new(erti.cfg.max_connections));
    let transform_slots = Arc::new(Semaphore::new(erti.cfg.max_connections));
    let mut connections = JoinSet::new();
    loop {
        tokio::select! {
            _ = stop.wait_for(|s| *s) => break,
            accepted = images.accept() => {
                let Ok((stream, peer)) = accepted else { continue };
                let Some(permit) = connection_permit(&image_slots) else {
                    reject(&erti.app, PROTOCOL, "connections", None, 0, &peer, "too many image connections");
                    continue;
                };
                let e = erti.clone();
                connections.spawn(async move {
                    image_connection(e, stream, peer).await;
                    drop(permit);
                });
            }
            accepted = transforms.accept() => {
                let Ok((stream, peer)) = accepted else { continue };
                let Some(permit) = connection_permit(&transform_slots) else {
                    reject(&erti.app, PROTOCOL, "connections", None, 0, &peer, "too many transform connections");
                    continue;
                };
                let e = erti.clone();
                connections.spawn(async move {
                    transform_connection(e, stream, peer).await;
                    drop(permit);
                });
            }
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
        }
    }
    connections.shutdown().await;
}
