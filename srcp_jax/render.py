"""Offscreen renders of the arm tracking a trajectory: one panel per episode, side by side.

    from srcp_jax import render
    render.render_episodes({"baseline": log_base, "SRCP": log_policy}, "tracking.gif")

Each panel shows the nominal (rigid, vendor) MJCF of the arm posed at the logged encoder
positions ``q_obs`` at each 20 Hz point, a translucent blue "ghost" of the arm at the reference
``q_ref``, the reference end-effector path as small blue spheres, the current reference EE point
as a green sphere and the last 1 s of the observed EE path in yellow. A label gives the panel's
name, the time and the current EE error. Panels are concatenated horizontally and written as a
GIF with Pillow (and as an mp4 where an ffmpeg binary exists: on PATH, or from the optional
`imageio-ffmpeg` package).

OpenGL backend: ``MUJOCO_GL`` (egl | osmesa | glfw) is honoured if set. Otherwise EGL and then
OSMesa are tried, each in a short subprocess first (a failed PyOpenGL platform cannot be
un-imported, so probing in-process would block the fallback); the first that renders is used for
the rest of the process. Mesa's EGL renders on the CPU (llvmpipe) without a GPU or a display.
If neither works, `RenderBackendError` names the missing system packages.

MuJoCo picks its GL backend when ``mujoco`` is first imported, from ``MUJOCO_GL`` at that time
(unset: GLFW, which needs a display). This module is usually imported after ``mujoco``, so it
builds ``mujoco.Renderer`` with the chosen backend's ``GLContext`` class put in the renderer
module's ``gl_context`` for the duration of the constructor only.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from typing import Mapping, Optional, Sequence

import mujoco
import numpy as np

from srcp_jax import evaluation as ev
from srcp_jax import model as model_lib

BACKENDS = ("egl", "osmesa")  # tried in this order when MUJOCO_GL is not set
INSTALL_HINT = ("install a software OpenGL library: Mesa's EGL (Debian/Ubuntu: "
                "`apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri`) or OSMesa "
                "(`apt-get install libosmesa6`), or set MUJOCO_GL to a backend that works here")
DT = 0.05  # the 20 Hz reference / policy rate

# Default view: from the front-left of the robot, looking at the left arm's workspace.
DEFAULT_CAMERA = {"lookat": (0.35, 0.30, 0.30), "distance": 1.7, "azimuth": 150.0, "elevation": -25.0}

_ARM_RGBA = (0.72, 0.12, 0.10, 1.0)  # Baxter red
_GHOST_RGBA = (0.25, 0.55, 1.0, 0.25)
_GHOST_INFLATE = 0.004  # m added to the ghost's capsule radii (no z-fighting where it overlaps the arm)
_TRAIL_RGBA = (1.0, 0.72, 0.0, 1.0)
_PATH_RGBA = (0.25, 0.55, 1.0, 0.9)
_TARGET_RGBA = (0.1, 0.9, 0.2, 1.0)
_STATIC_RGBA = {"torso": (0.25, 0.25, 0.28, 1.0), "pedestal": (0.2, 0.2, 0.22, 1.0),
                "table": (0.55, 0.42, 0.28, 1.0)}
_PATH_MARKERS = 50  # at most this many spheres on the reference EE path (each costs ~0.2 ms a frame on llvmpipe)
_TRAIL_POINTS = 20  # the observed EE path of the last 1 s
_FLOOR_Z = model_lib.TABLE_TOP_Z - 0.53  # the table top is 0.53 m above the floor

_PROBE = r"""
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos="0 0 2"/>'
                                   '<geom type="sphere" size="0.5"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 16, 16)
