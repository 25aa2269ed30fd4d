//! The e3pose daemon as a library: sessions, the worker pool, the gRPC and
//! HTTP interfaces, the scanner bridges (ERTI, MRD), MCAP recording (with
//! Foxglove views, and an optional live Foxglove WebSocket view) and
//! in-process replay, the optional bearer token and TLS, and the pre-exam
//! check. The pose pipeline and its rules are `e3pose-engine`; the tools that
//! also need the simulator (demo, sensitivity, live replay) are `e3pose-lab`.

pub mod app;
pub mod bench;
pub mod bridge;
pub mod check;
pub mod cli;
pub mod config;
pub mod connection_cap;
pub mod convert;
pub mod coverage;
pub mod dashboard;
pub mod estimate;
pub mod grpc;
pub mod grpc_listener;
pub mod http;
pub mod http_listener;
pub mod live;
pub mod metrics;
pub mod observers;
pub mod recorder;
pub mod replay;
pub mod security;
pub mod serve;
pub mod session;
pub mod tls;
pub mod untrusted;
pub mod views;
pub mod worker;
