"""dmc.load, dmc.prior, dmc.schedule and dmc.eval return the command line's objects as plain dicts."""

import json
import re

import numpy as np
import pytest

import dmc


def cli_json(cli, *args):
    code, out, err = cli(*args, "--json")
    assert code == 0, err
    return json.loads(out.splitlines()[-1])


def test_prior_and_schedule_equal_the_cli_json(cli):
    assert dmc.prior(modes=4, dim=2, delta=3, sigma_rule="disjoint") == cli_json(
        cli, "prior", "--modes", "4", "--dim", "2", "--delta", "3", "--sigma-rule", "disjoint"
    )
    got = dmc.schedule(train_steps=100, steps=10, spacing="leading", schedule="cosine")
    assert got == cli_json(cli, "schedule", "--train-steps", "100", "--steps", "10", "--spacing", "leading",
                           "--schedule", "cosine")
    assert got["timesteps"] == sorted(got["timesteps"], reverse=True) and len(got["betas"]) == 100
    revert = dmc.schedule(train_steps=100, shift_schedule="revert")
    assert revert == cli_json(cli, "schedule", "--train-steps", "100", "--shift-schedule", "revert")
    assert revert["shift"] == "revert" and max(revert["shift_fraction"]) <= 1.0 + 1e-15


def test_prior_errors_raise():
    with pytest.raises(dmc.DmcError, match="--dim"):
        dmc.prior(modes=4)
    with pytest.raises(dmc.DmcError, match="invalid value 'round' for '--embedding"):
        dmc.prior(modes=3, dim=2, embedding="round")


def test_load_describes_the_model(models):
    m = dmc.load()
    assert m["name"] == "<embedded toy2d>" and m["hash"].startswith("sha256:")
    assert m["dim"] == 2 and m["modes"] == 4 and m["task"] == "toy2d" and m["prediction"] == "v"
    assert np.asarray(m["prior"]["means"]).shape == (4, 2)
    assert np.isclose(sum(m["prior"]["weights"]), 1.0, atol=1e-6)
    assert m["config"]["kind"] == "mlp" and m["metadata"]["arch"] == m["config"]
    t = dmc.load(models["transformer"])
    assert t["config"]["kind"] == "transformer" and t["config"]["ctx_dim"] == 3
    assert t["normalizer"]["kind"] == "identity" and t["normalizer"]["scale"] == [1.0] * 8
    with pytest.raises(dmc.DmcError, match="nothing-here"):
        dmc.load("nothing-here.safetensors")


def test_eval_equals_the_cli_json(cli):
    flags = dict(task="toy2d", per_mode=30, steps=5, held_out=200, no_reference=True, backend="cpu")
    got = dmc.eval(**flags)
    want = cli_json(cli, "eval", "--task", "toy2d", "--per-mode", "30", "--steps", "5", "--held-out", "200",
                    "--no-reference", "--backend", "cpu")
    for timing in ("seconds", "seconds_per_trajectory"):
        got.pop(timing), want.pop(timing)
    assert got == want
    assert got["options"]["method"] == "coupled" and got["network_evaluations"]["forward_rows"] == 4 * 30 * 5


def test_the_module_documents_itself():
    for f in (dmc.load, dmc.sample, dmc.prior, dmc.schedule, dmc.eval, dmc.train):
        assert f.__doc__ and len(f.__doc__) > 80, f
    assert re.fullmatch(r"\d+\.\d+\.\d+", dmc.__version__)


def test_the_train_stub_names_every_flag_of_dmc_train(cli):
    """dmc.pyi's train() takes every flag `dmc train --help` lists (`--labels` as label_embedding;
    --json has no meaning in Python) and the data arrays, nothing else."""
    import ast
    import pathlib

    code, out, err = cli("train", "--help")
    assert code == 0, err
    flags = {f.replace("-", "_") for f in re.findall(r"^\s+(?:-\w, )?--([a-z0-9-]+)", out, re.M)}
    flags -= {"help", "version", "json", "labels"}
    stub = ast.parse((pathlib.Path(__file__).resolve().parents[1] / "dmc.pyi").read_text())
    train = next(f for f in stub.body if isinstance(f, ast.FunctionDef) and f.name == "train")
    names = {a.arg for a in train.args.args + train.args.kwonlyargs}
    assert names - flags == {"x", "labels", "ctx", "ctx_mask", "cond", "label_names", "label_embedding"}
    assert flags - names == set()
