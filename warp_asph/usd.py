"""Frame writers for particle output (USD), kept apart from the solver.

The solver never imports this module; a driver hands it plain numpy data::

    writer = UsdWriter("out/run.usdc", fps=60, dimension=2)
    for frame in ...:
        writer.write_frame(frame, t, particles)
    writer.close()

``particles`` is a dict of numpy arrays for the N particles of the frame
(N may change from frame to frame):

``position`` (N, 3) float32 (z = 0 in 2-D), ``velocity`` (N, 3) float32,
``mass`` (N,), ``radius`` (N,) float32 (particle radius), ``density`` (N,),
``pressure`` (N,), ``id`` (N,) int persistent unique ids.

``position`` and ``radius`` are required; ``id`` defaults to ``arange(N)``;
a missing ``velocity``/``mass``/``density`` is written as a value block for
that frame (so no stale array of the wrong length is held over).

Only numpy and usd-core (``pxr``) are used, and ``pxr`` is imported lazily
inside :class:`UsdWriter`, so ``import warp_asph.usd`` works without it.

Two layouts compose to the same stage.  ``"single"`` (:class:`UsdWriter`):
one layer holds every frame's time samples.  ``"clips"``
(:class:`warp_asph.usd_clips.UsdClipsWriter`): one layer per frame, stitched
into a top-level file with value clips.  Either can be wrapped in
:class:`warp_asph.async_writer.BackgroundWriter` so that frames are written
by a worker thread (:func:`make_writer` builds all of these).

Layout of the stage (``.usdc`` or ``.usda`` by extension)::

    /fluid                         Xform, defaultPrim, kind = component
    /fluid/points                  Points      (schema "points" or "both")
    /fluid/instancer               PointInstancer (schema "instancer"/"both")
    /fluid/instancer/prototypes    over (not traversed/drawn on its own)
    /fluid/instancer/prototypes/sphere   Sphere, radius 1

Time code = frame index; timeCodesPerSecond = framesPerSecond = fps.
Every file is written to a temporary name beside it and moved into place
(``os.replace``) after every frame, so the file on disk is always a valid
stage holding every completed frame, also after a kill in the middle of a
save.  The single layout therefore rewrites all frames so far on every frame
(a cost that grows with the run); the clips layout writes one frame and a
small top-level file.
"""

from __future__ import annotations

import os
import re
from typing import Any

import numpy as np

__all__ = [
    "FrameWriter",
    "NullWriter",
    "UsdWriter",
    "make_writer",
    "open_stage_fresh",
    "LAYOUTS",
    "read_usd_summary",
    "SCHEMAS",
]

SCHEMAS = ("instancer", "points", "both")

ROOT_PATH = "/fluid"
POINTS_PATH = "/fluid/points"
INSTANCER_PATH = "/fluid/instancer"
PROTOTYPES_PATH = "/fluid/instancer/prototypes"
SPHERE_PATH = "/fluid/instancer/prototypes/sphere"

# primvars written on both prims: dict key -> primvar name
_PRIMVARS = (("radius", "radius"), ("mass", "mass"), ("density", "density"))


