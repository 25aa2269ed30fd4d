//! Replay of a recorded session: read the MCAP, run every recorded navigator
//! again (in-process through the same pipeline and session rules, or
//! against a live server), and compare each new prescription with the one
//! recorded — pose, plane and status — against regression thresholds.

use std::path::Path;

use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::Point3;
use e3pose_proto::v1;
use prost::Message;
use serde::Serialize;
use thiserror::Error;

use crate::convert::prescription_to_wire;
use crate::session::Session;
use e3pose_engine::model::Model;
use e3pose_engine::pipeline::{StageTimings, estimate_pose_with_eyes};
use e3pose_engine::safety::SafetyLimits;
use e3pose_proto::convert::{plane_from_wire, pose_from_wire, stack_plan_from_wire};

#[derive(Debug, Error)]
pub enum ReplayError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a readable MCAP recording: {reason}")]
    NotMcap { path: String, reason: String },
    #[error("{path}: message {n} on {topic}: {reason}")]
    BadMessage {
        path: String,
        n: usize,
        topic: String,
        reason: String,
    },
    #[error("{path}: no /session message; not an e3pose session recording")]
    NoSession { path: String },
    #[error("{path}: recorded session has an unusable stack plan: {reason}")]
    BadPlan { path: String, reason: String },
    #[error("cannot build the backend: {0}")]
    Backend(String),
}

/// How fast to replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// Navigators spaced as they were recorded.
    Recorded,
    /// Each navigator as soon as the last is done.
    Max,
}

/// When navigator `n` is due, relative to the first (recorded pace).
pub fn due(recording: &Recording, n: usize) -> std::time::Duration {
    let first = recording.exchanges.first().map_or(0, |x| x.log_time_ns);
    let t = recording.exchanges[n].log_time_ns.saturating_sub(first);
    std::time::Duration::from_nanos(t)
}

/// What the recording says a navigator got.
#[derive(Debug, Clone, PartialEq)]
pub enum Recorded {
    Prescription(Box<v1::Prescription>),
    /// Refused as invalid input (topic /error).
    Refused(v1::RecordedError),
    /// The recording ends before its answer (a crash mid-exchange).
    Missing,
}

#[derive(Debug, Clone)]
pub struct Exchange {
    pub navigator: v1::Navigator,
    pub log_time_ns: u64,
    pub recorded: Recorded,
}

/// A session recording as replay needs it.
#[derive(Debug, Clone)]
pub struct Recording {
    pub started: v1::SessionStarted,
    pub exchanges: Vec<Exchange>,
    pub ended: Option<v1::SessionEnded>,
    /// Set when the file stops mid-record (the server was killed or the
    /// disk filled): what was read up to there is replayed, and this says
    /// where it stopped.
    pub truncated: Option<String>,
}

impl Recording {
    pub fn read(path: &Path) -> Result<Recording, ReplayError> {
        let bytes = std::fs::read(path).map_err(|source| ReplayError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&bytes, &path.display().to_string())
    }

