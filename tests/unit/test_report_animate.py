"""``swarm-gs report --animate``: trajectories.gif of a recorded run (the tower run kept in
tests/data), its frame timing at the chosen speed-up and its bounds."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from groundstation.cli import main
from groundstation.report import AnimationOptions, load_run, render_animation
from onboard.errors import ConfigError

pytestmark = pytest.mark.unit

RUN = Path(__file__).resolve().parents[1] / "data" / "gs_tower_lockstep"


def test_frame_times_keep_the_speedup_within_the_frame_budget() -> None:
    times, fps = AnimationOptions(speedup=4.0, fps=10.0).frame_times(20.0)
    assert len(times) == 51 and fps == pytest.approx(10.0)  # 5 s shown at 10 fps
    assert times[0] == 0.0 and times[-1] == 20.0
    times, fps = AnimationOptions(speedup=2.0, fps=10.0, max_frames=21).frame_times(20.0)
    assert len(times) == 21 and fps == pytest.approx(2.0)  # fewer frames, same 2x
    assert np.diff(times)[0] / (1.0 / fps) == pytest.approx(2.0)
    with pytest.raises(ConfigError, match="animation speedup = 0: expected a factor > 0"):
        AnimationOptions(speedup=0)


def test_animation_of_a_recorded_run(tmp_path) -> None:
    data = load_run(RUN)
    gif = render_animation(data, AnimationOptions(speedup=8.0, fps=4.0, max_frames=12, dpi=40,
                                                  hold_s=0.0, out=tmp_path / "t.gif"))
    with Image.open(gif) as im:
        assert im.n_frames == 12
        assert im.size[0] == 8 * 40
        durations = []
        for k in range(im.n_frames):
            im.seek(k)
            durations.append(im.info["duration"])
            if k == 6:  # mid-flight: coloured vehicles and plans, not only the grey map
                rgb = np.asarray(im.convert("RGB"), dtype=int)
                assert (np.ptp(rgb, axis=2) > 60).sum() > 50
    # 21.8 s simulated at 8x in 11 intervals: about 0.25 s a frame (GIF times in 10 ms steps)
    assert all(abs(d - 1000 * 21.8 / 8 / 11) <= 10 for d in durations[:-1])
    assert gif.stat().st_size < 500_000


def test_report_cli_writes_png_and_gif(tmp_path, capsys) -> None:
    run = tmp_path / "run"
    shutil.copytree(RUN, run)
    assert main(["report", str(run), "--animate", "--speedup", "10", "--max-frames", "6",
                 "--snapshots", "1"]) == 0
    out = capsys.readouterr().out
    assert (run / "trajectories.png").exists() and (run / "trajectories.gif").exists()
    assert f"wrote {run / 'trajectories.gif'} (10x" in out
