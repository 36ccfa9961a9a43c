// Elementwise ops of the unet1d (docs/formats.md, "Model files") over channel-major rows [rows, C, L], one
// invocation per element: Mish and its input gradient over flat ranges, the per-channel add of a
// residual block's time projection, and the per-row transpose between dmc's time-major sample [L, C]
// and [C, L]. Twin: ChannelParams (Rust).

struct ChannelParams {
    // elements: `mish`, `mish_bwd` (flat); rows * channels * len for the others
    n: u32,
    x_off: u32,
    // row stride of x (`add_channels`: of the vector table, 0 for one vector for every row)
    ldx: u32,
    dy_off: u32,
    y_off: u32,
    ldy: u32,
    channels: u32,
    len: u32,
    // `mish_bwd`: nonzero adds into y
    accumulate: u32,
    grid_x: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> dy: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<uniform> p: ChannelParams;

#include "grid.wgsl"
#include "mish.wgsl"

// y[y_off + i] = mish(x[x_off + i])
@compute @workgroup_size(64)
fn mish_fwd(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = invocation_index(gid, p.grid_x);
    if (i >= p.n) {
        return;
    }
    y[p.y_off + i] = mish(x[p.x_off + i]);
}

// y[y_off + i] (+)= dy[dy_off + i] mish'(x[x_off + i]): the input gradient, x the recorded input
@compute @workgroup_size(64)
fn mish_bwd(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = invocation_index(gid, p.grid_x);
    if (i >= p.n) {
        return;
    }
    var v = dy[p.dy_off + i] * mish_grad(x[p.x_off + i]);
    if (p.accumulate != 0u) {
        v = v + y[p.y_off + i];
    }
    y[p.y_off + i] = v;
}

// y[y_off + r ldy + c len + l] += x[x_off + r ldx + c]
@compute @workgroup_size(64)
fn add_channels(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = invocation_index(gid, p.grid_x);
    if (e >= p.n) {
        return;
    }
    let per_row = p.channels * p.len;
    let r = e / per_row;
    let k = e - r * per_row;
    let c = k / p.len;
    let o = p.y_off + r * p.ldy + k;
    y[o] = y[o] + x[p.x_off + r * p.ldx + c];
}

// per row, x [channels, len] to y [len, channels]: y[y_off + r ldy + l channels + c] =
// x[x_off + r ldx + c len + l] (channels = L, len = C turns a time-major sample channel-major)
@compute @workgroup_size(64)
fn transpose(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = invocation_index(gid, p.grid_x);
    if (e >= p.n) {
        return;
    }
    let per_row = p.channels * p.len;
    let r = e / per_row;
    let k = e - r * per_row;
    let c = k / p.len;
    let l = k - c * p.len;
    y[p.y_off + r * p.ldy + l * p.channels + c] = x[p.x_off + r * p.ldx + k];
}
