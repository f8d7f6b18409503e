"""Panda3D's headless renderer (EGL through Mesa): six camera images and instance masks.

One offscreen buffer holds the six colour images stacked, another the six instance masks, each
camera a display region with a lens made from its nuScenes intrinsic; one ``renderFrame`` draws
all twelve. The mask pass draws every agent in a flat colour that encodes its index + 1 (24 bits)
and everything else black, without lighting, texture, fog or multisampling, so ids are exact and
occlusion is the colour pass's own depth test.

The city is built once per renderer (each street, junction and block its own node, so culling
skips what a camera does not see); :meth:`Renderer.set_scene` swaps the agents and the lighting;
:meth:`Renderer.render` poses the ego and the agents at a key frame and returns the pictures.

Panda3D is the project's renderer extra: ``pip install panda3d`` (scripts/setup.sh installs it, and
Debian's libegl1, libgl1, libgl1-mesa-dri and libgbm1 for headless EGL).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.world.agents import CLASSES
from common.world.city import City
from common.world.rig import CAMERAS, intrinsic_for, pose_matrix, sensor_matrix, yaw_quaternion
from common.world.scene import Agent, Lighting, Scene
from common.world.shapes import agent_mesh
from common.world.streets import (
    block_mesh,
    facade_texture,
    furniture_mesh,
    ground_mesh,
    junction_mesh,
    sky_mesh,
    street_mesh,
    traffic_lights_mesh,
)
from common.world.visibility import box_corners, global_to_camera, project_box

NEAR, FAR = 0.3, 1000.0
# panda's camera looks along +y with z up; nuScenes' camera frame is x right, y down, z forward
_PANDA_TO_CAM = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float64)


class RendererUnavailable(RuntimeError):
    """Panda3D or a headless OpenGL display cannot be opened (the message says how to fix it)."""


@dataclass(frozen=True)
class Frame:
    """What the six cameras saw at one key frame."""

    images: np.ndarray  # (6, H, W, 3) uint8 RGB
    masks: np.ndarray  # (6, H, W) int32: agent index + 1, 0 for everything else


def _configure() -> None:
    from panda3d.core import loadPrcFileData

    loadPrcFileData(
        "bevsplit-world",
        "\n".join(
            [
                "load-display p3headlessgl",
                "aux-display p3headlessgl",
                "window-type none",
                "audio-library-name null",
                "framebuffer-multisample 0",
                "sync-video 0",
                "notify-level error",
                # EGL reports its own teardown at exit as errors; nothing is wrong then
                "notify-level-display fatal",
                "notify-level-egldisplay fatal",
                "default-directnotify-level error",
                "textures-power-2 none",
                "model-cache-dir",
            ]
        ),
    )


def _mat4(m: np.ndarray):
    from panda3d.core import LMatrix4f

    return LMatrix4f(*np.asarray(m, np.float64).T.ravel().tolist())  # panda: row vectors


def id_colour(i: int) -> tuple[float, float, float, float]:
    """The mask colour of agent index ``i`` (index + 1 in 24 bits, 0 is the background)."""
    v = i + 1
    return ((v & 255) / 255.0, ((v >> 8) & 255) / 255.0, ((v >> 16) & 255) / 255.0, 1.0)


class Renderer:
    """Renders a city's scenes from the six cameras at ``size_hw`` = (H, W)."""

    def __init__(self, city: City, size_hw: tuple[int, int], *, seed: int = 0) -> None:
        h, w = (int(v) for v in size_hw)
        if h < 16 or w < 16 or h > 2160 or w > 3840:
            raise ValueError(f"image size {h}x{w} is out of range (16x16 to 2160x3840)")
        self.size_hw = (h, w)
        try:
            _configure()
            from panda3d import core as p3
        except ImportError as exc:
            raise RendererUnavailable(
                "the world renderer needs Panda3D: pip install panda3d (scripts/setup.sh does)"
            ) from exc
        self._p3 = p3
        pipe = p3.GraphicsPipeSelection.getGlobalPtr().makeDefaultPipe()
        if pipe is None or not pipe.isValid():
            raise RendererUnavailable(
                "no headless OpenGL display (Panda3D p3headlessgl); install Debian's libegl1, libgl1, "
                "libgl1-mesa-dri and libgbm1 (scripts/setup.sh does)"
            )
        self._engine = p3.GraphicsEngine(pipe)
        self._pipe = pipe
        self.root = p3.NodePath("world")
        self._build_city(city, seed)
        self._agents = self.root.attachNewNode("agents")
        self._lights()
        self._rgb, self._rgb_tex = self._buffer("rgb")
        self._mask, self._mask_tex = self._buffer("mask")
        self._cams = [self._camera(self._rgb, i, mask=False) for i in range(len(CAMERAS))]
        self._mask_cams = [self._camera(self._mask, i, mask=True) for i in range(len(CAMERAS))]
        self._scene: Scene | None = None
        self._nodes: list = []

    # set-up ------------------------------------------------------------------------------------
    def _build_city(self, city: City, seed: int) -> None:
        p3 = self._p3
        rng = np.random.default_rng([seed, 29])
        static = self.root.attachNewNode("static")
        static.attachNewNode(ground_mesh(city).node("ground"))
        for key, edge in city.edges.items():
            static.attachNewNode(street_mesh(city, edge).node(f"street-{key}"))
            m = furniture_mesh(city, edge, rng)
            if not m.empty:
                static.attachNewNode(m.node(f"furniture-{key}"))
        for node in city.nodes:
            static.attachNewNode(junction_mesh(city, node).node(f"junction-{node}"))
            static.attachNewNode(traffic_lights_mesh(city, node).node(f"lights-{node}"))
        tex = p3.Texture("facade")
        img = facade_texture()
        tex.setup2dTexture(img.shape[1], img.shape[0], p3.Texture.TUnsignedByte, p3.Texture.FRgb)
        tex.setRamImageAs(np.ascontiguousarray(img[::-1]).tobytes(), "RGB")
        tex.setWrapU(p3.SamplerState.WMRepeat)
        tex.setWrapV(p3.SamplerState.WMRepeat)
        tex.setMinfilter(p3.SamplerState.FTLinearMipmapLinear)
        buildings = static.attachNewNode("buildings")
        buildings.setTexture(tex)
        n = len(city.xs)
        for i in range(n - 1):
            for j in range(n - 1):
                m = block_mesh(city, i, j, rng)
                if not m.empty:
                    buildings.attachNewNode(m.node(f"block-{i}-{j}"))
        self._sky = self.root.attachNewNode("sky")
        self._sky.setLightOff(1)
        self._sky.setFogOff(1)
        self._sky.setBin("background", 0)
        self._sky.setDepthWrite(False)

    def _lights(self) -> None:
        p3 = self._p3
        self._sun = p3.DirectionalLight("sun")
        self._sun_np = self.root.attachNewNode(self._sun)
        self._ambient = p3.AmbientLight("ambient")
        amb_np = self.root.attachNewNode(self._ambient)
        self.root.setLight(self._sun_np)
        self.root.setLight(amb_np)
        self._fog = p3.Fog("haze")
        self.root.setFog(self._fog)

    def _buffer(self, name: str):
        p3 = self._p3
        h, w = self.size_hw
        fb = p3.FrameBufferProperties()
        fb.setRgbColor(True)
        fb.setRgbaBits(8, 8, 8, 0)
        fb.setDepthBits(24)
        fb.setMultisamples(0)
        props = p3.WindowProperties.size(w, h * len(CAMERAS))
        flags = p3.GraphicsPipe.BFRefuseWindow
        buf = self._engine.makeOutput(self._pipe, name, 0, fb, props, flags)
        if buf is None:
            raise RendererUnavailable(
                f"could not open a {w}x{h * len(CAMERAS)} offscreen buffer (headless EGL)"
            )
        tex = p3.Texture(name)
        buf.addRenderTexture(tex, p3.GraphicsOutput.RTMCopyRam, p3.GraphicsOutput.RTPColor)
        buf.setClearColorActive(True)
        buf.setClearColor((0, 0, 0, 1))
        buf.setClearDepthActive(True)
        buf.getDisplayRegion(0).setActive(False)
        return buf, tex

    def _camera(self, buf, i: int, mask: bool):
        p3 = self._p3
        h, w = self.size_hw
        k = intrinsic_for(CAMERAS[i], self.size_hw)
        lens = p3.PerspectiveLens()
        lens.setFilmSize(w / k[0, 0], h / k[1, 1])
        lens.setFocalLength(1.0)
        # a film offset moves the image the other way: the principal point lands at (cx, cy)
        lens.setFilmOffset((w / 2 - k[0, 2]) / k[0, 0], (k[1, 2] - h / 2) / k[1, 1])
        lens.setNearFar(NEAR, FAR)
        cam = p3.Camera(f"{'mask' if mask else 'rgb'}-{CAMERAS[i].channel}", lens)
        if mask:
            flat = p3.RenderState.make(
                p3.ColorAttrib.makeFlat((0, 0, 0, 1)),
                p3.LightAttrib.makeAllOff(),
                p3.TextureAttrib.makeOff(),
                p3.FogAttrib.makeOff(),
                100,
            )
            cam.setInitialState(flat)
            cam.setTagStateKey("agent")
        cam_np = self.root.attachNewNode(cam)
        n = len(CAMERAS)
        dr = buf.makeDisplayRegion(0, 1, 1 - (i + 1) / n, 1 - i / n)
        dr.setCamera(cam_np)
        dr.setClearDepthActive(True)
        return cam_np

    # scenes -------------------------------------------------------------------------------------
    def set_scene(self, scene: Scene) -> None:
        """Load a scene's agents and lighting (the city stays)."""
        p3 = self._p3
        self._agents.getChildren().detach()
        self._nodes = []
        for cam_np in self._mask_cams:
            cam_np.node().clearTagStates()
        for a in scene.agents:
            mesh = agent_mesh(a.name, a.size, a.colour, rider=a.rider, seed=a.index)
            np_ = self._agents.attachNewNode(mesh.node(f"agent-{a.index}"))
            np_.setTag("agent", str(a.index))
            self._nodes.append(np_)
            state = p3.RenderState.make(p3.ColorAttrib.makeFlat(id_colour(a.index)), 101)
            for cam_np in self._mask_cams:
                cam_np.node().setTagState(str(a.index), state)
        lt = scene.lighting
        el, az = lt.sun_elevation, lt.sun_azimuth
        self._sun.setColor((*lt.sun_rgb, 1))
        self._sun_np.lookAt(-np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), -np.sin(el))
        self._ambient.setColor((lt.ambient, lt.ambient, lt.ambient * 1.05, 1))
        self._fog.setColor(*lt.sky_horizon)
        self._fog.setExpDensity(0.004)
        self._sky.getChildren().detach()
        self._sky.attachNewNode(sky_mesh(lt.sky_top, lt.sky_horizon).node("dome"))
        self._rgb.setClearColor((*lt.sky_horizon, 1))
        self._scene = scene

    def show_city(self, show: bool) -> None:
        """Hide the city (streets, buildings, furniture) to see the agents alone, or show it."""
        static = self.root.find("static")
        if show:
            static.show()
        else:
            static.hide()

    def fill_factors(self) -> dict[str, float]:
        """Per class, the share of its projected box hull its shape covers with nothing in front
        (the median over four headings, mean size, 12 m ahead of CAM_FRONT, the city hidden)."""
        light = Lighting(0.0, 0.8, (1.0, 1.0, 1.0), 0.4, (0.3, 0.5, 0.9), (0.8, 0.8, 0.8))
        previous = self._scene
        k = intrinsic_for(CAMERAS[0], self.size_hw)
        g2c = global_to_camera((0.0, 0.0), 0.0, 0)
        out: dict[str, float] = {}
        self.show_city(False)
        try:
            for name, spec in CLASSES.items():
                ratios = []
                for yaw in (0.0, 0.8, 1.57, 2.4):
                    xy = np.array([[14.0, 0.0]])
                    agent = Agent(
                        0,
                        name,
                        spec.category,
                        spec.mean_wlh,
                        spec.palette[0],
                        xy,
                        np.array([yaw]),
                        np.zeros(1),
                        False,
                        True,
                    )
                    scene = Scene(
                        0,
                        "fill",
                        np.zeros(1, np.int64),
                        np.zeros((1, 2)),
                        np.zeros(1),
                        None,
                        (0, 0, 0, 0),
                        (agent,),
                        light,
                    )
                    self.set_scene(scene)
                    frame = self.render(0)
                    area = project_box(
                        box_corners(agent.centre(0), agent.size, yaw), g2c, k, self.size_hw
                    )[0]
                    if area > 0:
                        ratios.append(float((frame.masks[0] == 1).sum()) / area)
                out[name] = float(np.median(ratios)) if ratios else 1.0
        finally:
            self.show_city(True)
            if previous is not None:
                self.set_scene(previous)
        return out

    def render(self, k: int) -> Frame:
        """The six images and masks of key frame ``k`` of the current scene."""
        if self._scene is None:
            raise RuntimeError("set_scene first")
        s = self._scene
        for a, np_ in zip(s.agents, self._nodes, strict=True):
            np_.setPos(float(a.xy[k, 0]), float(a.xy[k, 1]), 0.0)
            np_.setH(float(np.degrees(a.yaw[k])))
        ego = pose_matrix((*s.ego_xy[k], 0.0), yaw_quaternion(float(s.ego_yaw[k])))
        for i, cam in enumerate(CAMERAS):
            m = ego @ sensor_matrix(cam) @ _PANDA_TO_CAM
            self._cams[i].setMat(_mat4(m))
            self._mask_cams[i].setMat(_mat4(m))
        self._sky.setPos(float(s.ego_xy[k, 0]), float(s.ego_xy[k, 1]), 0.0)
        self._engine.renderFrame()
        return Frame(self._read(self._rgb_tex)[..., :3], self._read_ids(self._mask_tex))

    def _read(self, tex) -> np.ndarray:
        h, w = self.size_hw
        n = len(CAMERAS)
        a = np.frombuffer(memoryview(tex.getRamImageAs("RGB")), np.uint8)
        return a.reshape(n * h, w, 3)[::-1].reshape(n, h, w, 3)

    def _read_ids(self, tex) -> np.ndarray:
        a = self._read(tex).astype(np.int32)
        return a[..., 0] | (a[..., 1] << 8) | (a[..., 2] << 16)

    def close(self) -> None:
        self._engine.removeAllWindows()
