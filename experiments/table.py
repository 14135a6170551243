"""The paper's view-shift tables, by its protocol: resumable, in chunks, beside the paper's figures.

    python -m experiments.table                                     # single_task, six tasks, gem3d + peract, seed 0
    python -m experiments.table --preset small --tasks meat_on_grill,phone_on_base,turn_tap --methods peract,gem3d \\
        --episodes 50 --max-keyframes 12
    python -m experiments.table --protocol multi_task --tasks phone_on_base,meat_on_grill,turn_tap --methods all
    python -m experiments.table --budget-s 500                      # stop cleanly before 500 s; rerun to go on
    python -m experiments.table --report-only                       # rewrite results/<name>.* from the units done
    python -m experiments.table --use-policy gem3d:meat_on_grill:0=runs/x/seed0   # a policy trained elsewhere

Protocols (every table says which it follows):
  single_task  the paper's Table 2 (the default): one policy per task, method and training seed, trained on the
               preset's front-view demonstrations; compared with the paper's Tables 1 (train view) and 2.
  multi_task   one policy over all --tasks per method and seed; compared with the paper's multi-task table
               (open_jar, meat_on_grill, turn_tap, phone_on_base) and its ablation tables (phone_on_base,
               meat_on_grill, turn_tap), never with Table 2.

Episodes. Episode i of a set with env seed s resets from the key fold_in(key(s), i), variation i % variations (the
rule of envs/collect.py and gem3d_jax/evaluation.py), so sets with different seeds share no initial layout:
  demonstrations  the preset's collection seed (0), episodes 0 .. N-1 (the seeds are read from the episode files)
  validation      env seed --val-seed (2000), --val-episodes per task (>= 20 by the protocol), train view only
  reported        env seed --report-seed (the preset's eval seed, 1000), --episodes per task and shift level
Every policy, method and seed meets the same validation and reported episodes (paired comparisons); the shift
levels of one set share its layouts and differ only by the camera (envs/cameras.py: none; moderate |azimuth| <= 30
deg; large 60-90 deg, random sign).

Checkpoint choice (paper: the 80% and the final checkpoint, keep the better): per seed (and per task under
single_task) the step with the higher validation success (mean over tasks under multi_task), the final one on a tie.
The reported episodes are evaluated at that step only and never read by the choice.

Units. Each finished piece of work is one JSON file under <root>/units/, written atomically: a teacher
(pretraining run), a policy (training), an evaluation of one checkpoint on one task, split and shift level. A rerun
skips finished units; a unit that is unreadable or written for an older training of its policy is redone; one
written under other settings (episodes, seeds, keyframes) stops the run with the difference named. --budget-s S
estimates the next unit's cost from the units done (same device; a policy is started only when it and its
evaluations fit; --guess-s for a kind never timed, --guess-eval-s for an evaluation) and stops before S seconds,
printing what remains (exit code 3; 0 when the table is complete); results/<name>.{csv,md,json,png} are rewritten
after every unit, so a partial table is always valid ("-" and "not run" mark what is missing).
benchmarks/gpu_results.sh runs it as a sequence of <= 10-minute GPU calls.

Folders: <root> = runs/<name>; policies train in <root>/policies/<scope>__<method>__s<seed> (scope = the task, or
multi_<tasks>), where a policy trained before (its final checkpoint present) is adopted instead of retrained;
teachers are the preset's pretraining runs (runs/pretrain_<preset>, runs/pretrain_<preset>_manigaussian).

Compiled programs: the seeds of one method have the same shapes, so the policy train step, the act function and
the env's physics are compiled once per process and loaded from JAX's persistent compilation cache
($JAX_COMPILATION_CACHE_DIR) for every later seed, checkpoint and task; nothing is vmapped over seeds.

Methods: gem3d (multi-step distillation from the GEM3D teacher), single_step, pretrain_finetune, peract (no
pretraining, no distillation), manigaussian_distill (multi-step distillation, the ManiGaussian-style pretraining
run as teacher), and the baselines that learn their 3D representation jointly with the policy from surround-view
demonstrations: manigaussian_joint (Gaussians regressed from the policy's volume, rendered, plus the dynamics branch)
and gnfactor (a NeRF branch on the same volume).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import io
import json
import math
import os
import re
import statistics
import subprocess
import sys
import time
import uuid

from gem3d_jax.errors import ConfigError, DataError, MissingDataError, UnknownNameError, cli

# ------------------------------------------------------------------------------------------------ constants

METHODS = {  # name: (policy distill mode, teacher kind or None)
    "peract": ("none", None),
    "gem3d": ("multi_step", "gem3d"),
    "single_step": ("single_step", "gem3d"),
    "pretrain_finetune": ("pretrain_finetune", "gem3d"),
    "manigaussian_distill": ("multi_step", "manigaussian"),
    # the joint 3D baselines (issue 18): PerAct's policy plus a branch trained with it (PolicyConfig.aux)
    "manigaussian_joint": ("none", None),
    "gnfactor": ("none", None),
}
METHOD_AUX = {"manigaussian_joint": "manigaussian", "gnfactor": "gnfactor"}  # method -> PolicyConfig.aux
PROTOCOLS = ("single_task", "multi_task")
SHIFTS = ("none", "moderate", "large")
SHIFT_NAMES = {"none": "train view", "moderate": "moderate (0-30 deg)", "large": "large (60-90 deg)"}
VALIDATION_SEED = 2000
MIN_VALIDATION_EPISODES = 20
PAPER_EPISODES = 100
PAPER_SEEDS = 3
PAPER_MAX_KEYFRAMES = 25

PAPER_TASKS = ("close_jar", "meat_off_grill", "turn_tap", "phone_on_base", "open_jar", "meat_on_grill")
MULTI_TASKS = ("open_jar", "meat_on_grill", "turn_tap", "phone_on_base")
ABLATION_TASKS = ("phone_on_base", "meat_on_grill", "turn_tap")

# The paper's figures (success %, mean over 3 seeds), as issue 16 quotes them. Table 2's cells are per task in the
# order of PAPER_TASKS; its train view is Table 1's. The other tables give task means only.
PAPER = {
    "table2": {
        "protocol": "single_task", "tasks": PAPER_TASKS,
        "title": "paper Tables 1 (train view) and 2 (shifts): single-task, 6 tasks, 100 episodes, 3 seeds",
        "rows": {
            "PerAct": {"none": (19.0, 28.3, 43.7, 51.3, 26.7, 16.0),
                       "moderate": (7.7, 19.7, 14.0, 0.3, 2.0, 12.3),
                       "large": (2.8, 15.7, 9.7, 1.0, 3.3, 4.8),
                       "avg": {"moderate": 9.3, "large": 6.2}, "drop": {"moderate": 69.80, "large": 79.87}},
            "ManiGaussian": {"none": (27.3, 30.0, 44.0, 66.3, 38.3, 30.7),
                             "moderate": (15.3, 17.0, 32.3, 30.7, 18.3, 24.3),
                             "large": (10.3, 16.3, 27.0, 23.7, 21.5, 16.0),
                             "avg": {"moderate": 23.0, "large": 19.1}, "drop": {"moderate": 41.62, "large": 51.52}},
            "ManiGaussian (w Distill)": {"none": (31.0, 35.3, 42.7, 64.3, 33.7, 48.7),
                                         "moderate": (20.3, 23.7, 34.0, 40.0, 21.7, 42.3),
                                         "large": (21.5, 16.3, 32.0, 33.7, 23.0, 28.2),
                                         "avg": {"moderate": 30.3, "large": 25.8},
                                         "drop": {"moderate": 28.87, "large": 39.43}},
            "GEM3D": {"none": (44.7, 44.3, 54.0, 67.3, 40.0, 61.0),
                      "moderate": (33.7, 33.0, 47.4, 48.3, 34.3, 47.0),
                      "large": (30.2, 26.0, 45.3, 39.0, 35.8, 40.3),
                      "avg": {"moderate": 40.7, "large": 36.1}, "drop": {"moderate": 22.03, "large": 29.67}},
        },
        "note": ("GEM3D's stated drops (22.03% / 29.67%) do not follow exactly from its own cells (21.3-21.7% / "
                 "29.4-30.4%, depending on the aggregation); they are stored as stated, and the drops recomputed "
                 "from the cells are printed beside them."),
    },
    "multi_task": {
        "protocol": "multi_task", "tasks": MULTI_TASKS,
        "title": "paper's multi-task table: one policy over open_jar, meat_on_grill, turn_tap, phone_on_base",
        "rows": {"PerAct": (26.1, 6.4, 5.6), "ManiGaussian (w Distill)": (47.1, 30.7, 26.5),
                 "GEM3D": (52.9, 41.2, 36.4)},
    },
    "policy_ablation": {
        "protocol": "multi_task", "tasks": ABLATION_TASKS,
        "title": "paper's policy ablation: multi-task on phone_on_base, meat_on_grill, turn_tap",
        "rows": {"pretrain-finetune": (32.2, 21.1, 15.1), "single-step": (54.6, 41.7, 37.7),
                 "GEM3D": (58.0, 45.9, 39.6)},
    },
    "views_ablation": {
        "protocol": "multi_task", "tasks": ABLATION_TASKS,
        "title": "paper's pretraining-views ablation, same setting (no counterpart here: reference only)",
        "rows": {"8 views": (58.8, 45.9, 39.6), "4 views": (54.6, 42.4, 37.3), "2 views": (54.9, 40.3, 33.6),
                 "without splatting": (47.2, 33.4, 30.8)},
    },
}
PAPER_ROW_OF = {  # our method -> the paper's row, per paper table
    "table2": {"peract": "PerAct", "gem3d": "GEM3D", "manigaussian_distill": "ManiGaussian (w Distill)",
               "manigaussian_joint": "ManiGaussian"},
    "multi_task": {"peract": "PerAct", "gem3d": "GEM3D", "manigaussian_distill": "ManiGaussian (w Distill)"},
    "policy_ablation": {"gem3d": "GEM3D", "single_step": "single-step", "pretrain_finetune": "pretrain-finetune"},
    "views_ablation": {},
}

FIELDS = ["protocol", "name", "preset", "method", "seed", "scope", "task", "split", "shift", "step", "chosen",
          "success", "ci_low", "ci_high", "k", "episodes", "env_seed", "max_keyframes", "wall_s", "train_steps",
          "train_wall_s", "policy_dir", "device", "commit", "command", "date"]


class UnitMismatch(DataError):
    """A unit on disk was written under other settings than this run's."""