class FrameWriter:
    """Interface for frame output: ``write_frame`` per frame, ``close`` once."""

    def write_frame(self, frame: int, time: float, particles: dict) -> None:
        raise NotImplementedError

    def flush(self) -> None:
        """Return once every frame handed over is on disk (synchronous writers: at once).

        The runner calls it before a checkpoint, so that a checkpoint never claims frames
        that are not on disk yet."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class NullWriter(FrameWriter):
    """Writes nothing."""

    def write_frame(self, frame: int, time: float, particles: dict) -> None:
        return None

    def close(self) -> None:
        return None


def _as_vec3(a: Any, n: int, name: str) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(a, dtype=np.float32))
    if a.ndim == 1 and a.size == 0 and n == 0:
        a = a.reshape(0, 3)
    if a.ndim != 2 or a.shape[0] != n or a.shape[1] not in (2, 3):
        raise ValueError(f"particles[{name!r}] must have shape ({n}, 3), got {a.shape}")
    if a.shape[1] == 2:  # tolerate (N, 2) in 2-D: pad z = 0
        a = np.ascontiguousarray(np.concatenate([a, np.zeros((n, 1), np.float32)], axis=1))
    return a


def _as_scalar(a: Any, n: int, name: str, dtype=np.float32) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(a, dtype=dtype).reshape(-1))
    if a.shape[0] != n:
        raise ValueError(f"particles[{name!r}] must have length {n}, got {a.shape[0]}")
    return a


def _prepare(particles: dict) -> dict:
    """Validate and convert one frame's arrays; returns a dict of numpy arrays
    (missing optional fields map to None)."""
    if "position" not in particles or "radius" not in particles:
        raise ValueError("particles must contain at least 'position' and 'radius'")
    pos = np.asarray(particles["position"])
    n = int(pos.shape[0]) if pos.ndim >= 1 else 0
    out = {"n": n, "position": _as_vec3(pos, n, "position"),
           "radius": _as_scalar(particles["radius"], n, "radius")}
    if particles.get("id") is not None:
        ids = _as_scalar(particles["id"], n, "id", np.int64)
    else:
        ids = np.arange(n, dtype=np.int64)
    out["id"] = ids
    v = particles.get("velocity")
    out["velocity"] = None if v is None else _as_vec3(v, n, "velocity")
    for key in ("mass", "density"):
        val = particles.get(key)
        out[key] = None if val is None else _as_scalar(val, n, key)
    return out


def _check_options(*, fps, dimension, schema, up_axis, meters_per_unit) -> str:
    """Validate the options shared by the USD writers; returns the up axis "Y"/"Z"."""
    if schema not in SCHEMAS:
        raise ValueError(f"schema must be one of {SCHEMAS}, got {schema!r}")
    if dimension not in (2, 3):
        raise ValueError(f"dimension must be 2 or 3, got {dimension!r}")
    if not (float(fps) > 0.0):
        raise ValueError(f"fps must be positive, got {fps!r}")
    up = str(up_axis).upper()
    if up not in ("Y", "Z"):
        raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    if not (float(meters_per_unit) > 0.0):
        raise ValueError(f"meters_per_unit must be positive, got {meters_per_unit!r}")
    return up


def _check_path(path) -> str:
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".usdc", ".usda", ".usd"):
        raise ValueError(f"path must end in .usdc, .usda or .usd, got {path!r}")
    return path


def _temp_path(path: str) -> str:
    """A temporary name for a new version of ``path``: same folder (so that os.replace is a
    rename, atomic on POSIX and Windows), same extension (it picks the USD file format),
    hidden, and unique to this process."""
    head, tail = os.path.split(os.path.abspath(path))
    stem, ext = os.path.splitext(tail)
    return os.path.join(head, f".{stem}.tmp{os.getpid()}{ext}")


#: what follows ``.STEM.tmpPID`` in a temporary file: our extension, or the random suffix of
#: the temporary file that Sdf.Layer.Export itself writes first (TfSafeOutputFile)
_TEMP_SUFFIX = r"\d+(\.usd[ac]?|\.[A-Za-z0-9_]{6})"


def _remove_stale_temps(path) -> None:
    """Remove the temporary files of ``path`` that a writer killed inside a save left behind."""
    head, tail = os.path.split(os.path.abspath(os.fspath(path)))
    stem = os.path.splitext(tail)[0]
    stale = re.compile(re.escape(f".{stem}.tmp") + _TEMP_SUFFIX)
    if os.path.isdir(head):
        for name in os.listdir(head):
            if stale.fullmatch(name):
                try:
                    os.remove(os.path.join(head, name))
                except FileNotFoundError:
                    pass


def _fsync_path(path: str, *, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:  # a folder cannot be opened on Windows; the rename is still atomic there
        if directory:
            return
        raise
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _replace_by_export(layer, path) -> None:
    """Write ``layer`` to ``path`` atomically: export to a temporary file beside it, fsync,
    ``os.replace``, fsync the folder.

    ``path`` holds either its previous version or the new one, whole, at every instant,
    also if the process is killed (or the machine loses power) in the middle.  The layer
    itself is not touched: it keeps its identifier and stays the authoring target.
    (``Sdf.Layer.Save`` of a crate file instead rewrites it in place: a kill during the
    save can leave a file that no longer opens.)
    """
    path = os.fspath(path)
    tmp = _temp_path(path)
    try:
        if not layer.Export(tmp):
            raise RuntimeError(f"failed to write USD layer {tmp!r}")
        _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    _fsync_path(os.path.dirname(os.path.abspath(path)), directory=True)


#: bytes that one particle adds to a .usdc file per frame, by schema: measured (usd-core
#: 0.26) with random positions, velocities, radii, masses, densities and permuted ids, the
#: case of adaptive runs.  Crate stores an array equal to an earlier one once, so uniform
#: runs (constant radius and mass) take about 30 bytes with any schema.
BYTES_PER_PARTICLE_FRAME = {"points": 42, "instancer": 50, "both": 54}

#: single-layer files larger than this get a recommendation of layout = "clips"
LARGE_SINGLE_LAYER_BYTES = 2 * 1024**3


def estimated_single_layer_bytes(n_particles: int, n_frames: int, schema: str) -> float:
    """Estimated size of the single-layer file of ``n_frames`` frames of ``n_particles``.

    Every save of that layout rewrites the whole file, so this is also (about) what the
    last frame's save writes."""
    return float(BYTES_PER_PARTICLE_FRAME[schema]) * n_particles * n_frames


