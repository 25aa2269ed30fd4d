//! The long-lived wgpu state of one GPU device, shared by every backend of
//! the process: adapter choice, device and queue, the one bind-group layout
//! every shader uses, compiled pipelines (cached by shader, entry point and
//! tile constants), buffer helpers, and the capture of device errors so
//! that a failure surfaces as a [`KernelError`] instead of a panic.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock, mpsc};
use std::time::{Duration, Instant};

use serde::Serialize;
use wgpu::util::DeviceExt;

use crate::backend::KernelError;

/// The WGSL sources, one file per op family.
pub mod shaders {
    pub const CONV: &str = include_str!("shaders/conv.wgsl");
    pub const ELEMENTWISE: &str = include_str!("shaders/elementwise.wgsl");
    pub const POOL: &str = include_str!("shaders/pool.wgsl");
    pub const E3: &str = include_str!("shaders/e3.wgsl");
    /// Every (file name, source, entry points) the backend compiles.
    pub const ALL: &[(&str, &str, &[&str])] = &[
        ("conv.wgsl", CONV, &["conv3d"]),
        (
            "elementwise.wgsl",
            ELEMENTWISE,
            &["elu", "affine", "copy_at", "softmax"],
        ),
        ("pool.wgsl", POOL, &["maxpool2", "upsample2", "e3pool"]),
        (
            "e3.wgsl",
            E3,
            &[
                "norm_sum",
                "norm_sq",
                "norm_finalize",
                "norm_apply",
                "gate",
                "heads_partial",
                "heads_final",
            ],
        ),
    ];
}

/// Longest a network may run before the device is declared hung. Generous:
/// lavapipe runs a light network in seconds, a real GPU in milliseconds.
pub const RUN_TIMEOUT: Duration = Duration::from_secs(120);

/// What wgpu says about an adapter, for logs, `/readyz` and `/metrics`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct AdapterSummary {
    pub name: String,
    /// `DiscreteGpu`, `IntegratedGpu`, `VirtualGpu`, `Cpu` or `Other`.
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    /// Graphics API, e.g. `Vulkan`.
    pub api: String,
    /// A software rasteriser (llvmpipe/lavapipe, SwiftShader): never chosen by `auto`.
    pub software: bool,
}

impl AdapterSummary {
    fn of(info: &wgpu::AdapterInfo) -> Self {
        let lower = info.name.to_lowercase();
        let software = info.device_type == wgpu::DeviceType::Cpu
            || ["llvmpipe", "lavapipe", "swiftshader", "softpipe"]
                .iter()
                .any(|s| lower.contains(s));
        Self {
            name: info.name.clone(),
            device_type: format!("{:?}", info.device_type),
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
            api: format!("{:?}", info.backend),
            software,
        }
    }
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}, {}", self.name, self.device_type, self.api)?;
        if !self.driver.is_empty() {
            write!(f, ", {} {}", self.driver, self.driver_info)?;
        }
        f.write_str(")")
    }
}

/// Which adapters a backend may take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AdapterPolicy {
    /// Hardware GPUs only (what `--backend auto` wants).
    HardwareOnly,
    /// The best adapter there is, a software one included (`--backend gpu`, tests).
    Any,
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    // Compute only: Vulkan is the one API built in (lavapipe in CI, the
    // vendor ICD on a scanner laptop). No validation layers: wgpu validates.
    desc.backends = wgpu::Backends::VULKAN;
    desc.flags = wgpu::InstanceFlags::empty();
    wgpu::Instance::new(desc)
}

/// Hardware first: discrete, integrated, virtual, other, software last.
fn rank(info: &wgpu::AdapterInfo) -> u8 {
    if AdapterSummary::of(info).software {
        return 4;
    }
    match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

fn sorted_adapters(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN));
    adapters.sort_by_key(|a| rank(&a.get_info()));
    adapters
}

/// Every adapter wgpu can see, best first.
pub fn list_adapters() -> Vec<AdapterSummary> {
    sorted_adapters(&instance())
        .iter()
        .map(|a| AdapterSummary::of(&a.get_info()))
        .collect()
}

