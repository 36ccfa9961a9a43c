//! One chunk of trajectories on the device as the reverse chain's engine
//! ([`crate::sampler::chain::ChainEngine`]): the chain's primitives are recorded into one command
//! stream; only classifier guidance goes to the host (its classifier runs there), once per guided
//! move and iteration.

use super::{Buf, ChunkInputs, GpuBackend, TableRow};
use crate::backend::{Chunk, Job, PriorTable};
use crate::error::Result;
use crate::gpu::buffer::GBuf;
use crate::gpu::ops::reverse::coeff_table;
use crate::gpu::ops::{Act, ReverseParams};
use crate::gpu::recorder::Recorder;
use crate::process::ToX0;
use crate::sampler::chain::{ChainEngine, Through};

/// The device state of one chunk: its inputs, tables and the recorder the moves go into.
pub(super) struct GpuChunk<'a> {
    eng: &'a mut GpuBackend,
    rec: Recorder,
    /// The network's inputs (2N rows under classifier-free guidance).
    inp: ChunkInputs,
    /// Classifier guidance's tape forward takes the conditional rows `[0, N)` of `inp`.
    tape_inp: ChunkInputs,
    tables: GBuf,
    tw: usize,
    modes: GBuf,
    prior: GBuf,
    coeffs: GBuf,
    x: GBuf,
    xhat: GBuf,
    /// Multistep solvers: the previous move's `xhat_0` (a one-element stand-in otherwise).
    prev: GBuf,
    /// Inpainting: the table of pinned values and its width.
    pins: Option<(GBuf, usize)>,
    rp: ReverseParams,
    rows: usize,
    d: usize,
    /// Host copies for classifier guidance: the cotangent and the VJP's `d_x`.
    cot: Vec<f32>,
    dx: Vec<f32>,
    /// Classifier guidance through a prediction's conversion (docs/method.md, "Prediction types"), on the
    /// host, and scratch for `xhat_0` and the classifier's `g`.
    host: Option<HostConversion>,
    cg_xh0: Vec<f32>,
    cg_g: Vec<f32>,
}

/// What the host needs to convert a guided move's network output (docs/method.md, "Prediction types").
struct HostConversion {
    to_x0: Vec<ToX0>,
    modes: Vec<u32>,
    prior: PriorTable,
    d: usize,
}

impl HostConversion {
    /// Classifier guidance through move `i`'s conversion for the states `x` (host copies).
    fn at<'s>(&'s self, i: usize, x: &'s [f32]) -> Through<'s> {
        Through { conv: self.to_x0[i], x, modes: &self.modes, prior: &self.prior, d: self.d }
    }
}

