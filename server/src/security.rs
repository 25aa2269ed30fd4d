//! Who may talk to the server: the optional bearer token (every gRPC call,
//! every HTTP route but `/healthz`) and the optional TLS identity that the
//! gRPC and HTTP listeners present. The scanner bridges (ERTI, MRD) keep
//! their plain wire formats; deploy/RUNBOOK.md says where they must bind.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use thiserror::Error;
use tokio_rustls::rustls;

use crate::config::Config;

/// The environment variable that may hold the token instead of `auth.token_file`.
pub const TOKEN_ENV: &str = "E3POSE_TOKEN";
/// Shorter tokens are refused: they could be guessed.
pub const MIN_TOKEN_LEN: usize = 16;
/// The one HTTP route served without the token (liveness probes; it says only "ok").
pub const OPEN_HTTP_PATH: &str = "/healthz";

#[derive(Debug, Error)]
pub enum SecurityError {
    #[error("cannot read {what} {path}: {source}")]
    Read {
        what: &'static str,
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{what} {path} may be read by other users (mode {mode:04o}); it holds a secret: chmod 600 it (or 640 with a group only the service user is in)"
    )]
    Permissions {
        what: &'static str,
        path: String,
        mode: u32,
    },
    #[error("bearer token from {origin}: {reason}")]
    BadToken { origin: String, reason: String },
    #[error("the bearer token is given twice (auth.token_file and {TOKEN_ENV}); set exactly one")]
    TwoTokens,
    #[error("TLS {what} {path}: {reason}")]
    Tls {
        what: &'static str,
        path: String,
        reason: String,
    },
}

/// A bearer token. Its `Debug` never shows it, so it cannot reach a log by accident.
pub struct Token(Box<[u8]>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Token(<{} bytes, redacted>)", self.0.len())
    }
}

impl Token {
    /// Parses a token (surrounding whitespace, such as a file's final newline, is dropped).
    pub fn parse(text: &str, origin: &str) -> Result<Token, SecurityError> {
        let bad = |reason: String| SecurityError::BadToken {
            origin: origin.to_string(),
            reason,
        };
        let t = text.trim();
        if t.is_empty() {
            return Err(bad("it is empty".into()));
        }
        if !t.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(bad(
                "it must be one word of printable ASCII (it travels in an HTTP header)".into(),
            ));
        }
        if t.len() < MIN_TOKEN_LEN {
            return Err(bad(format!(
                "it has {} characters; use at least {MIN_TOKEN_LEN} (e.g. openssl rand -hex 32)",
                t.len()
            )));
        }
        Ok(Token(t.as_bytes().into()))
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Whether an `Authorization` value is `Bearer <this token>`. The scheme
    /// is case-insensitive (RFC 7235); the comparison of the token itself
    /// takes the same time wherever the first difference lies.
    pub fn accepts(&self, authorization: &[u8]) -> bool {
        const SCHEME: &[u8] = b"bearer ";
        if authorization.len() < SCHEME.len()
            || !authorization[..SCHEME.len()].eq_ignore_ascii_case(SCHEME)
        {
            return false;
        }
        let presented = authorization[SCHEME.len()..].trim_ascii();
        constant_time_eq(presented, &self.0)
    }
}

/// Equal-length inputs are compared in time independent of their contents;
/// only the length (not secret: the minimum is public) can leak.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y));
    std::hint::black_box(diff) == 0
}

/// Refuses a secret file that users other than its owner and group may read or write.
pub fn check_private_file(path: &Path, what: &'static str) -> Result<u32, SecurityError> {
    let meta = std::fs::metadata(path).map_err(|source| SecurityError::Read {
        what,
        path: path.display().to_string(),
        source,
    })?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = meta.permissions().mode() & 0o7777;
        if mode & 0o007 != 0 {
            return Err(SecurityError::Permissions {
                what,
                path: path.display().to_string(),
                mode,
            });
        }
        Ok(mode)
    }
    #[cfg(not(unix))]
    {
        let _ = meta;
        Ok(0)
    }
}

fn read_secret(path: &Path, what: &'static str) -> Result<Vec<u8>, SecurityError> {
    check_private_file(path, what)?;
    std::fs::read(path).map_err(|source| SecurityError::Read {
        what,
        path: path.display().to_string(),
        source,
    })
}

/// Where the token came from, for logs and `e3pose check` (never the token).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TokenOrigin {
    File(PathBuf),
    Env,
}

