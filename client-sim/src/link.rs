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
            .end_session(v1::EndSessionRequest { session_id })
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
}