# ------------------------------------------------------------------------------------------------ small helpers


def commit() -> str:
    if os.environ.get("GEM3D_COMMIT"):
        return os.environ["GEM3D_COMMIT"]
    try:
        c = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True).stdout.strip()
        return c + ("+dirty" if dirty else "")
    except Exception:
        return "unknown"


def device() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}".strip(":")


def relative_drop(train: float | None, shifted: float | None) -> float | None:
    """(train - shifted) / train as a fraction (inputs in any one unit); None when train is 0 or either is missing."""
    if train is None or shifted is None or train <= 0:
        return None
    return (train - shifted) / train


def _mean(xs):
    xs = list(xs)
    return sum(xs) / len(xs) if xs else None


def _std(xs):
    """Sample standard deviation (ddof 1); None for fewer than two values."""
    xs = list(xs)
    if len(xs) < 2:
        return None
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


@dataclasses.dataclass(frozen=True)
class PolicyKey:
    """One policy of the table: scope is the task (single_task) or 'multi_<tasks>' (multi_task)."""

    scope: str
    tasks: tuple
    method: str
    seed: int

    @property
    def id(self) -> str:
        return f"{self.scope}__{self.method}__s{self.seed}"


def eval_id(key: PolicyKey, task: str, split: str, shift: str, step: int) -> str:
    return f"eval__{key.id}__{task}__{split}__{shift}__step{step}"


def choose_step(val: dict) -> int:
    """The checkpoint step to report: ``val`` maps step -> the validation records of that step (one per task of
    the policy); the step with the higher mean validation success wins, the later one on a tie."""
    score = {s: sum(r["success"] for r in rs) / len(rs) for s, rs in val.items()}
    return max(score, key=lambda s: (score[s], s))


# ------------------------------------------------------------------------------------------------ units


class Units:
    """The finished units of one table: ``<folder>/<unit id>.json``, written atomically."""

    def __init__(self, folder: str):
        self.folder = folder
        os.makedirs(folder, exist_ok=True)

    def path(self, uid: str) -> str:
        return os.path.join(self.folder, uid + ".json")

    def get(self, uid: str) -> dict | None:
        p = self.path(uid)
        if not os.path.exists(p):
            return None
        try:
            with open(p) as f:
                return json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            print(f"unit {uid} is unreadable (a damaged file): redoing it", flush=True)
            return None

    def put(self, uid: str, rec: dict) -> None:
        from gem3d_jax.checkpoint import write_json_atomic

        write_json_atomic(self.path(uid), rec)

    def retire(self, uid: str, why: str) -> None:
        """Move a unit that no longer holds (its policy was retrained) to ``stale/``."""
        p = self.path(uid)
        if os.path.exists(p):
            d = os.path.join(self.folder, "stale")
            os.makedirs(d, exist_ok=True)
            os.replace(p, os.path.join(d, os.path.basename(p)))
            print(f"unit {uid}: {why}; moved to stale/ and redone", flush=True)

    def all(self) -> dict:
        out = {}
        for f in sorted(os.listdir(self.folder)):
            if f.endswith(".json") and not f.startswith("."):
                r = self.get(f[:-5])
                if r is not None:
                    out[f[:-5]] = r
        return out


def check_spec(uid: str, stored: dict, expected: dict) -> None:
    """Raise UnitMismatch naming the settings in which a stored unit differs from this run's."""
    diff = [f"{k}: stored {stored.get(k)!r}, now {v!r}" for k, v in expected.items()
            if k in stored and stored.get(k) != v]
    if diff:
        raise UnitMismatch(f"unit {uid} was written under other settings ({'; '.join(diff)}). Rerun with the "
                           f"same settings, or give another --name / --root.")


# ------------------------------------------------------------------------------------------------ budget


class Budget:
    """Seconds left before ``limit`` (None = unlimited) and cost estimates from the units done."""

    def __init__(self, limit: float | None, t0: float, units: Units, dev: str, guess: float = 0.0,
                 guess_eval: float | None = None, scale: float = 1.0):
        self.limit, self.t0, self.units, self.dev, self.guess = limit, t0, units, dev, guess
        # every cost is planned at `scale` times its estimate or guess: tables run side by side on one device
        # (benchmarks/gpu_results.sh PARALLEL) each go slower than the units timed alone
        self.scale = float(scale)
        # an evaluation never timed: its own guess (one evaluation costs a small fraction of a policy's training,
        # and pricing it at the policy's guess stopped a table after a 300 s GPU policy, whose 43 MiB checkpoint
        # could not be carried to the next call, before the 26 s evaluation that would have saved it; 2026-12-24)
        self.guess_eval = guess if guess_eval is None else guess_eval

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def left(self) -> float:
        return math.inf if self.limit is None else self.limit - self.elapsed()

    def _done(self, kind: str) -> list:
        rs = [r for r in self.units.all().values() if r.get("kind") == kind and r.get("wall_s") is not None]
        same = [r for r in rs if r.get("device") == self.dev]
        return same or rs

    def estimate(self, kind: str, **ctx) -> float | None:
        """Seconds the next unit of ``kind`` should take (the median rate seen); None if unknown.

        The median, not the slowest: the first unit of a call also pays the process's start and the cold compiles,
        and planning every later unit at that cost left half of each 10-minute GPU call unused (measured: 356 s
        planned for a policy and its evaluations that took 100-150 s).

        eval: rate per episode-keyframe of the warm evaluations (of the same episode count, when there are some),
        plus the median compile overhead seen when this one is cold (its env or checkpoint not yet loaded in this process); policy: seconds per training step;
        teacher: the slowest teacher of that kind."""
        done = self._done(kind)
        if kind == "teacher":
            ws = [r["wall_s"] for r in done if r.get("teacher") == ctx.get("teacher")] or [r["wall_s"] for r in done]
            return statistics.median(ws) if ws else None
        if kind == "policy":
            # Per method (a GEM3D policy, with its teacher's forward pass in every step, took 2-3x a PerAct one on
            # the H100). A policy whose task the process has not collected yet ("cold") also pays the physics
            # compile of its demonstrations (~33 s for a scene on the H100, 2026-12-23): priced at the median
            # overhead of cold units over the warm rate, or at the slowest unit seen while no unit says whether it
            # was cold (pricing both at the median lost two GEM3D policies, ~100 s each, at the end of two calls).
            done = [r for r in done if not r.get("adopted") and r.get("train_steps")]
            if ctx.get("method") is not None:  # a method never timed is priced at --guess-s, not at another's rate
                done = [r for r in done if (r.get("spec") or {}).get("method") == ctx["method"]]
            if not done:
                return None
            per_step = lambda r: r["wall_s"] / max(r["train_steps"], 1)  # noqa: E731
            warm = [r for r in done if r.get("cold") is False]
            cold = [r for r in done if r.get("cold") is True]
            rate = statistics.median(per_step(r) for r in (warm or done))
            est = rate * ctx["steps"]
            if ctx.get("cold"):
                if cold and warm:
                    est += statistics.median(max(r["wall_s"] - rate * r["train_steps"], 0.0) for r in cold)
                else:
                    est = max(est, max(per_step(r) for r in done) * ctx["steps"])
            return est
        if kind == "eval":
            work = lambda r: max(r["episodes"] * r["max_keyframes"], 1)  # noqa: E731
            warm = [r for r in done if not r.get("cold")]
            cold = [r for r in done if r.get("cold")]
            pool = warm or cold
            if not pool:
                return None
            # batched episodes cost less each: rate from units of the same size when there are any
            pool = [r for r in pool if r["episodes"] == ctx["episodes"]] or pool
            rate = statistics.median(r["wall_s"] / work(r) for r in pool)
            over = statistics.median([max(r["wall_s"] - rate * work(r), 0.0) for r in cold] or [0.0]) if warm else 0.0
            return rate * ctx["episodes"] * ctx["max_keyframes"] + (over if ctx.get("cold") else 0.0)
        raise KeyError(kind)

    def allows(self, what: str, est: float | None, guess: float | None = None) -> bool:
        """Whether a unit estimated to take ``est`` seconds fits; one never timed (``est`` None) is assumed to take
        ``guess`` (default: --guess-s)."""
        left = self.left()
        if est is None:
            g = (self.guess if guess is None else guess) * self.scale
            if self.limit is not None:
                print(f"{what}: no cost estimate yet (nothing like it done here), assumed {g:.0f} s; "
                      f"{left:.0f} s of the budget left", flush=True)
            return left > max(g, 0.0)
        return est * self.scale <= left


