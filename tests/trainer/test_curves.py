"""trainer.learning.curves: learning-curve PNGs from curves.csv, one-line errors on bad input."""

from __future__ import annotations

from pathlib import Path

import pytest

from trainer.learning.curves import load_curve, main


def _write(run: Path, rows: list[str]) -> Path:
    run.mkdir(parents=True)
    header = "iteration,mean_return,success_rate,mean_risk,alpha,beta,c_pi,c2,critic_only"
    (run / "curves.csv").write_text("\n".join([header, *rows]) + "\n")
    return run


def test_plots_runs_and_reads_columns(tmp_path: Path) -> None:
    a = _write(tmp_path / "a", ["1,10,0.5,0.3,,,,,1", "2,20,0.6,0.2,0.1,0.01,-1,0.2,0"])
    b = _write(tmp_path / "b", ["1,12,0.4,0.3,,,,,1", "2,25,0.7,0.1,0.2,0.02,-0.5,0.3,0"])
    curve = load_curve(a)
    assert curve["mean_return"].tolist() == [10.0, 20.0]
    assert curve["alpha"][1] == 0.1 and curve["alpha"][0] != curve["alpha"][0]  # NaN
    out = tmp_path / "fig.png"
    assert main(["--runs", str(a), str(b), "--out", str(out), "--title", "t"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_mean_line_only_when_asked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import matplotlib.axes

    a = _write(tmp_path / "a", ["1,10,0.5,0.3,,,,,1", "2,20,0.6,0.2,0.1,0.01,-1,0.2,0"])
    b = _write(tmp_path / "b", ["1,12,0.4,0.3,,,,,1", "2,25,0.7,0.1,0.2,0.02,-0.5,0.3,0"])
    labels: list[str] = []
    real = matplotlib.axes.Axes.plot

    def spy(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        labels.append(kwargs.get("label", ""))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", spy)
    assert main(["--runs", str(a), str(b), "--out", str(tmp_path / "m.png")]) == 0
    assert labels.count("mean") == 7  # return, success, risk, alpha, beta, C_pi, C2
    labels.clear()
    assert main(["--runs", str(a), str(b), "--out", str(tmp_path / "n.png"), "--no-mean"]) == 0
    assert "mean" not in labels and labels.count("a") == 7


def test_missing_or_foreign_csv_is_one_line_error(tmp_path: Path,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    assert main(["--runs", str(tmp_path / "nope"), "--out", str(tmp_path / "x.png")]) == 2
    assert "no curves.csv" in caplog.text
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["--runs", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    assert "not a trainer.train curves.csv" in caplog.text
    assert not (tmp_path / "x.png").exists()
