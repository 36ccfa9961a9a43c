// GroupNorm over channel-major rows [rows, C, L] (the unet1d of docs/formats.md, "Model files": biased
// variance, eps 1e-5, affine), one workgroup per (row, group): a group's C / G channels are C / G x L
// consecutive numbers, so the statistics are layer_norm_stats.wgsl's over that span. `act` 1 applies
// Mish to the result (a Conv1dBlock's norm and activation in one pass). Twin: GroupNormParams (Rust).

struct GroupNormParams {
    rows: u32,
    channels: u32,
    len: u32,
    groups: u32,
    x_off: u32,
    ldx: u32,
    y_off: u32,
    ldy: u32,
    gamma_off: u32,
    beta_off: u32,
    // 0: none, 1: mish
    act: u32,
    grid_x: u32,
}

#include "layer_norm_stats.wgsl"
#include "grid.wgsl"
#include "mish.wgsl"

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> gamma: array<f32>;
@group(0) @binding(2) var<storage, read> beta: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: GroupNormParams;

@compute @workgroup_size(LN_WG)
fn group_norm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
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
    let yo = p.y_off + row * p.ldy + g * n;
    let st = row_stats(xo, n, lid);
    for (var i = lid; i < n; i = i + LN_WG) {
        let c = g * cpg + i / p.len;
        var v = (x[xo + i] - st.x) * st.y * gamma[p.gamma_off + c] + beta[p.beta_off + c];
        if (p.act == 1u) {
            v = mish(v);
        }
        y[yo + i] = v;
    }
}
