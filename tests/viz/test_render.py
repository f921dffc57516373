"""`python -m cpig_jax.viz.render` and `run --tensorboard` on tiny CPU runs.

One tiny Navigation run (2 seeds x 2 actor learning rates, the program tests/cli/test_cli.py's sweep test
compiles, so the session's compilation cache has it) is trained with --tensorboard; an untrained Reacher4
run directory (a checkpoint of a fresh state) stands for the MuJoCo path, whose pictures and viewer do not
depend on training. The MuJoCo renderer and the Brax viewer run as subprocesses: MUJOCO_GL must be set
before mujoco is imported, and this test process imported it already. The tests that train or compile an
episode player are marked slow (`make test-fast` skips them).
"""

from __future__ import annotations

import ctypes.util
import json
import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from cpig_jax.core.trainer import make_trainer, seed_keys, stack_hparams
from cpig_jax.runs import checkpoint, outputs, playback
from cpig_jax.runs import spec as run_spec
from cpig_jax.runs.spec import identity_of
from cpig_jax.viz import render
from tests import browser
from tests.tiny_cli import TINY

pytestmark = pytest.mark.children_compile_fast  # tests/conftest.py: their children at LLVM level 0

ROOT = Path(__file__).resolve().parents[2]
SWEEP = ["--seeds", "2", "--seed", "5", "--sweep", "actor_lr=1e-3,1e-2", "--steps", "200"]
RUN_NAMES = ["seed=5,actor_lr=0.001", "seed=6,actor_lr=0.001", "seed=5,actor_lr=0.01", "seed=6,actor_lr=0.01"]


def subprocess_env(**extra: str) -> dict[str, str]:
    return {**os.environ, "JAX_PLATFORMS": "cpu", **extra}


