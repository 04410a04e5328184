"""scripts/sne_study_table.py picks the mean-of-seeds rows and the named classes of the report's CSVs."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

from sne_study_table import study_rows

_OVERALL = (
    (
        "k,agents,seed,seeds,protocol,metric,scenarios,sne,sne_low,sne_high,random,random_low,random_high,"
        "diff,diff_low,diff_high,diff_significant\n"
    )
    + """100,log,0,1,full-episode,AR[95:75],640,40,35,45,30,25,35,10.0,1.0,19.0,true
100,log,,2,full-episode,AR[95:75],640,38,,,34,,,4.26,-0.5,9.0,false
"""
)
_BY_CLASS = """k,agents,seeds,metric,by,class,scenarios,sne,random,diff,diff_low,diff_high,diff_significant
100,log,2,AR[95:75],intention,class mean,640,30,28,2.0,0.5,3.5,true
100,log,2,AR[95:75],intention,u_turn_left,96,8,7,-1.04,-3.0,1.0,false
"""


def test_rows_hold_the_mean_of_seeds_the_class_mean_and_each_named_class(tmp_path):
    (tmp_path / "sne-vs-random-il.csv").write_text(_OVERALL)
    (tmp_path / "sne-vs-random-il-by-class.csv").write_text(_BY_CLASS)
    (row,) = study_rows(tmp_path, ["u_turn_left", "roundabout"])  # no PPO CSVs: IL alone
    assert row == ("| IL | 100 | log | +4.3 [-0.5, +9.0] | +2.0 [+0.5, +3.5]* | -1.0 [-3.0, +1.0] | — |")
