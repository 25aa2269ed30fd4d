//! The soak over stand-in servers that name a model per session: the report
//! records each session's model and the run's one model, and sessions on
//! different models fail the run with an error that keeps the report.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use e3pose_client_sim::link::{Closed, LinkError, PoseLink};
use e3pose_client_sim::soak::{SessionModel, SoakConfig, SoakError, report_text, run_soak};
use e3pose_proto::v1;

/// Opens session `s<scanner>` on `model` and answers every navigator OK.
struct Named {
    scanner: usize,
    model: String,
}

impl PoseLink for Named {
    async fn open(
        &mut self,
        _: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        Ok(v1::StartSessionResponse {
            session_id: format!("s{}", self.scanner),
            model_id: self.model.clone(),
            ..Default::default()
        })
    }

    async fn exchange(&mut self, nav: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        Ok(v1::Prescription {
            session_id: nav.session_id,
            index: nav.index,
            status: v1::Status::Ok as i32,
            // what the replies say is not what the report records
            model_id: "reply-model".into(),
            ..Default::default()
        })
    }

    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        Vec::new()
    }

    async fn close(&mut self) -> Result<Closed, LinkError> {
        Ok(Closed::default())
    }
}

fn config(sessions: usize) -> SoakConfig {
    SoakConfig {
        sessions,
        concurrency: sessions,
        duration: Duration::from_millis(40),
        tr_s: 0.02,
        record: Some(false),
    }
}

/// Runs the soak with scanner k's link from `link(k)` (connections are made
/// in scanner order).
async fn soak(
    sessions: usize,
    link: impl Fn(usize) -> Result<Named, LinkError> + Send + Sync + 'static,
) -> Result<e3pose_client_sim::soak::SoakReport, SoakError> {
    let next = Arc::new(AtomicUsize::new(0));
    let link = Arc::new(link);
    run_soak(
        move || {
            let k = next.fetch_add(1, Ordering::SeqCst);
            let link = link.clone();
            async move { link(k) }
        },
        &config(sessions),
        Arc::new(vec![v1::Navigator::default()]),
        Arc::new(|_, _| {}),
    )
    .await
}

fn opened(scanner: usize, model: &str) -> SessionModel {
    SessionModel {
        scanner,
        session_id: Some(format!("s{scanner}")),
        model_id: Some(model.into()),
    }
}

#[tokio::test]
async fn the_report_records_the_model_each_session_ran_on() {
    let report = soak(3, |scanner| {
        Ok(Named {
            scanner,
            model: "e3pose-test-7".into(),
        })
    })
    .await
    .expect("one model");
    assert!(report.passed(), "{}", report_text(&report));
    assert_eq!(report.requests, 3 * 2);
    assert_eq!(report.model_id.as_deref(), Some("e3pose-test-7"));
    assert_eq!(
        report.session_models,
        (0..3)
            .map(|k| opened(k, "e3pose-test-7"))
            .collect::<Vec<_>>()
    );
    // soak.json is this report serialised
    let json = serde_json::to_value(&report).expect("json");
    assert_eq!(json["model_id"], "e3pose-test-7");
    assert_eq!(json["session_models"][2]["session_id"], "s2");
    assert_eq!(json["session_models"][2]["model_id"], "e3pose-test-7");
    assert!(
        report_text(&report).contains("model: e3pose-test-7\n"),
        "{}",
        report_text(&report)
    );
}

#[tokio::test]
async fn sessions_on_different_models_fail_the_run_and_keep_the_report() {
    let result = soak(3, |scanner| {
        Ok(Named {
            scanner,
            model: if scanner == 1 { "model-b" } else { "model-a" }.into(),
        })
    })
    .await;
    let Err(e) = result else {
        panic!("a soak over two models passed")
    };
    let message = e.to_string();
    assert!(
        message.contains("different models")
            && message.contains("\"model-a\" (scanners 0, 2)")
            && message.contains("\"model-b\" (scanners 1)"),
        "{message}"
    );
    let SoakError::MixedModels { models, report } = e else {
        panic!("not MixedModels: {message}")
    };
    assert_eq!(models.len(), 2);
    assert_eq!(report.model_id, None);
    assert_eq!(
        report.session_models,
        [
            opened(0, "model-a"),
            opened(1, "model-b"),
            opened(2, "model-a")
        ]
    );
    // the run itself went through: every navigator answered
    assert!(report.passed(), "{}", report_text(&report));
    assert!(report_text(&report).contains("model: MIXED"));
}

#[tokio::test]
async fn a_session_that_never_opened_names_no_model() {
    let report = soak(2, |scanner| {
        if scanner == 0 {
            Err(LinkError::Connect {
                addr: "nowhere:1".into(),
                reason: "refused".into(),
            })
        } else {
            Ok(Named {
                scanner,
                model: "e3pose-test-7".into(),
            })
        }
    })
    .await
    .expect("one model among the opened sessions");
    assert_eq!(report.link_errors, 1);
    assert_eq!(report.model_id.as_deref(), Some("e3pose-test-7"));
    assert_eq!(
        report.session_models,
        [
            SessionModel {
                scanner: 0,
                session_id: None,
                model_id: None,
            },
            opened(1, "e3pose-test-7"),
        ]
    );
}
