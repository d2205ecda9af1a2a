"""Encoder + head -> an ordinary SoarNet checkpoint (export and serving cannot tell it apart)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import torch
from torch import nn

from soar.fastmap.encoder import Encoder
from soar.nn.checkpoint import Checkpoint


def assemble(
    enc: Encoder,
    head: nn.Sequential,
    centre: np.ndarray,
    scale: float,
    extra: dict[str, Any] | None = None,
    head_norm: bool = False,
) -> Checkpoint:
    """``head_norm`` must be what the buffer the head was trained on was extracted with."""
    linears = [m for m in head if isinstance(m, nn.Linear)]
    cfg = replace(
        enc.model_config, head_width=linears[0].out_features, head_layers=len(linears), head_norm=head_norm
    )
    if len(linears) == 1:
        cfg = replace(cfg, head_width=enc.model_config.head_width)
    state = dict(enc.state_dict)
    state.update({f"head.{k}": v.detach().clone() for k, v in head.state_dict().items()})
    state["target_scale"] = torch.tensor(float(scale))
    ckpt = Checkpoint(cfg, enc.geometry_config, np.asarray(centre, dtype=np.float64), float(scale), state)
    ckpt.extra = dict(extra or {}, encoder_sha256=enc.sha256, method="fast")
    ckpt.build_model()  # fails here, not at export, if the parts do not fit
    return ckpt
