"""The viser side of the viewer: one or two :class:`~raem_jax.viewer.RunView` drawn in a browser.

:func:`serve` starts a viser server and draws the runs' last step; the GUI panel changes the step
(a slider), how the map's Gaussians are drawn, what is shown, and in a comparison whether the two
runs stand side by side or one at a time. Each change redraws the runs from their
:class:`~raem_jax.viewer.StepView` arrays; nothing here reads the run directory but the captured
images of the views (``frames/rgb``).
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Sequence

import numpy as np

from ._scene import RISK_RANGE, RunView, StepView, check_comparable, colormap, home_camera, side_by_side_offset

__all__ = ["ViewerServer", "check_port", "serve"]

#: How the map's Gaussians can be drawn.
GAUSSIAN_MODES = ("splats", "points, their color", "points, colored by sigma")
SIDE_BY_SIDE = "side by side"
#: The masked Gaussians' color and the mask balls'.
MASK_RGB = (255, 0, 200)
#: Point sizes (diameters, m) of the points modes come from this many sigma bins.
SIGMA_BINS = 8


def check_port(host: str, port: int) -> None:
    """An OSError, one line, when ``port`` on ``host`` cannot be listened on (another server holds it)."""
    if not 0 <= port <= 65535:
        raise ValueError(f"--port {port}: expected a port number from 0 to 65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise OSError(f"--host {host}: unknown host ({e.strerror})") from None
    for family, kind, proto, _, addr in infos:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will: a port in TIME_WAIT is free
            try:
                s.bind(addr)
                s.listen(1)
            except OSError as e:
                raise OSError(f"port {port} on {host} is in use ({e.strerror}); choose another with --port N") from None


def _points_by_sigma(scene, name: str, means, rgb, sigma, visible: bool) -> list:
    """Point clouds of ``means`` in ``rgb``, one per sigma bin, each drawn at twice its bin's median sigma."""
    if len(means) == 0:
        return []
    edges = np.quantile(sigma, np.linspace(0, 1, SIGMA_BINS + 1))
    which = np.clip(np.searchsorted(edges, sigma, side="right") - 1, 0, SIGMA_BINS - 1)
    handles = []
    for b in np.unique(which):
        sel = which == b
        size = float(2.0 * np.median(sigma[sel]))
        handles.append(scene.add_point_cloud(f"{name}/bin{b}", means[sel], rgb[sel], point_size=max(size, 1e-3),
                                             point_shape="circle", precision="float32", visible=visible))  # fmt: skip
    return handles


