//! The bearer token and TLS, through the real stacks: tonic (PoseFeedback
//! and health) and axum over loopback. Certificates are made at test time
//! (rcgen): a throwaway CA and a server certificate for localhost.

mod support;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use e3pose_engine::model::Model;
use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient;
use e3pose_server::config::Config;
use e3pose_server::security::{Security, SecurityError};
use e3pose_server::serve::{Running, start};
use support::{Oracle, config};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::Code;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};
use tonic_health::pb::health_client::HealthClient;

const TOKEN: &str = "test-token-5f2c9a7e1b3d4c6a";

fn model() -> Model {
    Model {
        id: "oracle-test".into(),
        preprocess: config(),
        eye_stage: None,
        factory: Arc::new(|| Ok(Box::new(Oracle::new()) as Box<dyn e3pose_kernels::Backend>)),
    }
}

fn write_private(path: &Path, text: &str) {
    std::fs::write(path, text).expect("write");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    }
}

struct Pki {
    ca_pem: String,
    cert: PathBuf,
    key: PathBuf,
    /// A key that belongs to no certificate here.
    other_key: PathBuf,
}

/// A CA and a server certificate for localhost and 127.0.0.1, as PEM files.
fn pki(dir: &Path) -> Pki {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    let ca_key = KeyPair::generate().expect("CA key");
    let mut ca = CertificateParams::new(Vec::<String>::new()).expect("CA params");
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, "e3pose test CA (throwaway)");
    let ca_cert = ca.self_signed(&ca_key).expect("CA cert");
    let issuer = Issuer::new(ca, ca_key);
    let key = KeyPair::generate().expect("server key");
    let params = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()])
        .expect("server params");
    let cert = params.signed_by(&key, &issuer).expect("server cert");
    let p = Pki {
        ca_pem: ca_cert.pem(),
        cert: dir.join("server.crt"),
        key: dir.join("server.key"),
        other_key: dir.join("other.key"),
    };
    std::fs::write(&p.cert, cert.pem()).expect("write cert");
    write_private(&p.key, &key.serialize_pem());
    write_private(
        &p.other_key,
        &KeyPair::generate().expect("other key").serialize_pem(),
    );
    p
}

async fn server(dir: &Path, tls: Option<&Pki>) -> Running {
    let token_file = dir.join("token");
    write_private(&token_file, &format!("{TOKEN}\n"));
    let mut cfg = Config::default();
    cfg.listen.grpc = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.http = "127.0.0.1:0".parse().expect("addr");
    cfg.recording.enabled = false;
    cfg.auth.token_file = Some(token_file);
    if let Some(p) = tls {
        cfg.tls.cert_file = Some(p.cert.clone());
        cfg.tls.key_file = Some(p.key.clone());
    }
    start(&cfg, model()).await.expect("server starts")
}

