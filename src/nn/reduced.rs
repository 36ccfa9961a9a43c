//! Reduced-precision GEMMs of the CPU engine (`--precision bf16 | f16`, docs/method.md,
//! "Reduced precision"): the rounding rule, the kernels that implement it and the run-time choice
//! among them.
//!
//! The rule, the same as the GPU engine's f16 path: every GEMM weight of the network (not the time
//! path) is rounded once, at load, to the reduced type (round to nearest, ties to even); each such
//! GEMM's input activations are rounded to the same type on their way in; the products are
//! accumulated in f32 and the output is f32. Everything else (biases, embeddings, layer norms,
//! activations, attention scores, softmax and its weighted sum, the time tables, the reverse step,
//! Philox) is f32.
//!
//! A product of two bf16 (8 significant bits) or two f16 (11 bits) numbers is exact in f32 (24
//! bits) unless it leaves f32's normal range, so every kernel that accumulates in f32 (the portable
//! one here, AVX512-BF16's `vdpbf16ps`, AMX's `tdpbf16ps`) computes the same sum of the same exact
//! products and differs only in the order of the additions. A kernel's order may depend on the
//! GEMM's K and N and on the CPU, never on the rows beside a row (the CPU engine's blocks are
//! always 128 rows), so outputs are bitwise independent of batch size, threads, chunking and
//! shards on one machine for a given kernel; two kernels agree to f32 accumulation roundoff.
//!
//! Kernels are chosen at run time from the CPU's features (never from compile flags), in order of
//! preference, among those this build implements; `DMC_CPU_KERNEL` or `--cpu-kernel` forces one.

use std::fmt;

use crate::error::{Error, Result};

/// The type a reduced-precision GEMM rounds its weights and input activations to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Reduced {
    /// bfloat16: f32's exponent range, 8 significant bits (unit roundoff 2^-9).
    Bf16,
    /// IEEE binary16: 5 exponent bits (largest 65504, subnormals below 2^-14), 11 significant
    /// bits (unit roundoff 2^-11).
    F16,
}

impl Reduced {
    /// `bf16` or `f16`.
    pub fn name(self) -> &'static str {
        match self {
            Reduced::Bf16 => "bf16",
            Reduced::F16 => "f16",
        }
    }

    /// The nearest value of the type to `v` (ties to even), as the f32 that holds it exactly.
    #[inline(always)]
    pub fn round(self, v: f32) -> f32 {
        match self {
            Reduced::Bf16 => round_bf16(v),
            Reduced::F16 => round_f16(v),
        }
    }

    /// The nearest value of the type to the f64 `v` (ties to even, one rounding), as an f64
    /// (the f64 oracle's operands). Written out rather than taken from `half`, whose
    /// `bf16::from_f64` (2.7.1) rounds values just above a tie down (e.g. `0x3c8a8004` as f32).
    pub fn round_f64(self, v: f64) -> f64 {
        // significant bits, smallest normal exponent, largest finite value
        let (p, emin, max) = match self {
            Reduced::Bf16 => (8, -126, f32::from_bits(0x7f7f_0000) as f64),
            Reduced::F16 => (11, -14, 65504.0),
        };
        if !v.is_finite() || v == 0.0 {
            return v;
        }
        let e = (((v.to_bits() >> 52) & 0x7ff) as i32 - 1023).max(emin); // f64 subnormals are far below
        let ulp = 2f64.powi(e - p + 1);
        let r = (v / ulp).round_ties_even() * ulp;
        if r.abs() > max {
            f64::INFINITY.copysign(v)
        } else {
            r
        }
    }
}

