// Row statistics shared by layer_norm.wgsl and layer_norm_backward.wgsl, so that the backward
// pass recomputes exactly the forward's mean and 1 / std (LayerNorm of docs/formats.md, "Model files": biased
// variance, eps 1e-5, two passes): one workgroup of LN_WG invocations per row. `row_stats` reads `x`, the
// including module's input binding.

const LN_WG: u32 = 64u;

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

// (mean, rstd) of the row x[xo .. xo + width]
fn row_stats(xo: u32, width: u32, lid: u32) -> vec2<f32> {
    let n = f32(width);
    var s = 0.0;
    for (var c = lid; c < width; c = c + LN_WG) {
        s = s + x[xo + c];
    }
    let mean = reduce_sum(s, lid) / n;
    var ss = 0.0;
    for (var c = lid; c < width; c = c + LN_WG) {
        let d = x[xo + c] - mean;
        ss = ss + d * d;
    }
    return vec2<f32>(mean, 1.0 / sqrt(reduce_sum(ss, lid) / n + 1e-5));
}