# ------------------------------------------------------------------------------------------------ the table


class Table:
    def __init__(self, args, command: str, t0: float):
        from experiments import configs

        self.args, self.command = args, command
        self.protocol = args.protocol
        self.preset = args.preset
        try:
            self.base = configs.policy_preset(self.preset)
        except ValueError as e:  # an unknown preset: the message names the presets
            raise UnknownNameError("--preset", self.preset, f"must be one of {', '.join(configs.PRESETS)}") from None
        self._overridden(self.base)  # a bad --set field or value stops here, before any work
        self.tasks = tuple(args.tasks)
        self.methods = tuple(args.methods)
        self.seeds = tuple(args.seeds)
        self.shifts = tuple(args.shifts)
        self.steps = args.steps or self.base.train.steps
        self.episodes = args.episodes or self.base.eval.episodes
        self.val_episodes = args.val_episodes
        self.max_keyframes = args.max_keyframes or self.base.eval.max_keyframes
        self.batch_size = args.batch_size or self.base.eval.batch_size
        self.val_seed = args.val_seed
        self.report_seed = self.base.eval.seed if args.report_seed is None else args.report_seed
        self.root = args.root
        self.units = Units(os.path.join(self.root, "units"))
        self.dev = device()
        self.commit = commit()
        self.budget = Budget(args.budget_s, t0, self.units, self.dev, args.guess_s, args.guess_eval_s,
                             args.cost_scale)
        self._collected: set = set()  # tasks whose demonstrations this process has collected (physics compiled)
        self.use_policy = dict(args.use_policy)
        self.teacher_dirs = dict(args.teacher)
        self.stopped = None  # why the run stopped early
        self.keys = self._keys()
        if self.val_seed == self.report_seed:
            raise ConfigError("--val-seed", self.val_seed, "must differ from --report-seed (the validation and "
                                                           "reported episodes would be the same)")

    # ---------------------------------------------------------------- plan
    def _keys(self) -> list:
        if self.protocol == "single_task":
            scopes = [(t, (t,)) for t in self.tasks]
        else:
            scopes = [("multi_" + "-".join(self.tasks), self.tasks)]
        keys = [PolicyKey(s, ts, m, seed) for seed in self.seeds for s, ts in scopes for m in self.methods]
        if self.args.order == "task":
            order = {(s, m, seed): i for i, (s, m, seed) in enumerate(
                (s, m, seed) for s, _ in scopes for m in self.methods for seed in self.seeds)}
            keys.sort(key=lambda k: order[(k.scope, k.method, k.seed)])
        return keys

    def policy_dir(self, key: PolicyKey) -> str:
        return os.path.join(self.root, "policies", key.id)

    def policy_run(self, key: PolicyKey):
        from experiments import configs

        distill, kind = METHODS[key.method]
        run = configs.policy_aux(configs.policy_preset(self.preset), METHOD_AUX.get(key.method, "none"))
        run = dataclasses.replace(
            run, workdir=self.policy_dir(key),
            policy=run.policy.replace(distill=distill, total_steps=self.steps),
            data=dataclasses.replace(run.data, tasks=key.tasks),
            train=dataclasses.replace(run.train, seed=key.seed, steps=self.steps),
        )
        if kind is not None:
            run = dataclasses.replace(run, teacher=self.teacher_dir(kind))
        return self._overridden(run)

    def _overridden(self, run):
        """The run with the --set overrides (FIELD=VALUE) applied; a bad field or value raises ConfigError."""
        from gem3d_jax import config as config_lib

        argv = []
        for item in self.args.policy_set:
            k, v = item.split("=", 1)
            argv += [f"--{k.strip()}", v]
        return config_lib.apply_overrides(run, argv) if argv else run

    def teacher_run(self, kind: str):
        from experiments import configs

        run = configs.pretrain_preset(self.preset)
        if kind == "manigaussian":
            run = dataclasses.replace(run, method="manigaussian", workdir=run.workdir + "_manigaussian")
        if kind in self.teacher_dirs:
            run = dataclasses.replace(run, workdir=self.teacher_dirs[kind])
        return run

    def teacher_dir(self, kind: str) -> str:
        return self.teacher_run(kind).workdir

    # ---------------------------------------------------------------- teachers
    def ensure_teacher(self, kind: str) -> bool:
        uid = f"teacher__{kind}"
        run = self.teacher_run(kind)
        export = os.path.join(run.workdir, "export", "params.npz")
        rec = self.units.get(uid)
        if rec is not None and os.path.exists(export):
            return True
        if os.path.exists(export):  # trained before (another command, an earlier call): adopt it
            self.units.put(uid, self._stamp({"kind": "teacher", "teacher": kind, "workdir": run.workdir,
                                             "adopted": True, "wall_s": None}))
            return True
        est = self.budget.estimate("teacher", teacher=kind)
        if not self.budget.allows(f"teacher {kind}", est):
            self.stopped = f"teacher {kind} ({_est(est)}) does not fit the {self.budget.left():.0f} s left"
            return False
        from experiments import prepare
        from gem3d_jax.pretrain import train as pre_train

        print(f"pretraining the {kind} teacher in {run.workdir}", flush=True)
        t = time.perf_counter()
        prepare.pretrain_data(run, progress=_progress())
        pre_train.train(run, progress=_progress())
        wall = time.perf_counter() - t
        if not os.path.exists(export):
            raise RuntimeError(f"teacher {kind}: training returned without {export}")
        self.units.put(uid, self._stamp({"kind": "teacher", "teacher": kind, "workdir": run.workdir,
                                         "adopted": False, "wall_s": round(wall, 1), "steps": run.train.steps}))
        print(f"teacher {kind}: {wall:.0f} s", flush=True)
        return True

    # ---------------------------------------------------------------- policies
    def _source(self, key: PolicyKey) -> str | None:
        """The --use-policy folder given for this key, if any."""
        return self.use_policy.get((key.method, key.scope if self.protocol == "single_task" else "multi", key.seed))

    def _policy_spec(self, key: PolicyKey) -> dict:
        src = self._source(key)
        spec = {"method": key.method, "distill": METHODS[key.method][0], "tasks": list(key.tasks), "seed": key.seed,
                "source": src or "trained here"}
        if not src:
            spec["steps"] = self.steps
        return spec

    def policy_record(self, key: PolicyKey) -> dict | None:
        rec = self.units.get(f"policy__{key.id}")
        if rec is not None:
            check_spec(f"policy__{key.id}", rec["spec"], self._policy_spec(key))
        return rec

    def ensure_policy(self, key: PolicyKey, group_evals: list) -> dict | None:
        """The policy's unit (trained, adopted or found), or None when the budget stops the run."""
        uid = f"policy__{key.id}"
        rec = self._current_policy_record(key)
        if rec is not None and (self._has_checkpoints(rec["workdir"], self.needed_steps(key, rec))
                                or self._evals_done(key, rec)):
            return rec
        src = self._source(key)
        workdir = src or self.policy_dir(key)
        if rec is None and self._finished_training(workdir):
            rec = self._adopt(key, workdir, adopted=bool(src))
            self.units.put(uid, rec)
            return rec
        # train (or retrain: the unit exists but its checkpoints are gone, e.g. a new GPU call)
        if src:
            raise MissingDataError(f"--use-policy {key.method}:{key.scope}:{key.seed}={src}: no finished training "
                                   "there")
        kind = METHODS[key.method][1]
        if kind is not None and not self.ensure_teacher(kind):
            return None
        run = self.policy_run(key)
        cold_p = not set(key.tasks) <= self._collected  # its demonstrations' physics compiles in this process
        est_p = self.budget.estimate("policy", steps=run.train.steps, method=key.method, cold=cold_p)
        n_cold = 2 * len(key.tasks)  # the first evaluation of each checkpoint and task compiles
        ests = [self.budget.estimate("eval", episodes=n, max_keyframes=self.max_keyframes, cold=i < n_cold)
                for i, n in enumerate(group_evals)]
        # evaluations never timed count at --guess-eval-s: a policy starts only when it and all of them fit
        evals_s = sum(self.budget.guess_eval if e is None else e for e in ests)
        est = est_p + evals_s if est_p is not None else None
        if not self.budget.allows(f"policy {key.id} (+ its {len(ests)} evaluations)", est,
                                  guess=self.budget.guess + evals_s):
            self.stopped = (f"policy {key.id} and its evaluations ({_est(est)}) do not fit the "
                            f"{self.budget.left():.0f} s left")
            return None
        from experiments import prepare
        from gem3d_jax.policy import train as pol_train

        print(f"training policy {key.id} ({run.train.steps} steps) in {run.workdir}", flush=True)
        t = time.perf_counter()
        prepare.policy_data(run, progress=_progress())  # surround8 views for the joint 3D baselines
        summ = pol_train.train(run, progress=_progress())
        wall = time.perf_counter() - t
        new = self._adopt(key, run.workdir, adopted=False)
        new.update(wall_s=round(wall, 1), train_steps=int(summ["steps"]), transitions=summ.get("transitions"),
                   cold=cold_p)
        self._collected |= set(key.tasks)
        if rec is not None:
            for u in list(self.units.all()):
                if u.startswith(f"eval__{key.id}__"):
                    self.units.retire(u, "its policy was retrained")
        self.units.put(uid, new)
        print(f"policy {key.id}: {wall:.0f} s", flush=True)
        return new

    def _current_policy_record(self, key: PolicyKey) -> dict | None:
        """The policy's unit, or None after retiring it (``_retire_policy``) when an older expert made its
        demonstrations (a policy adopted with --use-policy is the user's and is kept)."""
        rec = self.policy_record(key)
        if rec is not None and not rec.get("adopted") and (stale := stale_experts(rec)):
            self._retire_policy(key, rec, "its demonstrations came from an older expert (" + ", ".join(
                f"{t}: version {a}, now {b}" for t, a, b in stale) + ")")
            return None
        return rec

    def _retire_policy(self, key: PolicyKey, rec: dict, why: str) -> None:
        """Move a policy unit and its evaluations to units/stale/, and its training directory to
        policies/stale/<id>-<train_id> (kept, not deleted), so that the policy is trained again."""
        for u in [f"policy__{key.id}"] + [u for u in self.units.all() if u.startswith(f"eval__{key.id}__")]:
            self.units.retire(u, why)
        wd = rec.get("workdir")
        if wd and os.path.isdir(wd) and os.path.abspath(wd) == os.path.abspath(self.policy_dir(key)):
            dest = os.path.join(self.root, "policies", "stale", f"{key.id}-{rec.get('train_id', 'old')}")
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            os.replace(wd, dest)
            print(f"policy {key.id}: its old run moved to {dest}", flush=True)

    @staticmethod
    def _checkpoint_steps(workdir: str) -> list:
        from gem3d_jax import checkpoint as ckpt_lib

        if not os.path.isdir(os.path.join(workdir, "ckpt")):
            return []
        with ckpt_lib.Checkpointer(workdir) as ck:
            return ck.all_steps()

    def _has_checkpoints(self, workdir: str, steps) -> bool:
        have = set(self._checkpoint_steps(workdir))
        return all(s in have for s in steps)

    def _finished_training(self, workdir: str) -> bool:
        from gem3d_jax import checkpoint as ckpt_lib

        cfg = ckpt_lib.read_config_dict(workdir)
        return cfg is not None and int(cfg["train"]["steps"]) in self._checkpoint_steps(workdir)

    def _evals_done(self, key: PolicyKey, rec: dict) -> bool:
        best = self.chosen_step(key, rec)
        return best is not None and all(self._eval_record(key, t, "report", s, best, rec) is not None
                                        for t in key.tasks for s in self.shifts)

    def _adopt(self, key: PolicyKey, workdir: str, adopted: bool) -> dict:
        """The policy unit of a finished training in ``workdir``, checked against the key."""
        from gem3d_jax import checkpoint as ckpt_lib

        cfg = ckpt_lib.read_config_dict(workdir)
        distill = cfg["policy"]["distill"]
        aux = cfg["policy"].get("aux", "none")  # configs written before the joint baselines have none
        if distill != METHODS[key.method][0] or tuple(cfg["data"]["tasks"]) != tuple(key.tasks) \
                or aux != METHOD_AUX.get(key.method, "none"):
            raise DataError(f"{workdir}: a policy of distill={distill!r}, aux={aux!r} on {cfg['data']['tasks']}, not "
                            f"{key.method} ({METHODS[key.method][0]}, aux={METHOD_AUX.get(key.method, 'none')!r}) on "
                            f"{list(key.tasks)}")
        teacher_kind = None
        tj = os.path.join(workdir, "teacher.json")
        if os.path.exists(tj):
            with open(tj) as f:
                teacher_kind = json.load(f)["config"].get("method", "gem3d")
        if METHODS[key.method][1] not in (None, teacher_kind):
            raise DataError(f"{workdir}: distilled from a {teacher_kind!r} teacher, {key.method} needs "
                            f"{METHODS[key.method][1]!r}")
        T = int(cfg["train"]["steps"])
        if not adopted and T != self.steps:
            raise UnitMismatch(f"{workdir} holds a policy trained for {T} steps, this run asks {self.steps}: rerun with "
                               f"--steps {T}, or give another --name / --root")
        have = self._checkpoint_steps(workdir)
        target = max(1, int(round(0.8 * T)))
        eighty = target if target in have else max([s for s in have if s < T] or [T], key=lambda s: (-abs(s - target), s))
        steps = sorted({eighty, T})
        notes = []
        if eighty != target:
            notes.append(f"no 80% checkpoint (step {target}): step {eighty} used instead")
        if int(cfg["train"]["seed"]) != key.seed:
            notes.append(f"trained with seed {cfg['train']['seed']}, listed as seed {key.seed}")
        demos = demonstration_seeds(cfg)
        for name, s in (("validation", self.val_seed), ("reported", self.report_seed)):
            if any(s in d["seeds"] for d in demos.values()):
                raise DataError(f"{workdir}: its demonstrations were collected with env seed {s}, the {name} "
                                f"episodes' seed: choose another --{'val' if name == 'validation' else 'report'}-seed")
        return self._stamp({
            "kind": "policy", "spec": self._policy_spec(key), "workdir": workdir, "steps": steps, "train_steps": T,
            "train_id": uuid.uuid4().hex[:12], "adopted": adopted, "preset": cfg.get("preset"),
            "wall_s": None, "demonstrations": demos, "teacher": cfg.get("teacher") or None, "notes": notes,
        })

    # ---------------------------------------------------------------- evaluations
    def _eval_spec(self, key, task, split, shift, step) -> dict:
        n = self.val_episodes if split == "validation" else self.episodes
        seed = self.val_seed if split == "validation" else self.report_seed
        return {"policy": key.id, "task": task, "split": split, "shift": shift, "step": step, "episodes": n,
                "env_seed": seed, "max_keyframes": self.max_keyframes}

    def _eval_record(self, key, task, split, shift, step, prec) -> dict | None:
        uid = eval_id(key, task, split, shift, step)
        rec = self.units.get(uid)
        if rec is None:
            return None
        if rec.get("train_id") != prec.get("train_id"):
            self.units.retire(uid, "written for an earlier training of its policy")
            return None
        check_spec(uid, rec["spec"], self._eval_spec(key, task, split, shift, step))
        return rec

    def ensure_eval(self, key, task, split, shift, step, prec) -> dict | None:
        rec = self._eval_record(key, task, split, shift, step, prec)
        if rec is not None:
            return rec
        from experiments import evaluate as ev

        spec = self._eval_spec(key, task, split, shift, step)
        cold = task not in ev._ENVS or (os.path.abspath(prec["workdir"]), step) not in ev._AGENTS
        est = self.budget.estimate("eval", episodes=spec["episodes"], max_keyframes=self.max_keyframes, cold=cold)
        uid = eval_id(key, task, split, shift, step)
        if not self.budget.allows(uid, est, guess=self.budget.guess_eval):
            self.stopped = f"{uid} ({_est(est)}) does not fit the {self.budget.left():.0f} s left"
            return None
        r = ev.evaluate_checkpoint(prec["workdir"], task, shift, episodes=spec["episodes"],
                                   max_keyframes=self.max_keyframes, batch_size=min(self.batch_size, spec["episodes"]),
                                   seed=spec["env_seed"], step=step)
        rec = self._stamp({"kind": "eval", "spec": spec, "train_id": prec["train_id"], "cold": cold,
                           "episodes": r["episodes"], "max_keyframes": self.max_keyframes,
                           "success": r["success"], "ci_low": r["ci_low"], "ci_high": r["ci_high"],
                           "successes": r["successes"], "azimuths": r["azimuths"], "wall_s": r["wall_s"]})
        self.units.put(uid, rec)
        print(f"{key.id} {task} {split} {shift} step {step}: success {r['success']:.2f} "
              f"[{r['ci_low']:.2f}, {r['ci_high']:.2f}] ({r['episodes']} episodes, {r['wall_s']:.0f} s)", flush=True)
        return rec

    def needed_steps(self, key: PolicyKey, prec: dict) -> list:
        """The checkpoint steps the policy's remaining evaluations read: once its validations have chosen a step,
        only that one (a later call may carry that checkpoint alone, experiments/table_state.py); before, all of
        ``prec["steps"]`` (the 80% and the final checkpoint)."""
        best = self.chosen_step(key, prec)
        return list(prec["steps"]) if best is None else [best]

    def chosen_step(self, key: PolicyKey, prec: dict) -> int | None:
        """The step the validation episodes choose, or None while a validation unit is missing."""
        val = {}
        for st in prec["steps"]:
            rs = [self._eval_record(key, t, "validation", "none", st, prec) for t in key.tasks]
            if any(r is None for r in rs):
                return None
            val[st] = rs
        return choose_step(val)

    def _stamp(self, rec: dict) -> dict:
        rec.update(device=self.dev, commit=self.commit, command=self.command, protocol=self.protocol,
                   preset=rec.get("preset") or self.preset,
                   date=datetime.datetime.now().isoformat(timespec="seconds"))
        return rec

    # ---------------------------------------------------------------- the loop
    def run(self) -> None:
        for key in self.keys:  # every stale policy first, so that no report shows an older expert's cells
            self._current_policy_record(key)
        for key in self.keys:
            group = [self.val_episodes] * 2 * len(key.tasks) + [self.episodes] * len(key.tasks) * len(self.shifts)
            prec = self.ensure_policy(key, group)
            self.write()
            if prec is None:
                return
            for st in prec["steps"]:
                for t in key.tasks:
                    if self.ensure_eval(key, t, "validation", "none", st, prec) is None:
                        return self.write()
                    self.write()
            best = self.chosen_step(key, prec)
            for t in key.tasks:
                for sh in self.shifts:
                    if self.ensure_eval(key, t, "report", sh, best, prec) is None:
                        return self.write()
                    self.write()

    def remaining(self) -> list:
        """Unit ids (or descriptions) not done yet, in the order the run would do them."""
        left = []
        for key in self.keys:
            prec = self.policy_record(key)
            if prec is None:
                left.append(f"policy__{key.id}")
                left += [f"eval__{key.id}__{t}__validation__none__(80% and final)" for t in key.tasks]
                left += [f"eval__{key.id}__{t}__report__{sh}__(chosen step)" for t in key.tasks for sh in self.shifts]
                continue
            for st in prec["steps"]:
                left += [eval_id(key, t, "validation", "none", st) for t in key.tasks
                         if self._eval_record(key, t, "validation", "none", st, prec) is None]
            best = self.chosen_step(key, prec)
            for t in key.tasks:
                for sh in self.shifts:
                    if best is None:
                        left.append(f"eval__{key.id}__{t}__report__{sh}__(chosen step)")
                    elif self._eval_record(key, t, "report", sh, best, prec) is None:
                        left.append(eval_id(key, t, "report", sh, best))
        return left

    # ---------------------------------------------------------------- outputs
    def rows(self) -> list:
        """One row per evaluation unit of this table (validation and reported), from the units on disk."""
        rows = []
        for key in self._all_keys():
            prec = self.policy_record(key)
            if prec is None:
                continue
            best = self.chosen_step(key, prec)
            for t in key.tasks:
                cand = [("validation", "none", st) for st in prec["steps"]]
                cand += [("report", sh, best) for sh in self.shifts] if best is not None else []
                for split, sh, st in cand:
                    r = self._eval_record(key, t, split, sh, st, prec)
                    if r is None:
                        continue
                    rows.append({
                        "protocol": self.protocol, "name": self.args.name, "preset": prec.get("preset"),
                        "method": key.method, "seed": key.seed, "scope": key.scope, "task": t, "split": split,
                        "shift": sh, "step": st, "chosen": st == best, "success": r["success"],
                        "ci_low": r["ci_low"], "ci_high": r["ci_high"], "k": int(sum(r["successes"])),
                        "episodes": r["episodes"], "env_seed": r["spec"]["env_seed"],
                        "max_keyframes": r["max_keyframes"], "wall_s": r["wall_s"],
                        "train_steps": prec.get("train_steps"), "train_wall_s": prec.get("wall_s"),
                        "policy_dir": prec["workdir"], "device": r["device"], "commit": r["commit"],
                        "command": r["command"], "date": r["date"]})
        return rows

    def _all_keys(self) -> list:
        """The plan's keys, then any other policy of this protocol found in the units folder (earlier runs)."""
        keys = list(self.keys)
        seen = {k.id for k in keys}
        for uid, r in self.units.all().items():
            if r.get("kind") == "policy" and r.get("protocol") == self.protocol and uid[8:] not in seen:
                sp = r["spec"]
                scope = sp["tasks"][0] if self.protocol == "single_task" else "multi_" + "-".join(sp["tasks"])
                k = PolicyKey(scope, tuple(sp["tasks"]), sp["method"], int(sp["seed"]))
                if k.id == uid[8:]:
                    keys.append(k)
                    seen.add(k.id)
        return keys

    @staticmethod
    def gaps(keys) -> list:
        """Policies of the table's whole grid that no unit holds: every scope (task, or task set) x method x seed seen
        in its units, less those present. A table extended a seed or a task at a time by narrower commands (whose own
        grids are complete) shows this way what it still lacks, e.g. a seed run for two of its three tasks."""
        have = {(k.scope, k.method, k.seed) for k in keys}
        scopes = list(dict.fromkeys(k.scope for k in keys))
        methods = list(dict.fromkeys(k.method for k in keys))
        seeds = sorted({k.seed for k in keys})
        return [f"{sc} x {m} x seed {s}" for sc in scopes for m in methods for s in seeds if (sc, m, s) not in have]

    def write(self) -> dict:
        from gem3d_jax.checkpoint import write_json_atomic, write_text_atomic

        rows = self.rows()
        keys = self._all_keys()
        tasks = report_order([t for k in self.keys for t in k.tasks] + [t for k in keys for t in k.tasks])
        methods = list(dict.fromkeys([k.method for k in keys]))
        seeds = sorted({k.seed for k in keys})
        summ = aggregate(rows, tasks, methods, seeds, self.shifts)
        remaining = self.remaining()
        meta = self.meta(rows)
        summ.update(protocol=self.protocol, name=self.args.name, meta=meta, remaining=remaining, gaps=self.gaps(keys))
        out = self.args.out
        os.makedirs(out, exist_ok=True)
        base = os.path.join(out, self.args.name)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=FIELDS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
        write_text_atomic(base + ".csv", buf.getvalue())
        write_json_atomic(base + ".json", summ)
        write_text_atomic(base + ".md", markdown(summ, rows))
        plot(base + ".png", summ)
        return summ

    def meta(self, rows) -> dict:
        demos = {}
        for key in self._all_keys():
            prec = self.policy_record(key)
            if prec is not None:
                for t, d in prec["demonstrations"].items():
                    demos.setdefault(t, set()).update(d["seeds"])
        return {
            "preset": self.preset, "preset_auto": self.args.preset_auto,
            # the devices the rows ran on (a report rewritten elsewhere, e.g. --report-only on a CPU, keeps them)
            "device": ", ".join(sorted({r["device"] for r in rows})) or self.dev,
            "commits": sorted({r["commit"] for r in rows}) or [self.commit],
            "commands": sorted({r["command"] for r in rows}) or [self.command],
            "episodes": self.episodes, "val_episodes": self.val_episodes, "max_keyframes": self.max_keyframes,
            "val_seed": self.val_seed, "report_seed": self.report_seed, "steps": self.steps,
            "seeds": list(self.seeds), "tasks": list(self.tasks), "methods": list(self.methods),
            "policy_set": list(self.args.policy_set),
            "demo_seeds": {t: sorted(s) for t, s in demos.items()},
            "notes": sorted({f"{k}: {n}" for k in self._all_keys() if (p := self.policy_record(k))
                             for n in p.get("notes", [])}),
        }


