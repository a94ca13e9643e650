"""Steps with trigger terms are sampled in chunks from the start (``driver._loop``).

Sampling stops after the chunk where a term is first ``<= 0`` (the earliest crossing is at or
before that sample), plus one sample past it: so every sample up to the low one has its right
neighbour, and another term's discrete local minimum there is tested as it would be with the
whole step sampled (a dip of that term below 0 before the first term's crossing is refined).
"""

from __future__ import annotations

import warnings

import pytest

from safefilter.bench import paper_naive, single_integrator
from safefilter.simulate import driver


@pytest.mark.parametrize(
    "make", [lambda: paper_naive(2.0), lambda: single_integrator(2, 3, t_final=5.0)],
    ids=["paper-naive", "single-integrator-3-barriers"],
)  # fmt: skip
def test_the_low_sample_always_has_a_right_neighbour(monkeypatch, make):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sc = make()
    seen = []
    real = driver.scan_step

    def spy(ths, rows, nb, nt, *rest):
        if nt:
            low = [i for i, r in enumerate(rows) if min(r[nb : nb + nt]) <= 0]
            if low:
                seen.append((low[0], len(ths), ths[-1]))
        return real(ths, rows, nb, nt, *rest)

    monkeypatch.setattr(driver, "scan_step", spy)
    r = sc.run()
    assert r.path == "fast" and r.solves > 20
    assert len(seen) > 20
    for i, S, last in seen:
        # the low sample is the last one only at the step's end (nothing after it)
        assert i < S - 1 or last == 1.0, (i, S, last)
