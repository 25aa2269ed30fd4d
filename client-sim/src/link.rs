//! How the simulated scanner reaches a pose server: a [`PoseLink`] opens a
//! session, trades one navigator for one prescription, and closes. The
//! native gRPC API is [`GrpcLink`] (the bidirectional `Stream`); the scanner
//! bridges are [`crate::bridge_link::ErtiLink`] and
//! [`crate::bridge_link::MrdLink`], behind the same trait.

use std::future::Future;
use std::path::Path;
use std::time::Duration;

use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient;
use thiserror::Error;
use tokio::sync::mpsc;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

#[derive(Debug, Error)]
pub enum LinkError {
    #[error("cannot connect to {addr}: {reason}")]
    Connect { addr: String, reason: String },
    #[error("{call} failed: {status}")]
    Call {
        call: &'static str,
        status: Box<tonic::Status>,
    },
    #[error("the server closed the stream before answering navigator {0}")]
    StreamClosed(u32),
    #[error("no open session (call open first)")]
    NoSession,
    #[error("no reply to navigator {index} within {seconds} s")]
    Timeout { index: u32, seconds: f64 },
    #[error("{protocol} bridge: {source}")]
    Bridge {
        protocol: &'static str,
        #[source]
        source: crate::bridge_client::BridgeClientError,
    },
    #[error("{protocol} bridge: {reason}")]
    Protocol {
        protocol: &'static str,
        reason: String,
    },
    #[error("bridge I/O thread failed: {0}")]
    Task(String),
}

/// What a client needs to reach a secured server (the server's `[auth]` and
/// `[tls]` sections): the bearer token, and the CA that signed the server's
/// certificate. The default is a plaintext, token-less connection.
#[derive(Clone, Default)]
pub struct ClientSecurity {
    token: Option<MetadataValue<Ascii>>,
    tls: Option<ClientTls>,
}

#[derive(Clone)]
struct ClientTls {
    ca_pem: Vec<u8>,
    domain: Option<String>,
}

impl std::fmt::Debug for ClientSecurity {
    // The token is a credential: never printed.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientSecurity")
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("tls", &self.tls.as_ref().map(|t| &t.domain))
            .finish()
    }
}

/// A token or CA file that cannot be used, with the file and the reason.
#[derive(Debug, Error)]
pub enum SecurityError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("the token {0} (it is sent as an HTTP/2 header value)")]
    BadToken(&'static str),
    #[error("{path} holds no PEM certificate")]
    NotPem { path: String },
}

impl ClientSecurity {
    /// The bearer token, trimmed of surrounding whitespace (as the server reads its file).
    pub fn with_token(mut self, token: &str) -> Result<Self, SecurityError> {
        let token = token.trim();
        if token.is_empty() {
            return Err(SecurityError::BadToken("is empty"));
        }
        if !token.chars().all(|c| c.is_ascii_graphic()) {
            return Err(SecurityError::BadToken(
                "must be printable ASCII without spaces",
            ));
        }
        let value = format!("Bearer {token}")
            .parse()
            .map_err(|_| SecurityError::BadToken("is not a valid header value"))?;
        self.token = Some(value);
        Ok(self)
    }

    pub fn with_token_file(self, path: &Path) -> Result<Self, SecurityError> {
        let text = std::fs::read_to_string(path).map_err(|source| SecurityError::Read {
            path: path.display().to_string(),
            source,
        })?;
        self.with_token(&text)
    }

    /// TLS, trusting the CA certificate(s) in the PEM file `ca_file`; the
    /// server's name is checked against `domain`, else the address's host.
    pub fn with_tls_ca_file(
        mut self,
        ca_file: &Path,
        domain: Option<String>,
    ) -> Result<Self, SecurityError> {
        let ca_pem = std::fs::read(ca_file).map_err(|source| SecurityError::Read {
            path: ca_file.display().to_string(),
            source,
        })?;
        if !String::from_utf8_lossy(&ca_pem).contains("-----BEGIN CERTIFICATE-----") {
            return Err(SecurityError::NotPem {
                path: ca_file.display().to_string(),
            });
        }
        self.tls = Some(ClientTls { ca_pem, domain });
        Ok(self)
    }

    pub fn uses_tls(&self) -> bool {
        self.tls.is_some()
    }
}

/// A server's gRPC address and how to reach it securely. Plain strings
/// convert into a plaintext, token-less target.
#[derive(Debug, Clone)]
pub struct GrpcTarget {
    pub addr: String,
    pub security: ClientSecurity,
}

