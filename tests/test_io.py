"""fatjax.util.io: output paths checked before any work (no run lost to a late check); every output written atomically."""

from __future__ import annotations

import os

import numpy as np
import pytest

from fatjax.config.load import ConfigError
from fatjax.util.io import (
    _ACTIVE_TEMPS,
    atomic_savefig,
    atomic_savez,
    atomic_write_bytes,
    atomic_write_text,
    check_output_dir,
    check_output_file,
)


def test_atomic_writes_replace_whole_files_and_leave_no_temporary(tmp_path):
    p = tmp_path / "a.json"
    atomic_write_text(p, "old\n")
    atomic_write_text(p, "new\n")
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    atomic_savez(tmp_path / "t.npz", x=np.arange(3))
    assert p.read_text() == "new\n" and (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    assert np.load(tmp_path / "t.npz")["x"].tolist() == [0, 1, 2]
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.json", "b.bin", "t.npz"]
    assert oct(p.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask() -> int:
    m = os.umask(0o022)
    os.umask(m)
    return m


def test_a_write_that_fails_midway_keeps_the_old_file(tmp_path):
    """An exception (or Ctrl-C) while writing leaves the previous file untouched and no temporary behind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    png = tmp_path / "fig.png"
    fig = plt.figure()
    atomic_savefig(fig, png)
    before = png.read_bytes()

    class Boom(Exception):
        pass

    def fail(fh, **kw):
        fh.write(b"half a png")
        raise Boom

    fig.savefig = fail
    with pytest.raises(Boom):
        atomic_savefig(fig, png)
    plt.close(fig)
    assert png.read_bytes() == before and sorted(q.name for q in tmp_path.iterdir()) == ["fig.png"]
    assert not _ACTIVE_TEMPS


def test_output_checks_name_the_key_and_create_nothing(tmp_path):
    (tmp_path / "f").write_text("x")
    (tmp_path / "d" / "metrics.json").mkdir(parents=True)
    cases = [
        (lambda: check_output_dir("", "--out"), "--out: empty path"),
        (lambda: check_output_dir(tmp_path / "f", "--out"), "exists and is not a directory"),
        (lambda: check_output_dir(tmp_path / "f" / "sub", "--out"), "is not a directory"),
        (lambda: check_output_dir("/proc/fatjax_io_test", "--out"), "is not writable"),
        (lambda: check_output_dir(tmp_path / "d", "--out", ["metrics.json"]), "is a directory"),
        (lambda: check_output_file("", "--json"), "--json: empty path"),
        (lambda: check_output_file(tmp_path, "--json"), "is a directory"),
        (lambda: check_output_file("/dev/null", "--json"), "not a regular file"),
        (lambda: check_output_file(tmp_path / "no" / "x.json", "--json", create_parent=False), "does not exist"),
    ]
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    for call, words in cases:
        with pytest.raises(ConfigError) as err:
            call()
        assert words in str(err.value) and "\n" not in str(err.value), str(err.value)
    assert check_output_dir(tmp_path / "new" / "deeper", "--out") == tmp_path / "new" / "deeper"
    assert check_output_file(tmp_path / "new" / "x.json", "--json") == tmp_path / "new" / "x.json"
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # the checks create nothing
