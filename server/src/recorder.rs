//! MCAP recording of a session: every request, reply and error.
//!
//! The writer runs on its own thread behind a bounded channel, so recording
//! never blocks a reply. Each exchange ends its chunk (zstd-compressed) and
//! flushes; with the default `[recording] fsync = "exchange"` the flush also
//! reaches the disk (`fdatasync`), so a power loss, not only a process crash,
//! loses at most the exchange being written. A write that fails (a full
//! disk) stops that recording, never the server: it is logged, counted in
//! `/metrics` and `/readyz`, and every later reply of the session says that
//! it was not recorded.
//!
//! Beside the e3pose.v1 topics, every recording carries the Foxglove views of
//! its exchanges ([`crate::views`]: the navigator as a VoxelGrid, the head
//! frame, the slice planes, the brain mask), in the official Foxglove
//! schemas. The writer thread builds them from the v1 messages it was
//! handed, so they cost the workers nothing.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::thread::JoinHandle;
use std::time::{SystemTime, UNIX_EPOCH};

use bytes::Bytes;
use crossbeam_channel::{Sender, TrySendError, bounded};
use e3pose_proto::{FILE_DESCRIPTOR_SET, v1};
use parking_lot::Mutex;
use prost::Message;
use serde::Deserialize;
use thiserror::Error;

use crate::views::{MaskView, SessionViews, View, ViewTopic, mask_grid};

#[derive(Debug, Error)]
pub enum RecorderError {
    #[error("cannot create recording {path}: {source}")]
    Create {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
}

/// The e3pose.v1 topics and their message types, in channel-id order; the
/// Foxglove views ([`ViewTopic::ALL`]) follow them.
pub const TOPICS: [(&str, &str); 7] = [
    ("/session", "e3pose.v1.SessionStarted"),
    ("/navigator", "e3pose.v1.Navigator"),
    ("/prescription", "e3pose.v1.Prescription"),
    ("/error", "e3pose.v1.RecordedError"),
    ("/session_end", "e3pose.v1.SessionEnded"),
    // Scanner bridge exchanges (ERTI pings, MRD control messages).
    ("/bridge", "e3pose.v1.BridgeExchange"),
    // Coverage and the slices to re-acquire, at each query and at the end.
    ("/reacquisition", "e3pose.v1.ReacquisitionList"),
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Topic {
    Session = 0,
    Navigator = 1,
    Prescription = 2,
    Error = 3,
    End = 4,
    Bridge = 5,
    Reacquisition = 6,
}

#[derive(Debug)]
enum Entry {
    Message {
        topic: Topic,
        bytes: Bytes,
        log_time_ns: u64,
        /// Finish the chunk after this message (end of an exchange).
        flush: bool,
    },
    /// A navigator's brain mask, drawn by the writer as a VoxelGrid.
    BrainMask {
        view: Arc<MaskView>,
        log_time_ns: u64,
    },
}

impl Entry {
    /// What the entry holds in memory while it waits, bytes.
    fn queued_len(&self) -> usize {
        match self {
            Entry::Message { bytes, .. } => bytes.len(),
            Entry::BrainMask { view, .. } => view.grid.len(),
        }
    }
}

/// When a recording's writes are forced to the disk.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fsync {
    /// After every exchange (`fdatasync` as its chunk closes): a power loss
    /// loses at most the exchange being written.
    #[default]
    Exchange,
    /// Never: the operating system writes back when it likes (a process
    /// crash still loses nothing already flushed; a power loss may).
    Never,
}

/// What a recorder reports to, and how it writes.
#[derive(Debug, Clone)]
pub struct RecorderHooks {
    /// Messages the writer could not keep up with.
    pub dropped: prometheus::IntCounter,
    /// Recordings stopped by a write that failed.
    pub failures: prometheus::IntCounter,
    pub fsync: Fsync,
}

impl RecorderHooks {
    /// Counters registered nowhere (tools and tests that record outside a
    /// server), with `fsync`.
    pub fn unregistered(fsync: Fsync) -> Self {
        let counter = |name: &str| {
            prometheus::IntCounter::new(name, "unregistered")
                .unwrap_or_else(|_| unreachable!("a static metric name and help are valid"))
        };
        Self {
            dropped: counter("recording_dropped_total"),
            failures: counter("recording_failures_total"),
            fsync,
        }
    }
}

/// A file that can be forced to the disk (in tests, a double that counts).
trait SyncData: Write + Seek {
    fn sync_data(&mut self) -> std::io::Result<()>;
}

impl SyncData for File {
    fn sync_data(&mut self) -> std::io::Result<()> {
        File::sync_data(self)
    }
}

/// The recording file: a flush with [`Fsync::Exchange`] reaches the disk.
struct DiskFile<F> {
    file: F,
    fsync: Fsync,
}

impl<F: SyncData> Write for DiskFile<F> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()?;
        if self.fsync == Fsync::Exchange {
            self.file.sync_data()?;
        }
        Ok(())
    }
}

