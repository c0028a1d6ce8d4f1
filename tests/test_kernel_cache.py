"""Stale numba caches are dropped when the sources their kernels depend on change
(engine/kernel_cache.py), and kept while they do not."""
from engine.kernel_cache import STAMP, drop_stale_caches


def _package(tmp_path):
    package = tmp_path / "pkg"
    (package / "sub" / "__pycache__").mkdir(parents=True)
    (package / "__pycache__").mkdir()
    (package / "kernels.py").write_text("X = 1\n")
    (package / "sub" / "more.py").write_text("Y = 2\n")
    return package


def _caches(package):
    for name in ("__pycache__/kernels.f-1.py311.nbi", "__pycache__/kernels.f-1.py311.1.nbc",
                 "sub/__pycache__/more.g-3.py311.nbi"):
        (package / name).write_bytes(b"cache")
    (package / "__pycache__" / "kernels.cpython-311.pyc").write_bytes(b"bytecode")


def _left(package):
    return sorted(p.name for p in package.rglob("*") if p.suffix in (".nbi", ".nbc", ".pyc"))


def test_caches_of_unknown_sources_go_and_the_stamp_keeps_the_next_ones(tmp_path):
    package = _package(tmp_path)
    _caches(package)
    # No stamp: nothing says which sources the caches came from.
    assert drop_stale_caches(package, [package]) == 3
    assert _left(package) == ["kernels.cpython-311.pyc"]
    assert (package / "__pycache__" / STAMP).exists()
    _caches(package)
    assert drop_stale_caches(package, [package]) == 0
    assert len(_left(package)) == 4


def test_a_change_in_any_source_a_kernel_depends_on_drops_the_caches(tmp_path):
    package = _package(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    (other / "callee.py").write_text("def f(): pass\n")
    drop_stale_caches(package, [package, other])
    _caches(package)
    assert drop_stale_caches(package, [package, other]) == 0
    # A callee in another package changes: its dependents' caches are stale.
    (other / "callee.py").write_text("def f(): return 1\n")
    assert drop_stale_caches(package, [package, other]) == 3
    _caches(package)
    # So does a new module of the package itself.
    (package / "sub" / "new.py").write_text("Z = 3\n")
    assert drop_stale_caches(package, [package, other]) == 3
