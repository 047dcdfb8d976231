"""`svflash report`: the page's sections, images, re-rendered errors (against the run's own
metrics), a headless Chromium screenshot, and the errors for unfinished result directories."""
from __future__ import annotations

import base64
import json
import math
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from report_helpers import decode_png
from svflash.cli import main
from svflash.report.run_report import SECTION_IDS

CHROMIUM = Path("/usr/bin/chromium")


class PageParser(HTMLParser):
    """Sections (id -> image sources) and tables (id -> rows of cell texts) of a page."""

    def __init__(self):
        super().__init__()
        self.sections, self.tables, self.external = {}, {}, []
        self._section, self._table, self._row, self._cell = None, None, None, None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "section":
            self._section = attrs["id"]
            self.sections[self._section] = []
        elif tag == "img":
            self.sections[self._section].append(attrs["src"])
        elif tag == "table":
            self._table = attrs.get("id", f"table{len(self.tables)}")
            self.tables[self._table] = []
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = ""
        for name in ("src", "href"):
            if name in attrs and not attrs[name].startswith(("data:", "#")):
                self.external.append(attrs[name])

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr":
            self.tables[self._table].append(self._row)
        elif tag == "table":
            self._table = None


@pytest.fixture(scope="module")
def report(finished_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("page") / "report.html"
    assert main(["report", f"result={finished_run}", f"out={out}", "views=20"]) == 0
    parser = PageParser()
    parser.feed(out.read_text())
    return out, parser


def test_page_has_every_section_with_decodable_non_constant_images(report):
    _, page = report
    assert list(page.sections) == list(SECTION_IDS)
    assert page.external == []  # self-contained: nothing to fetch
    for section in ("views", "curves", "basis", "weights", "timings"):
        assert page.sections[section], f"section {section} has no image"
        for source in page.sections[section]:
            assert source.startswith("data:image/png;base64,")
            pixels = decode_png(base64.b64decode(source.split(",", 1)[1]))
            assert pixels.std() > 5, f"a constant image in {section}"


def test_views_use_the_runs_split_and_reproduce_its_rmse(report, finished_run):
    """The page re-renders every photo (views=20 > K); pooled per-view RMSE must equal the
    pipeline's train/test RMSE in metrics.json, and the split must be the run's."""
    _, page = report
    metrics = json.loads((finished_run / "metrics.json").read_text())
    rows = page.tables["view-errors"][1:]
    for split in ("train", "test"):
        chosen = [r for r in rows if r[1] == split]
        assert sorted(r[0] for r in chosen) == sorted(metrics["photos"][split])
        squared = sum(float(r[2]) ** 2 * int(r[3]) for r in chosen)
        pooled = math.sqrt(squared / sum(int(r[3]) for r in chosen))
        assert pooled == pytest.approx(metrics["iterations"][-1][f"{split}_rmse"], rel=2e-4)


def test_timings_table_matches_metrics(report, finished_run):
    _, page = report
    metrics = json.loads((finished_run / "metrics.json").read_text())
    header, *rows = page.tables["timings-table"]
    iteration = dict(zip(header, rows[1]))
    for stage, seconds in metrics["iterations"][0]["seconds"].items():
        assert float(iteration[stage]) == pytest.approx(seconds, rel=1e-5)
    assert float(iteration["total"]) == pytest.approx(sum(metrics["iterations"][0]["seconds"].values()), rel=1e-5)


def test_headless_chromium_renders_a_non_blank_page(report, tmp_path):
    out, _ = report
    assert CHROMIUM.is_file(), "chromium is missing: run `bash .ci/install.sh` (it installs the apt package)"
    shot = tmp_path / "shot.png"
    command = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1200,2000",
               out.resolve().as_uri()]
    subprocess.run(command, capture_output=True, timeout=120)
    assert shot.is_file(), "chromium wrote no screenshot"
    pixels = decode_png(shot.read_bytes()).astype(float)
    assert pixels.shape[:2] == (2000, 1200)
    assert pixels.std() > 20
    assert (pixels.mean(-1) < 128).mean() > 0.02  # dark photos / text cover part of the page


@pytest.mark.parametrize("missing", ["basis.json", "metrics.json", "config.yaml", "mesh.ply"])
def test_unfinished_result_fails_naming_the_file(finished_run, tmp_path, missing, capsys):
    copy = tmp_path / "partial"
    shutil.copytree(finished_run, copy, ignore=shutil.ignore_patterns("checkpoints"))
    (copy / missing).unlink()
    assert main(["report", f"result={copy}"]) == 2
    error = capsys.readouterr().err
    assert missing in error and "finished `svflash run`" in error and "Traceback" not in error
    assert not (copy / "report.html").exists()


def test_missing_capture_names_config_and_the_fix(finished_run, tmp_path, capsys):
    assert main(["report", f"result={finished_run}", f"capture={tmp_path / 'nowhere'}"]) == 2
    error = capsys.readouterr().err
    assert "nowhere" in error and "capture=DIR" in error
    assert main(["report", f"result={finished_run}", "views=-1"]) == 2
    assert "views" in capsys.readouterr().err