impl<F: SyncData> Seek for DiskFile<F> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

/// An error and its causes, outermost first ("I/O error …: no space left").
fn with_causes(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        text.push_str(": ");
        text.push_str(&c.to_string());
        cause = c.source();
    }
    text
}

/// Messages waiting for the writer; beyond this a message is dropped and counted.
pub const QUEUE_CAPACITY: usize = 512;
/// Bytes waiting for the writer; bounds memory when navigators are large.
pub const QUEUE_BYTES: usize = 512 << 20;

/// One session's recording. Dropping it closes the file cleanly.
#[derive(Debug)]
pub struct Recorder {
    path: PathBuf,
    tx: Option<Sender<Entry>>,
    thread: Option<JoinHandle<()>>,
    /// Counts messages the writer could not keep up with (a metric).
    dropped: prometheus::IntCounter,
    queued_bytes: Arc<AtomicUsize>,
    /// Why the recording stopped, once a write has failed.
    failure: Arc<Mutex<Option<String>>>,
}

pub fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Recorder {
    /// Creates `<dir>/<session_id>.mcap` (owner read/write only: it holds
    /// patient data), and `dir` (owner only) when it does not exist yet.
    pub fn create(
        dir: &Path,
        session_id: &str,
        hooks: RecorderHooks,
    ) -> Result<Recorder, RecorderError> {
        let path = dir.join(format!("{session_id}.mcap"));
        let create_err = |source| RecorderError::Create {
            path: path.display().to_string(),
            source,
        };
        // The directory is private too (0700), like each file in it.
        let mut dirs = std::fs::DirBuilder::new();
        dirs.recursive(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::DirBuilderExt;
            dirs.mode(0o700);
        }
        dirs.create(dir).map_err(create_err)?;
        let mut options = OpenOptions::new();
        options.write(true).create_new(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::OpenOptionsExt;
            options.mode(0o600);
        }
        let file = options.open(&path).map_err(create_err)?;
        let fsync = hooks.fsync;
        Self::create_on(path, session_id, DiskFile { file, fsync }, hooks)
    }

    /// A recording named `path` written to `sink` (the file, or in tests a
    /// writer that fails).
    fn create_on<W: Write + Seek + Send + 'static>(
        path: PathBuf,
        session_id: &str,
        sink: W,
        hooks: RecorderHooks,
    ) -> Result<Recorder, RecorderError> {
        let create_err = |source| RecorderError::Create {
            path: path.display().to_string(),
            source,
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("e3pose")
            .library(concat!("e3pose ", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(4 << 20))
            .create(BufWriter::new(sink))?;
        let mut channels = Vec::with_capacity(TOPICS.len());
        for (topic, ty) in TOPICS {
            let schema = writer.add_schema(ty, "protobuf", FILE_DESCRIPTOR_SET)?;
            channels.push(writer.add_channel(schema, topic, "protobuf", &BTreeMap::new())?);
        }
        let mut view_channels = Vec::with_capacity(ViewTopic::ALL.len());
        for view in ViewTopic::ALL {
            let s = view.schema();
            let schema = writer.add_schema(&s.name, &s.encoding, &s.data)?;
            view_channels.push(writer.add_channel(
                schema,
                view.name(),
                "protobuf",
                &BTreeMap::new(),
            )?);
        }
        writer.flush()?;
        let (tx, rx) = bounded::<Entry>(QUEUE_CAPACITY);
        let thread_path = path.clone();
        let queued_bytes = Arc::new(AtomicUsize::new(0));
        let writer_bytes = queued_bytes.clone();
        let failure = Arc::new(Mutex::new(None));
        let writer_failure = failure.clone();
        let failures = hooks.failures.clone();
        let thread = std::thread::Builder::new()
            .name(format!("mcap-{}", &session_id[..session_id.len().min(8)]))
            .spawn(move || {
                let mut sequence = 0u32;
                let mut views = SessionViews::new();
                // A brain mask waits for the next flushing message (or the
                // close), so that between exchanges no chunk is left open: a
                // crash then cuts the file at a chunk boundary.
                let mut held: Option<(View, u64)> = None;
                let mut put = |writer: &mut mcap::Writer<BufWriter<W>>,
                               channel_id: u16,
                               bytes: &[u8],
                               log_time_ns: u64|
                 -> Result<(), mcap::McapError> {
                    sequence = sequence.wrapping_add(1);
                    writer.write_to_known_channel(
                        &mcap::records::MessageHeader {
                            channel_id,
                            sequence,
                            log_time: log_time_ns,
                            publish_time: log_time_ns,
                        },
                        bytes,
                    )
                };
                let mut write = |writer: &mut mcap::Writer<BufWriter<W>>,
                                 e: Entry|
                 -> Result<(), mcap::McapError> {
                    let mut put_view = |writer: &mut mcap::Writer<BufWriter<W>>,
                                        v: &View,
                                        t: u64|
                     -> Result<(), mcap::McapError> {
                        put(writer, view_channels[v.topic().index()], &v.encode(), t)
                    };
                    match e {
                        Entry::Message {
                            topic,
                            bytes,
                            log_time_ns,
                            flush,
                        } => {
                            // The views of an exchange go before its
                            // prescription closes the chunk. Every message
                            // here was encoded by this process.
                            match topic {
                                Topic::Session => {
                                    if let Ok(s) = v1::SessionStarted::decode(&bytes[..]) {
                                        views.started(&s);
                                    }
                                }
                                Topic::Navigator => {
                                    if let Ok(n) = v1::Navigator::decode(&bytes[..]) {
                                        views.navigator(n);
                                    }
                                }
                                Topic::Prescription => {
                                    if let Ok(p) = v1::Prescription::decode(&bytes[..]) {
                                        for v in views.prescription(&p, log_time_ns) {
                                            put_view(writer, &v, log_time_ns)?;
                                        }
                                    }
                                }
                                _ => {}
                            }
                            if flush && let Some((v, t)) = held.take() {
                                put_view(writer, &v, t)?;
                            }
                            put(writer, channels[topic as usize], &bytes, log_time_ns)?;
                            if flush {
                                writer.flush()?;
                            }
                        }
                        Entry::BrainMask { view, log_time_ns } => {
                            if let Some(g) = mask_grid(&view.grid, &view.mask, log_time_ns)
                                && let Some((v, t)) = held.replace((View::BrainMask(g), log_time_ns))
                            {
                                // Two masks with no exchange between them: the older goes now.
                                put_view(writer, &v, t)?;
                            }
                        }
                    }
                    Ok(())
                };
                for entry in rx.iter() {
                    writer_bytes.fetch_sub(entry.queued_len(), Ordering::Relaxed);
                    if let Err(e) = write(&mut writer, entry) {
                        tracing::error!(path = %thread_path.display(), error = %e, "recording write failed; recording stops");
                        failures.inc();
                        *writer_failure.lock() = Some(format!("recording write failed: {}", with_causes(&e)));
                        // What was queued before the failure was seen is taken
                        // off and dropped; `send` queues nothing more.
                        for entry in rx.iter() {
                            writer_bytes.fetch_sub(entry.queued_len(), Ordering::Relaxed);
                        }
                        return;
                    }
                }
                if let Some((v, t)) = held.take()
                    && let Err(e) = put(&mut writer, view_channels[v.topic().index()], &v.encode(), t)
                {
                    tracing::error!(path = %thread_path.display(), error = %e, "writing the last brain mask failed");
                }
                if let Err(e) = writer.finish() {
                    tracing::error!(path = %thread_path.display(), error = %e, "closing recording failed");
                }
            })
            .map_err(create_err)?;
        Ok(Recorder {
            path,
            tx: Some(tx),
            thread: Some(thread),
            dropped: hooks.dropped,
            queued_bytes,
            failure,
        })
    }

    /// Why the recording stopped, when a write has failed.
    pub fn failure(&self) -> Option<String> {
        self.failure.lock().clone()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the recording still takes messages (no write has failed).
    pub fn accepting(&self) -> bool {
        self.tx.is_some() && self.failure.lock().is_none()
    }

    fn send(&self, topic: Topic, msg: &impl Message, flush: bool) {
        // A stopped recording takes nothing more: no navigator is encoded
        // only to be thrown away by the writer.
        if !self.accepting() {
            return;
        }
        self.send_bytes(topic, Bytes::from(msg.encode_to_vec()), flush);
    }

    fn send_bytes(&self, topic: Topic, bytes: Bytes, flush: bool) {
        self.enqueue(Entry::Message {
            topic,
            bytes,
            log_time_ns: unix_now_ns(),
            flush,
        });
    }

    fn enqueue(&self, entry: Entry) {
        let Some(tx) = &self.tx else { return };
        if self.failure.lock().is_some() {
            return;
        }
        let len = entry.queued_len();
        if self.queued_bytes.fetch_add(len, Ordering::Relaxed) + len > QUEUE_BYTES {
            self.queued_bytes.fetch_sub(len, Ordering::Relaxed);
            self.dropped.inc();
            tracing::warn!(path = %self.path.display(), "recording backlog over {} MiB; message dropped", QUEUE_BYTES >> 20);
            return;
        }
        match tx.try_send(entry) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.queued_bytes.fetch_sub(len, Ordering::Relaxed);
                self.dropped.inc();
                tracing::warn!(path = %self.path.display(), "recording queue full; message dropped");
            }
            Err(TrySendError::Disconnected(_)) => {
                self.queued_bytes.fetch_sub(len, Ordering::Relaxed);
                self.dropped.inc();
            }
        }
    }

    pub fn session_started(&self, msg: &v1::SessionStarted) {
        self.send(Topic::Session, msg, true);
    }

    pub fn navigator(&self, msg: &v1::Navigator) {
        self.send(Topic::Navigator, msg, false);
    }

    pub fn prescription(&self, msg: &v1::Prescription) {
        self.send(Topic::Prescription, msg, true);
    }

    /// A navigator already encoded (shared with the live view, so it is
    /// encoded once).
    pub fn navigator_encoded(&self, bytes: Bytes) {
        self.send_bytes(Topic::Navigator, bytes, false);
    }

    /// A navigator's brain mask; the writer draws it (`/brain_mask`).
    pub fn brain_mask(&self, view: Arc<MaskView>) {
        self.enqueue(Entry::BrainMask {
            view,
            log_time_ns: unix_now_ns(),
        });
    }

    pub fn bridge(&self, msg: &v1::BridgeExchange) {
        self.send(Topic::Bridge, msg, true);
    }

    pub fn reacquisition(&self, msg: &v1::ReacquisitionList) {
        self.send(Topic::Reacquisition, msg, true);
    }

    pub fn error(&self, msg: &v1::RecordedError) {
        self.send(Topic::Error, msg, true);
    }

    /// Writes the closing record and waits for the file to be finished.
    pub fn close(mut self, end: &v1::SessionEnded) {
        self.send(Topic::End, end, true);
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.tx.take();
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::error!(path = %self.path.display(), "recording thread panicked");
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Test doubles: a recorder on a disk that fills up.
#[cfg(test)]
pub(crate) mod full_disk {
    use super::*;

    /// A sink that takes `budget` bytes and then fails like a full disk.
    pub(crate) struct FullAfter {
        inner: std::io::Cursor<Vec<u8>>,
        budget: usize,
    }

    impl Write for FullAfter {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            if self.inner.get_ref().len() + buf.len() > self.budget {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::StorageFull,
                    "no space left on device (test)",
                ));
            }
            self.inner.write(buf)
        }

        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Seek for FullAfter {
        fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
            self.inner.seek(pos)
        }
    }

    /// `n` bytes that zstd cannot shrink (an LCG's top byte), so a chunk
    /// holding them cannot shrink to fit.
    pub(crate) fn incompressible(n: usize, mut seed: u64) -> Vec<u8> {
        (0..n)
            .map(|_| {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (seed >> 56) as u8
            })
            .collect()
    }

    /// A recorder whose disk takes `budget` bytes, then fails.
    pub(crate) fn recorder(budget: usize, hooks: RecorderHooks) -> Recorder {
        let sink = FullAfter {
            inner: std::io::Cursor::new(Vec::new()),
            budget,
        };
        Recorder::create_on(PathBuf::from("full.mcap"), "full", sink, hooks)
            .unwrap_or_else(|e| panic!("the header fits in {budget} bytes: {e}"))
    }
}

