"""CI's subset of the issue's sweep: 40 random fault-free cases (the full 200: make sweep)."""

import os

from zenform.experiments.sweep.formation import case_config, report, sweep

CI_CASES = range(40)


def test_cases_are_drawn_within_the_issue_ranges():
    for i in range(200):
        c = case_config(i)
        p = c.params
        assert 2 <= c.swarm.n <= 40
        lo, hi = c.swarm.K0
        assert 1 <= lo <= hi <= c.swarm.n
        assert 1.5 * max(p.s1, p.s2) <= p.r <= 5.0 * max(p.s1, p.s2)
    assert any(case_config(i).params.s1 != case_config(i).params.s2 for i in range(20))
    assert any(case_config(i).swarm.K0[0] != case_config(i).swarm.K0[1] for i in range(20))
    assert case_config(7) == case_config(7)


def test_subset_forms_in_at_least_99_percent_of_connected_cases(capsys):
    results = sweep(CI_CASES, jobs=min(2, os.cpu_count() or 1))
    figures = report(results)
    out = capsys.readouterr().out
    assert len(results) == len(CI_CASES)
    assert figures["connected"] >= 30, out  # the subset must mostly satisfy Assumption 2.1
    assert figures["rate"] >= 0.99, out
    assert figures["other_failures"] == 0, out
    for r in results:
        if r.formed:
            assert r.K is not None and all(x == r.K for x in r.rows[:-1]), r
            assert sum(r.rows) == r.n
