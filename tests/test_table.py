"""The view-shift table's protocol (experiments/table.py, issue 16): disjoint episode sets, a checkpoint choice that
reads validation episodes only, the drop arithmetic, resumable units, stored averages, the paper's figures; and the
camera shifts beyond the paper's (envs/viewshift.py).

The mechanics tests adopt the session's tiny policy (conftest ``tiny``; no policy is trained here) with --use-policy
and evaluate 4 validation and 4 reported episodes (the tiny evaluation batch, so the physics the fixture compiled is
reused) at 2 keyframes."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import time

import numpy as np
import pytest

import envs
from envs import cameras, episodes, viewshift, workspace
from experiments import table
from gem3d_jax import evaluation

from conftest import POLICY_TASK

N_EP = 4  # validation and reported episodes of the mechanics tests
COLS = ("method", "seed", "task", "split", "shift", "step", "success", "ci_low", "ci_high", "k", "episodes")


def _args(tiny, root, out):
    return ["--preset", "tiny", "--tasks", POLICY_TASK, "--methods", "gem3d", "--seeds", "0", "--episodes", str(N_EP),
            "--val-episodes", str(N_EP), "--max-keyframes", "2", "--root", root, "--out", out, "--name", "t",
            "--use-policy", f"gem3d:{POLICY_TASK}:0={tiny['policy']}"]


class _Spy:
    """Records the calls of a module function it replaces (and passes them on)."""

    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def __call__(self, *a, **k):
        self.calls.append((a, k))
        return self.fn(*a, **k)


def _read(out):
    with open(os.path.join(out, "t.csv")) as f:
        rows = list(csv.DictReader(f))
    with open(os.path.join(out, "t.json")) as f:
        summ = json.load(f)
    with open(os.path.join(out, "t.md")) as f:
        md = f.read()
    return rows, summ, md


def _run(args, monkeypatch):
    from experiments import evaluate

    choose = _Spy(table.choose_step)
    ev = _Spy(evaluate.evaluate_checkpoint)
    monkeypatch.setattr(table, "choose_step", choose)
    monkeypatch.setattr(evaluate, "evaluate_checkpoint", ev)
    rc = table.main(args)
    return rc, choose, ev


@pytest.fixture(scope="module")
def first_run(tiny, tmp_path_factory):
    """One complete table (1 task, gem3d, seed 0) on the adopted tiny policy."""
    d = tmp_path_factory.mktemp("table")
    root, out = str(d / "runs"), str(d / "results")
    with pytest.MonkeyPatch.context() as mp:
        rc, choose, ev = _run(_args(tiny, root, out), mp)
    rows, summ, md = _read(out)
    return {"rc": rc, "choose": choose, "evals": ev, "rows": rows, "summ": summ, "md": md, "root": root, "out": out,
            "dir": d}


def _copy(first_run, tmp_path):
    root, out = str(tmp_path / "runs"), str(tmp_path / "results")
    shutil.copytree(first_run["root"], root)
    shutil.copytree(first_run["out"], out)
    return root, out


# ------------------------------------------------------------------------------------------------ episode sets


def test_episode_sets_share_no_initial_layout(tiny):
    """Demonstrations, validation and reported episodes: no two share the movable bodies' reset qpos. The keys come
    from the evaluator's own rule at the table's seeds; the demonstration files' reset frames are checked to be that
    rule's episodes of collection seed 0, whose first 20 (the default / small presets' demonstrations) are compared."""
    import jax.numpy as jnp

    from envs import rollout
    from experiments import configs

    env = envs.load(POLICY_TASK)
    args = table.parse(["--preset", "tiny"])
    sets = {"validation": (args.val_seed, 20), "reported": (configs.policy_preset("tiny").eval.seed, 100)}
    assert args.val_seed == table.VALIDATION_SEED and args.report_seed is None  # None = the preset's eval seed
    files = episodes.list_episodes(tiny["policy_data"], POLICY_TASK)
    demo_seeds = {int(re.match(r"episode_(\d+)_", os.path.basename(f)).group(1)) for f in files}
    assert demo_seeds == {0}
    ids = [np.arange(n) for _, n in sets.values()] + [np.arange(max(20, len(files)))]
    seeds = [s for s, _ in sets.values()] + [0]
    keys = jnp.concatenate([evaluation.episode_keys(s, i) for s, i in zip(seeds, ids)])
    var = jnp.concatenate([evaluation.episode_variations(env, i) for i in ids])
    reset = rollout.compiled(env, "reset")
    n = keys.shape[0]
    pad = np.arange(-(-n // N_EP) * N_EP) % n  # batches of the tiny evaluation's size: its compiled reset
    qpos = np.concatenate([np.asarray(reset(keys[pad[b:b + N_EP]], var[pad[b:b + N_EP]]).data.qpos)
                           for b in range(0, len(pad), N_EP)])[:n]
    gripper = set(range(env.hand_qpos, env.hand_qpos + 7)) | set(env.finger_qpos.tolist())
    movable = np.array([i for i in range(qpos.shape[1]) if i not in gripper])
    q = qpos[:, movable]
    bounds = np.cumsum([0] + [len(i) for i in ids])
    val, rep, demo_re = (q[bounds[j]:bounds[j + 1]] for j in range(3))
    demo = np.stack([episodes.read(f)["qpos"][0][movable] for f in files])
    # the demonstrations' reset frames are the rule's episodes of collection seed 0: the rule is the collector's
    assert np.allclose(demo, demo_re[: len(files)], atol=1e-5)
    demo = demo_re
    for a_name, a, b_name, b in (("demonstration", demo, "validation", val), ("demonstration", demo, "reported", rep),
                                 ("validation", val, "reported", rep)):
        gap = np.abs(a[:, None] - b[None]).max(-1)  # (A, B) largest coordinate difference
        assert gap.min() > 1e-3, f"a {a_name} and a {b_name} episode share a layout ({gap.min():.2e})"


# ------------------------------------------------------------------------------------------------ the table's run


def test_table_runs_every_unit_once(first_run):
    r = first_run
    assert r["rc"] == 0, r["md"]
    # 2 checkpoints on validation + 3 shift levels at the chosen one
    assert len(r["evals"].calls) == 5
    units = os.listdir(os.path.join(r["root"], "units"))
    assert sum(u.startswith("eval__") for u in units) == 5 and sum(u.startswith("policy__") for u in units) == 1
    assert "Nothing: every unit of this table is done." in r["md"]
    assert "protocol single-task (paper Table 2)" in r["md"] and "Tables 1 (train view) and 2" in r["md"]
    assert "multi-task table" not in r["md"]


def test_checkpoint_choice_reads_validation_only(first_run, tiny, tmp_path, monkeypatch):
    r = first_run
    args = table.parse(_args(tiny, "x", "y"))
    calls = r["choose"].calls
    assert calls, "choose_step was never called"
    for (val,), _ in calls:
        assert sorted(val) == [480, 600]  # the tiny policy's 80% and final checkpoints
        for recs in val.values():
            for rec in recs:
                assert rec["spec"]["split"] == "validation" and rec["spec"]["shift"] == "none"
                assert rec["spec"]["env_seed"] == args.val_seed
    # every reported evaluation ran after validation, at the chosen step only, on the reported seed
    order = [(k["seed"], k["step"], a[2]) for a, k in r["evals"].calls]
    assert [o[0] for o in order[:2]] == [args.val_seed] * 2 and {o[0] for o in order[2:]} == {1000}
    chosen = table.choose_step({st: [rec for rec in recs] for st, recs in calls[-1][0][0].items()})
    assert {o[1] for o in order[2:]} == {chosen}
    # flip the validation result: the choice (and so the reported cells) follow, the reported units play no part
    root, out = _copy(r, tmp_path)
    other = 480 if chosen == 600 else 600
    u = table.Units(os.path.join(root, "units"))
    for st, s in ((chosen, 0.0), (other, 1.0)):
        uid = f"eval__{POLICY_TASK}__gem3d__s0__{POLICY_TASK}__validation__none__step{st}"
        rec = u.get(uid)
        rec["success"], rec["successes"] = s, [int(s)] * N_EP
        u.put(uid, rec)
    for sh in table.SHIFTS:  # reported success 100% at the old step must not keep it chosen
        uid = f"eval__{POLICY_TASK}__gem3d__s0__{POLICY_TASK}__report__{sh}__step{chosen}"
        rec = u.get(uid)
        rec["success"] = 1.0
        u.put(uid, rec)
    rc, choose, ev = _run(_args(tiny, root, out) + ["--report-only"], monkeypatch)
    assert rc == 0 and not ev.calls
    rows, summ, md = _read(out)
    assert {int(x["step"]) for x in rows if x["split"] == "report"} == set()
    assert all(f"report__{sh}__step{other}" in " ".join(summ["remaining"]) for sh in table.SHIFTS)


def test_policy_cost_estimate_per_method_and_cold_collection(tmp_path):
    """The planner prices a policy by its method's warm rate, plus the cold overhead when its task's demonstrations
    are not collected yet in the process (the two GEM3D policies lost at the end of two GPU calls, 2026-12-23)."""
    u = table.Units(str(tmp_path / "units"))
    recs = [("gem3d", 50.0, False), ("gem3d", 54.0, False), ("gem3d", 100.0, True), ("peract", 18.0, False),
            ("peract", 20.0, False)]
    for i, (m, wall, cold) in enumerate(recs):
        u.put(f"policy__{i}", dict(kind="policy", device="d", wall_s=wall, train_steps=1000, cold=cold,
                                   spec=dict(method=m)))
    b = table.Budget(None, 0.0, u, "d")
    assert b.estimate("policy", steps=1000, method="peract", cold=False) == pytest.approx(19.0)
    assert b.estimate("policy", steps=1000, method="gem3d", cold=False) == pytest.approx(52.0)
    assert b.estimate("policy", steps=1000, method="gem3d", cold=True) == pytest.approx(52.0 + 48.0)
    assert b.estimate("policy", steps=2000, method="gem3d", cold=False) == pytest.approx(104.0)
    # a method never timed has no estimate (the planner assumes --guess-s); units written before the flag (no
    # "cold"): a cold unit is priced at the slowest seen
    assert b.estimate("policy", steps=1000, method="gnfactor", cold=False) is None
    u2 = table.Units(str(tmp_path / "old"))
    for i, wall in enumerate((30.0, 50.0, 90.0)):
        u2.put(f"policy__{i}", dict(kind="policy", device="d", wall_s=wall, train_steps=1000, spec=dict(method="gem3d")))
    b2 = table.Budget(None, 0.0, u2, "d")
    assert b2.estimate("policy", steps=1000, method="gem3d", cold=False) == pytest.approx(50.0)
    assert b2.estimate("policy", steps=1000, method="gem3d", cold=True) == pytest.approx(90.0)
    assert table.Budget(None, 0.0, table.Units(str(tmp_path / "none")), "d").estimate(
        "policy", steps=10, method="gem3d", cold=True) is None


def test_an_evaluation_never_timed_is_priced_at_its_own_guess(tmp_path, capsys):
    """--guess-eval-s prices a never-timed evaluation apart from --guess-s (policies), and falls back to it."""
    u = table.Units(str(tmp_path / "units"))
    b = table.Budget(100.0, time.perf_counter(), u, "d", guess=240.0, guess_eval=30.0)
    assert b.guess_eval == 30.0 and b.estimate("eval", episodes=20, max_keyframes=10, cold=True) is None
    assert b.allows("an evaluation", None, guess=b.guess_eval)  # ~100 s left > 30 s
    assert not b.allows("a policy", None)  # the policy's guess, 240 s, does not fit
    assert "assumed 240 s" in capsys.readouterr().out
    assert table.Budget(100.0, 0.0, u, "d", guess=240.0).guess_eval == 240.0
    # --cost-scale: tables sharing a device plan each unit at a multiple of its estimate and of the guesses
    shared = table.Budget(100.0, time.perf_counter(), u, "d", guess=240.0, guess_eval=30.0, scale=4.0)
    assert not shared.allows("an evaluation", None, guess=shared.guess_eval)  # 120 s > ~100 s left
    assert shared.allows("a unit", 20.0) and not shared.allows("a unit", 30.0)  # 80 s fits, 120 s does not
    with pytest.raises(SystemExit):
        table.parse(["--cost-scale", "0"])


def test_set_overrides_every_policy_run_and_bad_fields_stop_early(tmp_path):
    """--set FIELD=VALUE reaches every policy run the table trains (after the method's own settings) and is listed
    with the deviations; a field that does not exist stops the table before any work, by name."""
    from gem3d_jax.errors import ConfigError

    def make(*extra):
        args = table.parse(["--preset", "tiny", "--tasks", POLICY_TASK, "--methods", "peract,gem3d", *extra])
        args.preset_auto, args.name, args.root = None, "t", str(tmp_path / "t")
        return table.Table(args, "cmd", 0.0)

    t = make("--set", "policy.lr=0.02", "--set", "policy.trans_label_sigma=0.5")
    for key in t.keys:
        run = t.policy_run(key)
        assert run.policy.lr == 0.02 and run.policy.trans_label_sigma == 0.5, key
        assert run.policy.distill == table.METHODS[key.method][0]
    assert t.meta([])["policy_set"] == ["policy.lr=0.02", "policy.trans_label_sigma=0.5"]
    assert make().policy_run(t.keys[0]).policy.lr != 0.02
    with pytest.raises(ConfigError, match="policy.no_such_field"):
        make("--set", "policy.no_such_field=1")
    with pytest.raises(SystemExit):
        table.parse(["--set", "policy.lr"])


def test_a_policy_of_an_older_expert_is_retrained(tmp_path, monkeypatch):
    """A policy unit whose demonstrations an older expert made (turn_tap's expert is version 2; units written before
    the version was recorded count as 1) is retired with its evaluations and its run kept under stale/, and the
    policy is trained again; an up-to-date unit (meat_on_grill, version 1) is kept."""
    from experiments import prepare

    args = table.parse(["--preset", "tiny", "--tasks", "turn_tap,meat_on_grill", "--methods", "peract"])
    args.preset_auto, args.name, args.root = None, "t", str(tmp_path / "t")
    t = table.Table(args, "cmd", 0.0)
    tap, meat = (k for k in t.keys)
    assert (tap.scope, meat.scope) == ("turn_tap", "meat_on_grill")
    demos = {"turn_tap": {"seeds": [0], "episodes": 6}, "meat_on_grill": {"seeds": [0], "episodes": 6}}
    for key in (tap, meat):
        wd = t.policy_dir(key)
        os.makedirs(wd)
        open(os.path.join(wd, "metrics.jsonl"), "w").write("{}\n")
        rec = dict(kind="policy", spec=t._policy_spec(key), workdir=wd, steps=[240, 300], train_id="abc",
                   adopted=False, demonstrations={key.scope: demos[key.scope]})
        t.units.put(f"policy__{key.id}", rec)
        t.units.put(table.eval_id(key, key.scope, "report", "none", 300), dict(kind="eval", train_id="abc"))
    assert table.stale_experts(t.units.get(f"policy__{tap.id}")) == [("turn_tap", 1, 2)]
    assert table.stale_experts(t.units.get(f"policy__{meat.id}")) == []
    assert table.stale_experts({"demonstrations": {"turn_tap": {"expert_version": 2}}}) == []

    class Retrain(Exception):
        pass

    def stop(run, progress=True):
        raise Retrain(run.data.tasks)

    monkeypatch.setattr(prepare, "policy_data", stop)
    with pytest.raises(Retrain):
        t.ensure_policy(tap, [])
    left = os.listdir(t.units.folder)
    assert f"policy__{tap.id}.json" not in left and not [u for u in left if u.startswith(f"eval__{tap.id}")]
    assert sorted(os.listdir(os.path.join(t.units.folder, "stale"))) == sorted(
        [f"policy__{tap.id}.json", table.eval_id(tap, "turn_tap", "report", "none", 300) + ".json"])
    moved = os.path.join(args.root, "policies", "stale", f"{tap.id}-abc", "metrics.jsonl")
    assert os.path.exists(moved) and not os.path.exists(t.policy_dir(tap))
    assert f"policy__{meat.id}.json" in left and os.path.isdir(t.policy_dir(meat))


def test_gaps_name_the_policies_a_table_extended_piecewise_lacks():
    """A table grown by narrower commands (seed 1 for two of three tasks) is complete for each command's grid; its
    report still names the policies its whole grid lacks."""
    K = table.PolicyKey
    keys = [K(t, (t,), m, s) for t in ("a", "b", "c") for m in ("gem3d", "peract") for s in (0, 1)
            if not (t == "c" and s == 1)]
    assert table.Table.gaps(keys) == ["c x gem3d x seed 1", "c x peract x seed 1"]
    assert table.Table.gaps(keys[:4]) == []


def test_report_columns_keep_the_papers_task_order():
    """Calls extending a table one task at a time must not reorder its columns: the paper's order, then the rest."""
    assert table.report_order(["turn_tap", "meat_on_grill", "phone_on_base"]) == [
        "turn_tap", "phone_on_base", "meat_on_grill"]
    assert table.report_order(["pick_block", "meat_on_grill", "close_jar", "meat_on_grill", "stack_blocks"]) == [
        "close_jar", "meat_on_grill", "pick_block", "stack_blocks"]


def test_relative_drop_by_hand():
    assert table.relative_drop(0.5, 0.3) == pytest.approx(0.4)
    assert table.relative_drop(0.0, 0.1) is None and table.relative_drop(None, 0.1) is None
    rows = []
    cells = {  # task: shift: (seed 0, seed 1) success
        "a": {"none": (0.5, 0.3), "moderate": (0.2, 0.2), "large": (0.1, 0.1)},
        "b": {"none": (0.1, 0.1), "moderate": (0.08, 0.04), "large": (0.1, 0.1)},
        "c": {"none": (0.0, 0.0), "moderate": (0.1, 0.1), "large": (0.0, 0.0)},
    }
    for t, d in cells.items():
        for sh, vs in d.items():
            for seed, v in enumerate(vs):
                rows.append(dict(split="report", method="m", task=t, shift=sh, seed=seed, success=v, ci_low=0, ci_high=1,
                                 k=0, episodes=10, step=1))
    s = table.aggregate(rows, ["a", "b", "c"], ["m"], [0, 1])
    assert s["cells"]["m"]["a"]["none"]["mean"] == pytest.approx(40.0)
    assert s["cells"]["m"]["a"]["none"]["std"] == pytest.approx(math.sqrt(200.0))  # sample std of 50, 30
    assert s["drops"]["m"]["a"]["moderate"] == pytest.approx(50.0)  # (40 - 20) / 40
    assert s["drops"]["m"]["b"]["moderate"] == pytest.approx(40.0)  # (10 - 6) / 10
    assert s["drops"]["m"]["c"]["moderate"] is None  # train-view success 0: n/a
    av = s["average"]["m"]
    assert av["none"] == pytest.approx(50 / 3) and av["moderate"] == pytest.approx(12.0)
    assert av["drop_of_mean_moderate"] == pytest.approx(28.0)  # (16.67 - 12) / 16.67
    assert av["mean_of_drops_moderate"] == pytest.approx(45.0) and av["drop_tasks_moderate"] == ["a", "b"]
    # the paper's GEM3D row: its cells give 21.3-21.7% (moderate) and 29.4-30.4% (large), not the stated figures
    g = table.paper_derived()["GEM3D"]
    for sh, lo, hi in (("moderate", 21.25, 21.75), ("large", 29.35, 30.45)):
        for k in (f"drop_of_mean_{sh}", f"mean_of_drops_{sh}", f"drop_of_stated_mean_{sh}"):
            assert lo <= g[k] <= hi, (k, g[k])
    assert g["mean_of_drops_moderate"] == pytest.approx(21.30, abs=0.01)
    assert g["drop_of_mean_large"] == pytest.approx(30.42, abs=0.01)


def test_rerun_after_kill_skips_finished_units(first_run, tiny, tmp_path, monkeypatch):
    root, out = _copy(first_run, tmp_path)
    units = os.path.join(root, "units")
    gone = f"eval__{POLICY_TASK}__gem3d__s0__{POLICY_TASK}__report__moderate"
    torn = f"eval__{POLICY_TASK}__gem3d__s0__{POLICY_TASK}__report__large"
    for f in os.listdir(units):
        if f.startswith(gone):
            os.remove(os.path.join(units, f))
        if f.startswith(torn):
            p = os.path.join(units, f)
            text = open(p).read()
            open(p, "w").write(text[: len(text) // 2])  # a torn file (atomic writes never leave one; be safe anyway)
    # a budget too short for the next unit: stops before it, the partial outputs are valid and say what is missing
    # (1 ms: on a fast CPU one of these 4-episode evaluations takes less than a second)
    rc, _, ev = _run(_args(tiny, root, out) + ["--budget-s", "0.001"], monkeypatch)
    assert rc == 3 and not ev.calls
    rows, summ, md = _read(out)
    assert {x["shift"] for x in rows if x["split"] == "report"} == {"none"}
    assert len(summ["remaining"]) == 2 and "2 unit(s) of this table are not run yet" in md
    line = next(ln for ln in md.splitlines() if ln.startswith("| gem3d | moderate"))
    assert line.split("|")[3].strip() == "-"
    # the rerun does the two missing units only, and gives the same success and interval columns
    rc, _, ev = _run(_args(tiny, root, out), monkeypatch)
    assert rc == 0 and len(ev.calls) == 2
    rows, _, _ = _read(out)
    key = lambda x: tuple(x[c] for c in COLS)  # noqa: E731
    assert sorted(map(key, rows)) == sorted(map(key, first_run["rows"]))


def test_a_trained_policy_needs_only_its_chosen_checkpoint(first_run, tiny, tmp_path, monkeypatch):
    """Once the validations chose a step, the remaining reported evaluations read only that checkpoint: a later GPU
    call that carried just it (experiments/table_state.py) evaluates the policy instead of retraining it."""
    root, out = _copy(first_run, tmp_path)
    best = int(next(x["step"] for x in first_run["rows"] if x["split"] == "report"))
    gone = f"eval__{POLICY_TASK}__gem3d__s0__{POLICY_TASK}__report__moderate"
    for f in os.listdir(os.path.join(root, "units")):
        if f.startswith(gone):
            os.remove(os.path.join(root, "units", f))
    monkeypatch.setattr(table.Table, "_checkpoint_steps", staticmethod(lambda workdir: [best]))
    rc, _, ev = _run(_args(tiny, root, out), monkeypatch)
    assert rc == 0 and len(ev.calls) == 1 and ev.calls[0][1]["step"] == best


def _md_success(md):
    """{(method, shift label): ([cell means], avg)} from the markdown's success table."""
    sec = md.split("## Success (%)")[1].split("\n## ")[0]
    out = {}
    for ln in sec.splitlines():
        if not ln.startswith("| ") or ln.startswith("| method") or ln.startswith("|---"):
            continue
        c = [x.strip() for x in ln.strip("|").split("|")]
        num = lambda s: None if s == "-" else float(s.split()[0])  # noqa: E731
        out[(c[0], c[1])] = ([num(x) for x in c[2:-1]], num(c[-1]))
    return out


def _synthetic(protocol):
    rows = []
    rng = np.random.default_rng(0)
    for m in ("gem3d", "peract"):
        for t in ABL:
            for sh in table.SHIFTS:
                for seed in (0, 1, 2):
                    if (m, t, seed) == ("peract", "turn_tap", 2) or (m, t, sh) == ("peract", "meat_on_grill", "large"):
                        continue  # a partial table: one seed and one cell missing
                    rows.append(dict(split="report", method=m, task=t, shift=sh, seed=seed, scope="s",
                                     success=float(rng.integers(0, 11)) / 10, ci_low=0.0, ci_high=1.0, k=1, episodes=10,
                                     step=3))
    s = table.aggregate(rows, list(ABL), ["gem3d", "peract"], [0, 1, 2])
    s.update(protocol=protocol, name="syn", remaining=[], meta=dict(
        preset="tiny", preset_auto=None, device="cpu", commits=["x"], commands=["c"], episodes=10, val_episodes=20,
        max_keyframes=25, val_seed=2000, report_seed=1000, steps=1, seeds=[0, 1, 2], tasks=list(ABL),
        methods=["gem3d", "peract"], demo_seeds={t: [0] for t in ABL}, notes=[]))
    return s, rows


ABL = table.ABLATION_TASKS


def test_stored_averages_are_means_of_stored_cells(first_run):
    _check_averages(first_run["summ"], first_run["md"])


@pytest.mark.parametrize("protocol", ["single_task", "multi_task"])
def test_stored_averages_of_a_partial_table(protocol):
    """Three seeds, one seed and one cell missing: the averages, the drops and the protocol labels."""
    summ, rows = _synthetic(protocol)
    md = table.markdown(summ, rows)
    label = "single-task (paper Table 2)" if protocol == "single_task" else "multi-task (paper's multi-task"
    assert f"protocol {label}" in md
    assert ("Tables 1 (train view) and 2" in md) == (protocol == "single_task")
    assert ("paper's policy ablation" in md) == (protocol == "multi_task")
    _check_averages(summ, md)
    assert summ["average"]["peract"]["tasks"] == ["phone_on_base", "turn_tap"]
    assert summ["cells"]["peract"]["turn_tap"]["none"]["n_seeds"] == 2
    assert "(2/3 tasks)" in md


def _check_averages(summ, md):
    tasks = summ["tasks"]
    parsed = _md_success(md)
    n_checked = 0
    for m in summ["methods"]:
        av = summ["average"][m]
        if not av["tasks"]:  # a partial table (a CPU run still going): this method has no finished cell yet
            assert all(parsed[(m, table.SHIFT_NAMES[sh])][1] is None for sh in summ["shifts"]), (m, parsed)
            continue
        for sh in summ["shifts"]:
            cells = [summ["cells"][m][t][sh]["mean"] for t in av["tasks"]]
            assert av[sh] == pytest.approx(sum(cells) / len(cells), abs=1e-9)
            md_cells, md_avg = parsed[(m, table.SHIFT_NAMES[sh])]
            chosen = [md_cells[tasks.index(t)] for t in av["tasks"]]
            assert abs(md_avg - sum(chosen) / len(chosen)) <= 0.1, (m, sh, md_cells, md_avg)
            n_checked += 1
            if sh != "none":
                dt = av[f"drop_tasks_{sh}"]
                if dt:
                    mean = sum(summ["drops"][m][t][sh] for t in dt) / len(dt)
                    assert av[f"mean_of_drops_{sh}"] == pytest.approx(mean, abs=1e-9)
            for t in tasks:  # every cell is the mean of its seeds
                c = summ["cells"][m][t].get(sh)
                if c:
                    ps = [v["success"] for v in c["per_seed"].values()]
                    assert c["mean"] == pytest.approx(sum(ps) / len(ps), abs=1e-9)
    assert n_checked >= 3
    for (m, sh), (cells, avg) in parsed.items():  # the paper's rows beside ours: Avg = the mean of the cells shown
        if m.endswith("(paper)"):
            shown = [c for c in cells if c is not None]
            assert abs(avg - sum(shown) / len(shown)) <= 0.1, (m, sh, cells, avg)



COMMITTED = sorted(p[:-5] for p in os.listdir(os.path.join(os.path.dirname(__file__), "..", "results"))
                   if p.startswith("viewshift_") and p.endswith(".json"))


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_tables_are_consistent(name):
    """The results tables in results/ (made on other machines): averages, drops and the markdown agree with the
    stored cells, every cell's successes match its episode count, the CSV holds one row per reported unit, and the
    markdown names the devices of those rows."""
    base = os.path.join(os.path.dirname(__file__), "..", "results", name)
    summ = json.load(open(base + ".json"))
    _check_averages(summ, open(base + ".md").read())
    n = 0
    for m in summ["methods"]:
        for t in summ["tasks"]:
            for sh, c in summ["cells"][m][t].items():
                for v in c["per_seed"].values():
                    assert v["success"] == pytest.approx(100.0 * v["k"] / v["episodes"], abs=1e-9)
                    assert v["ci_low"] <= v["success"] <= v["ci_high"]
                    n += 1
    with open(base + ".csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("split", "report") == "report"]
    assert len(rows) == n > 0
    # the header names the devices its rows ran on (not the machine that last rewrote the report)
    assert f"device {', '.join(sorted({r['device'] for r in rows}))};" in open(base + ".md").read()

# The figures as issue 16 gives them (verbatim), parsed independently of experiments/table.py.
ISSUE_FIGURES = """
Train view (Table 1), tasks close_jar / meat_off_grill / turn_tap / phone_on_base / open_jar / meat_on_grill:
PerAct 19.0 / 28.3 / 43.7 / 51.3 / 26.7 / 16.0; ManiGaussian 27.3 / 30.0 / 44.0 / 66.3 / 38.3 / 30.7;
ManiGaussian (w Distill) 31.0 / 35.3 / 42.7 / 64.3 / 33.7 / 48.7; GEM3D 44.7 / 44.3 / 54.0 / 67.3 / 40.0 / 61.0.
Moderate shift (Table 2), same task order, then the average with its relative drop:
PerAct 7.7 / 19.7 / 14.0 / 0.3 / 2.0 / 12.3, avg 9.3 (69.80%); ManiGaussian 15.3 / 17.0 / 32.3 / 30.7 /
18.3 / 24.3, avg 23.0 (41.62%); ManiGaussian (w Distill) 20.3 / 23.7 / 34.0 / 40.0 / 21.7 / 42.3, avg 30.3
(28.87%); GEM3D 33.7 / 33.0 / 47.4 / 48.3 / 34.3 / 47.0, avg 40.7 (22.03%).
Large shift (Table 2): PerAct 2.8 / 15.7 / 9.7 / 1.0 / 3.3 / 4.8, avg 6.2 (79.87%); ManiGaussian 10.3 /
16.3 / 27.0 / 23.7 / 21.5 / 16.0, avg 19.1 (51.52%); ManiGaussian (w Distill) 21.5 / 16.3 / 32.0 / 33.7 /
23.0 / 28.2, avg 25.8 (39.43%); GEM3D 30.2 / 26.0 / 45.3 / 39.0 / 35.8 / 40.3, avg 36.1 (29.67%).
Multi-task, 4 tasks (train / moderate / large): PerAct 26.1 / 6.4 / 5.6; ManiGaussian (w Distill) 47.1 /
30.7 / 26.5; GEM3D 52.9 / 41.2 / 36.4.
Policy ablation, multi-task on 3 tasks: pretrain-finetune 32.2 / 21.1 / 15.1; single-step 54.6 / 41.7 /
37.7; GEM3D 58.0 / 45.9 / 39.6. Pretraining views, same setting: 8 views 58.8 / 45.9 / 39.6; 4 views 54.6
/ 42.4 / 37.3; 2 views 54.9 / 40.3 / 33.6; without splatting 47.2 / 33.4 / 30.8.
"""


def _issue_rows(section: str) -> dict:
    """{row name: [numbers]} of one ';'-separated section of the issue text."""
    out = {}
    for part in section.replace("\n", " ").split(";"):
        m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9() -]*?[A-Za-z)])\s+([\d.\s/]+?)(?:,\s*avg\s+([\d.]+)\s*\(([\d.]+)%\))?\.?\s*$",
                     part)
        assert m, part
        out[m.group(1)] = [float(x) for x in m.group(2).split("/")] + (
            [float(m.group(3)), float(m.group(4))] if m.group(3) else [])
    return out


