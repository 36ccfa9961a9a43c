// The chain's first state x = start_shift mu_L + sigma_L z (Philox stream 0; start_shift = 1 at T) and the
// fused reverse move of src/process.rs `reverse_step`: x_s = a_x0 xhat0 + a_xt x_t + a_mu mu_L + noise
// sigma_L z (noise skipped when 0), with the optional xhat0 clamp (docs/method.md, "The reverse move"), after
// the optional conversion of a noise or velocity output to xhat0 = c_x x_t + c_mu mu_L + c_f sigma_L f
// (docs/method.md, "Prediction types"; src/process.rs `ToX0::apply`). One invocation per 4
// consecutive elements of a row (one Philox block, q = element / 4). Twin: ReverseParams (Rust).
#include "philox.wgsl"
#include "grid.wgsl"

struct ReverseParams {
    rows: u32,
    dim: u32,
    quads: u32,
    stream: u32,
    key: vec2<u32>,
    n0: vec2<u32>,
    // index of this move in the coefficient table [steps, 8] =
    // (a_x0, a_xt, a_mu, noise, c_x, c_mu, c_f, a_prev)
    step: u32,
    use_clip: u32,
    clip: f32,
    // number of prior components; sigmas follow the means [k, D] in the prior buffer
    k: u32,
    grid_x: u32,
    // 1: xhat is a network output to convert with (c_x, c_mu, c_f); 0: it is xhat0
    convert: u32,
    // 1: a multistep solver's move also reads the previous xhat0 (prev) and stores its own there
    multistep: u32,
    // the prior draw's fraction of mu_L (the chain's first step's m_t / mu_L; 1 at t = T)
    start_shift: f32,
}

const COEFFS: u32 = 8u;

@group(0) @binding(0) var<storage, read_write> x: array<f32>;
@group(0) @binding(1) var<storage, read> xhat: array<f32>;
@group(0) @binding(2) var<storage, read> modes: array<u32>;
@group(0) @binding(3) var<storage, read> prior: array<f32>;
@group(0) @binding(4) var<storage, read> coeffs: array<f32>;
@group(0) @binding(5) var<storage, read_write> prev: array<f32>;
@group(0) @binding(6) var<uniform> p: ReverseParams;

@compute @workgroup_size(64)
fn prior_draw(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = invocation_index(gid, p.grid_x);
    if (e >= p.rows * p.quads) {
        return;
    }
    let r = e / p.quads;
    let q = e % p.quads;
    let mode = modes[r];
    let sigma = prior[p.k * p.dim + mode];
    let z = philox_normals4(p.key, q, p.stream, philox_index(p.n0, r));
    for (var j = 0u; j < 4u; j = j + 1u) {
        let c = q * 4u + j;
        if (c < p.dim) {
            // exactly the mean when the chain starts at T, whatever the compiler contracts
            let mu = select(p.start_shift * prior[mode * p.dim + c], prior[mode * p.dim + c], p.start_shift == 1.0);
            x[r * p.dim + c] = mu + sigma * z[j];
        }
    }
}

@compute @workgroup_size(64)
fn reverse_step(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = invocation_index(gid, p.grid_x);
    if (e >= p.rows * p.quads) {
        return;
    }
    let r = e / p.quads;
    let q = e % p.quads;
    let mode = modes[r];
    let a_x0 = coeffs[p.step * COEFFS];
    let a_xt = coeffs[p.step * COEFFS + 1u];
    let a_mu = coeffs[p.step * COEFFS + 2u];
    let noise = coeffs[p.step * COEFFS + 3u];
    let a_prev = coeffs[p.step * COEFFS + 7u];
    let c_x = coeffs[p.step * COEFFS + 4u];
    let c_mu = coeffs[p.step * COEFFS + 5u];
    let sigma = prior[p.k * p.dim + mode];
    let c_f = coeffs[p.step * COEFFS + 6u] * sigma;
    let an = noise * sigma;
    var z = vec4<f32>(0.0);
    if (noise > 0.0) {
        z = philox_normals4(p.key, q, p.stream, philox_index(p.n0, r));
    }
    for (var j = 0u; j < 4u; j = j + 1u) {
        let c = q * 4u + j;
        if (c < p.dim) {
            let i = r * p.dim + c;
            var xh = xhat[i];
            if (p.convert != 0u) {
                xh = c_x * x[i] + c_mu * prior[mode * p.dim + c] + c_f * xh;
            }
            if (p.use_clip != 0u) {
                xh = clamp(xh, -p.clip, p.clip);
            }
            var mean = a_x0 * xh + a_xt * x[i] + a_mu * prior[mode * p.dim + c];
            if (p.multistep != 0u) {
                if (a_prev != 0.0) {
                    mean = mean + a_prev * prev[i];
                }
                prev[i] = xh;
            }
            var v = mean;
            if (noise > 0.0) {
                v = mean + an * z[j];
            }
            x[i] = v;
        }
    }
}
