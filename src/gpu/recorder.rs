//! The [`Recorder`]: dispatches recorded in order and submitted in few command buffers with one
//! uniform upload (per-dispatch parameters at dynamic offsets), the [`BindCache`] of bind groups
//! over an engine's buffers, and the per-kernel device times of `--profile` ([`Profile`]).

use std::collections::HashMap;
use std::sync::Arc;

use bytemuck::Pod;
use serde::Serialize;

use crate::error::{Error, Result};

use super::buffer::GBuf;
use super::context::{GpuContext, PipelineKey};
use super::ops::{Act, GemmParams};
use super::shaders::Kernel;
use super::tiles::Tiles;

/// One recorded dispatch.
#[derive(Clone, Debug)]
struct Op {
    key: PipelineKey,
    bufs: Vec<GBuf>,
    params: Vec<u8>,
    groups: [u32; 3],
}

/// Bind groups by (kernel, buffers) and the uniform buffer they share; owned by whoever owns
/// the buffers (an engine's workspace), cleared with them.
#[derive(Default)]
pub struct BindCache {
    groups: HashMap<(Kernel, Vec<u64>), Arc<wgpu::BindGroup>>,
    params: Option<(Arc<wgpu::Buffer>, u64)>,
}

impl std::fmt::Debug for BindCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "BindCache({} groups)", self.groups.len())
    }
}

impl BindCache {
    /// Forget every bind group (their buffers are about to be replaced).
    pub fn clear(&mut self) {
        self.groups.clear();
    }
}

/// Device time per kernel from timestamp queries (`--profile`).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Profile {
    /// `(kernel, calls, total ms)`, in first-use order.
    pub kernels: Vec<(String, u64, f64)>,
}

impl Profile {
    fn add(&mut self, name: &str, ms: f64) {
        match self.kernels.iter_mut().find(|k| k.0 == name) {
            Some(k) => {
                k.1 += 1;
                k.2 += ms;
            }
            None => self.kernels.push((name.to_string(), 1, ms)),
        }
    }
    /// Total device milliseconds.
    pub fn total_ms(&self) -> f64 {
        self.kernels.iter().map(|k| k.2).sum()
    }
}

/// Uniform binding window per dispatch (every params struct fits).
pub(crate) const PARAMS_WINDOW: u64 = 128;
/// Dispatches per command buffer.
const OPS_PER_SUBMIT: usize = 1024;
/// Timestamp queries per query set.
const QUERIES_PER_SET: usize = 4096;

/// Workgroup grid for `n` workgroups over x (and y beyond the per-dimension limit).
pub fn grid(n: usize) -> [u32; 3] {
    let x = n.clamp(1, 65535);
    [x as u32, n.div_ceil(x).max(1) as u32, 1]
}

/// Dispatches recorded in order, then submitted together.
#[derive(Default, Debug)]
pub struct Recorder {
    ops: Vec<Op>,
    tiles: Tiles,
}

impl Recorder {
    /// An empty recorder with the fixed default tiles.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty recorder whose GEMM and attention dispatches take `tiles` (an adapter's tuned
    /// choice, [`super::tune::choose`]); every choice gives the same numbers.
    pub fn with_tiles(tiles: Tiles) -> Self {
        Self { ops: Vec::new(), tiles }
    }

    /// The tiles this recorder's dispatches take.
    pub fn tiles(&self) -> &Tiles {
        &self.tiles
    }

    /// Number of recorded dispatches.
    pub fn len(&self) -> usize {
        self.ops.len()
    }

