//! The simulated scanner over the scanner bridges, behind the same
//! [`PoseLink`] as gRPC so that `run_scan` scores every protocol alike:
//! [`ErtiLink`] pushes images to the ERTI image port and pings the transform
//! port; [`MrdLink`] is one MRD connection per session. The bridge clients
//! (`bridge_client`) are blocking std sockets: every call on them runs in
//! `spawn_blocking`, never on a runtime thread.
//!
//! Neither protocol carries a stack plan. The plan reaches the server either
//! through a gRPC `StartSession` on a "planning console" that the bridge then
//! claims (`plan = "session"` in the server's `[erti]`/`[mrd]` section), or
//! from the server's own `[erti.stack]`/`[mrd.stack]` (`plan = "config"`).

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use e3pose_core::geometry::Orientation;
use e3pose_core::{Plane, StackPlan, Volume};
use e3pose_proto::v1;

use crate::bridge_client::erti::{ErtiClient, ErtiOptions, PingReply};
use crate::bridge_client::mrd::{MrdClient, MrdReply, ServerMessage};
use crate::bridge_client::{BridgeClientError, SliceFrame};
use crate::link::{Closed, GrpcLink, GrpcTarget, LinkError, PoseLink};
use e3pose_proto::convert::{NavigatorLimits, plane_from_wire, plane_to_wire, pose_to_wire, vec3};

/// Where a bridge session's stack plan comes from.
#[derive(Debug, Clone)]
pub enum BridgePlan {
    /// A gRPC `StartSession` at this address carries the plan; the bridge
    /// claims that session (server: `plan = "session"`).
    Session(GrpcTarget),
    /// The server's configured stack (server: `plan = "config"`), which
    /// must equal the scan's plan.
    Config,
}

/// Resolves `host:port` without blocking a runtime thread.
pub async fn resolve(addr: &str) -> Result<SocketAddr, LinkError> {
    let connect = |reason: String| LinkError::Connect {
        addr: addr.to_string(),
        reason,
    };
    tokio::net::lookup_host(addr)
        .await
        .map_err(|e| connect(e.to_string()))?
        .next()
        .ok_or_else(|| connect("the name resolves to no address".into()))
}

async fn off_runtime<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, LinkError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| LinkError::Task(e.to_string()))
}

/// Runs one blocking call on a bridge client off the runtime; the client
/// travels to the blocking thread and back.
async fn blocking<C, T>(
    slot: &mut Option<C>,
    f: impl FnOnce(&mut C) -> T + Send + 'static,
) -> Result<T, LinkError>
where
    C: Send + 'static,
    T: Send + 'static,
{
    let mut client = slot.take().ok_or(LinkError::NoSession)?;
    let (client, out) = off_runtime(move || {
        let out = f(&mut client);
        (client, out)
    })
    .await?;
    *slot = Some(client);
    Ok(out)
}

/// A socket read that ran past its timeout, else the bridge error.
fn bridge_error(
    protocol: &'static str,
    index: u32,
    timeout: Duration,
    e: BridgeClientError,
) -> LinkError {
    match &e {
        BridgeClientError::Io(io)
            if matches!(
                io.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) =>
        {
            LinkError::Timeout {
                index,
                seconds: timeout.as_secs_f64(),
            }
        }
        BridgeClientError::Timeout(d) => LinkError::Timeout {
            index,
            seconds: d.as_secs_f64(),
        },
        _ => LinkError::Bridge {
            protocol,
            source: e,
        },
    }
}

/// The scan's stack plan (head frame) from the request that opens a session.
fn plan_from_request(
    protocol: &'static str,
    request: &v1::StartSessionRequest,
) -> Result<Vec<Plane>, LinkError> {
    let bad = |reason: String| LinkError::Protocol { protocol, reason };
    let plan = request
        .plan
        .as_ref()
        .ok_or_else(|| bad("the session has no stack plan".into()))?;
    let Some(v1::stack_plan::Kind::Parallel(p)) = &plan.kind else {
        return Err(bad("only parallel stack plans can be checked".into()));
    };
    let orientation = match v1::SliceOrientation::try_from(p.orientation) {
        Ok(v1::SliceOrientation::Sagittal) => Orientation::Sagittal,
        Ok(v1::SliceOrientation::Coronal) => Orientation::Coronal,
        Ok(v1::SliceOrientation::Axial) => Orientation::Axial,
        _ => return Err(bad(format!("unknown slice orientation {}", p.orientation))),
    };
    StackPlan::parallel(
        orientation,
        p.slices as usize,
        plan.thickness_mm,
        plan.spacing_mm,
    )
    .map(|s| s.slices)
    .map_err(|e| bad(e.to_string()))
}

