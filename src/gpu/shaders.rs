//! The WGSL sources in `kernels/`, embedded at compile time, and a tiny preprocessor: lines
//! `#include "file.wgsl"` splice shared helpers in (each file once), and `#ifdef NAME` /
//! `#else` / `#endif` select variants of one source (they nest). Shared helpers: `philox.wgsl`
//! (Philox, Box–Muller), `activation.wgsl` (the activation codes and functions), `grid.wgsl`
//! (flat dispatch indices), `layer_norm_stats.wgsl` (row statistics, also GroupNorm's), `attention_layout.wgsl`
//! (the members both attention parameter structs start with) and `mish.wgsl` (Mish and its
//! derivative).

use serde::Serialize;

/// Every `.wgsl` file of `kernels/` by name.
const FILES: &[(&str, &str)] = &[
    ("philox.wgsl", include_str!("../../kernels/philox.wgsl")),
    ("philox_probe.wgsl", include_str!("../../kernels/philox_probe.wgsl")),
    ("grid.wgsl", include_str!("../../kernels/grid.wgsl")),
    ("activation.wgsl", include_str!("../../kernels/activation.wgsl")),
    ("attention_layout.wgsl", include_str!("../../kernels/attention_layout.wgsl")),
    ("gemm.wgsl", include_str!("../../kernels/gemm.wgsl")),
    ("layer_norm.wgsl", include_str!("../../kernels/layer_norm.wgsl")),
    ("layer_norm_stats.wgsl", include_str!("../../kernels/layer_norm_stats.wgsl")),
    ("attention.wgsl", include_str!("../../kernels/attention.wgsl")),
    ("rows.wgsl", include_str!("../../kernels/rows.wgsl")),
    ("reverse.wgsl", include_str!("../../kernels/reverse.wgsl")),
    ("elementwise.wgsl", include_str!("../../kernels/elementwise.wgsl")),
    ("layer_norm_backward.wgsl", include_str!("../../kernels/layer_norm_backward.wgsl")),
    ("attention_backward.wgsl", include_str!("../../kernels/attention_backward.wgsl")),
    ("mish.wgsl", include_str!("../../kernels/mish.wgsl")),
    ("conv1d.wgsl", include_str!("../../kernels/conv1d.wgsl")),
    ("group_norm.wgsl", include_str!("../../kernels/group_norm.wgsl")),
    ("group_norm_backward.wgsl", include_str!("../../kernels/group_norm_backward.wgsl")),
    ("channels.wgsl", include_str!("../../kernels/channels.wgsl")),
];

/// A compute shader module of `kernels/` (one per top-level file; helpers are included).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Kernel {
    /// Fused GEMM + bias + activation + residual (`gemm.wgsl`); `vec4` reads A and W four k at a
    /// time (`VEC4`, when 4-aligned), `f16` takes f16 weights (`F16`, needs `SHADER_F16`).
    Gemm {
        /// Four-wide loads (`VEC4`).
        vec4: bool,
        /// f16 weights (`F16`).
        f16: bool,
    },
    /// The same GEMM with W read transposed (`WT`: `out = A W`, so `dX = dY W` of a Linear
    /// weight; scalar loads), `f16` as for [`Kernel::Gemm`]. Its epilogue also multiplies by an
    /// activation's derivative (the backward of a fused activation).
    GemmT {
        /// f16 weights (`F16`).
        f16: bool,
    },
    /// LayerNorm (`layer_norm.wgsl`).
    LayerNorm,
    /// Multi-head attention with online softmax and key padding masks (`attention.wgsl`).
    Attention,
    /// Row gathers and the time token (`rows.wgsl`).
    Rows,
    /// Prior draw and fused reverse step (`reverse.wgsl`).
    Reverse,
    /// Philox words and normals for tests (`philox_probe.wgsl`).
    PhiloxProbe,
    /// Elementwise activation, fill, guidance mix, in-buffer copy, scaled add and
    /// inpainting pins (`elementwise.wgsl`).
    Elementwise,
    /// LayerNorm input gradient (`layer_norm_backward.wgsl`).
    LayerNormBwd,
    /// Attention backward: dq, then dk and dv (`attention_backward.wgsl`).
    AttentionBwd,
    /// Conv1d and ConvTranspose1d, each the other's input gradient (`conv1d.wgsl`).
    Conv1d,
    /// GroupNorm, optionally followed by Mish (`group_norm.wgsl`).
    GroupNorm,
    /// GroupNorm input gradient (`group_norm_backward.wgsl`).
    GroupNormBwd,
    /// Mish and its input gradient, the per-channel add and the per-row transpose of the
    /// unet1d (`channels.wgsl`).
    Channels,
}

