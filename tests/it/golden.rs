//! Golden outputs: the sha256 of the `samples` of a fixed set of requests on the CPU engine and
//! on the GPU engine (lavapipe), recorded before the reverse chain was rewritten once for both
//! engines (`sampler::chain`, docs/architecture.md, "How `dmc sample` flows"). A refactor of the chain, the
//! networks' forwards or the kernels that changes any bit of any of these outputs fails here.
//!
//! The CPU hashes are exact on every x86-64 machine with AVX2 and FMA (matrixmultiply's kernel
//! and the engine's reduction order fix every bit). The GPU hashes are exact for the adapter they
//! were recorded on (`GPU_ADAPTER`); on another adapter the GPU outputs are held to the CPU's
//! within the f32 tolerance instead, and the test says so.
//!
//! The three conditional-mlp CPU hashes were re-recorded once, when the mlp was written over the
//! op interface: its input's base `cond_proj(c) + label_emb[L]` is now formed before `in_proj(x)`
//! is added (as the GPU always did). No other hash moved.

use crate::common::gpu::{gpu_or_skip, random_weights, rel_err, Rand, GPU_F32};
use dmc::backend::{Backend, Chunk, Inpaint, Job, PriorTable, SceneRef};
use dmc::gpu::{GpuBackend, Precision};
use dmc::guidance::{Guidance, TaskSurrogate};
use dmc::model::Normalizer;
use dmc::nn::{ArchConfig, Denoiser, MlpConfig, TransformerConfig};
use dmc::process::{reverse_plan, SamplerKind, StepCoeffs};
use dmc::sampler::cpu::CpuBackend;
use dmc::schedule::{Schedule, ScheduleKind, Spacing};
use dmc::task::task_by_name;
use sha2::{Digest, Sha256};

/// The adapter the GPU hashes were recorded on.
const GPU_ADAPTER: &str = "llvmpipe";

fn toy() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 2,
        hidden: 32,
        blocks: 2,
        ratio: 2,
        time_dim: 16,
        cond_dim: None,
        labels: None,
    })
}

fn cond_mlp() -> ArchConfig {
    ArchConfig::Mlp(MlpConfig {
        dim: 6,
        hidden: 48,
        blocks: 2,
        ratio: 2,
        time_dim: 16,
        cond_dim: Some(3),
        labels: Some(4),
    })
}

fn drive_tf() -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: 160,
        tokens: 20,
        width: 16,
        heads: 4,
        layers: 2,
        ratio: 2,
        time_dim: 16,
        ctx_dim: Some(28),
        ctx_layers: 1,
        cond_dim: None,
        labels: None,
    })
}

fn plan(kind: SamplerKind, steps: usize, eta: f64) -> Vec<StepCoeffs> {
    let s = Schedule::new(ScheduleKind::Linear, 1000).unwrap();
    let ts = s.timesteps(steps, Spacing::Trailing).unwrap();
    reverse_plan(&s, kind, &ts, eta).unwrap()
}

fn prior(r: &mut Rand, k: usize, d: usize, unimodal: bool) -> PriorTable {
    if unimodal {
        return PriorTable { k, dim: d, means: vec![0.0; k * d], sigmas: vec![1.0; k] };
    }
    PriorTable {
        k,
        dim: d,
        means: r.normals(k * d, 2.0),
        sigmas: (0..k).map(|i| 0.5 + i as f32 * 0.25).collect(),
    }
}

