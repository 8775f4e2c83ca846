"""The package's environment switches, read strictly: a typo is an error, never a default.

Every environment variable that changes what anfc-jax does is read here, so they all accept
the same spellings and refuse the same mistakes:

- an on/off switch (`flag`): on is any of ``1, true, yes, on, enable, enabled``, off any of
  ``0, false, no, off, disable, disabled``, in any case and with surrounding blanks; empty or
  unset means the switch's default. Anything else (``maybe``, ``2``, ``ture``) is a
  `SwitchError` naming the variable, its value and these spellings;
- a whole number (`integer`): decimal digits within the variable's range; empty or unset
  means its default; anything else (``abc``, ``1.5``, ``-1`` where the range starts at 0) is
  a `SwitchError` naming the variable, its value and the range.

The switches, with their defaults (`FLAGS` and `INTEGERS` hold them; `check_all` checks them
all at once, as the `anfc` command does before it acts on any):

- ``ANFC_BUILTIN_CONTROLLERS_ONLY`` (off): on refuses import strings and entry points
  (`anfc_jax.controllers.registry.plugins_allowed`);
- ``ANFC_XLA_FUSION`` (on): off leaves out XLA:CPU multi-output fusion and 512-bit vectors
  (`anfc_jax.xla_flags`);
- ``ANFC_HOST_DEVICES`` (a whole number from 0 to 4096; unset: one host device per core): 0
  leaves XLA's device count alone, 1 is one device, N >= 2 is N devices (`anfc_jax.xla_flags`);
- ``ANFC_DEBUG`` (off): on makes the `anfc` command show the traceback of a user error instead
  of its one-line message.

`import anfc_jax` reads the XLA switches (`anfc_jax.xla_flags.configure_at_import`): a bad
value raises the `SwitchError` there, its message one line; in the `anfc` command, which
checks every switch first (`check_all`), it ends as the command's one-line error instead
(``anfc: error: ...``, exit status 2). `SwitchError` is a `ValueError`.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ON = ("1", "true", "yes", "on", "enable", "enabled")
OFF = ("0", "false", "no", "off", "disable", "disabled")
SPELLINGS = (
    f"allowed on: {', '.join(ON)}; off: {', '.join(OFF)}; empty or unset: the default (any case)"
)

# on/off switches: name -> default
FLAGS = {
    "ANFC_BUILTIN_CONTROLLERS_ONLY": False,
    "ANFC_XLA_FUSION": True,
    "ANFC_DEBUG": False,
}
# whole-number variables: name -> (lowest, highest) accepted
INTEGERS = {"ANFC_HOST_DEVICES": (0, 4096)}


class SwitchError(ValueError):
    """An environment switch holds a value it does not accept (the message says which)."""


def parse_flag(name: str, value: str | None, default: bool) -> bool:
    """The on/off meaning of `value` for switch `name` (module docstring); SwitchError if it
    is not one of the spellings."""
    text = "" if value is None else value.strip().lower()
    if not text:
        return default
    if text in ON:
        return True
    if text in OFF:
        return False
    raise SwitchError(f"{name} = {value!r} is not an on/off switch: {SPELLINGS}")


def flag(name: str, default: bool) -> bool:
    """Whether switch `name` is on in the environment (`parse_flag` of its value)."""
    return parse_flag(name, os.environ.get(name), default)


def parse_integer(name: str, value: str | None, default: int | None, lo: int, hi: int
                  ) -> int | None:  # fmt: skip
    """`value` as a whole number in [lo, hi] for variable `name`, `default` if empty or unset;
    SwitchError naming the range otherwise."""
    text = "" if value is None else value.strip()
    if not text:
        return default
    allowed = f"allowed a whole number from {lo} to {hi}, or empty or unset for the default"
    digits = text[1:] if text[:1] in "+-" else text
    if not (digits.isascii() and digits.isdigit()):
        raise SwitchError(f"{name} = {value!r} is not a whole number: {allowed}")
    n = int(text)
    if not lo <= n <= hi:
        raise SwitchError(f"{name} = {value!r} is out of range: {allowed}")
    return n


def integer(name: str, default: int | None, lo: int, hi: int) -> int | None:
    """The whole number variable `name` holds (`parse_integer` of its value)."""
    return parse_integer(name, os.environ.get(name), default, lo, hi)


def check_all() -> None:
    """Read every switch of `FLAGS` and `INTEGERS` from the environment: the first malformed
    one raises its `SwitchError`."""
    for name, default in FLAGS.items():
        flag(name, default)
    for name, (lo, hi) in INTEGERS.items():
        integer(name, None, lo, hi)


def in_anfc_command() -> bool:
    """Whether this process was started as the `anfc` command (the console script, or
    ``python -m anfc_jax.cli``), which reports a bad switch as its one-line error."""
    argv = list(getattr(sys, "orig_argv", sys.argv))
    if "-m" in argv[:-1]:
        return argv[argv.index("-m") + 1] == "anfc_jax.cli"
    return len(argv) > 1 and Path(argv[1]).name == "anfc"
