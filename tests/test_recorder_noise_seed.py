"""``recorder.record(noise_seed=...)``: a second realisation of the same runs (the
validation's reality replicate, docs/learned.md)."""
import numpy as np

from gprobot import runlog
from gprobot.gap import recorder


def test_a_noise_seed_keeps_the_start_poses_and_redraws_the_noise(tmp_path):
    kw = dict(seed=4, time_limit_s=5.0)
    a = recorder.record(["(IFLTE FR FL TL TR)"], "noise:sigma_m=0.02,rel=0", 2, tmp_path / "a", **kw)
    b = recorder.record(["(IFLTE FR FL TL TR)"], "noise:sigma_m=0.02,rel=0", 2, tmp_path / "b", noise_seed=5, **kw)
    c = recorder.record(["(IFLTE FR FL TL TR)"], "noise:sigma_m=0.02,rel=0", 2, tmp_path / "c", **kw)
    for pa, pb, pc in zip(a, b, c):
        la, lb, lc = (runlog.read_runlog(p) for p in (pa, pb, pc))
        assert np.array_equal(la.start_pose, lb.start_pose)
        assert not np.array_equal(la.sonar, lb.sonar) and not np.array_equal(la.tracker, lb.tracker)
        assert np.array_equal(la.sonar, lc.sonar)          # without it: the same draws as before
