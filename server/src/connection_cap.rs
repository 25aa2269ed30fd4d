//! How many connections a listener holds at once (the HTTP and gRPC
//! listeners): a connection beyond the cap is refused on arrival, counted and
//! logged; an admitted one keeps its place until its permit is dropped.

use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

#[derive(Debug, Clone)]
pub struct ConnectionCap {
    permits: Arc<Semaphore>,
    max: usize,
    refused: prometheus::IntCounter,
    /// The listener, in the log line ("HTTP", "gRPC").
    listener: &'static str,
}

impl ConnectionCap {
    pub fn new(listener: &'static str, max: usize, refused: prometheus::IntCounter) -> Self {
        Self {
            permits: Arc::new(Semaphore::new(max)),
            max,
            refused,
            listener,
        }
    }

    /// A place for one more connection, or `None` (counted and logged) when
    /// the listener is full.
    pub fn admit(&self) -> Option<OwnedSemaphorePermit> {
        let permit = self.permits.clone().try_acquire_owned().ok();
        if permit.is_none() {
            self.refused.inc();
            tracing::warn!(
                listener = self.listener,
                max = self.max,
                "connection refused: the listener holds its maximum of open connections"
            );
        }
        permit
    }
}