impl Kernel {
    /// Every kernel module, every variant.
    pub const ALL: [Kernel; 18] = [
        Kernel::Gemm { vec4: false, f16: false },
        Kernel::Gemm { vec4: true, f16: false },
        Kernel::Gemm { vec4: false, f16: true },
        Kernel::Gemm { vec4: true, f16: true },
        Kernel::GemmT { f16: false },
        Kernel::GemmT { f16: true },
        Kernel::Elementwise,
        Kernel::LayerNormBwd,
        Kernel::AttentionBwd,
        Kernel::LayerNorm,
        Kernel::Attention,
        Kernel::Rows,
        Kernel::Reverse,
        Kernel::PhiloxProbe,
        Kernel::Conv1d,
        Kernel::GroupNorm,
        Kernel::GroupNormBwd,
        Kernel::Channels,
    ];

    /// The top-level file of the module.
    pub fn file(self) -> &'static str {
        match self {
            Kernel::Gemm { .. } | Kernel::GemmT { .. } => "gemm.wgsl",
            Kernel::LayerNorm => "layer_norm.wgsl",
            Kernel::Attention => "attention.wgsl",
            Kernel::Rows => "rows.wgsl",
            Kernel::Reverse => "reverse.wgsl",
            Kernel::PhiloxProbe => "philox_probe.wgsl",
            Kernel::Elementwise => "elementwise.wgsl",
            Kernel::LayerNormBwd => "layer_norm_backward.wgsl",
            Kernel::AttentionBwd => "attention_backward.wgsl",
            Kernel::Conv1d => "conv1d.wgsl",
            Kernel::GroupNorm => "group_norm.wgsl",
            Kernel::GroupNormBwd => "group_norm_backward.wgsl",
            Kernel::Channels => "channels.wgsl",
        }
    }

    /// The module's compute entry points.
    pub fn entry_points(self) -> &'static [&'static str] {
        match self {
            Kernel::Gemm { .. } | Kernel::GemmT { .. } => &["gemm"],
            Kernel::LayerNorm => &["layer_norm"],
            Kernel::Attention => &["attention"],
            Kernel::Rows => &["rows"],
            Kernel::Reverse => &["prior_draw", "reverse_step"],
            Kernel::PhiloxProbe => &["philox_probe"],
            Kernel::Elementwise => &["act_fwd", "fill", "mix", "copy_within", "add_scaled", "pin"],
            Kernel::LayerNormBwd => &["layer_norm_bwd"],
            Kernel::AttentionBwd => &["attn_bwd_q", "attn_bwd_kv"],
            Kernel::Conv1d => &["conv1d", "conv_transpose1d"],
            Kernel::GroupNorm => &["group_norm"],
            Kernel::GroupNormBwd => &["group_norm_bwd"],
            Kernel::Channels => &["mish_fwd", "mish_bwd", "add_channels", "transpose"],
        }
    }

    /// Preprocessor names defined for this module.
    pub fn defines(self) -> &'static [&'static str] {
        match self {
            Kernel::Gemm { vec4: false, f16: false } => &[],
            Kernel::Gemm { vec4: true, f16: false } => &["VEC4"],
            Kernel::Gemm { vec4: false, f16: true } => &["F16"],
            Kernel::Gemm { vec4: true, f16: true } => &["VEC4", "F16"],
            Kernel::GemmT { f16: false } => &["WT"],
            Kernel::GemmT { f16: true } => &["WT", "F16"],
            _ => &[],
        }
    }

    /// Whether the module needs the `SHADER_F16` device feature.
    pub fn needs_f16(self) -> bool {
        matches!(self, Kernel::Gemm { f16: true, .. } | Kernel::GemmT { f16: true })
    }

    /// The full WGSL source with includes and conditionals expanded.
    pub fn source(self) -> String {
        preprocess(self.file(), self.defines())
    }
}