@pytest.fixture(scope="module")
def nav_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("render") / "nav"
    cmd = [sys.executable, "-m", "cpig_jax.run", *TINY, *SWEEP, "--tensorboard", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def untrained_run_dir(out: Path, flags: dict, sets: list[str]) -> Path:
    """A run directory as `cpig_jax.run` writes it, with the checkpoint of a fresh (untrained) state."""
    spec = run_spec.resolve(flags, sets, [], None)
    cfg = spec.config
    import envs

    trainer = make_trainer(cfg, envs.make(cfg.env, cfg.reward, **cfg.env_kwargs))
    keys = seed_keys([seed for _, seed in spec.runs])
    from cpig_jax.core.config import make_hparams

    state = trainer.init_batch(keys, stack_hparams([make_hparams(cfg, **p) for p, _ in spec.runs]))
    out.mkdir(parents=True)
    outputs.write_json(out / "config.json", {**run_spec.spec_to_json(spec), "checkpoint_every": 1})
    checkpoint.save(out / "checkpoints", 0, state, identity_of(spec), {"wall_time": 0.0, "chunk": 0})
    return out


@pytest.fixture(scope="module")
def reacher_run(tmp_path_factory) -> Path:
    sets = [
        'env_options={"episode_length": 8}', "actor_hidden=16", "actor_layers=2", "critic_hidden=16,16",
        "code_dim=4", "encoder_hidden=8", "decoder_hidden=8", "buffer_size=100", "eval_candidates=4",
    ]  # fmt: skip
    flags = {"env": "reacher4_2x1", "n_envs": 1, "eval_every": 8, "steps": 8, "eval_episodes": 1}
    return untrained_run_dir(tmp_path_factory.mktemp("render") / "reacher", flags, sets)


def render_cli(args: list, **env: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "cpig_jax.viz.render", *map(str, args)]
    return subprocess.run(
        cmd, cwd=ROOT, env=subprocess_env(**env), capture_output=True, text=True, timeout=900
    )


def need_osmesa() -> None:
    if ctypes.util.find_library("OSMesa") is None:
        browser.missing_system_package(
            "MuJoCo's CPU renderer needs OSMesa (Debian: apt-get install libosmesa6; `make install` does it)"
        )


# ----- playing episodes -----
@pytest.mark.slow
def test_played_episodes_are_the_trainers_evaluation(nav_run):
    """Same key: the played episodes' mean/std return is exactly the trainer's eval_return/_std, so the
    render shows the evaluation policy (mask on, candidate selection) and not a re-implementation."""
    loaded = playback.load_run(nav_run)
    assert loaded.step == 200 and loaded.run_labels()[2] == "seed=5, actor_lr=0.01"
    cfg = loaded.spec.config
    key = jax.random.key(11)
    state = loaded.run_state(2)
    episodes = playback.play_episodes(loaded, 2, cfg.eval_episodes, key)
    evaluated = jax.jit(make_trainer(cfg, loaded.env).evaluate)(state, key)
    assert episodes.returns.mean() == pytest.approx(float(evaluated["eval_return"]), abs=1e-4)
    assert episodes.returns.std() == pytest.approx(float(evaluated["eval_return_std"]), abs=1e-4)
    assert episodes.lengths.tolist() == [25, 25]  # Navigation ends by its time limit
    for k in range(episodes.n):
        frames = episodes.episode_frames(k)
        assert [int(f.step) for f in frames] == list(range(26))  # the final frame is the reached state
        assert episodes.episode_returns(k)[-1] == pytest.approx(episodes.returns[k])
    assert episodes.codes.shape == (2, 26, 3) and 0 <= episodes.codes.min() and episodes.codes.max() < 5
    # Another run of the same directory (other seed / learning rate) plays differently.
    other = playback.play_episodes(loaded, 0, cfg.eval_episodes, key)
    assert not np.allclose(other.returns, episodes.returns)


def test_agents_are_drawn_in_their_code_colour():
    """The pixel at each agent's centre has its intention code's colour; without codes, its index's."""
    import envs

    env = envs.make("navigation")
    state = env.reset(jax.random.key(0))[0]
    drawer = render.MPEDrawer(env, n_codes=5)
    try:
        image = drawer.draw(state, np.array([0, 3, 3]), "caption")
        centres = [drawer.pixel_of(p) for p in np.asarray(state.agent_pos)]
        plain = drawer.draw(state, np.array([-1, -1, -1]), "caption")
    finally:
        drawer.close()
    tab10 = np.round(render.palette(5) * 255)
    for (row, col), code in zip(centres, [0, 3, 3], strict=True):
        np.testing.assert_allclose(image[row, col], tab10[code], atol=2)
    for i, (row, col) in enumerate(centres):
        np.testing.assert_allclose(plain[row, col], tab10[i], atol=2)


@pytest.mark.slow
def test_render_writes_a_gif_and_an_mp4_with_one_frame_per_state(nav_run, tmp_path, capsys):
    from PIL import Image

    gif = tmp_path / "nav.gif"
    assert render.main([str(nav_run), "--episodes", "2", "--run", "1", "--out", str(gif)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("return") == 2 and "seed=6, actor_lr=0.001" in printed
    with Image.open(gif) as image:
        assert image.n_frames == 2 * 26 and image.size == (480, 480)
        first = np.asarray(image.convert("RGB"))
        image.seek(30)
        later = np.asarray(image.convert("RGB"))
    assert np.abs(first.astype(int) - later.astype(int)).sum() > 0  # the agents moved
    import av  # PyAV, a dependency of cpig_jax, writes the .mp4

    mp4 = tmp_path / "nav.mp4"
    assert render.main([str(nav_run), "--episodes", "2", "--run", "1", "--out", str(mp4)]) == 0  # as the gif
    with av.open(str(mp4)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 2 * 26 and frames[0].shape == (480, 480, 3)


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, words",
    [
        (["--step", "150"], ["--step 150", "200"]),  # lists the checkpoints there are
        (["--run", "4"], ["--run 4", "0..3", "seed=6, actor_lr=0.01"]),
        (["--out", "x.avi"], [".gif", ".mp4", ".html"]),
        (["--out", "x.html"], ["MuJoCo", "navigation", ".gif"]),
        (["--episodes", "0"], ["--episodes=0", ">= 1"]),
    ],
)
def test_render_refuses_bad_input_in_one_line(nav_run, tmp_path, capsys, args, words):
    args = [a.replace("x.", str(tmp_path / "x.")) for a in args]
    assert render.main([str(nav_run), *args]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and all(w in err for w in words), err


def test_render_refuses_a_directory_that_is_not_a_run(tmp_path, capsys):
    assert render.main([str(tmp_path)]) == 2
    assert "config.json" in capsys.readouterr().err


# ----- TensorBoard -----
def read_events(path: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] of one TFRecord event file (length, crc, Event proto, crc per record)."""
    from tensorboardX.proto import event_pb2

    data, scalars, at = path.read_bytes(), {}, 0
    while at < len(data):
        (length,) = struct.unpack("<Q", data[at : at + 8])
        event = event_pb2.Event.FromString(data[at + 12 : at + 12 + length])
        at += 12 + length + 4
        for value in event.summary.value:
            scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


@pytest.mark.slow
def test_tensorboard_has_every_metric_of_every_run_as_metrics_csv(nav_run):
    config = json.loads((nav_run / "config.json").read_text())
    assert config["tensorboard"] is True
    header, rows = outputs.read_rows(nav_run / "metrics.csv")
    logdir = nav_run / "tensorboard"
    assert sorted(p.name for p in logdir.iterdir()) == sorted(RUN_NAMES)
    metrics = [c for c in header if c not in ("step", "seed", "actor_lr")]
    for name in RUN_NAMES:
        seed, lr = (float(x) for x in re.findall(r"=([\d.e-]+)", name))
        files = list((logdir / name).glob("events.out.tfevents.*"))
        assert len(files) == 1
        scalars = read_events(files[0])
        mine = [r for r in rows if r["seed"] == seed and r["actor_lr"] == lr]
        assert len(mine) == 2
        for metric in metrics:
            expected = [(r["step"], r[metric]) for r in mine if np.isfinite(r[metric])]
            got = scalars.get(metric, [])
            assert [s for s, _ in got] == [s for s, _ in expected], metric
            np.testing.assert_allclose(
                [v for _, v in got], [v for _, v in expected], rtol=1e-6, err_msg=metric
            )


def test_tensorboard_is_off_by_default_and_kept_on_resume(tmp_path, capsys):
    from cpig_jax.cli.run import build_parser, plan_fresh, plan_resume

    fresh = plan_fresh(build_parser().parse_args([*TINY, "--out", str(tmp_path / "a")]), None)
    assert fresh.tensorboard is False
    run_dir = tmp_path / "b"
    run_dir.mkdir()
    spec = run_spec.resolve({"env": "navigation"}, [], [], None)
    outputs.write_json(run_dir / "config.json", {**run_spec.spec_to_json(spec), "tensorboard": True})
    assert plan_resume(build_parser().parse_args(["--resume", str(run_dir)])).tensorboard is True


# ----- MuJoCo -----
def test_agent_geoms_are_the_bodies_of_each_agents_joints():
    import envs

    env = envs.make("halfcheetah_6x1")
    model = env.mj_model
    names = [[model.geom(int(g)).name for g in geoms] for geoms in render.agent_geoms(model, env)]
    assert names == [["bthigh"], ["bshin"], ["bfoot"], ["fthigh"], ["fshin"], ["ffoot"]]


@pytest.mark.slow
def test_mujoco_gif_is_rendered_offscreen(reacher_run, tmp_path):
    need_osmesa()
    from PIL import Image

    gif = tmp_path / "reacher.gif"
    proc = render_cli([reacher_run, "--episodes", "2", "--out", gif], MUJOCO_GL="osmesa")
    assert proc.returncode == 0, proc.stderr[-3000:]
    with Image.open(gif) as image:
        assert image.n_frames == 2 * 9 and image.size == (480, 360)
        frames = []
        for t in (0, 8):
            image.seek(t)
            frames.append(np.asarray(image.convert("RGB")).astype(int))
    assert frames[0].std() > 10  # a scene, not a blank frame
    assert np.abs(frames[0] - frames[1]).sum() > 0  # the arm moved over the episode


@pytest.mark.slow
def test_brax_viewer_page_loads_offline_with_the_episodes_frames(reacher_run, tmp_path):
    page = tmp_path / "reacher.html"
    proc = render_cli([reacher_run, "--episodes", "2", "--out", page])
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = page.read_text()
    assert not re.search(r"https?://", text)  # every script is inlined: nothing to fetch
    dom = browser.dump_dom(page)
    viewer = re.search(r'<div id="brax-viewer"([^>]*)>', dom)
    assert viewer, dom[-2000:]
    attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', viewer.group(1)))
    assert attrs.get("loaded") == "true" and attrs.get("frames") == str(2 * 9), attrs
    assert float(attrs["duration"]) == pytest.approx((2 * 9 - 1) * 0.02, rel=1e-6)  # frames at the env dt