#[cfg(all(test, unix))]
mod permissions {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn mode(p: &Path) -> u32 {
        std::fs::metadata(p).expect("stat").permissions().mode() & 0o7777
    }

    /// Recordings hold patient images: the directories the recorder creates
    /// and the files in them are for the service user alone.
    #[test]
    fn new_recording_directories_are_0700_and_files_0600() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path().join("site").join("recordings");
        let rec = Recorder::create(&dir, "s1", RecorderHooks::unregistered(Fsync::Exchange))
            .expect("recorder");
        assert_eq!(mode(&tmp.path().join("site")), 0o700);
        assert_eq!(mode(&dir), 0o700);
        assert_eq!(mode(&dir.join("s1.mcap")), 0o600);
        drop(rec);
    }

    #[test]
    fn a_full_disk_stops_the_recording_says_why_and_counts_it() {
        let hooks = RecorderHooks::unregistered(Fsync::Never);
        let failures = hooks.failures.clone();
        let rec = super::full_disk::recorder(64 << 10, hooks);
        assert_eq!(rec.failure(), None);
        // Navigators of 40 kB each, one exchange at a time.
        for index in 0..16 {
            let voxels = super::full_disk::incompressible(40_000, u64::from(index));
            rec.navigator(&v1::Navigator {
                index,
                voxels,
                ..Default::default()
            });
            rec.prescription(&v1::Prescription {
                index,
                ..Default::default()
            });
        }
        // The writer runs on its own thread: wait for it to hit the wall.
        let t = std::time::Instant::now();
        while rec.failure().is_none() {
            assert!(
                t.elapsed() < std::time::Duration::from_secs(30),
                "no failure seen"
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let why = rec.failure().expect("failure");
        assert!(why.contains("no space left on device"), "{why}");
        assert_eq!(failures.get(), 1);
        // Later messages are refused quietly, and closing does not hang.
        rec.prescription(&v1::Prescription::default());
        rec.close(&v1::SessionEnded::default());
        assert_eq!(failures.get(), 1);
    }

    /// A file in memory that counts the times it was forced to the disk.
    struct CountingFile {
        bytes: std::io::Cursor<Vec<u8>>,
        syncs: Arc<AtomicUsize>,
    }

    impl Write for CountingFile {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.bytes.write(buf)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Seek for CountingFile {
        fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
            self.bytes.seek(pos)
        }
    }

    impl SyncData for CountingFile {
        fn sync_data(&mut self) -> std::io::Result<()> {
            self.syncs.fetch_add(1, Ordering::SeqCst);
            Ok(())
        }
    }

    /// How many times a recording of `exchanges` exchanges under `fsync` was
    /// forced to the disk, read after each exchange: the writer is on its own
    /// thread, so each count is awaited.
    fn syncs_per_exchange(fsync: Fsync, exchanges: u32) -> Vec<usize> {
        let syncs = Arc::new(AtomicUsize::new(0));
        let file = CountingFile {
            bytes: std::io::Cursor::new(Vec::new()),
            syncs: syncs.clone(),
        };
        let rec = Recorder::create_on(
            PathBuf::from("count.mcap"),
            "count",
            DiskFile { file, fsync },
            RecorderHooks::unregistered(fsync),
        )
        .expect("recorder");
        let settled = |want: usize| {
            let t = std::time::Instant::now();
            while syncs.load(Ordering::SeqCst) < want
                && t.elapsed() < std::time::Duration::from_secs(10)
            {
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
            // Give a stray extra sync the chance to show.
            std::thread::sleep(std::time::Duration::from_millis(20));
            syncs.load(Ordering::SeqCst)
        };
        let mut seen = vec![settled(0)];
        for index in 0..exchanges {
            rec.navigator(&v1::Navigator {
                index,
                ..Default::default()
            });
            rec.prescription(&v1::Prescription {
                index,
                ..Default::default()
            });
            let last = *seen.last().unwrap_or(&0);
            seen.push(settled(last + usize::from(fsync == Fsync::Exchange)));
        }
        rec.close(&v1::SessionEnded::default());
        seen.push(syncs.load(Ordering::SeqCst));
        seen
    }

    /// `fsync = "exchange"` forces the file to the disk once per exchange, as
    /// its chunk closes (and once for the header); `"never"` never does.
    #[test]
    fn fsync_per_exchange_syncs_once_per_exchange_and_never_means_never() {
        let exchange = syncs_per_exchange(Fsync::Exchange, 4);
        // The header, then one per exchange; the close adds its own chunk's.
        assert_eq!(&exchange[..5], &[1, 2, 3, 4, 5], "{exchange:?}");
        assert!(
            exchange[5] >= 6,
            "the closing chunk is synced too: {exchange:?}"
        );
        let never = syncs_per_exchange(Fsync::Never, 4);
        assert!(never.iter().all(|&n| n == 0), "{never:?}");
    }

    #[test]
    fn a_recording_on_disk_with_fsync_per_exchange_is_whole() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let rec = Recorder::create(
            tmp.path(),
            "s",
            RecorderHooks::unregistered(Fsync::Exchange),
        )
        .expect("recorder");
        rec.prescription(&v1::Prescription {
            index: 7,
            ..Default::default()
        });
        let path = rec.path().to_path_buf();
        rec.close(&v1::SessionEnded::default());
        let bytes = std::fs::read(path).expect("file");
        assert!(bytes.starts_with(b"\x89MCAP0\r\n") && bytes.ends_with(b"\x89MCAP0\r\n"));
    }
}
