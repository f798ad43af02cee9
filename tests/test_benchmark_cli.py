"""The benchmark scripts are command lines like ``python -m reference``: a bad flag is refused
before any work, in one line ``error: --flag: ...`` with exit status 2 (``reference.cli``).

Each row runs a script's ``main(argv)`` in-process with every expensive step of the library
replaced by one that fails the test if called, so a refusal that came after some work shows."""

import os
import stat
import sys
import tempfile

import pytest
from test_benchmarks import _load

from reference import builder, cli, experiments, heldout, ict, io, oracle, volumetric
from reference.errors import InputError


class Worked(Exception):
    """An expensive step was reached."""


def _work(name):
    def step(*args, **kwargs):
        raise Worked(name)

    return step


@pytest.fixture
def no_work(monkeypatch):
    """The library's expensive entry points, and the scripts' own, raising :class:`Worked`."""
    from data_small import make_face

    for module, names in ((io, ("load", "load_default")), (heldout, ("make_heldout",)), (ict, ("from_ict",)),
                          (builder, ("build",)), (volumetric, ("build_volumetric",)),
                          (experiments, ("make_setup",)), (make_face, ("make_face",)), (oracle, ("check",))):
        for name in names:
            monkeypatch.setattr(module, name, _work(f"{module.__name__}.{name}"))

    def load(script):
        module = _load(script)
        for name in ("measure", "measure_render", "in_subprocess", "pages"):  # bench_scale's, report's
            if hasattr(module, name):
                monkeypatch.setattr(module, name, _work(f"{script}.{name}"))
        return module

    return load


class Paths:
    """The files and folders the rows name: ``tmp``, ``file`` (a text file), ``unwritable`` (a
    folder no file can be written into) and ``rig`` (the ICT rig; the row is skipped without it)."""

    def __init__(self, tmp):
        self.tmp = tmp
        self.file = tmp / "notes.txt"
        self.file.write_text("not a rig\n")

    @property
    def unwritable(self):
        folder = self.tmp / "read_only"
        folder.mkdir(exist_ok=True)
        folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
        for candidate in (folder, "/sys"):  # root writes into a read-only folder; /sys refuses it too
            try:
                fd, name = tempfile.mkstemp(dir=candidate)
            except OSError:
                return candidate
            os.close(fd)
            os.unlink(name)
        pytest.skip("no folder here refuses a file")

    @property
    def rig(self):
        from conftest import ICT_PATH

        if not ICT_PATH.exists():
            pytest.skip(f"the ICT face rig is not at {ICT_PATH}")
        return str(ICT_PATH)


def j(folder, name):
    return os.path.join(str(folder), name)


