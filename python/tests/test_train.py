"""dmc.train from numpy arrays trains the model `dmc train --data FILE` trains from a file of the
same data, bit for bit; dmc.sample takes scenes as arrays; bad arrays raise naming themselves."""

import json
import threading
import time

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

import dmc

# a tiny network and a short run: the test is about equality, not quality
FLAGS = dict(arch="mlp", hidden=16, blocks=1, time_dim=8, train_steps=50, steps=300, batch_size=64, seed=7,
             threads=1)
CLI_FLAGS = ["--arch", "mlp", "--hidden", "16", "--blocks", "1", "--time-dim", "8", "--train-steps", "50",
             "--steps", "300", "--batch-size", "64", "--seed", "7", "--threads", "1"]


def three_modes(n=300, seed=0):
    """Three 2-D Gaussian modes, labels drawn at random (int64)."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 3, size=n)
    centres = np.array([[-3.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    x = (centres[labels] + 0.5 * rng.normal(size=(n, 2))).astype(np.float32)
    return x, labels


def model_parts(path):
    """A model file's tensors and its `dmc` metadata (JSON), the header's only metadata."""
    with safe_open(str(path), "np") as f:
        meta = f.metadata()
    assert set(meta) == {"dmc"}
    return load_file(str(path)), json.loads(meta["dmc"])


def assert_same_tensors(a, b):
    assert set(a) == set(b)
    for name in a:
        assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
        assert a[name].tobytes() == b[name].tobytes(), f"tensor {name} differs"


def assert_same_model(got, want, data_path):
    """Same tensors, bit for bit; the same metadata but for what differs by design: the wall time
    (`training.seconds`) and the data's path (`training.data`: null for arrays)."""
    (gt, gm), (wt, wm) = model_parts(got), model_parts(want)
    assert_same_tensors(gt, wt)
    g, w = gm.pop("training"), wm.pop("training")
    assert gm == wm
    assert g.pop("data") is None and w.pop("data") == str(data_path)
    assert g.pop("seconds") >= 0 and w.pop("seconds") >= 0
    assert g == w
    return g


def test_arrays_train_the_model_a_file_of_them_trains(cli, tmp_path, capfd):
    x, labels = three_modes()
    data = tmp_path / "three.safetensors"
    save_file({"x": x, "labels": labels}, str(data))

    run = dmc.train(x, labels, output=tmp_path / "arrays.safetensors", **FLAGS)
    err = capfd.readouterr().err
    assert "trained 300 steps in" in err and str(tmp_path / "arrays.safetensors") in err
    assert run["output"] == str(tmp_path / "arrays.safetensors") and run["steps"] == 300
    assert run["loss_csv"] == str(tmp_path / "arrays.loss.csv")
    assert run["model_hash"] == dmc.load(run["output"])["hash"]
    assert run["losses"].shape == (300,) and run["losses"].dtype == np.float64
    assert np.isclose(run["final_loss"], run["losses"][-100:].mean())

    from_file = dmc.train(data=data, output=tmp_path / "file.safetensors", **FLAGS)
    code, _, err = cli("train", "--data", data, *CLI_FLAGS, "-o", tmp_path / "cli.safetensors")
    assert code == 0, err

    training = assert_same_model(tmp_path / "arrays.safetensors", tmp_path / "file.safetensors", data)
    assert training["data_size"] == 300 and training["mode_counts"] == np.bincount(labels).tolist()
    assert_same_model(tmp_path / "arrays.safetensors", tmp_path / "cli.safetensors", data)
    assert run["losses"].tolist() == from_file["losses"].tolist()
    assert run["final_loss"] == from_file["final_loss"]
    csv = (tmp_path / "arrays.loss.csv").read_text()
    assert csv == (tmp_path / "file.loss.csv").read_text() == (tmp_path / "cli.loss.csv").read_text()

    # the comparison can fail: another seed, or the labels of two rows swapped, is another model
    t0 = model_parts(tmp_path / "arrays.safetensors")[0]
    other = dmc.train(x, labels, output=tmp_path / "seed8.safetensors", **{**FLAGS, "seed": 8})
    assert other["losses"].tolist() != run["losses"].tolist()
    swapped = labels.copy()
    i, j = np.flatnonzero(labels == 0)[0], np.flatnonzero(labels == 1)[0]
    swapped[[i, j]] = swapped[[j, i]]
    dmc.train(x, swapped, output=tmp_path / "swapped.safetensors", **FLAGS)
    w = model_parts(tmp_path / "swapped.safetensors")[0]
    assert any(t0[k].tobytes() != w[k].tobytes() for k in t0)


