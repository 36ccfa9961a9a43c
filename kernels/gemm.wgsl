#ifdef F16
enable f16;
#endif
// out = act(A W^T + bias) (+ residual): PyTorch Linear (docs/formats.md, "Model files") fused with its bias,
// activation and residual add. A [M, K] (row stride lda), W [N, K] row-major, out [M, N] (row stride ldo).
// Tiled through workgroup memory; each invocation of the TN x TM workgroup computes an 8 x 8 block
// (8 consecutive rows, 8 consecutive columns) in sixteen vec4 accumulators, so BM = 8 TM and
// BN = 8 TN (tile shape from override constants, workgroup arrays sized for the largest tile).
// 8 x 8 rather than 4 x 4 because lavapipe executes every non-uniform memory load lane by lane:
// 64 FMAs per four vec4 tile loads run 2.4x faster there than 16 per two; no private arrays,
// which lavapipe keeps in memory.
// Rows may be remapped in groups, `row' = (i / group) * gstride + goff + i % group`, so that the
// transformer's token GEMMs read and write the sequence buffer in place. Twin: GemmParams (Rust).
// With F16 (docs/architecture.md, "Engines", needs SHADER_F16): W is stored as f16, A is rounded to f16 on
// its way into workgroup memory, and the products (exact in f32) are accumulated in f32; bias, residual and
// the output stay f32.
// With WT (backward, scalar loads only) W is read transposed: out = A W with W [K, N], so a
// Linear weight [out, in] gives dX = dY W for its input gradient.

struct GemmParams {
    m: u32,
    n: u32,
    k: u32,
    lda: u32,
    ldo: u32,
    a_off: u32,
    w_off: u32,
    bias_off: u32,
    // 0: no bias; else bias row (i % bias_rows) of a [bias_rows, N] table
    bias_rows: u32,
    resid_off: u32,
    // an activation code of activation.wgsl; backward: ACT_SILU_GRAD or ACT_GELU_GRAD, times the
    // derivative at z = resid[resid_off + i * ldr + j] (the pre-activation kept by the forward)
    act: u32,
    // 0 none, 1 out += (accumulate into the existing output), 2 + resid[i * ldr + j] (not with
    // a backward act)
    resid_mode: u32,
    a_group: u32,
    a_gstride: u32,
    a_goff: u32,
    o_group: u32,
    o_gstride: u32,
    o_goff: u32,
    ldr: u32,
    out_off: u32,
}

#include "activation.wgsl"

override TM: u32 = 16u;
override TN: u32 = 16u;
override BK: u32 = 16u;
// vec4 slots per tile: BM * BK / 4 = 2 TM * BK and BN * BK / 4 = 2 TN * BK must not exceed it
const TILE_Q: u32 = 512u;

#ifdef F16
alias Elem = f16; // W in memory, both tiles in workgroup memory
#else
alias Elem = f32;
#endif

#ifdef VEC4
// A and W read four k at a time (host guarantees k, lda, a_off, w_off multiples of 4)
@group(0) @binding(0) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> w: array<vec4<Elem>>;
#else
@group(0) @binding(0) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> w: array<Elem>;
#endif
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read> resid: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<uniform> p: GemmParams;

// [BK][BM / 4]: slot kk * 2 TM + q holds rows 4q..4q+3 of the tile at k = kk (W likewise)
var<workgroup> a_tile: array<vec4<Elem>, TILE_Q>;
var<workgroup> w_tile: array<vec4<Elem>, TILE_Q>;

fn map_row(i: u32, group: u32, gstride: u32, goff: u32) -> u32 {
    return (i / group) * gstride + goff + i % group;
}

#ifdef VEC4
fn load_a(gi: u32, gk: u32) -> vec4<f32> {
    if (gi < p.m && gk < p.k) {
        return a[(p.a_off + map_row(gi, p.a_group, p.a_gstride, p.a_goff) * p.lda + gk) / 4u];
    }
    return vec4<f32>(0.0);
}

fn load_w(gn: u32, gk: u32) -> vec4<Elem> {
    if (gn < p.n && gk < p.k) {
        return w[(p.w_off + gn * p.k + gk) / 4u];
    }
    return vec4<Elem>();
}