def _est(est) -> str:
    return "never timed" if est is None else f"estimated {est:.0f} s"


def _progress() -> bool:
    return os.environ.get("GEM3D_PROGRESS", "1") != "0"


def demonstration_seeds(cfg: dict) -> dict:
    """{task: {'seeds': [...], 'episodes': n}}: the collection seeds of the episode files a policy config trains on
    (its data root, first max_episodes files, as gem3d_jax.policy.data reads them); where the files are not on
    this machine, the config's collection seed is assumed (and said)."""
    from envs import episodes as ep_lib

    out = {}
    for t in cfg["data"]["tasks"]:
        files = ep_lib.list_episodes(cfg["data"]["root"], t)[: int(cfg["data"]["max_episodes"])]
        seeds = sorted({int(m.group(1)) for f in files if (m := re.match(r"episode_(\d+)_\d+\.npz$", os.path.basename(f)))})
        if files:
            out[t] = {"seeds": seeds, "episodes": len(files), "expert_version": ep_lib.expert_version(files[0])}
        else:
            out[t] = {"seeds": [int(cfg["collect"]["seed"])], "episodes": int(cfg["collect"]["episodes"]),
                      "assumed": True}
    return out


def stale_experts(rec: dict) -> list:
    """The tasks of a policy unit whose demonstrations an older expert made: ``[(task, stored, current)]``. A unit
    written before the version was recorded counts as version 1 (tasks.TaskEnv.expert_version)."""
    from envs import tasks as task_lib

    out = []
    for t, d in (rec.get("demonstrations") or {}).items():
        have, want = int(d.get("expert_version", 1)), task_lib.task_class(t).expert_version
        if have != want:
            out.append((t, have, want))
    return out