/// The head-frame plan as the server understood it (StartSession's answer).
fn planned_slices(
    protocol: &'static str,
    opened: &v1::StartSessionResponse,
) -> Result<Vec<Plane>, LinkError> {
    opened
        .planned_slices
        .iter()
        .map(|p| plane_from_wire(p, "planned_slices"))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| LinkError::Protocol {
            protocol,
            reason: e.to_string(),
        })
}

fn frame_plane(protocol: &'static str, frame: &SliceFrame) -> Result<Plane, LinkError> {
    Plane::from_directions(frame.centre().into(), frame.read(), frame.phase()).map_err(|e| {
        LinkError::Protocol {
            protocol,
            reason: format!("the slice frame is not a rotation ({e})"),
        }
    })
}

/// How an [`ErtiLink`] pushes and polls.
#[derive(Debug, Clone, Copy)]
pub struct ErtiLinkOptions {
    pub wire: ErtiOptions,
    /// Time between pings while waiting for a matrix.
    pub poll: Duration,
    /// "none" this long after sending, with no "busy" seen, means the
    /// navigator was answered without a matrix (the protocol cannot say it
    /// outright: "none" also means "image not read yet").
    pub settle: Duration,
    /// Longest wait for one answer; also the sockets' timeout.
    pub timeout: Duration,
}

impl Default for ErtiLinkOptions {
    fn default() -> Self {
        Self {
            wire: ErtiOptions {
                pre_header: true,
                mosaic: false,
            },
            poll: Duration::from_millis(10),
            settle: Duration::from_secs(2),
            timeout: Duration::from_secs(60),
        }
    }
}

/// What the pings after one image brought.
#[derive(Debug)]
enum PingOutcome {
    Frame { frame: SliceFrame, pings: usize },
    NoMatrix { pings: usize, busy: usize },
}

fn erti_exchange(
    c: &mut ErtiClient,
    volume: &Volume,
    o: ErtiLinkOptions,
) -> Result<PingOutcome, BridgeClientError> {
    c.send(volume)?;
    let sent = Instant::now();
    let (mut pings, mut busy) = (0, 0);
    loop {
        pings += 1;
        match c.ping()? {
            PingReply::Frame(frame) => return Ok(PingOutcome::Frame { frame, pings }),
            PingReply::State(_) => busy += 1,
            // After "busy", "none" is final: the server answered without a matrix.
            PingReply::None if busy > 0 || sent.elapsed() >= o.settle => {
                return Ok(PingOutcome::NoMatrix { pings, busy });
            }
            PingReply::None => {}
        }
        if sent.elapsed() > o.timeout {
            return Err(BridgeClientError::Timeout(o.timeout));
        }
        std::thread::sleep(o.poll);
    }
}

/// The ERTI protocol as a scanner speaks it: the ICE program pushes each
/// navigator to the image port, the sequence pings the transform port until
/// the slice frame P̃ comes back. The plan comes from a gRPC planning
/// session (see docs/server.md, "Scanner bridges": ERTI carries no plan and no session end).
///
/// From P̃ alone the link derives what it honestly can: the plane, and the
/// pose T = P̃·P⁻¹ with the planned slice P of that index (exact: the
/// server sent P̃ = T·P). There is no server status (the status is the
/// ping outcome), no next FOV centre (the FOV stays where it was) and no
/// server timings.
#[derive(Debug)]
pub struct ErtiLink {
    images: SocketAddr,
    transforms: SocketAddr,
    console: GrpcLink,
    options: ErtiLinkOptions,
    client: Option<ErtiClient>,
    planned: Vec<Plane>,
    session_id: String,
    sent: u32,
    stray: Vec<v1::Prescription>,
}

