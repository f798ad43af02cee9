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


def test_scale_benchmark_runs_on_the_tiny_face(tmp_path, capsys):
    out_json = tmp_path / "scale.json"
    rows = _load("bench_scale").main(["--columns", "15", "--shapes", "20,24", "--in-process", "--fd-columns", "1",
                                      "--json", str(out_json)])
    out = capsys.readouterr().out
    assert [r["shapes"] for r in rows] == [20, 24] and all(r["message"].startswith("converged") for r in rows)
    assert all(r["jacobian_fd_error"] < 1e-3 and r["adjoint_vs_forward"] < 1e-8 for r in rows)
    assert "growth exponents" not in out  # one size: no slope to fit
    import json

    saved = json.loads(out_json.read_text())
    assert len(saved["rows"]) == 2 and saved["machine"]["cpus"] >= 1