impl GrpcTarget {
    pub fn new(addr: impl Into<String>, security: ClientSecurity) -> Self {
        GrpcTarget {
            addr: addr.into(),
            security,
        }
    }
}

impl From<&str> for GrpcTarget {
    fn from(addr: &str) -> Self {
        GrpcTarget::new(addr, ClientSecurity::default())
    }
}

impl From<&String> for GrpcTarget {
    fn from(addr: &String) -> Self {
        GrpcTarget::new(addr.as_str(), ClientSecurity::default())
    }
}

impl From<&GrpcTarget> for GrpcTarget {
    fn from(t: &GrpcTarget) -> Self {
        t.clone()
    }
}

/// Adds `authorization: Bearer …` to every call when a token is set.
#[derive(Clone)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl std::fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "BearerToken(<redacted>)"
        } else {
            "BearerToken(none)"
        })
    }
}

impl Interceptor for BearerToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

/// The wire protocol a link speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    Grpc,
    /// MURFI/"ERTI" images and "ping" transform pulls.
    Erti,
    /// MRD (ISMRMRD) streaming, as FIRE clients speak it.
    Mrd,
}

impl Protocol {
    pub fn name(self) -> &'static str {
        match self {
            Protocol::Grpc => "grpc",
            Protocol::Erti => "erti",
            Protocol::Mrd => "mrd",
        }
    }
}

impl std::str::FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "grpc" => Ok(Protocol::Grpc),
            "erti" => Ok(Protocol::Erti),
            "mrd" => Ok(Protocol::Mrd),
            other => Err(format!("unknown protocol {other:?} (grpc, erti, mrd)")),
        }
    }
}

/// What closing a session reports.
#[derive(Debug, Clone, Default)]
pub struct Closed {
    pub end: v1::EndSessionResponse,
    /// Replies that arrived after the last navigator was answered (the
    /// server must send none: exactly one reply per navigator).
    pub extra_replies: Vec<v1::Prescription>,
    /// The server's name for the session, when the link learnt it only
    /// from the replies (an MRD connection on the server's own plan).
    pub session_id: Option<String>,
}

/// One scanner's connection to a pose server.
pub trait PoseLink: Send {
    fn open(
        &mut self,
        request: v1::StartSessionRequest,
    ) -> impl Future<Output = Result<v1::StartSessionResponse, LinkError>> + Send;

    /// Sends one navigator and waits for the reply to it.
    fn exchange(
        &mut self,
        navigator: v1::Navigator,
    ) -> impl Future<Output = Result<v1::Prescription, LinkError>> + Send;

    /// Replies read while waiting that answered another navigator (a
    /// late reply after a timeout, or a stray one); taken once.
    fn take_stray(&mut self) -> Vec<v1::Prescription>;

    /// Whether replies carry the server's status (OK, FALLBACK, ...). ERTI
    /// answers carry only a slice frame or "none".
    fn carries_status(&self) -> bool {
        true
    }

    /// The server's coverage and re-acquisition list for the open session;
    /// `None` where the link has no such call (the scanner bridges).
    fn reacquisition(
        &mut self,
        _count: u32,
        _last_slice: Option<v1::Plane>,
    ) -> impl Future<Output = Result<Option<v1::ReacquisitionList>, LinkError>> + Send {
        async { Ok(None) }
    }

    fn close(&mut self) -> impl Future<Output = Result<Closed, LinkError>> + Send;
}

/// The native API: `StartSession`, then navigators on one `Stream`, then `EndSession`.
#[derive(Debug)]
pub struct GrpcLink {
    client: PoseFeedbackClient<InterceptedService<Channel, BearerToken>>,
    session: Option<String>,
    stream: Option<(
        mpsc::Sender<v1::Navigator>,
        tonic::Streaming<v1::Prescription>,
    )>,
    stray: Vec<v1::Prescription>,
    timeout: Duration,
}

/// Navigators are about 1 MiB (54×54×20 float32); leave room for finer ones.
const MAX_MESSAGE: usize = 256 << 20;

