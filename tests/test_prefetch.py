"""agents.prefetch and agents.jit.njit_borrowing: what the fast kernels' memory tricks do."""

from __future__ import annotations

import numpy as np
import pytest
from numba import errors, njit

from zenform.agents.jit import njit_borrowing
from zenform.agents.prefetch import prefetch


@njit
def _sum_prefetched(a: np.ndarray, rows: np.ndarray) -> float:
    for q in range(rows.shape[0]):
        prefetch(a, (rows[q], 0))
    total = 0.0
    for q in range(rows.shape[0]):
        total += a[rows[q], 1]
    return total


def test_prefetch_emits_the_instruction_and_changes_no_value() -> None:
    rng = np.random.default_rng(3)
    a = rng.random((4096, 3))
    rows = rng.integers(0, 4096, 64)
    assert _sum_prefetched(a, rows) == a[rows, 1].sum()
    (asm,) = _sum_prefetched.inspect_asm().values()
    assert "prefetcht0" in asm


def test_prefetch_takes_one_index_per_axis() -> None:
    @njit
    def wrong(a: np.ndarray) -> None:
        prefetch(a, 0)

    with pytest.raises(errors.TypingError):
        wrong(np.zeros((4, 4)))


def _put(table: np.ndarray, counts: np.ndarray, row: int, x: float) -> bool:
    """A table put with two exits, each array last used on one of them."""
    if x < 0.0:
        counts[0] += 1
        return False
    table[row, 1] = x
    return True


def test_a_borrowing_helper_counts_no_references() -> None:
    borrowing, counted = njit_borrowing()(_put), njit(_put)
    table, counts = np.zeros((4, 2)), np.zeros(1, dtype=np.int64)
    for f in (borrowing, counted):
        assert f(table, counts, 1, 2.0) and not f(table, counts, 2, -1.0)
    assert table[:, 1].tolist() == [0.0, 2.0, 0.0, 0.0] and counts[0] == 2
    (plain,) = borrowing.inspect_llvm().values()
    (numba_default,) = counted.inspect_llvm().values()
    body = plain.split("define ")[1]  # the helper's own function, before its wrappers
    assert "NRT_incref" not in body and "NRT_decref" not in body
    assert "NRT_incref" in numba_default.split("define ")[1]  # what numba would leave


def test_a_borrowing_helper_may_not_allocate() -> None:
    @njit_borrowing()
    def allocating(n: int) -> np.ndarray:
        return np.zeros(n)

    with pytest.raises(errors.NumbaError):
        allocating(3)
