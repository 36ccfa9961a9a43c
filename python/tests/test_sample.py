"""dmc.sample gives the command line's bits, raises the command line's errors, and releases the
GIL while it samples."""

import threading
import time

import numpy as np
import pytest
from safetensors.numpy import load_file

import dmc


def cli_sample(cli, tmp_path, *flags):
    out = tmp_path / "cli.safetensors"
    code, _, err = cli("sample", *flags, "--backend", "cpu", "-o", out)
    assert code == 0, err
    return load_file(str(out))


def assert_same_bits(got, want):
    assert set(got) == {"samples", "modes", "scene"}
    for key in ("samples", "modes", "scene"):
        assert got[key].dtype == want[key].dtype, key
        assert got[key].shape == want[key].shape, key
        assert got[key].tobytes() == want[key].tobytes(), f"{key} differs from the CLI's"


@pytest.mark.parametrize(
    "kwargs, flags",
    [
        # coupled, the embedded model, every mode
        (dict(mode="all", n=40, steps=20, seed=7), ["--mode", "all", "-n", "40", "--steps", "20", "--seed", "7"]),
        # coupled from a drawn mixture with given weights, DPM-Solver++
        (dict(n=64, weights=[0.1, 0.2, 0.3, 0.4], sampler="dpm++2m", steps=10, seed=3),
         ["-n", "64", "--weights", "0.1,0.2,0.3,0.4", "--sampler", "dpm++2m", "--steps", "10", "--seed", "3"]),
        # classifier guidance with the embedded model's task (toy2d) as classifier
        (dict(method="cg", per_mode=[5, 0, 3, 2], guidance_scale=2.5, steps=12, seed=1),
         ["--method", "cg", "--per-mode", "5,0,3,2", "--guidance-scale", "2.5", "--steps", "12", "--seed", "1"]),
    ],
)
def test_sample_equals_the_cli_bitwise(cli, tmp_path, kwargs, flags):
    got = dmc.sample(backend="cpu", **kwargs)
    assert_same_bits(got, cli_sample(cli, tmp_path, *flags))


def test_cfg_on_a_conditional_model_equals_the_cli(cli, tmp_path, models):
    m = models["conditional"]
    got = dmc.sample(model=m, method="cfg", guidance_scale=3.0, per_mode=[4, 6, 2], steps=15, seed=5,
                     backend="cpu", threads=1)
    want = cli_sample(cli, tmp_path, "--model", m, "--method", "cfg", "--guidance-scale", "3",
                      "--per-mode", "4,6,2", "--steps", "15", "--seed", "5")
    assert_same_bits(got, want)
    assert list(np.bincount(got["modes"])) == [4, 6, 2]


def test_a_transformer_with_context_equals_the_cli(cli, tmp_path, models):
    m, scenes = models["transformer"], models["scenes"]
    got = dmc.sample(model=m, context=scenes, mode="all", n=3, steps=6, seed=2, backend="cpu",
                     batch_size=5)
    want = cli_sample(cli, tmp_path, "--model", m, "--context", scenes, "--mode", "all", "-n", "3",
                      "--steps", "6", "--seed", "2")
    assert_same_bits(got, want)
    # the index enumerates (scene, mode, sample): 2 scenes x 3 modes x 3 samples
    assert got["scene"].tolist() == [0] * 9 + [1] * 9
    assert got["modes"].tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2] * 2
    assert np.isfinite(got["samples"]).all() and got["samples"].shape == (18, 8)


@pytest.mark.parametrize(
    "kwargs, flags",
    [
        (dict(mode=7), ["--mode", "7"]),
        (dict(mode="left"), ["--mode", "left"]),
        (dict(mode=1, per_mode=[1, 2, 3, 4]), ["--mode", "1", "--per-mode", "1,2,3,4"]),
        (dict(sampler="euler"), ["--sampler", "euler"]),
        (dict(per_mode=[1, 2]), ["--per-mode", "1,2"]),
        (dict(model="no-such-model.safetensors"), ["--model", "no-such-model.safetensors"]),
        (dict(method="cfg"), ["--method", "cfg"]),
        (dict(steps=0), ["--steps", "0"]),
        (dict(threads=0), ["--threads", "0"]),
    ],
)
def test_errors_raise_with_the_cli_message(cli, tmp_path, kwargs, flags):
    code, _, err = cli("sample", *flags, "-o", tmp_path / "x.safetensors")
    assert code in (1, 2)
    with pytest.raises(dmc.DmcError) as e:
        dmc.sample(**kwargs)
    first = " ".join(line.strip() for line in err.split("\n\n")[0].splitlines() if line.strip())
    assert str(e.value) == first.removeprefix("error: ")
    assert not (tmp_path / "x.safetensors").exists()


def test_unknown_or_mistyped_arguments_are_type_errors():
    with pytest.raises(TypeError, match="unexpected keyword argument 'modes'"):
        dmc.sample(modes=2)
    with pytest.raises(TypeError, match="takes a value"):
        dmc.sample(n=True)


def test_a_million_trajectories_release_the_gil(models):
    """While one thread samples 10^6 trajectories, another keeps running Python: it ticks during
    the middle half of the call, which it could not if the call held the GIL throughout."""
    ticks, done = [], threading.Event()

    def count():
        while not done.is_set():
            ticks.append(time.perf_counter())

    counter = threading.Thread(target=count)
    counter.start()
    try:
        t0 = time.perf_counter()
        out = dmc.sample(model=models["tiny"], n=10**6, steps=1, threads=1, backend="cpu")
        t1 = time.perf_counter()
    finally:
        done.set()
        counter.join()
    assert out["samples"].shape == (10**6, 2) and np.isfinite(out["samples"]).all()
    lo, hi = t0 + 0.25 * (t1 - t0), t0 + 0.75 * (t1 - t0)
    during = sum(lo <= t <= hi for t in ticks)
    assert during > 0, f"no Python ran during the middle of a {t1 - t0:.2f} s call"


def test_the_recorded_sampler_is_taken_and_said_on_stderr(cli, tmp_path, capsys):
    """With no chain flag the embedded model's recorded sampler runs, as on the command line,
    and the note the command line prints goes to sys.stderr; flags for the whole chain silence it."""
    got = dmc.sample(n=16, mode="all", seed=2)
    err = capsys.readouterr().err
    assert err.startswith("sampler: dpm++2m"), err
    assert "recorded in the model" in err, err
    assert_same_bits(got, cli_sample(cli, tmp_path, "-n", "16", "--mode", "all", "--seed", "2"))
    dmc.sample(n=16, mode="all", seed=2, sampler="ddpm", steps=10, spacing="trailing")
    assert "sampler:" not in capsys.readouterr().err
