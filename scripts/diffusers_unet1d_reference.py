#!/usr/bin/env python3
"""Reference fixture for the temporal U-Net (`unet1d`) from Hugging Face diffusers.

How to run (from the repository root):

    pip install torch diffusers safetensors numpy
    python3 scripts/diffusers_unet1d_reference.py

What it writes:

    tests/fixtures/unet1d_reference.safetensors
    tests/fixtures/unet1d_reference.json

It builds a small diffusers ``UNet1DModel`` in the block configuration of
Diffuser's temporal U-Net (the one diffusers' converted Diffuser checkpoints
use: ``DownResnetBlock1D`` x n, ``MidResTemporalBlock1D``,
``UpResnetBlock1D`` x (n - 1), ``OutConv1DBlock``, positional time embedding
through ``TimestepEmbedding`` with Mish, ``freq_shift`` 1, no sin/cos flip),
with small channels: ``block_out_channels`` (8, 16, 16), 6 input and output
channels, horizon 16. ``norm_num_groups`` is 4 here (Diffuser's checkpoints
use 8) so that the output block's GroupNorm, which takes it, is told apart
from the residual blocks' GroupNorms, which always have 8 groups.

Every parameter is drawn from a fixed torch seed (weights of fan-in n as
normals / sqrt(n), GroupNorm scales around 1, biases around 0), rounded to
float32 and stored under diffusers' state-dict names in the safetensors file
(float32; the diffusers config as JSON under the metadata key
"diffusers_config", the versions under "torch" and "diffusers"). The model
then runs in float64 on those float32 values.

The JSON holds:

* "config": the diffusers config; "versions": torch and diffusers.
* "timesteps": the diffusers timestep (0-based) of each of the 4 rows.
* "time_proj": diffusers' sinusoidal embedding of each row's timestep
  ``[4, 8]`` (``get_timestep_embedding``, computed by diffusers in float32).
* "sample": the input ``[4, 6, 16]`` (diffusers' ``[batch, channels,
  horizon]``; float32 values).
* "output": ``model(sample, timesteps).sample`` ``[4, 6, 16]`` in float64.
* "cotangent": a fixed random ``[4, 6, 16]`` (float32 values), and
  "grad_sample": the gradient of ``sum(output * cotangent)`` with respect to
  the sample, in float64.

Tensors are nested lists in the JSON.
"""

import json
import os

import diffusers
import torch
from diffusers import UNet1DModel
from safetensors.torch import save_file

HERE = os.path.dirname(os.path.abspath(__file__))
OUT_DIR = os.path.join(HERE, "..", "tests", "fixtures")

CONFIG = {
    "sample_size": 16,
    "in_channels": 6,
    "out_channels": 6,
    "extra_in_channels": 0,
    "time_embedding_type": "positional",
    "flip_sin_to_cos": False,
    "freq_shift": 1,
    "use_timestep_embedding": True,
    "down_block_types": ["DownResnetBlock1D", "DownResnetBlock1D", "DownResnetBlock1D"],
    "up_block_types": ["UpResnetBlock1D", "UpResnetBlock1D"],
    "mid_block_type": "MidResTemporalBlock1D",
    "out_block_type": "OutConv1DBlock",
    "block_out_channels": [8, 16, 16],
    "act_fn": "mish",
    "norm_num_groups": 4,
    "layers_per_block": 1,
    "downsample_each_block": False,
}
BATCH = 4
HORIZON = 16
TIMESTEPS = [0, 3, 17, 63]


def main():
    torch.manual_seed(20240611)
    model = UNet1DModel(**CONFIG)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() >= 2:
                fan_in = p[0].numel()
                p.copy_(torch.randn_like(p) / fan_in**0.5)
            elif "group_norm" in name or "_gn" in name:
                p.copy_(1.0 + 0.2 * torch.randn_like(p) if name.endswith("weight") else 0.2 * torch.randn_like(p))
            else:
                p.copy_(0.2 * torch.randn_like(p))
            p.copy_(p.float())  # float32 values, stored exactly
    state = {k: v.detach().float().contiguous() for k, v in model.state_dict().items()}
    model = model.double()

    c = CONFIG["in_channels"]
    sample = torch.randn(BATCH, c, HORIZON).float().double().requires_grad_(True)
    cotangent = torch.randn(BATCH, CONFIG["out_channels"], HORIZON).float().double()
    timesteps = torch.tensor(TIMESTEPS, dtype=torch.long)

    time_proj = model.time_proj(timesteps)
    out = model(sample, timesteps).sample
    (grad,) = torch.autograd.grad((out * cotangent).sum(), sample)

    versions = {"torch": torch.__version__, "diffusers": diffusers.__version__}
    os.makedirs(OUT_DIR, exist_ok=True)
    save_file(
        state,
        os.path.join(OUT_DIR, "unet1d_reference.safetensors"),
        metadata={"diffusers_config": json.dumps(CONFIG), **versions},
    )
    fixture = {
        "config": CONFIG,
        "versions": versions,
        "timesteps": TIMESTEPS,
        "time_proj": time_proj.double().tolist(),
        "sample": sample.detach().tolist(),
        "output": out.detach().tolist(),
        "cotangent": cotangent.tolist(),
        "grad_sample": grad.tolist(),
    }
    with open(os.path.join(OUT_DIR, "unet1d_reference.json"), "w") as f:
        json.dump(fixture, f)
        f.write("\n")
    print("output range %.3f .. %.3f, grad range %.3f .. %.3f" % (out.detach().min(), out.detach().max(), grad.min(), grad.max()))


if __name__ == "__main__":
    main()