impl std::fmt::Display for TokenOrigin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TokenOrigin::File(p) => write!(f, "auth.token_file {}", p.display()),
            TokenOrigin::Env => write!(f, "{TOKEN_ENV}"),
        }
    }
}

/// The TLS identity both listeners present.
#[derive(Clone)]
pub struct TlsIdentity {
    pub cert_file: PathBuf,
    pub cert_pem: Vec<u8>,
    pub key_pem: Vec<u8>,
    /// Certificates in the chain.
    pub chain_len: usize,
    /// For the HTTP listener (HTTP/1.1).
    pub http: Arc<rustls::ServerConfig>,
}

impl std::fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsIdentity")
            .field("cert_file", &self.cert_file)
            .field("chain_len", &self.chain_len)
            .finish_non_exhaustive()
    }
}

impl TlsIdentity {
    /// Reads and checks a certificate chain and its key: both parse, the key
    /// file is private, and the key belongs to the first certificate.
    pub fn load(cert_file: &Path, key_file: &Path) -> Result<TlsIdentity, SecurityError> {
        let tls_err = |what, path: &Path, reason: String| SecurityError::Tls {
            what,
            path: path.display().to_string(),
            reason,
        };
        let cert_pem = std::fs::read(cert_file).map_err(|source| SecurityError::Read {
            what: "TLS certificate",
            path: cert_file.display().to_string(),
            source,
        })?;
        let chain = CertificateDer::pem_slice_iter(&cert_pem)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| tls_err("certificate", cert_file, format!("not PEM: {e}")))?;
        if chain.is_empty() {
            return Err(tls_err(
                "certificate",
                cert_file,
                "holds no CERTIFICATE block".into(),
            ));
        }
        let key_pem = read_secret(key_file, "TLS private key")?;
        let key = PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| {
            tls_err(
                "private key",
                key_file,
                format!("no PKCS#8, PKCS#1 or SEC1 private key in it ({e})"),
            )
        })?;
        let provider = crypto_provider();
        // from_der also proves the key belongs to the first certificate
        // (when the key's public half is known, as for RSA, ECDSA and Ed25519).
        let certified = rustls::sign::CertifiedKey::from_der(chain.clone(), key, &provider)
            .map_err(|e| {
                let reason = match e {
                    rustls::Error::InconsistentKeys(_) => format!(
                        "does not belong to the certificate in {}",
                        cert_file.display()
                    ),
                    other => format!("unusable: {other}"),
                };
                tls_err("private key", key_file, reason)
            })?;
        let mut http = rustls::ServerConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .map_err(|e| tls_err("certificate", cert_file, e.to_string()))?
            .with_no_client_auth()
            .with_cert_resolver(Arc::new(rustls::sign::SingleCertAndKey::from(certified)));
        http.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(TlsIdentity {
            cert_file: cert_file.to_path_buf(),
            chain_len: chain.len(),
            cert_pem,
            key_pem,
            http: Arc::new(http),
        })
    }
}

