//! [`OpsRig`]: the GPU engine's ops (`GpuOps`) over buffers a caller uploads, so that each op
//! can be checked on its own against the CPU engine's (the op parity tests).

use std::sync::Arc;

use crate::error::Result;
use crate::nn::ops::Tensor;

use super::buffer::GBuf;
use super::context::GpuContext;
use super::engine::Workspace;
use super::net_ops::{GpuOps, StepRow};
use super::recorder::{BindCache, Recorder};

/// A workspace, a recorder and the buffers one `GpuOps` reads besides its tensors: the f32
/// parameters (GEMM weights too), a step table, the labels, the key mask and a scene's keys and
/// values.
pub struct OpsRig {
    ctx: Arc<GpuContext>,
    ws: Workspace,
    rec: Recorder,
    params: GBuf,
    step: Option<StepRow>,
    labels: Option<GBuf>,
    mask: Option<GBuf>,
    scene: Option<(GBuf, usize)>,
}

impl OpsRig {
    /// A rig whose parameter buffer holds `params` (an op's parameters are offsets into it).
    pub fn new(ctx: &Arc<GpuContext>, params: &[f32]) -> Result<Self> {
        Ok(Self {
            ctx: ctx.clone(),
            ws: Workspace::new(ctx),
            rec: Recorder::new(),
            params: ctx.upload_f32(params)?,
            step: None,
            labels: None,
            mask: None,
            scene: None,
        })
    }

    /// The step table `table`, this step's row at element `t0`, its vectors `width` wide.
    pub fn step_table(&mut self, table: &[f32], t0: usize, width: usize) -> Result<()> {
        self.step = Some(StepRow { tables: self.ctx.upload_f32(table)?, t0, width });
        Ok(())
    }

    /// The call's labels, one per row.
    pub fn labels(&mut self, labels: &[u32]) -> Result<()> {
        self.labels = Some(self.ctx.upload_u32(labels)?);
        Ok(())
    }

    /// The call's key padding mask (true: a real key).
    pub fn mask(&mut self, mask: &[bool]) -> Result<()> {
        let m: Vec<u32> = mask.iter().map(|&b| b as u32).collect();
        self.mask = Some(self.ctx.upload_u32(&m)?);
        Ok(())
    }

    /// A scene's cross-attention keys and values `[layers, m, 2W]` (each row `k|v`).
    pub fn scene(&mut self, kv: &[f32], m: usize) -> Result<()> {
        self.scene = Some((self.ctx.upload_f32(kv)?, m));
        Ok(())
    }

    /// `data` as a `[rows, cols]` tensor at element `off` of a buffer of its own whose other
    /// elements are NaN (so that an op writing outside its tensor shows).
    pub fn tensor(&self, data: &[f32], off: usize, rows: usize, cols: usize) -> Result<Tensor<GBuf>> {
        assert_eq!(data.len(), rows * cols, "a tensor's data");
        let mut all = vec![f32::NAN; off + data.len() + 3];
        all[off..off + data.len()].copy_from_slice(data);
        Ok(Tensor::at(self.ctx.upload_f32(&all)?, off, rows, cols))
    }

    /// Record ops with `f`.
    pub fn record<R>(&mut self, f: impl FnOnce(&mut GpuOps) -> R) -> R {
        let mut o = GpuOps {
            rec: &mut self.rec,
            ws: &mut self.ws,
            wb: self.params.clone(),
            mb: self.params.clone(),
            step: self.step.clone(),
            labels: self.labels.clone(),
            mask: self.mask.clone(),
            scene: self.scene.clone(),
        };
        f(&mut o)
    }

    /// Run what is recorded and read every element of `t`'s buffer back.
    pub fn read(&mut self, t: &Tensor<GBuf>) -> Result<Vec<f32>> {
        let mut cache = BindCache::default();
        self.rec.submit(&self.ctx, &mut cache, None)?;
        self.ctx.read_f32(&t.buf, t.buf.len)
    }
}
