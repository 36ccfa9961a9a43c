// Philox4x32-10, the word -> uniform map and Box–Muller of docs/method.md, "Determinism", in f32 with care so
// the normals agree with the f64 CPU twin (src/rng.rs) to about 1e-6 everywhere, tails included.
// Included by the kernels that draw noise (see src/gpu/shaders.rs).

const PHILOX_M0: u32 = 0xD2511F53u;
const PHILOX_M1: u32 = 0xCD9E8D57u;
const PHILOX_W0: u32 = 0x9E3779B9u;
const PHILOX_W1: u32 = 0xBB67AE85u;

// High word of the 64-bit product a*b, from 16-bit halves (WGSL has no 32x32->64 multiply).
fn mulhi(a: u32, b: u32) -> u32 {
    let al = a & 0xffffu;
    let ah = a >> 16u;
    let bl = b & 0xffffu;
    let bh = b >> 16u;
    let ll = al * bl;
    let lh = al * bh;
    let hl = ah * bl;
    let hh = ah * bh;
    // every partial sum stays below 2^32: carries of the middle column
    let mid = (ll >> 16u) + (lh & 0xffffu) + (hl & 0xffffu);
    return hh + (lh >> 16u) + (hl >> 16u) + (mid >> 16u);
}

fn philox4x32_10(key: vec2<u32>, ctr: vec4<u32>) -> vec4<u32> {
    var c = ctr;
    var k = key;
    for (var round = 0u; round < 10u; round = round + 1u) {
        if (round > 0u) {
            k = k + vec2<u32>(PHILOX_W0, PHILOX_W1);
        }
        let hi0 = mulhi(PHILOX_M0, c.x);
        let lo0 = PHILOX_M0 * c.x;
        let hi1 = mulhi(PHILOX_M1, c.z);
        let lo1 = PHILOX_M1 * c.z;
        c = vec4<u32>(hi1 ^ c.y ^ k.x, lo1, hi0 ^ c.w ^ k.y, lo0);
    }
    return c;
}

// 2 atanh(s) = 2 (s + s^3/3 + ... + s^21/21), accurate to f32 rounding for |s| <= 1/3.
fn philox_two_atanh(s: f32) -> f32 {
    let s2 = s * s;
    var p = 1.0 / 21.0;
    p = p * s2 + 1.0 / 19.0;
    p = p * s2 + 1.0 / 17.0;
    p = p * s2 + 1.0 / 15.0;
    p = p * s2 + 1.0 / 13.0;
    p = p * s2 + 1.0 / 11.0;
    p = p * s2 + 1.0 / 9.0;
    p = p * s2 + 1.0 / 7.0;
    p = p * s2 + 1.0 / 5.0;
    p = p * s2 + 1.0 / 3.0;
    p = p * s2 + 1.0;
    return 2.0 * s * p;
}

// ln(u) for u = ((x >> 8) + 0.5) / 2^24 without the builtin log (whose accuracy varies by device):
// near 1 through the exact complement 1 - u and log1p, elsewhere exponent + mantissa series.
fn philox_ln_uniform(x: u32) -> f32 {
    let m = x >> 8u;
    if (m >= 0x800000u) {
        let v = (f32(0xffffffu - m) + 0.5) * (1.0 / 16777216.0); // 1 - u, exact
        return -philox_two_atanh(v / (2.0 - v)); // ln(1 - v) = -2 atanh(v / (2 - v))
    }
    let u = (f32(m) + 0.5) * (1.0 / 16777216.0); // exact for m < 2^23
    let bits = bitcast<u32>(u);
    var e = i32(bits >> 23u) - 127;
    var f = bitcast<f32>((bits & 0x7fffffu) | 0x3f800000u);
    if (f > 1.4142135) {
        f = f * 0.5;
        e = e + 1;
    }
    let lnf = philox_two_atanh((f - 1.0) / (f + 1.0));
    let fe = f32(e);
    // ln 2 split so that fe * hi is exact
    return fe * 0.693145751953125 + (fe * 1.4286068203094172e-6 + lnf);
}

// (cos, sin) of 2 pi u for u = ((x >> 8) + 0.5) / 2^24: exact reduction on the integer to an
// angle in (0, pi/4], Taylor polynomials there, then the quadrant symmetries.
fn philox_cos_sin_turn(x: u32) -> vec2<f32> {
    let m = x >> 8u;
    let quad = m >> 22u;
    var rem = m & 0x3fffffu;
    let flip = rem >= 0x200000u;
    if (flip) {
        rem = 0x3fffffu - rem; // 1/4 turn minus the angle, exactly
    }
    let a = (f32(rem) + 0.5) * (6.283185307179586 / 16777216.0);
    let a2 = a * a;
    let s = a * (1.0 + a2 * (-1.0 / 6.0 + a2 * (1.0 / 120.0 + a2 * (-1.0 / 5040.0 + a2 * (1.0 / 362880.0
        + a2 * (-1.0 / 39916800.0))))));
    let c = 1.0 + a2 * (-0.5 + a2 * (1.0 / 24.0 + a2 * (-1.0 / 720.0 + a2 * (1.0 / 40320.0
        + a2 * (-1.0 / 3628800.0 + a2 * (1.0 / 479001600.0))))));
    var cs = vec2<f32>(c, s);
    if (flip) {
        cs = vec2<f32>(s, c);
    }
    switch quad {
        case 1u: {
            cs = vec2<f32>(-cs.y, cs.x);
        }
        case 2u: {
            cs = -cs;
        }
        case 3u: {
            cs = vec2<f32>(cs.y, -cs.x);
        }
        default: {}
    }
    return cs;
}

// r = sqrt(-2 ln u0), with one Newton step so the result does not depend on the device's sqrt.
fn philox_radius(x: u32) -> f32 {
    let y = -2.0 * philox_ln_uniform(x);
    let r = sqrt(y);
    return r + fma(-r, r, y) / (2.0 * r);
}

// Normals 4q..4q+3 of trajectory n (as [lo, hi]) in `stream` (docs/method.md, "Determinism").
fn philox_normals4(key: vec2<u32>, q: u32, stream: u32, n: vec2<u32>) -> vec4<f32> {
    return philox_normals_of_words(philox4x32_10(key, vec4<u32>(q, stream, n.x, n.y)));
}

// Box–Muller of one Philox block: (w0, w1) -> normals 0, 1 and (w2, w3) -> normals 2, 3.
fn philox_normals_of_words(w: vec4<u32>) -> vec4<f32> {
    let r0 = philox_radius(w.x);
    let r1 = philox_radius(w.z);
    let cs0 = philox_cos_sin_turn(w.y);
    let cs1 = philox_cos_sin_turn(w.w);
    return vec4<f32>(r0 * cs0.x, r0 * cs0.y, r1 * cs1.x, r1 * cs1.y);
}

// 64-bit n0 + r as [lo, hi].
fn philox_index(n0: vec2<u32>, r: u32) -> vec2<u32> {
    let lo = n0.x + r;
    return vec2<u32>(lo, n0.y + select(0u, 1u, lo < r));
}
