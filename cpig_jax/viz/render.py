"""`python -m cpig_jax.viz.render RUN_DIR`: play evaluation episodes of a trained run; write a video or page.

The run's checkpoint (latest, or `--step N`) is restored and `--episodes K` evaluation episodes of one run
(`--run I`, an index into the directory's (sweep point, seed) runs) are played by `cpig_jax.runs.playback`,
exactly as the trainer's evaluation plays them. The output's suffix picks the writer:
- `.gif` / `.mp4`: one frame per env state, every agent coloured by its current intention code (by agent
  index for algorithms without intentions), the step and the return so far written on the frame. MPE is
  drawn with matplotlib (agents, landmarks, goals, communication); MuJoCo with `mujoco.Renderer`
  offscreen (MUJOCO_GL: EGL when a GPU is visible, else OSMesa, which a CPU machine gets from the Debian
  package libosmesa6; `make install` installs it), the geoms of each agent's joints recoloured per frame.
  MP4 is encoded with PyAV (its wheel carries FFmpeg).
- `.html` (MuJoCo tasks): Brax's interactive three.js viewer of the episodes' body poses, all its scripts
  inlined from local copies so the file opens offline (`cpig_jax.viz.viewer`).
Exit status: 0 written; 2 bad arguments, run directory or checkpoint (one line, no traceback).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

SUFFIXES = (".gif", ".mp4", ".html")
NEUTRAL = (0.62, 0.62, 0.62)  # MuJoCo geoms that belong to no agent
OSMESA_HINT = (
    "MuJoCo's offscreen renderer needs OpenGL: on a CPU machine install OSMesa (Debian/Ubuntu: "
    "apt-get install libosmesa6; `make install` does it as root) and use MUJOCO_GL=osmesa, on a GPU "
    "machine MUJOCO_GL=egl (libegl1)"
)


class RenderError(Exception):
    """A user error (arguments, run directory, missing system package); exit status 2."""


def choose_gl() -> str:
    """MUJOCO_GL for this process unless the user set it: EGL where an NVIDIA GPU is visible, else OSMesa.

    Only before mujoco is imported (it reads the variable once; after that this changes nothing, not even
    the environment that subprocesses inherit); PyOpenGL is pointed the same way.
    """
    if "mujoco" in sys.modules:
        return os.environ.get("MUJOCO_GL", "")
    if "MUJOCO_GL" not in os.environ:
        gpu = "cuda" in os.environ.get("JAX_PLATFORMS", "") or (
            os.environ.get("JAX_PLATFORMS", "") in ("", "gpu") and shutil.which("nvidia-smi") is not None
        )
        os.environ["MUJOCO_GL"] = "egl" if gpu else "osmesa"
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return os.environ["MUJOCO_GL"]


def palette(n: int) -> np.ndarray:
    """[n, 3] distinct RGB colours in [0, 1]: matplotlib's tab10 (tab20 past 10, then evenly spaced hues)."""
    import matplotlib

    if n <= 10:
        return np.asarray(matplotlib.colormaps["tab10"].colors[:n])
    if n <= 20:
        return np.asarray(matplotlib.colormaps["tab20"].colors[:n])
    return np.asarray(matplotlib.colormaps["hsv"](np.linspace(0, 1, n, endpoint=False))[:, :3])


def agent_colours(codes: np.ndarray, n_codes: int) -> np.ndarray:
    """[n_agents, 3] colour per agent: its code's colour, or its own index's where codes are -1."""
    if np.all(codes < 0):
        return palette(len(codes))
    return palette(n_codes)[np.clip(codes, 0, n_codes - 1)]


def caption(env_name: str, algo: str, episode: int, n_episodes: int, t: int, length: int, ret: float) -> str:
    return f"{env_name} {algo}  episode {episode + 1}/{n_episodes}  step {t}/{length}  return {ret:.2f}"


