// Row assembly: out[row(r)] (=|+=) table[t_off ..] + emb[e_off + idx[r] * width ..], with
// row(r) = r * out_stride + out_row_off. Gathers label embeddings (mlp base, docs/formats.md, "Model files")
// and writes the transformer's in-context time token `temb (+ label_emb[L])`. Twin: RowsParams (Rust).

struct RowsParams {
    rows: u32,
    width: u32,
    // nonzero: add table[t_off + c] (a per-step row shared by every r)
    use_table: u32,
    t_off: u32,
    // nonzero: add emb[e_off + idx[r] * width + c]
    use_emb: u32,
    e_off: u32,
    // nonzero: add to the existing output instead of overwriting it
    accumulate: u32,
    out_off: u32,
    out_stride: u32,
    out_row_off: u32,
    ldo: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<storage, read> table: array<f32>;
@group(0) @binding(1) var<storage, read> emb: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<uniform> p: RowsParams;

@compute @workgroup_size(64)
fn rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.y * nwg.x * 64u + gid.x;
    if (e >= p.rows * p.width) {
        return;
    }
    let r = e / p.width;
    let c = e % p.width;
    let o = p.out_off + (r * p.out_stride + p.out_row_off) * p.ldo + c;
    var v = 0.0;
    if (p.accumulate != 0u) {
        v = out[o];
    }
    if (p.use_table != 0u) {
        v = v + table[p.t_off + c];
    }
    if (p.use_emb != 0u) {
        v = v + emb[p.e_off + idx[r] * p.width + c];
    }
    out[o] = v;
}
