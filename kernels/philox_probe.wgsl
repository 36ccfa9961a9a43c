// Test probe: Philox words and normals for given keys and counters (tests/it/parity/ops.rs).
#include "philox.wgsl"

struct ProbeParams {
    count: u32,
    // nonzero: the counter words are taken as Philox output (tests the normal map on any word)
    raw: u32,
    _pad1: u32,
    _pad2: u32,
}

// per probe: key (2 words), counter (4 words), 2 words padding
@group(0) @binding(0) var<storage, read> probe_in: array<u32>;
@group(0) @binding(1) var<storage, read_write> probe_words: array<u32>;
@group(0) @binding(2) var<storage, read_write> probe_normals: array<f32>;
@group(0) @binding(3) var<uniform> probe: ProbeParams;

@compute @workgroup_size(64)
fn philox_probe(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= probe.count) {
        return;
    }
    let key = vec2<u32>(probe_in[i * 8u], probe_in[i * 8u + 1u]);
    let ctr = vec4<u32>(probe_in[i * 8u + 2u], probe_in[i * 8u + 3u], probe_in[i * 8u + 4u], probe_in[i * 8u + 5u]);
    var w = ctr;
    var z = philox_normals_of_words(ctr);
    if (probe.raw == 0u) {
        w = philox4x32_10(key, ctr);
        z = philox_normals4(key, ctr.x, ctr.y, vec2<u32>(ctr.z, ctr.w));
    }
    for (var j = 0u; j < 4u; j = j + 1u) {
        probe_words[i * 4u + j] = w[j];
        probe_normals[i * 4u + j] = z[j];
    }
}