CASES = [  # (script, argv, phrase)
    ("bench_render", lambda p: ["--controls", "-3"], "--controls: expected an integer > 0, got '-3'"),
    ("bench_render", lambda p: ["--width", "0"], "--width: expected an integer > 0"),
    ("bench_render", lambda p: ["--height", "540.5"], "--height: expected an integer > 0"),
    ("bench_render", lambda p: ["--repeat", "0"], "--repeat"),
    ("bench_render", lambda p: ["--model", "huge"], "--model: invalid choice: 'huge'"),
    ("bench_render", lambda p: ["--colour"], "unrecognized arguments: --colour"),
    ("bench_render", lambda p: ["--json", j(p.unwritable, "r.json")], "--json: cannot write into"),
    ("bench_memory", lambda p: ["--columns", "0"], "--columns: expected an integer > 0, got '0'"),
    ("bench_memory", lambda p: ["--json", j(p.unwritable, "m.json")], "--json: cannot write into"),
    ("bench_capture", lambda p: ["--frames", "0"], "--frames: expected an integer > 0, got '0'"),
    ("bench_capture", lambda p: ["--models", "blendshape,clay"], "--models: unknown clay (known: blendshape, muscle)"),
    ("bench_capture", lambda p: ["--workers", "1,0"], "--workers: expected an integer > 0, got '0'"),
    ("bench_capture", lambda p: ["--size", "320"], "--size: expected WIDTHxHEIGHT"),
    ("bench_capture", lambda p: ["--ict", j(p.tmp, "none.npz")], "--ict: no file at"),
    ("bench_capture", lambda p: ["--sequence", str(p.tmp)], "--sequence: no sequence folder at"),
    ("bench_capture", lambda p: ["--frames", "12", "--fit", "10-14"], "'10-14' is outside the sequence's frames 0-11"),
    ("bench_capture", lambda p: ["--json", j(p.unwritable, "c.json")], "--json: cannot write into"),
    ("bench_contact", lambda p: ["--model", "tiny", "--poses", "press,grin"], "--poses: unknown grin (known: press"),
    ("bench_contact", lambda p: ["--ict", p.rig, "--poses", "press_jaw"], "--poses: unknown press_jaw (known: press, "
                                                                         "close_open"),
    ("bench_contact", lambda p: ["--lips", "pairs"], "unrecognized arguments: --lips"),
    ("bench_contact", lambda p: ["--step", "nan"], "--step: expected a finite number > 0, got 'nan'"),
    ("bench_contact", lambda p: ["--tol=-1e-9"], "--tol: expected a finite number > 0"),
    ("bench_contact", lambda p: ["--ict", j(p.tmp, "none.npz")], "--ict: no file at"),
    ("bench_contact", lambda p: ["--ict", str(p.tmp)], "is a folder, not a file"),
    ("bench_contact", lambda p: ["--json", j(p.unwritable, "c.json")], "--json: cannot write into"),
    ("bench_contact", lambda p: ["--json", j(p.tmp / "no", "c.json")], "--json: no folder"),
    ("bench_contact", lambda p: ["--json", str(p.tmp)], "is a folder; expected a file name"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--targets", "mouthBogus"], "--targets: unknown mouthBogus"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--targets", "jawOpen"], "--targets: unknown jawOpen (known: "
                                                                                 "mouthRollLower"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--targets", ","], "--targets: no name given"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--strengths", "1,inf"], "--strengths: expected a finite "
                                                                                "number > 0, got 'inf'"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--iterations", "0"], "--iterations"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--models", "free,linear"], "--models: unknown linear"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--skin-bending", "-1"], "--skin-bending: expected a finite "
                                                                                 "number >= 0"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--skin-stiffness", "0"], "--skin-stiffness"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--track-stiffness", "x"], "--track-stiffness"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--lip-fill", "glue"], "--lip-fill: invalid choice"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--json", j(p.unwritable, "rows.json")], "--json: cannot "
                                                                                                  "write into"),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--json", j(p.tmp, "rows.npz")], "the surfaces' .npz"),
    ("bench_heldout", lambda p: ["--ict", j(p.tmp, "none.npz")], "--ict: no file at"),
    ("bench_reach", lambda p: ["--ict", p.rig, "--held-out", "mouthBogus"], "--held-out: unknown mouthBogus"),
    ("bench_reach", lambda p: ["--ict", p.rig, "--held-out", "mouthFrown_L", "--targets", "mouthLeft"],
     "mouthLeft not held out of the rig (held out: mouthFrown_L)"),
    ("bench_reach", lambda p: ["--ict", str(p.file)], "not a readable npz"),
    ("bench_reach", lambda p: ["--ict", j(p.tmp, "none.npz")], "--ict: no file at"),
    ("bench_reach", lambda p: ["--strengths", "0"], "--strengths: expected a finite number > 0, got '0'"),
    ("bench_reach", lambda p: ["--track-stiffness", "-2"], "--track-stiffness"),
    ("bench_reach", lambda p: ["--model", "small"], "--model: invalid choice"),
    ("bench_reach", lambda p: ["--controls", "loose"], "--controls: invalid choice"),
    ("bench_ict_evaluation", lambda p: ["--ict", j(p.tmp, "none.npz")], "--ict: no file at"),
    ("bench_ict_evaluation", lambda p: ["--model", "huge"], "--model: invalid choice"),
    ("bench_physics", lambda p: ["--columns", "20"], "--columns: expected an odd number of grid columns >= 15"),
    ("bench_physics", lambda p: ["--layers", "0"], "--layers"),
    ("bench_physics", lambda p: ["--model", "huge"], "--model: invalid choice"),
    ("bench_physics", lambda p: ["--json", j(p.tmp / "no", "p.json")], "--json: no folder"),
    ("bench_poisson", lambda p: ["--columns", "7"], "--columns: expected an odd number of grid columns >= 15"),
    ("bench_poisson", lambda p: ["--layers", "-1"], "--layers"),
    ("bench_resolve", lambda p: ["--model", "huge"], "--model: invalid choice"),
    ("bench_resolve", lambda p: ["--json", str(p.tmp)], "is a folder; expected a file name"),
    ("bench_sensitivities", lambda p: ["--fd", "-1"], "--fd: expected an integer >= 0, got '-1'"),
    ("bench_sensitivities", lambda p: ["--model", "huge"], "--model: invalid choice"),
    ("bench_sensitivities", lambda p: ["--json", j(p.unwritable, "s.json")], "--json: cannot write into"),
    ("bench_threads", lambda p: ["--threads", "2"], "--threads: expected at least two different counts, got 2"),
    ("bench_threads", lambda p: ["--threads", "1,0"], "--threads: expected an integer > 0, got '0'"),
    ("bench_threads", lambda p: ["--modes", "cnr,fast"], "--modes: unknown fast (known: invariant"),
    ("bench_threads", lambda p: ["--rounds", "0"], "--rounds: expected an integer > 0"),
    ("bench_threads", lambda p: ["--json", j(p.unwritable, "t.json")], "--json: cannot write into"),
    ("bench_scale", lambda p: ["--sizes", "150k,3M"], "--sizes: unknown 3M (known: 30k"),
    ("bench_scale", lambda p: ["--columns", "15", "16"], "--columns: expected an odd number of grid columns >= 15"),
    ("bench_scale", lambda p: ["--shapes", "20,0"], "--shapes: expected an integer > 0, got '0'"),
    ("bench_scale", lambda p: ["--render-size", "1920by1080"], "--render-size: expected WIDTHxHEIGHT"),
    ("bench_scale", lambda p: ["--render-size", "0x1080"], "--render-size"),
    ("bench_scale", lambda p: ["--strength", "nan"], "--strength"),
    ("bench_scale", lambda p: ["--fd-columns", "-1"], "--fd-columns"),
    ("bench_scale", lambda p: ["--tracks", "edge"], "--tracks: invalid choice"),
    ("bench_scale", lambda p: ["--json", j(p.unwritable, "scale.json")], "--json: cannot write into"),
    ("report", lambda p: ["--out", "x"], "unrecognized arguments: --out x"),
    ("bench_oracle", lambda p: ["--repeat", "0"], "--repeat: expected an integer > 0"),
    ("bench_oracle", lambda p: ["--backend", j(p.tmp, "missing.py")], "--backend: no file"),
    ("bench_oracle", lambda p: ["--json", j(p.unwritable, "o.json")], "--json: cannot write into"),
]


