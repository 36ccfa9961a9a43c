//! The unet1d from the command line (docs/guide.md, `--arch unet1d`): `dmc init` writes exactly
//! its tensors, a bad horizon is a usage error, and a tiny maze model trains, samples (coupled,
//! classifier guidance, inpainting) and evaluates end to end.

use dmc::model::ModelFile;
use dmc::nn::ArchConfig;

use crate::common::cli::{dmc, ok};

#[test]
fn init_writes_a_unet1d_and_refuses_bad_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    ok(
        &[
            "init",
            "--arch",
            "unet1d",
            "--dim",
            "48",
            "--channels",
            "6",
            "--block-channels",
            "8,16",
            "--modes",
            "2",
            "-o",
            "u.safetensors",
        ],
        p,
    );
    let m = ModelFile::load(p.join("u.safetensors")).unwrap().model;
    let ArchConfig::Unet1d(c) = &m.meta.arch else { panic!("{:?}", m.meta.arch) };
    assert_eq!((c.horizon, c.channels, c.layers_per_block, c.norm_num_groups), (8, 6, 1, 8));
    let mut names: Vec<&String> = m.weights.keys().collect();
    names.sort();
    let mut want: Vec<String> = m.meta.arch.expected_tensors().into_iter().map(|(n, _)| n).collect();
    want.sort();
    assert_eq!(names.into_iter().cloned().collect::<Vec<_>>(), want);
    // a horizon of 7 cannot be halved; an mlp flag is not a unet1d's
    for (args, msg) in [
        (&["--dim", "42", "--channels", "6", "--block-channels", "8,16"][..], "multiple of 2^(levels - 1)"),
        (&["--dim", "48", "--channels", "5"][..], "must divide"),
        (&["--dim", "48", "--channels", "6", "--hidden", "8"][..], "--hidden is not an option"),
        (&["--dim", "48", "--channels", "6", "--block-channels", "12,16"][..], "12"),
    ] {
        let a = [&["init", "--arch", "unet1d", "--modes", "2", "-o", "v.safetensors"][..], args].concat();
        let (code, _, err) = dmc(&a, p);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(msg) && err.trim().lines().count() == 1, "{args:?}: {err}");
    }
}

#[test]
fn a_tiny_maze_unet1d_trains_and_samples() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path();
    ok(
        &[
            "train",
            "--task",
            "maze",
            "--arch",
            "unet1d",
            "--block-channels",
            "8,16",
            "--horizon",
            "8",
            "-n",
            "64",
            "--steps",
            "4",
            "--batch-size",
            "8",
            "-o",
            "m.safetensors",
        ],
        p,
    );
    let m = ModelFile::load(p.join("m.safetensors")).unwrap().model;
    let ArchConfig::Unet1d(c) = &m.meta.arch else { panic!("{:?}", m.meta.arch) };
    // a maze step is 6 numbers; the start and goal are its global condition
    assert_eq!((c.horizon, c.channels, c.cond_dim), (8, 6, Some(4)));
    ok(&["data", "--task", "maze", "--horizon", "8", "-n", "2", "-o", "starts.safetensors"], p);
    for extra in [&[][..], &["--method", "cg", "--guidance-scale", "0.5"], &["--inpaint"]] {
        let a = [
            &[
                "sample",
                "--model",
                "m.safetensors",
                "--context",
                "starts.safetensors",
                "-n",
                "3",
                "--steps",
                "4",
            ][..],
            &["--backend", "cpu", "-o", "s.safetensors"],
            extra,
        ]
        .concat();
        ok(&a, p);
    }
    let (code, _, err) = dmc(
        &[
            "sample",
            "--model",
            "m.safetensors",
            "--context",
            "starts.safetensors",
            "-n",
            "3",
            "--precision",
            "bf16",
        ],
        p,
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("unet1d"), "{err}");
}