// A 4 x 4 block (4 rows or columns from r, 4 k from gk) read along k, stored transposed
fn stage_a(slot: u32, r: u32, gk: u32) {
    let m0 = vec4<Elem>(load_a(r, gk));
    let m1 = vec4<Elem>(load_a(r + 1u, gk));
    let m2 = vec4<Elem>(load_a(r + 2u, gk));
    let m3 = vec4<Elem>(load_a(r + 3u, gk));
    let q = 2u * TM;
    a_tile[slot] = vec4<Elem>(m0.x, m1.x, m2.x, m3.x);
    a_tile[slot + q] = vec4<Elem>(m0.y, m1.y, m2.y, m3.y);
    a_tile[slot + 2u * q] = vec4<Elem>(m0.z, m1.z, m2.z, m3.z);
    a_tile[slot + 3u * q] = vec4<Elem>(m0.w, m1.w, m2.w, m3.w);
}

fn stage_w(slot: u32, c: u32, gk: u32) {
    let m0 = load_w(c, gk);
    let m1 = load_w(c + 1u, gk);
    let m2 = load_w(c + 2u, gk);
    let m3 = load_w(c + 3u, gk);
    let q = 2u * TN;
    w_tile[slot] = vec4<Elem>(m0.x, m1.x, m2.x, m3.x);
    w_tile[slot + q] = vec4<Elem>(m0.y, m1.y, m2.y, m3.y);
    w_tile[slot + 2u * q] = vec4<Elem>(m0.z, m1.z, m2.z, m3.z);
    w_tile[slot + 3u * q] = vec4<Elem>(m0.w, m1.w, m2.w, m3.w);
}
#else
fn load_a(gi: u32, gk: u32) -> f32 {
    if (gi < p.m && gk < p.k) {
        return a[p.a_off + map_row(gi, p.a_group, p.a_gstride, p.a_goff) * p.lda + gk];
    }
    return 0.0;
}

fn load_w(gn: u32, gk: u32) -> Elem {
    if (gn < p.n && gk < p.k) {
#ifdef WT
        // the transposed operand: W stored [K, N] (a Linear weight [out, in] read for dX = dY W)
        return w[p.w_off + gk * p.n + gn];
#else
        return w[p.w_off + gn * p.k + gk];
#endif
    }
    return Elem();
}
#endif

// Bias, activation and residual of output row gi, columns c..c+3.
fn store4(gi: u32, c: u32, v4: vec4<f32>) {
    if (gi >= p.m) {
        return;
    }
    let orow = p.out_off + map_row(gi, p.o_group, p.o_gstride, p.o_goff) * p.ldo;
    for (var j = 0u; j < 4u; j = j + 1u) {
        let gj = c + j;
        if (gj >= p.n) {
            return;
        }
        var v = v4[j];
        if (p.bias_rows > 0u) {
            v = v + bias[p.bias_off + (gi % p.bias_rows) * p.n + gj];
        }
        if (p.act >= ACT_SILU_GRAD) {
            v = v * activate_grad(resid[p.resid_off + gi * p.ldr + gj], p.act);
        } else {
            v = activate(v, p.act);
        }
        if (p.resid_mode == 1u) {
            v = out[orow + gj] + v;
        } else if (p.resid_mode == 2u) {
            v = resid[p.resid_off + gi * p.ldr + gj] + v;
        }
        out[orow + gj] = v;
    }
}