def test_stored_paper_figures_are_the_issues():
    text = ISSUE_FIGURES
    sec = {
        "none": text.split("meat_on_grill:")[1].split("Moderate shift")[0],
        "moderate": text.split("relative drop:")[1].split("Large shift")[0],
        "large": text.split("Large shift (Table 2):")[1].split("Multi-task")[0],
    }
    t2 = table.PAPER["table2"]
    assert t2["tasks"] == ("close_jar", "meat_off_grill", "turn_tap", "phone_on_base", "open_jar", "meat_on_grill")
    for sh, s in sec.items():
        rows = _issue_rows(s)
        assert set(rows) == set(t2["rows"]), rows.keys()
        for name, nums in rows.items():
            row = t2["rows"][name]
            assert list(row[sh]) == nums[:6], (sh, name)
            if sh != "none":
                assert [row["avg"][sh], row["drop"][sh]] == nums[6:], (sh, name)
    multi = _issue_rows(text.split("(train / moderate / large):")[1].split("Policy ablation")[0])
    assert {k: list(v) for k, v in table.PAPER["multi_task"]["rows"].items()} == multi
    abl = _issue_rows(text.split("multi-task on 3 tasks:")[1].split("Pretraining views")[0])
    assert {k: list(v) for k, v in table.PAPER["policy_ablation"]["rows"].items()} == abl
    views = _issue_rows(text.split("same setting:")[1])
    assert {k: list(v) for k, v in table.PAPER["views_ablation"]["rows"].items()} == views
    assert table.PAPER["multi_task"]["tasks"] == ("open_jar", "meat_on_grill", "turn_tap", "phone_on_base")
    assert table.PAPER["policy_ablation"]["tasks"] == ("phone_on_base", "meat_on_grill", "turn_tap")
    note = table.PAPER["table2"]["note"]
    assert "22.03% / 29.67%" in note and "21.3-21.7% / 29.4-30.4%" in note


