import numpy as np
import pytest

from tvfdit.eval.metrics import _z, mean_jerk, seam_jump, stage_distribution, wilson_interval
from tvfdit.eval.plots import plot_ee_paths, plot_joint_trajectories


def test_wilson_by_hand():
    # 8/10 at 95%: z = 1.95996, centre (0.8 + z^2/20) / (1 + z^2/10), half width as below
    z = 1.959964
    p, n = 0.8, 10
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(centre - half, abs=1e-6) and hi == pytest.approx(centre + half, abs=1e-6)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson_interval(0, 20)[0] == 0.0 and 0 < wilson_interval(0, 20)[1] < 0.2
    assert _z(0.95) == pytest.approx(1.959964, abs=1e-5)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_stage_distribution():
    assert stage_distribution([0, 4, 4, 2]) == {0: 1, 1: 0, 2: 1, 3: 0, 4: 2}
    with pytest.raises(ValueError, match="outside"):
        stage_distribution([5])


def test_plots_are_written(tmp_path):
    rng = np.random.default_rng(0)
    eps = [rng.normal(size=(50, 14)) for _ in range(3)]
    p = plot_joint_trajectories(eps, tmp_path / "joints.png", success=[True, False, True])
    q = plot_ee_paths(
        [{"left": rng.normal(size=(50, 3)), "right": rng.normal(size=(50, 3))}], tmp_path / "ee.png"
    )
    assert p.stat().st_size > 10_000 and q.stat().st_size > 10_000
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_seam_jump_and_jerk_by_hand():

    cmd = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.5], [0.2, 0.4], [0.9, 0.4]])
    stamps = np.array([-1, 0, 0, 2, 2])
    # switches at ticks 3 (0 -> 2); tick 1 follows a hold and does not count
    assert seam_jump(cmd, stamps) == pytest.approx(0.1)  # |0.4 - 0.5|
    assert seam_jump(cmd, np.zeros(5, int)) == 0.0
    # third differences: joint 0: [0,.1,.2,.2,.9] -> d1 [.1,.1,0,.7] -> d2 [0,-.1,.7] -> d3 [-.1,.8]
    # joint 1: [0,0,.5,.4,.4] -> d1 [0,.5,-.1,0] -> d2 [.5,-.6,.1] -> d3 [-1.1,.7]
    assert mean_jerk(cmd) == pytest.approx((0.1 + 0.8 + 1.1 + 0.7) / 4)
    assert mean_jerk(cmd[:3]) == 0.0
