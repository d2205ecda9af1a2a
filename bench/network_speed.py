"""Network speed on CPU: the straightforward layer form (before) against the fast form (after).

Both compute the same function with the same weights (`SoarNet.set_reference`). Measures
torch forward and forward + backward on reduced os1-32-512 frames of data/synth/town/01
(procedural scans without the data), torch forward and onnxruntime inference on simulated
os1-128 scans, onnxruntime at 1 and 2 threads; medians over repeats taken in turns
(before, after, before, ...) so both forms see the same machine load; and the largest
offset difference between the two forms. Writes bench/results/network_speed.json.

    .venv/bin/python bench/network_speed.py [--repeats 5] [--config cpu] [--form soar]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from soar_paper.export import export_onnx
from soar_paper.geometry import preprocess
from soar_paper.nn.config import named_config
from soar_paper.nn.model import SoarNet
from soar_paper.nn.predict import to_tensors

RESULTS = Path(__file__).resolve().parent / "results" / "network_speed.json"


def reduced_scans(count: int) -> list[np.ndarray]:
    path = Path("data/synth/town/01")
    if path.is_dir():
        from soar.data.sequence import open_sequence

        seq = open_sequence(path)
        return [seq[i].points for i in range(0, len(seq), max(1, len(seq) // count))][:count]
    from soar_paper.geometry.procedural import ProceduralScene

    sc, rng = ProceduralScene.make(seed=0), np.random.default_rng(0)
    return [sc.scan(rng)[0] for _ in range(count)]


def paired_medians(fns: dict[str, Callable[[], None]], repeats: int) -> dict[str, float]:
    """Median seconds of each function, run in turns so both forms see the same machine load."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for fn in fns.values():
        fn()  # warm-up: allocator, first-call dispatch
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def torch_figures(net: SoarNet, reduced: list[dict], large: list[dict], repeats: int) -> dict:
    def fwd(xs: list[dict], ref: bool) -> None:
        net.set_reference(ref)
        with torch.no_grad():
            for x in xs:
                net(x)

    def fwd_bwd(ref: bool) -> None:
        net.set_reference(ref)
        for x in reduced:
            net.zero_grad(set_to_none=True)
            net(x).abs().mean().backward()

    out: dict[str, dict[str, float]] = {"before": {}, "after": {}}
    for name, make, count, reps in (
        ("forward_reduced_ms", lambda r: lambda: fwd(reduced, r), len(reduced), repeats),
        ("forward_backward_reduced_ms", lambda r: lambda: fwd_bwd(r), len(reduced), repeats),
        ("forward_os1_128_ms", lambda r: lambda: fwd(large, r), len(large), max(1, repeats // 2)),
    ):
        print(f"torch {name} ...", flush=True)
        med = paired_medians({"before": make(True), "after": make(False)}, reps)
        for label, sec in med.items():
            out[label][name] = 1e3 * sec / count
    return out


def ort_figures(paths: dict[str, Path], names: list[str], reduced: list, large: list, repeats: int) -> dict:
    import onnxruntime as ort

    out: dict[str, dict[str, float]] = {k: {} for k in paths}
    for threads in (1, 2):
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
        sessions = {
            k: ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"]) for k, p in paths.items()
        }
        for label, arrays, reps in (("reduced", reduced, repeats), ("os1_128", large, max(1, repeats // 2))):
            print(f"onnxruntime {label} {threads} threads ...", flush=True)

            def run(sess, arrays=arrays) -> Callable[[], None]:
                return lambda: [sess.run(["offsets"], {n: a[n] for n in names}) for a in arrays]

            med = paired_medians({k: run(s) for k, s in sessions.items()}, reps)
            for k, sec in med.items():
                out[k][f"ort_{label}_{threads}t_ms"] = 1e3 * sec / len(arrays)
    return out


def torch_top_ops(net: SoarNet, x: dict, ref: bool, count: int = 6) -> dict[str, float]:
    """Self CPU ms of the costliest torch ops in one forward."""
    from torch.profiler import ProfilerActivity, profile

    net.set_reference(ref)
    with torch.no_grad(), profile(activities=[ProfilerActivity.CPU]) as prof:
        net(x)
    ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:count]
    return {e.key: round(e.self_cpu_time_total / 1e3, 1) for e in ops}


def ort_top_ops(path: Path, feed: dict, count: int = 6) -> dict[str, float]:
    """Kernel ms per op type of the costliest onnxruntime ops in one run (after a warm-up run)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.enable_profiling = 1, True
    so.profile_file_prefix = str(path.with_suffix(""))
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    sess.run(["offsets"], feed)
    sess.run(["offsets"], feed)
    events = json.loads(Path(sess.end_profiling()).read_text())
    last = [e for e in events if e.get("name") == "model_run"][-1]["ts"]
    per_op: dict[str, float] = {}
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time") and e["ts"] >= last:
            per_op[e["args"]["op_name"]] = per_op.get(e["args"]["op_name"], 0.0) + e["dur"] / 1e3
    return {k: round(v, 1) for k, v in sorted(per_op.items(), key=lambda kv: -kv[1])[:count]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--form", default="soar")
    ap.add_argument("--reduced", type=int, default=2, help="reduced frames per measurement")
    ap.add_argument("--large", type=int, default=2, help="os1-128 scans per measurement")
    args = ap.parse_args()
    torch.set_num_threads(1)  # the shared machine: one thread is the reproducible figure

    from soar.data.samples import simulate_scans

    model_cfg, geom = named_config(args.config, form=args.form)
    large_pts, _ = simulate_scans(args.large, sensor_preset="os1-128", seed=3)
    geo_r = [preprocess(p, geom) for p in reduced_scans(args.reduced)]
    geo_l = [preprocess(p, geom) for p in large_pts]
    torch.manual_seed(0)
    net = SoarNet(model_cfg, geom, target_scale=150.0)
    names = list(net.input_names)
    arr_r, arr_l = [g.as_arrays() for g in geo_r], [g.as_arrays() for g in geo_l]
    ten_r, ten_l = [to_tensors(a, names) for a in arr_r], [to_tensors(a, names) for a in arr_l]

    with torch.no_grad():
        diff = max(
            float((net.set_reference(True)(x) - net.set_reference(False)(x)).abs().max())
            for x in ten_r + ten_l
        )
    result: dict = {
        "config": args.config,
        "form": args.form,
        "torch_threads": 1,
        "repeats": args.repeats,
        "load_average_start": os.getloadavg()[0],
        "tokens_reduced": np.mean([g.tokens_per_level for g in geo_r], axis=0).round().astype(int).tolist(),
        "tokens_os1_128": np.mean([g.tokens_per_level for g in geo_l], axis=0).round().astype(int).tolist(),
        "max_abs_offset_diff_m": diff,
        "target_scale_m": 150.0,
    }
    figs = torch_figures(net.train(), ten_r, ten_l, args.repeats)
    net.eval()
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for label, ref in (("before", True), ("after", False)):
            exp = export_onnx(net.set_reference(ref), geom, Path(tmp) / f"{label}.onnx")
            figs[label]["onnx_parity_m"] = exp.parity_max_abs_m
            paths[label] = exp.onnx_path
        for label, f in ort_figures(paths, names, arr_r, arr_l, args.repeats).items():
            figs[label] |= f
        print("profiles ...", flush=True)
        feed = {n: arr_l[0][n] for n in names}
        top = {label: {"torch_forward_os1_128": torch_top_ops(net, ten_l[0], label == "before"),
                       "ort_os1_128_1t": ort_top_ops(paths[label], feed)} for label in paths}  # fmt: skip
    for label in ("before", "after"):
        result[label] = {k: round(v, 6 if "parity" in k else 1) for k, v in figs[label].items()}
    result["top_ops_ms"] = top
    result["load_average_end"] = os.getloadavg()[0]
    result["speedup"] = {k: round(result["before"][k] / result["after"][k], 2) for k in result["after"]
                         if k.endswith("_ms")}  # fmt: skip
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
