"""The compiled study kernels' plain-Python support (no numba here): where numba caches them, and how
long their first call took (study/kernel.py re-exports these names)."""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import time
from pathlib import Path

log = logging.getLogger("claddaemon.study.kernel")


def _cache_dir_fallback(module_dir: Path | None = None) -> None:
    """Make numba's cache=True work from a read-only install (e.g. a system site-packages).

    numba writes beside the module when __pycache__ there is writable; otherwise we point
    NUMBA_CACHE_DIR at a per-user directory (XDG cache, else the temp directory).
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = module_dir or Path(__file__).resolve().parent
    pyc = here / "__pycache__"
    try:
        pyc.mkdir(exist_ok=True)
        with tempfile.TemporaryFile(dir=pyc):
            pass
        return
    except OSError:
        pass
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    for cand in (base / "claddaemon" / "numba", Path(tempfile.gettempdir()) / f"claddaemon-numba-{os.getuid()}"):
        try:
            cand.mkdir(parents=True, exist_ok=True, mode=0o700)
            os.environ["NUMBA_CACHE_DIR"] = str(cand)
            return
        except OSError:
            continue


#: the modules whose cached kernels inline each other's functions (numba keys a cached function on its
#: own file only: a change to a shared law in kernel_laws.py would otherwise leave kernel.py's and
#: kernel_surface.py's cached kernels stale); kernel_check.py is not cached
KERNEL_MODULES = ("kernel", "kernel_laws", "kernel_metrics", "kernel_surface", "kernel_bench", "kernel_bind")
DIGEST_FILE = "claddaemon-kernels.sha256"


def kernel_digest(module_dir: Path, modules=KERNEL_MODULES) -> str:
    """sha256 (hex) of the kernel modules' sources, names and bytes, in the order of `modules`."""
    h = hashlib.sha256()
    for m in modules:
        h.update(m.encode() + b"\0" + (module_dir / f"{m}.py").read_bytes() + b"\0")
    return h.hexdigest()


def numba_cache_dirs(module_dir: Path) -> list[Path]:
    """Where numba caches these modules' kernels: with NUMBA_CACHE_DIR its subdirectory for this folder
    (numba's user-provided locator, numba.core.caching: '<folder name>_<sha1 of the folder's path>'),
    else __pycache__ beside them (its in-tree locator; _cache_dir_fallback sets NUMBA_CACHE_DIR when
    that is not writable)."""
    base = os.environ.get("NUMBA_CACHE_DIR")
    if not base:
        return [module_dir / "__pycache__"]
    sub = os.path.abspath(module_dir)
    return [Path(base) / "_".join([os.path.split(sub)[-1], hashlib.sha1(sub.encode()).hexdigest()])]


def drop_stale_kernels(module_dir: Path | None = None, modules=KERNEL_MODULES) -> list[Path]:
    """Remove the numba cache files (<module>.*.nbi, .nbc) of `modules` in each cache directory whose
    stored digest (DIGEST_FILE) differs from kernel_digest; then store the digest there.  Call it before
    the kernels' first call (kernel.py does, on import).  Returns the files removed.  A directory that
    cannot be written is left as it is (numba then does not cache there either)."""
    here = module_dir or Path(__file__).resolve().parent
    digest = kernel_digest(here, modules)
    removed: list[Path] = []
    for d in numba_cache_dirs(here):
        stamp = d / DIGEST_FILE
        try:
            if stamp.read_text().strip() == digest:
                continue
        except OSError:  # no stamp yet (a new cache) or unreadable: treated as stale
            pass
        try:
            d.mkdir(parents=True, exist_ok=True)  # (numba compiles into it next: it then holds these sources')
            for m in modules:
                for f in [*d.glob(f"{m}.*.nbi"), *d.glob(f"{m}.*.nbc")]:
                    f.unlink(missing_ok=True)
                    removed.append(f)
            tmp = d / f"{DIGEST_FILE}.{os.getpid()}"
            tmp.write_text(digest + "\n")
            os.replace(tmp, stamp)
        except OSError as exc:
            log.info("numba cache %s: not writable, stale kernels not dropped (%s)", d, exc)
    if removed:
        log.info("numba cache: kernel sources changed, %d stale cache files removed", len(removed))
    return removed


_PREPARED: list[bool] = []


def prepare_cache() -> None:
    """Once per process, before numba is imported by the kernel modules: _cache_dir_fallback, then
    drop_stale_kernels (kernel.py and kernel_laws.py call it on import)."""
    if not _PREPARED:
        _PREPARED.append(True)
        _cache_dir_fallback()
        drop_stale_kernels()


_COMPILE: dict[str, tuple[float, bool]] = {}


def timed_call(name: str, fn, *args) -> None:
    """Call a kernel; the first call per process records its time (compile or cache load)."""
    if name in _COMPILE or not hasattr(fn, "stats"):  # (without numba: a plain function)
        fn(*args)
        return
    hits0 = sum(fn.stats.cache_hits.values())
    t0 = time.perf_counter()
    fn(*args)
    el = time.perf_counter() - t0
    cached = sum(fn.stats.cache_hits.values()) > hits0
    _COMPILE[name] = (el, cached)
    log.info("numba %s: first call %.2f s (%s)", name, el, "loaded from cache" if cached else "compiled")


def compile_report() -> str:
    """One line on the first calls of the kernels in this process ('' if none ran)."""
    if not _COMPILE:
        return ""
    parts = [f"{k} {t:.2f} s ({'cache' if c else 'compiled'})" for k, (t, c) in _COMPILE.items()]
    where = os.environ.get("NUMBA_CACHE_DIR") or "__pycache__ beside claddaemon/study/kernel.py"
    return "numba kernel first call (incl. compile or cache load, cache in " + where + "): " + ", ".join(parts)
