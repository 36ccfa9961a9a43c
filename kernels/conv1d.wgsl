// Conv1d and ConvTranspose1d over channel-major rows [rows, C, L] (the unet1d of docs/formats.md, "Model
// files"; zero padding), one invocation per output element. `conv1d`: y[co, j] = sum_ci sum_m
// w[(co cin + ci) K + m] x[ci, j s + m - p] (weight [cout, cin, K]); `conv_transpose1d`: y[co, j] = sum
// over ci, m and i with i s + m - p = j of w[(ci cout + co) K + m] x[ci, i] (weight [cin, cout, K]).
// Either is the other's input gradient with the same weights (the launchers swap the roles of x and
// y). Bit 0 of `flags` adds b[b_off + co], bit 1 adds the result to y. Twin: ConvParams (Rust).

struct ConvParams {
    rows: u32,
    cin: u32,
    cout: u32,
    lin: u32,
    lout: u32,
    kernel: u32,
    stride: u32,
    pad: u32,
    x_off: u32,
    ldx: u32,
    w_off: u32,
    b_off: u32,
    y_off: u32,
    ldy: u32,
    flags: u32,
    grid_x: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> w: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: ConvParams;

#include "grid.wgsl"

// the output element of invocation e: (row, channel, position)
fn out_index(e: u32) -> vec3<u32> {
    let per_row = p.cout * p.lout;
    let r = e / per_row;
    let rem = e - r * per_row;
    let co = rem / p.lout;
    return vec3<u32>(r, co, rem - co * p.lout);
}

fn store(r: u32, co: u32, j: u32, acc: f32) {
    var v = acc;
    if ((p.flags & 1u) != 0u) {
        v = v + b[p.b_off + co];
    }
    let o = p.y_off + r * p.ldy + co * p.lout + j;
    if ((p.flags & 2u) != 0u) {
        v = v + y[o];
    }
    y[o] = v;
}

@compute @workgroup_size(64)
fn conv1d(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = invocation_index(gid, p.grid_x);
    if (e >= p.rows * p.cout * p.lout) {
        return;
    }
    let o = out_index(e);
    let xr = p.x_off + o.x * p.ldx;
    var acc = 0.0;
    for (var m = 0u; m < p.kernel; m = m + 1u) {
        let l = i32(o.z * p.stride + m) - i32(p.pad);
        if (l < 0 || l >= i32(p.lin)) {
            continue;
        }
        var wi = p.w_off + o.y * p.cin * p.kernel + m;
        var xi = xr + u32(l);
        for (var ci = 0u; ci < p.cin; ci = ci + 1u) {
            acc = acc + w[wi] * x[xi];
            wi = wi + p.kernel;
            xi = xi + p.lin;
        }
    }
    store(o.x, o.y, o.z, acc);
}

@compute @workgroup_size(64)
fn conv_transpose1d(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = invocation_index(gid, p.grid_x);
    if (e >= p.rows * p.cout * p.lout) {
        return;
    }
    let o = out_index(e);
    let xr = p.x_off + o.x * p.ldx;
    var acc = 0.0;
    for (var m = 0u; m < p.kernel; m = m + 1u) {
        let num = i32(o.z + p.pad) - i32(m);
        if (num < 0 || u32(num) % p.stride != 0u) {
            continue;
        }
        let i = u32(num) / p.stride;
        if (i >= p.lin) {
            continue;
        }
        var wi = p.w_off + o.y * p.kernel + m;
        var xi = xr + i;
        for (var ci = 0u; ci < p.cin; ci = ci + 1u) {
            acc = acc + w[wi] * x[xi];
            wi = wi + p.cout * p.kernel;
            xi = xi + p.lin;
        }
    }
    store(o.x, o.y, o.z, acc);
}
