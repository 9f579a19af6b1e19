"""WebSocket layout of the live stream (``ws://HOST:PORT/stream``): JSON text messages, pure codec.

Every message is one JSON object with a ``type``. Numbers are plain JSON numbers; a missing marker coordinate is
``null`` (JSON has no NaN). Lengths are in the calibration's units (``units`` in the hello).

Server to client:

* ``hello``, once, first::

    {"type": "hello", "version": 3,
     "performer": this connection's performer, "performers": [every performer's name],
     "markers": [K names], "channels": [C names], "units": "mm",
     "regions": {region: [marker names]}, "state": {...pipeline state: rate, region rates, parameters...},
     "control": true | false,          # may this client send control messages (see below)
     "outputs": [{"name": "osc 127.0.0.1:9001", "kind": "osc", "enabled": true}, ...],
     "mesh": null | {"vertices": [V*3], "triangles": [T*3],
                     "basis_channels": M,
                     "jaw": null | {"channel": j, "pivot": [3], "axis": [3], "weights": [V], "range": [2]},
                     "to_mesh": [16] | null,
                     "colors": null | [V*3],
                     "registration": null | {"neutral": [K*3], "jacobians": [K*9]},
                     "warp": null | {"markers": [K], "support": [K*3], "blend": [K*3],
                                     "eye_guard": {"lids": [L], "eye": [L], "centres": [E*3], "rest": [L],
                                                   "hold": [L], "floors": [L], "upper": [U], "upper_eye": [U],
                                                   "upper_floor": [U], "soft": s}},
                     "skin_hold": null | {"triangles": [S*3], "edges": [E*2],
                                          "lid_points": [{"centre": [3], "size": m, "elements": [n*m],
                                                          "floor": [n]}],
                                          "flip_cos": c, "stretch": s, "fade": f, "rounds": r, "bisections": b}}}

  ``mesh.vertices`` is the rig's rest mesh (x1, y1, z1, x2, ...), ``mesh.triangles`` vertex indices. ``to_mesh`` is a
  row-major 4 x 4 transform from the head frame (marker coordinates with the head motion taken out) to the mesh's
  space: the similarity part of ``registration``. ``colors`` are RGB in 0..1 per vertex (skin; the eyeballs white
  with an iris and pupil). ``registration`` is how the solver carries the warp's K markers into the rig
  (:meth:`streamer.core.registration.Registration.to_rig`): head-frame marker k at m goes to ``rig_k + J_k (m -
  neutral_k)``, ``J_k`` row-major, ``rig_k`` the marker's point on the rest mesh (its blend below), so the
  performer's neutral lands exactly on the rig's marker points. It is the calibration's neutral: after a neutral
  capture the solve re-registers and the page keeps the first (until it reloads).
  ``warp`` is the marker view's map (:mod:`streamer.core.warp`): its K markers (indices into ``markers``), each
  marker point's three ``support`` vertices and ``blend`` weights, and the lid guard; its W follows in ``warp``
  messages. The page draws ``jaw-turned rest + W @ (map(markers) - jaw-turned marker points)``, the jaw's angle
  fitted to the markers (least squares, inside ``jaw.range``), then the lid guard
  (:class:`streamer.core.warp.EyeGuard`): upper-lid vertex ``upper[i]``'s elevation about ``centres[upper_eye[i]]``
  (``atan2(y, z)`` of its offset) kept above ``upper_floor[i]``, softly over ``soft`` radians; then lid vertex
  ``lids[i]`` put at ``max(hold * rest + (1 - hold) * d, floors)`` from its eyeball's centre ``centres[eye[i]]``
  along the radius, d its distance before.

  ``skin_hold`` is what keeps every face intact after the lid guard
  (:meth:`streamer.core.meshcheck.MeshChecker.hold_intact`, whose steps the page repeats): the skin's
  triangles and edges, and per eyeball its lid points (each the mean of ``size`` vertices: single vertices, then
  edges) with the distance from the ball's centre each keeps; a triangle turned past ``acos(flip_cos)`` from
  rest, an edge longer or shorter than ``stretch`` times its rest length, or a lid point nearer than its floor is
  torn, and the hold scales the displacements there back toward rest.

* ``basis``, ``mesh.basis_channels`` of them right after the hello, one per muscle channel c (the first M
  channels)::

    {"type": "basis", "channel": c, "index": [n vertex indices], "delta": [n*3]}

  channel c's displacement per unit contraction of the vertices it moves (sparse: ``delta[3i:3i+3]`` is vertex
  ``index[i]``'s; all others stay). The page draws ``vertices + sum_c k_c basis[c]`` (the rig's summed model, the one
  the contraction solve inverts), then rotates each vertex about the jaw's hinge (``pivot``, unit ``axis``) by
  ``weights[v] * k_j`` radians. One message per channel, not one for the whole basis in the hello: a rig adapted
  to its performer moves most of the face with most channels (about 5 MB of JSON for streamer-face), more than a
  WebSocket client takes in one message by default (1 MiB); a channel's message stays well under that.

* ``warp``, ``len(mesh.warp.markers)`` of them after the basis, one per warp marker k (column k of W)::

    {"type": "warp", "marker": k, "index": [n vertex indices], "weight": [n]}

  the share ``weight[i]`` of marker k's displacement that vertex ``index[i]`` takes (sparse: the others take none).

* ``frame``, one per processed frame, in order::

    {"type": "frame", "n": frame number, "t": frame time (s),
     "orig": [K*3] input markers, "exag": [K*3] exaggerated markers (capture space, null where missing),
     "head": [16] | null   row-major head pose (head frame -> capture space),
     "c": [C] | null       contractions in channel order,
     "end_to_end_ms": time from the frame's arrival to its markers going out, in ms (/status's end_to_end),
     "sent": the daemon's wall clock (Unix seconds) when it queued this message,
     "performer": the performer's name}

  A client that reads too slowly loses its oldest frames (gaps in ``n``); it never slows the others.

* ``state`` after any change of rate, parameters or outputs: ``{"type": "state", "state": {...}, "outputs": [...]}``.
* ``status`` about once a second: ``{"type": "status", "status": {.../status JSON...}, "dropped": n}`` where
  ``dropped`` counts the frames this client lost to its full queue.
* ``ack`` and ``error`` answer control messages: ``{"type": "error", "reason": ..., "problem": ...}``.

* ``ack`` carries the request as applied: ``{"type": "ack", "request": {"type": "set_rate", "value": 1.3}}``.

Client to server: the control requests of :mod:`streamer.live.controls` (accepted only where the hello said
``"control": true``).
"""