def test_any_integer_or_float_dtype_reads_as_the_file_does(tmp_path):
    """float64 / float16 x, int32 / uint8 / [N, 1] labels give the model that float32 x and
    int64 labels give (the values are the same); the data file holds float32 and int64."""
    x, labels = three_modes(n=240, seed=1)
    flags = {**FLAGS, "steps": 40}
    want = dmc.train(x, labels, output=tmp_path / "base.safetensors", **flags)
    for i, (xs, ls) in enumerate([(x.astype(np.float64), labels.astype(np.int32)),
                                  (x, labels.astype(np.uint8).reshape(-1, 1)),
                                  (x.tolist(), labels.tolist())]):
        got = dmc.train(xs, ls, output=tmp_path / f"v{i}.safetensors", **flags)
        assert got["losses"].tolist() == want["losses"].tolist(), i
        assert_same_tensors(model_parts(tmp_path / f"v{i}.safetensors")[0],
                            model_parts(tmp_path / "base.safetensors")[0])


def scene_data(n=200, seed=2):
    """D = 8 rows with context tokens [N, 5, 3] (some masked) and a global condition [N, 2]."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 3, size=n)
    x = (rng.normal(size=(n, 8)) + 2.0 * labels[:, None]).astype(np.float32)
    ctx = rng.normal(size=(n, 5, 3)).astype(np.float32)
    mask = rng.random(size=(n, 5)) < 0.8
    mask[:, 0] = True
    cond = rng.normal(size=(n, 2)).astype(np.float32)
    return x, labels, ctx, mask, cond


TRANSFORMER = dict(arch="transformer", tokens=4, width=16, heads=2, layers=1, time_dim=8, train_steps=40,
                   steps=30, batch_size=32, seed=3, threads=1, prediction="v")


def test_context_and_condition_arrays_train_and_sample_as_files_do(tmp_path):
    x, labels, ctx, mask, cond = scene_data()
    data = tmp_path / "scenes-data.safetensors"
    save_file({"x": x, "labels": labels, "ctx": ctx, "ctx_mask": mask, "cond": cond}, str(data))
    names = ["left", "straight", "right"]
    dmc.train(x, labels, ctx=ctx, ctx_mask=mask, cond=cond, label_names=names,
              output=tmp_path / "arrays.safetensors", **TRANSFORMER)
    dmc.train(data=data, output=tmp_path / "file.safetensors", **TRANSFORMER)
    ta, ma = model_parts(tmp_path / "arrays.safetensors")
    tf, mf = model_parts(tmp_path / "file.safetensors")
    assert_same_tensors(ta, tf)
    assert ma["arch"] == mf["arch"] and ma["arch"]["ctx_dim"] == 3 and ma["arch"]["cond_dim"] == 2
    # label names travel as the file's metadata would carry them (this file has none)
    assert ma["label_names"] == names and mf["label_names"] == ["mode 0", "mode 1", "mode 2"]

    # scenes: the first 2 rows' context and condition, as a file and as arrays
    scenes = tmp_path / "scenes.safetensors"
    save_file({"ctx": ctx[:2], "ctx_mask": mask[:2], "cond": cond[:2]}, str(scenes))
    flags = dict(model=tmp_path / "arrays.safetensors", mode="all", n=3, steps=6, seed=2, backend="cpu")
    want = dmc.sample(context=scenes, **flags)
    for got in (dmc.sample(ctx=ctx[:2], ctx_mask=mask[:2], cond=cond[:2], **flags),
                dmc.sample(context=load_file(str(scenes)), **flags),
                dmc.sample(ctx=ctx[:2].astype(np.float64), ctx_mask=mask[:2].astype(np.int64),
                           cond=cond[:2], **flags)):
        for key in ("samples", "modes", "scene"):
            assert got[key].tobytes() == want[key].tobytes(), key
    assert want["scene"].tolist() == [0] * 9 + [1] * 9
    # other scenes, other samples: the arrays are used
    other = dmc.sample(ctx=ctx[2:4], ctx_mask=mask[2:4], cond=cond[2:4], **flags)
    assert other["samples"].tobytes() != want["samples"].tobytes()


def test_scene_arrays_equal_the_scenes_file(models):
    """The conftest's transformer and scenes file (ctx and ctx_mask only)."""
    scenes = load_file(str(models["scenes"]))
    flags = dict(model=models["transformer"], mode="all", n=3, steps=6, seed=2, backend="cpu")
    want = dmc.sample(context=models["scenes"], **flags)
    got = dmc.sample(ctx=scenes["ctx"], ctx_mask=scenes["ctx_mask"], **flags)
    for key in ("samples", "modes", "scene"):
        assert got[key].tobytes() == want[key].tobytes(), key


