"""Checkpoints: save a trained model with its config, and rebuild it safely (``weights_only=True``).

One format for DMMP (``dmmp.DMMP``) and the baselines (``baselines.DiscreteMMP``, MMP and
MMFP): a dict with a format header and version, the stage that wrote it, the model kind, the
config dataclass as a dict, the robot it was trained for (``{"name", "fingerprint"}`` of its
``robot.RobotDescription``), the state dict (weights and normalisation buffers) and ``extra``
(plain values: the preset, curves, ...). Loading rebuilds the model from its config for the
recorded robot (``robots.get(name)``), so a checkpoint needs no code of its own to be read.
This module sits above ``dmmp`` and ``baselines``: both are imported here, neither imports it.

Usage::

    import checkpoint_io, robots
    model, blob = checkpoint_io.load_checkpoint("checkpoints/dmmp.pt")      # a DMMP only
    model.robot.name                                                       # "panda"
    checkpoint_io.load_checkpoint("checkpoints/dmmp.pt", robots.FR3)       # ValueError: trained for the panda
    mmp, _ = checkpoint_io.load_checkpoint("checkpoints/mmp.pt", kinds=("mmp",))
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import asdict

import torch

import baselines
import dmmp
import robots
from robot import RobotDescription

CHECKPOINT_FORMAT = "dmmp-throw-checkpoint"
CHECKPOINT_VERSION = 1

MODEL_KINDS = ("dmmp", "mmp", "mmfp")
# A checkpoint that records no robot was saved before robots were recorded: it was trained for the
# Panda (the compatibility rule for the shipped checkpoints, not a default), fingerprint unknown.
_UNRECORDED_ROBOT = {"name": "panda", "fingerprint": ""}

Model = dmmp.DMMP | baselines.DiscreteMMP


def _kind_of(model: Model) -> str:
    return getattr(model.cfg, "prior", "dmmp")  # the baselines' configs name their prior


def save_checkpoint(path: str | os.PathLike, model: Model, stage: str, extra: dict | None = None) -> None:
    """Write the model kind, config, robot (name and fingerprint of ``model.robot``), weights and
    buffers (tensors and plain values only), atomically.

    ``model`` is a ``dmmp.DMMP`` or a ``baselines.DiscreteMMP``.
    """
    blob = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "stage": stage,
            "model": _kind_of(model), "config": asdict(model.cfg),
            "robot": {"name": model.robot.name, "fingerprint": model.robot.fingerprint()},
            "state_dict": model.state_dict(), "extra": extra or {}}
    tmp = f"{path}.tmp"
    torch.save(blob, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, robot: RobotDescription | None = None, map_location: str = "cpu",
                    kinds: tuple = ("dmmp",)) -> tuple[Model, dict]:
    """Rebuild a model from a checkpoint with ``torch.load(weights_only=True)``: ``(model, blob)``.

    ``model.robot`` is the description the checkpoint records by name (``robots.get``), or
    ``robot`` when given: a checkpoint trained for another robot than ``robot`` raises
    ``ValueError`` naming both. A recorded fingerprint that differs from the description's now (a
    limit was edited since the training) is not refused: ``blob["robot_note"]`` says so, and the
    current description is used. ``kinds`` lists the model kinds the caller accepts
    (``MODEL_KINDS``; the default: a ``dmmp.DMMP`` only). A missing file raises
    ``FileNotFoundError`` naming ``python train.py``; anything that is not a checkpoint of this
    format version, or of another kind, raises ``ValueError``.
    """
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise FileNotFoundError(f"no DMMP checkpoint at {path}; train one with `python train.py`") from None
    except Exception as exc:  # truncated, not a torch file, or holding more than tensors and plain values
        cause = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        if "weights_only" in str(exc):  # torch's advice to load unsafely is the one thing not to do
            cause = "it holds objects other than tensors and plain values, which a safe load refuses"
        raise ValueError(f"{path}: not a readable DMMP checkpoint ({type(exc).__name__}: {cause}). "
                         "Retrain it with `python train.py`, or restore the shipped file "
                         f"(git checkout -- {path}).") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a DMMP checkpoint (no '{CHECKPOINT_FORMAT}' header)")
    if blob.get("format_version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint format version {blob.get('format_version')}, this code reads "
                         f"version {CHECKPOINT_VERSION}; retrain with `python train.py`")
    kind = blob.get("model", "dmmp")
    if kind not in kinds:
        raise ValueError(f"{path}: holds a {kind!r} model, accepted here: {', '.join(kinds)}"
                         + (" (the MMP / MMFP baselines cannot plan; use a DMMP checkpoint)"
                            if kind in ("mmp", "mmfp") else ""))
    recorded = blob.get("robot", _UNRECORDED_ROBOT)
    if robot is not None and recorded["name"] != robot.name:
        raise ValueError(f"{path} was trained for the {recorded['name']}; asked to plan for the {robot.name}")
    try:
        description = robot if robot is not None else robots.get(recorded["name"])
    except ValueError as exc:
        raise ValueError(f"{path}: trained for a robot this code does not describe ({exc})") from None
    if recorded["fingerprint"] and recorded["fingerprint"] != description.fingerprint():
        blob["robot_note"] = (f"{path} was trained for another version of the {description.name}'s "
                              f"description (fingerprint {recorded['fingerprint']}, now "
                              f"{description.fingerprint()}): a limit changed since; using the current one")
    try:
        if kind == "dmmp":
            model = dmmp.DMMP(dmmp.DMMPConfig(**blob["config"]), description)
        else:
            model = baselines.DiscreteMMP(baselines.MMPConfig(**blob["config"]), description)
        model.load_state_dict(blob["state_dict"])
    except (TypeError, RuntimeError, KeyError) as exc:
        raise ValueError(f"{path}: checkpoint does not fit this code's {kind.upper()} ({exc})") from exc
    return model, blob


def identity(path: str, blob: dict) -> dict:
    """Who made a plan, for its log: model name, checkpoint path, sha256 of the file, stage, preset,
    format version (all strings)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    extra = blob.get("extra", {})
    return {"model": "DMMFP + TMO + RS", "checkpoint": str(path), "sha256": h.hexdigest(),
            "stage": str(blob.get("stage")), "preset": str(extra.get("preset")),
            "format": f"{blob.get('format')} v{blob.get('format_version')}"}
