// out = act(A W^T + bias) (+ residual): PyTorch Linear (SPEC §2) fused with its bias, activation
// and residual add. A [M, K] (row stride lda), W [N, K] row-major, out [M, N] (row stride ldo).
// Tiled through workgroup memory and register-blocked RM x RN per invocation; tile shape from
// override constants (BM = TM * RM, BN = TN * RN), workgroup arrays sized for the largest tile.
// Rows may be remapped in groups, `row' = (i / group) * gstride + goff + i % group`, so that the
// transformer's token GEMMs read and write the sequence buffer in place. Twin: GemmParams (Rust).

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
    // 0 none, 1 silu, 2 gelu (tanh approximation)
    act: u32,
    // 0 none, 1 out += (accumulate into the existing output), 2 + resid[i * ldr + j]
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

override TM: u32 = 16u;
override TN: u32 = 16u;
override BK: u32 = 16u;
const RM: u32 = 4u;
const RN: u32 = 4u;
const TILE_MAX: u32 = 2048u; // BM * BK and BN * BK must not exceed it

#ifdef VEC4
// A and W read four k at a time (host guarantees k, lda, a_off, w_off multiples of 4)
@group(0) @binding(0) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> w: array<vec4<f32>>;
#else
@group(0) @binding(0) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> w: array<f32>;
#endif
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read> resid: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<uniform> p: GemmParams;

var<workgroup> a_tile: array<f32, TILE_MAX>;
var<workgroup> w_tile: array<f32, TILE_MAX>;

fn map_row(i: u32, group: u32, gstride: u32, goff: u32) -> u32 {
    return (i / group) * gstride + goff + i % group;
}

fn activate(x: f32, act: u32) -> f32 {
    if (act == 1u) {
        return x / (1.0 + exp(-x));
    }
    if (act == 2u) {
        // 0.5 x (1 + tanh(z)) = x / (1 + e^(-2z)), z = sqrt(2/pi) (x + 0.044715 x^3)
        let z2 = 1.5957691216057308 * (x + 0.044715 * x * x * x);
        return x / (1.0 + exp(-z2));
    }
    return x;
}

@compute @workgroup_size(TN, TM, 1)
fn gemm(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let bm = TM * RM;
    let bn = TN * RN;
    let row0 = wg.y * bm;
    let col0 = wg.x * bn;
    let tid = lid.y * TN + lid.x;
    let threads = TM * TN;
    var acc: array<array<f32, RN>, RM>;
    for (var i = 0u; i < RM; i = i + 1u) {
        for (var j = 0u; j < RN; j = j + 1u) {
            acc[i][j] = 0.0;
        }
    }
    for (var k0 = 0u; k0 < p.k; k0 = k0 + BK) {
#ifdef VEC4
        let bq = BK / 4u;
        for (var e = tid; e < bm * bq; e = e + threads) {
            let r = e / bq;
            let kq = e % bq;
            let gi = row0 + r;
            let gk = k0 + 4u * kq;
            var v = vec4<f32>(0.0);
            if (gi < p.m && gk < p.k) {
                v = a[(p.a_off + map_row(gi, p.a_group, p.a_gstride, p.a_goff) * p.lda + gk) / 4u];
            }
            for (var c = 0u; c < 4u; c = c + 1u) {
                a_tile[(4u * kq + c) * bm + r] = v[c];
            }
        }
        for (var e = tid; e < bn * bq; e = e + threads) {
            let cc = e / bq;
            let kq = e % bq;
            let gn = col0 + cc;
            let gk = k0 + 4u * kq;
            var v = vec4<f32>(0.0);
            if (gn < p.n && gk < p.k) {
                v = w[(p.w_off + gn * p.k + gk) / 4u];
            }
            for (var c = 0u; c < 4u; c = c + 1u) {
                w_tile[(4u * kq + c) * bn + cc] = v[c];
            }
        }
#else
        for (var e = tid; e < bm * BK; e = e + threads) {
            let r = e / BK;
            let kk = e % BK;
            let gi = row0 + r;
            let gk = k0 + kk;
            var v = 0.0;
            if (gi < p.m && gk < p.k) {
                v = a[p.a_off + map_row(gi, p.a_group, p.a_gstride, p.a_goff) * p.lda + gk];
            }
            a_tile[kk * bm + r] = v;
        }
        for (var e = tid; e < bn * BK; e = e + threads) {
            let c = e / BK;
            let kk = e % BK;
            let gn = col0 + c;
            let gk = k0 + kk;
            var v = 0.0;
            if (gn < p.n && gk < p.k) {
                v = w[p.w_off + gn * p.k + gk];
            }
            w_tile[kk * bn + c] = v;
        }
#endif
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk = kk + 1u) {
            var av: array<f32, RM>;
            var wv: array<f32, RN>;
            for (var i = 0u; i < RM; i = i + 1u) {
                av[i] = a_tile[kk * bm + lid.y + i * TM];
            }
            for (var j = 0u; j < RN; j = j + 1u) {
                wv[j] = w_tile[kk * bn + lid.x + j * TN];
            }
            for (var i = 0u; i < RM; i = i + 1u) {
                for (var j = 0u; j < RN; j = j + 1u) {
                    acc[i][j] = fma(av[i], wv[j], acc[i][j]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < RM; i = i + 1u) {
        let gi = row0 + lid.y + i * TM;
        if (gi >= p.m) {
            continue;
        }
        let orow = p.out_off + map_row(gi, p.o_group, p.o_gstride, p.o_goff) * p.ldo;
        for (var j = 0u; j < RN; j = j + 1u) {
            let gj = col0 + lid.x + j * TN;
            if (gj >= p.n) {
                continue;
            }
            var v = acc[i][j];
            if (p.bias_rows > 0u) {
                v = v + bias[p.bias_off + (gi % p.bias_rows) * p.n + gj];
            }
            v = activate(v, p.act);
            if (p.resid_mode == 1u) {
                v = out[orow + gj] + v;
            } else if (p.resid_mode == 2u) {
                v = resid[p.resid_off + gi * p.ldr + gj] + v;
            }
            out[orow + gj] = v;
        }
    }
}
