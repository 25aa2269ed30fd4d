//! Assembles and runs the daemon: worker pool, gRPC (with health and
//! reflection), HTTP, and graceful shutdown that closes every recording.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use e3pose_proto::v1::pose_feedback_server::PoseFeedbackServer;
use tokio::net::TcpListener;

use crate::app::{App, RecordingSettings};
use crate::bridge::erti_net::{self, Erti};
use crate::bridge::mrd_net::{self, Mrd};
use crate::config::Config;
use crate::dashboard::Dashboard;
use crate::grpc::Service;
use crate::http::{HttpState, router};
use crate::metrics::Metrics;
use crate::observers::Observers;
use crate::security::{GrpcAuth, HttpAuth, Security, require_http_token};
use crate::tls::TlsListener;
use crate::worker::{WorkerPool, WorkerSettings};
use e3pose_engine::model::Model;

/// A running server's addresses and a handle to stop it.
#[derive(Debug)]
pub struct Running {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    /// ERTI image and transform ports, when `[erti]` is enabled.
    pub erti_addrs: Option<(SocketAddr, SocketAddr)>,
    /// MRD port, when `[mrd]` is enabled.
    pub mrd_addr: Option<SocketAddr>,
    /// The live Foxglove view's WebSocket port, when `[foxglove] live` is on.
    pub live_addr: Option<SocketAddr>,
    pub state: Arc<App>,
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl Running {
    /// Stops accepting, finishes in-flight work, closes recordings.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let _ = self.stop.send(true);
        self.task.await?
    }

    /// Waits until the server stops by itself (it does not, short of an error).
    pub async fn wait(self) -> anyhow::Result<()> {
        self.task.await?
    }

    pub fn stopper(&self) -> tokio::sync::watch::Sender<bool> {
        self.stop.clone()
    }
}

/// Binds both listeners, starts the workers and serves in the background,
/// with the token and TLS files the configuration names (no `E3POSE_TOKEN`).
pub async fn start(config: &Config, model: Model) -> anyhow::Result<Running> {
    let security = Security::load(config, None)?;
    start_secured(config, model, security).await
}