# ------------------------------------------------------------------------------------------------ aggregation


def report_order(tasks) -> list:
    """The report's task columns: the paper's Table 2 tasks in its order, then any other task in first-seen order.
    A table extended one task per command otherwise reorders its columns with each call's --tasks."""
    seen = list(dict.fromkeys(tasks))
    rank = {t: i for i, t in enumerate(PAPER_TASKS)}
    return sorted(seen, key=lambda t: (rank.get(t, len(PAPER_TASKS)), seen.index(t)))


def aggregate(rows, tasks, methods, seeds, shifts=SHIFTS) -> dict:
    """The table's numbers (success in %, drops in %) from the reported rows.

    cells[method][task][shift] = {mean, std (sample, over seeds; None for one seed), n_seeds, per_seed:
    {seed: {success, ci_low, ci_high, k, episodes, step}}}; drops[method][task][shift] = relative drop of the
    seed-mean successes (None: n/a, train-view success 0; absent: a cell missing); average[method][shift] =
    {mean over the tasks complete at every shift level ('tasks'), drop_of_mean (the paper's Avg column),
    mean_of_drops and drop_tasks (the tasks whose drop is defined)}."""
    cells, drops, average = {}, {}, {}
    rep = [r for r in rows if r["split"] == "report"]
    for m in methods:
        cells[m] = {}
        for t in tasks:
            cells[m][t] = {}
            for sh in shifts:
                ps = {int(r["seed"]): r for r in rep if r["method"] == m and r["task"] == t and r["shift"] == sh}
                if not ps:
                    continue
                vals = [100 * float(ps[s]["success"]) for s in sorted(ps)]
                cells[m][t][sh] = {
                    "mean": _mean(vals), "std": _std(vals), "n_seeds": len(vals),
                    "per_seed": {str(s): {"success": 100 * float(r["success"]), "ci_low": 100 * float(r["ci_low"]),
                                          "ci_high": 100 * float(r["ci_high"]), "k": int(r["k"]),
                                          "episodes": int(r["episodes"]), "step": int(r["step"])}
                                 for s, r in sorted(ps.items())}}
        drops[m] = {}
        for t in tasks:
            c = cells[m][t]
            drops[m][t] = {}
            for sh in shifts:
                if sh != "none" and "none" in c and sh in c:
                    d = relative_drop(c["none"]["mean"], c[sh]["mean"])
                    drops[m][t][sh] = None if d is None else 100 * d
        complete = [t for t in tasks if all(sh in cells[m][t] for sh in shifts)]
        average[m] = {"tasks": complete}
        if complete:
            for sh in shifts:
                average[m][sh] = _mean(cells[m][t][sh]["mean"] for t in complete)
            for sh in shifts:
                if sh == "none":
                    continue
                d = relative_drop(average[m]["none"], average[m][sh])
                dt = [t for t in complete if drops[m][t].get(sh) is not None]
                average[m][f"drop_of_mean_{sh}"] = None if d is None else 100 * d
                average[m][f"mean_of_drops_{sh}"] = _mean(drops[m][t][sh] for t in dt)
                average[m][f"drop_tasks_{sh}"] = dt
    return {"tasks": list(tasks), "methods": list(methods), "seeds": list(seeds), "shifts": list(shifts),
            "cells": cells, "drops": drops, "average": average}


