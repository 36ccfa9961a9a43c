//! The device layer: adapter enumeration and selection, the device with the adapter's own limits,
//! and caches of shader modules, bind group layouts and pipelines keyed by small structs.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Serialize;

use crate::error::{Error, Result};

use super::ops::{interface, Access};
use super::shaders::Kernel;

/// How to pick an adapter (`--backend auto|gpu`, `--adapter NAME`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum AdapterChoice {
    /// A real GPU (discrete, integrated or virtual), never a CPU-type adapter; none means "use the
    /// CPU engine" ([`GpuContext::new`] returns `Ok(None)`).
    Auto,
    /// Any adapter, software ones (lavapipe) included; none is an error.
    Any,
    /// The first adapter whose name contains this text (case-insensitive); none is an error.
    Named(String),
}

/// What `dmc devices` reports about one adapter.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AdapterSummary {
    /// The adapter's name as its driver reports it.
    pub name: String,
    /// `DiscreteGpu`, `IntegratedGpu`, `VirtualGpu`, `Cpu` or `Other`.
    pub device_type: String,
    /// `vulkan`, `metal`, `dx12`, ...
    pub backend: String,
    /// The driver's name.
    pub driver: String,
    /// The driver's version and details.
    pub driver_info: String,
    /// Whether the adapter has `SHADER_F16` (the f16 kernels).
    pub shader_f16: bool,
    /// Whether the adapter has subgroup operations.
    pub subgroups: bool,
    /// Whether the adapter has timestamp queries (kernel profiling).
    pub timestamps: bool,
    /// Largest buffer, in bytes.
    pub max_buffer_size: u64,
    /// Largest storage-buffer binding, in bytes.
    pub max_storage_binding: u64,
    /// Workgroup memory per workgroup, in bytes.
    pub max_workgroup_storage: u32,
    /// Most invocations per workgroup.
    pub max_invocations: u32,
    /// Whether `--backend auto` would take it (a real GPU).
    pub is_real_gpu: bool,
}

pub(super) fn summarize(a: &wgpu::Adapter) -> AdapterSummary {
    let info = a.get_info();
    let f = a.features();
    let l = a.limits();
    AdapterSummary {
        name: info.name.clone(),
        device_type: format!("{:?}", info.device_type),
        backend: info.backend.to_string(),
        driver: info.driver.clone(),
        driver_info: info.driver_info.clone(),
        shader_f16: f.contains(wgpu::Features::SHADER_F16),
        subgroups: f.contains(wgpu::Features::SUBGROUP),
        timestamps: f.contains(wgpu::Features::TIMESTAMP_QUERY),
        max_buffer_size: l.max_buffer_size,
        max_storage_binding: l.max_storage_buffer_binding_size,
        max_workgroup_storage: l.max_compute_workgroup_storage_size,
        max_invocations: l.max_compute_invocations_per_workgroup,
        is_real_gpu: is_real_gpu(info.device_type),
    }
}

fn is_real_gpu(t: wgpu::DeviceType) -> bool {
    matches!(
        t,
        wgpu::DeviceType::DiscreteGpu | wgpu::DeviceType::IntegratedGpu | wgpu::DeviceType::VirtualGpu
    )
}

pub(super) fn instance() -> wgpu::Instance {
    // Mesa's window-system code prints "XDG_RUNTIME_DIR is invalid" on stderr for every adapter
    // probe when the variable is unset (headless machines, CI); dmc never presents to a window, so
    // point it at the temporary directory to keep errors one line.
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
            std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
        }
    });
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    wgpu::Instance::new(desc)
}

pub(super) fn adapters(inst: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()))
}

/// Every adapter wgpu sees, for `dmc devices [--json]`.
pub fn list_adapters() -> Vec<AdapterSummary> {
    adapters(&instance()).iter().map(summarize).collect()
}

/// The error text when no adapter exists at all.
pub const NO_ADAPTER: &str = "no GPU adapter found (install mesa-vulkan-drivers for a software one)";

/// Kernel + entry point + tile overrides: the key of the pipeline cache.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PipelineKey {
    /// The shader module.
    pub kernel: Kernel,
    /// The entry point in it.
    pub entry: &'static str,
    /// `gemm.wgsl` overrides `(TM, TN, BK)`, `attention.wgsl` overrides `(QB, KT, DHS)`; zeros
    /// for the other kernels.
    pub tile: (u32, u32, u32),
}

#[derive(Default)]
struct Caches {
    modules: HashMap<Kernel, Arc<wgpu::ShaderModule>>,
    layouts: HashMap<Kernel, (Arc<wgpu::BindGroupLayout>, Arc<wgpu::PipelineLayout>)>,
    pipelines: HashMap<PipelineKey, Arc<wgpu::ComputePipeline>>,
}

/// One adapter's device and queue, with the kernel caches.
pub struct GpuContext {
    /// The wgpu device.
    pub device: wgpu::Device,
    /// The device's queue.
    pub queue: wgpu::Queue,
    /// What the adapter is and can do.
    pub adapter: AdapterSummary,
    /// Limits granted (the adapter's own).
    pub limits: wgpu::Limits,
    /// Features granted (`SHADER_F16`, timestamps where the adapter has them).
    pub features: wgpu::Features,
    /// The longest a read-back waits for the device.
    pub timeout: Duration,
    caches: Mutex<Caches>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext").field("adapter", &self.adapter.name).finish()
    }
}

