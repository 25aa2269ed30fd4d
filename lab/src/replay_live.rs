//! A recorded session replayed against a live server over gRPC (the
//! in-process replay is the daemon's `e3pose_server::replay`).

use e3pose_client_sim::link::{GrpcLink, GrpcTarget, LinkError, PoseLink};
use e3pose_proto::v1;
use e3pose_server::replay::{
    Outcome, Pace, Recorded, Recording, due, recorded_tracking, unprocessed,
};

/// Sends every recorded navigator to a live server at `addr` in a new
/// session with the recorded plan (not recorded again unless the server
/// insists), over the simulator's gRPC link.
pub async fn replay_live(
    recording: &Recording,
    target: impl Into<GrpcTarget>,
    pace: Pace,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<Option<Outcome>>, LinkError> {
    let mut link = GrpcLink::connect(target, std::time::Duration::from_secs(60)).await?;
    let mut request = recording.started.request.clone().unwrap_or_default();
    request.client_name = format!("e3pose replay of {}", recording.started.session_id);
    request.options = Some(v1::SessionOptions {
        record: Some(false),
        label: "replay".into(),
        tracking: Some(recorded_tracking(recording) as i32),
    });
    let session = link.open(request).await?.session_id;
    let total = recording.exchanges.len();
    let mut out = Vec::with_capacity(total);
    let start = tokio::time::Instant::now();
    for (n, x) in recording.exchanges.iter().enumerate() {
        if pace == Pace::Recorded {
            tokio::time::sleep_until(start + due(recording, n)).await;
        }
        let outcome = match &x.recorded {
            Recorded::Prescription(p) if unprocessed(p) => None,
            _ => {
                let mut nav = x.navigator.clone();
                nav.session_id = session.clone();
                Some(Outcome::Prescription(Box::new(link.exchange(nav).await?)))
            }
        };
        out.push(outcome);
        progress(n + 1, total);
    }
    link.close().await?;
    Ok(out)
}