r.update_scene(d)
img = r.render()
r.close()
assert img.shape == (16, 16, 3) and img.max() > 0, "rendered an empty image"
print("ok")
"""


class RenderBackendError(RuntimeError):
    """No offscreen OpenGL backend works (the message says what to install)."""


_backend: Optional[str] = None  # chosen once per process


def _probe(name: str, timeout: float = 120.0) -> Optional[str]:
    """None if MuJoCo renders with backend `name` in a fresh interpreter, else the error's last line."""
    env = dict(os.environ, MUJOCO_GL=name, PYOPENGL_PLATFORM=name)
    try:
        p = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
                           timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"{type(e).__name__}: {e}"
    if p.returncode == 0 and p.stdout.strip().endswith("ok"):
        return None
    lines = [ln for ln in (p.stderr or p.stdout).strip().splitlines() if ln.strip()]
    return lines[-1].strip() if lines else f"exit status {p.returncode}"


def gl_backend() -> str:
    """The OpenGL backend for offscreen rendering in this process (see the module docstring)."""
    global _backend
    if _backend is not None:
        return _backend
    env = os.environ.get("MUJOCO_GL", "").strip().lower()
    if env:
        if env not in ("egl", "osmesa", "glfw"):
            raise RenderBackendError(f"MUJOCO_GL={env!r}: offscreen rendering needs egl, osmesa or glfw")
        _backend = env
        return env
    # PyOpenGL fixes its platform at first import; if something already chose one, only it can work.
    committed = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    candidates = [committed] if committed in BACKENDS else list(BACKENDS)
    errors = {}
    for name in candidates:
        err = _probe(name)
        if err is None:
            _backend = name
            return name
        errors[name] = err
    tried = "; ".join(f"{k}: {v}" for k, v in errors.items())
    raise RenderBackendError(f"no offscreen OpenGL backend works (tried {tried}). To render, {INSTALL_HINT}.")


