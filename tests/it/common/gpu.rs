//! Shared helpers of the GPU tests: the adapter (or a skip), fresh random inputs and the named
//! tolerances. One adapter serves every GPU test of the binary (`gpu_or_skip`).

use std::sync::{Arc, OnceLock};

use dmc::gpu::{AdapterChoice, GpuContext};
use dmc::nn::ArchConfig;
use dmc::rng::PhiloxStream;
use dmc::tensor::{Tensor, Weights};

/// The GPU's f32 tolerance, from the suite's one table of named tolerances (`dmc::testing::tol`).
pub use dmc::testing::tol::GPU_F32;

/// Whether the device runs f16 kernels; prints why a test is skipped when not. Under CI
/// (`CI=true`) or with `DMC_REQUIRE_GPU=1` a missing SHADER_F16 is a failure instead.
pub fn has_f16(ctx: &GpuContext) -> bool {
    let yes = ctx.features.contains(wgpu::Features::SHADER_F16);
    if !yes {
        let why = format!("the f16 checks: {} lacks SHADER_F16", ctx.adapter.name);
        if require_gpu() {
            panic!("DMC_REQUIRE_GPU=1 but {why}");
        }
        dmc::testing::skip(&why);
    }
    yes
}

/// `DMC_REQUIRE_GPU=1`: a missing adapter or feature fails instead of skipping.
fn require_gpu() -> bool {
    std::env::var("DMC_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

/// The shared device, or `None` after printing why the test is skipped. With
/// `DMC_REQUIRE_GPU=1` or under CI (`CI=true`) a missing adapter is a failure instead.
pub fn gpu_or_skip() -> Option<Arc<GpuContext>> {
    static CTX: OnceLock<Result<Arc<GpuContext>, String>> = OnceLock::new();
    let got = CTX.get_or_init(|| match GpuContext::new(&AdapterChoice::Any) {
        Ok(Some(c)) => Ok(Arc::new(c)),
        Ok(None) => Err("no adapter".into()),
        Err(e) => Err(e.to_string()),
    });
    match got {
        Ok(c) => Some(c.clone()),
        Err(e) => {
            if require_gpu() {
                panic!("DMC_REQUIRE_GPU=1 but there is no usable GPU adapter: {e}");
            }
            // under CI (CI=true) a skip is a failure
            dmc::testing::skip(&format!("no GPU adapter ({e})"));
            None
        }
    }
}

/// A fresh seed per call (printed, so a failure can be replayed with `DMC_TEST_SEED`).
pub fn fresh_seed(test: &str) -> u64 {
    let seed = std::env::var("DMC_TEST_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
    });
    eprintln!("{test}: seed {seed}");
    seed
}

/// A source of random test numbers.
pub struct Rand(PhiloxStream);

impl Rand {
    pub fn new(seed: u64) -> Self {
        Self(PhiloxStream::new(seed, 0x7e57))
    }
    pub fn normal(&mut self) -> f32 {
        self.0.normal() as f32
    }
    pub fn normals(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.normal() * scale).collect()
    }
    pub fn below(&mut self, n: u32) -> u32 {
        (self.0.uniform() * n as f64) as u32 % n.max(1)
    }
    pub fn word(&mut self) -> u32 {
        self.0.next_u32()
    }
}

/// `max|out - ref| / max|ref|` over the whole tensor; any non-finite value on either side gives
/// infinity and a length mismatch panics (`dmc::testing::rel_err`, the suite's one comparison).
pub fn rel_err(out: &[f32], reference: &[f64]) -> f64 {
    dmc::testing::rel_err(out, reference)
}

/// Random weights for every tensor of `arch`: Linear as U-like normals / sqrt(fan_in), LayerNorm
/// weights around 1 and biases around 0 (so every parameter matters).
pub fn random_weights(arch: &ArchConfig, seed: u64) -> Weights {
    let mut r = Rand::new(seed);
    let mut w = Weights::new();
    for (name, shape) in arch.expected_tensors() {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if shape.len() == 2 {
            let s = 1.0 / (shape[1] as f32).sqrt();
            r.normals(n, s)
        } else if shape.len() == 3 {
            // a convolution: fan-in dimension 1 times the kernel
            r.normals(n, 1.0 / ((shape[1] * shape[2]) as f32).sqrt())
        } else if name.ends_with(".weight") {
            (0..n).map(|_| 1.0 + 0.2 * r.normal()).collect()
        } else {
            r.normals(n, 0.2)
        };
        w.insert(name, Tensor::new(shape, data));
    }
    w
}
