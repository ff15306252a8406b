"""Off-screen rendering (MuJoCo on EGL) of stored simulator states, on both task families."""

from __future__ import annotations

import numpy as np
import pytest

from trainer.envs import make_env, random_rollout_states
from trainer.render import SegmentRenderer, VideoSpec, decode_frames, encode_mp4, video_fps


def body_pixels(frame: np.ndarray, family: str) -> int:
    """Pixels of the body's own colour: walker's orange limbs, the Sawyer arm's red."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    if family == "dmc":
        return int(np.sum((r > 150) & (g > 80) & (g < 200) & (b < 120)))
    return int(np.sum((r > 120) & (g < 60) & (b < 60)))


@pytest.mark.parametrize("name, family", [("walker_walk", "dmc"), ("drawer-open", "metaworld")])
def test_frames_show_the_body_and_follow_the_states(name, family):
    states = random_rollout_states(name, 30)
    with SegmentRenderer(name, VideoSpec(96, 96)) as renderer:
        frames = renderer.frames(states)
        again = renderer.frames(states[:1])
    assert frames.shape == (30, 96, 96, 3) and frames.dtype == np.uint8
    assert np.array_equal(again[0], frames[0])  # a state always renders the same picture
    for frame in frames[[0, -1]]:
        assert frame.std() > 10 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 100  # not blank, not one colour
        assert body_pixels(frame, family) > 40  # the body is in the picture
    assert np.abs(frames[-1].astype(int) - frames[0]).mean() > 1.0  # it moved


def test_metaworld_frames_are_upright():
    """Meta-World's corner camera is upside down; turned, the floor is below the arm."""
    states = random_rollout_states("drawer-open", 1)
    with SegmentRenderer("drawer-open", VideoSpec(96, 96)) as renderer:
        frame = renderer.frames(states)[0]
    arm_rows = np.nonzero((frame[..., 0] > 120) & (frame[..., 1] < 60) & (frame[..., 2] < 60))[0]
    assert arm_rows.mean() < 45  # the arm stands up from the table: upside down, its mean row is about 62


def live_frame(env, spec: VideoSpec) -> np.ndarray:
    """What the training env itself shows now, drawn the way SegmentRenderer draws."""
    import mujoco

    from trainer.render import METAWORLD_CAMERA

    env.model.vis.quality.offsamples = 0  # as SegmentRenderer draws: no anti-aliasing
    with mujoco.Renderer(env.model, spec.height, spec.width) as renderer:
        renderer.update_scene(env.data, camera=METAWORLD_CAMERA)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return renderer.render()[::-1, ::-1]


def test_metaworld_layouts_change_at_every_reset_and_follow_the_seed():
    def first_observations(seed):
        env = make_env("drawer-open", seed)
        return np.array([env.reset() for _ in range(3)])

    observations = first_observations(7)
    drawer = observations[:, 4:7]  # the handle's position
    assert np.abs(np.diff(drawer, axis=0)).max(axis=1).min() > 1e-3  # each episode its own layout
    assert np.array_equal(observations, first_observations(7))  # the same ones again for the seed
    assert not np.array_equal(observations, first_observations(8))


def test_a_metaworld_state_is_drawn_in_its_own_episodes_layout():
    """The renderer's env has another layout than the episode the state comes from."""
    spec = VideoSpec(96, 96)
    env = make_env("drawer-open", 3)
    rng = np.random.default_rng(0)
    states, live = [], []
    for _ in range(2):  # two episodes, two layouts
        env.reset()
        for _ in range(5):
            env.step(rng.uniform(-1, 1, env.action_dim))
        states.append(env.sim_state())
        live.append(live_frame(env, spec))
    assert np.abs(live[0].astype(int) - live[1]).mean() > 1.0  # the layouts look different
    with SegmentRenderer("drawer-open", spec, simplify=False) as renderer:
        drawn = renderer.frames(np.array(states + states[:1]))
    for got, want in zip(drawn, live + live[:1]):
        assert np.abs(got.astype(int) - want).mean() < 0.5


def test_video_plays_in_a_browser_format_and_keeps_every_frame():
    states = random_rollout_states("walker_walk", 50)
    with SegmentRenderer("walker_walk", VideoSpec(96, 96)) as renderer:
        frames = renderer.frames(states)
        fps = renderer.fps
    data = encode_mp4(frames, fps)
    assert data[4:8] == b"ftyp" and data.index(b"moov") < data.index(b"mdat")  # moov first: plays while loading
    assert b"avc1" in data[:4096]  # H.264
    decoded = decode_frames(data)
    assert decoded.shape == frames.shape
    assert np.abs(decoded.astype(int) - frames).mean() < 8  # lossy, but the same pictures
    assert fps == video_fps(make_env("walker_walk", 0)) == 30  # walker runs at 40 Hz: capped at 30


def test_bad_video_size_is_refused():
    with pytest.raises(ValueError, match="multiple of 16"):
        VideoSpec(100, 96)


def test_simplified_meshes_draw_nearly_the_same_picture():
    """Meta-World's arm, cut to about a seventh of its triangles, still looks the same at 224x224."""
    states = random_rollout_states("drawer-open", 6)
    with SegmentRenderer("drawer-open", VideoSpec(224, 224)) as simplified:
        quick = simplified.frames(states)
        before, after = simplified.triangles
    with SegmentRenderer("drawer-open", VideoSpec(224, 224), simplify=False) as full:
        exact = full.frames(states)
        assert full.triangles == (before, before)
    assert before > 60_000 and after < before / 5
    model = simplified._model
    for i in range(model.nmesh):  # every face still indexes its own mesh's vertices, with matching normals
        faces = model.mesh_face[model.mesh_faceadr[i] : model.mesh_faceadr[i] + model.mesh_facenum[i]]
        assert faces.min() >= 0 and faces.max() < model.mesh_vertnum[i]
        assert np.array_equal(
            model.mesh_facenormal[model.mesh_faceadr[i] : model.mesh_faceadr[i] + model.mesh_facenum[i]], faces
        )
    difference = np.abs(quick.astype(int) - exact).mean(-1)
    assert difference.mean() < 4 and (difference > 30).mean() < 0.05
    assert abs(body_pixels(quick[0], "metaworld") - body_pixels(exact[0], "metaworld")) < 0.05 * body_pixels(
        exact[0], "metaworld"
    )


def test_a_mesh_without_per_vertex_normals_is_left_alone():
    from trainer.render import simplify_meshes

    with SegmentRenderer("drawer-open", VideoSpec(96, 96), simplify=False) as renderer:
        model = renderer._model
        biggest = int(np.argmax(model.mesh_facenum))
        first, count = model.mesh_faceadr[biggest], model.mesh_facenum[biggest]
        model.mesh_facenormal[first : first + count] = model.mesh_facenormal[first : first + count][:, ::-1]
        simplify_meshes(model)
        assert model.mesh_facenum[biggest] == count
        assert model.mesh_facenum.sum() < model.mesh_facenum[biggest] + 20_000  # the others were cut
