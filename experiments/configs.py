"""The presets, in one place: ``tiny`` (CPU, minutes; tests and the README's default run), ``default`` (one GPU,
minutes) and ``paper`` (the paper's hyperparameters, docs/PAPER.md §1.2-§1.3), for pretraining
(:func:`pretrain_preset`) and for the policy (:func:`policy_preset`), plus the model sizes the unit tests use
(:func:`gem3d_model`, :func:`policy_model`, name ``"test"``).

The schemas live in the library (``gem3d_jax.pretrain.config``, ``gem3d_jax.policy.config``); a checkpoint can be
reloaded without this package. Every field can be set from the command line: ``--train.steps 500
--model.extractor.D 48``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import replace

from gem3d_jax.config import CollectConfig
from gem3d_jax.errors import UnknownNameError
from gem3d_jax.policy.config import EvalConfig, PolicyConfig, PolicyDataConfig, PolicyRun, PolicyTrainConfig
from gem3d_jax.pretrain.config import (
    BaselineConfig,
    Encoder2DConfig,
    Extractor3DConfig,
    GaussianConfig,
    GEM3DConfig,
    LossConfig,
    PretrainDataConfig,
    PretrainRun,
    PretrainTrainConfig,
    ReconstructorConfig,
    SplatConfig,
)

__all__ = ["PRESETS", "pretrain_preset", "policy_preset", "policy_aux", "AUX_SIZES", "gem3d_model", "policy_model",
           "with_workdir",
           # the schemas, re-exported for older imports
           "CollectConfig", "EvalConfig", "PolicyRun", "PolicyTrainConfig", "PretrainRun", "PretrainTrainConfig",
           "SplatConfig"]

PRESETS = ("tiny", "tiny20", "small", "default", "paper")


# ------------------------------------------------------------------------------------------------ model sizes


def gem3d_model(name: str, **overrides) -> GEM3DConfig:
    """GEM3D model sizes by name: ``"test"`` (unit tests: D = 16, N = 256 input points, 27 seeds -> 54 -> 108 -> 216
    points, widths 8-32), ``"tiny"`` (the tiny preset's teacher, D = 32) or ``"default"`` (the dataclass defaults)."""
    if name == "test":
        cfg = GEM3DConfig(
            extractor=Extractor3DConfig(
                D=16, fps_sample_num=256, min_points=4, unet_channels=(4, 8, 16), feat_dim=32,
                encoder2d=Encoder2DConfig(out_dim=8, cnn_width=8),
            ),
            recon=ReconstructorConfig(
                d=3, query_dim=32, coarse_heads=2, dca_heads=2, dca_points=4, up_factors=(2, 2, 2),
                disp_scales=(0.08, 0.04, 0.02), spd_dim=32, n_knn=8,
            ),
            gaussians=GaussianConfig(hidden=32, n_blocks=2, combine_layer=2, scale_init=0.02),
            loss=LossConfig(render_delta=2),
        )
    elif name == "tiny":
        cfg = _tiny_teacher()
    elif name == "default":
        cfg = GEM3DConfig()
    else:
        raise UnknownNameError("model size", name, "must be one of 'test', 'tiny', 'default'")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


def policy_model(name: str, **overrides) -> PolicyConfig:
    """Policy sizes by name: ``"test"`` (unit tests: D = 16, p = 4 -> 64 tokens, 32 latents x 64, depth 1, no
    dropout), ``"default"`` (one GPU: D = 48, p = 4 -> 1728 tokens, 256 latents x 256, depth 4) or ``"paper"`` (D =
    100, p = 5 -> 8000 tokens + 77 language, 2048 latents x 512, depth 6, 8 x 64 heads)."""
    base = {
        "test": dict(D=16, patch=4, voxel_dim=16, max_lang_len=8, num_latents=32, latent_dim=64, depth=1,
                     latent_heads=2, latent_dim_head=32, cross_dim_head=32, final_dim=16, head_hidden=64,
                     input_dropout=0.0, attn_dropout=0.0, total_steps=100),
        "default": dict(total_steps=3000),
        "paper": dict(D=100, patch=5, max_lang_len=77, num_latents=2048, latent_dim=512, depth=6, latent_heads=8,
                      latent_dim_head=64, total_steps=12000),
    }
    if name not in base:
        raise UnknownNameError("policy size", name, f"must be one of {', '.join(map(repr, sorted(base)))}")
    return PolicyConfig(**{**base[name], **overrides})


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


def _tiny_teacher() -> GEM3DConfig:
    """The tiny preset's teacher: the tiny sizes with 5^3 = 125 coarse seeds (1,000 points), not 4^3 = 64 (512).
    With 64 seeds the 100 CPU steps left the chicken of meat_off_grill at 61 / 62% of its points within 3 cm of a
    predicted point (training seeds 0 / 1; the mean cloud of the training frames: 87%), with 125 at 84 / 96% (grill
    and steak >= 91%), for ~11 s more of training on 2 cores (2026-12-25, results/pretrain_compare_tiny.md). The
    small preset's teacher keeps 64: its table's policies distil from it."""
    cfg = _tiny_gem3d(TINY_D)
    return dataclasses.replace(cfg, recon=dataclasses.replace(cfg.recon, d=5))


TINY_D = 32  # 2 cm voxels: the oracle agent keeps the experts' success at this resolution (tests/test_evaluation.py::test_oracle_keeps_expert_success)


def pretrain_preset(name: str) -> PretrainRun:
    if name == "tiny":
        model = _tiny_teacher()
        return PretrainRun(
            preset="tiny", workdir="runs/pretrain_tiny", model=model, baseline=BaselineConfig.from_gem3d(model),
            data=PretrainDataConfig(root="runs/data_tiny/surround8", tasks=("meat_off_grill",), heldout_episodes=2),
            # batch 4 everywhere in tiny (this collection, the policy's, its evaluation, the tests): MJX physics
            # compiles once per (scene, batch size), ~25 s on 2 CPU cores, and the grill tasks share one program
            collect=CollectConfig(episodes=10, height=32, width=32, batch_size=4),
            # lr 1e-3 (paper: 1e-4): at 1e-4 the CPU preset's 100 steps leave the points diffuse (worse than the
            # training-mean cloud); at 1e-3 held-out Chamfer falls ~5x below it (measured, tests/test_pipeline.py).
            train=PretrainTrainConfig(steps=100, lr=1e-3, log_every=10, ckpt_every=50, eval_frames=8),
        )
    if name == "small":
        # The tiny teacher's sizes (D = 32, 2 cm voxels) on the scenes of the small policy runs: 64x64 views, 20
        # episodes per task. Chosen to train in minutes on one GPU and in about an hour on 2 CPU cores.
        model = _tiny_gem3d(TINY_D)
        return PretrainRun(
            preset="small", workdir="runs/pretrain_small", model=model, baseline=BaselineConfig.from_gem3d(model),
            data=PretrainDataConfig(root="runs/data_small/surround8",
                                    tasks=("meat_off_grill", "phone_on_base", "turn_tap"), heldout_episodes=2),
            collect=CollectConfig(episodes=20, height=64, width=64, batch_size=20),
            train=PretrainTrainConfig(steps=2000, lr=1e-3, log_every=25, ckpt_every=500, eval_frames=16),
        )
    if name == "tiny20":  # the CPU preset that acts uses the small teacher (the same run directory)
        return pretrain_preset("small")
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
    raise UnknownNameError("preset", name, f"must be one of {', '.join(map(repr, PRESETS))}")


def policy_preset(name: str) -> PolicyRun:
    if name == "tiny":
        # The smoke preset: it must fit its few demonstrations, and act on their layouts, in minutes on a CPU.
        # No SE(3) augmentation: with 6 demonstrations and 1,200 samples, learning yaw/shift invariance is out of
        # reach and the heads stay at their prior (1% of training keyframes within 1 voxel, measured); without
        # it they fit their training keyframes, which is what the CPU preset checks. default/paper augment.
        # The learning study's options (results/policy_learning.md; each is off in PerAct / the paper): a cosine lr
        # of 1e-2 with 5% warm-up, labels smoothed by half a voxel / half a bin, Adam's b2 0.99, the translation's
        # loss weighted 4x, four sin/cos pairs of the keyframe time (the pre-grasp and the grasp differ in nothing
        # else), a positional encoding at std 0.02, running standardisation of the heads' features, Perceiver IO's
        # decoder query residual, a 32-wide last layer of the rotation MLP (PerAct shares final_dim, here 8,
        # with the translation volume: 220 logits from 8 units), and FiLM of the translation head's full-resolution
        # input by the instruction and the proprio (a direct path for the keyframe's stage to the per-voxel logits;
        # the token grid stays, trans_tokens on). 600 steps, meat_on_grill, GEM3D from the tiny
        # teacher, seeds 0-2 (2026-12-24): see results/policy_learning.md "Adopted in the tiny preset"; the policy
        # then succeeds on all or all but one of its 6 training layouts and on ~20% of new ones (before: 0 of 6).
        # max_lang_len 16: the presets tokenize every registered instruction (the longest has 14 words)
        pol = policy_model("test", D=TINY_D, patch=4, max_lang_len=16, total_steps=600, voxel_dim=8, final_dim=8,
                           teacher_dim=16, action_final_dim=32, lang_film=True, film_proprio=True,
                           upsample="transpose", lr=1e-2, augment=False, lr_schedule="cosine", warmup_frac=0.05,
                           trans_label_sigma=0.5, rot_label_sigma=0.5, b2=0.99, trans_weight=4.0, time_features=4,
                           pos_init_std=0.02, head_norm="running", decoder_residual=True)
        return PolicyRun(
            preset="tiny", workdir="runs/policy_tiny", policy=pol,
            # 12 demonstrations: the learning study's problem is 6 (tests/conftest.py keeps it), on which the policy
            # fits its keyframes but acts on 7 / 8 / 5 of 30 new layouts (seeds 0-2, the 64-seed teacher); with 12, on
            # 10 / 8 / 12 of 30 (that teacher) and 9 / 5 / 8 (the 125-seed one, now tiny's), on 3 / 3 / 3 of the CLI's
            # 10 (results/policy_learning.md), for ~15 s more of collection
            data=PolicyDataConfig(root="runs/data_tiny/front", max_episodes=12),
            collect=CollectConfig(episodes=12, height=32, width=32, batch_size=4),  # batch 4: see pretrain tiny
            train=PolicyTrainConfig(steps=600, batch_size=2, log_every=20),
            # 10 new layouts (env seed 1000, disjoint from the demonstrations' seed 0), in batches of 4: the
            # physics program the collection compiled in this process (a batch of 10 compiled its own)
            eval=EvalConfig(episodes=10, max_keyframes=10, shifts=("none",), batch_size=4),
        )
    if name == "small":
        # The first preset meant to act: 20 demonstrations at 64x64, SE(3) augmentation on, D = 32 (2 cm voxels,
        # where the oracle agent keeps the experts' success). Its optimisation options are the ones the learning
        # study chose (results/policy_learning.md; each is off in PerAct / the paper): a cosine lr with 5% warm-up,
        # label smoothing of half a voxel / half a bin, a positional encoding initialised at std 0.02 (PerAct: 1,
        # which drowns the scene content of the tokens), running standardisation of the heads' pooled features,
        # Perceiver IO's decoder query residual, lr 3e-3 with the gradient norm clipped at 10 (1e-2 diverged here).
        # The translation head is the local one (ours: trans_tokens off, FiLM of d0 by the instruction and the
        # proprio, three dilated context blocks; heads.py), and with a teacher its volume is distilled per voxel
        # towards the teacher's F (distill_voxels 1; inactive for PerAct). On new layouts of meat_on_grill (9,000
        # steps, one H100, 2026-12-24): PerAct's head over the token grid 8%; the local head at lr 1e-3 64% (68% with
        # the per-voxel term); with all of these options 92% for GEM3D and for PerAct alike
        # (results/viewshift_small_v2.md; results/policy_learning.md). 9,000 steps: what those runs
        # trained (~4.5 min a policy on one H100, with its evaluations).
        pol = policy_model("test", D=TINY_D, patch=4, max_lang_len=16, voxel_dim=16, final_dim=16, teacher_dim=16,
                           num_latents=64,
                           latent_dim=128, depth=2, head_hidden=128, total_steps=9000, lr=3e-3, grad_clip_norm=10.0,
                           lr_schedule="cosine", warmup_frac=0.05, trans_label_sigma=0.5, rot_label_sigma=0.5,
                           pos_init_std=0.02, head_norm="running", decoder_residual=True, augment=True,
                           trans_tokens=False, lang_film=True, film_proprio=True, trans_context=3,
                           distill_voxels=1.0)
        return PolicyRun(
            preset="small", workdir="runs/policy_small", policy=pol,
            data=PolicyDataConfig(root="runs/data_small/front", max_episodes=20),
            collect=CollectConfig(episodes=20, height=64, width=64, batch_size=20),
            # checkpoints every 20% so that a killed run (a CPU run of hours) resumes; the table evaluates only the
            # 80% and final ones
            # fast_compile off (the policies' default): on 2 CPU cores a batch-8 step (PerAct) takes 3.2 s at XLA's
            # default optimisation against 5.5 s at level 0, for 8 s more compiling (measured 2026-12-23); over 3,000
            # steps that is ~2 h. (Until 2026-12-23 the policy step ignored the field and always compiled so.)
            train=PolicyTrainConfig(steps=9000, batch_size=8, log_every=50, save_fractions=(0.2, 0.4, 0.6, 0.8, 1.0),
                                    fast_compile=False),
            eval=EvalConfig(episodes=25, max_keyframes=10, shifts=("none", "moderate", "large"), batch_size=25),
        )
    if name == "tiny20":
        # The CPU preset that acts: the tiny policy's sizes (batch 2) on the small preset's demonstrations (20 at
        # 64x64) and teacher, with the small preset's options that act (the local translation head, SE(3)
        # augmentation, lr 3e-3, clipping 10, half-width labels, the per-voxel distillation with a teacher). Measured
        # on 2 CPU cores with these options (results/policy_learning.md, PerAct, meat_on_grill, seed 0, 6,000 steps,
        # ~1 h): 52% on new layouts at the train view, 48% under the moderate shift, 24% under the large one (50
        # episodes each). The small teacher it distils from pretrains in about an hour on 2 cores, once.
        small = policy_preset("small")
        # (b2, trans_weight, time_features and action_final_dim stay at the values these runs trained with, not the
        # tiny preset's later ones)
        pol = policy_preset("tiny").policy.replace(
            total_steps=6000, lr=3e-3, grad_clip_norm=10.0, trans_label_sigma=0.5, rot_label_sigma=0.5, augment=True,
            trans_tokens=False, lang_film=True, film_proprio=True, trans_context=3, distill_voxels=1.0,
            b2=PolicyConfig.b2, trans_weight=PolicyConfig.trans_weight, time_features=0, action_final_dim=0)
        return PolicyRun(
            preset="tiny20", workdir="runs/policy_tiny20", policy=pol, data=small.data, collect=small.collect,
            train=PolicyTrainConfig(steps=6000, batch_size=2, log_every=50, save_fractions=(0.2, 0.4, 0.6, 0.8, 1.0)),
            eval=small.eval,
        )
    if name == "default":
        # One GPU: the default sizes (D = 48, 1,728 tokens, 256 latents x 256, depth 4, PerAct's dropout 0.1) with
        # the small preset's options that act (the local translation head, lr 3e-3 with a cosine schedule, 5%
        # warm-up and clipping at 10, half-width labels, the small positional-encoding init, running head
        # standardisation, the decoder residual, the per-voxel distillation), 9,000 steps at batch 8 as small.
        # Until 2026-12-25 this preset kept PerAct's and the paper's optimisation (lr 1e-4, constant, the token-grid
        # head, 2,000 steps at batch 4), under which the small preset's policies succeeded on 17% of new layouts
        # (results/viewshift_small.md) against 68-71% with these options (results/viewshift_small_v2.md). Not yet
        # trained at these sizes: the GPU table's first default call is that test. `paper` keeps the paper's.
        small = policy_preset("small").policy
        acting = {f: getattr(small, f) for f in (
            "lr", "grad_clip_norm", "lr_schedule", "warmup_frac", "trans_label_sigma", "rot_label_sigma",
            "pos_init_std", "head_norm", "decoder_residual", "augment", "trans_tokens", "lang_film", "film_proprio",
            "trans_context", "distill_voxels")}
        pol = policy_model("default", total_steps=9000, **acting)
        return PolicyRun(
            preset="default", workdir="runs/policy_default", policy=pol,
            data=PolicyDataConfig(root="runs/data_default/front", max_episodes=20),
            collect=CollectConfig(episodes=20, height=64, width=64, batch_size=20),
            train=PolicyTrainConfig(steps=9000, batch_size=8, log_every=50, save_fractions=(0.2, 0.4, 0.6, 0.8, 1.0)),
            # 10 keyframes per episode as small: the six view-shift tasks' experts use 5-6 (the paper's 25 would be
            # 2.5x the evaluation time of the table's calls); water_plants needs 9, stack_blocks 24 (--eval.max_keyframes)
            eval=EvalConfig(episodes=50, max_keyframes=10, shifts=("none", "moderate", "large"), batch_size=50),
        )
    if name == "paper":
        pol = policy_model("paper")
        return PolicyRun(
            preset="paper", workdir="runs/policy_paper", policy=pol,
            data=PolicyDataConfig(root="runs/data_paper/front", max_episodes=20),
            collect=CollectConfig(episodes=20, height=128, width=128, batch_size=20),
            train=PolicyTrainConfig(steps=12000, batch_size=1, log_every=100),
            eval=EvalConfig(episodes=100, max_keyframes=25, shifts=("none", "moderate", "large"), batch_size=100),
        )
    raise UnknownNameError("preset", name, f"must be one of {', '.join(map(repr, PRESETS))}")


# The joint 3D baselines' branch per preset (issue 18; gem3d_jax/policy/aux_gnfactor.py, aux_manigaussian.py).
# 'paper' keeps the official sizes (ResNetFC 512 x 5 blocks, 512 rays, 64 + 32 samples; PolicyConfig's defaults);
# the smaller presets shrink the MLP and the ray budget, which is the branch's cost. The ray range is ours at every
# preset: our cameras are 1 m from the workspace centre and the box reaches 0.69 m from it, so rays are sampled in
# [0.3, 1.7] m (the official [0.1, 4.0] m fits RLBench's cameras and would put most samples outside the volume).
_RAY_RANGE = dict(nerf_near=0.3, nerf_far=1.7)
AUX_SIZES = {
    "tiny": dict(aux_hidden=32, aux_blocks=2, aux_combine_layer=2, nerf_rays=128, nerf_coarse=24, nerf_fine=8,
                 nerf_fine_depth=4, **_RAY_RANGE),
    "small": dict(aux_hidden=64, aux_blocks=3, aux_combine_layer=2, nerf_rays=256, nerf_coarse=32, nerf_fine=16,
                  nerf_fine_depth=8, **_RAY_RANGE),
    "default": dict(aux_hidden=128, aux_blocks=4, aux_combine_layer=3, nerf_rays=512, nerf_coarse=48, nerf_fine=16,
                    nerf_fine_depth=8, **_RAY_RANGE),
    "paper": dict(**_RAY_RANGE),
}
AUX_SIZES["tiny20"] = AUX_SIZES["tiny"]  # the tiny policy's sizes


def policy_aux(run: PolicyRun, aux: str) -> PolicyRun:
    """``run`` (a policy preset) as a joint 3D baseline: ``aux`` 'manigaussian' (method manigaussian_joint) or
    'gnfactor', PerAct's policy (no distillation) with the preset's branch sizes (``AUX_SIZES``), and demonstrations
    from a surround8 collection (the ring views supervise the branch; the front view is the policy's observation;
    same collection seed, so the same episodes as the front-only demonstrations) under ``<root>/../policy_surround8``."""
    if aux == "none":
        return run
    pol = run.policy.replace(aux=aux, distill="none", **AUX_SIZES.get(run.preset, {}))
    root = run.data.root
    if root.rstrip("/").endswith("/front"):
        root = root.rstrip("/")[: -len("front")] + "policy_surround8"
    return replace(run, policy=pol, data=replace(run.data, root=root))


def with_workdir(cfg, workdir: str):
    return replace(cfg, workdir=workdir)
