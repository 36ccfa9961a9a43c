//! Test-only: sha256 pins of every CPU forward and backward path (inference forward, recorded
//! forward and its VJP, the training forward and backward, sharded loss and gradients) on fixed
//! random networks, in f32 and f64, so that a change to how a walk is written that moves any bit
//! fails (docs/method.md, "Determinism": results are reproducible bit for bit).

use sha2::{Digest, Sha256};

use super::call::{Extra, Workspace};
use super::config::{ArchConfig, TransformerConfig};
use super::denoiser::Denoiser;
use super::grad::Grads;
use super::reference::{mlp_arch, randn, random_weights, tf_arch};
use super::scalar::Scalar;
use super::tape::{RowScenes, Tape, TrainExtra};
use crate::train::loss::{loss_grad_sharded, Shards};

/// A transformer with neither labels nor context (the paths those options skip).
fn plain_tf_arch() -> ArchConfig {
    ArchConfig::Transformer(TransformerConfig {
        dim: 12,
        tokens: 4,
        width: 8,
        heads: 4,
        layers: 3,
        ratio: 3,
        time_dim: 4,
        ctx_dim: None,
        ctx_layers: 0,
        cond_dim: None,
        labels: None,
    })
}

/// An mlp with neither a condition nor labels (the paths those options skip).
fn plain_mlp_arch() -> ArchConfig {
    ArchConfig::Mlp(crate::nn::MlpConfig {
        dim: 4,
        hidden: 16,
        blocks: 3,
        ratio: 2,
        time_dim: 8,
        cond_dim: None,
        labels: None,
    })
}

fn feed<F: Scalar>(h: &mut Sha256, v: &[F]) {
    for &x in v {
        h.update(x.to_f64().to_bits().to_le_bytes());
    }
}

fn conv<F: Scalar>(v: &[f64]) -> Vec<F> {
    v.iter().map(|&x| F::from_f64(x)).collect()
}

/// Feed the four paths' results for `F` into the four hashers.
fn paths<F: Scalar>(arch: &ArchConfig, seed: u64, hs: &mut [Sha256; 4]) {
    let net = Denoiser::<F>::new(arch, &random_weights(arch, seed)).unwrap();
    let (d, rows, m) = (arch.dim(), 37, 5);
    let cd = arch.cond_dim().unwrap_or(0);
    let x: Vec<F> = conv(&randn(seed, 1, rows * d));
    let cond: Vec<F> = conv(&randn(seed, 2, rows * cd));
    let labels: Vec<u32> =
        arch.labels().map_or(Vec::new(), |k| (0..rows as u32).map(|r| r % (k as u32 + 1)).collect());
    let labels = arch.labels().map(|_| &labels[..]);
    let cond = arch.cond_dim().map(|_| &cond[..]);
    let c = arch.ctx_dim().unwrap_or(0);
    let ctx: Vec<F> = conv(&randn(seed, 3, rows * m * c));
    // row 2 has no real token, the others a varying few
    let mask: Vec<bool> = (0..rows * m).map(|i| i / m != 2 && (i * 7 + i / m) % 3 != 0).collect();
    let scene = arch.ctx_dim().map(|_| net.encode_context(&ctx[..m * c], &mask[..m], m).unwrap());
    let ex = Extra { cond, labels, ctx: scene.as_ref() };
    let table = net.step_table(123);

    let mut out = vec![F::zero(); rows * d];
    net.forward(&x, rows, &table, &ex, &mut Workspace::new(), &mut out);
    feed(&mut hs[0], &out);
    if let Some(s) = &scene {
        feed(&mut hs[0], &s.encoded);
    }

    let mut tape = Tape::new();
    let mut taped = vec![F::zero(); rows * d];
    net.forward_tape(&x, rows, &table, &ex, &mut tape, &mut taped);
    assert_eq!(taped, out, "the recorded forward computes the plain forward's bits");
    let d_out: Vec<F> = conv(&randn(seed, 4, rows * d));
    let mut d_x = vec![F::zero(); rows * d];
    net.vjp_tape(&mut tape, &d_out, &mut d_x);
    feed(&mut hs[1], &d_x);

    let ts: Vec<usize> = (0..rows).map(|r| 1 + (r * 389) % 1000).collect();
    let tex = TrainExtra {
        cond,
        labels,
        scenes: arch.ctx_dim().map(|_| RowScenes { ctx: &ctx, mask: &mask, tokens: m }),
    };
    net.forward_train(&x, rows, &ts, &tex, &mut tape, &mut out);
    feed(&mut hs[2], &out);
    let mut grads = Grads::new(&net);
    net.backward(&mut tape, &d_out, &mut grads, Some(&mut d_x));
    feed(&mut hs[2], &d_x);
    for (_, g) in grads.params() {
        feed(&mut hs[2], g);
    }

    let x0: Vec<F> = conv(&randn(seed, 5, rows * d));
    let mut shards = Shards::new(&net, 3);
    grads.zero();
    let loss = loss_grad_sharded(&net, &x, &x0, rows, &ts, &tex, &mut shards, &mut grads);
    hs[3].update(loss.to_bits().to_le_bytes());
    for (_, g) in grads.params() {
        feed(&mut hs[3], g);
    }
}

