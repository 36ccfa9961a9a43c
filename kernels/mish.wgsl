// Mish, shared by group_norm.wgsl and channels.wgsl: mish(x) = x tanh(ln(1 + e^x)), evaluated as
// x n / (n + 2) with n = e^x (e^x + 2), the identity above 20 (PyTorch's softplus threshold), and its
// derivative t + x (1 - t^2) sigmoid(x) with t = tanh(ln(1 + e^x)).

fn mish(v: f32) -> f32 {
    if (v > 20.0) {
        return v;
    }
    let e = exp(v);
    let n = e * (e + 2.0);
    return v * n / (n + 2.0);
}

fn mish_grad(v: f32) -> f32 {
    if (v > 20.0) {
        return 1.0;
    }
    let e = exp(v);
    let n = e * (e + 2.0);
    let t = n / (n + 2.0);
    return t + v * (1.0 - t * t) * e / (1.0 + e);
}
