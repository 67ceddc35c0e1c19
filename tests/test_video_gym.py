"""Sharing and reuse: the video with sound of a performance, and the task in the Gymnasium API."""

import subprocess
import sys
import wave
from pathlib import Path

import numpy as np
import pytest

from cantabile_core import constants as C, rollout, songs, video
from cantabile_core.env import CantabileEnv, TaskConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_rollout_writes_a_video_whose_streams_match_the_episode_and_its_render(tmp_path):
    import av

    out = tmp_path / "out.mp4"
    r = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "rollout", "--song", "twinkle", "--policy", "zero",
                        "--out", str(tmp_path / "roll"), "--video", str(out)], capture_output=True, text=True,
                       timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    with wave.open(str(tmp_path / "roll" / "performance.wav")) as w:
        render_s = w.getnframes() / w.getframerate()
    with av.open(str(out)) as container:
        v, a = container.streams.video[0], container.streams.audio[0]
        assert v.codec_context.name == "h264" and (v.width, v.height) == (640, 360)
        audio_s = float(a.duration * a.time_base)
        frames = sum(1 for _ in container.decode(video=0))
    episode_s = 158 * C.CONTROL_TIMESTEP
    assert abs(frames / 20 - episode_s) <= 1 / 20 + 1e-9, frames
    assert abs(audio_s - render_s) <= 0.05, (audio_s, render_s)
    assert not list(tmp_path.glob(".*.partial"))


def test_bad_video_options_are_refused(tmp_path):
    for option, value, message in (("--size", "641x360", "even"), ("--size", "big", "WIDTHxHEIGHT")):
        r = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "rollout", "--song", "twinkle", "--out",
                            str(tmp_path), "--video", str(tmp_path / "x.mp4"), option, value],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert r.returncode == 2 and message in r.stderr, r.stderr
    env, _ = rollout.build_policy("zero", songs.load("twinkle"))
    with pytest.raises(video.VideoError, match="unknown camera 'nowhere'; valid: overview, piano/closeup"):
        video.FrameRenderer(env.physics, camera="nowhere")


def test_a_frame_at_an_onset_shows_the_struck_key_coloured():
    """RoboPianist colours a pressed key green; the overview camera must show it."""
    env, policy = rollout.build_policy("kinematic", songs.load("twinkle"))
    obs = env.reset()
    renderer = video.FrameRenderer(env.physics)
    try:
        for _ in range(env.steps_per_episode):
            obs = env.step(policy(obs)).observation
            pressed = np.flatnonzero(env.task.piano.activation)
            if len(pressed):
                break
        assert len(pressed), "the kinematic pianist pressed no key on twinkle"
        key = int(pressed[0])
        frame = renderer.render(env.physics).astype(int)
        geom = env.physics.bind(env.task.piano.keys[key].geom[0]).element_id
        pixels = frame[renderer.segmentation(env.physics) == geom]
        assert len(pixels) > 20, "the struck key is not in view"
        r, g, b = pixels.mean(axis=0)
        assert g > r + 40 and g > b + 40, (r, g, b)  # green, where a key at rest is white or black
    finally:
        renderer.close()


def test_gymnasium_env_passes_the_checker_and_matches_the_trainers_observation():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    import cantabile_core.gym  # noqa: F401

    env = gymnasium.make("Cantabile/twinkle-v0", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    frame = env.unwrapped.render()
    assert frame.shape == (360, 640, 3) and frame.dtype == np.uint8
    env.close()

    gym_env = gymnasium.make("Cantabile/Song-v0", song="twinkle", intensity=0.8, fingering="auto")
    plain = CantabileEnv(songs.load("twinkle"), TaskConfig(intensity=0.8, fingering="auto"))
    obs, info = gym_env.reset(seed=3)
    expected = plain.reset(seed=3)
    assert obs.shape == gym_env.observation_space.shape and np.array_equal(obs, expected)
    rng = np.random.default_rng(0)
    for t in range(plain.steps_per_episode):
        action = rng.uniform(plain.action_low, plain.action_high).astype(np.float32)
        obs, reward, terminated, truncated, info = gym_env.step(action)
        result = plain.step(action)
        assert np.array_equal(obs, result.observation), t
        assert reward == pytest.approx(result.reward) and truncated == result.truncated
        assert set(info["onsets"]) == set(plain.task.step_events[0]) and "r_vel" in info
        if terminated or truncated:
            break
    assert truncated and t == plain.steps_per_episode - 1
    gym_env.close()


@pytest.mark.slow
def test_the_sb3_example_trains_and_plays():
    pytest.importorskip("stable_baselines3")
    r = subprocess.run([sys.executable, "examples/sb3_sac.py", "--steps", "300", "--learning-starts", "100"],
                       capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "SAC after 300 steps on twinkle: episode return" in r.stdout
