// Multi-head attention for short sequences (docs/formats.md, "Model files"): softmax(q k^T / sqrt(dh) + mask)
// v per head, online softmax over key tiles held in workgroup memory. One workgroup per (sequence, head,
// block of QB queries). Masked keys are never multiplied (their K and V are replaced by zeros
// before use, so even non-finite values cannot leak); a query with no real key gets zeros.
// Self-attention reads q, k, v as column blocks of one fused projection; cross-attention reads a
// scene's precomputed k, v shared by every sequence (kv_seq_rows = 0). Twin: AttentionParams.

struct AttentionParams {
#include "attention_layout.wgsl"
    out_off: u32,
    out_ld: u32,
    grid_x: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// Tile shape from override constants (chosen per adapter, src/gpu/tune.rs): QB queries per
// workgroup, KT keys per tile, DHS the row stride of the workgroup arrays (a head width class:
// 32, 64, 128 or 256, at least dh). The arrays have fixed sizes, so QB * DHS, KT * DHS <= TILE
// and QB * KT <= SC. QB never changes a result (each query's arithmetic is its own); KT groups
// the online softmax, so it is fixed per head width class, never tuned.
override QB: u32 = 16u;
override KT: u32 = 16u;
override DHS: u32 = 64u;
const TILE: u32 = 1024u;
const SC: u32 = 512u;
const QB_MAX: u32 = 32u;
const KT_MAX: u32 = 16u;
const ATT_WG: u32 = 64u;
const NEG_BIG: f32 = -1e30;

#include "grid.wgsl"

@group(0) @binding(0) var<storage, read> qbuf: array<f32>;
@group(0) @binding(1) var<storage, read> kvbuf: array<f32>;
@group(0) @binding(2) var<storage, read> mask: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<uniform> p: AttentionParams;

var<workgroup> q_s: array<f32, TILE>;
var<workgroup> k_s: array<f32, TILE>;
var<workgroup> v_s: array<f32, TILE>;
var<workgroup> acc_s: array<f32, TILE>;
var<workgroup> sc_s: array<f32, SC>;
var<workgroup> valid_s: array<u32, KT_MAX>;
var<workgroup> m_s: array<f32, QB_MAX>;
var<workgroup> l_s: array<f32, QB_MAX>;
var<workgroup> alpha_s: array<f32, QB_MAX>;

@compute @workgroup_size(ATT_WG)
fn attention(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let qblocks = (p.lq + QB - 1u) / QB;
    let gid = workgroup_index(wg, p.grid_x);
    if (gid >= p.seqs * p.heads * qblocks) {
        return; // uniform over the workgroup
    }
    let lid = lid3.x;
    let qb = gid % qblocks;
    let h = (gid / qblocks) % p.heads;
    let b = gid / (qblocks * p.heads);
    let dh = p.dh;
    let hc = h * dh;
    let q0 = qb * QB;

    for (var e = lid; e < QB * dh; e = e + ATT_WG) {
        let qi = e / dh;
        let d = e % dh;
        let i = q0 + qi;
        var v = 0.0;
        if (i < p.lq) {
            v = qbuf[p.q_off + (b * p.lq + i) * p.q_ld + hc + d] * p.scale;
        }
        q_s[qi * DHS + d] = v;
        acc_s[qi * DHS + d] = 0.0;
    }
    if (lid < QB) {
        m_s[lid] = NEG_BIG;
        l_s[lid] = 0.0;
    }
    for (var k0 = 0u; k0 < p.lk; k0 = k0 + KT) {
        workgroupBarrier();
        if (lid < KT) {
            let j = k0 + lid;
            var real = j < p.lk;
            if (real && p.mask_mode == 1u) {
                real = mask[b * p.mask_seq_stride + j] != 0u;
            }
            valid_s[lid] = select(0u, 1u, real);
        }
        workgroupBarrier();
        for (var e = lid; e < KT * dh; e = e + ATT_WG) {
            let kj = e / dh;
            let d = e % dh;
            var kv = 0.0;
            var vv = 0.0;
            if (valid_s[kj] != 0u) {
                let row = (b * p.kv_seq_rows + k0 + kj) * p.kv_ld;
                kv = kvbuf[row + p.k_off + hc + d];
                vv = kvbuf[row + p.v_off + hc + d];
            }
            k_s[kj * DHS + d] = kv;
            v_s[kj * DHS + d] = vv;
        }
        workgroupBarrier();
        for (var e = lid; e < QB * KT; e = e + ATT_WG) {
            let qi = e / KT;
            let kj = e % KT;
            var s = NEG_BIG;
            if (valid_s[kj] != 0u) {
                s = 0.0;
                for (var d = 0u; d < dh; d = d + 1u) {
                    s = fma(q_s[qi * DHS + d], k_s[kj * DHS + d], s);
                }
            }
            sc_s[e] = s;
        }
        workgroupBarrier();
        if (lid < QB) {
            var tmax = NEG_BIG;
            for (var kj = 0u; kj < KT; kj = kj + 1u) {
                if (valid_s[kj] != 0u) {
                    tmax = max(tmax, sc_s[lid * KT + kj]);
                }
            }
            let m_old = m_s[lid];
            let m_new = max(m_old, tmax);
            let alpha = exp(m_old - m_new);
            var total = 0.0;
            for (var kj = 0u; kj < KT; kj = kj + 1u) {
                var pj = 0.0;
                if (valid_s[kj] != 0u) {
                    pj = exp(sc_s[lid * KT + kj] - m_new);
                }
                sc_s[lid * KT + kj] = pj;
                total = total + pj;
            }
            m_s[lid] = m_new;
            l_s[lid] = l_s[lid] * alpha + total;
            alpha_s[lid] = alpha;
        }
        workgroupBarrier();
        for (var e = lid; e < QB * dh; e = e + ATT_WG) {
            let qi = e / dh;
            let d = e % dh;
            var a = acc_s[qi * DHS + d] * alpha_s[qi];
            for (var kj = 0u; kj < KT; kj = kj + 1u) {
                a = fma(sc_s[qi * KT + kj], v_s[kj * DHS + d], a);
            }
            acc_s[qi * DHS + d] = a;
        }
    }
    workgroupBarrier();
    for (var e = lid; e < QB * dh; e = e + ATT_WG) {
        let qi = e / dh;
        let d = e % dh;
        let i = q0 + qi;
        if (i < p.lq) {
            let l = l_s[qi];
            var v = 0.0;
            if (l > 0.0) {
                v = acc_s[qi * DHS + d] / l;
            }
            out[p.out_off + (b * p.lq + i) * p.out_ld + hc + d] = v;
        }
    }
}
