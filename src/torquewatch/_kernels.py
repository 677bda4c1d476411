"""The compiled kernels for this CPU: one extension module per instruction set, chosen at import.

The kernels are built once per instruction set (``CMakeLists.txt``), each shaped for its own register file:
``torquewatch._kernels_avx512`` (AVX-512), ``_kernels_avx2`` (AVX2 + FMA) and ``_kernels_baseline`` (the
architecture's baseline: SSE2 on x86-64, NEON on aarch64). This module imports the widest one the CPU supports
(cpuid, asked of the baseline module, which runs anywhere) and exposes its functions, so ``from torquewatch import
_kernels`` is the dispatched module. ``TORQUEWATCH_ISA=avx512|avx2|baseline`` forces one; a CPU that lacks it is an
error at import, never an illegal instruction later. ``ISA`` names the one in use; :func:`load_isa` returns any
other the CPU supports (the tests compare them).
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

__all__ = ["ISA", "ISAS", "IsaError", "built_isas", "supported_isas", "load_isa", "select_isa"]

ISAS: tuple[str, ...] = ("avx512", "avx2", "baseline")  # widest first
_ENV = "TORQUEWATCH_ISA"


class IsaError(ImportError):
    """The instruction set asked for (``TORQUEWATCH_ISA``) is unknown, not built, or not supported by this CPU."""


_baseline = importlib.import_module("torquewatch._kernels_baseline")


def built_isas() -> tuple[str, ...]:
    """The instruction sets this installation has a kernels module for, widest first."""
    import importlib.util

    return tuple(isa for isa in ISAS if importlib.util.find_spec(f"torquewatch._kernels_{isa}") is not None)


def supported_isas() -> tuple[str, ...]:
    """The instruction sets this CPU (and OS) supports and this installation has, widest first."""
    cpu = set(_baseline.cpu_isas())
    return tuple(isa for isa in built_isas() if isa in cpu)


def load_isa(isa: str) -> ModuleType:
    """The kernels module for ``isa``; :class:`IsaError` if unknown, not built, or not supported by this CPU."""
    if isa not in ISAS:
        raise IsaError(f"{_ENV}={isa!r}: unknown instruction set; expected one of {', '.join(ISAS)}")
    if isa not in built_isas():
        raise IsaError(f"{_ENV}={isa!r}: this installation has no {isa} kernels (built: {', '.join(built_isas())})")
    if isa not in _baseline.cpu_isas():
        raise IsaError(f"{_ENV}={isa!r}: this CPU does not support {isa} "
                       f"(it supports {', '.join(supported_isas())})")
    return _baseline if isa == "baseline" else importlib.import_module(f"torquewatch._kernels_{isa}")


def select_isa(requested: str | None = None) -> str:
    """The instruction set to use: ``requested`` (or ``TORQUEWATCH_ISA``) if set and usable, else the widest
    the CPU supports."""
    requested = requested if requested is not None else os.environ.get(_ENV, "").strip().lower() or None
    if requested is not None:
        load_isa(requested)  # raises with the reason
        return requested
    return supported_isas()[0]


def _command_line() -> bool:
    """Whether this process is the ``torquewatch`` command (its script or ``python -m torquewatch``)."""
    import sys

    argv = getattr(sys, "orig_argv", sys.argv)
    return os.path.basename(sys.argv[0]) == "torquewatch" or any(
        flag == "-m" and name == "torquewatch" for flag, name in zip(argv, argv[1:]))


try:
    ISA: str = select_isa()
except IsaError as _err:
    if _command_line():  # the command ends in one line (the package is imported before its error handling)
        raise SystemExit(f"error: {_err}") from None
    raise
_module = load_isa(ISA)
for _name in dir(_module):
    if not _name.startswith("__"):
        globals()[_name] = getattr(_module, _name)
ISA = _module.ISA  # the module's own name for itself (its build's TW_ISA_NAME)
del _name
