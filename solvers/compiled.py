"""Compiled CasADi functions: C code generated from built functions, compiled once with the
system's C compiler, kept in a disk cache and loaded back as CasADi externals.

CasADi evaluates an ``SX`` function in its virtual machine. Compiled, the same function runs
4-6 times faster: the Ipopt NLP's exact Hessian of the Lagrangian (about 94 000 operations for
N = 2) takes 0.6 ms in the virtual machine and 0.1 ms compiled, and the warm-started inverse
solve as a whole 9.0 -> 6.3 ms with bit-identical iterates (docs/benchmarks.md, "Design notes:
solvers"). Compiling is slow (5-30 s per NLP with ``-O1``), so it is done once per NLP and
kept:

- **The cache**: one shared library per set of functions, named by the SHA-256 of what
  determines them (the caller's ``identity``, e.g. the serialised NLP its derivatives come from,
  else their generated C source), the compiler, its flags and the CasADi version (so a changed
  model or CasADi never loads a stale library); in ``$CTCR_EST_CACHE_DIR``, else
  ``$XDG_CACHE_HOME/ctcr-est/casadi``, else ``~/.cache/ctcr-est/casadi`` (a folder that cannot
  be written turns compiling off, with one warning). Written atomically (compiled to a temporary name, then
  renamed), with the SHA-256 of its bytes next to it: a library is loaded only when that digest
  matches (loading a damaged one could crash the process), else deleted and compiled again.
  Compiles of one library by several processes are serialised by a lock file. Beyond
  ``$CTCR_EST_CACHE_MAX_MB`` (default 500 MB) the least recently used libraries are deleted.
- **The mode** (:func:`configure`, or ``$CTCR_EST_COMPILE``): ``"background"`` (default) compiles
  in one background thread while the caller goes on with the virtual machine and switches to the
  compiled functions once they are there; ``"wait"`` compiles before returning (benchmarks,
  batch jobs); ``"off"`` never compiles. Without a C compiler (``$CC``, else ``cc`` or ``gcc``
  on the ``PATH``) everything runs in the virtual machine, as before; a failed compile is logged
  once as a warning and compiling is off for the rest of the process.

Results are the same either way (the generated code performs the virtual machine's operations in
the same order). Flags: ``$CTCR_EST_CFLAGS`` (default ``-O1``; ``-O0`` compiles 2.4x faster and
runs 20 % slower).
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import math
import os
import queue
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca

from ctcr_est.errors import ConfigurationError

__all__ = ["COMPILE_MODES", "CompiledLibrary", "cache_dir", "compile_functions", "compile_mode",
           "compiler", "configure", "stats", "wait_pending", "waited_seconds"]  # fmt: skip

log = logging.getLogger(__name__)

COMPILE_MODES = ("background", "wait", "off")
"""The values of the compile mode (:func:`configure`, ``$CTCR_EST_COMPILE``)."""

COMPILE_TIMEOUT_S = 900.0
"""A compile running longer than this is stopped and counted as failed."""

CACHE_MAX_MB = 500.0
"""Default size limit of the cache (``$CTCR_EST_CACHE_MAX_MB``): beyond it, after a compile,
the libraries used least recently are deleted (about 1-3 MB each: one per robot, tube topology,
N and marker-offset choice)."""

_settings: dict[str, Any] = {"mode": None, "cache_dir": None, "flags": None}
_lock = threading.Lock()
_pending: list[CompiledLibrary] = []
_failed: set[str] = set()
_queue: queue.Queue[CompiledLibrary] = queue.Queue()
_worker: threading.Thread | None = None
_running: dict[int, tuple[subprocess.Popen[bytes], Path, str]] = {}
_exiting = threading.Event()
_unusable: set[str] = set()  # cache folders that could not be written
_broken: set[str] = set()  # libraries whose compile failed: compiling off for the process
_warned_mode: set[str] = set()  # bad environment values, each warned once
_stats = {"compiled": 0, "compile_s": 0.0, "loaded": 0, "failed": 0, "waited_s": 0.0}


def configure(mode: str | None = None, cache_dir: str | os.PathLike[str] | None = None,
              flags: str | None = None) -> None:  # fmt: skip
    """Set the compile mode (one of :data:`COMPILE_MODES`), the cache directory and the compiler
    flags for this process (None: leave as is). Takes effect for functions compiled from now
    on; libraries already loaded stay."""
    if mode is not None and mode not in COMPILE_MODES:
        raise ConfigurationError(f"compile mode must be one of {COMPILE_MODES}, got {mode!r}")
    with _lock:
        if mode is not None:
            _settings["mode"] = mode
        if cache_dir is not None:
            _settings["cache_dir"] = Path(cache_dir)
        if flags is not None:
            _settings["flags"] = flags


def compile_mode() -> str:
    """The compile mode in force: :func:`configure`'s, else ``$CTCR_EST_COMPILE``, else
    ``"background"``; ``"off"`` when no C compiler is found."""
    mode = _settings["mode"] or os.environ.get("CTCR_EST_COMPILE", "background")
    if mode not in COMPILE_MODES:
        if mode not in _warned_mode:
            _warned_mode.add(mode)
            log.warning("CTCR_EST_COMPILE=%r is not one of %s: compiling is off", mode,
                        COMPILE_MODES)  # fmt: skip
        return "off"
    if _broken or str(cache_dir()) in _unusable:
        return "off"
    return "off" if compiler() is None else mode


def compiler() -> str | None:
    """The C compiler used (``$CC``, else ``cc`` or ``gcc`` on the ``PATH``), or None."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("cc") or shutil.which("gcc")


