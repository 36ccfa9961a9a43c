// The activations (docs/formats.md, "Model files") and their derivatives, one definition for the fused GEMM
// epilogue (gemm.wgsl) and the tape's separate activation (elementwise.wgsl `act_fwd`), so a split GEMM +
// act_fwd gives the fused bits. The codes are the Rust `Act` (`code`, `grad_code`); a test checks
// them against these constants.

const ACT_NONE: u32 = 0u;
const ACT_SILU: u32 = 1u;
// GELU, tanh approximation
const ACT_GELU: u32 = 2u;
// backward epilogues: times silu'(z), times gelu'(z) at the pre-activation z
const ACT_SILU_GRAD: u32 = 3u;
const ACT_GELU_GRAD: u32 = 4u;

fn activate(x: f32, act: u32) -> f32 {
    if (act == ACT_SILU) {
        return x / (1.0 + exp(-x));
    }
    if (act == ACT_GELU) {
        // 0.5 x (1 + tanh(z)) = x / (1 + e^(-2z)), z = sqrt(2/pi) (x + 0.044715 x^3)
        let z2 = 1.5957691216057308 * (x + 0.044715 * x * x * x);
        return x / (1.0 + exp(-z2));
    }
    return x;
}

// d act / dz at the pre-activation z (ACT_SILU_GRAD: silu', ACT_GELU_GRAD: gelu' of the tanh
// approximation); the backward GEMMs multiply dY W by it
fn activate_grad(z: f32, act: u32) -> f32 {
    if (act == ACT_SILU_GRAD) {
        let s = 1.0 / (1.0 + exp(-z));
        return s * (1.0 + z * (1.0 - s));
    }
    let c = 0.7978845608028654;
    let u = c * (z + 0.044715 * z * z * z);
    let th = 1.0 - 2.0 / (1.0 + exp(2.0 * u)); // tanh(u), saturating without inf / inf
    return 0.5 * (1.0 + th) + 0.5 * z * (1.0 - th * th) * c * (1.0 + 3.0 * 0.044715 * z * z);
}