from __future__ import annotations

import math

import numpy as np
import orjson

from streamer.errors import WireRejected  # noqa: F401  (raised here; part of this codec's interface)

WIRE_VERSION = 3            # 2: the mesh basis in one ``basis`` message per channel, after the hello;
                            # 3: performers, ``end_to_end_ms`` (was ``proc_ms``), acks carry the request

#: Decimals kept for coordinates and contractions on the wire (0.1 micrometre for mm takes).
COORD_DECIMALS = 4
CONTRACTION_DECIMALS = 5


def _flat(values, decimals: int) -> np.ndarray:
    """The values rounded, flat and contiguous: :func:`_dumps` writes them as JSON numbers, NaN as null."""
    return np.ascontiguousarray(np.round(np.asarray(values, dtype=np.float64).reshape(-1), decimals))


def _sparse(displacement: np.ndarray) -> dict:
    """{"index", "delta"} of the rows of a (V, 3) displacement that move (after rounding to the wire's precision)."""
    rounded = np.round(displacement, 6)
    index = np.flatnonzero(np.abs(rounded).max(axis=1) > 0)
    return {"index": index.tolist(), "delta": rounded[index].reshape(-1).tolist()}


def _dumps_bytes(obj) -> bytes:
    """Compact JSON as UTF-8. orjson writes numpy arrays itself and each float in its shortest form (what
    ``json.dumps`` writes, parsed back to the same double), six times faster than ``json`` for a frame; a
    non-finite float becomes null."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def _dumps(obj) -> str:
    return _dumps_bytes(obj).decode()


def encode_mesh(mesh) -> str:
    """The hello's ``mesh`` as JSON text (encoded once per performer and spliced into every client's hello: the rest
    mesh is hundreds of kilobytes). ``mesh``: a dict with ``vertices`` (V, 3), ``triangles`` (T, 3) int, ``basis``
    (M, V, 3) or None (its channels go in :func:`encode_basis` messages; the hello says how many), ``jaw`` (None or
    a dict: ``channel`` int, ``pivot`` (3,), ``axis`` (3,), ``weights`` (V,)), ``to_mesh`` (4, 4) or None."""
    basis = mesh.get("basis")
    to_mesh = mesh.get("to_mesh")
    jaw = mesh.get("jaw")
    colors = mesh.get("colors")
    doc = {
        "vertices": _flat(mesh["vertices"], 5),
        "triangles": np.ascontiguousarray(np.asarray(mesh["triangles"], dtype=np.int64).reshape(-1)),
        "basis_channels": 0 if basis is None else int(np.asarray(basis).shape[0]),
        "jaw": None if jaw is None else {
            "channel": int(jaw["channel"]), "pivot": _flat(jaw["pivot"], 6), "axis": _flat(jaw["axis"], 9),
            "weights": _flat(jaw["weights"], 5), **({"range": _flat(jaw["range"], 6)} if "range" in jaw else {})},
        "to_mesh": None if to_mesh is None else _flat(to_mesh, 9),
    }
    if colors is not None:
        doc["colors"] = _flat(colors, 3)
    registration = mesh.get("registration")
    if registration is not None:
        doc["registration"] = {"neutral": _flat(registration.neutral, 6),
                               "jacobians": _flat(registration.jacobians, 9)}
    warp = mesh.get("warp")
    if warp is not None:
        guard = warp.guard
        doc["warp"] = {
            "markers": np.asarray(mesh["warp_markers"], dtype=np.int64).tolist(),
            "support": np.asarray(warp.support, dtype=np.int64).reshape(-1).tolist(),
            "blend": _flat(warp.support_weights, 7),
            "eye_guard": {"lids": guard.lids.tolist(), "eye": guard.eye.tolist(), "centres": _flat(guard.centres, 6),
                          "rest": _flat(guard.rest, 6), "hold": _flat(guard.hold, 6),
                          "floors": _flat(guard.floors, 6), "upper": guard.upper.tolist(),
                          "upper_eye": guard.upper_eye.tolist(), "upper_floor": _flat(guard.upper_floor, 9),
                          "soft": float(guard.soft)}}
    checker = mesh.get("checker")
    if checker is not None:
        doc["skin_hold"] = checker.hold_spec()
    return _dumps(doc)


def encode_hello(*, markers, channels, units, regions, state, control, outputs, mesh=None, performer=None,
                 performers=(), mesh_json: str | None = None) -> str:
    """The hello message. ``mesh``: see :func:`encode_mesh`; or ``mesh_json``, its text already encoded."""
    if mesh_json is None and mesh is not None:
        mesh_json = encode_mesh(mesh)
    text = _dumps({
        "type": "hello", "version": WIRE_VERSION, "performer": performer, "performers": list(performers),
        "markers": list(markers), "channels": list(channels), "units": units,
        "regions": {k: list(v) for k, v in (regions or {}).items()},
        "state": _jsonable(state), "control": bool(control), "outputs": list(outputs), "mesh": None,
    })
    if mesh_json is None:
        return text
    assert text.endswith('"mesh":null}')  # the last key, by construction above
    return text[:-len("null}")] + mesh_json + "}"


def encode_basis(channel: int, displacement) -> str:
    """A ``basis`` message: channel ``channel``'s displacement per unit contraction (V, 3), sparse."""
    return _dumps({"type": "basis", "channel": int(channel),
                   **_sparse(np.asarray(displacement, dtype=np.float64))})


