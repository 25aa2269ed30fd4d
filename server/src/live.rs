//! The optional live Foxglove view (`[foxglove] live = true`): a Foxglove
//! WebSocket server (the `foxglove` crate's) that streams the Foxglove views
//! of every exchange ([`crate::views`]) and the `/prescription` records as
//! they happen, so a physicist can watch a scan in the Foxglove app.
//!
//! It never holds up a reply: the observers hand it what they already have
//! (the encoded navigator, the prescription, the brain mask) through a
//! bounded channel with `try_send` (a full channel drops the exchange and
//! counts it), and only while a client is connected. One thread of its own
//! decodes, builds the views and logs them to the SDK's channels. Nothing
//! of the volume data is ever written to the log.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use bytes::Bytes;
use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use e3pose_core::Plane;
use e3pose_proto::{FILE_DESCRIPTOR_SET, v1};
use parking_lot::Mutex;
use prost::Message;
use thiserror::Error;

use crate::views::{MaskView, SessionViews, View, ViewTopic, mask_grid};

/// Exchanges that may wait for the live thread; beyond this they are dropped.
pub const LIVE_QUEUE: usize = 16;
/// Messages the WebSocket server holds for one slow client before it drops
/// the oldest (about ten exchanges; the SDK's default, 1024, could hold
/// gigabytes of voxel grids).
pub const CLIENT_BACKLOG: usize = 64;

#[derive(Debug, Error)]
pub enum LiveError {
    #[error("foxglove live view: {0}")]
    Foxglove(#[from] foxglove::FoxgloveError),
    #[error("foxglove live view: cannot start its thread: {0}")]
    Thread(#[source] std::io::Error),
}

#[derive(Debug)]
enum LiveEntry {
    Session {
        id: String,
        planned: Vec<Plane>,
        thickness_mm: f64,
    },
    Exchange {
        id: String,
        navigator: Option<Bytes>,
        prescription: Box<v1::Prescription>,
    },
    Mask {
        id: String,
        view: Arc<MaskView>,
    },
    End {
        id: String,
    },
}

struct Shared {
    /// Binds the channels to the server: they disconnect when it drops.
    _context: Arc<foxglove::Context>,
    server: Mutex<Option<foxglove::WebSocketServerHandle>>,
    dropped: AtomicU64,
    addr: SocketAddr,
}

/// A handle on the live view (cheap to clone).
#[derive(Clone)]
pub struct LiveView {
    tx: Sender<LiveEntry>,
    shared: Arc<Shared>,
}

impl std::fmt::Debug for LiveView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveView")
            .field("addr", &self.shared.addr)
            .finish()
    }
}

/// The SDK channels the live thread logs to.
struct Channels {
    views: Vec<Arc<foxglove::RawChannel>>,
    prescription: Arc<foxglove::RawChannel>,
}

impl Channels {
    fn new(ctx: &Arc<foxglove::Context>) -> Result<Self, foxglove::FoxgloveError> {
        let views = ViewTopic::ALL
            .iter()
            .map(|t| {
                ctx.channel_builder(t.name())
                    .message_encoding("protobuf")
                    .schema(t.schema())
                    .build_raw()
            })
            .collect::<Result<Vec<_>, _>>()?;
        let prescription = ctx
            .channel_builder("/prescription")
            .message_encoding("protobuf")
            .schema(foxglove::Schema::new(
                "e3pose.v1.Prescription",
                "protobuf",
                FILE_DESCRIPTOR_SET,
            ))
            .build_raw()?;
        Ok(Self {
            views,
            prescription,
        })
    }

    fn log(&self, v: &View) {
        let channel = &self.views[v.topic().index()];
        if channel.has_sinks() {
            channel.log(&v.encode());
        }
    }
}