fn with_token(
    token: Option<&str>,
) -> impl FnMut(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Clone {
    let value: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>> =
        token.map(|t| format!("Bearer {t}").parse().expect("metadata value"));
    move |mut req: tonic::Request<()>| {
        if let Some(v) = &value {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

fn plan() -> v1::StackPlan {
    v1::StackPlan {
        kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
            orientation: v1::SliceOrientation::Axial as i32,
            slices: 3,
        })),
        thickness_mm: 3.0,
        spacing_mm: 3.5,
    }
}

/// StartSession and a health check over `channel`, with `token`: their status codes.
async fn grpc_codes(channel: Channel, token: Option<&str>) -> (Code, Code) {
    let mut c = PoseFeedbackClient::with_interceptor(channel.clone(), with_token(token));
    let session = c
        .start_session(v1::StartSessionRequest {
            client_name: "security test".into(),
            plan: Some(plan()),
            ..Default::default()
        })
        .await;
    let session_code = match &session {
        Ok(_) => Code::Ok,
        Err(s) => {
            if s.code() == Code::Unauthenticated {
                assert!(s.message().contains("bearer token"), "{}", s.message());
            }
            s.code()
        }
    };
    let mut h = HealthClient::with_interceptor(channel, with_token(token));
    let health = h
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await;
    let health_code = health.map(|_| Code::Ok).unwrap_or_else(|s| s.code());
    (session_code, health_code)
}

fn request(path: &str, token: Option<&str>) -> String {
    let auth = token
        .map(|t| format!("Authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    format!("GET {path} HTTP/1.1\r\nHost: localhost\r\n{auth}Connection: close\r\n\r\n")
}

async fn read_all(mut s: impl tokio::io::AsyncRead + Unpin) -> String {
    let mut out = Vec::new();
    // A peer may close without TLS close_notify; what arrived is what counts.
    let _ = s.read_to_end(&mut out).await;
    String::from_utf8_lossy(&out).into_owned()
}

async fn http_plain(addr: SocketAddr, path: &str, token: Option<&str>) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    s.write_all(request(path, token).as_bytes())
        .await
        .expect("send");
    read_all(s).await
}

async fn http_tls(
    addr: SocketAddr,
    ca_pem: &str,
    path: &str,
    token: Option<&str>,
) -> std::io::Result<String> {
    use rustls_pki_types::pem::PemObject;
    use tokio_rustls::rustls;
    let mut roots = rustls::RootCertStore::empty();
    for c in rustls_pki_types::CertificateDer::pem_slice_iter(ca_pem.as_bytes()) {
        roots.add(c.expect("CA PEM")).expect("CA cert");
    }
    let config =
        rustls::ClientConfig::builder_with_provider(e3pose_server::security::crypto_provider())
            .with_safe_default_protocol_versions()
            .expect("protocols")
            .with_root_certificates(roots)
            .with_no_client_auth();
    let tcp = tokio::net::TcpStream::connect(addr).await?;
    let name = rustls_pki_types::ServerName::try_from("localhost").expect("name");
    let mut s = tokio_rustls::TlsConnector::from(Arc::new(config))
        .connect(name, tcp)
        .await?;
    s.write_all(request(path, token).as_bytes()).await?;
    Ok(read_all(s).await)
}

fn status_line(response: &str) -> &str {
    response.lines().next().unwrap_or("")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_calls_without_it_or_with_a_wrong_one_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), None).await;
    let channel = Channel::from_shared(format!("http://{}", s.grpc_addr))
        .expect("uri")
        .connect()
        .await
        .expect("connect");
    assert_eq!(
        grpc_codes(channel.clone(), None).await,
        (Code::Unauthenticated, Code::Unauthenticated)
    );
    assert_eq!(
        grpc_codes(channel.clone(), Some("test-token-5f2c9a7e1b3d4c6b")).await,
        (Code::Unauthenticated, Code::Unauthenticated)
    );
    assert_eq!(grpc_codes(channel, Some(TOKEN)).await, (Code::Ok, Code::Ok));

    // /dashboard stands for any route added later: the check wraps the whole router.
    for path in ["/readyz", "/metrics", "/dashboard", "/no-such-route"] {
        for bad in [None, Some("wrong-token-0000000000000")] {
            let r = http_plain(s.http_addr, path, bad).await;
            assert_eq!(
                status_line(&r),
                "HTTP/1.1 401 Unauthorized",
                "{path} {bad:?}: {r}"
            );
            assert!(r.contains("bearer token"), "{r}");
            assert!(
                r.to_ascii_lowercase().contains("www-authenticate: bearer"),
                "{r}"
            );
        }
    }
    let ready = http_plain(s.http_addr, "/readyz", Some(TOKEN)).await;
    assert_eq!(status_line(&ready), "HTTP/1.1 200 OK", "{ready}");
    assert!(ready.contains("\"model_id\":\"oracle-test\""), "{ready}");
    let metrics = http_plain(s.http_addr, "/metrics", Some(TOKEN)).await;
    assert_eq!(status_line(&metrics), "HTTP/1.1 200 OK", "{metrics}");
    // Liveness stays open: it says "ok" and nothing else.
    let health = http_plain(s.http_addr, "/healthz", None).await;
    assert_eq!(status_line(&health), "HTTP/1.1 200 OK", "{health}");
    assert!(health.ends_with("ok\n"), "{health}");
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_tls_plaintext_is_refused_and_a_client_trusting_the_ca_is_served() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = pki(dir.path());
    let s = server(dir.path(), Some(&p)).await;

    // Plaintext gRPC: the TLS handshake fails, no call gets through.
    let plain = Channel::from_shared(format!("http://{}", s.grpc_addr))
        .expect("uri")
        .connect_lazy();
    let (a, b) = grpc_codes(plain, Some(TOKEN)).await;
    // The client sees a broken connection (the server's TLS alert is no HTTP/2).
    assert!(
        a != Code::Ok && b != Code::Ok,
        "plaintext was served: {a:?} {b:?}"
    );
    assert_eq!(s.state.sessions.len(), 0, "no session was opened");

    // TLS without trusting the CA: refused by the client's own check.
    let untrusted = Channel::from_shared(format!("https://{}", s.grpc_addr))
        .expect("uri")
        .tls_config(ClientTlsConfig::new().domain_name("localhost"))
        .expect("tls config")
        .connect()
        .await;
    if let Ok(channel) = untrusted {
        // Connected lazily: the first call meets the failed handshake.
        let (a, b) = grpc_codes(channel, Some(TOKEN)).await;
        assert!(
            a != Code::Ok && b != Code::Ok,
            "the test CA is in no store: {a:?} {b:?}"
        );
        assert_eq!(s.state.sessions.len(), 0, "no session was opened");
    }

    let tls = Channel::from_shared(format!("https://{}", s.grpc_addr))
        .expect("uri")
        .tls_config(
            ClientTlsConfig::new()
                .ca_certificate(Certificate::from_pem(&p.ca_pem))
                .domain_name("localhost"),
        )
        .expect("tls config")
        .connect()
        .await
        .expect("TLS connect");
    assert_eq!(
        grpc_codes(tls.clone(), None).await,
        (Code::Unauthenticated, Code::Unauthenticated),
        "TLS does not replace the token"
    );
    assert_eq!(grpc_codes(tls, Some(TOKEN)).await, (Code::Ok, Code::Ok));

    // Plaintext HTTP gets no HTTP answer, even for the open /healthz.
    let r = http_plain(s.http_addr, "/healthz", None).await;
    assert!(!r.starts_with("HTTP/"), "plaintext was answered: {r:?}");
    let ready = http_tls(s.http_addr, &p.ca_pem, "/readyz", Some(TOKEN))
        .await
        .expect("TLS HTTP");
    assert_eq!(status_line(&ready), "HTTP/1.1 200 OK", "{ready}");
    let refused = http_tls(s.http_addr, &p.ca_pem, "/readyz", None)
        .await
        .expect("TLS HTTP");
    assert_eq!(
        status_line(&refused),
        "HTTP/1.1 401 Unauthorized",
        "{refused}"
    );
    // The server is still serving after the failed handshakes.
    let health = http_tls(s.http_addr, &p.ca_pem, "/healthz", None)
        .await
        .expect("TLS HTTP");
    assert_eq!(status_line(&health), "HTTP/1.1 200 OK", "{health}");
    s.shutdown().await.expect("clean shutdown");
}