@compute @workgroup_size(TN, TM, 1)
fn gemm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row0 = wg.y * 8u * TM;
    let col0 = wg.x * 8u * TN;
    let tid = lid.y * TN + lid.x;
    let threads = TM * TN;
    // acc{i}{j}: row i of the block, columns 4j..4j+3
    var acc00 = vec4<f32>(0.0);
    var acc01 = vec4<f32>(0.0);
    var acc10 = vec4<f32>(0.0);
    var acc11 = vec4<f32>(0.0);
    var acc20 = vec4<f32>(0.0);
    var acc21 = vec4<f32>(0.0);
    var acc30 = vec4<f32>(0.0);
    var acc31 = vec4<f32>(0.0);
    var acc40 = vec4<f32>(0.0);
    var acc41 = vec4<f32>(0.0);
    var acc50 = vec4<f32>(0.0);
    var acc51 = vec4<f32>(0.0);
    var acc60 = vec4<f32>(0.0);
    var acc61 = vec4<f32>(0.0);
    var acc70 = vec4<f32>(0.0);
    var acc71 = vec4<f32>(0.0);
    for (var k0 = 0u; k0 < p.k; k0 = k0 + BK) {
#ifdef VEC4
        let bq = BK / 4u;
        for (var e = tid; e < 2u * TM * bq; e = e + threads) {
            let kq = e % bq;
            let q = e / bq;
            stage_a(8u * kq * TM + q, row0 + 4u * q, k0 + 4u * kq);
        }
        for (var e = tid; e < 2u * TN * bq; e = e + threads) {
            let kq = e % bq;
            let q = e / bq;
            stage_w(8u * kq * TN + q, col0 + 4u * q, k0 + 4u * kq);
        }
#else
        for (var e = tid; e < 2u * TM * BK; e = e + threads) {
            let kk = e % BK;
            let r = row0 + 4u * (e / BK);
            let gk = k0 + kk;
            let v = vec4<f32>(load_a(r, gk), load_a(r + 1u, gk), load_a(r + 2u, gk), load_a(r + 3u, gk));
            a_tile[kk * 2u * TM + e / BK] = vec4<Elem>(v);
        }
        for (var e = tid; e < 2u * TN * BK; e = e + threads) {
            let kk = e % BK;
            let c = col0 + 4u * (e / BK);
            let gk = k0 + kk;
            w_tile[kk * 2u * TN + e / BK] =
                vec4<Elem>(load_w(c, gk), load_w(c + 1u, gk), load_w(c + 2u, gk), load_w(c + 3u, gk));
        }
#endif
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk = kk + 1u) {
            let a0 = vec4<f32>(a_tile[kk * 2u * TM + 2u * lid.y]);
            let a1 = vec4<f32>(a_tile[kk * 2u * TM + 2u * lid.y + 1u]);
            let w0 = vec4<f32>(w_tile[kk * 2u * TN + 2u * lid.x]);
            let w1 = vec4<f32>(w_tile[kk * 2u * TN + 2u * lid.x + 1u]);
            acc00 = fma(vec4<f32>(a0.x), w0, acc00);
            acc01 = fma(vec4<f32>(a0.x), w1, acc01);
            acc10 = fma(vec4<f32>(a0.y), w0, acc10);
            acc11 = fma(vec4<f32>(a0.y), w1, acc11);
            acc20 = fma(vec4<f32>(a0.z), w0, acc20);
            acc21 = fma(vec4<f32>(a0.z), w1, acc21);
            acc30 = fma(vec4<f32>(a0.w), w0, acc30);
            acc31 = fma(vec4<f32>(a0.w), w1, acc31);
            acc40 = fma(vec4<f32>(a1.x), w0, acc40);
            acc41 = fma(vec4<f32>(a1.x), w1, acc41);
            acc50 = fma(vec4<f32>(a1.y), w0, acc50);
            acc51 = fma(vec4<f32>(a1.y), w1, acc51);
            acc60 = fma(vec4<f32>(a1.z), w0, acc60);
            acc61 = fma(vec4<f32>(a1.z), w1, acc61);
            acc70 = fma(vec4<f32>(a1.w), w0, acc70);
            acc71 = fma(vec4<f32>(a1.w), w1, acc71);
        }
        workgroupBarrier();
    }
    let r = row0 + 8u * lid.y;
    let c = col0 + 8u * lid.x;
    store4(r + 0u, c, acc00);
    store4(r + 0u, c + 4u, acc01);
    store4(r + 1u, c, acc10);
    store4(r + 1u, c + 4u, acc11);
    store4(r + 2u, c, acc20);
    store4(r + 2u, c + 4u, acc21);
    store4(r + 3u, c, acc30);
    store4(r + 3u, c + 4u, acc31);
    store4(r + 4u, c, acc40);
    store4(r + 4u, c + 4u, acc41);
    store4(r + 5u, c, acc50);
    store4(r + 5u, c + 4u, acc51);
    store4(r + 6u, c, acc60);
    store4(r + 6u, c + 4u, acc61);
    store4(r + 7u, c, acc70);
    store4(r + 7u, c + 4u, acc71);
}