# ----- MPE: matplotlib -----
class MPEDrawer:
    """Draws MPE states (Navigation, Reference) on one reused matplotlib figure of `size` pixels."""

    def __init__(self, env: Any, n_codes: int, size: tuple[int, int] = (480, 480), extent: float = 1.5):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.env, self.n_codes, self.extent = env, n_codes, extent
        dpi = 100
        self.fig = plt.figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
        self.ax = self.fig.add_axes((0.02, 0.02, 0.96, 0.88))
        self.plt = plt

    def close(self) -> None:
        self.plt.close(self.fig)

    def pixel_of(self, xy: np.ndarray) -> tuple[int, int]:
        """(row, column) of world point `xy` in the last drawn image."""
        x, y = self.ax.transData.transform(np.asarray(xy, float))
        return int(round(self.fig.bbox.height - y)), int(round(x))

    def draw(self, state: Any, codes: np.ndarray, text: str) -> np.ndarray:
        from matplotlib.patches import Circle, Rectangle

        ax, env = self.ax, self.env
        ax.clear()
        ax.set_xlim(-self.extent, self.extent)
        ax.set_ylim(-self.extent, self.extent)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        agent_pos, landmarks = np.asarray(state.agent_pos), np.asarray(state.landmark_pos)
        sizes = np.asarray(env._size)
        reference = hasattr(state, "goal_landmark")
        for j, p in enumerate(landmarks):
            colour = _landmark_colours(env)[j] if reference else (0.25, 0.25, 0.25)
            ax.add_patch(Circle(p, 0.05, color=colour, zorder=1))
            radius = getattr(env, "cover_radius", None)
            if radius is not None and env.reward_type == "sparse":
                ax.add_patch(Circle(p, radius, fill=False, ls="--", color="0.5", zorder=1))
        colours = agent_colours(codes, self.n_codes)
        for i, p in enumerate(agent_pos):
            ax.add_patch(Circle(p, sizes[i], color=colours[i], ec="black", lw=1, zorder=3))
            label = f"a{i}" if codes[i] < 0 else f"a{i}:c{codes[i]}"
            ax.annotate(label, p + sizes[i], fontsize=8, zorder=4)
        if reference:
            self._draw_goals_and_comm(state, agent_pos, landmarks, Rectangle)
        legend = "colour: agent index" if np.all(codes < 0) else "colour: intention code"
        ax.set_title(f"{text}\n{legend}", fontsize=8)
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def _draw_goals_and_comm(self, state, agent_pos, landmarks, Rectangle) -> None:
        """Reference: a dashed line from each agent to its target, and its 10-symbol utterance as a strip."""
        goal = np.asarray(state.goal_landmark)
        comm = np.asarray(state.comm)
        for i, p in enumerate(agent_pos):
            target = landmarks[goal[1 - i]]  # agent i's target is the landmark the OTHER agent sees
            self.ax.plot(*np.stack([p, target]).T, ls=":", color="0.4", lw=1, zorder=2)
            cell = 0.04
            for c, value in enumerate(comm[i]):
                corner = (p[0] - 0.2 + c * cell, p[1] - 0.14)
                self.ax.add_patch(Rectangle(corner, cell, cell, color=str(1.0 - float(value)), zorder=4))


def _landmark_colours(env: Any) -> np.ndarray:
    from envs.mpe.reference import LANDMARK_COLOURS

    return LANDMARK_COLOURS


# ----- MuJoCo: mujoco.Renderer -----
def agent_geoms(mj_model: Any, env: Any) -> list[np.ndarray]:
    """Per agent, the geoms of the bodies its actuated joints move (the geoms it is coloured by)."""
    out = []
    for agent in range(env.n_agents):
        actuators = [a for a in np.asarray(env.actuator_index[agent]) if a >= 0]
        joints = mj_model.actuator_trnid[actuators, 0]
        bodies = set(mj_model.jnt_bodyid[joints].tolist())
        out.append(np.flatnonzero(np.isin(mj_model.geom_bodyid, sorted(bodies))))
    return out


