"""Each benchmark script runs (on the tiny face, seconds); the numbers are the scripts' to print,
not the tests' to time (this machine is shared and noisy)."""

import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ict_evaluation_benchmark_runs_on_the_tiny_face(capsys):
    _load("bench_ict_evaluation").main(["--model", "tiny"])
    out = capsys.readouterr().out
    assert out.count("converged True") == 2  # both teeth placements solve
    assert "a fit's evaluation" in out and "Newton steps" in out