def paper_on(tasks) -> dict:
    """The paper's Table 2 rows restricted to ``tasks`` (those it has): {row: {'cells': {shift: {task: %}}, 'avg':
    {shift: mean of those cells}, 'drops': {shift: {task: %}}, 'drop_of_mean': {shift: %}, 'mean_of_drops':
    {shift: %}}}; {} when it has none of them."""
    P = PAPER["table2"]
    ts = [t for t in tasks if t in P["tasks"]]
    if not ts:
        return {}
    out = {}
    for name, row in P["rows"].items():
        cells = {sh: {t: row[sh][P["tasks"].index(t)] for t in ts} for sh in SHIFTS}
        avg = {sh: _mean(cells[sh].values()) for sh in SHIFTS}
        drops = {sh: {t: 100 * relative_drop(cells["none"][t], cells[sh][t]) for t in ts} for sh in SHIFTS[1:]}
        out[name] = {"cells": cells, "avg": avg, "drops": drops,
                     "drop_of_mean": {sh: 100 * relative_drop(avg["none"], avg[sh]) for sh in SHIFTS[1:]},
                     "mean_of_drops": {sh: _mean(drops[sh].values()) for sh in SHIFTS[1:]}}
    return out


def paper_derived(table: str = "table2") -> dict:
    """The paper's Table 2 rows re-aggregated from their cells: {row: {'avg_none', 'avg_<sh>' (mean of its cells),
    'drop_of_mean_<sh>', 'mean_of_drops_<sh>'}} (%)."""
    out = {}
    for name, row in PAPER[table]["rows"].items():
        d = {"avg_none": _mean(row["none"])}
        for sh in ("moderate", "large"):
            d[f"avg_{sh}"] = _mean(row[sh])
            d[f"drop_of_mean_{sh}"] = 100 * relative_drop(d["avg_none"], d[f"avg_{sh}"])
            d[f"drop_of_stated_mean_{sh}"] = 100 * relative_drop(d["avg_none"], row["avg"][sh])
            d[f"mean_of_drops_{sh}"] = _mean(100 * relative_drop(a, b) for a, b in zip(row["none"], row[sh]))
        out[name] = d
    return out


# ------------------------------------------------------------------------------------------------ markdown


