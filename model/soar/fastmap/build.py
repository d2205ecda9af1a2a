"""The fast map build: shared encoder -> feature buffer -> head -> an ordinary checkpoint.

``soar map build --method fast`` runs these phases, then the usual export -> calibrate ->
evaluate -> package of ``soar.mapbuild.package_checkpoint``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from soar.fastmap.head import HeadOptions


@dataclass
class FastOptions:
    encoder: str | None = None  # encoder file; None = the shipped one
    copies: int = 1  # buffer passes: the clean frames plus augmented copies
    head: HeadOptions = field(default_factory=HeadOptions)
    threads: int = 2
    seed: int = 0
    head_norm: bool = True  # the head reads normalised features (SoarNet.head_features)


RANDOM_ENCODERS = {"random": {}, "random-xyz": {"xyz_input": True}}


def resolve_encoder(spec: str | None, seed: int = 0) -> Any:
    """An encoder file, the shipped one (None), or an untrained baseline of the shipped
    encoder's configuration: ``random``, or ``random-xyz`` (the xyz-input ablation)."""
    from dataclasses import replace

    from soar.fastmap.encoder import load_encoder, random_encoder

    if spec in RANDOM_ENCODERS:
        shipped = load_encoder()
        model = replace(shipped.model_config, **RANDOM_ENCODERS[spec])
        return random_encoder(model, shipped.geometry_config, seed=seed)
    return load_encoder(spec)


def build_fast_checkpoint(
    source: Any, opts: FastOptions, work: Path, timings: dict[str, float]
) -> tuple[Any, dict]:
    """(assembled checkpoint, training summary) from a frame source (``load(i)``, ``len``)."""
    import torch

    from soar.buildsteps import Phase
    from soar.fastmap.assemble import assemble
    from soar.fastmap.buffer import extract_buffer, scene_centre
    from soar.fastmap.head import buffer_error, train_head

    torch.set_num_threads(opts.threads)
    work.mkdir(parents=True, exist_ok=True)
    enc = resolve_encoder(opts.encoder, opts.seed)
    net = enc.build(head_norm=opts.head_norm)
    with Phase(timings, "features"):
        centre, scale = scene_centre(source, enc.geometry_config)
        buf = extract_buffer(net, source, centre, copies=opts.copies, seed=opts.seed)
    with Phase(timings, "head"):
        head, info = train_head(buf, scale, opts.head)
    info["buffer_rows"] = len(buf)
    info["buffer_median_err_m"] = buffer_error(head, buf, scale)
    summary = {
        "method": "fast",
        "encoder_sha256": enc.sha256,
        "encoder_steps": enc.extra.get("steps"),
        "copies": opts.copies,
        "head_norm": opts.head_norm,
        "head": asdict(opts.head),
        "head_fit": info,
    }
    ckpt = assemble(enc, head, centre, scale, {"training": summary}, head_norm=opts.head_norm)
    return ckpt, summary
