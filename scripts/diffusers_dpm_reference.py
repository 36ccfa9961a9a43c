#!/usr/bin/env python3
"""Reference fixture for DPM-Solver++ from Hugging Face diffusers.

How to run (from the repository root):

    pip install torch diffusers numpy
    python3 scripts/diffusers_dpm_reference.py

What it writes:

    tests/fixtures/dpm_solver_reference.json

It drives diffusers' ``DPMSolverMultistepScheduler`` (VP, linear betas
0.0001..0.02 over 1000 train steps, solver_order=2, midpoint, x0-prediction,
final_sigmas_type="zero") and records:

* "settings": the scheduler config used (plus the diffusers/torch versions).
* "timesteps": per spacing (linspace/leading/trailing) and S in [1,2,5,20,50],
  the scheduler's ``timesteps`` and, for each of the S+1 sigmas (the last one
  is the appended zero), ``alpha_t``, ``sigma_t``, ``lambda_t`` exactly as the
  scheduler computes them from its float32 ``self.sigmas`` through its own
  ``_sigma_to_alpha_sigma_t``. ``lambda_t`` of the final zero sigma is +inf and
  is stored as ``null`` (strict JSON has no infinity). DDIM's timesteps for the
  same spacing are stored alongside for comparison.
* "runs": for algorithm_type in {dpmsolver++, sde-dpmsolver++}, each spacing
  and S in [1,2,5,20], a deterministic sampling run of batch 3 x dim 4 with the
  closed-form "model"

      D(x, t)[b, j] = tanh(0.7 * x[b, j]) * (1 + t / 1000) + 0.05 * (j + 1)

  (t = the 0-based diffusers timestep passed to ``step``). Each run uses a
  fresh ``numpy.random.default_rng(1234)``: first ``x_T`` = standard_normal
  (3, 4); then, for the SDE variant only, one standard_normal (3, 4) per step,
  in step order, passed as ``variance_noise`` (no torch generator is used).
  Per step it stores the timestep, the solver order diffusers actually used,
  D, the noise (SDE) and the sample after the step.
* "notes": the rules found in the diffusers source (step orders, timestep
  spacing, precision behaviour).

Runs use ``torch.set_default_dtype(torch.float64)`` and float64 tensors, but
diffusers keeps its tables in float32 and casts the sample (and the noise) to
float32 inside ``step``; see "notes".
"""

import json
import math
import os

import diffusers
import numpy as np
import torch
from diffusers import DDIMScheduler, DPMSolverMultistepScheduler

HERE = os.path.dirname(os.path.abspath(__file__))
OUT_PATH = os.path.join(HERE, "..", "tests", "fixtures", "dpm_solver_reference.json")

SPACINGS = ["linspace", "leading", "trailing"]
ALGORITHMS = ["dpmsolver++", "sde-dpmsolver++"]
TIMESTEP_STEPS = [1, 2, 5, 20, 50]
RUN_STEPS = [1, 2, 5, 20]
BATCH, DIM = 3, 4
SEED = 1234

BASE_SETTINGS = dict(
    num_train_timesteps=1000,
    beta_schedule="linear",
    beta_start=0.0001,
    beta_end=0.02,
    solver_order=2,
    solver_type="midpoint",
    lower_order_final=True,
    final_sigmas_type="zero",
    prediction_type="sample",
    steps_offset=0,
    use_karras_sigmas=False,
    thresholding=False,
)

