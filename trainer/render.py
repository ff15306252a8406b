"""Re-rendering chosen segments off-screen from the simulator states kept in the buffer.

MuJoCo renders through `MUJOCO_GL=egl` (set in trainer/envs.py): Mesa's software EGL on a
machine without a GPU, NVIDIA's EGL driver on one with. A `SegmentRenderer` owns one
environment (for its model) and one `mujoco.Renderer`; the first render in a process creates
the GL context (0.3-0.9 s), so a renderer is made once and kept.

Visuals are set for speed on a software rasteriser: no multi-sampling (`offsamples = 0`), no
shadows, no reflections; llvmpipe then draws a 224x224 dm_control frame in a few ms.

Meshes are simplified for drawing (`simplify_meshes`). A software rasteriser's cost follows
the triangle count far more than the pixel count: Meta-World's Sawyer arm is ~66k triangles,
most of them smaller than a pixel at 224x224, and drawer-open took ~12 ms a frame (160x160:
~10 ms; no textures: no change; the arm hidden: ~3.4 ms). Each mesh over `min_faces` triangles
is reduced to a tenth of them (at least `min_faces`) by quadric edge collapse
(fast-simplification), and the collapsed vertices are snapped to the mesh's nearest original
vertex, so the new faces index the original vertices and normals: only `mesh_face`,
`mesh_facenormal` (and a textured mesh's `mesh_facetexcoord`) and `mesh_facenum` change, in the renderer's own model, before the GL
context uploads the meshes. drawer-open goes from 67,795 to 8,819 triangles, and a pair of
50-step segments renders in 469 ms instead of 1,054 (`make bench-render`), with a mean absolute
pixel difference under 3 of 255. The renderer's model is never stepped (frames come
from stored states) and has no sensors: collisions use the convex hulls (`mesh_graph`), which
are not touched, and the per-face bounding-volume tree (`mesh_bvh`), now stale, is read only by
ray casts (`mj_ray`), which nothing here does.

Gymnasium environments render through their own `render_mode="rgb_array"` at the video's size,
with their own camera (MuJoCo-based ones only: the frames come from saved states).

Cameras. dm_control: the domain's tracking camera (`side` for walker and cheetah, camera 0
elsewhere). Meta-World: `corner`, which sees the gripper and the object; Meta-World's corner
cameras come out upside down, so their frames are turned 180 degrees.

Videos are H.264 in MP4, yuv420p, with the moov atom first (`-movflags +faststart`), which a
plain `<video>` element plays in current browsers; encoded by imageio-ffmpeg. A segment of H
steps gives exactly H frames, at the task's real-time rate capped at `max_fps`.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np

from .envs import DMControlEnv, GymnasiumEnv, MetaWorldEnv, is_gymnasium, make_env

TRACKING_CAMERAS = {"walker": "side", "cheetah": "side", "hopper": "cam0", "humanoid": "side", "quadruped": "x"}
METAWORLD_CAMERA = "corner"


@dataclass(frozen=True)
class VideoSpec:
    width: int = 224
    height: int = 224
    max_fps: int = 30

    def __post_init__(self) -> None:
        if self.width % 16 or self.height % 16 or not (16 <= self.width <= 1024 and 16 <= self.height <= 1024):
            raise ValueError(f"video size {self.width}x{self.height}: each side a multiple of 16, from 16 to 1024")


def video_fps(env, max_fps: int = VideoSpec.max_fps) -> int:
    """Frames per second of a segment's video: the task's real-time rate, at most `max_fps`."""
    if isinstance(env, DMControlEnv):
        timestep = env._env.control_timestep()
    elif isinstance(env, GymnasiumEnv):
        timestep = env.dt
    else:
        timestep = env.model.opt.timestep * env._env.frame_skip
    return int(min(max_fps, max(1, round(1.0 / timestep))))


def simplify_meshes(model, min_faces: int = 500, keep: float = 0.1) -> tuple[int, int]:
    """Reduce the triangles of `model`'s larger meshes in place for drawing (see the module
    docstring); returns the total triangle count before and after."""
    import fast_simplification
    from scipy.spatial import cKDTree

    before = int(model.mesh_facenum.sum())
    for i in range(model.nmesh):
        count, first = int(model.mesh_facenum[i]), int(model.mesh_faceadr[i])
        target = max(min_faces, int(keep * count))
        if count <= target:
            continue
        faces = model.mesh_face[first : first + count]
        if not np.array_equal(model.mesh_facenormal[first : first + count], faces):
            continue  # normals not laid out per vertex: keep the mesh as it is
        textured = model.mesh_texcoordadr[i] >= 0
        if textured and not np.array_equal(model.mesh_facetexcoord[first : first + count], faces):
            continue  # texture coordinates not laid out per vertex: the same
        start, num_vertices = int(model.mesh_vertadr[i]), int(model.mesh_vertnum[i])
        vertices = model.mesh_vert[start : start + num_vertices].astype(np.float64)
        points, reduced = fast_simplification.simplify(vertices, faces, target_reduction=1.0 - target / count)
        snapped = cKDTree(vertices).query(points)[1][reduced]
        snapped = snapped[
            (snapped[:, 0] != snapped[:, 1]) & (snapped[:, 1] != snapped[:, 2]) & (snapped[:, 0] != snapped[:, 2])
        ]
        if len(snapped) == 0:
            continue
        model.mesh_face[first : first + len(snapped)] = snapped
        model.mesh_facenormal[first : first + len(snapped)] = snapped
        if textured:
            model.mesh_facetexcoord[first : first + len(snapped)] = snapped
        model.mesh_facenum[i] = len(snapped)
    return before, int(model.mesh_facenum.sum())


class SegmentRenderer:
    """Frames of a segment from its per-step simulator states, for one task."""

    def __init__(self, env_name: str, spec: VideoSpec = VideoSpec(), *, simplify: bool = True) -> None:
        import mujoco

        self.spec = spec
        self._flip = False
        if is_gymnasium(env_name):  # through the environment's own render_mode="rgb_array", at the video's size
            self.env = GymnasiumEnv(env_name, 0, render_size=(spec.width, spec.height))
            check_renderable(self.env)
            self.env.reset()  # Gymnasium renders only after a reset
            self.camera = None
            self._model, self._data = self.env.model, self.env.data
            self.fps = video_fps(self.env, spec.max_fps)
            self.step_rate = video_fps(self.env, max_fps=10_000)
            # before the first render, which makes the environment's GL context: no multisampling
            # (4x on llvmpipe made a 224-pixel frame 4-5x dearer) and the simplified meshes uploaded
            self._model.vis.quality.offsamples = 0
            self.triangles = simplify_meshes(self._model) if simplify else (int(self._model.mesh_facenum.sum()),) * 2
            self.env.render()  # its viewer is made at the first render: then its scene is made plain
            self._plain_scene()
            self._renderer = None
            return
        self.env = make_env(env_name, seed=0)
        if isinstance(self.env, DMControlEnv):
            physics = self.env.physics
            self._model, self._data = physics.model.ptr, physics.data.ptr
            domain = env_name.split("_")[0]
            camera = TRACKING_CAMERAS.get(domain)
            names = [physics.model.id2name(i, "camera") for i in range(physics.model.ncam)]
            self.camera = camera if camera in names else (0 if names else -1)
        elif isinstance(self.env, MetaWorldEnv):
            self._model, self._data = self.env.model, self.env.data
            self.camera, self._flip = METAWORLD_CAMERA, True
        else:  # pragma: no cover - make_env only makes the two
            raise TypeError(f"no renderer for {type(self.env).__name__}")
        self.fps = video_fps(self.env, spec.max_fps)
        self.step_rate = video_fps(self.env, max_fps=10_000)  # env steps per second of simulated time
        self._model.vis.quality.offsamples = 0
        self._model.vis.global_.offwidth = max(self._model.vis.global_.offwidth, spec.width)
        self._model.vis.global_.offheight = max(self._model.vis.global_.offheight, spec.height)
        self.triangles = simplify_meshes(self._model) if simplify else (int(self._model.mesh_facenum.sum()),) * 2
        self._renderer = mujoco.Renderer(self._model, spec.height, spec.width)
        self._scene_flags = {mujoco.mjtRndFlag.mjRND_SHADOW: 0, mujoco.mjtRndFlag.mjRND_REFLECTION: 0}

    def frames(self, sim_states: np.ndarray) -> np.ndarray:
        """[H, height, width, 3] uint8 frames, one per simulator state."""
        out = np.empty((len(sim_states), self.spec.height, self.spec.width, 3), np.uint8)
        if isinstance(self.env, GymnasiumEnv):
            for i, state in enumerate(sim_states):
                self.env.set_sim_state(state)
                out[i] = _fit(np.asarray(self.env.render()), self.spec)
            return out
        for i, state in enumerate(sim_states):
            self.env.set_sim_state(state)
            self._renderer.update_scene(self._data, camera=self.camera)
            for flag, value in self._scene_flags.items():
                self._renderer.scene.flags[flag] = value
            frame = self._renderer.render()
            out[i] = frame[::-1, ::-1] if self._flip else frame
        return out

    def _plain_scene(self) -> None:
        """No shadows or reflections in the Gymnasium environment's own viewer (made at its first render)."""
        viewer = getattr(getattr(self.env._env.unwrapped, "mujoco_renderer", None), "viewer", None)
        scene = getattr(viewer, "scn", None)
        if scene is not None:
            import mujoco

            scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def close(self) -> None:
        renderer, self._renderer = getattr(self, "_renderer", None), None
        if renderer is not None:
            renderer.close()
        if isinstance(getattr(self, "env", None), GymnasiumEnv):
            self.env.close()

    def __enter__(self) -> SegmentRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_renderable(env) -> None:
    """A clear error, before anything is asked, for an environment whose segments cannot be rendered
    from their saved states (a Gymnasium environment not built on MuJoCo, or without rgb_array)."""
    if not isinstance(env, GymnasiumEnv):
        return
    if not env.renderable:
        raise ValueError(
            f"{env.name!r} is not MuJoCo-based: its pairs cannot be rendered from saved states. Train it "
            "with the in-process teacher (no --server), or bring a MuJoCo environment "
            "(gymnasium.envs.mujoco.MujocoEnv)"
        )
    modes = env._env.metadata.get("render_modes", [])
    if "rgb_array" not in modes:
        raise ValueError(f"{env.name!r} cannot render off-screen: its render modes are {modes}, not rgb_array")