class _FluidPrims:
    """The prims of one fluid stage and the authoring of one frame's samples.

    Shared by :class:`UsdWriter` (all frames into one stage) and
    :class:`warp_asph.usd_clips.UsdClipsWriter` (one stage per frame, and a
    top-level stage holding the same prims without samples), so that both
    layouts compose to the same scene description.
    """

    def __init__(self, stage, *, schema: str, fps: float, dimension: int, up: str,
                 meters_per_unit: float, start_frame: int, layout: str = "single"):
        from pxr import Gf, Kind, Sdf, Usd, UsdGeom, Vt  # lazy: optional dependency

        self._Gf, self._Sdf, self._Usd, self._UsdGeom, self._Vt = Gf, Sdf, Usd, UsdGeom, Vt
        self.stage = stage
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        stage.SetStartTimeCode(start_frame)
        stage.SetEndTimeCode(start_frame)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up == "Y" else UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
        stage.GetRootLayer().customLayerData = {
            "warp_asph": {"dimension": dimension, "schema": schema, "fps": fps, "layout": layout}
        }

        root = UsdGeom.Xform.Define(stage, ROOT_PATH)
        stage.SetDefaultPrim(root.GetPrim())
        # a leaf model: pipelines (Houdini LOPs, asset resolvers, the compliance
        # checker's model-hierarchy rules) expect kind on the default prim
        Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
        self.sim_time = root.GetPrim().CreateAttribute(
            "warp_asph:simTime", Sdf.ValueTypeNames.Double, custom=True)

        self.points = None
        self.inst = None
        if schema in ("points", "both"):
            pts = UsdGeom.Points.Define(stage, POINTS_PATH)
            self.points = {
                "prim": pts,
                "points": pts.CreatePointsAttr(),
                # the schema attribute "widths", not primvars:widths: Blender and
                # Houdini read it as the per-point size (Blender: radius = widths / 2)
                "widths": pts.CreateWidthsAttr(),
                "velocities": pts.CreateVelocitiesAttr(),
                "ids": pts.CreateIdsAttr(),
                "extent": pts.CreateExtentAttr(),
                "primvars": self._make_primvars(pts.GetPrim()),
            }
            pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        if schema in ("instancer", "both"):
            inst = UsdGeom.PointInstancer.Define(stage, INSTANCER_PATH)
            sphere = UsdGeom.Sphere.Define(stage, SPHERE_PATH)
            # Standard way to keep a prototype from being drawn / traversed on
            # its own: its container beneath the instancer is an "over", not a
            # "def" (Define above authored "def" for the ancestor, so re-specify).
            stage.GetPrimAtPath(PROTOTYPES_PATH).SetSpecifier(Sdf.SpecifierOver)
            sphere.CreateRadiusAttr(1.0)
            sphere.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-1.0, -1.0, -1.0),
                                                   Gf.Vec3f(1.0, 1.0, 1.0)]))
            inst.CreatePrototypesRel().SetTargets([Sdf.Path(SPHERE_PATH)])
            self.inst = {
                "prim": inst,
                "positions": inst.CreatePositionsAttr(),
                "protoIndices": inst.CreateProtoIndicesAttr(),
                "ids": inst.CreateIdsAttr(),
                "scales": inst.CreateScalesAttr(),
                "velocities": inst.CreateVelocitiesAttr(),
                "extent": inst.CreateExtentAttr(),
                "primvars": self._make_primvars(inst.GetPrim()),
            }

    def _make_primvars(self, prim):
        api = self._UsdGeom.PrimvarsAPI(prim)
        return {
            key: api.CreatePrimvar(name, self._Sdf.ValueTypeNames.FloatArray,
                                   self._UsdGeom.Tokens.vertex)
            for key, name in _PRIMVARS
        }

    def _set(self, attr, value, tc) -> None:
        if value is None:
            attr.Set(self._Sdf.ValueBlock(), tc)
        else:
            attr.Set(value, tc)

    def author_frame(self, frame: int, time: float, d: dict) -> None:
        """Author the time samples of one frame (``d`` from :func:`_prepare`) at time code ``frame``."""
        Vt, Gf = self._Vt, self._Gf
        n = d["n"]
        tc = self._Usd.TimeCode(float(frame))

        pos = d["position"]
        rad = d["radius"]
        v3 = Vt.Vec3fArray.FromNumpy
        vf = Vt.FloatArray.FromNumpy
        positions = v3(pos)
        ids = Vt.Int64Array.FromNumpy(d["id"])
        vel = None if d["velocity"] is None else v3(d["velocity"])
        pv_vals = {key: (None if d[key] is None else vf(d[key])) for key, _ in _PRIMVARS}

        if n > 0:
            lo_c = pos.min(axis=0)
            hi_c = pos.max(axis=0)
        else:
            lo_c = hi_c = np.zeros(3, np.float32)

        if self.points is not None:
            p = self.points
            rmax = float(rad.max()) if n > 0 else 0.0
            lo, hi = lo_c - rmax, hi_c + rmax
            p["points"].Set(positions, tc)
            p["widths"].Set(vf(np.ascontiguousarray(2.0 * rad, dtype=np.float32)), tc)
            self._set(p["velocities"], vel, tc)
            p["ids"].Set(ids, tc)
            p["extent"].Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)),
                                           Gf.Vec3f(*map(float, hi))]), tc)
            for key, _ in _PRIMVARS:
                self._set(p["primvars"][key], pv_vals[key], tc)

        if self.inst is not None:
            q = self.inst
            if n > 0:
                lo = (pos - rad[:, None]).min(axis=0)
                hi = (pos + rad[:, None]).max(axis=0)
            else:
                lo, hi = lo_c, hi_c
            q["positions"].Set(positions, tc)
            q["protoIndices"].Set(Vt.IntArray.FromNumpy(np.zeros(n, np.int32)), tc)
            q["ids"].Set(ids, tc)
            q["scales"].Set(v3(np.ascontiguousarray(np.repeat(rad[:, None], 3, axis=1))), tc)
            self._set(q["velocities"], vel, tc)
            q["extent"].Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)),
                                           Gf.Vec3f(*map(float, hi))]), tc)
            for key, _ in _PRIMVARS:
                self._set(q["primvars"][key], pv_vals[key], tc)

        self.sim_time.Set(float(time), tc)