NOTES = [
    "diffusers version used: %s, torch %s." % (diffusers.__version__, torch.__version__),
    "set_timesteps (lambda_min_clipped=-inf so last_timestep=1000): "
    "linspace: round(np.linspace(0, 999, S+1)) reversed with the trailing 0 dropped "
    "(DDIM instead uses np.linspace(0, 999, S), so DDIM ends at t=0 and DPM does not); "
    "leading: ratio = 1000 // (S+1), t = arange(0, S+1)*ratio reversed with the 0 dropped, + steps_offset "
    "(DDIM: ratio = 1000 // S, t = arange(0, S)*ratio reversed, ending at 0); "
    "trailing: round(arange(1000, 0, -1000/S)) - 1, identical to DDIM.",
    "sigmas: s = sqrt((1-abar)/abar) from the float32 alphas_cumprod table, taken at the integer timesteps "
    "(np.interp on integers is exact), then a final 0 is appended (final_sigmas_type='zero'); the S+1 values "
    "are cast to float32. alpha_t = 1/sqrt(s^2+1), sigma_t = s*alpha_t, lambda = log(alpha_t) - log(sigma_t), "
    "all in float32 torch; note alpha_t is recomputed from s, not taken as sqrt(abar) directly. "
    "For the final zero sigma: alpha=1, sigma=0, lambda=+inf (stored as null).",
    "step index: the first call to step() finds the index of the given timestep in self.timesteps "
    "(its 2nd occurrence if duplicated; no duplicates occur here); afterwards it just increments by 1 per call. "
    "step i goes from sigmas[i] (s0) to sigmas[i+1] (t); the 2nd-order update also uses sigmas[i-1] (s1).",
    "order selection in step() for solver_order=2: lower_order_final = (i == S-1) and (euler_at_final or "
    "(lower_order_final and S < 15) or final_sigmas_type == 'zero'), so with final_sigmas_type='zero' the LAST "
    "step is ALWAYS first order, for every S. First order is also used while lower_order_nums < 1, i.e. the "
    "FIRST step. Every other step is second order (multistep midpoint). lower_order_second "
    "(i == S-2 and lower_order_final and S < 15) only chooses between 3rd and 2nd order, so with "
    "solver_order=2 it changes nothing: the second-to-last step is 2nd order (when i >= 1). "
    "Hence orders: S=1: [1]; S=2: [1,1]; S>=3: [1, 2, ..., 2, 1].",
    "With final sigma = 0: h = +inf, exp(-h) = 0, so the final first-order step returns exactly the model's x0 "
    "(D) for both dpmsolver++ and sde-dpmsolver++ (the noise term is multiplied by sigma_t = 0).",
    "first-order dpmsolver++ (h = lambda_t - lambda_s): x_t = (sigma_t/sigma_s) x - alpha_t (exp(-h) - 1) D0.",
    "first-order sde-dpmsolver++: x_t = (sigma_t/sigma_s) exp(-h) x + alpha_t (1 - exp(-2h)) D0 "
    "+ sigma_t sqrt(1 - exp(-2h)) z.",
    "second-order midpoint: h = lambda_t - lambda_s0, h_0 = lambda_s0 - lambda_s1, r0 = h_0/h, "
    "D0 = m0 (current x0), D1 = (m0 - m1)/r0 (m1 = previous step's x0). "
    "dpmsolver++: x_t = (sigma_t/sigma_s0) x - alpha_t (exp(-h) - 1) D0 - 0.5 alpha_t (exp(-h) - 1) D1. "
    "sde-dpmsolver++: x_t = (sigma_t/sigma_s0) exp(-h) x + alpha_t (1 - exp(-2h)) D0 "
    "+ 0.5 alpha_t (1 - exp(-2h)) D1 + sigma_t sqrt(1 - exp(-2h)) z.",
    "prediction_type='sample': convert_model_output returns the model output unchanged as x0 (no thresholding).",
    "Cross-check done when this fixture was made: a pure float64 numpy re-implementation of the formulas above, "
    "using the stored alpha_t/sigma_t/lambda_t tables, reproduced every sample_after to within 4.5e-7 absolute "
    "(the gap is diffusers' float32 rounding of the sample and noise inside step()).",
]


def model_fn(x: torch.Tensor, t: int) -> torch.Tensor:
    """Closed-form x0-prediction D(x, t) = tanh(0.7 x) (1 + t/1000) + 0.05 (j + 1)."""
    j = torch.arange(x.shape[-1], dtype=x.dtype)
    return torch.tanh(0.7 * x) * (1.0 + t / 1000.0) + 0.05 * (j + 1.0)


def make_scheduler(algorithm_type: str, spacing: str) -> DPMSolverMultistepScheduler:
    return DPMSolverMultistepScheduler(
        algorithm_type=algorithm_type, timestep_spacing=spacing, **BASE_SETTINGS
    )


def to_list(t) -> list:
    """Tensor/array -> nested lists of Python floats (full repr)."""
    return np.asarray(t.detach().cpu().numpy() if torch.is_tensor(t) else t, dtype=np.float64).tolist()


def finite_or_none(v: float):
    return v if math.isfinite(v) else None


def timestep_tables() -> dict:
    out = {}
    for spacing in SPACINGS:
        out[spacing] = {}
        for s in TIMESTEP_STEPS:
            sch = make_scheduler("dpmsolver++", spacing)
            sch.set_timesteps(s)
            sigmas = sch.sigmas  # float32, length S+1, last is 0
            alpha_t, sigma_t = sch._sigma_to_alpha_sigma_t(sigmas)
            lambda_t = torch.log(alpha_t) - torch.log(sigma_t)
            ddim = DDIMScheduler(
                num_train_timesteps=1000, beta_schedule="linear", beta_start=0.0001,
                beta_end=0.02, timestep_spacing=spacing, steps_offset=0,
            )
            ddim.set_timesteps(s)
            ts = sch.timesteps.tolist()
            out[spacing][str(s)] = {
                "timesteps": ts,
                "sigmas": to_list(sigmas),
                "alpha_t": to_list(alpha_t),
                "sigma_t": to_list(sigma_t),
                "lambda_t": [finite_or_none(v) for v in to_list(lambda_t)],
                "alphas_cumprod_at_timesteps": to_list(sch.alphas_cumprod[ts]),
                "ddim_timesteps_same_spacing": ddim.timesteps.tolist(),
            }
    return out


