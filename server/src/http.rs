//! HTTP side: liveness, readiness, Prometheus metrics and the live
//! dashboard (its routes live in `dashboard::http`) (axum).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;

use crate::app::App;

#[derive(Debug, Clone)]
pub struct HttpState {
    pub app: Arc<App>,
    /// Set once the model is loaded and every backend has run a warm-up navigator.
    pub ready: Arc<AtomicBool>,
}

pub fn router(state: HttpState) -> Router {
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .merge(crate::dashboard::http::routes())
        .with_state(state)
}

async fn readyz(State(s): State<HttpState>) -> impl IntoResponse {
    let ready = s.ready.load(Ordering::Acquire);
    let body = serde_json::json!({
        "ready": ready,
        "model_id": s.app.model_id,
        "backend": s.app.backend,
        "adapter": s.app.adapter,
        "backend_fallbacks": s.app.observers.metrics.backend_fallbacks.get(),
        "sessions_open": s.app.sessions.len(),
        // Recordings stopped by a failed write (a full disk): the server
        // still answers, but those sessions are no longer being recorded.
        "recording_failures": s.app.observers.metrics.recording_failures.get(),
    });
    let code = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (
        code,
        [(header::CONTENT_TYPE, "application/json")],
        body.to_string(),
    )
}

async fn metrics(State(s): State<HttpState>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        s.app.observers.metrics.render(),
    )
}