    /// Whether nothing is recorded.
    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }

    /// Record one dispatch of `entry` of `kernel`: `bufs` bound in the order of the kernel's
    /// [`super::ops::interface`], then `p` as its uniform.
    pub(crate) fn push<P: Pod>(
        &mut self,
        kernel: Kernel,
        entry: &'static str,
        tile: (u32, u32, u32),
        bufs: &[&GBuf],
        p: &P,
        groups: [u32; 3],
    ) {
        debug_assert_eq!(bufs.len(), super::ops::interface(kernel).storage.len(), "{}", kernel.file());
        self.ops.push(Op {
            key: PipelineKey { kernel, entry, tile },
            bufs: bufs.iter().map(|b| (*b).clone()).collect(),
            params: bytemuck::bytes_of(p).to_vec(),
            groups,
        });
    }

    /// Submit everything recorded (no waiting), clearing the recorder. With `profile`, every
    /// dispatch gets its own timestamped pass and this waits and adds the device times.
    pub fn submit(
        &mut self,
        ctx: &GpuContext,
        cache: &mut BindCache,
        profile: Option<&mut Profile>,
    ) -> Result<Option<wgpu::SubmissionIndex>> {
        let ops = std::mem::take(&mut self.ops);
        if ops.is_empty() {
            return Ok(None);
        }
        // one uniform blob, identical parameter blocks shared
        let align = (ctx.limits.min_uniform_buffer_offset_alignment as u64).max(PARAMS_WINDOW);
        let mut blob: Vec<u8> = Vec::new();
        let mut seen: HashMap<&[u8], u32> = HashMap::new();
        let mut offsets = Vec::with_capacity(ops.len());
        for op in &ops {
            let off = *seen.entry(&op.params).or_insert_with(|| {
                let o = blob.len() as u32;
                blob.extend_from_slice(&op.params);
                blob.resize(o as usize + align as usize, 0);
                o
            });
            offsets.push(off);
        }
        let need = blob.len() as u64;
        if cache.params.as_ref().is_none_or(|(_, cap)| *cap < need) {
            let cap = need.next_power_of_two().max(4096);
            let buf = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: cap,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            cache.params = Some((Arc::new(buf), cap));
            cache.groups.clear();
        }
        let params = cache.params.as_ref().expect("params buffer").0.clone();
        ctx.queue.write_buffer(&params, 0, &blob);

        if let Some(op) = ops.iter().find(|op| op.key.kernel.needs_f16()) {
            if !ctx.features.contains(wgpu::Features::SHADER_F16) {
                return Err(Error::Gpu(format!(
                    "{} ({}) needs the SHADER_F16 feature, which {} lacks",
                    op.key.kernel.file(),
                    op.key.entry,
                    ctx.adapter.name
                )));
            }
        }
        let mut groups = Vec::with_capacity(ops.len());
        let mut pipes = Vec::with_capacity(ops.len());
        for op in &ops {
            let key = (op.key.kernel, op.bufs.iter().map(|b| b.id).collect::<Vec<_>>());
            let bg = cache
                .groups
                .entry(key)
                .or_insert_with(|| {
                    let layout = ctx.bind_group_layout(op.key.kernel);
                    let mut entries: Vec<wgpu::BindGroupEntry> = op
                        .bufs
                        .iter()
                        .enumerate()
                        .map(|(i, b)| wgpu::BindGroupEntry {
                            binding: i as u32,
                            resource: b.buf.as_entire_binding(),
                        })
                        .collect();
                    entries.push(wgpu::BindGroupEntry {
                        binding: op.bufs.len() as u32,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: &params,
                            offset: 0,
                            size: wgpu::BufferSize::new(PARAMS_WINDOW),
                        }),
                    });
                    Arc::new(ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: None,
                        layout: &layout,
                        entries: &entries,
                    }))
                })
                .clone();
            groups.push(bg);
            pipes.push(ctx.pipeline(op.key));
        }

        let timed = profile.is_some() && ctx.has_timestamps();
        let mut last = None;
        let mut sets = Vec::new();
        for (c, chunk) in ops.chunks(OPS_PER_SUBMIT).enumerate() {
            let mut enc =
                ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("dmc") });
            let base = c * OPS_PER_SUBMIT;
            if timed {
                for (j, op) in chunk.iter().enumerate() {
                    let i = base + j;
                    if (2 * i) % QUERIES_PER_SET == 0 {
                        let n = (2 * (ops.len() - i)).min(QUERIES_PER_SET);
                        sets.push((
                            ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                                label: Some("profile"),
                                ty: wgpu::QueryType::Timestamp,
                                count: n as u32,
                            }),
                            n,
                        ));
                    }
                    let q = ((2 * i) % QUERIES_PER_SET) as u32;
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(op.key.entry),
                        timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                            query_set: &sets.last().expect("query set").0,
                            beginning_of_pass_write_index: Some(q),
                            end_of_pass_write_index: Some(q + 1),
                        }),
                    });
                    pass.set_pipeline(&pipes[i]);
                    pass.set_bind_group(0, Some(&*groups[i]), &[offsets[i]]);
                    pass.dispatch_workgroups(op.groups[0], op.groups[1], op.groups[2]);
                }
            } else {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("dmc"),
                    timestamp_writes: None,
                });
                for (j, op) in chunk.iter().enumerate() {
                    let i = base + j;
                    pass.set_pipeline(&pipes[i]);
                    pass.set_bind_group(0, Some(&*groups[i]), &[offsets[i]]);
                    pass.dispatch_workgroups(op.groups[0], op.groups[1], op.groups[2]);
                }
            }
            last = Some(ctx.queue.submit([enc.finish()]));
        }
        if let (true, Some(prof)) = (timed, profile) {
            let total: usize = sets.iter().map(|s| s.1).sum();
            let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamps"),
                size: (total * 8) as u64,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let mut at = 0u64;
            for (qs, n) in &sets {
                enc.resolve_query_set(qs, 0..*n as u32, &resolve, at);
                at += (*n * 8) as u64;
            }
            ctx.queue.submit([enc.finish()]);
            let raw = ctx.read_bytes(&resolve, (total * 8) as u64)?;
            let ticks: &[u64] = bytemuck::cast_slice(&raw);
            let period = ctx.queue.get_timestamp_period() as f64;
            for (i, op) in ops.iter().enumerate() {
                let ms = ticks[2 * i + 1].saturating_sub(ticks[2 * i]) as f64 * period * 1e-6;
                prof.add(op_name(op), ms);
            }
        }
        Ok(last)
    }
}

fn op_name(op: &Op) -> &'static str {
    if matches!(op.key.kernel, Kernel::GemmT { .. }) {
        let p: GemmParams = bytemuck::pod_read_unaligned(&op.params);
        return if p.act == Act::None.grad_code() { "gemm_t" } else { "gemm_t+act'" };
    }
    if matches!(op.key.kernel, Kernel::Gemm { .. }) {
        let p: GemmParams = bytemuck::pod_read_unaligned(&op.params);
        match (p.act, p.resid_mode) {
            (a, _) if a == Act::Silu.code() => "gemm+silu",
            (a, _) if a == Act::Gelu.code() => "gemm+gelu",
            (_, 0) => "gemm",
            _ => "gemm+residual",
        }
    } else {
        op.key.entry
    }
}