class ViewerServer:
    """A running viewer: the viser server, its GUI and the runs it draws.

    **Arguments:**

    - ``runs``: one run, or two that share stage 1 (:func:`~raem_jax.viewer.check_comparable`).
    - ``host``, ``port``: where to listen (``port`` must be free: :func:`check_port`).
    """

    def __init__(self, runs: Sequence[RunView], *, host: str = "localhost", port: int = 8080):
        import viser

        if len(runs) not in (1, 2):
            raise ValueError(f"the viewer shows one run or compares two, got {len(runs)}")
        if len(runs) == 2:
            check_comparable(*runs)
        check_port(host, port)
        self.runs = list(runs)
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if port != 0 and self.server.get_port() != port:  # taken between the check and the start: viser moved on
            self.server.stop()
            raise OSError(f"port {port} on {host} is in use; choose another with --port N")
        self._lock = threading.Lock()
        self._handles: list = []
        self.offsets = [np.zeros(3)] + ([side_by_side_offset(*self.runs)] if len(self.runs) == 2 else [])
        self.server.scene.set_up_direction("+z")
        position, look_at = home_camera(self.runs, self.offsets)
        self.server.initial_camera.position, self.server.initial_camera.look_at = tuple(position), tuple(look_at)
        self._gui()
        self.redraw()

    @property
    def port(self) -> int:
        return self.server.get_port()

    def stop(self) -> None:
        self.server.stop()

    # ------------------------------------------------------------------ GUI
    def _gui(self) -> None:
        gui = self.server.gui
        last = max(len(r.steps) for r in self.runs) - 1
        self.step = gui.add_slider("step", min=0, max=last, step=1, initial_value=last, hint="the run's step: 0 is the initial view")
        self.info = gui.add_markdown("")
        if len(self.runs) == 2:
            options = [SIDE_BY_SIDE] + [f"{'AB'[i]}: {r.label}" for i, r in enumerate(self.runs)]
            self.layout = gui.add_dropdown("runs", options, initial_value=SIDE_BY_SIDE, hint="both runs side by side, or one at a time")
        else:
            self.layout = None
        with gui.add_folder("map"):
            self.mode = gui.add_dropdown("Gaussians", GAUSSIAN_MODES, initial_value=GAUSSIAN_MODES[0])
            self.which_map = gui.add_dropdown("map", ("after the step", "before the step"), initial_value="after the step",
                                              hint="before: the map the step's policy scored the candidates on")  # fmt: skip
            self.floor = gui.add_checkbox("floor Gaussians", initial_value=False, hint="the Gaussians the risk leaves out as floor")
        with gui.add_folder("path and mask"):
            self.labels = gui.add_checkbox("waypoint labels", initial_value=True, hint="k: alpha_k (estimated) | d_k (true clearance), m")
            self.balls = gui.add_checkbox("mask balls", initial_value=True, hint="M(p)'s radius around each waypoint")
            self.masked = gui.add_checkbox("masked Gaussians", initial_value=True)
        with gui.add_folder("views"):
            self.cands = gui.add_checkbox("candidates", initial_value=True, hint="colored by score: viridis, yellow the highest")
            self.captured = gui.add_checkbox("captured views", initial_value=True, hint="white: initial, blue: stage 1, orange: stage 2")
            self.images = gui.add_checkbox("captured images", initial_value=False)
        gui.add_markdown(
            f"Risk colors: red alpha_k <= {RISK_RANGE[0]:g} m, green >= {RISK_RANGE[1]:g} m (the big spheres: estimated alpha_k; "
            "the small ones beside them: the true clearance). The chosen view is magenta."
        )
        controls = [self.step, self.mode, self.which_map, self.floor, self.labels, self.balls, self.masked, self.cands, self.captured, self.images]
        for c in controls + ([self.layout] if self.layout is not None else []):
            c.on_update(lambda _: self.redraw())

    # ------------------------------------------------------------------ drawing
    def _shown(self) -> list[int]:
        if self.layout is None or self.layout.value == SIDE_BY_SIDE:
            return list(range(len(self.runs)))
        return [0 if self.layout.value.startswith("A:") else 1]

    def redraw(self) -> None:
        """Draw the shown runs at the slider's step (each at its own last step when it has fewer)."""
        with self._lock, self.server.atomic():
            for h in self._handles:
                h.remove()
            self._handles = []
            lines = []
            for i in self._shown():
                run = self.runs[i]
                s = run.steps[min(int(self.step.value), len(run.steps) - 1)]
                offset = self.offsets[i] if len(self._shown()) == 2 else np.zeros(3)
                self._draw_run(f"/run{i}", run, s, offset)
                lines.append(self._describe(run, s, "AB"[i] + ": " if len(self.runs) == 2 else ""))
            self.info.content = "\n\n".join(lines)

    @staticmethod
    def _describe(run: RunView, s: StepView, head: str) -> str:
        text = f"**{head}{run.label}**, scene {run.scene}: step {s.step}, stage {s.stage}"
        if s.choice is not None:
            text += f"; chose candidate {s.choice} of {len(s.scores)} ({s.policy})"
        if s.mask_radii is not None:
            text += f"; mask of {s.mask_policy}: {len(s.mask_means)} Gaussians"
        if s.fallback:
            text += f" ({s.fallback}: the unmasked score chose)"
        return text + f"; W2 mean {s.w2_mean:.4f} m; {len(s.map.means)} Gaussians"

    def _draw_run(self, root: str, run: RunView, s: StepView, offset) -> None:
        scene, add = self.server.scene, self._handles.append
        add(scene.add_frame(root, show_axes=False, position=tuple(offset)))
        m = s.before if (self.which_map.value == "before the step" and s.before is not None) else s.map
        keep = m.obstacle | bool(self.floor.value)
        means, sigma, rgb, opacity = m.means[keep], m.sigma[keep], m.rgb[keep], m.opacity[keep]
        mode = self.mode.value
        if mode == "splats" and len(means):
            cov = (sigma.astype(np.float32) ** 2)[:, None, None] * np.eye(3, dtype=np.float32)
            add(scene.add_gaussian_splats(f"{root}/map", means, cov, rgb.astype(np.float32) / 255.0, opacity[:, None]))
        elif len(means):
            if mode == GAUSSIAN_MODES[1]:
                colors = rgb
            else:  # magma over log10 sigma, from the map's 2nd to its 98th percentile
                lo, hi = np.log10(np.quantile(sigma, [0.02, 0.98]))
                colors = colormap(np.log10(sigma), float(lo), float(max(hi, lo + 1e-3)), "magma")
            for h in _points_by_sigma(scene, f"{root}/map", means, colors, sigma, True):
                add(h)
        self._draw_path(root, run, s)
        if self.cands.value and s.candidates is not None:
            c = s.candidates
            for j in range(len(c)):
                if j != s.choice:
                    add(scene.add_camera_frustum(f"{root}/candidates/{j}", c.fov, c.aspect, scale=0.15, color=tuple(int(x) for x in c.rgb[j]),
                                                 wxyz=c.wxyz[j], position=c.positions[j], thickness=0.008))  # fmt: skip
        for j in range(len(s.chosen)):
            c = s.chosen
            add(scene.add_camera_frustum(f"{root}/chosen/{j}", c.fov, c.aspect, scale=0.3, color=tuple(int(x) for x in c.rgb[j]),
                                         wxyz=c.wxyz[j], position=c.positions[j], thickness=0.02))  # fmt: skip
        if self.captured.value:
            c = s.captured
            for j in range(len(c) - len(s.chosen)):
                image = None
                if self.images.value and (p := run.frame_image(int(s.captured_frames[j]))) is not None:
                    from PIL import Image

                    image = np.asarray(Image.open(p).convert("RGB"))
                add(scene.add_camera_frustum(f"{root}/captured/{j}", c.fov, c.aspect, scale=0.2, color=tuple(int(x) for x in c.rgb[j]),
                                             wxyz=c.wxyz[j], position=c.positions[j], thickness=0.012, image=image))  # fmt: skip

    def _draw_path(self, root: str, run: RunView, s: StepView) -> None:
        scene, add = self.server.scene, self._handles.append
        p = run.path
        if len(p) > 1:
            seg = np.stack([p[:-1], p[1:]], 1)
            colors = np.stack([s.alpha_rgb[:-1], s.alpha_rgb[1:]], 1)
            add(scene.add_line_segments(f"{root}/path", seg.astype(np.float32), colors, thickness=0.05))
        side = np.array([0.0, 0.0, 0.2])
        for k in range(len(p)):
            add(scene.add_icosphere(f"{root}/waypoints/{k}", radius=0.1, color=tuple(int(x) for x in s.alpha_rgb[k]), position=p[k],
                                    material="toon3", cast_shadow=False))  # fmt: skip
            add(scene.add_icosphere(f"{root}/clearance/{k}", radius=0.05, color=tuple(int(x) for x in run.d_hat_rgb[k]),
                                    position=p[k] + side, material="toon3", cast_shadow=False))  # fmt: skip
            if self.labels.value:
                add(scene.add_label(f"{root}/labels/{k}", f"{k}: {s.alpha[k]:.2f} | {run.d_hat[k]:.2f}", position=p[k] + 2 * side,
                                    font_screen_scale=0.8, anchor="bottom-center"))  # fmt: skip
            if self.balls.value and s.mask_radii is not None and s.mask_radii[k] > 0:
                add(scene.add_icosphere(f"{root}/mask/{k}", radius=float(s.mask_radii[k]), color=MASK_RGB, position=p[k], opacity=0.18,
                                        cast_shadow=False, receive_shadow=False))  # fmt: skip
        if self.masked.value and s.mask_means is not None and len(s.mask_means):
            add(scene.add_point_cloud(f"{root}/masked", s.mask_means, MASK_RGB, point_size=0.03, point_shape="circle", precision="float32"))


def serve(runs: Sequence[RunView], *, host: str = "localhost", port: int = 8080) -> ViewerServer:
    """Start the viewer on ``host:port`` showing ``runs`` (one, or two sharing stage 1); returns it running.

    **Arguments:**

    - ``runs``: from :func:`~raem_jax.viewer.load_run`.
    - ``host``: the interface to listen on (``localhost``: reach it from another machine through ssh
      port forwarding, ``docs/viewer.md``).
    - ``port``: the port; one in use is an OSError naming it (0: any free port, :attr:`ViewerServer.port`).

    **Returns:** :class:`ViewerServer`; call ``stop()`` to end it.
    """
    return ViewerServer(runs, host=host, port=port)

