//! The long-lived wgpu state of one GPU backend: adapter choice, device and
//! queue, the one bind-group layout every shader uses, compiled pipelines
//! (cached by shader, entry point and tile constants), buffer helpers, and
//! the capture of device errors so that a failure surfaces as a
//! [`KernelError`] instead of a panic.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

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

/// A device failure seen by a wgpu callback, kept until the next check.
#[derive(Debug, Clone)]
enum Fault {
    Error(String),
    Lost { reason: String, message: String },
}

impl From<Fault> for KernelError {
    fn from(f: Fault) -> Self {
        match f {
            Fault::Error(message) => KernelError::DeviceFault { message },
            Fault::Lost { reason, message } => KernelError::DeviceLost { reason, message },
        }
    }
}

/// Binding slots shared by every shader: 0 uniform parameters, 1 input,
/// 2 output (read-write), 3 and 4 read-only tables or weights.
const BINDINGS: u32 = 5;

pub(crate) struct Context {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: AdapterSummary,
    layout: wgpu::BindGroupLayout,
    pipeline_layout: wgpu::PipelineLayout,
    modules: HashMap<String, wgpu::ShaderModule>,
    pipelines: HashMap<(String, &'static str), wgpu::ComputePipeline>,
    /// First uncaptured device error or loss since the last check.
    fault: Arc<Mutex<Option<Fault>>>,
    /// A 16-byte buffer bound where a shader declares a table it does not read.
    pub dummy: wgpu::Buffer,
}

impl std::fmt::Debug for Context {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Context")
            .field("adapter", &self.adapter)
            .field("pipelines", &self.pipelines.len())
            .finish_non_exhaustive()
    }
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
        let fault: Arc<Mutex<Option<Fault>>> = Arc::default();
        {
            let fault = fault.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                if let Ok(mut f) = fault.lock() {
                    f.get_or_insert_with(|| Fault::Error(e.to_string()));
                }
            }));
        }
        {
            let fault = fault.clone();
            device.set_device_lost_callback(move |reason, msg| {
                if let Ok(mut f) = fault.lock() {
                    f.get_or_insert_with(|| Fault::Lost {
                        reason: format!("{reason:?}"),
                        message: msg,
                    });
                }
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
        Ok(Self {
            device,
            queue,
            adapter: summary,
            layout,
            pipeline_layout,
            modules: HashMap::new(),
            pipelines: HashMap::new(),
            fault,
            dummy,
        })
    }

    /// Fails with the first device error recorded since the last call.
    pub fn check(&self) -> Result<(), KernelError> {
        let taken = self.fault.lock().ok().and_then(|mut f| f.take());
        match taken {
            Some(f) => Err(f.into()),
            None => Ok(()),
        }
    }

    /// The pipeline for `entry` of `source` with `prefix` (WGSL constant
    /// declarations) prepended; compiled once, then cached.
    pub fn pipeline(
        &mut self,
        source: &str,
        prefix: &str,
        entry: &'static str,
    ) -> Result<wgpu::ComputePipeline, KernelError> {
        let text = format!("{prefix}{source}");
        let key = (text.clone(), entry);
        if let Some(p) = self.pipelines.get(&key) {
            return Ok(p.clone());
        }
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = match self.modules.get(&text) {
            Some(m) => m.clone(),
            None => {
                let m = self
                    .device
                    .create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(entry),
                        source: wgpu::ShaderSource::Wgsl(text.clone().into()),
                    });
                self.modules.insert(text.clone(), m.clone());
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
            self.modules.remove(&text);
            return Err(KernelError::ShaderCompile {
                entry,
                message: e.to_string(),
            });
        }
        self.pipelines.insert(key, pipeline.clone());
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
        let mapped: Arc<Mutex<Option<Result<(), wgpu::BufferAsyncError>>>> = Arc::default();
        {
            let mapped = mapped.clone();
            staging.map_async(wgpu::MapMode::Read, ..(4 * len) as u64, move |r| {
                if let Ok(mut m) = mapped.lock() {
                    *m = Some(r);
                }
            });
        }
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: Some(RUN_TIMEOUT),
            })
            .map_err(|e| match e {
                wgpu::PollError::Timeout => KernelError::Timeout(RUN_TIMEOUT),
                other => KernelError::Wait {
                    message: other.to_string(),
                },
            })?;
        self.check()?;
        let status = mapped.lock().ok().and_then(|mut m| m.take());
        match status {
            Some(Ok(())) => {}
            Some(Err(e)) => {
                return Err(KernelError::Readback {
                    message: e.to_string(),
                });
            }
            None => {
                return Err(KernelError::Readback {
                    message: "the GPU never finished the readback".to_owned(),
                });
            }
        }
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

    /// Test hook: loses the device, as a driver reset or unplugged GPU would.
    pub fn destroy_device(&self) {
        self.device.destroy();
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
