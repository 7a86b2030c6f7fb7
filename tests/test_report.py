"""``poseflex bench --report``: the page's every figure and link exists, a failing part is shown."""

from __future__ import annotations

from html.parser import HTMLParser

import pytest

from poseflex_classic import report


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.ids = [], set()

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "img":
            self.refs.append(a["src"])
        if tag == "a":
            self.refs.append(a["href"])


def _check(page):
    p = _Refs()
    p.feed(page.read_text())
    for ref in p.refs:
        if ref.startswith("#"):
            assert ref[1:] in p.ids, ref
        else:
            assert "://" not in ref and (page.parent / ref).is_file(), ref  # no network, file exists
    return p


@pytest.mark.slow
def test_every_figure_and_link_of_the_page_exists(tmp_path):
    page = report.write_report(tmp_path, n=2, quick=True, parts=("track", "calib"), progress=False)
    p = _check(page)
    pngs = [r for r in p.refs if r.endswith(".png")]
    assert "track_timeline.png" in pngs and "calib_uncertainty.png" in pngs
    assert "failed" not in page.read_text()


def test_a_failing_part_is_shown_in_its_place(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no calibration today")

    monkeypatch.setattr(report, "_calibration", broken)
    page = report.write_report(tmp_path, parts=("calib",), progress=False)
    text = page.read_text()
    assert "This part failed" in text and "no calibration today" in text
    _check(page)
    with pytest.raises(ValueError, match="unknown report part"):
        report.write_report(tmp_path, parts=("nope",))


@pytest.mark.slow
def test_cli_report_parts_and_the_readme_picture(tmp_path, capsys):
    from poseflex_classic.cli import main

    out = tmp_path / "r"
    assert main(["bench", "--report", str(out), "--only", "frame", "--no-progress"]) == 0
    p = _check(out / "index.html")
    assert {r for r in p.refs if r.endswith(".png")} == {"frame.png"}
    assert "This part failed" not in (out / "index.html").read_text()
    capsys.readouterr()
    assert main(["bench", "--report", str(out), "--only", "frame,nope"]) == 2
    assert "unknown report part" in capsys.readouterr().err