impl<'a> GpuChunk<'a> {
    /// Upload the chunk's inputs and tables and record its once-per-chunk work. `chunk` has
    /// passed [`crate::sampler::chain::check`] and fits the engine's limits.
    pub(super) fn new(eng: &'a mut GpuBackend, job: &Job, chunk: &Chunk) -> Result<Self> {
        eng.tape = None;
        let rows = chunk.rows();
        let d = eng.arch.dim();
        let pr = job.prior;
        // classifier-free guidance (docs/method.md, "Methods and guidance"): rows [0, N) the conditional
        // pass, [N, 2N) the null-label pass, one network evaluation of 2N rows per step
        let null_labels: Vec<u32>;
        let cond2: Vec<f32>;
        let doubled;
        let net_chunk = match (job.cfg_scale, eng.arch.labels(), chunk.labels) {
            (Some(_), Some(k), Some(l)) => {
                null_labels = l.iter().copied().chain(std::iter::repeat_n(k as u32, rows)).collect();
                cond2 = chunk.cond.map(|c| [c, c].concat()).unwrap_or_default();
                doubled =
                    Chunk { labels: Some(&null_labels), cond: chunk.cond.map(|_| &cond2[..]), ..*chunk };
                &doubled
            }
            _ => chunk,
        };
        let net_rows = if job.cfg_scale.is_some() { 2 * rows } else { rows };
        let mut rec = eng.recorder();
        let inp = eng.prepare(&mut rec, net_chunk, net_rows)?;
        let ts: Vec<usize> = job.plan.iter().map(|s| s.t).collect();
        let (tables, tw) = eng.time_tables(&ts)?;
        let modes = eng.ws.buf(Buf::Modes, rows)?;
        eng.ctx.write_u32(&modes, 0, chunk.modes);
        let mut prior_t: Vec<f32> = pr.means.clone();
        prior_t.extend_from_slice(&pr.sigmas);
        let prior = eng.ws.buf(Buf::Prior, prior_t.len())?;
        eng.ctx.write_f32(&prior, 0, &prior_t);
        let coeff_t = coeff_table(job.plan, job.to_x0);
        let coeffs = eng.ws.buf(Buf::Coeffs, coeff_t.len())?;
        eng.ctx.write_f32(&coeffs, 0, &coeff_t);
        let x = eng.ws.buf(Buf::X, net_rows * d)?;
        let xhat = eng.ws.buf(Buf::Xhat, net_rows * d)?;
        let multistep = job.plan.iter().any(|c| c.a_prev != 0.0);
        let prev = eng.ws.buf(Buf::Prev, if multistep { rows * d } else { 1 })?;
        // inpainting: the pinned values per row, computed once on the host with the CPU
        // engine's expression (the table: the coordinates, then [rows, pairs] values)
        let pins = match (job.inpaint, chunk.cond) {
            (Some(ip), Some(cv)) => {
                let cw = cv.len() / rows.max(1);
                // a coordinate pinned twice takes its last pair, as the CPU engine's loop
                let mut last: Vec<(usize, usize)> = Vec::new();
                for (p, &(j, _)) in ip.pairs.iter().enumerate() {
                    match last.iter_mut().find(|e| e.0 == j) {
                        Some(e) => e.1 = p,
                        None => last.push((j, p)),
                    }
                }
                let w = last.len();
                let mut table: Vec<f32> = last.iter().map(|&(j, _)| j as f32).collect();
                for r in 0..rows {
                    table.extend(
                        last.iter().map(|&(_, p)| (cv[r * cw + ip.pairs[p].1] - ip.shift[p]) / ip.scale[p]),
                    );
                }
                let b = eng.ws.buf(Buf::Inpaint, table.len())?;
                eng.ctx.write_f32(&b, 0, &table);
                Some((b, w))
            }
            _ => None,
        };
        let mut rp = ReverseParams::new(rows, d, job.seed, chunk.first_index, pr.k);
        if let Some(v) = job.clip_x0 {
            (rp.use_clip, rp.clip) = (1, v);
        }
        rp.convert = job.to_x0.is_some() as u32;
        rp.multistep = multistep as u32;
        rp.start_shift = job.start_shift;
        let tape_inp = ChunkInputs { rows, labels: inp.labels.clone(), ctx_tokens: inp.ctx_tokens };
        Ok(Self {
            eng,
            rec,
            inp,
            tape_inp,
            tables,
            tw,
            modes,
            prior,
            coeffs,
            x,
            xhat,
            prev,
            pins,
            rp,
            rows,
            d,
            cot: Vec::new(),
            dx: Vec::new(),
            host: job.to_x0.filter(|_| job.guidance.is_some()).map(|t| HostConversion {
                to_x0: t.to_vec(),
                modes: chunk.modes.to_vec(),
                prior: pr.clone(),
                d,
            }),
            cg_xh0: Vec::new(),
            cg_g: Vec::new(),
        })
    }

    /// Submit what is recorded and read the chunk's `x [rows, D]` back into `out`.
    pub(super) fn finish(mut self, out: &mut [f32]) -> Result<()> {
        self.eng.tape = None;
        self.submit()?;
        let n = self.rows * self.d;
        let v = self.eng.ctx.read_f32(&self.x, n)?;
        out[..n].copy_from_slice(&v);
        Ok(())
    }

    fn submit(&mut self) -> Result<()> {
        let e = &mut *self.eng;
        self.rec.submit(&e.ctx, &mut e.ws.cache, e.profile.as_mut())?;
        Ok(())
    }
}

