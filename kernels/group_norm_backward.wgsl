// Input gradient of GroupNorm (group_norm.wgsl), one workgroup per (row, group): with xh = (x - mean)
// rstd and g = dy gamma over the group's span, dx = rstd (g - mean(g) - xh mean(g xh)), written or added
// to dx. The statistics are recomputed from the recorded input x as the forward computes them. Twin:
// GnBwdParams (Rust).

struct GnBwdParams {
    rows: u32,
    channels: u32,
    len: u32,
    groups: u32,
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
    _pad1: u32,
    _pad2: u32,
}

#include "layer_norm_stats.wgsl"
#include "grid.wgsl"

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> gamma: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;
@group(0) @binding(4) var<uniform> p: GnBwdParams;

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
fn group_norm_bwd(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let idx = workgroup_index(wg, p.grid_x);
    if (idx >= p.rows * p.groups) {
        return; // uniform over the workgroup
    }
    let lid = lid3.x;
    let row = idx / p.groups;
    let g = idx - row * p.groups;
    let cpg = p.channels / p.groups;
    let n = cpg * p.len;
    let xo = p.x_off + row * p.ldx + g * n;
    let yo = p.dy_off + row * p.ldy + g * n;
    let st = row_stats(xo, n, lid);
    let mean = st.x;
    let rstd = st.y;
    var sg = 0.0;
    var sgx = 0.0;
    for (var i = lid; i < n; i = i + LN_WG) {
        let gv = dy[yo + i] * gamma[p.gamma_off + g * cpg + i / p.len];
        sg = sg + gv;
        sgx = sgx + gv * (x[xo + i] - mean) * rstd;
    }
    let sums = reduce_sum2(sg, sgx, lid) / f32(n);
    let o = p.dx_off + row * p.lddx + g * n;
    for (var i = lid; i < n; i = i + LN_WG) {
        let gv = dy[yo + i] * gamma[p.gamma_off + g * cpg + i / p.len];
        let xh = (x[xo + i] - mean) * rstd;
        var v = rstd * (gv - sums.x - xh * sums.y);
        if (p.accumulate != 0u) {
            v = dx[o + i] + v;
        }
        dx[o + i] = v;
    }
}
