#!/usr/bin/env python3
"""Reference fixture: whole coupled sampling runs by Hugging Face diffusers' schedulers.

How to run (from the repository root):

    pip install torch diffusers numpy
    python3 scripts/diffusers_coupled_reference.py

What it writes:

    tests/fixtures/coupled_runs_reference.json

A coupled model's process is standard DDPM in y-space, y_t = (x_t - m_t(L)) / sigma_L with
m_t(L) = (eta_t / eta_T) mu_L (docs/method.md, "The coupled forward process"). So a coupled run
is a standard scheduler run in y: the chain starts at y = z at the scheduler's first timestep,
every network call maps y back to x, and the clean prediction goes in as yhat_0 = xhat_0 /
sigma_L. This script runs diffusers' own DDPMScheduler, DDIMScheduler (eta 0 and 0.5) and
DPMSolverMultistepScheduler (dpmsolver++ and sde-dpmsolver++, order 2, midpoint,
lower_order_final, final_sigmas_type "zero") that way, with

* the "network": the exact posterior mean E[x_0 | x_t] of Gaussian data per mode under the
  coupled forward process (dmc's `analytic::GaussianModes`, written out again below in numpy,
  float64), so that the test can run dmc's own batched sampler on the same function;
* the noise: dmc's Philox normals (scripts/torch_sampler.py's port), stream 0 for the first
  state, stream i + 1 for the noise of the i-th move, per global trajectory index n, so that
  dmc's output is comparable trajectory for trajectory;
* a prior with mode means of norm ~2 and sigma 0.7 (not 1), so that a wrong first state or a
  wrong shift shows.

Runs cover every spacing at S in {5, 10, 20} (with `leading`, the first timestep is below T:
901 for S = 10 with DDPM and DDIM, 910 with DPM-Solver++); DDIM's `linspace` runs are left out
because diffusers' DDIM moves from a timestep to `t - T // S`, not to the next timestep of its
own list, which is a different chain from dmc's (and from diffusers' other schedulers) there.
"""

import json
import os
import sys

import diffusers
import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler
import diffusers.schedulers.scheduling_ddpm as ddpm_module

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from torch_sampler import philox_normals  # noqa: E402  (dmc's Philox, checked on import there)

OUT_PATH = os.path.join(HERE, "..", "tests", "fixtures", "coupled_runs_reference.json")

T = 1000
SEED = 0x5EED_0042
# data: Gaussian modes x_0 ~ N(a_L, s_L^2 I); prior: N(mu_L, sigma_L^2 I)
DATA_MEANS = [[1.2, -0.4, 0.3, 0.9], [-1.0, 0.6, -0.8, 0.2], [0.1, 1.1, 0.7, -1.3]]
DATA_STDS = [0.3, 0.45, 0.35]
WEIGHTS = [0.5, 0.3, 0.2]
PRIOR_MEANS = [[2.0, 0.5, -1.0, 0.3], [-1.5, 1.2, 0.8, -0.6], [0.4, -1.8, 1.1, 1.4]]
PRIOR_SIGMAS = [0.7, 0.7, 0.7]
# trajectories 0..2 of mode 1, 3..5 of mode 2 (dmc's index order for counts [0, 3, 3])
MODES = [1, 1, 1, 2, 2, 2]
STEPS = [5, 10, 20]
SPACINGS = ["linspace", "leading", "trailing"]


def schedule():
    betas = np.linspace(1e-4, 0.02, T, dtype=np.float64)
    alphas = 1.0 - betas
    abar = np.concatenate([[1.0], np.cumprod(alphas)])
    eta = np.zeros(T + 1)
    for t in range(1, T + 1):
        eta[t] = 1.0 + np.sqrt(alphas[t - 1]) * eta[t - 1]
    return abar, eta


ABAR, ETA = schedule()


def shift_fraction(t):
    """m_t(L) / mu_L at the 1-based step t (0 at t = 0)."""
    return ETA[t] / ETA[T]


def posterior_mean(x, t):
    """E[x_0 | x_t] for one row x [D] at the 1-based step t (dmc's GaussianModes)."""
    ab, f = ABAR[t], shift_fraction(t)
    logw, preds = [], []
    for a, s, w, mu, sg in zip(DATA_MEANS, DATA_STDS, WEIGHTS, PRIOR_MEANS, PRIOR_SIGMAS):
        a, mu = np.asarray(a), np.asarray(mu)
        v = ab * s * s + (1.0 - ab) * sg * sg
        e = x - (np.sqrt(ab) * a + f * mu)
        preds.append(a + np.sqrt(ab) * s * s / v * e)
        logw.append(np.log(w) - 0.5 * len(x) * np.log(v) - 0.5 * float(e @ e) / v)
    logw = np.asarray(logw)
    w = np.exp(logw - logw.max())
    return (w[:, None] * np.asarray(preds)).sum(0) / w.sum()


