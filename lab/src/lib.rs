//! The e3pose lab: tools that need both the engine (or the daemon) and the
//! simulator, kept out of the daemon so that the binary deployed beside the
//! scanner never links the simulator.
//!
//! - [`demo`]: the daemon on loopback and a short simulated closed-loop scan
//!   against it over the real gRPC stack.
//! - [`sensitivity`]: the rotation-error sensitivity study, in-process.
//! - [`replay_live`]: a recorded session sent to a live server.

pub mod demo;
pub mod replay_live;
pub mod sensitivity;