@pytest.mark.parametrize("script, argv, phrase", CASES, ids=[f"{row[0]} {row[2][:40]}" for row in CASES])
def test_a_bad_flag_is_refused_in_one_line_before_any_work(no_work, tmp_path, capsys, script, argv, phrase):
    args = argv(Paths(tmp_path))
    main = no_work(script).main
    with pytest.raises(SystemExit) as stop:
        main(args)
    assert stop.value.code == 2
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), out.err
    assert phrase in lines[0], lines[0]
    assert "usage" not in out.err and "Traceback" not in out.err + out.out


GOOD = [  # flags that pass: the script goes on to its work (the rows above are refused before it)
    ("bench_render", lambda p: ["--model", "tiny", "--controls", "3", "--json", j(p.tmp, "r.json")]),
    ("bench_contact", lambda p: ["--model", "tiny", "--poses", "press", "--json", j(p.tmp, "c.json")]),
    ("bench_heldout", lambda p: ["--ict", str(p.file), "--targets", "mouthLeft", "--json", j(p.tmp, "rows.json")]),
    ("bench_reach", lambda p: ["--model", "tiny"]),
    ("bench_ict_evaluation", lambda p: ["--model", "tiny"]),
    ("bench_physics", lambda p: ["--columns", "15", "--model", "tiny", "--json", j(p.tmp, "p.json")]),
    ("bench_poisson", lambda p: ["--columns", "15"]),
    ("bench_resolve", lambda p: ["--model", "tiny", "--json", j(p.tmp, "r.json")]),
    ("bench_sensitivities", lambda p: ["--model", "tiny", "--fd", "2", "--json", j(p.tmp, "s.json")]),
    ("bench_threads", lambda p: ["--model", "tiny", "--threads", "1,2,2", "--json", j(p.tmp, "t.json")]),
    ("bench_scale", lambda p: ["--columns", "15", "--shapes", "20", "--in-process", "--json", j(p.tmp, "s.json")]),
    ("bench_scale", lambda p: ["--sizes", "30k", "--shapes", "20", "--json", j(p.tmp, "s.json")]),
    ("report", lambda p: []),
    ("bench_capture", lambda p: ["--model", "tiny", "--frames", "2", "--json", j(p.tmp, "c.json")]),
    ("bench_oracle", lambda p: ["--cases", "rig_*", "--repeat", "1", "--json", j(p.tmp, "o.json")]),
]


