"""The shipped encoder: it loads, its checksum matches, it fits SoarNet and stays small."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from soar.fastmap.encoder import (
    ASSET_DIR,
    ENCODER_FILE,
    load_encoder,
    random_encoder,
    save_encoder,
    sha256_of,
    shipped_encoder_path,
)
from soar.nn.config import named_config


def test_shipped_encoder_loads_and_checksum_matches() -> None:
    path = shipped_encoder_path()
    assert path.is_file(), "the shipped encoder is missing"
    assert path.stat().st_size <= 10 * 1024 * 1024
    expected = (ASSET_DIR / (ENCODER_FILE + ".sha256")).read_text().split()[0]
    assert sha256_of(path) == expected
    enc = load_encoder()
    assert enc.sha256 == expected
    net = enc.build()
    assert not any(k.startswith("head.") for k in enc.state_dict)
    # its weights are the ones in the file, not a fresh initialisation
    for k, v in enc.state_dict.items():
        assert torch.equal(net.state_dict()[k], v), k


def test_shipped_encoder_has_its_reproduction_record() -> None:
    info = json.loads((ASSET_DIR / "encoder.json").read_text())
    assert info["command"].startswith("soar encoder train")
    assert info["sha256"] == load_encoder().sha256
    assert info["train_seconds"] > 0 and info["steps"] > 0
    assert all(int(s.split("-")[1]) >= 1000 for s in info["scenes"])  # never the benchmark's seeds


def test_tampered_encoder_is_refused(tmp_path: Path) -> None:
    copy = tmp_path / ENCODER_FILE
    shutil.copyfile(shipped_encoder_path(), copy)
    shutil.copyfile(ASSET_DIR / (ENCODER_FILE + ".sha256"), tmp_path / (ENCODER_FILE + ".sha256"))
    load_encoder(copy)
    with copy.open("r+b") as f:
        f.seek(-8, 2)
        f.write(b"\0" * 8)
    with pytest.raises(ValueError, match="sha256"):
        load_encoder(copy)
    with pytest.raises(FileNotFoundError):
        load_encoder(tmp_path / "missing.pt")


def test_save_load_roundtrip_and_mismatch(tmp_path: Path) -> None:
    m, g = named_config("cpu")
    enc = random_encoder(m, g, seed=3)
    digest = save_encoder(tmp_path / "e.pt", enc)
    back = load_encoder(tmp_path / "e.pt")
    assert back.sha256 == digest and back.model_config == m
    net = back.build(head_width=64, head_layers=2)
    assert net.cfg.head_width == 64
    back.state_dict.pop(next(iter(back.state_dict)))
    with pytest.raises(ValueError, match="do not fit"):
        back.build()
