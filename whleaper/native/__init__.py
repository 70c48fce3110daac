"""The compiled balance tick (``tick.cpp``): built on first use against the Pinocchio and ProxSuite
that the installed ``pin`` and ``proxsuite`` wheels ship, cached, and loaded.

:func:`load` returns the extension module ``_whleaper_native`` (or None when it cannot be built:
no g++, no headers, a compile error; the reason is logged once and the Python tick is used).
The build goes to ``$WHLEAPER_NATIVE_CACHE`` (default ``~/.cache/whleaper/``) under a name keyed by
the source, the flags and the ``pin`` version, so later imports reuse it; it is compiled into a
temporary name and renamed atomically (several processes may start at once).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import logging
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

_log = logging.getLogger(__name__)
SOURCE = Path(__file__).with_name("tick.cpp")
MODULE = "_whleaper_native"

_DEFINES = (
    "-DBOOST_MPL_LIMIT_LIST_SIZE=30", "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30", "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
    "-DPINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION", "-DPINOCCHIO_WITH_URDFDOM",
    "-DPINOCCHIO_URDFDOM_HEADERS_MAJOR_VERSION=3", "-DPINOCCHIO_URDFDOM_HEADERS_MINOR_VERSION=0",
    "-DPINOCCHIO_URDFDOM_HEADERS_PATCH_VERSION=0",
)

_module = None
_failure: str | None = None  # why the last load failed (logged once)


def _prefix() -> Path:
    """The cmeel prefix of the installed wheels (headers and shared libraries)."""
    return Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix"


def compile_command(output: Path) -> list[str]:
    """The g++ command that builds ``tick.cpp`` into ``output``."""
    import pybind11
    prefix = _prefix()
    include = prefix / "include"
    lib = prefix / "lib"
    return [
        "g++", "-O2", "-std=c++17", "-shared", "-fPIC", "-fvisibility=hidden",
        f"-I{include}", f"-I{include / 'eigen3'}", f"-I{include / 'urdfdom_headers'}", f"-I{include / 'urdfdom'}",
        f"-I{pybind11.get_include()}", f"-I{sysconfig.get_paths()['include']}", *_DEFINES,
        str(SOURCE), "-o", str(output),
        f"-L{lib}", "-lpinocchio_default", "-lpinocchio_parsers", f"-Wl,-rpath,{lib}",
    ]


def _cache_dir() -> Path:
    return Path(os.environ.get("WHLEAPER_NATIVE_CACHE") or Path.home() / ".cache" / "whleaper")


def library_path() -> Path:
    """Where the build for this source, these flags and this ``pin`` version is cached."""
    key = hashlib.sha256()
    key.update(SOURCE.read_bytes())
    key.update("\0".join(compile_command(Path("OUT"))).encode())
    key.update(importlib.metadata.version("pin").encode())
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    return _cache_dir() / f"{MODULE}-{key.hexdigest()[:16]}{suffix}"


def build(path: Path) -> None:
    """Compiles ``tick.cpp`` to ``path`` (through a temporary name, renamed atomically); raises
    RuntimeError with the compiler's message on failure."""
    if shutil.which("g++") is None:
        raise RuntimeError("g++ not found")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        print("compiling the native balance tick (1–3 minutes, once) …", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        proc = subprocess.run(compile_command(Path(tmp)), capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"g++ failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
        os.replace(tmp, path)
        print(f"compiled the native balance tick in {time.monotonic() - t0:.0f} s: {path}", file=sys.stderr, flush=True)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load(*, raise_errors: bool = False):
    """The extension module, compiled on first use; None if it cannot be built or loaded (the
    reason is logged once), or the error itself with ``raise_errors``."""
    global _module, _failure
    if _module is not None:
        return _module
    if _failure is not None and not raise_errors:
        return None
    try:
        import pinocchio  # noqa: F401  (loads the shared libraries the extension links to)
        path = library_path()
        if not path.is_file():
            build(path)
        spec = importlib.util.spec_from_file_location(MODULE, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except Exception as exc:  # no compiler, no headers, a compile or load error: use Python
        if _failure is None:
            _log.warning("native balance tick unavailable, using the Python tick: %s", exc)
        _failure = str(exc)
        if raise_errors:
            raise
        return None
    _module, _failure = module, None
    return module


def available() -> bool:
    """Whether the native tick can be used (builds it on first call)."""
    return load() is not None


__all__ = ["load", "available", "build", "library_path", "compile_command"]
