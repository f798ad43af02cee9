"""Each benchmark script runs (on the tiny face, seconds); the numbers are the scripts' to print,
not the tests' to time (this machine is shared and noisy)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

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
    import json

    out_json = tmp_path / "scale.json"
    rows = _load("bench_scale").main(["--columns", "15", "--shapes", "24", "--in-process", "--fd-columns", "1",
                                      "--render-size", "320x240", "--render-vertices", "3000", "--json", str(out_json)])
    out = capsys.readouterr().out
    (row,) = rows
    assert row["shapes"] == 24 and row["message"].startswith("converged") and row["newton"] >= 1
    assert row["jacobian_fd_error"] < 1e-3 and row["adjoint_vs_forward"] < 1e-8
    assert row["stiffness_jax"] is None or row["stiffness_jax_difference"] < 1e-12
    assert row["fit_rms_after_mm"] < row["fit_rms_before_mm"]  # the fit iteration moved toward its target
    # every backend factorised and solved the Jacobian-wide block, and they agree
    assert set(row["block_solve_by"]) == set(row["factor_by"]) and "splu" in row["factor_by"]
    assert all(v < 1e-10 for v in row.get("backend_difference", {}).values())
    assert len(row.get("backend_difference", {})) == len(row["factor_by"]) - 1
    assert "growth exponents" not in out  # one size: no slope to fit
    assert "render of a" in out and "-vertex" in out
    saved = json.loads(out_json.read_text())
    assert len(saved["rows"]) == 1 and len(saved["renders"]) == 1 and saved["machine"]["cpus"] >= 1


@pytest.mark.slow  # two processes, about 15 s here; tests/test_linalg.py checks the bits on its own
def test_threads_benchmark_runs_on_the_tiny_face(tmp_path):
    import json

    out_json = tmp_path / "threads.json"
    result = _load("bench_threads").main(["--model", "tiny", "--rounds", "1", "--repeats", "1", "--modes",
                                          "invariant,cnr", "--json", str(out_json)])
    assert result["backend"] == "pardiso" and result["threads"] == [1, 2] and result["columns"] == 26
    across = result["modes"]["invariant"]["across_threads"]["1-2"]
    assert across["dX_dp"]["bitwise"] and across["X"]["bitwise"] and across["dX_dp"]["max_abs"] == 0.0
    # unpadded, the 26 columns' shares of 13 on two threads end in a remainder solved otherwise
    unpadded = result["modes"]["cnr"]["across_threads"]["1-2"]["dX_dp"]
    assert not unpadded["bitwise"] and 0 < unpadded["max_rel"] < 1e-12
    assert result["rhs_groups"]["4"] == "====" and result["rhs_groups"]["5"] == "====x"
    assert result["ratio"]["cnr"]["2"]["paired"] and result["ratio"]["cnr"]["2"]["jacobian_s"] > 0
    saved = json.loads(out_json.read_text())
    assert saved["modes"].keys() == {"invariant", "cnr"} and "same_threads" not in saved["modes"]["cnr"]


def test_scale_benchmark_fits_growth_exponents():
    bench = _load("bench_scale")
    rows = [{"tets": 1000, "solve": 2.0, "peak_gb": 1.0}, {"tets": 8000, "solve": 16.0, "peak_gb": 1.0},
            {"tets": 64000, "solve": 128.0, "peak_gb": 1.0}]
    e = bench.exponents(rows, ["solve", "peak_gb", "jacobian"])
    assert abs(e["solve"] - 1.0) < 1e-12 and abs(e["peak_gb"]) < 1e-12 and "jacobian" not in e


def test_heldout_benchmark_runs_one_target_without_the_muscle_model(ict_path, tmp_path, capsys):
    import json

    import pytest

    pytest.importorskip("tetgen")
    out = tmp_path / "rows.json"
    rows = _load("bench_heldout").main(["--ict", str(ict_path), "--targets", "mouthStretch_R", "--strengths", "0.5",
                                        "--models", "free,bounded", "--json", str(out), "--skin-stiffness", "10",
                                        "--skin-bending", "0.3"])
    assert [r.model for r in rows] == ["free", "bounded"]
    record = json.loads(out.read_text())
    assert record["options"]["skin_bending"] == 0.3 and record["machine"]["cpus"] >= 1 and record["date"]
    written = record["rows"]
    assert [r["model"] for r in written] == ["free", "bounded"]
    assert [r["mouth_rms"] for r in written] == [r.mouth_rms for r in rows]  # the rows, as fitted
    assert written[1]["outside"] == 0 and written[0]["outside"] > 0  # the bounded fit kept to [0, 1]
    assert 0 < written[0]["mouth_crease"] < written[0]["mouth_rms"]  # a smooth fit: its error is barely creased
    # the controls and the surfaces, to measure a row again without fitting it again
    assert np.array_equal(written[1]["w"], rows[1].w) and written[1]["activations"] is None
    with np.load(out.with_suffix(".npz")) as arrays:
        assert sorted(arrays.files) == ["0_x", "1_x"] and np.array_equal(arrays["1_x"], rows[1].x)
    assert "| mouthStretch_R 0.5 | bounded |" in capsys.readouterr().out


def test_heldout_benchmark_names_a_missing_rig(tmp_path, capsys):
    import pytest

    with pytest.raises(SystemExit) as stop:
        _load("bench_heldout").main(["--ict", str(tmp_path / "nothing.npz")])
    assert stop.value.code == 2 and "--ict: no file at" in capsys.readouterr().err


def test_reach_benchmark_sees_what_direct_activations_add_on_the_tiny_face(capsys):
    # the tiny face's target is made with extra activation: the activations must reach what the
    # controls alone cannot, and the table must say so
    (row,) = _load("bench_reach").main(["--model", "tiny"])
    assert row["muscle"] > 0 and row["moves"] > 0
    assert row["dw+da"] < 0.2 * min(row["dw"], row["da"])  # together they reach the target to first order
    assert row["dw"] < row["muscle"] and row["da"] < row["muscle"]
    assert "| tiny pucker (extra activation) |" in capsys.readouterr().out


def test_reach_benchmark_refuses_a_target_the_rig_was_built_with(ict_path, capsys):
    import pytest

    with pytest.raises(SystemExit) as stop:
        _load("bench_reach").main(["--ict", str(ict_path), "--targets", "mouthLeft,jawOpen"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "jawOpen" in err and "mouthLeft" in err.split("held out:")[1]  # names the wrong one and the choices


def test_heldout_benchmark_passes_the_floor_rule_to_the_anatomy(ict_path, monkeypatch):
    """``--free-floor`` and ``--no-floor-muscles`` reach ``volumetric.build_volumetric``."""
    import pytest

    from reference import heldout

    class Stop(Exception):
        pass

    seen = []

    def spy(model, **options):
        seen.append(options)
        raise Stop

    monkeypatch.setattr(heldout.volumetric, "build_volumetric", spy)
    for extra in ([], ["--free-floor"], ["--no-floor-muscles"]):
        with pytest.raises(Stop):
            _load("bench_heldout").main(["--ict", str(ict_path), "--targets", "mouthStretch_R", *extra])
    assert [o["options"].hung_floor for o in seen] == [True, False, True]
    from reference import builder
    for o in seen[:2]:  # the 17 and the two of the floor of the mouth
        assert list(o["muscles"]) == [*builder.MUSCLES, *builder.FLOOR_OF_MOUTH]
    assert seen[2]["muscles"] is None  # the 17 alone


def test_reach_benchmark_builds_the_rig_without_the_set_it_is_given(ict_path, monkeypatch, capsys):
    """``--held-out`` names the expressions the rig is built without (a set to choose a
    parameter on, other than the report's); ``--targets`` must be among them."""
    import pytest

    from reference import heldout

    class Stop(Exception):
        pass

    seen = []

    def spy(path, names, **options):
        seen.append((tuple(names), options))
        raise Stop

    monkeypatch.setattr(heldout, "make_heldout", spy)
    with pytest.raises(Stop):
        _load("bench_reach").main(["--ict", str(ict_path), "--held-out", "mouthFrown_L,mouthPress_R",
                                   "--track-stiffness", "2"])
    with pytest.raises(Stop):
        _load("bench_reach").main(["--ict", str(ict_path)])
    assert [(names, o["options"].track_stiffness, o["options"].skin_bending) for names, o in seen] == [
        (("mouthFrown_L", "mouthPress_R"), 2.0, heldout.SKIN_BENDING), (heldout.MOUTH_HELD_OUT, 20.0, heldout.SKIN_BENDING)]
    with pytest.raises(SystemExit) as stop:
        _load("bench_reach").main(["--ict", str(ict_path), "--held-out", "mouthFrown_L", "--targets", "mouthLeft"])
    assert stop.value.code == 2 and "mouthLeft" in capsys.readouterr().err


def test_contact_benchmark_runs_on_the_tiny_face(tmp_path, capsys):
    import json

    out = tmp_path / "contact.json"
    rows = _load("bench_contact").main(["--model", "tiny", "--poses", "press", "--json", str(out)])
    (barrier,) = rows
    assert barrier["lips"] == "barrier" and barrier["converged"]
    assert barrier["crossings"] == 0  # by the intersection test, not the barrier's own distances
    assert barrier["trial_converged"] and barrier["trial_crossings"] == 0
    assert 0 < barrier["min_distance_mm"] < 0.5 and barrier["factorisation"] > 0
    assert json.loads(out.read_text())["rows"] == rows
    assert "| tiny | press |" in capsys.readouterr().out


def test_contact_benchmark_refuses_an_unknown_pose(capsys):
    import pytest

    with pytest.raises(SystemExit) as e:
        _load("bench_contact").main(["--model", "tiny", "--poses", "press,grin"])
    assert e.value.code == 2 and "unknown grin" in capsys.readouterr().err


def test_capture_benchmark_runs_on_the_tiny_face(tmp_path, capsys):
    """Two frames, the blendshape rig, one worker: its JSON holds what it printed, and the
    results page reads it."""
    import json

    out = tmp_path / "capture_tiny.json"
    result = _load("bench_capture").main(["--model", "tiny", "--frames", "2", "--size", "80x60", "--models",
                                          "blendshape", "--workers", "1", "--iterations", "2", "--seed", "5",
                                          "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved == json.loads(json.dumps(result)) and saved["sequence"]["seed"] == 5
    (row,) = saved["models"]
    assert row["model"] == "blendshape" and row["frames"] == row["done"] == 2 and not row["failed"]
    assert row["mouth_rms_p90_mm"] >= row["mouth_rms_median_mm"] > 0 and row["controls_used_median"] >= 1
    run = row["runs"]["1"]
    assert run["speedup"] == 1.0 and run["peak_rss_mb_max"] > 10 and run["seconds_per_frame"] > 0
    assert 0 < run["fit_cpu_seconds_per_frame"] < 2 * run["fit_seconds_per_frame"]  # one thread: CPU <= wall
    assert saved["settings"]["iterations"]["shading"] == 2 and "smile" in saved["sequence"]["expressions"]
    assert "| blendshape | 1 |" in capsys.readouterr().out
    page = _load("report").capture_page([out])
    assert "## tiny (tiny face, reported)" in page and "| blendshape | 2 of 2 |" in page and "seed 5" in page


def test_sensitivities_benchmark_runs_on_the_tiny_face(tmp_path, capsys):
    """Its JSON holds what it printed, and the results page reads it."""
    import json

    out = tmp_path / "sensitivities_tiny.json"
    result = _load("bench_sensitivities").main(["--model", "tiny", "--fd", "2", "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved["rows"] == result["rows"] and saved["machine"]["cpus"] >= 1 and saved["date"]
    assert [r["step"] for r in saved["rows"]] == ["solve", "jacobian", "adjoint", "adjoint_kept", "keep",
                                                  "hessian_assembly", "finite_differences"]
    assert saved["fd_columns"] == 2 and saved["controls"] == 26 and saved["fd_error"] < 1e-3
    assert saved["adjoint_vs_forward"] < 1e-8 and saved["newton"] >= 1
    assert "tiny face:" in capsys.readouterr().out
    page = _load("report").sensitivities_page([out])
    assert "## tiny face (`sensitivities_tiny.json`)" in page and "2 columns, scaled to 26" in page


def test_resolve_benchmark_runs_on_the_tiny_face(tmp_path):
    import json

    out = tmp_path / "resolve_tiny.json"
    result = _load("bench_resolve").main(["--model", "tiny", "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved["rows"] == result["rows"] and len(saved["rows"]) == 12 and saved["first"]["newton"] >= 1
    assert all(r["converged"] for r in saved["rows"])
    page = _load("report").resolve_page([out])
    assert "| 0.1 | tangent | adaptive |" in page and "against" in page


def test_physics_benchmark_runs_on_the_tiny_face(tmp_path):
    import json

    out = tmp_path / "physics_tiny.json"
    rows = _load("bench_physics").main(["--model", "tiny", "--columns", "15", "--layers", "1", "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved["rows"] == rows and [r["name"] for r in rows] == ["tiny", "columns=15, layers=1"]
    assert all(r["rate"] > r["loop_rate"] > 0 and r["backend"] in r["factor_by"] for r in rows)
    page = _load("report").physics_page([out])
    assert "| tiny | 5,184 |" in page and "half of one factorisation" in page


def test_render_benchmark_runs_on_the_tiny_face(tmp_path):
    import json

    out = tmp_path / "render_tiny.json"
    result = _load("bench_render").main(["--model", "tiny", "--width", "80", "--height", "60", "--controls", "3",
                                         "--repeat", "1", "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved["rows"] == result["rows"] and saved["covered_pixels"] > 0 and saved["controls"] == 3
    assert [r["step"] for r in saved["rows"]] == ["render", "jacobian", "render_and_jacobian", "linear", "pyramid"]
    both = saved["rows"][2]
    assert both["best"] == saved["rows"][0]["best"] + saved["rows"][1]["best"]
    page = _load("report").render_page([out])
    assert "## tiny face at 80 x 60 (`render_tiny.json`)" in page and "dI/dw for 3 controls" in page

def test_the_heldout_page_tells_each_row_and_the_comparison(tmp_path):
    import json

    def row(target, model, rms, crossings=None):
        r = {"target": target, "strength": 1.0, "model": model, "mouth_rms": rms, "mouth_max": 2 * rms,
             "mouth_crease": 0.01, "used": 3, "of": 19 if model == "muscle" else 53, "outside": 0, "failed": 0,
             "iterations": 5, "seconds": 60.0}
        return r if crossings is None else {**r, "crossings": crossings}

    rows = [row("mouthLeft", "bounded", 0.10), row("mouthLeft", "muscle", 0.08, 0),
            row("mouthClose", "bounded", 0.10), row("mouthClose", "muscle", 0.12, 1)]
    path = tmp_path / "heldout.json"
    path.write_text(json.dumps({"machine": {"cpus": 2, "machine": "x86_64", "python": "3", "numpy": "2"},
                                "date": "today", "options": {"iterations": 5}, "rows": rows}))
    page = _load("report").heldout_page([path])
    assert "| mouthLeft | 1 | muscle | 0.80 | 1.60 | 0.10 | 3 of 19 | 0 | 0 | 5 | 60 | 0 |" in page
    assert "better on 1 of 2 targets; mouthLeft 1: 0.80, mouthClose 1: 1.20." in page
    assert "1 over 2 fits" in page and "Measured today on 2 cores" in page


def test_the_results_pages_are_what_the_report_makes_of_the_result_files():
    report = _load("report")
    made = report.pages()
    assert "contact.md" in made and "| press | barrier |" in made["contact.md"]
    # the four pages docs/library.md links to, in place of the tables it once had typed in
    assert {"sensitivities.md", "resolve.md", "physics.md", "render.md"} <= made.keys()
    for name, text in made.items():
        assert (report.PAGES / name).read_text() == text, f"docs/results/{name} is stale: run benchmarks/report.py"
    readme = (report.ROOT / "README.md").read_text()
    block = report.readme_headline(sorted(report.RESULTS.glob("heldout*.json")))
    assert "| mouthSmile_L |" in block and readme == report.with_headline(readme, block), \
        "README.md's headline of the held-out table is stale: run benchmarks/report.py"


def test_oracle_benchmark_times_both_checks_of_the_same_cases(tmp_path, capsys, monkeypatch):
    import json

    out = tmp_path / "oracle.json"
    bench = _load("bench_oracle")
    monkeypatch.setattr(bench, "_fresh", lambda: None)  # the cases built once, not before each check
    result = bench.main(["--cases", "curve_lengths*,activations*", "--repeat", "1", "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved["same_statuses"] and saved["statuses"]["pass"] == 2  # both checks passed both cases
    assert saved["ratio"] == saved["harnessed_s"] / saved["in_process_s"] and saved["ratio"] > 0
    assert saved["ratio"] == result["ratio"] and "ratio" in capsys.readouterr().out
