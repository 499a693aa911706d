"""Race videos: `python -m mjx_race.render [--task T] [--racers N] [--steps 1000] [--out race.mp4]`.

Rolls out a policy (any callable of observations; random actions from the command line) in the
N-racer world, then draws every racer in its lane of one scene (the `shared` layout's model), each robot in its own
colour, the camera following the leader, each racer's rank and distance written in, to MP4 and
GIF. Headless: MuJoCo's EGL backend (a GPU, or Mesa's software EGL on a CPU) unless MUJOCO_GL
names another (`osmesa`, with Debian's libosmesa6); `mjx_race/__init__.py` sets the default
before MuJoCo is imported. A trained cell's race: `python -m sweeps.render CELL` (the layer that
knows checkpoints).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from PIL import Image, ImageDraw, ImageFont

import mjx_race
from mjx_race import env as env_lib
from mjx_race.base import Wrapper
from mjx_race import physics, xla_log
from mjx_race.atomic import atomic_path, temporary_path

LANE_COLORS = (  # RGBA of racer k, chosen apart from the floor's blue-grey and the sky
    (0.90, 0.15, 0.15, 1.0),
    (0.15, 0.75, 0.20, 1.0),
    (0.95, 0.60, 0.05, 1.0),
    (0.70, 0.20, 0.85, 1.0),
    (0.10, 0.80, 0.85, 1.0),
    (0.95, 0.90, 0.15, 1.0),
    (0.55, 0.35, 0.15, 1.0),
    (0.95, 0.45, 0.70, 1.0),
)
MAX_FPS = 50  # frames per second of the video; steps are skipped to play about in real time
CAMERA_ELEVATION = -25.0
CAMERA_AZIMUTH = 60.0  # obliquely across the lanes, so that they spread; +x (the race) to the right
CAMERA_MIN_DISTANCE = 4.0
GIF_WIDTH = 320  # the GIF is a lighter copy for reports
GIF_MAX_FRAMES = 150
GIF_COLORS = 96  # one palette for every frame, undithered: a legend's colour reads the same in each
GIF_PALETTE_FRAMES = 3  # frames, spread over the race, the palette is drawn from
FONT_LINES = 24  # the legend's font is 1/FONT_LINES of the frame's height (at least MIN_FONT px)
MIN_FONT = 10
GL_HELP = (
    "headless rendering needs EGL (Debian: libegl1 and libegl-mesa0, or a GPU driver) or "
    "OSMesa (Debian: libosmesa6, then MUJOCO_GL=osmesa)"
)


def require_gl_backend() -> None:
    """Raises the one-line RuntimeError of a GL backend known missing since `import mjx_race`
    (MUJOCO_GL=osmesa without libOSMesa), before a rollout spends minutes compiling."""
    if mjx_race.GL_BACKEND_ERROR:
        raise RuntimeError(f"{mjx_race.GL_BACKEND_ERROR}; {GL_HELP}")


@dataclasses.dataclass
class Trajectory:
    """A rollout of one world, up to its first end: qpos [T, N, nq], x [T, N], active [T, N]."""

    qpos: np.ndarray
    x: np.ndarray
    active: np.ndarray
    dt: float


def rollout(env: env_lib.RaceEnv | Wrapper, key: jax.Array, steps: int, policy=None) -> Trajectory:
    """`steps` steps from a reset by `key` (cut where the world ends); `policy(obs [N, D]) ->
    action [N, A]` (jittable), or uniform random actions over the control range when None.

    A host loop over the jitted `env.reset` and `env.step` (the programs every user of the env
    compiles, so XLA's persistent cache usually has them) rather than one fused scan.
    """
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    act = jax.jit(policy) if policy is not None else None
    low, high = np.asarray(env.action_low), np.asarray(env.action_high)
    reset_key, action_key = jax.random.split(key)
    rng = np.random.default_rng(np.asarray(jax.random.randint(action_key, (4,), 0, 2**31 - 1)))
    state = reset(reset_key)
    qpos, x, racing = [], [], []
    for _ in range(steps):
        qpos.append(np.asarray(env.physics.view(state.data).qpos))
        x.append(np.asarray(state.x))
        racing.append(np.asarray(state.racing))
        action = act(state.obs) if act else rng.uniform(low, high, (env.num_racers, env.action_size))
        state = step(state, jnp.asarray(action, jnp.float32))
        if bool(state.done):  # the next frame would show a new world
            break
    return Trajectory(np.stack(qpos), np.stack(x), np.stack(racing), env.dt)


def race_scene(task: env_lib.TaskConfig, num_racers: int) -> mujoco.MjModel:
    """The `shared` layout's model of N robots in lanes, racer k painted LANE_COLORS[k]."""
    model = physics.shared_model(task, num_racers)
    for g, lane in enumerate(racer_of_geom(model)):
        if lane >= 0:
            model.geom_matid[g] = -1  # a material would override the colour
            model.geom_rgba[g] = LANE_COLORS[lane % len(LANE_COLORS)]
    return model


def racer_of_geom(model: mujoco.MjModel) -> np.ndarray:
    """[ngeom] the lane of each geom's robot, -1 for the scene's own geoms (floor)."""
    names = (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in model.geom_bodyid)
    return np.array([-1 if (lane := physics.lane_of_body(n)) is None else lane for n in names], int)


class RaceRenderer:
    """Frames of a Trajectory in the race scene; the camera follows the leader."""

    def __init__(self, task: env_lib.TaskConfig, num_racers: int, width: int, height: int):
        if width % 2 or height % 2:
            raise ValueError(f"width and height must be even (H.264), got {width}x{height}")
        self.task, self.num_racers = task, num_racers
        self.model = race_scene(task, num_racers)
        self.data = mujoco.MjData(self.model)
        self.qpos_offset = physics.lane_qpos_offset(self.model, physics.single_model(task), num_racers)
        self.torso = [
            mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"{physics.LANE_PREFIX}{k}/{physics.ROBOT_ROOT_BODY}")
            for k in range(num_racers)
        ]
        self.model.vis.global_.offwidth = max(width, self.model.vis.global_.offwidth)
        self.model.vis.global_.offheight = max(height, self.model.vis.global_.offheight)
        require_gl_backend()
        try:
            self.renderer = mujoco.Renderer(self.model, height, width)
        except Exception as err:  # the backend's own error names its library, not what to install
            raise RuntimeError(
                f"MuJoCo could not open an OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}): {err}; {GL_HELP}"
            ) from err
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.elevation, self.camera.azimuth = CAMERA_ELEVATION, CAMERA_AZIMUTH
        lanes = (num_racers - 1) * task.lane_spacing
        self.camera.distance = max(CAMERA_MIN_DISTANCE, 0.9 * lanes + 3.0)
        self.lane_center = lanes / 2

    def pose(self, qpos: np.ndarray) -> None:
        """Puts racers at qpos [N, nq] (each in its own lane's coordinates)."""
        self.data.qpos[:] = (qpos + self.qpos_offset).reshape(-1)
        mujoco.mj_forward(self.model, self.data)
        leader_x = max(self.data.xpos[b, 0] for b in self.torso)
        self.camera.lookat[:] = [leader_x, self.lane_center, 0.5]

    def frame(self, qpos: np.ndarray) -> np.ndarray:
        """[H, W, 3] uint8 image of the racers at qpos [N, nq]."""
        self.pose(qpos)
        self.renderer.update_scene(self.data, self.camera)
        return self.renderer.render()

    def segmentation(self, qpos: np.ndarray) -> np.ndarray:
        """[H, W] the lane of the robot seen at each pixel, -1 where none is."""
        self.pose(qpos)
        self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(self.data, self.camera)
            seg = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        lanes = racer_of_geom(self.model)
        is_geom = (types == mujoco.mjtObj.mjOBJ_GEOM) & (ids >= 0)
        return np.where(is_geom, lanes[np.clip(ids, 0, len(lanes) - 1)], -1)

    def close(self) -> None:
        self.renderer.close()


