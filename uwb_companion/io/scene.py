"""``/viz/scene``: the Foxglove 3D scene of the recording, and its JSON Schema.

Stage: pure helper of the recorder (no I/O, clocks or threads). Input: the current tracks
(``Track``, body FRD, metres) and the receiver positions (``receivers_m``, (n, 3), body FRD);
output: a ``foxglove.SceneUpdate`` message as a dict (JSON encoding of the well-known schema,
written by ``schemas.encode_json``): our receivers as small spheres, each neighbour as the
ellipsoid of its 1-sigma position uncertainty with a line from our origin and a text label.
Every update first deletes all earlier entities. ``SCENE_SCHEMA`` is the channel's embedded
schema (the subset of foxglove's we use, draft 2020-12).

Times in the message are ``{sec, nsec}`` of the host monotonic ``now_ns``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Final

import numpy as np

from uwb_companion.model import BoolArray, Float64Array, Track

__all__ = ["SCENE_FRAME_ID", "SCENE_SCHEMA", "scene_update"]


SCENE_FRAME_ID: Final = "uwb_body_frd"


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _rotation_to_quaternion(R: Sequence[Sequence[float]]) -> dict[str, float]:
    """Proper rotation matrix (3 rows of 3) -> ``{"x","y","z","w"}`` (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = float(r00 + r11 + r22)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2.0
        w, x = 0.25 * s, (r21 - r12) / s
        y, z = (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        w, x = (r21 - r12) / s, 0.25 * s
        y, z = (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        w, x = (r02 - r20) / s, (r01 + r10) / s
        y, z = 0.25 * s, (r12 + r21) / s
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
        w, x = (r10 - r01) / s, (r02 + r20) / s
        y, z = (r12 + r21) / s, 0.25 * s
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _vec(v: Any) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _entity(
    stamp: dict[str, int],
    entity_id: str,
    *,
    metadata: list[dict[str, str]],
    spheres: list[dict[str, Any]],
    lines: list[dict[str, Any]],
    texts: list[dict[str, Any]],
) -> dict[str, Any]:
    return {
        "timestamp": stamp,
        "frame_id": SCENE_FRAME_ID,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": True,
        "metadata": metadata,
        "arrows": [],
        "cubes": [],
        "spheres": spheres,
        "cylinders": [],
        "lines": lines,
        "triangles": [],
        "texts": texts,
        "models": [],
    }


# Shared read-only parts of every update (the message is only encoded; never mutated).
_IDENTITY_Q: Final = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_ORIGIN: Final = {"x": 0.0, "y": 0.0, "z": 0.0}
_ORIGIN_POSE: Final = {"position": _ORIGIN, "orientation": _IDENTITY_Q}
_WHITE: Final = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
_RECEIVER_SIZE: Final = {"x": 0.05, "y": 0.05, "z": 0.05}
_RECEIVER_COLOUR: Final = {"r": 0.1, "g": 0.4, "b": 1.0, "a": 1.0}
_COASTING: Final = {"r": 1.0, "g": 0.6, "b": 0.0, "a": 0.35}
_COASTING_LINE: Final = {"r": 1.0, "g": 0.6, "b": 0.0, "a": 0.8}
_FUSED: Final = {"r": 0.0, "g": 0.9, "b": 0.3, "a": 0.35}
_FUSED_LINE: Final = {"r": 0.0, "g": 0.9, "b": 0.3, "a": 0.8}
_NEVER: Final = {"sec": 0, "nsec": 0}  # an entity's lifetime: until deleted
_NONE: Final[list[Any]] = []  # the primitives a neighbour entity has none of (never appended to)


def _label(position: dict[str, float], font_size: float, text: str) -> dict[str, Any]:
    """A white billboard text at ``position``."""
    return {
        "pose": {"position": position, "orientation": _IDENTITY_Q},
        "billboard": True,
        "font_size": font_size,
        "scale_invariant": True,
        "color": _WHITE,
        "text": text,
    }


def _neighbour(
    t: Track,
    stamp: dict[str, int],
    pos: Any,
    size: Any,
    orientation: dict[str, float],
) -> dict[str, Any]:
    """The ``neighbour/<id>`` entity: its ellipsoid (``size``: full axes, ``orientation``: of
    the eigenvectors), a line from our origin, a label. (The dicts are written out here, not
    through ``_entity`` and ``_label``: the same message, fewer calls; 20 neighbours at 10 Hz.)"""
    coasting = bool(t.coasting)
    position = {"x": float(pos[0]), "y": float(pos[1]), "z": float(pos[2])}
    rng = "" if t.range_valid else " (range unobservable)"
    eid = t.emitter_id
    return {
        "timestamp": stamp,
        "frame_id": SCENE_FRAME_ID,
        "id": f"neighbour/{eid}",
        "lifetime": _NEVER,
        "frame_locked": True,
        "metadata": [
            {"key": "emitter_id", "value": str(eid)},
            {"key": "coasting", "value": "true" if coasting else "false"},
        ],
        "arrows": _NONE,
        "cubes": _NONE,
        "spheres": [
            {
                "pose": {"position": position, "orientation": orientation},
                "size": {"x": float(size[0]), "y": float(size[1]), "z": float(size[2])},
                "color": _COASTING if coasting else _FUSED,
            }
        ],
        "cylinders": _NONE,
        "lines": [
            {
                "type": 0,
                "pose": _ORIGIN_POSE,
                "thickness": 0.01,
                "scale_invariant": False,
                "points": [_ORIGIN, position],
                "color": _COASTING_LINE if coasting else _FUSED_LINE,
                "colors": _NONE,
                "indices": _NONE,
            }
        ],
        "triangles": _NONE,
        "texts": [
            {
                "pose": {"position": position, "orientation": _IDENTITY_Q},
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": _WHITE,
                # (%-formatting: the f-string's text, ~0.2 us sooner)
                "text": "%#06x %.2f±%.2f m%s" % (eid, t.range_m, t.range_std_m, rng),  # noqa: UP031
            }
        ],
        "models": _NONE,
    }


def _stackable(tracks: Sequence[Track]) -> bool:
    """Every track's position is of shape (3,) and its covariance (3, 3) (``np.shape``; an
    ndarray's own ``shape`` read directly, without the call)."""
    ndarray = np.ndarray
    for t in tracks:
        p = t.position_body_m
        c = t.covariance_body_m2
        if type(p) is ndarray and type(c) is ndarray:
            if p.shape != (3,) or c.shape != (3, 3):
                return False
        elif np.shape(p) != (3,) or np.shape(c) != (3, 3):
            return False
    return True


def scene_update(
    tracks: Sequence[Track], receivers_m: Float64Array, now_ns: int, *, max_size_m: float = 100.0
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate``: receivers as small spheres, each neighbour as its 1-sigma
    uncertainty ellipsoid (axes = 2·sqrt of the covariance eigenvalues, capped at
    ``max_size_m``) with a text label. Every update first deletes all earlier entities."""
    stamp = _stamp(now_ns)
    spheres: list[dict[str, Any]] = []
    texts: list[dict[str, Any]] = []
    for i, p in enumerate(np.asarray(receivers_m, dtype=np.float64).tolist()):
        position = _vec(p)
        spheres.append(
            {
                "pose": {"position": position, "orientation": _IDENTITY_Q},
                "size": _RECEIVER_SIZE,
                "color": _RECEIVER_COLOUR,
            }
        )
        texts.append(_label(position, 12.0, f"rx{i}"))
    entities = [_entity(stamp, "receivers", metadata=[], spheres=spheres, lines=[], texts=texts)]
    if not tracks:
        pass
    elif _stackable(tracks):
        # every ellipsoid at once: one eigh over the stack (LAPACK per matrix, as one by one)
        pos_all = np.array([t.position_body_m for t in tracks], dtype=np.float64)
        cov_all = np.array([t.covariance_body_m2 for t in tracks], dtype=np.float64)
        kept: Sequence[Track] = tracks
        cov = cov_all
        if not (np.isfinite(pos_all).all() and np.isfinite(cov_all).all()):
            keep: BoolArray = np.asarray(
                np.isfinite(pos_all).all(axis=1) & np.isfinite(cov_all).all(axis=(1, 2))
            )
            kept_mask: list[bool] = keep.tolist()
            kept = [t for t, k in zip(tracks, kept_mask, strict=True) if k]
            cov = cov_all[keep]
            pos_all = pos_all[keep]
        positions: list[list[float]] = pos_all.tolist()
        sym = 0.5 * (cov + cov.transpose(0, 2, 1))
        sizes: list[list[float]] = []
        rots: list[list[list[float]]] = []
        if sym.shape[0]:
            evals, evecs = np.linalg.eigh(sym)
            sizes = np.minimum(2.0 * np.sqrt(np.maximum(evals, 0.0)), max_size_m).tolist()
            rots = evecs.tolist()
            for r0, r1, r2 in rots:
                # a proper rotation: the third eigenvector negated where the determinant is < 0
                # (the eigenvectors are orthonormal, |det| = 1: its sign from the triple product
                # is the sign np.linalg.det gives; negation is exact)
                if (
                    r0[0] * (r1[1] * r2[2] - r1[2] * r2[1])
                    - r0[1] * (r1[0] * r2[2] - r1[2] * r2[0])
                    + r0[2] * (r1[0] * r2[1] - r1[1] * r2[0])
                ) < 0:
                    r0[2], r1[2], r2[2] = -r0[2], -r1[2], -r2[2]
        append = entities.append
        for t, p, size, rot in zip(kept, positions, sizes, rots, strict=True):
            append(_neighbour(t, stamp, p, size, _rotation_to_quaternion(rot)))
    else:
        for t in tracks:
            pos = np.asarray(t.position_body_m, dtype=np.float64)
            cov1 = np.asarray(t.covariance_body_m2, dtype=np.float64)
            if not (np.isfinite(pos).all() and np.isfinite(cov1).all()):
                continue
            sym1 = 0.5 * (cov1 + cov1.T)
            ev, vecs = np.linalg.eigh(sym1)
            if np.linalg.det(vecs) < 0:
                vecs[:, 2] = -vecs[:, 2]
            size_1 = np.minimum(2.0 * np.sqrt(np.maximum(ev, 0.0)), max_size_m)
            entities.append(
                _neighbour(t, stamp, pos, size_1, _rotation_to_quaternion(vecs.tolist()))
            )
    return {"deletions": [{"timestamp": stamp, "type": 1, "id": ""}], "entities": entities}


# ----- the channel's JSON Schema


def _fg(ref: str) -> dict[str, Any]:
    return {"$ref": f"#/$defs/{ref}"}


_FG_VEC3: Final = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_FG_DEFS: Final[dict[str, Any]] = {
    "Time": {
        "type": "object",
        "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
    },
    "Vector3": _FG_VEC3,
    "Point3": _FG_VEC3,
    "Quaternion": {
        "type": "object",
        "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
    },
    "Color": {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}},
    "Pose": {
        "type": "object",
        "properties": {"position": _fg("Vector3"), "orientation": _fg("Quaternion")},
    },
    "SpherePrimitive": {
        "type": "object",
        "properties": {"pose": _fg("Pose"), "size": _fg("Vector3"), "color": _fg("Color")},
    },
    "TextPrimitive": {
        "type": "object",
        "properties": {
            "pose": _fg("Pose"),
            "billboard": {"type": "boolean"},
            "font_size": {"type": "number"},
            "scale_invariant": {"type": "boolean"},
            "color": _fg("Color"),
            "text": {"type": "string"},
        },
    },
    "LinePrimitive": {
        "type": "object",
        "properties": {
            "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
            "pose": _fg("Pose"),
            "thickness": {"type": "number"},
            "scale_invariant": {"type": "boolean"},
            "points": {"type": "array", "items": _fg("Point3")},
            "color": _fg("Color"),
            "colors": {"type": "array", "items": _fg("Color")},
            "indices": {"type": "array", "items": {"type": "integer"}},
        },
    },
    "KeyValuePair": {
        "type": "object",
        "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
    },
    "SceneEntityDeletion": {
        "type": "object",
        "properties": {
            "timestamp": _fg("Time"),
            "type": {"type": "integer", "description": "0 MATCHING_ID, 1 ALL"},
            "id": {"type": "string"},
        },
    },
    "SceneEntity": {
        "type": "object",
        "properties": {
            "timestamp": _fg("Time"),
            "frame_id": {"type": "string"},
            "id": {"type": "string"},
            "lifetime": _fg("Time"),
            "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array", "items": _fg("KeyValuePair")},
            "arrows": {"type": "array"},
            "cubes": {"type": "array"},
            "spheres": {"type": "array", "items": _fg("SpherePrimitive")},
            "cylinders": {"type": "array"},
            "lines": {"type": "array", "items": _fg("LinePrimitive")},
            "triangles": {"type": "array"},
            "texts": {"type": "array", "items": _fg("TextPrimitive")},
            "models": {"type": "array"},
        },
    },
}
SCENE_SCHEMA: Final = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene (foxglove well-known schema)",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": _fg("SceneEntityDeletion")},
        "entities": {"type": "array", "items": _fg("SceneEntity")},
    },
    "$defs": _FG_DEFS,
}