# ------------------------------------------------------------------------------------------------ view shifts


def test_viewshift_definitions():
    c = np.asarray(workspace.WORKSPACE_CENTRE)
    az0, el0, r0 = viewshift.front_spherical()
    assert (az0, el0, r0) == pytest.approx((cameras.FRONT_AZIMUTH_DEG, cameras.FRONT_ELEVATION_DEG,
                                            cameras.FRONT_DISTANCE))
    for a in (-75.0, 0.0, 20.0):  # no elevation / distance shift: exactly the paper's azimuth shift
        assert np.allclose(viewshift.shifted_pose(viewshift.ViewShift(a)), cameras.shifted_front_pose(a), atol=1e-12)
    for e in (-30.0, 15.0, 45.0):  # elevation: about the look-at point, distance and azimuth (from c) kept
        v = viewshift.shifted_eye(viewshift.ViewShift(elevation_deg=e)) - c
        assert np.linalg.norm(v) == pytest.approx(r0)
        assert math.degrees(math.asin(v[2] / np.linalg.norm(v))) == pytest.approx(el0 + e)
        assert math.degrees(math.atan2(v[1], v[0])) == pytest.approx(az0, abs=1e-9)
    for d in (-0.5, 0.3):  # distance: along the viewing ray
        v = viewshift.shifted_eye(viewshift.ViewShift(distance_m=d)) - c
        v0 = cameras.front_eye() - c
        assert np.linalg.norm(v) == pytest.approx(r0 + d)
        assert np.allclose(v / np.linalg.norm(v), v0 / np.linalg.norm(v0))
    # combined: elevation first (about c), then the azimuth about the robot base's vertical axis (height kept)
    s = viewshift.ViewShift(30.0, 10.0, 0.2)
    e1 = viewshift.shifted_eye(viewshift.ViewShift(0.0, 10.0, 0.2))
    e2 = viewshift.shifted_eye(s)
    base = np.asarray(workspace.ROBOT_BASE)
    assert e2[2] == pytest.approx(e1[2])
    assert np.linalg.norm((e2 - base)[:2]) == pytest.approx(np.linalg.norm((e1 - base)[:2]))
    T = viewshift.shifted_pose(s)  # looks at the centre
    fwd = c - T[:3, 3]
    assert np.allclose(T[:3, 2], fwd / np.linalg.norm(fwd))
    for bad in (viewshift.ViewShift(elevation_deg=-45), viewshift.ViewShift(elevation_deg=50),
                viewshift.ViewShift(distance_m=-0.8)):
        with pytest.raises(ValueError):
            viewshift.shifted_eye(bad)
    # the evaluator's per-episode rigs carry the elevation / distance shift
    rigs, az = evaluation.episode_rigs("moderate", 3, 16, 16, seed=1, elevation_deg=10.0, distance_m=0.1)
    for a, T in zip(az, np.asarray(rigs.cam2world)[:, 0]):
        assert np.allclose(T, viewshift.shifted_pose(viewshift.ViewShift(float(a), 10.0, 0.1)), atol=1e-5)
    rigs0, _ = evaluation.episode_rigs("moderate", 3, 16, 16, seed=1)
    assert np.allclose(np.asarray(rigs0.cam2world)[:, 0], [cameras.shifted_front_pose(float(a)) for a in az], atol=1e-5)


def test_heatmap_grid_and_plot(tmp_path):
    from experiments import evaluate

    rows = [dict(label=lab, shift=str(a), elevation=e, success=(a + e + 100) / 300, episodes=20)
            for lab in ("gem3d", "peract") for a in (-30.0, 0.0, 30.0) for e in (-15.0, 0.0, 15.0)
            if (lab, a, e) != ("peract", 30.0, 15.0)]
    azs, els, g = evaluate.heatmap_grid(rows, "peract")
    assert azs == [-30.0, 0.0, 30.0] and els == [-15.0, 0.0, 15.0]
    assert g[els.index(0.0), azs.index(-30.0)] == pytest.approx(70 / 300) and np.isnan(g[2, 2])
    evaluate.plot_heatmap(rows, str(tmp_path / "h.png"), POLICY_TASK)
    assert os.path.getsize(tmp_path / "h.png") > 1000
    with pytest.raises(SystemExit):
        evaluate.parse(["--task", POLICY_TASK, "--sweep-elevation", "0,10"])
