"""study/kernel_support.drop_stale_kernels: numba keys a cached kernel on its own file only, so a change
to a shared law (study/kernel_laws.py, inlined into kernel.py's and kernel_surface.py's kernels) would
leave their cached kernels stale.  The guard keeps a digest of all the kernel modules' sources in each
numba cache directory and drops those modules' cache files when it differs.  Nothing in the repository
is edited: the sources are copied to tmp_path, or NUMBA_CACHE_DIR points at tmp_path.  With a real
compile: tests/test_study_kernel.py::test_the_kernel_cache_is_written_where_numba_cache_dir_says (slow)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from claddaemon.study import kernel_support as ks

STUDY = Path(ks.__file__).resolve().parent


def _cache_files(d: Path) -> None:
    d.mkdir(parents=True, exist_ok=True)
    for name in ("kernel.pid_kernel-233.py311.nbi", "kernel.pid_kernel-233.py311.1.nbc",
                 "kernel_surface.lqg_surface_kernel-300.py311.nbi", "kernel_laws.pid_law-40.py311.nbi"):
        (d / name).write_bytes(b"x")


def _others(d: Path) -> None:  # not the kernels': must survive
    (d / "bench_kernel._band-59.py311.nbi").write_bytes(b"x")
    (d / "engine.cpython-311.pyc").write_bytes(b"x")


def _kernels_left(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.startswith("kernel") and p.suffix in (".nbi", ".nbc"))


def test_the_kernel_modules_are_the_cached_ones_that_inline_each_other():
    for m in ks.KERNEL_MODULES:
        assert (STUDY / f"{m}.py").is_file()
    for m in ("kernel", "kernel_surface"):
        assert "kernel_laws import" in (STUDY / f"{m}.py").read_text()
    assert "cache=True" in (STUDY / "kernel_laws.py").read_text()


def test_every_kernel_module_is_in_the_digest():
    """A study/kernel_*.py whose code the cached loops compile in (njit functions, numba overloads) is one of
    KERNEL_MODULES; kernel_support (plain Python) and kernel_check (not cached, tests only) are not."""
    found = {p.stem for p in STUDY.glob("kernel*.py")} - {"kernel_support", "kernel_check"}
    assert found == set(ks.KERNEL_MODULES)
    for m in found:
        text = (STUDY / f"{m}.py").read_text()
        assert "njit(" in text or "@overload(" in text, m


def test_a_changed_law_drops_the_stale_cache_beside_the_sources(tmp_path, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    src = tmp_path / "study"
    src.mkdir()
    for m in ks.KERNEL_MODULES:
        shutil.copy(STUDY / f"{m}.py", src / f"{m}.py")
    pyc = src / "__pycache__"
    assert ks.drop_stale_kernels(src) == []  # before numba made the directory: the digest is stored
    assert (pyc / ks.DIGEST_FILE).read_text().strip() == ks.kernel_digest(src)
    (pyc / ks.DIGEST_FILE).unlink()
    _cache_files(pyc)
    _others(pyc)
    assert len(ks.drop_stale_kernels(src)) == 4  # no digest yet: of unknown sources, dropped
    assert _kernels_left(pyc) == []
    assert (pyc / ks.DIGEST_FILE).read_text().strip() == ks.kernel_digest(src)
    _cache_files(pyc)  # numba writes the new kernels
    assert ks.drop_stale_kernels(src) == []  # same sources: the cache is kept
    assert len(_kernels_left(pyc)) == 4
    with open(src / "kernel_laws.py", "a") as f:  # a shared law changes, kernel.py does not
        f.write("\n# changed\n")
    assert len(ks.drop_stale_kernels(src)) == 4
    assert _kernels_left(pyc) == []
    assert sorted(p.name for p in pyc.iterdir()) == sorted(["bench_kernel._band-59.py311.nbi",
                                                            "engine.cpython-311.pyc", ks.DIGEST_FILE])


def test_importing_the_kernels_drops_a_stale_numba_cache_dir(tmp_path):
    """A fresh interpreter with NUMBA_CACHE_DIR=tmp_path: a stored digest that is not the sources' (a
    simulated source change) makes `import claddaemon.study.kernel` drop the kernels' cache files."""
    nc = tmp_path / "nc"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(nc))
    code = "from claddaemon.study import kernel_support as ks; print(ks.numba_cache_dirs(ks.Path(ks.__file__).resolve().parent)[-1])"
    where = Path(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                check=True).stdout.strip())
    assert where.parent == nc
    from numba.core.caching import _CacheLocator  # numba's own naming of the folder's cache directory

    assert where.name == _CacheLocator.get_suitable_cache_subpath(str(STUDY / "kernel.py"))
    _cache_files(where)
    (where / ks.DIGEST_FILE).write_text("0" * 64 + "\n")
    r = subprocess.run([sys.executable, "-c", "import claddaemon.study.kernel"], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert _kernels_left(where) == []
    assert (where / ks.DIGEST_FILE).read_text().strip() == ks.kernel_digest(STUDY)
