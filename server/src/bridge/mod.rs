//! Scanner bridges: existing scanner-side software speaks its own wire
//! protocols, and these adapters speak them natively. Each protocol has a
//! sans-I/O codec (pure byte parsing: [`erti`], [`mrd`]) and a tokio
//! listener (`erti_net`, `mrd_net`). A decoded image becomes an ordinary
//! `e3pose.v1.Navigator` and goes through the same session, worker pool,
//! safety rules and MCAP recorder as a gRPC one: there is one inference path.

pub mod erti;
pub mod erti_net;
pub mod mrd;
pub mod mrd_net;

use std::sync::Arc;
use std::time::Duration;

use e3pose_proto::v1;
use thiserror::Error;
use tokio::io::{AsyncRead, AsyncReadExt};
use tokio::time::Instant;

use crate::app::{App, OpenError};
use crate::config::{BridgeTimeouts, PlanSource, StackConfig};
use crate::recorder::unix_now_ns;
use crate::session::Session;
use e3pose_engine::prescription::Reply;
use e3pose_proto::convert::stack_plan_from_wire;

/// A sans-I/O framer: says how many bytes it needs, takes exactly those.
pub trait Framer {
    type Message;
    type Error: std::error::Error;
    fn wanted(&self) -> usize;
    fn advance(&mut self, bytes: &[u8]) -> Result<Option<Self::Message>, Self::Error>;
}

impl Framer for erti::ErtiFramer {
    type Message = erti::ErtiImage;
    type Error = erti::ErtiError;
    fn wanted(&self) -> usize {
        erti::ErtiFramer::wanted(self)
    }
    fn advance(&mut self, bytes: &[u8]) -> Result<Option<Self::Message>, Self::Error> {
        erti::ErtiFramer::advance(self, bytes)
    }
}

impl Framer for mrd::MrdFramer {
    type Message = mrd::MrdMessage;
    type Error = mrd::MrdFrameError;
    fn wanted(&self) -> usize {
        mrd::MrdFramer::wanted(self)
    }
    fn advance(&mut self, bytes: &[u8]) -> Result<Option<Self::Message>, Self::Error> {
        mrd::MrdFramer::advance(self, bytes)
    }
}

/// Why reading the next message stopped.
#[derive(Debug, Error)]
pub enum ReadError<E: std::error::Error> {
    #[error("no message for {0:?}; connection closed as idle")]
    Idle(Duration),
    #[error("message incomplete after {0:?} (slow sender); connection closed")]
    TooSlow(Duration),
    #[error("peer disconnected mid-message ({got} of {wanted} bytes of a part)")]
    Truncated { got: usize, wanted: usize },
    #[error("read failed: {0}")]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Frame(E),
}

impl<E: std::error::Error> ReadError<E> {
    /// Short label for the errors metric.
    pub fn kind(&self) -> &'static str {
        match self {
            ReadError::Idle(_) => "idle",
            ReadError::TooSlow(_) => "timeout",
            ReadError::Truncated { .. } => "truncated",
            ReadError::Io(_) => "io",
            ReadError::Frame(_) => "frame",
        }
    }
}

/// Reads one whole message. `Ok(None)`: the peer closed between messages.
/// The idle timeout runs until a message's first byte; from then on the
/// whole message must arrive within the message timeout (a slow-loris
/// sender cannot hold a connection by trickling bytes). Memory grows with
/// the bytes that actually arrive, not with what a header announces.
pub async fn read_message<F: Framer>(
    stream: &mut (impl AsyncRead + Unpin),
    framer: &mut F,
    buf: &mut Vec<u8>,
    timeouts: &BridgeTimeouts,
) -> Result<Option<F::Message>, ReadError<F::Error>> {
    const STEP: usize = 256 << 10;
    let idle = Duration::from_secs_f64(timeouts.idle_timeout_s);
    let whole = Duration::from_secs_f64(timeouts.message_timeout_s);
    let mut deadline: Option<Instant> = None;
    loop {
        let wanted = framer.wanted();
        buf.clear();
        while buf.len() < wanted {
            let old = buf.len();
            let step = (wanted - old).min(STEP);
            buf.resize(old + step, 0);
            let limit = deadline.unwrap_or_else(|| Instant::now() + idle);
            let read = tokio::time::timeout_at(limit, stream.read(&mut buf[old..])).await;
            match read {
                Err(_) => {
                    return Err(match deadline {
                        None => ReadError::Idle(idle),
                        Some(_) => ReadError::TooSlow(whole),
                    });
                }
                Ok(Ok(0)) => {
                    return match deadline {
                        None => Ok(None),
                        Some(_) => Err(ReadError::Truncated { got: old, wanted }),
                    };
                }
                Ok(Ok(n)) => {
                    buf.truncate(old + n);
                    if deadline.is_none() {
                        deadline = Some(Instant::now() + whole);
                    }
                }
                Ok(Err(e)) => return Err(ReadError::Io(e)),
            }
        }
        if let Some(m) = framer.advance(&buf[..wanted]).map_err(ReadError::Frame)? {
            return Ok(Some(m));
        }
    }
}

