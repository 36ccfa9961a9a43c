"""Shared fixtures: the `dmc` binary the Python results are compared with, and small models."""

import os
import pathlib
import subprocess

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def dmc_bin():
    """The command line: $DMC_BIN, else the one `cargo test` or `cargo build` left, else built now."""
    if os.environ.get("DMC_BIN"):
        return os.environ["DMC_BIN"]
    for profile in ("debug", "release"):
        exe = ROOT / "target" / profile / "dmc"
        if exe.exists():
            return str(exe)
    subprocess.run(["cargo", "build", "--bin", "dmc"], cwd=ROOT, check=True)
    return str(ROOT / "target" / "debug" / "dmc")


@pytest.fixture(scope="session")
def cli(dmc_bin):
    """Run `dmc ARGS` and return (exit code, stdout, stderr)."""

    def run(*args, cwd=None):
        p = subprocess.run([dmc_bin, *map(str, args)], capture_output=True, text=True, cwd=cwd)
        return p.returncode, p.stdout, p.stderr

    return run


@pytest.fixture(scope="session")
def models(cli, tmp_path_factory):
    """Seeded random models: a conditional mlp (for cfg), a tiny mlp (for the 10^6 request) and a
    transformer with cross-attention over context, with a scenes file for it."""
    d = tmp_path_factory.mktemp("models")
    made = {
        "conditional": ["--arch", "mlp", "--dim", "2", "--hidden", "16", "--blocks", "1", "--labels", "3",
                        "--modes", "3", "--delta", "3"],
        "tiny": ["--arch", "mlp", "--dim", "2", "--hidden", "4", "--blocks", "1", "--time-dim", "4",
                 "--modes", "2", "--delta", "2"],
        "transformer": ["--arch", "transformer", "--dim", "8", "--tokens", "4", "--width", "16", "--heads",
                        "2", "--layers", "1", "--ctx-dim", "3", "--modes", "3", "--delta", "2",
                        "--train-steps", "50", "--prediction", "v"],
    }
    paths = {}
    for name, flags in made.items():
        path = d / f"{name}.safetensors"
        code, _, err = cli("init", *flags, "--seed", "3", "-o", path)
        assert code == 0, err
        paths[name] = path
    from safetensors.numpy import save_file

    rng = np.random.default_rng(0)
    mask = np.ones((2, 5), dtype=bool)
    mask[1, 3:] = False
    scenes = d / "scenes.safetensors"
    save_file({"ctx": rng.normal(size=(2, 5, 3)).astype(np.float32), "ctx_mask": mask}, str(scenes))
    paths["scenes"] = scenes
    return paths