const ERTI: &str = "erti";
const MRD: &str = "mrd";

impl ErtiLink {
    /// `images`, `transforms`: the bridge ports; `grpc`: the server's gRPC
    /// address for the planning session.
    pub async fn connect(
        images: &str,
        transforms: &str,
        grpc: impl Into<GrpcTarget>,
        options: ErtiLinkOptions,
    ) -> Result<ErtiLink, LinkError> {
        Ok(ErtiLink {
            images: resolve(images).await?,
            transforms: resolve(transforms).await?,
            console: GrpcLink::connect(grpc, options.timeout).await?,
            options,
            client: None,
            planned: Vec::new(),
            session_id: String::new(),
            sent: 0,
            stray: Vec::new(),
        })
    }

    fn prescription(
        &self,
        index: u32,
        frame: &SliceFrame,
        reason: String,
    ) -> Result<v1::Prescription, LinkError> {
        let planned = self
            .planned
            .get(index as usize % self.planned.len().max(1))
            .ok_or_else(|| LinkError::Protocol {
                protocol: ERTI,
                reason: "no planned slices".into(),
            })?;
        let plane = frame_plane(ERTI, frame)?;
        let pose = plane.frame.compose(&planned.frame.inverse());
        Ok(v1::Prescription {
            session_id: self.session_id.clone(),
            index,
            status: v1::Status::Unspecified as i32,
            reason,
            pose: Some(pose_to_wire(&pose)),
            next_plane: Some(plane_to_wire(&plane)),
            ..Default::default()
        })
    }
}

impl PoseLink for ErtiLink {
    async fn open(
        &mut self,
        request: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        let opened = self.console.open(request).await?;
        self.planned = planned_slices(ERTI, &opened)?;
        self.session_id = opened.session_id.clone();
        // One series per session; seriesUID is at most 63 characters.
        let uid: String = format!("e3pose-sim.{}", opened.session_id)
            .chars()
            .take(63)
            .collect();
        let (images, transforms, o) = (self.images, self.transforms, self.options);
        let client =
            off_runtime(move || ErtiClient::connect(images, transforms, &uid, o.wire, o.timeout))
                .await?
                .map_err(|e| LinkError::Connect {
                    addr: format!("{images} / {transforms}"),
                    reason: e.to_string(),
                })?;
        self.client = Some(client);
        self.sent = 0;
        Ok(opened)
    }

    async fn exchange(&mut self, navigator: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        let index = navigator.index;
        let volume =
            e3pose_proto::convert::navigator_volume(&navigator, NavigatorLimits::UNBOUNDED)
                .map_err(|e| LinkError::Protocol {
                    protocol: ERTI,
                    reason: e.to_string(),
                })?;
        let o = self.options;
        let outcome = blocking(&mut self.client, move |c| erti_exchange(c, &volume, o))
            .await?
            .map_err(|e| bridge_error(ERTI, index, o.timeout, e))?;
        self.sent += 1;
        match outcome {
            PingOutcome::Frame { frame, pings } => {
                self.prescription(index, &frame, format!("matrix on ping {pings}"))
            }
            PingOutcome::NoMatrix { pings, busy } => Ok(v1::Prescription {
                session_id: self.session_id.clone(),
                index,
                status: v1::Status::Unspecified as i32,
                reason: format!(
                    "\"none\" on ping {pings} ({busy} busy): the server gave no matrix"
                ),
                ..Default::default()
            }),
        }
    }

    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        std::mem::take(&mut self.stray)
    }

    fn carries_status(&self) -> bool {
        false
    }

    async fn close(&mut self) -> Result<Closed, LinkError> {
        let mut extra_replies = std::mem::take(&mut self.stray);
        // A matrix still waiting now would answer no navigator of ours.
        if self.client.is_some() {
            let last = blocking(&mut self.client, |c| c.ping())
                .await?
                .map_err(|e| bridge_error(ERTI, self.sent, self.options.timeout, e))?;
            if let PingReply::Frame(f) = last {
                extra_replies.push(self.prescription(self.sent, &f, "unasked matrix".into())?);
            }
        }
        self.client = None;
        let closed = self.console.close().await?;
        if closed.end.navigators != self.sent {
            return Err(LinkError::Protocol {
                protocol: ERTI,
                reason: format!(
                    "the planning session {} got {} of the {} navigators sent: \
                     the server's [erti] section needs plan = \"session\"",
                    self.session_id, closed.end.navigators, self.sent
                ),
            });
        }
        extra_replies.extend(closed.extra_replies);
        Ok(Closed {
            end: closed.end,
            extra_replies,
            session_id: None,
        })
    }
}

