"""Bad input ends in one line naming the file or key and exit status 2, never a traceback, and
leaves nothing behind (arborsplat_ti.cli, run.folder, run.checkpoint)."""
from __future__ import annotations

import os
import shutil

import pytest
import yaml

from arborsplat_ti.cli import main
from arborsplat_ti.run.checkpoint import CheckpointMismatch, Checkpointer
from arborsplat_ti.run.folder import RunFolder, RunFolderBusy, sequence_fingerprint
from arborsplat_ti.sim.generate import generate


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "pear"
    generate("pear_harvesting", out, frames=12, val_frames=4, width=64, height=40, progress=False, jobs=1)
    return out


def _one_line_error(capsys, argv: list[str], *names: str) -> str:
    assert main(argv) == 2, argv
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "Traceback" not in err, err
    assert len(err.splitlines()) <= 2, err          # the message, and where what was done is kept
    for name in names:
        assert name in err, (name, err)
    return err


def _with_calibration(sequence, tmp_path, edit) -> str:
    seq = tmp_path / "seq"
    shutil.copytree(sequence, seq)
    path = seq / "calibration.yaml"
    data = yaml.safe_load(path.read_text())
    edit(data["cameras"]["cam_2"], data)
    path.write_text(yaml.safe_dump(data))
    return str(seq)


@pytest.mark.parametrize("edit, names", [
    (lambda cam, _: cam["K"][0].__setitem__(0, 0.0), ("calibration.yaml", "fx")),
    (lambda _, data: data.__setitem__("depth_scale_m", "abc"), ("calibration.yaml", "depth_scale_m")),
    (lambda cam, _: cam.__setitem__("width", "240x"), ("calibration.yaml", "cameras.cam_2.width")),
])
def test_bad_calibration_values(sequence, tmp_path, capsys, edit, names):
    seq = _with_calibration(sequence, tmp_path, edit)
    _one_line_error(capsys, ["map", seq, "--out", str(tmp_path / "run"), "--quiet"], *names)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("extra, name", [
    (["--set", "mapper.budget=-5"], "budget"),
    (["--set", "mapper.render_width=0"], "render_width"),
    (["--set", "odometry.voxel_size=-1"], "voxel_size"),
    (["--set", "fusion.publish_share=0"], "publish_share"),
    (["--set", "mapper.dormant_ram_mb=-1"], "dormant_ram_mb"),
    (["--set", "mapper.nope=1"], "mapper.nope"),
    (["--steps-per-keyframe", "0"], "steps per keyframe"),
    (["--set", "species=cherry"], "height_prior.canopy_min_m"),
    (["--set", "segmenter=magic"], "segmenter"),
])
def test_bad_settings_are_named_before_anything_is_written(sequence, tmp_path, capsys, extra, name):
    _one_line_error(capsys, ["map", str(sequence), "--out", str(tmp_path / "run"), "--quiet", *extra], name)
    assert not (tmp_path / "run").exists()


def test_bad_output_folders_and_checkpoints(sequence, tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    _one_line_error(capsys, ["track", str(sequence), "--out", str(a_file), "--quiet"], "names a file")
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")           # empty, as a full disk may leave it
    _one_line_error(capsys, ["map", str(sequence), "--out", str(run), "--resume", "--quiet"],
                    "checkpoint.pt", "unreadable checkpoint")
    _one_line_error(capsys, ["evaluate", str(tmp_path / "unfinished")], "run.json")
    (run / "checkpoint.pt").write_bytes(b"PK\x03\x04 truncated zip")   # cut off mid-write
    _one_line_error(capsys, ["map", str(sequence), "--out", str(run), "--resume", "--quiet"],
                    "checkpoint.pt", "unreadable checkpoint")
    _one_line_error(capsys, ["track", str(tmp_path / "no_such_sequence"), "--out", str(tmp_path / "t"), "--quiet"],
                    "no_such_sequence")


def test_a_run_folder_is_owned_by_one_live_run(tmp_path):
    with RunFolder(tmp_path / "run"):
        with pytest.raises(RunFolderBusy, match="in use by another run"):
            _as_other_process(tmp_path / "run").__enter__()
    assert not (tmp_path / "run" / ".lock").exists()
    # a lock left by a killed run (its PID no longer runs) is taken over; its temporaries go
    (tmp_path / "run" / ".lock").write_text("999999999\n")
    (tmp_path / "run" / ".checkpoint.pt.abc.tmp").write_bytes(b"half")
    with RunFolder(tmp_path / "run"):
        assert not (tmp_path / "run" / ".checkpoint.pt.abc.tmp").exists()


def _as_other_process(path):
    """A RunFolder that sees the lock as another process's (its own PID would be taken over)."""
    folder = RunFolder(path)
    folder._owner = lambda: os.getppid() if os.getppid() != os.getpid() else 1   # a live PID, not ours
    return folder


def test_a_checkpoint_of_another_sequence_is_refused_by_name(sequence, tmp_path):
    identity = {"sequence": str(sequence), "sequence_files": sequence_fingerprint(sequence), "config": {}}
    Checkpointer(tmp_path / "checkpoint.pt", identity, 0).after_keyframe(1, lambda: {"mapper": {}})
    other = dict(identity, sequence_files="0" * 64)
    with pytest.raises(CheckpointMismatch, match="sequence_files differ"):
        Checkpointer(tmp_path / "checkpoint.pt", other, 0).load()
    assert Checkpointer(tmp_path / "checkpoint.pt", identity, 0).load()["keyframes_done"] == 1


def test_a_full_disk_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    import errno

    from arborsplat_ti.data.formats import DatasetError, atomic_write_text

    path = tmp_path / "metrics.json"
    atomic_write_text(path, "old")

    def full(*_):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(DatasetError, match="metrics.json.*cannot be written \\(No space left on device\\)"):
        atomic_write_text(path, "new")
    assert path.read_text() == "old" and not list(tmp_path.glob(".*.tmp"))


def test_a_read_only_run_folder_is_named(tmp_path, monkeypatch):
    # root writes through permission bits, so the read-only file system is simulated at the lock
    import errno

    def read_only(path, *args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(path))
    monkeypatch.setattr(os, "open", read_only)
    with pytest.raises(RunFolderBusy, match="run: cannot write here \\(Read-only file system\\)"):
        RunFolder(tmp_path / "run").__enter__()