class UsdWriter(FrameWriter):
    """Writes all frames into one time-sampled USD stage (``layout = "single"``).

    The layer is authored in memory and, after every frame, written whole to a
    temporary file beside ``path`` that is then moved over it (:func:`_replace_by_export`).
    So the file on disk is always a complete stage holding every completed frame:
    a kill, even during a save, loses at most the frame in progress.  The price is
    that each save rewrites every frame so far, a cost that grows with the number of
    frames (``layout = "clips"`` does not; see :func:`estimated_single_layer_bytes`).

    Parameters
    ----------
    path : str or os.PathLike
        Output file; ``.usdc`` (binary crate) or ``.usda`` (text).  An existing
        file is replaced.  Parent directories are created.
    fps : float
        Output frames per second (timeCodesPerSecond = framesPerSecond = fps).
    dimension : int
        2 or 3 (recorded in the layer's customLayerData).
    schema : str
        ``"instancer"`` (PointInstancer of spheres), ``"points"`` (UsdGeom.Points)
        or ``"both"``.
    up_axis : str
        ``"Y"`` or ``"Z"``.
    meters_per_unit : float
        Stage linear unit.
    start_frame : int
        Stage startTimeCode (lowered if an earlier frame is written).
    resume_from_frame : int or None
        Continue an existing file (``warp-asph resume``): keep its frames up to and
        including this one and drop the later ones, which the resumed run writes
        again.  None (default): the file is replaced.  A file that does not open
        raises (the runner then moves it aside).
    """

    def __init__(self, path, *, fps: float, dimension: int, schema: str = "both",
                 up_axis: str = "Y", meters_per_unit: float = 1.0, start_frame: int = 0,
                 resume_from_frame: int | None = None):
        up = _check_options(fps=fps, dimension=dimension, schema=schema, up_axis=up_axis,
                            meters_per_unit=meters_per_unit)
        path = _check_path(path)

        from pxr import Sdf, Usd  # lazy: optional dependency

        self.path = path
        self.fps = float(fps)
        self.dimension = int(dimension)
        self.schema = schema
        self.start_frame = int(start_frame)
        self._first = None
        self._last = None
        self._closed = False

        identifier = os.path.abspath(path)
        os.makedirs(os.path.dirname(identifier), exist_ok=True)
        _remove_stale_temps(identifier)  # of a writer killed inside a save
        saved = None
        if resume_from_frame is not None and os.path.isfile(identifier):
            # the contents on disk, not a copy that the layer registry may hold
            saved = Sdf.Layer.OpenAsAnonymous(identifier)
            if saved is None:
                raise RuntimeError(f"could not open USD layer {path!r} to resume it")
        # The authoring layer lives in memory only (Sdf.Layer.New writes nothing:
        # CreateNew would truncate the file on disk before the first frame is ready).
        # It carries the file's identifier, so that a reader in this process that
        # opens ``path`` through the registry sees the writer's frames; one already
        # registered under it (an earlier writer's, a reader's) is reused.
        layer = Sdf.Layer.Find(identifier)
        if layer is None:
            fmt = Sdf.FileFormat.FindByExtension(os.path.splitext(identifier)[1][1:])
            layer = Sdf.Layer.New(fmt, identifier)
            if layer is None:
                raise RuntimeError(f"could not create USD layer {path!r}")
        if saved is not None:
            layer.TransferContent(saved)  # copies the data: the file may now be replaced
            del saved
        else:
            layer.Clear()
        self._layer = layer
        self._stage = Usd.Stage.Open(layer)
        # On a resumed layer, Define / Create* find the existing prims and attributes
        # (their time samples stay) and re-author the same metadata.
        self._prims = _FluidPrims(self._stage, schema=schema, fps=self.fps,
                                  dimension=self.dimension, up=up,
                                  meters_per_unit=float(meters_per_unit),
                                  start_frame=self.start_frame, layout="single")
        if resume_from_frame is not None:
            self._drop_frames_after(int(resume_from_frame))
        self._save()

    def _drop_frames_after(self, frame: int) -> None:
        """Resume: remove every time sample after ``frame`` (written after the checkpoint)."""
        kept = []
        for prim in self._stage.TraverseAll():
            for attr in prim.GetAttributes():
                for t in attr.GetTimeSamples():
                    if t > frame:
                        attr.ClearAtTime(t)
                    else:
                        kept.append(t)
        if kept:
            self._first, self._last = int(min(kept)), int(max(kept))
        self._set_time_range()

    def _set_time_range(self) -> None:
        first = self.start_frame if self._first is None else self._first
        last = self.start_frame if self._last is None else self._last
        self._stage.SetStartTimeCode(min(self.start_frame, first))
        self._stage.SetEndTimeCode(max(self.start_frame, last))

    def _save(self) -> None:
        _replace_by_export(self._layer, self.path)
        self._unsaved = False

    # ---------------------------------------------------------------- interface
    def write_frame(self, frame: int, time: float, particles: dict) -> None:
        if self._closed:
            raise RuntimeError("UsdWriter is closed")
        d = _prepare(particles)
        frame = int(frame)
        self._unsaved = True
        self._prims.author_frame(frame, time, d)
        self._first = frame if self._first is None else min(self._first, frame)
        self._last = frame if self._last is None else max(self._last, frame)
        self._set_time_range()
        self._save()

    def close(self) -> None:
        if self._closed:
            return
        if self._unsaved:  # a frame whose save failed; every other frame is on disk already
            self._save()
        self._closed = True
        self._stage = None
        self._prims = None
        self._layer = None


