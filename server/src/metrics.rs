//! Prometheus metrics: per-stage latency, replies by status, queue depth.

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge,
    IntGaugeVec, Opts, Registry, TextEncoder,
};

#[derive(Debug, Clone)]
pub struct Metrics {
    registry: Registry,
    pub stage_seconds: HistogramVec,
    pub replies: IntCounterVec,
    pub navigators: IntCounter,
    pub rejected: IntCounterVec,
    pub queue_depth: IntGauge,
    pub sessions_open: IntGauge,
    pub recording_dropped: IntCounter,
    /// Recordings stopped by a failed write (a full disk).
    pub recording_failures: IntCounter,
    pub backend_info: IntCounterVec,
    pub bridge_errors: IntCounterVec,
    /// The GPU adapter in use (value 1), absent on the CPU backend.
    pub gpu_adapter_info: IntGaugeVec,
    /// Workers that left the GPU for the CPU after a device failure.
    pub backend_fallbacks: IntCounter,
    /// Calibrated P(rotation error > 30°) of each estimate.
    pub miss_probability: Histogram,
    /// Replies by where their pose came from (estimate, confirmed, tracked, predicted).
    pub pose_sources: IntCounterVec,
    /// Navigators the coverage observer could not take (its queue was full).
    pub coverage_missed: IntCounter,
    /// Coverage observer work per job ("observe", "query").
    pub coverage_seconds: HistogramVec,
    /// HTTP connections closed on arrival: the listener held its maximum.
    pub http_refused: IntCounter,
    /// gRPC connections closed on arrival: the listener held its maximum.
    pub grpc_refused: IntCounter,
}

/// Buckets from 1 ms to 2 s, dense around the 1 s budget.
const BUCKETS: &[f64] = &[
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.75, 0.9,
    1.0, 1.25, 1.5, 2.0,
];

impl Metrics {
    pub fn new() -> Self {
        let registry =
            Registry::new_custom(Some("e3pose".into()), None).expect("static prefix is valid");
        let stage_seconds = HistogramVec::new(
            HistogramOpts::new("stage_seconds", "Wall time per pipeline stage (queue, decode, preprocess, segment, crop, rotate, confidence, total)")
                .buckets(BUCKETS.to_vec()),
            &["stage"],
        )
        .expect("static metric");
        let replies = IntCounterVec::new(
            Opts::new("replies_total", "Prescriptions sent, by status"),
            &["status"],
        )
        .expect("static metric");
        let navigators =
            IntCounter::new("navigators_total", "Navigators received").expect("static metric");
        let rejected = IntCounterVec::new(
            Opts::new(
                "rejected_total",
                "Requests refused before processing, by gRPC code",
            ),
            &["code"],
        )
        .expect("static metric");
        let queue_depth =
            IntGauge::new("queue_depth", "Navigators waiting for a worker").expect("static metric");
        let sessions_open = IntGauge::new("sessions_open", "Open sessions").expect("static metric");
        let recording_dropped = IntCounter::new(
            "recording_dropped_total",
            "Messages the recorder could not keep up with",
        )
        .expect("static metric");
        let recording_failures = IntCounter::new(
            "recording_failures_total",
            "Recordings stopped by a write that failed (a full disk): those sessions' later replies say they were not recorded",
        )
        .expect("static metric");
        let backend_info = IntCounterVec::new(
            Opts::new("backend_info", "The compute backend in use (value 1)"),
            &["backend", "model"],
        )
        .expect("static metric");
        let bridge_errors = IntCounterVec::new(
            Opts::new(
                "bridge_errors_total",
                "Scanner bridge messages refused (bad bytes, sizes, timeouts), by protocol and kind",
            ),
            &["protocol", "kind"],
        )
        .expect("static metric");
        let gpu_adapter_info = IntGaugeVec::new(
            Opts::new(
                "gpu_adapter_info",
                "The GPU adapter the backend runs on (value 1)",
            ),
            &["name", "device_type", "driver", "api"],
        )
        .expect("static metric");
        let backend_fallbacks = IntCounter::new(
            "backend_fallbacks_total",
            "Workers switched from the GPU to the CPU backend after a device failure",
        )
        .expect("static metric");
        let miss_probability = Histogram::with_opts(
            HistogramOpts::new(
                "miss_probability",
                "Calibrated probability that an estimate's rotation error exceeds 30 degrees",
            )
            .buckets(vec![
                0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99,
            ]),
        )
        .expect("static metric");
        let pose_sources = IntCounterVec::new(
            Opts::new(
                "pose_source_total",
                "Replies by where their pose came from (POSE_SOURCE_ESTIMATE, _CONFIRMED, _TRACKED, _PREDICTED)",
            ),
            &["source"],
        )
        .expect("static metric");
        let coverage_missed = IntCounter::new(
            "coverage_missed_total",
            "Navigators the coverage observer could not take (queue full); their slices are missing from the coverage estimate",
        )
        .expect("static metric");
        let coverage_seconds = HistogramVec::new(
            HistogramOpts::new(
                "coverage_seconds",
                "Coverage observer time per job, off the worker threads (observe, query)",
            )
            .buckets(BUCKETS.to_vec()),
            &["job"],
        )
        .expect("static metric");
        let http_refused = IntCounter::new(
            "http_connections_refused_total",
            "HTTP connections closed on arrival because limits.http_max_connections were open",
        )
        .expect("static metric");
        let grpc_refused = IntCounter::new(
            "grpc_connections_refused_total",
            "gRPC connections closed on arrival because limits.grpc_max_connections were open",
        )
        .expect("static metric");
        for c in [
            Box::new(stage_seconds.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(replies.clone()),
            Box::new(navigators.clone()),
            Box::new(rejected.clone()),
            Box::new(queue_depth.clone()),
            Box::new(sessions_open.clone()),
            Box::new(recording_dropped.clone()),
            Box::new(recording_failures.clone()),
            Box::new(backend_info.clone()),
            Box::new(bridge_errors.clone()),
            Box::new(gpu_adapter_info.clone()),
            Box::new(backend_fallbacks.clone()),
            Box::new(miss_probability.clone()),
            Box::new(pose_sources.clone()),
            Box::new(coverage_missed.clone()),
            Box::new(coverage_seconds.clone()),
            Box::new(http_refused.clone()),
            Box::new(grpc_refused.clone()),
        ] {
            registry.register(c).expect("unique metric names");
        }
        Self {
            registry,
            stage_seconds,
            replies,
            navigators,
            rejected,
            queue_depth,
            sessions_open,
            recording_dropped,
            recording_failures,
            backend_info,
            bridge_errors,
            gpu_adapter_info,
            backend_fallbacks,
            miss_probability,
            pose_sources,
            coverage_missed,
            coverage_seconds,
            http_refused,
            grpc_refused,
        }
    }

    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        if TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .is_err()
        {
            return String::new();
        }
        String::from_utf8(buf).unwrap_or_default()
    }

    pub fn observe_stage(&self, stage: &str, seconds: f64) {
        self.stage_seconds
            .with_label_values(&[stage])
            .observe(seconds);
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
