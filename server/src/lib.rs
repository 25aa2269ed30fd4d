//! The e3pose daemon as a library: the pose pipeline, and (in later modules)
//! sessions, interfaces, recording and replay.

pub mod pipeline;