def y_model(y, t0):
    """yhat_0 for the rows y [N, D] at diffusers' 0-based timestep t0."""
    t = t0 + 1
    out = np.empty_like(y)
    for n, mode in enumerate(MODES):
        mu, sg = np.asarray(PRIOR_MEANS[mode]), PRIOR_SIGMAS[mode]
        x = sg * y[n] + shift_fraction(t) * mu
        out[n] = posterior_mean(x, t) / sg
    return out


def noise(stream):
    """dmc's Philox normals of `stream` for the trajectories [N, D], in y-space (unit scale)."""
    return philox_normals(SEED, stream, np.arange(len(MODES)), len(DATA_MEANS[0])).astype(np.float64)


class NoiseFeed:
    """Hands DDPMScheduler the move's Philox noise in place of its own randn_tensor."""

    def __init__(self):
        self.move = 0

    def __call__(self, shape, generator=None, device=None, dtype=None, **_):
        return torch.tensor(noise(self.move + 1), dtype=dtype or torch.float64).reshape(shape)


def make(sampler, spacing):
    common = dict(
        num_train_timesteps=T, beta_schedule="linear", beta_start=0.0001, beta_end=0.02,
        prediction_type="sample", timestep_spacing=spacing, steps_offset=0,
    )
    if sampler == "ddpm":
        return DDPMScheduler(clip_sample=False, variance_type="fixed_small", **common)
    if sampler.startswith("ddim"):
        return DDIMScheduler(clip_sample=False, set_alpha_to_one=True, **common)
    return DPMSolverMultistepScheduler(
        algorithm_type="sde-dpmsolver++" if sampler == "dpm++2m-sde" else "dpmsolver++",
        solver_order=2, solver_type="midpoint", lower_order_final=True, final_sigmas_type="zero",
        use_karras_sigmas=False, thresholding=False, **common,
    )


def one_run(sampler, spacing, steps):
    sch = make(sampler, spacing)
    sch.set_timesteps(steps)
    eta_ddim = 0.5 if sampler == "ddim-0.5" else 0.0
    feed = NoiseFeed()
    ddpm_module.randn_tensor = feed
    timesteps = [int(t) for t in sch.timesteps]
    y = noise(0)  # the chain's first state: y = z at the first timestep
    for i, t0 in enumerate(timesteps):
        feed.move = i
        d = torch.tensor(y_model(y, t0))
        sample = torch.tensor(y)
        if sampler == "ddpm":
            out = sch.step(d, t0, sample)
        elif sampler.startswith("ddim"):
            vn = torch.tensor(noise(i + 1)) if eta_ddim > 0 else None
            out = sch.step(d, t0, sample, eta=eta_ddim, variance_noise=vn)
        else:
            vn = torch.tensor(noise(i + 1)) if sampler == "dpm++2m-sde" else None
            out = sch.step(d, t0, sample, variance_noise=vn)
        y = out.prev_sample.detach().numpy().astype(np.float64)
    sigmas = np.asarray([PRIOR_SIGMAS[m] for m in MODES])[:, None]
    return {
        "sampler": "ddim" if sampler.startswith("ddim") else sampler,
        "eta_ddim": eta_ddim,
        "spacing": spacing,
        "steps": steps,
        "timesteps_1based": [t + 1 for t in timesteps],
        "x_0": (sigmas * y).tolist(),  # m_0 = 0: x_0 = sigma_L y_0
    }


def main():
    torch.set_default_dtype(torch.float64)
    runs = []
    for sampler in ["ddpm", "ddim", "ddim-0.5", "dpm++2m", "dpm++2m-sde"]:
        for spacing in SPACINGS:
            if sampler.startswith("ddim") and spacing == "linspace":
                continue
            for steps in STEPS:
                runs.append(one_run(sampler, spacing, steps))
    fixture = {
        "diffusers_version": diffusers.__version__,
        "torch_version": torch.__version__,
        "train_steps": T,
        "schedule": "linear 1e-4..0.02",
        "seed": SEED,
        "data_means": DATA_MEANS,
        "data_stds": DATA_STDS,
        "weights": WEIGHTS,
        "prior_means": PRIOR_MEANS,
        "prior_sigmas": PRIOR_SIGMAS,
        "modes": MODES,
        "runs": runs,
    }
    with open(OUT_PATH, "w") as f:
        json.dump(fixture, f, indent=1, allow_nan=False)
        f.write("\n")
    print("wrote", os.path.normpath(OUT_PATH), len(runs), "runs")


if __name__ == "__main__":
    main()