    /// Parses recording bytes; `origin` names them in errors.
    pub fn parse(bytes: &[u8], origin: &str) -> Result<Recording, ReplayError> {
        let not_mcap = |reason: String| ReplayError::NotMcap {
            path: origin.to_string(),
            reason,
        };
        let stream = mcap::MessageStream::new(bytes).map_err(|e| not_mcap(e.to_string()))?;
        let mut started = None;
        let mut ended = None;
        let mut exchanges: Vec<Exchange> = Vec::new();
        // Index into `exchanges` of the navigator still waiting for its answer.
        let mut open: Option<usize> = None;
        let mut truncated = None;
        for (n, m) in stream.enumerate() {
            let m = match m {
                Ok(m) => m,
                // A crash leaves every exchange before it whole (the recorder
                // closes a chunk per exchange): keep what was read.
                Err(e) if started.is_some() => {
                    truncated = Some(format!(
                        "the recording stops mid-record after {n} messages ({e}); \
                         the {} navigators before that point are replayed",
                        exchanges.len()
                    ));
                    break;
                }
                Err(e) => {
                    return Err(not_mcap(format!(
                        "truncated or corrupt after {n} messages, before any /session ({e})"
                    )));
                }
            };
            let topic = m.channel.topic.as_str();
            let bad = |reason: String| ReplayError::BadMessage {
                path: origin.to_string(),
                n,
                topic: topic.to_string(),
                reason,
            };
            let answer = |exchanges: &mut Vec<Exchange>,
                          open: &mut Option<usize>,
                          index: u32,
                          r: Recorded|
             -> Result<(), ReplayError> {
                let Some(i) = open.take() else {
                    return Err(bad("an answer without a navigator before it".into()));
                };
                if exchanges[i].navigator.index != index {
                    return Err(bad(format!(
                        "answers navigator {index}, but the last navigator was {}",
                        exchanges[i].navigator.index
                    )));
                }
                exchanges[i].recorded = r;
                Ok(())
            };
            match topic {
                "/session" => {
                    let s =
                        v1::SessionStarted::decode(&m.data[..]).map_err(|e| bad(e.to_string()))?;
                    if started.replace(s).is_some() {
                        return Err(bad("a second /session message".into()));
                    }
                }
                "/navigator" => {
                    if open.is_some() {
                        return Err(bad("two navigators without an answer between".into()));
                    }
                    let nav = v1::Navigator::decode(&m.data[..]).map_err(|e| bad(e.to_string()))?;
                    open = Some(exchanges.len());
                    exchanges.push(Exchange {
                        navigator: nav,
                        log_time_ns: m.log_time,
                        recorded: Recorded::Missing,
                    });
                }
                "/prescription" => {
                    let p =
                        v1::Prescription::decode(&m.data[..]).map_err(|e| bad(e.to_string()))?;
                    answer(
                        &mut exchanges,
                        &mut open,
                        p.index,
                        Recorded::Prescription(Box::new(p)),
                    )?;
                }
                "/error" => {
                    let e =
                        v1::RecordedError::decode(&m.data[..]).map_err(|e| bad(e.to_string()))?;
                    answer(&mut exchanges, &mut open, e.index, Recorded::Refused(e))?;
                }
                "/session_end" => {
                    ended = Some(
                        v1::SessionEnded::decode(&m.data[..]).map_err(|e| bad(e.to_string()))?,
                    );
                }
                // Foxglove views and anything newer: not needed to replay.
                _ => {}
            }
        }
        let started = started.ok_or_else(|| ReplayError::NoSession {
            path: origin.to_string(),
        })?;
        Ok(Recording {
            started,
            exchanges,
            ended,
            truncated,
        })
    }
}

/// A reply to compare: a prescription, or a refusal of the input.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Prescription(Box<v1::Prescription>),
    Refused(String),
}

/// Replies the server gave without running the pipeline; replaying them
/// through the pipeline would not reproduce the recorded session.
pub fn unprocessed(p: &v1::Prescription) -> bool {
    ["superseded", "server overloaded", "server shutting down"]
        .iter()
        .any(|r| p.reason.starts_with(r))
}