impl GrpcLink {
    /// Connects to `target` (`host:port` or a full `http://`/`https://`
    /// URI; with TLS configured a bare `host:port` means `https://`).
    pub async fn connect(
        target: impl Into<GrpcTarget>,
        timeout: Duration,
    ) -> Result<GrpcLink, LinkError> {
        let GrpcTarget { addr, security } = target.into();
        let connect_err = |reason: String| LinkError::Connect {
            addr: addr.clone(),
            reason,
        };
        let uri = match (addr.split_once("://"), &security.tls) {
            (Some(("http", _)), Some(_)) => {
                return Err(connect_err(
                    "an http:// address with a TLS CA given: use https:// or host:port".into(),
                ));
            }
            (Some(_), _) => addr.clone(),
            (None, Some(_)) => format!("https://{addr}"),
            (None, None) => format!("http://{addr}"),
        };
        let mut endpoint = Channel::from_shared(uri)
            .map_err(|e| connect_err(e.to_string()))?
            .connect_timeout(Duration::from_secs(10));
        if let Some(tls) = &security.tls {
            let mut config =
                ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&tls.ca_pem));
            if let Some(domain) = &tls.domain {
                config = config.domain_name(domain.clone());
            }
            endpoint = endpoint
                .tls_config(config)
                .map_err(|e| connect_err(format!("TLS: {e}")))?;
        }
        let channel = endpoint
            .connect()
            .await
            .map_err(|e| connect_err(format!("{e:?}")))?;
        Ok(GrpcLink {
            client: PoseFeedbackClient::with_interceptor(channel, BearerToken(security.token))
                .max_decoding_message_size(MAX_MESSAGE)
                .max_encoding_message_size(MAX_MESSAGE),
            session: None,
            stream: None,
            stray: Vec::new(),
            timeout,
        })
    }

    async fn open_stream(&mut self) -> Result<(), LinkError> {
        let (tx, rx) = mpsc::channel(4);
        let replies = self
            .client
            .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .map_err(|status| LinkError::Call {
                call: "Stream",
                status: Box::new(status),
            })?
            .into_inner();
        self.stream = Some((tx, replies));
        Ok(())
    }
}

impl PoseLink for GrpcLink {
    async fn open(
        &mut self,
        request: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        let response = self
            .client
            .start_session(request)
            .await
            .map_err(|status| LinkError::Call {
                call: "StartSession",
                status: Box::new(status),
            })?
            .into_inner();
        self.session = Some(response.session_id.clone());
        Ok(response)
    }

    async fn exchange(&mut self, navigator: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        if self.session.is_none() {
            return Err(LinkError::NoSession);
        }
        if self.stream.is_none() {
            self.open_stream().await?;
        }
        let index = navigator.index;
        let timeout = self.timeout;
        let Some((tx, replies)) = self.stream.as_mut() else {
            return Err(LinkError::StreamClosed(index));
        };
        if tx.send(navigator).await.is_err() {
            self.stream = None;
            return Err(LinkError::StreamClosed(index));
        }
        let wait = async {
            loop {
                match replies.message().await {
                    Ok(Some(p)) if p.index == index => return Ok(p),
                    Ok(Some(p)) => self.stray.push(p),
                    Ok(None) => return Err(LinkError::StreamClosed(index)),
                    Err(status) => {
                        return Err(LinkError::Call {
                            call: "Stream",
                            status: Box::new(status),
                        });
                    }
                }
            }
        };
        let result = match tokio::time::timeout(timeout, wait).await {
            Ok(r) => r,
            Err(_) => Err(LinkError::Timeout {
                index,
                seconds: timeout.as_secs_f64(),
            }),
        };
        if matches!(
            result,
            Err(LinkError::StreamClosed(_) | LinkError::Call { .. })
        ) {
            self.stream = None;
        }
        result
    }

    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        std::mem::take(&mut self.stray)
    }

    async fn close(&mut self) -> Result<Closed, LinkError> {
        let session_id = self.session.take().ok_or(LinkError::NoSession)?;
        let mut extra_replies = std::mem::take(&mut self.stray);
        if let Some((tx, mut replies)) = self.stream.take() {
            // Closing our side ends the server's; whatever it still sends is extra.
            drop(tx);
            let drain = async {
                while let Ok(Some(p)) = replies.message().await {
                    extra_replies.push(p);
                }
            };
            let _ = tokio::time::timeout(self.timeout, drain).await;
        }
        let end = self
            .client
            .end_session(v1::EndSessionRequest {
                session_id,
                ..Default::default()
            })
            .await
            .map_err(|status| LinkError::Call {
                call: "EndSession",
                status: Box::new(status),
            })?
            .into_inner();
        Ok(Closed {
            end,
            extra_replies,
            session_id: None,
        })
    }

    async fn reacquisition(
        &mut self,
        count: u32,
        last_slice: Option<v1::Plane>,
    ) -> Result<Option<v1::ReacquisitionList>, LinkError> {
        let session_id = self.session.clone().ok_or(LinkError::NoSession)?;
        let list = self
            .client
            .reacquisition(v1::ReacquisitionRequest {
                session_id,
                count,
                last_slice,
            })
            .await
            .map_err(|status| LinkError::Call {
                call: "Reacquisition",
                status: Box::new(status),
            })?
            .into_inner();
        Ok(Some(list))
    }
}

