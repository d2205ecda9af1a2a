"""The command line reads what a pilot types: negative first components of list flags."""

from __future__ import annotations

import json

import pytest

from soar_client.cli import _query_args, parse_args


def test_negative_first_values_are_values_not_options() -> None:
    # argparse took "-0.07,0.00,-1.00" for an unknown option and refused the command.
    args = parse_args(["localize", "--map", "demo", "--gravity", "-0.07,0.00,-1.00", "scan.bin"])
    assert args.gravity == "-0.07,0.00,-1.00" and args.scan == "scan.bin"
    prior = _query_args(args)
    assert prior["gravity"] == pytest.approx((-0.07, 0.0, -1.0))
    args = parse_args(["stream", "--map", "demo", "--roll-pitch", "-1,2", "scans/"])
    assert _query_args(args)["roll_pitch_deg"] == pytest.approx((-1.0, 2.0))
    args = parse_args(
        ["localize", "--map", "demo", "--pose-prior", "-12.5,3,40", "--pose-sigma-m", "15", "s.bin"]
    )
    prior = _query_args(args)
    assert prior["pose_prior"] == pytest.approx((-12.5, 3.0, 40.0)) and prior["pose_sigma_m"] == 15.0
    assert prior["prepare"] is True and prior["encoding"] is None  # the defaults, as the client's
    # The = form and positive values are untouched; a real unknown option still fails.
    assert parse_args(["localize", "--map", "d", "--gravity=-1,0,0", "s.bin"]).gravity == "-1,0,0"
    with pytest.raises(SystemExit):
        parse_args(["localize", "--map", "d", "--gravity", "--json", "s.bin"])


def test_json_output_is_json_that_strict_parsers_read() -> None:
    """`replay --json` wrote Python's bare NaN for an error with no truth (Node's parser refused it)."""
    from soar_client.jsontext import json_text

    def strict(constant: str) -> None:
        raise ValueError(f"not JSON: {constant}")

    row = {"scan": "0001", "error_m": float("nan"), "latency_ms": 12.5, "angles": [1.0, float("inf")]}
    parsed = json.loads(json_text(row), parse_constant=strict)
    assert parsed == {"scan": "0001", "error_m": None, "latency_ms": 12.5, "angles": [1.0, None]}
