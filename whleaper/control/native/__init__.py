"""The compiled balance tick (``tick.cpp``, with the motor frames' codec ``mit_codec.hpp``): built
against the Pinocchio and ProxSuite that the installed ``pin`` and ``proxsuite`` wheels ship, cached,
and loaded.

:func:`load` returns the extension module ``_whleaper_native``, or None when it is not there
(yet) or cannot be built (no g++, no headers, a compile error: the reason is logged once and the
Python tick, which gives the same results, is used). The compile takes minutes, so a process does
not wait for it unless asked (``background=False``): by default :func:`load` starts the build in a
detached, low-priority process and returns None, and the processes started after it has finished
load the compiled tick. ``python -m whleaper.control.native`` builds it in the foreground.

The build goes to ``$WHLEAPER_NATIVE_CACHE`` (default ``~/.cache/whleaper/``) under a name keyed by
the source, the flags and the ``pin`` version, so later imports reuse it; it is compiled into a
temporary name and renamed atomically, and a lock file keeps two processes from building at once.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import logging
import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import tempfile
import time
from pathlib import Path

_log = logging.getLogger(__name__)
SOURCE = Path(__file__).with_name("tick.cpp")
# included by tick.cpp: part of the build's key
HEADERS = tuple(Path(__file__).with_name(h) for h in ("mit_codec.hpp", "mip_stream.hpp", "bridge_state.hpp",
                                                      "command_decoder.hpp"))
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


def library_path(cache_dir: Path | None = None) -> Path:
    """Where the build for this source, these flags and this ``pin`` version is cached (in
    ``cache_dir``, default ``$WHLEAPER_NATIVE_CACHE`` or ``~/.cache/whleaper/``)."""
    key = hashlib.sha256()
    key.update(SOURCE.read_bytes())
    for header in HEADERS:
        key.update(header.read_bytes())
    key.update("\0".join(compile_command(Path("OUT"))).encode())
    key.update(importlib.metadata.version("pin").encode())
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    return (cache_dir or _cache_dir()) / f"{MODULE}-{key.hexdigest()[:16]}{suffix}"


def build(path: Path, nice: int = 0) -> None:
    """Compiles ``tick.cpp`` to ``path`` (through a temporary name, renamed atomically); raises
    RuntimeError with the compiler's message on failure. ``nice``: the compiler's niceness
    increment (a background build leaves the CPUs to the control loop)."""
    if shutil.which("g++") is None:
        raise RuntimeError("g++ not found")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        print("compiling the native balance tick (1–3 minutes, once) …", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        proc = subprocess.run(compile_command(Path(tmp)), capture_output=True, text=True,
                              preexec_fn=(lambda: os.nice(nice)) if nice else None)
        if proc.returncode != 0:
            raise RuntimeError(f"g++ failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
        os.replace(tmp, path)
        print(f"compiled the native balance tick in {time.monotonic() - t0:.0f} s: {path}", file=sys.stderr, flush=True)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".building")


def _builder(cache_dir: Path | None = None) -> int | None:
    """The process building this source (its lock file names it), if it is alive."""
    try:
        pid = int(_lock_path(library_path(cache_dir)).read_text().strip() or 0)
    except (OSError, ValueError):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    return pid


def building(cache_dir: Path | None = None) -> bool:
    """Whether a build of this source is under way (its lock file names a live process)."""
    return _builder(cache_dir) is not None


def stop_background_build(cache_dir: Path | None = None) -> bool:
    """Stops a background build under way (its process group: the builder and its compiler);
    True if there was one."""
    pid = _builder(cache_dir)
    if pid is None:
        return False
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        return False
    return True


def start_background_build() -> bool:
    """Starts the build in a detached process at the lowest priority, unless one is under way or
    the build is there; True if one was started. Its output goes to ``<cache>/build.log``."""
    path = library_path()
    if path.is_file() or building() or shutil.which("g++") is None:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    log = open(path.parent / "build.log", "ab")
    try:
        subprocess.Popen([sys.executable, "-m", __name__, "--nice", "19"], stdin=subprocess.DEVNULL, stdout=log,
                         stderr=subprocess.STDOUT, start_new_session=True)
    finally:
        log.close()
    print(f"the native balance tick is building in the background ({path.parent / 'build.log'}); "
          "this run uses the Python tick", file=sys.stderr, flush=True)
    return True


def build_locked(path: Path, nice: int = 0) -> bool:
    """Builds ``path`` unless it is there or another process holds the build's lock; True if this
    call built it."""
    lock = _lock_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        if building(path.parent):
            return False
        lock.unlink(missing_ok=True)  # a build that died left it
        return build_locked(path, nice)
    try:
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        if path.is_file():
            return False
        build(path, nice)
        return True
    finally:
        lock.unlink(missing_ok=True)


def _ensure_built(path: Path, nice: int = 0) -> None:
    """Builds ``path`` here, or waits for the process that is building it."""
    build_locked(path, nice)
    while not path.is_file() and building(path.parent):
        time.sleep(0.5)


def load(*, raise_errors: bool = False, background: bool = True):
    """The extension module; None if it is not built yet or cannot be built or loaded (the reason
    is logged once), or the error itself with ``raise_errors``. Not built yet: with
    ``background`` (the default) the build starts in a detached process and this returns None;
    without it (or with ``raise_errors``) this call builds it, waiting for the build."""
    global _module, _failure
    if _module is not None:
        return _module
    if _failure is not None and not raise_errors:
        return None
    try:
        import pinocchio  # noqa: F401  (loads the shared libraries the extension links to)
        path = library_path()
        if not path.is_file():
            if background and not raise_errors:
                start_background_build()
                return None
            _ensure_built(path)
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


def compiled_class(name: str):
    """The compiled module's class ``name`` (``CanWires``, ``MipStream``, ``BridgeState`` …), or
    None while the module is not built (its build then starts in the background) or lacks it."""
    module = load()
    return getattr(module, name, None) if module is not None else None


def available() -> bool:
    """Whether the native tick can be used (builds it on first call, waiting for the build)."""
    return load(background=False) is not None


def main(argv: list[str] | None = None) -> int:
    """``python -m whleaper.control.native [--nice N]``: builds the compiled tick now (nothing to do
    if it is built) and prints where it is."""
    import argparse
    parser = argparse.ArgumentParser(prog="python -m whleaper.control.native", description=main.__doc__)
    parser.add_argument("--nice", type=int, default=0, help="the compiler's niceness increment")
    args = parser.parse_args(argv)
    path = library_path()
    try:
        _ensure_built(path, args.nice)
        load(raise_errors=True)
    except Exception as exc:  # report, exit non-zero: the Python tick still serves
        print(f"the native balance tick could not be built: {exc}", file=sys.stderr)
        return 1
    print(f"native balance tick: {path}")
    return 0


__all__ = ["available", "build", "building", "compile_command", "compiled_class", "library_path", "load", "main", "stop_background_build",
           "start_background_build"]