/// The best hardware GPU adapter, if there is one.
pub fn hardware_adapter() -> Option<AdapterSummary> {
    list_adapters().into_iter().find(|a| !a.software)
}

/// Why the device was lost, as its callback said: sticky, so that every
/// backend on the device sees it, not only the first to look.
#[derive(Debug, Clone)]
struct Lost {
    reason: String,
    message: String,
}

impl From<&Lost> for KernelError {
    fn from(l: &Lost) -> Self {
        KernelError::DeviceLost {
            reason: l.reason.clone(),
            message: l.message.clone(),
        }
    }
}

/// Binding slots shared by every shader: 0 uniform parameters, 1 input,
/// 2 output (read-write), 3 and 4 read-only tables or weights.
const BINDINGS: u32 = 5;

/// Compiled shader modules and pipelines, by WGSL text (tile constants
/// included) and entry point.
#[derive(Default)]
struct Cache {
    modules: HashMap<String, wgpu::ShaderModule>,
    pipelines: HashMap<(String, &'static str), wgpu::ComputePipeline>,
}

/// One wgpu device and what every program on it shares: the queue, the
/// bind-group layout, the pipeline cache. Everything is `&self`, because
/// the workers of a process use one device from their own threads.
///
/// Device errors are captured with error scopes around each build and run.
/// wgpu 30 (with its `std` feature, which this crate enables) keeps the scope
/// stack per thread, keyed by the calling thread: an error lands in the scope
/// of the thread whose call raised it. Each worker drives its backend from
/// its own thread, so its scopes see its errors and no one else's, and
/// concurrent runs need no lock. Loss is different: it belongs to the device,
/// so it is kept in `lost` for every backend to see.
pub(crate) struct Context {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: AdapterSummary,
    layout: wgpu::BindGroupLayout,
    pipeline_layout: wgpu::PipelineLayout,
    cache: Mutex<Cache>,
    lost: Arc<OnceLock<Lost>>,
    /// An error no scope caught: raised outside every build and run (none of
    /// our calls is), so no worker can be told it was theirs. The next build
    /// or run on the device reports it, whoever's it is, rather than carry
    /// on as if the device were sound.
    stray: Arc<Mutex<Option<String>>>,
    /// A 16-byte buffer bound where a shader declares a table it does not
    /// read. Never written, so concurrent programs may all bind it.
    pub dummy: wgpu::Buffer,
}

impl std::fmt::Debug for Context {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Context")
            .field("adapter", &self.adapter)
            .field("pipelines", &self.pipelines_compiled())
            .field("lost", &self.lost.get())
            .finish_non_exhaustive()
    }
}

