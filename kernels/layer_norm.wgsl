// y = (x - mean) / sqrt(var + 1e-5) * gamma + shift, one workgroup per row (SPEC §2 LayerNorm,
// biased variance, two passes). `shift` is the LayerNorm bias, or for the mlp blocks the bias with
// the step's `t(silu(temb))` folded in (a per-step table). Twin: LayerNormParams (Rust).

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

const LN_WG: u32 = 64u;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> gamma: array<f32>;
@group(0) @binding(2) var<storage, read> shift: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: LayerNormParams;

var<workgroup> red: array<f32, LN_WG>;

fn reduce_sum(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = LN_WG / 2u; s > 0u; s = s >> 1u) {
        if (lid < s) {
            red[lid] = red[lid] + red[lid + s];
        }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(LN_WG)
fn layer_norm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let row = wg.y * p.grid_x + wg.x;
    if (row >= p.rows) {
        return; // uniform over the workgroup
    }
    let lid = lid3.x;
    let xo = p.x_off + row * p.ldx;
    let n = f32(p.width);
    var s = 0.0;
    for (var c = lid; c < p.width; c = c + LN_WG) {
        s = s + x[xo + c];
    }
    let mean = reduce_sum(s, lid) / n;
    var ss = 0.0;
    for (var c = lid; c < p.width; c = c + LN_WG) {
        let d = x[xo + c] - mean;
        ss = ss + d * d;
    }
    let rstd = 1.0 / sqrt(reduce_sum(ss, lid) / n + 1e-5);
    let yo = p.y_off + row * p.ldy;
    for (var c = lid; c < p.width; c = c + LN_WG) {
        y[yo + c] = (x[xo + c] - mean) * rstd * gamma[p.gamma_off + c] + shift[p.shift_off + c];
    }
}