/// Runs every recorded navigator through `model` in this process, with a
/// fresh session of the recorded plan (so the safety rules see the same
/// history). Navigators the server did not process are answered as
/// recorded, without the pipeline. Calls `progress(done, total)`.
pub fn replay_offline(
    recording: &Recording,
    model: &Model,
    limits: &SafetyLimits,
    max_voxels: u64,
    pace: Pace,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<Option<Outcome>>, ReplayError> {
    let request = recording.started.request.clone().unwrap_or_default();
    let bad_plan = |reason: String| ReplayError::BadPlan {
        path: recording.started.session_id.clone(),
        reason,
    };
    let plan = request
        .plan
        .as_ref()
        .ok_or_else(|| bad_plan("missing".into()))?;
    let plan = stack_plan_from_wire(plan).map_err(|e| bad_plan(e.to_string()))?;
    let fov = request
        .initial_fov
        .as_ref()
        .and_then(|f| f.centre.as_ref())
        .map(|c| Point3::new(c.x, c.y, c.z));
    let tracking = e3pose_engine::tracking::TrackingConfig {
        slice_delay_s: recording.started.slice_delay_s,
        ..Default::default()
    };
    let mode = crate::convert::tracking_mode_from_wire(recorded_tracking(recording) as i32)
        .unwrap_or_default();
    let session = Session::new(
        recording.started.session_id.clone(),
        plan,
        model.id.clone(),
        None,
        fov,
    )
    .with_tracking(mode, &tracking);
    let mut backend = (model.factory)().map_err(|e| ReplayError::Backend(e.to_string()))?;
    // What a worker runs: the confidence's eye stage too, when the model has one.
    let mut eyes = model.eye_segmenter();
    let total = recording.exchanges.len();
    let mut out = Vec::with_capacity(total);
    let start = std::time::Instant::now();
    for (n, x) in recording.exchanges.iter().enumerate() {
        if pace == Pace::Recorded {
            std::thread::sleep(due(recording, n).saturating_sub(start.elapsed()));
        }
        let outcome = match &x.recorded {
            Recorded::Prescription(p) if unprocessed(p) => None,
            _ => Some(
                match crate::convert::navigator_volume(&x.navigator, max_voxels) {
                    Err(e) => Outcome::Refused(e.to_string()),
                    Ok(volume) => {
                        let mut stages = StageTimings::default();
                        let est = estimate_pose_with_eyes(
                            backend.as_mut(),
                            eyes.as_mut(),
                            &model.preprocess,
                            &volume,
                            &mut stages,
                        );
                        let reply = session.prescribe(
                            x.navigator.index,
                            x.navigator.acquisition_time_s,
                            &est,
                            limits,
                        );
                        Outcome::Prescription(Box::new(prescription_to_wire(
                            &session.id,
                            &session.model_id,
                            &reply,
                        )))
                    }
                },
            ),
        };
        out.push(outcome);
        progress(n + 1, total);
    }
    Ok(out)
}

/// The tracking a recorded session ran with. Recordings made before the
/// server tracked the head carry none: they ran raw.
pub fn recorded_tracking(recording: &Recording) -> v1::Tracking {
    match v1::Tracking::try_from(recording.started.tracking) {
        Ok(v1::Tracking::Unspecified) | Err(_) => v1::Tracking::Raw,
        Ok(t) => t,
    }
}

/// Regression limits: a pose or plane moving by more, or any status change, fails.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Thresholds {
    pub max_rot_deg: f64,
    pub max_trans_mm: f64,
    pub allow_status_changes: bool,
}

impl Default for Thresholds {
    fn default() -> Self {
        Self {
            max_rot_deg: 1.0,
            max_trans_mm: 1.0,
            allow_status_changes: false,
        }
    }
}

/// One navigator: what was recorded against what came back now.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    pub index: u32,
    pub recorded_status: String,
    pub new_status: String,
    /// Between the poses (head → world) the prescriptions follow.
    pub rotation_delta_deg: Option<f64>,
    pub translation_delta_mm: Option<f64>,
    /// Between the prescribed planes (frame rotation, centre distance).
    pub plane_delta_deg: Option<f64>,
    pub plane_offset_mm: Option<f64>,
    /// The prescriptions are equal field for field (timings aside).
    pub identical: bool,
    /// Not compared, and why (e.g. the server had superseded it).
    pub skipped: Option<String>,
    /// What about this navigator is over a threshold.
    pub failures: Vec<String>,
}

fn status_of(o: &Outcome) -> String {
    match o {
        Outcome::Prescription(p) => v1::Status::try_from(p.status)
            .map(|s| s.as_str_name().trim_start_matches("STATUS_").to_string())
            .unwrap_or_else(|_| format!("status {}", p.status)),
        Outcome::Refused(_) => "REFUSED".into(),
    }
}

/// Equal apart from timings (which differ on every run).
fn same_prescription(a: &v1::Prescription, b: &v1::Prescription) -> bool {
    let strip = |p: &v1::Prescription| v1::Prescription {
        timings: None,
        session_id: String::new(),
        ..p.clone()
    };
    strip(a) == strip(b)
}

/// The recorded answer as an [`Outcome`]; `None` when the recording has none.
pub fn recorded_outcome(r: &Recorded) -> Option<Outcome> {
    match r {
        Recorded::Prescription(p) => Some(Outcome::Prescription(p.clone())),
        Recorded::Refused(e) => Some(Outcome::Refused(e.reason.clone())),
        Recorded::Missing => None,
    }
}