#: Decimals kept for the warp's weights: 41 markers each displaced 50 mm move a vertex by 0.02 mm more or less at most.
WARP_DECIMALS = 5


def encode_warp(marker: int, weights) -> str:
    """A ``warp`` message: column ``marker`` of the marker view's W (V,), sparse (the vertices that take a share)."""
    rounded = np.round(np.asarray(weights, dtype=np.float64).reshape(-1), WARP_DECIMALS)
    index = np.flatnonzero(rounded)
    return _dumps({"type": "warp", "marker": int(marker), "index": index.tolist(), "weight": rounded[index].tolist()})


def encode_frame(number: int, time: float, original, exaggerated, head_pose, contractions,
                 end_to_end_ms: float, sent: float, performer: str | None = None) -> bytes:
    """One frame message, as UTF-8 (sent as a text frame without another encoding). ``original``/``exaggerated``:
    (K, 3); ``head_pose``: (4, 4) or None; ``contractions``: (C,) or None."""
    return _dumps_bytes({
        "type": "frame", "n": int(number), "t": float(time),
        "orig": _flat(original, COORD_DECIMALS), "exag": _flat(exaggerated, COORD_DECIMALS),
        "head": None if head_pose is None else _flat(head_pose, 7),
        "c": None if contractions is None else _flat(contractions, CONTRACTION_DECIMALS),
        "end_to_end_ms": round(float(end_to_end_ms), 4), "sent": round(float(sent), 6), "performer": performer,
    })


def encode_state(state, outputs) -> str:
    return _dumps({"type": "state", "state": _jsonable(state), "outputs": list(outputs)})


def encode_status(status, dropped: int) -> str:
    return _dumps({"type": "status", "status": _jsonable(status), "dropped": int(dropped)})


def encode_ack(request) -> str:
    """The answer to an applied control request (a :mod:`streamer.live.controls` request)."""
    from streamer.live.controls import describe

    return _dumps({"type": "ack", "request": _jsonable(describe(request))})


def encode_error(reason: str, problem: str) -> str:
    return _dumps({"type": "error", "reason": reason, "problem": problem})


def _jsonable(value):
    """Plain JSON values from numpy scalars/arrays, tuples and non-finite floats (as None)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