impl fmt::Display for Reduced {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// bf16 round to nearest even of `v`, kept in an f32: branch-free bit arithmetic (vectorises).
/// NaN stays NaN; values beyond bf16's largest finite number round to infinity.
#[inline(always)]
pub fn round_bf16(v: f32) -> f32 {
    let b = v.to_bits();
    let sign = b & 0x8000_0000;
    let a = b ^ sign; // |v|, at most 0x7fff_ffff, so the additions cannot wrap
    let r = (a + 0x7fff + ((a >> 16) & 1)) & 0xffff_0000;
    let r = if a > 0x7f80_0000 { b } else { r | sign };
    f32::from_bits(r)
}

/// f16 round to nearest even of `v`, kept in an f32: branch-free (vectorises). Normal results
/// round the significand to 11 bits in the bits; results below f16's smallest normal 2^-14 are
/// rounded to a multiple of 2^-24 by one f32 addition of 0.5 (whose ulp is 2^-24). NaN stays
/// NaN; values from 65520 on round to infinity, as IEEE conversion does.
#[inline(always)]
pub fn round_f16(v: f32) -> f32 {
    let b = v.to_bits();
    let sign = b & 0x8000_0000;
    let a = b ^ sign;
    let normal = (a + 0xfff + ((a >> 13) & 1)) & !0x1fff;
    let normal = if normal > 0x477f_e000 { 0x7f80_0000 } else { normal }; // above 65504: inf
    let sub = ((f32::from_bits(a) + 0.5) - 0.5).to_bits();
    let r = if a >= 0x3880_0000 { normal } else { sub }; // 0x3880_0000 = 2^-14
    let r = if a > 0x7f80_0000 { b } else { r | sign };
    f32::from_bits(r)
}

/// A CPU GEMM kernel for reduced precision. Only [`CpuKernel::Portable`] and
/// [`CpuKernel::F16c`] are implemented in this build; the others are named so that selection,
/// `dmc devices` and errors can say what a CPU would offer, and are the seams where those kernels
/// go (see [`CpuKernel::implemented`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CpuKernel {
    /// Any CPU: the rounded weights held as f32, the activations rounded in software, the
    /// products (exact) summed by the f32 GEMM crate (`matrixmultiply`, FMA where the CPU has it).
    Portable,
    /// f16 on x86 with F16C: the portable kernel with the activations rounded by
    /// `vcvtps2ph`/`vcvtph2ps` (8 at a time); bitwise equal to the portable kernel.
    F16c,
    /// bf16 with AVX512-BF16 `vdpbf16ps` (not implemented: no CPU at hand to test it on).
    Avx512Bf16,
    /// f16 with AVX512-FP16 (not implemented: no CPU at hand to test it on).
    Avx512Fp16,
    /// bf16 with AMX tiles `tdpbf16ps` (not implemented; it also needs the Linux permission
    /// request `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` and a fallback when refused).
    AmxBf16,
}

/// Environment variable that forces a kernel (`--cpu-kernel` wins over it).
pub const KERNEL_ENV: &str = "DMC_CPU_KERNEL";

impl CpuKernel {
    /// Every kernel, in the order `dmc devices` lists them.
    pub const ALL: [CpuKernel; 5] = [
        CpuKernel::AmxBf16,
        CpuKernel::Avx512Bf16,
        CpuKernel::Avx512Fp16,
        CpuKernel::F16c,
        CpuKernel::Portable,
    ];

    /// The kernel's name (`--cpu-kernel`, `DMC_CPU_KERNEL`, reports).
    pub fn name(self) -> &'static str {
        match self {
            CpuKernel::Portable => "portable",
            CpuKernel::F16c => "f16c",
            CpuKernel::Avx512Bf16 => "avx512-bf16",
            CpuKernel::Avx512Fp16 => "avx512-fp16",
            CpuKernel::AmxBf16 => "amx-bf16",
        }
    }

    /// The kernel named `s`; an unknown name is an error listing the allowed ones.
    pub fn parse(s: &str) -> Result<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s.trim()).ok_or_else(|| {
            let names: Vec<&str> = Self::ALL.iter().map(|k| k.name()).collect();
            Error::invalid(format!("unknown CPU kernel `{s}`: expected one of {}", names.join(", ")))
        })
    }

    /// Whether the kernel computes GEMMs in `ty`.
    pub fn computes(self, ty: Reduced) -> bool {
        match self {
            CpuKernel::Portable => true,
            CpuKernel::F16c | CpuKernel::Avx512Fp16 => ty == Reduced::F16,
            CpuKernel::Avx512Bf16 | CpuKernel::AmxBf16 => ty == Reduced::Bf16,
        }
    }

    /// Whether this build has the kernel's code. The others are seams: a kernel goes in
    /// [`ReducedGemm`]'s dispatch (its weight packing at load, its GEMM per call), is marked here,
    /// and then needs a test on a CPU that has it against the f64 oracle and the portable kernel.
    pub fn implemented(self) -> bool {
        matches!(self, CpuKernel::Portable | CpuKernel::F16c)
    }

    /// The CPU features the kernel needs that `f` lacks (empty: the CPU can run it).
    pub fn missing(self, f: &CpuFeatures) -> Vec<&'static str> {
        let need: &[(&str, bool)] = match self {
            CpuKernel::Portable => &[],
            CpuKernel::F16c => &[("avx", f.avx), ("f16c", f.f16c)],
            CpuKernel::Avx512Bf16 => &[("avx512f", f.avx512f), ("avx512bf16", f.avx512bf16)],
            CpuKernel::Avx512Fp16 => &[("avx512f", f.avx512f), ("avx512fp16", f.avx512fp16)],
            CpuKernel::AmxBf16 => &[("amx-tile", f.amx_tile), ("amx-bf16", f.amx_bf16)],
        };
        need.iter().filter(|(_, has)| !has).map(|(n, _)| *n).collect()
    }

    /// Whether the kernel can run on `f` in this build, and if not why.
    pub fn status(self, f: &CpuFeatures) -> KernelStatus {
        let missing = self.missing(f);
        match (missing.is_empty(), self.implemented()) {
            (false, _) => KernelStatus::NotOnCpu(missing),
            (true, false) => KernelStatus::NotImplemented,
            (true, true) => KernelStatus::Ready,
        }
    }

    /// The kernels for `ty`, most preferred first.
    fn preference(ty: Reduced) -> &'static [CpuKernel] {
        match ty {
            Reduced::Bf16 => &[CpuKernel::AmxBf16, CpuKernel::Avx512Bf16, CpuKernel::Portable],
            Reduced::F16 => &[CpuKernel::Avx512Fp16, CpuKernel::F16c, CpuKernel::Portable],
        }
    }
}