def _fit(frame: np.ndarray, spec: VideoSpec) -> np.ndarray:
    """A frame at the video's size (nearest pixel), for an environment that renders at its own."""
    if frame.shape[:2] == (spec.height, spec.width):
        return frame[..., :3]
    rows = (np.arange(spec.height) * frame.shape[0] / spec.height).astype(int)
    columns = (np.arange(spec.width) * frame.shape[1] / spec.width).astype(int)
    return frame[rows][:, columns, :3]


def encode_mp4(frames: np.ndarray, fps: int) -> bytes:
    """H.264/MP4 (yuv420p, moov first) of [N, H, W, 3] uint8 frames; one output frame per input."""
    import imageio_ffmpeg

    height, width = frames.shape[1:3]
    fd, path = tempfile.mkstemp(suffix=".mp4")
    os.close(fd)
    try:
        writer = imageio_ffmpeg.write_frames(
            path,
            (width, height),
            fps=fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            quality=None,
            macro_block_size=16,
            ffmpeg_log_level="error",
            output_params=["-movflags", "+faststart", "-preset", "veryfast", "-crf", "23", "-g", str(len(frames))],
        )
        writer.send(None)
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()
        with open(path, "rb") as handle:
            return handle.read()
    finally:
        os.unlink(path)


def decode_frames(data: bytes) -> np.ndarray:
    """Every frame of an encoded video, [N, H, W, 3] uint8 (for tests and checks)."""
    import imageio_ffmpeg

    fd, path = tempfile.mkstemp(suffix=".mp4")
    with os.fdopen(fd, "wb") as handle:
        handle.write(data)
    try:
        reader = imageio_ffmpeg.read_frames(path, pix_fmt="rgb24")
        meta = reader.__next__()
        width, height = meta["size"]
        frames = [np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader]
        return np.stack(frames) if frames else np.zeros((0, height, width, 3), np.uint8)
    finally:
        os.unlink(path)