LAYOUTS = ("single", "clips")


def make_writer(path=None, *, layout: str = "single", background: bool = False,
                max_queued: int = 2, **kwargs) -> FrameWriter:
    """The frame writer for an output file.

    ``NullWriter()`` when ``path`` is None/empty; else :class:`UsdWriter`
    (``layout="single"``: one time-sampled layer) or
    :class:`warp_asph.usd_clips.UsdClipsWriter` (``layout="clips"``: one layer
    per frame stitched with value clips), with ``kwargs`` passed on.  With
    ``background=True`` it is wrapped in a
    :class:`warp_asph.async_writer.BackgroundWriter` (one worker thread,
    ``max_queued`` frames in flight).
    """
    if not path:
        return NullWriter()
    if layout == "single":
        writer: FrameWriter = UsdWriter(path, **kwargs)
    elif layout == "clips":
        from .usd_clips import UsdClipsWriter

        writer = UsdClipsWriter(path, **kwargs)
    else:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if background:
        from .async_writer import BackgroundWriter

        writer = BackgroundWriter(writer, max_queued=max_queued)
    return writer


def open_stage_fresh(path):
    """``Usd.Stage.Open`` of ``path`` as it is on disk now.

    Sdf keeps layers that are open in this process in a registry; a layer
    found there (e.g. a top-level file that a writer has since replaced on
    disk) is reloaded first.  A layer with unsaved edits in memory (a
    :class:`UsdWriter` mid-frame) is read through an anonymous copy instead,
    so those edits are neither lost nor read.  Relative clip asset paths
    resolve against ``path``.
    """
    from pxr import Sdf, Usd

    path = os.fspath(path)
    layer = Sdf.Layer.Find(path)
    if layer is not None and layer.dirty:
        layer = Sdf.Layer.OpenAsAnonymous(path)
    elif layer is not None:
        layer.Reload()
    else:
        layer = Sdf.Layer.FindOrOpen(path)
    if layer is None:
        raise RuntimeError(f"could not open USD layer {path!r}")
    return Usd.Stage.Open(layer)


