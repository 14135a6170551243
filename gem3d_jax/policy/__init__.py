"""GEM3D's policy (paper §3.2, App. A.3): PerAct-style voxel tokens, PerceiverIO as latent dynamics, PerAct's discrete
action heads, and multi-step distillation from the frozen pretrained 3D extractor.

Modules: ``config`` (PolicyConfig and the run schemas; no jax), ``language`` (tokenizer, text encoders), ``encoder``
(observation -> tokens), ``perceiver`` (PerceiverIO), ``heads`` (translation heatmap, rotation / gripper / collision
MLP), ``labels`` (action <-> discrete labels), ``distill`` (cosine terms, lambda schedule), ``model``
(PolicyModel), ``train_step`` (loss, SE(3) augmentation, jitted step), ``data`` (keyframe transitions), ``train``
(the training run), ``agent_core`` / ``agent`` (acting), ``fit`` (open-loop keyframe fit). The names below are
re-exported lazily (each module is imported on first use), so that ``gem3d_jax.policy.config`` needs no jax.
"""

from __future__ import annotations

from gem3d_jax._lazy import lazy_exports

_EXPORTS: dict[str, tuple[str, ...]] = {
    "agent_core": ("OBS_KEYS", "act", "make_act_fn"),
    "config": ("DISTILL_MODES", "EvalConfig", "PolicyConfig", "PolicyDataConfig", "PolicyRun", "PolicyTrainConfig"),
    "distill": ("cosine_distance", "distill_lambda", "distill_terms", "teacher_tokens"),
    "labels": ("ActionLabels", "decode_action", "decode_logits", "encode_action"),
    "language": ("LearnedLanguageEncoder", "PrecomputedTextFeatures", "TextFeatureTable", "Tokenizer",
                 "UnknownWordError", "load_text_features"),
    "model": ("PolicyModel", "PolicyOutputs", "count_params"),
    "train_step": ("BATCH_KEYS", "augment_batch", "check_teacher_config", "compute_loss", "init_train_state",
                   "make_optimizer", "make_train_step", "validate_batch"),
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS, globals())