impl fmt::Display for CpuKernel {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Whether a kernel can run here.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum KernelStatus {
    /// Implemented, and the CPU has what it needs.
    Ready,
    /// The CPU lacks these features.
    NotOnCpu(Vec<&'static str>),
    /// The CPU could run it, but this build has no code for it (it falls back).
    NotImplemented,
}

impl fmt::Display for KernelStatus {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match self {
            KernelStatus::Ready => f.write_str("available"),
            KernelStatus::NotOnCpu(m) => write!(f, "not available on this CPU (no {})", m.join(", ")),
            KernelStatus::NotImplemented => {
                f.write_str("the CPU has it, but this build has no such kernel yet")
            }
        }
    }
}

/// The CPU features the kernels depend on, detected at run time.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CpuFeatures {
    /// AVX.
    pub avx: bool,
    /// AVX2.
    pub avx2: bool,
    /// FMA3.
    pub fma: bool,
    /// F16C (f32 <-> f16 conversion).
    pub f16c: bool,
    /// AVX-512 Foundation.
    pub avx512f: bool,
    /// AVX-512 BF16.
    pub avx512bf16: bool,
    /// AVX-512 FP16.
    pub avx512fp16: bool,
    /// CPUID's AMX-TILE and AMX-BF16 bits (the OS permission for tile state is a separate step).
    pub amx_tile: bool,
    /// CPUID's AMX-BF16 bit.
    pub amx_bf16: bool,
}

impl CpuFeatures {
    /// This CPU's features (`is_x86_feature_detected!`; AMX from CPUID leaf 7, since its detection
    /// macro is unstable). All false on other architectures.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            // CPUID exists on every x86_64 CPU; leaf 7 sub-leaf 0 is valid when the maximum basic
            // leaf (leaf 0's eax) is at least 7, checked first.
            use std::arch::x86_64::__cpuid_count;
            let (amx_tile, amx_bf16) = if __cpuid_count(0, 0).eax >= 7 {
                let edx = __cpuid_count(7, 0).edx;
                (edx & (1 << 24) != 0, edx & (1 << 22) != 0)
            } else {
                (false, false)
            };
            Self {
                avx: is_x86_feature_detected!("avx"),
                avx2: is_x86_feature_detected!("avx2"),
                fma: is_x86_feature_detected!("fma"),
                f16c: is_x86_feature_detected!("f16c"),
                avx512f: is_x86_feature_detected!("avx512f"),
                avx512bf16: is_x86_feature_detected!("avx512bf16"),
                avx512fp16: is_x86_feature_detected!("avx512fp16"),
                amx_tile,
                amx_bf16,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Self::default()
    }

