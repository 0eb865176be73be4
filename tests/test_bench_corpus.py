"""The corpus bench's table: designs on the spec's box are counted, fallback designs are not."""

from __future__ import annotations

from ismpc_gen.bench import corpus


def _rec(name, designed, scale, reason=""):
    return {"name": name, "designed": designed, "box_scale": scale, "slabs": 7 if scale else None,
            "bounds_s": 1.0, "design_s": 2.0, "attempts": 3,
            "eps_margin": 1.5 if scale else None,
            "certified_extent": {"x": 0.1} if scale else None, "implemented": None,
            "reason": reason}


def test_table_counts_only_designs_on_the_spec_box():
    fb = ("the spec's box: no certified design (closest miss tolerates 9.77% of its eps); "
          "designed by the region fallback on the box scaled by 0.125")
    failed = ("Theorem 2 (eq. lmi2, form paper) has no certified solution on 7 slabs after 9 "
              "attempts: no certified ISMPC. The closest miss tolerates 0.1% of its eps "
              "(certified; ...). Binding: slab 3, where eps_g dominates the error bound.")
    recs = [_rec("a", True, 1.0), _rec("b", False, 0.125, fb), _rec("c", False, None, failed)]
    text = corpus.table(recs)
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip()
            for line in text.splitlines() if line.startswith("| ") and "plant" not in line}
    assert rows == {"a": "yes", "b": "on the box x0.125", "c": "no"}
    counts = [line for line in text.splitlines() if line and not line.startswith("|")]
    assert counts[0].startswith("1 of 3 designed")
    assert counts[0].endswith("with default options; 1 more only on a scaled box, by the "
                              "region fallback (b x0.125).")
    # the implemented loop at the spec's own sample time is counted apart
    assert counts[1].startswith("0 of 3 also certified for the implemented loop")
    held = _rec("d", True, 1.0)
    held["implemented"] = {"holds": True, "sample_time": 0.01, "max_sample_time": 0.02,
                           "rounding": "single"}
    text = corpus.table([held])
    assert "| yes, single (dt 0.01 s, max 0.02 s) |" in text
    assert "1 of 1 also certified for the implemented loop" in text
    # a design whose own interval proof did not close is not counted
    bad = dict(_rec("e", False, 1.0), verdict="not certified")
    assert "| e | not certified |" in corpus.table([bad])
    assert corpus.short_reason(fb) == ("spec's box: closest miss tolerates 9.77% of its eps; "
                                       "fallback designed on the box x0.125")
    assert corpus.short_reason(failed).startswith("7 slabs: closest miss tolerates 0.1% of its")


def test_table_names_a_young_weight_other_than_the_printed_one():
    a, b = _rec("a", True, 1.0), _rec("b", True, 1.0)
    a["young_weight"], b["young_weight"] = 1.0, 32.0
    text = corpus.table([a, b])
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip()
            for line in text.splitlines() if line.startswith("| ") and "plant" not in line}
    assert rows == {"a": "yes", "b": "yes (mu = 32)"}
    assert ("2 of 2 designed as certified ISMPC (paper form, certified eps) on the spec's box "
            "with default options (1 of them at a Young weight mu other than the printed 1: b)"
            ) in text


def test_budget_line_names_the_plants_over_issue_26s_budgets():
    a, b, c = _rec("a", True, 1.0), _rec("b", False, 0.125), _rec("c", False, None)
    a["report_s"], b["report_s"] = 12.0, 31.5
    b["design_s"] = 119.5                      # 1 + 119.5 > 120: over
    line = corpus.budget_line([a, b, c])
    assert line == ("Bounds + design within 120 s: 2 of 3 (over: b 120.5 s); report within 30 s: "
                    "1 of 2 designs (over: b 31.5 s).")
    assert line in corpus.table([a, b, c])
    assert "| a | yes | 7 | 1.0 | 2.0 | 12.0 | 3 |" in corpus.table([a])
