"""Progress bars (tqdm) with rate and ETA, quiet when not attached to a terminal unless forced."""

from __future__ import annotations

import os
import sys

from tqdm.auto import tqdm


def progress_bar(total: int | None = None, desc: str = "", unit: str = "it", disable: bool = False, **kw):
    """A tqdm bar; GEM3D_PROGRESS=0 turns all bars off (CI logs), =1 forces them on."""
    env = os.environ.get("GEM3D_PROGRESS")
    if env == "0":
        disable = True
    elif env == "1":
        disable = False
    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        disable=disable,
        dynamic_ncols=True,
        mininterval=0.5,
        file=sys.stderr,
        **kw,
    )