/// A poisoned lock here still guards sound data: a panic while compiling
/// leaves at most a cache entry missing, and the stray-error slot is a
/// plain `Option`.
fn relock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Context {
    pub fn new(policy: AdapterPolicy) -> Result<Self, KernelError> {
        let instance = instance();
        let adapters = sorted_adapters(&instance);
        let seen: Vec<AdapterSummary> = adapters
            .iter()
            .map(|a| AdapterSummary::of(&a.get_info()))
            .collect();
        let adapter = adapters
            .into_iter()
            .find(|a| policy == AdapterPolicy::Any || rank(&a.get_info()) < 4)
            .ok_or(KernelError::NoAdapter { policy, seen })?;
        let summary = AdapterSummary::of(&adapter.get_info());
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("e3pose"),
            // The adapter's own limits: large activations need large storage bindings.
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|e| KernelError::OpenDevice {
            adapter: Box::new(summary.clone()),
            message: e.to_string(),
        })?;
        let stray: Arc<Mutex<Option<String>>> = Arc::default();
        {
            let stray = stray.clone();
            // Without a handler wgpu panics on an error no scope caught.
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                relock(&stray).get_or_insert_with(|| e.to_string());
            }));
        }
        let lost: Arc<OnceLock<Lost>> = Arc::default();
        {
            let lost = lost.clone();
            device.set_device_lost_callback(move |reason, message| {
                let _ = lost.set(Lost {
                    reason: format!("{reason:?}"),
                    message,
                });
            });
        }
        let entry = |binding: u32| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: match binding {
                    0 => wgpu::BufferBindingType::Uniform,
                    2 => wgpu::BufferBindingType::Storage { read_only: false },
                    _ => wgpu::BufferBindingType::Storage { read_only: true },
                },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let entries: Vec<_> = (0..BINDINGS).map(entry).collect();
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("e3pose op"),
            entries: &entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("e3pose op"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let dummy = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("unused table"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let ctx = Self {
            device,
            queue,
            adapter: summary,
            layout,
            pipeline_layout,
            cache: Mutex::default(),
            lost,
            stray,
            dummy,
        };
        ctx.check()?;
        Ok(ctx)
    }

    /// Fails if the device is lost, or an error no scope caught is pending.
    pub fn check(&self) -> Result<(), KernelError> {
        if let Some(l) = self.lost.get() {
            return Err(l.into());
        }
        match relock(&self.stray).take() {
            Some(message) => Err(KernelError::DeviceFault { message }),
            None => Ok(()),
        }
    }

    pub fn is_lost(&self) -> bool {
        self.lost.get().is_some()
    }

    /// Runs `f`, which builds or runs programs on this device from the
    /// calling thread, and fails with the first device error it caused, or
    /// with the device's loss. A lost device is not touched again.
    pub fn scoped<T>(&self, f: impl FnOnce() -> Result<T, KernelError>) -> Result<T, KernelError> {
        self.check()?;
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let memory = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let internal = self.device.push_error_scope(wgpu::ErrorFilter::Internal);
        let result = f();
        // Popped innermost first, as wgpu requires.
        let caught = [internal.pop(), memory.pop(), validation.pop()]
            .into_iter()
            .find_map(pollster::block_on);
        // Loss explains whatever else failed after it; a device error explains
        // a failed readback or wait.
        self.check()?;
        if let Some(e) = caught {
            return Err(KernelError::DeviceFault {
                message: e.to_string(),
            });
        }
        result
    }

    /// Pipelines compiled on this device so far.
    pub fn pipelines_compiled(&self) -> usize {
        relock(&self.cache).pipelines.len()
    }

    /// The pipeline for `entry` of `source` with `prefix` (WGSL constant
    /// declarations) prepended; compiled once per device, then cached.
    pub fn pipeline(
        &self,
        source: &str,
        prefix: &str,
        entry: &'static str,
    ) -> Result<wgpu::ComputePipeline, KernelError> {
        let text = format!("{prefix}{source}");
        let key = (text.clone(), entry);
        // Held while compiling: two workers building at once compile each
        // pipeline once, the second waiting for the first.
        let mut cache = relock(&self.cache);
        if let Some(p) = cache.pipelines.get(&key) {
            return Ok(p.clone());
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = match cache.modules.get(&text) {
            Some(m) => m.clone(),
            None => {
                let m = self
                    .device
                    .create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(entry),
                        source: wgpu::ShaderSource::Wgsl(text.clone().into()),
                    });
                cache.modules.insert(text.clone(), m.clone());
                m
            }
        };
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: Some(&self.pipeline_layout),
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            cache.modules.remove(&text);
            return Err(KernelError::ShaderCompile {
                entry,
                message: e.to_string(),
            });
        }
        cache.pipelines.insert(key, pipeline.clone());
        Ok(pipeline)
    }

    /// A read-only storage buffer holding `data` (at least 16 bytes).
    pub fn storage<T: Copy + ToBits>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        let mut bytes: Vec<u8> = data.iter().flat_map(|v| v.bits().to_le_bytes()).collect();
        bytes.resize(bytes.len().max(16).next_multiple_of(16), 0);
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &bytes,
                usage: wgpu::BufferUsages::STORAGE,
            })
    }

    /// A uniform buffer of 32-bit words, padded to 16 bytes.
    pub fn uniform(&self, label: &str, words: &[u32]) -> wgpu::Buffer {
        let mut bytes: Vec<u8> = words.iter().flat_map(|v| v.to_le_bytes()).collect();
        bytes.resize(bytes.len().max(16).next_multiple_of(16), 0);
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &bytes,
                usage: wgpu::BufferUsages::UNIFORM,
            })
    }

    /// A zeroed read-write f32 buffer of `len` values.
    pub fn activation(&self, label: &str, len: usize) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: (4 * len.max(4)) as u64,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// A buffer the host reads back, of `len` f32 values.
    pub fn readback(&self, label: &str, len: usize) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: (4 * len.max(1)) as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// One bind group in the shared layout; `None` slots get the dummy table.
    pub fn bind(&self, label: &str, buffers: [Option<&wgpu::Buffer>; 5]) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry<'_>> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.unwrap_or(&self.dummy).as_entire_binding(),
            })
            .collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &self.layout,
            entries: &entries,
        })
    }

    /// Submits `encoder`, waits for it, and copies `len` f32 values out of
    /// the mapped `staging` buffer into `out`.
    pub fn finish_and_read(
        &self,
        encoder: wgpu::CommandEncoder,
        staging: &wgpu::Buffer,
        len: usize,
        out: &mut Vec<f32>,
    ) -> Result<(), KernelError> {
        let index = self.queue.submit([encoder.finish()]);
        let (tx, rx) = mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, ..(4 * len) as u64, move |r| {
            let _ = tx.send(r);
        });
        let waited = self.device.poll(wgpu::PollType::Wait {
            submission_index: Some(index),
            timeout: Some(RUN_TIMEOUT),
        });
        self.check()?;
        waited.map_err(|e| match e {
            wgpu::PollError::Timeout => KernelError::Timeout(RUN_TIMEOUT),
            other => KernelError::Wait {
                message: other.to_string(),
            },
        })?;
        self.await_mapping(&rx)?;
        {
            let view = staging.get_mapped_range(..(4 * len) as u64).map_err(|e| {
                KernelError::Readback {
                    message: e.to_string(),
                }
            })?;
            out.clear();
            out.extend(
                view.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
        }
        staging.unmap();
        Ok(())
    }

    /// The result of a `map_async` whose submission has finished. On a
    /// shared device another worker's poll may have collected the callback
    /// and not yet run it when our own wait returns, so a missing result
    /// is waited for (polling again meanwhile) instead of taken as a failure.
    fn await_mapping(
        &self,
        rx: &mpsc::Receiver<Result<(), wgpu::BufferAsyncError>>,
    ) -> Result<(), KernelError> {
        let deadline = Instant::now() + RUN_TIMEOUT;
        loop {
            match rx.recv_timeout(Duration::from_millis(2)) {
                Ok(Ok(())) => return Ok(()),
                Ok(Err(e)) => {
                    self.check()?;
                    return Err(KernelError::Readback {
                        message: e.to_string(),
                    });
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    self.check()?;
                    return Err(KernelError::Readback {
                        message: "the GPU dropped the readback unfinished".to_owned(),
                    });
                }
                Err(mpsc::RecvTimeoutError::Timeout) if Instant::now() >= deadline => {
                    return Err(KernelError::Readback {
                        message: "the GPU never finished the readback".to_owned(),
                    });
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    // A failed poll shows in the next recv or check.
                    let _ = self.device.poll(wgpu::PollType::Poll);
                    self.check()?;
                }
            }
        }
    }

    /// Test hook: loses the device, as a driver reset or unplugged GPU would.
    /// wgpu reports the loss of a destroyed device on its next poll; polled
    /// here, so every backend on it sees the loss before touching it again.
    pub fn destroy_device(&self) {
        self.device.destroy();
        let _ = self.device.poll(wgpu::PollType::Poll);
    }
}

/// Values stored in GPU tables as 32-bit words.
pub trait ToBits {
    fn bits(self) -> u32;
}

impl ToBits for f32 {
    fn bits(self) -> u32 {
        self.to_bits()
    }
}

impl ToBits for u32 {
    fn bits(self) -> u32 {
        self
    }
}