/// Compares one exchange. A live server answers a refused navigator in the
/// stream with STATUS_ERROR "invalid navigator: …"; that matches a refusal.
pub fn compare(
    index: u32,
    recorded: Option<&Outcome>,
    new: Option<&Outcome>,
    th: &Thresholds,
) -> Comparison {
    let normalise = |o: &Outcome| match o {
        Outcome::Prescription(p)
            if p.status == v1::Status::Error as i32
                && p.reason.starts_with("invalid navigator") =>
        {
            Outcome::Refused(p.reason.clone())
        }
        other => other.clone(),
    };
    let mut c = Comparison {
        index,
        recorded_status: recorded.map_or("-".into(), status_of),
        new_status: new.map_or("-".into(), status_of),
        rotation_delta_deg: None,
        translation_delta_mm: None,
        plane_delta_deg: None,
        plane_offset_mm: None,
        identical: false,
        skipped: None,
        failures: Vec::new(),
    };
    let (Some(rec), Some(new)) = (recorded, new) else {
        c.skipped = Some(match (recorded, new) {
            (None, _) => "the recording holds no answer to this navigator".into(),
            _ => "not processed when recorded (superseded or overloaded)".into(),
        });
        return c;
    };
    let (rec, new) = (normalise(rec), normalise(new));
    c.recorded_status = status_of(&rec);
    c.new_status = status_of(&new);
    if c.recorded_status != c.new_status && !th.allow_status_changes {
        c.failures
            .push(format!("status {} -> {}", c.recorded_status, c.new_status));
    }
    match (&rec, &new) {
        (Outcome::Refused(_), Outcome::Refused(_)) => c.identical = true,
        (Outcome::Prescription(a), Outcome::Prescription(b)) => {
            c.identical = same_prescription(a, b);
            let pose =
                |p: &v1::Prescription| p.pose.as_ref().and_then(|x| pose_from_wire(x, "pose").ok());
            let plane = |p: &v1::Prescription| {
                p.next_plane
                    .as_ref()
                    .and_then(|x| plane_from_wire(x, "next_plane").ok())
            };
            match (pose(a), pose(b)) {
                (Some(pa), Some(pb)) => {
                    c.rotation_delta_deg =
                        Some(rotation_error(&pa.rotation, &pb.rotation).to_degrees());
                    c.translation_delta_mm = Some((pa.translation - pb.translation).norm());
                }
                (None, None) => {}
                (Some(_), None) => c.failures.push("the new reply has no pose".into()),
                (None, Some(_)) => c
                    .failures
                    .push("the new reply has a pose; the recorded had none".into()),
            }
            if let (Some(qa), Some(qb)) = (plane(a), plane(b)) {
                c.plane_delta_deg =
                    Some(rotation_error(&qa.frame.rotation, &qb.frame.rotation).to_degrees());
                c.plane_offset_mm = Some((qa.origin() - qb.origin()).norm());
            }
            let rot = c
                .rotation_delta_deg
                .into_iter()
                .chain(c.plane_delta_deg)
                .fold(0.0, f64::max);
            let trans = c
                .translation_delta_mm
                .into_iter()
                .chain(c.plane_offset_mm)
                .fold(0.0, f64::max);
            if rot > th.max_rot_deg {
                c.failures.push(format!(
                    "rotation moved {rot:.3}° (limit {}°)",
                    th.max_rot_deg
                ));
            }
            if trans > th.max_trans_mm {
                c.failures.push(format!(
                    "translation moved {trans:.3} mm (limit {} mm)",
                    th.max_trans_mm
                ));
            }
        }
        _ => {}
    }
    c
}

/// The regression report over a whole recording.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub recording: String,
    pub session_id: String,
    pub recorded_model: String,
    pub model: String,
    pub thresholds: Thresholds,
    pub navigators: usize,
    pub compared: usize,
    pub identical: usize,
    pub skipped: usize,
    pub status_changes: usize,
    pub max_rotation_delta_deg: f64,
    pub max_translation_delta_mm: f64,
    pub failed: usize,
    /// Why the recording was read only in part (see [`Recording::truncated`]).
    pub truncated: Option<String>,
    pub comparisons: Vec<Comparison>,
}

impl ReplayReport {
    /// Compares each recorded answer with its replayed `outcomes` (one per
    /// exchange, in order) and builds the report.
    pub fn from_outcomes(
        path: &str,
        recording: &Recording,
        model: &str,
        thresholds: Thresholds,
        outcomes: &[Option<Outcome>],
    ) -> ReplayReport {
        let comparisons = recording
            .exchanges
            .iter()
            .zip(outcomes)
            .map(|(x, new)| {
                compare(
                    x.navigator.index,
                    recorded_outcome(&x.recorded).as_ref(),
                    new.as_ref(),
                    &thresholds,
                )
            })
            .collect();
        Self::build(path, recording, model, thresholds, comparisons)
    }