impl LiveView {
    /// Starts the WebSocket server on `addr` (inside the current tokio
    /// runtime) and the thread that feeds it.
    pub async fn start(addr: SocketAddr) -> Result<Self, LiveError> {
        let ctx = foxglove::Context::new();
        let channels = Channels::new(&ctx)?;
        let server = foxglove::WebSocketServer::new()
            .name(concat!("e3pose ", env!("CARGO_PKG_VERSION")))
            .bind(addr.ip().to_string(), addr.port())
            .message_backlog_size(CLIENT_BACKLOG)
            .context(&ctx)
            .start()
            .await?;
        let bound = SocketAddr::new(addr.ip(), server.port());
        let (tx, rx) = bounded(LIVE_QUEUE);
        std::thread::Builder::new()
            .name("foxglove-live".into())
            .spawn(move || feed(&rx, &channels))
            .map_err(LiveError::Thread)?;
        tracing::info!(addr = %bound, "Foxglove live view listening (ws://{bound})");
        Ok(Self {
            tx,
            shared: Arc::new(Shared {
                _context: ctx,
                server: Mutex::new(Some(server)),
                dropped: AtomicU64::new(0),
                addr: bound,
            }),
        })
    }

    /// The address the WebSocket server listens on.
    pub fn addr(&self) -> SocketAddr {
        self.shared.addr
    }

    /// Whether a Foxglove client is connected (only then is anything sent).
    pub fn watched(&self) -> bool {
        self.shared
            .server
            .lock()
            .as_ref()
            .is_some_and(|s| s.client_count() > 0)
    }

    /// Exchanges dropped because the live thread was behind.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    fn send(&self, entry: LiveEntry) {
        match self.tx.try_send(entry) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                let n = self.shared.dropped.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::warn!(dropped = n, "Foxglove live view behind; exchanges dropped");
                }
            }
            Err(TrySendError::Disconnected(_)) => {}
        }
    }

    /// A session opened: its plan (head frame) and slice thickness. Sent
    /// whether or not a client watches, so one that connects later sees
    /// the planes.
    pub fn session_started(&self, id: &str, planned: Vec<Plane>, thickness_mm: f64) {
        self.send(LiveEntry::Session {
            id: id.into(),
            planned,
            thickness_mm,
        });
    }

    /// One exchange: the navigator (already encoded) and its prescription.
    pub fn exchange(&self, id: &str, navigator: Option<Bytes>, prescription: v1::Prescription) {
        self.send(LiveEntry::Exchange {
            id: id.into(),
            navigator,
            prescription: Box::new(prescription),
        });
    }

    pub fn brain_mask(&self, id: &str, view: Arc<MaskView>) {
        self.send(LiveEntry::Mask {
            id: id.into(),
            view,
        });
    }

    pub fn session_ended(&self, id: &str) {
        self.send(LiveEntry::End { id: id.into() });
    }

    /// Stops the WebSocket server (clients are disconnected).
    pub fn stop(&self) {
        if let Some(s) = self.shared.server.lock().take() {
            s.stop().detach_all();
        }
    }
}

/// The live thread: builds each exchange's views and logs them.
fn feed(rx: &Receiver<LiveEntry>, channels: &Channels) {
    let mut sessions: HashMap<String, SessionViews> = HashMap::new();
    for entry in rx.iter() {
        let now = crate::recorder::unix_now_ns();
        match entry {
            LiveEntry::Session {
                id,
                planned,
                thickness_mm,
            } => {
                sessions
                    .entry(id)
                    .or_default()
                    .set_plan(planned, thickness_mm);
            }
            LiveEntry::Exchange {
                id,
                navigator,
                prescription,
            } => {
                let nav = navigator.and_then(|b| v1::Navigator::decode(b).ok());
                let views = sessions.entry(id).or_default();
                for v in views.exchange(nav.as_ref(), &prescription, now) {
                    channels.log(&v);
                }
                if channels.prescription.has_sinks() {
                    channels.prescription.log(&prescription.encode_to_vec());
                }
            }
            LiveEntry::Mask { id, view } => {
                // Only for a session still open (the mask trails its reply).
                if sessions.contains_key(&id)
                    && let Some(g) = mask_grid(&view.grid, &view.mask, now)
                {
                    channels.log(&View::BrainMask(g));
                }
            }
            LiveEntry::End { id } => {
                sessions.remove(&id);
            }
        }
    }
}
