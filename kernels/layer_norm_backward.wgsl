// Input gradient of LayerNorm (docs/formats.md, "Model files", eps 1e-5, biased variance), one workgroup per
// row: with xh = (x - mean) rstd and g = dy gamma, dx = rstd (g - mean(g) - xh mean(g xh)), written or
// added to dx (the residual stream's gradient). The statistics are recomputed from the recorded
// input x exactly as layer_norm.wgsl computes them. Twin: LnBwdParams (Rust).

struct LnBwdParams {
    rows: u32,
    width: u32,
    x_off: u32,
    ldx: u32,
    dy_off: u32,
    ldy: u32,
    dx_off: u32,
    lddx: u32,
    gamma_off: u32,
    // nonzero: dx += ..., else dx = ...
    accumulate: u32,
    grid_x: u32,
    _pad0: u32,
}

#include "layer_norm_stats.wgsl"
#include "grid.wgsl"

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> gamma: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;
@group(0) @binding(4) var<uniform> p: LnBwdParams;

var<workgroup> red2: array<f32, LN_WG>;

// two sums at once
fn reduce_sum2(a: f32, b: f32, lid: u32) -> vec2<f32> {
    red[lid] = a;
    red2[lid] = b;
    workgroupBarrier();
    for (var s = LN_WG / 2u; s > 0u; s = s >> 1u) {
        if (lid < s) {
            red[lid] = red[lid] + red[lid + s];
            red2[lid] = red2[lid] + red2[lid + s];
        }
        workgroupBarrier();
    }
    let total = vec2<f32>(red[0], red2[0]);
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(LN_WG)
fn layer_norm_bwd(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let row = workgroup_index(wg, p.grid_x);
    if (row >= p.rows) {
        return; // uniform over the workgroup
    }
    let lid = lid3.x;
    let xo = p.x_off + row * p.ldx;
    let yo = p.dy_off + row * p.ldy;
    let n = f32(p.width);
    let st = row_stats(xo, p.width, lid);
    let mean = st.x;
    let rstd = st.y;
    var sg = 0.0;
    var sgx = 0.0;
    for (var c = lid; c < p.width; c = c + LN_WG) {
        let g = dy[yo + c] * gamma[p.gamma_off + c];
        sg = sg + g;
        sgx = sgx + g * (x[xo + c] - mean) * rstd;
    }
    let sums = reduce_sum2(sg, sgx, lid) / n;
    let o = p.dx_off + row * p.lddx;
    for (var c = lid; c < p.width; c = c + LN_WG) {
        let g = dy[yo + c] * gamma[p.gamma_off + c];
        let xh = (x[xo + c] - mean) * rstd;
        var v = rstd * (g - sums.x - xh * sums.y);
        if (p.accumulate != 0u) {
            v = dx[o + c] + v;
        }
        dx[o + c] = v;
    }
}