/// The MRD protocol as a FIRE client speaks it: one connection is one
/// session; each navigator goes as an IMAGE and the TEXT JSON reply maps to
/// a full prescription (status, pose, plane, next FOV centre; no timings).
#[derive(Debug)]
pub struct MrdLink {
    addr: SocketAddr,
    plan: BridgePlan,
    console: Option<GrpcLink>,
    timeout: Duration,
    client: Option<MrdClient>,
    planned: Vec<Plane>,
    session_id: Option<String>,
    sent: u32,
    answered: u32,
    stray: Vec<v1::Prescription>,
}

fn status_from_text(s: &str) -> Result<v1::Status, LinkError> {
    Ok(match s {
        "OK" => v1::Status::Ok,
        "LOW_CONFIDENCE" => v1::Status::LowConfidence,
        "FALLBACK" => v1::Status::Fallback,
        "ERROR" => v1::Status::Error,
        other => {
            return Err(LinkError::Protocol {
                protocol: MRD,
                reason: format!("unknown status {other:?}"),
            });
        }
    })
}

fn mrd_prescription(r: &MrdReply) -> Result<v1::Prescription, LinkError> {
    let plane = r.frame.as_ref().map(|f| frame_plane(MRD, f)).transpose()?;
    Ok(v1::Prescription {
        session_id: r.session_id.clone(),
        index: r.index.unwrap_or(u32::MAX),
        status: status_from_text(&r.status)? as i32,
        reason: r.reason.clone(),
        pose: r.pose.as_ref().map(pose_to_wire),
        next_plane: plane.as_ref().map(plane_to_wire),
        next_fov_centre: r.fov_centre.map(|c| vec3(&c.coords)),
        ..Default::default()
    })
}

impl MrdLink {
    pub async fn connect(
        addr: &str,
        plan: BridgePlan,
        timeout: Duration,
    ) -> Result<MrdLink, LinkError> {
        let console = match &plan {
            BridgePlan::Session(grpc) => Some(GrpcLink::connect(grpc, timeout).await?),
            BridgePlan::Config => None,
        };
        Ok(MrdLink {
            addr: resolve(addr).await?,
            plan,
            console,
            timeout,
            client: None,
            planned: Vec::new(),
            session_id: None,
            sent: 0,
            answered: 0,
            stray: Vec::new(),
        })
    }

    /// The server must have used the scan's plan: P = T⁻¹·P̃ is the planned slice.
    fn check_plan(&self, index: u32, reply: &MrdReply) -> Result<(), LinkError> {
        let (Some(pose), Some(frame)) = (&reply.pose, &reply.frame) else {
            return Ok(());
        };
        let Some(want) = self.planned.get(index as usize) else {
            return Err(LinkError::Protocol {
                protocol: MRD,
                reason: format!("navigator {index} is beyond the plan"),
            });
        };
        let used = pose.inverse().compose(&frame_plane(MRD, frame)?.frame);
        let turn = e3pose_core::metrics::rotation_error(&used.rotation, &want.frame.rotation);
        let shift = (used.translation - want.frame.translation).norm();
        if turn > 1e-6 || shift > 1e-6 {
            return Err(LinkError::Protocol {
                protocol: MRD,
                reason: format!(
                    "the server prescribed slice {index} from another stack plan \
                     ({:.2}° and {shift:.2} mm from the scan's): set [mrd.stack] to the \
                     scan's plan, or use plan = \"session\"",
                    turn.to_degrees()
                ),
            });
        }
        Ok(())
    }
}

