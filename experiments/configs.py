"""Run configs and presets: ``tiny`` (CPU, minutes; tests and the README's default run), ``default`` (one GPU,
minutes: one <10-minute GPU command collects, pretrains, trains two methods and evaluates) and ``paper`` (the
paper's hyperparameters, docs/PAPER.md §1.2-§1.3).

Every field can be set from the command line: ``--train.steps 500 --model.extractor.D 48``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace

from gem3d_jax.policy.data import PolicyDataConfig
from gem3d_jax.policy.model import PolicyConfig
from gem3d_jax.pretrain.baseline import BaselineConfig
from gem3d_jax.pretrain.data import PretrainDataConfig
from gem3d_jax.pretrain.model import (
    Encoder2DConfig,
    Extractor3DConfig,
    GaussianConfig,
    GEM3DConfig,
    LossConfig,
    ReconstructorConfig,
)

PRESETS = ("tiny", "default", "paper")


@dataclass(frozen=True)
class CollectConfig:
    """Collection a run makes for itself when its data folder is empty."""

    auto: bool = True  # collect missing episodes before training
    episodes: int = 20  # per task (attempted; failed expert episodes are not saved)
    height: int = 64
    width: int = 64
    batch_size: int = 16
    seed: int = 0


@dataclass(frozen=True)
class SplatConfig:
    backend: str = "auto"  # 'auto' (GPU kernel where it runs, else tiled XLA) | 'tiled' | 'pallas' | 'dense'
    tile_capacity: int = 1024  # Gaussians per 16x16 tile list (overflow drops the farthest; counted)


@dataclass(frozen=True)
class PretrainTrainConfig:
    steps: int = 2000
    batch_size: int = 1  # per device (paper: 1); the global batch is batch_size x devices
    devices: int = 0  # data-parallel devices; 0 = all visible
    fast_compile: bool = True  # on CPU only: XLA backend optimisation level 0 (compiles ~5x faster)
    lr: float = 1e-4  # paper: AdamW 1e-4
    weight_decay: float = 1e-4  # paper: not given (optax's AdamW default)
    repeats: tuple[int, ...] = (4, 3, 2, 1)  # paper: k consecutive steps per scene
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 500
    eval_frames: int = 16  # held-out frames evaluated at the end (0 = skip)
    eval_height: int = 0  # novel-view render size at evaluation (0 = the data's)


@dataclass(frozen=True)
class PretrainRun:
    """``python -m experiments.pretrain``: GEM3D (or the ManiGaussian-style baseline) pretraining."""

    preset: str = "tiny"
    method: str = "gem3d"  # 'gem3d' | 'manigaussian'
    workdir: str = "runs/pretrain_tiny"
    model: GEM3DConfig = field(default_factory=GEM3DConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    data: PretrainDataConfig = field(default_factory=PretrainDataConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    splat: SplatConfig = field(default_factory=SplatConfig)
    train: PretrainTrainConfig = field(default_factory=PretrainTrainConfig)


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 10  # per task per shift level (paper: 100)
    max_keyframes: int = 25  # paper / PerAct: 25
    shifts: tuple[str, ...] = ("none",)  # 'none' | 'moderate' | 'large'
    seed: int = 1000  # evaluation episodes' env keys (disjoint from collection seeds)
    batch_size: int = 16


@dataclass(frozen=True)
class PolicyTrainConfig:
    steps: int = 3000
    batch_size: int = 1  # per device (paper: 1); the global batch is batch_size x devices
    devices: int = 0  # data-parallel devices; 0 = all visible
    fast_compile: bool = True  # on CPU only: XLA backend optimisation level 0 (compiles ~5x faster)
    seed: int = 0
    log_every: int = 10
    save_fractions: tuple[float, ...] = (0.8, 1.0)  # paper: evaluate the 80% and the final checkpoints


@dataclass(frozen=True)
class PolicyRun:
    """``python -m experiments.policy --task meat_on_grill``."""

    preset: str = "tiny"
    workdir: str = "runs/policy_tiny"
    teacher: str = ""  # a pretraining run directory; '' = pretrain one (preset's) if the method needs it
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: PolicyDataConfig = field(default_factory=PolicyDataConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    train: PolicyTrainConfig = field(default_factory=PolicyTrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# ------------------------------------------------------------------------------------------------ presets


def _tiny_gem3d(D: int) -> GEM3DConfig:
    # Every full-resolution (D^3) layer dominates a CPU step, so tiny keeps few channels there.
    return GEM3DConfig(
        extractor=Extractor3DConfig(
            D=D, fps_sample_num=512, min_points=8, unet_channels=(4, 8, 16), feat_dim=16,
            encoder2d=Encoder2DConfig(out_dim=8, cnn_width=8),
        ),
        recon=ReconstructorConfig(
            d=4, query_dim=32, coarse_heads=2, dca_heads=2, dca_points=4, up_factors=(2, 2, 2),
            disp_scales=(0.06, 0.03, 0.015), spd_dim=32, n_knn=8,
        ),
        gaussians=GaussianConfig(hidden=32, n_blocks=2, combine_layer=2, scale_init=0.02),
        loss=LossConfig(render_delta=60),
    )


TINY_D = 32  # 2 cm voxels: the oracle agent keeps the experts' success at this resolution (tests/test_evaluation.py::test_oracle_keeps_expert_success)


def pretrain_preset(name: str) -> PretrainRun:
    if name == "tiny":
        model = _tiny_gem3d(TINY_D)
        return PretrainRun(
            preset="tiny", workdir="runs/pretrain_tiny", model=model, baseline=BaselineConfig.from_gem3d(model),
            data=PretrainDataConfig(root="runs/data_tiny/surround8", tasks=("meat_off_grill",), heldout_episodes=2),
            collect=CollectConfig(episodes=10, height=32, width=32, batch_size=10),
            # lr 1e-3 (paper: 1e-4): at 1e-4 the CPU preset's 100 steps leave the points diffuse (worse than the
            # training-mean cloud); at 1e-3 held-out Chamfer falls ~5x below it (measured, tests/test_pipeline.py).
            train=PretrainTrainConfig(steps=100, lr=1e-3, log_every=10, ckpt_every=50, eval_frames=8),
        )
    if name == "default":
        # D=48, N=2048, U-Net (8,16,32,64) -> 128, d=7 seeds, r=(2,2,4): 343 -> 5488 points; rendering from 40%.
        model = GEM3DConfig(loss=LossConfig(render_delta=1200))
        return PretrainRun(
            preset="default", workdir="runs/pretrain_default", model=model,
            baseline=BaselineConfig.from_gem3d(model),
            data=PretrainDataConfig(root="runs/data_default/surround8", heldout_episodes=4),
            collect=CollectConfig(episodes=50, height=64, width=64, batch_size=64),
            train=PretrainTrainConfig(steps=3000, log_every=25, ckpt_every=1000, eval_frames=32),
        )
    if name == "paper":
        model = GEM3DConfig(
            extractor=Extractor3DConfig(D=100, fps_sample_num=512),
            loss=LossConfig(render_delta=40000),
        )
        return PretrainRun(
            preset="paper", workdir="runs/pretrain_paper", model=model, baseline=BaselineConfig.from_gem3d(model),
            data=PretrainDataConfig(root="runs/data_paper/surround8", heldout_episodes=5),
            collect=CollectConfig(episodes=50, height=128, width=128, batch_size=64),
            train=PretrainTrainConfig(steps=100_000, log_every=100, ckpt_every=5000, eval_frames=64),
        )
    raise ValueError(f"unknown preset {name!r}; choose one of {list(PRESETS)}")


def policy_preset(name: str) -> PolicyRun:
    if name == "tiny":
        # lr 1e-3 (paper: 1e-4): the smoke preset must fit its few demonstrations in 300 CPU steps.
        # No SE(3) augmentation: with 6 demonstrations and 600 samples, learning yaw/shift invariance is out of
        # reach and the heads stay at their prior (1% of training keyframes within 1 voxel, measured); without
        # it they fit their training keyframes, which is what the CPU preset checks. default/paper augment.
        pol = PolicyConfig.tiny(D=TINY_D, patch=4, total_steps=300, voxel_dim=8, final_dim=8, teacher_dim=16,
                                upsample="transpose", lr=1e-3, augment=False)
        return PolicyRun(
            preset="tiny", workdir="runs/policy_tiny", policy=pol,
            data=PolicyDataConfig(root="runs/data_tiny/front", max_episodes=6),
            collect=CollectConfig(episodes=6, height=32, width=32, batch_size=6),
            train=PolicyTrainConfig(steps=300, batch_size=2, log_every=20),
            eval=EvalConfig(episodes=4, max_keyframes=10, shifts=("none",), batch_size=4),
        )
    if name == "default":
        pol = PolicyConfig.default(total_steps=2000)
        return PolicyRun(
            preset="default", workdir="runs/policy_default", policy=pol,
            data=PolicyDataConfig(root="runs/data_default/front", max_episodes=20),
            collect=CollectConfig(episodes=20, height=64, width=64, batch_size=20),
            train=PolicyTrainConfig(steps=2000, batch_size=4, log_every=25),
            eval=EvalConfig(episodes=50, max_keyframes=25, shifts=("none", "moderate", "large"), batch_size=50),
        )
    if name == "paper":
        pol = PolicyConfig.paper()
        return PolicyRun(
            preset="paper", workdir="runs/policy_paper", policy=pol,
            data=PolicyDataConfig(root="runs/data_paper/front", max_episodes=20),
            collect=CollectConfig(episodes=20, height=128, width=128, batch_size=20),
            train=PolicyTrainConfig(steps=12000, batch_size=1, log_every=100),
            eval=EvalConfig(episodes=100, max_keyframes=25, shifts=("none", "moderate", "large"), batch_size=100),
        )
    raise ValueError(f"unknown preset {name!r}; choose one of {list(PRESETS)}")


def with_workdir(cfg, workdir: str):
    return replace(cfg, workdir=workdir)
