"""GEM3D's policy (paper §3.2, App. A.3): PerAct-style voxel tokens, PerceiverIO as latent dynamics, PerAct's discrete
action heads, and multi-step distillation from the frozen pretrained 3D extractor.

Modules: ``language`` (tokenizer, text encoders), ``encoder`` (observation -> tokens), ``perceiver`` (PerceiverIO),
``heads`` (translation heatmap, rotation / gripper / collision MLP), ``labels`` (action <-> discrete labels),
``distill`` (cosine terms, lambda schedule), ``model`` (PolicyConfig, PolicyModel), ``train_step`` (loss, SE(3)
augmentation, jitted step), ``agent_core`` (pure act function).
"""

from gem3d_jax.policy.agent_core import OBS_KEYS, act, make_act_fn
from gem3d_jax.policy.distill import DISTILL_MODES, cosine_distance, distill_lambda, distill_terms, teacher_tokens
from gem3d_jax.policy.labels import ActionLabels, decode_action, decode_logits, encode_action
from gem3d_jax.policy.language import (LearnedLanguageEncoder, PrecomputedTextFeatures, TextFeatureTable, Tokenizer,
                                       UnknownWordError, load_text_features)
from gem3d_jax.policy.model import PolicyConfig, PolicyModel, PolicyOutputs, count_params
from gem3d_jax.policy.train_step import (BATCH_KEYS, TrainState, augment_batch, check_teacher_config, compute_loss,
                                         init_train_state, make_optimizer, make_train_step, validate_batch)

__all__ = [
    "OBS_KEYS", "act", "make_act_fn",
    "DISTILL_MODES", "cosine_distance", "distill_lambda", "distill_terms", "teacher_tokens",
    "ActionLabels", "decode_action", "decode_logits", "encode_action",
    "LearnedLanguageEncoder", "PrecomputedTextFeatures", "TextFeatureTable", "Tokenizer", "UnknownWordError",
    "load_text_features",
    "PolicyConfig", "PolicyModel", "PolicyOutputs", "count_params",
    "BATCH_KEYS", "TrainState", "augment_batch", "check_teacher_config", "compute_loss", "init_train_state",
    "make_optimizer", "make_train_step", "validate_batch",
]