fn raw(name: &str) -> &'static str {
    FILES.iter().find(|(n, _)| *n == name).map(|(_, s)| *s).unwrap_or_else(|| panic!("no kernel file {name}"))
}

/// Expand `#include "file.wgsl"` lines recursively (each file at most once) and keep the
/// `#ifdef` branches that `defines` select.
pub fn preprocess(name: &str, defines: &[&str]) -> String {
    let mut out = String::new();
    let mut seen = Vec::new();
    expand(name, defines, &mut seen, &mut out);
    out
}

fn expand(name: &str, defines: &[&str], seen: &mut Vec<String>, out: &mut String) {
    if seen.iter().any(|s| s == name) {
        return;
    }
    seen.push(name.to_string());
    // one flag per open #ifdef: whether its current branch is selected
    let mut open: Vec<bool> = Vec::new();
    for line in raw(name).lines() {
        let t = line.trim();
        let keep = open.iter().all(|&b| b);
        if let Some(d) = t.strip_prefix("#ifdef") {
            open.push(defines.contains(&d.trim()));
        } else if t == "#else" {
            let top = open.last_mut().unwrap_or_else(|| panic!("{name}: #else without #ifdef"));
            *top = !*top;
        } else if t == "#endif" {
            open.pop().unwrap_or_else(|| panic!("{name}: #endif without #ifdef"));
        } else if !keep {
            continue;
        } else if let Some(rest) = t.strip_prefix("#include") {
            expand(rest.trim().trim_matches('"'), defines, seen, out);
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kernel_validates_with_naga() {
        for k in Kernel::ALL {
            let src = k.source();
            assert!(!src.contains("#include"), "{}: include left", k.file());
            let module = naga::front::wgsl::parse_str(&src)
                .unwrap_or_else(|e| panic!("{}: {}", k.file(), e.emit_to_string(&src)));
            let info = naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::all(),
            )
            .validate(&module)
            .unwrap_or_else(|e| panic!("{}: {}", k.file(), e.emit_to_string(&src)));
            drop(info);
            for ep in k.entry_points() {
                assert!(
                    module.entry_points.iter().any(|e| e.name == *ep),
                    "{}: no entry point {ep}",
                    k.file()
                );
            }
        }
    }

    #[test]
    fn includes_expand_once() {
        let s = preprocess("reverse.wgsl", &[]);
        assert_eq!(s.matches("fn philox4x32_10").count(), 1);
        let gemm = |vec4, f16| Kernel::Gemm { vec4, f16 }.source();
        let (v, plain, h, vh) = (gemm(true, false), gemm(false, false), gemm(false, true), gemm(true, true));
        assert!(v.contains("array<vec4<f32>>") && !plain.contains("array<vec4<f32>>"));
        assert!(!v.contains("#if") && !plain.contains("#else"));
        assert!(h.starts_with("enable f16;") && vh.starts_with("enable f16;"));
        assert!(!plain.contains("enable f16") && plain.contains("alias Elem = f32;"));
        assert!(vh.contains("array<vec4<Elem>>") && vh.contains("alias Elem = f16;"));
    }
}
