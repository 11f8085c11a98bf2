"""``hybridpoint register-many`` as a user runs it: resume without lost or duplicated rows, whatever happened to
the previous run (a kill mid-line, rows that errored, the pair list named another way, a second run at once).

Most cases need no registration: rows whose files are missing error at once, and finished rows are written
here as the CLI writes them.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil

import numpy as np
import pytest

from hybridpoint.data.io import write_points
from hybridpoint.evaluation.logs import read_log
from tests.helpers import assert_one_line_error, room_pair, run, tiny_checkpoint


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("rm") / "tiny.safetensors")


@pytest.fixture
def scans(tmp_path):
    """tmp_path/data/{ref,src}.ply and a CSV naming them relative to itself (the src is not written yet)."""
    data = tmp_path / "data"
    data.mkdir()
    src, ref, _ = room_pair(0)
    write_points(data / "ref.ply", ref)
    np.save(tmp_path / "src_points.npy", src)
    (data / "rel.csv").write_text("ref,src\nref.ply,src.ply\n")
    return data


def lines(path):
    return path.read_text().splitlines()


def done_record(ref, src, T=np.eye(4)) -> dict:
    return {"ref": os.path.realpath(ref), "src": os.path.realpath(src), "success": True, "transform": T.tolist()}


def many(csv, out, weights, *extra):
    return run("register-many", csv, "-o", out, "--weights", weights, *extra)


def test_errored_rows_exit_3_and_are_retried_without_duplicates(scans, weights, tmp_path):
    out = tmp_path / "res.jsonl"
    proc = many(scans / "rel.csv", out, weights)
    assert proc.returncode == 3, proc.stderr
    (rec,) = map(json.loads, lines(out))
    assert "error" in rec and rec["src"] == str((scans / "src.ply").resolve())
    assert "1 errors, 0 retried" in proc.stderr
    proc = many(scans / "rel.csv", out, weights)  # still missing: retried, still one line
    assert proc.returncode == 3 and "1 errors, 1 retried, 0 already done" in proc.stderr, proc.stderr
    assert len(lines(out)) == 1


def test_the_same_csv_named_otherwise_resumes(scans, weights, tmp_path):
    out = tmp_path / "res.jsonl"
    many(scans / "rel.csv", out, weights)  # one errored row, keyed by canonical paths
    (tmp_path / "sub").mkdir()
    proc = many(tmp_path / "sub" / ".." / "data" / "rel.csv", out, weights)
    assert "1 retried" in proc.stderr and len(lines(out)) == 1, proc.stderr
    out.write_text(json.dumps(done_record(scans / "ref.ply", scans / "src.ply")) + "\n")  # as if it had run
    (tmp_path / "link.csv").symlink_to(scans / "rel.csv")
    (tmp_path / "ref.ply").symlink_to(scans / "ref.ply")
    (tmp_path / "src.ply").symlink_to(scans / "src.ply")
    for csv in (tmp_path / "link.csv", scans / ".." / "data" / "rel.csv"):
        proc = many(csv, out, weights)
        assert proc.returncode == 0 and "0 registered, 0 failed, 0 errors, 0 retried, 1 already done" in proc.stderr
        assert len(lines(out)) == 1


def test_a_hard_link_is_the_same_file(scans, weights, tmp_path):
    np.save(scans / "src.npy", np.load(tmp_path / "src_points.npy"))
    os.link(scans / "src.npy", scans / "alias.npy")
    out = tmp_path / "res.jsonl"
    out.write_text(json.dumps(done_record(scans / "ref.ply", scans / "src.npy")) + "\n")
    (scans / "alias.csv").write_text("ref,src\nref.ply,alias.npy\n")
    proc = many(scans / "alias.csv", out, weights)
    assert proc.returncode == 0 and "1 already done" in proc.stderr, proc.stderr


@pytest.mark.parametrize("torn_whole", [False, True])
def test_a_torn_last_line_is_repaired_before_appending(scans, weights, tmp_path, torn_whole):
    np.save(scans / "src.npy", np.load(tmp_path / "src_points.npy"))
    (scans / "pairs.csv").write_text("ref,src\nref.ply,src.npy\nref.ply,missing.ply\n")
    out = tmp_path / "res.jsonl"
    good = json.dumps(done_record(scans / "ref.ply", scans / "src.npy"))
    # killed mid-write: a whole record without its newline, or half of the next one
    out.write_text(good if torn_whole else good + "\n" + good[:40])
    proc = many(scans / "pairs.csv", out, weights, "--log", tmp_path / "all.log")
    assert proc.returncode == 3 and "1 already done" in proc.stderr, proc.stderr
    records = [json.loads(line) for line in lines(out)]  # every line parses
    assert len(records) == 2 and "error" in records[1] and out.read_text().endswith("\n")
    (entry,) = read_log(tmp_path / "all.log")
    np.testing.assert_allclose(entry.transform, np.eye(4))


def test_a_second_run_on_the_same_output_is_refused(scans, weights, tmp_path):
    out = tmp_path / "res.jsonl"
    (tmp_path / "sub").mkdir()
    with open(os.path.realpath(out) + ".lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert_one_line_error(many(scans / "rel.csv", tmp_path / "sub" / ".." / "res.jsonl", weights),
                              "another register-many is writing")
    assert not out.exists()
    assert many(scans / "rel.csv", out, weights).returncode == 3  # lock released: runs


def test_log_keeps_fragment_ids_from_file_names(weights, tmp_path):
    src, ref, _ = room_pair(0)
    for name, pts in (("cloud_bin_3.ply", ref), ("cloud_bin_7.ply", src)):
        write_points(tmp_path / name, pts)
    (tmp_path / "p.csv").write_text("ref,src\ncloud_bin_3.ply,cloud_bin_7.ply\n")
    out = tmp_path / "res.jsonl"
    out.write_text(json.dumps(done_record(tmp_path / "cloud_bin_3.ply", tmp_path / "cloud_bin_7.ply")) + "\n")
    proc = many(tmp_path / "p.csv", out, weights, "--log", tmp_path / "a.log")
    assert proc.returncode in (0, 1) and "renumbered" not in proc.stderr, proc.stderr  # 1: random weights
    (entry,) = read_log(tmp_path / "a.log")
    assert (entry.i, entry.j, entry.n) == (3, 7, 8)
    shutil.copy(tmp_path / "cloud_bin_7.ply", tmp_path / "scan_b.ply")
    (tmp_path / "q.csv").write_text("ref,src\ncloud_bin_3.ply,scan_b.ply\n")
    out.write_text(json.dumps(done_record(tmp_path / "cloud_bin_3.ply", tmp_path / "scan_b.ply")) + "\n")
    proc = many(tmp_path / "q.csv", out, weights, "--log", tmp_path / "b.log")
    assert proc.returncode in (0, 1) and "renumbered" in proc.stderr, proc.stderr
    (entry,) = read_log(tmp_path / "b.log")
    assert (entry.i, entry.j, entry.n) == (0, 1, 2)


def test_user_mistakes_are_one_line(scans, weights, tmp_path):
    out = tmp_path / "res.jsonl"
    (tmp_path / "bin.csv").write_bytes(bytes(range(256)) * 8)
    assert_one_line_error(many(tmp_path / "bin.csv", out, weights), "not UTF-8")
    (tmp_path / "nul.csv").write_bytes(b"ref,src\n\0\0\0,b\n")
    assert_one_line_error(many(tmp_path / "nul.csv", out, weights), "binary")
    (tmp_path / "latin.csv").write_bytes("ref,src\nété.ply,b.ply\n".encode("latin-1"))
    assert_one_line_error(many(tmp_path / "latin.csv", out, weights), "not UTF-8", "0xe9")
    (tmp_path / "outdir").mkdir()
    assert_one_line_error(many(scans, tmp_path / "outdir", weights), "is a directory")
    assert_one_line_error(many(scans / "rel.csv", tmp_path / "nodir" / "r.jsonl", weights), "does not exist")
    assert_one_line_error(many(scans / "rel.csv", out, weights, "--log", tmp_path / "nodir" / "a.log"),
                          "does not exist")
    assert_one_line_error(many(scans / "rel.csv", out, weights, "--log", tmp_path / "a.txt"), ".log")
    assert not out.exists()  # nothing ran
    for content in ("[1, 2]\n", "{\"ref\": 1}\n", "not json\n{}\n"):
        out.write_text(content)
        assert_one_line_error(many(scans / "rel.csv", out, weights), "not a register-many results file")
        assert out.read_text() == content  # a file that is not ours is left alone
