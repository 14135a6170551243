"""experiments/table_state.py: a table's state packed in priority order under a size limit, and restored."""

from __future__ import annotations

import json
import os
import tarfile

import pytest

from experiments import table_state


def _write(path: str, nbytes: int = 100) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(os.urandom(nbytes))


@pytest.fixture
def layout(tmp_path, monkeypatch):
    """A table 't' of preset 'tiny' with one finished policy, one whose evaluations remain and one untrained."""
    monkeypatch.chdir(tmp_path)
    _write("runs/t/units/policy__a__peract__s0.json")
    os.makedirs("results", exist_ok=True)
    with open("results/t.json", "w") as f:
        json.dump({"remaining": ["eval__b__peract__s0__b__report__large__step20",
                                 "policy__c__peract__s0"]}, f)
    _write("results/t.md")
    _write("runs/pretrain_tiny/config.json")
    _write("runs/pretrain_tiny/export/params.npz", 2000)
    for pol, ck in (("a__peract__s0", 3 * 2**20), ("b__peract__s0", 2**20), ("c__peract__s0", 2 * 2**20)):
        _write(f"runs/t/policies/{pol}/config.json")
        _write(f"runs/t/policies/{pol}/metrics.jsonl")
        _write(f"runs/t/policies/{pol}/ckpt/20/state", ck)
        _write(f"runs/t/policies/{pol}/ckpt/10/state", ck)  # the 80% checkpoint, which the validations did not choose
    return tmp_path


def test_pack_keeps_priority_order_and_leaves_out_what_does_not_fit(layout):
    report = table_state.pack("t", "tiny", "state.tar", limit_mib=2.6, log=lambda *_: None)
    kept = {what: fits for what, _, fits in report}
    assert [w for w, _, _ in report] == [
        "units and results", "teacher runs/pretrain_tiny", "policy configs and curves",
        "checkpoints of runs/t/policies/b__peract__s0 (unfinished)",
        "checkpoints of runs/t/policies/c__peract__s0 (unfinished)"]  # a's evaluations are done: not carried
    assert kept["checkpoints of runs/t/policies/b__peract__s0 (unfinished)"]  # 1 MiB fits
    assert not kept["checkpoints of runs/t/policies/c__peract__s0 (unfinished)"]  # 1 + 2 MiB do not
    with tarfile.open("state.tar") as tar:
        names = set(tar.getnames())
    assert "runs/pretrain_tiny/export/params.npz" in names and "results/t.json" in names
    assert "runs/t/policies/b__peract__s0/ckpt/20/state" in names
    assert "runs/t/policies/b__peract__s0/ckpt/10/state" not in names  # b's remaining evaluation reads step 20 only
    assert not any(n.startswith("runs/t/policies/c__peract__s0/ckpt") for n in names)
    assert "runs/t/policies/c__peract__s0/metrics.jsonl" in names


def test_unpack_restores_and_refuses_paths_outside_runs_and_results(layout, tmp_path):
    table_state.pack("t", "tiny", "state.tar", log=lambda *_: None)
    dest = tmp_path / "fresh"
    names = table_state.unpack("state.tar", str(dest))
    assert "runs/t/units/policy__a__peract__s0.json" in names
    with open("runs/pretrain_tiny/export/params.npz", "rb") as a, open(dest / "runs/pretrain_tiny/export/params.npz",
                                                                      "rb") as b:
        assert a.read() == b.read()
    with tarfile.open("bad.tar", "w") as tar:
        tar.add("results/t.md", arcname="../escape.md")
    with pytest.raises(ValueError, match="outside runs/ and results/"):
        table_state.unpack("bad.tar", str(dest))
    assert not (tmp_path / "escape.md").exists()


def test_pack_of_nothing_names_the_table(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match="'nope'"):
        table_state.pack("nope", "tiny", "state.tar", log=lambda *_: None)


def test_checkpoints_of_a_policy_whose_choice_is_open_travel_whole(layout):
    ck = "runs/t/policies/b__peract__s0/ckpt"
    assert table_state.needed_checkpoints("runs/t/policies/b__peract__s0",
                                          ["eval__b__peract__s0__b__report__large__step20"]) == [ck + "/20"]
    for left in (["eval__b__peract__s0__b__report__none__(chosen step)"],  # the validations have not chosen yet
                 ["policy__b__peract__s0"],  # its training resumes from the latest checkpoint
                 ["eval__b__peract__s0__b__report__none__step30"]):  # a step that is not on disk
        assert table_state.needed_checkpoints("runs/t/policies/b__peract__s0", left) == [ck]
