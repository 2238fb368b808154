"""`quadnav sweep`'s options: mistakes are refused before anything trains."""

from __future__ import annotations

from deploy import cli


def test_select_split_without_select_is_refused(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "--out", str(out), "--select-split", "train-hard"]) == 2
    assert "--select-split needs --select N" in capsys.readouterr().err
    assert not out.exists()  # nothing was trained or written


def test_an_ensemble_with_select_is_refused(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", "--out", str(out), "--select", "4", "--ensemble", "3"]) == 2
    assert "does not go with --select" in capsys.readouterr().err
    assert not out.exists()
