"""docs/guide.md's Python, walked on a data set this test writes (not a built-in task): the
data-file block and the block of "The same path from Python" run as written, at smaller sizes,
and do what the guide says."""

import pathlib
import re

import numpy as np
import pytest

GUIDE = pathlib.Path(__file__).resolve().parents[2] / "docs" / "guide.md"

# the guide's sizes, made small: (what the guide says, what the test runs)
SMALLER = [
    ("steps=4000", "steps=120"),
    ("hidden=256", "hidden=32"),
    ("batch_size=256", "batch_size=64"),
    ("per_mode=500", "per_mode=20"),
    ("n=100000", "n=30"),
    ('steps=50)', "steps=6)"),
]


def trajectories(n, seed):
    """Three modes of 20 planar points (D = 40): left, straight, right; 50/30/20% of the rows."""
    rng = np.random.default_rng(seed)
    labels = rng.choice(3, size=n, p=[0.3, 0.5, 0.2]).astype(np.int64)
    turn = np.array([0.08, 0.0, -0.08])[labels] * (1 + 0.3 * (rng.random(n) - 0.5))
    speed = 1 + 0.2 * (rng.random(n) - 0.5)
    heading = np.cumsum(np.repeat(turn[:, None], 20, axis=1), axis=1)
    xs = np.cumsum(speed[:, None] * np.cos(heading), axis=1)
    ys = np.cumsum(speed[:, None] * np.sin(heading), axis=1)
    x = np.stack([xs, ys], axis=-1).reshape(n, 40) + 0.02 * rng.standard_normal((n, 40))
    return x.astype(np.float32), labels


def blocks(section):
    text = GUIDE.read_text()
    part = text.split(section, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", part, re.S)


def smaller(code):
    for big, small in SMALLER:
        code = code.replace(big, small)
    return code


def test_the_guide_in_python(tmp_path, monkeypatch, capsys):
    dmc = pytest.importorskip("dmc")
    pytest.importorskip("safetensors")
    monkeypatch.chdir(tmp_path)
    x, labels = trajectories(9300, 0)
    scope = {"x": x, "labels": labels}
    # "The data file": train and test files from the arrays
    (data_block,) = blocks("## The data file")
    exec(compile(data_block, "docs/guide.md", "exec"), scope)
    assert (tmp_path / "train.safetensors").exists() and (tmp_path / "test.safetensors").exists()
    # "The same path from Python": prior, train from arrays, eval on the file, sample
    (code,) = blocks("## The same path from Python")
    assert "dmc.train(x[:9000], labels[:9000]" in code
    exec(compile(smaller(code), "docs/guide.md", "exec"), scope)
    printed = capsys.readouterr().out.split()
    assert float(printed[0]) == pytest.approx(1.017e-07, rel=1e-3), "the prior's Bayes error, as the guide shows"
    run, report, out = scope["run"], scope["report"], scope["out"]
    assert run["output"] == "model.safetensors" and len(run["losses"]) == 120
    m = report["metrics"]
    assert m["task"] == "data" and m["samples"] == 60
    assert 0.0 <= m["accuracy"] <= 1.0 and m["reference"]["accuracy"] > 0.95
    assert out["samples"].shape == (90, 40) and out["samples"].dtype == np.float32
    assert scope["left"].shape == (30, 20, 2)
    # "Sample: a large job": the merged output read from numpy (and PyTorch, where installed),
    # on the arrays dmc.sample returned, written as the CLI writes them
    from safetensors.numpy import save_file

    save_file({"samples": out["samples"], "modes": out["modes"], "scene": out["scene"]}, "merged.safetensors")
    numpy_block, torch_block = blocks("## Sample: a large job")
    exec(compile(numpy_block, "docs/guide.md", "exec"), scope)
    assert scope["left"].shape == (30, 20, 2) and scope["samples"].dtype == np.float32
    try:
        import torch  # noqa: F401
    except ImportError:
        torch = None
    if torch is not None:
        exec(compile(torch_block, "docs/guide.md", "exec"), scope)
        assert tuple(scope["t"].shape) == (90, 40)
    # the model took the arrays' D and modes
    from safetensors.numpy import load_file

    assert load_file("model.safetensors")["prior.means"].shape == (3, 40)