def _context_class(name: str):
    try:
        if name == "egl":
            from mujoco.egl import GLContext
        elif name == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
    except Exception as e:  # PyOpenGL raises AttributeError, not ImportError, when the library is missing
        raise RenderBackendError(f"cannot load the {name} OpenGL backend ({type(e).__name__}: {e}). "
                                 f"To render, {INSTALL_HINT}.") from None
    return GLContext


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A `mujoco.Renderer` on the backend `gl_backend()` chose."""
    name = gl_backend()
    cls = _context_class(name)
    glc = getattr(sys.modules.get(mujoco.Renderer.__module__), "gl_context", None)
    try:
        if glc is None or getattr(glc, "GLContext", None) is cls:
            return mujoco.Renderer(model, height, width)
        saved = glc.GLContext
        glc.GLContext = cls
        try:
            return mujoco.Renderer(model, height, width)
        finally:
            glc.GLContext = saved
    except RenderBackendError:
        raise
    except Exception as e:
        raise RenderBackendError(f"cannot create an offscreen {name} OpenGL context "
                                 f"({type(e).__name__}: {e}). To render, {INSTALL_HINT}.") from None


# ----------------------------------------------------------------------------------------------
# Scene


def _camera(camera, model: mujoco.MjModel) -> mujoco.MjvCamera:
    if isinstance(camera, mujoco.MjvCamera):
        return camera
    cam = mujoco.MjvCamera()
    if camera is None or isinstance(camera, Mapping):
        spec = dict(DEFAULT_CAMERA)
        if camera is not None:
            unknown = set(camera) - set(DEFAULT_CAMERA)
            if unknown:
                raise ValueError(f"unknown camera keys {sorted(unknown)}; use {sorted(DEFAULT_CAMERA)}")
            spec.update(camera)
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = np.asarray(spec["lookat"], dtype=float)
        cam.distance = float(spec["distance"])
        cam.azimuth = float(spec["azimuth"])
        cam.elevation = float(spec["elevation"])
        return cam
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) if isinstance(camera, str) else int(camera)
    if not 0 <= cid < model.ncam:
        raise ValueError(f"camera {camera!r} is not in the model (it has {model.ncam} cameras)")
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = cid
    return cam


def scene_model(gripper: bool = False, width: int = 640, height: int = 480) -> mujoco.MjModel:
    """The nominal MJCF, coloured for display, with an offscreen buffer of at least width x height."""
    m = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(model_lib.ArmParams(gripper=gripper)),
                                      "nominal model (render)")
    m.vis.global_.offwidth = max(int(width), m.vis.global_.offwidth)
    m.vis.global_.offheight = max(int(height), m.vis.global_.offheight)
    m.vis.headlight.ambient[:] = (0.35, 0.35, 0.35)
    m.vis.headlight.diffuse[:] = (0.65, 0.65, 0.65)
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        m.geom_rgba[g] = _STATIC_RGBA.get(name, _ARM_RGBA)
    return m


def _add_geom(scene: mujoco.MjvScene, gtype, size, pos, rgba, mat=None) -> bool:
    if scene.ngeom >= scene.maxgeom:
        return False
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], int(gtype), np.asarray(size, dtype=float),
                        np.asarray(pos, dtype=float), np.eye(3).ravel() if mat is None else mat,
                        np.asarray(rgba, dtype=np.float32))
    scene.ngeom += 1
    return True


class ArmRenderer:
    """Renders the nominal arm at given joint positions (one `mujoco.Renderer`, reused)."""

    def __init__(self, width: int = 320, height: int = 240, camera=None, gripper: bool = False):
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.model = scene_model(gripper, self.width, self.height)
        self.idx = model_lib.arm_index(self.model)
        self.site = self.idx.tip_site if gripper else self.idx.hand_site
        self.data = mujoco.MjData(self.model)
        self.ghost_data = mujoco.MjData(self.model)
        self.camera = _camera(camera, self.model)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 1  # the arm's capsules are in group 3 (hidden by default)
        self._perturb = mujoco.MjvPerturb()
        self.renderer = make_renderer(self.model, self.height, self.width)
        self.backend = gl_backend()

    def ee(self, q: np.ndarray) -> np.ndarray:
        """(T, 3) EE-point positions at joint positions q (T, 7) (nominal forward kinematics)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        out = np.empty((q.shape[0], 3))
        d = mujoco.MjData(self.model)
        for t in range(q.shape[0]):
            d.qpos[self.idx.link_qpos] = q[t]
            mujoco.mj_kinematics(self.model, d)
            out[t] = d.site_xpos[self.site]
        return out

    def render(self, q, q_ghost=None, path=None, target=None, trail=None,
               trail_rgba=_TRAIL_RGBA) -> np.ndarray:
        """(height, width, 3) uint8 image of the arm at q (7,), optionally with a translucent ghost
        at q_ghost, small spheres at `path` (N, 3), a target sphere and a trail (M, 3)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joint positions must be 7 finite numbers, got {q!r}")
        self.data.qpos[self.idx.link_qpos] = q
        mujoco.mj_kinematics(self.model, self.data)
        r = self.renderer
        r.update_scene(self.data, camera=self.camera, scene_option=self.option)
        scene = r.scene
        _add_geom(scene, mujoco.mjtGeom.mjGEOM_PLANE, (3.0, 3.0, 0.05), (0.3, 0.3, _FLOOR_Z), (0.82, 0.82, 0.8, 1))
        if q_ghost is not None:
            self.ghost_data.qpos[self.idx.link_qpos] = np.asarray(q_ghost, dtype=float)
            mujoco.mj_kinematics(self.model, self.ghost_data)
            n0 = scene.ngeom
            mujoco.mjv_addGeoms(self.model, self.ghost_data, self.option, self._perturb,
                                int(mujoco.mjtCatBit.mjCAT_DYNAMIC), scene)
            for i in range(n0, scene.ngeom):
                scene.geoms[i].rgba[:] = _GHOST_RGBA
                scene.geoms[i].size[0] += _GHOST_INFLATE
                scene.geoms[i].segid = -1
        for p in (() if path is None else path):
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (0.007, 0, 0), p, _PATH_RGBA)
        for p in (() if trail is None else trail):
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (0.009, 0, 0), p, trail_rgba)
        if target is not None:
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (0.022, 0, 0), target, _TARGET_RGBA)
        return r.render().copy()

    def close(self) -> None:
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


# ----------------------------------------------------------------------------------------------
# Episodes -> frames -> file

def _as_panels(logs, reference) -> list[dict]:
    if isinstance(logs, (ev.EpisodeLog, np.ndarray)):
        logs = [logs]
    items = list(logs.items()) if isinstance(logs, Mapping) else [(str(i), v) for i, v in enumerate(logs)]
    if not items:
        raise ValueError("nothing to render: no episodes given")
    panels = []
    for label, item in items:
        if isinstance(item, ev.EpisodeLog):
            n = int(item.n_reached)
            q, q_ref, aborted = np.asarray(item.q_obs, float)[:n], np.asarray(item.q_ref, float), item.aborted
        else:
            q, q_ref, aborted = np.asarray(item, dtype=float), None, False
            if q.ndim != 2 or q.shape[1] != 7:
                raise ValueError(f"panel {label!r}: joint positions must have shape (T, 7), got {q.shape}")
            ok = np.all(np.isfinite(q), axis=1)
            n = int(np.argmin(ok)) if not ok.all() else q.shape[0]  # stop at the first non-finite row
            q = q[:n]
        if reference is not None:
            q_ref = np.asarray(reference, dtype=float)
        if q.shape[0] < 1 or not np.all(np.isfinite(q)):
            raise ValueError(f"panel {label!r}: no finite joint positions to render")
        if q_ref is not None and (q_ref.ndim != 2 or q_ref.shape[1] != 7 or not np.all(np.isfinite(q_ref))):
            raise ValueError(f"panel {label!r}: the reference must be finite with shape (T, 7), got {q_ref.shape}")
        panels.append({"label": str(label), "q": q, "q_ref": q_ref, "aborted": bool(aborted)})
    return panels


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed-size bitmap font
        return ImageFont.load_default()


def _label(img: np.ndarray, lines: Sequence[str], font) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    dr = ImageDraw.Draw(im)
    y = 2
    for ln in lines:
        dr.text((4, y), ln, fill=(255, 255, 255), font=font, stroke_width=1, stroke_fill=(0, 0, 0))
        box = dr.textbbox((4, y), ln, font=font)
        y = box[3] + 2
    return np.array(im)


def render_frames(logs, *, width: int = 320, height: int = 240, camera=None, reference=None,
                  ghost: bool = True, ee_path: bool = True, labels: bool = True, stride: int = 1,
                  max_frames: Optional[int] = None, gripper: bool = False, dt: float = DT) -> np.ndarray:
    """(F, height, width * n_panels, 3) uint8 frames, one per `stride`-th 20 Hz point.

    logs: {label: EpisodeLog | (T, 7) joint positions}, or a list of them (labels "0", "1", ...).
    EpisodeLogs are drawn at `q_obs` (up to `n_reached`) with their own `q_ref` as the reference;
    plain arrays have no reference unless `reference` (T, 7) is given. A panel whose episode is
    shorter (aborted) holds its last pose. `max_frames` keeps the first that many frames."""
    if int(stride) < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    panels = _as_panels(logs, reference)
    T = max(max(p["q"].shape[0] for p in panels),
            max((p["q_ref"].shape[0] for p in panels if p["q_ref"] is not None), default=0))
    times = list(range(0, T, int(stride)))
    if max_frames is not None:
        times = times[: int(max_frames)]
    font = _font(max(9, min(16, height // 14)))
    frames = np.empty((len(times), height, width * len(panels), 3), dtype=np.uint8)
    with ArmRenderer(width, height, camera, gripper) as ar:
        for k, p in enumerate(panels):
            p_obs = ar.ee(p["q"])
            p_ref = ar.ee(p["q_ref"]) if p["q_ref"] is not None else None
            path = None
            if ee_path and p_ref is not None:
                path = p_ref[:: max(1, -(-len(p_ref) // _PATH_MARKERS))]
            for f, t in enumerate(times):
                to = min(t, p["q"].shape[0] - 1)
                tr_ = min(t, p_ref.shape[0] - 1) if p_ref is not None else None
                img = ar.render(p["q"][to], q_ghost=(p["q_ref"][tr_] if (ghost and p_ref is not None) else None),
                                path=path, target=(p_ref[tr_] if p_ref is not None else None),
                                trail=(p_obs[max(0, to + 1 - _TRAIL_POINTS): to + 1] if ee_path else None))
                if labels:
                    lines = [p["label"] + (" (aborted)" if p["aborted"] and t > to else ""), f"t {t * dt:5.2f} s"]
                    if p_ref is not None:
                        lines[-1] += f"  EE err {np.linalg.norm(p_obs[to] - p_ref[tr_]) * 100:4.1f} cm"
                    img = _label(img, lines, font)
                if k > 0:
                    img[:, 0] = 255  # divider between panels
                frames[f, :, k * width:(k + 1) * width] = img
    return frames


def ffmpeg_executable() -> Optional[str]:
    """An ffmpeg binary: on PATH, else the one shipped by the optional `imageio-ffmpeg` package."""
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:
        return None


def write_animation(frames: np.ndarray, path: str, fps: float = 20.0) -> str:
    """Write (F, H, W, 3) uint8 frames to `path`: .gif (Pillow) or .mp4 (ffmpeg, H.264)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or frames.shape[0] == 0:
        raise ValueError(f"frames must be a non-empty uint8 array (F, H, W, 3), got {frames.dtype} {frames.shape}")
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    ext = os.path.splitext(path)[1].lower()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if ext == ".gif":
        from PIL import Image

        ims = [Image.fromarray(f) for f in frames]
        # Pillow merges identical consecutive frames (adding their durations); labels carry the time,
        # so labelled frames always differ.
        ims[0].save(path, save_all=True, append_images=ims[1:], duration=max(20, int(round(1000.0 / fps))),
                    loop=0, optimize=False)
        return path
    if ext == ".mp4":
        exe = ffmpeg_executable()
        if exe is None:
            raise RuntimeError("no mp4 writer: install ffmpeg (`apt-get install ffmpeg`) or "
                               "`pip install imageio-ffmpeg`; or write a .gif")
        h, w = frames.shape[1:3]
        cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
               "-r", f"{fps:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264",
               "-pix_fmt", "yuv420p", "-movflags", "+faststart", path]
        p = subprocess.run(cmd, input=np.ascontiguousarray(frames).tobytes(), capture_output=True)
        if p.returncode != 0:
            raise RuntimeError(f"ffmpeg failed writing {path}: {p.stderr.decode(errors='replace').strip()}")
        return path
    raise ValueError(f"unsupported animation format {ext!r} for {path}; use .gif or .mp4")


def render_episodes(logs, path: str, fps: float = 20.0, width: int = 320, height: int = 240, camera=None,
                    *, mp4: Optional[bool] = False, **kw) -> dict:
    """Render episodes side by side (see `render_frames`, whose keywords `kw` takes) and write `path`
    (.gif or .mp4). mp4=None also writes `<path stem>.mp4` if an ffmpeg exists, True requires it.

    fps=20 plays the 20 Hz points in real time (with stride s, use 20/s). Returns
    {"path", "mp4", "frames" (F, H, W, 3) uint8, "n_frames", "bytes", "backend"}."""
    frames = render_frames(logs, width=width, height=height, camera=camera, **kw)
    write_animation(frames, path, fps)
    mp4_path = None
    if mp4 or (mp4 is None and ffmpeg_executable() is not None):
        mp4_path = os.path.splitext(path)[0] + ".mp4"
        if mp4_path != path:
            write_animation(frames, mp4_path, fps)
    return {"path": path, "mp4": mp4_path, "frames": frames, "n_frames": int(frames.shape[0]),
            "bytes": os.path.getsize(path), "backend": gl_backend()}
