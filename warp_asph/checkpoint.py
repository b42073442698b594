"""Checkpoints: the whole state of a run in one ``checkpoint.npz`` inside its output folder.

A checkpoint holds everything ``warp-asph resume DIR`` needs and nothing else is
read: the simulation state (``Simulation.state_dict``: every persistent field of
the ``particles.FIELDS`` registry, the id counter, time, step count and the
solver's and the adaptivity controller's state), the frame it was taken after,
the run's frame count and end time, the metrics rows written so far (so
metrics.jsonl continues without a gap or a duplicate line) and the scene as a
parsed document (``scene_to_doc``; the scene file itself is not needed).

It is written atomically: a temporary file in the same folder, fsync, then
``os.replace`` over the previous checkpoint, so a kill at any moment leaves
either the previous or the new checkpoint whole, never neither.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .scene import Scene, parse_scene

CHECKPOINT_NAME = "checkpoint.npz"
#: bumped when the layout changes; older checkpoints are refused with a clear message
FORMAT_VERSION = 1

__all__ = ["CHECKPOINT_NAME", "Checkpoint", "CheckpointError", "scene_to_doc", "write_checkpoint", "read_checkpoint"]


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable or of another format version: ``key`` (the path) and ``problem``."""

    def __init__(self, key: str, problem: str):
        super().__init__(f"{key}: {problem}")
        self.key = key
        self.problem = problem


@dataclass
class Checkpoint:
    #: the last frame written before the checkpoint was taken (the run continues with frame + 1)
    frame: int
    n_frames: int
    end_time: float
    #: the scene as a TOML-shaped document (``parse_scene(scene_doc)`` gives the scene back)
    scene_doc: dict
    scene_path: str | None
    device: str
    #: metrics.jsonl rows of frames 0..frame
    metrics: list[dict]
    #: ``Simulation.state_dict()``
    state: dict[str, np.ndarray]
    #: wall-clock seconds of the run up to the checkpoint (summed over resumed sessions)
    wall_seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    def scene(self) -> Scene:
        return parse_scene(self.scene_doc, Path(self.scene_path) if self.scene_path else None)


# ---------------------------------------------------------------------------
def _plain(v):
    if isinstance(v, tuple):
        return [_plain(c) for c in v]
    if isinstance(v, list):
        return [_plain(c) for c in v]
    if isinstance(v, dict):
        return {k: _plain(c) for k, c in v.items() if c is not None}
    return v


def scene_to_doc(scene: Scene) -> dict:
    """The TOML document of a validated scene: ``parse_scene(scene_to_doc(s), s.path) == s``.

    Built from the dataclasses' fields, so a new scene key is carried along; the
    round trip is checked (``write_checkpoint``), so a key whose dataclass field
    and TOML name differ cannot be dropped silently.
    """
    doc = {}
    for key in ("simulation", "solver", "adaptivity", "output"):
        doc[key] = _plain(dataclasses.asdict(getattr(scene, key)))
    fluid = _plain(dataclasses.asdict(scene.fluid))
    blocks, spheres = fluid.pop("blocks"), fluid.pop("spheres")
    if blocks:
        fluid["block"] = blocks
    if spheres:
        fluid["sphere"] = spheres
    doc["fluid"] = fluid
    obstacles = [_plain(dataclasses.asdict(o)) for o in scene.obstacles + scene.mesh_obstacles]
    if obstacles:
        doc["obstacle"] = obstacles
    if scene.emitters:
        doc["emitter"] = [_plain(dataclasses.asdict(e)) for e in scene.emitters]
    if scene.outflows:
        doc["outflow"] = [_plain(dataclasses.asdict(o)) for o in scene.outflows]
    return doc


def checked_scene_doc(scene: Scene) -> dict:
    """``scene_to_doc`` after a JSON round trip, checked to parse back to ``scene``."""
    doc = json.loads(json.dumps(scene_to_doc(scene)))
    back = parse_scene(doc, scene.path)
    if back != scene:
        raise RuntimeError("checkpoint: the scene does not survive scene_to_doc -> parse_scene (scene.py and checkpoint.py disagree)")
    return doc


# ---------------------------------------------------------------------------
def write_checkpoint(out_dir, ckpt: Checkpoint, *, scene: Scene | None = None) -> Path:
    """Write ``ckpt`` to ``out_dir/checkpoint.npz`` atomically; returns the path.

    ``scene``: if given, ``ckpt.scene_doc`` is (re)built from it and its round trip checked.
    """
    out = Path(out_dir)
    if scene is not None:
        ckpt.scene_doc = checked_scene_doc(scene)
    meta = {
        "format": FORMAT_VERSION,
        "frame": int(ckpt.frame),
        "n_frames": int(ckpt.n_frames),
        "end_time": float(ckpt.end_time),
        "scene": ckpt.scene_doc,
        "scene_path": ckpt.scene_path,
        "device": ckpt.device,
        "metrics": ckpt.metrics,
        "wall_seconds": float(ckpt.wall_seconds),
        "extra": ckpt.extra,
    }
    arrays = {f"state.{k}": np.asarray(v) for k, v in ckpt.state.items()}
    arrays["meta"] = np.array(json.dumps(meta))
    final = out / CHECKPOINT_NAME
    tmp = out / (CHECKPOINT_NAME + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, final)  # atomic: the previous checkpoint stays whole until this point
    _fsync_dir(out)
    return final


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_checkpoint(out_dir) -> Checkpoint:
    """Read ``out_dir/checkpoint.npz`` (raises CheckpointError with a one-line reason)."""
    path = Path(out_dir) / CHECKPOINT_NAME
    if not path.is_file():
        raise CheckpointError(str(out_dir), f"no {CHECKPOINT_NAME} here (not a run folder, or the run had output.checkpoint_every = 0)")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            state = {k[len("state.") :]: z[k] for k in z.files if k.startswith("state.")}
    except Exception as e:  # a truncated or foreign file: zipfile / numpy / json errors
        raise CheckpointError(str(path), f"unreadable: {e}") from None
    if meta.get("format") != FORMAT_VERSION:
        raise CheckpointError(str(path), f"format {meta.get('format')!r}, this version reads format {FORMAT_VERSION}")
    return Checkpoint(
        frame=int(meta["frame"]),
        n_frames=int(meta["n_frames"]),
        end_time=float(meta["end_time"]),
        scene_doc=meta["scene"],
        scene_path=meta["scene_path"],
        device=meta["device"],
        metrics=meta["metrics"],
        state=state,
        wall_seconds=float(meta.get("wall_seconds", 0.0)),
        extra=meta.get("extra", {}),
    )
