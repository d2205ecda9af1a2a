"""The network's evaluation step (predict -> solver) plugged into the shared evaluation."""

from __future__ import annotations

from pathlib import Path

import pytest
from soar_paper.evaluate import correspondence_frame
from test_evaluate import GroundTruthPredictor, _write_sequence

from soar.data.sequence import open_sequence
from soar.evaluate import evaluate_sequence


def test_own_solver_through_the_shared_evaluation(tmp_path: Path) -> None:
    poses = _write_sequence(tmp_path / "03", frames=3)
    seq = open_sequence(tmp_path / "03")
    summary, frames = evaluate_sequence(
        GroundTruthPredictor(poses), seq, frame_fn=correspondence_frame("own"), progress=False
    )
    assert summary["sr"] == pytest.approx(1.0) and set(frames[0]["timings_ms"]) == {"predict", "solver"}


def test_open3d_solver_choice(tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    poses = _write_sequence(tmp_path / "03", frames=3)
    seq = open_sequence(tmp_path / "03")
    summary, _ = evaluate_sequence(
        GroundTruthPredictor(poses), seq, frame_fn=correspondence_frame("open3d"), progress=False
    )
    assert summary["sr"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unknown solver"):
        correspondence_frame("magic")