/// `[forward, forward_tape + vjp_tape, forward_train + backward, loss_grad_sharded]`, f32 then f64.
fn pins(arch: &ArchConfig, seed: u64) -> [String; 4] {
    let mut hs: [Sha256; 4] = Default::default();
    paths::<f32>(arch, seed, &mut hs);
    paths::<f64>(arch, seed, &mut hs);
    hs.map(|h| h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[test]
fn cpu_paths_keep_their_bits() {
    // The conditional mlp's pins moved once, when the mlp was written over the op interface: its
    // input is now `in_proj(x) + (in_proj.bias + temb) + base` with `base = cond_proj(c) +
    // label_emb[L]` formed first (once per chunk on the GPU), where the CPU used to add the
    // condition's product last. The plain mlp's pins (added before that change, on the code
    // before it) did not move.
    let want: [(&str, ArchConfig, [&str; 4]); 4] = [
        (
            "mlp",
            mlp_arch(),
            [
                "1f350c2b98a70f85af0128ce082cd767002c5fb399f500112795f8f3f86718ce",
                "664311d5354b3d649578bd47507c3f99e5c4f02bde435800f2957da329e94b49",
                "a9f61bdb387fd1ad7c74a8949c37fc6674bb78810c8c86503178732e9f7a0a9d",
                "bbbde7e453a2aa32ed6d4f1bdad8b27baa148f976ecb3d92f95473eccb1942cf",
            ],
        ),
        (
            "transformer with context",
            tf_arch(),
            [
                "4ef469903f55245fe3b4293e0ab3a3966325be92458475acd428334c22715858",
                "44168363da38a99a907d36b32a6e1c5631a5547bc9d57960b5f4497fb16201d5",
                "41e83fd185e2079f0f3c18ac8297735b826b5da7efa405ad6e0afc3add6d01d1",
                "cfc96b9f50fabfcfa02ac7b1af46a585d3d4c63793548d2ced579f4b505159d2",
            ],
        ),
        (
            "transformer without context",
            plain_tf_arch(),
            [
                "b7894dccebd55d49b1f748c9463bbea21e2b1eff5ac7a6a65ea7a21067884e88",
                "4a086667274046ff4f485f81e169f123e4db95903ee4d232b411c86600f20c96",
                "a27d0cb69a5e8b8204ae14c17067a61291ffabe2cbe8813473495fc7573db18d",
                "022a9380790bc6eea6570ab8d1abe84c148f88a9a3e800ee27e20033ce576b12",
            ],
        ),
        (
            "mlp without condition or labels",
            plain_mlp_arch(),
            [
                "2e0e35072e2ecb5af6634bb5fa84a3710f1647a6da45d997efce64e0f75d2cbf",
                "4953e1c8b063568e82edd06bf73eeaa81a02ce303214b03f2c46d6a8add527dc",
                "feb247cf86e6f02358d6c9ff7a627fbf498ecd5447d5825167013fb94fa231cd",
                "4fff3bb76bbd6c2012bd88391a458bb51e1304fbec3e0671ab953bd957fed9d4",
            ],
        ),
    ];
    let got: Vec<[String; 4]> =
        want.iter().enumerate().map(|(i, (_, a, _))| pins(a, 40 + i as u64)).collect();
    for ((name, _, _), got) in want.iter().zip(&got) {
        eprintln!("{name}: {got:?}");
    }
    for ((name, _, want), got) in want.iter().zip(&got) {
        for (k, (g, w)) in got.iter().zip(want).enumerate() {
            assert_eq!(g, w, "{name}: path {k} ([forward, vjp, train, sharded]) changed bits");
        }
    }
}