@pytest.mark.parametrize("script, argv", GOOD, ids=[f"{row[0]} {i}" for i, row in enumerate(GOOD)])
def test_good_flags_reach_the_work(no_work, tmp_path, script, argv):
    with pytest.raises(Worked):
        no_work(script).main(argv(Paths(tmp_path)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]  # the folders were tested, nothing left


def test_the_command_line_refuses_a_bad_flag_in_one_line(capsys):
    """``python -m reference`` parses with the same parser: argparse's own refusals are one line too."""
    from reference.__main__ import main

    for argv, phrase in ((["demo", "--strength", "abc"], "--strength: invalid float value: 'abc'"),
                         (["demo", "--colour"], "unrecognized arguments: --colour"),
                         (["oracle", "check", "--dtype", "float16"], "--dtype: invalid choice: 'float16'"),
                         (["paint"], "invalid choice: 'paint'")):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count("\n") == 1 and err.startswith("error: ") and phrase in err, err


def test_run_gives_a_refusal_one_line_and_status_2(capsys, monkeypatch):
    def refuses(argv):
        raise InputError(f"--thing: expected a thing,\n got {argv}")

    with pytest.raises(SystemExit) as stop:
        cli.run(refuses, ["x"])
    assert stop.value.code == 2 and capsys.readouterr().err == "error: --thing: expected a thing, got ['x']\n"
    with pytest.raises(SystemExit) as stop:
        cli.run(lambda argv: [{"rows": 1}], [])  # a benchmark returns its rows: success
    assert stop.value.code == 0
    monkeypatch.setattr(sys, "argv", ["script", "--a"])
    with pytest.raises(SystemExit) as stop:
        cli.run(lambda argv: 1 if argv == ["--a"] else 0)  # the script's own arguments by default
    assert stop.value.code == 1

    def bug(argv):
        raise KeyError("a bug, not a refusal")

    with pytest.raises(KeyError):  # the library's bugs are not dressed as refusals
        cli.run(bug, [])