/// As [`start`], with security settings already loaded.
pub async fn start_secured(
    config: &Config,
    model: Model,
    security: Security,
) -> anyhow::Result<Running> {
    let metrics = Metrics::new();
    let settings = WorkerSettings {
        threads: config.workers.threads,
        queue_capacity: config.workers.queue_capacity,
        reply_budget: (config.workers.reply_budget_ms > 0)
            .then(|| std::time::Duration::from_millis(config.workers.reply_budget_ms)),
        max_voxels: config.limits.max_voxels,
        limits: config.safety.clone(),
    };
    let model_id = model.id.clone();
    // The latency chart marks the reply budget (1 s when shedding is off).
    let dashboard = Dashboard::new(match config.workers.reply_budget_ms {
        0 => 1000.0,
        ms => ms as f64,
    });
    let live = if config.foxglove.live {
        let live = crate::live::LiveView::start(config.foxglove.live_bind).await?;
        if let Some(why) = crate::security::live_view_exposure(live.addr()) {
            tracing::warn!(addr = %live.addr(), "Foxglove live view {why}");
        }
        Some(live)
    } else {
        None
    };
    let live_addr = live.as_ref().map(|l| l.addr());
    let observers = Observers::new(metrics.clone(), dashboard)?.with_live(live);
    let pool = tokio::task::spawn_blocking({
        let observers = observers.clone();
        move || WorkerPool::start(model, settings, observers)
    })
    .await??;
    let backend = pool.backend_description.clone();
    let adapter = pool.adapter.clone();
    metrics
        .backend_info
        .with_label_values(&[&backend, &model_id])
        .inc();
    if let Some(a) = &adapter {
        metrics
            .gpu_adapter_info
            .with_label_values(&[&a.name, &a.device_type, &a.driver, &a.api])
            .set(1);
    }
    tracing::info!(model = %model_id, backend = %backend, adapter = ?adapter.as_ref().map(|a| a.to_string()), threads = config.workers.threads, "workers ready");
    let state = Arc::new(App {
        sessions: crate::session::Sessions::with_limit(config.limits.max_sessions),
        pool: parking_lot::Mutex::new(Some(pool)),
        model_id,
        backend,
        adapter,
        observers,
        recording: RecordingSettings {
            dir: Some(config.recording.dir.clone()),
            by_default: config.recording.enabled,
            fsync: config.recording.fsync,
        },
        tracking: config.tracking.clone(),
        coverage: config.coverage,
    });

    // The bridges bind first: once the gRPC port accepts, every port does.
    let (stop, stop_rx) = tokio::sync::watch::channel(false);
    let mut bridges = tokio::task::JoinSet::new();
    let mut erti_addrs = None;
    if config.erti.enabled {
        let images = TcpListener::bind(config.erti.images).await?;
        let transforms = TcpListener::bind(config.erti.transforms).await?;
        erti_addrs = Some((images.local_addr()?, transforms.local_addr()?));
        let erti = Erti::new(state.clone(), config.erti.clone(), config.limits.max_voxels);
        bridges.spawn(erti_net::run(erti, images, transforms, stop_rx.clone()));
        tracing::info!(images = ?erti_addrs.map(|a| a.0), transforms = ?erti_addrs.map(|a| a.1), "ERTI bridge listening");
    }
    let mut mrd_addr = None;
    if config.mrd.enabled {
        let listener = TcpListener::bind(config.mrd.listen).await?;
        mrd_addr = Some(listener.local_addr()?);
        let mrd = Mrd::new(state.clone(), config.mrd.clone(), config.limits.max_voxels);
        bridges.spawn(mrd_net::run(mrd, listener, stop_rx.clone()));
        tracing::info!(addr = ?mrd_addr, "MRD bridge listening");
    }
    let grpc_listener = TcpListener::bind(config.listen.grpc).await?;
    let http_listener = TcpListener::bind(config.listen.http).await?;
    let grpc_addr = grpc_listener.local_addr()?;
    let http_addr = http_listener.local_addr()?;

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<PoseFeedbackServer<Service>>()
        .await;
    // Both reflection versions: grpcurl speaks v1, while Python's
    // grpcio-reflection, grpcui and Postman still speak v1alpha.
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(e3pose_proto::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(e3pose_proto::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let max = config.limits.max_message_mib << 20;
    let service = PoseFeedbackServer::new(Service {
        state: state.clone(),
    })
    .max_decoding_message_size(max)
    .max_encoding_message_size(max);

    let ready = Arc::new(AtomicBool::new(true));
    // The token check wraps the whole router, so every route is covered,
    // whichever module adds it (only /healthz is let through; see security.rs).
    let app = router(HttpState {
        app: state.clone(),
        ready: ready.clone(),
    })
    .layer(axum::middleware::from_fn_with_state(
        HttpAuth(security.token.clone()),
        require_http_token,
    ));
    let mut http_stop = stop_rx.clone();
    // Open dashboard streams end with the server, so they never hold up the
    // graceful shutdown.
    let dashboard = state.observers.dashboard.clone();
    let http_shutdown = async move {
        let _ = http_stop.wait_for(|s| *s).await;
        dashboard.close();
    };
    let limits = crate::http_listener::HttpLimits {
        header_timeout: std::time::Duration::from_secs_f64(config.limits.http_header_timeout_s),
        max_connections: config.limits.http_max_connections,
    };
    let refused = state.observers.metrics.http_refused.clone();
    let http: std::pin::Pin<Box<dyn std::future::Future<Output = std::io::Result<()>> + Send>> =
        match &security.tls {
            Some(tls) => Box::pin(crate::http_listener::serve(
                TlsListener::new(http_listener, tls.http.clone())?,
                app,
                limits,
                refused,
                http_shutdown,
            )),
            None => Box::pin(crate::http_listener::serve(
                http_listener,
                app,
                limits,
                refused,
                http_shutdown,
            )),
        };
    let mut grpc_builder = tonic::transport::Server::builder();
    if let Some(tls) = &security.tls {
        grpc_builder = grpc_builder.tls_config(
            tonic::transport::ServerTlsConfig::new()
                .identity(tonic::transport::Identity::from_pem(
                    &tls.cert_pem,
                    &tls.key_pem,
                ))
                .timeout(crate::tls::HANDSHAKE_TIMEOUT),
        )?;
    }
    let mut grpc_builder = grpc_builder.layer(tonic::service::InterceptorLayer::new(GrpcAuth(
        security.token.clone(),
    )));
    log_security(&security, grpc_addr, http_addr);
    let grpc_incoming = crate::grpc_listener::incoming(
        grpc_listener,
        crate::grpc_listener::GrpcLimits {
            first_byte_timeout: std::time::Duration::from_secs_f64(
                config.limits.grpc_first_byte_timeout_s,
            ),
            max_connections: config.limits.grpc_max_connections,
        },
        state.observers.metrics.grpc_refused.clone(),
    );
    let task_state = state.clone();
    let task = tokio::spawn(async move {
        let mut grpc_stop = stop_rx;
        let grpc = grpc_builder
            .add_service(health_service)
            .add_service(reflection)
            .add_service(reflection_v1alpha)
            .add_service(service)
            .serve_with_incoming_shutdown(grpc_incoming, async move {
                let _ = grpc_stop.wait_for(|s| *s).await;
            });
        let (g, h) = tokio::join!(grpc, http);
        while bridges.join_next().await.is_some() {}
        ready.store(false, Ordering::Release);
        // In-flight navigators finish, then every recording is closed.
        let st = task_state.clone();
        tokio::task::spawn_blocking(move || {
            if let Some(mut pool) = st.pool.lock().take() {
                pool.shutdown();
            }
            st.close_all_sessions("server shutdown");
            if let Some(live) = &st.observers.live {
                live.stop();
            }
        })
        .await?;
        tracing::info!("server stopped");
        g?;
        h?;
        Ok(())
    });
    Ok(Running {
        grpc_addr,
        http_addr,
        erti_addrs,
        mrd_addr,
        live_addr,
        state,
        stop,
        task,
    })
}

/// Says at start-up what protects the listeners (never the token itself).
fn log_security(security: &Security, grpc: SocketAddr, http: SocketAddr) {
    let auth = security
        .token_origin
        .as_ref()
        .map(|o| format!("bearer token ({o})"));
    let tls = security
        .tls
        .as_ref()
        .map(|t| format!("on ({})", t.cert_file.display()));
    tracing::info!(
        auth = auth.as_deref().unwrap_or("none"),
        tls = tls.as_deref().unwrap_or("off"),
        "gRPC and HTTP access"
    );
    let exposed = [grpc, http].into_iter().any(|a| !a.ip().is_loopback());
    if exposed && security.token.is_none() {
        tracing::warn!(%grpc, %http, "listening beyond loopback without a bearer token: anyone who reaches these ports is served");
    }
    if exposed && security.tls.is_none() {
        tracing::warn!(%grpc, %http, "listening beyond loopback without TLS: traffic (navigators hold patient images) is readable on the network");
    }
}