impl GpuContext {
    /// Open the adapter `choice` picks. `Ok(None)` only for [`AdapterChoice::Auto`] when there is no
    /// real GPU (the caller falls back to the CPU engine).
    pub fn new(choice: &AdapterChoice) -> Result<Option<Self>> {
        let inst = instance();
        let all = adapters(&inst);
        let picked = match choice {
            AdapterChoice::Auto => {
                // prefer discrete, then integrated, then virtual
                let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
                    wgpu::DeviceType::DiscreteGpu => 0,
                    wgpu::DeviceType::IntegratedGpu => 1,
                    _ => 2,
                };
                let mut real: Vec<_> =
                    all.into_iter().filter(|a| is_real_gpu(a.get_info().device_type)).collect();
                real.sort_by_key(rank);
                match real.into_iter().next() {
                    Some(a) => a,
                    None => return Ok(None),
                }
            }
            AdapterChoice::Any => {
                let mut v = all;
                v.sort_by_key(|a| !is_real_gpu(a.get_info().device_type));
                v.into_iter().next().ok_or_else(|| Error::Gpu(NO_ADAPTER.into()))?
            }
            AdapterChoice::Named(name) => {
                let want = name.to_lowercase();
                let names: Vec<String> = all.iter().map(|a| a.get_info().name).collect();
                all.into_iter().find(|a| a.get_info().name.to_lowercase().contains(&want)).ok_or_else(
                    || {
                        if names.is_empty() {
                            Error::Gpu(NO_ADAPTER.into())
                        } else {
                            Error::Gpu(format!("no adapter matches `{name}` (have: {})", names.join(", ")))
                        }
                    },
                )?
            }
        };
        Self::open(&picked).map(Some)
    }

    pub(super) fn open(a: &wgpu::Adapter) -> Result<Self> {
        let summary = summarize(a);
        let wanted = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::SHADER_F16;
        let features = a.features() & wanted;
        let limits = a.limits();
        let desc = wgpu::DeviceDescriptor {
            label: Some("dmc"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        };
        let (device, queue) = pollster::block_on(a.request_device(&desc))
            .map_err(|e| Error::Gpu(format!("cannot open {}: {e}", summary.name)))?;
        Ok(Self {
            device,
            queue,
            adapter: summary,
            limits,
            features,
            timeout: Duration::from_secs(600),
            caches: Mutex::new(Caches::default()),
        })
    }

    /// Whether per-kernel timestamps are available (`--profile`).
    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    fn layout_of(
        &self,
        c: &mut Caches,
        k: Kernel,
    ) -> (Arc<wgpu::BindGroupLayout>, Arc<wgpu::PipelineLayout>) {
        c.layouts
            .entry(k)
            .or_insert_with(|| {
                let mut entries: Vec<wgpu::BindGroupLayoutEntry> = interface(k)
                    .storage
                    .iter()
                    .enumerate()
                    .map(|(i, b)| wgpu::BindGroupLayoutEntry {
                        binding: i as u32,
                        visibility: wgpu::ShaderStages::COMPUTE,
                        ty: wgpu::BindingType::Buffer {
                            ty: wgpu::BufferBindingType::Storage { read_only: b.access == Access::Read },
                            has_dynamic_offset: false,
                            min_binding_size: None,
                        },
                        count: None,
                    })
                    .collect();
                entries.push(wgpu::BindGroupLayoutEntry {
                    binding: entries.len() as u32,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: None,
                    },
                    count: None,
                });
                let bgl = self.device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                    label: Some(k.file()),
                    entries: &entries,
                });
                let pl = self.device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                    label: Some(k.file()),
                    bind_group_layouts: &[Some(&bgl)],
                    immediate_size: 0,
                });
                (Arc::new(bgl), Arc::new(pl))
            })
            .clone()
    }

    /// The bind group layout of a kernel (cached).
    pub fn bind_group_layout(&self, k: Kernel) -> Arc<wgpu::BindGroupLayout> {
        let mut c = self.caches.lock().expect("cache lock");
        self.layout_of(&mut c, k).0
    }

    /// The compute pipeline of `key` (module, layout and pipeline cached).
    pub fn pipeline(&self, key: PipelineKey) -> Arc<wgpu::ComputePipeline> {
        let mut c = self.caches.lock().expect("cache lock");
        if let Some(p) = c.pipelines.get(&key) {
            return p.clone();
        }
        let module = c
            .modules
            .entry(key.kernel)
            .or_insert_with(|| {
                let src = key.kernel.source();
                Arc::new(self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(key.kernel.file()),
                    source: wgpu::ShaderSource::Wgsl(src.into()),
                }))
            })
            .clone();
        let (_, layout) = self.layout_of(&mut c, key.kernel);
        let names = match key.kernel {
            Kernel::Gemm { .. } | Kernel::GemmT { .. } => Some(["TM", "TN", "BK"]),
            Kernel::Attention => Some(["QB", "KT", "DHS"]),
            _ => None,
        };
        let t = key.tile;
        let consts: Vec<(&str, f64)> = names
            .map(|n| n.into_iter().zip([t.0, t.1, t.2]).map(|(n, v)| (n, v as f64)).collect())
            .unwrap_or_default();
        let p = Arc::new(self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(key.entry),
            layout: Some(&layout),
            module: &module,
            entry_point: Some(key.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &consts,
                ..Default::default()
            },
            cache: None,
        }));
        c.pipelines.insert(key, p.clone());
        p
    }

    /// Wait for the queue's work to finish, at most [`GpuContext::timeout`].
    pub fn wait(&self, idx: Option<wgpu::SubmissionIndex>) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait { submission_index: idx, timeout: Some(self.timeout) })
            .map(|_| ())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))
    }
}
