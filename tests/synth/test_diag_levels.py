"""``scripts/diag_levels.py`` measures the dense stage against the truth in each level's own frame: on an easy
synthetic pair its figures must show the search holding the truth at every level (a frame off by the tile's shift
or by the level's scale would show the answers pixels away from it)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

from stereo.synth import SynthSpec, synthesize

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import diag_levels


def test_easy_pair_keeps_the_truth_at_every_level(tmp_path, capsys):
    synthesize(tmp_path / "pair", SynthSpec(terrain="hills", size=256, seed=5))
    assert diag_levels.main([str(tmp_path / "pair")]) == 0
    out = capsys.readouterr().out
    levels = re.findall(r"level (\d) \d+x\d+ r\d+: pred<=r +([\d.]+)%  <1 px +([\d.]+)%", out)
    assert {int(level) for level, _, _ in levels} >= {0, 1, 2}
    first_searches = {}
    for level, pred, within in levels:
        first_searches.setdefault(int(level), (float(pred), float(within)))
    for level, (pred, within) in first_searches.items():
        assert pred > 95.0 and within > 85.0, (level, pred, within)
    along = float(re.search(r"median error along the lines ([\d.]+) px", out).group(1))
    assert along < 0.1


def test_a_missing_folder_is_one_line_and_status_2(tmp_path, capsys):
    assert diag_levels.main([str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nowhere" in err and "pair folder not found" in err