def one_run(algorithm_type: str, spacing: str, s: int) -> dict:
    sch = make_scheduler(algorithm_type, spacing)
    sch.set_timesteps(s)

    # Record which solver order diffusers really takes at each step.
    used = []
    first, second = sch.dpm_solver_first_order_update, sch.multistep_dpm_solver_second_order_update

    def first_wrapped(*a, **k):
        used.append(1)
        return first(*a, **k)

    def second_wrapped(*a, **k):
        used.append(2)
        return second(*a, **k)

    sch.dpm_solver_first_order_update = first_wrapped
    sch.multistep_dpm_solver_second_order_update = second_wrapped

    rng = np.random.default_rng(SEED)
    x_t = rng.standard_normal((BATCH, DIM))
    sample = torch.tensor(x_t, dtype=torch.float64)
    sde = algorithm_type.startswith("sde")

    steps = []
    for t in sch.timesteps.tolist():
        d = model_fn(sample, t)
        noise = torch.tensor(rng.standard_normal((BATCH, DIM)), dtype=torch.float64) if sde else None
        sample = sch.step(d, t, sample, variance_noise=noise).prev_sample
        steps.append({
            "timestep": t,
            "order": used[-1],
            "model_output": to_list(d),
            "noise": to_list(noise) if sde else None,
            "sample_after": to_list(sample),
        })
    return {
        "algorithm_type": algorithm_type,
        "timestep_spacing": spacing,
        "num_inference_steps": s,
        "timesteps": sch.timesteps.tolist(),
        "x_T": x_t.tolist(),
        "steps": steps,
        "final_sample": to_list(sample),
        "final_sample_dtype": str(sample.dtype),
    }


def main() -> None:
    torch.set_default_dtype(torch.float64)

    probe = make_scheduler("dpmsolver++", "linspace")
    probe.set_timesteps(5)
    dtypes = {
        "betas": str(probe.betas.dtype),
        "alphas_cumprod": str(probe.alphas_cumprod.dtype),
        "sigmas_after_set_timesteps": str(probe.sigmas.dtype),
        "timesteps": str(probe.timesteps.dtype),
    }
    notes = NOTES + [
        "Precision: even after torch.set_default_dtype(torch.float64), the scheduler's tables are %s "
        "(betas are built with an explicit dtype=torch.float32; set_timesteps casts sigmas to float32). "
        "Inside step() the sample is cast to float32 ('upcast'), variance_noise is cast to float32, and all "
        "coefficients (alpha, sigma, lambda, h, r0) are float32 0-d tensors; the float64 model output keeps "
        "D0/D1 terms in float64 and the result is cast back to the model output dtype (float64). So each "
        "step's incoming sample and noise are rounded to float32: compare with a tolerance ~1e-6 relative, "
        "not bit-exactly." % json.dumps(dtypes),
        "Runs: each run starts a fresh numpy.random.default_rng(1234); x_T = standard_normal((3,4)); for "
        "sde-dpmsolver++ one further standard_normal((3,4)) per step, in step order, is the variance_noise. "
        "So x_T is identical in every run.",
    ]

    fixture = {
        "settings": dict(BASE_SETTINGS, algorithm_type=ALGORITHMS, timestep_spacing=SPACINGS,
                         diffusers_version=diffusers.__version__, torch_version=torch.__version__),
        "table_dtypes": dtypes,
        "notes": notes,
        "model": "D(x, t)[b, j] = tanh(0.7 * x[b, j]) * (1 + t / 1000) + 0.05 * (j + 1)",
        "timesteps": timestep_tables(),
        "runs": [one_run(a, sp, s) for a in ALGORITHMS for sp in SPACINGS for s in RUN_STEPS],
    }
    os.makedirs(os.path.dirname(OUT_PATH), exist_ok=True)
    with open(OUT_PATH, "w") as f:
        json.dump(fixture, f, indent=1, allow_nan=False)
        f.write("\n")
    print("wrote", os.path.normpath(OUT_PATH))


if __name__ == "__main__":
    main()
