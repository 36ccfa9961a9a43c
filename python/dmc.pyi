"""Diffusion modal coupling: sample, evaluate and inspect dmc models from Python.

Every function takes the command line's flags as keyword arguments (underscores for dashes):
a list or tuple is comma-joined (``per_mode=[10, 0, 5]`` is ``--per-mode 10,0,5``), ``True``
gives a switch (``stratified=True``), ``None`` leaves a flag at its default. Defaults, checks
and error messages are the command line's (``dmc sample --help`` and so on).
"""

from os import PathLike
from typing import Any, Dict, Literal, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, PathLike]
_Ints = Union[int, Sequence[int]]

class DmcError(Exception):
    """An error of dmc's; the message is the command line's (which flag, file or tensor is wrong)."""

def load(path: Optional[_Path] = None) -> Dict[str, Any]:
    """Describe a model file (``None``: the embedded toy2d model).

    Keys: ``config`` (architecture), ``prior`` (``means`` [k][D], ``sigmas``, ``weights``,
    ``spec``; normalised space), ``normalizer`` (``kind``, ``shift``, ``scale``:
    ``x_norm = (x - shift) / scale``), ``schedule``, ``prediction`` (``x0`` | ``eps`` | ``v`` | ``edm``),
    ``task``, ``label_names``, ``dim``, ``modes``, ``hash``, ``name`` and ``metadata`` (the file's
    whole ``dmc`` JSON).
    """

def sample(
    *,
    model: Optional[_Path] = None,
    mode: Union[int, Literal["all"], None] = None,
    n: Optional[int] = None,
    per_mode: Optional[_Ints] = None,
    weights: Optional[Sequence[float]] = None,
    stratified: bool = False,
    method: Optional[Literal["coupled", "unimodal", "conditional", "cfg", "cg"]] = None,
    sampler: Optional[Literal["ddpm", "ddim", "dpm++2m", "dpm++2m-sde"]] = None,
    steps: Optional[int] = None,
    spacing: Optional[Literal["trailing", "leading", "linspace"]] = None,
    eta_ddim: Optional[float] = None,
    seed: Optional[int] = None,
    guidance_scale: Optional[float] = None,
    guidance_window: Optional[str] = None,
    guidance_iters: Optional[int] = None,
    classifier: Optional[str] = None,
    context: Optional[_Path] = None,
    inpaint: bool = False,
    clip_x0: Optional[float] = None,
    batch_size: Optional[int] = None,
    backend: Optional[Literal["auto", "cpu", "gpu"]] = None,
    adapter: Optional[str] = None,
    precision: Optional[Literal["f32", "bf16", "f16"]] = None,
    cpu_kernel: Optional[Literal["portable", "f16c", "avx512-bf16", "avx512-fp16", "amx-bf16"]] = None,
    threads: Optional[int] = None,
    no_tune: bool = False,
) -> Dict[str, npt.NDArray[Any]]:
    """Sample trajectories in memory, as ``dmc sample`` does.

    Returns ``{"samples": float32 [N, D] in data units, "modes": int64 [N], "scene": int64 [N]}``,
    bit for bit the arrays ``dmc sample`` writes for the same flags; row n is trajectory n of
    the global index, which enumerates (scene, mode, sample). The GIL is released while the
    chain runs, so other Python threads keep running. Raises ``DmcError`` for a bad request.
    """

def prior(
    *,
    modes: int,
    dim: int,
    delta: Optional[float] = None,
    embedding: Optional[Literal["pad", "helmert", "spread", "sphere"]] = None,
    sigma: Optional[float] = None,
    sigma_rule: Optional[Literal["paper", "disjoint"]] = None,
    confidence: Optional[float] = None,
    seed: Optional[int] = None,
) -> Dict[str, Any]:
    """A mixture prior and its separation report: the object ``dmc prior --json`` prints."""

def schedule(
    *,
    train_steps: Optional[int] = None,
    schedule: Optional[Literal["linear", "cosine"]] = None,
    steps: Optional[int] = None,
    spacing: Optional[Literal["trailing", "leading", "linspace"]] = None,
    shift_schedule: Optional[Literal["eta", "revert"]] = None,
) -> Dict[str, Any]:
    """A noise schedule's tables (lists indexed by t = 1..T) and its 1-based sampling
    ``timesteps``: the object ``dmc schedule --json`` prints."""

def eval(
    *,
    task: str,
    model: Optional[_Path] = None,
    horizon: Optional[int] = None,
    method: Optional[Literal["coupled", "unimodal", "conditional", "cfg", "cg"]] = None,
    guidance_scale: Optional[float] = None,
    guidance_window: Optional[str] = None,
    guidance_iters: Optional[int] = None,
    sampler: Optional[Literal["ddpm", "ddim", "dpm++2m", "dpm++2m-sde"]] = None,
    steps: Optional[int] = None,
    spacing: Optional[Literal["trailing", "leading", "linspace"]] = None,
    eta_ddim: Optional[float] = None,
    inpaint: bool = False,
    per_mode: Optional[int] = None,
    seed: Optional[int] = None,
    held_out: Optional[int] = None,
    held_out_seed: Optional[int] = None,
    scenes: Optional[int] = None,
    no_reference: bool = False,
    backend: Optional[Literal["auto", "cpu", "gpu"]] = None,
    adapter: Optional[str] = None,
    precision: Optional[Literal["f32", "bf16", "f16"]] = None,
    cpu_kernel: Optional[Literal["portable", "f16c", "avx512-bf16", "avx512-fp16", "amx-bf16"]] = None,
    threads: Optional[int] = None,
    no_tune: bool = False,
) -> Dict[str, Any]:
    """Sample every mode of a model and score it with a task: the object ``dmc eval --json``
    prints (``options``, ``metrics``, ``network_evaluations``, ...). The GIL is released while
    it runs."""
