//! e3pose core
