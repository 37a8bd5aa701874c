"""A tiny version of the fuzz benchmark (benchmarks/fuzz.py): one round of every malformed kind against the real
node, interleaved with good frames."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))


def test_one_fuzz_round_loses_no_good_frame_and_names_every_reason(ros_env):
    import fuzz

    res = fuzz.run(rounds=1)
    assert res["good_frames_estimated"] == res["good_frames_sent"] == len(fuzz.KINDS) + 1 and res["hangs"] == 0
    bad = {k: v for k, v in res["by_kind"].items() if not v["ok"]}
    assert not bad, bad
    assert res["kinds"] >= 15 and res["passed"]