/// Why a bridge could not get a session.
#[derive(Debug, Error)]
pub enum AttachError {
    #[error("no open session to attach to: start one with StartSession (plan = \"session\")")]
    NoSession,
    #[error("stack plan: {0}")]
    Plan(String),
    #[error(transparent)]
    Open(#[from] OpenError),
}

/// A session for a new series / connection: either a fresh one with the
/// configured stack plan (owned by the bridge, closed by it), or the newest
/// unclaimed gRPC session (owned by its gRPC client).
pub async fn attach_session(
    app: &App,
    source: PlanSource,
    stack: &StackConfig,
    client_name: String,
) -> Result<(Arc<Session>, bool), AttachError> {
    match source {
        PlanSource::Session => app
            .sessions
            .claim_newest()
            .map(|s| (s, false))
            .ok_or(AttachError::NoSession),
        PlanSource::Config => {
            let wire = stack
                .to_wire()
                .map_err(|e| AttachError::Plan(e.to_string()))?;
            let plan = stack_plan_from_wire(&wire).map_err(|e| AttachError::Plan(e.to_string()))?;
            let req = v1::StartSessionRequest {
                client_name,
                plan: Some(wire),
                ..Default::default()
            };
            Ok((app.open_session(req, plan, true).await?, true))
        }
    }
}

/// Logs, counts and (when a session is known) records a refused message.
pub fn reject(
    app: &App,
    protocol: &'static str,
    kind: &'static str,
    session: Option<&Session>,
    index: u32,
    peer: &std::net::SocketAddr,
    reason: &str,
) {
    app.observers
        .metrics
        .bridge_errors
        .with_label_values(&[protocol, kind])
        .inc();
    tracing::warn!(protocol, kind, %peer, session = session.map(|s| s.id.as_str()).unwrap_or("-"), %reason, "bridge message refused");
    if let Some(s) = session {
        s.note_invalid();
        s.record(|r| {
            r.error(&v1::RecordedError {
                session_id: s.id.clone(),
                index,
                code: format!("{protocol}:{kind}"),
                reason: reason.to_string(),
                unix_s: unix_now_ns() as f64 * 1e-9,
            })
        });
    }
}

/// Records a non-navigator exchange (`/bridge`).
pub fn record_exchange(
    session: &Session,
    protocol: &str,
    request: &str,
    reply: &str,
    index: Option<u32>,
) {
    session.record(|r| {
        r.bridge(&v1::BridgeExchange {
            session_id: session.id.clone(),
            protocol: protocol.into(),
            request: request.into(),
            reply: reply.into(),
            index,
            unix_s: unix_now_ns() as f64 * 1e-9,
        })
    });
}

/// The prescribed slice frame of a reply as a row-major 4×4 (columns read,
/// phase, normal, centre; LPS mm), if the reply has one.
pub fn plane_matrix(reply: &Reply) -> Option<[f64; 16]> {
    let p = &reply.followed.as_ref()?.next_plane;
    let (o, r, ph, n) = (p.origin(), p.read(), p.phase(), p.normal());
    Some([
        r.x, ph.x, n.x, o.x, //
        r.y, ph.y, n.y, o.y, //
        r.z, ph.z, n.z, o.z, //
        0.0, 0.0, 0.0, 1.0,
    ])
}

/// Accept-loop helper: a permit per open connection, or None when full.
pub fn connection_permit(
    limit: &Arc<tokio::sync::Semaphore>,
) -> Option<tokio::sync::OwnedSemaphorePermit> {
    limit.clone().try_acquire_owned().ok()
}
