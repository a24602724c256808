"""Tuning checkpoints and run directories (tuning/_io.py): no pickle, clear errors, no silent
overwrite, no stale temporary files."""

import os
import pickle
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tuning._io import (
    CHECKPOINT_NAME,
    READY_NAME,
    STAGING_NAME,
    OutputExistsError,
    ResumeError,
    load_checkpoint,
    prepare_out_dir,
    save_checkpoint,
    staged_outputs,
)


def _state():
    params = {"K": jnp.asarray(0.25), "phi": jnp.asarray(-0.5)}
    opt = optax.adam(0.1)
    return (params, opt.init(params), jnp.arange(3, dtype=jnp.uint32))


def test_round_trip_keeps_payload_and_arrays_exactly(tmp_path):
    arrays = _state()
    payload = {"step": 7, "history": {"loss": [1.5, float("nan"), 1e-300]}, "name": "bucket"}
    save_checkpoint(tmp_path, payload, arrays)
    got, back = load_checkpoint(tmp_path, arrays)
    assert got["step"] == 7 and got["name"] == "bucket"
    assert got["history"]["loss"][0] == 1.5 and np.isnan(got["history"]["loss"][1])
    assert got["history"]["loss"][2] == 1e-300
    import jax

    for a, b in zip(jax.tree.leaves(arrays), jax.tree.leaves(back), strict=True):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))
    assert oct(os.stat(tmp_path / CHECKPOINT_NAME).st_mode & 0o777) == "0o644"


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda raw: b"", "wrong magic"),
        (lambda raw: raw[: len(raw) // 2], "truncated"),
        (lambda raw: raw[:-1] + bytes([raw[-1] ^ 1]), "SHA-256"),
        (lambda raw: raw[:28] + b"]]]" + raw[31:], "corrupted header"),
        (lambda raw: b"\x80\x04K\x01." + raw, "wrong magic"),
    ],
    ids=["empty", "truncated", "flipped-bit", "bad-header", "pickle"],
)
def test_damaged_checkpoints_are_refused_by_name(tmp_path, damage, message):
    arrays = _state()
    save_checkpoint(tmp_path, {"step": 1}, arrays)
    path = tmp_path / CHECKPOINT_NAME
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(ResumeError, match=message):
        load_checkpoint(tmp_path, arrays)


