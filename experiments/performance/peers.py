"""Peers for ``ivrom bench``: other volume renderers timed on the paper workload beside IVROM.

One peer so far, VTK's ``vtkFixedPointVolumeRayCastMapper`` (shaded, offscreen), installed with
the optional extra ``peers`` (``pip install -e '.[peers]'``). It runs in a worker process of its
own that answers one JSON request a line (:class:`VtkPeer`), so that a VTK crash, an OpenGL
context that cannot be made or a hang cannot take the bench down with it, and so that its peak
RSS is VTK's own. The bench child (:mod:`experiments.performance.bench`, ``peers``) renders IVROM's
``blinn-phong`` and ``ivrom`` frames and asks the worker for VTK's frame of the same view in
turn, view after view, repeat after repeat: the two sides alternate on one machine whose load
changes.

What VTK is given (:func:`vtk_setup`, all derived from the scene):

- the scalar volume as 16-bit unsigned integers (the fixed-point mapper's native type; the
  phantom's 12-bit values are rounded to integers, other ranges mapped affinely onto 0 … 65535
  with the transfer function's control points), voxel centres where IVROM puts them;
- opacity ``1 − exp(−σ_t u)`` per unit distance ``u`` (the smallest voxel spacing), sampled
  along each piece of the transfer function, so that VTK's opacity correction reproduces
  Beer–Lambert at its sample distance; colour the albedo at the control points;
- shading on: ambient ``1 − w``, diffuse ``w``, specular ``w`` (white, as VTK's specular is)
  with power ``ivrom.specular_exponent``, ``w = w_direct / 2`` (eq. (10)'s weight at half the
  largest gradient; VTK's shading has no per-voxel weight), two-sided as ``|N·l|`` is; one
  directional light along ``light.direction``, the irradiance's colour;
- IVROM's orthographic camera for each view (:meth:`ivrom.scene.Scene.view`, placed and clipped
  as :func:`ivrom.frames.mitsuba_transforms` places Mitsuba's sensor), the same image size, one
  ray per pixel, samples ``ivrom.sample_spacing`` voxels apart along the ray, automatic
  sample-distance adjustment off, as many threads as IVROM uses.

Differences that remain are VTK's own: it casts rays (IVROM shears and warps slices), leaps
over empty space with a min-max volume, stops a ray once its transmittance falls below
255/32767 ≈ 0.008 (IVROM below ``ivrom.early_termination``, 1e-5), quantizes normals and shades
voxels of zero gradient with the ambient term alone, and spans the volume from the first voxel
centre to the last (IVROM's box reaches the voxels' faces). Timings are of the frame only: VTK's
first render, which computes and encodes the gradients, is its preprocessing.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import re
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PeerFailed", "VtkPeer", "one_line", "vtk_missing", "vtk_setup"]

#: Seconds a request to the VTK worker may take before the peer is given up.
REQUEST_TIMEOUT_S = 900.0
#: Pieces each linear piece of the transfer function is cut into for VTK's opacity.
OPACITY_PIECES = 8
_ESCAPES = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def one_line(text: str, limit: int = 300) -> str:
    """``text`` on one line, its whitespace collapsed, its end kept within ``limit`` chars
    (VTK's log colours its lines with terminal escapes: they go too)."""
    flat = " ".join(_ESCAPES.sub("", str(text)).split())
    return flat if len(flat) <= limit else "…" + flat[-(limit - 1) :]


def vtk_missing() -> str | None:
    """Why VTK cannot be a peer here without starting anything, or ``None``."""
    if importlib.util.find_spec("vtk") is None:
        return "vtk is not installed (pip install -e '.[peers]')"
    return None


# -- what VTK is given -----------------------------------------------------------------------
def _unsigned(v: np.ndarray) -> tuple[np.ndarray, float, float]:
    """``v`` as uint16 and the map ``u = (v − offset)·scale`` that made it."""
    lo, hi = float(v.min()), float(v.max())
    if lo >= 0.0 and hi <= 65535.0:
        offset, scale = 0.0, 1.0
    else:
        offset, scale = lo, (65535.0 / (hi - lo) if hi > lo else 1.0)
    out = np.empty(v.shape, dtype=np.uint16)
    # Slabs of slices: a whole float64 temporary would double the paper volume's footprint.
    for k in range(0, v.shape[0], 32):
        chunk = (np.asarray(v[k : k + 32], dtype=np.float64) - offset) * scale
        out[k : k + 32] = np.clip(np.rint(chunk), 0.0, 65535.0)
    return out, offset, scale


def _opacity_points(values, sigma_t, unit: float) -> list[list[float]]:
    """``[value, opacity per unit distance]`` along the transfer function's pieces."""
    xs = [float(values[0])]
    for a, b in itertools.pairwise(values):
        xs.extend(np.linspace(float(a), float(b), OPACITY_PIECES + 1)[1:].tolist())
    sig = np.interp(xs, values, sigma_t)
    return [[x, float(1.0 - np.exp(-s * unit))] for x, s in zip(xs, sig, strict=True)]


def vtk_setup(scenes: list, volume: np.ndarray, folder: Path) -> dict[str, Any]:
    """The worker's ``setup`` request for ``scenes`` (one per view, same volume and transfer
    function), writing the uint16 volume into ``folder``.

    Parameters
    ----------
    scenes : list of ivrom.scene.Scene
        One scene per view.
    volume : ndarray, shape (nz, ny, nx)
        The scalar volume IVROM renders.
    folder : Path
        Where ``volume.npy``, the uint16 copy the worker loads, is written.

    Returns
    -------
    dict
        The request: volume file, geometry, transfer function, shading, light, image size, sample
        distance, threads and one camera per view.
    """
    from ivrom.compositing import resolve_threads
    from ivrom.frames import mitsuba_transforms
    from ivrom.presets import resolve_transfer

    base = scenes[0]
    geometry = base.geometry(tuple(volume.shape))
    transfer = resolve_transfer(base, volume)
    u, offset, scale = _unsigned(volume)
    path = folder / "volume.npy"
    np.save(path, u)
    del u
    values = [(float(x) - offset) * scale for x in transfer.values]
    spacing = geometry.spacing_xyz
    unit = float(spacing.min())
    w = float(np.clip(0.5 * base.ivrom.w_direct, 0.0, 1.0))
    irradiance = np.asarray(base.light.irradiance, dtype=float)
    views = []
    for scene in scenes:
        view = scene.view(geometry)
        tr = mitsuba_transforms(view, geometry)
        views.append(
            {
                "position": tr["sensor"][:3, 3].tolist(),
                "up": view.up.tolist(),
                "parallel_scale": 0.5 * view.extent * view.height / view.width,
                "clipping": [float(tr["near_clip"]), float(tr["far_clip"])],
            }
        )
    return {
        "cmd": "setup",
        "volume": str(path),
        "spacing_xyz": spacing.tolist(),
        "origin_xyz": (geometry.box_min + 0.5 * spacing).tolist(),
        "value_map": {"offset": offset, "scale": scale},
        "opacity": _opacity_points(values, transfer.sigma_t, unit),
        "opacity_unit_distance": unit,
        "colour": [[x, *map(float, a)] for x, a in zip(values, transfer.albedo, strict=True)],
        "shading": {
            "ambient": 1.0 - w,
            "diffuse": w,
            "specular": w,
            "specular_power": float(base.ivrom.specular_exponent),
        },
        "light_direction": base.light_direction.tolist(),
        "light_colour": (irradiance / max(float(irradiance.max()), 1e-30)).tolist(),
        "image": [base.camera.width, base.camera.height],
        "sample_distance": float(base.ivrom.sample_spacing) * unit,
        "threads": resolve_threads(base.ivrom.threads),
        "views": views,
    }


# -- the client --------------------------------------------------------------------------------
class PeerFailed(RuntimeError):
    """The peer's worker failed, died or did not answer in time."""


class VtkPeer:
    """A VTK worker process and its one-line JSON requests.

    The worker runs ``experiments/performance/peers.py`` as a script (``python -P``), so it loads
    numpy and VTK and nothing of ivrom: its RSS is the peer's.
    """

    #: The worker's command line; a class attribute so that a test can start one that fails.
    command = (sys.executable, "-P", str(Path(__file__).resolve()), "--vtk-worker")

    def __init__(self, timeout: float = REQUEST_TIMEOUT_S):
        self.timeout = timeout
        self._stderr = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            list(self.command),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            bufsize=0,
        )
        self._buffer = b""

    def _stderr_tail(self) -> str:
        self._stderr.seek(0)
        lines = [ln for ln in self._stderr.read().decode(errors="replace").splitlines() if ln]
        return lines[-1] if lines else ""

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one request, wait for its answer; :class:`PeerFailed` on any failure."""
        try:
            self.proc.stdin.write((json.dumps(message) + "\n").encode())
        except (BrokenPipeError, OSError) as e:
            raise PeerFailed(self._died(f"could not send {message['cmd']!r}: {e}")) from e
        deadline = time.monotonic() + self.timeout
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                self._end()
                raise PeerFailed(f"vtk worker: no answer to {message['cmd']!r} in {self.timeout} s")
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                chunk = os.read(fd, 1 << 16)
                if not chunk:
                    raise PeerFailed(self._died(f"vtk worker ended during {message['cmd']!r}"))
                self._buffer += chunk
        line, self._buffer = self._buffer.split(b"\n", 1)
        answer = json.loads(line)
        if "error" in answer:
            raise PeerFailed(f"vtk {message['cmd']}: {answer['error']}")
        return answer

    def _died(self, what: str) -> str:
        try:
            code = self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._end()
            code = "killed"
        tail = self._stderr_tail()
        return f"{what} (exit status {code}){': ' + tail if tail else ''}"

    def _end(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def kill(self) -> None:
        """End the worker (ours: started by this object), wait for it, release its pipes."""
        self._end()
        for f in (self.proc.stdin, self.proc.stdout, self._stderr):
            f.close()

    def close(self) -> dict[str, Any]:
        """Ask the worker for its peak RSS and let it exit."""
        try:
            return self.request({"cmd": "quit"})
        finally:
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
            self.kill()


# -- the worker (VTK's side) -------------------------------------------------------------------
class _VtkWorker:
    """The VTK pipeline of one ``setup`` request, rendering its views on request."""

    def __init__(self, req: dict[str, Any]):
        import vtk
        from vtkmodules.util.numpy_support import numpy_to_vtk

        t0 = time.perf_counter()
        self.vtk = vtk
        self.views = req["views"]
        u = np.load(req["volume"])
        nz, ny, nx = u.shape
        # Kept referenced: vtkImageData shares this buffer, it does not copy it.
        self.scalars = np.ascontiguousarray(u).ravel()
        image = vtk.vtkImageData()
        image.SetDimensions(nx, ny, nz)
        image.SetSpacing(*req["spacing_xyz"])
        image.SetOrigin(*req["origin_xyz"])
        array = numpy_to_vtk(self.scalars, deep=False, array_type=vtk.VTK_UNSIGNED_SHORT)
        image.GetPointData().SetScalars(array)
        opacity = vtk.vtkPiecewiseFunction()
        for x, a in req["opacity"]:
            opacity.AddPoint(x, a)
        colour = vtk.vtkColorTransferFunction()
        for x, r, g, b in req["colour"]:
            colour.AddRGBPoint(x, r, g, b)
        prop = vtk.vtkVolumeProperty()
        prop.SetScalarOpacity(opacity)
        prop.SetScalarOpacityUnitDistance(req["opacity_unit_distance"])
        prop.SetColor(colour)
        prop.SetInterpolationTypeToLinear()
        prop.ShadeOn()
        sh = req["shading"]
        prop.SetAmbient(sh["ambient"])
        prop.SetDiffuse(sh["diffuse"])
        prop.SetSpecular(sh["specular"])
        prop.SetSpecularPower(sh["specular_power"])
        mapper = vtk.vtkFixedPointVolumeRayCastMapper()
        mapper.SetInputData(image)
        # VTK otherwise coarsens samples and rays to reach an interactive frame rate.
        mapper.AutoAdjustSampleDistancesOff()
        mapper.LockSampleDistanceToInputSpacingOff()
        mapper.SetSampleDistance(req["sample_distance"])
        mapper.SetImageSampleDistance(1.0)
        mapper.SetNumberOfThreads(int(req["threads"]))
        volume = vtk.vtkVolume()
        volume.SetMapper(mapper)
        volume.SetProperty(prop)
        ren = vtk.vtkRenderer()
        ren.SetBackground(0.0, 0.0, 0.0)
        ren.AutomaticLightCreationOff()
        ren.TwoSidedLightingOn()
        light = vtk.vtkLight()
        light.SetLightTypeToSceneLight()
        light.SetPositional(False)
        light.SetFocalPoint(0.0, 0.0, 0.0)
        light.SetPosition(*(-np.asarray(req["light_direction"], dtype=float)).tolist())
        light.SetColor(*req["light_colour"])
        # VTK's ambient term is Ka times the light's ambient colour, black by default.
        light.SetAmbientColor(*req["light_colour"])
        ren.AddLight(light)
        ren.AddVolume(volume)
        win = vtk.vtkRenderWindow()
        win.SetOffScreenRendering(1)
        win.SetMultiSamples(0)
        win.SetSize(*req["image"])
        win.AddRenderer(ren)
        if not win.SupportsOpenGL():
            raise RuntimeError(
                f"{win.GetClassName()} has no OpenGL context for offscreen rendering (Mesa's "
                "EGL, libegl-mesa0, or OSMesa, libosmesa6, provides one)"
            )
        self.mapper, self.ren, self.win = mapper, ren, win
        self.camera = ren.GetActiveCamera()
        self.camera.ParallelProjectionOn()
        self.setup_s = time.perf_counter() - t0

    def frame(self, view: int, save: str | None = None) -> float:
        """Render view ``view``; its wall seconds until the image is complete."""
        v = self.views[view]
        cam = self.camera
        cam.SetFocalPoint(0.0, 0.0, 0.0)
        cam.SetPosition(*v["position"])
        cam.SetViewUp(*v["up"])
        cam.SetParallelScale(v["parallel_scale"])
        cam.SetClippingRange(*v["clipping"])
        t0 = time.perf_counter()
        self.win.Render()
        self.win.WaitForCompletion()
        seconds = time.perf_counter() - t0
        if save:
            grab = self.vtk.vtkWindowToImageFilter()
            grab.SetInput(self.win)
            grab.ReadFrontBufferOff()
            grab.Update()
            from vtkmodules.util.numpy_support import vtk_to_numpy

            out = grab.GetOutput()
            w, h, _ = out.GetDimensions()
            rgb = vtk_to_numpy(out.GetPointData().GetScalars()).reshape(h, w, -1)
            # VTK's rows run bottom-up, IVROM's top-down.
            np.save(save, rgb[::-1].astype(np.float32) / 255.0)
        return seconds


def _peak_rss_mb() -> float | None:
    """This process's peak resident set, MB: the memory map's high-water mark.

    Not ``getrusage``: Linux carries ``ru_maxrss`` across ``exec``, so the worker's would start
    at the peak of the bench child that spawned it.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def _worker_main() -> int:
    """Answer JSON requests on stdin, one a line, on the original stdout.

    VTK and OpenGL libraries may print to stdout; fd 1 is pointed at stderr so that only answers
    reach the protocol's pipe.
    """
    answers = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    worker: _VtkWorker | None = None
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        try:
            if req["cmd"] == "setup":
                import vtk

                worker = _VtkWorker(req)
                answer = {
                    "seconds": worker.setup_s,
                    "version": vtk.vtkVersion.GetVTKVersion(),
                    "render_window": worker.win.GetClassName(),
                    "threads": int(worker.mapper.GetNumberOfThreads()),
                }
            elif req["cmd"] == "frame":
                if worker is None:
                    raise RuntimeError("frame before setup")
                answer = {"seconds": worker.frame(int(req["view"]), req.get("save"))}
            elif req["cmd"] == "quit":
                answers.write(json.dumps({"peak_rss_mb": _peak_rss_mb()}) + "\n")
                return 0
            else:
                raise ValueError(f"unknown request {req['cmd']!r}")
        except Exception as e:
            # Every failure goes back as the peer's reason: the bench records it and goes on.
            answer = {"error": one_line(f"{type(e).__name__}: {e}")}
        answers.write(json.dumps(answer) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover - the worker process
    if sys.argv[1:] == ["--vtk-worker"]:
        sys.exit(_worker_main())
    sys.exit("usage: python -P experiments/performance/peers.py --vtk-worker (use `ivrom bench`)")
