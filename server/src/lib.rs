//! The e3pose daemon as a library: the pose pipeline, sessions and their
//! safety rules, the worker pool, the gRPC and HTTP interfaces, the scanner
//! bridges (ERTI, MRD), MCAP recording and replay, the loopback demo, the
//! optional bearer token and TLS, and the pre-exam check.

pub mod bench;
pub mod bridge;
pub mod check;
pub mod config;
pub mod convert;
pub mod dashboard;
pub mod demo;
pub mod estimate;
pub mod grpc;
pub mod http;
pub mod metrics;
pub mod recorder;
pub mod replay;
pub mod security;
pub mod sensitivity;
pub mod serve;
pub mod session;
pub mod tls;
pub mod untrusted;
pub mod worker;