impl ChainEngine for GpuChunk<'_> {
    fn prior_draw(&mut self) -> Result<()> {
        self.rp.stream = crate::rng::STREAM_PRIOR;
        self.rec.prior_draw(&self.x, &self.modes, &self.prior, self.rp);
        Ok(())
    }

    fn pin(&mut self) -> Result<()> {
        if let Some((b, w)) = &self.pins {
            self.rec.pin(b, &self.x, self.rows, *w, self.d);
        }
        Ok(())
    }

    fn denoise(&mut self, i: usize) -> Result<()> {
        self.eng.record_forward(
            &mut self.rec,
            &self.inp,
            TableRow { tables: &self.tables, step: i, tw: self.tw },
        )
    }

    fn denoise_pair(&mut self, i: usize) -> Result<()> {
        // the null-label rows [N, 2N) read a copy of x
        let n = self.rows * self.d;
        self.rec.copy_within(&self.coeffs, &self.x, 0, n, n);
        self.eng.record_forward(
            &mut self.rec,
            &self.inp,
            TableRow { tables: &self.tables, step: i, tw: self.tw },
        )
    }

    fn mix(&mut self, lambda: f32) -> Result<()> {
        let n = self.rows * self.d;
        self.rec.mix(&self.coeffs, &self.xhat, 0, n, n, lambda);
        Ok(())
    }

    /// The recorded forward is submitted and `xhat_0` read back, the cotangent computed on the
    /// host and uploaded, the backward submitted and `d_x` read back.
    fn denoise_vjp(
        &mut self,
        i: usize,
        shift: Option<&[f32]>,
        cotangent: &mut dyn FnMut(&[f32], &mut [f32]),
    ) -> Result<&[f32]> {
        let n = self.rows * self.d;
        let (src, dst) = match shift {
            None => (self.x.clone(), self.xhat.clone()),
            Some(delta) => {
                let e = &mut *self.eng;
                let (xin, xh_it, delta_b) =
                    (e.ws.buf(Buf::CgX, n)?, e.ws.buf(Buf::CgXhat, n)?, e.ws.buf(Buf::CgDelta, n)?);
                // everything reading Buf::CgDelta was submitted by the last iteration
                e.ctx.write_f32(&delta_b, 0, delta);
                self.rec.act_fwd(&self.x, 0, &xin, 0, n, Act::None);
                self.rec.add_scaled(&delta_b, 0, &xin, 0, n, 1.0);
                (xin, xh_it)
            }
        };
        let row = TableRow { tables: &self.tables, step: i, tw: self.tw };
        let info = self.eng.record_forward_tape(&mut self.rec, &self.tape_inp, row, (&src, &dst))?;
        self.submit()?;
        let f = self.eng.ctx.read_f32(&dst, n)?;
        self.cot.clear();
        self.cot.resize(n, 0.0);
        // a noise or velocity network: the classifier sees the converted xhat_0 at the input
        // the network was evaluated at, and the network the cotangent of its own output
        let x_in = match self.host {
            Some(_) => self.eng.ctx.read_f32(&src, n)?,
            None => Vec::new(),
        };
        match self.host.as_ref().map(|h| h.at(i, &x_in)) {
            Some(t) => t.cotangent(&f, &mut self.cot, &mut self.cg_xh0, &mut self.cg_g, cotangent),
            None => cotangent(&f, &mut self.cot),
        }
        let (gb, dxb) = self.eng.vjp_io(self.rows)?;
        self.eng.ctx.write_f32(&gb, 0, &self.cot);
        self.eng.record_backward(&mut self.rec, info)?;
        self.submit()?;
        self.dx = self.eng.ctx.read_f32(&dxb, n)?;
        if let Some(t) = self.host.as_ref().map(|h| h.at(i, &[])) {
            t.finish(&self.cg_g, &mut self.dx);
        }
        Ok(&self.dx)
    }

    /// Computed on the host (the chunk's modes and conversion), uploaded and added to `xhat`.
    fn correct(&mut self, i: usize, delta: &[f32]) -> Result<()> {
        let n = self.rows * self.d;
        let mut raw = delta[..n].to_vec();
        if let Some(h) = &self.host {
            crate::sampler::chain::raw_correction(Some(&h.to_x0[i]), &h.modes, &h.prior, self.d, &mut raw);
        }
        // everything reading cg.x0 was submitted by this move's denoise_vjp
        let b = self.eng.ws.buf(Buf::CgX0, n)?;
        self.eng.ctx.write_f32(&b, 0, &raw);
        self.rec.add_scaled(&b, 0, &self.xhat, 0, n, 1.0);
        Ok(())
    }

    fn reverse_move(&mut self, i: usize, delta: Option<&[f32]>) -> Result<()> {
        let n = self.rows * self.d;
        let delta_b = match delta {
            Some(v) => {
                let b = self.eng.ws.buf(Buf::CgDelta, n)?;
                self.eng.ctx.write_f32(&b, 0, v);
                Some(b)
            }
            None => None,
        };
        self.rp.stream = (i + 1) as u32;
        self.rp.step = i as u32;
        self.rec.reverse_step(
            &self.x,
            &self.xhat,
            &self.modes,
            &self.prior,
            &self.coeffs,
            &self.prev,
            self.rp,
        );
        if let Some(b) = delta_b {
            self.rec.add_scaled(&b, 0, &self.x, 0, n, 1.0);
        }
        Ok(())
    }
}
