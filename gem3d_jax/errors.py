"""The project's own error types and the one way the command line reports them.

Every error the project raises on purpose derives from :class:`Gem3dError` (and from the built-in type a caller
would expect, so ``except ValueError`` keeps working):

* :class:`ConfigError` (``ValueError``): a config field, a command-line value or a name outside its domain; it
  carries the field's dotted name, the value and what is allowed, e.g. ``train.steps=0: must be an int >= 1``.
  :class:`UnknownNameError` (also a ``KeyError``) is the one for an unknown task, method or preset name.
* :class:`InputError` (``ValueError``): an array handed to the public API (an image, a rig, an observation) that is
  malformed or not finite; the message names the frame, camera or key.
* :class:`DataError` (``ValueError``): a data folder, run directory or checkpoint that is damaged, of the wrong kind
  or was written under another config; :class:`MissingDataError` (also a ``FileNotFoundError``) when it is absent.
* :class:`NonFiniteLossError` (``FloatingPointError``): training met a NaN / Inf loss (it names the step, the scenes
  and the last good checkpoint).

:func:`cli` wraps a command-line ``main(argv)``: an error of these types prints one line on stderr
(``error: <message>``) and returns exit code 2; ``--debug`` anywhere on the command line, or ``GEM3D_DEBUG=1``,
re-raises it with its traceback instead. Anything else (a bug) keeps its traceback. This module imports nothing of
the project and no jax.
"""

from __future__ import annotations

import functools
import os
import sys
import warnings
from typing import Any, Callable, Sequence

__all__ = ["Gem3dError", "ConfigError", "UnknownNameError", "InputError", "DataError", "MissingDataError",
           "NonFiniteLossError", "ConfigWarning", "as_flag", "cli", "debug_enabled", "one_line"]


class Gem3dError(Exception):
    """Base of every error the project raises on purpose (the CLIs print these as one line)."""


class ConfigError(Gem3dError, ValueError):
    """A value outside its domain. ``field``: the dotted name ('train.steps', or 'PolicyConfig.lr' when raised by a
    config class built directly); ``value``: what was given; ``allowed``: what would be accepted, a phrase such as
    'must be an int >= 1'. The message is ``field=value: allowed``; with ``field`` '' it is ``allowed`` alone."""

    def __init__(self, field: str, value: Any, allowed: str):
        self.field, self.value, self.allowed = field, value, allowed
        super().__init__(self._text())

    def _text(self) -> str:
        if not self.field:
            return self.allowed
        return f"{self.field}={self.value!r}: {self.allowed}"

    def prefixed(self, prefix: str, owner: str | None = None) -> "ConfigError":
        """The same error with ``prefix.`` in front of the field name (dropping a leading 'Owner.' class name),
        so a nested config's error names the path the user typed ('policy.lr', not 'PolicyConfig.lr')."""
        field = self.field
        if owner and field.startswith(owner + "."):
            field = field[len(owner) + 1:]
        new = type(self).__new__(type(self))
        ConfigError.__init__(new, f"{prefix}.{field}" if prefix and field else (prefix or field), self.value,
                             self.allowed)
        return new

    def __reduce__(self):
        return (type(self), (self.field, self.value, self.allowed))


class UnknownNameError(ConfigError, KeyError):
    """An unknown task, method, preset or agent name; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError would quote the message
        return self._text()


class InputError(Gem3dError, ValueError):
    """A malformed or non-finite array given to the public API; the message names the frame, camera or key."""


class DataError(Gem3dError, ValueError):
    """A data folder, run directory or checkpoint that is damaged, of the wrong kind, or written under another
    config."""


class MissingDataError(DataError, FileNotFoundError):
    """A data folder, run directory, file or checkpoint that should exist and does not."""


class NonFiniteLossError(Gem3dError, FloatingPointError):
    """A NaN or Inf loss: training stops, naming the step, the scene(s) and the last good checkpoint."""


class ConfigWarning(UserWarning):
    """A config that runs but probably not as meant (e.g. rendering that never starts); printed, never fatal."""


def debug_enabled(argv: Sequence[str] = ()) -> bool:
    """True when ``--debug`` is in ``argv`` or the environment sets ``GEM3D_DEBUG`` to anything but '', '0'."""
    return "--debug" in argv or os.environ.get("GEM3D_DEBUG", "") not in ("", "0")


def one_line(e: BaseException) -> str:
    """The error's message on one line (newlines folded, KeyError's quotes dropped)."""
    msg = e.args[0] if isinstance(e, KeyError) and len(e.args) == 1 and not isinstance(e, UnknownNameError) \
        else str(e)
    return " ".join(str(msg).split())


def as_flag(e: ConfigError) -> ConfigError:
    """The same error naming the command-line flag ('batch_size' -> '--batch-size') of a CLI's own argument."""
    return ConfigError("--" + e.field.replace("_", "-"), e.value, e.allowed)


def cli(main: Callable[[list[str]], int]) -> Callable[..., int]:
    """Wraps a CLI ``main(argv) -> exit code``: ``--debug`` is removed from argv (it shows tracebacks), a
    :class:`Gem3dError` becomes one line on stderr (``error: ...``) and exit code 2 (unless debugging, when it
    propagates), and a :class:`ConfigWarning` is printed as one line (``warning: ...``)."""

    @functools.wraps(main)
    def wrapped(argv: Sequence[str] | None = None) -> int:
        args = list(sys.argv[1:] if argv is None else argv)
        debug = debug_enabled(args)
        args = [a for a in args if a != "--debug"]
        with warnings.catch_warnings():
            show = warnings.showwarning

            def one_line_warning(message, category, filename, lineno, file=None, line=None):
                if issubclass(category, ConfigWarning) and not debug:
                    print(f"warning: {one_line(message if isinstance(message, Warning) else Warning(message))}",
                          file=sys.stderr, flush=True)
                else:
                    show(message, category, filename, lineno, file, line)

            warnings.showwarning = one_line_warning
            try:
                return main(args)
            except Gem3dError as e:
                if debug:
                    raise
                print(f"error: {one_line(e)} (--debug shows the traceback)", file=sys.stderr, flush=True)
                return 2

    return wrapped