class MuJoCoDrawer:
    """Renders MJX snapshots (qpos, qvel) with `mujoco.Renderer`: the asset's tracking camera where it has
    one, else a camera looking down on the arena (Reacher, whose four targets are drawn as spheres)."""

    def __init__(self, env: Any, n_codes: int, size: tuple[int, int] = (480, 360)):
        import copy

        import mujoco

        self.mujoco, self.env, self.n_codes = mujoco, env, n_codes
        self.model = copy.copy(env.mj_model)
        self.data = mujoco.MjData(self.model)
        self.geoms = agent_geoms(self.model, env)
        # Bodies no agent moves (torso, arena) in neutral grey, so the agents' code colours stand out.
        self.base_rgba = self.model.geom_rgba.copy()
        moving = self.model.geom_bodyid > 0
        self.base_rgba[moving, :3] = NEUTRAL
        try:
            self.renderer = mujoco.Renderer(self.model, height=size[1], width=size[0])
        except Exception as err:  # GL errors come as many types
            raise RenderError(f"{OSMESA_HINT} ({type(err).__name__}: {_one_line(err)})") from None
        self.camera: Any = (
            "track" if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0 else None
        )
        if self.camera is None:
            self.camera = mujoco.MjvCamera()
            self.camera.lookat[:] = (0.0, 0.0, 0.0)
            self.camera.distance, self.camera.elevation, self.camera.azimuth = 0.9, -90.0, 90.0

    def close(self) -> None:
        self.renderer.close()

    def draw(self, snap: Any, codes: np.ndarray, text: str) -> np.ndarray:
        mujoco = self.mujoco
        self.data.qpos[:] = np.asarray(snap.data.qpos)
        self.data.qvel[:] = np.asarray(snap.data.qvel)
        mujoco.mj_forward(self.model, self.data)
        rgba = self.base_rgba.copy()
        for geoms, colour in zip(self.geoms, agent_colours(codes, self.n_codes), strict=True):
            rgba[geoms, :3] = colour
        self.model.geom_rgba[:] = rgba
        self.renderer.update_scene(self.data, camera=self.camera)
        targets = getattr(self.env, "targets", None)
        if targets is not None:
            touched = np.asarray(getattr(snap, "touched", np.zeros(len(targets), bool)))
            for target, hit in zip(np.asarray(targets), touched, strict=True):
                self._add_sphere(target, (0.1, 0.8, 0.1, 1) if hit else (0.9, 0.1, 0.1, 1))
        image = self.renderer.render().copy()
        if np.all(codes < 0):
            return _write_text(image, f"{text}\ncolour: agent index", palette(len(codes)), "a")
        agents = " ".join(f"a{i}:c{c}" for i, c in enumerate(codes))
        return _write_text(image, f"{text}\ncodes {agents}", palette(self.n_codes), "c")

    def _add_sphere(self, xy: np.ndarray, rgba: tuple) -> None:
        scene = self.renderer.scene
        if scene.ngeom >= scene.maxgeom:
            return
        self.mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom],
            type=self.mujoco.mjtGeom.mjGEOM_SPHERE,
            size=np.array([self.env.touch_radius, 0, 0]),
            pos=np.array([xy[0], xy[1], 0.01]),
            mat=np.eye(3).reshape(-1),
            rgba=np.asarray(rgba, np.float32),
        )
        scene.ngeom += 1


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())[:200]


def _write_text(image: np.ndarray, text: str, colours: np.ndarray, prefix: str) -> np.ndarray:
    """`text` on a white band at the top, then a legend row: a swatch of each colour named prefix + index."""
    from PIL import Image, ImageDraw, ImageFont

    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    draw.font = ImageFont.load_default(size=12)  # a scalable font where PIL has FreeType, else its bitmap one
    lines = text.split("\n")
    height = 14 * (len(lines) + 1) + 4
    draw.rectangle((0, 0, image.shape[1], height), fill=(255, 255, 255))
    for i, line in enumerate(lines):
        draw.text((4, 2 + 14 * i), line, fill=(0, 0, 0))
    y = 2 + 14 * len(lines)
    for k, colour in enumerate(colours):
        x = 4 + 40 * k
        draw.rectangle((x, y + 1, x + 10, y + 11), fill=tuple(int(round(255 * c)) for c in colour))
        draw.text((x + 13, y), f"{prefix}{k}", fill=(0, 0, 0))
    return np.asarray(picture)


# ----- writers -----
def write_gif(path: Path, frames: list[np.ndarray], fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    duration = max(20, int(round(1000 / fps)))  # GIF delays are in 10 ms units; browsers floor 0-10 ms
    images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0, optimize=False)


def write_mp4(path: Path, frames: list[np.ndarray], fps: float) -> None:
    try:
        import av
    except ImportError:
        raise RenderError(
            "writing .mp4 needs PyAV (pip install av; it is a dependency of cpig_jax)"
        ) from None
    from fractions import Fraction

    height, width = (d - d % 2 for d in frames[0].shape[:2])  # yuv420p needs even sizes
    with av.open(str(path), mode="w") as container:
        codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
        stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for frame in frames:
            picture = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame[:height, :width]), format="rgb24")
            container.mux(stream.encode(picture))
        container.mux(stream.encode())


# ----- the command -----
def render_frames(loaded: Any, episodes: Any, size: tuple[int, int] | None = None) -> list[np.ndarray]:
    """Every frame of every episode, drawn with the env family's drawer."""
    cfg, env = loaded.spec.config, loaded.env
    is_mjx = hasattr(env, "mj_model")
    options: dict[str, Any] = {"size": size} if size else {}
    if not is_mjx:  # every position of the episodes in view, at least MPE's [-1, 1] spawn box with a margin
        positions = np.concatenate([np.ravel(episodes.frames.agent_pos), np.ravel(episodes.final.agent_pos)])
        options["extent"] = max(1.5, float(np.max(np.abs(positions))) + 0.3)
    n_codes = cfg.settings().get("n_codes", 1)  # without an intention learner every code is -1: unused
    drawer = (MuJoCoDrawer if is_mjx else MPEDrawer)(env, n_codes, **options)
    frames = []
    try:
        for k in range(episodes.n):
            length, returns = int(episodes.lengths[k]), episodes.episode_returns(k)
            for t, snap in enumerate(episodes.episode_frames(k)):
                text = caption(env.name, cfg.algo, k, episodes.n, t, length, float(returns[t]))
                frames.append(drawer.draw(snap, episodes.codes[k, t], text))
    finally:
        drawer.close()
    return frames


