"""The one place that loads Dr.Jit/Mitsuba: finds libLLVM, selects the variant, registers plugins.

Dr.Jit's LLVM backend needs a recent libLLVM (Debian 12's LLVM 14/15 crash inside kernels with
``LLVM ERROR: Cannot select: fminimum``, DESIGN section 1). Before drjit is imported we point
``DRJIT_LIBLLVM_PATH`` at libLLVM 19 (or 18/17/16) unless the user set it.
"""

from __future__ import annotations

import glob
import importlib
import os
import sys

DEFAULT_VARIANT = "llvm_ad_rgb"
SUPPORTED_LLVM_MAJORS = (19, 18, 17, 16)
_LIB_DIRS = (
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
)
# Glob patterns tried for each major version (``{major}`` is substituted), in order.
LLVM_SEARCH_PATTERNS = tuple(
    f"{d}/{name}"
    for d in _LIB_DIRS
    for name in ("libLLVM-{major}.so", "libLLVM-{major}*.so*", "libLLVM.so.{major}*")
) + ("/usr/lib/llvm-{major}/lib/libLLVM*.so*", "/opt/homebrew/opt/llvm@{major}/lib/libLLVM*.dylib")
# Modules under decaysim.mitsuba_plugins that register Mitsuba plugins on import.
PLUGIN_MODULES: tuple[str, ...] = (
    "decaysim.mitsuba_plugins.skin_bsdf",
    "decaysim.mitsuba_plugins.epidermis",
    "decaysim.mitsuba_plugins.weathered_bsdf",
    "decaysim.mitsuba_plugins.skin_medium",
    "decaysim.mitsuba_plugins.subsurface",
)


class LLVMNotFoundError(RuntimeError):
    """No usable libLLVM for Dr.Jit's LLVM backend was found."""


def find_libllvm(patterns: tuple[str, ...] = LLVM_SEARCH_PATTERNS) -> str:
    """Return the path of the newest supported libLLVM shared library.

    Search order: ``DRJIT_LIBLLVM_PATH`` (returned as is when it exists), then ``patterns`` for
    majors 19, 18, 17, 16. Raises :class:`LLVMNotFoundError` naming the apt package.
    """
    configured = os.environ.get("DRJIT_LIBLLVM_PATH")
    if configured:
        if os.path.exists(configured):
            return configured
        raise LLVMNotFoundError(
            f"DRJIT_LIBLLVM_PATH={configured!r} does not exist; unset it or point it at "
            "libLLVM 16-19 (Debian/Ubuntu: apt-get install -y libllvm19)."
        )
    for major in SUPPORTED_LLVM_MAJORS:
        for pattern in patterns:
            hits = sorted(glob.glob(pattern.format(major=major)), key=len)
            if hits:
                return hits[0]
    raise LLVMNotFoundError(
        "Dr.Jit's LLVM backend needs libLLVM 16-19 and none was found (Debian 12's LLVM 14/15 "
        "crash inside kernels). Install it with `apt-get install -y libllvm19` (Debian 12 / "
        "Ubuntu) or set DRJIT_LIBLLVM_PATH to the library."
    )


def configure_llvm() -> str:
    """Set ``DRJIT_LIBLLVM_PATH`` before drjit loads; return the path used."""
    if "drjit" in sys.modules and "DRJIT_LIBLLVM_PATH" in os.environ:
        return os.environ["DRJIT_LIBLLVM_PATH"]
    path = find_libllvm()
    os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


def drjit():
    """Return the ``drjit`` module with the LLVM backend usable (libLLVM configured first)."""
    configure_llvm()
    import drjit as dr
    import drjit.llvm  # noqa: F401  (registers the LLVM array types)

    return dr


def mitsuba(variant: str | None = None):
    """Return the ``mitsuba`` module with ``variant`` active and the project's plugins registered.

    ``variant`` defaults to the active variant, else ``$DECAYSIM_VARIANT`` or ``llvm_ad_rgb``
    (so library code asking for "the" Mitsuba keeps the variant the caller chose). Switching
    variants reloads the plugin modules, since plugin classes bind to the variant they were
    defined under (DESIGN section 6).
    """
    if variant is None and "mitsuba" in sys.modules:
        variant = sys.modules["mitsuba"].variant()
    variant = variant or os.environ.get("DECAYSIM_VARIANT", DEFAULT_VARIANT)
    if variant.startswith("llvm"):
        configure_llvm()
    import mitsuba as mi

    if variant not in mi.variants():
        raise ValueError(
            f"unknown Mitsuba variant {variant!r}; available: {', '.join(mi.variants())}"
        )
    if mi.variant() != variant:
        mi.set_variant(variant)
        for name in PLUGIN_MODULES:
            module = sys.modules.get(name)
            if module is None:
                importlib.import_module(name)
            else:
                importlib.reload(module)
    return mi
