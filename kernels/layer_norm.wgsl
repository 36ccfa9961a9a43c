// y = (x - mean) / sqrt(var + 1e-5) * gamma + shift, one workgroup per row (LayerNorm of docs/formats.md,
// "Model files", biased variance, two passes). `shift` is the LayerNorm bias, or for the mlp blocks the bias
// with the step's `t(silu(temb))` folded in (a per-step table). Twin: LayerNormParams (Rust).

struct LayerNormParams {
    rows: u32,
    width: u32,
    x_off: u32,
    ldx: u32,
    y_off: u32,
    ldy: u32,
    gamma_off: u32,
    shift_off: u32,
    // workgroups per row of the dispatch grid (rows are linearised over x and y)
    grid_x: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

#include "layer_norm_stats.wgsl"
#include "grid.wgsl"

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> gamma: array<f32>;
@group(0) @binding(2) var<storage, read> shift: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: LayerNormParams;

@compute @workgroup_size(LN_WG)
fn layer_norm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let row = workgroup_index(wg, p.grid_x);
    if (row >= p.rows) {
        return; // uniform over the workgroup
    }
    let lid = lid3.x;
    let xo = p.x_off + row * p.ldx;
    let st = row_stats(xo, p.width, lid);
    let mean = st.x;
    let rstd = st.y;
    let yo = p.y_off + row * p.ldy;
    for (var c = lid; c < p.width; c = c + LN_WG) {
        y[yo + c] = (x[xo + c] - mean) * rstd * gamma[p.gamma_off + c] + shift[p.shift_off + c];
    }
}