def _f(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def _cell(c):
    if c is None:
        return "-"
    return f"{c['mean']:.1f}" + (f" ± {c['std']:.1f}" if c["std"] is not None else "") + \
        ("" if c["n_seeds"] == 1 else f" ({c['n_seeds']})")


def _drop(d, key_present=True):
    if not key_present:
        return "-"
    return "n/a" if d is None else f"{d:.1f}%"


def protocol_text(summ) -> str:
    m = summ["meta"]
    if summ["protocol"] == "single_task":
        who = "one policy per task, method and training seed (the paper's Table 2 protocol)"
    else:
        who = f"one policy over all {len(summ['tasks'])} tasks per method and training seed (the paper's multi-task protocol)"
    demo = "; ".join(f"{t}: {', '.join(map(str, s))}" for t, s in m["demo_seeds"].items()) or "no policy yet"
    return (f"**Protocol: {summ['protocol'].replace('_', '-')}**: {who}, trained on front-view demonstrations "
            f"(collection seeds {demo}). The checkpoints at 80% and 100% of training are evaluated on "
            f"{m['val_episodes']} validation episodes per task (train view, env seed {m['val_seed']}) and the better "
            f"one per seed{' and task' if summ['protocol'] == 'single_task' else ''} (the final one on a tie) is "
            f"reported on {m['episodes']} episodes per task and shift level (env seed {m['report_seed']}; the "
            f"validation and reported episodes share no initial layout with each other or with the demonstrations). "
            f"Success in %, mean ± sample std over seeds (the number of seeds in brackets when more than one); "
            f"relative drop = (train - shifted) / train of the seed-mean successes, n/a when the train-view success "
            f"is 0.")


def deviations(summ) -> list:
    m = summ["meta"]
    out = []
    if m["val_episodes"] < MIN_VALIDATION_EPISODES:
        out.append(f"{m['val_episodes']} validation episodes per task (protocol: >= {MIN_VALIDATION_EPISODES})")
    if m["episodes"] < PAPER_EPISODES:
        out.append(f"{m['episodes']} reported episodes per task and shift (paper: {PAPER_EPISODES})")
    if m["max_keyframes"] != PAPER_MAX_KEYFRAMES:
        out.append(f"max_keyframes {m['max_keyframes']} (paper: {PAPER_MAX_KEYFRAMES})")
    if len(summ["seeds"]) < PAPER_SEEDS:
        out.append(f"{len(summ['seeds'])} training seed(s) (paper: {PAPER_SEEDS})")
    out.append(f"preset {m['preset']} (policy and teacher sizes, image size, demonstrations: experiments/configs.py)")
    if m.get("policy_set"):
        out.append("policy settings overridden: " + ", ".join(m["policy_set"]))
    return out + list(m["notes"])


def markdown(summ, rows) -> str:
    m = summ["meta"]
    tasks, methods, shifts = summ["tasks"], summ["methods"], summ["shifts"]
    title = "single-task (paper Table 2)" if summ["protocol"] == "single_task" else "multi-task (paper's multi-task and ablation tables)"
    auto = f" (chosen automatically: {m['preset_auto']})" if m.get("preset_auto") else ""
    L = [f"# {summ['name']}: success under camera shifts, protocol {title}", "",
         protocol_text(summ), "",
         f"Preset **{m['preset']}**{auto}; device {m['device']}; commit(s) {', '.join(m['commits'])}; "
         f"max keyframes {m['max_keyframes']}; policy steps {m['steps']}.", "",
         "Deviations from the paper's protocol: " + "; ".join(deviations(summ)) + ".", ""]
    # ---- success table (under single_task each method's Table 2 row below it, on the same tasks)
    paper = paper_on(tasks) if summ["protocol"] == "single_task" else {}
    L += [f"## Success (%), protocol {summ['protocol'].replace('_', '-')}", "",
          "Avg: the mean over the tasks done at every shift level (their number when not all); a paper row's Avg is "
          "the mean of its cells shown (the tasks of ours that the paper has).", "",
          "| method | shift | " + " | ".join(tasks) + " | Avg |", "|---|---|" + "---|" * (len(tasks) + 1)]
    for meth in methods:
        av = summ["average"][meth]
        for sh in shifts:
            cs = [_cell(summ["cells"][meth][t].get(sh)) for t in tasks]
            a = av.get(sh)
            atxt = "-" if a is None else f"{a:.1f}" + ("" if len(av["tasks"]) == len(tasks) else
                                                      f" ({len(av['tasks'])}/{len(tasks)} tasks)")
            L.append(f"| {meth} | {SHIFT_NAMES[sh]} | " + " | ".join(cs) + f" | {atxt} |")
        name = PAPER_ROW_OF["table2"].get(meth)
        if name in paper:
            for sh in shifts:
                pc = paper[name]["cells"][sh]
                L.append(f"| {name} (paper) | {SHIFT_NAMES[sh]} | " + " | ".join(_f(pc.get(t)) for t in tasks) +
                         f" | {_f(paper[name]['avg'][sh])} |")
    L += [""]
    # ---- drops
    L += ["## Relative drop (train - shifted) / train", "",
          "| method | shift | " + " | ".join(tasks) + " | drop of the task-mean (the paper's Avg column) | "
          "mean of the per-task drops |", "|---|---|" + "---|" * (len(tasks) + 2)]
    for meth in methods:
        av = summ["average"][meth]
        for sh in shifts:
            if sh == "none":
                continue
            ds = [_drop(summ["drops"][meth][t].get(sh), sh in summ["drops"][meth][t]) for t in tasks]
            dm = av.get(f"drop_of_mean_{sh}")
            md = av.get(f"mean_of_drops_{sh}")
            n = len(av.get(f"drop_tasks_{sh}", []))
            dm_t = "-" if not av["tasks"] else _drop(dm)
            md_t = "-" if md is None else f"{md:.1f}% ({n} tasks)"
            L.append(f"| {meth} | {SHIFT_NAMES[sh]} | " + " | ".join(ds) + f" | {dm_t} | {md_t} |")
        name = PAPER_ROW_OF["table2"].get(meth)
        if name in paper:
            for sh in shifts:
                if sh != "none":
                    P = paper[name]
                    L.append(f"| {name} (paper) | {SHIFT_NAMES[sh]} | " +
                             " | ".join("-" if t not in P["drops"][sh] else _drop(P["drops"][sh][t]) for t in tasks) +
                             f" | {_drop(P['drop_of_mean'][sh])} | {_f(P['mean_of_drops'][sh])}% |")
    L += [""]
    L += paper_section(summ)
    # ---- per seed
    L += ["## Per seed: success (%) with its 95% Wilson interval, and the checkpoint chosen on validation", "",
          "| method | task | seed | chosen step (validation successes per step) | " +
          " | ".join(SHIFT_NAMES[s] for s in shifts) + " |", "|---|---|---|---|" + "---|" * len(shifts)]
    val = {}
    for r in rows:
        if r["split"] == "validation":
            val.setdefault((r["method"], r["task"], int(r["seed"])), {}).setdefault(int(r["step"]), []).append(r)
    for meth in methods:
        for t in tasks:
            for s in summ["seeds"]:
                cs = [summ["cells"][meth][t].get(sh, {}).get("per_seed", {}).get(str(s)) for sh in shifts]
                v = val.get((meth, t, s))
                if v is None and all(c is None for c in cs):
                    continue
                vt = ", ".join(f"{st}: " + "+".join(f"{int(r['k'])}/{r['episodes']}" for r in rs)
                               for st, rs in sorted((v or {}).items()))
                step = next((c["step"] for c in cs if c), None)
                L.append(f"| {meth} | {t} | {s} | {step if step is not None else '-'} ({vt or 'not run'}) | " +
                         " | ".join("-" if c is None else f"{c['success']:.0f} [{c['ci_low']:.0f}, {c['ci_high']:.0f}]"
                                    f" ({c['k']}/{c['episodes']})" for c in cs) + " |")
    L += [""]
    # ---- what is left
    rem = summ["remaining"]
    L += ["## Not run", ""]
    if rem:
        L += [f"{len(rem)} unit(s) of this table are not run yet (rerun the command to continue):", ""]
        L += [f"- {u}" for u in rem[:60]] + ([f"- ... and {len(rem) - 60} more"] if len(rem) > 60 else [])
    gaps = summ.get("gaps", [])
    if gaps:
        L += ([""] if rem else []) + [
            f"{len(gaps)} polic{'y' if len(gaps) == 1 else 'ies'} of the table's grid (every task, method and seed in "
            "its units) never trained: their cells are missing, and a mean over seeds is over fewer seeds there:", ""]
        L += [f"- {g}" for g in gaps]
    if not rem and not gaps:
        L += ["Nothing: every unit of this table is done."]
    elif not rem:
        L += ["", "Every unit of the last command's grid is done; a command naming the policies above fills the gaps."]
    L += ["", "Commands:", ""] + [f"    {c}" for c in m["commands"]]
    return "\n".join(L) + "\n"


def paper_section(summ) -> list:
    """The paper's figures beside ours: Table 2 (single_task) or the multi-task and ablation tables (multi_task)."""
    L = []
    if summ["protocol"] == "single_task":
        P = PAPER["table2"]
        der = paper_derived()
        ptasks = P["tasks"]
        L += [f"## The paper's figures ({P['title']})", "",
              "| paper row (our method) | shift | " + " | ".join(ptasks) +
              " | Avg as stated | stated drop | drop of the cells' mean | mean of the per-task drops |",
              "|---|---|" + "---|" * (len(ptasks) + 4)]
        ours = {v: k for k, v in PAPER_ROW_OF["table2"].items()}
        for name, row in P["rows"].items():
            lab = f"{name} ({ours[name]})" if name in ours else f"{name} (no counterpart here)"
            for sh in SHIFTS:
                cells = " | ".join(f"{x:.1f}" for x in row[sh])
                if sh == "none":
                    L.append(f"| {lab} | {SHIFT_NAMES[sh]} | {cells} | {der[name]['avg_none']:.1f} (from the cells) "
                             f"| - | - | - |")
                else:
                    L.append(f"| {lab} | {SHIFT_NAMES[sh]} | {cells} | {row['avg'][sh]:.1f} | {row['drop'][sh]:.2f}% "
                             f"| {der[name][f'drop_of_mean_{sh}']:.2f}% | {der[name][f'mean_of_drops_{sh}']:.2f}% |")
        L += ["", "Note: " + P["note"], ""]
        missing = [m for m in summ["methods"] if m not in PAPER_ROW_OF["table2"]]
        if missing:
            L += [f"{', '.join(missing)}: no Table 2 row (the paper reports them in its multi-task ablation only).", ""]
        if [t for t in summ["tasks"] if t not in ptasks]:
            L += ["Tasks outside the paper's six have no paper figure.", ""]
        return L
    tset = set(summ["tasks"])
    for tab in ("multi_task", "policy_ablation", "views_ablation"):
        P = PAPER[tab]
        match = set(P["tasks"]) == tset
        L += [f"## The paper's figures: {P['title']}", "",
              ("No method of ours corresponds to these rows: reference only." if not PAPER_ROW_OF[tab] else
               "Same task set as ours: comparable." if match else
               f"Our tasks ({', '.join(summ['tasks'])}) differ from this table's ({', '.join(P['tasks'])}): "
               "shown for reference, not comparable."), "",
              "| row | train view | moderate | large | drop moderate | drop large | ours (task-mean: train / moderate / large) |",
              "|---|---|---|---|---|---|---|"]
        ours = {v: k for k, v in PAPER_ROW_OF[tab].items()}
        for name, (a, b, c) in P["rows"].items():
            o = "-"
            if name in ours and ours[name] in summ["average"]:
                av = summ["average"][ours[name]]
                o = f"{ours[name]}: " + " / ".join(_f(av.get(sh)) for sh in SHIFTS) if av["tasks"] else f"{ours[name]}: -"
            L.append(f"| {name} | {a:.1f} | {b:.1f} | {c:.1f} | {100 * relative_drop(a, b):.1f}% | "
                     f"{100 * relative_drop(a, c):.1f}% | {o} |")
        L += [""]
    L += ["The paper's Table 2 (single-task protocol) is not compared here: this table follows the multi-task one.", ""]
    return L


def plot(path, summ) -> None:
    """Task-mean success vs shift level per method (ours solid, the paper's matching row dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    xs = list(range(len(SHIFTS)))
    tab = "table2" if summ["protocol"] == "single_task" else (
        "policy_ablation" if set(summ["tasks"]) == set(ABLATION_TASKS) else "multi_task")
    P = PAPER[tab]
    for i, meth in enumerate(summ["methods"]):
        av = summ["average"][meth]
        col = f"C{i % 10}"
        if av["tasks"]:
            ax.plot(xs, [av[s] for s in SHIFTS], marker="o", color=col,
                    label=f"{meth} ({len(av['tasks'])} tasks)")
        name = PAPER_ROW_OF[tab].get(meth)
        comparable = summ["protocol"] == "multi_task" and set(P["tasks"]) == set(summ["tasks"])
        if name and (summ["protocol"] == "single_task" or comparable):
            row = P["rows"][name]
            ys = [_mean(row["none"]), row["avg"]["moderate"], row["avg"]["large"]] if tab == "table2" else list(row)
            ax.plot(xs, ys, ls="--", marker="x", color=col, alpha=0.7, label=f"paper {name}")
    ax.set_xticks(xs, [SHIFT_NAMES[s].split(" (")[0] for s in SHIFTS])
    ax.set_ylabel("success rate (%), mean over tasks")
    ax.set_ylim(-2, 102)
    ax.set_title(f"{summ['name']} ({summ['protocol'].replace('_', '-')})", fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ CLI


def _comma(s):
    return [x.strip() for x in s.split(",") if x.strip()]


def _use_policy(s):
    m = re.fullmatch(r"([a-z0-9_]+):([A-Za-z0-9_]+):(\d+)=(.+)", s)
    if not m:
        raise argparse.ArgumentTypeError(f"{s!r}: expected METHOD:TASK:SEED=DIR (TASK 'multi' under multi_task)")
    return (m.group(1), m.group(2), int(m.group(3))), m.group(4)


def _teacher(s):
    k, _, d = s.partition("=")
    if k not in ("gem3d", "manigaussian") or not d:
        raise argparse.ArgumentTypeError(f"{s!r}: expected gem3d=DIR or manigaussian=DIR")
    return k, d


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--protocol", default="single_task", choices=PROTOCOLS, help="default: %(default)s")
    a("--preset", default="auto", help="policy / pretraining preset of experiments/configs.py (tiny, default, paper, "
      "...); auto = tiny on a CPU-only machine, default on a GPU (default: %(default)s)")
    a("--name", default=None, help="table name: results/<name>.*, runs/<name>/ (default: viewshift_<preset>, "
      "viewshift_multi_<preset> under multi_task)")
    a("--tasks", default=None, help=f"comma list (default: single_task the paper's six, {','.join(PAPER_TASKS)}; "
      f"multi_task {','.join(ABLATION_TASKS)})")
    a("--methods", default="gem3d,peract", help=f"comma list of {', '.join(METHODS)}, or all (default: %(default)s)")
    a("--seeds", default="0", help="training seeds, comma list (paper: 0,1,2) (default: %(default)s)")
    a("--episodes", type=int, default=None, help="reported episodes per task and shift level (default: the preset's "
      "eval.episodes; paper 100)")
    a("--val-episodes", type=int, default=MIN_VALIDATION_EPISODES,
      help="validation episodes per task for the checkpoint choice (default: %(default)s)")
    a("--max-keyframes", type=int, default=None, help="keyframes per episode (default: the preset's; paper 25)")
    a("--steps", type=int, default=None, help="policy training steps (default: the preset's)")
    a("--batch-size", type=int, default=None, help="evaluation batch (default: the preset's eval.batch_size)")
    a("--shifts", default=",".join(SHIFTS), help="shift levels, 'none' included (default: %(default)s)")
    a("--val-seed", type=int, default=VALIDATION_SEED, help="env seed of the validation episodes (default: %(default)s)")
    a("--report-seed", type=int, default=None, help="env seed of the reported episodes (default: the preset's eval.seed)")
    a("--order", default="seed", choices=["seed", "task"], help="seed: every task and method of seed 0 first; task: "
      "every method and seed of a task before the next (default: %(default)s)")
    a("--budget-s", type=float, default=None, help="stop cleanly before this many seconds (default: no limit)")
    a("--guess-s", type=float, default=0.0, help="with --budget-s: the seconds assumed for a unit of a kind never "
      "timed on this device (default: %(default)s, start it)")
    a("--guess-eval-s", type=float, default=None, help="with --budget-s: the seconds assumed for an evaluation when "
      "none was timed on this device (default: --guess-s)")
    a("--cost-scale", type=float, default=1.0, help="with --budget-s: plan every unit at this many times its "
      "estimate (tables sharing one device run slower than their units were timed; default: %(default)s)")
    a("--root", default=None, help="units and policies folder (default: runs/<name>)")
    a("--out", default="results", help="folder of <name>.csv/.md/.json/.png (default: %(default)s)")
    a("--use-policy", type=_use_policy, action="append", default=[], metavar="METHOD:TASK:SEED=DIR",
      help="adopt a finished policy run instead of training one (repeatable)")
    a("--teacher", type=_teacher, action="append", default=[], metavar="KIND=DIR",
      help="pretraining run of a teacher kind (gem3d, manigaussian) instead of the preset's (repeatable)")
    a("--report-only", action="store_true", help="train and evaluate nothing: rewrite the outputs from the units")
    a("--set", dest="policy_set", action="append", default=[], metavar="FIELD=VALUE",
      help="override a field of every policy run (e.g. policy.lr=1e-2; repeatable), after the preset and the "
      "method; listed with the table's deviations. Give such a table its own --name")
    args = p.parse_args(argv)
    args.methods = list(METHODS) if args.methods == "all" else _comma(args.methods)
    bad = [m for m in args.methods if m not in METHODS]
    if bad:
        p.error(f"unknown method(s) {bad}; choose from {', '.join(METHODS)} or all")
    args.seeds = [int(s) for s in _comma(args.seeds)]
    args.shifts = _comma(args.shifts)
    if "none" not in args.shifts or any(s not in SHIFTS for s in args.shifts):
        p.error(f"--shifts must list 'none' and levels of {', '.join(SHIFTS)}")
    args.shifts = [s for s in SHIFTS if s in args.shifts]
    default_tasks = PAPER_TASKS if args.protocol == "single_task" else ABLATION_TASKS
    args.tasks = _comma(args.tasks) if args.tasks else list(default_tasks)
    for item in args.policy_set:
        if "=" not in item or not item.split("=", 1)[0].strip():
            p.error(f"--set takes FIELD=VALUE (e.g. policy.lr=1e-2), got {item!r}")
    if not args.cost_scale > 0:
        p.error(f"--cost-scale must be positive, got {args.cost_scale}")
    for flag in ("episodes", "val_episodes", "max_keyframes", "steps", "batch_size"):
        v = getattr(args, flag)
        if v is not None and v <= 0:
            p.error(f"--{flag.replace('_', '-')} must be positive, got {v}")
    return args


@cli
def main(argv=None) -> int:
    t0 = time.perf_counter()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse(argv)
    from envs.rollout import enable_compilation_cache

    enable_compilation_cache()
    import jax

    from experiments.evaluate import load_env

    args.preset_auto = None
    if args.preset == "auto":
        gpu = jax.default_backend() != "cpu"
        args.preset = "default" if gpu else "tiny"
        args.preset_auto = f"{jax.default_backend()} backend" + ("" if gpu else ", no GPU")
    for t in args.tasks:
        load_env(t)  # an unknown task fails here, naming the tasks (the env is kept for the evaluations)
    if args.name is None:
        args.name = f"viewshift_{args.preset}" if args.protocol == "single_task" else f"viewshift_multi_{args.preset}"
    args.root = args.root or os.path.join("runs", args.name)
    command = "python -m experiments.table " + " ".join(argv)
    table = Table(args, command, t0)
    print(f"{args.name}: protocol {args.protocol}, preset {args.preset}"
          + (f" (auto: {args.preset_auto})" if args.preset_auto else "")
          + f", {len(table.keys)} policies ({', '.join(args.methods)} x seeds {args.seeds}"
          + (f" x {len(args.tasks)} tasks" if args.protocol == "single_task" else f" over {len(args.tasks)} tasks")
          + f"), {table.episodes} reported / {table.val_episodes} validation episodes per task, units in "
          f"{table.units.folder}", flush=True)
    if not args.report_only:
        table.run()
    summ = table.write()
    left = summ["remaining"]
    base = os.path.join(args.out, args.name)
    print(f"wrote {base}.csv, .md, .json, .png after {table.budget.elapsed():.0f} s", flush=True)
    if left and args.report_only:
        print(f"{len(left)} unit(s) of this table are not run yet (see {base}.md)")
        return 0
    if left:
        why = f" ({table.stopped})" if table.stopped else ""
        print(f"TABLE INCOMPLETE: {len(left)} unit(s) left{why}; rerun the same command to continue:", flush=True)
        for u in left[:20]:
            print(f"  {u}")
        if len(left) > 20:
            print(f"  ... and {len(left) - 20} more")
        return 3
    print("TABLE COMPLETE", flush=True)
    if summ["gaps"]:
        print(f"(this command's grid; the table's whole grid lacks {len(summ['gaps'])} policies: "
              f"{', '.join(summ['gaps'][:6])}{' ...' if len(summ['gaps']) > 6 else ''})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