def annotate(frame: np.ndarray, x: np.ndarray, start: np.ndarray, active: np.ndarray, title: str):
    """Writes the title and each racer's rank, colour and distance (metres from its start)."""
    size = max(MIN_FONT, frame.shape[0] // FONT_LINES)
    font = ImageFont.load_default(size=size)
    line = size + size // 3
    panel = Image.new("RGBA", (frame.shape[1], frame.shape[0]), (0, 0, 0, 0))
    ImageDraw.Draw(panel).rectangle((0, 0, 18 * size, size + (len(x) + 1) * line), fill=(0, 0, 0, 150))
    image = Image.alpha_composite(Image.fromarray(frame).convert("RGBA"), panel).convert("RGB")
    draw = ImageDraw.Draw(image)  # on a darkened panel, so that text stays legible on any floor
    draw.text((size // 2, size // 3), title, fill=(255, 255, 255), font=font)
    for rank, k in enumerate(np.argsort(-x), start=1):
        y = size // 3 + rank * line
        color = lane_rgb(k)
        draw.rectangle((size // 2, y + 2, size // 2 + size - 4, y + size - 2), fill=color)
        status = "" if active[k] else " (out)"
        draw.text(
            (size // 2 + size + 2, y), f"{rank}. racer {k}  {x[k] - start[k]:+.2f} m{status}", fill=(255, 255, 255), font=font
        )
    return np.asarray(image)


def write_videos(frames, paths: list[str], fps: float, comment: str = "") -> None:
    """Streams frames [H, W, 3] to each path (.mp4: H.264; .gif: a smaller, shorter copy that
    carries `comment` when given), each written to a temporary name first and renamed when complete."""
    with warnings.catch_warnings():  # imageio starts ffmpeg by fork + exec, which JAX warns of:
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)  # nothing runs between them
        _write_videos(frames, paths, fps, comment)


def gif_comment(path: str) -> str | None:
    """The comment `write_videos` stored in the GIF at `path` ("" if none; None if no such file)."""
    if not os.path.exists(path):
        return None
    with Image.open(path) as image:
        return image.info.get("comment", b"").decode()


def _write_videos(frames, paths: list[str], fps: float, comment: str) -> None:
    import imageio.v2 as imageio

    writers: dict[str, Any] = {}  # path -> imageio writer
    gif_frames: list[np.ndarray] = []
    for path in paths:
        if path.endswith(".mp4"):
            writers[path] = imageio.get_writer(
                temporary_path(path), fps=fps, codec="libx264", macro_block_size=2, ffmpeg_log_level="error"
            )
    for frame in frames:
        for writer in writers.values():
            writer.append_data(frame)
        if len(gif_frames) < GIF_MAX_FRAMES:
            gif_frames.append(frame)
    for path, writer in writers.items():
        writer.close()
        os.replace(temporary_path(path), path)
    for path in paths:
        if path.endswith(".gif"):
            w = min(GIF_WIDTH, gif_frames[0].shape[1])
            small = _quantized([Image.fromarray(f).resize((w, w * f.shape[0] // f.shape[1])) for f in gif_frames])
            extra: dict[str, Any] = {"comment": comment.encode()} if comment else {}
            with atomic_path(path) as tmp:
                small[0].save(tmp, save_all=True, append_images=small[1:], duration=int(1000 / fps), loop=0, **extra)
    unknown = [p for p in paths if not p.endswith((".mp4", ".gif"))]
    if unknown:
        raise ValueError(f"unknown video format of {unknown}; allowed: .mp4, .gif")


def lane_rgb(k: int) -> tuple[int, int, int]:
    """Racer k's colour as 8-bit RGB, as its legend swatch is drawn and its GIF palette keeps it."""
    r, g, b = (int(255 * c) for c in LANE_COLORS[k % len(LANE_COLORS)][:3])
    return r, g, b


def _quantized(frames: list[Image.Image]) -> list[Image.Image]:
    """The RGB frames on one palette without dithering (a per-frame palette shifts the legend's
    colours from frame to frame; dithering's noise makes the GIF larger): GIF_COLORS colours, the
    racers' LANE_COLORS among them, the rest drawn from GIF_PALETTE_FRAMES frames."""
    w, h = frames[0].size
    picks = np.linspace(0, len(frames) - 1, GIF_PALETTE_FRAMES).round().astype(int)
    mosaic = Image.new("RGB", (w, h * len(picks)))
    for row, i in enumerate(picks):
        mosaic.paste(frames[i], (0, h * row))
    drawn = mosaic.quantize(colors=GIF_COLORS - len(LANE_COLORS), method=Image.Quantize.MEDIANCUT)
    lanes = [c for k in range(len(LANE_COLORS)) for c in lane_rgb(k)]
    palette = Image.new("P", (1, 1))
    palette.putpalette((drawn.getpalette() or [])[: 3 * (GIF_COLORS - len(LANE_COLORS))] + lanes)
    return [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]


def render_trajectory(
    traj: Trajectory,
    task: env_lib.TaskConfig,
    paths: list[str],
    width: int = 640,
    height: int = 360,
    title: str = "",
    comment: str = "",
) -> dict:
    """Renders `traj` to `paths` (a GIF's comment: `comment`); returns {frames, fps, num_racers, size}."""
    num_racers = traj.qpos.shape[1]
    stride = max(1, math.ceil(1.0 / (traj.dt * MAX_FPS)))
    fps = 1.0 / (traj.dt * stride)
    renderer = RaceRenderer(task, num_racers, width, height)
    times = range(0, len(traj.qpos), stride)

    def frames():
        for t in times:
            label = f"{title}  t = {t * traj.dt:.2f} s"
            yield annotate(renderer.frame(traj.qpos[t]), traj.x[t], traj.x[0], traj.active[t], label)

    try:
        write_videos(frames(), paths, fps, comment)
    finally:
        renderer.close()
    return dict(frames=len(times), fps=fps, num_racers=num_racers, size=(width, height))


def render_race(
    env: env_lib.RaceEnv | Wrapper | None = None,
    policy=None,
    steps: int = 1000,
    out: str = "race.mp4",
    gif: bool = True,
    width: int = 640,
    height: int = 360,
    seed: int = 0,
    title: str | None = None,
    comment: str = "",
) -> dict:
    """Rolls out a race of `env` (default a 3-racer MultiHopper) under `policy(obs [N, D]) ->
    action [N, A]` (random actions when None) and renders it (a GIF's comment: `comment`);
    returns the paths and numbers."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    require_gl_backend()
    env = env if env is not None else env_lib.make("MultiHopper", 3)
    title = title if title is not None else f"{env.task_name} random actions"
    traj = rollout(env, jax.random.PRNGKey(seed), steps, policy)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    paths = [out] + ([os.path.splitext(out)[0] + ".gif"] if gif and not out.endswith(".gif") else [])
    info = render_trajectory(traj, env.task, paths, width, height, title, comment)
    return dict(info, paths=paths, steps=len(traj.qpos))


def video_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options every race-video command takes (this one and `python -m sweep render`)."""
    parser.add_argument("--steps", type=int, default=1000, help="physics steps of the rollout at most")
    parser.add_argument("--out", default="race.mp4", help=".mp4 (a .gif is written beside it) or .gif")
    parser.add_argument("--no-gif", action="store_true", help="no .gif beside the .mp4")
    parser.add_argument("--width", type=int, default=640, help="frame width in pixels")
    parser.add_argument("--height", type=int, default=360, help="frame height in pixels")
    parser.add_argument("--seed", type=int, default=0, help="key of the rollout")
    return parser


def report(info: dict) -> None:
    print(f"{info['steps']} steps, {info['frames']} frames at {info['fps']:.0f} fps: {', '.join(info['paths'])}")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m mjx_race.render", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="MultiHopper", help=f"one of {list(mjx_race.TASKS)}")
    parser.add_argument("--racers", type=int, default=3)
    args = video_arguments(parser).parse_args(argv)
    try:
        env = env_lib.make(args.task, args.racers)
        info = render_race(env, None, args.steps, args.out, not args.no_gif, args.width, args.height, args.seed)
    except (FileNotFoundError, ValueError, RuntimeError) as err:  # a bad argument or no OpenGL
        raise SystemExit(f"python -m mjx_race.render: {err}") from err
    report(info)
    return info


if __name__ == "__main__":
    xla_log.drop_cache_false_alarms()  # with JAX_COMPILATION_CACHE_DIR set, as for `python -m sweep`
    main()
