//! HTTP routes of the dashboard (see the module docs of `crate::dash`).

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use bus::msg::{BusMessage, PlantApproval, PlantCmd};
use futures_util::Stream;
use tokio::sync::broadcast::error::RecvError;

use super::{CONTROLS_OFF, Shared, assets};

pub(crate) fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/", get(|| async { asset("index.html") }))
        // Browsers ask for it unprompted; an empty answer keeps their consoles clean.
        .route("/favicon.ico", get(|| async { StatusCode::NO_CONTENT }))
        .route("/{*path}", get(static_file))
        .route("/events", get(events))
        .route("/api/snapshot", get(snapshot))
        .route("/api/config", get(config))
        .route("/api/cmd", post(cmd))
        .route("/api/approval", post(approval))
        .with_state(shared)
}

fn json(status: StatusCode, body: String) -> Response {
    (status, [(header::CONTENT_TYPE, "application/json")], body).into_response()
}

fn asset(path: &str) -> Response {
    match assets::get(path) {
        Some((mime, body)) => (
            [
                (header::CONTENT_TYPE, mime),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            body,
        )
            .into_response(),
        None => (StatusCode::NOT_FOUND, format!("no such file: /{path}")).into_response(),
    }
}

async fn static_file(axum::extract::Path(path): axum::extract::Path<String>) -> Response {
    asset(&path)
}

async fn snapshot(State(s): State<Arc<Shared>>) -> Response {
    json(StatusCode::OK, s.snapshot())
}

async fn config(State(s): State<Arc<Shared>>) -> Response {
    let body = serde_json::json!({
        "site": s.keys.site(),
        "window_s": s.settings.window_s,
        "controls_enabled": s.controls_enabled,
    });
    json(StatusCode::OK, body.to_string())
}

fn error(status: StatusCode, reason: impl Into<String>) -> Response {
    json(
        status,
        serde_json::json!({ "error": reason.into() }).to_string(),
    )
}

/// `POST /api/cmd`: a `PlantCmd` (JSON, its schema) relayed to `plant/cmd`. The plant checks
/// the values and answers on `plant/status`; this only checks the shape.
async fn cmd(State(s): State<Arc<Shared>>, body: Bytes) -> Response {
    relay(s, body, "a valid plant command", |s, c: &PlantCmd| {
        s.send_cmd(c).map(|()| c.id.clone())
    })
    .await
}

/// `POST /api/approval`: a `PlantApproval` relayed to `plant/approval`; the source that holds
/// the move answers on `plant/status`.
async fn approval(State(s): State<Arc<Shared>>, body: Bytes) -> Response {
    relay(s, body, "a valid approval", |s, a: &PlantApproval| {
        s.send_approval(a).map(|()| a.id.clone())
    })
    .await
}

/// Decode `body` as `T` and publish it with `send` (which names what was sent); 403 while the
/// controls are off.
async fn relay<T: BusMessage>(
    s: Arc<Shared>,
    body: Bytes,
    what: &str,
    send: fn(&Shared, &T) -> Result<String, String>,
) -> Response {
    if !s.controls_enabled {
        return error(StatusCode::FORBIDDEN, CONTROLS_OFF);
    }
    let msg: T = match bus::codec::decode(&body) {
        Ok(c) => c,
        Err(e) => return error(StatusCode::BAD_REQUEST, format!("not {what}: {e}")),
    };
    // zenoh's blocking put is kept off the async workers.
    let sent = tokio::task::spawn_blocking(move || send(&s, &msg)).await;
    match sent {
        Ok(Ok(id)) => json(
            StatusCode::ACCEPTED,
            serde_json::json!({ "sent": id, "answer_on": "plant/status" }).to_string(),
        ),
        Ok(Err(e)) => error(
            StatusCode::BAD_GATEWAY,
            format!("publishing on {}: {e}", T::TOPIC),
        ),
        Err(e) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("publishing task: {e}"),
        ),
    }
}

enum Phase {
    Start(Arc<Shared>),
    Live(Arc<Shared>, tokio::sync::broadcast::Receiver<Arc<str>>),
}

/// `GET /events`: the snapshot, then live updates; a page that lags gets a new snapshot.
async fn events(
    State(s): State<Arc<Shared>>,
) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let stream = futures_util::stream::unfold(Phase::Start(s), |phase| async move {
        match phase {
            Phase::Start(s) => {
                let (snap, rx) = s.subscribe();
                Some((Ok(Event::default().data(snap)), Phase::Live(s, rx)))
            }
            Phase::Live(s, mut rx) => match rx.recv().await {
                Ok(u) => Some((Ok(Event::default().data(&*u)), Phase::Live(s, rx))),
                Err(RecvError::Lagged(n)) => {
                    tracing::info!("dash: a page fell {n} updates behind; sending a snapshot");
                    let (snap, rx) = s.subscribe();
                    Some((Ok(Event::default().data(snap)), Phase::Live(s, rx)))
                }
                Err(RecvError::Closed) => None,
            },
        }
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(5)))
}
