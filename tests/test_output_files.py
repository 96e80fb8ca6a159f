"""Every file fvkv writes is whole or absent: written under a temporary name in its folder, then renamed."""

from __future__ import annotations

import numpy as np
import pytest

import fvkv._files as files


@pytest.fixture
def renames(monkeypatch):
    """The final paths files were renamed to (every writer must end in one ``os.replace``)."""
    done = []
    replace = files.os.replace

    def recording(src, dst):
        assert str(src) != str(dst) and files.Path(src).parent == files.Path(dst).parent
        done.append(files.Path(dst))
        return replace(src, dst)

    monkeypatch.setattr(files.os, "replace", recording)
    return done


def test_a_failed_write_leaves_the_old_file_whole_and_no_temporary(tmp_path):
    target = tmp_path / "log.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="boom"), files.open_atomic(target) as f:
        f.write("half of the new")
        raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.json"]


def test_an_interrupted_write_leaves_nothing_under_the_final_name(tmp_path):
    target = tmp_path / "depth" / "000000.npy"
    with pytest.raises(KeyboardInterrupt), files.atomic_path(target) as tmp:
        tmp.write_bytes(b"\x93NUMPY partial")
        raise KeyboardInterrupt
    assert not target.exists() and list(target.parent.iterdir()) == []


def test_the_folder_is_made_at_the_first_file_and_the_suffix_is_kept(tmp_path):
    target = tmp_path / "a" / "b" / "x.npy"
    with files.atomic_path(target) as tmp:
        assert tmp.suffix == ".npy" and tmp.parent == target.parent and tmp.name.startswith(".")
        np.save(tmp, np.arange(3))
    np.testing.assert_array_equal(np.load(target), np.arange(3))


def test_every_writer_goes_through_a_rename(tmp_path, renames):
    from fvkv.eval.recon import write_ply
    from fvkv.eval.tables import write_csv
    from fvkv.eval.tum import write_tum

    c2w = np.tile(np.eye(4), (2, 1, 1))
    write_tum(tmp_path / "poses_tum.txt", [0, 1], c2w)
    write_ply(tmp_path / "points.ply", np.zeros((3, 3)), np.zeros((3, 3), np.uint8))
    write_csv(tmp_path / "t.csv", ["a"], [[1]])
    files.save_npy(tmp_path / "d.npy", np.zeros(2))
    files.write_json(tmp_path / "log.json", {"complete": True})
    expected = ["poses_tum.txt", "points.ply", "t.csv", "d.npy", "log.json"]
    assert [p.name for p in renames] == expected
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left


def test_the_glb_export_and_the_plots_go_through_a_rename(tmp_path, renames):
    pytest.importorskip("trimesh")
    from fvkv.plots import plot_memory
    from fvkv.view.export import export_glb

    c2w = np.tile(np.eye(4), (2, 1, 1))
    K = np.array([[50.0, 0, 35], [0, 50, 28], [0, 0, 1]])
    export_glb(tmp_path / "points.glb", np.random.rand(10, 3), np.zeros((10, 3), np.uint8), c2w, K, (56, 70))
    plot_memory(tmp_path / "memory.png", [0, 1], {"kcenter": [1, 2]}, [1, 2])
    assert [p.name for p in renames] == ["points.glb", "memory.png"]
    assert (tmp_path / "memory.png").read_bytes().startswith(b"\x89PNG")


def test_the_demo_writes_through_renames(tmp_path, renames):
    from fvkv.cli import main

    assert main(["demo", "--frames", "12", "--out", str(tmp_path / "o"), "--no-progress", "--device", "cpu"]) == 0
    assert sorted(p.name for p in renames) == ["demo.csv", "demo.png", "summary.json"]
