"""fatjax.studies.codegen: XLA:CPU's two emitters side by side (the measurement docs/performance.md quotes)."""

from pathlib import Path

import pytest

from fatjax.studies.codegen import SETTINGS, main


def test_bad_counts_are_refused_before_any_subprocess(capsys):
    with pytest.raises(SystemExit) as err:
        main(["configs/circle.toml", "--batch", "0"])
    assert err.value.code == 2 and "--batch, --repeats and --rounds must be >= 1" in capsys.readouterr().err


@pytest.mark.slow
def test_both_settings_run_and_agree_to_the_last_bits(tmp_path, capsys):
    """A short run (0.02 s, forward Euler, B = 2): a table row per measure with both settings and
    their ratio, and the two code generators' metrics within 1e-12 relative."""
    cfg = tmp_path / "short.toml"
    cfg.write_text(f"include = \"{Path('configs/circle.toml').resolve().as_posix()}\"\n[simulation]\nduration = 0.02\nintegrator = \"euler\"\n")
    assert main([str(cfg), "--batch", "2", "--repeats", "1", "--rounds", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    header = next(line for line in out if line.startswith("| measure"))
    assert all(name in header for name in SETTINGS)
    rows = [line for line in out if line.startswith("| ") and not line.startswith(("| measure", "|---"))]
    assert len(rows) == 6 and all(len(r.strip("|").split("|")) == 4 for r in rows)
    diff = float(out[-1].rsplit(":", 1)[1])
    assert diff <= 1e-12