def test_a_checkpoint_of_another_state_is_refused(tmp_path):
    save_checkpoint(tmp_path, {"step": 1}, _state())
    other = ({"K": jnp.zeros(())}, jnp.zeros(2))
    with pytest.raises(ResumeError, match="does not match this run"):
        load_checkpoint(tmp_path, other)
    with pytest.raises(ResumeError, match="no checkpoint"):
        load_checkpoint(tmp_path / "nowhere", other)


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_pickle_is_never_loaded(tmp_path):
    """An old-style ``checkpoint.pkl`` whose unpickling would create a file: --resume refuses
    it without unpickling (the marker file never appears)."""
    marker = tmp_path / "pwned"
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pkl").write_bytes(pickle.dumps(_Exploit(str(marker))))
    proc = subprocess.run(
        [sys.executable, "-m", "tuning.optimize", "--axis", "bucket", "--out", str(out)]
        + ["--resume", "--steps", "1", "--early-steps", "0", "--batch", "2"]
        + ["--samples-train", "2"]
        + ["--samples-val", "2", "--no-progress"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert "never loaded" in proc.stderr.strip().splitlines()[-1]
    assert not marker.exists()


def test_prepare_out_dir_refuses_overwrites_and_cleans_temporaries(tmp_path):
    out = tmp_path / "run"
    prepare_out_dir(out, resume=False, overwrite=False)  # created
    (out / "gains.json").write_text("{}")
    (out / ".checkpoint.jhck.abc123.tmp").write_bytes(b"partial")
    (out / "notes.txt").write_text("the user's own file")
    with pytest.raises(OutputExistsError, match="gains.json.*--overwrite"):
        prepare_out_dir(out, resume=False, overwrite=False)
    assert not (out / ".checkpoint.jhck.abc123.tmp").exists()  # stale temporary removed
    prepare_out_dir(out, resume=True, overwrite=False)  # resuming keeps the outputs
    assert (out / "gains.json").exists()
    prepare_out_dir(out, resume=False, overwrite=True)
    assert not (out / "gains.json").exists()
    assert (out / "notes.txt").exists()  # only the run's own files are deleted
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        prepare_out_dir(tmp_path / "file", resume=False, overwrite=False)


def _write_set(out, tag):
    for name in ("gains.json", "validation.json", "report.md"):
        (out / name).write_text(tag)


def test_outputs_are_committed_as_one_set(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    _write_set(out, "old")
    # an error while writing the new set leaves the old set whole and no staging directory
    with pytest.raises(KeyError):
        with staged_outputs(out) as stage:
            (stage / "gains.json").write_text("new")
            raise KeyError("killed")
    assert {f.name: f.read_text() for f in out.iterdir()} == {
        "gains.json": "old",
        "validation.json": "old",
        "report.md": "old",
    }
    with staged_outputs(out) as stage:
        assert stage.parent == out and stage.name == STAGING_NAME
        _write_set(stage, "new")
        assert (out / "gains.json").read_text() == "old"  # nothing visible before the commit
    assert sorted(f.name for f in out.iterdir()) == ["gains.json", "report.md", "validation.json"]
    assert all(f.read_text() == "new" for f in out.iterdir())
    with pytest.raises(RuntimeError, match="OUTPUT_NAMES"):  # every output known to --overwrite
        with staged_outputs(out) as stage:
            (stage / "unlisted.txt").write_text("x")
    assert not (out / STAGING_NAME).exists() and not (out / "unlisted.txt").exists()


def test_an_interrupted_commit_is_finished_or_undone_by_the_next_start(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    _write_set(out, "old")
    # killed after the commit point: the ready set is moved into place by the next start
    (out / READY_NAME).mkdir()
    _write_set(out / READY_NAME, "new")
    (out / "gains.json").unlink()
    (out / "gains.json").write_text("new")  # part of the move had happened
    (out / READY_NAME / "gains.json").unlink()
    prepare_out_dir(out, resume=True, overwrite=False)
    assert not (out / READY_NAME).exists()
    assert all(f.read_text() == "new" for f in out.iterdir())
    # killed before the commit point: the staging directory is deleted, the set stays
    (out / STAGING_NAME).mkdir()
    (out / STAGING_NAME / "gains.json").write_text("newer")
    prepare_out_dir(out, resume=True, overwrite=False)
    assert not (out / STAGING_NAME).exists()
    assert (out / "gains.json").read_text() == "new"


def test_a_run_killed_while_writing_its_outputs_leaves_the_previous_set(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    _write_set(out, "old")
    script = (
        "import os, sys, time\n"
        "from pathlib import Path\n"
        "from tuning._io import staged_outputs\n"
        "with staged_outputs(sys.argv[1]) as stage:\n"
        "    (stage / 'gains.json').write_text('new')\n"
        "    print('written', flush=True)\n"
        "    time.sleep(60)\n"
        "    (stage / 'report.md').write_text('new')\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(out)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "written"
    proc.kill()
    proc.wait()
    assert all(f.read_text() == "old" for f in out.glob("*.*") if f.is_file())
    prepare_out_dir(out, resume=True, overwrite=False)
    assert not (out / STAGING_NAME).exists()
    assert sorted(f.name for f in out.iterdir()) == ["gains.json", "report.md", "validation.json"]
    assert all(f.read_text() == "old" for f in out.iterdir())


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_prepare_out_dir_refuses_a_read_only_place(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(ValueError, match="not writable|cannot create"):
            prepare_out_dir(locked / "run", resume=False, overwrite=False)
    finally:
        locked.chmod(0o700)


def test_a_refused_resume_fails_before_the_setup_is_built(tmp_path, monkeypatch, capsys):
    """--resume checks the checkpoint (here: only a legacy pickle there) before it samples
    the plants or runs a sweep: the setup is never built."""
    import tuning._setup
    from tuning import optimize

    def no_setup(config):
        raise AssertionError("make_setup called before the checkpoint was checked")

    monkeypatch.setattr(tuning._setup, "make_setup", no_setup)
    out = tmp_path / "run"
    out.mkdir()
    (out / "checkpoint.pkl").write_bytes(b"not loaded")
    rc = optimize.main(["--axis", "bucket", "--out", str(out), "--resume", "--no-progress"])
    assert rc == 2
    assert "never loaded" in capsys.readouterr().err