X, LABELS = three_modes(n=60)
_, _, CTX, MASK, COND = scene_data(n=60)


def replaced(a, index, value):
    a = a.copy()
    a[index] = value
    return a


@pytest.mark.parametrize(
    "arrays, message",
    [
        (dict(x=X[:, 0], labels=LABELS), "tensor `x` has shape [60], expected [N, D]"),
        (dict(x=X, labels=LABELS[:59]), "x has 60 rows but labels has 59 entries"),
        (dict(x=X, labels=LABELS + 0.5), "tensor `labels` has a float dtype; labels must be integers"),
        (dict(x=X, labels=LABELS.astype(np.float32)), "tensor `labels` has a float dtype"),
        (dict(x=X, labels=LABELS.astype(str)), "labels: dtype <U21 is not a number type dmc reads"),
        (dict(x=X, labels=LABELS.reshape(6, 10)), "tensor `labels` has shape [6, 10], expected [N]"),
        (dict(x=X, labels=replaced(LABELS, 4, -1)), "label -1 at row 4 is out of range"),
        (dict(x=replaced(X, (7, 1), np.nan), labels=LABELS), "x has NaN at row 7, column 1"),
        (dict(x=[[1.0, 2.0], [3.0]], labels=[0, 1]), "x: not an array"),
        (dict(x=X), "labels [N] is missing"),
        (dict(labels=LABELS), "x [N, D] is missing"),
        (dict(x=X, labels=LABELS, ctx=CTX[:, 0]), "tensor `ctx` has shape [60, 3], expected [N, M, C]"),
        (dict(x=X, labels=LABELS, ctx=CTX[:50]), "x has 60 rows but ctx has 50"),
        (dict(x=X, labels=LABELS, ctx_mask=MASK), "ctx_mask is given without ctx"),
        (dict(x=X, labels=LABELS, ctx=CTX, ctx_mask=MASK[:, :4]),
         "tensor `ctx_mask` has shape [60, 4], expected [60, 5]"),
        (dict(x=X, labels=LABELS, cond=COND[:10]), "x has 60 rows but cond has 10"),
        (dict(x=X, labels=LABELS, label_names=["a", "b"]),
         f"label 2 at row {np.flatnonzero(LABELS == 2)[0]} is out of range 0..2"),
        (dict(x=X, labels=np.zeros(60, dtype=np.int64)), "need at least 2 modes, the data has k = 1"),
        (dict(x=X, labels=LABELS, dim=3), "x has D = 2 columns, expected D = 3"),
        # the data given twice, or not at all
        (dict(x=X, labels=LABELS, task="toy2d"), "give the training data once"),
        (dict(), "give the training data: x and labels arrays, data=FILE or task=NAME"),
    ],
)
def test_bad_training_arrays_raise_naming_the_array(tmp_path, arrays, message):
    with pytest.raises(dmc.DmcError) as e:
        dmc.train(output=tmp_path / "bad.safetensors", **{**FLAGS, "steps": 5, **arrays})
    assert message in str(e.value)
    assert not (tmp_path / "bad.safetensors").exists()