/// Injected outliers: with probability `probability` per navigator (decided
/// from `seed` and the navigator's index alone, so every run of the same
/// stack flips the same navigators), the navigator goes out with its affine
/// turned by 180° about the axis through its FOV centre along its third
/// voxel axis. The voxels are untouched: the server sees the real head
/// turned half a turn, while the head did not move.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlipInjection {
    /// Per-navigator flip probability, in [0, 1].
    pub probability: f64,
    pub seed: u64,
}

/// The stream of [`crate::rng::derive_seed`] the flip draws come from.
const FLIP_STREAM: u64 = 0x464c_4950;

impl FlipInjection {
    /// Whether navigator `index` is flipped.
    pub fn flips(&self, index: u32) -> bool {
        if self.probability <= 0.0 {
            return false;
        }
        let draw = crate::rng::derive_seed(self.seed, index as u64, FLIP_STREAM);
        // 53 high bits: uniform in [0, 1).
        let u = (draw >> 11) as f64 / (1u64 << 53) as f64;
        u < self.probability
    }
}

/// `affine` (voxel → world) turned by 180° about the axis through the
/// centre of a `dims` grid ((dims − 1)/2 in voxels) along its third voxel
/// axis: T(c)·R(k̂, π)·T(−c)·A.
pub fn half_turned_affine(
    affine: &nalgebra::Matrix4<f64>,
    dims: [usize; 3],
) -> nalgebra::Matrix4<f64> {
    use nalgebra::{Point3, Rotation3, Translation3, Unit, Vector3};
    let centre = affine.transform_point(&Point3::new(
        (dims[0] as f64 - 1.0) / 2.0,
        (dims[1] as f64 - 1.0) / 2.0,
        (dims[2] as f64 - 1.0) / 2.0,
    ));
    let k: Vector3<f64> = affine.fixed_view::<3, 1>(0, 2).into_owned();
    let axis = Unit::try_new(k, 1e-12).unwrap_or_else(Vector3::z_axis);
    let turn = Translation3::from(centre.coords).to_homogeneous()
        * Rotation3::from_axis_angle(&axis, std::f64::consts::PI).to_homogeneous()
        * Translation3::from(-centre.coords).to_homogeneous();
    turn * affine
}

/// The navigator with its affine half-turned (see [`half_turned_affine`]);
/// unchanged when its dims or affine cannot be read (the server then
/// rejects it as it would the original).
pub fn half_turned_navigator(mut navigator: v1::Navigator) -> v1::Navigator {
    if let (&[a, b, c], 16) = (&navigator.dims[..], navigator.affine.len()) {
        let affine = nalgebra::Matrix4::from_row_slice(&navigator.affine);
        let turned = half_turned_affine(&affine, [a as usize, b as usize, c as usize]);
        navigator.affine = e3pose_proto::convert::affine_to_wire(&turned);
    }
    navigator
}

/// A link that injects [`FlipInjection`] outliers into another link and
/// remembers which navigators it flipped.
#[derive(Debug)]
pub struct FlipLink<L> {
    inner: L,
    injection: FlipInjection,
    injected: Vec<u32>,
    /// Indices already sent.
    seen: std::collections::HashSet<u32>,
}

impl<L> FlipLink<L> {
    pub fn new(inner: L, injection: FlipInjection) -> Self {
        FlipLink {
            inner,
            injection,
            injected: Vec::new(),
            seen: std::collections::HashSet::new(),
        }
    }

    /// Indices of the navigators sent flipped, in sending order.
    pub fn injected(&self) -> &[u32] {
        &self.injected
    }

    pub fn into_inner(self) -> L {
        self.inner
    }
}

impl<L: PoseLink> PoseLink for FlipLink<L> {
    async fn open(
        &mut self,
        request: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        self.inner.open(request).await
    }

    async fn exchange(&mut self, navigator: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        // Only a navigator's first send is a candidate: a re-acquisition
        // navigator of the same slice goes out as it is.
        let first = self.seen.insert(navigator.index);
        let navigator = if first && self.injection.flips(navigator.index) {
            self.injected.push(navigator.index);
            half_turned_navigator(navigator)
        } else {
            navigator
        };
        self.inner.exchange(navigator).await
    }

    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        self.inner.take_stray()
    }

    fn carries_status(&self) -> bool {
        self.inner.carries_status()
    }

    async fn reacquisition(
        &mut self,
        count: u32,
        last_slice: Option<v1::Plane>,
    ) -> Result<Option<v1::ReacquisitionList>, LinkError> {
        self.inner.reacquisition(count, last_slice).await
    }

    async fn close(&mut self) -> Result<Closed, LinkError> {
        self.inner.close().await
    }
}

