// Elementwise helpers over flat f32 ranges, one invocation per element. Used by classifier-free
// guidance (`mix`, `copy_within`: docs/method.md, "Methods and guidance", the conditional and null-label
// passes batched as 2N rows) and by the recorded forward of the vector-Jacobian product (`act_fwd` keeps the
// GEMM's pre-activation on the tape; `fill` zeroes gradient rows), by classifier guidance (`add_scaled`
// shifts the reverse move) and by inpainting (`pin`). Twin: EwParams (Rust).

struct EwParams {
    n: u32,
    x_off: u32,
    y_off: u32,
    // an activation code of activation.wgsl
    act: u32,
    // fill value, or lambda of `mix`
    value: f32,
    grid_x: u32,
    // `pin`: pinned coordinates per row, and the row stride of y
    width: u32,
    ld: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;
@group(0) @binding(2) var<uniform> p: EwParams;

#include "activation.wgsl"
#include "grid.wgsl"

fn index(gid: vec3<u32>) -> u32 {
    return invocation_index(gid, p.grid_x);
}

// y[y_off + i] = act(x[x_off + i])
@compute @workgroup_size(64)
fn act_fwd(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = index(gid);
    if (i >= p.n) {
        return;
    }
    y[p.y_off + i] = activate(x[p.x_off + i], p.act);
}

// y[y_off + i] = value
@compute @workgroup_size(64)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = index(gid);
    if (i >= p.n) {
        return;
    }
    y[p.y_off + i] = p.value;
}

// In place on y: y[y_off + i] = (1 - lambda) y[x_off + i] + lambda y[y_off + i]
// (y_off: the conditional pass, x_off: the null-label pass; lambda 0 and 1 give either exactly)
@compute @workgroup_size(64)
fn mix(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = index(gid);
    if (i >= p.n) {
        return;
    }
    let lambda = p.value;
    let u = y[p.x_off + i];
    let c = y[p.y_off + i];
    y[p.y_off + i] = (1.0 - lambda) * u + lambda * c;
}

// In place on y: y[y_off + i] = y[x_off + i] (ranges must not overlap)
@compute @workgroup_size(64)
fn copy_within(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = index(gid);
    if (i >= p.n) {
        return;
    }
    y[p.y_off + i] = y[p.x_off + i];
}

// y[y_off + i] += value x[x_off + i] (e.g. a guidance shift added after the reverse move)
@compute @workgroup_size(64)
fn add_scaled(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = index(gid);
    if (i >= p.n) {
        return;
    }
    y[p.y_off + i] = y[p.y_off + i] + p.value * x[p.x_off + i];
}

// Inpainting: y[y_off + r ld + j_q] = x[x_off + r width + q] for i = r width + q < n, the
// coordinate j_q = u32(x[q]) (the table starts with the `width` coordinates as exact f32 integers,
// then the pinned values [rows, width]; the coordinates are distinct)
@compute @workgroup_size(64)
fn pin(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = index(gid);
    if (i >= p.n) {
        return;
    }
    let r = i / p.width;
    let q = i % p.width;
    let j = u32(x[q]);
    y[p.y_off + r * p.ld + j] = x[p.x_off + i];
}
