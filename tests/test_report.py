"""``platform study report``: tables as CSV and Markdown, figures as SVG and PNG, made offline."""

import csv
import socket
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from helpers import SUBPROCESS_ENV, new_study, tiny_spec


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from wqe.study.worker import CheckpointSettings, work

    url = f"sqlite:///{tmp_path_factory.mktemp('report') / 'wqe.db'}"
    new_study(url, tiny_spec(2, 300), "tiny")
    work(url, pack=4, checkpoints=CheckpointSettings(None, 0.0))
    return url


def test_report_without_network_or_display(trained, tmp_path, monkeypatch):
    # matplotlib's Agg backend renders in-process: a report never opens a socket or needs a display.
    from wqe.analysis.exports import export_table
    from wqe.report import markdown_table, write_report
    from wqe.store.engine import make_engine, sessions
    from wqe.study.queue import get_study

    def no_network(*a, **k):
        raise AssertionError("the report tried to use the network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.delenv("DISPLAY", raising=False)
    with sessions(make_engine(trained))() as s:
        study = get_study(s, "tiny")
        files = write_report(s, study, tmp_path / "rep")
        final_cols, final = export_table(s, study, "final")
    names = {p.relative_to(tmp_path / "rep").as_posix() for p in files}
    for fig in ("fig3-final-online", "fig3-final-alternate", "fig4-curves-pendulum-online",
                "fig5-weights-pendulum-pair", "paired-online", "iqm-alternate"):
        assert {f"figures/{fig}.svg", f"figures/{fig}.png"} <= names
    for table in ("final", "regret", "regret_groups", "paired", "robust", "paired_groups", "credit"):
        assert {f"tables/{table}.csv", f"tables/{table}.md"} <= names
    assert not any(n.startswith("tables/regret_env") or n.endswith("-env-td.svg") for n in names)  # one TD unit
    for p in files:
        assert p.stat().st_size > 0
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        if p.suffix == ".svg":
            root = ET.parse(p).getroot()
            assert root.tag.endswith("svg")
    svg = (tmp_path / "rep" / "figures" / "fig3-final-online.svg").read_text()
    assert "softmax_tderror" in svg and "average" in svg  # the legend is text
    # The Markdown table is the export's rows, formatted.
    md = (tmp_path / "rep" / "tables" / "final.md").read_text()
    assert md == markdown_table(final_cols, final)
    body = [line.strip("|").split("|") for line in md.splitlines()[2:]]
    assert len(body) == len(final) == 4
    for cells, row in zip(body, final):
        assert [c.strip() for c in cells[:4]] == [row["env"], row["group"], row["aggregation"], row["mode"]]
        assert float(cells[5]) == pytest.approx(row["mean"], abs=0.05)
    with open(tmp_path / "rep" / "tables" / "final.csv") as fh:
        assert [float(r["mean"]) for r in csv.DictReader(fh)] == [r["mean"] for r in final]
    index = (tmp_path / "rep" / "README.md").read_text()
    assert "# Study tiny" in index and "![Final performance, online (Fig. 3)](figures/fig3-final-online.png)" in index
    assert "| online |" in index  # the regret table inline


def test_report_command(trained, tmp_path):
    out = subprocess.run([sys.executable, "-m", "wqe.cli", "study", "report", "tiny", "--db", trained, "--out",
                          str(tmp_path / "r")], capture_output=True, text=True, env=SUBPROCESS_ENV)
    assert out.returncode == 0, out.stderr
    assert "wrote" in out.stdout and (tmp_path / "r" / "README.md").exists()
    bad = subprocess.run([sys.executable, "-m", "wqe.cli", "study", "report", "nope", "--db", trained, "--out",
                          str(tmp_path / "r")], capture_output=True, text=True, env=SUBPROCESS_ENV)
    assert bad.returncode != 0 and "no study 'nope'" in bad.stderr and "Traceback" not in bad.stderr


def test_figures_list_groups_in_the_papers_order_with_legends_clear_of_the_data(tmp_path, monkeypatch):
    # Fig. 3's groups along x in the paper's order (3good, 1good1bad, 1good3bad, 1good7bad), then the others by
    # name, whatever order the table has; and its legend outside every panel (no overlap with an axes' area).
    from wqe import figures

    drawn = []
    monkeypatch.setattr(figures, "_save", lambda fig, out, name: drawn.append(fig) or [])
    groups = ["zeta-control", "1good7bad", "3good", "1good3bad-one-scale", "1good1bad", "1good3bad"]
    rows = [dict(env=env, group=g, aggregation=a, mode="online", n=3, mean=-100.0 * (i + 1) - 10 * j,
                 ci_low=-100.0 * (i + 1) - 10 * j - 5, ci_high=-100.0 * (i + 1) - 10 * j + 5)
            for env in ("cartpole", "pendulum") for i, g in enumerate(groups)
            for j, a in enumerate(["average", "softmax_tderror"])]
    rows += [dict(env=env, group="best_single", aggregation="best_single", mode="online", n=3, mean=-150.0,
                  ci_low=-160.0, ci_high=-140.0) for env in ("cartpole", "pendulum")]
    figures.fig_final(rows, "online", ["average", "softmax_tderror"], tmp_path)
    fig = drawn[0]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        assert [t.get_text() for t in ax.get_xticklabels()] == ["3good", "1good1bad", "1good3bad", "1good7bad",
                                                                 "1good3bad-one-scale", "zeta-control"]
    legends = [leg for ax in fig.axes for leg in [ax.get_legend()] if leg is not None]
    assert legends
    for leg in legends:
        box = leg.get_window_extent(renderer)
        assert not any(box.overlaps(ax.get_window_extent(renderer)) for ax in fig.axes)