    pub fn build(
        path: &str,
        recording: &Recording,
        model: &str,
        thresholds: Thresholds,
        comparisons: Vec<Comparison>,
    ) -> ReplayReport {
        let compared: Vec<&Comparison> =
            comparisons.iter().filter(|c| c.skipped.is_none()).collect();
        let max = |f: &dyn Fn(&Comparison) -> [Option<f64>; 2]| {
            compared
                .iter()
                .flat_map(|c| f(c))
                .flatten()
                .fold(0.0, f64::max)
        };
        ReplayReport {
            recording: path.to_string(),
            session_id: recording.started.session_id.clone(),
            recorded_model: recording.started.model_id.clone(),
            model: model.to_string(),
            thresholds,
            navigators: comparisons.len(),
            compared: compared.len(),
            identical: compared.iter().filter(|c| c.identical).count(),
            skipped: comparisons.len() - compared.len(),
            status_changes: compared
                .iter()
                .filter(|c| c.recorded_status != c.new_status)
                .count(),
            max_rotation_delta_deg: max(&|c| [c.rotation_delta_deg, c.plane_delta_deg]),
            max_translation_delta_mm: max(&|c| [c.translation_delta_mm, c.plane_offset_mm]),
            failed: compared.iter().filter(|c| !c.failures.is_empty()).count(),
            truncated: recording.truncated.clone(),
            comparisons,
        }
    }

    pub fn passed(&self) -> bool {
        self.failed == 0
    }

    pub fn text(&self) -> String {
        let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.4}"));
        let mut s = format!(
            "replay of {} (session {}, recorded with model {}, now {})\n",
            self.recording, self.session_id, self.recorded_model, self.model
        );
        if let Some(why) = &self.truncated {
            s.push_str(&format!("recording cut off: {why}\n"));
        }
        s.push_str(&format!(
            "{:>4} {:<15} {:<15} {:>9} {:>9} {:>9} {:>9}  {}\n",
            "k", "recorded", "now", "pose Δ°", "pose Δmm", "plane Δ°", "plane Δmm", "verdict"
        ));
        for c in &self.comparisons {
            let verdict = if let Some(why) = &c.skipped {
                format!("skipped: {why}")
            } else if !c.failures.is_empty() {
                format!("FAIL: {}", c.failures.join("; "))
            } else if c.identical {
                "identical".into()
            } else {
                "within limits".into()
            };
            s.push_str(&format!(
                "{:>4} {:<15} {:<15} {:>9} {:>9} {:>9} {:>9}  {}\n",
                c.index,
                c.recorded_status,
                c.new_status,
                opt(c.rotation_delta_deg),
                opt(c.translation_delta_mm),
                opt(c.plane_delta_deg),
                opt(c.plane_offset_mm),
                verdict
            ));
        }
        s.push_str(&format!(
            "{} navigators: {} compared ({} identical), {} skipped, {} status changes; \
             largest change {:.4}° / {:.4} mm (limits {}° / {} mm)\n",
            self.navigators,
            self.compared,
            self.identical,
            self.skipped,
            self.status_changes,
            self.max_rotation_delta_deg,
            self.max_translation_delta_mm,
            self.thresholds.max_rot_deg,
            self.thresholds.max_trans_mm
        ));
        s.push_str(&if self.passed() {
            "PASS: no regression beyond the limits\n".to_string()
        } else {
            format!("FAIL: {} navigators beyond the limits\n", self.failed)
        });
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recorder::Recorder;
    use e3pose_core::nalgebra::{Rotation3, Vector3};
    use e3pose_core::{Plane, Pose};
    use e3pose_proto::convert::{plane_to_wire, pose_to_wire};

