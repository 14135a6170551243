"""What the command lines share: the help formatter (the module docstring kept as written, every option's default
shown) and the list of task names for help texts (jax-free, so ``--help`` stays fast)."""

from __future__ import annotations

import argparse

from envs.tasks import LOADABLE

TASK_NAMES = ", ".join(LOADABLE)


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The description verbatim; "(default: ...)" after every option's help."""
