"""Files appear whole: a reader that polls a folder while it is written never opens half a file
(``reference.io.atomic_path``: a temporary name in the same folder, then a rename).

:class:`Poller` is that reader; ``tests/test_cli.py`` runs it beside the demo."""

import io as _io
import json
import os
import threading
import time
from pathlib import Path

import pytest

from reference import io


def _opens(name: str, data: bytes) -> str | None:
    """Why ``data`` is not a whole file of its kind (a PNG that PIL decodes to the last pixel, a
    JSON that parses), or None."""
    try:
        if name.endswith(".png"):
            from PIL import Image

            with Image.open(_io.BytesIO(data)) as image:
                image.load()
        elif name.endswith(".json"):
            json.loads(data)
    except Exception as err:  # noqa: BLE001 - any failure to read it is the finding
        return f"{type(err).__name__}: {err}"
    return None


class Poller:
    """Reads every file under its final name (not a dot-file: the temporaries are
    ``.NAME.PID.XXXX.tmp.SUFFIX``) each time it changes, from a thread, while the block runs.

    ``seen[name]`` holds the bytes of every version read; ``unreadable`` the (name, reason) of
    each version that did not open whole; ``temporaries`` the dot-files glimpsed."""

    def __init__(self, folder, every: float = 0.005):
        self.folder, self.every = Path(folder), every
        self.seen, self.unreadable, self.temporaries = {}, [], set()
        self._versions, self._stop = {}, threading.Event()

    def _sweep(self) -> None:
        for entry in os.scandir(self.folder):
            if entry.name.startswith("."):
                self.temporaries.add(entry.name)
                continue
            try:
                st = entry.stat()
                version = (st.st_ino, st.st_size, st.st_mtime_ns)
                if self._versions.get(entry.name) == version:
                    continue
                data = Path(entry.path).read_bytes()
            except FileNotFoundError:  # renamed away between the listing and the read
                continue
            self._versions[entry.name] = version
            self.seen.setdefault(entry.name, []).append(data)
            problem = _opens(entry.name, data)
            if problem:
                self.unreadable.append((entry.name, problem))

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sweep()
            self._stop.wait(self.every)

    def __enter__(self):
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._sweep()

    def partial(self) -> list[str]:
        """The names read, at some moment, with other bytes than the file has at the end (each
        file written once: a part of it)."""
        return sorted(name for name, versions in self.seen.items()
                      if any(v != (self.folder / name).read_bytes() for v in versions))


def _slow_write(path: Path, data: bytes) -> None:
    """Half, a pause a polling reader cannot miss, then the rest."""
    with open(path, "wb") as fh:
        fh.write(data[:len(data) // 2])
        fh.flush()
        time.sleep(0.2)
        fh.write(data[len(data) // 2:])


def test_a_reader_never_sees_part_of_a_file_written_through_atomic_path(tmp_path):
    data = json.dumps({"rows": list(range(20000))}).encode()
    with Poller(tmp_path) as direct:  # the reader catches a file written in place
        _slow_write(tmp_path / "in_place.json", data)
    assert direct.partial() == ["in_place.json"] and direct.unreadable
    (tmp_path / "in_place.json").unlink()
    with Poller(tmp_path) as poller:
        with io.atomic_path(tmp_path / "rows.json") as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".json"  # a writer that wants a name gets its format
            _slow_write(tmp, data)
    assert poller.temporaries and poller.seen == {"rows.json": [data]} and not poller.unreadable
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rows.json"]
    assert (tmp_path / "rows.json").stat().st_mode & 0o777 == 0o644


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = io.write_atomic(tmp_path / "page.md", "the old page\n")
    with pytest.raises(RuntimeError, match="stopped"):
        with io.atomic_open(path, "w") as fh:
            fh.write("half of the new")
            raise RuntimeError("stopped")
    assert path.read_text() == "the old page\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["page.md"]
    with pytest.raises(io.InputError, match="atomic_open: mode"):  # appending is not a whole new file
        with io.atomic_open(path, "a"):
            pass


def test_pictures_and_meshes_are_written_through_a_temporary(tmp_path, tiny, monkeypatch):
    """Each writer of the library writes a temporary name in the folder and renames it: a
    rename that fails leaves no file under the final name and no temporary."""
    from reference import viz

    renamed = []
    real = os.replace

    def watch(src, dst):
        renamed.append((Path(src).name, Path(dst).name))
        real(src, dst)

    monkeypatch.setattr(io.os, "replace", watch)
    viz.bar_charts(tmp_path / "bars.png", [{"a": 0.5, "b": 0.2}], ["weights"])
    io.export_surface(tmp_path / "face.obj", tiny.neutral, tiny.triangles, uv=tiny.uv)
    io.export_surface(tmp_path / "face.ply", tiny.neutral, tiny.triangles, colors=tiny.albedo)
    names = [dst for _, dst in renamed]
    assert names == ["bars.png", "face.obj", "face.ply"]
    assert all(src.startswith(f".{dst}.{os.getpid()}.") and src.endswith(".tmp" + Path(dst).suffix)
               for src, dst in renamed)
    assert _opens("bars.png", (tmp_path / "bars.png").read_bytes()) is None

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied", str(dst))

    monkeypatch.setattr(io.os, "replace", refuse)
    with pytest.raises(PermissionError):
        io.export_tets(tmp_path / "flesh.vtu", tiny.flesh_vertices, tiny.flesh_tets)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bars.png", "face.obj", "face.ply"]
