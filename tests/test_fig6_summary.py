"""``examples/fig6_summary.py``: Fig. 6 across settings, from hand-made fig6.csv files with values
worked out by hand (two seeds: a bootstrap interval of two values runs from the smaller to the
larger, since a quarter of the resamples draw the smaller twice)."""

import pytest
from recipe_modules import load_recipe

summary = load_recipe("fig6_summary")

HEADER = "sequence,method,seed,episode,frames,win,ally_hp_loss,return\n"
# (method, seed): [(episode, win, ally_hp_loss)]
RUNS = {
    ("C3F", 0): [(0, 0.0, 0.9), (200, 0.5, 0.6), (400, 1.0, 0.2)],  # final 1.0, mean after 0 0.75
    ("C3F", 1): [(0, 0.0, 1.0), (200, 0.25, 0.8), (400, 0.5, 0.4)],  # final 0.5, mean 0.375
    ("DCG", 0): [(0, 0.0, 1.0), (200, 0.5, 0.7), (400, 0.5, 0.5)],  # mean 0.5
    ("DCG", 1): [(0, 0.0, 1.0), (200, 0.0, 0.9), (400, 0.5, 0.6)],  # mean 0.25
}


def write(path, runs, sequence="symmetric:x"):
    rows = [
        f"{sequence},{m},{s},{e},0.0,{w},{h},0.0\n" for (m, s), curve in runs.items() for e, w, h in curve
    ]
    path.write_text(HEADER + "".join(rows))
    return path


def test_the_tables_hold_the_hand_computed_statistics(tmp_path):
    table = summary.summary_table(summary.read_curves([write(tmp_path / "a.csv", RUNS)]))
    # final win 0.75 [0.50, 1.00]; mean after 0 (0.75 + 0.375) / 2; final loss (0.2 + 0.4) / 2
    assert "| symmetric:x | C3F | 0,1 | 0.75 [0.50, 1.00] | 0.56 [0.38, 0.75] | 0.30 [0.20, 0.40] |" in table
    assert "| symmetric:x | DCG | 0,1 | 0.50 [0.50, 0.50] | 0.38 [0.25, 0.50] | 0.55 [0.50, 0.60] |" in table
    # C3F - DCG per seed: 0.25 and 0.125; both ahead
    assert "| symmetric:x | 0,1 | 0.19 [0.12, 0.25] | 2 of 2 |" in table


def test_runs_split_over_files_and_repeated_rows_give_one_table(tmp_path):
    whole = summary.summary_table(summary.read_curves([write(tmp_path / "all.csv", RUNS)]))
    c3f = write(tmp_path / "c3f.csv", {k: v for k, v in RUNS.items() if k[0] == "C3F"})
    readback = write(tmp_path / "readback.csv", RUNS)  # a read-back folder repeats every row
    assert summary.summary_table(summary.read_curves([c3f, readback])) == whole


def test_disagreeing_rows_and_mixed_budgets_are_refused(tmp_path):
    first = write(tmp_path / "first.csv", RUNS)
    changed = {**RUNS, ("DCG", 1): [(0, 0.0, 1.0), (200, 0.25, 0.9), (400, 0.5, 0.6)]}
    second = write(tmp_path / "second.csv", changed)
    with pytest.raises(
        ValueError, match=r"DCG seed 1 on symmetric:x at episode 200: .*first.csv but .*second.csv"
    ):
        summary.read_curves([first, second])
    shorter = {**RUNS, ("DCG", 1): RUNS[("DCG", 1)][:2]}
    with pytest.raises(ValueError, match=r"DCG on symmetric:x: seeds end at episodes \[200, 400\]"):
        summary.summary_table(summary.read_curves([write(tmp_path / "short.csv", shorter)]))
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match=r"has no column\(s\) \['sequence', 'method', 'seed', 'episode'"):
        summary.read_curves([tmp_path / "other.csv"])


def test_the_command_line_writes_the_table_and_refuses_a_missing_file(tmp_path, capsys):
    out = tmp_path / "summary.md"
    summary.main([str(write(tmp_path / "a.csv", RUNS)), "--out", str(out)])
    assert out.read_text() == summary.summary_table(summary.read_curves([tmp_path / "a.csv"]))
    with pytest.raises(SystemExit) as exit_info:
        summary.main([str(tmp_path / "absent.csv")])
    assert exit_info.value.code == 2 and "absent.csv" in capsys.readouterr().err