    fn prescription(index: u32, status: v1::Status, pose: Option<Pose>) -> v1::Prescription {
        v1::Prescription {
            session_id: "s".into(),
            index,
            status: status as i32,
            pose: pose.as_ref().map(pose_to_wire),
            next_plane: pose.as_ref().map(|p| plane_to_wire(&Plane::new(*p))),
            timings: Some(v1::StageTimings {
                total_ms: 12.0 + index as f64,
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    fn pose(deg: f64, x: f64) -> Pose {
        Pose::new(
            Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()),
            Vector3::new(x, 2.0, 3.0),
        )
    }

    fn cmp(a: &v1::Prescription, b: &v1::Prescription, th: &Thresholds) -> Comparison {
        compare(
            a.index,
            Some(&Outcome::Prescription(Box::new(a.clone()))),
            Some(&Outcome::Prescription(Box::new(b.clone()))),
            th,
        )
    }

    #[test]
    fn thresholds_decide_what_is_a_regression() {
        let th = Thresholds::default();
        let a = prescription(0, v1::Status::Ok, Some(pose(10.0, 1.0)));
        // Only the timings differ: identical.
        let mut same = a.clone();
        same.timings = None;
        let c = cmp(&a, &same, &th);
        assert!(c.identical && c.failures.is_empty(), "{c:?}");
        // Within the limits: not identical, but passes.
        let near = prescription(0, v1::Status::Ok, Some(pose(10.5, 1.5)));
        let c = cmp(&a, &near, &th);
        assert!(!c.identical && c.failures.is_empty(), "{c:?}");
        assert!((c.rotation_delta_deg.expect("rot") - 0.5).abs() < 1e-6);
        assert!((c.translation_delta_mm.expect("trans") - 0.5).abs() < 1e-9);
        // Beyond the rotation limit, then the translation limit.
        let c = cmp(
            &a,
            &prescription(0, v1::Status::Ok, Some(pose(12.0, 1.0))),
            &th,
        );
        assert_eq!(c.failures.len(), 1, "{c:?}");
        assert!(c.failures[0].contains("rotation"));
        let c = cmp(
            &a,
            &prescription(0, v1::Status::Ok, Some(pose(10.0, 4.0))),
            &th,
        );
        assert!(
            c.failures.iter().any(|f| f.contains("translation")),
            "{c:?}"
        );
        // A status change fails unless allowed.
        let fb = prescription(0, v1::Status::Fallback, Some(pose(10.0, 1.0)));
        assert_eq!(cmp(&a, &fb, &th).failures, vec!["status OK -> FALLBACK"]);
        let lenient = Thresholds {
            allow_status_changes: true,
            ..th
        };
        assert!(cmp(&a, &fb, &lenient).failures.is_empty());
        // A pose that disappears fails even when statuses may change.
        let err = prescription(0, v1::Status::Error, None);
        assert!(!cmp(&a, &err, &lenient).failures.is_empty());
    }

    #[test]
    fn a_refusal_matches_the_streams_invalid_navigator_reply() {
        let th = Thresholds::default();
        let mut streamed = prescription(3, v1::Status::Error, None);
        streamed.reason = "invalid navigator: voxel 1 is not finite".into();
        let c = compare(
            3,
            Some(&Outcome::Refused("voxel 1 is not finite".into())),
            Some(&Outcome::Prescription(Box::new(streamed))),
            &th,
        );
        assert!(c.identical && c.failures.is_empty(), "{c:?}");
        // A refusal that now gets a prescription is a status change.
        let ok = prescription(3, v1::Status::Ok, Some(pose(0.0, 0.0)));
        let c = compare(
            3,
            Some(&Outcome::Refused("x".into())),
            Some(&Outcome::Prescription(Box::new(ok))),
            &th,
        );
        assert!(!c.failures.is_empty());
        // Nothing to compare: skipped, and not a failure.
        let c = compare(4, None, None, &th);
        assert!(c.skipped.is_some() && c.failures.is_empty());
    }

    #[test]
    fn report_counts_and_fails() {
        let th = Thresholds::default();
        let a = prescription(0, v1::Status::Ok, Some(pose(10.0, 1.0)));
        let comparisons = vec![
            cmp(&a, &a, &th),
            cmp(
                &a,
                &prescription(1, v1::Status::Ok, Some(pose(14.0, 1.0))),
                &th,
            ),
            compare(2, None, None, &th),
        ];
        let recording = Recording {
            started: v1::SessionStarted::default(),
            exchanges: Vec::new(),
            ended: None,
            truncated: None,
        };
        let r = ReplayReport::build("f.mcap", &recording, "m", th, comparisons);
        assert_eq!(
            (r.navigators, r.compared, r.identical, r.skipped, r.failed),
            (3, 2, 1, 1, 1)
        );
        assert!((r.max_rotation_delta_deg - 4.0).abs() < 1e-6);
        assert!(!r.passed());
        assert!(r.text().contains("FAIL"));
    }

    fn counter() -> crate::recorder::RecorderHooks {
        crate::recorder::RecorderHooks::unregistered(crate::recorder::Fsync::Exchange)
    }

    fn navigator(index: u32) -> v1::Navigator {
        v1::Navigator {
            session_id: "s".into(),
            index,
            ..Default::default()
        }
    }

    fn write_recording(dir: &Path, id: &str, with_session: bool) -> PathBuf {
        let r = Recorder::create(dir, id, counter()).expect("recorder");
        if with_session {
            r.session_started(&v1::SessionStarted {
                session_id: id.into(),
                ..Default::default()
            });
        }
        r.navigator(&navigator(0));
        r.prescription(&prescription(0, v1::Status::Ok, Some(pose(1.0, 1.0))));
        r.navigator(&navigator(1));
        r.error(&v1::RecordedError {
            session_id: id.into(),
            index: 1,
            code: "InvalidArgument".into(),
            reason: "dims must have 3 entries (i, j, k), got 0".into(),
            unix_s: 0.0,
        });
        r.navigator(&navigator(2));
        let path = r.path().to_path_buf();
        r.close(&v1::SessionEnded::default());
        path
    }

    use std::path::PathBuf;

    #[test]
    fn a_recording_cut_off_by_a_crash_replays_what_it_holds() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = write_recording(dir.path(), "crash", true);
        let good = std::fs::read(&path).expect("read");
        let whole = Recording::parse(&good, "crash.mcap").expect("whole file");
        assert!(whole.truncated.is_none());
        assert!(!whole.exchanges.is_empty());
        // Only the footer lost: every exchange is still there.
        let cut = Recording::parse(&good[..good.len() - 20], "crash.mcap").expect("footer cut");
        let why = cut.truncated.as_deref().expect("the cut is reported");
        assert!(why.contains("stops mid-record"), "{why}");
        assert_eq!(cut.exchanges.len(), whole.exchanges.len());
        assert_eq!(cut.exchanges[0].navigator, whole.exchanges[0].navigator);
        // Every cut after the session message reads a prefix of the exchanges,
        // in order, and says it was cut.
        let first_cut = (16..good.len())
            .find(|&k| Recording::parse(&good[..k], "crash.mcap").is_ok())
            .expect("some prefix holds the session");
        for keep in (first_cut..good.len()).step_by(97) {
            let r = Recording::parse(&good[..keep], "crash.mcap").expect("a readable prefix");
            assert!(r.truncated.is_some(), "cut at {keep} not reported");
            assert!(r.exchanges.len() <= whole.exchanges.len());
            for (a, b) in r.exchanges.iter().zip(&whole.exchanges) {
                assert_eq!(a.navigator.index, b.navigator.index, "cut at {keep}");
            }
        }
        let report =
            ReplayReport::build("crash.mcap", &cut, "m", Thresholds::default(), Vec::new());
        assert!(
            report.text().contains("recording cut off"),
            "{}",
            report.text()
        );
    }

    /// A finished recording cut at every byte of its last two exchange
    /// chunks and of what follows them (the closing chunk, the summary, the
    /// footer): each prefix replays exactly the exchanges whose chunk is
    /// whole, with the answers the whole file holds, and says it was cut.
    #[test]
    fn every_cut_in_the_last_two_exchange_chunks_keeps_exactly_the_whole_exchanges() {
        let dir = tempfile::tempdir().expect("tempdir");
        let r = Recorder::create(dir.path(), "cuts", counter()).expect("recorder");
        r.session_started(&v1::SessionStarted {
            session_id: "cuts".into(),
            ..Default::default()
        });
        let exchanges = 5u32;
        for k in 0..exchanges {
            r.navigator(&v1::Navigator {
                voxels: crate::recorder::full_disk::incompressible(600, u64::from(k)),
                ..navigator(k)
            });
            r.prescription(&prescription(
                k,
                v1::Status::Ok,
                Some(pose(f64::from(k), 1.0)),
            ));
        }
        let path = r.path().to_path_buf();
        r.close(&v1::SessionEnded::default());
        let bytes = std::fs::read(&path).expect("read");
        let whole = Recording::parse(&bytes, "cuts.mcap").expect("whole file");
        assert_eq!(whole.exchanges.len(), exchanges as usize);

        // Where each exchange's chunk ends: the chunk that holds its answer.
        let summary = mcap::Summary::read(&bytes)
            .expect("summary")
            .expect("a finished file has a summary");
        let mut chunks: Vec<(u64, u64)> = summary
            .chunk_indexes
            .iter()
            .map(|c| (c.chunk_start_offset, c.chunk_start_offset + c.chunk_length))
            .collect();
        chunks.sort_unstable();
        let mut answered_by_end = Vec::new();
        for index in &summary.chunk_indexes {
            let end = index.chunk_start_offset + index.chunk_length;
            for m in summary.stream_chunk(&bytes, index).expect("chunk") {
                let m = m.expect("message");
                if m.channel.topic == "/prescription" {
                    let p = v1::Prescription::decode(&m.data[..]).expect("prescription");
                    answered_by_end.push((end, p.index));
                }
            }
        }
        assert_eq!(
            answered_by_end.len(),
            exchanges as usize,
            "one answer per exchange"
        );
        let exchange_ends: Vec<u64> = {
            let mut e: Vec<u64> = answered_by_end.iter().map(|&(end, _)| end).collect();
            e.dedup();
            e
        };
        assert_eq!(
            exchange_ends.len(),
            exchanges as usize,
            "each exchange closes a chunk of its own"
        );
        let second_last_start = chunks
            .iter()
            .find(|&&(_, end)| end == exchange_ends[exchange_ends.len() - 2])
            .map(|&(start, _)| start)
            .expect("the second-to-last exchange's chunk");

        for keep in second_last_start as usize..bytes.len() {
            let cut = Recording::parse(&bytes[..keep], "cuts.mcap")
                .unwrap_or_else(|e| panic!("cut at {keep}: {e}"));
            assert!(cut.truncated.is_some(), "cut at {keep} not reported");
            let want: Vec<u32> = answered_by_end
                .iter()
                .filter(|&&(end, _)| end as usize <= keep)
                .map(|&(_, index)| index)
                .collect();
            let got: Vec<u32> = cut.exchanges.iter().map(|e| e.navigator.index).collect();
            assert_eq!(got, want, "cut at {keep}");
            for (a, b) in cut.exchanges.iter().zip(&whole.exchanges) {
                assert_eq!(a.navigator, b.navigator, "cut at {keep}");
                assert_eq!(a.recorded, b.recorded, "cut at {keep}");
            }
        }
    }

    #[test]
    fn a_recording_reads_back_as_exchanges() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = write_recording(dir.path(), "good", true);
        let rec = Recording::read(&path).expect("readable");
        assert_eq!(rec.started.session_id, "good");
        assert_eq!(rec.exchanges.len(), 3);
        assert!(matches!(rec.exchanges[0].recorded, Recorded::Prescription(ref p) if p.index == 0));
        assert!(matches!(rec.exchanges[1].recorded, Recorded::Refused(ref e) if e.index == 1));
        assert_eq!(rec.exchanges[2].recorded, Recorded::Missing);
        assert!(rec.ended.is_some());
    }

    #[test]
    fn malformed_recordings_are_refused_with_a_reason() {
        let dir = tempfile::tempdir().expect("tempdir");
        let garbage = dir.path().join("garbage.mcap");
        std::fs::write(&garbage, b"this is not an MCAP file at all").expect("write");
        let e = Recording::read(&garbage).expect_err("garbage");
        assert!(matches!(e, ReplayError::NotMcap { .. }), "{e}");
        assert!(e.to_string().contains("garbage.mcap"), "{e}");

        let missing = Recording::read(&dir.path().join("absent.mcap")).expect_err("absent");
        assert!(matches!(missing, ReplayError::Io { .. }), "{missing}");

        // Cut inside the header: nothing to replay.
        let good = std::fs::read(write_recording(dir.path(), "cut", true)).expect("read");
        let e = Recording::parse(&good[..12], "cut.mcap").expect_err("header only");
        assert!(matches!(e, ReplayError::NotMcap { .. }), "{e}");
        assert!(e.to_string().contains("cut.mcap"), "{e}");

        let no_session = write_recording(dir.path(), "nosession", false);
        let e = Recording::read(&no_session).expect_err("no session");
        assert!(matches!(e, ReplayError::NoSession { .. }), "{e}");

        let r = Recorder::create(dir.path(), "orphan", counter()).expect("recorder");
        r.session_started(&v1::SessionStarted::default());
        r.prescription(&prescription(0, v1::Status::Ok, None));
        let orphan = r.path().to_path_buf();
        r.close(&v1::SessionEnded::default());
        let e = Recording::read(&orphan).expect_err("orphan answer");
        assert!(
            matches!(e, ReplayError::BadMessage { ref topic, .. } if topic == "/prescription"),
            "{e}"
        );
    }
}