def test_train_flag_errors(tmp_path):
    with pytest.raises(TypeError, match="unexpected keyword argument 'json'"):
        dmc.train(X, LABELS, output=tmp_path / "bad.safetensors", json=True)
    with pytest.raises(dmc.DmcError, match="--output"):
        dmc.train(X, LABELS, **FLAGS)


SCENES = {"ctx": CTX[:2, :, :], "ctx_mask": MASK[:2]}


@pytest.mark.parametrize(
    "scenes, message",
    [
        (dict(ctx=CTX[0], ctx_mask=MASK[:2]), "context: tensor `ctx` has shape [5, 3], expected [S, M, C]"),
        (dict(ctx=CTX[:2]), "context: tensor `ctx_mask` [S, M] is missing"),
        (dict(ctx_mask=MASK[:2]), "context: ctx_mask is given without ctx"),
        (dict(ctx=CTX[:2], ctx_mask=MASK[:2, :4]),
         "context: tensor `ctx_mask` has shape [2, 4], expected [2, 5]"),
        (dict(ctx=replaced(CTX[:2], (1, 2, 0), np.inf), ctx_mask=MASK[:2]),
         "context: tensor `ctx` has a non-finite value at index 21"),
        (dict(context={**SCENES, "goal": CTX[:2]}),
         "context: unknown array `goal` (scenes hold ctx, ctx_mask and cond)"),
        (dict(context={**SCENES}, ctx=CTX[:2]), "give the scenes once"),
        (dict(context="scenes.safetensors", **SCENES), "give the scenes once"),
        (dict(ctx=CTX[:2].astype(np.complex64), ctx_mask=MASK[:2]),
         "ctx: dtype complex64 is not a number type"),
    ],
)
def test_bad_scene_arrays_raise_naming_the_array(models, scenes, message):
    with pytest.raises(dmc.DmcError) as e:
        dmc.sample(model=models["transformer"], mode="all", n=1, steps=2, backend="cpu", **scenes)
    assert message in str(e.value)


def test_scene_arrays_meet_the_models_checks_as_a_file_does(models, tmp_path):
    """4 context features against the model's ctx_dim 3: the same error from arrays and a file."""
    wide = {"ctx": np.zeros((2, 5, 4), dtype=np.float32), "ctx_mask": MASK[:2]}
    save_file(wide, str(tmp_path / "wide.safetensors"))
    flags = dict(model=models["transformer"], mode="all", n=1, steps=2, backend="cpu")
    with pytest.raises(dmc.DmcError) as from_file:
        dmc.sample(context=tmp_path / "wide.safetensors", **flags)
    with pytest.raises(dmc.DmcError) as from_arrays:
        dmc.sample(**wide, **flags)
    assert str(from_arrays.value) == str(from_file.value) and "3" in str(from_file.value)


@pytest.mark.parametrize("call", ["train", "eval"])
def test_train_and_eval_release_the_gil(tmp_path, call):
    """Another thread keeps running Python during the middle half of the call."""
    x, labels = three_modes(n=600)
    run = {
        "train": lambda: dmc.train(x, labels, output=tmp_path / "gil.safetensors",
                                   **{**FLAGS, "hidden": 32, "steps": 300, "batch_size": 128}),
        "eval": lambda: dmc.eval(task="toy2d", per_mode=300, steps=10, held_out=300, no_reference=True,
                                 backend="cpu", threads=1),
    }[call]
    ticks, done = [], threading.Event()

    def count():
        while not done.is_set():
            ticks.append(time.perf_counter())

    counter = threading.Thread(target=count)
    counter.start()
    try:
        t0 = time.perf_counter()
        run()
        t1 = time.perf_counter()
    finally:
        done.set()
        counter.join()
    lo, hi = t0 + 0.25 * (t1 - t0), t0 + 0.75 * (t1 - t0)
    assert sum(lo <= t <= hi for t in ticks) > 0, f"no Python ran during the middle of a {t1 - t0:.2f} s call"