#[test]
fn tls_files_are_checked_before_serving() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = pki(dir.path());
    let mut cfg = Config::default();
    cfg.tls.cert_file = Some(p.cert.clone());
    cfg.tls.key_file = Some(p.key.clone());
    Security::load(&cfg, None).expect("matching pair");

    cfg.tls.key_file = Some(p.other_key.clone());
    let e = Security::load(&cfg, None).expect_err("key of another certificate");
    assert!(matches!(e, SecurityError::Tls { .. }), "{e}");
    assert!(e.to_string().contains("does not belong"), "{e}");

    // A certificate where the key should be, and a key where the certificate should be.
    cfg.tls.key_file = Some(p.cert.clone());
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&p.cert, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let e = Security::load(&cfg, None).expect_err("world-readable key file");
        assert!(matches!(e, SecurityError::Permissions { .. }), "{e}");
        std::fs::set_permissions(&p.cert, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    }
    let e = Security::load(&cfg, None).expect_err("no key in it");
    assert!(e.to_string().contains("private key"), "{e}");
    cfg.tls.cert_file = Some(p.key.clone());
    cfg.tls.key_file = Some(p.key.clone());
    let e = Security::load(&cfg, None).expect_err("no certificate in it");
    assert!(e.to_string().contains("no CERTIFICATE"), "{e}");
    cfg.tls.cert_file = Some(dir.path().join("missing.crt"));
    let e = Security::load(&cfg, None).expect_err("missing file");
    assert!(matches!(e, SecurityError::Read { .. }), "{e}");
}