    /// The features present, by name, for reports.
    pub fn names(&self) -> Vec<&'static str> {
        [
            ("avx", self.avx),
            ("avx2", self.avx2),
            ("fma", self.fma),
            ("f16c", self.f16c),
            ("avx512f", self.avx512f),
            ("avx512bf16", self.avx512bf16),
            ("avx512fp16", self.avx512fp16),
            ("amx-tile", self.amx_tile),
            ("amx-bf16", self.amx_bf16),
        ]
        .into_iter()
        .filter(|(_, on)| *on)
        .map(|(n, _)| n)
        .collect()
    }
}

/// A reduced-precision GEMM: the type and the kernel that computes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ReducedGemm {
    /// The reduced type: bf16 or f16.
    pub ty: Reduced,
    /// The kernel that computes it.
    pub kernel: CpuKernel,
}

impl ReducedGemm {
    /// The kernel for `ty` on a CPU with features `f`: `forced` if given (an error when it does
    /// not compute `ty`, is not in this build or the CPU lacks what it needs), else the most
    /// preferred kernel that is ready.
    pub fn select(ty: Reduced, f: &CpuFeatures, forced: Option<CpuKernel>) -> Result<Self> {
        if let Some(k) = forced {
            if !k.computes(ty) {
                return Err(Error::invalid(format!("CPU kernel {k} does not compute {ty}")));
            }
            return match k.status(f) {
                KernelStatus::Ready => Ok(Self { ty, kernel: k }),
                s => Err(Error::invalid(format!("CPU kernel {k}: {s}"))),
            };
        }
        let kernel = CpuKernel::preference(ty)
            .iter()
            .copied()
            .find(|k| k.status(f) == KernelStatus::Ready)
            .unwrap_or(CpuKernel::Portable);
        Ok(Self { ty, kernel })
    }

    /// [`ReducedGemm::select`] on this CPU, the kernel forced by `flag`, else by
    /// [`KERNEL_ENV`] (read through `env`, so tests inject it), else chosen.
    pub fn choose(
        ty: Reduced,
        flag: Option<CpuKernel>,
        env: &dyn Fn(&str) -> Option<String>,
    ) -> Result<Self> {
        let forced = match flag {
            Some(k) => Some(k),
            None => match env(KERNEL_ENV).filter(|v| !v.trim().is_empty()) {
                Some(v) => {
                    Some(CpuKernel::parse(&v).map_err(|e| Error::invalid(format!("{KERNEL_ENV}: {e}")))?)
                }
                None => None,
            },
        };
        Self::select(ty, &CpuFeatures::detect(), forced)
    }

    /// `dst = src` rounded to the type, by the kernel's conversion (every kernel rounds to
    /// nearest even, so the bits are the same whichever converts).
    pub fn round_activations(&self, src: &[f32], dst: &mut [f32]) {
        assert_eq!(src.len(), dst.len(), "round_activations: lengths differ");
        match (self.ty, self.kernel) {
            #[cfg(target_arch = "x86_64")]
            (Reduced::F16, CpuKernel::F16c) if std::arch::is_x86_feature_detected!("f16c") => {
                // SAFETY: the CPU has F16C (checked just above; AVX comes with it).
                unsafe { round_f16_f16c(src, dst) }
            }
            (Reduced::Bf16, _) => dst.iter_mut().zip(src).for_each(|(d, &s)| *d = round_bf16(s)),
            (Reduced::F16, _) => dst.iter_mut().zip(src).for_each(|(d, &s)| *d = round_f16(s)),
        }
    }

    /// `kernel ty` for reports and metadata, e.g. `bf16 portable`.
    pub fn describe(&self) -> String {
        format!("{} {}", self.ty, self.kernel)
    }
}

/// f16 rounding with F16C, eight at a time (the tail in software, the same rounding).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,f16c")]
unsafe fn round_f16_f16c(src: &[f32], dst: &mut [f32]) {
    use std::arch::x86_64::{
        _mm256_cvtph_ps, _mm256_cvtps_ph, _mm256_loadu_ps, _mm256_storeu_ps, _MM_FROUND_TO_NEAREST_INT,
    };
    let n8 = src.len() / 8 * 8;
    for i in (0..n8).step_by(8) {
        // SAFETY: i + 8 <= n8 <= both lengths (equal, asserted by the caller).
        unsafe {
            let v = _mm256_loadu_ps(src.as_ptr().add(i));
            let h = _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(v);
            _mm256_storeu_ps(dst.as_mut_ptr().add(i), _mm256_cvtph_ps(h));
        }
    }
    for i in n8..src.len() {
        dst[i] = round_f16(src[i]);
    }
}