fn read_reply(c: &mut MrdClient) -> Result<Option<MrdReply>, BridgeClientError> {
    match c.read_message()? {
        ServerMessage::Text(t) => crate::bridge_client::mrd::parse_reply(&t).map(Some),
        ServerMessage::Close => Ok(None),
    }
}

impl PoseLink for MrdLink {
    async fn open(
        &mut self,
        request: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        let opened = match self.console.as_mut() {
            Some(console) => {
                let opened = console.open(request).await?;
                self.planned = planned_slices(MRD, &opened)?;
                self.session_id = Some(opened.session_id.clone());
                opened
            }
            None => {
                self.planned = plan_from_request(MRD, &request)?;
                // The server names the session in its first reply.
                v1::StartSessionResponse::default()
            }
        };
        let (addr, timeout) = (self.addr, self.timeout);
        let client = off_runtime(move || MrdClient::connect(addr, timeout))
            .await?
            .map_err(|e| LinkError::Connect {
                addr: addr.to_string(),
                reason: e.to_string(),
            })?;
        self.client = Some(client);
        Ok(opened)
    }

    async fn exchange(&mut self, navigator: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        let index = navigator.index;
        let volume =
            e3pose_proto::convert::navigator_volume(&navigator, NavigatorLimits::UNBOUNDED)
                .map_err(|e| LinkError::Protocol {
                    protocol: MRD,
                    reason: e.to_string(),
                })?;
        // Replies are matched by image_index; others read meanwhile are stray.
        let (mine, others) = blocking(&mut self.client, move |c| {
            let sent = c.send(&volume)?;
            let mut others = Vec::new();
            loop {
                match read_reply(c)? {
                    Some(r) if r.image_index == Some(sent) => return Ok((Some(r), others)),
                    Some(r) => others.push(r),
                    None => return Ok((None, others)),
                }
            }
        })
        .await?
        .map_err(|e| bridge_error(MRD, index, self.timeout, e))?;
        self.sent += 1;
        for r in &others {
            self.stray.push(mrd_prescription(r)?);
        }
        let Some(reply) = mine else {
            self.client = None;
            return Err(LinkError::StreamClosed(index));
        };
        self.answered += 1;
        match &self.session_id {
            Some(id) if *id != reply.session_id => {
                return Err(LinkError::Protocol {
                    protocol: MRD,
                    reason: format!(
                        "answered for session {:?}, not {id:?}{}",
                        reply.session_id,
                        if matches!(self.plan, BridgePlan::Config) {
                            ""
                        } else {
                            ": the server's [mrd] section needs plan = \"session\""
                        }
                    ),
                });
            }
            Some(_) => {}
            None => self.session_id = Some(reply.session_id.clone()),
        }
        if reply.index != Some(index) {
            return Err(LinkError::Protocol {
                protocol: MRD,
                reason: format!(
                    "navigator {index} was answered as slice {:?}: the server's stack \
                     plan has another number of slices",
                    reply.index
                ),
            });
        }
        self.check_plan(index, &reply)?;
        mrd_prescription(&reply)
    }

    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        std::mem::take(&mut self.stray)
    }

    async fn close(&mut self) -> Result<Closed, LinkError> {
        let mut extra_replies = std::mem::take(&mut self.stray);
        if self.client.is_some() {
            let rest = blocking(&mut self.client, |c| c.close())
                .await?
                .map_err(|e| bridge_error(MRD, self.sent, self.timeout, e))?;
            self.client = None;
            for r in &rest {
                extra_replies.push(mrd_prescription(r)?);
            }
        }
        let session_id = self.session_id.clone();
        let end = match self.console.as_mut() {
            Some(console) => {
                let closed = console.close().await?;
                extra_replies.extend(closed.extra_replies);
                closed.end
            }
            // The bridge owned the session and ended it at CLOSE; what it
            // counted is in its recording, the client's own count is here.
            None => v1::EndSessionResponse {
                navigators: self.sent,
                prescriptions: self.answered,
                recording: String::new(),
                reacquisition: None,
            },
        };
        Ok(Closed {
            end,
            extra_replies,
            session_id: match self.plan {
                BridgePlan::Config => session_id,
                BridgePlan::Session(_) => None,
            },
        })
    }
}