#[cfg(test)]
mod flip_tests {
    use super::*;
    use nalgebra::{Matrix4, Point3, Rotation3, Vector3};

    fn affine() -> Matrix4<f64> {
        // 3 mm voxels, a little rotated, off-centre.
        let r = Rotation3::from_euler_angles(0.1, -0.2, 0.3).matrix() * 3.0;
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        m[(0, 3)] = -70.0;
        m[(1, 3)] = 20.0;
        m[(2, 3)] = 5.0;
        m
    }

    #[test]
    fn the_turn_is_exactly_half_a_turn_about_the_fov_centre() {
        let (a, dims) = (affine(), [54usize, 54, 20]);
        let t = half_turned_affine(&a, dims);
        let ijk = |i: f64, j: f64, k: f64| Point3::new(i, j, k);
        let centre = ijk(26.5, 26.5, 9.5);
        // The centre stays; the k axis stays; the i and j axes reverse.
        let (c0, c1) = (a.transform_point(&centre), t.transform_point(&centre));
        assert!((c0 - c1).norm() < 1e-9);
        let col = |m: &Matrix4<f64>, c: usize| -> Vector3<f64> {
            m.fixed_view::<3, 1>(0, c).into_owned()
        };
        assert!((col(&t, 0) + col(&a, 0)).norm() < 1e-9);
        assert!((col(&t, 1) + col(&a, 1)).norm() < 1e-9);
        assert!((col(&t, 2) - col(&a, 2)).norm() < 1e-9);
        // The change of world frame is a proper rotation by exactly π.
        let d = t * a.try_inverse().expect("invertible");
        let r = d.fixed_view::<3, 3>(0, 0).into_owned();
        assert!((r.determinant() - 1.0).abs() < 1e-9);
        assert!(
            (r.trace() - (-1.0)).abs() < 1e-9,
            "angle π: trace = 1 + 2 cos π"
        );
        // Twice is the identity.
        let twice = half_turned_affine(&t, dims);
        assert!((twice - a).norm() < 1e-9);
        // A corner goes to the mirror point through the axis.
        let corner = ijk(0.0, 0.0, 9.5);
        let opposite = ijk(53.0, 53.0, 9.5);
        assert!((t.transform_point(&corner) - a.transform_point(&opposite)).norm() < 1e-9);
    }

    #[test]
    fn the_navigator_keeps_its_voxels_and_only_its_affine_turns() {
        let nav = v1::Navigator {
            index: 3,
            dims: vec![54, 54, 20],
            voxels: vec![7; 16],
            affine: e3pose_proto::convert::affine_to_wire(&affine()),
            ..Default::default()
        };
        let turned = half_turned_navigator(nav.clone());
        assert_eq!(turned.voxels, nav.voxels);
        assert_eq!(turned.dims, nav.dims);
        let expect = half_turned_affine(&affine(), [54, 54, 20]);
        assert_eq!(
            turned.affine,
            e3pose_proto::convert::affine_to_wire(&expect)
        );
        // Unreadable dims: sent as it was.
        let odd = v1::Navigator {
            dims: vec![54, 54],
            ..nav.clone()
        };
        assert_eq!(half_turned_navigator(odd.clone()), odd);
    }

    #[test]
    fn injection_is_deterministic_and_near_its_rate() {
        let inj = FlipInjection {
            probability: 0.1,
            seed: 700_123,
        };
        let a: Vec<u32> = (0..10_000).filter(|&k| inj.flips(k)).collect();
        let b: Vec<u32> = (0..10_000).filter(|&k| inj.flips(k)).collect();
        assert_eq!(a, b);
        assert!((900..1100).contains(&a.len()), "{}", a.len());
        let other = FlipInjection {
            seed: 700_124,
            ..inj
        };
        let c: Vec<u32> = (0..10_000).filter(|&k| other.flips(k)).collect();
        assert_ne!(a, c);
        let never = FlipInjection {
            probability: 0.0,
            ..inj
        };
        assert!((0..1000).all(|k| !never.flips(k)));
        let always = FlipInjection {
            probability: 1.0,
            ..inj
        };
        assert!((0..1000).all(|k| always.flips(k)));
    }
}