/// The CPU section of `dmc devices`: the features, then each kernel's status for this CPU and
/// which one `--precision bf16` and `f16` would take.
pub fn report() -> Vec<String> {
    let f = CpuFeatures::detect();
    let mut lines = vec![format!(
        "cpu: {} threads; features: {}",
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        f.names().join(" ")
    )];
    lines.push("    f32: matrixmultiply sgemm".into());
    for k in CpuKernel::ALL {
        let tys: Vec<&str> =
            [Reduced::Bf16, Reduced::F16].iter().filter(|t| k.computes(**t)).map(|t| t.name()).collect();
        lines.push(format!("    {} ({}): {}", k, tys.join(", "), k.status(&f)));
    }
    for ty in [Reduced::Bf16, Reduced::F16] {
        let g = ReducedGemm::select(ty, &f, None).expect("automatic selection always finds a kernel");
        lines.push(format!("    --precision {ty} takes: {}", g.kernel));
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::PhiloxStream;

    /// Bit patterns across every exponent, plus the edges of each type's range and ties.
    fn samples() -> Vec<f32> {
        let mut v: Vec<f32> = vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            65504.0,
            65519.99,
            65520.0,
            65536.0,
            -65520.0,
            6.1035156e-5,
            6.0e-8,
            5.9604645e-8,
            2.9802322e-8,
            2.9802326e-8,
            1e-45,
            f32::MAX,
            f32::MIN_POSITIVE,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1.0 + 1.0 / 512.0,
            1.0 + 3.0 / 512.0,
            1.0 + 1.0 / 2048.0,
            1.0 + 3.0 / 2048.0,
            3.3895314e38,
            3.3961776e38,
        ];
        let mut r = PhiloxStream::new(18, 1);
        for _ in 0..200_000 {
            v.push(f32::from_bits((r.uniform() * 4294967296.0) as u32));
        }
        for _ in 0..200_000 {
            v.push((r.normal() * 10f64.powf(r.uniform() * 12.0 - 9.0)) as f32);
        }
        v
    }

    #[test]
    fn rounding_matches_half_round_to_nearest_even() {
        for x in samples() {
            let (b, h) = (round_bf16(x), half::bf16::from_f32(x).to_f32());
            assert!(b.to_bits() == h.to_bits() || (b.is_nan() && h.is_nan()), "bf16 {x:e}: {b:e} vs {h:e}");
            let (s, h) = (round_f16(x), half::f16::from_f32(x).to_f32());
            assert!(s.to_bits() == h.to_bits() || (s.is_nan() && h.is_nan()), "f16 {x:e}: {s:e} vs {h:e}");
            // the oracle's f64 rounding agrees on every f32 (NaN aside)
            for ty in [Reduced::Bf16, Reduced::F16] {
                let (a, o) = (ty.round(x) as f64, ty.round_f64(x as f64));
                assert!(a == o || (a.is_nan() && x.is_nan()), "{ty} {x:e}: {a:e} vs f64 {o:e}");
            }
        }
    }

    #[test]
    fn every_ready_kernel_rounds_alike() {
        let f = CpuFeatures::detect();
        let x = samples();
        for ty in [Reduced::Bf16, Reduced::F16] {
            let want: Vec<u32> = x.iter().map(|&v| ty.round(v).to_bits()).collect();
            for k in
                CpuKernel::ALL.into_iter().filter(|k| k.computes(ty) && k.status(&f) == KernelStatus::Ready)
            {
                let g = ReducedGemm { ty, kernel: k };
                // odd lengths exercise the vector tail
                for len in [x.len(), 13, 7, 0] {
                    let mut got = vec![0f32; len];
                    g.round_activations(&x[..len], &mut got);
                    for (i, (a, w)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            a.to_bits() == *w || (a.is_nan() && f32::from_bits(*w).is_nan()),
                            "{ty} {k} at {i}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn selection_prefers_fast_ready_kernels_and_explains_refusals() {
        let none = CpuFeatures::default();
        assert_eq!(ReducedGemm::select(Reduced::Bf16, &none, None).unwrap().kernel, CpuKernel::Portable);
        assert_eq!(ReducedGemm::select(Reduced::F16, &none, None).unwrap().kernel, CpuKernel::Portable);
        let f16c = CpuFeatures { avx: true, f16c: true, ..none };
        assert_eq!(ReducedGemm::select(Reduced::F16, &f16c, None).unwrap().kernel, CpuKernel::F16c);
        assert_eq!(ReducedGemm::select(Reduced::Bf16, &f16c, None).unwrap().kernel, CpuKernel::Portable);
        // a CPU with AVX512-BF16 and AMX: those kernels are not in this build, so portable runs
        let big = CpuFeatures { avx512f: true, avx512bf16: true, amx_tile: true, amx_bf16: true, ..f16c };
        assert_eq!(ReducedGemm::select(Reduced::Bf16, &big, None).unwrap().kernel, CpuKernel::Portable);
        assert_eq!(CpuKernel::AmxBf16.status(&big), KernelStatus::NotImplemented);
        let e = ReducedGemm::select(Reduced::Bf16, &big, Some(CpuKernel::AmxBf16)).unwrap_err().to_string();
        assert!(e.contains("amx-bf16") && e.contains("no such kernel"), "{e}");
        let e =
            ReducedGemm::select(Reduced::Bf16, &none, Some(CpuKernel::Avx512Bf16)).unwrap_err().to_string();
        assert!(e.contains("not available on this CPU") && e.contains("avx512bf16"), "{e}");
        let e = ReducedGemm::select(Reduced::F16, &none, Some(CpuKernel::F16c)).unwrap_err().to_string();
        assert!(e.contains("no avx, f16c"), "{e}");
        let e = ReducedGemm::select(Reduced::Bf16, &f16c, Some(CpuKernel::F16c)).unwrap_err().to_string();
        assert!(e.contains("does not compute bf16"), "{e}");
        assert_eq!(
            ReducedGemm::select(Reduced::F16, &f16c, Some(CpuKernel::Portable)).unwrap().kernel,
            CpuKernel::Portable
        );
    }

    #[test]
    fn kernel_names_parse_and_unknown_ones_list_the_allowed() {
        for k in CpuKernel::ALL {
            assert_eq!(CpuKernel::parse(k.name()).unwrap(), k);
        }
        let e = CpuKernel::parse("avx9").unwrap_err().to_string();
        assert!(e.contains("avx9") && e.contains("portable, ") || e.contains("portable"), "{e}");
        assert!(e.contains("amx-bf16, avx512-bf16, avx512-fp16, f16c, portable"), "{e}");
        let env = |v: &'static str| move |k: &str| (k == KERNEL_ENV).then(|| v.to_string());
        let e = ReducedGemm::choose(Reduced::Bf16, None, &env("nope")).unwrap_err().to_string();
        assert!(e.starts_with("DMC_CPU_KERNEL: unknown CPU kernel `nope`"), "{e}");
        let g = ReducedGemm::choose(Reduced::Bf16, None, &env("portable")).unwrap();
        assert_eq!(g.kernel, CpuKernel::Portable);
        // the flag wins over the environment; an empty variable is no override
        let g = ReducedGemm::choose(Reduced::Bf16, Some(CpuKernel::Portable), &env("nope")).unwrap();
        assert_eq!(g.kernel, CpuKernel::Portable);
        assert!(ReducedGemm::choose(Reduced::F16, None, &env(" ")).is_ok());
    }

    #[test]
    fn report_names_every_kernel() {
        let r = report().join("\n");
        for k in CpuKernel::ALL {
            assert!(r.contains(k.name()), "{r}");
        }
        assert!(r.contains("--precision bf16 takes: "), "{r}");
    }

    /// The cost of rounding activations, per kernel (`cargo test --lib
    /// nn::reduced::tests::rounding_speed_probe -- --ignored --nocapture`): prints, asserts nothing.
    #[test]
    #[ignore]
    fn rounding_speed_probe() {
        let x: Vec<f32> = samples().into_iter().filter(|v| v.is_finite()).take(128 * 1024).collect();
        let mut y = vec![0f32; x.len()];
        let f = CpuFeatures::detect();
        for ty in [Reduced::Bf16, Reduced::F16] {
            for k in
                CpuKernel::ALL.into_iter().filter(|k| k.computes(ty) && k.status(&f) == KernelStatus::Ready)
            {
                let g = ReducedGemm { ty, kernel: k };
                let t = std::time::Instant::now();
                for _ in 0..200 {
                    g.round_activations(std::hint::black_box(&x), &mut y);
                }
                let ns = t.elapsed().as_secs_f64() * 1e9 / (200 * x.len()) as f64;
                eprintln!("{}: {ns:.3} ns per element", g.describe());
            }
        }
    }
}