def cache_dir() -> Path:
    """Where compiled libraries are kept (see the module docstring)."""
    if _settings["cache_dir"] is not None:
        return Path(_settings["cache_dir"])
    env = os.environ.get("CTCR_EST_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ctcr-est" / "casadi"


def _flags() -> list[str]:
    return shlex.split(_settings["flags"] or os.environ.get("CTCR_EST_CFLAGS", "-O1"))


class CompiledLibrary:
    """Compiled versions of a set of CasADi functions, ready now or later.

    Made by :func:`compile_functions`. :meth:`functions` is non-blocking: the loaded externals
    by name once the library exists, else None (still compiling, or failed).
    """

    def __init__(self, label: str, functions: Sequence[Any], source: str | None,
                 path: Path) -> None:  # fmt: skip
        self.label = label
        self.names = tuple(f.name() for f in functions)
        self.path = path
        self._source = source  # generated when compiled, if not given
        self._reference = tuple(functions)  # to generate the source, and to check the library
        self._done = threading.Event()
        self._ok = False
        self._loaded: dict[str, Any] | None = None
        self.compile_s = 0.0
        """Seconds this process spent compiling the library (0 when it came from the cache)."""
        self.from_cache = False
        """True when the library was found in the cache."""
        self._checked = False  # its digest checked just before loading (compile_functions)

    @property
    def failed(self) -> bool:
        """True when the library could not be compiled or loaded."""
        return self._done.is_set() and not self._ok

    def ready(self) -> bool:
        """True once the compiled functions can be had (loading them if needed)."""
        return self.functions() is not None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the compile finished (at most ``timeout`` s); True when it succeeded."""
        self._done.wait(timeout)
        return self.ready()

    def functions(self) -> dict[str, Any] | None:
        """The compiled functions by name, or None (not yet compiled, or failed)."""
        if self._loaded is not None:
            return self._loaded
        if not (self._done.is_set() and self._ok):
            return None
        try:
            # dlopen of a damaged library can crash the process: load only what _run_compiler
            # wrote whole (its digest, written after it)
            if not (self._checked or _intact(self.path)):
                raise RuntimeError("missing, damaged or incomplete (its digest does not match)")
            loaded = {name: ca.external(name, str(self.path)) for name in self.names}
            for name, ref in zip(self.names, self._reference):
                ext = loaded[name]
                if (
                    ext.n_in() != ref.n_in()
                    or ext.n_out() != ref.n_out()
                    or any(ext.sparsity_out(i) != ref.sparsity_out(i) for i in range(ref.n_out()))
                ):
                    raise RuntimeError(f"{name}: the compiled function's signature differs")
        except RuntimeError as err:  # a truncated or foreign library: compile it again later
            log.warning("compiled %s could not be loaded (%s): running uncompiled", self.label,
                        str(err).splitlines()[-1] if str(err) else err)  # fmt: skip
            _remove(self.path)
            _remove(_digest_path(self.path))
            self._ok = False
            if not self.from_cache:  # freshly compiled and still not loadable: give up on it
                with _lock:
                    _failed.add(self.path.name)
            return None
        self._loaded = loaded
        self._reference = ()
        try:  # its use, for the cache's least-recently-used pruning
            os.utime(self.path)
        except OSError:
            pass
        return loaded

    def _finish(self, ok: bool) -> None:
        self._ok = ok
        self._source = None
        self._done.set()
        with _lock:
            if self in _pending:
                _pending.remove(self)


def compile_functions(functions: Sequence[Any], label: str,
                      identity: str | None = None) -> CompiledLibrary | None:  # fmt: skip
    """Compiled versions of ``functions`` (CasADi functions with distinct names) in one library,
    per the compile mode: None when compiling is off or this library failed before in this
    process; else a :class:`CompiledLibrary`, ready at once when cached, otherwise compiled in
    the background (``"background"``) or before returning (``"wait"``).

    The library is named by ``identity``: a text that determines the functions entirely (e.g.
    the serialised expressions they are derived from, with what derives them), so that a cache
    hit costs no code generation; without it, by the generated C source itself (0.1-0.5 s for
    an NLP's derivatives, in the calling thread). Either way with the compiler, its flags and
    the CasADi version.
    """
    mode = compile_mode()
    if mode == "off":
        return None
    source = None
    if identity is None:
        identity = source = _generate(functions, label)
    cc = compiler()
    key = hashlib.sha256(
        "\0".join([identity, label, ",".join(f.name() for f in functions), str(cc),
                   " ".join(_flags()), str(getattr(ca, "__version__", "")), sys.platform]).encode()
    ).hexdigest()[:32]  # fmt: skip
    path = cache_dir() / f"{label}-{key}.so"
    if path.name in _failed:
        return None
    lib = CompiledLibrary(label, functions, source, path)
    if _intact(path):  # else missing, or damaged, or being written: _build decides, locked
        lib.from_cache = lib._checked = True
        lib._finish(True)
        if lib.ready():
            log.debug("compiled %s loaded from %s", label, path)
            with _lock:
                _stats["loaded"] += 1
            return lib
        lib = CompiledLibrary(label, functions, source, path)
    with _lock:
        _pending.append(lib)
    if mode == "wait":
        t0 = time.perf_counter()
        _build(lib)
        with _lock:
            _stats["waited_s"] += time.perf_counter() - t0
    else:
        _start_worker()
        _queue.put(lib)
    return lib


def _generate(functions: Sequence[Any], label: str) -> str:
    """The C source of ``functions`` (CasADi's code generator, no header)."""
    gen = ca.CodeGenerator(f"{label}.c", {"with_header": False})
    for f in functions:
        gen.add(f)
    return str(gen.dump())


def stats() -> dict[str, float]:
    """What this process did: libraries ``compiled`` (and the ``compile_s`` seconds spent),
    ``loaded`` from the cache, ``failed``, and ``waited_s``: seconds callers were blocked by
    ``"wait"`` compiles (see :func:`waited_seconds`)."""
    with _lock:
        return dict(_stats)


def waited_seconds() -> float:
    """Seconds the callers of :func:`compile_functions` spent blocked by ``"wait"`` compiles
    in this process: time budgets (``InverseOptions.max_time_s``) do not count them, as a
    one-time compile is not the estimate's solving time."""
    with _lock:
        return float(_stats["waited_s"])


def wait_pending(timeout: float | None = None) -> int:
    """Block until every library queued so far is compiled (at most ``timeout`` s in all);
    returns how many are still pending."""
    t_end = None if timeout is None else time.monotonic() + timeout
    while True:
        with _lock:
            pending = list(_pending)
        if not pending:
            return 0
        left = None if t_end is None else max(0.0, t_end - time.monotonic())
        pending[0]._done.wait(left)
        if t_end is not None and time.monotonic() >= t_end:
            with _lock:
                return len(_pending)


def _start_worker() -> None:
    global _worker
    with _lock:
        if _worker is None or not _worker.is_alive():
            _worker = threading.Thread(target=_work, name="ctcr-est-compile", daemon=True)
            _worker.start()


def _work() -> None:
    while True:  # _build ends every library, failed or not: the worker never dies of one
        _build(_queue.get())


def _build(lib: CompiledLibrary) -> None:
    """Compile ``lib`` into the cache (under a lock file, so that processes sharing the cache
    compile it once), unless another process already did."""
    path = lib.path
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock_file = open(path.with_suffix(".lock"), "a+")  # closed by the with below
    except OSError as err:  # no usable cache folder: say so once, compile nothing more
        with _lock:
            _stats["failed"] += 1
            first = str(path.parent) not in _unusable
            _unusable.add(str(path.parent))
        if first:
            log.warning("compiled-library cache %s is not writable (%s): the NLPs run "
                        "uncompiled (set $CTCR_EST_CACHE_DIR)", path.parent, err)  # fmt: skip
        lib._finish(False)
        return
    try:
        with lock_file:
            _lock_file(lock_file)
            if not _intact(path):
                t0 = time.perf_counter()
                _run_compiler(lib, path)
                lib.compile_s = time.perf_counter() - t0
                _prune(path.parent, keep=path)
                with _lock:
                    _stats["compiled"] += 1
                    _stats["compile_s"] += lib.compile_s
                log.debug("compiled %s in %.1f s -> %s", lib.label, lib.compile_s, path)
    except Exception as err:  # the compiler, its flags, the code generator: the NLP uncompiled
        if _exiting.is_set():  # stopped at exit: nothing to tell
            lib._finish(False)
            return
        stderr = getattr(err, "stderr", None)
        text = stderr.decode(errors="replace") if isinstance(stderr, bytes) else str(err)
        with _lock:
            _failed.add(path.name)
            _stats["failed"] += 1
            first = not _broken
            _broken.add(path.name)
        if first:  # one warning: a broken compiler or bad flags fail every library alike
            log.warning("compiling %s failed, so compiling is off for this process (the NLPs "
                        "run uncompiled): %s", lib.label,
                        text.strip().splitlines()[-1] if text.strip() else err)  # fmt: skip
        lib._finish(False)
        return
    lib._finish(True)


def _run_compiler(lib: CompiledLibrary, path: Path) -> None:
    cc = compiler()
    if cc is None:
        raise OSError("no C compiler")
    source = lib._source if lib._source is not None else _generate(lib._reference, lib.label)
    with tempfile.TemporaryDirectory(prefix="ctcr-est-cc-") as tmp:
        src = Path(tmp) / f"{lib.label}.c"
        src.write_text(source)
        out = path.parent / f".{path.name}.{os.getpid()}.tmp"
        cmd = [cc, *_flags(), "-shared", "-fPIC", str(src), "-o", str(out), "-lm"]
        nice = shutil.which("nice")
        if nice:  # below the estimates it makes faster
            cmd = [nice, "-n", "10", *cmd]
        # its own process group: stopping it stops the compiler proper (cc1) as well
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                start_new_session=True)  # fmt: skip
        _running[id(lib)] = (proc, out, tmp)
        try:
            _, err = proc.communicate(timeout=COMPILE_TIMEOUT_S)
        except BaseException:  # too long, or Ctrl-C in a "wait" compile: stop the compiler too
            _kill(proc)
            proc.communicate()
            _remove(out)
            raise
        finally:
            _running.pop(id(lib), None)
        if proc.returncode != 0:
            _remove(out)
            raise subprocess.CalledProcessError(proc.returncode, cmd, stderr=err)
        digest_tmp = path.parent / f".{path.name}.{os.getpid()}.sha256.tmp"
        digest_tmp.write_text(_digest(out))
        os.replace(out, path)
        os.replace(digest_tmp, _digest_path(path))


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _digest_path(path: Path) -> Path:
    return path.with_suffix(".sha256")


def _intact(path: Path) -> bool:
    """True when ``path`` is the whole library its compile wrote (SHA-256 of its bytes equal to
    the digest written next to it)."""
    try:
        return _digest_path(path).read_text().strip() == _digest(path)
    except OSError:
        return False


def _prune(folder: Path, keep: Path) -> None:
    """Delete the least recently used libraries (and their digests and lock files) until the
    cache holds at most ``$CTCR_EST_CACHE_MAX_MB`` (default :data:`CACHE_MAX_MB`); never
    ``keep``. A library another process has loaded stays loaded (Linux keeps a deleted file's
    pages until it is unmapped); that process compiles it again only if it builds the NLP anew.
    """
    text = os.environ.get("CTCR_EST_CACHE_MAX_MB", str(CACHE_MAX_MB))
    try:
        limit_mb = float(text)
    except ValueError:
        limit_mb = float("nan")
    if not (math.isfinite(limit_mb) and limit_mb >= 0):
        if text not in _warned_mode:
            _warned_mode.add(text)
            log.warning("CTCR_EST_CACHE_MAX_MB=%r is not a size >= 0 in MB: %g MB is kept",
                        text, CACHE_MAX_MB)  # fmt: skip
        limit_mb = CACHE_MAX_MB
    limit = limit_mb * 2**20
    try:
        stats = [(p.stat(), p) for p in folder.glob("*.so")]
    except OSError:
        return
    libs = [(st.st_mtime, st.st_size, p) for st, p in stats]
    total = sum(size for _, size, _ in libs)
    for _, size, lib_path in sorted(libs, key=lambda t: t[0]):
        if total <= limit:
            break
        if lib_path == keep:
            continue
        for p in (lib_path, _digest_path(lib_path), lib_path.with_suffix(".lock")):
            _remove(p)
        total -= size
        log.debug("compiled-library cache over %.0f MB: removed %s", limit / 2**20, lib_path)


def _lock_file(handle: Any) -> None:
    try:
        import fcntl
    except ImportError:  # Windows: no lock between processes (their renames stay atomic)
        return
    fcntl.flock(handle.fileno(), fcntl.LOCK_EX)


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def _after_fork_in_child() -> None:
    """A forked process (e.g. a Dask worker) has none of its parent's threads: fresh locks and
    queue, no compiles of its own to stop, and the libraries the parent was still compiling
    given up here (their NLPs run uncompiled in this process; new ones compile as usual)."""
    global _lock, _queue, _worker
    _lock = threading.Lock()
    _queue = queue.Queue()
    _worker = None
    _running.clear()
    for lib in _pending:
        lib._ok = False
        lib._done = threading.Event()
        lib._done.set()
    _pending.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


@atexit.register
def _stop_compiles() -> None:
    """At exit, stop compiles still running (their partial outputs are removed)."""
    _exiting.set()
    for proc, out, tmp in list(_running.values()):
        if proc.poll() is None:
            _kill(proc)
            proc.wait()
        _remove(out)
        shutil.rmtree(tmp, ignore_errors=True)


def _kill(proc: subprocess.Popen[bytes]) -> None:
    """Stop a compiler and its children (its process group)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (OSError, AttributeError):  # the group is gone already, or none (Windows)
        if proc.poll() is None:
            proc.kill()
