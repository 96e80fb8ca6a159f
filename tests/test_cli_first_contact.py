"""First contact with `fvkv demo`, `python -m fvkv.view.demo --screenshot` and `fvkv eval --data`: a bad path is
one line, before anything runs."""

from __future__ import annotations

import pytest

from tests._cli import assert_user_error


@pytest.fixture
def nothing_runs(monkeypatch):
    import fvkv.synthetic as synthetic

    def refuse(*args, **kwargs):
        raise AssertionError("the demo ran before --out was checked")

    monkeypatch.setattr(synthetic, "compare_policies", refuse)


@pytest.mark.parametrize(
    ("where", "match"), [("file", r"--out .*afile is a file"), ("under", r"afile is a file, so no")]
)
def test_demo_refuses_an_out_it_cannot_write_before_running(tmp_path, capsys, nothing_runs, where, match):
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = afile if where == "file" else afile / "demo"
    line = assert_user_error(capsys, ["demo", "--out", str(out), "--no-progress", "--device", "cpu"], match)
    assert "Errno" not in line


def test_view_demo_screenshot_without_chromium_is_one_line(tmp_path, monkeypatch, capsys):
    import fvkv.view.browser as browser
    import fvkv.view.viewer as viewer
    from fvkv.view.demo import main as demo_main

    monkeypatch.setattr(browser, "find_chromium", lambda: None)

    def no_page(*args, **kwargs):
        raise AssertionError("the page was served before Chromium was looked for")

    monkeypatch.setattr(viewer, "Viewer", no_page)
    assert demo_main(["--screenshot", str(tmp_path / "shot.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--screenshot needs Chromium" in err[0] and "FVKV_CHROMIUM" in err[0]


@pytest.mark.parametrize(("task", "folder"), [("pose", "tum"), ("depth", "bonn")])
def test_eval_names_the_dataset_folders_it_looked_for(tmp_path, capsys, task, folder):
    root = tmp_path / "data"
    (root / "unrelated").mkdir(parents=True)
    argv = ["eval", task, "--data", str(root), "--checkpoint", str(tmp_path / "c.pth"), "--out", str(tmp_path / "o")]
    line = assert_user_error(capsys, argv, "nothing to evaluate")
    assert f"no folder {root / folder} or " in line and "read as the" in line


def test_eval_data_that_is_a_file_is_not_called_missing(tmp_path, capsys):
    data = tmp_path / "data.zip"
    data.write_bytes(b"PK")
    argv = ["eval", "pose", "--data", str(data), "--checkpoint", str(tmp_path / "c.pth"), "--out", str(tmp_path / "o")]
    line = assert_user_error(capsys, argv, r"data\.zip \(a file, not a folder\)")
    assert "not found" not in line
