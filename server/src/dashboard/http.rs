//! Dashboard room, HTTP side: the page (HTML, JS and CSS built into the
//! binary, nothing fetched from elsewhere), its JSON API and the SSE event
//! stream. These routes join the server's one axum router, so whatever
//! guards that router (a bearer token) guards the dashboard too.

use std::convert::Infallible;
use std::sync::Arc;

use axum::Router;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::map_response;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use futures::Stream;
use futures::stream::{self, StreamExt};
use tokio::sync::broadcast::error::RecvError;

use super::Event;
use crate::http::HttpState;

const PAGE: &str = include_str!("assets/index.html");
const SCRIPT: &str = include_str!("assets/dashboard.js");
const STYLE: &str = include_str!("assets/dashboard.css");
const ICON: &str = include_str!("assets/favicon.svg");

/// Only this server's own page, script, style and API: no CDN, no inline
/// script, no frames. Images are drawn into canvases from API data.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; \
     style-src 'self'; img-src 'self'; connect-src 'self'; base-uri 'none'; \
     form-action 'none'; frame-ancestors 'none'";

pub fn routes() -> Router<HttpState> {
    Router::new()
        .route(
            "/dashboard",
            get(|| asset(PAGE, "text/html; charset=utf-8")),
        )
        .route(
            "/dashboard/dashboard.js",
            get(|| asset(SCRIPT, "text/javascript; charset=utf-8")),
        )
        .route(
            "/dashboard/dashboard.css",
            get(|| asset(STYLE, "text/css; charset=utf-8")),
        )
        .route(
            "/dashboard/favicon.svg",
            get(|| asset(ICON, "image/svg+xml")),
        )
        .route("/dashboard/api/sessions", get(sessions))
        .route("/dashboard/api/session/{id}", get(session))
        .route("/dashboard/events", get(events))
        .layer(map_response(security_headers))
}

async fn asset(body: &'static str, content_type: &'static str) -> Response {
    // Revalidate every load, so a server upgrade never runs an old script.
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

/// Every dashboard response: the CSP, no sniffing, no referrer; data (the
/// API and events, derived from patient images) is never stored.
async fn security_headers(mut res: Response) -> Response {
    let h = res.headers_mut();
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    h.entry(header::CACHE_CONTROL)
        .or_insert(HeaderValue::from_static("no-store"));
    res
}

fn json(body: String) -> Response {
    ([(header::CONTENT_TYPE, "application/json")], body).into_response()
}

async fn sessions(State(s): State<HttpState>) -> Response {
    let list: Vec<serde_json::Value> = s
        .app
        .observers
        .dashboard
        .sessions()
        .into_iter()
        .map(|t| {
            let open = s.app.sessions.get(&t.id).is_some();
            let mut v = serde_json::to_value(&t).unwrap_or_default();
            if let Some(o) = v.as_object_mut() {
                o.insert("open".into(), open.into());
            }
            v
        })
        .collect();
    json(
        serde_json::json!({
            "model_id": s.app.model_id,
            "backend": s.app.backend,
            "budget_ms": s.app.observers.dashboard.budget_ms(),
            "sessions": list,
        })
        .to_string(),
    )
}

async fn session(State(s): State<HttpState>, Path(id): Path<String>) -> Response {
    match s.app.observers.dashboard.session_json(&id) {
        Some(body) => json(body),
        None => (
            StatusCode::NOT_FOUND,
            [(header::CONTENT_TYPE, "application/json")],
            serde_json::json!({"error": "the dashboard has not seen this session"}).to_string(),
        )
            .into_response(),
    }
}

/// The live stream: a "hello", then one "exchange" event per reply and a
/// "slices" event per drawn navigator; "lagged" when this client fell
/// behind and skipped events (it should reload the session).
async fn events(
    State(s): State<HttpState>,
) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>>> {
    let rx = s.app.observers.dashboard.subscribe();
    let hello = SseEvent::default().event("hello").data(
        serde_json::json!({
            "model_id": s.app.model_id,
            "backend": s.app.backend,
            "budget_ms": s.app.observers.dashboard.budget_ms(),
        })
        .to_string(),
    );
    let live = stream::unfold(rx, |mut rx| async move {
        let event = match rx.recv().await {
            Ok(e) => to_sse(&e),
            Err(RecvError::Lagged(n)) => SseEvent::default()
                .event("lagged")
                .data(format!("{{\"skipped\":{n}}}")),
            Err(RecvError::Closed) => return None,
        };
        Some((Ok::<_, Infallible>(event), rx))
    });
    // Ends when the server stops, so an open dashboard never holds up
    // the graceful shutdown.
    let mut closing = s.app.observers.dashboard.closing();
    let until_closed = async move {
        let _ = closing.wait_for(|c| *c).await;
    };
    Sse::new(
        stream::once(async { Ok::<_, Infallible>(hello) })
            .chain(live)
            .take_until(until_closed),
    )
    .keep_alive(KeepAlive::default())
}

fn to_sse(e: &Arc<Event>) -> SseEvent {
    SseEvent::default().event(e.kind).data(&e.json)
}
