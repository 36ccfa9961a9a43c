"""Diffusion modal coupling: train, sample, evaluate and inspect dmc models from Python.

Every function takes the command line's flags as keyword arguments (underscores for dashes):
a list or tuple is comma-joined (``per_mode=[10, 0, 5]`` is ``--per-mode 10,0,5``), ``True``
gives a switch (``stratified=True``), ``None`` leaves a flag at its default. Defaults, checks
and error messages are the command line's (``dmc sample --help`` and so on). Training data and
scenes may be numpy arrays instead of files: they are checked and read by the same code as the
files holding them, and give the same results, bit for bit.
"""

from os import PathLike
from typing import Any, Dict, Literal, Mapping, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, PathLike]
_Ints = Union[int, Sequence[int]]
_Array = npt.ArrayLike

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

def train(
    x: Optional[_Array] = None,
    labels: Optional[_Array] = None,
    *,
    output: _Path,
    ctx: Optional[_Array] = None,
    ctx_mask: Optional[_Array] = None,
    cond: Optional[_Array] = None,
    label_names: Optional[Sequence[str]] = None,
    task: Optional[str] = None,
    data: Optional[_Path] = None,
    horizon: Optional[int] = None,
    n: Optional[int] = None,
    data_seed: Optional[int] = None,
    objective: Optional[Literal["coupled", "unimodal", "conditional"]] = None,
    prediction: Optional[Literal["x0", "eps", "v", "edm"]] = None,
    sigma_data: Optional[float] = None,
    state_loss: Optional[float] = None,
    min_snr_gamma: Optional[float] = None,
    x0_weighting: bool = False,
    balance_modes: Optional[bool] = None,
    input_perturbation: Optional[float] = None,
    arch: Optional[Literal["mlp", "transformer", "unet1d"]] = None,
    dim: Optional[int] = None,
    hidden: Optional[int] = None,
    blocks: Optional[int] = None,
    ratio: Optional[int] = None,
    time_dim: Optional[int] = None,
    cond_dim: Optional[int] = None,
    label_embedding: Optional[int] = None,
    tokens: Optional[int] = None,
    width: Optional[int] = None,
    heads: Optional[int] = None,
    layers: Optional[int] = None,
    ctx_dim: Optional[int] = None,
    ctx_layers: Optional[int] = None,
    channels: Optional[int] = None,
    block_channels: Optional[_Ints] = None,
    layers_per_block: Optional[int] = None,
    norm_groups: Optional[int] = None,
    prior: Optional[Literal["geometric", "empirical"]] = None,
    delta: Optional[float] = None,
    embedding: Optional[Literal["pad", "helmert", "spread", "sphere"]] = None,
    sigma: Optional[float] = None,
    sigma_rule: Optional[Literal["paper", "disjoint"]] = None,
    confidence: Optional[float] = None,
    schedule: Optional[Literal["linear", "cosine"]] = None,
    shift_schedule: Optional[Literal["eta", "revert"]] = None,
    train_steps: Optional[int] = None,
    normalizer: Optional[Literal["standard", "minmax", "identity"]] = None,
    steps: Optional[int] = None,
    batch_size: Optional[int] = None,
    lr: Optional[float] = None,
    warmup: Optional[int] = None,
    weight_decay: Optional[float] = None,
    clip: Optional[float] = None,
    ema: Optional[float] = None,
    label_dropout: Optional[float] = None,
    only_mode: Union[int, str, None] = None,
    seed: Optional[int] = None,
    checkpoint_every: Optional[int] = None,
    checkpoint: Optional[_Path] = None,
    resume: Optional[_Path] = None,
    threads: Optional[int] = None,
    dtype: Optional[Literal["f32", "f16"]] = None,
    record_sampler: Optional[str] = None,
) -> Dict[str, Any]:
    """Train a denoiser, as ``dmc train`` does, and write it to ``output`` (the loss curve
    beside it, ``.loss.csv``).

    The data: arrays ``x`` (float ``[N, D]``) and ``labels`` (integer ``[N]``), optional
    ``ctx [N, M, C]``, ``ctx_mask [N, M]``, ``cond [N, C]`` and ``label_names`` (one per mode;
    k is their number, else ``max(labels) + 1``), read and checked exactly as a data file's
    tensors; or a data file (``data``, the layout ``dmc train --data`` reads) or a built-in task
    (``task``). The other arguments are ``dmc train``'s flags; ``label_embedding`` is
    ``--labels K`` (``labels`` being the data). Arrays and a file holding them give the same
    model, bit for bit, for the same flags and seed (the metadata's ``training.data`` is the
    file's path or null, ``training.seconds`` the wall time).

    Returns the object ``dmc train --json`` prints (``output``, ``model_hash``, ``steps``,
    ``final_loss``, ``seconds``, ``loss_csv``) and ``losses`` (float64 ``[steps]``). Progress
    goes to stderr as the command line prints it; the GIL is released while it trains. Raises
    ``DmcError`` naming the bad array or flag.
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
    sampler: Optional[Literal["ddpm", "ddim", "dpm++2m", "dpm++2m-sde", "consistency"]] = None,
    steps: Optional[int] = None,
    spacing: Optional[Literal["trailing", "leading", "linspace"]] = None,
    eta_ddim: Optional[float] = None,
    seed: Optional[int] = None,
    guidance_scale: Optional[float] = None,
    guidance_window: Optional[str] = None,
    guidance_iters: Optional[int] = None,
    classifier: Optional[str] = None,
    context: Union[_Path, Mapping[str, _Array], None] = None,
    ctx: Optional[_Array] = None,
    ctx_mask: Optional[_Array] = None,
    cond: Optional[_Array] = None,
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

    The scenes are a ``context`` file (``ctx [S, M, C]``, ``ctx_mask [S, M]`` and / or
    ``cond [S, C]``) or the same arrays in memory: ``ctx``, ``ctx_mask`` and ``cond``, or a dict
    of them as ``context`` (what ``safetensors.numpy.load_file`` returns); both are checked by
    the same code and give the same samples.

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
    task: Optional[str] = None,
    data: Optional[_Path] = None,
    model: Optional[_Path] = None,
    horizon: Optional[int] = None,
    method: Optional[Literal["coupled", "unimodal", "conditional", "cfg", "cg"]] = None,
    guidance_scale: Optional[float] = None,
    guidance_window: Optional[str] = None,
    guidance_iters: Optional[int] = None,
    sampler: Optional[Literal["ddpm", "ddim", "dpm++2m", "dpm++2m-sde", "consistency"]] = None,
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
    set: Optional[Literal["held-out", "controllability"]] = None,
    only_mode: Union[int, str, None] = None,
    backend: Optional[Literal["auto", "cpu", "gpu"]] = None,
    adapter: Optional[str] = None,
    precision: Optional[Literal["f32", "bf16", "f16"]] = None,
    cpu_kernel: Optional[Literal["portable", "f16c", "avx512-bf16", "avx512-fp16", "amx-bf16"]] = None,
    threads: Optional[int] = None,
    no_tune: bool = False,
) -> Dict[str, Any]:
    """Sample every mode of a model and score it with a task (``task=``) or against your own
    held-out rows (``data=`` a file in ``dmc train --data``'s layout): the object ``dmc eval
    --json`` prints (``options``, ``metrics``, ``network_evaluations``, ...). A task's scenes
    are its held-out draws (``scenes`` is how many); with ``data=`` each row with context is a
    scene. The GIL is released while it runs."""
