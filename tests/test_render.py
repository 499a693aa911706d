"""Race videos: a 20-step random race rendered to MP4 and GIF, every racer in view."""

from __future__ import annotations

import imageio.v3 as iio
import jax
import numpy as np
import pytest
from PIL import Image

from mjx_race import render
from sweeps import render as sweeps_render

pytestmark = pytest.mark.xdist_group("MultiHopper")  # the Hopper 3-racer world of test_env_tasks
WIDTH, HEIGHT, STEPS = 160, 120, 20


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # reading the MP4 starts ffmpeg
def test_a_random_race_renders_to_mp4_and_gif(get_compiled, tmp_path):
    env = get_compiled("MultiHopper", 3).env
    traj = render.rollout(env, jax.random.PRNGKey(0), STEPS)
    assert traj.qpos.shape[1:] == (3, env.nq) and 2 <= len(traj.qpos) <= STEPS
    out = [str(tmp_path / "race.mp4"), str(tmp_path / "race.gif")]
    info = render.render_trajectory(traj, env.task, out, WIDTH, HEIGHT, "test")
    assert info["num_racers"] == 3
    video = iio.imread(out[0])
    assert video.shape == (info["frames"], HEIGHT, WIDTH, 3)
    assert video.reshape(len(video), -1).std(axis=1).min() > 10.0, "a blank frame"
    with Image.open(out[1]) as gif:
        assert gif.n_frames == info["frames"] and gif.size == (WIDTH, HEIGHT)
    assert not list(tmp_path.glob("*.tmp*")), "temporary files left behind"

    renderer = render.RaceRenderer(env.task, 3, WIDTH, HEIGHT)
    try:
        seen = set(np.unique(renderer.segmentation(traj.qpos[0]))) - {-1}
    finally:
        renderer.close()
    assert seen == {0, 1, 2}, "every racer in view, and no more"


def test_render_errors_name_the_bad_value():
    with pytest.raises(ValueError, match="even"):
        render.RaceRenderer(render.env_lib.make("MultiHopper", 1).task, 1, 161, 120)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        render.render_race(steps=0)
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        sweeps_render.render_cell("/nonexistent/run")
    with pytest.raises(SystemExit, match="python -m sweeps.render: no complete checkpoint"):
        sweeps_render.main(["/nonexistent/run"])


def test_a_gifs_frames_share_one_palette_that_keeps_the_racers_colours():
    rng = np.random.default_rng(0)
    lanes = [tuple(int(255 * c) for c in rgba[:3]) for rgba in render.LANE_COLORS]  # the legend's
    frames = []
    for i in range(7):  # noise that changes from frame to frame, a legend swatch of each racer
        pixels = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
        for k, colour in enumerate(lanes):
            pixels[2 * k : 2 * k + 2, :2] = colour if i % 2 else lanes[-1 - k]
        frames.append(Image.fromarray(pixels))
    quantized = render._quantized(frames)
    palettes = {tuple(f.getpalette()) for f in quantized}
    assert len(palettes) == 1 and len(next(iter(palettes))) <= 3 * render.GIF_COLORS
    for i, frame in enumerate(quantized):
        rgb = np.asarray(frame.convert("RGB"))
        for k, colour in enumerate(lanes):  # exact, as the legend drew it, in every frame
            assert tuple(rgb[2 * k, 0]) == (colour if i % 2 else lanes[-1 - k])
