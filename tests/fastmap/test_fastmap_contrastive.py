"""The contrastive pretraining objective: world-space matching, the InfoNCE loss, and a real step."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from soar.fastmap.contrastive import PairOptions, info_nce, match_points, pair_table


def test_match_points_finds_mutual_neighbours_within_radius() -> None:
    rng = np.random.default_rng(0)
    wa = rng.uniform(0, 100, (200, 3))
    perm = rng.permutation(200)
    wb = wa[perm] + rng.normal(0, 0.05, (200, 3))
    wb[:50] += 50.0  # these have no partner within the radius
    a, b = match_points(wa, wb, 1.0)
    assert len(a) > 100
    assert np.all(np.linalg.norm(wa[a] - wb[b], axis=1) <= 1.0)
    assert np.all(perm[b] == a)  # the partner found is the true one


def test_pair_table_excludes_self_and_far_frames() -> None:
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 10.0, 100.0]
    table = pair_table(poses, 25.0)
    assert table[0].tolist() == [1] and table[1].tolist() == [0] and table[2].tolist() == []


def test_info_nce_prefers_matching_features() -> None:
    rng = np.random.default_rng(1)
    w = rng.uniform(0, 200, (300, 3))
    base = torch.randn(300, 32)
    opts = PairOptions(anchors=128)
    good, st = info_nce(base, base + 0.01 * torch.randn(300, 32), w, w.copy(), opts, rng)
    bad, _ = info_nce(base, torch.randn(300, 32), w, w.copy(), opts, rng)
    assert st["top1"] > 0.95 and st["matches"] == 128
    assert float(good) < 0.1 * float(bad)
    none, st = info_nce(base, base, w, w + 1000.0, opts, rng)  # no overlap: no signal, no NaN
    assert float(none) == 0.0 and st["matches"] == 0


def test_contrastive_pretraining_runs_resumes_and_writes_an_encoder(tmp_path: Path) -> None:
    from soar.fastmap.encoder import load_encoder
    from soar.fastmap.pretrain import PretrainOptions, pretrain

    opts = PretrainOptions(scenes=1, frames_per_scene=6, steps=2, batch=1, warmup_steps=1, ckpt_every=1)
    info = pretrain(opts, tmp_path, resume=False, progress=False)
    assert info["steps"] == 2 and info["objective"] == "contrastive"
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(np.isfinite(r["loss"]) and r["matches"] > 0 for r in rows)
    more = PretrainOptions(scenes=1, frames_per_scene=6, steps=3, batch=1, warmup_steps=1)
    assert pretrain(more, tmp_path, resume=True, progress=False)["steps"] == 3
    assert load_encoder(tmp_path / "encoder.pt").sha256 == info_sha(tmp_path)


def info_sha(d: Path) -> str:
    return (d / "encoder.pt.sha256").read_text().split()[0]