/// One recorded request.
struct Case {
    name: &'static str,
    arch: ArchConfig,
    kind: SamplerKind,
    steps: usize,
    eta_ddim: f64,
    unimodal: bool,
    k: usize,
    rows: usize,
    clip: Option<f32>,
    cfg: Option<f32>,
    /// (task, iterations, eta)
    cg: Option<(&'static str, usize, f64)>,
    inpaint: bool,
    cpu: &'static str,
    gpu: &'static str,
}

fn cases() -> Vec<Case> {
    let base = |name, arch| Case {
        name,
        arch,
        kind: SamplerKind::Ddpm,
        steps: 20,
        eta_ddim: 0.0,
        unimodal: false,
        k: 4,
        rows: 37,
        clip: None,
        cfg: None,
        cg: None,
        inpaint: false,
        cpu: "",
        gpu: "",
    };
    vec![
        Case {
            cpu: "91605476b762ae9b239132d9a8273f2d6e8690b1beb7c15b968aa73b1adf256d",
            gpu: "b0226355599ed07d8bcc3b8e867a3e595c2938037ddc5facd8617c3c80f327d3",
            ..base("toy coupled ddpm", toy())
        },
        Case {
            unimodal: true,
            kind: SamplerKind::Ddim,
            steps: 10,
            cpu: "e465321062d78f90ddb1333b44642e418996ceafd96996e3b76a619d1aff10ff",
            gpu: "24ef9a2d6f3b094aa321f39c8055c1c1d8aea6be0ad5f357aee70597fdba57fd",
            ..base("toy unimodal ddim", toy())
        },
        Case {
            kind: SamplerKind::Ddim,
            steps: 12,
            eta_ddim: 0.5,
            clip: Some(1.5),
            cpu: "701c95817b4ba989678c923585ce9c38e85d40ecc14d2b0c708ebe57aa3bff2d",
            gpu: "ef83bae382e3ba01340ef8f97b9b5b111689ecd5d999c55dcfe471a0f89dd255",
            ..base("toy coupled ddim eta 0.5 clip", toy())
        },
        Case {
            cfg: Some(1.5),
            steps: 12,
            k: 3,
            cpu: "5479c6a31f7e0c0aa61d75b4fa3bf29487b7a6768d2f8e817071c818c09d7ae3",
            gpu: "558acfeeef8c1821da5cdb0d03228388102df185126d90ec04b82656ef7a65f4",
            ..base("mlp cond cfg", cond_mlp())
        },
        Case {
            cg: Some(("toy2d", 2, 0.3)),
            steps: 10,
            cpu: "821a871c10408d6af2a1a8e8bcf21550057c6c2fdb15874bb4ec10008cc0accf",
            gpu: "94d53c80fd41145ba90c5626d728cb53adec2ebe5f2ca840d25dfff0fea82860",
            ..base("toy cg 2 iters", toy())
        },
        Case {
            inpaint: true,
            steps: 8,
            k: 3,
            cpu: "bb3521136d36436f3c990308df224bc56c93478f8611b7d68c5388708a3552f8",
            gpu: "aaf3e3121e0427b71314456427a3cbdef06436203e4326bc534b254a57db5215",
            ..base("mlp inpaint", cond_mlp())
        },
        Case {
            inpaint: true,
            cfg: Some(2.0),
            steps: 8,
            k: 3,
            cpu: "5ca96157afc797479205b250a2af80ca288aa5939ad41e97c62572cd50d3e29b",
            gpu: "8ce481f95338db9737f97b7a221b400833e502f8eb045981b0db75e1dd44ac61",
            ..base("mlp inpaint cfg", cond_mlp())
        },
        Case {
            k: 9,
            rows: 6,
            steps: 8,
            cpu: "d793b9065dd7b8f9bb8cbc9d50da4c09cac7f4509a6073a56eac436765236fc2",
            gpu: "6fba7c4cc2442eae1059d709a6d498f2bdde5e508ffe78ed21fb7fbb845d3e57",
            ..base("drive tf context ddpm", drive_tf())
        },
        Case {
            k: 9,
            rows: 6,
            steps: 6,
            kind: SamplerKind::Ddim,
            cpu: "526525406feaa67eed2a6a785faa6cba840e8d12aac1fdef4aba5100a7223c2f",
            gpu: "af7a4f11f901144d98839317bda2c3c33de82ca9c8a9951762a8be3815c27806",
            ..base("drive tf context ddim", drive_tf())
        },
        Case {
            k: 9,
            rows: 5,
            steps: 6,
            cg: Some(("drive", 1, 2.0)),
            cpu: "d1a102c9a887157bfe4d26e88d1a4a9533847fd9d024d9877a6c7bbdb350738c",
            gpu: "17059974c04a48515b43e29067a24f78dcb243f188b8ee0a481bcd6335ea91d4",
            ..base("drive tf context cg", drive_tf())
        },
    ]
}

fn sha(v: &[f32]) -> String {
    let mut h = Sha256::new();
    for x in v {
        h.update(x.to_le_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Runs every case on `backend(arch, weights)`; returns (name, output) per case.
fn run_all(
    backend: &mut dyn FnMut(&ArchConfig, &dmc::tensor::Weights) -> Box<dyn Backend>,
) -> Vec<(String, Vec<f32>)> {
    let mut outs = Vec::new();
    for (ci, c) in cases().iter().enumerate() {
        let mut r = Rand::new(1000 + ci as u64);
        let w = random_weights(&c.arch, 77 + ci as u64);
        let d = c.arch.dim();
        let pr = prior(&mut r, c.k, d, c.unimodal);
        let pl = plan(c.kind, c.steps, c.eta_ddim);
        let modes: Vec<u32> = (0..c.rows).map(|_| r.below(c.k as u32)).collect();
        let labels: Vec<u32> = modes.iter().map(|&m| m % c.arch.labels().unwrap_or(1) as u32).collect();
        let cond = r.normals(c.rows * c.arch.cond_dim().unwrap_or(0), 1.0);
        let m = if c.arch.ctx_dim().is_some() { 7 } else { 0 };
        let cf = c.arch.ctx_dim().unwrap_or(0);
        let mask: Vec<bool> = (0..m).map(|j| j % 3 != 2).collect();
        let ctx = r.normals(m * cf, 1.0);
        let chunk = Chunk {
            first_index: 100 + ci as u64,
            modes: &modes,
            labels: c.arch.labels().map(|_| &labels[..]),
            cond: c.arch.cond_dim().map(|_| &cond[..]),
            context: c.arch.ctx_dim().map(|_| SceneRef { tokens: m, features: &ctx, mask: &mask }),
        };
        let norm = Normalizer {
            shift: (0..d).map(|i| 0.3 - 0.1 * (i % 5) as f32).collect(),
            scale: (0..d).map(|i| 0.6 + 0.4 * (i % 3) as f32).collect(),
        };
        let task = c.cg.map(|(t, _, _)| task_by_name(t).unwrap());
        let surrogate = task.as_ref().map(|t| TaskSurrogate::new(t.as_ref()));
        let guidance = surrogate.as_ref().map(|s| Guidance {
            scale: c.cg.unwrap().2,
            window: (200, 700),
            iters: c.cg.unwrap().1,
            classifier: s,
            normalizer: &norm,
            per_scene: 1 << 40,
            has_scenes: false,
            correct_x0: None,
        });
        let ip = Inpaint {
            pairs: vec![(0, 0), (4, 2), (5, 1)],
            shift: vec![0.5, -1.25, 0.0],
            scale: vec![1.5, 0.75, 3.0],
        };
        let job = Job {
            plan: &pl,
            prior: &pr,
            start_shift: 1.0,
            seed: 0x5eed + ci as u64,
            clip_x0: c.clip,
            cfg_scale: c.cfg,
            guidance: guidance.as_ref(),
            inpaint: c.inpaint.then_some(&ip),
            to_x0: None,
        };
        let mut b = backend(&c.arch, &w);
        let mut out = vec![f32::NAN; c.rows * d];
        b.run(&job, &chunk, &mut out).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        assert!(out.iter().all(|v| v.is_finite()), "{}: non-finite output", c.name);
        outs.push((c.name.to_string(), out));
    }
    outs
}

fn cpu_outputs() -> Vec<(String, Vec<f32>)> {
    run_all(&mut |arch, w| {
        Box::new(CpuBackend::new(Denoiser::<f32>::new(arch, w).unwrap(), Some(2)).unwrap())
    })
}

#[test]
fn cpu_engine_outputs_are_unchanged() {
    let mut bad = Vec::new();
    for ((name, out), c) in cpu_outputs().iter().zip(cases()) {
        let h = sha(out);
        eprintln!("cpu {name}: {h}");
        if h != c.cpu {
            bad.push(format!("{name}: {h} (recorded {})", c.cpu));
        }
    }
    assert!(bad.is_empty(), "CPU outputs changed:\n{}", bad.join("\n"));
}

#[test]
fn gpu_engine_outputs_are_unchanged() {
    let Some(ctx) = gpu_or_skip() else { return };
    let exact = ctx.adapter.name.contains(GPU_ADAPTER);
    if !exact {
        eprintln!(
            "adapter {} is not {GPU_ADAPTER}: GPU outputs checked against the CPU's within {GPU_F32}",
            ctx.adapter.name
        );
    }
    let gpu =
        run_all(&mut |arch, w| Box::new(GpuBackend::new(ctx.clone(), arch, w, Precision::F32).unwrap()));
    let cpu = cpu_outputs();
    let mut bad = Vec::new();
    for (((name, out), (_, want)), c) in gpu.iter().zip(&cpu).zip(cases()) {
        let h = sha(out);
        let want: Vec<f64> = want.iter().map(|&v| v as f64).collect();
        let e = rel_err(out, &want);
        eprintln!("gpu {name}: {h} (rel err to cpu {e:.1e})");
        assert!(e <= GPU_F32, "{name}: GPU vs CPU rel err {e}");
        if exact && h != c.gpu {
            bad.push(format!("{name}: {h} (recorded {})", c.gpu));
        }
    }
    assert!(bad.is_empty(), "GPU outputs changed:\n{}", bad.join("\n"));
}
