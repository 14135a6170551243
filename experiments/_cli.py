"""What the command lines share: the help formatter (the module docstring kept as written, every option's default
shown) and the list of task names for help texts (jax-free, so ``--help`` stays fast)."""

from __future__ import annotations

import argparse

from envs.tasks import LOADABLE

TASK_NAMES = ", ".join(LOADABLE)


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The description verbatim; "(default: ...)" after every option's help."""


# The training CLIs take any field of their run config as a flag; argparse does not know them, so their --help says so
# here and --show-config lists them.
OVERRIDES_EPILOG = """\
Any field of the run's config is a flag too: --<section>.<field> VALUE (or =VALUE), e.g.
  --train.steps 600 --collect.episodes 10
A wrong name or value stops before any work and names it. --show-config prints every such flag
with the value it has (the preset's, after the flags given)."""


def config_flags(run) -> str:
    """Every field of a run config as ``--section.field value`` lines (the flags ``apply_overrides`` accepts)."""
    from gem3d_jax import config as config_lib

    flat = config_lib.flatten(config_lib.to_dict(run))
    fmt = lambda v: ",".join(map(str, v)) if isinstance(v, (list, tuple)) else str(v)  # noqa: E731
    return "\n".join(f"--{k} {fmt(v)}" for k, v in flat.items())