/// The TLS primitives: *ring*, the provider tonic's TLS is built with here
/// (aws-lc-rs would add a CMake/NASM build). rustls deprecates this provider
/// for lacking post-quantum key exchange; a site that needs that would move
/// both listeners to aws-lc-rs together.
pub fn crypto_provider() -> Arc<rustls::crypto::CryptoProvider> {
    #[allow(deprecated)]
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The server's security settings, loaded and checked once at start-up.
#[derive(Debug, Clone, Default)]
pub struct Security {
    pub token: Option<Arc<Token>>,
    pub token_origin: Option<TokenOrigin>,
    pub tls: Option<TlsIdentity>,
}

impl Security {
    /// Loads the token (from `auth.token_file` or `env_token`, the value of
    /// `E3POSE_TOKEN`) and the TLS identity the configuration names.
    pub fn load(config: &Config, env_token: Option<String>) -> Result<Security, SecurityError> {
        let (token, token_origin) = match (&config.auth.token_file, env_token) {
            (Some(_), Some(_)) => return Err(SecurityError::TwoTokens),
            (Some(path), None) => {
                let origin = TokenOrigin::File(path.clone());
                let bytes = read_secret(path, "token file")?;
                let text = String::from_utf8(bytes).map_err(|_| SecurityError::BadToken {
                    origin: origin.to_string(),
                    reason: "it is not text".into(),
                })?;
                let token = Token::parse(&text, &origin.to_string())?;
                (Some(Arc::new(token)), Some(origin))
            }
            (None, Some(text)) => {
                let token = Token::parse(&text, TOKEN_ENV)?;
                (Some(Arc::new(token)), Some(TokenOrigin::Env))
            }
            (None, None) => (None, None),
        };
        let tls = match (&config.tls.cert_file, &config.tls.key_file) {
            (Some(c), Some(k)) => Some(TlsIdentity::load(c, k)?),
            _ => None,
        };
        Ok(Security {
            token,
            token_origin,
            tls,
        })
    }
}

/// Why a listener is open wider than the runbook allows, if it is (for
/// `e3pose check`; `serve` already warns when gRPC or HTTP leave loopback
/// without a token or TLS). A wildcard address (`0.0.0.0`, `::`) binds
/// every interface, the hospital network's included. That is tolerable for gRPC and HTTP only when a token
/// is required; the scanner bridges' wire formats (ERTI, MRD) cannot carry
/// one, so for them it never is. In a container, where every interface is
/// the container's own, the published ports decide instead.
pub fn wildcard_exposure(listener: &str, addr: SocketAddr, token_required: bool) -> Option<String> {
    if !addr.ip().is_unspecified() {
        return None;
    }
    let bridge = !matches!(listener, "listen.grpc" | "listen.http");
    if bridge {
        Some(format!(
            "binds every interface, and the scanner wire format of {listener} has no \
             authentication: any host on any network this machine joins can send it images; bind the \
             scanner-side address only"
        ))
    } else if !token_required {
        let what = if listener == "listen.http" {
            "read the dashboard (navigator images) and /metrics"
        } else {
            "open sessions and send navigators"
        };
        Some(format!(
            "binds every interface with no bearer token: any host on any network this machine \
             joins can {what}; bind one interface's address, or set auth.token_file"
        ))
    } else {
        None
    }
}

/// Why the live Foxglove view at `addr` is open wider than the runbook
/// allows, or `None`. It has no token and no TLS, and streams navigator
/// images: any address but loopback exposes them to whoever reaches it.
pub fn live_view_exposure(addr: SocketAddr) -> Option<String> {
    if addr.ip().is_loopback() {
        return None;
    }
    let reach = if addr.ip().is_unspecified() {
        "binds every interface"
    } else {
        "is not loopback"
    };
    Some(format!(
        "{reach}, and the Foxglove live view has no authentication or TLS: any host that \
         reaches it can watch the navigators (patient images); bind 127.0.0.1 and use an SSH tunnel"
    ))
}

/// The gRPC side of the token check, as a tonic interceptor layered over
/// every service (PoseFeedback, health, reflection).
#[derive(Debug, Clone)]
pub struct GrpcAuth(pub Option<Arc<Token>>);

impl tonic::service::Interceptor for GrpcAuth {
    fn call(&mut self, req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        let Some(token) = &self.0 else {
            return Ok(req);
        };
        match req.metadata().get("authorization") {
            Some(v) if token.accepts(v.as_bytes()) => Ok(req),
            Some(_) => {
                tracing::warn!(peer = ?req.remote_addr(), "gRPC call refused: wrong bearer token");
                Err(tonic::Status::unauthenticated(
                    "bearer token not accepted (metadata 'authorization: Bearer <token>')",
                ))
            }
            None => {
                tracing::warn!(peer = ?req.remote_addr(), "gRPC call refused: no bearer token");
                Err(tonic::Status::unauthenticated(
                    "this server requires a bearer token: send metadata 'authorization: Bearer <token>'",
                ))
            }
        }
    }
}

/// The HTTP side of the token check: an axum middleware for the whole router.
#[derive(Debug, Clone)]
pub struct HttpAuth(pub Option<Arc<Token>>);

pub async fn require_http_token(
    State(auth): State<HttpAuth>,
    req: Request,
    next: Next,
) -> Response {
    let Some(token) = &auth.0 else {
        return next.run(req).await;
    };
    if req.uri().path() == OPEN_HTTP_PATH {
        return next.run(req).await;
    }
    let why = match req.headers().get(header::AUTHORIZATION) {
        Some(v) if token.accepts(v.as_bytes()) => return next.run(req).await,
        Some(_) => "bearer token not accepted\n",
        None => "this server requires a bearer token: send 'Authorization: Bearer <token>'\n",
    };
    tracing::warn!(path = %crate::untrusted::loggable(req.uri().path()), "HTTP request refused: {}", why.trim_end());
    let mut response = (StatusCode::UNAUTHORIZED, why).into_response();
    response.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        HeaderValue::from_static("Bearer realm=\"e3pose\""),
    );
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: &str = "0123456789abcdef0123";

    #[test]
    fn tokens_are_checked_and_compared_whole() {
        let t = Token::parse(&format!("  {T}\n"), "test").expect("valid");
        assert!(t.accepts(format!("Bearer {T}").as_bytes()));
        assert!(t.accepts(format!("bearer {T}").as_bytes()));
        assert!(!t.accepts(T.as_bytes()), "the scheme is required");
        assert!(!t.accepts(format!("Basic {T}").as_bytes()));
        assert!(!t.accepts(format!("Bearer {T}x").as_bytes()));
        assert!(!t.accepts(format!("Bearer {}", &T[..T.len() - 1]).as_bytes()));
        assert!(!t.accepts(b"Bearer 0123456789abcdef0124"));
        assert!(!t.accepts(b"Bearer "));
        assert!(
            !format!("{t:?}").contains(T),
            "Debug must not show the token"
        );
        for bad in [
            "",
            "   ",
            "short",
            "has space inside 0123456789",
            "tab\tinside0123456789",
        ] {
            assert!(
                matches!(
                    Token::parse(bad, "test"),
                    Err(SecurityError::BadToken { .. })
                ),
                "{bad:?}"
            );
        }
    }

    #[cfg(unix)]
    #[test]
    fn token_files_that_others_can_read_are_refused() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("token");
        std::fs::write(&path, format!("{T}\n")).expect("write");
        let mut cfg = Config::default();
        cfg.auth.token_file = Some(path.clone());
        for mode in [0o644, 0o604, 0o666] {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).expect("chmod");
            let e = Security::load(&cfg, None).expect_err("world-readable token file");
            assert!(matches!(e, SecurityError::Permissions { .. }), "{e}");
            assert!(e.to_string().contains("chmod 600"), "{e}");
        }
        for mode in [0o600, 0o640, 0o400] {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).expect("chmod");
            let s = Security::load(&cfg, None).expect("private token file");
            assert!(
                s.token
                    .expect("token")
                    .accepts(format!("Bearer {T}").as_bytes())
            );
            assert_eq!(s.token_origin, Some(TokenOrigin::File(path.clone())));
        }
        assert!(matches!(
            Security::load(&cfg, Some(T.into())),
            Err(SecurityError::TwoTokens)
        ));
        let env_only = Security::load(&Config::default(), Some(T.into())).expect("env token");
        assert_eq!(env_only.token_origin, Some(TokenOrigin::Env));
        assert!(matches!(
            Security::load(&Config::default(), Some(String::new())),
            Err(SecurityError::BadToken { .. })
        ));
        let none = Security::load(&Config::default(), None).expect("no token");
        assert!(none.token.is_none() && none.tls.is_none());
    }

    #[test]
    fn only_wildcard_binds_without_a_way_to_refuse_strangers_are_exposed() {
        let any4: SocketAddr = "0.0.0.0:9090".parse().expect("addr");
        let any6: SocketAddr = "[::]:50051".parse().expect("addr");
        let one: SocketAddr = "192.0.2.10:15000".parse().expect("addr");
        for (name, addr) in [("listen.http", any4), ("listen.grpc", any6)] {
            let why = wildcard_exposure(name, addr, false).expect("exposed without a token");
            assert!(
                why.contains("every interface") && why.contains("no bearer token"),
                "{why}"
            );
            assert_eq!(
                wildcard_exposure(name, addr, true),
                None,
                "{name} with a token"
            );
            assert_eq!(
                wildcard_exposure(name, one, false),
                None,
                "{name} on one address"
            );
        }
        for name in ["erti.images", "erti.transforms", "mrd.listen"] {
            let why = wildcard_exposure(name, any4, true).expect("a bridge has no token");
            assert!(
                why.contains(name) && why.contains("no authentication"),
                "{why}"
            );
            assert_eq!(wildcard_exposure(name, one, false), None);
        }
        assert_eq!(
            wildcard_exposure(
                "listen.http",
                "127.0.0.1:9090".parse().expect("addr"),
                false
            ),
            None
        );
    }
}
