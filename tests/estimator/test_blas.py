import numpy  # noqa: F401  (loads BLAS, as every caller of limited_blas has)
from threadpoolctl import threadpool_info

from estimator.blas import limited_blas


def blas_threads() -> set[int]:
    return {lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}


def test_the_limit_holds_inside_and_is_undone_after():
    before = blas_threads()
    assert before, "no BLAS library found: the test would check nothing"
    with limited_blas(1):
        assert blas_threads() == {1}
    assert blas_threads() == before
    with limited_blas(None):  # None leaves the libraries' own setting
        assert blas_threads() == before
