//! Device storage buffers ([`GBuf`]): creation within the adapter's limits, uploads (f32, u32,
//! f16), writes and read-backs.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crate::error::{Error, Result};

use super::context::GpuContext;

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// A device storage buffer of `len` 32-bit words (f32 or u32 elements, or pairs of f16).
#[derive(Clone, Debug)]
pub struct GBuf {
    pub(crate) buf: Arc<wgpu::Buffer>,
    pub(crate) id: u64,
    /// Number of 32-bit words.
    pub len: usize,
    /// Whether it holds f16 elements (two per word; GEMM weights under [`crate::gpu::Precision::F16`]).
    pub f16: bool,
}

impl GpuContext {
    /// A storage buffer of `len` 32-bit elements (contents unspecified until written).
    pub fn buffer(&self, len: usize) -> Result<GBuf> {
        let bytes = (len.max(1) * 4) as u64;
        if bytes > self.limits.max_storage_buffer_binding_size || bytes > self.limits.max_buffer_size {
            return Err(Error::Gpu(format!(
                "a buffer of {bytes} bytes exceeds the adapter's limits (storage binding {} bytes)",
                self.limits.max_storage_buffer_binding_size
            )));
        }
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(GBuf { buf: Arc::new(buf), id: NEXT_ID.fetch_add(1, Ordering::Relaxed), len, f16: false })
    }

    /// A buffer holding `data` rounded to f16 (round to nearest even; element offsets into it
    /// count f16 elements). Needs `SHADER_F16` to be read by a kernel.
    pub fn upload_f16(&self, data: &[f32]) -> Result<GBuf> {
        let words: Vec<u32> = data
            .chunks(2)
            .map(|c| {
                let lo = half::f16::from_f32(c[0]).to_bits() as u32;
                let hi = c.get(1).map_or(0, |&v| half::f16::from_f32(v).to_bits() as u32);
                lo | hi << 16
            })
            .collect();
        let mut b = self.upload_u32(&words)?;
        b.f16 = true;
        Ok(b)
    }

    /// A buffer holding `data`.
    pub fn upload_f32(&self, data: &[f32]) -> Result<GBuf> {
        let b = self.buffer(data.len())?;
        self.write_f32(&b, 0, data);
        Ok(b)
    }

    /// A buffer holding `data`.
    pub fn upload_u32(&self, data: &[u32]) -> Result<GBuf> {
        let b = self.buffer(data.len())?;
        self.write_u32(&b, 0, data);
        Ok(b)
    }

    /// Write `data` at element `offset` (ordered before the next submission).
    pub fn write_f32(&self, b: &GBuf, offset: usize, data: &[f32]) {
        if !data.is_empty() {
            self.queue.write_buffer(&b.buf, (offset * 4) as u64, bytemuck::cast_slice(data));
        }
    }

    /// Write `data` at element `offset`.
    pub fn write_u32(&self, b: &GBuf, offset: usize, data: &[u32]) {
        if !data.is_empty() {
            self.queue.write_buffer(&b.buf, (offset * 4) as u64, bytemuck::cast_slice(data));
        }
    }

    /// Fill with NaN (tests poison outputs so unwritten elements show).
    pub fn poison(&self, b: &GBuf) {
        self.write_f32(b, 0, &vec![f32::NAN; b.len]);
    }

    /// Read the first `len` elements back (waits for all submitted work).
    pub fn read_f32(&self, b: &GBuf, len: usize) -> Result<Vec<f32>> {
        Ok(bytemuck::cast_slice(&self.read_bytes(&b.buf, (len * 4) as u64)?).to_vec())
    }

    /// Read the first `len` elements back as u32.
    pub fn read_u32(&self, b: &GBuf, len: usize) -> Result<Vec<u32>> {
        Ok(bytemuck::cast_slice(&self.read_bytes(&b.buf, (len * 4) as u64)?).to_vec())
    }

    pub(crate) fn read_bytes(&self, src: &wgpu::Buffer, bytes: u64) -> Result<Vec<u8>> {
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(src, 0, &staging, 0, bytes);
        let idx = self.queue.submit([enc.finish()]);
        self.map_and_read(&staging, idx)
    }

    fn map_and_read(&self, staging: &wgpu::Buffer, idx: wgpu::SubmissionIndex) -> Result<Vec<u8>> {
        let (tx, rx) = std::sync::mpsc::channel();
        staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait(Some(idx))?;
        rx.recv_timeout(self.timeout)
            .map_err(|_| Error::Gpu("the read-back never completed".into()))?
            .map_err(|e| Error::Gpu(format!("read-back failed: {e}")))?;
        let data = staging.slice(..).get_mapped_range().map_err(|e| Error::Gpu(e.to_string()))?.to_vec();
        staging.unmap();
        Ok(data)
    }
}
