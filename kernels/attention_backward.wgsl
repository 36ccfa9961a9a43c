// Backward of multi-head attention (docs/formats.md, "Model files") for the vector-Jacobian product of
// guidance. With P = softmax(S + mask), S = scale q k^T, A = P v and the output gradient dA:
// dS = P (dA v^T - D), D_i = sum_j P_ij (dA_i . v_j) = dA_i . A_i, dq = scale dS k,
// dk = scale dS^T q, dv = P^T dA. Masked keys and queries with no real key have P = 0 and get no
// gradient (masked keys are never read, so garbage there cannot leak).
// `attn_bwd_q`: one invocation per (sequence, head, query): dq, and the row statistics
// (log-sum-exp, D) into `stats`. `attn_bwd_kv` (after it, self-attention only): one invocation
// per (sequence, head, key): dk and dv. Layouts as attention.wgsl; the gradients go to `grad` at
// their own offsets and row strides. Twin: AttnBwdParams (Rust).

struct AttnBwdParams {
#include "attention_layout.wgsl"
    do_off: u32,
    do_ld: u32,
    dq_off: u32,
    dq_ld: u32,
    dk_off: u32,
    dv_off: u32,
    dkv_ld: u32,
    stats_off: u32,
    grid_x: u32,
    _pad0: u32,
}

const NEG_BIG: f32 = -1e30;

#include "grid.wgsl"

@group(0) @binding(0) var<storage, read> qbuf: array<f32>;
@group(0) @binding(1) var<storage, read> kvbuf: array<f32>;
@group(0) @binding(2) var<storage, read> mask: array<u32>;
@group(0) @binding(3) var<storage, read> dout: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad: array<f32>;
@group(0) @binding(5) var<storage, read_write> stats: array<f32>;
@group(0) @binding(6) var<uniform> p: AttnBwdParams;

fn key_real(b: u32, j: u32) -> bool {
    if (p.mask_mode == 1u) {
        return mask[b * p.mask_seq_stride + j] != 0u;
    }
    return true;
}

fn q_dot_k(qo: u32, ko: u32) -> f32 {
    var s = 0.0;
    for (var d = 0u; d < p.dh; d = d + 1u) {
        s = fma(qbuf[qo + d], kvbuf[ko + d], s);
    }
    return s * p.scale;
}

fn do_dot_v(go: u32, vo: u32) -> f32 {
    var s = 0.0;
    for (var d = 0u; d < p.dh; d = d + 1u) {
        s = fma(dout[go + d], kvbuf[vo + d], s);
    }
    return s;
}

@compute @workgroup_size(64)
fn attn_bwd_q(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = invocation_index(gid, p.grid_x);
    if (e >= p.seqs * p.heads * p.lq) {
        return;
    }
    let i = e % p.lq;
    let h = (e / p.lq) % p.heads;
    let b = e / (p.lq * p.heads);
    let hc = h * p.dh;
    let qo = p.q_off + (b * p.lq + i) * p.q_ld + hc;
    let go = p.do_off + (b * p.lq + i) * p.do_ld + hc;
    let dqo = p.dq_off + (b * p.lq + i) * p.dq_ld + hc;
    for (var d = 0u; d < p.dh; d = d + 1u) {
        grad[dqo + d] = 0.0;
    }
    var m = NEG_BIG;
    var any = false;
    for (var j = 0u; j < p.lk; j = j + 1u) {
        if (key_real(b, j)) {
            let kr = (b * p.kv_seq_rows + j) * p.kv_ld + hc;
            m = max(m, q_dot_k(qo, p.k_off + kr));
            any = true;
        }
    }
    if (!any) {
        stats[p.stats_off + 2u * e] = NEG_BIG;
        stats[p.stats_off + 2u * e + 1u] = 0.0;
        return;
    }
    var l = 0.0;
    var dd = 0.0;
    for (var j = 0u; j < p.lk; j = j + 1u) {
        if (key_real(b, j)) {
            let kr = (b * p.kv_seq_rows + j) * p.kv_ld + hc;
            let w = exp(q_dot_k(qo, p.k_off + kr) - m);
            l = l + w;
            dd = dd + w * do_dot_v(go, p.v_off + kr);
        }
    }
    let dsum = dd / l;
    for (var j = 0u; j < p.lk; j = j + 1u) {
        if (key_real(b, j)) {
            let kr = (b * p.kv_seq_rows + j) * p.kv_ld + hc;
            let pj = exp(q_dot_k(qo, p.k_off + kr) - m) / l;
            let c = pj * (do_dot_v(go, p.v_off + kr) - dsum) * p.scale;
            for (var d = 0u; d < p.dh; d = d + 1u) {
                grad[dqo + d] = fma(c, kvbuf[p.k_off + kr + d], grad[dqo + d]);
            }
        }
    }
    stats[p.stats_off + 2u * e] = m + log(l);
    stats[p.stats_off + 2u * e + 1u] = dsum;
}

@compute @workgroup_size(64)
fn attn_bwd_kv(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = invocation_index(gid, p.grid_x);
    if (e >= p.seqs * p.heads * p.lk) {
        return;
    }
    let j = e % p.lk;
    let h = (e / p.lk) % p.heads;
    let b = e / (p.lk * p.heads);
    let hc = h * p.dh;
    let kr = (b * p.kv_seq_rows + j) * p.kv_ld + hc;
    let gr = (b * p.kv_seq_rows + j) * p.dkv_ld + hc;
    let dko = p.dk_off + gr;
    let dvo = p.dv_off + gr;
    for (var d = 0u; d < p.dh; d = d + 1u) {
        grad[dko + d] = 0.0;
        grad[dvo + d] = 0.0;
    }
    if (!key_real(b, j)) {
        return;
    }
    for (var i = 0u; i < p.lq; i = i + 1u) {
        let si = p.stats_off + 2u * ((b * p.heads + h) * p.lq + i);
        let lse = stats[si];
        if (lse <= NEG_BIG) {
            continue;
        }
        let qo = p.q_off + (b * p.lq + i) * p.q_ld + hc;
        let go = p.do_off + (b * p.lq + i) * p.do_ld + hc;
        let pij = exp(q_dot_k(qo, p.k_off + kr) - lse);
        let ds = pij * (do_dot_v(go, p.v_off + kr) - stats[si + 1u]) * p.scale;
        for (var d = 0u; d < p.dh; d = d + 1u) {
            grad[dvo + d] = fma(pij, dout[go + d], grad[dvo + d]);
            grad[dko + d] = fma(ds, qbuf[qo + d], grad[dko + d]);
        }
    }
}