def read_usd_summary(path) -> dict:
    """Read back a stage written by :class:`UsdWriter` or
    :class:`warp_asph.usd_clips.UsdClipsWriter` (fresh from disk).

    Returns ``{"frames": [time codes], "counts": {t: n}, "ids": {t: array},
    "radius": {t: array}, "fps": float, "prim": path used}``; data come from
    /fluid/points if present, else /fluid/instancer.
    """
    from pxr import UsdGeom

    stage = open_stage_fresh(path)
    prim = stage.GetPrimAtPath(POINTS_PATH)
    if prim and prim.IsA(UsdGeom.Points):
        pos_attr = UsdGeom.Points(prim).GetPointsAttr()
        ids_attr = UsdGeom.Points(prim).GetIdsAttr()
    else:
        prim = stage.GetPrimAtPath(INSTANCER_PATH)
        if not prim:
            raise RuntimeError(f"{path!r} has neither {POINTS_PATH} nor {INSTANCER_PATH}")
        pos_attr = UsdGeom.PointInstancer(prim).GetPositionsAttr()
        ids_attr = UsdGeom.PointInstancer(prim).GetIdsAttr()
    rad_pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("radius")

    frames = [float(t) for t in pos_attr.GetTimeSamples()]
    counts, ids, radius = {}, {}, {}
    for t in frames:
        p = pos_attr.Get(t)
        counts[t] = 0 if p is None else len(p)
        i = ids_attr.Get(t)
        ids[t] = np.asarray(i if i is not None else [], dtype=np.int64)
        r = rad_pv.Get(t) if rad_pv else None
        radius[t] = np.asarray(r if r is not None else [], dtype=np.float32)
    return {
        "frames": frames,
        "counts": counts,
        "ids": ids,
        "radius": radius,
        "fps": float(stage.GetTimeCodesPerSecond()),
        "prim": str(prim.GetPath()),
    }