def viewer_page(loaded: Any, episodes: Any) -> str:
    """Brax's viewer page of all episodes' frames, one after another."""
    import mujoco

    from cpig_jax.viz import viewer

    env = loaded.env
    model = env.mj_model
    data = mujoco.MjData(model)
    xpos, xquat = [], []
    for k in range(episodes.n):
        for snap in episodes.episode_frames(k):
            data.qpos[:] = np.asarray(snap.data.qpos)
            mujoco.mj_kinematics(model, data)
            xpos.append(data.xpos.copy())
            xquat.append(data.xquat.copy())
    return viewer.offline_html(model, np.stack(xpos), np.stack(xquat), env.dt)


def env_dt(env: Any) -> float:
    """Seconds of simulated time per env step: MJX envs carry it; MPE steps world.DT."""
    if hasattr(env, "dt"):
        return float(env.dt)
    from envs.mpe import world

    return float(world.DT)


def build_parser() -> argparse.ArgumentParser:
    from cpig_jax.runs.spec import OneLineParser  # imported here, as the module's other imports

    p = OneLineParser(
        prog="python -m cpig_jax.viz.render",
        description="Play evaluation episodes of a trained run (mask on, action selection as in evaluation) "
        "and write a GIF / MP4 (agents coloured by intention code), or Brax's offline HTML viewer (MuJoCo).",
        allow_abbrev=False,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by python -m cpig_jax.run")
    p.add_argument("--step", type=int, metavar="N", help="checkpoint at env step N (default: the latest)")
    p.add_argument("--episodes", type=int, default=1, metavar="K", help="evaluation episodes (default 1)")
    p.add_argument(
        "--run", type=int, default=0, metavar="I", help="which (sweep point, seed) run (default 0)"
    )
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes (default 0)")
    p.add_argument("--fps", type=float, help="frames per second (default: real time, 1 / env dt)")
    p.add_argument("--out", metavar="FILE", help="output .gif, .mp4 or .html (default RUN_DIR/episode.gif)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    choose_gl()
    try:
        out = render(args)
    except RenderError as err:
        sys.stderr.write(f"cpig_jax.viz.render: error: {' '.join(str(err).split())}\n")
        return 2
    print(f"wrote {out}", flush=True)
    return 0


def render(args: argparse.Namespace) -> Path:
    """Check the arguments, play the episodes and write the output; returns its path."""
    import jax

    from cpig_jax.core.config import ConfigError
    from cpig_jax.runs import playback
    from cpig_jax.runs.checkpoint import CheckpointError

    out = Path(args.out) if args.out else Path(args.run_dir) / "episode.gif"
    if out.suffix.lower() not in SUFFIXES:
        raise RenderError(f"--out {out}: the suffix must be one of {', '.join(SUFFIXES)}")
    if args.episodes < 1:
        raise RenderError(f"--episodes={args.episodes}: must be an integer >= 1")
    if args.fps is not None and not args.fps > 0:
        raise RenderError(f"--fps={args.fps}: must be a number > 0")
    try:
        loaded = playback.load_run(args.run_dir, args.step)
        playback.check_run_index(loaded, args.run)
    except (playback.RunDirError, CheckpointError, ConfigError) as err:
        raise RenderError(str(err)) from None
    if out.suffix.lower() == ".html" and not hasattr(loaded.env, "mj_model"):
        raise RenderError(
            f"--out {out}: the .html viewer is Brax's MuJoCo viewer; {loaded.env.name} is an MPE task, "
            "write a .gif or .mp4"
        )
    episodes = playback.play_episodes(loaded, args.run, args.episodes, jax.random.key(args.seed))
    label = loaded.run_labels()[args.run]
    for k in range(episodes.n):
        print(
            f"episode {k + 1} ({label}, step {loaded.step}): return {episodes.returns[k]:.4g}, "
            f"{episodes.lengths[k]} steps"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".html":
        out.write_text(viewer_page(loaded, episodes))
        return out
    frames = render_frames(loaded, episodes)
    fps = args.fps or 1.0 / env_dt(loaded.env)
    (write_gif if out.suffix.lower() == ".gif" else write_mp4)(out, frames, fps)
    return out


if __name__ == "__main__":
    sys.exit(main())
